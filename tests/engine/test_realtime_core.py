"""The real-time core alone: events in, actions out, on a hand-driven clock."""

from __future__ import annotations

import numpy as np
import pytest

from dat_mesh.engine import realtime as rtc
from dat_mesh.engine.lockstep import Failed, StepDone
from dat_mesh.engine.realtime import (
    CHECKPOINT_EVERY,
    CTRL_VALID_MAX,
    Checkpoint,
    Done,
    Exit,
    Publish,
    RealtimeCore,
    Ticked,
    Token,
)
from dat_mesh.model import laws
from dat_mesh.protocol import wire
from dat_mesh.spec.membership import initial_z
from tests.conftest import scenario

EPOCH = 100.0  # the driver's clock reads 100 s at run time 0


def _core(name: str = "rt_dat_six", agent: int = 4, start: int | None = 0, wait: bool = False,
          **ov) -> RealtimeCore:
    """A started core whose neighbours' tokens are up; ``wait`` false: no receive deadline
    (its ticks never wait for samples that no neighbour of a unit test sends)."""
    sc = scenario(name, **ov)
    z0 = initial_z(sc)[agent - 1: agent]
    core = RealtimeCore(sc, agent, 0, laws.initial_state(sc.law_params(), z0), start)
    if not wait:
        core.rt_wait = 0.0
    for j in core.all_nbrs:
        core.on_token(j, True)
    core.start(EPOCH)
    return core


def _est(sender: int, k: int, seq: int, x: float = 0.1, inc: int = 0,
         t: float | None = None, xdot: list[float] | None = None) -> wire.Estimate:
    return wire.Estimate(sender=sender, k=k, t=k * 0.005 if t is None else t, seq=seq, x=[x],
                         inc=inc, xdot=xdot)


def _of(acts: list, kind: type) -> list:
    return [a for a in acts if isinstance(a, kind)]


def test_ticks_on_the_drift_free_schedule_and_catch_up_when_late():
    core = _core()
    h = core.h
    # before the first tick: its estimate goes out (the neighbours' first ticks wait for it)
    (first,) = core.poll(EPOCH - 0.001)
    assert isinstance(first, Publish) and first.k == 0 and core.deadline == EPOCH
    acts = core.poll(EPOCH + 2.5 * h)  # three ticks due: 0, 1, 2
    assert [a.k for a in _of(acts, StepDone)] == [0, 1, 2]
    assert _of(acts, Ticked) == [Ticked(3, 3, 2)]  # two of them while a later one was due
    # every round computed is published (the neighbours pair each)
    assert [p.k for p in _of(acts, Publish)] == [1, 2, 3] and core.k == 3
    assert first.x[0] == _of(acts, StepDone)[0].x[0]
    assert [p.x[0] for p in _of(acts, Publish)[:2]] == [s.x[0] for s in _of(acts, StepDone)[1:]]
    assert core.deadline == pytest.approx(EPOCH + 3 * h)  # not moved by the lateness
    assert core.poll(EPOCH + 2.9 * h) == []  # nothing due yet
    long = _core()  # a long catch-up publishes every round too
    assert [p.k for p in _of(long.poll(EPOCH + 5.5 * h), Publish)] == list(range(7))
    off = _core(**{"run.compensate": False})  # without compensation: the last round only
    assert [p.k for p in _of(off.poll(EPOCH + 2.5 * h), Publish)] == [3]


def test_a_late_poll_computes_what_polls_on_time_would():
    on_time, late = _core(), _core()
    h = on_time.h
    for k in range(6):
        on_time.poll(EPOCH + k * h)
    late.poll(EPOCH + 5 * h)
    assert on_time.k == late.k == 6
    assert np.array_equal(on_time.state.z, late.state.z)


def test_estimates_count_by_their_arrival_on_our_clock_not_the_senders_t():
    core = _core()
    h, age = core.h, core.age_limit
    j = core.all_nbrs[0]
    assert core.on_estimate(_est(j + 1, 0, 1, t=1e9), EPOCH)  # "fresh forever", it claimed
    (step,) = _of(core.poll(EPOCH), StepDone)
    assert j in step.nbrs
    t_old = EPOCH + age + 2 * h
    steps = _of(core.poll(t_old), StepDone)
    assert steps and all(j not in s.nbrs for s in steps if s.k * h > age + 1e-12)
    assert core.on_estimate(_est(j + 1, core.k, 2), t_old)
    nxt = _of(core.poll(EPOCH + (core.k + 1) * h), StepDone)
    assert nxt and j in nxt[0].nbrs


def test_window_guard_equivocation_and_strangers_are_counted_drops():
    core = _core()
    j = core.all_nbrs[0]
    stranger = next(a for a in range(core.sc.network.agents) if a not in core.all_nbrs and a != core.i)
    assert not core.on_estimate(_est(stranger + 1, 0, 1), EPOCH)
    assert not core.on_estimate(_est(j + 1, core.rt_window + 5, 1), EPOCH)
    assert core.on_estimate(_est(j + 1, 0, 5), EPOCH)
    assert not core.on_estimate(_est(j + 1, 0, 5), EPOCH)  # an exact replay
    assert not core.on_estimate(_est(j + 1, 0, 6, x=0.7), EPOCH)  # another value, same round
    assert core.equivocators == {j + 1}
    d = core.drops.as_dict()
    assert d["not_neighbour"] == 1 and d["window"] == 1 and d["equivocation"] == 1
    assert core.drops.total == 4  # the replay under the guard's reason


def test_a_vanished_token_forgets_the_neighbour_so_its_rejoin_is_taken():
    core = _core()
    j = core.all_nbrs[0]
    assert core.on_estimate(_est(j + 1, 0, 50), EPOCH)
    core.on_token(j, False)
    assert j not in core.latest and j not in core.live_nbrs()
    core.on_token(j, True)
    assert core.on_estimate(_est(j + 1, 0, 1, inc=1), EPOCH)  # a new process, seq from 1


def test_control_valid_from_its_arrival_capped():
    core = _core("fig6_crash_rt")
    ctrl = wire.Control(target=4, k=0, t=0.0, seq=1, d=[2.0], valid_for=1e9, active=True)
    assert core.on_control(ctrl, EPOCH)
    assert core.ctrl_latest is not None and core.ctrl_latest[1] == CTRL_VALID_MAX
    (s0,) = _of(core.poll(EPOCH), StepDone)
    assert s0.d.tolist() == [2.0]
    late = _of(core.poll(EPOCH + CTRL_VALID_MAX + 0.01), StepDone)
    assert late[-1].d.tolist() == [0.0]  # expired: zero applied
    far = wire.Control(target=4, k=10**6, t=0.0, seq=2, d=[1.0], valid_for=0.2, active=True)
    assert not core.on_control(far, EPOCH) and core.drops.count("window") == 1
    other = _core("rt_dat_six", **{"run.injectable": []})  # no injection, no inject: not a target
    assert not other.on_control(ctrl, EPOCH) and other.drops.count("not_target") == 1


def test_a_window_of_control_values_is_applied_tick_by_tick():
    """A real-time injector sends span rounds per message: tick k takes the value of round k,
    a tick before the window its first, a tick past it the last (until the window expires)."""
    core = _core("fig6_crash_rt")
    ctrl = wire.Control(target=4, k=1, t=core.h, seq=1, d=[1.0, 2.0, 3.0], valid_for=0.2, span=3)
    assert core.on_control(ctrl, EPOCH)
    steps = _of(core.poll(EPOCH + 5.5 * core.h), StepDone)
    assert [(s.k, s.d.tolist()) for s in steps] == [
        (0, [1.0]), (1, [1.0]), (2, [2.0]), (3, [3.0]), (4, [3.0]), (5, [3.0])]
    assert _of(core.poll(EPOCH + 0.25), StepDone)[-1].d.tolist() == [0.0]  # expired
    withdrawn = wire.Control(target=4, k=50, t=0.25, seq=2, d=[9.0, 9.0], valid_for=0.2, span=2,
                             active=False)
    assert core.on_control(withdrawn, EPOCH + 0.25)
    assert _of(core.poll(EPOCH + 0.26), StepDone)[-1].d.tolist() == [0.0]


def test_partition_cuts_both_ways_and_heal_restores():
    core = _core("partition_drill", agent=_partitioned_agent())
    j = core.all_nbrs[0]
    core.on_estimate(_est(j + 1, 0, 1), EPOCH)
    assert core.on_command("partition") == [Token(False)]
    assert not core.latest and not core.on_estimate(_est(j + 1, 0, 2), EPOCH)
    acts = core.poll(EPOCH + 2 * core.h)
    assert _of(acts, StepDone) and not _of(acts, Publish)  # integrates alone, sends nothing
    assert all(s.nbrs == () for s in _of(acts, StepDone))
    assert core.on_command("partition") == []
    assert core.on_command("heal") == [Token(True)]
    assert core.on_estimate(_est(j + 1, core.k, 3), EPOCH + 2 * core.h)
    assert _of(core.poll(EPOCH + 3 * core.h), Publish)


def _partitioned_agent() -> int:
    sc = scenario("partition_drill")
    return next(a for e in sc.events if e.kind == "partition" for a in e.agents)


def test_membership_commands_only_near_their_event_and_leave_at_the_next_tick():
    core = _core("fig6_leave_rt", agent=6)
    ev = next(e for e in core.sc.events if e.kind == "leave")
    assert core.refuse_command("leave", 0.0) is not None
    assert core.refuse_command("partition", ev.t) is not None  # no partition of agent 6
    assert core.refuse_command("reboot", ev.t) is not None
    assert core.refuse_command("leave", ev.t + 1.0) is None
    core.poll(EPOCH + 3 * core.h)
    k = core.k
    assert core.on_command("leave") == []
    acts = core.poll(EPOCH + 10 * core.h)
    assert acts == [Exit(k)] and core.poll(EPOCH + 20 * core.h) == []


def test_a_rejoin_starts_at_the_tick_due_when_it_starts():
    core = _core(start=None)
    h = core.h
    acts = core.poll(EPOCH + 7.5 * h)  # tick 7 is due: it begins at 8
    assert core.k == 8 and not _of(acts, StepDone)
    assert [a.k for a in _of(core.poll(EPOCH + 8 * h), StepDone)] == [8]


def test_checkpoints_every_half_second_when_asked():
    core = _core()
    core.checkpoints = True
    times = [EPOCH + t for t in np.arange(0.0, 1.6, 0.1)]
    cks = [a for t in times for a in core.poll(t) if isinstance(a, Checkpoint)]
    assert 3 <= len(cks) <= 1.6 / CHECKPOINT_EVERY + 1
    assert cks[0].k == 0
    assert _of(_core().poll(EPOCH + 1.0), Checkpoint) == []


def test_non_finite_state_fails_and_publishes_nothing():
    core = _core()
    j = core.all_nbrs[0]
    core.on_estimate(_est(j + 1, 0, 1), EPOCH)
    core.latest[j] = (EPOCH, np.array([np.nan]), 0)  # past the decoder (it refuses NaN)
    core.hist[j][0] = ([np.nan], None, EPOCH)  # the round the tick takes
    acts = core.poll(EPOCH)
    assert _of(acts, Failed) and core.deadline == np.inf
    # the first tick's own estimate went out before its step (finite); nothing after it
    assert [a.k for a in _of(acts, Publish)] == [0] and isinstance(acts[-1], Failed)
    assert core.poll(EPOCH + 1.0) == []


def test_the_horizon_is_done():
    core = _core(**{"run.duration": 0.05})
    acts = core.poll(EPOCH + 1.0)
    assert len(_of(acts, StepDone)) == core.K and acts[-1] == Done(core.K)
    assert core.poll(EPOCH + 2.0) == []


# ------------------------------------------------------------------ compensation
def _coupled(core: RealtimeCore, j: int, k: int, xk: float = 0.0,
             now: float = EPOCH + 1.0) -> list[float]:
    """The x_j of the pairs neighbour j gives tick k (our x: ``xk``)."""
    return [xj[0] for _, xj in core._pairs(j, k, [xk], now)]


def test_a_tick_couples_the_neighbours_sample_of_its_own_round():
    """A neighbour whose clock runs ahead has sent round k + 1 before our tick k: the tick
    still couples its round k (the simulator's pairing), and round k + 1 at tick k + 1; off,
    the newest (the old behaviour)."""
    for comp in (True, False):
        core = _core(**{"run.compensate": comp})
        j = core.all_nbrs[0]
        core.on_estimate(_est(j + 1, 0, 1, x=0.25), EPOCH)
        core.on_estimate(_est(j + 1, 1, 2, x=0.75), EPOCH)
        (step,) = _of(core.poll(EPOCH), StepDone)
        (ref,) = _of(_core().poll(EPOCH), StepDone)  # nobody coupled
        # u = -alpha sum tanh((x_i - x_j) / width) for DAT (alpha 8.5): who was coupled shows
        xj = 0.25 if comp else 0.75
        assert step.u[0] == pytest.approx(ref.u[0] - 8.5 * np.tanh((step.x[0] - xj) / 0.05))
        if comp:
            assert core.comp["exact"] == 1 and core.next_round[j] == 1
            assert _coupled(core, j, 1) == [0.75] and core.comp["exact"] == 2
        else:
            assert core.comp["as_is"] == 1


def test_a_late_round_is_coupled_once_at_its_own_rounds_values():
    """A neighbour behind us: its round r comes after our tick r. It is coupled at the next
    tick as the pair (x_i(r), x_j(r)) of its own round; a tick with nothing new couples
    nothing of it; a backlog after a pause is made up at once, each round once."""
    core = _core()
    j = core.all_nbrs[0]
    core.own.update({5: [1.0], 6: [1.5], 7: [2.0], 8: [2.5], 9: [3.0], 10: [3.5]})
    core.on_estimate(_est(j + 1, 5, 1, x=0.25), EPOCH)
    assert core._pairs(j, 5, [1.0], EPOCH) == [([1.0], [0.25])]  # on time
    assert _coupled(core, j, 6, 1.5) == []  # round 6 not here yet: waiting, not 5 again
    core.on_estimate(_est(j + 1, 6, 2, x=0.5), EPOCH)
    assert core._pairs(j, 7, [2.0], EPOCH) == [([1.5], [0.5])]  # round 6, late, its own pair
    for r in (7, 8, 9, 10):  # a pause: four rounds at once
        core.on_estimate(_est(j + 1, r, r, x=0.1 * r), EPOCH)
    pairs = core._pairs(j, 10, [3.5], EPOCH)
    assert pairs == [(core.own[r], [0.1 * r]) for r in (7, 8, 9, 10)]
    assert core.next_round[j] == 11 and _coupled(core, j, 10) == []
    assert core.comp["exact"] == 2 and core.comp["late"] == 4 and core.comp["waiting"] == 2


def test_a_tick_sums_its_pairs_as_the_simulators_edges_do():
    """The pairs' sum is couple_edges' arithmetic: edge (a, b), a < b, adds sigma(x_a - x_b)
    at a and subtracts it at b; with every neighbour's sample of the round in, the same bits
    as the simulator's coupling sum (laws.coupling_from_neighbours)."""
    core = _core("rt_dat_six", agent=4)  # neighbours 2, 3 (below) and 5, 6 (above)
    xs = {1: 0.31, 2: -0.42, 4: 1.7, 5: 0.05}
    for n, (j, x) in enumerate(sorted(xs.items())):
        core.on_estimate(_est(j + 1, 0, n + 1, x=x), EPOCH)
    xi = 0.123456789
    S, ids = core._coupling(0, [xi], sorted(xs), EPOCH)
    ref = laws.coupling_from_neighbours(np.array([xi]), [np.array([xs[j]]) for j in sorted(xs)],
                                        core.params.sw, core.params.width, core.i, sorted(xs))
    assert S == ref.tolist() and ids == sorted(xs)


def test_a_tick_waits_for_its_neighbours_samples_until_the_receive_deadline():
    """The receive deadline inside the tick: a tick whose neighbour's sample of its round is
    still on the way waits (no step; the driver polls again at the deadline or when a sample
    comes); the sample comes and the tick couples it exactly; a neighbour that misses the
    deadline is left out of that tick and paired when its sample comes."""
    core = _core(wait=True)
    h, nbrs = core.h, core.all_nbrs
    for j in nbrs:
        core.on_estimate(_est(j + 1, 0, 1, x=0.1 * j), EPOCH)
    assert [s.k for s in _of(core.poll(EPOCH), StepDone)] == [0]
    for j in nbrs[:-1]:
        core.on_estimate(_est(j + 1, 1, 2, x=0.2 * j), EPOCH + h)
    t1 = EPOCH + h + 1e-4
    acts = core.poll(t1)
    assert not _of(acts, StepDone) and core.waiting
    assert core.deadline == pytest.approx(t1 + rtc.RT_WAIT * h)
    core.on_estimate(_est(nbrs[-1] + 1, 1, 2, x=0.3), t1 + 1e-4)
    (step,) = _of(core.poll(t1 + 1e-4), StepDone)
    assert step.k == 1 and set(step.nbrs) == set(nbrs) and not core.waiting
    assert core.comp["exact"] == 2 * len(nbrs) and core.comp["deadline"] == 0
    # tick 2: the last neighbour misses the deadline
    for j in nbrs[:-1]:
        core.on_estimate(_est(j + 1, 2, 3, x=0.2 * j), EPOCH + 2 * h)
    t2 = EPOCH + 2 * h
    assert not _of(core.poll(t2), StepDone)
    (step,) = _of(core.poll(t2 + rtc.RT_WAIT * h), StepDone)
    assert step.k == 2 and core.comp["deadline"] == 1
    # coupled provisionally from its newest sample (round 1), made exact when round 2 comes
    assert nbrs[-1] in step.nbrs and core.comp["provisional"] == 1 and 2 in core.prov[nbrs[-1]]
    core.on_estimate(_est(nbrs[-1] + 1, 2, 3, x=0.3), t2 + rtc.RT_WAIT * h)
    core.on_estimate(_est(nbrs[-1] + 1, 3, 4, x=0.3), t2 + rtc.RT_WAIT * h)
    assert _coupled(core, nbrs[-1], 3) == [0.3, 0.3]  # round 2 late, then its round 3


def test_a_provisional_term_and_its_correction_add_up_to_the_exact_one():
    """A neighbour's round that missed its tick is coupled provisionally from its newest
    sample; when the round comes, the difference to its exact term is owed and paid at most
    DEBT_MAX a tick, so that over the ticks the edge carries exactly the pairs' terms (what
    keeps the coupling's sum zero) without a jolt."""
    core = _core()
    j = core.all_nbrs[-1]  # above agent 4: S_i += sigma(x_i - x_j)
    core.own.update({1: [0.2], 2: [0.25], 3: [0.3]})
    core.on_estimate(_est(j + 1, 0, 1, x=0.1), EPOCH)
    core.next_round[j] = 1
    S1, ids1 = core._coupling(1, [0.2], [j], EPOCH + 1.0)  # round 1 not here: provisional
    prov = core._term(j, [0.2], [0.1])
    assert S1 == prov and ids1 == [j] and core.prov[j] == {1: prov}
    core.on_estimate(_est(j + 1, 1, 2, x=0.9), EPOCH + 1.0)  # far from the sample held
    core.on_estimate(_est(j + 1, 2, 3, x=0.95), EPOCH + 1.0)
    exact1, exact2 = core._term(j, [0.2], [0.9]), core._term(j, [0.25], [0.95])
    owed = exact1[0] - prov[0]
    assert abs(owed) > rtc.DEBT_MAX  # more than a tick may pay
    S2, _ = core._coupling(2, [0.25], [j], EPOCH + 2.0)
    pay = max(-rtc.DEBT_MAX, min(rtc.DEBT_MAX, owed))
    assert S2 == [exact2[0] + pay] and core.debt[j] == [owed - pay]
    core.on_estimate(_est(j + 1, 3, 4, x=0.9), EPOCH + 2.0)
    S3, _ = core._coupling(3, [0.3], [j], EPOCH + 3.0)
    exact3 = core._term(j, [0.3], [0.9])
    assert S3 == [exact3[0] + (owed - pay)] and j not in core.debt
    total = S1[0] + S2[0] + S3[0]
    assert total == pytest.approx(exact1[0] + exact2[0] + exact3[0], abs=1e-15)
    assert core.comp["provisional"] == 1 and core.comp["corrected"] == 1


def test_a_round_overtaken_on_the_way_is_still_paired_and_a_lost_one_filled():
    """Round r arriving after r + 1 (the guard calls it stale) is still taken while it is to
    be paired; a round missing while the next came long enough ago is lost: filled from the
    nearest sample, first order by its xdot within comp_ticks (a fast one clipped)."""
    core = _core(**{"run.comp_ticks": 2})
    j, h = core.all_nbrs[0], core.h
    core.on_estimate(_est(j + 1, 10, 1, x=1.0), EPOCH)
    assert _coupled(core, j, 10) == [1.0]
    core.on_estimate(_est(j + 1, 12, 3, x=2.0), EPOCH)
    assert _coupled(core, j, 12, now=EPOCH) == []  # 11 may still come: round 12 just came
    assert core.on_estimate(_est(j + 1, 11, 2, x=1.5), EPOCH)  # overtaken, and taken
    assert core.drops.total == 0 and _coupled(core, j, 12, now=EPOCH) == [1.5, 2.0]
    assert not core.on_estimate(_est(j + 1, 11, 2, x=1.5), EPOCH)  # paired: now it is stale
    core.on_estimate(_est(j + 1, 14, 4, x=3.0, xdot=[1e5]), EPOCH)  # 13 lost; fast: clipped
    assert _coupled(core, j, 14, now=EPOCH + 2 * h) == pytest.approx([3.0 - h * rtc.XDOT_CLIP,
                                                                      3.0])
    assert core.comp["filled"] == 1
    plain = _core()  # comp_ticks 0, the default: the nearest sample as is
    plain.on_estimate(_est(j + 1, 10, 1, x=1.0, xdot=[4.0]), EPOCH)
    assert _coupled(plain, j, 10) == [1.0]
    plain.on_estimate(_est(j + 1, 12, 2, x=2.0, xdot=[4.0]), EPOCH)
    assert _coupled(plain, j, 12) == [2.0, 2.0]


@pytest.mark.parametrize("bad", [[1e7], [-1e300]])
def test_an_absurd_derivative_is_dropped_and_counted_never_applied(bad):
    core = _core(**{"run.comp_ticks": 2})
    j = core.all_nbrs[0]
    assert core.on_estimate(_est(j + 1, 0, 1, x=0.5, xdot=bad), EPOCH)  # the x is taken
    assert core.drops.as_dict() == {"derivative": 1}
    assert core.hist[j][0][1] is None
    acts = core.poll(EPOCH + 3 * core.h)
    assert not _of(acts, Failed) and np.isfinite(core.state.z).all()


def test_a_nan_derivative_past_the_decoder_is_dropped_too():
    core = _core(**{"run.comp_ticks": 2})
    j = core.all_nbrs[0]
    msg = wire.Estimate.model_construct(sender=j + 1, k=0, t=0.0, seq=1, inc=0, x=[0.5],
                                        xdot=[float("nan")])
    assert core.on_estimate(msg, EPOCH) and core.drops.as_dict() == {"derivative": 1}
    core.on_estimate(_est(j + 1, 2, 2, x=0.5), EPOCH)  # round 1 lost: filled from round 0/2
    core.poll(EPOCH + 3 * core.h)
    assert np.isfinite(core.state.z).all() and core.comp["filled"] >= 1


def test_the_published_xdot_is_the_smoothed_backward_difference():
    core = _core(**{"run.comp_ticks": 2})
    acts = core.poll(EPOCH)
    first, pub = _of(acts, Publish)  # the first tick's own estimate, then the next tick's
    (step,) = _of(acts, StepDone)
    assert first.k == 0 and first.xdot is None
    assert pub.xdot == pytest.approx((pub.x - step.x) / core.h)  # the first: the difference
    assert _of(_core().poll(EPOCH), Publish)[-1].xdot is None  # comp_ticks 0: left out


def test_a_vanished_neighbours_rounds_are_forgotten():
    core = _core()
    j = core.all_nbrs[0]
    core.on_estimate(_est(j + 1, 0, 1, x=0.25), EPOCH)
    core.poll(EPOCH)
    core.on_token(j, False)
    assert j not in core.hist and j not in core.latest and j not in core.next_round
