"""Where a process's journal goes: its segment file, or the supervisor over zenoh.

A process spawned by the supervisor writes ``<out>/segments/<identity>.<inc>.seg`` itself
(``--segments DIR``): a chunk is one ``os.write`` on a file opened with ``O_APPEND``, so a
SIGKILL loses at most the chunk not yet written. A process started by hand on another host
(no ``--segments``) streams its chunks, sealed for the supervisor, on ``seg/<identity>``;
the supervisor appends them to the same folder as they arrive (reliable transport, congestion
control BLOCK: a chunk is lost only with its link). Either way the supervisor reads the
folder at the end (:mod:`dat_mesh.results.evidence`).
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from dat_mesh.engine.journal import FLUSH_EVERY, Journal
from dat_mesh.protocol.segment import first_chunk, segment_name


def clear_stale(folder: Path, run: str) -> list[str]:
    """Remove the segments an earlier run left in ``folder`` (a run into an ``--out`` used
    before): files open with ``O_APPEND``, so the new run's chunks would follow the old
    ones, and the judge would name each old chunk, rightly, as one of another run. A file is
    stale when its first chunk names another run; one that does not decode is left for the
    judge to report. Returns the names removed."""
    gone: list[str] = []
    for p in sorted(folder.glob("*.seg")) if folder.is_dir() else []:
        chunk = first_chunk(p)
        if chunk is not None and chunk.run != run:
            p.unlink(missing_ok=True)
            gone.append(p.name)
    return gone


class SegmentSink:
    """Writes ``journal``'s chunks to ``folder`` and/or hands them to ``publish``.

    ``locked`` is the context manager under which the journal is touched (an agent's lock:
    its delivery threads record too); the chunk is encoded outside it."""

    def __init__(self, journal: Journal, folder: Path | None,
                 publish: Callable[[bytes], None] | None = None,
                 locked: Callable[[], contextlib.AbstractContextManager[object]] | None = None) -> None:
        self.journal = journal
        self.publish = publish
        self.locked = locked or contextlib.nullcontext
        self.fd: int | None = None
        self.path: Path | None = None
        self.written = 0
        if folder is not None:
            folder.mkdir(parents=True, exist_ok=True)
            self.path = folder / segment_name(journal.identity, journal.inc)
            self.fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)

    def _out(self, chunk: bytes | None) -> None:
        if chunk is None:
            return
        if self.fd is not None:
            os.write(self.fd, chunk)
        if self.publish is not None:
            with contextlib.suppress(Exception):  # a closed session: the file has it
                self.publish(chunk)
        self.written += 1

    def flush(self, last: bool = False) -> None:
        """Write what the journal holds now (the final chunk with ``last``)."""
        with self.locked():
            taken = self._take(last)
        if taken is not None:
            self._out(self.journal.encode(taken, last))

    def flush_locked(self) -> None:
        """:meth:`flush` by a caller that holds the lock already (a rare event: the record
        must be on disk before a status that lets the supervisor kill the process)."""
        taken = self._take(False)
        if taken is not None:
            self._out(self.journal.encode(taken))

    def _take(self, last: bool) -> tuple[int, list] | None:
        j = self.journal
        return None if j.closed else j.take(time.time_ns(), last)

    async def run(self) -> None:
        """Flush every FLUSH_EVERY seconds until cancelled."""
        while True:
            await asyncio.sleep(FLUSH_EVERY)
            self.flush()

    def close(self) -> None:
        """The final chunk, and the file closed (idempotent)."""
        try:
            self.flush(last=True)
        finally:
            if self.fd is not None:
                os.close(self.fd)
                self.fd = None


def process_sink(journal: Journal, folder: Path | None, tr: Any, key: str,
                 seal: Callable[[str, bytes], bytes],
                 locked: Callable[[], contextlib.AbstractContextManager[object]] | None = None
                 ) -> SegmentSink:
    """A child process's sink: the run's segments folder, or (a process started by hand, no
    folder) its chunks sealed for the supervisor on ``key`` (``seg/<identity>``), reliably."""
    publish = None
    if folder is None:
        tr.declare_publisher(key, block=True)

        def publish(chunk: bytes) -> None:
            tr.put(key, seal(key, chunk))
    return SegmentSink(journal, folder, publish, locked)


@contextlib.contextmanager
def pumping(sink: SegmentSink) -> Iterator[SegmentSink]:
    """The sink flushed in the background while the body runs, and closed after it."""
    task = asyncio.ensure_future(sink.run())
    try:
        yield sink
    finally:
        task.cancel()
        sink.close()
