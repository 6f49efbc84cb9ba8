"""The supervisor's core with no processes: events in (messages, tokens, exits, the time),
decisions and actions out."""

from __future__ import annotations

import signal

import msgpack
import pytest

from dat_mesh.engine.supervisor import (
    INJECTOR_ROLE,
    Abort,
    Finished,
    Progress,
    PublishMeta,
    Restart,
    Role,
    SupervisorCore,
)
from dat_mesh.protocol import wire
from tests.conftest import scenario

RUN = "core"
T0 = 1_700_000_000.0  # a wall time: the core reads no clock, every event says when


def fig4(**over: object):
    return scenario("fig4_ad_dat", **{"run.duration": 2.0, **over})


def tel(agent: int, k0: int, k1: int, seq: int = 1, nbrs: list[int] | None = None) -> bytes:
    rows = [wire.TelemetryRow.model_construct(k=k, t=k * 0.001, z=[0.0], x=[1.0], phi=[1.0],
                                              u=[0.0], d=[0.0], dhat=[0.0], nbrs=nbrs or [])
            for k in range(k0, k1)]
    return wire.encode(wire.Telemetry.model_construct(v=1, sender=agent, seq=seq, inc=0, rows=rows))


def status(agent: int, state: wire.AgentState = "running", rounds: int = 0, seq: int = 1,
           drops: dict[str, int] | None = None, **typed: object) -> bytes:
    return wire.encode(wire.Status.model_construct(
        v=1, sender=agent, seq=seq, t=0.0, inc=0, state=state, rounds=rounds,
        drops=drops or {}, msgs={}, lateness={}, detail="", **typed))


def progress(c: SupervisorCore, k: int, seq0: int = 1) -> None:
    """Every agent's telemetry up to round k, batch by batch as a lock-step run sends it."""
    for s, k0 in enumerate(range(0, k, 100)):
        for a in c.views:
            c.on_sample(c.keys.tel(a), tel(a, k0, min(k, k0 + 100), seq=seq0 + s), T0)


def cmd(c: str, seq: int) -> bytes:
    return wire.encode(wire.Command(seq=seq, t=0.0, cmd=c))  # type: ignore[arg-type]


def live_core(sc, spawns: bool = True) -> SupervisorCore:
    """A core whose agents are all live, running and (when spawned) have a process."""
    c = SupervisorCore(sc, RUN, spawns=spawns)
    for a in c.views:
        c.on_token(c.keys.alive_agent(a), True, T0)
        c.on_sample(c.keys.status(a), status(a), T0)
        if spawns:
            c.on_spawn(Role.of_agent(a), 100 + a)
    c.pending_events = False
    return c


# ------------------------------------------------------------------------- roles
def test_roles_are_typed_and_named_for_people() -> None:
    assert Role.of_agent(3).is_agent and Role.of_agent(3).number == 3
    assert Role.of_agent(3).label == "agent 3" and str(INJECTOR_ROLE) == "injector"
    assert not Role.companion("insider").is_agent and Role.companion("insider").label == "insider"
    assert Role.of_agent(3) == Role.of_agent(3) and Role.of_agent(3) != Role.of_agent(4)


# ------------------------------------------------------------------------- messages
def test_telemetry_and_status_beyond_the_runs_progress_are_not_believed_for_progress() -> None:
    """A sampled row or status for rounds the run cannot have reached is not believed for
    progress; whether it lies is the evidence's to say (no intrusion here: a rejoining agent's
    own status was taken for one)."""
    c = live_core(fig4())
    for a in c.views:
        assert c.on_sample(c.keys.tel(a), tel(a, 0, 100), T0) is not None
    assert all(v.rounds == 100 for v in c.views.values())
    # lock-step: nobody can be further than n rounds plus two batches past the others
    limit = c.telemetry_limit(3, T0)
    assert limit == 100 + 2 * wire.TEL_BATCH + 6
    c.on_sample(c.keys.tel(3), tel(3, limit - 9, limit + 2, seq=2), T0)  # up to limit + 1
    c.on_sample(c.keys.status(3), status(3, "stopped", rounds=limit + 2, seq=2), T0)
    assert c.drops.count("ahead") == 2 and c.views[3].rounds == 100
    assert c.views[3].state == "running"  # the refused status changed nothing
    assert c.intrusions == []
    # a status within reach is believed
    c.on_sample(c.keys.status(3), status(3, "running", rounds=150, seq=3), T0)
    assert c.views[3].rounds == 150


def test_a_supervisor_that_fell_behind_believes_telemetry_again() -> None:
    """Its intake paused (a loaded machine) while the agents ran on: when the batches come in,
    every agent's is past what the others' believed rows show. The others' claims bound the
    limit, so the first batch taken in lifts it for the rest; with believed rows alone every
    batch was refused from then on (a lock-step Fig. 6 run under load stopped believing at
    its leave round, 2,539 batches refused)."""
    c = live_core(fig4())
    for a in c.views:
        c.on_sample(c.keys.tel(a), tel(a, 0, 100), T0)
    for s, k0 in enumerate(range(700, 1000, 100)):  # 600 rounds later, in sending order
        for a in c.views:
            c.on_sample(c.keys.tel(a), tel(a, k0, k0 + 100, seq=2 + s), T0)
    assert c.drops.count("ahead") == 1  # the first batch after the pause, agent 1's
    assert all(v.top == 999 for v in c.views.values())
    assert c.views[2].latest is not None and c.views[2].latest.k == 999
    # an agent's own claim does not raise its own limit: alone, far ahead, it is refused
    c.on_sample(c.keys.tel(3), tel(3, 5000, 5100, seq=9), T0)
    c.on_sample(c.keys.tel(3), tel(3, 5100, 5200, seq=10), T0)
    assert c.drops.count("ahead") == 3 and c.views[3].top == 999


def test_real_time_telemetry_limit_is_the_tick_due_now_plus_a_second() -> None:
    sc = scenario("rt_dat_six")
    c = live_core(sc)
    h = sc.run.dt
    assert c.telemetry_limit(1, T0) == -1  # before the start nothing can be reported
    epoch = c.start(T0)
    assert epoch == pytest.approx(T0 + 0.3)
    now = epoch + 2.0
    assert c.telemetry_limit(1, now) == int(3.0 / h)
    k_ok = int(2.5 / h)
    assert c.on_sample(c.keys.tel(1), tel(1, k_ok - 5, k_ok, nbrs=[2]), now) is not None
    assert c.views[1].rounds == k_ok
    c.on_sample(c.keys.tel(1), tel(1, int(3.5 / h), int(3.5 / h) + 5, seq=2), now)
    assert c.drops.count("ahead") == 1 and c.views[1].rounds == k_ok


def test_commands_and_meta_it_did_not_send_are_intrusions_that_reached_the_agents() -> None:
    c = live_core(fig4())
    key, msg = c.command("start", None, T0, epoch=T0)
    c.on_sample(key, wire.encode(msg), T0)  # our own, heard back
    mkey, meta = c.meta(T0, scenario_text="", endpoint="tcp/x", overrides_json="{}")
    c.on_sample(mkey, wire.encode(meta), T0)
    assert c.intrusions == []
    c.on_sample(c.keys.cmd_all(), cmd("stop", 99), T0)
    c.on_sample(c.keys.cmd_all(), cmd("stop", 100), T0)
    (item,) = c.intrusions
    assert item["reason"] == "forged" and item["applied"] and item["count"] == 2
    summary = {"simulator": {"max_abs_diff_x": 0.0}, "verdict": "pass"}
    c.judge_integrity(summary, {"mode": "insecure"}, [], [], [])
    assert summary["verdict"] == "fail" and summary["marked"]
    assert "did not send reached the agents" in summary["verdict_reasons"][0]
    (item,) = summary["intrusions"]
    assert item["sender"] == "supervisor" and item["receivers"] == ["supervisor"]


def test_meta_carries_the_live_agents_and_their_induced_edges() -> None:
    c = SupervisorCore(fig4(), RUN)
    for a in (1, 2, 3):
        c.on_token(c.keys.alive_agent(a), True, T0)
    _, m = c.meta(T0, scenario_text="x", endpoint="e", overrides_json="{}")
    assert m.live == [1, 2, 3]
    assert {tuple(e) for e in m.edges} <= {(i, j) for i in (1, 2, 3) for j in (1, 2, 3)}
    _, m2 = c.meta(T0, scenario_text="x", endpoint="e", overrides_json="{}")
    assert m2.seq == m.seq + 1


def test_token_changes_ask_for_the_meta_after_the_start_and_the_injector_is_lost() -> None:
    c = live_core(fig4())
    assert c.on_token(c.keys.alive_agent(2), False, T0) == []  # before the start: nothing
    assert c.views[2].alive is False
    c.start(T0)
    assert c.on_token(c.keys.alive_agent(2), True, T0 + 1) == [PublishMeta()]
    assert c.events_log[-1] == {"t": 1.0, "agent": 2, "event": "alive"}
    c.on_token(c.keys.alive_injector(), True, T0 + 1)
    c.on_token(c.keys.alive_injector(), False, T0 + 2)
    assert c.injector.lost and c.injector.lost_at == 2.0
    c.stopping = True
    assert c.on_token(c.keys.alive_agent(2), False, T0 + 3) == []


def test_an_old_status_without_the_typed_fields_still_decodes() -> None:
    """Recordings made before halt / halt_round / ctrl_wait / equivocators existed."""
    old = msgpack.packb({"v": 1, "sender": 2, "seq": 1, "t": 0.0, "inc": 0, "state": "stopped",
                         "rounds": 7, "drops": {}, "msgs": {"ctrl_wait": 5}, "lateness": {},
                         "detail": "leave at round 7"})
    m = wire.decode_status(old, key_agent=2)
    assert m.halt is None and m.halt_round is None and m.equivocators == [] and m.ctrl_wait is None


# ------------------------------------------------------------------------- decisions
def test_a_pause_is_the_typed_round_not_words_in_the_detail() -> None:
    c = live_core(scenario("fig6_leave_rejoin"))
    progress(c, 6000)
    words = wire.encode(wire.Status.model_construct(
        v=1, sender=6, seq=5, t=0.0, inc=0, state="stopped", rounds=6000, drops={}, msgs={},
        lateness={}, detail="crash at round 6000"))
    c.on_sample(c.keys.status(6), words, T0)
    assert not c.paused(6, 6000)  # the detail is for people
    c.on_sample(c.keys.status(6), status(6, "stopped", rounds=6000, seq=6, halt="crash",
                                         halt_round=6000), T0)
    assert c.paused(6, 6000) and not c.paused(6, 5999)


def test_a_stopped_status_is_believed_only_from_a_process_that_may_stop() -> None:
    c = live_core(fig4())
    for a in c.views:
        c.on_sample(c.keys.status(a), status(a, "stopped", rounds=0, seq=2), T0)
    assert not c.done()  # spawned processes that run on: a status can be forged
    for a in c.views:
        c.expect_exit(Role.of_agent(a))
    assert c.done()  # a drill stops them (its pause before SIGKILL / SIGSTOP)
    attached = live_core(fig4(), spawns=False)  # processes started by hand
    for a in attached.views:
        attached.on_sample(attached.keys.status(a), status(a, "stopped", seq=2), T0)
    assert attached.done()
    attached.pending_events = True  # the drills are not through
    assert not attached.done()


def test_the_horizon_or_an_ended_process_finishes_an_agent() -> None:
    sc = fig4()
    c = live_core(sc)
    K = sc.n_rounds
    progress(c, K)
    assert c.done()  # every row of the horizon is in
    c = live_core(sc)
    progress(c, K - 100)
    for a in range(1, 6):
        c.on_sample(c.keys.status(a), status(a, "stopped", rounds=K, seq=2), T0)
    assert not c.done() and isinstance(c.assess(T0, 60.0), Progress)
    assert c.on_exit(Role.of_agent(6), -signal.SIGKILL, "", T0) == []  # not expected: a failure
    assert [f.as_dict()["role"] for f in c.failures] == ["agent 6"]
    assert c.done() and isinstance(c.assess(T0, 60.0), Finished)


def test_an_expected_exit_and_a_done_agent_are_nobodys_failure() -> None:
    c = live_core(fig4())
    c.expect_exit(Role.of_agent(2))
    assert c.on_exit(Role.of_agent(2), -signal.SIGKILL, "", T0) == []
    c.on_sample(c.keys.status(3), status(3, "stopped", seq=2), T0)
    assert c.on_exit(Role.of_agent(3), 0, "", T0) == []  # it said it stopped, then exit 0
    c.on_spawn(Role.companion("rogue"), 99, expected_exit=True)
    assert c.on_exit(Role.companion("rogue"), 0, "", T0) == []
    assert c.failures == []


def test_a_crash_aborts_a_lock_step_run_without_events() -> None:
    c = live_core(fig4())
    assert c.on_exit(Role.of_agent(4), 1, "Traceback ...", T0) == []  # policy never
    got = c.assess(T0, 60.0)
    assert isinstance(got, Abort) and got.why.startswith("agent 4 died (exit 1)")
    assert "Traceback" in got.why


def test_the_injector_dying_is_a_failure_and_marks_it_lost() -> None:
    c = live_core(fig4())
    c.on_spawn(INJECTOR_ROLE, 50)
    c.on_exit(INJECTOR_ROLE, 1, "boom", T0)
    assert c.injector.lost and [f.as_dict()["role"] for f in c.failures] == ["injector"]


def test_restart_policy_decides_a_delayed_restart_with_a_new_incarnation() -> None:
    sc = scenario("rt_dat_six", **{"run.restart.policy": "on-failure",
                                   "run.restart.max_restarts": 2, "run.restart.backoff": 0.25})
    c = live_core(sc)
    c.start(T0)
    (r,) = c.on_exit(Role.of_agent(2), 1, "", T0 + 0.1)
    assert r == Restart(2, 0.25, 1)
    assert not c.done()  # a restart is on its way
    assert c.restarted(r, T0 + 0.5) == 1
    assert c.views[2].incarnation == 1 and c.views[2].state == "unknown"
    assert c.enacted[-1]["kind"] == "restart" and c.enacted[-1]["attempt"] == 1
    c.on_spawn(Role.of_agent(2), 202)
    (r2,) = c.on_exit(Role.of_agent(2), 1, "", T0 + 1)
    assert r2.delay == 0.5 and r2.attempt == 2  # doubling back-off
    c.restarted(r2, T0 + 2)
    c.on_spawn(Role.of_agent(2), 203)
    assert c.on_exit(Role.of_agent(2), 1, "", T0 + 3) == []  # max_restarts reached
    assert c.restarts == {2: 2}


def test_real_time_run_far_past_its_horizon_aborts() -> None:
    sc = scenario("rt_dat_six")
    c = live_core(sc)
    c.start(T0)
    assert isinstance(c.assess(T0 + 1.0, 60.0), Progress)
    got = c.assess(c.epoch + sc.run.duration + 61.0, 60.0)  # type: ignore[operator]
    assert isinstance(got, Abort) and "horizon by 60 s" in got.why


def test_progress_is_the_newest_round_every_running_agent_reported() -> None:
    c = live_core(fig4())
    for a in c.views:
        c.on_sample(c.keys.tel(a), tel(a, 0, 10 + a), T0)
    got = c.assess(T0, 60.0)
    assert isinstance(got, Progress) and got.k == 11 and got.K == c.sc.n_rounds
    assert "live 6/6" in got.info and c.current_error() == (10, 0.0)
    assert c.reached(10) and not c.reached(11)


# ------------------------------------------------------------------------- the verdict
def test_the_evidence_findings_and_reasons_mark_the_verdict() -> None:
    """What the evidence shows (tests/results/test_evidence.py) comes in as findings and
    reasons: a reason fails the verdict, a finding alone is listed."""
    c = live_core(fig4())
    finding = {"sender": "agent-3", "reason": "equivocation", "key": "k", "detail": "d",
               "count": 4, "applied": True, "t": 1.0, "receivers": ["agent-1"]}
    summary = {"simulator": {"max_abs_diff_x": 0.0}, "verdict": "pass"}
    c.judge_integrity(summary, {"mode": "mtls-acl"}, [finding], ["agent-3 sent two ..."], [])
    assert summary["intrusions"] == [finding]
    assert summary["verdict_reasons"] == ["agent-3 sent two ..."]
    assert summary["verdict"] == "fail" and summary["marked"]
    listed = {"simulator": {"max_abs_diff_x": 0.0}, "verdict": "pass"}
    c.judge_integrity(listed, {"mode": "mtls-acl"}, [{**finding, "applied": False}], [], [])
    assert listed["verdict"] == "pass" and len(listed["intrusions"]) == 1


def test_a_stop_by_command_before_the_horizon_and_a_lock_step_difference_fail_the_run() -> None:
    c = live_core(fig4())
    summary = {"simulator": {"max_abs_diff_x": 1e-3}, "verdict": "pass"}
    c.judge_integrity(summary, {}, [], [], [(5, 40, 99)])  # agent 5's own record: a stop at 40
    r = summary["verdict_reasons"]
    assert any("differs from the simulator" in x for x in r)
    assert any("agent 5: stopped by command at round 40" in x for x in r)
    clean = live_core(fig4())
    ok = {"simulator": {"max_abs_diff_x": 0.0}, "verdict": "pass"}
    clean.judge_integrity(ok, {"mode": "x"}, [], [], [(5, clean.sc.n_rounds, 1)])  # at the end
    assert ok["verdict"] == "pass" and "marked" not in ok and ok["verdict_reasons"] == []
    # our own early stop (the run was interrupted) is no forged one
    c2 = live_core(fig4())
    c2.interrupted = True
    s2 = {"simulator": {"max_abs_diff_x": 0.0}, "verdict": "pass"}
    c2.judge_integrity(s2, {}, [], [], [(5, 40, None)])
    assert s2["verdict"] == "pass"


def test_an_early_halt_by_our_own_final_stop_says_the_progress_claims_were_false() -> None:
    """The supervisor stops the run once every agent looks finished; an agent whose own record
    says that stop halted it before the horizon was ended on claims it never made (forged
    statuses or telemetry of an unauthenticated run): the verdict says so, and blames no
    forged command for it."""
    c = live_core(fig4())
    c.command("stop", 2, 0.0)  # a drill's stop of one agent is not the run's end
    assert c.final_stop is None
    c.stopping = True
    _, msg = c.command("stop", None, 0.0)
    c.command("stop", None, 0.0)  # sent again: the first is the one that ended the run
    assert c.final_stop == msg.seq
    s = {"simulator": {"max_abs_diff_x": 0.0}, "verdict": "pass"}
    c.judge_integrity(s, {}, [], [], [(1, 774, msg.seq), (2, 773, msg.seq), (3, 40, 10**6)])
    ours, forged = s["verdict_reasons"]
    assert s["verdict"] == "fail"
    assert ours.startswith("ended before the horizon on progress claims") and \
        "agent 1 at round 774" in ours and "agent 2 at round 773" in ours, ours
    assert "agent 3: stopped by command at round 40" in forged and "agent 1" not in forged


# ------------------------------------------------------------------------- the results
def test_the_results_layer_does_not_load_the_process_driver() -> None:
    import subprocess
    import sys

    code = ("import sys, dat_mesh.results.networked, dat_mesh.engine.supervisor; "
            "print(sorted(m for m in ('dat_mesh.procs.supervisor', 'dat_mesh.net.transport', 'zenoh', "
            "'dat_mesh.console') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                         check=True)
    assert out.stdout.strip() == "[]", out.stdout


def test_a_real_time_injector_ending_its_stream_at_the_horizon_is_no_loss() -> None:
    """Its stream ends at the horizon while agents may still be finishing (a busy machine):
    its token going and its exit 0 then are what was expected; a second before, a loss."""
    sc = scenario("rt_dat_six", **{"run.duration": 3.0})
    for t_end, lost in ((2.9, False), (2.0, True)):
        c = live_core(sc)
        c.on_spawn(INJECTOR_ROLE, 50)
        ep = c.start(T0)  # (the epoch a little ahead, in real time)
        c.on_token(c.keys.alive_injector(), True, ep + 0.1)
        c.on_token(c.keys.alive_injector(), False, ep + t_end)
        c.on_exit(INJECTOR_ROLE, 0, "", ep + t_end + 0.3)
        assert c.injector.lost is lost, t_end
        assert len(c.failures) == int(lost), c.failures
