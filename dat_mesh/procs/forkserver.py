"""A fork server: a run's agents and injector forked from a process that has imported them.

Each child of a run is a fresh Python that imports numpy, pydantic, msgpack, zenoh and the
project before it does anything: about 0.3 s of CPU, seven times over at the start of every
run and again at each rejoin, most of the 1.4 s a six-agent run spent before its agents were
live on two cores. The fork server pays that once per run: the supervisor forks it from itself before its
event loop, threads or zenoh session exist (:func:`prefork`), so it has what the supervisor
imported and adds only the agents' modules; where the supervisor cannot fork safely
(:func:`fork_safe`) it is exec'd and imports everything while the supervisor makes the run's
credentials and opens its router. It forks each child on request. A forked child is an OS
process like an exec'd one: its own PID, process group, zenoh session, identity, log file and
exit status; ``ps`` shows the command it stands for (``python -m agents --id 3 ...``).

Only ``python -m agents``, ``python -m injector`` and ``python -m dat_mesh.procs.rogue`` are
forked; anything else (``ip netns exec ...``, other companions of a drill) is exec'd as
before, and ``dat-mesh run --no-fork`` execs everything.

Why it is safe to fork here: the server opens no zenoh session and starts no thread of ours
(zenoh's runtime starts with a session; the one other thread, OpenBLAS's, is parked by its own
fork handlers), it runs no event loop, and it holds no secret: each child reads its own
identity after the fork.

Protocol, over a socket pair (inherited as a file descriptor when exec'd): frames of a 4-byte big-endian
length and a msgpack map. The server says ``{"ready": pid}`` once its imports are done; the
supervisor asks ``{"argv": [...], "env": {...}, "log": path, "cwd": path}`` and the server
answers ``{"pid": pid}`` (or ``{"error": text}``) in order; ``{"exit": pid, "code": rc}``
follows when a child ends (``rc`` < 0: the signal that ended it, as in ``subprocess``).
The server ends when the supervisor's end closes; its children get SIGTERM with it
(``PR_SET_PDEATHSIG``), as exec'd children do with the supervisor.
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import importlib
import os
import signal
import socket
import struct
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn

import msgpack

#: ``python -m MODULE`` commands the server forks, and the module whose ``main(argv)`` runs
#: (the rogues of ``drill intrude`` too: they must be listening when the run starts, as the
#: agents are)
FORKED = {"agents": "agents.__main__", "injector": "injector.__main__",
          "dat_mesh.procs.rogue": "dat_mesh.procs.rogue"}
MAX_FRAME = 1 << 20  # a request is an argv and an environment: far below this
_LEN = struct.Struct(">I")


def forkable(argv: list[str]) -> bool:
    """Whether ``argv`` is a command the server can stand for (``python -m agents ...``)."""
    return (len(argv) >= 3 and argv[0] == sys.executable and argv[1] == "-m"
            and argv[2] in FORKED)


def _frame(obj: dict) -> bytes:
    body = msgpack.packb(obj, use_bin_type=True)
    return _LEN.pack(len(body)) + body


# ------------------------------------------------------------------ the server process

def serve(fd: int) -> int:
    """The server's loop: import, say ready, then fork on request and report exits."""
    import selectors

    sock = socket.socket(fileno=fd)
    for mod in FORKED.values():  # what every child would import first
        importlib.import_module(mod)
    importlib.import_module("dat_mesh.procs.agent")
    importlib.import_module("dat_mesh.procs.injector")
    for mod in ("dat_mesh.net.transport", "dat_mesh.net.zconf", "dat_mesh.net.security", "zenoh"):
        importlib.import_module(mod)
    with contextlib.suppress(ImportError):
        import setproctitle

        setproctitle.getproctitle()  # finds the argv area while the environment is the original
    import gc

    gc.collect()
    gc.freeze()  # the imported objects stay shared with the children, unscanned
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_r, False)
    os.set_blocking(wake_w, False)
    signal.set_wakeup_fd(wake_w)
    signal.signal(signal.SIGCHLD, lambda *_: None)  # only to wake the selector
    sel = selectors.DefaultSelector()
    sel.register(sock, selectors.EVENT_READ)
    sel.register(wake_r, selectors.EVENT_READ)
    sock.sendall(_frame({"ready": os.getpid()}))
    buf = b""
    while True:
        for key, _ in sel.select():
            if key.fileobj is sock:
                data = sock.recv(65536)
                if not data:
                    return 0  # the supervisor is done (or gone): the children follow
                buf += data
                while len(buf) >= 4:
                    (n,) = _LEN.unpack_from(buf)
                    if n > MAX_FRAME:
                        return 2
                    if len(buf) < 4 + n:
                        break
                    req, buf = msgpack.unpackb(buf[4:4 + n], raw=False), buf[4 + n:]
                    try:
                        pid = _fork(req, close=(sock, sel, wake_r, wake_w))
                        sock.sendall(_frame({"pid": pid}))
                    except OSError as e:
                        sock.sendall(_frame({"error": f"{type(e).__name__}: {e}"}))
            else:
                with contextlib.suppress(BlockingIOError):
                    os.read(wake_r, 4096)
                _reap(sock)


def _reap(sock: socket.socket) -> None:
    while True:
        try:
            pid, status = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            return
        sock.sendall(_frame({"exit": pid, "code": os.waitstatus_to_exitcode(status)}))


def _fork(req: dict, close: tuple) -> int:
    argv, env, log, cwd = req["argv"], req["env"], req["log"], req.get("cwd")
    logfd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    server = os.getpid()
    try:
        pid = os.fork()
    except OSError:
        os.close(logfd)
        raise
    if pid:
        os.close(logfd)
        return pid
    _exit_with(lambda: _child(argv, env, logfd, cwd, close, server))


def _exit_with(body: Callable[[], int]) -> NoReturn:
    """The rest of a forked process's life: ``body``'s result is its exit status, an exception
    a traceback in its log (and status 1); it never returns into the loop it was forked from."""
    code = 1
    try:
        code = body()
    except BaseException:  # noqa: BLE001 - reported in the process's log, then its exit
        import traceback

        traceback.print_exc()
    finally:
        with contextlib.suppress(Exception):
            sys.stdout.flush()
            sys.stderr.flush()
        os._exit(code)


def _own_footing(logfd: int, parent: int) -> bool:
    """A forked process on its own: SIGTERM when ``parent`` ends and a process group of its
    own, /dev/null as stdin and its log as stdout and stderr. False (nothing redirected) when
    the parent ended between the fork and the ``prctl``."""
    from dat_mesh.procs.child import die_with_parent

    die_with_parent()
    if os.getppid() != parent:
        return False
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    os.dup2(logfd, 1)
    os.dup2(logfd, 2)
    os.close(null)
    os.close(logfd)
    return True


def _child(argv: list[str], env: dict, logfd: int, cwd: str | None, close: tuple,
           server: int) -> int:
    sock, sel, wake_r, wake_w = close
    signal.set_wakeup_fd(-1)
    signal.signal(signal.SIGCHLD, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    sel.close()
    sock.close()
    os.close(wake_r)
    os.close(wake_w)
    if not _own_footing(logfd, server):
        return 1  # the server ended meanwhile
    if cwd:
        os.chdir(cwd)
    with contextlib.suppress(ImportError):  # before the environment changes (it shares the area)
        import setproctitle

        _set_title(setproctitle, " ".join(argv))
        name = argv[2] + (f" {argv[argv.index('--id') + 1]}" if "--id" in argv[:-1] else "")
        setproctitle.setthreadtitle(name[:15])  # what top shows: "agents 3", "injector"
    os.environ.clear()
    os.environ.update(env)
    module = importlib.import_module(FORKED[argv[2]])
    sys.argv = [str(module.__file__), *argv[3:]]
    try:
        rc = module.main(argv[3:])
    except SystemExit as e:
        rc = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        if not isinstance(e.code, int | None):
            print(e.code, file=sys.stderr)
    import atexit
    import logging

    logging.shutdown()
    with contextlib.suppress(Exception):
        atexit._run_exitfuncs()  # what a normal interpreter exit runs
    return int(rc or 0)


# ------------------------------------------------------------------ forked by the supervisor

#: glibc's mallopt parameter for the number of malloc arenas (what MALLOC_ARENA_MAX sets at
#: an exec; a forked process has the parent's allocator, so the server sets it itself)
M_ARENA_MAX = -8


@dataclass
class Preforked:
    """A fork server the supervisor forked from itself (:func:`prefork`): its PID and the
    supervisor's end of the socket pair, until :meth:`ForkServer.attach` takes them."""

    pid: int
    sock: socket.socket
    log_path: Path
    attached: bool = False

    def discard(self, grace: float = 2.0) -> None:
        """Never attached (the run ended before it spawned): close our end, which ends the
        server, and reap it."""
        if self.attached:
            return
        self.attached = True
        self.sock.close()
        proc = _ServerProcess(self.pid)
        deadline = time.monotonic() + grace
        while proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        if proc.poll() is None:
            proc.kill()
            with contextlib.suppress(ChildProcessError):
                os.waitpid(self.pid, 0)


def fork_safe() -> str | None:
    """Why this process may not fork a server now, or None. A fork copies one thread: another
    thread's locks would be held for ever in the copy. Python threads (an earlier run's
    reference) and a zenoh runtime (its threads outlive every session: ``acc-0``, ``net-0``,
    ...) forbid it; OpenBLAS's thread pool, named as the main thread, is parked by its own fork
    handlers, as in the exec'd server."""
    import threading

    if not hasattr(os, "fork"):
        return "no fork on this platform"
    if threading.active_count() != 1:
        return f"{threading.active_count()} Python threads"
    try:
        main = Path(f"/proc/self/task/{os.getpid()}/comm").read_text()
        others = {Path(f"/proc/self/task/{t}/comm").read_text()
                  for t in os.listdir("/proc/self/task") if t != str(os.getpid())}
    except OSError:
        return "no /proc to count the threads by"
    foreign = sorted(n.strip() for n in others if n != main)
    return f"native threads {', '.join(foreign)}" if foreign else None


def prefork(log_path: Path, env: dict[str, str]) -> Preforked | None:
    """Fork the run's fork server from this process, before its event loop, threads or zenoh
    session exist; None when it cannot (:func:`fork_safe`: the exec'd server is used then).

    The copy has what the supervisor imported (numpy, pydantic, zenoh, the scenario, most of
    the project): it imports only what agents add (tens of ms), where the exec'd server paid
    0.6 s of CPU per run for its imports and was ready 0.6 s later."""
    if fork_safe() is not None:
        return None
    log_path.parent.mkdir(parents=True, exist_ok=True)
    mine, theirs = socket.socketpair()
    logfd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    sys.stdout.flush()  # what is buffered would be written twice, once by the copy
    sys.stderr.flush()
    parent = os.getpid()
    try:
        pid = os.fork()
    except OSError:
        os.close(logfd)
        mine.close()
        theirs.close()
        return None
    if pid == 0:
        mine.close()
        _exit_with(lambda: _server_child(theirs.fileno(), logfd, env, parent))
    os.close(logfd)
    theirs.close()
    return Preforked(pid, mine, log_path)


def _server_child(fd: int, logfd: int, env: dict[str, str], parent: int) -> int:
    """The forked server's set-up, as the exec'd one starts: default signals, death with the
    supervisor, its log as stdout and stderr, the children's environment, then :func:`serve`."""
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    if not _own_footing(logfd, parent):
        return 1  # the supervisor ended meanwhile
    with contextlib.suppress(ImportError):  # before the environment changes (it shares the area)
        import setproctitle

        _set_title(setproctitle, f"{sys.executable} -m dat_mesh.procs.forkserver {fd}")
        setproctitle.setthreadtitle("forkserver")
    os.environ.clear()
    os.environ.update(env)
    arenas = env.get("MALLOC_ARENA_MAX", "")
    if arenas.isdigit():
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL("libc.so.6").mallopt(M_ARENA_MAX, int(arenas))
    return serve(fd)


class _ServerProcess:
    """The forked server as a process handle (``pid``, ``returncode``, ``wait()``, ``kill()``):
    it is this process's own child, reaped by PID."""

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            try:
                pid, status = os.waitpid(self.pid, os.WNOHANG)
            except ChildProcessError:  # reaped already: its status is lost
                self.returncode = -signal.SIGTERM
                return self.returncode
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    async def wait(self) -> int:
        while self.poll() is None:
            await asyncio.sleep(0.01)
        assert self.returncode is not None
        return self.returncode

    def kill(self) -> None:
        if self.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, signal.SIGKILL)


def _set_title(setproctitle: Any, text: str) -> None:
    """The command line ``ps`` and ``/proc/PID/cmdline`` show. A title shorter than the
    inherited argument area (a supervisor's long command) would be followed by NULs, which
    ``/proc`` hands out as empty arguments after one argument holding the whole title
    (psutil: ``['python -m agents --id 3 ...', '', '']``); padded to fill the area, it is
    read as the words of a command line."""
    try:
        area = len(Path("/proc/self/cmdline").read_bytes())
    except OSError:
        area = 0
    setproctitle.setproctitle(text.ljust(area))


def main() -> int:
    if len(sys.argv) != 2:
        print("usage: python -m dat_mesh.procs.forkserver FD (started by the supervisor)",
              file=sys.stderr)
        return 2
    return serve(int(sys.argv[1]))


# ------------------------------------------------------------------ the supervisor's side

class ForkedProcess:
    """A child forked by the server: what :class:`dat_mesh.procs.spawn.Child` needs of a process
    (``pid``, ``returncode``, ``wait()``, ``send_signal()``), signals sent by PID."""

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self.returncode: int | None = None
        self._done = asyncio.get_running_loop().create_future()

    def _ended(self, code: int) -> None:
        if self.returncode is None:
            self.returncode = code
        if not self._done.done():
            self._done.set_result(code)

    async def wait(self) -> int:
        return await asyncio.shield(self._done)

    def send_signal(self, sig: int) -> None:
        if self.returncode is None:
            os.kill(self.pid, sig)


class ForkServer:
    """The supervisor's handle on one fork server (one per run)."""

    def __init__(self, proc: Any, reader: asyncio.StreamReader,
                 writer: asyncio.StreamWriter, log_path: Path) -> None:
        self.proc = proc
        self.log_path = log_path
        self._reader, self._writer = reader, writer
        self._ready = asyncio.get_running_loop().create_future()
        self._pending: list[asyncio.Future] = []  # answers come back in request order
        self._children: dict[int, ForkedProcess] = {}
        self._early: dict[int, int] = {}  # exits reported before their spawn's answer is read
        self._lock = asyncio.Lock()
        self._task = asyncio.ensure_future(self._read())

    @classmethod
    async def start(cls, log_path: Path, env: dict[str, str]) -> ForkServer:
        """Start the server; returns at once (its imports run while the caller goes on)."""
        from dat_mesh.procs.child import die_with_parent

        log_path.parent.mkdir(parents=True, exist_ok=True)
        mine, theirs = socket.socketpair()
        with log_path.open("ab") as logf:
            try:
                proc = await asyncio.create_subprocess_exec(
                    sys.executable, "-m", "dat_mesh.procs.forkserver", str(theirs.fileno()),
                    stdin=asyncio.subprocess.DEVNULL, stdout=logf, stderr=logf,
                    pass_fds=(theirs.fileno(),), env=env,
                    preexec_fn=die_with_parent if sys.platform.startswith("linux") else None)
            finally:
                theirs.close()
        reader, writer = await asyncio.open_unix_connection(sock=mine, limit=MAX_FRAME)
        return cls(proc, reader, writer, log_path)

    @classmethod
    async def attach(cls, pre: Preforked) -> ForkServer:
        """The handle on a server the supervisor forked before its loop (:func:`prefork`)."""
        pre.attached = True
        reader, writer = await asyncio.open_unix_connection(sock=pre.sock, limit=MAX_FRAME)
        return cls(_ServerProcess(pre.pid), reader, writer, pre.log_path)

    async def _read(self) -> None:
        try:
            while True:
                head = await self._reader.readexactly(4)
                msg = msgpack.unpackb(await self._reader.readexactly(_LEN.unpack(head)[0]),
                                      raw=False)
                if "ready" in msg:
                    self._ready.set_result(None)
                elif "exit" in msg:
                    child = self._children.get(msg["exit"])
                    if child is None:
                        self._early[msg["exit"]] = msg["code"]
                    else:
                        child._ended(msg["code"])
                elif self._pending:
                    fut = self._pending.pop(0)
                    if not fut.done():
                        fut.set_result(msg)
                    elif "pid" in msg:  # its spawn was cancelled: a child nobody supervises
                        with contextlib.suppress(ProcessLookupError):
                            os.kill(msg["pid"], signal.SIGTERM)
        except (asyncio.IncompleteReadError, ConnectionError):
            pass
        finally:
            self._gone()

    def _gone(self) -> None:
        """The server ended: its children got SIGTERM; wait for each PID to disappear."""
        from dat_mesh.procs.child import log_tail

        why = RuntimeError(f"the fork server ended:\n{log_tail(self.log_path)}")
        if not self._ready.done():
            self._ready.set_exception(why)
        for f in self._pending:
            if not f.done():
                f.set_exception(why)
        self._pending.clear()
        for child in self._children.values():
            if child.returncode is None:
                asyncio.ensure_future(_until_gone(child))

    async def spawn(self, argv: list[str], log_path: Path, env: dict[str, str]) -> ForkedProcess:
        await asyncio.shield(self._ready)
        async with self._lock:  # one request at a time, so the answers pair with them
            fut = asyncio.get_running_loop().create_future()
            self._pending.append(fut)
            self._writer.write(_frame({"argv": argv, "env": env, "log": str(log_path),
                                       "cwd": os.getcwd()}))
            await self._writer.drain()
            msg = await fut
        if "error" in msg:
            raise OSError(f"the fork server could not fork {argv[2]}: {msg['error']}")
        child = ForkedProcess(msg["pid"])
        self._children[child.pid] = child
        if child.pid in self._early:
            child._ended(self._early.pop(child.pid))
        return child

    async def close(self, grace: float = 2.0) -> None:
        """End the server (after the children were stopped) and reap it."""
        self._writer.close()
        with contextlib.suppress(Exception):
            await asyncio.wait_for(self.proc.wait(), grace)
        if self.proc.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                self.proc.kill()
            await self.proc.wait()
        self._task.cancel()


async def _until_gone(child: ForkedProcess) -> None:
    """An orphan's end: its PID gone, or a zombie nobody reaps (its exit status is lost)."""
    while True:
        try:
            state = Path(f"/proc/{child.pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except (OSError, IndexError):
            state = "gone"
        if state in ("gone", "Z", "X"):
            child._ended(-signal.SIGTERM)
            return
        await asyncio.sleep(0.05)


if __name__ == "__main__":
    sys.exit(main())
