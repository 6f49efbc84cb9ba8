"""The one command gate of every process kind (engine/commands.py): sequence, start skew,
what the process takes, the schedule."""

from __future__ import annotations

from dat_mesh.engine.commands import SEQ_WINDOW, START_SKEW, CommandGate

NOW = 1_800_000_000.0


def test_a_replay_is_a_duplicate_and_an_old_seq_is_out_of_sequence():
    g = CommandGate()
    assert g.admit("start", 1, NOW, NOW) is None
    no = g.admit("start", 1, NOW, NOW)
    assert no is not None and no.reason == "duplicate"
    assert g.admit("stop", SEQ_WINDOW + 10, None, NOW) is None
    no = g.admit("gone", 2, None, NOW)  # never seen, but far behind the newest
    assert no is not None and no.reason == "command" and "out of sequence" in no.why
    assert g.admit("gone", 10, None, NOW) is None  # inside the window: late, still taken


def test_a_start_epoch_far_from_the_clock_is_refused():
    g = CommandGate()
    no = g.admit("start", 1, NOW - 2 * START_SKEW, NOW)
    assert no is not None and no.reason == "command" and "-60 s from now" in no.why
    assert g.admit("start", 2, NOW + START_SKEW / 2, NOW) is None
    no = g.admit("start", 3, True, NOW)  # not a number: no epoch to judge, the decoder's job
    assert no is None


def test_only_what_the_process_takes_and_only_when_scheduled():
    lockstep = CommandGate(who="a lock-step agent")
    no = lockstep.admit("leave", 1, None, NOW)
    assert no is not None and "not a command a lock-step agent takes" in no.why
    asked: list[str] = []

    def schedule(cmd: str) -> str | None:
        asked.append(cmd)
        return None if cmd == "leave" else f"no {cmd} scheduled"

    rt = CommandGate(frozenset({"leave", "partition", "heal"}), who="a real-time agent")
    assert rt.admit("leave", 1, None, NOW, schedule) is None
    no = rt.admit("heal", 2, None, NOW, schedule)
    assert no is not None and no.why.endswith("no heal scheduled")
    no = rt.admit("pause", 3, None, NOW, schedule)
    assert no is not None and "not a command" in no.why
    assert asked == ["leave", "heal"]  # the schedule is asked only for what it decides
    assert rt.admit("heal", 2, None, NOW, lambda c: None) is None  # a refusal is not "seen"


def test_the_seen_set_stays_bounded():
    g = CommandGate()
    for seq in range(1, 20 * SEQ_WINDOW):
        assert g.admit("gone", seq, None, NOW) is None
    assert len(g.seen) <= 4 * SEQ_WINDOW + 1
    no = g.admit("gone", 20 * SEQ_WINDOW - 1, None, NOW)
    assert no is not None and no.reason == "duplicate"
