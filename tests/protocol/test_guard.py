"""The guard one message cannot turn: an agent's and the supervisor's message handlers fed
hostile messages directly (no processes: the handlers are plain functions of their input)."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import numpy as np
import pytest

from dat_mesh.errors import RuntimeFailure, WireError
from dat_mesh.net.transport import MemoryBus, MemoryTransport
from dat_mesh.procs.agent import CTRL_VALID_MAX, EST_AHEAD, Agent, AgentConfig
from dat_mesh.protocol import identity as ident
from dat_mesh.protocol import wire
from dat_mesh.protocol.auth import INJECTOR, SUPERVISOR, RunSecrets, load_keyring, write_keys
from dat_mesh.protocol.channels import RunChannels
from dat_mesh.protocol.keyexpr import RunKeys
from tests.conftest import scenario

RUN = "guard"
K = RunKeys(RUN)


def _keys(tmp_path: Path, sc, run: str = RUN) -> tuple[RunSecrets, Path]:
    sec = RunSecrets.new(run)
    write_keys(tmp_path / "creds", sec, RunChannels.of_scenario(sc))
    return sec, tmp_path / "creds"


def _agent(sc, agent: int = 4, keyring=None) -> Agent:
    cfg = AgentConfig(agent=agent, run=RUN, scenario=sc)
    if keyring is not None:
        cfg.keyring = keyring
    return Agent(cfg, MemoryTransport(MemoryBus()))


def _est(sender: int, k: int, seq: int, x: float = 0.1, inc: int = 0, t: float | None = None,
         p: int = 1) -> bytes:
    return wire.encode_estimate(sender, k, k * 0.001 if t is None else t, seq, [x] * p, inc)


def _sealed(sec: RunSecrets, sender: str, key: str, payload: bytes, to: list[str]) -> bytes:
    kr = sec.keyring(sender)
    kr.set_recipients(key, to)
    return kr.seal(key, payload)


# --- lock-step windows and the sequence guard ---------------------------------------------------
def test_far_future_round_and_absurd_seq_are_dropped_and_never_displace_genuine() -> None:
    ag = _agent(scenario("fig4_ad_dat"))
    nb = ag.all_nbrs[0] + 1
    key = K.est(nb)
    ag.on_estimate(key, _est(nb, 1000, 1), "put")  # the attack that stopped a run at its round
    assert ag.drops.count("window") == 1 and 1000 not in ag.est[nb - 1]
    ag.on_estimate(key, _est(nb, 0, 1), "put")  # genuine
    assert 0 in ag.est[nb - 1] and ag.msgs["est_in"] == 1
    ag.on_estimate(key, _est(nb, 0, 2**63), "put")  # the other one
    assert ag.drops.count("jump") == 1
    ag.on_estimate(key, _est(nb, 0, 2), "put")  # a genuine re-send still gets in
    assert ag.msgs["est_in"] == 2 and ag.drops.total == 2
    # an absurd seq as the very first message holds for its own round only
    nb2 = ag.all_nbrs[1] + 1
    ag.on_estimate(K.est(nb2), _est(nb2, 0, 2**62), "put")
    ag.on_estimate(K.est(nb2), _est(nb2, 1, 2), "put")
    assert 1 in ag.est[nb2 - 1]
    ag.on_estimate(key, _est(nb, EST_AHEAD, 3), "put")  # a few rounds ahead is in the window
    assert EST_AHEAD in ag.est[nb - 1]
    stored = sum(len(v) for v in ag.est.values())
    for i in range(1000):  # a flood of far rounds stores nothing
        ag.on_estimate(key, _est(nb, 10 + EST_AHEAD + i, 10 + i), "put")
    assert sum(len(v) for v in ag.est.values()) == stored


def test_a_claimed_rejoin_does_not_turn_a_live_neighbour_stale() -> None:
    ag = _agent(scenario("fig4_ad_dat"))
    nb = ag.all_nbrs[0] + 1
    key = K.est(nb)
    ag.on_estimate(key, _est(nb, 0, 1), "put")
    ag.on_estimate(key, _est(nb, 1, 2, inc=10**9), "put")
    ag.on_estimate(key, _est(nb, 1, 2, inc=1), "put")
    assert ag.drops.count("jump") == 2
    ag.k = 1
    ag.on_estimate(key, _est(nb, 1, 2), "put")
    assert 1 in ag.est[nb - 1]


def test_realtime_age_is_the_arrival_not_the_senders_t() -> None:
    ag = _agent(scenario("rt_dat_six"))
    nb = ag.all_nbrs[0] + 1
    before = time.monotonic()
    ag.on_estimate(K.est(nb), _est(nb, 0, 1, t=1e9), "put")  # "fresh forever", it claimed
    arrived, _, _ = ag.latest[nb - 1]
    assert before <= arrived <= time.monotonic()
    ag.on_estimate(K.est(nb), _est(nb, ag.rt_window + 5, 2), "put")  # far from our tick
    assert ag.drops.count("window") == 1


# --- control channel ------------------------------------------------------------------------------
def _ctrl(target: int, k: int, seq: int, valid_for: float = 0.25) -> bytes:
    return wire.encode(wire.Control.model_construct(
        v=1, sender="injector", target=target, k=k, t=k * 0.005, seq=seq, d=[1.0], valid_for=valid_for,
        active=True))


def test_control_only_where_the_scenario_injects_and_validity_capped() -> None:
    sc = scenario("rt_dat_six", **{"run.injectable": [2]})
    other = _agent(sc, agent=3)
    other.on_control(K.ctrl(3), _ctrl(3, 0, 1), "put")
    assert other.drops.count("not_target") == 1 and other.ctrl_latest is None
    two = _agent(sc, agent=2)
    two.on_control(K.ctrl(2), _ctrl(2, 0, 1, valid_for=1e9), "put")
    assert two.ctrl_latest is not None and two.ctrl_latest[1] == CTRL_VALID_MAX
    two.on_control(K.ctrl(2), _ctrl(2, 10**6, 2), "put")  # far from our tick
    assert two.drops.count("window") == 1


def test_lockstep_control_values_kept_within_their_window() -> None:
    ag = _agent(scenario("fig4_ad_dat"), agent=1)  # every agent is a target in Fig. 4
    ag.on_control(K.ctrl(1), _ctrl(1, 10**7, 1), "put")
    assert ag.drops.count("window") == 1 and not ag.ctrl


# --- commands -------------------------------------------------------------------------------------
def _cmd(cmd: str, seq: int, **args) -> bytes:
    return wire.encode(wire.Command(seq=seq, t=0.0, cmd=cmd, args=args))


def test_forged_start_epoch_duplicates_and_unscheduled_membership_commands_refused() -> None:
    ag = _agent(scenario("fig4_ad_dat"))
    ag.on_command(K.cmd_all(), _cmd("start", 1, epoch=time.time() - 1e6), "put")
    assert not ag.started.is_set() and ag.drops.count("command") == 1
    ag.on_command(K.cmd(4), _cmd("leave", 2), "put")  # lock-step: membership is scheduled
    ag.on_command(K.cmd(4), _cmd("partition", 3), "put")
    assert not ag.leave_requested and not ag.partitioned and ag.drops.count("command") == 3
    ag.on_command(K.cmd_all(), _cmd("start", 4, epoch=time.time()), "put")
    assert ag.started.is_set()
    ag.on_command(K.cmd_all(), _cmd("start", 4, epoch=time.time()), "put")  # a replay
    assert ag.drops.count("duplicate") == 1


def test_realtime_membership_command_only_near_its_scheduled_event() -> None:
    sc = scenario("fig6_leave_rt")
    ev = next(e for e in sc.events if e.kind == "leave")
    ag = _agent(sc, agent=ev.agents[0])
    ag.cfg.epoch = time.time()  # run time 0: the leave is due at ev.t
    ag.on_command(K.cmd(ev.agents[0]), _cmd("leave", 1), "put")
    assert not ag.leave_requested and ag.drops.count("command") == 1
    ag.cfg.epoch = time.time() - ev.t
    ag.on_command(K.cmd(ev.agents[0]), _cmd("leave", 2), "put")
    assert ag.leave_requested


# --- authentication -------------------------------------------------------------------------------
def test_authenticated_agent_drops_forgeries_before_decoding(tmp_path: Path) -> None:
    sc = scenario("fig4_ad_dat")
    sec, creds = _keys(tmp_path, sc)
    ag = _agent(sc, keyring=load_keyring(creds / "agent-4", RUN))
    nb = ag.all_nbrs[0] + 1
    key = K.est(nb)
    genuine = _sealed(sec, ident.agent(nb), key, _est(nb, 0, 1), ["agent-4", SUPERVISOR])
    bare = _est(nb, 0, 2, x=9.0)
    # agent 3's own keys cannot speak for another agent: it has no key agent-5>agent-4
    other = 5 if nb == 3 else 3
    rogue = load_keyring(creds / ident.agent(other), RUN)
    assert rogue.key(ident.agent(nb), "agent-4") is None
    spoof_kr = load_keyring(creds / ident.agent(other), RUN)
    spoof_kr.set_recipients(key, ["agent-4"])  # seals with agent-<other>'s pair key
    spoof = spoof_kr.seal(key, _est(nb, 0, 3, x=9.0))
    old_sec = RunSecrets.new(RUN)  # a run that reused the run id: replay its messages
    replay = _sealed(old_sec, ident.agent(nb), key, _est(nb, 0, 4, x=9.0), ["agent-4"])
    tampered = bytearray(genuine)
    tampered[-3] ^= 0x01
    hostile = [bare, spoof, replay, bytes(tampered), b"\xdaM\x05", b"\xdaM\xff" + bytes(40),
               b"\x00" * 2_000_000]
    for p in hostile:
        ag.on_estimate(key, p, "put")
    assert ag.drops.count("auth") == len(hostile) and not ag.est[nb - 1]
    ag.on_estimate(key, genuine, "put")
    assert np.array_equal(ag.est[nb - 1][0], [0.1])
    # a forged stop on cmd/all (no supervisor key) is dropped and changes nothing
    ag.on_command(K.cmd_all(), _cmd("stop", 1), "put")
    assert not ag.stop_requested.is_set() and ag.drops.count("auth") == len(hostile) + 1


def test_keyring_checks_cost_little_on_a_hostile_2mb_payload(tmp_path: Path) -> None:
    sc = scenario("fig4_ad_dat")
    _, creds = _keys(tmp_path, sc)
    kr = load_keyring(creds / "agent-4", RUN)
    with pytest.raises(WireError) as ei:
        kr.open(K.est(3), b"\xdaM\x01" + bytes(20) + b"\x91" * 2_000_000)
    assert ei.value.reason == "auth"
    with pytest.raises(WireError):
        kr.open("dat/another-run/est/3", b"\xdaM\x00")


def test_keys_files_hold_only_their_own_pairs(tmp_path: Path) -> None:
    sc = scenario("fig4_ad_dat")
    _, creds = _keys(tmp_path, sc)
    kr = load_keyring(creds / "agent-3", RUN)
    assert kr.master is None
    assert all("agent-3" in (s, r) for s, r in kr.pairs)
    assert (creds / "agent-3" / "keys.json").stat().st_mode & 0o077 == 0
    sup = load_keyring(creds / "supervisor", RUN)
    assert sup.master is not None
    with pytest.raises(Exception, match="not 'x'"):
        load_keyring(creds / "agent-3", "x")


# --- stall ----------------------------------------------------------------------------------------
def test_a_lockstep_round_that_never_completes_fails_naming_whom_it_waits_for() -> None:
    sc = scenario("fig4_ad_dat", **{"run.stall_timeout": 0.3, "injections": []})
    ag = _agent(sc)

    async def go() -> None:
        ag.alive.update(ag.all_nbrs)
        await ag.run_lockstep()

    with pytest.raises(RuntimeFailure, match=r"round 0 stalled .* waiting for agents \[2, 3, 5, 6\]"):
        asyncio.run(asyncio.wait_for(go(), 30))


# --- the supervisor -------------------------------------------------------------------------------
def _supervisor(tmp_path: Path, sc, secure: bool = False):
    from dat_mesh.procs.supervisor import RunOptions, Supervisor

    sup = Supervisor(sc, RunOptions(scenario_path=Path("x.toml"), out=tmp_path, run_id=RUN,
                                    insecure=not secure), "")
    sup.creds = sup._credentials()
    sup._set_up_keys()
    return sup


def _tel(agent: int, k0: int, k1: int, seq: int) -> bytes:
    rows = [wire.TelemetryRow.model_construct(k=k, t=k * 0.001, z=[0.0], x=[0.0], phi=[0.0],
                                              u=[0.0], d=[0.0], nbrs=[]) for k in range(k0, k1)]
    return wire.encode(wire.Telemetry.model_construct(v=1, sender=agent, seq=seq, inc=0, rows=rows))


def test_supervisor_refuses_telemetry_beyond_the_runs_progress_and_forged_stops(tmp_path: Path) -> None:
    sc = scenario("fig4_ad_dat", **{"signals.dim": 1, "signals.preset": "random",
                                    "law.kind": "dat", "law.observer": None, "injections": []})
    sup = _supervisor(tmp_path, sc)
    for a in range(1, 7):
        sup.on_sample(K.tel(a), _tel(a, 0, 100, 1), "put")
    sup.on_sample(K.tel(3), _tel(3, sc.n_rounds - 900, sc.n_rounds, 2), "put")  # far ahead
    assert sup.drops.count("ahead") == 1 and sup.views[3].rounds == 100  # not believed
    st = wire.encode(wire.Status.model_construct(v=1, sender=3, seq=1, t=0.0, inc=0, state="stopped",
                                                 rounds=0, drops={}, msgs={}, lateness={}, detail=""))
    sup.on_sample(K.status(3), st, "put")

    from dat_mesh.engine.supervisor import Role

    for a in range(1, 7):  # spawned processes that run on
        sup.core.on_spawn(Role.of_agent(a), 1000 + a)
    sup.core.pending_events = False
    assert not sup.done()
    sup.on_sample(K.cmd_all(), _cmd("stop", 99), "put")  # nobody here sent it
    forged = [i for i in sup.intrusions if i["reason"] == "forged"]
    assert forged and forged[0]["applied"]
    summary = {"simulator": {"max_abs_diff_x": 0.0}, "verdict": "pass"}
    sup.judge_integrity(summary)
    assert summary["verdict"] == "fail" and "did not send" in summary["verdict_reasons"][0]


def test_secure_supervisor_counts_unauthenticated_messages_as_denied(tmp_path: Path) -> None:
    sc = scenario("fig4_ad_dat")
    sup = _supervisor(tmp_path, sc, secure=True)
    sup.on_sample(K.cmd_all(), _cmd("stop", 99), "put")
    sup.on_sample(K.tel(3), _tel(3, 0, 10, 1), "put")
    assert sup.drops.count("auth") == 2 and sup.views[3].latest is None
    assert sup.intrusions and not any(i["applied"] for i in sup.intrusions)
    summary = {"simulator": {"max_abs_diff_x": 0.0}, "verdict": "pass"}
    sup.judge_integrity(summary)
    assert summary["verdict"] == "pass" and summary["security"]["mode"] == "mtls-acl"
    assert summary["security"]["message_auth"]
    assert sup.auth.key(INJECTOR, SUPERVISOR) is not None


def test_a_second_different_value_for_a_round_in_hand_is_equivocation() -> None:
    ag = _agent(scenario("fig4_ad_dat"))
    nb = ag.all_nbrs[0] + 1
    ag.on_estimate(K.est(nb), _est(nb, 0, 1, x=0.5), "put")
    ag.on_estimate(K.est(nb), _est(nb, 0, 2, x=5.5), "put")  # an insider's copy, later
    ag.on_estimate(K.est(nb), _est(nb, 0, 3, x=0.5), "put")  # a genuine re-send: fine
    assert ag.drops.count("equivocation") == 1 and np.array_equal(ag.est[nb - 1][0], [0.5])


# --- the lock-step fast path -----------------------------------------------------------------------
def test_fast_path_handlers_drop_and_accept_exactly_as_the_loop_handlers(tmp_path: Path) -> None:
    """The delivery-thread handler (on_estimate_direct) runs the same checks, in the same
    order, as the loop's: the same drops per reason and the same estimates kept; control
    values (on the loop in both) land in the same core."""
    sc = scenario("fig4_ad_dat")
    sec, creds = _keys(tmp_path, sc)
    loop_ag = _agent(sc, keyring=load_keyring(creds / "agent-4", RUN))
    fast_ag = _agent(sc, keyring=load_keyring(creds / "agent-4", RUN))
    nb = loop_ag.all_nbrs[0] + 1
    key = K.est(nb)

    def seal(p: bytes) -> bytes:
        return _sealed(sec, ident.agent(nb), key, p, ["agent-4", SUPERVISOR])

    ctrl_key = K.ctrl(4)
    inj = sec.keyring(INJECTOR)
    inj.set_recipients(ctrl_key, ["agent-4", SUPERVISOR])
    ctrl = wire.encode(wire.Control.model_construct(v=1, sender="injector", target=4, k=0, t=0.0,
                                                    seq=1, d=[0.5], valid_for=1.0, active=True))
    stream = [
        (key, seal(_est(nb, 0, 1))),  # genuine
        (key, _est(nb, 0, 2, x=9.0)),  # not sealed: auth
        (key, seal(_est(nb, 0, 3, x=9.0))),  # another value for the round: equivocation
        (key, seal(_est(nb, 1000, 4))),  # window
        (key, seal(_est(nb, 0, 2**63))),  # jump
        (key, seal(b"\x93\x01\x02")),  # authenticated garbage: decoding refuses it
        (K.est(5 if nb != 5 else 3), seal(_est(nb, 0, 5))),  # sealed for another key: auth
        (ctrl_key, inj.seal(ctrl_key, ctrl)),  # a control value
        (ctrl_key, ctrl),  # unsealed control: auth
    ]
    for k, p in stream:
        if "/ctrl/" in k:
            loop_ag.on_control(k, p, "put")
            fast_ag.on_control(k, p, "put")
        else:
            loop_ag.on_estimate(k, p, "put")
            fast_ag.on_estimate_direct(k, p, "put")
    assert not fast_ag._inbox  # taken in at once: nobody else held the lock
    assert fast_ag.drops.as_dict() == loop_ag.drops.as_dict()
    assert {"auth", "equivocation", "window", "jump"} <= set(fast_ag.drops.as_dict())
    assert fast_ag.est == loop_ag.est and fast_ag.est[nb - 1][0].tolist() == [0.1]
    assert {k: v.tolist() for k, v in fast_ag.ctrl.items()} == {0: [0.5]}
    assert fast_ag.msgs == loop_ag.msgs


def test_injector_control_bytes_are_the_models() -> None:
    """The injector builds its control values as plain maps: the same bytes as encoding the
    Control model, which the agents' decoder accepts."""
    from dat_mesh.procs.injector import Injector, InjectorConfig

    sc = scenario("fig4_ad_dat")

    class Capture(MemoryTransport):
        def __init__(self) -> None:
            super().__init__(MemoryBus())
            self.sent: list[tuple[str, bytes]] = []

        def put(self, key: str, payload: bytes) -> None:
            self.sent.append((key, payload))

    tr = Capture()
    inj = Injector(InjectorConfig(run=RUN, scenario=sc), tr)
    sends = inj.pacing.on_token(2)  # the first window of agent 3
    inj.send_rounds(sends)
    assert len(tr.sent) == len(sends) == 1024 // wire.CTRL_SPAN_MAX and tr.sent[0][0] == K.ctrl(3)
    for j in (0, 1, len(sends) - 1):
        a, k, d = sends[j]
        want = wire.encode(wire.Control.model_construct(
            v=1, sender="injector", target=a + 1, k=k, t=k * sc.run.dt, seq=j + 1,
            d=d.ravel().tolist(), valid_for=1.0, active=True, span=len(d)))
        assert tr.sent[j][1] == want
        got = wire.decode_control(tr.sent[j][1], key_agent=3, dim=1)
        assert got.k == k and got.span == wire.CTRL_SPAN_MAX and got.rows(1) == d.tolist()
    one = wire.Control.model_construct(v=1, sender="injector", target=3, k=0, t=0.0, seq=1,
                                       d=[0.5], valid_for=1.0, active=True, span=1)
    inj.send(2, 0, 0.0, np.array([0.5]), 1.0)  # one round: no span field, as before windows
    assert tr.sent[-1][1] == wire.encode(one.model_copy(update={"seq": inj.seq}))
    tr.close()


def test_a_burst_of_membership_changes_sends_one_run_descriptor(tmp_path: Path) -> None:
    """Each token that comes or goes after the start re-publishes the run descriptor (the
    scenario and the live graph, sealed): the tokens of 10,000 hosted agents came by the
    thousand, and a descriptor each held the supervisor's loop for minutes. A burst handled
    in one turn of the loop sends one, once the loop is free; the next burst another."""
    sup = _supervisor(tmp_path, scenario("fig4_ad_dat"))
    sent: list[float] = []
    sup.publish_meta = lambda: sent.append(time.monotonic())  # type: ignore[method-assign]
    sup.core.started = True

    async def go() -> None:
        for k in range(50):
            for a in range(1, 7):
                sup.on_liveliness(f"dat/{RUN}/alive/agent/{a}/s{k % 2}", k % 2 == 0)
        assert sent == []  # nothing yet: the loop is busy with the burst
        await asyncio.sleep(0)
        assert len(sent) == 1
        sup.on_liveliness(f"dat/{RUN}/alive/agent/1/s0", False)  # agent 1 gone
        await asyncio.sleep(0)
        assert len(sent) == 2

    asyncio.run(asyncio.wait_for(go(), 30))
