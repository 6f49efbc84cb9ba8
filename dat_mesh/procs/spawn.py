"""Child processes of a run: spawn, follow, stop — only the PIDs we started.

Children get ``PR_SET_PDEATHSIG = SIGTERM`` on Linux, so a supervisor that is SIGKILLed does
not leave agents behind. Each child's stderr goes to a log file whose last lines are reported
when it dies. Agents, agent hosts, the injector and the intrusion drill's rogues are forked
by the run's fork server (:mod:`dat_mesh.procs.forkserver`) when there is one; everything else is
exec'd.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

from dat_mesh.procs.child import die_with_parent, log_tail

if TYPE_CHECKING:
    from dat_mesh.procs.forkserver import ForkServer


class Process(Protocol):
    """What a run needs of a child process: an asyncio subprocess, or a forked one."""

    @property
    def pid(self) -> int: ...
    @property
    def returncode(self) -> int | None: ...
    async def wait(self) -> int: ...
    def send_signal(self, sig: int) -> None: ...


@dataclass
class Child:
    """One spawned process: its role ("agent 3", "injector"), its PID and its log."""

    role: str
    proc: Process
    log_path: Path
    started: float = field(default_factory=time.monotonic)
    expected_exit: bool = False  # set when we asked it to stop or to leave
    reported: bool = False

    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def returncode(self) -> int | None:
        return self.proc.returncode

    def tail(self, n: int = 15) -> str:
        return log_tail(self.log_path, n)

    def signal(self, sig: int) -> None:
        if self.proc.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                self.proc.send_signal(sig)

    def __repr__(self) -> str:
        rc = self.proc.returncode
        return f"<Child {self.role} pid={self.pid} {'running' if rc is None else f'exit {rc}'}>"


#: Environment of every child unless the user set these: glibc's per-thread malloc arenas
#: (zenoh runs several threads) grow resident memory; with two arenas the injector stayed
#: at 67-86 MB instead of 124-186 MB, agents at 69-97 MB, rounds per second unchanged.
CHILD_ENV = {"MALLOC_ARENA_MAX": "2"}


def child_env(env: dict | None = None) -> dict[str, str]:
    return {**CHILD_ENV, **os.environ, **(env or {})}


async def spawn(role: str, argv: list[str], log_path: Path, env: dict | None = None,
                forks: ForkServer | None = None) -> Child:
    """Start ``argv`` as ``role``: forked by ``forks`` when it can stand for the command
    (``python -m agents ...``, see :func:`dat_mesh.procs.forkserver.forkable`), exec'd otherwise."""
    from dat_mesh.procs.forkserver import forkable

    log_path.parent.mkdir(parents=True, exist_ok=True)
    if forks is not None and forkable(argv):
        return Child(role, await forks.spawn(argv, log_path, child_env(env)), log_path)
    logf = log_path.open("ab")
    try:
        proc = await asyncio.create_subprocess_exec(
            *argv, stdin=asyncio.subprocess.DEVNULL, stdout=logf, stderr=logf,
            preexec_fn=die_with_parent if sys.platform.startswith("linux") else None,
            env=child_env(env))
    finally:
        logf.close()
    return Child(role, proc, log_path)


async def stop_all(children: list[Child], grace: float = 3.0) -> None:
    """SIGTERM everything still running, wait ``grace`` s, then SIGKILL what is left."""
    live = [c for c in children if c.returncode is None]
    for c in live:
        c.expected_exit = True
        c.signal(signal.SIGCONT)  # a frozen child cannot act on SIGTERM
        c.signal(signal.SIGTERM)
    if not live:
        return
    try:
        await asyncio.wait_for(asyncio.gather(*(c.proc.wait() for c in live)), grace)
    except TimeoutError:
        for c in live:
            c.signal(signal.SIGKILL)
        await asyncio.gather(*(c.proc.wait() for c in live), return_exceptions=True)
