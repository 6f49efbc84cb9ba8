"""The membership drills and restarts as states, with no processes: the core's books in
(statuses, tokens, exits, the time), actions out."""

from __future__ import annotations

import signal

from dat_mesh.engine import drills
from dat_mesh.engine.drills import (
    Adopt,
    Drills,
    ExpectExit,
    Incarnation,
    Knobs,
    Send,
    Signal,
    Spawn,
    State,
    drill_plan,
    enact,
)
from dat_mesh.engine.supervisor import Role, SupervisorCore
from tests.conftest import scenario
from tests.engine.test_supervisor_core import RUN, T0, live_core, progress, status

A6 = Role.of_agent(6)


def drilled(name: str, **over: object) -> tuple[SupervisorCore, Drills]:
    c = live_core(scenario(name, **over))
    c.pending_events = True
    c.start(T0)
    return c, Drills(c)


def token(c: SupervisorCore, a: int, up: bool, now: float, session: str | None = None) -> None:
    c.on_token(c.keys.alive_agent(a, session), up, now)


def paused(c: SupervisorCore, now: float) -> None:
    """Every agent's telemetry to round 6000, and agent 6's status: paused there."""
    progress(c, 6000)
    c.on_sample(c.keys.status(6), status(6, "stopped", 6000, seq=2, halt="leave",
                                         halt_round=6000), now)


def test_drill_plan_and_what_each_event_means_in_lock_step_and_real_time() -> None:
    lock = SupervisorCore(scenario("fig6_leave_rejoin"), RUN)
    steps = drill_plan(lock)
    assert [(s.what, s.transition.kind) for s in steps if s.transition] == [
        ("event", "leave"), ("event", "rejoin")]
    assert [s.t for s in steps] == sorted(s.t for s in steps)
    leave = enact(lock, "leave", 6, 6000)
    assert leave is not None and leave.wait_paused and leave.expect_exit
    assert leave.command is None and leave.signal is None  # it exits by itself at its round
    crash = enact(lock, "crash", 6, 6000)
    assert crash is not None and crash.wait_paused and crash.signal == signal.SIGKILL
    assert enact(lock, "partition", 6, 10) is None  # scheduled: agents apply it themselves
    rt = SupervisorCore(scenario("fig6_crash_rt"), RUN)
    kinds = [(s.what, s.transition.kind) for s in drill_plan(rt) if s.transition]
    assert ("prespawn", "rejoin") in kinds and kinds.index(("prespawn", "rejoin")) < kinds.index(
        ("event", "rejoin"))
    crash = enact(rt, "crash", 6, 1200)
    assert crash is not None and not crash.wait_paused and crash.signal == signal.SIGKILL
    leave = enact(rt, "leave", 6, 1200)
    assert leave is not None and leave.command == "leave"
    part = enact(rt, "partition", 6, 10)
    assert part is not None and part.command == "partition" and not part.expect_exit


def test_an_incarnation_is_typed_and_printed_as_the_agent_reads_it() -> None:
    assert Incarnation(6, 1, start_round=15000, resume=True).argv() == [
        "--incarnation", "1", "--start-round", "15000", "--resume"]
    assert Incarnation(2, 3, epoch=T0, resume=True).argv() == [
        "--incarnation", "3", "--start-round", "-1", "--epoch", repr(T0), "--resume"]
    assert Incarnation(6, 1, start_at=12.0, epoch=T0).argv() == [
        "--incarnation", "1", "--start-at", "12.0", "--epoch", repr(T0)]


def test_lock_step_leave_waits_for_the_pause_and_the_rejoin_for_the_token() -> None:
    """Fig. 6: agent 6 leaves at round 6000 (it exits by itself), and rejoins preserved at
    15000 only once its old token is gone."""
    c, d = drilled("fig6_leave_rejoin")
    now = T0 + 1
    assert d.poll(now) == [ExpectExit(A6)]  # the leave: its exit is nobody's failure
    assert d.poll(now) == [] and d.describe() == ["agent 6 leave: await pause"]
    assert not c.done()  # events are pending
    paused(c, now)
    # paused: the leave is done; the rejoin's predecessor is still running, so it is killed
    got = d.poll(now)
    assert got == [ExpectExit(A6), Signal(A6, signal.SIGKILL)]
    assert [e["kind"] for e in c.enacted] == ["leave"]
    assert d.describe() == ["agent 6 rejoin: await exit"]
    c.on_exit(A6, -signal.SIGKILL, "", now + 0.01)
    assert d.poll(now + 0.01) == [] and d.describe() == ["agent 6 rejoin: await token"]
    assert d.poll(now + 0.5) == []
    token(c, 6, False, now + 0.6)
    (sp,) = d.poll(now + 0.6)
    assert sp == Spawn(Incarnation(6, 1, start_round=15000, epoch=c.epoch, resume=True))
    assert c.views[6].incarnation == 1 and d.finished and not c.pending_events
    assert [e["kind"] for e in c.enacted] == ["leave", "rejoin"]


def test_a_rejoin_spawns_after_its_waits_even_if_the_token_never_goes() -> None:
    """Bounded waits: the predecessor's exit EXIT_WAIT s, its token TOKEN_WAIT s more."""
    c, d = drilled("fig6_leave_rejoin")
    paused(c, T0)
    d.poll(T0)
    d.poll(T0)
    assert d.poll(T0 + drills.EXIT_WAIT - 0.1) == []
    assert d.poll(T0 + drills.EXIT_WAIT + 0.1) == []  # the exit wait is over: the token's
    assert d.poll(T0 + drills.EXIT_WAIT + drills.TOKEN_WAIT) == []
    (sp,) = d.poll(T0 + drills.EXIT_WAIT + drills.TOKEN_WAIT + 0.2)
    assert isinstance(sp, Spawn) and sp.incarnation.start_round == 15000


def test_a_broken_rule_spawns_under_the_old_token() -> None:
    """What the fault campaign must catch (tests/sim/test_simworld.py): with the token wait
    switched off, the new incarnation starts while the old token is still up."""
    c = live_core(scenario("fig6_leave_rejoin"))
    c.pending_events = True
    c.start(T0)
    d = Drills(c, Knobs(await_token=False))
    paused(c, T0)
    d.poll(T0)
    d.poll(T0)
    c.on_exit(A6, -signal.SIGKILL, "", T0)
    assert not c.token_gone(6)
    (sp,) = d.poll(T0)
    assert isinstance(sp, Spawn)


def test_a_restart_backs_off_waits_for_the_token_and_resumes() -> None:
    sc = scenario("rt_dat_six", **{"run.restart.policy": "on-failure",
                                   "run.restart.max_restarts": 2, "run.restart.backoff": 0.25})
    c = live_core(sc)
    c.start(T0)
    d = Drills(c)
    (r,) = c.on_exit(Role.of_agent(2), 1, "Traceback", T0 + 0.1)
    d.restart(r, T0 + 0.1)
    assert d.due(T0 + 0.1) == T0 + 0.35
    assert d.poll(T0 + 0.3) == [] and d.describe() == ["agent 2 restart: back-off"]
    assert d.poll(T0 + 0.4) == [] and d.describe() == ["agent 2 restart: await token"]
    token(c, 2, False, T0 + 0.5)
    (sp,) = d.poll(T0 + 0.5)
    assert sp == Spawn(Incarnation(2, 1, epoch=c.epoch, resume=True))
    assert c.enacted[-1]["kind"] == "restart" and c.restarting == 0


def test_stopping_drops_a_decided_restart() -> None:
    sc = scenario("rt_dat_six", **{"run.restart.policy": "on-failure"})
    c = live_core(sc)
    c.start(T0)
    d = Drills(c)
    (r,) = c.on_exit(Role.of_agent(2), 1, "", T0)
    d.restart(r, T0)
    assert c.restarting == 1 and not c.done()
    d.stop()
    assert c.restarting == 0 and d.poll(T0 + 10) == []


def test_real_time_rejoin_starts_early_and_is_adopted_at_its_instant() -> None:
    """fig6_crash_rt: agent 6 SIGKILLed at its instant; the rejoin's process is started
    PRESPAWN_S early and becomes agent 6's at the rejoin instant."""
    c, d = drilled("fig6_crash_rt")
    steps = drill_plan(c)
    crash = next(s for s in steps if s.transition and s.transition.kind == "crash")
    early = next(s for s in steps if s.what == "prespawn")
    rejoin = next(s for s in steps if s.what == "event" and s.transition
                  and s.transition.kind == "rejoin")
    assert c.epoch is not None
    assert d.poll(c.epoch + crash.t - 0.01) == []
    assert d.poll(c.epoch + crash.t) == [ExpectExit(A6), Signal(A6, signal.SIGKILL)]
    c.on_exit(A6, -signal.SIGKILL, "", c.epoch + crash.t)
    (sp,) = d.poll(c.epoch + early.t)
    assert sp.early and sp.incarnation.inc == 1 and sp.incarnation.start_at == rejoin.t
    assert d.poll(c.epoch + rejoin.t) == [Adopt(6, 1)]
    assert c.views[6].incarnation == 1 and d.finished


def test_real_time_leave_and_partition_are_commands_at_their_instant() -> None:
    ev = ('[{"t": 1.0, "kind": "leave", "agents": [3]}, '
          '{"t": 2.0, "kind": "partition", "agents": [4]}]')
    import json

    c, d = drilled("rt_dat_six", events=json.loads(ev))
    assert c.epoch is not None
    assert d.poll(c.epoch + 1.0) == [ExpectExit(Role.of_agent(3)), Send("leave", 3)]
    assert d.poll(c.epoch + 2.0) == [Send("partition", 4)]
    assert d.finished and d.tasks == [] and State.DONE.value == "done"
