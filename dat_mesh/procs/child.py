"""What runs inside a child of a run: dying with the parent, the process body, its log.

Agents, agent hosts and the injector call :func:`serve` as their process body; the fork
server and :func:`dat_mesh.procs.spawn.spawn` call :func:`die_with_parent` in each new
child. Nothing here starts a process: that is :mod:`dat_mesh.procs.spawn`'s.
"""

from __future__ import annotations

import asyncio
import ctypes
import os
import signal
from pathlib import Path

PR_SET_PDEATHSIG = 1


def die_with_parent() -> None:
    """In a new child (between fork and exec, or in a forked one): SIGTERM when its parent
    ends, and a process group of its own."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:
        pass
    os.setpgrp()  # Ctrl-C in the terminal reaches the supervisor only; it stops the children


def log_tail(path: Path, n: int = 15) -> str:
    """The last ``n`` lines of a child's log ("" when it cannot be read)."""
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return ""


def quiet_gc() -> None:
    """Long-lived processes of a run: move what start-up allocated out of the collector's
    way and collect young objects less often, so that no round waits on a full collection."""
    import gc

    gc.collect()
    gc.freeze()
    gc.set_threshold(50_000, 20, 100)


async def serve(make_transport, build, stop_attr: str) -> int:
    """The body of an agent or injector process: open the transport on this loop, build the
    role object, route SIGTERM/SIGINT to its stop event, run it, and close the session in
    ``finally`` (a session left open keeps the process alive)."""
    loop = asyncio.get_running_loop()
    tr = make_transport(loop)
    try:
        obj = build(tr)
        if asyncio.iscoroutine(obj):
            obj = await obj  # e.g. an agent that first reads its scenario from the run metadata
        quiet_gc()
        stop = getattr(obj, stop_attr)
        for s in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(s, stop.set)
        return await obj.run()
    finally:
        tr.close()
