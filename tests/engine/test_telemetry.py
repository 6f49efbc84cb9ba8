"""The sampling rule of rows on the wire (engine/telemetry.py), shared by agents, hosts and
the simulated world."""

from __future__ import annotations

from dat_mesh.engine.telemetry import AGENT_SAMPLE_EVERY, Sampler


def test_one_sample_per_period_and_the_newest_row_held_for_the_flush():
    s: Sampler[int] = Sampler(AGENT_SAMPLE_EVERY)
    sent = [k for k in range(1000) if s.offer(k * 0.001, k) is not None]  # 1 kHz rounds, 1 s
    assert sent[0] == 0 and len(sent) == 30  # 30 a second
    assert all(b - a in (33, 34) for a, b in zip(sent, sent[1:], strict=False))
    assert s.flush() == 999 and s.flush() is None  # the last word, once
    assert s.offer(10.0, 5) == 5 and s.flush() is None  # a row sent is not held
