"""The lock-step cores in the simulated world: equal to the simulator, under faults too,
and the fault campaigns that check it (fast and exact: no processes, no real clock)."""

from __future__ import annotations

import math
import shlex

import numpy as np
import pytest

from dat_mesh.cli.main import main
from dat_mesh.engine.lockstep import Knobs, Publish
from dat_mesh.sim import chaos, simulator
from dat_mesh.sim.world import Clock, Fault, Jitter, Net, RealtimeWorld, Stalls, World
from dat_mesh.spec import metrics
from tests.conftest import scenario

NOISY = Net(loss=0.2, dup=0.2, reorder=0.2)


def _equal(sc, out) -> float:
    """max |x - x_sim| over every running (round, agent); every such row must be there."""
    rec = simulator.simulate(sc, record_every=1)
    assert out.done and not out.stalled and not out.failed
    assert not np.isnan(out.x[rec.running]).any(), "a round was not computed"
    assert np.isnan(out.x[~rec.running]).all(), "a round was computed by a stopped agent"
    return float(np.abs(out.x - rec.x)[rec.running].max())


@pytest.mark.parametrize("name", ["fig4_ad_dat", "fig8_aa_dat"])
@pytest.mark.parametrize("net", [Net(), NOISY], ids=["clean", "loss-dup-reorder-20pc"])
def test_world_lockstep_equals_simulator(name, net):
    sc = scenario(name, **{"run.duration": 1.0, "run.record_every": 1})
    out = World(sc, 7, net=net).run()
    assert _equal(sc, out) <= 1e-9
    if net is NOISY:
        assert out.lost["loss"] > 0 and out.drops.get("duplicate", 0) > 0
    assert out.uncounted == 0


@pytest.mark.parametrize("name", ["fig6_leave_rejoin", "two_crash_drill", "freeze_drill",
                                  "partition_drill"])
def test_world_membership_drills_equal_simulator(name):
    """The scenario's own events, scaled into 0.3 s, with 10 % noise on every link."""
    sc = chaos.shorten(scenario(name), 0.3)
    out = World(sc, 3, net=Net(loss=0.1, dup=0.1, reorder=0.1)).run()
    assert _equal(sc, out) <= 1e-9


def test_world_rogue_is_stopped_and_counted():
    sc = scenario("fig4_ad_dat", **{"run.duration": 0.3, "run.record_every": 1})
    faults = tuple(Fault("rogue", 0.02, 1.0, a=a, amount=2000.0) for a in range(6))
    out = World(sc, 11, faults=faults).run()
    assert _equal(sc, out) <= 1e-9
    assert out.uncounted == 0
    for reason in ("window", "jump", "dimension", "non_finite", "duplicate"):
        assert out.drops.get(reason, 0) > 0, (reason, out.drops)


def test_world_is_deterministic_for_a_seed():
    sc = scenario("fig4_ad_dat", **{"run.duration": 0.1, "run.record_every": 1})
    a, b = World(sc, 5, net=NOISY).run(), World(sc, 5, net=NOISY).run()
    assert (a.t_end, a.events, a.drops, a.lost) == (b.t_end, b.events, b.drops, b.lost)


def test_chaos_fig4_passes(capsys):
    assert main(["chaos", "scenarios/fig4_ad_dat.toml", "--schedules", "6", "--seed", "40"]) == 0
    assert "schedules/s" in capsys.readouterr().out


def test_chaos_catches_a_core_without_resends_and_replays_it(capsys):
    """Re-sends disabled: a lost estimate stalls its round. The campaign fails, prints a
    replay command with the shrunk faults, and the replay fails the same way."""
    argv = ["chaos", "fig4_ad_dat", "--schedules", "4", "--disable", "resend"]
    assert main(argv) == 1
    out = capsys.readouterr().out
    replay = next(line.split("replay: ", 1)[1] for line in out.splitlines() if "replay: " in line)
    assert replay.startswith("dat-mesh chaos fig4_ad_dat --replay ")  # as it was given
    assert main(shlex.split(replay)[1:]) == 1
    again = capsys.readouterr().out
    assert "FAIL no_deadlock" in again and "stalled" in again
    seed = int(shlex.split(replay)[4])
    base = chaos.shorten(scenario("fig4_ad_dat"))
    keep = shlex.split(replay)[6]
    r = chaos.replay(base, seed, keep, Knobs(resend=False))
    assert "no_deadlock" in r.failed
    assert not chaos.replay(base, seed, keep).failed  # the same faults, the real core: fine


# ------------------------------------------------------------------------- regressions
def test_replay_459_of_fig6_leave_rejoin_passes():
    """The schedule that livelocked: a partition of [5, 6] across agent 6's leave left 4 and
    5 each without the other's round 40; their answers to each other's previous round echoed
    and multiplied. Now every answer is rate-limited and the run finishes."""
    base = chaos.shorten(scenario("fig6_leave_rejoin"))
    r = chaos.replay(base, 459, None)
    assert not r.failed, r.failed


def test_unlimited_answers_livelock_on_schedule_459():
    """The same schedule with the rate limit switched off livelocks when every answer also
    carries the next round (as every answer once did; now only a leaver's does, which alone
    stopped the echo in 300 schedules: the limit stays as the defence that holds even then).
    If the world changes and this one fails, find another seed with ``dat-mesh chaos
    scenarios/fig6_leave_rejoin.toml --disable answer-limit``."""
    base = chaos.shorten(scenario("fig6_leave_rejoin"))
    sched = chaos.draw(base, 459)
    sc = chaos.with_members(base, sched.members)
    w = World(sc, 459, faults=sched.faults, knobs=Knobs(answer_limit=False, answer_next_all=True),
              max_time=chaos.bound(sc))
    w.max_events = 20_000  # a clean run of this schedule takes about 7,000
    out = w.run()
    assert out.livelock, (out.done, out.events)


class _PublishTimes(World):
    """A world that notes when each agent first publishes each round."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.sent: dict[tuple[int, int], float] = {}

    def _act(self, nd, act):
        if isinstance(act, Publish):
            self.sent.setdefault((nd.core.agent, act.k), self.now)
        super()._act(nd, act)


@pytest.mark.parametrize("answer_next", [True, False])
def test_a_leaver_whose_neighbour_ran_ahead_still_leaves(answer_next):
    """Agent 6 leaves at round 40. Its neighbour 5 no longer waits for it from round 40 on;
    the link 5 -> 6 loses everything from the moment 5 publishes round 40 for 30 ms, in
    which 5 runs ~30 rounds ahead. Agent 6 then sees only rounds beyond its window, and its
    re-sends of round 39 were answered with round 39 alone: it never left, its rejoin never
    came and agent 5 stalled at the rejoin round. Answering with rounds 39 and 40 fixes it."""
    sc = chaos.shorten(scenario("fig6_leave_rejoin"))
    clean = _PublishTimes(sc, 1)
    assert clean.run().done
    t0 = clean.sent[(5, 40)]
    cut = (Fault("link", t0, t0 + 0.03, a=4, b=5, loss=1.0),)
    out = World(sc, 1, faults=cut, knobs=Knobs(answer_next=answer_next),
                max_time=chaos.bound(sc)).run()
    if answer_next:
        assert _equal(sc, out) <= 1e-9
    else:
        assert not out.done
        assert any("waiting for agents [6]" in s for s in out.stalled), out.stalled


def test_late_copies_of_a_leaver_do_not_block_its_rejoin():
    """Schedule 368 of fig6_leave_rejoin, shrunk: a delay spike at agent 4 across agent 6's
    leave kept 6's last estimates in flight past its token's vanishing. Accepted after the
    guard forgot 6, they made 6's rejoined incarnation a jump and round 100 stalled. The
    core now refuses an incarnation the schedule has replaced once its token vanished."""
    base = chaos.shorten(scenario("fig6_leave_rejoin"))
    r = chaos.replay(base, 368, "f1")
    assert not r.failed, r.failed
    assert "jump" not in r.drops, r.drops


def test_chaos_in_worker_processes_gives_the_same_campaign():
    base = chaos.shorten(scenario("fig4_ad_dat"), 0.05)
    one = chaos.campaign(base, "fig4", 4, 10)
    two = chaos.campaign(base, "fig4", 4, 10, jobs=2)
    assert one.passed == two.passed and one.failures == two.failures
    assert one.virtual == two.virtual


# ------------------------------------------------------------------------- real time
SKEWED = tuple(Clock(0.004 * (i - 2.5), 1e-4 * (i - 2.5)) for i in range(6))  # +-10 ms, +-250 ppm
JITTERY = Jitter(mean=0.0005, pause_p=0.01, pause=0.02)


def _tail(sc, out) -> tuple[float, float]:
    return chaos.tail_errors(sc, simulator.simulate(sc, record_every=1), out)


def test_realtime_world_with_skew_and_jitter_converges_within_the_bound():
    sc = scenario("rt_dat_six")
    w = RealtimeWorld(sc, 3, net=Net(loss=0.05), clocks=SKEWED, jitter=JITTERY)
    out = w.run()
    world, sim = _tail(sc, out)
    assert sim < sc.expect.error_bound and world < sc.expect.error_bound, (world, sim)
    assert out.done and not out.failed and out.nonfinite == 0 and out.uncounted == 0
    assert out.duplicates == 0 and not np.isnan(out.x).any()  # every tick of every agent
    assert w.catchup_steps > 0 and max(w.late) > 0.005  # the pauses were felt and caught up
    assert out.lost["loss"] > 0


@pytest.mark.parametrize("name", ["rt_dat_six", "fig6_crash_rt"])
def test_realtime_ticks_whose_inputs_all_arrived_equal_the_simulator_bitwise(name):
    """The receive deadline: every tick waits (up to half a tick) for its neighbours'
    samples of its round and, at the start, for the injector's first window; with every
    input on time (latencies under a millisecond, clock offsets of up to 1.5 ms at h = 5 ms)
    each tick computes exactly the simulator's step: the run has its bits."""
    sc = scenario(name, **{"run.duration": 2.0, "events": [], "expect.tail": [1.5, 2.0]})
    rec = simulator.simulate(sc, record_every=1)
    for clocks in ((), tuple(Clock(0.0006 * (i - 2.5)) for i in range(6))):
        out = RealtimeWorld(sc, 0, clocks=clocks).run()
        assert out.done and not np.isnan(out.x).any()
        assert np.array_equal(out.x, rec.x)


def test_realtime_world_whole_machine_stalls_hold_every_process_at_once():
    """Stalls of 20-45 ms hold every process (timers and deliveries happen at their end):
    every agent is late at the same instants and catches up. Coupling each neighbour round
    once at its own round's values, waiting for the neighbours' rounds in the catch-up, stays
    near the simulator; the newest samples (``run.compensate = false``) do not."""
    err = {}
    for comp in (True, False):
        sc = scenario("rt_dat_six", **{"run.compensate": comp})
        w = RealtimeWorld(sc, 1, clocks=tuple(Clock(0.0008 * (i - 2.5)) for i in range(6)),
                          jitter=JITTERY, stalls=Stalls(0.5))
        out = w.run()
        assert out.done and not out.failed and out.nonfinite == 0 and out.uncounted == 0
        assert len(w.stalls) > 10 and all(0.02 <= b - a <= 0.045 for a, b in w.stalls)
        assert max(w.late) > 0.02 and w.catchup_steps > 0
        err[comp], sim = _tail(sc, out)
    assert err[True] < 1.5 * sim < err[False], (err, sim)


def test_realtime_world_processes_whose_ticks_cost_most_of_a_step():
    """Each step costs a process 0.6 h of its time (it sends and reads nothing meanwhile),
    with stalls of the whole machine: neighbours' rounds come several ticks late and in
    bursts. A tick couples a late neighbour provisionally from its newest sample and makes
    the term exact when the round comes (at most DEBT_MAX a tick); the catch-up waits for
    the neighbours only while it gains: closer to the simulator than the newest samples
    (measured over seeds 0-3: 0.17-0.26 against 0.28-0.39; pairing without provisional
    terms had given 2.2, the earlier compensation 0.98)."""
    err = {}
    for comp in (True, False):
        sc = scenario("rt_dat_six", **{"run.compensate": comp})
        w = RealtimeWorld(sc, 1, clocks=tuple(Clock(0.0008 * (i - 2.5)) for i in range(6)),
                          jitter=Jitter(0.0005, 0.01, 0.02, step_cost=0.6 * sc.run.dt),
                          stalls=Stalls(0.5))
        out = w.run()
        assert out.done and not out.failed and out.nonfinite == 0 and out.uncounted == 0
        err[comp], sim = _tail(sc, out)
    assert err[True] < 2.0 * sim < err[False] + sim, (err, sim)
    assert err[True] < err[False]


def test_realtime_world_clocks_are_the_processes_own():
    """A clock running fast reaches the horizon earlier in virtual time; one set ahead
    ticks earlier: each process's ticks follow its clock, not the world's."""
    sc = scenario("rt_dat_six", **{"run.duration": 1.0})
    fast = (Clock(0.0, 0.01), *[Clock()] * 5)  # 1 % fast
    w = RealtimeWorld(sc, 1, clocks=fast)
    done: dict[int, float] = {}
    orig = w._act

    def spy(nd, act, now):
        if type(act).__name__ == "Done":
            done[nd.core.i] = w.now
        orig(nd, act, now)

    w._act = spy  # type: ignore[method-assign]
    assert w.run().done
    assert done[0] < min(done[i] for i in range(1, 6)) - 0.005  # ~10 ms early over 1 s


def test_realtime_world_stale_estimates_break_convergence_and_the_check_says_so():
    """Every link slower than the age limit: no estimate is ever young enough, no agent
    couples, and the convergence invariant fails naming the tail error."""
    sc = scenario("rt_dat_six")
    slow = Net(lat_lo=2 * sc.run.age_limit, lat_hi=2 * sc.run.age_limit)
    out = RealtimeWorld(sc, 0, net=slow).run()
    bad = chaos.check_rt(sc, simulator.simulate(sc, record_every=1), out)
    assert "converges" in bad and "tail error" in bad["converges"]
    assert set(bad) == {"converges"}


@pytest.mark.parametrize("name", ["fig6_crash_rt", "fig6_leave_rt", "freeze_drill"])
def test_realtime_world_membership_drills(name):
    """The supervisor's real-time enactment: a crash, a leave command, a freeze, each with
    its rejoin at the tick due then; jittery processes on one host's clock (the drills'
    setting), skewed clocks for the DAT drill; within the bound."""
    sc = scenario(name)
    clocks = SKEWED if sc.law.kind == "dat" else ()
    out = RealtimeWorld(sc, 2, net=Net(loss=0.02), clocks=clocks, jitter=JITTERY).run()
    world, sim = _tail(sc, out)
    assert sim < sc.expect.error_bound and world < sc.expect.error_bound, (world, sim)
    assert out.done and out.uncounted == 0 and out.nonfinite == 0
    ev = {e.kind: e for e in sc.events}
    left = next(e for e in sc.events if e.kind in ("crash", "leave", "freeze"))
    a, h = left.agents[0] - 1, sc.run.dt
    gap = out.x[int((left.t + 0.1) / h):int((ev["rejoin"].t - 0.1) / h), a, 0]
    assert np.isnan(gap).all()  # nothing computed while away
    assert not np.isnan(out.x[int((ev["rejoin"].t + 0.1) / h):, a, 0]).any()  # back to the end


def test_realtime_world_agents_take_a_duplicated_command_once():
    """Every message from the supervisor to agent 6 duplicated on the way: the leave command
    reaches it twice and its gate (the processes' own) takes it once; the drill runs as
    without the copy."""
    from dat_mesh.sim.world import SUP

    sc = scenario("fig6_leave_rt")
    six = Fault("link", 0.0, math.inf, a=SUP, b=5, dup=1.0)
    out = RealtimeWorld(sc, 3, faults=(six,)).run()
    assert out.done and out.nonfinite == 0
    assert out.drops.get("duplicate", 0) == 1, out.drops  # the copy, and nothing else
    world, sim = _tail(sc, out)
    assert world < sc.expect.error_bound, (world, sim)


@pytest.mark.parametrize("compensate", [False, True], ids=["newest", "paired"])
def test_realtime_world_persistent_skew_and_rounds_coupled_by_their_round(compensate):
    """Clock offsets of +-2 ms (h = 5 ms): an agent's tick always falls before or always
    after its neighbour's publish. Taking each neighbour's newest estimate, one end of an
    edge couples the other's previous round, the other end the next one: the coupling is no
    longer antisymmetric, the average drifts and AD-DAT on Fig. 6 leaves its bound (a finding
    of the campaign). Coupling each neighbour's sample by its round (``run.compensate``, the
    default) keeps the pairing of the simulator: within the bound, as on one shared clock.

    12 s of the scenario's 22, against a bound of 0.5: the drift grows with time (newest
    samples: tail error 0.66 after 12 s, 1.20 after 22; paired: 0.112 and 0.113; the
    simulator 0.111)."""
    sc = scenario("fig6_crash_rt", events=[], **{"run.compensate": compensate,
                                                   "run.duration": 12.0, "expect.tail": [9.0, 12.0],
                                                   "expect.error_bound": 0.5})
    rec = simulator.simulate(sc, record_every=1)
    shared = RealtimeWorld(sc, 2).run()
    skewed = RealtimeWorld(sc, 2, clocks=tuple(Clock(0.0008 * (i - 2.5)) for i in range(6))).run()
    assert chaos.check_rt(sc, rec, shared, faults=()) == {}
    bad = chaos.check_rt(sc, rec, skewed, faults=())
    assert set(bad) == (set() if compensate else {"converges", "tracks"}), bad
    if compensate:
        world, sim = chaos.tail_errors(sc, rec, skewed)
        assert world < 1.5 * sim, (world, sim)  # 0.112 against the simulator's 0.112 (0.66 off)
    else:
        world, sim = chaos.tail_errors(sc, rec, skewed)
        assert f"{world / sim:.2f}x the simulator's" in bad["tracks"], bad
        # a fault inside the tail window: the run is not held to the factor (only to the bound)
        late = (Fault("link", 9.5, 10.0, a=0, b=1, loss=0.5),)
        assert set(chaos.check_rt(sc, rec, skewed, faults=late)) == {"converges"}


def test_realtime_world_compensation_brings_the_tail_error_closer_to_the_simulator():
    """rt_dat_six under a campaign's clocks (+-2 ms, +-50 ppm) and jitter (pauses of up to
    19 ms): coupling the neighbours' samples by their rounds brings the tail error closer to
    the simulator's than the newest samples, and everything stays finite."""
    base = scenario("rt_dat_six")
    sched = chaos.draw_rt(base, 0)
    rec = simulator.simulate(base, record_every=1)
    err = {}
    for comp in (False, True):
        sc = scenario("rt_dat_six", **{"run.compensate": comp})
        out = RealtimeWorld(sc, 0, clocks=sched.clocks, jitter=sched.jitter).run()
        assert out.done and not out.failed and out.nonfinite == 0 and out.uncounted == 0
        err[comp] = chaos.tail_errors(sc, rec, out)[0]
    sim = chaos.tail_errors(base, rec, RealtimeWorld(base, 0).run())[1]
    assert err[True] < base.expect.error_bound
    assert err[True] - sim < 0.6 * (err[False] - sim), (err, sim)  # 0.22, 0.61; sim 0.125


def test_realtime_world_first_order_compensation_keeps_convergence():
    """With the first-order fill on (``run.comp_ticks`` = 2: xdot on the wire, lost rounds
    filled from the nearest sample moved by it, capped), under skewed clocks, jitter and
    losses: within the bound, nothing non-finite, and filled rounds were coupled."""
    sc = scenario("rt_dat_six", **{"run.comp_ticks": 2})
    w = RealtimeWorld(sc, 3, net=Net(loss=0.05), clocks=SKEWED, jitter=JITTERY)
    out = w.run()
    world, sim = _tail(sc, out)
    assert world < sc.expect.error_bound, (world, sim)
    assert out.done and not out.failed and out.nonfinite == 0 and out.uncounted == 0
    assert sum(nd.core.comp["filled"] for nd in w._all_nodes) > 0
    assert "derivative" not in out.drops


def test_realtime_world_partition_cuts_and_heals():
    sc = scenario("partition_drill", **{"run.clock": "real-time", "run.dt": 0.005,
                                        "expect.error_bound": 0.5})
    out = RealtimeWorld(sc, 4, clocks=SKEWED, jitter=JITTERY).run()
    world, sim = _tail(sc, out)
    assert world < sc.expect.error_bound, (world, sim)
    assert out.lost.get("partitioned", 0) > 0 and out.uncounted == 0
    assert not np.isnan(out.x).any()  # a partitioned agent integrates alone


def test_realtime_world_rogue_is_stopped_and_counted():
    sc = scenario("rt_dat_six", **{"run.duration": 2.0, "expect.tail": [1.5, 2.0]})
    faults = (Fault("rogue", 0.5, 1.5, a=3, amount=2000.0),)
    out = RealtimeWorld(sc, 5, faults=faults).run()
    assert out.uncounted == 0 and out.nonfinite == 0 and out.done
    assert sum(out.drops.values()) > 500


def test_realtime_world_is_deterministic_for_a_seed():
    sc = scenario("rt_dat_six", **{"run.duration": 1.0})
    a, b = (RealtimeWorld(sc, 9, net=NOISY, clocks=SKEWED, jitter=JITTERY).run() for _ in range(2))
    assert (a.t_end, a.events, a.drops, a.lost) == (b.t_end, b.events, b.drops, b.lost)
    assert np.array_equal(a.x, b.x, equal_nan=True)


def test_realtime_world_refuses_a_lockstep_scenario():
    with pytest.raises(ValueError, match="real-time"):
        RealtimeWorld(scenario("fig4_ad_dat"), 0)


def test_chaos_realtime_passes_and_replays(capsys):
    assert main(["chaos", "scenarios/rt_dat_six.toml", "--schedules", "3", "--seed", "11"]) == 0
    out = capsys.readouterr().out
    assert "converges" in out and "schedules/s" in out
    assert main(["chaos", "scenarios/rt_dat_six.toml", "--replay", "12"]) == 0
    again = capsys.readouterr().out
    assert "clock of agent 1: offset" in again and "tick jitter" in again and "pass" in again


def test_chaos_realtime_reports_the_tail_error_over_the_simulators(capsys):
    """A real-time campaign says how far each schedule's tail error is from the simulator's
    (the issue's goal is every schedule within 2x): the figures are the schedules' own, the
    worst seed's replay prints the same ratio, and a lock-step campaign has none."""
    sc = scenario("rt_dat_six")
    c = chaos.campaign(sc, "rt", 3, 11)
    tr = c.tail_ratio()
    assert tr is not None and tr["of"] == 3 and tr["factor"] == chaos.RT_FACTOR
    ratios = {s: r for r, s in c.ratios}
    assert sorted(ratios) == [11, 12, 13] and tr["max"] == max(ratios.values())
    assert tr["within"] == sum(r <= chaos.RT_FACTOR for r in ratios.values())
    worst = chaos.replay(sc, tr["worst_seed"], None)
    assert worst.tails is not None
    assert worst.tails[0] / worst.tails[1] == pytest.approx(tr["max"], rel=1e-12)
    assert worst.tails[1] == pytest.approx(0.1247, abs=5e-4)  # the simulator's, h = 5 ms
    assert main(["chaos", "scenarios/rt_dat_six.toml", "--replay", str(tr["worst_seed"])]) in (0, 1)
    assert f"{tr['max']:.2f}x" in capsys.readouterr().out
    assert chaos.campaign(chaos.shorten(scenario("fig4_ad_dat")), "fig4", 2, 0).tail_ratio() is None


def test_realtime_schedules_heal_before_the_tail_unless_asked_otherwise(capsys):
    """A real-time schedule's network faults end RT_HEAL before the tail window, where the
    error is judged and ``tracks`` holds it to 2x the simulator's; ``tail_faults`` draws
    them anywhere, with the same clocks, jitter and kinds of fault per seed."""
    base = chaos.shorten(scenario("rt_dat_six"))
    t_tail = metrics.tail_window(base)[0]
    healed = [chaos.draw(base, s) for s in range(60)]
    anywhere = [chaos.draw(base, s, tail_faults=True) for s in range(60)]
    assert all(f.t1 <= t_tail - chaos.RT_HEAL for h in healed for f in h.faults)
    assert sum(any(f.t1 > t_tail for f in a.faults) for a in anywhere) > 20
    for h, a in zip(healed, anywhere, strict=True):
        assert (h.clocks, h.jitter) == (a.clocks, a.jitter)
        assert [f.kind for f in h.faults] == [f.kind for f in a.faults]
    # the flag reaches the replay command a failure prints (seed 62: a link losing 85 % in
    # the tail window), and a lock-step scenario refuses it
    assert main(["chaos", "scenarios/rt_dat_six.toml", "--seed", "62", "--schedules", "1",
                 "--faults-in-tail"]) == 1
    assert "--replay 62 --keep" in (out := capsys.readouterr().out) and \
        out.rstrip().endswith("--faults-in-tail"), out
    with pytest.raises(SystemExit, match="real-time"):
        main(["chaos", "scenarios/fig4_ad_dat.toml", "--faults-in-tail"])


def test_chaos_explains_a_schedule_past_the_factor_by_its_faults(capsys):
    """Schedule 62 of rt_dat_six with its faults anywhere (``--faults-in-tail``; 5.45x the
    simulator's tail error): its clocks and jitter
    alone stay within the factor, its link 4 -> 2 losing 85 % inside the tail window alone
    takes it past; --explain picks the schedules past the factor and prints that, with the
    count by culprit."""
    from dat_mesh.cli.chaos import _explain, _explained_table

    sc = scenario("rt_dat_six")
    base = chaos.shorten(sc)
    sched = chaos.draw(base, 62, tail_faults=True)
    c = chaos.Campaign("rt", ratios=[(5.45, 62), (1.1, 63)])
    got = _explain(base, c, 5, False, tail_faults=True)
    assert [g["seed"] for g in got] == [62]
    e = got[0]
    assert e["ratio"] == 5.45  # the campaign's figure, not run again
    world, sim = chaos.run_one_rt(base, sched).tails
    assert world / sim == pytest.approx(5.45, rel=0.01)  # ... and the schedule's own
    assert e["ratio"] > chaos.RT_FACTOR > e["clocks_and_jitter"]
    ratios = dict(e["alone"])
    assert len(ratios) == len(sched.faults) == 2
    assert e["culprit"].startswith("link agent 4 -> agent 2") and e["in_tail"]
    assert ratios[e["culprit"]] == max(ratios.values()) > chaos.RT_FACTOR
    assert e["kind"] == "a lossy link"
    _explained_table(got, metrics.tail_window(base))
    out = capsys.readouterr().out
    assert "1  a lossy link in the tail window" in out and f"{e['ratio']:.2f}x" in out
    # schedule 75 (4.48x): no fault alone past 2x, its lossy link 3 -> 1 in the tail window
    both = chaos.explain_rt(base, chaos.draw(base, 75, tail_faults=True))
    assert both["kind"] == "a combination" and both["in_tail"] and both["ratio"] > 2
    assert max(r for _, r in both["alone"]) < chaos.RT_FACTOR
    _explained_table([], metrics.tail_window(base))
    assert "no schedule past the factor" in capsys.readouterr().out


def test_chaos_realtime_skewed_clocks_that_broke_convergence_now_pass(capsys):
    """Schedule 6 of rt_dat_six with its network faults removed (``--keep none``, as the
    campaign shrank it): clocks within +-2 ms and +-50 ppm alone. With the neighbours'
    samples coupled by their rounds (the default) the replay passes; with the newest samples
    (``run.compensate = false``) the tail leaves the bound the simulator keeps."""
    sched = chaos.parse_keep(chaos.draw(chaos.shorten(scenario("rt_dat_six")), 6), "none")
    assert sched.faults == () and len(sched.clocks) == 6
    assert all(abs(c.offset) <= chaos.RT_OFFSET and abs(c.rate) <= chaos.RT_RATE
               for c in sched.clocks)
    assert main(["chaos", "scenarios/rt_dat_six.toml", "--replay", "6", "--keep", "none"]) == 0
    assert "pass" in capsys.readouterr().out
    off = chaos.run_one_rt(scenario("rt_dat_six", **{"run.compensate": False}), sched)
    assert set(off.failed) == {"converges", "tracks"} and "tail error" in off.failed["converges"]


def test_chaos_catches_a_supervisor_that_rejoins_under_the_old_token(capsys):
    """The supervisor's rule broken on purpose: a rejoin no longer waits until the killed
    predecessor's token is gone. The world drives the supervisor's core and drills, so the
    campaign sees what a networked run saw (the neighbours keep the old incarnation, the new
    one is never taken, the run stalls) and names the second session under the token; the
    replay it prints fails the same way, and the same schedule with the rule intact passes."""
    argv = ["chaos", "scenarios/fig4_ad_dat.toml", "--schedules", "8", "--seed", "0",
            "--disable", "token-wait"]
    assert main(argv) == 1
    out = capsys.readouterr().out
    replay = next(line.split("replay: ", 1)[1] for line in out.splitlines() if "replay: " in line)
    assert "--disable token-wait" in replay
    assert main(shlex.split(replay)[1:]) == 1
    again = capsys.readouterr().out
    assert "FAIL supervised" in again and "a second session holds agent" in again
    assert "FAIL no_deadlock" in again
    words = shlex.split(replay)
    seed, keep = int(words[words.index("--replay") + 1]), words[words.index("--keep") + 1]
    base = chaos.shorten(scenario("fig4_ad_dat"))
    assert not chaos.replay(base, seed, keep).failed  # the rule intact: the same faults pass
