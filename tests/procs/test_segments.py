"""A process's record and its segment file (engine/journal.py, procs/segments.py): chunk
numbers handed out where the records are taken, so that chunks encoded outside the lock never
share one."""

from __future__ import annotations

from dat_mesh.engine.journal import Journal
from dat_mesh.procs.segments import SegmentSink
from dat_mesh.protocol.segment import read_segment


def test_two_flushes_encoding_out_of_order_keep_every_chunk(tmp_path):
    """Two threads flush: each takes its records under the lock, then encodes and writes
    outside it, the second one first. Each chunk keeps the number it was taken with, and
    the segment reads back whole: every chunk, every record, nothing missing."""
    j = Journal("run", "host-1", 0)
    sink = SegmentSink(j, tmp_path)
    j.event("a", 1)
    first = j.take(10)
    j.event("b", 2)
    j.event("c", 3)
    second = j.take(20)
    assert first is not None and second is not None and first[0] != second[0]
    sink._out(j.encode(second))  # the later take is written first
    sink._out(j.encode(first))
    sink.close()
    read = read_segment(sink.path)
    seqs = sorted(c.seq for c in read.chunks)
    assert seqs == list(range(len(seqs))) and len(seqs) == 3  # and the final chunk
    assert sum(len(c.recs) for c in read.chunks) == 3 and read.damage is None
