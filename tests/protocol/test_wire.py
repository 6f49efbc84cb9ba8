"""Wire codec: every message round-trips; every malformed variant is rejected with its reason."""

from __future__ import annotations

import copy
import logging
import math
import random
import tracemalloc
from typing import Any

import msgpack
import numpy as np
import pytest
from pydantic import BaseModel

from dat_mesh.errors import ScenarioError, WireError
from dat_mesh.protocol import codec
from dat_mesh.protocol.keyexpr import KINDS, RunKeys, agent_of, kind_of, parse_key
from dat_mesh.protocol.wire import (
    DECODE_REASONS,
    DROP_REASONS,
    INC_JUMP,
    MAX_DIM,
    MODELS,
    SEQ_JUMP,
    SEQ_PER_ROUND,
    TEL_MAX_ROWS,
    Command,
    Control,
    DropCounter,
    Estimate,
    HostStatus,
    Meta,
    SequenceGuard,
    Status,
    Telemetry,
    TelemetryRow,
    decode,
    decode_estimate,
    decode_key,
    encode,
    encode_estimate,
    hostile_decode_bench,
    hostile_payloads,
    wire_microbench,
)

P = 2
ROW = TelemetryRow(
    k=3,
    t=0.03,
    z=[0.1, -0.2],
    x=[1.0, 2.0],
    phi=[0.9, 2.2],
    u=[0.0, 0.5],
    d=[0.0, 0.0],
    dhat=[0.01, 0.0],
    xhat=None,
    deltahat=None,
    nbrs=[2, 4],
)

# kind -> (message, key agent)
SAMPLES: dict[str, tuple[Any, int | None]] = {
    "est": (Estimate(sender=3, k=7, t=0.07, seq=12, inc=1, x=[0.5, -1.5]), 3),
    "ctrl": (Control(target=2, k=7, t=0.07, seq=4, d=[0.3, 0.0], valid_for=0.5), 2),
    "tel": (Telemetry(sender=3, seq=9, rows=[ROW, ROW.model_copy(update={"k": 4})]), 3),
    "cmd": (Command(seq=1, t=2.5, cmd="leave", args={"at": 3.0, "agents": [1, 2]}), None),
    "meta": (
        Meta(
            seq=0,
            t=0.0,
            run="r1",
            scenario='name = "fig6"\n[network]\nn = 6\n',
            start=1.7e9,
            edges=[(1, 2), (2, 3)],
            live=[1, 2, 3],
            info={"law": "ad-dat"},
        ),
        None,
    ),
    "status": (
        Status(
            sender=3,
            seq=5,
            t=1.0,
            state="running",
            rounds=100,
            drops={"stale": 2},
            msgs={"est_in": 500, "est_out": 100},
            lateness={"p50": 0.0002, "max": 0.004},
        ),
        3,
    ),
    "hstatus": (
        HostStatus(sender=1, seq=3, t=0.5, state="running", rounds=500, drops={"late": 4},
                   msgs={"blk_in": 1000}, out=[7, 9], out_round=[120, 300], equivocators=[2]),
        1,
    ),
}


def test_every_kind_has_a_sample() -> None:
    assert set(SAMPLES) == set(MODELS)


@pytest.mark.parametrize("kind", sorted(SAMPLES))
def test_round_trip(kind: str) -> None:
    msg, key_agent = SAMPLES[kind]
    payload = encode(msg)
    assert isinstance(payload, bytes)
    back = decode(kind, payload, key_agent=key_agent, dim=P)
    assert type(back) is type(msg)
    assert back == msg


@pytest.mark.parametrize("kind", sorted(SAMPLES))
def test_round_trip_through_the_key(kind: str) -> None:
    msg, key_agent = SAMPLES[kind]
    keys = RunKeys("r1")
    key = {
        "est": keys.est,
        "ctrl": keys.ctrl,
        "tel": keys.tel,
        "status": keys.status,
        "hstatus": keys.hstatus,
    }.get(kind)
    k = key(key_agent) if key else (keys.cmd_all() if kind == "cmd" else keys.meta("run"))
    assert decode_key(k, encode(msg), dim=P) == msg


def test_fast_encoders_match_the_model() -> None:
    x = [0.5, -1.5]
    ref = Estimate(sender=3, k=7, t=0.07, seq=12, inc=1, x=x)
    built = Estimate.model_construct(sender=3, k=7, t=0.07, seq=12, inc=1, x=x)
    assert encode(built) == encode(ref)
    assert encode_estimate(3, 7, 0.07, 12, x, inc=1) == encode(ref)
    # numpy input (what an agent holds) encodes to the same bytes
    assert encode_estimate(3, 7, 0.07, 12, np.array(x), inc=1) == encode(ref)
    arr = Estimate.model_construct(sender=3, k=7, t=0.07, seq=12, inc=1, x=np.array(x))
    assert decode_estimate(encode(arr), key_agent=3, dim=2) == ref


def test_estimate_xdot_is_optional_and_round_trips() -> None:
    """Lock-step estimates leave xdot out (the same bytes as before it existed); real-time
    ones carry it, validated like x (ints become floats)."""
    plain = encode_estimate(3, 7, 0.07, 12, [0.5, 1.0])
    assert b"xdot" not in plain and decode("est", plain, key_agent=3, dim=2).xdot is None
    assert encode(decode("est", plain, key_agent=3, dim=2)) == plain
    m = decode("est", encode_estimate(3, 7, 0.07, 12, [0.5, 1.0], 0, [2.5, -1]), key_agent=3, dim=2)
    assert m.xdot == [2.5, -1.0] and all(type(v) is float for v in m.xdot)
    assert decode("est", _est(xdot=None), key_agent=3, dim=2).xdot is None


def test_integers_are_accepted_as_floats() -> None:
    m = decode_estimate(encode_estimate(1, 0, 0, 0, [1, 2]), dim=2)
    assert m.t == 0.0 and m.x == [1.0, 2.0] and all(type(v) is float for v in m.x)


def _est(**over: Any) -> bytes:
    d: dict[str, Any] = {"v": 1, "sender": 3, "k": 7, "t": 0.07, "seq": 12, "inc": 0, "x": [0.5, 1.0]}
    d.update(over)
    return msgpack.packb({k: v for k, v in d.items() if v is not _MISSING})


_MISSING = object()
_CTRL = SAMPLES["ctrl"][0].__dict__
_CMD = SAMPLES["cmd"][0].__dict__
_TEL = encode(SAMPLES["tel"][0])


def _tel_with(**row_over: Any) -> bytes:
    d = msgpack.unpackb(_TEL)
    d["rows"][1].update(row_over)
    return msgpack.packb(d)


def _pack(base: dict[str, Any], **over: Any) -> bytes:
    return msgpack.packb({**base, **over})


REJECT = [
    # (id, kind, payload, key_agent, dim, reason)
    ("garbage", "est", b"\xc1\xff\x00garbage", 3, P, "undecodable"),
    ("empty", "est", b"", 3, P, "undecodable"),
    ("truncated", "est", _est()[:-3], 3, P, "undecodable"),
    ("trailing bytes", "est", _est() + b"\x00", 3, P, "undecodable"),
    ("not a map", "est", msgpack.packb([1, 3, 7]), 3, P, "undecodable"),
    ("bad utf-8", "est", b"\x81\xa2\xff\xfe\x01", 3, P, "undecodable"),
    ("version 2", "est", _est(v=2), 3, P, "version"),
    ("version true", "est", _est(v=True), 3, P, "version"),
    ("version str", "est", _est(v="1"), 3, P, "version"),
    ("version missing", "est", _est(v=_MISSING), 3, P, "schema"),
    ("nan x", "est", _est(x=[float("nan"), 1.0]), 3, P, "non_finite"),
    ("inf x", "est", _est(x=[1.0, float("inf")]), 3, P, "non_finite"),
    ("-inf t", "est", _est(t=float("-inf")), 3, P, "non_finite"),
    ("nan d", "ctrl", _pack(_CTRL, d=[float("nan"), 0.0]), 2, P, "non_finite"),
    ("inf valid_for", "ctrl", _pack(_CTRL, valid_for=float("inf")), 2, P, "non_finite"),
    ("nan tel row", "tel", _tel_with(u=[0.0, float("nan")]), 3, P, "non_finite"),
    ("nan cmd arg", "cmd", _pack(_CMD, args={"at": float("nan")}), None, None, "non_finite"),
    ("sender mismatch", "est", _est(sender=4), 3, P, "sender_mismatch"),
    ("target mismatch", "ctrl", _pack(_CTRL, target=5), 2, P, "sender_mismatch"),
    ("tel sender mismatch", "tel", _TEL, 4, P, "sender_mismatch"),
    ("short x", "est", _est(x=[0.5]), 3, P, "dimension"),
    ("long x", "est", _est(x=[0.5, 1.0, 2.0]), 3, P, "dimension"),
    ("ctrl dimension", "ctrl", _pack(_CTRL, d=[0.1]), 2, P, "dimension"),
    ("ctrl window dimension", "ctrl", _pack(_CTRL, d=[0.1] * 5, span=2), 2, P, "dimension"),
    ("ctrl window not rows", "ctrl", _pack(_CTRL, d=[0.1] * 5, span=2), 2, None, "dimension"),
    ("ctrl span 0", "ctrl", _pack(_CTRL, d=[0.1, 0.2], span=0), 2, None, "schema"),
    ("ctrl span too long", "ctrl", _pack(_CTRL, d=[0.1] * 130, span=65), 2, P, "schema"),
    ("tel row dimension", "tel", _tel_with(dhat=[0.1, 0.2, 0.3]), 3, P, "dimension"),
    ("unknown field", "est", _est(extra=1), 3, P, "schema"),
    ("missing field", "est", _est(x=_MISSING), 3, P, "schema"),
    ("string round", "est", _est(k="7"), 3, P, "schema"),
    ("bool as int", "est", _est(seq=True), 3, P, "schema"),
    ("negative seq", "est", _est(seq=-1), 3, P, "schema"),
    ("agent id 0", "est", _est(sender=0), None, P, "schema"),
    ("empty x", "est", _est(x=[]), 3, None, "schema"),
    ("ctrl from a stranger", "ctrl", _pack(_CTRL, sender="mallory"), 2, P, "schema"),
    ("unknown command", "cmd", _pack(_CMD, cmd="explode"), None, None, "schema"),
    ("unknown kind", "bogus", _est(), 3, P, "schema"),
    # the real-time xdot: optional, but when there, (p,) finite floats
    ("nan xdot", "est", _est(xdot=[float("nan"), 1.0]), 3, P, "non_finite"),
    ("inf xdot", "est", _est(xdot=[1.0, float("-inf")]), 3, P, "non_finite"),
    ("short xdot", "est", _est(xdot=[0.5]), 3, P, "dimension"),
    ("xdot unlike x, no dim", "est", _est(xdot=[0.5, 1.0, 2.0]), 3, None, "dimension"),
    ("xdot not a list", "est", _est(xdot=3.0), 3, P, "schema"),
    ("xdot of strings", "est", _est(xdot=["a", "b"]), 3, P, "schema"),
    ("empty xdot", "est", _est(xdot=[]), 3, None, "schema"),
]


@pytest.mark.parametrize(
    ("kind", "payload", "key_agent", "dim", "reason"),
    [r[1:] for r in REJECT],
    ids=[r[0] for r in REJECT],
)
def test_rejects(kind: str, payload: bytes, key_agent: int | None, dim: int | None, reason: str) -> None:
    with pytest.raises(WireError) as ei:
        decode(kind, payload, key_agent=key_agent, dim=dim)
    assert ei.value.reason == reason
    assert reason in DROP_REASONS


def test_status_and_telemetry_reject_non_finite_stats() -> None:
    st = SAMPLES["status"][0].__dict__
    with pytest.raises(WireError, match="non_finite"):
        decode("status", _pack(st, lateness={"max": float("inf")}), key_agent=3)
    with pytest.raises(WireError, match="sender_mismatch"):
        decode("status", encode(SAMPLES["status"][0]), key_agent=1)
    inj = Status(sender="injector", seq=0, t=0.0, state="stopped")
    assert decode("status", encode(inj)) == inj


def test_decode_key_rejects_foreign_keys() -> None:
    with pytest.raises(WireError) as ei:
        decode_key("other/r1/est/3", _est(), dim=P)
    assert ei.value.reason == "schema"
    with pytest.raises(WireError) as ei:
        decode_key("dat/r1/est/4", _est(), dim=P)
    assert ei.value.reason == "sender_mismatch"


# --- SequenceGuard -----------------------------------------------------------------------------
def test_guard_accepts_fresh_and_rejects_stale_and_duplicate() -> None:
    g = SequenceGuard()
    assert g.check(3, k=5, seq=5) is None
    assert g.check(3, k=5, seq=5) == "duplicate"
    assert g.check(3, k=4, seq=6) == "stale"  # older round, fresh seq
    assert g.check(3, k=5, seq=4) == "stale"  # same round, older seq: a late reordered copy
    assert g.check(3, k=5, seq=6) is None  # a re-send of the newest round supersedes
    assert g.check(3, k=6, seq=7) is None
    assert g.check(2, k=0, seq=0) is None  # senders are independent
    assert g.newest(3) == (0, 6, 7)


def test_guard_incarnations() -> None:
    g = SequenceGuard()
    assert g.check(3, k=100, seq=100, inc=0) is None
    # a new incarnation only after the old one's token vanished: one message claiming a
    # rejoin cannot make the live sender's genuine messages stale
    assert g.check(3, k=0, seq=0, inc=1) == "jump"
    assert g.check(3, k=101, seq=101, inc=0) is None
    g.forget(3)
    assert g.check(3, k=0, seq=0, inc=1) is None  # rejoined: counters restart
    assert g.check(3, k=101, seq=101, inc=0) == "stale"  # the old incarnation is over
    assert g.check(3, k=1, seq=1, inc=1) is None
    g.forget(3)
    assert g.check(3, k=0, seq=0, inc=1) is None  # restarted without a bump: admitted again
    g.forget(3)
    assert g.check(3, k=0, seq=0, inc=0) == "stale"
    assert g.check(3, k=0, seq=0, inc=1 + INC_JUMP + 1) == "jump"  # no absurd incarnations
    assert g.check(3, k=0, seq=0, inc=1 + INC_JUMP) is None


def test_guard_a_late_message_of_a_forgotten_incarnation_does_not_lock_out_its_successor() -> None:
    """Agent 6's last estimates were delayed (a 50 ms spike) past its crash: one arrived
    after its token vanished. It is taken (the same process may come back after a lapse),
    but the rejoined process's new incarnation is still admitted, and the old one's
    stragglers are stale from then on (a chaos schedule of fig6_crash_rt: the neighbour had
    refused the rejoin as a "jump" for the rest of the run)."""
    g = SequenceGuard()
    assert g.check(6, k=1200, seq=1300, inc=0) is None
    g.forget(6)
    assert g.check(6, k=1201, seq=1301, inc=0) is None  # in flight when the token vanished
    assert g.check(6, k=3000, seq=1, inc=1) is None  # the rejoin
    assert g.check(6, k=1202, seq=1302, inc=0) == "stale"
    assert g.check(6, k=3001, seq=2, inc=2) == "jump"  # the door is closed again
    assert g.newest(6) == (1, 3000, 1)


def test_guard_bounds_sequence_jumps_and_absurd_seq_turns_nothing() -> None:
    g = SequenceGuard()
    assert g.check(3, k=10, seq=10) is None
    assert g.check(3, k=10, seq=2**63) == "jump"  # the attack that deadlocked lock-step
    assert g.check(3, k=11, seq=11 + SEQ_JUMP + SEQ_PER_ROUND + 1) == "jump"
    assert g.check(3, k=10, seq=11) is None  # the genuine re-send still gets in
    assert g.check(3, k=11, seq=12) is None
    # even a big (allowed) jump holds only within its round: the next round gets in
    assert g.check(3, k=11, seq=12 + SEQ_JUMP) is None
    assert g.check(3, k=11, seq=13) == "stale"
    assert g.check(3, k=12, seq=14) is None


def test_guard_rejections_do_not_change_state() -> None:
    g = SequenceGuard()
    g.check("injector", k=5, seq=5)
    g.check("injector", k=1, seq=9)
    assert g.newest("injector") == (0, 5, 5)


# --- DropCounter -----------------------------------------------------------------------------------
def test_drop_counter_counts_and_logs_once_per_reason(caplog: pytest.LogCaptureFixture) -> None:
    dc = DropCounter("agent 3")
    with caplog.at_level(logging.WARNING, logger="dat_mesh.protocol.guard"):
        for _ in range(3):
            dc.drop("stale")
        dc.drop("duplicate", "seq 5 again", key="dat/r1/est/2")
        try:
            decode("est", b"\xc1", key_agent=3, dim=P)
        except WireError as e:
            dc.drop_error(e, key="dat/r1/est/3")
    assert dc.as_dict() == {"stale": 3, "duplicate": 1, "undecodable": 1}
    assert dc.total == 5 and dc.count("stale") == 3 and dc.count("version") == 0
    logged = [r.getMessage() for r in caplog.records]
    assert len(logged) == 3
    assert sum("stale" in m for m in logged) == 1
    assert any("dat/r1/est/2" in m and "seq 5 again" in m for m in logged)
    d = dc.as_dict()
    d["stale"] = 0
    assert dc.count("stale") == 3  # as_dict is a copy


def test_wire_microbench_returns_numbers() -> None:
    r = wire_microbench(n=200)
    for k in ("encode_fast_us", "encode_construct_us", "decode_us", "roundtrip_us", "bytes"):
        assert r[k] > 0


# --- keys ------------------------------------------------------------------------------------
def test_run_keys_layout() -> None:
    k = RunKeys("fig6-2024_01.a")
    assert k.est(3) == "dat/fig6-2024_01.a/est/3"
    assert k.ctrl(1) == "dat/fig6-2024_01.a/ctrl/1"
    assert k.tel(6) == "dat/fig6-2024_01.a/tel/6"
    assert k.status(2) == "dat/fig6-2024_01.a/status/2"
    assert k.cmd(2) == "dat/fig6-2024_01.a/cmd/2"
    assert k.cmd_for(2) == (k.cmd(2), "dat/fig6-2024_01.a/cmd/all")
    assert k.alive_agent(4) == "dat/fig6-2024_01.a/alive/agent/4"
    assert k.alive_injector() == "dat/fig6-2024_01.a/alive/injector"
    assert k.alive_supervisor() == "dat/fig6-2024_01.a/alive/supervisor"
    assert k.meta("run") == "dat/fig6-2024_01.a/meta/run"
    assert k.est_all() == "dat/fig6-2024_01.a/est/*"
    assert k.alive_all() == "dat/fig6-2024_01.a/alive/**"


@pytest.mark.parametrize(
    ("key", "kind", "agent"),
    [
        ("dat/r/est/3", "est", 3),
        ("dat/r/ctrl/12", "ctrl", 12),
        ("dat/r/tel/1", "tel", 1),
        ("dat/r/status/injector", "status", None),
        ("dat/r/cmd/all", "cmd", None),
        ("dat/r/cmd/5", "cmd", 5),
        ("dat/r/alive/agent/6", "alive", 6),
        ("dat/r/alive/supervisor", "alive", None),
        ("dat/r/meta/run", "meta", None),
        ("dat/r/est/0", None, None),
        ("dat/r/est/03", None, None),
        ("dat/r/est/-1", None, None),
        ("dat/r/est/x", None, None),
        ("dat/r/est/3/extra", None, None),
        ("dat/r/bogus/3", None, None),
        ("dat/r/alive/agent", None, None),
        ("dat/r/alive/mallory", None, None),
        ("other/r/est/3", None, None),
        ("dat/r", None, None),
    ],
)
def test_parse_helpers(key: str, kind: str | None, agent: int | None) -> None:
    assert kind_of(key) == kind
    assert agent_of(key) == agent
    assert (parse_key(key) is None) == (kind is None)
    assert kind is None or kind in KINDS


def test_run_keys_parse_only_their_run() -> None:
    k = RunKeys("r1")
    assert k.agent_of("dat/r1/est/3") == 3 and k.kind_of("dat/r1/est/3") == "est"
    assert k.agent_of("dat/r2/est/3") is None and k.kind_of("dat/r2/est/3") is None


@pytest.mark.parametrize("run", ["", "a/b", "a*", "$x", "run id", "-lead", "é", "x" * 65, 5])
def test_bad_run_ids(run: Any) -> None:
    with pytest.raises(ScenarioError, match="run"):
        RunKeys(run)


@pytest.mark.parametrize("agent", [0, -1, True, 1.0, "3"])
def test_bad_agent_ids(agent: Any) -> None:
    with pytest.raises(ScenarioError, match="agent"):
        RunKeys("r").est(agent)


# --- a decoder with limits -------------------------------------------------------------------------
HOSTILE = hostile_payloads(P)


@pytest.mark.parametrize(
    ("kind", "payload", "key_agent", "dim", "reason"), [h[1:] for h in HOSTILE], ids=[h[0] for h in HOSTILE]
)
def test_hostile_payloads_are_dropped_under_their_reason(
    kind: str, payload: bytes, key_agent: int | None, dim: int | None, reason: str
) -> None:
    with pytest.raises(WireError) as ei:
        decode(kind, payload, key_agent=key_agent, dim=dim)
    assert ei.value.reason == reason
    assert len(ei.value.detail) < 300


def test_hostile_payloads_cost_no_memory() -> None:
    """tracemalloc peak of one decode: the big payloads are refused from their size or headers,
    the others from plain loops that allocate nothing per element."""
    for name, kind, payload, key_agent, dim, _ in HOSTILE:
        tracemalloc.start()
        try:
            with pytest.raises(WireError):
                decode(kind, payload, key_agent=key_agent, dim=dim)
            peak = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
        limit = 64 * 1024 if len(payload) > 1_000_000 else 2 * 1024 * 1024
        assert peak < limit, f"{name}: peak {peak} B"


def test_hostile_decode_bench_reports_every_payload(capsys: pytest.CaptureFixture[str]) -> None:
    rows = hostile_decode_bench(P, repeat=1, payloads=HOSTILE)
    assert [r["reason"] for r in rows] == [h[5] for h in HOSTILE]
    assert all(r["us"] > 0 and r["peak_kib"] >= 0 for r in rows)
    assert "oversize" in capsys.readouterr().out


def test_oversize_is_a_decode_reason() -> None:
    assert "oversize" in DECODE_REASONS and "oversize" in DROP_REASONS


def test_wire_error_detail_is_bounded() -> None:
    assert len(WireError("schema", "x" * 100_000).detail) < 250
    with pytest.raises(WireError) as ei:
        decode("cmd", _pack(_CMD, v="9" * 1000))
    assert ei.value.reason == "version" and "9" * 40 not in ei.value.detail


def _tel_rows(n: int, p: int, nbrs: int) -> bytes:
    vec = [123456.789] * p
    row = {"k": 2**40, "t": 1e6, "z": vec, "x": vec, "phi": vec, "u": vec, "d": vec, "dhat": vec,
           "xhat": vec, "deltahat": vec, "nbrs": list(range(1, nbrs + 1))}  # fmt: skip
    return msgpack.packb({"v": 1, "sender": 3, "seq": 2**63, "inc": 2**31, "rows": [row] * n})


@pytest.mark.parametrize(
    ("kind", "payload", "key_agent", "dim"),
    [
        ("est", encode_estimate(2**63, 2**63, 1e9, 2**64 - 1, [1.5] * 64, inc=2**63), None, 64),
        ("est", encode_estimate(3, 1, 0.5, 1, [1.5] * MAX_DIM), 3, None),
        ("est", encode_estimate(3, 1, 0.5, 1, [1.5] * 3000), 3, 3000),
        ("est", encode_estimate(3, 1, 0.5, 1, [1.5] * MAX_DIM, 0, [-1e300] * MAX_DIM), 3, None),
        ("ctrl", _pack(_CTRL, d=[0.25] * 3000), 2, 3000),
        ("ctrl", _pack(_CTRL, d=[1e300] * 128, span=64), 2, 2),
        ("tel", _tel_rows(10, 3000, 6), 3, 3000),
        ("ctrl", _pack(_CTRL, target=2**63, seq=2**64 - 1, k=2**63, d=[0.25] * 64), None, 64),
        ("tel", _tel_rows(TEL_MAX_ROWS, 2, 150), 3, 2),
        ("tel", _tel_rows(TEL_MAX_ROWS, 8, 20), 3, 8),
        ("tel", _tel_rows(200, 64, 6), 3, 64),
        ("meta", _pack(SAMPLES["meta"][0].__dict__, scenario="#" * 100_000,
                       edges=[[i, j] for i in range(1, 64) for j in range(i + 1, 65)]), None, None),
        ("status", _pack(SAMPLES["status"][0].__dict__, detail="e" * 8000), 3, None),
        ("cmd", _pack(_CMD, cmd="partition", args={"groups": list(range(1, 300)), "at": 1.0}), None, None),
    ],
    ids=["est p=64", "est p=MAX_DIM", "est p=3000", "est xdot p=MAX_DIM", "ctrl p=3000", "ctrl window of 64",
         "tel p=3000", "ctrl p=64",
         "tel max rows", "tel p=8", "tel p=64", "meta 100 KB",
         "status long detail", "cmd partition"],
)  # fmt: skip
def test_real_messages_at_the_limits_are_accepted(
    kind: str, payload: bytes, key_agent: int | None, dim: int | None
) -> None:
    decode(kind, payload, key_agent=key_agent, dim=dim)


# --- fuzz: mutated real messages straight into every decoder, against the pydantic-only reference
def _reference(kind: str, payload: bytes, key_agent: int | None, dim: int | None) -> Any:
    """The decoder without limits: msgpack's defaults, pydantic, then key and dimension."""
    try:
        obj = msgpack.unpackb(payload, raw=False, use_list=True, strict_map_key=True)
    except Exception as e:
        raise WireError("undecodable") from e
    m = codec._validate(MODELS[kind], codec._top(obj))
    who = {"est": "sender", "tel": "sender", "status": "sender", "ctrl": "target",
           "hstatus": "sender"}.get(kind)
    if who is not None and key_agent is not None and getattr(m, who) != key_agent:
        raise WireError("sender_mismatch")
    if kind == "hstatus" and len(m.out) != len(m.out_round):
        raise WireError("schema")
    if isinstance(m, Control) and len(m.d) % m.span:
        raise WireError("dimension", "d")
    for name, vec in _vectors(m):
        rows = m.span if isinstance(m, Control) else 1
        if dim is not None and vec is not None and len(vec) != dim * rows:
            raise WireError("dimension", name)
    return m


def _vectors(m: Any) -> list[tuple[str, list[float] | None]]:
    if isinstance(m, Estimate):
        return [("x", m.x)]
    if isinstance(m, Control):
        return [("d", m.d)]
    if isinstance(m, Telemetry):
        return [(n, getattr(r, n)) for r in m.rows for n in codec._ROW_VECS]
    return []


def _finite(value: Any) -> bool:
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, list | tuple):
        return all(_finite(v) for v in value)
    if isinstance(value, dict):
        return all(_finite(v) for v in value.values())
    if isinstance(value, BaseModel):
        return _finite(value.__dict__)
    return True


_NAN, _INF = float("nan"), float("inf")
_POOL: list[Any] = [None, True, False, 0, -1, 1, 3, 2**63, 2**64 - 1, -(2**63), 0.0, -0.0, 1.5, 1e308, _NAN,
                    _INF, -_INF, "", "a", "injector", "supervisor", "start", b"", b"\x00", [], [1.0], [_NAN],
                    [[1.0]], ["a", 1], {}, {"a": 1}, {"a": _NAN}, msgpack.ExtType(5, b"x")]  # fmt: skip
_KINDS = sorted(SAMPLES)


def _pool(rng: random.Random) -> Any:
    """A value from the pool, copied: a mutation must never reach the pool (or loop into itself)."""
    return copy.deepcopy(rng.choice(_POOL))


def _fuzz_bases() -> list[tuple[str, dict[str, Any], int | None]]:
    """(kind, unpacked real message, key agent): the samples and a few variants."""
    bases = [(kind, msgpack.unpackb(encode(msg)), ka) for kind, (msg, ka) in SAMPLES.items()]
    aa = ROW.model_copy(update={"dhat": None, "xhat": [0.5, 0.5], "deltahat": [0.0, 1.0]})
    bases += [
        ("est", msgpack.unpackb(encode_estimate(1, 0, 0, 0, [1, 2])), 1),
        ("ctrl", {**_CTRL, "active": False, "valid_for": 2}, 2),
        ("ctrl", {**_CTRL, "d": [0.5] * 8, "span": 4}, 2),
        ("tel", msgpack.unpackb(encode(Telemetry(sender=5, seq=1, inc=2, rows=[aa]))), 5),
        ("status", msgpack.unpackb(encode(Status(sender="injector", seq=0, t=0.0, state="stopped"))), None),
        ("cmd", msgpack.unpackb(encode(Command(seq=2, t=0.0, cmd="start", args={"epoch": 1.7e9}))), None),
    ]
    return bases


def _paths(obj: Any, rng: random.Random) -> list[tuple[Any, Any]]:
    """A random walk from the top: the (container, key) pairs passed on the way down."""
    out: list[tuple[Any, Any]] = []
    while isinstance(obj, dict | list) and obj:
        key = rng.choice(list(obj)) if isinstance(obj, dict) else rng.randrange(len(obj))
        out.append((obj, key))
        obj = obj[key]
    return out


def _mutate_tree(obj: dict[str, Any], rng: random.Random, dim: int) -> None:
    """One structural mutation, in place."""
    path = _paths(obj, rng)
    parent, key = rng.choice(path) if path else (obj, "v")
    op = rng.randrange(9)
    if op == 0:  # type swap
        parent[key] = _pool(rng)
    elif op == 1 and isinstance(parent, dict):  # a field goes missing
        del parent[key]
    elif op == 2 and isinstance(parent, dict):  # an unknown field
        parent[rng.choice(["extra", "X", "vv", "k2"])] = _pool(rng)
    elif op == 3:  # length blow-up of the nearest list
        lists = [c for c, _ in path if isinstance(c, list)] or [[]]
        lst = lists[-1]
        fill = lst[0] if lst and not isinstance(lst[0], list | dict) else 0.5  # never a shared container
        lst[:] = [fill] * rng.choice([0, 1, dim - 1, dim + 1, 40, 1025, 5000])
    elif op == 4:  # NaN / Inf where a number is
        parent[key] = rng.choice([_NAN, _INF, -_INF])
    elif op == 5:
        obj["v"] = rng.choice([2, 0, True, "1", 1.0, None])
    elif op == 6:  # a long string
        parent[key] = "s" * rng.choice([17, 300, 9000, 200_000])
    elif op == 7:  # nesting
        parent[key] = [[[[[[[[parent[key]]]]]]]]]
    else:  # an id changes
        for f in ("sender", "target"):
            if f in obj:
                obj[f] = rng.choice([1, 2, 4, 0, "injector"])


def _mutate_bytes(data: bytes, other: bytes, rng: random.Random) -> bytes:
    op = rng.randrange(6)
    if not data:
        return rng.randbytes(rng.randrange(8))
    i = rng.randrange(len(data))
    if op == 0:  # bit flips
        b = bytearray(data)
        for _ in range(rng.randrange(1, 4)):
            j = rng.randrange(len(b))
            b[j] ^= 1 << rng.randrange(8)
        return bytes(b)
    if op == 1:  # truncation
        return data[:i]
    if op == 2:  # splice with another message
        return data[:i] + other[rng.randrange(len(other)) :]
    if op == 3:  # random bytes inserted
        return data[:i] + rng.randbytes(rng.randrange(1, 6)) + data[i:]
    if op == 4:  # a length header blown up (array32 / str32 / map32 of 2**32 - 1)
        return data[:i] + rng.choice([b"\xdd", b"\xdb", b"\xdf", b"\xc6"]) + b"\xff\xff\xff\xff" + data[i:]
    return rng.randbytes(rng.randrange(1, 64))


FuzzCase = tuple[str, bytes, int | None, int | None]


def _fuzz_case(rng: random.Random, bases: list[Any], packed: list[bytes]) -> FuzzCase:
    b = rng.randrange(len(bases))
    kind, base, ka = bases[b]
    dim = rng.choice([P, P, None, 1, 3])
    r = rng.random()
    if r < 0.55:
        obj = msgpack.unpackb(packed[b])
        for _ in range(rng.choice([1, 1, 2, 3])):
            _mutate_tree(obj, rng, dim or P)
        payload = msgpack.packb(obj, use_bin_type=True)
        if rng.random() < 0.15:
            payload = _mutate_bytes(payload, rng.choice(packed), rng)
    elif r < 0.95:
        payload = _mutate_bytes(packed[b], rng.choice(packed), rng)
    else:
        payload = packed[b]
    if rng.random() < 0.1:
        kind = rng.choice(_KINDS)  # a message on the wrong kind's key
    key_agent = rng.choice([ka, ka, None, 4])
    return kind, payload, key_agent, dim


def _check_one(kind: str, payload: bytes, key_agent: int | None, dim: int | None) -> str:
    """Decode one payload and hold it against the reference; returns the outcome."""
    try:
        m = decode(kind, payload, key_agent=key_agent, dim=dim)
    except WireError as e:
        assert e.reason in DECODE_REASONS, e.reason
        if e.reason == "oversize":
            return "oversize"
        try:
            _reference(kind, payload, key_agent, dim)
        except WireError as ref:
            assert e.reason == ref.reason or e.reason == "dimension", (e.reason, ref.reason, payload)
        else:
            raise AssertionError(f"rejected ({e.reason}: {e.detail}) what the reference accepts: {payload!r}")
        return e.reason
    assert _finite(m), payload
    rows = m.span if isinstance(m, Control) else 1
    assert dim is None or all(v is None or len(v) == dim * rows for _, v in _vectors(m)), payload
    try:
        ref = _reference(kind, payload, key_agent, dim)
    except WireError as e:
        raise AssertionError(f"accepted what the reference rejects ({e.reason}): {payload!r}") from e
    assert type(m) is type(ref) and m == ref, payload
    return "accepted"


FUZZ_N = 100_000


def test_fuzz_mutated_real_messages() -> None:
    """100,000 payloads mutated from real encoded messages (tree mutations: type swaps, missing
    and unknown fields, length blow-ups, NaN/Inf, versions, long strings, nesting, ids; byte
    mutations: bit flips, truncations, splices, insertions, length headers, noise) into every
    decoder. Only WireError escapes, under a reason of DECODE_REASONS; the reason is the
    pydantic-only reference's (or ``oversize``, or ``dimension`` which is now checked first);
    what is accepted equals the reference's message, is finite and has the run's dimension."""
    rng = random.Random(20261215)
    bases = _fuzz_bases()
    packed = [msgpack.packb(obj) for _, obj, _ in bases]
    outcomes: dict[str, int] = {}
    for _ in range(FUZZ_N):
        kind, payload, key_agent, dim = _fuzz_case(rng, bases, packed)
        try:
            outcome = _check_one(kind, payload, key_agent, dim)
        except AssertionError:
            raise
        except Exception as e:  # anything but WireError out of a decoder is a bug
            raise AssertionError(f"{type(e).__name__}: {e} on {kind} {payload!r}") from e
        outcomes[outcome] = outcomes.get(outcome, 0) + 1
    assert set(outcomes) <= set(DECODE_REASONS) | {"accepted"}
    assert len(outcomes) == len(DECODE_REASONS) + 1, outcomes  # every reason was reached
    assert outcomes["accepted"] > FUZZ_N // 50, outcomes
