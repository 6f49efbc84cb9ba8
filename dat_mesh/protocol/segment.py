"""The record each process keeps of what it sent and took: segments of chunks, as bytes.

Every process of a run (agent, agent host, injector, supervisor) appends its records to a
segment of its own, one per incarnation (``<identity>.<inc>.seg``). A segment is a sequence
of self-contained chunks; a chunk is written with one ``write`` and is either whole or
absent, so a process that is SIGKILLed loses at most the chunk it had not written yet, and
the chunks it did write say which rounds and times they cover::

    chunk := b"DMS1" | u32-be length | u32-be crc32(body) | body
    body  := zstd(msgpack({"run", "id", "inc", "seq", "t0", "t1", "last", "recs"}))

``seq`` counts the chunks of one segment from 0; ``last`` marks the final chunk of a process
that ended cleanly (a segment without one was cut short). ``recs`` is a list of records,
each a list whose first element says what it is (times are the writer's ``time.time_ns()``):

==========  =====================================================================
``SENT``    ``[0, t, key, sealed]``: a put, the bytes as they went on the wire
``TOOK``    ``[1, t, key, sealed]``: a message this process accepted, as it arrived
``DROP``    ``[2, t, key, reason, head, size]``: a message it refused, the reason, its
            first :data:`DROP_HEAD` bytes and its size (a hostile 2 MB payload costs the
            record 512 bytes)
``ROW``     ``[3, t, k, x, z, phi, u, d, est, xhat, nbrs]``: the writer's own account of
            round k (a claim, checked against the evidence; est and xhat may be nil)
``HROWS``   ``[4, t, payload]``: an agent host's rows for its block (the host telemetry
            codec of :mod:`dat_mesh.protocol.blocks`)
``EVENT``   ``[5, t, name, fields]``: what happened to the writer (started, halted,
            token up / down, a command it took, its session id, its counters at the end)
==========  =====================================================================

What is evidence and what is a claim: a sealed message recorded as sent or taken is
evidence once its notary tag (the supervisor's, :mod:`dat_mesh.protocol.channels`) checks out,
whoever recorded it; rows and events are the writer's word. The supervisor, which holds the
run's master secret, judges from the evidence (:mod:`dat_mesh.results.evidence`).

Decoding is hostile-first, as for messages: a chunk received over the network (a process on
another host streams its chunks on ``seg/<identity>``) or read from a tampered file is
bounded before it is decompressed (:data:`MAX_CHUNK` compressed, :data:`MAX_BODY`
decompressed, msgpack's length limits) and every record is checked for its shape; a bad chunk
raises :class:`~dat_mesh.errors.WireError` and costs little.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import msgpack

from dat_mesh.errors import WireError

MAGIC: Final = b"DMS1"
_HEAD: Final = struct.Struct(">4sII")
#: Largest compressed chunk accepted, and largest body it may decompress to.
MAX_CHUNK: Final = 8 * 1024 * 1024
MAX_BODY: Final = 64 * 1024 * 1024
#: Bytes of a refused message kept in its DROP record.
DROP_HEAD: Final = 512
#: Longest key (zenoh keys of a run are short; a hostile one is cut).
MAX_KEY: Final = 256
#: Longest string in a record (an event's detail).
MAX_STR: Final = 8192

SENT: Final = 0
TOOK: Final = 1
DROP: Final = 2
ROW: Final = 3
HROWS: Final = 4
EVENT: Final = 5
#: Record kinds and their lengths (a record of another length is malformed).
_LENGTHS: Final = {SENT: 4, TOOK: 4, DROP: 6, ROW: 11, HROWS: 3, EVENT: 4}

_FIELDS: Final = frozenset({"run", "id", "inc", "seq", "t0", "t1", "last", "recs"})


def segment_name(identity: str, inc: int) -> str:
    """The file name of ``identity``'s segment of incarnation ``inc``."""
    return f"{identity}.{inc}.seg"


def _zstd() -> Any:
    import zstandard

    return zstandard


def encode_chunk(run: str, identity: str, inc: int, seq: int, recs: list[list[Any]],
                 last: bool = False) -> bytes:
    """One chunk of ``identity``'s segment of incarnation ``inc`` holding ``recs``."""
    t0 = recs[0][1] if recs else 0
    t1 = recs[-1][1] if recs else 0
    body = msgpack.packb({"run": run, "id": identity, "inc": inc, "seq": seq, "t0": t0,
                          "t1": t1, "last": last, "recs": recs}, use_bin_type=True)
    packed = _zstd().ZstdCompressor(level=1).compress(body)
    return _HEAD.pack(MAGIC, len(packed), zlib.crc32(packed)) + packed


@dataclass
class Chunk:
    """A decoded chunk: whose, which, and its records."""

    run: str
    identity: str
    inc: int
    seq: int
    t0: int
    t1: int
    last: bool
    recs: list[list[Any]] = field(repr=False)


def _int(v: object, what: str) -> int:
    if type(v) is not int or v < 0:
        raise WireError("schema", f"segment chunk: {what} is not an int >= 0")
    return v


def _check_record(r: object, i: int) -> None:
    """The shape of one record: a list of a known kind and length, a time, byte or str fields
    where they belong. What the fields mean is the evidence checker's business."""
    if type(r) is not list or not r or type(r[0]) is not int or _LENGTHS.get(r[0]) != len(r):
        raise WireError("schema", f"segment chunk: record {i} is malformed")
    if type(r[1]) is not int:
        raise WireError("schema", f"segment chunk: record {i} has no time")
    kind = r[0]
    if kind in (SENT, TOOK, DROP):
        if type(r[2]) is not str or len(r[2]) > MAX_KEY:
            raise WireError("schema", f"segment chunk: record {i} has no key")
        if kind == DROP:
            if type(r[3]) is not str or type(r[4]) is not bytes or type(r[5]) is not int:
                raise WireError("schema", f"segment chunk: drop record {i} is malformed")
        elif type(r[3]) is not bytes:
            raise WireError("schema", f"segment chunk: record {i} holds no message")
    elif kind == ROW:
        if type(r[2]) is not int or type(r[10]) is not list:
            raise WireError("schema", f"segment chunk: row {i} is malformed")
    elif kind == HROWS:
        if type(r[2]) is not bytes:
            raise WireError("schema", f"segment chunk: host rows {i} are malformed")
    elif type(r[2]) is not str or type(r[3]) is not dict:
        raise WireError("schema", f"segment chunk: event {i} is malformed")


def decode_chunk(data: bytes | memoryview, offset: int = 0) -> tuple[Chunk, int]:
    """The chunk at ``offset`` of ``data`` and the offset after it; raises WireError
    (``undecodable``: not a chunk, truncated, bad checksum; ``oversize``; ``schema``)."""
    if len(data) - offset < _HEAD.size:
        raise WireError("undecodable", "segment chunk: truncated header")
    magic, n, crc = _HEAD.unpack_from(data, offset)
    if magic != MAGIC:
        raise WireError("undecodable", "segment chunk: no magic")
    if n > MAX_CHUNK:
        raise WireError("oversize", f"segment chunk of {n} bytes; at most {MAX_CHUNK}")
    start = offset + _HEAD.size
    packed = bytes(data[start:start + n])
    if len(packed) != n:
        raise WireError("undecodable", "segment chunk: truncated body")
    if zlib.crc32(packed) != crc:
        raise WireError("undecodable", "segment chunk: checksum mismatch")
    try:
        body = _zstd().ZstdDecompressor().decompress(packed, max_output_size=MAX_BODY)
    except Exception as e:  # zstandard raises its own ZstdError
        raise WireError("undecodable", f"segment chunk: {type(e).__name__}") from e
    if len(body) > MAX_BODY:
        raise WireError("oversize", "segment chunk body too large")
    try:
        obj = msgpack.unpackb(body, raw=False, strict_map_key=True, max_str_len=MAX_STR,
                              max_bin_len=MAX_CHUNK, max_array_len=4 * 1024 * 1024,
                              max_map_len=64, max_ext_len=0)
    except Exception as e:  # msgpack raises several unrelated types
        raise WireError("undecodable", f"segment chunk: {type(e).__name__}: {e}") from e
    if type(obj) is not dict or set(obj) != _FIELDS:
        raise WireError("schema", "segment chunk: not a chunk map")
    recs = obj["recs"]
    if type(recs) is not list or type(obj["run"]) is not str or type(obj["id"]) is not str \
            or type(obj["last"]) is not bool:
        raise WireError("schema", "segment chunk: wrong field types")
    for i, r in enumerate(recs):
        _check_record(r, i)
    chunk = Chunk(obj["run"], obj["id"], _int(obj["inc"], "inc"), _int(obj["seq"], "seq"),
                  _int(obj["t0"], "t0"), _int(obj["t1"], "t1"), obj["last"], recs)
    return chunk, start + n


@dataclass
class SegmentRead:
    """What a segment file held: its whole chunks, and what was wrong at its end (a cut chunk
    of a process killed while writing, or damage)."""

    path: Path
    chunks: list[Chunk]
    damage: str | None = None
    trailing_bytes: int = 0


def read_segment(path: Path) -> SegmentRead:
    """Every whole chunk of a segment file, in order; reading stops at the first bad one."""
    data = path.read_bytes()
    chunks: list[Chunk] = []
    off = 0
    while off < len(data):
        try:
            c, off2 = decode_chunk(data, off)
        except WireError as e:
            return SegmentRead(path, chunks, e.detail, len(data) - off)
        chunks.append(c)
        off = off2
    return SegmentRead(path, chunks)


def first_chunk(path: Path) -> Chunk | None:
    """The first chunk of a segment file, reading no more of it (None: it does not start
    with a whole chunk)."""
    try:
        with path.open("rb") as f:
            head = f.read(_HEAD.size)
            if len(head) < _HEAD.size:
                return None
            _, n, _ = _HEAD.unpack(head)
            return decode_chunk(head + f.read(min(n, MAX_CHUNK)))[0]
    except (OSError, WireError):
        return None


def iter_segments(folder: Path) -> Iterator[SegmentRead]:
    """The segments of a run directory's ``segments/`` folder, by file name."""
    for p in sorted(folder.glob("*.seg")):
        yield read_segment(p)
