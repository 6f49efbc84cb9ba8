"""The real-time core alone: events in, actions out, on a hand-driven clock."""

from __future__ import annotations

import numpy as np
import pytest

from dat_mesh import laws, wire
from dat_mesh.core.lockstep import Failed, StepDone
from dat_mesh.core.realtime import (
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
from dat_mesh.membership import initial_z
from tests.conftest import scenario

EPOCH = 100.0  # the driver's clock reads 100 s at run time 0


def _core(name: str = "rt_dat_six", agent: int = 4, start: int | None = 0, **ov) -> RealtimeCore:
    sc = scenario(name, **ov)
    z0 = initial_z(sc)[agent - 1: agent]
    core = RealtimeCore(sc, agent, 0, laws.initial_state(sc.law_params(), z0), start)
    for j in core.all_nbrs:
        core.on_token(j, True)
    core.start(EPOCH)
    return core


def _est(sender: int, k: int, seq: int, x: float = 0.1, inc: int = 0,
         t: float | None = None) -> wire.Estimate:
    return wire.Estimate(sender=sender, k=k, t=k * 0.005 if t is None else t, seq=seq, x=[x],
                         inc=inc)


def _of(acts: list, kind: type) -> list:
    return [a for a in acts if isinstance(a, kind)]


def test_ticks_on_the_drift_free_schedule_and_catch_up_when_late():
    core = _core()
    h = core.h
    assert core.poll(EPOCH - 0.001) == [] and core.deadline == EPOCH
    acts = core.poll(EPOCH + 2.5 * h)  # three ticks due: 0, 1, 2
    assert [a.k for a in _of(acts, StepDone)] == [0, 1, 2]
    assert _of(acts, Ticked) == [Ticked(3, 3)]
    (pub,) = _of(acts, Publish)
    assert pub.k == 3 and core.k == 3
    assert core.deadline == pytest.approx(EPOCH + 3 * h)  # not moved by the lateness
    assert core.poll(EPOCH + 2.9 * h) == []  # nothing due yet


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
    nxt = _of(core.poll(EPOCH + core.k * h), StepDone)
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
    other = _core("rt_dat_six")  # no injection: not a target
    assert not other.on_control(ctrl, EPOCH) and other.drops.count("not_target") == 1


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
    acts = core.poll(EPOCH)
    assert _of(acts, Failed) and not _of(acts, Publish) and core.deadline == np.inf
    assert core.poll(EPOCH + 1.0) == []


def test_the_horizon_is_done():
    core = _core(**{"run.duration": 0.05})
    acts = core.poll(EPOCH + 1.0)
    assert len(_of(acts, StepDone)) == core.K and acts[-1] == Done(core.K)
    assert core.poll(EPOCH + 2.0) == []
