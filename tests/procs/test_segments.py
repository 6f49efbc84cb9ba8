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


def _segment(folder, run: str, identity: str) -> None:
    j = Journal(run, identity, 0)
    sink = SegmentSink(j, folder)
    j.event("started", 1)
    sink._out(j.encode(j.take(10)))
    sink.close()


def test_a_run_into_a_used_folder_starts_from_no_segments(tmp_path):
    """Segments open with O_APPEND: a second run into the same ``--out`` once followed the
    first run's chunks with its own, and its judge named every old chunk as one of another
    run (an intrusion in the summary of an honest run). The supervisor clears the stale
    files first: those whose first chunk names another run; the run's own stay, and a file
    that does not decode is left for the judge to report."""
    from dat_mesh.procs.segments import clear_stale

    _segment(tmp_path, "old-run", "agent-1")
    _segment(tmp_path, "old-run", "supervisor")
    _segment(tmp_path, "new-run", "agent-2")  # started by hand before the supervisor
    (tmp_path / "agent-3.0.seg").write_bytes(b"not a segment")
    assert clear_stale(tmp_path, "new-run") == ["agent-1.0.seg", "supervisor.0.seg"]
    assert sorted(p.name for p in tmp_path.glob("*.seg")) == ["agent-2.0.seg", "agent-3.0.seg"]
    assert clear_stale(tmp_path / "absent", "new-run") == []
