"""Helpers of the networked tests: run the real CLI as a subprocess and account for every PID."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import psutil

from tests.conftest import ROOT, SCENARIOS


def cli_argv(*args: str) -> list[str]:
    extra = ["--no-report"] if args and args[0] in ("run", "simulate") else []
    return [sys.executable, "-m", "dat_mesh.cli.main", *args, *extra]


class ProcessWatch:
    """Remembers every descendant PID seen; at the end none may be alive (they are killed)."""

    def __init__(self) -> None:
        self.seen: dict[int, str] = {}
        self.me = psutil.Process()

    def scan(self) -> None:
        for p in self.me.children(recursive=True):
            try:
                self.seen.setdefault(p.pid, " ".join(p.cmdline()[:6]))
            except psutil.Error:
                pass

    def leftovers(self) -> list[str]:
        self.scan()
        alive = []
        for pid, cmd in self.seen.items():
            try:
                p = psutil.Process(pid)
                if p.status() != psutil.STATUS_ZOMBIE:
                    alive.append(f"{pid} {cmd}")
            except psutil.NoSuchProcess:
                pass
        return alive

    def kill_leftovers(self) -> None:
        for pid in self.seen:
            try:
                os.kill(pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass


def run_cli(*args: str, timeout: float = 240, watch: ProcessWatch | None = None,
            env: dict | None = None) -> subprocess.CompletedProcess:
    proc = subprocess.Popen(cli_argv(*args), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=ROOT, env={**os.environ, **(env or {})})
    try:
        deadline = time.monotonic() + timeout
        while proc.poll() is None and time.monotonic() < deadline:
            if watch is not None:
                watch.scan()
            time.sleep(0.2)
        if proc.poll() is None:
            proc.kill()
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def starved(s: dict, limit: float) -> str | None:
    """The worst agent's p99 tick lateness when it exceeds ``limit`` [s], else None: a
    real-time run whose ticks were that late used neighbour estimates past their age limit,
    and its verdicts judge the machine's scheduler, not the runtime."""
    worst = max((lat.get("p99", 0.0) for lat in s.get("lateness", {}).values()), default=0.0)
    return f"starved: p99 tick lateness {worst:.2f} s" if worst > limit else None


def run_realtime(*args: str, out: Path, watch: ProcessWatch | None, limit: float = 0.05,
                 attempts: int = 3, timeout: float = 400, lost_limit: float | None = 0.05,
                 wanted: Callable[[dict], bool] | None = None) -> dict:
    """``dat-mesh run ... --out OUT-i`` of a real-time scenario, once more (up to ``attempts``)
    when the machine did not give it its ticks: starved (:func:`starved`; measured on shared
    2-core VMs under load 18: p99 lateness 0.3-0.6 s, every phase failing), stalled
    (:func:`stalled`), its telemetry lost (:func:`lost_record`, past ``lost_limit``; None
    where the drill itself cuts an agent off the supervisor) or its events enacted late
    (:func:`late_events`: the supervisor starved), or, where the verdicts the test asserts
    (``wanted``, given the summary) were missed, the whole machine stood still for several
    ticks (:func:`machine_stall`). The last attempt counts,
    whatever it is; each attempt prints one line of diagnosis (shown when a test fails)."""
    for i in range(attempts):
        d = out.with_name(f"{out.name}-{i}")
        r = run_cli("run", *args, "--out", str(d), "--quiet", watch=watch, timeout=timeout)
        assert r.returncode == 0, r.stderr[-3000:]
        s = summary(d)
        s["_dir"] = str(d)
        print(f"attempt {i + 1}: {diagnosis(s)}")
        lost = None if lost_limit is None else lost_record(s, lost_limit)
        why = [w for w in (starved(s, limit), stalled(s), lost, late_events(s)) if w]
        if not why and wanted is not None and not wanted(s):
            why = [w for w in (machine_stall(s),) if w]
        if not why:
            break
        print(f"attempt {i + 1} judged the machine, not the runtime: {'; '.join(why)}")
    return s


def diagnosis(s: dict) -> str:
    """One line of what a real-time run did: verdicts, tail errors, tick lateness, losses."""
    phases = " ".join(f"{p.get('verdict')}:{p.get('tail_max_error') or float('nan'):.3g}"
                      for p in s.get("phases", []))
    lat = s.get("lateness", {})
    p99 = max((v.get("p99", 0.0) for v in lat.values()), default=0.0)
    worst = max((v.get("max", 0.0) for v in lat.values()), default=0.0)
    gaps = sum(s.get("telemetry_gaps", {}).values())
    return (f"verdict {s.get('verdict')}, tail {s.get('tail_max_error') or float('nan'):.3g} "
            f"(simulator {s.get('simulator', {}).get('tail_max_error') or float('nan'):.3g}), "
            f"phases [{phases}], lateness p99 {p99 * 1e3:.1f} ms max {worst * 1e3:.0f} ms, "
            f"telemetry gaps {gaps}")


#: a tick this late [s] means the process did not run for that long (SIGSTOP-like): at h = 5 ms
#: that is 50 ticks computed in one catch-up from neighbour samples past their age limit. Quiet
#: and beside two CPU burners the worst tick of a run measured 0.02-0.06 s; a 0.3 s pause of one
#: agent, made on purpose, moved the tail error of rt_dat_six from 0.12 to 0.63, of every
#: agent to 0.78, and 1 s of one agent to 1.0 (its bound).
STALL_S = 0.25


def _worst_ticks(s: dict) -> dict[str, float]:
    """Each agent's worst tick lateness in the run [s]."""
    return {a: v.get("max", 0.0) for a, v in s.get("lateness", {}).items()}


def stalled(s: dict, limit: float = STALL_S) -> str | None:
    """Which agents had a tick later than ``limit`` (the process stood still), else None."""
    bad = {a: m for a, m in _worst_ticks(s).items() if m > limit}
    if not bad:
        return None
    return "stalled: " + ", ".join(f"agent {a} {m:.2f} s" for a, m in sorted(bad.items()))


#: two agents in three with a tick this late [s]: the machine, not one process, stood still
MACHINE_STALL_S = 0.03


def machine_stall(s: dict, limit: float = MACHINE_STALL_S) -> str | None:
    """Most agents (at least two in three) had a tick later than ``limit``, else None.

    Not a starved run (its p99 stayed small) nor one stalled process: the machine stood still
    for some ticks, for most agents at once. Seen once in a quiet suite: five agents' worst
    tick 38-47 ms (9 catch-up steps at h = 5 ms), at the same instant; through their
    catch-ups the two ends of an edge held its coupling at rounds a tick apart, which no
    longer cancel, and the average took a kick of 0.4 that decays at gamma,
    and a phase of Fig. 6 that tracks at 0.11 ended at 1.12 against its bound 1.0. The same
    stall in the simulated world (all timers held for 45 ms at t = 5 s) gives 0.2-1.07 over 12
    seeds. Judged only where the verdicts a test asserts were missed: under load such ticks
    are common (20-60 ms) and the runs pass, and some drills have a phase that fails by
    design (the router restart's); the runtime's answer to pauses is measured by
    ``dat-mesh chaos`` and the benchmarks, not here."""
    late = _worst_ticks(s)
    bad = {a: m for a, m in late.items() if m > limit}
    if not late or 3 * len(bad) < 2 * len(late):
        return None
    return "machine stalled: " + ", ".join(f"agent {a} {m * 1e3:.0f} ms"
                                          for a, m in sorted(bad.items()))


def late_events(s: dict) -> str | None:
    """Which events the supervisor enacted late (dat_mesh.spec.checks.late_events), else None:
    the phases around such an event are another run than the scenario's."""
    from dat_mesh.spec.checks import late_events as late

    got = late(s)
    if not got:
        return None
    return "events enacted late: " + ", ".join(f"{ev['kind']} {t - ev['t']:.2f} s" for ev, t in got)


def lost_record(s: dict, limit: float = 0.05) -> str | None:
    """The share of telemetry batches that never reached the supervisor when it exceeds
    ``limit``, else None. Measured under two CPU burners: a whole-machine stall made every
    agent's token vanish and come back at once and lost a quarter of the batches; the phases
    then have no rows to judge, which says nothing about the law or the runtime's decisions."""
    sent = sum(m.get("tel_out", 0) for m in s.get("messages", {}).values())
    gaps = sum(s.get("telemetry_gaps", {}).values())
    share = gaps / max(sent + gaps, 1)
    return f"{share:.0%} of the telemetry batches never arrived" if share > limit else None


def scenario_path(name: str) -> str:
    return str(SCENARIOS / f"{name}.toml")


def recorded_topics(path: Path) -> set[str]:
    """Channels in a recording that is still being written (reads what is complete so far)."""
    from mcap.records import Channel
    from mcap.stream_reader import StreamReader

    topics: set[str] = set()
    try:
        with path.open("rb") as f:
            for rec in StreamReader(f).records:
                if isinstance(rec, Channel):
                    topics.add(rec.topic)
    except Exception:  # noqa: BLE001 - the tail is incomplete while the run goes on
        pass
    return topics


def started(proc: subprocess.Popen, out: Path, watch: ProcessWatch, n_children: int,
            min_bytes: int = 100_000, timeout: float = 90) -> list[psutil.Process]:
    """Wait until a `dat-mesh run` has its children and their records are growing."""
    me = psutil.Process(proc.pid)
    deadline = time.monotonic() + timeout
    kids: list[psutil.Process] = []
    while time.monotonic() < deadline and proc.poll() is None:
        kids = me.children(recursive=True)
        watch.scan()
        segs = list((out / "segments").glob("agent-*.seg"))
        if len(kids) >= n_children and sum(p.stat().st_size for p in segs) > min_bytes:
            return kids  # the agents' rounds are being recorded: the clock has started
        time.sleep(0.1)
    raise AssertionError(f"the run did not get going (children: {len(kids)})")


def assert_unattacked(s: dict) -> None:
    """A run nobody attacked: the evidence names nobody and gives the verdict no reason (a
    judgement that cries wolf on the paper's own drills is not believed when it matters)."""
    assert s["intrusions"] == [], s["intrusions"]
    assert s["verdict_reasons"] == [], s["verdict_reasons"]
