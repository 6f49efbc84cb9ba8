"""The whole test suite as ``make test`` runs it: two pytest passes side by side.

- The **processes pass** (``-m "network or realtime"``): the tests that start real processes
  or follow the wall clock, one at a time at normal priority, as they always ran. Its output
  goes to ``runs/test-processes.log``, shown at the end.
- The **in-process pass** (everything else), on two xdist workers at ``nice 10``, shown live:
  CPU-bound work that takes what the runs leave of the two cores. A run waits on its messages
  and its clock: alone, the processes pass used 61 % of two cores (456 s wall, 569 s of CPU).

Measured on two quiet cores, one after the other the passes took 108 s + 456 s; side by side
500 s. What does not help, measured: lock-step runs on two workers (their CPU per round grows
with the contention: 995 s of CPU for the suite against 799 s) and lock-step runs beside the
real-time ones (:data:`PASSES`).

When the process pass ends first (a loaded machine), the in-process pass goes back to nice 0
where the user may raise priorities (:func:`_unnice`).

Ctrl-C reaches both passes (one process group): each stops its runs and reports, and the
runner waits for them. Extra arguments go to both passes (``-x``, ``-k EXPR``).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BASE = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider"]


@dataclass(frozen=True)
class Pass:
    name: str
    select: str  # the -m expression
    nice: int  # the pass's processes' niceness
    args: tuple[str, ...] = ()
    live: bool = False  # its output on the terminal as it runs (else in runs/test-NAME.log)


#: the processes pass one test at a time at normal priority (a lock-step run uses both cores
#: while its rounds run; a real-time run beside a lock-step one, even one at nice 19, had its
#: p99 tick lateness moved from 7-13 ms to 80-110 ms: a lock-step run's messages cost the
#: kernel's time as well as its own); beside it, the in-process tests on two workers at nice
#: 10, which take the cores the runs leave. Beside two CPU spinners at nice 10 a real-time
#: run's p99 lateness stayed 6 ms (7 ms alone); beside the in-process pass, whose tests also
#: start processes, the real-time runs of a quiet CI had a median p99 of 26 ms, below the 50 ms
#: at which tests/netutil.run_realtime judges a run starved.
PASSES = (
    Pass("processes", "network or realtime", 0, ("--durations=12",)),
    Pass("in-process", "not network and not realtime", 10, ("-n", "2"), live=True),
)


def _start(p: Pass, argv: list[str]) -> tuple[subprocess.Popen, Path | None]:
    log = None if p.live else ROOT / "runs" / f"test-{p.name}.log"
    out = None
    if log is not None:
        log.parent.mkdir(parents=True, exist_ok=True)
        out = log.open("w")
    try:
        proc = subprocess.Popen([*BASE, "-m", p.select, *p.args, *argv], cwd=ROOT, stdout=out,
                                stderr=subprocess.STDOUT if out else None,
                                preexec_fn=(lambda: os.nice(p.nice)) if p.nice else None)
    finally:
        if out is not None:
            out.close()
    return proc, log


def _unnice(started: dict[str, tuple[subprocess.Popen, Path | None]]) -> None:
    """The passes at nice 0 are over: nothing is left to protect, so the niced passes still
    running go back to normal priority (beside two CPU burners, at nice 10 the in-process pass had done 38 %
    of its tests when the process pass ended, after 10 minutes). Raising a priority takes
    CAP_SYS_NICE (root, as in CI); without it they go on at their niceness."""
    import psutil

    niced = {p.name for p in PASSES if p.nice}
    for name, (proc, _) in started.items():
        if name not in niced or proc.poll() is not None:
            continue
        try:
            tree = [psutil.Process(proc.pid), *psutil.Process(proc.pid).children(recursive=True)]
        except psutil.Error:
            continue
        raised = 0
        for q in tree:
            for t in q.threads():  # the niceness is each thread's own
                try:
                    os.setpriority(os.PRIO_PROCESS, t.id, 0)
                    raised += 1
                except (PermissionError, ProcessLookupError):
                    pass
        print(f"{name} pass: back to nice 0 ({raised} threads)" if raised else
              f"{name} pass: stays at its niceness (raising it needs CAP_SYS_NICE)", flush=True)


def main(argv: list[str]) -> int:
    t0 = time.monotonic()
    started: dict[str, tuple[subprocess.Popen, Path | None]] = {}
    ends: dict[str, float] = {}

    for p in PASSES:
        proc, log = started[p.name] = _start(p, argv)
        where = f"output in {log.relative_to(ROOT)}" if log else "below"
        print(f"{p.name} pass started (pid {proc.pid}, nice {p.nice}, {where})", flush=True)
    at_nice_0 = {p.name for p in PASSES if not p.nice}
    try:
        while len(ends) < len(PASSES):
            for name, (proc, _) in started.items():
                if name not in ends and proc.poll() is not None:
                    ends[name] = time.monotonic() - t0
                    print(f"{name} pass ended at {ends[name]:.0f} s (exit {proc.returncode})",
                          flush=True)
                    if name in at_nice_0 and at_nice_0 <= ends.keys():
                        _unnice(started)
            time.sleep(0.2)
    except KeyboardInterrupt:  # every pass got the SIGINT too: let them stop their runs
        for proc, _ in started.values():
            try:
                proc.wait(60)
            except subprocess.TimeoutExpired:
                proc.send_signal(signal.SIGKILL)
                proc.wait()
        for name, (_, log) in started.items():
            if log is not None:
                print(f"\n---- the {name} pass, interrupted ({log.relative_to(ROOT)}) ----\n"
                      + log.read_text(errors="replace")[-3000:])
        return 130
    for name, (_, log) in started.items():
        if log is not None:
            print(f"\n---- the {name} pass ({log.relative_to(ROOT)}) ----")
            print(log.read_text(errors="replace"), end="")
    # 5: nothing collected (``-k`` chose tests of other passes only)
    codes = {name: proc.returncode for name, (proc, _) in started.items()}
    ok = {name: rc in (0, 5) for name, rc in codes.items()}
    print("\nsuite: " + "; ".join(
        f"{name} pass {'passed' if ok[name] else f'FAILED (exit {codes[name]})'} in "
        f"{ends[name]:.0f} s" for name in started) + f"; {max(ends.values()):.0f} s wall in all")
    return 0 if all(ok.values()) and set(codes.values()) != {5} else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
