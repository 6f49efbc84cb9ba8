"""After decoding: the per-sender freshness guard and the drop counter, and the reasons a
receiver drops a message for (decoding's, the guard's and the receivers' own checks)."""

from __future__ import annotations

import logging
from collections.abc import Hashable
from typing import Final

from dat_mesh.errors import WireError

log = logging.getLogger(__name__)

DECODE_REASONS: Final[tuple[str, ...]] = (
    "undecodable",
    "schema",
    "version",
    "non_finite",
    "sender_mismatch",
    "dimension",
    "oversize",
)
GUARD_REASONS: Final[tuple[str, ...]] = ("stale", "duplicate", "jump")
#: Reasons of the receivers' own checks after decoding: ``auth`` (not sealed for us by the key's
#: sender in this run, checked before decoding), ``late`` (an authenticated copy of a round the
#: receiver is already past: re-sends crossing on the wire, expected in every run and shown apart
#: from the drops that mean something, see :data:`EXPECTED_REASONS`), ``window`` (a round or time
#: the receiver cannot use: far ahead or far behind its own), ``not_target`` (a control value for
#: an agent the scenario does not inject into), ``command`` (a command refused: unscheduled, or a
#: start epoch far from now), ``ahead`` (telemetry for rounds beyond what the run can have
#: reached), ``equivocation`` (a second, different value for a round in hand: someone speaks with
#: the sender's keys), ``not_neighbour``, ``not_agent``, ``derivative`` (a real-time estimate's
#: ``xdot`` absurd: not applied, the estimate's x is taken).
CHECK_REASONS: Final[tuple[str, ...]] = (
    "auth", "late", "window", "not_target", "command", "ahead", "equivocation", "not_neighbour",
    "not_agent", "derivative")
#: SequenceGuard bounds: an incarnation grows by at most INC_JUMP across one token loss; seq
#: by at most SEQ_JUMP plus SEQ_PER_ROUND per round (re-sends of a stalled round included).
INC_JUMP: Final = 2
SEQ_JUMP: Final = 10_000
SEQ_PER_ROUND: Final = 1_000
DROP_REASONS: Final[tuple[str, ...]] = DECODE_REASONS + GUARD_REASONS + CHECK_REASONS
#: Drops every healthy run has (counted, never applied, but no sign of trouble).
EXPECTED_REASONS: Final[frozenset[str]] = frozenset({"late"})


class SequenceGuard:
    """Per-sender freshness check, applied to messages that decoded cleanly.

    State per sender: incarnation, newest accepted round ``k`` and last accepted ``seq``.
    :meth:`check` returns None and records the message when it is accepted, otherwise a
    reason without recording anything:

    - ``stale``: an older incarnation, a round older than the newest accepted, or, within the
      newest round, a sequence number older than the last accepted (a late, reordered copy);
    - ``duplicate``: the last accepted sequence number again (a replay);
    - ``jump``: a jump no genuine sender makes: a newer incarnation while the current one is
      still alive (a sender's incarnation changes only after its token vanished, see
      :meth:`forget`; then it may grow by at most :data:`INC_JUMP`, even when late messages
      of the forgotten incarnation came first), or a sequence number
      further ahead than :data:`SEQ_JUMP` plus :data:`SEQ_PER_ROUND` per round advanced.

    A later message of the same round (same ``k``, higher ``seq``) is accepted: a re-send
    supersedes. Sequence numbers order copies *within* a round only: a message of a newer round
    is accepted whatever its seq (within the jump bound), so one message with an absurd seq
    cannot make the sender's genuine messages "stale" beyond its round. Rounds far ahead are
    the receiver's business (it knows where it is: see the agents' windows).
    """

    __slots__ = ("_open", "_state")

    def __init__(self) -> None:
        self._state: dict[Hashable, tuple[int, int, int]] = {}  # sender -> (inc, k, seq)
        self._open: dict[Hashable, int] = {}  # sender -> incarnation floor after a forget

    def check(self, sender: Hashable, k: int, seq: int, inc: int = 0) -> str | None:
        cur = self._state.get(sender)
        floor = self._open.get(sender)
        if cur is None or (floor is not None and inc > cur[0]):
            # the sender's token vanished: the next incarnation may come. Messages of the
            # forgotten one are still taken (the same process back after its token lapsed)
            # but do not close the door: one of them arriving late, after the token vanished
            # (in flight, or delayed), had locked the rejoined process out for good ("jump")
            if floor is not None:
                if inc < floor:
                    return "stale"
                if inc > floor + INC_JUMP:
                    return "jump"
                if inc > floor:
                    del self._open[sender]
            self._state[sender] = (inc, k, seq)
            return None
        c_inc, c_k, c_seq = cur
        if inc != c_inc:
            return "stale" if inc < c_inc else "jump"
        if k < c_k:
            return "stale"
        if k == c_k:
            if seq == c_seq:
                return "duplicate"
            if seq < c_seq:
                return "stale"
        if seq - c_seq > SEQ_JUMP + SEQ_PER_ROUND * (k - c_k):
            return "jump"
        self._state[sender] = (inc, k, seq)
        return None

    def forget(self, sender: Hashable) -> None:
        """The sender's token vanished: its next process may restart its rounds and seqs and
        bump its incarnation (by at most :data:`INC_JUMP`)."""
        cur = self._state.pop(sender, None)
        if cur is not None:
            self._open[sender] = cur[0]

    def newest(self, sender: Hashable) -> tuple[int, int, int] | None:
        """(inc, k, seq) of the newest accepted message of ``sender``, or None."""
        return self._state.get(sender)

    def __repr__(self) -> str:
        return f"SequenceGuard(senders={len(self._state)})"


class DropCounter:
    """Counts dropped messages per reason; logs the first occurrence of each reason once."""

    __slots__ = ("_counts", "_logger", "last", "n", "name")

    def __init__(self, name: str = "", logger: logging.Logger | None = None) -> None:
        self.name = name
        self._counts: dict[str, int] = {}
        self._logger = logger or log
        self.n = 0  # drops so far (a caller compares it before and after a check)
        self.last = ""  # the reason of the newest drop

    def drop(self, reason: str, detail: str = "", key: str | None = None) -> None:
        n = self._counts.get(reason, 0)
        self._counts[reason] = n + 1
        self.n += 1
        self.last = reason
        if n == 0:
            where = f" on {key}" if key else ""
            who = f"{self.name}: " if self.name else ""
            self._logger.warning(
                "%sdropped a message%s: %s%s (further '%s' drops are only counted)",
                who,
                where,
                reason,
                f" ({detail})" if detail else "",
                reason,
            )

    def drop_error(self, err: WireError, key: str | None = None) -> None:
        self.drop(err.reason, err.detail, key)

    def count(self, reason: str) -> int:
        return self._counts.get(reason, 0)

    @property
    def total(self) -> int:
        return self.n

    def as_dict(self) -> dict[str, int]:
        return dict(self._counts)

    def __repr__(self) -> str:
        return f"DropCounter({self.name!r}, {self._counts})"
