"""The fork server: forked agents are processes like exec'd ones (exit status, signals, logs,
the command shown in ps, death with their parent), and what cannot be forked is exec'd."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import psutil
import pytest

from dat_mesh.procs.forkserver import ForkServer, forkable
from dat_mesh.procs.spawn import child_env, spawn, stop_all
from tests.conftest import ROOT

pytestmark = pytest.mark.network

#: an agent that waits for run metadata nobody publishes: a child that lives until told
WAITING = [sys.executable, "-m", "agents", "--id", "3", "--run", "nobody", "--insecure",
           "--connect", "tcp/127.0.0.1:9", "--meta-timeout"]


def test_forkable_commands_only():
    assert forkable([sys.executable, "-m", "agents", "--id", "1"])
    assert forkable([sys.executable, "-m", "injector"])
    assert forkable([sys.executable, "-m", "dat_mesh.procs.rogue", "--run", "r"])
    assert not forkable([sys.executable, "-m", "dat_mesh.cli.main", "router"])
    assert not forkable(["ip", "netns", "exec", "a1", sys.executable, "-m", "agents"])
    assert not forkable(["/usr/bin/python3", "-m", "agents"])


@pytest.mark.timeout(120)
@pytest.mark.parametrize("forked", [True, False], ids=["forked", "exec"])
def test_forked_children_exit_codes_signals_logs_and_titles(tmp_path, forked):
    """The same commands, forked and exec'd, end the same way."""
    async def go() -> dict:
        fs = await ForkServer.start(tmp_path / "forkserver.log", child_env())
        forks = fs if forked else None
        try:
            ok = await spawn("help", [sys.executable, "-m", "agents", "--help"],
                             tmp_path / "help.log", forks=forks)
            bad = await spawn("bad", [sys.executable, "-m", "agents", "--id", "x", "--run", "r",
                                      "--connect", "tcp/127.0.0.1:9"], tmp_path / "bad.log",
                              forks=forks)
            alone = await spawn("alone", [*WAITING, "1"], tmp_path / "alone.log", forks=forks)
            kill = await spawn("kill", [*WAITING, "60"], tmp_path / "kill.log", forks=forks)
            term = await spawn("term", [*WAITING, "60"], tmp_path / "term.log", forks=forks)
            codes = {c.role: await asyncio.wait_for(c.proc.wait(), 60) for c in (ok, bad, alone)}
            await asyncio.sleep(0.5)
            title = psutil.Process(kill.pid).cmdline()
            group = os.getpgid(kill.pid)
            parent = psutil.Process(kill.pid).ppid()
            kill.signal(signal.SIGKILL)
            codes["kill"] = await asyncio.wait_for(kill.proc.wait(), 30)
            await stop_all([term], grace=20.0)  # before its run answers, SIGTERM's default
            codes["term"] = term.returncode
            return {"codes": codes, "title": title, "group": group, "parent": parent,
                    "kill": kill.pid, "server": fs.proc.pid}
        finally:
            await fs.close()

    r = asyncio.run(go())
    assert r["codes"] == {"help": 0, "bad": 2, "alone": 2, "kill": -signal.SIGKILL,
                          "term": -signal.SIGTERM}
    assert r["title"][1:5] == ["-m", "agents", "--id", "3"]
    assert r["group"] == r["kill"]  # a process group of its own
    assert (r["parent"] == r["server"]) == forked
    assert "usage: dat-mesh-agent" in (tmp_path / "help.log").read_text()
    assert "argument --id" in (tmp_path / "bad.log").read_text()
    assert "no run answered" in (tmp_path / "alone.log").read_text()
    assert not psutil.pid_exists(r["server"])


@pytest.mark.timeout(120)
def test_a_killed_supervisor_takes_the_server_and_its_children_along(tmp_path, watch):
    """SIGKILL the process that started the server: the server gets SIGTERM from the kernel
    (PR_SET_PDEATHSIG), and its children get it from the server's end."""
    script = textwrap.dedent(f"""
        import asyncio, sys, time
        from pathlib import Path
        from dat_mesh.procs.forkserver import ForkServer
        from dat_mesh.procs.spawn import child_env, spawn

        async def go():
            fs = await ForkServer.start(Path({str(tmp_path)!r}) / "fs.log", child_env())
            kids = [await spawn(f"a{{i}}", {WAITING!r} + ["60"], Path({str(tmp_path)!r}) /
                                f"a{{i}}.log", forks=fs) for i in range(2)]
            print(fs.proc.pid, *(k.pid for k in kids), flush=True)
            await asyncio.sleep(120)

        asyncio.run(go())
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT, stdout=subprocess.PIPE,
                            text=True)
    try:
        pids = [int(v) for v in proc.stdout.readline().split()]
        assert len(pids) == 3
        watch.scan()
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
        deadline = time.monotonic() + 60
        alive = pids
        while alive and time.monotonic() < deadline:
            alive = [p for p in pids if psutil.pid_exists(p)
                     and psutil.Process(p).status() != psutil.STATUS_ZOMBIE]
            time.sleep(0.1)
        assert not alive, f"left behind: {alive}"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.mark.timeout(120)
def test_a_cancelled_spawn_leaves_no_child_and_the_next_answers_pair(tmp_path):
    async def go() -> tuple[int, list[int], int]:
        fs = await ForkServer.start(tmp_path / "forkserver.log", child_env())
        try:
            first = await spawn("help", [sys.executable, "-m", "agents", "--help"],
                                tmp_path / "help.log", forks=fs)
            await first.proc.wait()
            t = asyncio.ensure_future(fs.spawn([*WAITING, "60"], tmp_path / "lost.log",
                                               child_env()))
            await asyncio.sleep(0)  # the request is out, its answer not yet read
            t.cancel()
            kept = await spawn("kept", [*WAITING, "60"], tmp_path / "kept.log", forks=fs)
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:
                kids = [p.pid for p in psutil.Process(fs.proc.pid).children()
                        if p.status() != psutil.STATUS_ZOMBIE]
                if kids == [kept.pid]:
                    break
                await asyncio.sleep(0.05)
            await stop_all([kept], grace=20.0)
            return kept.pid, kids, kept.returncode
        finally:
            await fs.close()

    pid, kids, rc = asyncio.run(go())
    assert (tmp_path / "lost.log").exists()  # the server did fork the cancelled one
    assert kids == [pid] and rc == -signal.SIGTERM


#: a supervisor in miniature: fork the server from itself before its loop, serve through it,
#: then open a zenoh session (whose runtime threads outlive it) and ask again
PREFORKED = textwrap.dedent("""
    import asyncio, json, os, signal, sys
    from pathlib import Path
    import psutil
    from dat_mesh.procs.forkserver import ForkServer, fork_safe, prefork
    from dat_mesh.procs.spawn import child_env, spawn, stop_all

    tmp, waiting = Path(sys.argv[1]), json.loads(sys.argv[2])
    before = fork_safe()
    pre = prefork(tmp / "fs.log", child_env())

    async def go():
        fs = await ForkServer.attach(pre)
        try:
            ok = await spawn("help", [sys.executable, "-m", "agents", "--help"], tmp / "help.log",
                             forks=fs)
            alone = await spawn("alone", waiting + ["1"], tmp / "alone.log", forks=fs)
            term = await spawn("term", waiting + ["60"], tmp / "term.log", forks=fs)
            codes = {c.role: await asyncio.wait_for(c.proc.wait(), 60) for c in (ok, alone)}
            await asyncio.sleep(0.5)
            p = psutil.Process(term.pid)
            seen = {"parent": p.ppid(), "cmd": p.cmdline(),
                    "server_parent": psutil.Process(fs.proc.pid).ppid(),
                    "server_cmd": psutil.Process(fs.proc.pid).cmdline()}
            await stop_all([term], grace=20.0)
            codes["term"] = term.returncode
            return {"codes": codes, "server": fs.proc.pid, **seen}
        finally:
            await fs.close()

    r = asyncio.run(go())
    r["server_alive"] = psutil.pid_exists(r["server"])
    import zenoh
    zenoh.open(zenoh.Config()).close()
    r.update(me=os.getpid(), before=before, after=fork_safe(), again=prefork(tmp / "x.log", {}))
    print(json.dumps(r, default=str))
""")


@pytest.mark.timeout(120)
def test_a_server_forked_from_the_supervisor_serves_as_the_execd_one(tmp_path, watch):
    """``prefork``: the server is the supervisor's own fork, its children end as exec'd ones
    do and show their command lines; once a zenoh runtime runs in the process (its
    threads outlive every session) it forks no more and says why."""
    proc = subprocess.run([sys.executable, "-c", PREFORKED, str(tmp_path), json.dumps(WAITING)],
                          cwd=ROOT, capture_output=True, text=True, timeout=100)
    watch.scan()
    assert proc.returncode == 0, proc.stderr[-3000:]
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    assert r["before"] is None
    assert r["codes"] == {"help": 0, "alone": 2, "term": -signal.SIGTERM}
    assert r["server_parent"] == r["me"] and r["parent"] == r["server"]
    assert r["server_cmd"][1:3] == ["-m", "dat_mesh.procs.forkserver"]
    assert r["cmd"][1:3] == ["-m", "agents"] and not r["server_alive"]
    assert "native threads" in r["after"] and r["again"] is None
    assert "usage: dat-mesh-agent" in (tmp_path / "help.log").read_text()
    assert "no run answered" in (tmp_path / "alone.log").read_text()
