"""The lock-step cores in the simulated world: equal to the simulator, under faults too,
and the fault campaigns that check it (fast and exact: no processes, no real clock)."""

from __future__ import annotations

import shlex

import numpy as np
import pytest

from dat_mesh import chaos, simulator
from dat_mesh.cli import main
from dat_mesh.core.lockstep import Knobs, Publish
from dat_mesh.simworld import Fault, Net, World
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
    argv = ["chaos", "scenarios/fig4_ad_dat.toml", "--schedules", "4", "--disable", "resend"]
    assert main(argv) == 1
    out = capsys.readouterr().out
    replay = next(line.split("replay: ", 1)[1] for line in out.splitlines() if "replay: " in line)
    assert replay.startswith("dat-mesh chaos scenarios/fig4_ad_dat.toml --replay ")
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
