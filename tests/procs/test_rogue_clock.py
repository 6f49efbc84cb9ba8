"""The rogue's view of the run's round (which sets when each attack family strikes): its own
forgeries and a lone far-ahead estimate never move it, a real gap in what it received does
not freeze it. In-process: the rogue's sample handler fed by hand, no network."""

from __future__ import annotations

import msgpack

from dat_mesh.procs.rogue import AHEAD, CONFIRM, Rogue, RogueConfig
from dat_mesh.protocol.keyexpr import RunKeys


class _Sink:
    """A transport that keeps what is put (the rogue's own puts come back to it as samples,
    as zenoh hands a session its own publications)."""

    def __init__(self) -> None:
        self.puts: list[tuple[str, bytes]] = []

    def put(self, key: str, payload: bytes) -> None:
        self.puts.append((key, payload))


def _est(a: int, k: int, seq: int | None = None) -> bytes:
    return msgpack.packb({"v": 1, "sender": a, "k": k, "t": 0.0, "seq": k if seq is None else seq,
                          "inc": 0, "x": [0.5]})


def _rogue() -> tuple[Rogue, RunKeys]:
    r = Rogue(RogueConfig(run="clock"), _Sink())  # type: ignore[arg-type]
    return r, r.keys


def test_a_lone_far_ahead_estimate_does_not_move_the_round():
    r, keys = _rogue()
    for k in range(10):
        for a in (1, 2):
            r.on_sample(keys.est(a), _est(a, k), "put")
    assert r.k == 9
    for a in (1, 2):  # someone else's `far`: one sample per agent, 1,000 ahead
        r.on_sample(keys.est(a), _est(a, 1009, seq=10), "put")
    assert r.k == 9 and r.skipped == 2
    r.on_sample(keys.est(1), _est(1, 10), "put")
    assert r.k == 10 and r.latest[1][0]["k"] == 10


def test_a_gap_longer_than_the_window_is_taken_once_the_stream_confirms_it():
    r, keys = _rogue()
    for k in range(5):
        r.on_sample(keys.est(1), _est(1, k), "put")
    start = 4 + AHEAD + 200  # the rogue missed 300 rounds (a congested link drops)
    for i in range(CONFIRM - 1):
        r.on_sample(keys.est(1), _est(1, start + i), "put")
        assert r.k == 4
    r.on_sample(keys.est(1), _est(1, start + CONFIRM - 1), "put")
    assert r.k == start + CONFIRM - 1 and r.jumps == 1
    assert r.gap == start + CONFIRM - 1 - 4
    r.on_sample(keys.est(1), _est(1, start + CONFIRM), "put")  # and it goes on from there
    assert r.k == start + CONFIRM


def test_re_sent_rounds_inside_a_stream_past_the_window_neither_count_nor_reset_it():
    """Lock-step agents re-send a round or two back (a re-send, an answer): the stream past
    the window is still confirmed after CONFIRM rising rounds; a forgery far ahead of it
    first does not hold it up."""
    r, keys = _rogue()
    r.on_sample(keys.est(1), _est(1, 3), "put")
    start = 3 + AHEAD + 300
    r.on_sample(keys.est(1), _est(1, start + 5000), "put")  # someone's far-ahead forgery
    rounds = [start]
    for i in range(1, CONFIRM):
        rounds += [start + i - 1, start + i]  # the last round again (a re-send), the next
    for k in rounds[:-1]:
        r.on_sample(keys.est(1), _est(1, k), "put")
        assert r.k == 3
    r.on_sample(keys.est(1), _est(1, rounds[-1]), "put")
    assert r.k == start + CONFIRM - 1 and r.jumps == 1


def test_an_estimate_within_the_window_ends_a_stream_past_it():
    r, keys = _rogue()
    r.on_sample(keys.est(1), _est(1, 3), "put")
    far = 3 + AHEAD + 10
    for i in range(CONFIRM - 1):  # one short of confirming ...
        r.on_sample(keys.est(1), _est(1, far + i), "put")
    r.on_sample(keys.est(1), _est(1, 4), "put")  # ... then the run's own next round
    r.on_sample(keys.est(1), _est(1, far + CONFIRM), "put")  # counts from one again
    assert r.k == 4 and r.jumps == 0


def test_its_own_puts_coming_back_are_not_the_runs_traffic():
    r, keys = _rogue()
    for k in range(3):
        r.on_sample(keys.est(2), _est(2, k), "put")
    r.attack("far")  # estimates 1,000 ahead and with seq 2**63, put through the sink
    assert r.sent["far"] == 2
    for _ in range(CONFIRM + 1):  # even coming back many times, they are its own
        for key, payload in r.tr.puts:  # type: ignore[attr-defined]
            r.on_sample(key, payload, "put")
    assert r.k == 2 and r.skipped == 0
    assert r.latest[2][0]["seq"] == 2  # not its own seq = 2**63 copy of the round in hand
    assert all(p != payload for _, p in r.raw for _, payload in r.tr.puts)  # type: ignore[attr-defined]
