"""A process's journal: the record of what it sent, took and refused, kept at the source.

Every role (agent, agent host, injector, supervisor) and the simulated world keep one
:class:`Journal` per process incarnation. Recording is an append to a list (a fraction of a
microsecond, on the hot path); every :data:`FLUSH_EVERY` seconds, or when
:data:`FLUSH_RECORDS` records are waiting, :meth:`Journal.poll` hands back one encoded chunk
(:mod:`dat_mesh.protocol.segment`), which the driver writes to its segment file (and, for a
process started on another host, publishes to the supervisor). Nothing here reads a clock or
touches a file: times come in as arguments, as everywhere in the engines.

Callers serialise their calls (an agent records under its lock; the injector and the
supervisor on their event loops).
"""

from __future__ import annotations

from typing import Any, Final

import numpy as np

from dat_mesh.protocol import segment as seg
from dat_mesh.protocol.segment import DROP_HEAD

#: A chunk goes out at least this often [s] (a SIGKILLed process loses at most this much)...
FLUSH_EVERY: Final = 0.25
#: ... or when this many records wait (a chunk stays well under the decoder's bounds).
FLUSH_RECORDS: Final = 20_000


def _vec(a: np.ndarray | None) -> list[float] | None:
    return None if a is None else a.tolist()


class Journal:
    """The journal of ``identity``'s incarnation ``inc`` in run ``run``."""

    def __init__(self, run: str, identity: str, inc: int = 0) -> None:
        self.run, self.identity, self.inc = run, identity, inc
        self.recs: list[list[Any]] = []
        self.seq = 0  # chunks handed out so far
        self.records = 0  # records handed out so far
        self.last_flush: int | None = None
        self.closed = False

    # ------------------------------------------------------------ recording
    def sent(self, key: str, sealed: bytes, t_ns: int) -> None:
        self.recs.append([seg.SENT, t_ns, key, sealed])

    def took(self, key: str, sealed: bytes, t_ns: int) -> None:
        self.recs.append([seg.TOOK, t_ns, key, sealed])

    def dropped(self, key: str, reason: str, data: bytes, t_ns: int) -> None:
        self.recs.append([seg.DROP, t_ns, key[:seg.MAX_KEY], reason, bytes(data[:DROP_HEAD]),
                          len(data)])

    def row(self, t_ns: int, k: int, x: np.ndarray, z: np.ndarray, phi: np.ndarray,
            u: np.ndarray, d: np.ndarray, est: np.ndarray | None, xhat: np.ndarray | None,
            nbrs: list[int]) -> None:
        """The writer's own account of round k (vectors of shape (p,); ``nbrs`` 1-based)."""
        self.recs.append([seg.ROW, t_ns, k, x.tolist(), z.tolist(), phi.tolist(), u.tolist(),
                          d.tolist(), _vec(est), _vec(xhat), nbrs])

    def host_rows(self, payload: bytes, t_ns: int) -> None:
        self.recs.append([seg.HROWS, t_ns, payload])

    def event(self, name: str, t_ns: int, **fields: Any) -> None:
        self.recs.append([seg.EVENT, t_ns, name, fields])

    # ------------------------------------------------------------ chunks
    def due(self, t_ns: int) -> bool:
        """Whether a chunk should go out now."""
        if not self.recs:
            return False
        if len(self.recs) >= FLUSH_RECORDS:
            return True
        if self.last_flush is None:
            self.last_flush = t_ns  # the first record starts the clock
            return False
        return t_ns - self.last_flush >= FLUSH_EVERY * 1e9

    def poll(self, t_ns: int) -> bytes | None:
        """The next chunk when one is due, else None."""
        return self.chunk(t_ns) if self.due(t_ns) else None

    def take(self, t_ns: int, last: bool = False) -> tuple[int, list[list[Any]]] | None:
        """The records since the last chunk, taken out with their chunk's sequence number
        (None: nothing to say). A driver takes them under its lock and encodes them outside it
        (:meth:`encode`): the number is handed out here, under the lock, so that two flushes
        from two threads never encode one number twice (the reader keeps one chunk per number:
        a loaded agent host lost a chunk's 4,600 rows to that race)."""
        if self.closed or (not self.recs and not last):
            return None
        recs, self.recs = self.recs, []
        self.last_flush = t_ns
        if last:
            self.closed = True
        seq, self.seq = self.seq, self.seq + 1
        self.records += len(recs)
        return seq, recs

    def encode(self, taken: tuple[int, list[list[Any]]], last: bool = False) -> bytes:
        """A chunk from :meth:`take` as bytes of the segment."""
        seq, recs = taken
        return seg.encode_chunk(self.run, self.identity, self.inc, seq, recs, last)

    def chunk(self, t_ns: int, last: bool = False) -> bytes | None:
        """Everything recorded since the last chunk, as one chunk (None: nothing to say)."""
        taken = self.take(t_ns, last)
        return None if taken is None else self.encode(taken, last)

    def close(self, t_ns: int) -> bytes | None:
        """The final chunk (marked ``last``): the process ended cleanly."""
        return self.chunk(t_ns, last=True)
