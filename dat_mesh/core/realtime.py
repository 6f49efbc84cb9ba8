"""One agent's real-time ticker, with no I/O: events in, actions out.

Tick k is due at ``epoch + k h`` on the agent's own clock (drift-free: a late tick does not
move the ones after it). At a poll, every tick due and not yet computed is computed (a late
loop catches up with several steps of the fixed h), each with the newest estimate of every
neighbour whose token is up and which arrived no longer than the age limit ago, and with the
newest control value while it is valid (``valid_for`` from its arrival, capped at
:data:`CTRL_VALID_MAX`); then the estimate of the next tick is published, with its backward
difference ``xdot``. Whether a neighbour counts (its age) is judged by arrival on the
receiver's clock, never by the sender's timestamps.

Compensation (``run.compensate``, on by default): the law of tick k wants every neighbour's
x(k), as the simulator has it. A neighbour's sample of round m is carried to our tick k in
logical time, by its age in ticks ``a = k - m`` (the round numbers of both ends count from
the one epoch, so a clock offset or rate error between the processes changes which samples
have arrived, not what a sample's round means): the sample of round k itself when in hand
(a neighbour whose clock runs ahead has already sent round k + 1: it is not used in place of
round k); else, with ``run.comp_ticks`` > 0, the nearest round m with ``|a| <= comp_ticks``,
moved first order, ``x(m) + a h xdot(m)`` with xdot clipped to :data:`XDOT_CLIP` per
component (one tick back is exact: xdot is the backward difference); else, or without an
xdot, the newest sample as is (the behaviour with compensation off). ``comp_ticks`` is 0 by
default: in the simulated world the first-order step made the tail error worse, not better
(the consensus term of x's motion chatters from tick to tick), while taking the sample of
the tick's own round is what brings the run back to the simulator (docs/architecture.md,
"Clocks"). A derivative that is not (p,) finite values within
:data:`XDOT_MAX` is dropped (``derivative``) and never applied; the x it came with is taken.

What the core decides besides: which estimates and control values are taken (a window of
:data:`RT_WINDOW_S` around our own tick, :class:`~dat_mesh.wire.SequenceGuard`,
equivocation: a second, different value for the round in hand from the same incarnation);
which membership commands are obeyed (leave, partition, heal, only near an event of that
kind for this agent); what a partition cuts (estimates neither in nor out, the token
withdrawn, the estimates held forgotten) and a heal restores; when to checkpoint; where a
rejoin starts (the tick due when it starts). The arithmetic is :func:`dat_mesh.laws.step`
and :func:`dat_mesh.laws.coupling_from_neighbours` with phi from
:class:`~dat_mesh.signals.PhiClock`, as in the lock-step core and the simulator.

A driver passes ``now`` (its clock, in seconds, the same clock the epoch is given in) to
every call and carries out what :meth:`RealtimeCore.poll` returns; :attr:`deadline` is when
the next tick is due. The asyncio agent passes its monotonic clock, the simulated world each
process's own skewed clock.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

from dat_mesh import laws, wire
from dat_mesh.core.lockstep import EST_AHEAD, INFINITY, Failed, StepDone, agent_step
from dat_mesh.scenario import Scenario
from dat_mesh.signals import PhiClock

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
#: Rounds of each neighbour's samples kept for compensation.
COMP_HISTORY = 8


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
        self.injectable = self.agent in sc.injectable()
        self.rt_window = max(EST_AHEAD, int(math.ceil(RT_WINDOW_S / self.h)))
        self.k = self.start_round if self.start_round is not None and self.start_round >= 0 else 0
        self.latest: dict[int, tuple[float, np.ndarray, int]] = {}  # j -> (arrived, x, k)
        self.compensate = sc.run.compensate
        self.comp_ticks = sc.run.comp_ticks
        # j -> round -> (x, xdot or None): the last COMP_HISTORY rounds of each neighbour
        self.hist: dict[int, dict[int, tuple[np.ndarray, np.ndarray | None]]] = {}
        #: how neighbour samples were used: its round (exact), moved by its age
        #: (compensated), newest as is (as_is: compensation off, no xdot or too old)
        self.comp = {"exact": 0, "compensated": 0, "as_is": 0}
        self.est_inc: dict[int, int] = {}
        self.ctrl_latest: tuple[float, float, np.ndarray] | None = None  # (arrived, valid, d)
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
        d = np.asarray(msg.d, float) if msg.active else np.zeros(self.p)
        self.ctrl_latest = (now, min(msg.valid_for, CTRL_VALID_MAX), d)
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
                arrived, valid, dv = self.ctrl_latest
                if now - arrived <= valid:
                    d = dv
            done = self._step(k, x, phi, [self._nbr_x(j, k) for j in nbrs], d, nbrs)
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
                xdot = (xn[0] - x[0]) / h if self.compensate and self.comp_ticks else None
                out.append(Publish(self.k, xn[0], xdot))
        if self.k >= self.K:
            return self._finish(out, Done(self.k))
        self.deadline = epoch + self.k * h
        return out

    def _nbr_x(self, j: int, k: int) -> np.ndarray:
        """Neighbour j's x for tick k: see the module's "Compensation"."""
        newest = self.latest[j][1]
        if not self.compensate:
            self.comp["as_is"] += 1
            return newest
        hist = self.hist.get(j, {})
        got = hist.get(k)
        if got is not None:
            self.comp["exact"] += 1
            return got[0]
        m = min(hist, key=lambda r: (abs(k - r), -r), default=None)  # nearest, later first
        if m is None or abs(k - m) > self.comp_ticks or hist[m][1] is None:
            self.comp["as_is"] += 1
            return newest
        x, xdot = hist[m]
        assert xdot is not None
        self.comp["compensated"] += 1
        return x + (k - m) * self.h * np.clip(xdot, -XDOT_CLIP, XDOT_CLIP)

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
