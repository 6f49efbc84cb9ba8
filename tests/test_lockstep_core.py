"""The lock-step core alone: events in, actions out, with a hand-driven clock."""

from __future__ import annotations

from dat_mesh import laws
from dat_mesh.core.lockstep import LockstepCore, Publish, StepDone
from dat_mesh.membership import initial_z
from dat_mesh.scenario import RunSection
from dat_mesh.wire import Estimate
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
