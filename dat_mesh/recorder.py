"""Recording every message of a run to MCAP: one channel per key expression, schemas attached.

The file is chunked (small chunks, flushed as they close) so that a recording cut short by a
SIGKILL of the supervisor can still be read up to its last complete chunk: see
:func:`recover`, which rewrites such a file into a well-formed one.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import IO

from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from dat_mesh import wire
from dat_mesh.keys import parse_key

CHUNK_SIZE = 64 * 1024  # bytes; small so a killed run loses at most a fraction of a second


class Recorder:
    """Writes (key, payload) pairs as MCAP messages; the message encoding is msgpack."""

    def __init__(self, path: Path):
        self.path = path
        self._f: IO[bytes] = path.open("wb")
        self._w = Writer(self._f, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
        self._w.start(profile="dat-mesh", library="dat-mesh")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self.count = 0
        self.closed = False

    def _schema(self, kind: str) -> int:
        sid = self._schemas.get(kind)
        if sid is None:
            model = wire.MODELS.get(kind)
            if model is not None:
                data = json.dumps(model.model_json_schema()).encode()
                name = f"dat_mesh.{model.__name__}"
            else:
                data, name = b"{}", f"dat_mesh.{kind}"
            sid = self._w.register_schema(name=name, encoding="jsonschema", data=data)
            self._schemas[kind] = sid
        return sid

    def record(self, key: str, payload: bytes, kind: str = "put") -> None:
        if self.closed:
            return
        topic = key if kind == "put" else f"{key}#delete"
        ch = self._channels.get(topic)
        if ch is None:
            parts = parse_key(key)
            k = parts.kind if parts is not None else "unknown"
            ch = self._w.register_channel(topic=topic, message_encoding="msgpack",
                                          schema_id=self._schema(k),
                                          metadata={"kind": k, "sample": kind})
            self._channels[topic] = ch
        n = self._seq.get(topic, 0) + 1
        self._seq[topic] = n
        now = time.time_ns()
        self._w.add_message(channel_id=ch, log_time=now, data=payload, publish_time=now,
                            sequence=n)
        self.count += 1

    def flush(self) -> None:
        if not self.closed:
            self._f.flush()

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        try:
            self._w.finish()
        finally:
            self._f.close()


def iter_messages(path: Path) -> Iterator[tuple[str, int, bytes]]:
    """(topic, log_time_ns, payload) of every message in a well-formed recording."""
    with path.open("rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            yield channel.topic, message.log_time, message.data


def recover(src: Path, dst: Path) -> int:
    """Copy the complete records of a truncated recording into a well-formed file.

    Returns the number of messages recovered. Streams the source without seeking, stops at the
    first incomplete record.
    """
    from mcap.records import Channel, Message, Schema

    out = dst.open("wb")
    w = Writer(out, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
    w.start(profile="dat-mesh", library="dat-mesh (recovered)")
    n = 0
    schema_map: dict[int, int] = {}
    chan_map: dict[int, int] = {}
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
                    elif isinstance(rec, Message) and rec.channel_id in chan_map:
                        w.add_message(chan_map[rec.channel_id], rec.log_time, rec.data,
                                      rec.publish_time, rec.sequence)
                        n += 1
            except Exception:  # noqa: BLE001 - a truncated tail ends the copy, by design
                pass
    finally:
        w.finish()
        out.close()
    return n
