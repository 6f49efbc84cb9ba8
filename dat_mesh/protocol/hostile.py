"""Hostile payloads every decoder must drop cheaply, and what decoding costs: the fixtures of
the fuzz tests and of ``dat-mesh bench security``."""

from __future__ import annotations

import math
import time
from typing import Any

import msgpack

from dat_mesh.errors import WireError
from dat_mesh.protocol.codec import decode, decode_estimate, decode_telemetry, encode, encode_estimate
from dat_mesh.protocol.limits import TEL_MAX_ROWS
from dat_mesh.protocol.messages import VERSION, Estimate, Telemetry, TelemetryRow


def wire_microbench(n: int = 20_000, p: int = 2) -> dict[str, float]:
    """Time encode / decode of one Estimate with ``p`` components; microseconds per message.

    Returns ``encode_construct_us`` (model_construct + encode), ``encode_fast_us``
    (:func:`encode_estimate`), ``decode_us`` (:func:`decode_estimate` with key and dimension
    checks), ``roundtrip_us`` (encode_fast + decode), ``telemetry_decode_us`` (one row) and the
    payload size in bytes.
    """

    def per_call(fn: Any) -> float:
        best = math.inf
        for _ in range(3):  # best of 3: the VMs are jittery
            t0 = time.perf_counter()
            for _ in range(n):
                fn()
            best = min(best, (time.perf_counter() - t0) / n * 1e6)
        return best

    x = [0.1 * (i + 1) for i in range(p)]
    payload = encode_estimate(3, 100, 1.25, 100, x)

    def enc_construct() -> bytes:
        return encode(Estimate.model_construct(sender=3, k=100, t=1.25, seq=100, inc=0, x=x))

    def enc_fast() -> bytes:
        return encode_estimate(3, 100, 1.25, 100, x)

    def dec() -> Estimate:
        return decode_estimate(payload, key_agent=3, dim=p)

    row = TelemetryRow.model_construct(
        k=1, t=0.1, z=x, x=x, phi=x, u=x, d=x, dhat=x, xhat=None, deltahat=None, nbrs=[1, 2]
    )
    tel = encode(Telemetry.model_construct(sender=3, seq=1, inc=0, rows=[row]))
    enc_c, enc_f, dec_us = per_call(enc_construct), per_call(enc_fast), per_call(dec)
    tel_us = per_call(lambda: decode_telemetry(tel, key_agent=3, dim=p))
    return {
        "n": float(n),
        "p": float(p),
        "bytes": float(len(payload)),
        "encode_construct_us": round(enc_c, 3),
        "encode_fast_us": round(enc_f, 3),
        "decode_us": round(dec_us, 3),
        "roundtrip_us": round(enc_f + dec_us, 3),
        "telemetry_decode_us": round(tel_us, 3),
    }


#: (name, kind, payload, key_agent, dim, reason)
HostileCase = tuple[str, str, bytes, int | None, int | None, str]


def hostile_payloads(p: int = 2) -> list[HostileCase]:
    """Hostile payloads and the reason each must be dropped under: (name, kind, payload,
    key_agent, dim, reason). The first six are 100 KB to 13 MB; the rest stay under their
    kind's size cap, to reach the unpack limits and the plain-loop prechecks."""
    pk = msgpack.packb
    est = {"v": VERSION, "sender": 3, "k": 7, "t": 0.07, "seq": 12, "inc": 0}
    cmd = {"v": VERSION, "sender": "supervisor", "seq": 1, "t": 0.5, "cmd": "leave"}
    meta = {"v": VERSION, "sender": "supervisor", "seq": 0, "t": 0.0, "run": "r", "scenario": ""}
    meta["start"] = 0.0
    vec = [0.0] * p
    row = {"k": 1, "t": 0.1, "z": vec, "x": vec, "phi": vec, "u": vec, "d": vec, "nbrs": [1]}
    tel = {"v": VERSION, "sender": 3, "seq": 1, "inc": 0}
    deep = b"\x91" * 2_000_000 + b"\x00"  # [[[...[0]...]]], two million levels
    x_deep = bytes([0x80 | (len(est) + 1)]) + pk(est)[1:] + pk("x") + deep  # est fields, "x": [[[...
    args_deep = pk({**cmd, "args": {"a": 1}})[:-1] + deep[-1001:]
    info_deep = pk({**meta, "info": {"a": 1}})[:-1] + deep[-100_001:]
    status = {"v": VERSION, "sender": 3, "seq": 1, "t": 0.0, "state": "running"}
    big, one_nan = ["a"] * 1_000_000, [0.5] * 999 + [math.nan]
    last_long = [row] * 999 + [{**row, "u": [0.0] * (p + 1)}]
    bad_rows = [{**row, "k": "a", **{f"e{i}": 0 for i in range(8)}}] * TEL_MAX_ROWS  # 9 errors each
    return [
        ("est: x holds 1e6 one-char strings", "est", pk({**est, "x": big}), 3, p, "oversize"),
        ("est: x holds 1e6 floats (p = 2)", "est", pk({**est, "x": [0.5] * 1_000_000}), 3, p, "oversize"),
        ("est: x nested 2e6 deep", "est", x_deep, 3, p, "oversize"),
        ("cmd: a 2 MB string in args", "cmd", pk({**cmd, "args": {"at": "a" * 2_000_000}}), None, None,
         "oversize"),
        ("tel: 100,000 rows", "tel", pk({**tel, "rows": [row] * 100_000}), 3, p, "oversize"),
        ("tel: 100,000 empty rows", "tel", pk({**tel, "rows": [{}] * 100_000}), 3, p, "oversize"),
        ("est: 1000 strings in x, no dim", "est", pk({**est, "x": ["a"] * 1000}), 3, None, "schema"),
        ("est: x of 20 floats (p = 2)", "est", pk({**est, "x": [0.5] * 20}), 3, p, "dimension"),
        ("est: 1000 floats, one NaN, no dim", "est", pk({**est, "x": one_nan}), 3, None, "non_finite"),
        ("cmd: 10 KB string in args", "cmd", pk({**cmd, "args": {"at": "a" * 10_000}}), None, None,
         "oversize"),
        ("cmd: args nested 1000 deep", "cmd", args_deep, None, None, "schema"),
        ("meta: info nested 100,000 deep", "meta", info_deep, None, None, "oversize"),
        ("meta: 4000 bad edges", "meta", pk({**meta, "edges": [["a", "b"]] * 4000}), None, None, "schema"),
        ("tel: 1000 rows of string vectors", "tel", pk({**tel, "rows": [{**row, "x": ["a"] * p}] * 1000}), 3,
         p, "schema"),
        ("tel: 1000 rows, the last one too long", "tel", pk({**tel, "rows": last_long}), 3, p, "dimension"),
        ("tel: 1024 rows of bad k, unknown fields", "tel", pk({**tel, "rows": bad_rows}), 3, p, "schema"),
        ("status: 64 string counters", "status", pk({**status, "drops": {str(i): "a" for i in range(64)}}), 3,
         None, "schema"),
    ]  # fmt: skip


def hostile_decode_bench(
    p: int = 2, repeat: int = 5, payloads: list[HostileCase] | None = None
) -> list[dict[str, Any]]:
    """Decode each of :func:`hostile_payloads` (or ``payloads``): best time [us] of ``repeat`` and
    the tracemalloc peak [KiB] of one decode, with the reason it was dropped under. Prints one
    line each."""
    import tracemalloc

    out = []
    for name, kind, payload, key_agent, dim, _ in payloads or hostile_payloads(p):
        best, reason = math.inf, ""
        for _ in range(repeat):
            t0 = time.perf_counter()
            try:
                decode(kind, payload, key_agent=key_agent, dim=dim)
            except WireError as e:
                reason = e.reason
            best = min(best, time.perf_counter() - t0)
        tracemalloc.start()
        try:
            decode(kind, payload, key_agent=key_agent, dim=dim)
        except WireError:
            pass
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        row = {"name": name, "bytes": len(payload), "reason": reason, "us": round(best * 1e6, 1),
               "peak_kib": round(peak / 1024, 1)}  # fmt: skip
        print(f"{name:40s} {len(payload):>9d} B {reason:11s} {best * 1e6:>8.1f} us {peak / 1024:>7.1f} KiB")
        out.append(row)
    return out
