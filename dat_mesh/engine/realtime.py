"""One agent's real-time ticker, with no I/O: events in, actions out.

Tick k is due at ``epoch + k h`` on the agent's own clock (drift-free: a late tick does not
move the ones after it). At a poll, every tick due and not yet computed is computed (a late
loop catches up with several steps of the fixed h), each with the newest estimate of every
neighbour whose token is up and which arrived no longer than the age limit ago, and with the
control value for that tick from the newest window while it is valid (``valid_for`` from its
arrival, capped at :data:`CTRL_VALID_MAX`; a tick past the window keeps its last value);
then the estimate of the next tick is published, with its backward difference ``xdot``.
Whether a neighbour counts (its age) is judged by arrival on the receiver's clock, never by
the sender's timestamps.

Compensation (``run.compensate``, on by default). The simulator's round k couples every
pair of neighbours through ``sigma(x_i(k) - x_j(k))`` at both ends, the same value with
opposite signs, so the coupling adds up to nothing over the graph and the average of the x
stays the average of the references. Taking each neighbour's newest estimate breaks that
pairing: with clock offsets of a fraction of h, or a paused process, one end couples its
neighbour's previous or next round, the other end the right one, and the average drifts. So
each neighbour's sample of round r is coupled once, by its round (logical time: the round
numbers of both ends count from the one epoch, so a clock offset or rate error changes when
samples arrive, never what their round means), in our own tick's law:

- at tick k the sample of round k, when in hand (a neighbour whose clock runs ahead has sent
  round k + 1 already: it waits for tick k + 1);
- a round r < k whose sample came after tick r (a neighbour behind us, or a pause) at the next
  tick, as ``sigma(x_i(r) - x_j(r))``, the pair's value at its own round: the neighbour's x is
  moved by our own motion since, ``x_j(r) + x_i(k) - x_i(r)`` (its age compensated exactly,
  from our own history of :data:`COMP_HISTORY` rounds), at most :data:`MAX_PAIRS` rounds of a
  neighbour a tick (a backlog after a pause is made up over the next ticks, not in one jolt);
- a round that never came (lost) from the nearest sample held, moved first order by its
  ``xdot`` with ``run.comp_ticks`` > 0 (bounded: at most comp_ticks ticks, xdot clipped to
  :data:`XDOT_CLIP`), as is otherwise (``comp_ticks`` is 0 by default: the first-order step
  measured no better in the simulated world, the consensus term of x's motion chatters);
- nothing for a neighbour whose next round is due now and has not come (it is coupled when
  it comes); a round more than a tick overdue (a stalled delivery: a process that was not
  running receives nothing either) is coupled once at the pair's value of the newest sample,
  instead of nothing and a backlog made up later (a jolt measured in real runs).

A catch-up publishes the rounds it computes on the way (the last :data:`CATCHUP_PUBLISH`
of them), not only the last: its neighbours had none of them while it was late, and couple
each (the rest they fill from the nearest sample).

Rounds further back than COMP_HISTORY are given up. Whether a neighbour counts at all is
still its token and the age of its newest sample by arrival (``run.age_limit``). With
compensation off a tick couples each neighbour's newest sample, whatever its round. A
derivative that is not (p,) finite values within :data:`XDOT_MAX` is dropped
(``derivative``) and never applied; the x it came with is taken.

What the core decides besides: which estimates and control values are taken (a window of
:data:`RT_WINDOW_S` around our own tick, :class:`~dat_mesh.protocol.wire.SequenceGuard`,
equivocation: a second, different value for the round in hand from the same incarnation);
which membership commands are obeyed (leave, partition, heal, only near an event of that
kind for this agent); what a partition cuts (estimates neither in nor out, the token
withdrawn, the estimates held forgotten) and a heal restores; when to checkpoint; where a
rejoin starts (the tick due when it starts). The arithmetic is :func:`dat_mesh.model.laws.step`
and :func:`dat_mesh.model.laws.coupling_from_neighbours` with phi from
:class:`~dat_mesh.model.signals.PhiClock`, as in the lock-step core and the simulator.

A driver passes ``now`` (its clock, in seconds, the same clock the epoch is given in) to
every call and carries out what :meth:`RealtimeCore.poll` returns; :attr:`deadline` is when
the next tick is due. The asyncio agent passes its monotonic clock, the simulated world each
process's own skewed clock.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field, replace

import numpy as np

from dat_mesh.engine.lockstep import EST_AHEAD, INFINITY, Failed, StepDone, agent_step
from dat_mesh.model import laws
from dat_mesh.model.signals import PhiClock
from dat_mesh.protocol import wire
from dat_mesh.spec.injection import injectable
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
#: Rounds of each neighbour's samples (and of our own x) kept for compensation.
COMP_HISTORY = 8
#: The most rounds of one neighbour coupled in one tick: its next one and one of a backlog.
MAX_PAIRS = 2
#: A catch-up publishes the rounds it computes on the way, at most this many (the last),
#: besides its last: a starved process must not spend its few slices publishing a backlog.
CATCHUP_PUBLISH = 2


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
    """Ticks up to k - 1 are computed, ``steps`` of them at this poll (more than one: the
    loop was late and caught up)."""

    k: int
    steps: int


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
        self.phi_clock = PhiClock(sc.reference_bank().subset([self.i]), self.h)
        self.all_nbrs: list[int] = sc.topology().neighbours(self.i)  # 0-based, ascending
        self.nbr_set = set(self.all_nbrs)
        self.injectable = self.agent in injectable(sc)
        self.rt_window = max(EST_AHEAD, int(math.ceil(RT_WINDOW_S / self.h)))
        self.k = self.start_round if self.start_round is not None and self.start_round >= 0 else 0
        self.latest: dict[int, tuple[float, np.ndarray, int]] = {}  # j -> (arrived, x, k)
        self.compensate = sc.run.compensate
        self.comp_ticks = sc.run.comp_ticks
        # j -> round -> (x, xdot or None): the last COMP_HISTORY rounds of each neighbour
        self.hist: dict[int, dict[int, tuple[np.ndarray, np.ndarray | None]]] = {}
        #: how neighbour samples were coupled (see the module's "Compensation"): at their
        #: own tick (exact), at a later one (late), a lost round from the nearest sample
        #: (filled), none this tick (waiting), the newest (as_is: compensation off)
        self.comp = {"exact": 0, "late": 0, "filled": 0, "waiting": 0, "as_is": 0}
        self._xdot: np.ndarray | None = None  # what we publish as our xdot (smoothed)
        self.own: dict[int, np.ndarray] = {}  # round -> our x, the last COMP_HISTORY rounds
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
        self.est_inc[j] = msg.inc
        self.latest[j] = (now, x, msg.k)  # age by arrival, on our clock
        hist = self.hist.setdefault(j, {})
        hist[msg.k] = (x, xdot)
        if len(hist) > COMP_HISTORY:
            del hist[min(hist)]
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
        steps = 0
        while self.k <= due:
            k = self.k
            nbrs = [j for j in self.live_nbrs()
                    if j in self.latest and now - self.latest[j][0] <= self.age_limit]
            x, phi = self.phi_clock.x_phi(k, self.state.z)
            d = np.zeros(self.p)
            if self.ctrl_latest is not None:
                arrived, valid, k0, dv = self.ctrl_latest
                if now - arrived <= valid:
                    d = dv[min(max(k - k0, 0), len(dv) - 1)]
            if self.compensate:
                xk = x[0]
                if steps and due - k < CATCHUP_PUBLISH and not self.partitioned:
                    # a catch-up: the rounds it computes on the way are published too, so
                    # that the neighbours couple each of them (they had none while we were late)
                    out.append(Publish(k, xk, None))
                self.own[k] = xk
                if len(self.own) > COMP_HISTORY:
                    del self.own[min(self.own)]
                vals: list[np.ndarray] = []
                ids: list[int] = []
                for j in nbrs:
                    for v in self._pairs(j, k, xk):
                        vals.append(v)
                        ids.append(j)
                done = self._step(k, x, phi, vals, d, ids)
                if isinstance(done, StepDone) and len(ids) != len(set(ids)):
                    done = replace(done, nbrs=tuple(sorted(set(ids))))
            else:
                self.comp["as_is"] += len(nbrs)
                done = self._step(k, x, phi, [self.latest[j][1] for j in nbrs], d, nbrs)
            out.append(done)
            if isinstance(done, Failed):
                self.phase = Phase.FINISHED
                self.deadline = INFINITY
                return out
            self.k = k + 1
            steps += 1
        if steps:
            out.append(Ticked(self.k, steps))
            if not self.partitioned:
                xn, _ = self.phi_clock.x_phi(self.k, self.state.z)
                xdot = None
                if self.compensate and self.comp_ticks:
                    d = (xn[0] - x[0]) / h
                    e = self._xdot
                    xdot = self._xdot = d if e is None else e + XDOT_EMA * (d - e)
                out.append(Publish(self.k, xn[0], xdot))
        if self.k >= self.K:
            return self._finish(out, Done(self.k))
        self.deadline = epoch + self.k * h
        return out

    def _pairs(self, j: int, k: int, xk: np.ndarray) -> list[np.ndarray]:
        """The values of neighbour j to couple at tick k (our x is ``xk``), each the x_j
        whose ``sigma(xk - x_j)`` is the pair's value at its own round (the module's
        "Compensation"); an empty list while j's next round has not come."""
        hist = self.hist.get(j)
        if not hist:
            self.comp["waiting"] += 1
            return []
        upto = min(k, max(hist))
        start = max(self.next_round.get(j, upto), upto - COMP_HISTORY + 1)
        upto = min(upto, start + MAX_PAIRS - 1)
        if start > upto and start < k:
            # a round more than a tick overdue (a stalled delivery, a paused neighbour): the
            # pair of its newest sample, once for that round, rather than nothing and a
            # backlog to make up later
            m = max(hist)
            self.next_round[j] = start + 1
            self.comp["filled"] += 1
            own = self.own.get(m)
            xm = hist[m][0]
            return [xm if own is None else xm + (xk - own)]
        if start > upto:
            self.comp["waiting"] += 1
            return []
        self.next_round[j] = upto + 1
        out = []
        for r in range(start, upto + 1):
            got = hist.get(r)
            if got is not None and r == k:
                self.comp["exact"] += 1
                out.append(got[0])
                continue
            if got is not None:
                self.comp["late"] += 1
                xr = got[0]
            else:  # lost: the nearest sample held (a later one first), moved to round r
                self.comp["filled"] += 1
                m = min(hist, key=lambda q: (abs(q - r), -q))
                xm, xdot = hist[m]
                xr = xm
                if xdot is not None and abs(r - m) <= self.comp_ticks:
                    xr = xm + (r - m) * self.h * np.clip(xdot, -XDOT_CLIP, XDOT_CLIP)
            own = self.own.get(r)
            out.append(xr if own is None else xr + (xk - own))
        return out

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

    def _step(self, k: int, x: np.ndarray, phi: np.ndarray, nbr_x: list[np.ndarray],
              d: np.ndarray, nbrs: list[int]) -> StepDone | Failed:
        """The law for tick k: the same step as lock-step's (:func:`agent_step`)."""
        new, done = agent_step(self.params, self.state, self.agent, self.h, k, x, phi, nbr_x,
                               d, nbrs)
        if isinstance(done, Failed):
            self.detail = done.detail
        else:
            self.state = new
        return done
