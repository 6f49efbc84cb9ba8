"""One agent's real-time ticker, with no I/O: events in, actions out.

Tick k is due at ``epoch + k h`` on the agent's own clock (drift-free: a late tick does not
move the ones after it). At a poll, every tick due and not yet computed is computed (a late
loop catches up with several steps of the fixed h), each with the samples of every neighbour
whose token is up and whose newest sample arrived no longer than the age limit ago (which of
them: "Compensation" below), and with the control value for that tick from the newest window
while it is valid (``valid_for`` from its arrival, capped at :data:`CTRL_VALID_MAX`; a tick
past the window keeps its last value); then the estimate of the next tick is published, with
its backward difference ``xdot`` when asked.
Whether a neighbour counts (its age) is judged by arrival on the receiver's clock, never by
the sender's timestamps.

Compensation (``run.compensate``, on by default). The simulator's round k couples every
pair of neighbours through ``sigma(x_i(k) - x_j(k))`` at both ends, the same value with
opposite signs, so the coupling adds up to nothing over the graph and the average of the x
stays the average of the references. Taking each neighbour's newest estimate breaks that
pairing: with clock offsets of a fraction of h, or a paused process, one end couples its
neighbour's previous or next round, the other end the right one, and the average drifts. So
the ticks are time-triggered rounds, each neighbour round paired once, by its round (logical
time: the round numbers of both ends count from the one epoch, so a clock offset or rate
error changes when samples arrive, never what their round means):

- every round computed is published (a catch-up's too), and the estimate of a first tick
  (the start, a rejoin, a heal) before it;
- the receive deadline: a tick whose inputs are not all in waits for them, until
  :data:`RT_WAIT` h after it first found the tick due: the neighbours' samples of its round
  and, at its first tick, the injector's first window. A neighbour a little late, or every
  process catching up after a stall of the whole machine, sends them within a hop. A tick
  found due late waits only in a catch-up that gains on the clock (a tick found due later
  than the one before it, which had to wait, goes on at once): a machine too slow to pace a
  catch-up by the neighbours' rounds goes on without them every other tick. A tick whose
  inputs all came computes exactly the simulator's step (with every input on time the run
  has the simulator's bits);
- each round r of a neighbour is coupled once, at the pair of its own round
  ``(x_i(r), x_j(r))`` (our own x from a history of at least :data:`COMP_HISTORY` rounds and
  :data:`COMP_HISTORY_S`), with the simulator's arithmetic (``couple_edges``: edge (a, b),
  a < b, adds sigma(x_a - x_b) at a and subtracts it at b): a round that missed our tick's
  deadline at the next tick that has it, so both ends apply the same values, each once;
  at most :data:`MAX_PAIRS` rounds of a neighbour a tick;
- a round overtaken on the way by a newer one (the guard calls it stale) is still taken
  while it is to be paired; one still missing when the round after it came max(RT_WAIT h, h)
  ago is lost: filled from the nearest sample, moved first order by its ``xdot`` with
  ``run.comp_ticks`` > 0 (bounded: at most comp_ticks ticks, xdot clipped to
  :data:`XDOT_CLIP`), as is otherwise (``comp_ticks`` is 0 by default: the first-order step
  measured no better in the simulated world, the consensus term of x's motion chatters).
  Only a lost round breaks the pairing (zenoh's links keep order and lose nothing; the
  simulated world's can).

Rounds further back than the history are given up. Whether a neighbour counts at all is
still its token and the age of its newest sample by arrival (``run.age_limit``). With
compensation off a tick couples each neighbour's newest sample, whatever its round, and
publishes its last round only. A derivative that is not (p,) finite values within
:data:`XDOT_MAX` is dropped (``derivative``) and never applied; the x it came with is taken.

What the core decides besides: which estimates and control values are taken (a window of
:data:`RT_WINDOW_S` around our own tick, :class:`~dat_mesh.protocol.wire.SequenceGuard`,
equivocation: a second, different value for the round in hand from the same incarnation);
which membership commands are obeyed (leave, partition, heal, only near an event of that
kind for this agent); what a partition cuts (estimates neither in nor out, the token
withdrawn, the estimates held forgotten) and a heal restores; when to checkpoint; where a
rejoin starts (the tick due when it starts). The arithmetic is the simulator's on Python
floats (a real-time agent pays it every tick): :func:`dat_mesh.model.laws.step_row`, the
coupling sum edge by edge with :func:`dat_mesh.model.kernels.sigma`, phi from
:class:`~dat_mesh.model.signals.RowPhi`; the same element functions in the same order as
the lock-step core's arrays and the simulator's compiled kernels, so the same bits.

A driver passes ``now`` (its clock, in seconds, the same clock the epoch is given in) to
every call and carries out what :meth:`RealtimeCore.poll` returns; :attr:`deadline` is when
the next tick is due, or, while :attr:`waiting`, the tick's receive deadline (the driver
polls again then, or as soon as a sample arrives). The asyncio agent passes its monotonic
clock, the simulated world each process's own skewed clock.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

from dat_mesh.engine.lockstep import EST_AHEAD, INFINITY, Failed, StepDone
from dat_mesh.model import kernels, laws
from dat_mesh.model.signals import RowPhi
from dat_mesh.protocol import wire
from dat_mesh.spec.injection import injectable
from dat_mesh.spec.injection import resolve as resolve_injections
from dat_mesh.spec.scenario import Scenario

#: Estimates and control values for ticks further than this from ours are dropped [s].
RT_WINDOW_S = 1.0
#: The longest a control value is believed, whatever its valid_for says [s].
CTRL_VALID_MAX = 2.0
#: A leave / partition / heal command is obeyed only this close to its event [s].
EVENT_SLACK = 5.0
#: With checkpoints on, the state is saved this often [s], so a crash or a freeze can rejoin
#: "with its last state".
CHECKPOINT_EVERY = 0.5

MEMBERSHIP_COMMANDS = ("leave", "partition", "heal")
#: A tick is due at a clock reading this close below epoch + k h too (in ticks): a driver
#: woken exactly at the deadline must find the tick due, whatever the rounding of k h.
DUE_EPS = 1e-6
#: A neighbour's xdot beyond this [x per s] is absurd: dropped (``derivative``), never applied.
XDOT_MAX = 1e6
#: Compensation moves a sample by xdot clipped to this per component [x per s]: ~2.5x the
#: fastest genuine transient in the paper's scenarios (~420 /s), so a correction is at most
#: ``comp_ticks h XDOT_CLIP``.
XDOT_CLIP = 1e3
#: The published xdot is the backward difference smoothed over ~1 / XDOT_EMA ticks: x's
#: consensus term chatters from tick to tick, and the raw difference extrapolated it.
XDOT_EMA = 0.2
#: Rounds of each neighbour's samples (and of our own x) kept for compensation: at least
#: this many, and at least COMP_HISTORY_S of them (a whole-machine stall of 45 ms is 45
#: rounds at h = 1 ms, and each of them is still to be paired when it comes).
COMP_HISTORY = 8
COMP_HISTORY_S = 0.1
#: The most rounds of one neighbour coupled in one tick (its own and a backlog's).
MAX_PAIRS = 64
#: The most of a neighbour's owed corrections (exact term less provisional) applied in one
#: tick, per component: about one coupling term's worth.
DEBT_MAX = 1.0
#: The receive deadline inside a tick, as a share of h: a tick whose neighbours' samples of
#: its round are not all in waits for them until this long after it first found the tick
#: due (a neighbour that was late by a little, or everyone catching up after a stall of the
#: whole machine, sends them within a hop); then it goes on without them. At most h / 2, so
#: a catch-up still gains half a tick per tick.
RT_WAIT = 0.5


# ------------------------------------------------------------------------- actions
@dataclass(frozen=True)
class Publish:
    """Publish this agent's estimate x (p,) of tick k, with its backward difference
    ``xdot = (x(k) - x(k-1)) / h`` (None with compensation off)."""

    k: int
    x: np.ndarray
    xdot: np.ndarray | None = None


@dataclass(frozen=True)
class Ticked:
    """Ticks up to k - 1 are computed, ``steps`` of them at this poll; ``catchup`` of them
    while a later tick was due too (the loop was late and caught up)."""

    k: int
    steps: int
    catchup: int = 0


@dataclass(frozen=True)
class Token:
    """Declare (``up``) or withdraw this agent's liveliness token (a heal / a partition)."""

    up: bool


@dataclass(frozen=True)
class Checkpoint:
    """Save ``state`` as of tick k."""

    k: int
    state: laws.LawState


@dataclass(frozen=True)
class Exit:
    """Leave at tick k (a leave command was obeyed)."""

    k: int
    kinds: tuple[str, ...] = ("leave",)


@dataclass(frozen=True)
class Done:
    """The horizon is reached."""

    k: int


Action = Publish | StepDone | Ticked | Token | Checkpoint | Exit | Done | Failed


class Phase(enum.Enum):
    WAITING = "waiting"  # no epoch yet (the start command has not come)
    TICKING = "ticking"
    FINISHED = "finished"  # the horizon, a leave or a failure: nothing more happens


@dataclass
class RealtimeCore:
    """The real-time decisions of agent ``agent`` (1-based), incarnation ``incarnation``.

    ``state`` is the law state to start from; ``start_round`` the first tick, or None for a
    rejoin that starts at the tick due at its first poll. ``drops`` and ``guard`` may be
    shared with a driver that also counts its own drops.
    """

    sc: Scenario
    agent: int
    incarnation: int
    state: laws.LawState
    start_round: int | None = 0
    drops: wire.DropCounter = field(default_factory=wire.DropCounter)
    guard: wire.SequenceGuard = field(default_factory=wire.SequenceGuard)
    checkpoints: bool = False

    def __post_init__(self) -> None:
        sc = self.sc
        self.i = self.agent - 1
        self.p = sc.signals.dim
        self.h = sc.run.dt
        self.K = sc.n_rounds
        self.age_limit = sc.run.age_limit
        self.params = sc.law_params()
        self.phi_clock = RowPhi(sc.reference_bank().subset([self.i]), self.h)
        self.all_nbrs: list[int] = sc.topology().neighbours(self.i)  # 0-based, ascending
        self.nbr_set = set(self.all_nbrs)
        self.injectable = self.agent in injectable(sc)
        # the injector streams control values to the scenario's targets from the start
        self.targeted = any(self.i in inj.targets for inj in resolve_injections(sc))
        self.rt_window = max(EST_AHEAD, int(math.ceil(RT_WINDOW_S / self.h)))
        self.k = self.start_round if self.start_round is not None and self.start_round >= 0 else 0
        self.latest: dict[int, tuple[float, np.ndarray, int]] = {}  # j -> (arrived, x, k)
        self.compensate = sc.run.compensate
        self.comp_ticks = sc.run.comp_ticks
        # j -> round -> (x, xdot or None, arrival): the last `history` rounds of each neighbour
        self.hist: dict[int, dict[int, tuple[list[float], np.ndarray | None, float]]] = {}
        #: how neighbour samples were coupled (see the module's "Compensation"): at their
        #: own tick (exact), at a later one (late), a lost round from the nearest sample
        #: (filled), none this tick (waiting), the newest (as_is: compensation off); ticks
        #: that went on at their receive deadline without a neighbour's round (deadline)
        self.comp = {"exact": 0, "late": 0, "filled": 0, "waiting": 0, "as_is": 0,
                     "deadline": 0, "provisional": 0, "corrected": 0}
        # j -> round -> the provisional term applied for it (its round had not come)
        self.prov: dict[int, dict[int, list[float]]] = {}
        self.debt: dict[int, list[float]] = {}  # j -> corrections still to apply
        self._xdot: np.ndarray | None = None  # what we publish as our xdot (smoothed)
        self.own: dict[int, list[float]] = {}  # round -> our x, the last `history` rounds
        self.history = max(COMP_HISTORY, int(math.ceil(COMP_HISTORY_S / self.h)))
        self.rt_wait = RT_WAIT * self.h
        self._wait_from: tuple[int, float] | None = None  # (tick, when it was first due)
        self._late_seen = INFINITY  # how late the last tick was when first found due
        self._waited = -1  # the last tick that had to wait for its inputs
        self.waiting = False  # the tick due waits for neighbours' samples (until deadline)
        self._published: int | None = None  # the newest round whose estimate we published
        self._since = 0  # the first round published since we (re)connected (start, heal)
        self.next_round: dict[int, int] = {}  # j -> the first of j's rounds not yet coupled
        self.est_inc: dict[int, int] = {}
        # (arrived, valid, k0, d): the newest window of control values, d of shape (span, p)
        self.ctrl_latest: tuple[float, float, int, np.ndarray] | None = None
        self.alive: set[int] = set()  # 0-based agents whose token is up
        self.partitioned = False
        self.leave_requested = False
        self.equivocators: set[int] = set()  # 1-based
        self.msgs = {"est_in": 0, "ctrl_in": 0}
        self.epoch: float | None = None
        self.phase = Phase.WAITING
        self.deadline = INFINITY
        self.last_checkpoint = -INFINITY
        self.detail = ""
        self._my_events = [(ev.kind, ev.t) for ev in sc.events if self.agent in ev.agents]

    def __repr__(self) -> str:
        return (f"<RealtimeCore agent {self.agent} inc {self.incarnation} {self.phase.value} "
                f"k={self.k}/{self.K} drops={self.drops.total}>")

    # ------------------------------------------------------------ events
    def start(self, epoch: float) -> None:
        """The run's epoch on the driver's clock: tick k is due at epoch + k h."""
        if self.phase is Phase.WAITING:
            self.epoch = epoch
            self.phase = Phase.TICKING
            self.deadline = epoch  # the first poll places a rejoin at its tick

    def due_at(self, k: int) -> float:
        assert self.epoch is not None
        return self.epoch + k * self.h

    def live_nbrs(self) -> list[int]:
        """The neighbours whose token is up (none while partitioned)."""
        if self.partitioned:
            return []
        return [j for j in self.all_nbrs if j in self.alive]

    def on_estimate(self, msg: wire.Estimate, now: float, key: str | None = None) -> bool:
        """A decoded estimate arrived at ``now``; True when it was taken. While partitioned
        nothing is received (not a drop: the link is cut), so the result is False uncounted."""
        if self.partitioned:
            return False
        j = msg.sender - 1
        if j not in self.nbr_set:
            self.drops.drop("not_neighbour", f"agent {msg.sender}", key)
            return False
        lo, hi = self.k - self.rt_window, self.k + self.rt_window
        if not lo <= msg.k <= hi:
            reason = "stale" if msg.k < lo else "window"
            self.drops.drop(reason, f"agent {msg.sender} round {msg.k} (at tick {self.k})", key)
            return False
        refused = self.guard.check(("est", j), msg.k, msg.seq, msg.inc)
        if refused == "stale" and self._unpaired(j, msg):
            return self._late_copy(j, msg, now, key)
        if refused is not None:
            self.drops.drop(refused, f"agent {msg.sender} round {msg.k}", key)
            return False
        x = np.asarray(msg.x, float)
        # one value per round (re-sends repeat it): a different one for the round in hand is
        # equivocation (someone else speaks with the sender's keys); the first copy stands
        got = self.latest.get(j)
        prev = got[1] if got is not None and got[2] == msg.k else None
        if prev is not None and self.est_inc.get(j) == msg.inc and not np.array_equal(prev, x):
            self.drops.drop("equivocation", f"agent {msg.sender} round {msg.k}", key)
            self.equivocators.add(msg.sender)
            return False
        xdot = None
        if msg.xdot is not None:
            xdot = np.asarray(msg.xdot, float)
            if xdot.shape != (self.p,) or not np.isfinite(xdot).all() or np.abs(xdot).max() > XDOT_MAX:
                self.drops.drop("derivative", f"agent {msg.sender} round {msg.k}: xdot not "
                                f"{self.p} finite values within {XDOT_MAX:g}", key)
                xdot = None  # the x is taken, the derivative never applied
        self.msgs["est_in"] += 1
        if self.est_inc.get(j) != msg.inc:
            self.hist.pop(j, None)  # a new incarnation: its predecessor's rounds are no guide
            self.next_round.pop(j, None)
            self.prov.pop(j, None)
            self.debt.pop(j, None)
        self.est_inc[j] = msg.inc
        self.latest[j] = (now, x, msg.k)  # age by arrival, on our clock
        hist = self.hist.setdefault(j, {})
        hist[msg.k] = (x.tolist(), xdot, now)  # floats: the pairs' arithmetic is on scalars
        if len(hist) > self.history:  # the oldest in (rounds come in order, but late copies)
            del hist[next(iter(hist))]
        return True

    def _unpaired(self, j: int, msg: wire.Estimate) -> bool:
        """An older round of j's current incarnation, overtaken on the way by a newer one,
        that is still to be paired (compensation): worth taking, whatever the guard's order."""
        hist = self.hist.get(j)
        return (self.compensate and hist is not None and bool(hist)
                and self.est_inc.get(j) == msg.inc and msg.k >= self.next_round.get(j, msg.k)
                and msg.k > self.latest[j][2] - self.history)

    def _late_copy(self, j: int, msg: wire.Estimate, now: float, key: str | None) -> bool:
        """Take an overtaken round (:meth:`_unpaired`) into j's history alone (its newest
        sample stays the newest); a second, different value for a round in hand is
        equivocation, the same again a duplicate."""
        hist = self.hist[j]
        x = np.asarray(msg.x, float).tolist()
        got = hist.get(msg.k)
        if got is not None:
            reason = "duplicate" if got[0] == x else "equivocation"
            if reason == "equivocation":
                self.equivocators.add(msg.sender)
            self.drops.drop(reason, f"agent {msg.sender} round {msg.k}", key)
            return False
        if not all(math.isfinite(v) for v in x):  # the decoder refuses these: a bug if here
            self.drops.drop("non_finite", f"agent {msg.sender} round {msg.k}", key)
            return False
        hist[msg.k] = (x, None, now)
        if len(hist) > self.history:
            del hist[next(iter(hist))]
        self.msgs["est_in"] += 1
        return True

    def on_control(self, msg: wire.Control, now: float, key: str | None = None) -> bool:
        """A decoded control value for this agent arrived at ``now``; True when taken."""
        if not self.injectable:
            self.drops.drop("not_target", f"agent {self.agent} is no injection target", key)
            return False
        if abs(msg.k - self.k) > self.rt_window:
            self.drops.drop("window", f"control round {msg.k} (at tick {self.k})", key)
            return False
        refused = self.guard.check("ctrl", msg.k, msg.seq)
        if refused is not None:
            self.drops.drop(refused, f"control round {msg.k}", key)
            return False
        self.ctrl_latest = (now, min(msg.valid_for, CTRL_VALID_MAX), msg.k, msg.values(self.p))
        self.msgs["ctrl_in"] += 1
        return True

    def on_token(self, j: int, alive: bool) -> None:
        """Agent j's (0-based) token appeared or vanished: a vanished neighbour is dropped at
        once (its estimates forgotten, its sequence too: a rejoin starts its own)."""
        if alive:
            self.alive.add(j)
            return
        self.alive.discard(j)
        self.guard.forget(("est", j))
        self.latest.pop(j, None)
        self.hist.pop(j, None)
        self.next_round.pop(j, None)
        self.prov.pop(j, None)
        self.debt.pop(j, None)

    def refuse_command(self, cmd: str, t_run: float | None) -> str | None:
        """Why membership command ``cmd`` is not obeyed at run time ``t_run`` (None: not
        started), or None: only near an event of that kind for this agent."""
        if cmd not in MEMBERSHIP_COMMANDS:
            return "not a command agents take"
        for kind, t in self._my_events:
            if kind == cmd and (t_run is None or abs(t - t_run) <= EVENT_SLACK):
                return None
        return f"no {cmd} of agent {self.agent} is scheduled near t = {t_run}"

    def on_command(self, cmd: str) -> list[Action]:
        """An admitted membership command (see :meth:`refuse_command`)."""
        if cmd == "leave":
            self.leave_requested = True
        elif cmd == "partition" and not self.partitioned:
            self.partitioned = True  # cut the links: token withdrawn, estimates neither way
            self.latest.clear()
            self.hist.clear()
            self.next_round.clear()
            self.prov.clear()
            self.debt.clear()
            return [Token(False)]
        elif cmd == "heal" and self.partitioned:
            self.partitioned = False
            return [Token(True)]
        return []

    # ------------------------------------------------------------ the ticker
    def poll(self, now: float) -> list[Action]:
        """Compute every tick due by ``now``; the actions to carry out, in order. Sets
        :attr:`deadline`, when the next tick is due."""
        out: list[Action] = []
        if self.phase is not Phase.TICKING:
            return out
        assert self.epoch is not None
        epoch, h = self.epoch, self.h
        if self.start_round is None:
            # a rejoin begins at the tick that is due now, not where it left off
            self.start_round = self.k = max(0, self._due(now) + 1)
        if self.k >= self.K:
            return self._finish(out, Done(self.k))
        if self.leave_requested:
            return self._finish(out, Exit(self.k))
        if self.checkpoints and now - self.last_checkpoint > CHECKPOINT_EVERY:
            out.append(Checkpoint(self.k, self.state))
            self.last_checkpoint = now
        due = min(self.K - 1, self._due(now))
        steps = catchup = 0
        self.waiting = False
        if self.compensate and self._published != self.k and not self.partitioned:
            # the start, a rejoin, a heal: the estimate of our first tick goes first, the
            # neighbours' ticks wait for it as ours waits for theirs
            x0, _ = self.phi_clock.x_phi(self.k, self.state.z[0].tolist())
            out.append(Publish(self.k, np.array(x0), None))
            if self._published is None or self._published < self.k - 1:
                self._since = self.k  # (re)connected: pairs from here
            self._published = self.k
        until = INFINITY
        while self.k <= due:
            k = self.k
            nbrs = [j for j in self.live_nbrs()
                    if j in self.latest and now - self.latest[j][0] <= self.age_limit]
            if self.compensate and self.rt_wait > 0 and self._behind(k, nbrs, now):
                # the receive deadline: a neighbour's sample of round k is still on its way
                if self._wait_from is None or self._wait_from[0] != k:
                    # wait when on time, or in a catch-up that gains on the clock: a tick
                    # found due later than the one before it, which had to wait, loses
                    # ground (a machine too slow to pace a catch-up by its neighbours'
                    # rounds goes on without them, every other tick)
                    late = now - self.due_at(k)
                    losing = late > self._late_seen and self._waited == k - 1
                    self._late_seen = late
                    self._wait_from = (k, now if late <= self.rt_wait or not losing else -INFINITY)
                until = self._wait_from[1] + self.rt_wait
                if now < until - DUE_EPS * h:  # a driver woken at the deadline finds it past
                    self.waiting = True
                    self._waited = k
                    break
                self.comp["deadline"] += 1
            x, phi = self.phi_clock.x_phi(k, self.state.z[0].tolist())
            d = [0.0] * self.p
            if self.ctrl_latest is not None:
                arrived, valid, k0, dv = self.ctrl_latest
                if now - arrived <= valid:
                    d = dv[min(max(k - k0, 0), len(dv) - 1)].tolist()
            if self.compensate:
                self.own[k] = x
                if len(self.own) > self.history:
                    del self.own[next(iter(self.own))]  # rounds go in in order
                S, ids = self._coupling(k, x, nbrs, now)
            else:  # each neighbour's newest sample, whatever its round
                self.comp["as_is"] += len(nbrs)
                S, ids = self._sum([(j, x, self.hist[j][self.latest[j][2]][0]) for j in nbrs])
            done = self._law(k, x, phi, S, d, ids)
            out.append(done)
            if isinstance(done, Failed):
                self.phase = Phase.FINISHED
                self.deadline = INFINITY
                return out
            self.k = k + 1
            steps += 1
            if k < due:
                catchup += 1
            if self.compensate and not self.partitioned:
                # every round, a catch-up's too: each is paired by the neighbours' ticks
                xn, _ = self.phi_clock.x_phi(self.k, self.state.z[0].tolist())
                out.append(Publish(self.k, np.array(xn), self._next_xdot(xn, x)))
                self._published = self.k
        if steps:
            out.append(Ticked(self.k, steps, catchup))
            if not self.compensate and not self.partitioned:
                xn, _ = self.phi_clock.x_phi(self.k, self.state.z[0].tolist())
                out.append(Publish(self.k, np.array(xn), None))
        if self.k >= self.K:
            return self._finish(out, Done(self.k))
        self.deadline = until if self.waiting else epoch + self.k * h
        return out

    def _behind(self, k: int, nbrs: list[int], now: float) -> bool:
        """Whether an input of tick k is still to come: a counted neighbour's sample of round
        k (:meth:`_awaited`), or, at our first tick, a live neighbour's first sample or the
        injector's first window of control values (a target)."""
        if any(self._awaited(j, k, now) for j in nbrs):
            return True
        if k != self.start_round:
            return False
        return (self.targeted and self.ctrl_latest is None) or any(
            j not in self.hist for j in self.live_nbrs())

    def _awaited(self, j: int, k: int, now: float) -> bool:
        """Whether neighbour j's sample of round k may still come: not in hand and not paired,
        and j's newest is older, or the round after it came only just now (it may have
        overtaken this one on the way; a round missing longer than that is lost)."""
        if k < self.next_round.get(j, k):
            return False
        return self._may_come(j, k, now)

    def _may_come(self, j: int, r: int, now: float) -> bool:
        """Neighbour j's round r is not in hand, and j's newest is older or the round after r
        came only just now."""
        hist = self.hist[j]
        if r in hist:
            return False
        return self.latest[j][2] < r or now - self._next_arrival(hist, r) < max(self.rt_wait,
                                                                               self.h)

    def _next_xdot(self, xn: list[float], x: list[float]) -> np.ndarray | None:
        """The xdot published with x(k + 1): the backward difference, smoothed (only with
        ``run.comp_ticks``, else None: left out)."""
        if not self.comp_ticks:
            return None
        diff = (np.array(xn) - np.array(x)) / self.h
        e = self._xdot
        self._xdot = diff if e is None else e + XDOT_EMA * (diff - e)
        return self._xdot

    def _coupling(self, k: int, xk: list[float], nbrs: list[int],
                  now: float) -> tuple[list[float], list[int]]:
        """S_i of tick k (eq. 5c), in ascending neighbour order: each edge's term
        ``sigma(x_a(r) - x_b(r))`` (a < b) of its round r, added at a and subtracted at b, as
        the simulator's :func:`~dat_mesh.model.kernels.couple_edges` does (a tick whose
        neighbours' round-k samples are all in has the simulator's sum, bit for bit); for a
        round that came late the difference between its exact term and the provisional one
        applied at its own tick; for a neighbour whose round k has not come, a provisional
        term from its newest sample (made exact when the round comes). Also the neighbours
        coupled, one id per term."""
        terms: list[tuple[int, list[float]]] = []
        for j in nbrs:
            prov = self.prov.setdefault(j, {})
            debt = self.debt.get(j)
            for r, xi, xj, exact in self._pairs_from(j, k, xk, now):
                t = self._term(j, xi, xj)
                p = prov.pop(r, None)
                if p is None:
                    terms.append((j, t))
                elif exact:  # its provisional term is in already: owe the difference
                    debt = [d + a - b for d, a, b in zip(debt or [0.0] * self.p, t, p,
                                                         strict=True)]
                    self.comp["corrected"] += 1
                # (lost, with a provisional term in: it stands)
            if debt is not None:
                # the corrections, at most DEBT_MAX a tick: a backlog of them (a neighbour
                # many rounds late) would jolt the state as a backlog of pairs did
                pay = [min(max(d, -DEBT_MAX), DEBT_MAX) for d in debt]
                terms.append((j, pay))
                rest = [d - q for d, q in zip(debt, pay, strict=True)]
                if any(rest):
                    self.debt[j] = rest
                else:
                    self.debt.pop(j, None)
            if self.next_round.get(j, k) <= k and k not in prov:
                # round k not in hand: provisionally its newest sample's (as the newest
                # samples had it), corrected when round k comes
                t = self._term(j, xk, self.hist[j][self.latest[j][2]][0])
                prov[k] = t
                terms.append((j, t))
                self.comp["provisional"] += 1
            while prov and next(iter(prov)) <= k - self.history:
                del prov[next(iter(prov))]  # given up: the provisional term stands
        S = [0.0] * self.p
        for _, t in terms:
            for q in range(self.p):
                S[q] = S[q] + t[q]
        return S, [j for j, _ in terms]

    def _sum(self, terms: list[tuple[int, list[float], list[float]]]) -> tuple[list[float], list[int]]:
        """S_i over edge terms (neighbour j, x_i, x_j) in their order: edge (a, b), a < b,
        adds sigma(x_a - x_b) at a and subtracts it at b (``couple_edges``' arithmetic:
        ``S - g`` is ``S + (-g)`` in IEEE arithmetic, so each term's signed value is added)."""
        S = [0.0] * self.p
        for j, xi, xj in terms:
            for q, t in enumerate(self._term(j, xi, xj)):
                S[q] = S[q] + t
        return S, [j for j, _, _ in terms]

    def _term(self, j: int, xi: list[float], xj: list[float]) -> list[float]:
        """Edge (i, j)'s signed term in S_i: -sigma(x_j - x_i) for j < i (the edge (j, i)),
        +sigma(x_i - x_j) for j > i."""
        sw, width = self.params.sw, self.params.width
        if j < self.i:
            return [-kernels.sigma(b - a, sw, width) for a, b in zip(xi, xj, strict=True)]
        return [kernels.sigma(a - b, sw, width) for a, b in zip(xi, xj, strict=True)]

    def _pairs(self, j: int, k: int, xk: list[float],
               now: float) -> list[tuple[list[float], list[float]]]:
        """The pairs (x_i(r), x_j(r)) of :meth:`_pairs_from`."""
        return [(xi, xj) for _, xi, xj, _ in self._pairs_from(j, k, xk, now)]

    def _pairs_from(self, j: int, k: int, xk: list[float],
                    now: float) -> list[tuple[int, list[float], list[float], bool]]:
        """The rounds of neighbour j to couple at tick k (our x is ``xk``), each as (r,
        x_i(r), x_j(r), whether x_j(r) came): every round r of j not yet coupled up to k,
        each once, at its own round's values (the module's "Compensation"), a lost one from
        the nearest sample; at most MAX_PAIRS rounds (a backlog beyond is made up at the
        next ticks); empty while j's next round has not come."""
        hist = self.hist.get(j)
        if not hist:
            self.comp["waiting"] += 1
            return []
        upto = min(k, self.latest[j][2])  # its newest round
        # a new neighbour (or one back) from its first round that is not before our own
        # first since we (re)connected: both ends pair from the same round
        first = max(min(hist), self._since) if j not in self.next_round else 0
        start = max(self.next_round.get(j, first), upto - self.history + 1)
        upto = min(upto, start + MAX_PAIRS - 1)
        if start > upto:
            self.comp["waiting"] += 1
            return []
        self.next_round[j] = upto + 1
        out: list[tuple[int, list[float], list[float], bool]] = []
        for r in range(start, upto + 1):
            got = hist.get(r)
            if got is None and self._may_come(j, r, now):
                # it may still come (overtaken on the way): wait for it (a lost round is
                # filled after that)
                self.next_round[j] = r
                if not out:
                    self.comp["waiting"] += 1
                break
            if got is not None:
                self.comp["exact" if r == k else "late"] += 1
                xr = got[0]
            else:  # lost (a later round of j is in: links keep order): the nearest sample
                self.comp["filled"] += 1
                m = min(hist, key=lambda q: (abs(q - r), -q))
                xm, xdot, _ = hist[m]
                xr = xm
                if xdot is not None and abs(r - m) <= self.comp_ticks:
                    moved = np.asarray(xm) + (r - m) * self.h * np.clip(xdot, -XDOT_CLIP, XDOT_CLIP)
                    xr = moved.tolist()
            own = self.own.get(r)
            out.append((r, xk if own is None else own, xr, got is not None))
        return out

    @staticmethod
    def _next_arrival(hist: dict[int, tuple[list[float], np.ndarray | None, float]],
                      r: int) -> float:
        """When the first round after r in ``hist`` arrived (there is one: r <= the newest)."""
        return hist[min(q for q in hist if q > r)][2]

    def _due(self, now: float) -> int:
        """The newest tick due at ``now``."""
        assert self.epoch is not None
        return math.floor((now - self.epoch) / self.h + DUE_EPS)

    def _finish(self, out: list[Action], last: Action) -> list[Action]:
        self.phase = Phase.FINISHED
        self.deadline = INFINITY
        if isinstance(last, Exit):
            self.detail = f"leave at round {last.k}"
        out.append(last)
        return out

    def _law(self, k: int, x: list[float], phi: list[float], S: list[float], d: list[float],
             ids: list[int]) -> StepDone | Failed:
        """The law for tick k with the coupling sum S (p,) made here: the step of
        :func:`~dat_mesh.engine.lockstep.agent_step` after its coupling sum, on floats
        (:func:`~dat_mesh.model.laws.step_row`: the same bits)."""
        new, u, est, finite = laws.step_row(self.params, self.state, S, d, self.h)
        if not finite:
            self.detail = (f"agent {self.agent}: state became non-finite at round {k}"
                           " (refusing to publish it)")
            return Failed(k, self.detail)
        pre, self.state = self.state, new
        xhat = None if pre.zhat is None else pre.zhat[0] + np.array(phi)
        return StepDone(k, np.array(x), pre.z[0], np.array(phi), np.array(u), np.array(d),
                        None if est is None else np.array(est), xhat, tuple(sorted(set(ids))))
