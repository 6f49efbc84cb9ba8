"""Recording every message of a run to MCAP, in a form Foxglove opens as it is.

One channel per key expression; every message is stored as JSON (message encoding ``json``)
with a ``jsonschema`` schema per channel (the pydantic models of :mod:`dat_mesh.protocol.wire`), and
the derived channels of :mod:`dat_mesh.results.derived` (x_i, centroid, errors, observers, events) are
written beside them, so that the paper's figures are Foxglove plots with no user script.

The supervisor hands over the msgpack payload it received; the recorder re-encodes it
(msgpack -> JSON costs a few microseconds; see ``dat-mesh bench recorder``). A payload that is
not msgpack, or holds what JSON cannot (bytes, NaN), goes to ``<key>#invalid`` with its
original bytes in base64, so nothing received is lost. Liveliness changes are ``{"alive":
true}`` on the token's key (``<key>#delete`` for a withdrawal).

The file is chunked (small chunks, flushed as they close) so that a recording cut short by a
SIGKILL of the supervisor can still be read up to its last complete chunk: see
:func:`recover`, which rewrites such a file into a well-formed one. Older recordings (message
encoding msgpack) read the same through :func:`iter_messages` and convert with
:func:`export_foxglove`.
"""

from __future__ import annotations

import base64
import json
import logging
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any, Final, Protocol

import msgpack
import orjson
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from dat_mesh.errors import DatMeshError
from dat_mesh.protocol import wire
from dat_mesh.protocol.keyexpr import parse_key
from dat_mesh.results.derived import Derived

log = logging.getLogger(__name__)

CHUNK_SIZE = 64 * 1024  # bytes; small so a killed run loses at most a fraction of a second
MCAP_MAGIC = b"\x89MCAP0\r\n"

_ALIVE_SCHEMA: dict = {"type": "object", "properties": {"alive": {"type": "boolean"}},
                       "required": ["alive"], "additionalProperties": False}
_INVALID_SCHEMA: dict = {"type": "object", "properties": {
    "reason": {"type": "string"}, "msgpack_base64": {"type": "string"}},
    "required": ["reason", "msgpack_base64"], "additionalProperties": False}


class RecordingError(DatMeshError):
    """A file that is not a dat-mesh recording (not MCAP, or no run in it)."""


class LiveSink(Protocol):
    """Where the recorder mirrors what it writes, e.g. the Foxglove live view."""

    def publish(self, topic: str, schema_name: str, schema: bytes, data: bytes, log_time: int) -> None: ...


def _inline_refs(schema: dict) -> dict:
    """The schema with every ``$ref`` to ``$defs`` replaced by its definition: each channel's
    schema then stands alone, for readers (scripts, older tools) that resolve no references."""
    defs = schema.get("$defs", {})

    def walk(node: Any) -> Any:
        if isinstance(node, dict):
            ref = node.get("$ref")
            if isinstance(ref, str) and ref.startswith("#/$defs/"):
                return walk(defs[ref.split("/")[-1]])
            return {k: walk(v) for k, v in node.items() if k != "$defs"}
        if isinstance(node, list):
            return [walk(v) for v in node]
        return node

    return walk(schema)


#: Key kinds whose messages carry float64 arrays as msgpack bin (agent hosts' block messages
#: and telemetry): recorded as ``{"msgpack_base64": ...}``, the received bytes, not as JSON
#: numbers (a 1,000-agent host's batch is ~0.5 MB of arrays).
BINARY_KINDS: Final = frozenset({"blk", "htel"})
_BINARY_SCHEMA: Final = {"type": "object", "properties": {"msgpack_base64": {"type": "string"}},
                         "required": ["msgpack_base64"]}


def wire_schema(kind: str) -> tuple[str, dict]:
    """(schema name, JSON schema) of the messages of a key kind."""
    if kind == "alive":
        return "dat_mesh.Liveliness", _ALIVE_SCHEMA
    if kind in BINARY_KINDS:
        return f"dat_mesh.{kind}.Binary", _BINARY_SCHEMA
    model = wire.MODELS.get(kind)
    if model is None:
        return f"dat_mesh.{kind}", {"type": "object"}
    return f"dat_mesh.{model.__name__}", _inline_refs(model.model_json_schema())


def to_json(payload: bytes) -> tuple[bytes | None, Any]:
    """(JSON bytes, decoded object) of a msgpack map, or (None, reason) when JSON cannot hold it.

    orjson writes NaN and infinities as ``null``: output holding a ``null`` (rare: only free-form
    fields carry None) is checked again with the standard library, which refuses them."""
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception as e:  # noqa: BLE001 - msgpack raises several unrelated types
        return None, f"undecodable: {type(e).__name__}"
    if not isinstance(obj, dict):
        return None, f"top level is {type(obj).__name__}, not a map"
    return dump_json(obj), obj


def dump_json(obj: Any) -> bytes | None:
    """Compact JSON of ``obj``, or None when it holds bytes, NaN or an infinity."""
    try:
        data = orjson.dumps(obj)
    except TypeError:
        return None
    if b"null" in data:
        try:
            json.dumps(obj, allow_nan=False)
        except ValueError:
            return None
    return data


class _NoFile:
    """The writer of a recorder that only feeds a live view (``Recorder(None, live)``)."""

    def __init__(self) -> None:
        self._ids = 0

    def register_schema(self, **_: Any) -> int:
        self._ids += 1
        return self._ids

    register_channel = register_schema

    def add_message(self, **_: Any) -> None:
        pass

    def finish(self) -> None:
        pass


class Recorder:
    """Writes (key, payload) pairs as JSON MCAP messages, and the derived channels beside them.

    ``path`` None: no file, only the ``live`` view (what the supervisor shows during a run;
    the file is written from the segments at the end). ``derive_from_telemetry`` False: the
    derived channels are fed by the caller (:meth:`derive_rows`), not by the recorded ``tel``
    messages (the final recording derives them from the judged record)."""

    def __init__(self, path: Path | None, live: LiveSink | None = None, derived: bool = True,
                 derive_from_telemetry: bool = True, align_samples: bool = False):
        self.path = path
        self.live = live
        self._f: IO[bytes] | None = None
        self._w: Any = _NoFile()
        if path is not None:
            self._f = path.open("wb")
            self._w = Writer(self._f, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
            self._w.start(profile="dat-mesh", library="dat-mesh")
        self.derive_from_telemetry = derive_from_telemetry
        # live samples come one agent at a time, each of its own round: the derived channels
        # get a frame of every running agent's newest row once each has a newer one
        self.align_samples = align_samples
        self._latest: dict[int, dict] = {}
        self._frame_k = -1
        self._schemas: dict[str, tuple[int, bytes]] = {}  # schema name -> (id, JSON bytes)
        # topic -> (channel id, schema name, schema JSON, key kind)
        self._channels: dict[str, tuple[int, str, bytes, str]] = {}
        self._seq: dict[str, int] = {}
        self.derived = Derived(self._emit) if derived else None
        self.count = 0
        self.derive_errors = 0
        self.closed = False

    def _channel(self, topic: str, name: str, schema: dict,
                 metadata: dict[str, str]) -> tuple[int, str, bytes, str]:
        ch = self._channels.get(topic)
        if ch is None:
            sid, data = self._schemas.get(name, (0, b""))
            if not sid:
                data = json.dumps(schema).encode()
                sid = self._w.register_schema(name=name, encoding="jsonschema", data=data)
                self._schemas[name] = (sid, data)
            cid = self._w.register_channel(topic=topic, message_encoding="json", schema_id=sid,
                                           metadata=metadata)
            ch = self._channels[topic] = (cid, name, data, metadata.get("kind", ""))
        return ch

    def _write(self, ch: tuple[int, str, bytes, str], topic: str, data: bytes, log_time: int,
               publish_time: int | None = None) -> None:
        n = self._seq.get(topic, 0) + 1
        self._seq[topic] = n
        self._w.add_message(channel_id=ch[0], log_time=log_time, data=data,
                            publish_time=log_time if publish_time is None else publish_time,
                            sequence=n)
        if self.live is not None:
            self.live.publish(topic, ch[1], ch[2], data, log_time)

    def record(self, key: str, payload: bytes, kind: str = "put", log_time: int | None = None) -> None:
        """Record one sample as received (``payload``: msgpack; ``kind``: put or delete)."""
        if self.closed:
            return
        now = time.time_ns() if log_time is None else log_time
        topic = key if kind == "put" else f"{key}#delete"
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._key_channel(key, topic, kind)
        k = ch[3]
        self.count += 1
        if k == "alive":
            self._write(ch, topic, b'{"alive":true}' if kind == "put" else b'{"alive":false}', now)
            if self.derived is not None:
                parts = parse_key(key)
                self.derived.on_liveliness(parts.agent if parts else None,
                                           (parts.name if parts else None) or key, kind == "put", now)
            return
        if k in BINARY_KINDS:  # agent hosts' arrays: the msgpack bytes as they came, in base64
            self._write(ch, topic, b'{"msgpack_base64":"' + base64.b64encode(payload) + b'"}', now)
            return
        data, obj = to_json(payload)
        if data is None:
            self._record_invalid(key, topic, kind, k, payload, obj if isinstance(obj, str) else
                                 "not JSON: bytes, NaN or infinity", now)
            return
        self._write(ch, topic, data, now)
        if self.derived is not None and kind == "put" and (
                k == "meta" or k == "tel" and self.derive_from_telemetry):
            self._derive(k, obj, now)

    def _align(self, obj: dict, now: int) -> None:
        """A sample into the current frame; a frame complete (every running agent has a row
        newer than the last frame) goes to the derived channels as one round: the oldest of
        its rows' rounds (the rows are of nearby rounds, a live view's approximation)."""
        d = self.derived
        assert d is not None
        a, rows = obj.get("sender"), obj.get("rows")
        if d.sc is None or not isinstance(a, int) or not isinstance(rows, list) or not rows:
            return
        row = rows[-1]
        if not isinstance(row, dict) or not isinstance(row.get("k"), int):
            return
        self._latest[a] = row
        running = [b for b in d.running_ids if b not in d.gone]
        if not running or any(b not in self._latest or self._latest[b]["k"] <= self._frame_k
                              for b in running):
            return
        k = min(self._latest[b]["k"] for b in running)
        t = k * d.sc.run.dt
        for b in running:
            d.on_telemetry({"sender": b, "rows": [{**self._latest[b], "k": k, "t": t}]}, now)
        self._frame_k = k

    def derive_rows(self, agent: int, rows: list[dict], now: int) -> None:
        """Rows for the derived channels that come from elsewhere than a ``tel`` message."""
        if self.derived is not None and not self.closed:
            self._derive("tel", {"sender": agent, "rows": rows}, now)

    def _derive(self, k: str, obj: dict, now: int) -> None:
        """Feed the derived channels; a message they cannot use costs them, never the recording."""
        assert self.derived is not None
        try:
            if k == "tel" and self.align_samples:
                self._align(obj, now)
            elif k == "tel":
                self.derived.on_telemetry(obj, now)
            else:
                self.derived.on_meta(obj)
        except Exception as e:  # noqa: BLE001 - unchecked input from the network
            self.derive_errors += 1
            if self.derive_errors == 1:
                log.warning("derived channels: skipped a %s message they cannot use (%s: %s)",
                            k, type(e).__name__, e)

    def _key_channel(self, key: str, topic: str, kind: str) -> tuple[int, str, bytes, str]:
        parts = parse_key(key)
        k = parts.kind if parts is not None else "unknown"
        return self._channel(topic, *wire_schema(k), {"kind": k, "sample": kind})

    def record_refused(self, key: str, reason: str, payload: bytes, log_time: int) -> None:
        """A message a receiver refused (its first bytes as received) on ``<key>#invalid``."""
        if self.closed:
            return
        parts = parse_key(key)
        self.count += 1
        self._record_invalid(key, key, "put", parts.kind if parts else "unknown", payload, reason,
                             log_time)

    def _record_invalid(self, key: str, topic: str, kind: str, k: str, payload: bytes, reason: str,
                        now: int) -> None:
        """A payload JSON cannot hold: its bytes in base64 on ``<topic>#invalid``."""
        inv = f"{topic}#invalid"
        ch = self._channels.get(inv) or self._channel(inv, "dat_mesh.Invalid", _INVALID_SCHEMA,
                                                      {"kind": k, "sample": kind})
        data = json.dumps({"reason": reason, "msgpack_base64": base64.b64encode(payload).decode()})
        self._write(ch, inv, data.encode(), now)

    def _emit(self, topic: str, name: str, schema: dict, msg: dict, log_time: int) -> None:
        """A derived message: written like the others, stamped with its run time."""
        ch = self._channels.get(topic) or self._channel(topic, name, schema, {"kind": "derived"})
        data = dump_json(msg)
        if data is None:
            return  # a diverged run: NaN/inf values have no JSON form and no place in a plot
        self._write(ch, topic, data, log_time)

    def flush(self) -> None:
        if not self.closed and self._f is not None:
            self._f.flush()

    def close(self) -> None:
        if self.closed:
            return
        try:
            if self.derived is not None:
                self.derived.finish()
        finally:
            self.closed = True
            try:
                self._w.finish()
            finally:
                if self._f is not None:
                    self._f.close()


class Spool:
    """Received samples held for the recorder, filled from a delivery thread, drained in
    batches: the per-round messages of a lock-step run (an estimate per agent per round, and
    the control values) are appended here by zenoh's thread at a cost of a list append, and
    checked and recorded a batch at a time, with the time each one was received, instead of
    waking the event loop for every one. Thread-safe: ``list.append`` is atomic and
    :meth:`take` swaps the list out under a lock."""

    __slots__ = ("_items", "_lock", "taken")

    def __init__(self) -> None:
        self._items: list[tuple[int, str, bytes]] = []
        self._lock = threading.Lock()
        self.taken = 0

    def add(self, key: str, payload: bytes) -> None:
        """Any thread: one received sample (a put), stamped now."""
        self._items.append((time.time_ns(), key, payload))

    def take(self) -> list[tuple[int, str, bytes]]:
        """Everything held so far, oldest first: (receive time [ns], key, payload)."""
        with self._lock:
            items, self._items = self._items, []
        self.taken += len(items)
        return items

    def __len__(self) -> int:
        return len(self._items)


def _raw(topic: str, encoding: str, kind: str, data: bytes) -> tuple[str, bytes] | None:
    """(key topic, msgpack payload) of one stored message, whatever the file's encoding;
    None for a derived message."""
    if encoding != "json":
        return topic, data
    if topic.startswith("/derived/"):
        return None
    if topic.endswith("#invalid"):
        return topic[: -len("#invalid")], base64.b64decode(json.loads(data)["msgpack_base64"])
    if kind in BINARY_KINDS:
        return topic, base64.b64decode(json.loads(data)["msgpack_base64"])
    if kind == "alive":
        return topic, b""
    return topic, msgpack.packb(json.loads(data), use_bin_type=True)


def iter_messages(path: Path) -> Iterator[tuple[str, int, bytes]]:
    """(topic, log_time_ns, msgpack payload) of every recorded message of a well-formed
    recording, old (msgpack) or new (JSON): the bytes the supervisor received, so callers
    decode them with the wire module. Derived channels are skipped."""
    with path.open("rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            got = _raw(channel.topic, channel.message_encoding, channel.metadata.get("kind", ""),
                       message.data)
            if got is not None:
                yield got[0], message.log_time, got[1]


def check_mcap(path: Path) -> None:
    """Raise :class:`RecordingError` unless ``path`` starts like an MCAP file."""
    with path.open("rb") as f:
        head = f.read(len(MCAP_MAGIC))
    if head != MCAP_MAGIC:
        raise RecordingError(f"{path} is not an MCAP recording (it does not start with the MCAP magic)")


def recover(src: Path, dst: Path) -> int:
    """Copy the complete records of a truncated recording into a well-formed file.

    Returns the number of recorded messages recovered (derived ones are copied, not counted, so
    the figure matches :func:`iter_messages`). Streams the source without seeking, stops at
    the first incomplete record. Raises :class:`RecordingError` for a file that is not MCAP.
    """
    from mcap.records import Channel, Message, Schema

    check_mcap(src)
    out = dst.open("wb")
    w = Writer(out, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
    w.start(profile="dat-mesh", library="dat-mesh (recovered)")
    n = 0
    schema_map: dict[int, int] = {}
    chan_map: dict[int, int] = {}
    derived: set[int] = set()
    try:
        with src.open("rb") as f:
            try:
                for rec in StreamReader(f).records:
                    if isinstance(rec, Schema):
                        schema_map[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
                    elif isinstance(rec, Channel):
                        chan_map[rec.id] = w.register_channel(
                            rec.topic, rec.message_encoding, schema_map.get(rec.schema_id, 0),
                            dict(rec.metadata))
                        if rec.topic.startswith("/derived/"):
                            derived.add(rec.id)
                    elif isinstance(rec, Message) and rec.channel_id in chan_map:
                        w.add_message(chan_map[rec.channel_id], rec.log_time, rec.data,
                                      rec.publish_time, rec.sequence)
                        n += rec.channel_id not in derived
            except Exception:  # noqa: BLE001 - a truncated tail ends the copy, by design
                pass
    finally:
        w.finish()
        out.close()
    return n


def readable(path: Path, scratch: Path) -> tuple[Path, bool]:
    """``path`` if it reads to its end, else a recovered copy written to ``scratch``; and
    whether the file had a clean end (a cut-short file is a killed writer)."""
    check_mcap(path)
    try:
        with path.open("rb") as f:
            for _ in make_reader(f).iter_messages(log_time_order=False):
                pass
        return path, True
    except Exception:  # noqa: BLE001 - no summary section or a torn chunk: the file was cut short
        recover(path, scratch)
        return scratch, False


def export_foxglove(src: Path, dst: Path) -> int:
    """Rewrite a recording (an older one with msgpack messages, or a cut-short one) into the
    Foxglove-ready form: JSON messages, a schema per channel, the derived channels. Keeps every
    message's log time. Returns the number of messages written (derived ones not counted)."""
    path, _clean = readable(src, dst.with_suffix(".recovered.mcap"))
    rec = Recorder(dst)
    try:
        for topic, log_time, payload in iter_messages(path):
            base = topic.removesuffix("#delete")
            rec.record(base, payload, "delete" if base != topic else "put", log_time=log_time)
    finally:
        rec.close()
        if path != src:
            path.unlink(missing_ok=True)
    return rec.count
