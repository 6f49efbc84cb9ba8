"""One agent's lock-step round engine, with no I/O: events in, actions out.

Round k is computed when the round-k estimates of every live neighbour (and the round-k
control value, when an injector serves this agent) are in hand. The engine decides what is
accepted (the bounded windows, :class:`~dat_mesh.protocol.wire.SequenceGuard`, equivocation), when
to re-send (5 ms, doubling to 80 ms: a lost sample costs ~5 ms and a merely slow machine is
not flooded), who counts this round (the scenario's membership schedule and the dead-
neighbour rule), when a round has stalled, and when this agent leaves at its scheduled round.
The arithmetic is :func:`dat_mesh.model.laws.step` and :func:`dat_mesh.model.laws.coupling_from_neighbours`
with phi from :class:`~dat_mesh.model.signals.PhiClock`: the calls the simulator's bits are made of.

Drivers call the ``on_*`` methods as messages and token changes arrive, then :meth:`poll`
with the current time; ``poll`` returns the actions to carry out and leaves
:attr:`LockstepCore.deadline`, the time of the next timer. Nothing here reads a clock, so the
asyncio agent (real time) and the simulated world (virtual time) run the same decisions.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np

from dat_mesh.model import laws
from dat_mesh.model.signals import PhiClock
from dat_mesh.protocol import wire
from dat_mesh.spec.injection import resolve as resolve_injections
from dat_mesh.spec.membership import Membership, apply_transition, schedule
from dat_mesh.spec.scenario import Scenario

#: Re-send the current estimate when a round has waited this long [s], then after twice as
#: long each time up to RESEND_MAX. Both scale with how long rounds take (:class:`ResendTimer`)
#: when that is longer: twice and four times the smoothed round time, up to RESEND_CAP.
RESEND_AFTER = 0.005  # measured: 5 ms beats 8 and 30 ms; a stalled round costs less than a wait
RESEND_MAX = 0.08
RESEND_CAP = 1.0
#: A neighbour is at most one round ahead (it cannot finish round k without our round-k
#: estimate), so estimates beyond k + EST_AHEAD are dropped, never stored (a genuine one
#: dropped is re-sent); control values come a window ahead (injector.WINDOW).
EST_AHEAD = 4
CTRL_AHEAD = 2048
#: Our own estimates are kept back to the oldest round a neighbour may still need (at most
#: this many), to answer a neighbour left behind: one that leaves at round k no longer holds
#: us back at k, but still needs our round k-1; a partitioned agent runs alone and far
#: ahead, while a neighbour may still wait for its last round before the cut. Their re-sends
#: of an old round reaching us get ours of that round again.
HISTORY = 4096
#: A leaving agent waits at most this long for its neighbours to reach its round [s].
EXIT_WAIT = 30.0
#: Past the horizon, the last estimate is re-sent this often until the run stops [s].
SERVE_EVERY = 0.1
INFINITY = float("inf")


# ------------------------------------------------------------------------- actions
@dataclass(frozen=True)
class Publish:
    """Publish this agent's estimate x (p,) of round k (``resend``: a copy again)."""

    k: int
    x: np.ndarray
    resend: bool = False


@dataclass(frozen=True)
class CtrlWait:
    """Tell the injector this agent waits for the control value of round k."""

    k: int


@dataclass(frozen=True)
class StepDone:
    """Round k computed: the telemetry of that step (vectors of shape (p,))."""

    k: int
    x: np.ndarray
    z: np.ndarray
    phi: np.ndarray
    u: np.ndarray
    d: np.ndarray
    est: np.ndarray | None
    xhat: np.ndarray | None
    nbrs: tuple[int, ...]  # 0-based neighbours that counted


@dataclass(frozen=True)
class Stalled:
    """Round k made no progress for the stall timeout: whom it waits for (1-based agents)."""

    k: int
    waiting: tuple[int, ...]
    ctrl: bool
    detail: str


@dataclass(frozen=True)
class Failed:
    """The state became non-finite at round k: nothing is published."""

    k: int
    detail: str


@dataclass(frozen=True)
class Exit:
    """Scheduled leave / crash / freeze at round k: every live neighbour has round k now."""

    k: int
    kinds: tuple[str, ...]


@dataclass(frozen=True)
class Done:
    """The horizon is reached."""

    k: int


Action = Publish | CtrlWait | StepDone | Stalled | Failed | Exit | Done


class Phase(enum.Enum):
    ROUND = "round"  # waiting for round k's inputs
    EXITING = "exiting"  # scheduled exit: waiting for the neighbours to reach round k
    SERVING = "serving"  # past the horizon: re-sending the last estimate for slower neighbours
    FINISHED = "finished"  # exited, stalled or failed: nothing more happens


@dataclass
class Backoff:
    """Re-send timing of one round: the last send and the current gap."""

    start: float
    last_send: float
    gap: float = RESEND_AFTER
    cap: float = RESEND_MAX
    resends: int = 0
    round: int | None = None  # the round it times (None: an exit's or the serving phase's)

    def due(self, now: float) -> bool:
        return now >= self.last_send + self.gap

    def sent(self, now: float) -> None:
        self.last_send = now
        self.resends += 1
        self.gap = min(2 * self.gap, self.cap)


@dataclass
class ResendTimer:
    """When a waiting round first re-sends: twice the smoothed time of a round (at least
    RESEND_AFTER), doubling up to four times it (at least RESEND_MAX, at most RESEND_CAP).

    On a reliable link a re-send only recovers an estimate a neighbour dropped (out of its
    window, or lost in a fault drill); when rounds are slow because a hundred processes share
    two cores, a fixed 5 ms timer re-sent every round several times over, and the re-sends'
    CPU slowed the rounds further (measured: 100 agent processes, 3.9 ms of CPU per
    agent-round, 4.2 rounds/s). Karn's rule, as TCP's: only a round that needed no re-send
    is a sample of the round time; after one that did, the next round starts from the gap it
    had reached."""

    srtt: float | None = None
    carry: float = RESEND_AFTER

    def begin(self, now: float, k: int) -> Backoff:
        rto = RESEND_AFTER if self.srtt is None else min(RESEND_CAP, max(RESEND_AFTER,
                                                                         2 * self.srtt))
        cap = RESEND_MAX if self.srtt is None else min(RESEND_CAP, max(RESEND_MAX, 4 * self.srtt))
        return Backoff(now, now, gap=min(cap, max(rto, self.carry)), cap=cap, round=k)

    def ended(self, b: Backoff, now: float) -> None:
        if b.resends:
            self.carry = b.gap
            return
        d = now - b.start
        self.srtt = d if self.srtt is None else self.srtt + (d - self.srtt) / 8
        self.carry = RESEND_AFTER


@dataclass
class Knobs:
    """Switches for deliberately broken engines (what a fault campaign must catch)."""

    resend: bool = True  # re-send a stalled round's estimate and ask for its control value
    answer_limit: bool = True  # answer a neighbour's old round at most once per RESEND_AFTER
    answer_next: bool = True  # answer a leaver stuck at round m with our m + 1 as well
    answer_next_all: bool = False  # ... and every other neighbour stuck at m (twice the echo)


class Memo:
    """Results of the arithmetic of a round, keyed by all of its inputs, shared by the cores
    of a fault campaign (the simulated world only; a process computes every round).

    x_phi(k, z) and the law's step are pure functions of the agent, the round, the state,
    the neighbours' estimates and ids and the control value (the kernels use IEEE-754
    operations in a fixed order and phi is a pure function of the round), so a schedule
    whose inputs match an earlier one's at a round gets the same bits by looking them up.
    A protocol fault (a wrong round, a missing neighbour, another estimate) changes the key
    and is computed afresh, so the comparison with the simulator still sees it. Every
    ``check_every``-th hit is computed again and must match to the bit (a mismatch raises).
    The states handed out are read-only, so no core can change another's.
    """

    def __init__(self, sc: Scenario, check_every: int = 64, max_entries: int = 200_000):
        self.scope = _arith_scope(sc)
        self.check_every = check_every
        self.max_entries = max_entries
        self.phis: dict[tuple[int, int], np.ndarray] = {}
        self.steps: dict[tuple, tuple[laws.LawState, StepDone]] = {}
        self.hits = 0
        self.misses = 0
        self.checked = 0

    def fits(self, sc: Scenario) -> bool:
        """Whether ``sc`` has this memo's arithmetic (law, references, step, seed)."""
        return _arith_scope(sc) == self.scope

    def _hit(self) -> bool:
        """Count a hit; True when this one is to be computed again and compared."""
        self.hits += 1
        return self.check_every > 0 and self.hits % self.check_every == 0

    def _room(self, table: dict) -> None:
        if len(table) >= self.max_entries:
            table.clear()


def _arith_scope(sc: Scenario) -> str:
    return "|".join((sc.law.model_dump_json(), sc.signals.model_dump_json(), repr(sc.run.dt),
                     repr(sc.run.seed), repr(sc.network.agents)))


def _frozen(*arrays: np.ndarray | None) -> None:
    for a in arrays:
        if a is not None:
            a.flags.writeable = False


def _same(a: object, b: object) -> bool:
    """Bit-for-bit equality of two results (arrays, tuples of them, dataclasses)."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.shape == b.shape
                and a.tobytes() == b.tobytes())
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, laws.LawState | StepDone) and isinstance(b, type(a)):
        return all(_same(getattr(a, f), getattr(b, f)) for f in a.__dataclass_fields__)
    return a == b


@dataclass
class LockstepCore:
    """The lock-step decisions of agent ``agent`` (1-based), incarnation ``incarnation``.

    ``state`` is the law state to start from (fresh, initial or a checkpoint), ``start_round``
    the first round (a rejoin starts at its rejoin round without waiting for anyone).
    ``drops`` and ``guard`` may be shared with a driver that also counts its own drops.
    """

    sc: Scenario
    agent: int
    incarnation: int
    state: laws.LawState
    start_round: int = 0
    drops: wire.DropCounter = field(default_factory=wire.DropCounter)
    guard: wire.SequenceGuard = field(default_factory=wire.SequenceGuard)
    knobs: Knobs = field(default_factory=Knobs)
    memo: Memo | None = None  # the simulated world's shared results (see Memo)

    def __post_init__(self) -> None:
        sc = self.sc
        if self.memo is not None and not self.memo.fits(sc):
            raise ValueError("the memo was made for another scenario's arithmetic")
        self.i = self.agent - 1
        self.p = sc.signals.dim
        self.h = sc.run.dt
        self.K = sc.n_rounds
        self.params = sc.law_params()
        self.phi_clock = PhiClock(sc.reference_bank().subset([self.i]), self.h)
        self.all_nbrs: list[int] = sc.topology().neighbours(self.i)  # 0-based, ascending
        self.schedule = schedule(sc)
        self.join_rounds = _join_rounds(self.schedule)
        self.exit_rounds = _exit_rounds(self.schedule)
        self.targeted = any(self.i in r.targets for r in resolve_injections(sc))
        self.stall_timeout = sc.run.stall_timeout
        self.death_grace = sc.run.death_grace
        self.k = self.start_round
        self.est: dict[int, dict[int, np.ndarray]] = {j: {} for j in self.all_nbrs}
        self.est_inc: dict[int, int] = {}
        self.ctrl: dict[int, np.ndarray] = {}
        self.alive: set[int] = set()
        self.dead: set[int] = set()
        self.gone: dict[int, float] = {}  # due neighbours whose token vanished, and when
        # j -> the newest incarnation of j that is over: its token vanished and the schedule
        # brings j back as a later one (the incarnations it rejoins as: last_inc)
        self.over: dict[int, int] = {}
        self.last_inc: dict[int, int] = {}
        for tr in self.schedule:
            if tr.kind == "rejoin":
                for a in tr.agents:
                    self.last_inc[int(a)] = self.last_inc.get(int(a), 0) + 1
        self.injector_alive = False
        self.injector_gone: float | None = None  # when its token vanished, within the grace
        self.msgs = {"est_in": 0, "ctrl_in": 0, "resent": 0}  # a driver counts what it sends
        self.detail = ""
        self.last_pub: tuple[int, np.ndarray] | None = None
        self.prev_pub: tuple[int, np.ndarray] | None = None  # round k-1, re-sent with round k
        self.history: dict[int, np.ndarray] = {}  # our last HISTORY published rounds
        self.owed: set[int] = set()  # rounds a neighbour behind us may still need from us
        self.owed_next: set[int] = set()  # owed rounds m asked by a neighbour leaving at m + 1
        self.answered: dict[int, float] = {}  # round -> when we last answered it
        n = sc.network.agents
        self.mem = Membership(np.ones(n, bool), np.ones(n, bool), np.zeros(n, int))
        self.ti = 0
        self.phase = Phase.ROUND
        self.begun = False
        self.deadline = INFINITY
        self._x: tuple[np.ndarray, np.ndarray] | None = None
        self._back = Backoff(0.0, 0.0)
        self.resend_timer = ResendTimer()
        self._exit: tuple[int, tuple[str, ...], float] | None = None
        self._sched_nbrs: list[int] = []
        self._advance_schedule(self.k, initial=True)

    # ------------------------------------------------------------ membership
    def _advance_schedule(self, k: int, initial: bool = False) -> list[str]:
        """Apply the scenario's membership events up to round k; return this agent's own."""
        mine: list[str] = []
        ti0 = self.ti
        while self.ti < len(self.schedule) and self.schedule[self.ti].k <= k:
            tr = self.schedule[self.ti]
            self.ti += 1
            self.mem = apply_transition(self.mem, tr)
            if self.i in tr.agents and not initial and tr.k == k:
                mine.append(tr.kind)
        if initial:
            # a rejoining process starts as live even though its rejoin event is this round
            self.mem.running[self.i] = True
            self.mem.linked[self.i] = True
        if initial or self.ti != ti0:
            live = self.mem.live.tolist()
            self._sched_nbrs = [j for j in self.all_nbrs if live[j]] if live[self.i] else []
        return mine

    def live_nbrs(self) -> list[int]:
        """Neighbours that count this round: live by the schedule, less those that died
        unexpectedly (token gone while due) unless their estimate for this round is in hand.
        A due neighbour not yet seen (a rejoin starting up) is waited for. (The list may be
        the core's own: callers do not change it.)"""
        if not self.dead:
            return self._sched_nbrs
        k = self.k
        return [j for j in self._sched_nbrs if j not in self.dead or k in self.est[j]]

    def missing_peers(self) -> tuple[list[int], bool]:
        """Before round 0: live neighbours (1-based) whose token is not up yet, and whether
        the injector is still awaited (a run must start with the simulator's neighbours)."""
        live = self.mem.live
        missing = [j + 1 for j in self.all_nbrs if live[j] and j not in self.alive]
        return missing, self.targeted and not self.injector_alive

    # ------------------------------------------------------------ events
    def on_estimate(self, msg: wire.Estimate, key: str | None = None) -> bool:
        """A decoded estimate; True when it was accepted (else it is counted as a drop)."""
        j = msg.sender - 1
        if j not in self.est:
            self.drops.drop("not_neighbour", f"agent {msg.sender}", key)
            return False
        if msg.k < self.k and msg.k in self.history and self._stuck_at(j, msg.k):
            self.owed.add(msg.k)  # the sender is behind: it may lack our estimate of that round
            if msg.k + 1 in self.exit_rounds.get(j, ()):
                self.owed_next.add(msg.k)  # a leaver waits for a sign that we reached its round
        # the window first: a round we cannot use is neither stored nor let into the guard;
        # a genuine neighbour is never behind our previous round, whose late re-sends are
        # harmless
        lo, hi = self.k - 1, self.k + EST_AHEAD
        if not lo <= msg.k <= hi and msg.k not in self.join_rounds.get(j, ()):
            out = "late" if msg.k < lo else "window"
            self.drops.drop(out, f"agent {msg.sender} round {msg.k} (at round {self.k})", key)
            return False
        if msg.inc <= self.over.get(j, -1):
            # sent before j's token vanished and still in flight (a delay spike): accepted
            # after the guard forgot j, it made the rejoined successor's incarnation a jump
            # and the rejoin round stalled
            self.drops.drop("stale", f"agent {msg.sender} round {msg.k}: incarnation "
                            f"{msg.inc} is over", key)
            return False
        reason = self.guard.check(("est", j), msg.k, msg.seq, msg.inc)
        if reason == "stale" and self._overtaken(j, msg):
            reason = None  # reordered: round k+1 came first, and round k is still needed
        if reason is not None:
            self.drops.drop(reason, f"agent {msg.sender} round {msg.k}", key)
            return False
        # one value per round (re-sends repeat it): another value for a round in hand is
        # equivocation (someone else speaks with its keys); the first copy stands
        prev = self.est[j].get(msg.k)
        same_inc = self.est_inc.get(j) == msg.inc
        if prev is not None and same_inc and prev.tolist() != list(msg.x):
            self.drops.drop("equivocation", f"agent {msg.sender} round {msg.k}", key)
            return False
        self.msgs["est_in"] += 1
        self.est_inc[j] = msg.inc
        if msg.k >= self.k and (prev is None or not same_inc):  # a copy: the value in hand
            self.est[j][msg.k] = np.array(msg.x, float)
        return True

    def _overtaken(self, j: int, msg: wire.Estimate) -> bool:
        """A genuine estimate overtaken by the sender's next round: of the sender's current
        incarnation, for a round still to come here and not in hand. The guard orders a
        sender's rounds; a network that reorders would otherwise lose it for good (the sender
        re-sends only its newest round), and the round would stall."""
        newest = self.guard.newest(("est", j))
        return (newest is not None and newest[0] == msg.inc and self.k <= msg.k < newest[1]
                and msg.k not in self.est[j])

    def _trim_history(self, k: int) -> None:
        """Forget our estimates of rounds every neighbour is past (a neighbour whose newest
        round is n has finished round n - 1, and needs nothing older of ours)."""
        floor = k - 1
        for j in self.all_nbrs:
            n = self.guard.newest(("est", j))
            if n is not None:
                floor = min(floor, n[1])
        h = self.history
        while h:
            first = next(iter(h))
            if first >= floor and len(h) <= HISTORY:
                break
            del h[first]
            self.answered.pop(first, None)

    def _stuck_at(self, j: int, k: int) -> bool:
        """Whether round k is j's newest: j re-sends the round it waits at. An older round
        from j is a late copy or someone's answer, and answering that would echo between
        neighbours for ever."""
        newest = self.guard.newest(("est", j))
        return newest is None or newest[1] <= k

    def on_control(self, k: int, d: np.ndarray, key: str | None = None) -> bool:
        """A decoded control value of round k for this agent (already found injectable)."""
        return self.on_controls(k, d[None, :], key)

    def on_controls(self, k0: int, rows: np.ndarray, key: str | None = None) -> bool:
        """A decoded message of control values for rounds k0, k0 + 1, ... (``rows``: (span, p)).

        Values arrive a window ahead and a stalled round's is re-sent: what counts is whether
        a round is still to come, not the order of arrival. The rounds still to come and within
        CTRL_AHEAD are taken; a message none of whose rounds is taken is one drop."""
        lo, hi = max(k0, self.k), min(k0 + len(rows), self.k + CTRL_AHEAD + 1)
        if hi <= lo:
            if k0 + len(rows) <= self.k:
                self.drops.drop("stale", f"control rounds {k0}..{k0 + len(rows) - 1}", key)
            else:
                self.drops.drop("window", f"control round {k0} (at round {self.k})", key)
            return False
        for k in range(lo, hi):
            self.ctrl[k] = rows[k - k0]
        self.msgs["ctrl_in"] += 1
        return True

    def on_token(self, j: int, alive: bool, now: float) -> None:
        """Agent j's (0-based) liveliness token appeared or vanished at time ``now``. A due
        neighbour gone for ``run.death_grace`` died unexpectedly (see :meth:`_bury`)."""
        if alive:
            self.alive.add(j)
            self.dead.discard(j)
            self.gone.pop(j, None)
            return
        self.alive.discard(j)
        last = self.guard.newest(("est", j))
        if last is not None and last[0] < self.last_inc.get(j, 0):
            self.over[j] = max(self.over.get(j, -1), last[0])  # a rejoin is to follow
        self.guard.forget(("est", j))
        if j in self.est and self.mem.live[j] and self._heard_due(j):
            self.gone.setdefault(j, now)

    def _bury(self, now: float) -> None:
        """Neighbours gone for the grace while still due are dead: rounds go on without
        them (an unexpected death, which no simulator run has); so does an injector."""
        if self.injector_gone is not None and now - self.injector_gone >= self.death_grace:
            self.injector_gone = None
        for j, since in list(self.gone.items()):
            if now - since >= self.death_grace:
                del self.gone[j]
                if self.mem.live[j] and j not in self.alive:
                    self.dead.add(j)
                    self.detail = f"neighbour {j + 1} lost at round {self.k}"

    def _heard_due(self, j: int) -> bool:
        """Whether a vanished token of j can be its due incarnation's: we hold estimates of
        that incarnation (or it is j's first). A leaver's token may vanish only after we ran
        alone up to its rejoin round: that is its old incarnation leaving, not the new one
        dying (which a stalled round would name)."""
        return self.est_inc.get(j, 0) >= int(self.mem.incarnation[j])

    def on_injector_token(self, alive: bool, now: float) -> None:
        """The injector's token appeared or vanished at ``now``: its control values are
        awaited until it has been gone for ``run.death_grace`` (a pause is not a death)."""
        if alive:
            self.injector_gone = None
        elif self.injector_alive:
            self.injector_gone = now
        self.injector_alive = alive

    # ------------------------------------------------------------ the engine
    def poll(self, now: float) -> list[Action]:
        """Advance as far as the inputs in hand allow; the actions to carry out, in order.

        Sets :attr:`deadline`: call again at that time at the latest (or on any event)."""
        out: list[Action] = ([Publish(k, self.history[k], resend=True) for k in self._answers(now)]
                             if self.owed else [])
        if self.gone or self.injector_gone is not None:
            self._bury(now)
        if not self.begun:
            self.begun = True
            self._begin_round(now, out)
        while self.phase is Phase.ROUND:
            if not self._try_step(now, out):
                self._wait_round(now, out)
                return out
            self._begin_round(now, out)
        if self.phase is Phase.EXITING:
            self._wait_exit(now, out)
        if self.phase is Phase.SERVING:
            self._serve(now, out)
        if self.phase is Phase.FINISHED:
            self.deadline = INFINITY
        else:
            gone = [*self.gone.values(), *([] if self.injector_gone is None else [self.injector_gone])]
            if gone:
                self.deadline = min(self.deadline, min(gone) + self.death_grace)
        return out

    def _begin_round(self, now: float, out: list[Action]) -> None:
        """Round self.k: apply its events, then publish its estimate (or leave, or finish)."""
        k = self.k
        if k >= self.K:
            self.phase = Phase.SERVING
            self._back = Backoff(now, now)
            out.append(Done(k))
            return
        own = self._advance_schedule(k)
        leaving = tuple(kind for kind in own if kind in ("leave", "crash", "freeze"))
        if leaving:
            self.phase = Phase.EXITING
            self._exit = (k, leaving, now + EXIT_WAIT)
            self._back = Backoff(now, now)
            return
        self._x = self._x_phi(k)
        x0 = self._x[0][0]
        out.append(Publish(k, x0))
        self.prev_pub = self.last_pub
        self.last_pub = (k, x0)
        self.history[k] = x0
        self._trim_history(k)
        if self._back.round == k - 1:  # the round just completed: a sample of the round time
            self.resend_timer.ended(self._back, now)
        self._back = self.resend_timer.begin(now, k)

    def _answers(self, now: float) -> list[int]:
        """The rounds to publish again for neighbours behind us, each request answered at
        most once per RESEND_AFTER.

        A neighbour whose newest round is m waits at m for our m, or leaves at m + 1 and
        waits for a sign that we published m + 1 (then we no longer need its m): so a
        neighbour the schedule takes out at m + 1 gets both. Others get m only: sending m + 1
        to everyone stuck at m (often stuck for another neighbour) doubled every answer, and
        a Fig. 4 run put 3.5 estimates per round on the wire instead of 1.4. (Only m to the
        leaver too: one whose neighbours ran far ahead while their m + 1..m + 4 were lost saw
        only rounds beyond its window and never left, and its rejoin never came.)

        An answer is an old round again, and a receiver whose copy of our newer round was
        lost cannot tell it from a neighbour waiting at that round: it answers in turn. Each
        answer goes to every neighbour, so unlimited answers echo and multiply (a livelock:
        two neighbours of a leaver, each having lost the other's round during a partition,
        flooded the network with their previous round within a millisecond of virtual time).
        A genuine waiter re-sends no faster than RESEND_AFTER, so it is still answered (at
        worst one re-send later), while an echo runs at one message per RESEND_AFTER at most
        and dies out as soon as either side hears the other's newer round."""
        due: list[int] = []
        for m in sorted(self.owed):
            limit = RESEND_AFTER if self.knobs.answer_limit else 0.0
            if m in self.history and now - self.answered.get(m, -INFINITY) >= limit:
                self.answered[m] = now
                nxt = self.knobs.answer_next and (m in self.owed_next or self.knobs.answer_next_all)
                rounds = (m, m + 1) if nxt else (m,)
                due += [r for r in rounds if r in self.history and r not in due]
        self.owed.clear()
        self.owed_next.clear()
        return due

    def _need_ctrl(self) -> bool:
        return self.targeted and (self.injector_alive or self.injector_gone is not None)

    def _try_step(self, now: float, out: list[Action]) -> bool:
        """Step round k when its inputs are in hand; False when it must wait."""
        k = self.k
        nbrs = self.live_nbrs()
        est = self.est
        for j in nbrs:
            if k not in est[j]:
                return False
        if self._need_ctrl() and k not in self.ctrl:
            return False
        assert self._x is not None
        x, phi = self._x
        d = self.ctrl.pop(k, None) if self.targeted else None
        done = self._step(k, x, phi, [self.est[j][k] for j in nbrs],
                          np.zeros(self.p) if d is None else d, nbrs)
        out.append(done)
        if isinstance(done, Failed):
            self.phase = Phase.FINISHED
            return False
        for j in self.all_nbrs:
            self.est[j].pop(k - 1, None)
        self.k = k + 1
        return True

    def _wait_round(self, now: float, out: list[Action]) -> None:
        """Round k waits: stall, or re-send when the back-off is due; set the next timer."""
        if self.phase is not Phase.ROUND:
            return
        k, b = self.k, self._back
        need_ctrl = self._need_ctrl() and k not in self.ctrl
        if now - b.start >= self.stall_timeout:
            nbrs = self.live_nbrs()
            waiting = tuple(j + 1 for j in nbrs if k not in self.est[j])
            self.detail = _stall_detail(k, self.stall_timeout, waiting, need_ctrl)
            self.phase = Phase.FINISHED
            self.deadline = INFINITY
            out.append(Stalled(k, waiting, need_ctrl, self.detail))
            return
        if b.due(now) and self.knobs.resend:
            self._resend(k, out)
            if need_ctrl:
                out.append(CtrlWait(k))  # ask the injector again
            b.sent(now)
        stall_at = b.start + self.stall_timeout
        self.deadline = min(b.last_send + b.gap, stall_at) if self.knobs.resend else stall_at

    def _resend(self, k: int, out: list[Action]) -> None:
        """A lost estimate must not stall a round: round k again, and round k-1 before it
        (a neighbour one round behind may have lost it, and we moved on: it waits for that
        one, we for its round k)."""
        assert self._x is not None
        prev = self.prev_pub
        if prev is not None and prev[0] == k - 1:
            out.append(Publish(prev[0], prev[1], resend=True))
        out.append(Publish(k, self._x[0][0], resend=True))
        self.msgs["resent"] += 1

    def _wait_exit(self, now: float, out: list[Action]) -> None:
        """Scheduled exit at round k: wait until every live neighbour has published round k
        (then none still needs our round k-1), re-sending our last estimate meanwhile."""
        assert self._exit is not None
        k, kinds, until = self._exit
        behind = [j for j in self.all_nbrs if self._behind(j, k)]
        if not behind or now >= until:
            self.phase = Phase.FINISHED
            self.detail = f"{kinds[0]} at round {k}"
            out.append(Exit(k, kinds))
            return
        b = self._back
        if now >= b.last_send + RESEND_AFTER and self.last_pub is not None:
            out.append(Publish(*self.last_pub, resend=True))
            b.last_send = now
        self.deadline = min(b.last_send + RESEND_AFTER, until)

    def _serve(self, now: float, out: list[Action]) -> None:
        """After the horizon, keep the last estimate available for slower neighbours."""
        b = self._back
        if now >= b.last_send + SERVE_EVERY and self.last_pub is not None and self.knobs.resend:
            out.append(Publish(*self.last_pub, resend=True))
            b.last_send = now
        self.deadline = b.last_send + SERVE_EVERY

    def _behind(self, j: int, k: int) -> bool:
        n = self.guard.newest(("est", j))
        return bool(self.mem.running[j]) and j not in self.dead and n is not None and n[1] < k

    def _x_phi(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(x, phi) of round k, each (1, p): x = z + phi (eq. 5b). With a memo, phi (a pure
        function of the agent and the round) is looked up and x is the kernel's z + phi."""
        m = self.memo
        if m is None:
            return self.phi_clock.x_phi(k, self.state.z)
        key = (self.i, k)
        phi = m.phis.get(key)
        if phi is None or m._hit():
            x, fresh = self.phi_clock.x_phi(k, self.state.z)
            if phi is not None:
                m.checked += 1
                if not _same((x, fresh), (self.state.z + phi, phi)):
                    raise AssertionError(f"memo: x, phi of agent {self.agent} round {k} differ")
            else:
                m.misses += 1
                m._room(m.phis)
                _frozen(fresh)
                m.phis[key] = fresh
            return x, fresh
        return self.state.z + phi, phi

    def _step(self, k: int, x: np.ndarray, phi: np.ndarray, nbr_x: list[np.ndarray],
              d: np.ndarray, nbrs: list[int]) -> StepDone | Failed:
        """The law for round k (looked up when a memo holds it for the same inputs)."""
        m = self.memo
        if m is None:
            return self._compute(k, x, phi, nbr_x, d, nbrs)
        key = (self.i, k, tuple(nbrs), b"".join(a.tobytes() for a in self.state.arrays()
                                                if a is not None),
               b"".join(a.tobytes() for a in nbr_x), d.tobytes())
        got = m.steps.get(key)
        if got is not None and not m._hit():
            self.state = got[0]
            return got[1]
        done = self._compute(k, x, phi, nbr_x, d, nbrs)
        if isinstance(done, Failed):
            return done
        if got is not None:
            m.checked += 1
            if not _same((self.state, done), got):
                raise AssertionError(f"memo: the step of agent {self.agent} round {k} differs")
            return done
        m.misses += 1
        m._room(m.steps)
        _frozen(*self.state.arrays())  # handed to later cores (what they step from)
        m.steps[key] = (self.state, done)
        return done

    def _compute(self, k: int, x: np.ndarray, phi: np.ndarray, nbr_x: list[np.ndarray],
                 d: np.ndarray, nbrs: list[int]) -> StepDone | Failed:
        new, done = agent_step(self.params, self.state, self.agent, self.h, k, x, phi, nbr_x,
                               d, nbrs)
        if isinstance(done, Failed):
            self.detail = done.detail
        else:
            self.state = new
        return done


def agent_step(p: laws.LawParams, pre: laws.LawState, agent: int, h: float, k: int,
               x: np.ndarray, phi: np.ndarray, nbr_x: list[np.ndarray], d: np.ndarray,
               nbrs: list[int]) -> tuple[laws.LawState, StepDone | Failed]:
    """One agent's law for round (or tick) k: the coupling sum of eq. 5c over ``nbrs`` in the
    simulator's order, then the law's forward-Euler step (eq. 5 / 6 + 8 / 24 + 25), in plain
    Python: the calls the simulator's bits are made of. The new state, and the step's
    telemetry, or Failed (the state is left as it was) when it became non-finite."""
    # on Python floats (laws.coupling_row, laws.step_row): the array path's bits at a quarter
    # of its cost per round (numpy's per-element indexing of (1, p) arrays)
    S = laws.coupling_row(x[0].tolist(), [xj.tolist() for xj in nbr_x], p.sw, p.width,
                          agent - 1, nbrs)
    new, u, est, finite = laws.step_row(p, pre, S, d.tolist(), h)
    if not finite:
        return pre, Failed(k, f"agent {agent}: state became non-finite at round {k}"
                              " (refusing to publish it)")
    xhat = None if pre.zhat is None else pre.zhat[0] + phi[0]
    return new, StepDone(k, x[0], pre.z[0], phi[0], np.array(u), d,
                         None if est is None else np.array(est), xhat, tuple(nbrs))


def _exit_rounds(sched: list) -> dict[int, set[int]]:
    """Per agent, the rounds at which the schedule takes it out (leave, crash, freeze)."""
    out: dict[int, set[int]] = {}
    for tr in sched:
        if tr.kind in ("leave", "crash", "freeze"):
            for j in tr.agents:
                out.setdefault(int(j), set()).add(tr.k)
    return out


def _join_rounds(sched: list) -> dict[int, set[int]]:
    """Per neighbour, the rounds it rejoins or heals at: it starts there without waiting for
    anyone, so its estimate of that round may come long before we reach it (kept besides the
    window; it is not re-sent once the neighbour moves on)."""
    out: dict[int, set[int]] = {}
    for tr in sched:
        if tr.kind in ("rejoin", "heal"):
            for j in tr.agents:
                out.setdefault(int(j), set()).add(tr.k)
    return out


def _stall_detail(k: int, timeout: float, waiting: tuple[int, ...], ctrl: bool) -> str:
    what = [f"agents {list(waiting)}"] if waiting else []
    if ctrl:
        what.append("the control value from the injector")
    return (f"round {k} stalled for {timeout:g} s waiting for "
            f"{' and '.join(what) or 'nothing it can name'}")
