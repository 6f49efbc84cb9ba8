"""Agent hosts' messages: block messages (a host's boundary x towards a neighbouring host,
one per round) and a host's telemetry batch, as msgpack maps whose arrays are float64 bytes."""

from __future__ import annotations

from typing import Any, Final

import numpy as np

from dat_mesh.errors import WireError
from dat_mesh.protocol.codec import _brief, _check_size, _packer, _top, _unpack_failed, _unpackb
from dat_mesh.protocol.limits import FIELD_MAP, FIELD_STR, TEL_MAX_ROWS
from dat_mesh.protocol.messages import VERSION

#: Most rows (boundary agents) one block message may carry, and the fixed part of its payload.
BLOCK_MAX_ROWS: Final = 1_000_000
_BLK_FIELDS: Final = frozenset({"v", "sender", "to", "k", "seq", "inc", "x"})
_BLK_BASE: Final = 128


def encode_block(sender: int, to: int, k: int, seq: int, x: np.ndarray, inc: int = 0) -> bytes:
    """A block message ``blk/<sender>/<to>``: host ``sender``'s boundary x (rows, p) towards
    host ``to`` for round k, as one msgpack map whose ``x`` is the float64 array's bytes
    (little-endian, C order) in a msgpack bin; the rows are fixed by the graph and the blocks
    (:func:`dat_mesh.engine.block.boundary`), so the shape is not sent."""
    buf = np.ascontiguousarray(x, "<f8").tobytes()
    return _packer().pack({"v": VERSION, "sender": sender, "to": to, "k": k, "seq": seq,
                           "inc": inc, "x": buf})


def decode_block(payload: bytes, *, key_from: int, key_to: int, rows: int, dim: int) -> dict[str, Any]:
    """Decode and validate a block message received on ``blk/<key_from>/<key_to>``; the
    receiver knows its shape (``rows`` boundary agents of dimension ``dim``). Bounded: the size
    is checked before unpacking, and the unpacker refuses any longer string, array, map or
    bin from its header. Returns the fields, ``x`` as an (rows, dim) float64 array; raises
    :class:`WireError` with the drop reason."""
    want = 8 * rows * dim
    cap = _BLK_BASE + want
    if len(payload) > cap:
        _check_size("blk", payload, cap)
    try:
        obj = _unpackb(payload, max_str_len=FIELD_STR, max_bin_len=want, max_array_len=8,
                       max_map_len=FIELD_MAP, max_ext_len=0)
    except Exception as e:
        raise _unpack_failed(e) from e
    obj = _top(obj)
    if set(obj) != _BLK_FIELDS:
        raise WireError("schema", f"block message fields {sorted(map(str, obj))[:8]}")
    for name in ("sender", "to", "k", "seq", "inc"):
        val = obj[name]
        if type(val) is not int or val < 0:
            raise WireError("schema", f"{name} = {_brief(val)}")
    if obj["sender"] != key_from or obj["to"] != key_to:
        raise WireError("sender_mismatch", f"hosts {obj['sender']} -> {obj['to']} on the key "
                        f"of {key_from} -> {key_to}")
    buf = obj["x"]
    if type(buf) is not bytes:
        raise WireError("schema", f"x is {type(buf).__name__}, expected bin")
    if len(buf) != want:
        raise WireError("dimension", f"x of {len(buf)} bytes, expected {rows} x {dim} float64")
    x = np.frombuffer(buf, "<f8").reshape(rows, dim)
    if not np.isfinite(x).all():
        raise WireError("non_finite", "x holds NaN or infinity")
    obj["x"] = x
    return obj


def block_round(payload: bytes) -> int | None:
    """The round ``k`` of a block message, or None when it is no block message; bounded as
    :func:`decode_block` is, for a reader that does not know the block's shape (the evidence
    counting a host's rounds)."""
    if len(payload) > _BLK_BASE + 8 * BLOCK_MAX_ROWS * 8:
        return None
    try:
        obj = _top(_unpackb(payload, max_str_len=FIELD_STR, max_bin_len=len(payload),
                            max_array_len=8, max_map_len=FIELD_MAP, max_ext_len=0))
    except Exception:
        return None
    k = obj.get("k") if isinstance(obj, dict) else None
    return k if type(k) is int and k >= 0 else None


#: The arrays of a host's telemetry batch, in order; ``est`` (d-hat or delta-hat) only for a
#: law with an observer, ``xhat`` only for AA-DAT.
HOST_TEL_FIELDS: Final = ("x", "z", "phi", "u", "d", "est", "xhat")
_HTEL_FIXED: Final = frozenset({"v", "sender", "seq", "k0", "rounds", "running"})


def host_tel_fields(law: str) -> tuple[str, ...]:
    """The arrays a host's telemetry carries for law ``law``."""
    return HOST_TEL_FIELDS[:5] + (("est",) if law != "dat" else ()) + (("xhat",) if law == "aa-dat" else ())


def encode_host_telemetry(sender: int, seq: int, k0: int, arrays: dict[str, np.ndarray],
                          running: np.ndarray) -> bytes:
    """Host ``sender``'s telemetry for rounds k0 .. k0 + R - 1 of all its agents: each array
    (R, m, p) float64 as a msgpack bin (little-endian, C order), ``running`` (R, m) as bytes
    of 0 / 1. One message per batch for the whole block (``htel/<host>``), instead of one row
    per agent per round: the supervisor takes them in by slices."""
    R = int(running.shape[0])
    obj: dict[str, Any] = {"v": VERSION, "sender": sender, "seq": seq, "k0": k0, "rounds": R,
                           "running": np.ascontiguousarray(running, np.uint8).tobytes()}
    for name, a in arrays.items():
        obj[name] = np.ascontiguousarray(a, "<f8").tobytes()
    return _packer().pack(obj)


def decode_host_telemetry(payload: bytes, *, key_host: int, agents: int, dim: int,
                          law: str) -> dict[str, Any]:
    """Decode a host's telemetry batch received on ``htel/<key_host>`` for a block of
    ``agents`` agents of dimension ``dim``: sizes checked before unpacking (at most
    :data:`TEL_MAX_ROWS` rounds), every array's length from R, m, p, all finite. Returns the
    fields with the arrays shaped (R, m, p) and ``running`` (R, m) bool."""
    names = host_tel_fields(law)
    row = 8 * agents * dim
    cap = 256 + TEL_MAX_ROWS * (len(names) * row + agents)
    if len(payload) > cap:
        _check_size("htel", payload, cap)
    try:
        obj = _unpackb(payload, max_str_len=FIELD_STR, max_bin_len=TEL_MAX_ROWS * max(row, agents),
                       max_array_len=8, max_map_len=FIELD_MAP, max_ext_len=0)
    except Exception as e:
        raise _unpack_failed(e) from e
    obj = _top(obj)
    if set(obj) != _HTEL_FIXED | set(names):
        raise WireError("schema", f"host telemetry fields {sorted(map(str, obj))[:12]}")
    for name in ("sender", "seq", "k0", "rounds"):
        if type(obj[name]) is not int or obj[name] < 0:
            raise WireError("schema", f"{name} = {_brief(obj[name])}")
    if obj["sender"] != key_host:
        raise WireError("sender_mismatch", f"host {obj['sender']} on the key of host {key_host}")
    R = obj["rounds"]
    if not 1 <= R <= TEL_MAX_ROWS:
        raise WireError("schema", f"rounds = {R}, expected 1..{TEL_MAX_ROWS}")
    run = obj["running"]
    if type(run) is not bytes or len(run) != R * agents:
        raise WireError("dimension", f"running of {_brief(run)}, expected {R} x {agents} bytes")
    obj["running"] = np.frombuffer(run, np.uint8).reshape(R, agents).astype(bool)
    for name in names:
        buf = obj[name]
        if type(buf) is not bytes or len(buf) != R * row:
            raise WireError("dimension", f"{name} of {_brief(buf)}, expected {R} x {agents} x "
                            f"{dim} float64")
        a = np.frombuffer(buf, "<f8").reshape(R, agents, dim)
        if not np.isfinite(a).all():
            raise WireError("non_finite", f"{name} holds NaN or infinity")
        obj[name] = a
    return obj
