"""The live view of a run: the recording's channels served over the Foxglove WebSocket protocol.

``dat-mesh run SCENARIO --live [PORT]`` starts a :class:`LiveView` (the ``foxglove-sdk``
WebSocket server, on 127.0.0.1 by default) and hands it to the recorder, which mirrors every
message it writes. The view is off the hot path by construction: a message goes out only when
a Foxglove client subscribes to its channel, and at most ``rate_hz`` messages per channel per
second of message time (receive time for raw channels, run time t for derived ones; the rest
are skipped here, never in the file), so a lock-step run that records thousands of estimates
per second costs the server a few dozen sends per channel. Decimating by message time rather
than by arrival keeps the derived plots evenly sampled although their rounds arrive in bursts
(one telemetry batch per agent every few dozen rounds). The derived channels of a round (x,
centroid, error, disturbance: one log time) are decimated as one frame, so a client's plots show
the same rounds whichever channel it subscribed to first; events and membership changes are
never skipped.
"""

from __future__ import annotations

import logging
from typing import Any

log = logging.getLogger(__name__)

#: Messages per second per channel sent to clients
RATE_HZ = 30.0
#: channels whose every message is sent (rare, and each one says something new)
NEVER_SKIPPED = frozenset({"/derived/events", "/derived/membership"})


class LiveView:
    """A Foxglove WebSocket server with one channel per recorded topic, created on first use."""

    def __init__(self, port: int = 0, host: str = "127.0.0.1", rate_hz: float = RATE_HZ,
                 name: str = "dat-mesh"):
        import foxglove

        self._fg = foxglove
        self.ctx = foxglove.Context()  # our own: nothing leaks into the SDK's global context
        self.server = foxglove.start_server(name=name, host=host, port=port, context=self.ctx)
        self.host = host
        self.port = int(self.server.port)
        self.min_gap_ns = int(1e9 / rate_hz)
        self._channels: dict[str, Any] = {}
        self._last: dict[str, int] = {}  # topic (or "/derived") -> log time of the last let through
        self.sent = 0
        self.closed = False

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def publish(self, topic: str, schema_name: str, schema: bytes, data: bytes, log_time: int) -> None:
        """Mirror one recorded message (JSON bytes), decimated per channel by message time."""
        if self.closed or not self.admit(topic, log_time):
            return
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._channels[topic] = self._fg.Channel(
                topic, message_encoding="json", context=self.ctx,
                schema=self._fg.Schema(name=schema_name, encoding="jsonschema", data=schema))
        if not ch.has_sinks():
            return  # nobody subscribed: no work
        ch.log(data, log_time=log_time)
        self.sent += 1

    def admit(self, topic: str, log_time: int) -> bool:
        """Whether a message of ``topic`` at ``log_time`` [ns] goes out: one per ``1 / rate_hz``
        of message time per channel, a round's derived channels (one log time) as one."""
        if topic in NEVER_SKIPPED:
            return True
        key = "/derived" if topic.startswith("/derived/") else topic
        last = self._last.get(key)
        if last is not None and last != log_time and 0 <= log_time - last < self.min_gap_ns:
            return False
        self._last[key] = log_time
        return True

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        for ch in self._channels.values():
            ch.close()
        self.server.stop()
