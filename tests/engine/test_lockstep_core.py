"""The lock-step core alone: events in, actions out, with a hand-driven clock."""

from __future__ import annotations

from dat_mesh.engine.lockstep import (
    RESEND_AFTER,
    RESEND_CAP,
    RESEND_MAX,
    LockstepCore,
    Publish,
    ResendTimer,
    StepDone,
)
from dat_mesh.model import laws
from dat_mesh.protocol.wire import Estimate
from dat_mesh.spec.membership import initial_z
from dat_mesh.spec.scenario import RunSection
from tests.conftest import scenario

DEATH_GRACE = RunSection().death_grace  # the default


def _core(agent: int = 4) -> LockstepCore:
    sc = scenario("fig4_ad_dat", **{"run.duration": 0.1})
    z0 = initial_z(sc)[agent - 1: agent]
    core = LockstepCore(sc, agent, 0, laws.initial_state(sc.law_params(), z0))
    for j in core.all_nbrs:
        core.on_token(j, True, 0.0)
    core.on_injector_token(True, 0.0)
    return core


def test_a_token_gone_for_less_than_the_grace_is_waited_out():
    """A machine-wide pause past the lease makes a neighbour's token vanish and come back:
    the round waits for it (a dropped coupling term would leave the simulator for good)."""
    core = _core()
    assert any(isinstance(a, Publish) for a in core.poll(0.0))
    j = core.all_nbrs[0]
    core.on_token(j, False, 1.0)
    core.poll(1.0 + DEATH_GRACE / 2)
    assert j in core.live_nbrs() and j not in core.dead
    assert core.deadline <= 1.0 + DEATH_GRACE  # woken to judge it in time
    core.on_token(j, True, 2.0)
    core.poll(1.0 + 2 * DEATH_GRACE)
    assert j in core.live_nbrs() and not core.dead and not core.gone


def test_a_token_gone_for_the_grace_is_a_death_and_rounds_go_on_without_it():
    core = _core()
    core.poll(0.0)
    j, *others = core.all_nbrs
    core.on_token(j, False, 1.0)
    core.poll(1.0 + DEATH_GRACE)
    assert j in core.dead and j not in core.live_nbrs()
    assert core.detail == f"neighbour {j + 1} lost at round 0"
    # the others' round-0 estimates complete round 0 without the dead neighbour's
    for seq, o in enumerate(others, start=1):
        core.on_estimate(Estimate(sender=o + 1, k=0, t=0.0, seq=seq, inc=0, x=[0.0]))
    core.on_control(0, core.state.z[0] * 0.0)
    done = [a for a in core.poll(1.0 + DEATH_GRACE) if isinstance(a, StepDone)]
    assert done and done[0].k == 0 and j not in done[0].nbrs


def test_an_injector_pause_is_waited_out_and_its_death_is_not():
    """Agent 2 is a target of Fig. 4's injector: its round waits for the control value while
    the injector's token is away for less than the grace, and goes on without it after."""
    core = _core(agent=2)
    assert core.targeted
    core.poll(0.0)
    for seq, j in enumerate(core.all_nbrs, start=1):
        core.on_estimate(Estimate(sender=j + 1, k=0, t=0.0, seq=seq, inc=0, x=[0.0]))
    core.on_injector_token(False, 1.0)
    assert not [a for a in core.poll(1.0 + DEATH_GRACE / 2) if isinstance(a, StepDone)]
    assert core.deadline <= 1.0 + DEATH_GRACE
    done = [a for a in core.poll(1.0 + DEATH_GRACE) if isinstance(a, StepDone)]
    assert done and done[0].k == 0 and not done[0].d.any()


# ------------------------------------------------------------------ the re-send timer

def test_resend_timer_follows_the_round_time_and_karns_rule():
    t = ResendTimer()
    b = t.begin(0.0, 0)
    assert (b.gap, b.cap) == (RESEND_AFTER, RESEND_MAX)  # nothing measured yet
    for k in range(1, 40):  # clean rounds of 50 ms
        t.ended(b, b.start + 0.05)
        b = t.begin(b.start + 0.05, k)
    assert abs(b.gap - 0.1) < 1e-3 and abs(b.cap - 0.2) < 2e-3
    b.sent(b.start + b.gap)  # a round that needed a re-send is no sample; its gap carries on
    srtt = t.srtt
    t.ended(b, b.start + 0.9)
    assert t.srtt == srtt
    nxt = t.begin(b.start + 0.9, 41)
    assert nxt.gap == b.gap == nxt.cap
    for k in range(42, 120):  # fast rounds again: back to the floor
        t.ended(nxt, nxt.start + 0.001)
        nxt = t.begin(nxt.start + 0.001, k)
    assert (nxt.gap, nxt.cap) == (RESEND_AFTER, RESEND_MAX)
    slow = ResendTimer(srtt=10.0)
    assert slow.begin(0.0, 0).gap == slow.begin(0.0, 0).cap == RESEND_CAP


def _round_trip(core: LockstepCore, now: float, wait: float, step: float = 0.001,
                deliver: bool = True) -> tuple[float, int]:
    """Round core.k: wait ``wait`` s polling every ``step``, then every neighbour's estimate
    and the control value arrive. Returns the time and the re-sends of the round."""
    k, resends = core.k, 0
    end = now + wait
    while now < end:
        now = round(now + step, 9)
        resends += sum(1 for a in core.poll(now) if isinstance(a, Publish) and a.resend
                       and a.k == k)
    if deliver:
        for seq, j in enumerate(core.all_nbrs, start=1):
            core.on_estimate(Estimate(sender=j + 1, k=k, t=k * 0.001, seq=k * 10 + seq, inc=0,
                                      x=[0.0]))
        core.on_control(k, core.state.z[0] * 0.0)
    done = [a for a in core.poll(now) if isinstance(a, StepDone)]
    assert not deliver or (done and done[0].k == k)
    return now, resends


def test_slow_lossless_rounds_stop_re_sending_and_a_lost_estimate_is_still_re_sent():
    """Rounds that take 40 ms because the machine is busy (a hundred processes on two cores)
    cost re-sends only until the timer has learnt the round time; an estimate that does not
    come is still re-sent, within twice the round time."""
    core = _core()
    now = 0.0
    core.poll(now)
    per_round = []
    for _ in range(30):
        now, n = _round_trip(core, now, 0.04)
        per_round.append(n)
    assert per_round[0] >= 2  # 5, 15 and 35 ms: the fixed timer's re-sends
    assert sum(per_round[10:]) == 0
    k = core.k
    now, n = _round_trip(core, now, 0.09, deliver=False)  # nothing arrives for 90 ms
    assert core.k == k and n == 1  # at twice the 40 ms it learnt


def test_a_window_of_control_values_takes_the_rounds_to_come_and_is_one_drop_at_most():
    import numpy as np

    from dat_mesh.engine.lockstep import CTRL_AHEAD

    core = _core()
    core.k = 10  # as if rounds 0-9 were done
    rows = np.arange(8.0).reshape(8, 1)
    assert core.on_controls(6, rows)  # rounds 6-13: 10-13 still to come
    assert sorted(core.ctrl) == [10, 11, 12, 13] and core.ctrl[12].tolist() == [6.0]
    assert core.drops.total == 0 and core.msgs["ctrl_in"] == 1
    assert not core.on_controls(0, rows)  # all done: one stale drop, not eight
    assert core.drops.as_dict() == {"stale": 1}
    assert not core.on_controls(10 + CTRL_AHEAD + 1, rows)  # all beyond the window: one
    assert core.drops.count("window") == 1 and core.drops.total == 2
    assert core.on_controls(10 + CTRL_AHEAD - 1, rows)  # the first two rounds within it
    assert max(core.ctrl) == 10 + CTRL_AHEAD
