"""Fault campaigns: random fault schedules in the simulated world, invariants after each.

``dat-mesh chaos SCENARIO --schedules N --seed S`` draws N schedules, schedule s from
``random.Random(S + s)``: network noise, per-link loss / duplication / reordering, delay
spikes, partitions that heal, rogue bursts and (where the scenario has no event for that
agent) a leave, crash or freeze with or without a rejoin. The scenario is shortened to a
fraction of a second of run time (its own events scaled into it), and every schedule runs
in :class:`dat_mesh.sim.world.World`. Invariants, per run:

- ``equal``: x of every agent every round equals :func:`dat_mesh.sim.simulator.simulate`'s (given
  the same membership timeline) to 1e-9, with no round missing or computed twice;
- ``no_deadlock``: the run finishes within the virtual-time bound; a stalled round names
  the agents it waits for;
- ``finite``: no non-finite state, ever;
- ``counted``: every message a receiver did not accept is counted under a reason;
- ``verdicts``: the per-phase verdicts equal the simulator's;
- ``supervised``: the supervisor's core (:class:`dat_mesh.engine.supervisor.SupervisorCore`
  and its drills, :mod:`dat_mesh.engine.drills`, which enact the membership events in the
  world as in a networked run) caught nothing (a second session under an agent's token, a
  forged message) and carried out every drill step.

A lock-step schedule also draws how long a killed process's token outlives it (the router's
notice of the closed connection, 1-30 ms): what the rejoin's wait for the old token is for.

A real-time scenario (``run.clock = "real-time"``) keeps its duration (its bound is judged
over its tail) and runs in :class:`dat_mesh.sim.world.RealtimeWorld`: every schedule also
draws each process's clock (a constant offset and a rate error) and its tick jitter (late
wake-ups and rare longer pauses), network faults but no partitions, and the scenario's own
events only. Its network faults heal by the start of the tail window, where the error is
judged (``tail_faults=True``, ``--faults-in-tail``: anywhere in the run, as a stress test).
Invariants (:data:`RT_INVARIANTS`):

- ``converges``: where the simulator's tail error is within the scenario's bound, the
  world's is too (x of every agent against the simulator's targets over the tail window);
- ``tracks``: a schedule whose network faults all ended by the tail window's start has a
  tail error within :data:`RT_FACTOR` times the simulator's (clocks and jitter go on in the
  tail: what real time costs, as against what a fault does while it lasts; one inside the
  window is a different network than the simulator's, and no coupling makes it invisible:
  docs/performance.md, "Real-time chaos campaigns");
- ``ran``: every agent that is to run reaches the horizon;
- ``finite``, ``counted`` and ``supervised``, as above.

A failing schedule is shrunk (greedy delta debugging over its fault list: drop a fault,
keep it dropped while the run still fails) and printed with a one-line replay command.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import random
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dat_mesh.engine import drills as dr
from dat_mesh.engine.lockstep import Knobs, Memo
from dat_mesh.sim import simulator
from dat_mesh.sim.world import Clock, Fault, Jitter, Net, Outcome, RealtimeWorld, World
from dat_mesh.spec import metrics
from dat_mesh.spec.scenario import Scenario, with_overrides

INVARIANTS = ("equal", "no_deadlock", "finite", "counted", "verdicts", "supervised")
#: a deliberately broken rule, what a campaign must catch: an agent's (lock-step engine) or
#: the supervisor's (its drills)
Broken = Knobs | dr.Knobs
RT_INVARIANTS = ("converges", "tracks", "ran", "finite", "counted", "supervised")
#: real time: the factor over the simulator's tail error that ``tracks`` holds a schedule to
#: once its faults have healed (every schedule's ratio is printed too)
RT_FACTOR = 2.0
#: real-time schedules: clock offsets up to this [s] and rate errors up to this (hosts kept
#: by NTP on one network), tick jitter of mean up to RT_JITTER [s], pauses up to RT_PAUSE [s]
#: with probability up to RT_PAUSE_P. (Offsets persist, unlike jitter: one agent's ticks
#: always fall before its neighbour's publish, the other's after, so the coupling is no
#: longer antisymmetric and the average drifts; AD-DAT on Fig. 6 leaves its bound at +-2 ms.)
RT_OFFSET = 0.002
RT_RATE = 5e-5
RT_JITTER = 0.001
RT_PAUSE = 0.03
RT_PAUSE_P = 0.02
#: real time: the network faults of a schedule end this long before the tail window [s]
RT_HEAL = 1.0
TOL = 1e-9
DURATION = 0.2  # run time of a shortened scenario [s] (200 rounds at h = 1 ms)
STALL_S = 5.0  # virtual stall timeout in a campaign [s]
MEMBER_KINDS = ("leave", "crash", "freeze")


@dataclass(frozen=True)
class Schedule:
    """The faults of one run (network faults and membership events), drawn from ``seed``."""

    seed: int
    faults: tuple[Fault, ...]
    members: tuple[dict[str, Any], ...]  # extra scenario events (t, kind, agents, state)
    clocks: tuple[Clock, ...] = ()  # real time: each process's clock (kept when shrinking)
    jitter: Jitter = Jitter()  # real time: how late processes wake for their ticks
    #: lock-step: how long a killed process's token outlives it (the router's notice of the
    #: closed connection) [s]; kept when shrinking
    close: float = Net().kill_delay

    def items(self) -> list[tuple[str, int]]:
        """Every fault as (list, index): what shrinking removes one at a time."""
        return [("f", i) for i in range(len(self.faults))] + \
               [("m", i) for i in range(len(self.members))]

    def keep(self, items: list[tuple[str, int]]) -> Schedule:
        f = tuple(x for i, x in enumerate(self.faults) if ("f", i) in items)
        m = tuple(x for i, x in enumerate(self.members) if ("m", i) in items)
        return Schedule(self.seed, f, m, self.clocks, self.jitter, self.close)

    def describe(self) -> list[str]:
        out = [f"clock of agent {i + 1}: offset {c.offset * 1e3:+.2f} ms, rate {c.rate * 1e6:+.0f} ppm"
               for i, c in enumerate(self.clocks)]
        if self.clocks:
            j = self.jitter
            out.append(f"tick jitter: mean {j.mean * 1e3:.2f} ms, pauses up to "
                       f"{j.pause * 1e3:.0f} ms at {j.pause_p:.1%} of wake-ups")
        out += [_fault_text(f) for f in self.faults]
        if not self.clocks and self.members:
            out.append(f"a killed process's token outlives it by {self.close * 1e3:.1f} ms")
        out += [f"{e['kind']} of agent {e['agents'][0]} at t = {e['t']:.3f} s"
                + (f" ({e['state']})" if e["kind"] == "rejoin" else "") for e in self.members]
        return out


def _fault_text(f: Fault) -> str:
    span = f"[{f.t0:.3f}, {f.t1:.3f}) s"
    if f.kind == "noise":
        return f"noise on every link {span}: loss {f.loss:.0%} dup {f.dup:.0%} reorder {f.reorder:.0%}"
    if f.kind == "link":
        return (f"link {_name(f.a)} -> {_name(f.b)} {span}: loss {f.loss:.0%} dup {f.dup:.0%} "
                f"reorder {f.reorder:.0%}")
    if f.kind == "spike":
        return f"delay spike +{f.amount * 1e3:.1f} ms at {_name(f.a)} {span}"
    if f.kind == "partition":
        return f"partition of {[a + 1 for a in f.group]} {span}"
    return f"rogue burst at agent {f.a + 1}, {f.amount:.0f}/s {span}"


def _name(a: int) -> str:
    return "injector" if a < 0 else f"agent {a + 1}"


# ------------------------------------------------------------------------- drawing
def shorten(sc: Scenario, duration: float = DURATION) -> Scenario:
    """The scenario over ``duration`` seconds, its events scaled into it, every round
    recorded, and a stall timeout in virtual time. A real-time scenario keeps its duration
    and events (its bound is judged over its tail window): every round recorded."""
    if sc.run.clock == "real-time":
        return with_overrides(sc, **{"run.record_every": 1})
    scale = duration / sc.run.duration
    events = [{**e.model_dump(), "t": e.t * scale} for e in sc.events]
    return with_overrides(sc, **{"run.duration": duration, "run.record_every": 1,
                                 "run.stall_timeout": STALL_S, "events": events})


def draw(sc: Scenario, seed: int, members: bool = True, tail_faults: bool = False) -> Schedule:
    """One random schedule for the (shortened) scenario ``sc``: what, where, when, how much
    (``tail_faults``: real time, network faults anywhere in the run, see :func:`draw_rt`)."""
    if sc.run.clock == "real-time":
        return draw_rt(sc, seed, tail_faults)
    rng = random.Random(seed)
    n, T = sc.network.agents, sc.run.duration
    span = T * 1.5  # virtual time roughly follows run time (about 1 ms a round)
    edges = [(a - 1, b - 1) for a, b in sc.network.edges]
    faults: list[Fault] = []
    for _ in range(rng.randrange(0, 6)):
        t0 = rng.uniform(0.0, span)
        t1 = t0 + rng.uniform(0.005, 0.3 * span)
        kind = rng.choice(("noise", "link", "link", "spike", "partition", "rogue"))
        if kind == "noise":
            faults.append(Fault("noise", t0, t1, loss=rng.uniform(0, 0.3), dup=rng.uniform(0, 0.3),
                                reorder=rng.uniform(0, 0.5)))
        elif kind == "link":
            a, b = rng.choice(edges)
            if rng.random() < 0.5:
                a, b = b, a
            if rng.random() < 0.2:
                a, b = -1, rng.randrange(n)  # the injector's control link
            faults.append(Fault("link", t0, t1, a=a, b=b, loss=rng.uniform(0, 0.9),
                                dup=rng.uniform(0, 0.5), reorder=rng.uniform(0, 0.8)))
        elif kind == "spike":
            faults.append(Fault("spike", t0, t1, a=rng.randrange(n), amount=rng.uniform(0.001, 0.05)))
        elif kind == "partition":
            group = tuple(sorted(rng.sample(range(n), rng.randrange(1, n))))
            faults.append(Fault("partition", t0, min(t1, t0 + 0.2), group=group))
        else:
            faults.append(Fault("rogue", t0, t1, a=rng.randrange(n), amount=rng.uniform(100, 3000)))
    drawn = tuple(_draw_members(sc, rng) if members else ())
    return Schedule(seed, tuple(faults), drawn, close=rng.uniform(0.001, 0.03))


def draw_rt(sc: Scenario, seed: int, tail_faults: bool = False) -> Schedule:
    """One random real-time schedule: clocks, jitter and network faults (no partitions, no
    membership beyond the scenario's: the simulator's timeline is the scenario's). The
    faults start and end before the tail window (cut at its start), unless ``tail_faults``:
    then anywhere in the run. A seed draws the same clocks, jitter and kinds of fault either
    way; their times differ."""
    rng = random.Random(seed)
    n, T = sc.network.agents, sc.run.duration
    heal = T if tail_faults else max(0.0, metrics.tail_window(sc)[0] - RT_HEAL)
    clocks = tuple(Clock(rng.uniform(-RT_OFFSET, RT_OFFSET), rng.uniform(-RT_RATE, RT_RATE))
                   for _ in range(n))
    jitter = Jitter(rng.uniform(0.0, RT_JITTER), rng.uniform(0.0, RT_PAUSE_P),
                    rng.uniform(0.0, RT_PAUSE))
    edges = [(a - 1, b - 1) for a, b in sc.network.edges]
    faults: list[Fault] = []
    for _ in range(rng.randrange(0, 6)):
        t0 = rng.uniform(0.0, heal)
        t1 = t0 + rng.uniform(0.05, 0.3 * T)
        if not tail_faults:
            t1 = min(t1, heal)
        kind = rng.choice(("noise", "link", "link", "spike", "rogue"))
        if kind == "noise":
            faults.append(Fault("noise", t0, t1, loss=rng.uniform(0, 0.3), dup=rng.uniform(0, 0.3),
                                reorder=rng.uniform(0, 0.5)))
        elif kind == "link":
            a, b = rng.choice(edges)
            if rng.random() < 0.5:
                a, b = b, a
            faults.append(Fault("link", t0, t1, a=a, b=b, loss=rng.uniform(0, 0.9),
                                dup=rng.uniform(0, 0.5), reorder=rng.uniform(0, 0.8)))
        elif kind == "spike":
            faults.append(Fault("spike", t0, t1, a=rng.randrange(n), amount=rng.uniform(0.001, 0.05)))
        else:
            faults.append(Fault("rogue", t0, t1, a=rng.randrange(n), amount=rng.uniform(100, 3000)))
    return Schedule(seed, tuple(faults), (), clocks, jitter)


def invariants(sc: Scenario) -> tuple[str, ...]:
    """The invariants a campaign on ``sc`` checks (its clock's)."""
    return RT_INVARIANTS if sc.run.clock == "real-time" else INVARIANTS


def _draw_members(sc: Scenario, rng: random.Random) -> list[dict[str, Any]]:
    """At most one membership fault, for an agent the scenario's events leave alone."""
    busy = {a for e in sc.events for a in e.agents}
    free = [a for a in range(1, sc.network.agents + 1) if a not in busy]
    if not free or rng.random() < 0.5:
        return []
    T = sc.run.duration
    a = rng.choice(free)
    t0 = rng.uniform(0.1 * T, 0.6 * T)
    out = [{"t": t0, "kind": rng.choice(MEMBER_KINDS), "agents": [a], "state": "preserved"}]
    if rng.random() < 0.7:
        out.append({"t": rng.uniform(t0 + 0.01 * T, 0.9 * T), "kind": "rejoin", "agents": [a],
                    "state": rng.choice(("preserved", "fresh"))})
    return out


def with_members(sc: Scenario, members: tuple[dict[str, Any], ...]) -> Scenario:
    """The scenario with the schedule's membership events added (a rejoin without its leave
    is dropped: shrinking may remove the leave alone)."""
    events = [e.model_dump() for e in sc.events]
    left = {m["agents"][0] for m in members if m["kind"] in MEMBER_KINDS}
    extra = [m for m in members if m["kind"] != "rejoin" or m["agents"][0] in left]
    return with_overrides(sc, events=events + extra) if extra else sc


# ------------------------------------------------------------------------- one run
@dataclass
class RunResult:
    seed: int
    failed: dict[str, str]  # invariant -> what went wrong
    wall: float
    t_virtual: float
    rounds: int
    drops: dict[str, int] = field(default_factory=dict)
    #: real time: (the world's, the simulator's) tail error
    tails: tuple[float, float] | None = None


_SIM_CACHE: dict[str, simulator.Record] = {}


def _reference(sc: Scenario) -> simulator.Record:
    """The simulator's record of ``sc`` (cached: many schedules share a membership timeline)."""
    key = sc.model_dump_json()
    rec = _SIM_CACHE.get(key)
    if rec is None:
        if len(_SIM_CACHE) > 256:
            _SIM_CACHE.clear()
        rec = _SIM_CACHE[key] = simulator.simulate(sc, record_every=1)
    return rec


def run_one(base: Scenario, sched: Schedule, knobs: Broken | None = None,
            memo: Memo | None = None) -> RunResult:
    """Run ``sched`` on the shortened scenario ``base``; check every invariant. ``memo``:
    the arithmetic already done by earlier schedules of the campaign (see Memo)."""
    if base.run.clock == "real-time":
        return run_one_rt(base, sched)
    sc = with_members(base, sched.members)
    t = time.perf_counter()
    out = World(sc, sched.seed, net=Net(kill_delay=sched.close), faults=sched.faults,
                knobs=knobs if isinstance(knobs, Knobs) else None,
                drills=knobs if isinstance(knobs, dr.Knobs) else None,
                max_time=bound(sc), memo=memo).run()
    wall = time.perf_counter() - t
    rec = _reference(sc)
    return RunResult(sched.seed, check(sc, rec, out), wall, out.t_end, sc.n_rounds,
                     {**out.drops, **{f"net:{k}": v for k, v in out.lost.items()}})


def run_one_rt(sc: Scenario, sched: Schedule) -> RunResult:
    """Run the real-time schedule ``sched`` on ``sc``; check every real-time invariant."""
    t = time.perf_counter()
    out = RealtimeWorld(sc, sched.seed, net=Net(), faults=sched.faults, clocks=sched.clocks,
                        jitter=sched.jitter).run()  # (no broken rule here: lock-step only)
    wall = time.perf_counter() - t
    rec = _reference(sc)
    return RunResult(sched.seed, check_rt(sc, rec, out, sched.faults), wall, out.t_end,
                     sc.n_rounds,
                     {**out.drops, **{f"net:{k}": v for k, v in out.lost.items()}},
                     tails=tail_errors(sc, rec, out))


def tail_errors(sc: Scenario, rec: simulator.Record, out: Outcome) -> tuple[float, float]:
    """(the world's, the simulator's) largest tracking error over the tail window: each
    agent's x against the simulator's target (the centroid of the live references of its
    component) where the simulator has it live."""
    err = np.where(rec.live, np.abs(out.x - rec.target()).max(axis=-1), np.nan)
    world = metrics.judge(sc, rec.t, err, rec.live, rec.components)["tail_max_error"]
    sim = metrics.judge(sc, rec.t, rec.error(), rec.live, rec.components)["tail_max_error"]
    return float(world), float(sim)


def check_rt(sc: Scenario, rec: simulator.Record, out: Outcome,
             faults: tuple[Fault, ...] | None = None) -> dict[str, str]:
    """The real-time invariants that do not hold, each with a line saying why (``tracks``
    only given the schedule's ``faults``)."""
    bad: dict[str, str] = {}
    b = sc.expect.error_bound
    world, sim = tail_errors(sc, rec, out)
    if sim < b and not world < b:
        bad["converges"] = (f"tail error {world:.4g} against the bound {b:g} "
                            f"(the simulator: {sim:.4g})")
    t_tail = metrics.tail_window(sc)[0]
    if faults is not None and all(f.t1 <= t_tail for f in faults) and sim > 0 \
            and not world <= RT_FACTOR * sim:
        bad["tracks"] = (f"tail error {world:.4g}, {world / sim:.2f}x the simulator's {sim:.4g} "
                         f"(at most {RT_FACTOR:g}x once the faults have healed)")
    if not out.done:
        behind = [f"agent {i + 1}" for i in range(sc.network.agents)
                  if rec.running[-1, i] and np.isnan(out.x[-1, i, 0])]
        bad["ran"] = f"not every agent reached the horizon ({', '.join(behind) or 'a failure'})"
    if out.nonfinite or out.failed:
        bad["finite"] = out.failed[0] if out.failed else f"{out.nonfinite} non-finite rows"
    if out.uncounted:
        bad["counted"] = f"{out.uncounted} messages neither accepted nor counted"
    if out.supervisor:
        bad["supervised"] = out.supervisor[0]
    return bad


def bound(sc: Scenario) -> float:
    """The virtual time a run must finish in: the stall timeout plus 20 ms a round."""
    return sc.run.stall_timeout + 1.0 + 0.02 * sc.n_rounds


def check(sc: Scenario, rec: simulator.Record, out: Outcome) -> dict[str, str]:
    """The invariants that do not hold, each with a line saying why."""
    bad: dict[str, str] = {}
    run = rec.running
    got = ~np.isnan(out.x[..., 0])
    missing = run & ~got
    extra = got & ~run
    diff = np.abs(np.where(run[..., None] & got[..., None], out.x - rec.x, 0.0)).max(initial=0.0)
    if missing.any() or extra.any() or out.duplicates or not diff <= TOL:
        k, i = np.argwhere(missing | extra)[0] if (missing.any() or extra.any()) else (-1, -1)
        bad["equal"] = (f"max |x - x_sim| = {diff:.3g}, {int(missing.sum())} rounds missing, "
                        f"{int(extra.sum())} extra, {out.duplicates} twice"
                        + (f" (first: agent {i + 1} round {k})" if k >= 0 else ""))
    if out.stalled or out.livelock or not out.done:
        bad["no_deadlock"] = out.stalled[0] if out.stalled else out.livelock or (
            f"not finished at t = {out.t_end:.3f} s (virtual)")
    if out.nonfinite or out.failed:
        bad["finite"] = out.failed[0] if out.failed else f"{out.nonfinite} non-finite rows"
    if out.uncounted:
        bad["counted"] = f"{out.uncounted} messages neither accepted nor counted"
    if out.supervisor:
        bad["supervised"] = out.supervisor[0]
    if "equal" not in bad:
        v_sim, v_world = _verdicts(sc, rec), _verdicts(sc, dataclasses.replace(rec, x=out.x))
        if v_sim != v_world:
            bad["verdicts"] = f"phases {v_world} against the simulator's {v_sim}"
    return bad


def _verdicts(sc: Scenario, rec: simulator.Record) -> list[str]:
    j = metrics.judge(sc, rec.t, rec.error(), rec.live, rec.components)
    return [ph["verdict"] for ph in j["phases"]]


# ------------------------------------------------------------------------- shrinking
def shrink(base: Scenario, sched: Schedule, knobs: Broken | None = None,
           memo: Memo | None = None) -> Schedule:
    """The fewest faults that still fail (greedy: drop one, keep it dropped if still failing)."""
    items = sched.items()
    changed = True
    while changed:
        changed = False
        for it in list(items):
            trial = [x for x in items if x != it]
            if run_one(base, sched.keep(trial), knobs, memo).failed:
                items = trial
                changed = True
    return sched.keep(items)


def keep_arg(sched: Schedule, small: Schedule) -> str:
    """The ``--keep`` argument that selects ``small``'s faults out of ``sched``."""
    idx = [f"f{i}" for i, f in enumerate(sched.faults) if f in small.faults]
    idx += [f"m{i}" for i, m in enumerate(sched.members) if m in small.members]
    return ",".join(idx) or "none"


def parse_keep(sched: Schedule, arg: str | None) -> Schedule:
    if arg is None:
        return sched
    items = [] if arg == "none" else [(s[0], int(s[1:])) for s in arg.split(",") if s]
    return sched.keep(items)


# ------------------------------------------------------------------------- explaining
def explain_rt(base: Scenario, sched: Schedule, ratio: float | None = None) -> dict[str, Any]:
    """Real time: what takes a schedule's tail error past :data:`RT_FACTOR` times the
    simulator's. Its ratio with all its faults (``ratio``: as its campaign found it), with
    its clocks and jitter alone (every schedule has them), and with each network fault alone
    beside them; ``culprit`` is the fault whose ratio alone is the largest, if that is past
    the factor ("clocks and jitter" if they alone are, "a combination" if no fault alone
    is). ``in_tail``: whether that fault overlaps the tail window (for a combination: any of
    its faults; None for the clocks and jitter, which run throughout)."""

    def ratio_of(s: Schedule) -> float:
        tails = run_one_rt(base, s).tails
        assert tails is not None  # (a real-time run's)
        w, m = tails
        return w / m if m > 0 else math.nan

    t0, t1 = metrics.tail_window(base)
    alone = [(f, ratio_of(sched.keep([("f", i)]))) for i, f in enumerate(sched.faults)]
    quiet = ratio_of(sched.keep([]))
    worst = max(alone, key=lambda fr: fr[1], default=None)
    if quiet > RT_FACTOR:
        culprit, kind, in_tail = "clocks and jitter", "clocks and jitter", None
    elif worst is not None and worst[1] > RT_FACTOR:
        f = worst[0]
        culprit, kind, in_tail = _fault_text(f), _KIND_NAMES[f.kind], f.t0 < t1 and f.t1 > t0
    else:
        culprit, kind = "a combination", "a combination"
        in_tail = any(f.t0 < t1 and f.t1 > t0 for f in sched.faults)
    return {"seed": sched.seed, "ratio": ratio_of(sched) if ratio is None else ratio,
            "clocks_and_jitter": quiet,
            "alone": [(_fault_text(f), r) for f, r in alone], "culprit": culprit,
            "kind": kind, "in_tail": in_tail}


_KIND_NAMES = {"noise": "noise on every link", "link": "a lossy link", "spike": "a delay spike",
               "rogue": "a rogue burst", "partition": "a partition"}


# ------------------------------------------------------------------------- campaigns
@dataclass
class Campaign:
    scenario: str
    schedules: int = 0
    passed: dict[str, int] = field(default_factory=lambda: dict.fromkeys(INVARIANTS, 0))
    failed: dict[str, int] = field(default_factory=lambda: dict.fromkeys(INVARIANTS, 0))
    failures: list[dict[str, Any]] = field(default_factory=list)
    wall: float = 0.0
    slowest: tuple[float, int] = (0.0, -1)  # (wall s, seed)
    virtual: float = 0.0
    #: real time: (the world's tail error over the simulator's, seed) of every schedule
    ratios: list[tuple[float, int]] = field(default_factory=list)

    def tail_ratio(self) -> dict[str, Any] | None:
        """Real time: how far the world's tail error is from the simulator's, over the
        schedules (the median, the 90th percentile, the worst and its seed, and how many were
        within :data:`RT_FACTOR` of it); None for a lock-step campaign."""
        if not self.ratios:
            return None
        rs = sorted(self.ratios)
        q = np.array([r for r, _ in rs])
        return {"median": float(np.median(q)), "p90": float(np.quantile(q, 0.9)),
                "max": rs[-1][0], "worst_seed": rs[-1][1], "factor": RT_FACTOR,
                "within": int(np.count_nonzero(q <= RT_FACTOR)), "of": len(rs)}

    @property
    def ok(self) -> bool:
        return not self.failures

    def to_dict(self) -> dict[str, Any]:
        return {"scenario": self.scenario, "schedules": self.schedules, "passed": self.passed,
                "failed": self.failed, "failures": self.failures, "wall_seconds": self.wall,
                "schedules_per_second": self.schedules / self.wall if self.wall else None,
                "slowest": {"wall_seconds": self.slowest[0], "seed": self.slowest[1]},
                "virtual_seconds": self.virtual, "tail_ratio": self.tail_ratio(), "ok": self.ok}


def campaign(base: Scenario, path: str, n: int, seed: int, *, knobs: Broken | None = None,
             progress=None, max_failures: int = 3, cli_extra: str = "",
             jobs: int = 1, tail_faults: bool = False) -> Campaign:
    """Run ``n`` schedules (seeds seed .. seed + n - 1); shrink up to ``max_failures``.

    ``jobs`` > 1 runs the schedules in that many worker processes (each schedule is a pure
    function of its seed, so the result is the same; only the wall time differs).
    ``tail_faults``: real time, faults drawn anywhere in the run (:func:`draw_rt`)."""
    logging.getLogger("dat_mesh").setLevel(logging.ERROR)  # drops are counted, not logged
    if n > CHUNK and jobs <= 1:
        _compiled_kernels()
    invs = invariants(base)
    c = Campaign(path, passed=dict.fromkeys(invs, 0), failed=dict.fromkeys(invs, 0))
    memo = Memo(base)
    t0 = time.perf_counter()
    for s, r in _results(base, range(seed, seed + n), knobs, memo, jobs, tail_faults):
        c.schedules += 1
        c.virtual += r.t_virtual
        c.slowest = max(c.slowest, (r.wall, s))
        if r.tails is not None and r.tails[1] > 0:
            c.ratios.append((r.tails[0] / r.tails[1], s))
        for inv in invs:
            if inv in r.failed:
                c.failed[inv] += 1
            else:
                c.passed[inv] += 1
        if r.failed and len(c.failures) < max_failures:
            sched = draw(base, s, tail_faults=tail_faults)
            small = shrink(base, sched, knobs, memo)
            again = run_one(base, small, knobs, memo).failed or r.failed
            c.failures.append({
                "seed": s, "invariants": again, "faults": small.describe(),
                "replay": f"dat-mesh chaos {path} --replay {s} --keep {keep_arg(sched, small)}"
                          f"{cli_extra}"})
        if progress is not None:
            progress(c.schedules, n, info=f"{len(c.failures)} failing")
    c.wall = time.perf_counter() - t0
    return c


CHUNK = 10  # schedules a worker runs per task


def _compiled_kernels() -> None:
    """A campaign makes a reference per membership timeline: load the compiled kernels once
    (about 0.8 s), which then serve every reference (kernels.for_size), rather than step
    each with the plain ones."""
    from dat_mesh.model import kernels

    kernels.compiled()


def _results(base: Scenario, seeds: range, knobs: Broken | None, memo: Memo,
             jobs: int, tail_faults: bool = False) -> Iterator[tuple[int, RunResult]]:
    """(seed, result) in seed order, computed here or by ``jobs`` worker processes."""
    if jobs <= 1:
        for s in seeds:
            yield s, run_one(base, draw(base, s, tail_faults=tail_faults), knobs, memo)
        return
    import concurrent.futures as cf
    import multiprocessing as mp

    chunks = [seeds[i:i + CHUNK] for i in range(0, len(seeds), CHUNK)]
    # spawn: a fresh interpreter per worker, nothing inherited from the caller's threads
    with cf.ProcessPoolExecutor(jobs, mp.get_context("spawn")) as ex:
        futs = [ex.submit(_run_chunk, base, list(ch), knobs, tail_faults) for ch in chunks]
        for fut in futs:
            yield from fut.result()


_WORKER_MEMO: dict[str, Memo] = {}


def _run_chunk(base: Scenario, seeds: list[int], knobs: Broken | None,
               tail_faults: bool = False) -> list[tuple[int, RunResult]]:
    """A worker's share: its own memo, kept across the chunks it is given."""
    logging.getLogger("dat_mesh").setLevel(logging.ERROR)
    _compiled_kernels()
    memo = _WORKER_MEMO.get(base.name)
    if memo is None or not memo.fits(base):
        memo = _WORKER_MEMO[base.name] = Memo(base)
    return [(s, run_one(base, draw(base, s, tail_faults=tail_faults), knobs, memo))
            for s in seeds]


def replay(base: Scenario, seed: int, keep: str | None, knobs: Broken | None = None,
           tail_faults: bool = False) -> RunResult:
    """Run exactly the schedule of ``seed`` (with only the faults ``keep`` names)."""
    logging.getLogger("dat_mesh").setLevel(logging.ERROR)
    return run_one(base, parse_keep(draw(base, seed, tail_faults=tail_faults), keep), knobs)


def rate(c: Campaign) -> float:
    return c.schedules / c.wall if c.wall > 0 else math.nan
