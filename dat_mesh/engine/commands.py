"""Which authenticated commands a process obeys: one gate for agents, hosts, the injector and
the simulated world.

A command that passed its tag (``protocol.auth``) is still refused when it is a replay (its
seq seen: ``duplicate``), far out of sequence (older than the newest by more than
:data:`SEQ_WINDOW`), a start whose epoch is far from this process's clock (:data:`START_SKEW`),
a command this kind of process does not take, or a membership command the scenario does not
schedule for it near now (the caller's ``schedule`` rule; lock-step processes apply the
schedule themselves and take none). Every refusal is a drop with a reason and never an
action; what is admitted is the caller's to carry out.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

#: a start epoch further than this from the receiver's clock is refused [s]: clocks of
#: one deployment agree to far better (NTP), a replayed start of another day does not
START_SKEW = 30.0
#: commands older than the newest seen by more than this are refused: the supervisor's
#: commands are few (start, a stop, a few dozen membership notices), so a genuine one is
#: never that far behind, and the set of seen seqs stays bounded
SEQ_WINDOW = 64
#: what every process takes: the start, the stop and the supervisor's notice of tokens that
#: outlived their process
ALWAYS = frozenset({"start", "stop", "gone"})


@dataclass(frozen=True)
class Refusal:
    """A command not obeyed: the drop reason (``duplicate`` or ``command``) and why."""

    reason: str
    why: str


@dataclass
class CommandGate:
    """Admission of authenticated commands for one process (see the module docstring).

    ``takes`` are the membership commands this process may obey beyond :data:`ALWAYS`;
    ``schedule(cmd)`` (when given) says why such a command is not scheduled now, or None.
    """

    takes: frozenset[str] = frozenset()
    who: str = "this process"
    skew: float = START_SKEW
    window: int = SEQ_WINDOW
    seen: set[int] = field(default_factory=set)
    newest: int = 0

    def admit(self, cmd: str, seq: int, epoch: object, now: float,
              schedule: Callable[[str], str | None] | None = None) -> Refusal | None:
        """None if command ``cmd`` (seq ``seq``; ``epoch`` its start epoch argument, if any)
        is to be obeyed at wall time ``now``, and it is then counted as seen; else why not."""
        if seq in self.seen:
            return Refusal("duplicate", f"{cmd} (seq {seq}): already taken")
        if seq < self.newest - self.window:
            return Refusal("command", f"{cmd} (seq {seq}): out of sequence (newest {self.newest})")
        why = self._why_not(cmd, epoch, now, schedule)
        if why is not None:
            return Refusal("command", f"{cmd} (seq {seq}): {why}")
        self.seen.add(seq)
        if seq > self.newest:
            self.newest = seq
            if len(self.seen) > 4 * self.window:  # bounded: what the window refuses anyway
                self.seen = {s for s in self.seen if s >= self.newest - self.window}
        return None

    def _why_not(self, cmd: str, epoch: object, now: float,
                 schedule: Callable[[str], str | None] | None) -> str | None:
        if cmd == "start":
            if isinstance(epoch, int | float) and not isinstance(epoch, bool) \
                    and abs(float(epoch) - now) > self.skew:
                return f"start epoch {epoch!r} is {float(epoch) - now:+.0f} s from now"
            return None
        if cmd in ALWAYS:
            return None
        if cmd not in self.takes:
            return f"not a command {self.who} takes"
        return schedule(cmd) if schedule is not None else None
