"""The supervisor's membership drills and restarts (Fig. 6), as states: events in, actions out.

The drill plan is the scenario's events at their run time (:func:`drill_plan`). Steps are
carried out one after the other; one step's agents side by side, each a :class:`_Task` whose
state says what it waits for:

- a leave, crash or freeze in lock-step waits (``AWAIT_PAUSE``) until the agent reports it
  paused at its round, or its process ended, then is told, killed (SIGKILL) or frozen
  (SIGSTOP); in real time it acts at the instant;
- a rejoin kills a predecessor still running (``AWAIT_EXIT``, at most :data:`EXIT_WAIT` s),
  then waits until its token is gone (``AWAIT_TOKEN``, at most :data:`TOKEN_WAIT` s): a new
  incarnation under a token that is still up is taken by nobody (the neighbours still see the
  old one and refuse the new as a ``jump``), and then starts the new incarnation (``SPAWN``);
  a real-time rejoin's process is started :data:`~dat_mesh.engine.supervisor.PRESPAWN_S`
  early and is adopted at the instant;
- a restart (the restart policy, :meth:`SupervisorCore.on_exit`) waits its back-off
  (``BACKOFF``), then for the token (``AWAIT_TOKEN``), then starts the process again.

The conditions are the core's books (:class:`~dat_mesh.engine.supervisor.SupervisorCore`):
statuses, tokens and process exits go in there. :class:`Drills` reads no clock: ``poll(now)``
returns what to do now, and :meth:`Drills.due` when to poll next. The asyncio supervisor
(:mod:`dat_mesh.procs.supervisor`) and the simulated world (:class:`dat_mesh.sim.world.World`)
both carry the actions out, so fault campaigns judge these rules too.
"""

from __future__ import annotations

import enum
import logging
import math
import signal
from collections import deque
from dataclasses import dataclass
from typing import Literal

from dat_mesh.engine.supervisor import PRESPAWN_S, Restart, Role, RoleKind, SupervisorCore
from dat_mesh.protocol import wire
from dat_mesh.spec.membership import Transition, schedule
from dat_mesh.spec.scenario import NET_KINDS

log = logging.getLogger("dat_mesh.procs.supervisor")

#: a rejoin waits this long for a killed predecessor to end, then this long for its token [s]
EXIT_WAIT = 5.0
TOKEN_WAIT = 3.0
#: a lock-step leave, crash or freeze waits this long for the agent's pause at its round [s]
PAUSE_WAIT = 120.0
#: while waiting on a condition (a status, a token, an exit) poll again after this [s]
RECHECK = 0.02


@dataclass(frozen=True)
class Knobs:
    """Switches for a deliberately broken supervisor (what a fault campaign must catch)."""

    await_token: bool = True  # a rejoin or restart waits until the old token is gone


# ------------------------------------------------------------------------- the plan
@dataclass(frozen=True)
class DrillStep:
    """One step of the membership drills: at run time ``t``, a membership transition
    (``event``), a real-time rejoin's early start (``prespawn``), or a packet-level fault
    (``net``: scenario event index and "on" / "off")."""

    t: float
    order: int
    what: Literal["event", "prespawn", "net"]
    transition: Transition | None = None
    net: tuple[int, str] | None = None


def drill_plan(core: SupervisorCore) -> list[DrillStep]:
    """The scenario's events as steps at their run time, in order: membership transitions
    (lock-step: at their round), real-time rejoins' early starts, and the packet-level
    faults."""
    sc = core.sc
    h = sc.run.dt
    rt = sc.run.clock == "real-time"
    steps: list[DrillStep] = []
    for i, ev in enumerate(schedule(sc)):
        steps.append(DrillStep(ev.k * h, i, "event", ev))
        if rt and ev.kind == "rejoin":
            # start the new process early, so the rejoin happens at its instant and not
            # after a Python start-up; it joins by itself at that instant
            steps.append(DrillStep(max(0.0, ev.k * h - PRESPAWN_S), i, "prespawn", ev))
    for i, sev in enumerate(sc.events):
        if sev.kind in NET_KINDS:
            steps.append(DrillStep(sev.t, 10_000 + i, "net", net=(i, "on")))
            if sev.kind == "netloss" and sev.until is not None:
                steps.append(DrillStep(min(sev.until, sc.run.duration), 10_000 + i,
                                       "net", net=(i, "off")))
    steps.sort(key=lambda s: (s.t, s.order, s.what != "prespawn"))
    return steps


@dataclass(frozen=True)
class Enact:
    """What enacting one membership event at agent ``agent`` means for its process.

    ``expect_exit``: its process is to end (nobody's failure); ``wait_paused``: lock-step,
    first wait until it reports it paused at round ``k``; ``command``: send it this command;
    ``signal``: then deliver this signal to its process; ``rejoin``: a new incarnation (a
    predecessor still running is killed first).
    """

    agent: int
    k: int
    expect_exit: bool = False
    wait_paused: bool = False
    command: wire.CommandName | None = None
    signal: int | None = None
    rejoin: bool = False


def enact(core: SupervisorCore, kind: str, a: int, k: int) -> Enact | None:
    """What one membership event means for agent a's process (None: nothing to do).

    lock-step: agents apply the schedule themselves; a leaving agent exits on its own, a
    crashing or freezing one pauses at its round and is then SIGKILLed / SIGSTOPped, and a
    rejoin starts a new incarnation at the rejoin round. real-time: leave = a command, crash =
    SIGKILL, freeze = SIGSTOP, partition / heal = commands, rejoin = a new incarnation at the
    current tick."""
    lock = core.sc.run.clock == "lock-step"
    if core.hosts is not None and kind in ("leave", "rejoin", "partition", "heal"):
        return None  # the host applies the schedule to its rows itself
    if kind in ("leave", "crash", "freeze"):
        sig = {"crash": signal.SIGKILL, "freeze": signal.SIGSTOP}.get(kind)
        cmd: wire.CommandName | None = "leave" if kind == "leave" and not lock else None
        return Enact(a, k, expect_exit=True, wait_paused=lock, command=cmd, signal=sig)
    if kind == "rejoin":
        return Enact(a, k, rejoin=True)
    if kind in ("partition", "heal") and not lock:
        return Enact(a, k, command="partition" if kind == "partition" else "heal")
    return None


# ------------------------------------------------------------------------- actions
@dataclass(frozen=True)
class Incarnation:
    """A new process of agent ``agent``, as its command line says it: incarnation ``inc``;
    lock-step, from round ``start_round`` (None: where the run is, a restart or a real-time
    rejoin); real time started early, joining at run time ``start_at``; ``resume``: from its
    checkpoint (a preserved rejoin, a restart)."""

    agent: int
    inc: int
    start_round: int | None = None
    start_at: float | None = None
    epoch: float | None = None
    resume: bool = False

    def argv(self) -> list[str]:
        out = ["--incarnation", str(self.inc)]
        if self.start_at is not None:
            out += ["--start-at", repr(self.start_at)]
        else:
            out += ["--start-round", str(-1 if self.start_round is None else self.start_round)]
        if self.epoch is not None:
            out += ["--epoch", repr(self.epoch)]
        if self.resume:
            out.append("--resume")
        return out


@dataclass(frozen=True)
class Spawn:
    """Start this incarnation's process; ``early``: a real-time rejoin's, kept aside until
    :class:`Adopt` (it joins by itself at its instant)."""

    incarnation: Incarnation
    early: bool = False


@dataclass(frozen=True)
class Adopt:
    """The process started early for agent ``agent`` (incarnation ``inc``) is now its own."""

    agent: int
    inc: int


@dataclass(frozen=True)
class ExpectExit:
    """Role's process is to end (we stop, kill or freeze it): its exit is nobody's failure."""

    role: Role


@dataclass(frozen=True)
class Signal:
    """Deliver signal ``sig`` to role's process."""

    role: Role
    sig: int


@dataclass(frozen=True)
class Send:
    """Send command ``cmd`` to agent ``target``."""

    cmd: wire.CommandName
    target: int


@dataclass(frozen=True)
class NetFault:
    """Install (``phase`` "on") or remove ("off") the packet-level fault of scenario event
    ``index``, due at run time ``t``."""

    t: float
    index: int
    phase: str


Action = Spawn | Adopt | ExpectExit | Signal | Send | NetFault


# ------------------------------------------------------------------------- tasks
class State(enum.Enum):
    AWAIT_PAUSE = "await pause"  # lock-step: until the agent paused at its round
    AWAIT_EXIT = "await exit"  # a killed predecessor's process is to end
    AWAIT_TOKEN = "await token"  # the old token is to vanish
    BACKOFF = "back-off"  # a restart waits its back-off
    SPAWN = "spawn"  # start the new incarnation
    DONE = "done"


@dataclass
class _Task:
    """One agent's part of a step, or one restart: what it is and what it waits for."""

    agent: int
    kind: str  # a transition's kind, or "restart"
    k: int
    preserved: bool
    state: State
    until: float = math.inf  # the state's deadline (or a back-off's end)
    act: Enact | None = None
    restart: Restart | None = None


class Drills:
    """The drill plan and the restarts of one run, carried along by :meth:`poll`."""

    def __init__(self, core: SupervisorCore, knobs: Knobs | None = None) -> None:
        self.core = core
        self.knobs = knobs or Knobs()
        self.plan: deque[DrillStep] = deque(drill_plan(core))
        self.step: DrillStep | None = None
        self.tasks: list[_Task] = []  # the current step's
        self.restarts: list[_Task] = []
        self.early: set[int] = set()  # agents with a process started early, not yet adopted
        self.signalled: set[Role] = set()  # the current step's processes signalled
        self.stopped = False
        if not self.plan:
            core.pending_events = False

    # ------------------------------------------------------------ events in
    def restart(self, r: Restart, now: float) -> None:
        """A restart the core decided: after its back-off."""
        self.restarts.append(_Task(r.agent, "restart", -1, True, State.BACKOFF,
                                   until=now + r.delay, restart=r))

    def stop(self) -> None:
        """The run is stopping: nothing more is enacted, decided restarts are dropped."""
        if self.stopped:
            return
        self.stopped = True
        for _ in [t for t in self.restarts if t.state is not State.DONE]:
            self.core.restart_dropped()
        self.restarts.clear()
        self.plan.clear()
        self.tasks.clear()
        self.core.pending_events = False

    @property
    def finished(self) -> bool:
        """The plan is carried out (restarts may still come)."""
        return self.step is None and not self.plan

    def due(self, now: float) -> float:
        """When to poll again at the latest: a deadline, a back-off's end, a real-time step's
        instant, or soon while a condition is awaited."""
        at = math.inf
        for t in self.tasks + self.restarts:
            if t.state is State.BACKOFF:
                at = min(at, t.until)
            elif t.state is not State.DONE:
                at = min(at, now + RECHECK, t.until)
        if self.step is None and self.plan:
            nxt = self._step_time(self.plan[0])
            at = min(at, now + RECHECK if nxt is None else nxt)
        return at

    # ------------------------------------------------------------ actions out
    def poll(self, now: float) -> list[Action]:
        """What to do now (each action carried out before the next poll)."""
        out: list[Action] = []
        if self.stopped:
            return out
        for t in self.restarts:
            self._advance(t, now, out)
        self.restarts = [t for t in self.restarts if t.state is not State.DONE]
        while True:
            if self.step is None:
                if not self.plan or not self._may_begin(self.plan[0], now):
                    break
                self.step = self.plan.popleft()
                if self._begin(self.step, now, out):
                    self._end_step(now)
                    if out and isinstance(out[-1], NetFault):
                        break  # the fault is installed before anything else is done
                    continue
            for t in self.tasks:
                self._advance(t, now, out)
            if any(t.state is not State.DONE for t in self.tasks):
                break
            self._end_step(now)
        return out

    def _step_time(self, step: DrillStep) -> float | None:
        """A real-time step's wall time (None before the start); lock-step steps wait for
        their round or their agents instead."""
        if self.core.sc.run.clock != "real-time":
            return None
        return None if self.core.epoch is None else self.core.epoch + step.t

    def _may_begin(self, step: DrillStep, now: float) -> bool:
        if self.core.sc.run.clock == "real-time":
            at = self._step_time(step)
            return at is not None and now >= at
        if step.what == "net":  # lock-step: a packet-level fault at its round
            return self.core.reached(int(round(step.t / self.core.sc.run.dt)))
        return True

    def _begin(self, step: DrillStep, now: float, out: list[Action]) -> bool:
        """Start ``step``; whether it is already complete."""
        core = self.core
        if step.net is not None:
            out.append(NetFault(step.t, *step.net))
            return True
        tr = step.transition
        assert tr is not None
        if tr.kind in ("netsplit", "netheal"):
            return True  # enacted by its "net" step; the schedule has it for membership
        agents = [int(a) + 1 for a in tr.agents]
        if step.what == "prespawn":
            if core.spawns:
                for a in agents:
                    inc = core.views[a].incarnation + 1
                    self.early.add(a)
                    out.append(Spawn(Incarnation(a, inc, start_at=tr.k * core.sc.run.dt,
                                                 epoch=core.epoch,
                                                 resume=tr.state == "preserved"), early=True))
            return True
        self.tasks = []
        self.signalled = set()
        for a in agents:
            act = enact(core, tr.kind, a, tr.k)
            if act is None:
                continue
            if act.rejoin:
                t = _Task(a, tr.kind, tr.k, tr.state == "preserved", State.AWAIT_EXIT, act=act)
                self._begin_rejoin(t, now, out)
            else:
                t = _Task(a, tr.kind, tr.k, False, State.AWAIT_PAUSE, act=act)
                if not self._ours(a):  # not ours (attached): it leaves by itself
                    t.state = State.DONE
                elif act.expect_exit:
                    role = core.role_of(a)
                    core.expect_exit(role)
                    out.append(ExpectExit(role))
                t.until = now + PAUSE_WAIT
            self.tasks.append(t)
        return False

    def _end_step(self, now: float) -> None:
        step, self.step = self.step, None
        assert step is not None
        tr = step.transition
        if step.what == "event" and tr is not None and tr.kind not in ("netsplit", "netheal"):
            self.core.enacted_event(step.t, tr, [int(a) + 1 for a in tr.agents], now)
        self.tasks = []
        if not self.plan:
            self.core.pending_events = False

    def _ours(self, a: int) -> bool:
        return self.core.role_of(a) in self.core.procs

    def _running(self, a: int) -> bool:
        p = self.core.procs.get(self.core.role_of(a))
        return p is not None and p.returncode is None

    def _begin_rejoin(self, t: _Task, now: float, out: list[Action]) -> None:
        core, a = self.core, t.agent
        role = Role.of_agent(a)
        if a in self.early:  # real time: started early, it joins at the instant itself
            self.early.discard(a)
            if self._running(a):
                core.expect_exit(role)
                out += [ExpectExit(role), Signal(role, signal.SIGKILL)]
            inc = core.views[a].incarnation + 1
            core.next_incarnation(a, inc)
            out.append(Adopt(a, inc))
            t.state = State.DONE
            return
        if self._running(a):  # a frozen (or paused) predecessor gives way
            core.expect_exit(role)
            out += [ExpectExit(role), Signal(role, signal.SIGKILL)]
            t.state, t.until = State.AWAIT_EXIT, now + EXIT_WAIT
        else:
            t.state, t.until = State.AWAIT_TOKEN, now + TOKEN_WAIT

    def _advance(self, t: _Task, now: float, out: list[Action]) -> None:
        """Move task ``t`` on as far as the core's books allow now."""
        core, a = self.core, t.agent
        if t.state is State.AWAIT_PAUSE:
            act = t.act
            assert act is not None
            if act.wait_paused and not (core.paused(a, t.k) or not self._running(a)) \
                    and now < t.until:
                return
            if act.command is not None:
                out.append(Send(act.command, a))
            role = core.role_of(a)
            if act.signal is not None and self._running(a) and role not in self.signalled:
                self.signalled.add(role)  # a host's block: its first agent's event takes it
                if role.kind is RoleKind.HOST:
                    assert core.blocks is not None and role.number is not None
                    b = core.blocks[role.number]
                    log.warning("%s of agent %d is a %s of %s: it takes the whole block "
                                "(agents %d-%d)", t.kind, a, t.kind, role.label, b[0], b[-1])
                out.append(Signal(role, act.signal))
            t.state = State.DONE
            return
        if t.state is State.BACKOFF:
            if now < t.until:
                return
            t.state, t.until = State.AWAIT_TOKEN, now + TOKEN_WAIT
        if t.state is State.AWAIT_EXIT:
            if self._running(a) and now < t.until:
                return
            t.state, t.until = State.AWAIT_TOKEN, now + TOKEN_WAIT
        if t.state is State.AWAIT_TOKEN:
            if self.knobs.await_token and not core.token_gone(a) and now < t.until:
                return
            t.state = State.SPAWN
        if t.state is State.SPAWN:
            t.state = State.DONE
            if t.restart is not None:
                inc = core.restarted(t.restart, now)
                out.append(Spawn(Incarnation(a, inc, epoch=core.epoch, resume=True)))
                return
            lock = core.sc.run.clock == "lock-step"
            inc = core.next_incarnation(a)
            if core.spawns:
                out.append(Spawn(Incarnation(a, inc, start_round=t.k if lock else None,
                                             epoch=core.epoch, resume=t.preserved)))

    def describe(self) -> list[str]:
        """What is awaited now, for a log line or a stalled drill's message."""
        return [f"agent {t.agent} {t.kind}: {t.state.value}" for t in self.tasks + self.restarts
                if t.state is not State.DONE]


__all__ = ["Action", "Adopt", "DrillStep", "Drills", "Enact", "ExpectExit", "Incarnation",
           "Knobs", "NetFault", "Send", "Signal", "Spawn", "State", "drill_plan", "enact"]
