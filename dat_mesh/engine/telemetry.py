"""How often a process's own rows go out as samples: one rule for agents, hosts and the
simulated world.

Every round's row goes into the process's record (``engine/journal.py``); what goes on the
wire (``tel/<i>``, ``htel/<h>``) is a sample, at most one per :attr:`Sampler.every` seconds:
the supervisor's progress, the live view and the lock-step injector's pacing need no more,
and the supervisor stays off the hot path. The newest row not sent is kept, so that a stop,
a status or a wait can send it first (:meth:`Sampler.flush`): the last word is never stale.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Generic, TypeVar, cast

from dat_mesh.protocol import wire

#: an agent's sampled rows [s]: 30 a second
AGENT_SAMPLE_EVERY = 1 / 30
#: an agent host's sampled round of its whole block [s] (a block's arrays are large)
HOST_SAMPLE_EVERY = 0.1

T = TypeVar("T")


@dataclass
class Sampler(Generic[T]):
    """One sample per ``every`` seconds of the caller's clock; the newest other row held."""

    every: float
    last: float = float("-inf")
    pending: T | None = None

    def offer(self, now: float, row: T) -> T | None:
        """The row to send now (``row``, when a sample is due), or None (``row`` is held)."""
        if now - self.last >= self.every:
            self.last = now
            self.pending = None
            return row
        self.pending = row
        return None

    def flush(self) -> T | None:
        """The held row, if any (sent now: before a stop, a status, a wait)."""
        row, self.pending = self.pending, None
        return row


def telemetry_row(law: str, h: float, k: int, x: Any, z: Any, phi: Any, u: Any, d: Any,
                  est: Any, xhat: Any, ids: list[int]) -> dict:
    """Round k's row as ``tel/<i>`` carries it (vectors as lists; the observer's estimate as
    ``dhat`` for AD-DAT, ``deltahat`` and ``xhat`` for AA-DAT)."""
    row = {"k": k, "t": k * h, "z": z.tolist(), "x": x.tolist(), "phi": phi.tolist(),
           "u": u.tolist(), "d": d.tolist(), "nbrs": ids}
    if law == "ad-dat":
        row["dhat"] = est.tolist()
    elif law == "aa-dat":
        row["deltahat"] = est.tolist()
        row["xhat"] = xhat.tolist()
    return row


def telemetry_payload(agent: int, seq: int, inc: int, row: dict) -> bytes:
    """One sampled row of agent ``agent`` as the payload of ``tel/<agent>`` (the row stays a
    plain dict: encode() packs it as it is)."""
    return wire.encode(wire.Telemetry.model_construct(
        v=wire.VERSION, sender=agent, seq=seq, inc=inc, rows=cast("list[wire.TelemetryRow]",
                                                                   [row])))
