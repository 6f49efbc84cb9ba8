"""One DAT agent as an asyncio OS process.

The agent owns z_i, its reference phi_i(t), its law and observer (from :mod:`dat_mesh.model.laws`,
the same step function the reference simulator uses), publishes its estimate x_i on
``est/<i>``, reads its neighbours' estimates and its control channel ``ctrl/<i>``, sends
telemetry to the supervisor and obeys its commands.

Clocks (chosen by the scenario):

- lock-step: round k is computed when the round-k estimates of every live neighbour (and the
  round-k control input, when an injector serves this agent) are in hand. Lost or late
  messages are covered by re-sending the current estimate when a round stalls; receivers keep
  the newest copy. The result equals the simulator's to round-off. The decisions are
  :class:`dat_mesh.engine.lockstep.LockstepCore`'s (no I/O), driven where the estimates
  arrive: a neighbour's estimate is decoded, fed to the core and the core polled on zenoh's
  delivery thread under one lock, so a round completes and the next estimate leaves without
  waking the event loop; the loop keeps the timers (re-sends, the stall timeout), liveliness,
  commands and status (:meth:`Agent.run_lockstep`). The simulated world drives the same core
  in virtual time.
- real-time: ticks at period h on the drift-free schedule epoch + k h; each tick uses the
  newest neighbour estimates younger than the age limit and integrates with the fixed step h,
  taking several steps when the loop was late. The decisions are
  :class:`dat_mesh.engine.realtime.RealtimeCore`'s (no I/O): :meth:`Agent.run_realtime` drives
  it with the monotonic clock, as the simulated world drives it on skewed virtual clocks.

Membership: the scenario's events apply at their rounds (lock-step, deterministic) and
liveliness tells which neighbours are really there (a neighbour whose token disappears is
dropped at once, and re-admitted when it comes back).
"""

from __future__ import annotations

import asyncio
import enum
import gc
import logging
import os
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import cast

import numpy as np

from dat_mesh.engine import lockstep as ls
from dat_mesh.engine import realtime as rtc
from dat_mesh.engine.commands import CommandGate
from dat_mesh.engine.journal import Journal
from dat_mesh.engine.lockstep import (  # noqa: F401  (the windows and re-sends, re-exported)
    CTRL_AHEAD,
    EST_AHEAD,
    RESEND_AFTER,
    RESEND_MAX,
    LockstepCore,
)
from dat_mesh.engine.realtime import (  # noqa: F401  (the real-time windows, re-exported)
    CTRL_VALID_MAX,
    EVENT_SLACK,
    RT_WINDOW_S,
    RealtimeCore,
)
from dat_mesh.engine.telemetry import AGENT_SAMPLE_EVERY, Sampler, telemetry_payload, telemetry_row
from dat_mesh.engine.tokens import TokenBook
from dat_mesh.errors import DatMeshError, RuntimeFailure, WireError
from dat_mesh.model import laws
from dat_mesh.net.transport import Token, Transport
from dat_mesh.procs.driving import RT_GC_THRESHOLD, LockstepDriving, sleep_until
from dat_mesh.procs.lateness import Lateness
from dat_mesh.procs.segments import SegmentSink, process_sink, pumping
from dat_mesh.protocol import identity as ident
from dat_mesh.protocol import wire
from dat_mesh.protocol.auth import INSECURE, Keyring
from dat_mesh.protocol.channels import RunChannels
from dat_mesh.protocol.keyexpr import RunKeys
from dat_mesh.spec.injection import injectable
from dat_mesh.spec.injection import resolve as resolve_injections
from dat_mesh.spec.membership import initial_z, rejoin_z
from dat_mesh.spec.scenario import Scenario

log = logging.getLogger("dat_mesh.agent")

#: lock-step re-sends (RESEND_AFTER doubling to RESEND_MAX, longer when rounds are: ResendTimer)
#: and windows (EST_AHEAD, CTRL_AHEAD): see dat_mesh.engine.lockstep, where the decisions are made.
#: Every round's row goes into the journal; the supervisor's progress, the live view and the
#: injector's pacing get one sampled row on ``tel/<i>`` (dat_mesh.engine.telemetry).
#: real-time windows (RT_WINDOW_S, CTRL_VALID_MAX, EVENT_SLACK): see dat_mesh.engine.realtime;
#: which commands are obeyed (sequence, start skew, schedule): dat_mesh.engine.commands.

class AgentStatus(enum.Enum):
    STARTING = "starting"
    READY = "ready"
    RUNNING = "running"
    DONE = "done"
    STOPPED = "stopped"
    FAILED = "failed"


@dataclass
class AgentConfig:
    agent: int  # 1-based
    run: str
    scenario: Scenario | None  # None: read it from the run metadata
    incarnation: int = 0
    start_round: int | None = None  # rejoin: begin here without waiting for "start"
    epoch: float | None = None  # real-time: the run's start epoch (time.time())
    checkpoint_dir: Path | None = None
    resume: bool = False  # rejoin with the checkpointed state ("preserved")
    finish_timeout: float = 30.0  # after the horizon, wait this long for "stop"
    start_at: float | None = None  # real-time rejoin: join at this run time [s], set up before
    keyring: Keyring = field(default_factory=lambda: INSECURE)  # this identity's message keys
    #: where the journal's segment goes (the run's segments/ folder); None: streamed to the
    #: supervisor on seg/<identity> (a process started by hand on another host)
    segments: Path | None = None


class Agent(LockstepDriving):
    """The agent's state machine; :meth:`run` drives it until the horizon or a stop."""

    def __init__(self, cfg: AgentConfig, transport: Transport):
        assert cfg.scenario is not None
        sc = cfg.scenario
        self.cfg = cfg
        self.sc = sc
        self.tr = transport
        self.keys = RunKeys(cfg.run)
        self.i = cfg.agent - 1
        if not 0 <= self.i < sc.network.agents:
            raise DatMeshError(f"--id {cfg.agent}: the scenario has agents 1..{sc.network.agents}")
        self.p = sc.signals.dim
        self.h = sc.run.dt
        self.K = sc.n_rounds
        self.params = sc.law_params()
        self.topo = sc.topology()
        self.all_nbrs = self.topo.neighbours(self.i)  # 0-based, ascending
        self.est_keys = {self.keys.est(j + 1): j + 1 for j in self.all_nbrs}
        self.targeted = any(self.i in inj.targets for inj in resolve_injections(sc))
        self.injectable = cfg.agent in injectable(sc)  # may a control value be applied here
        self.auth = cfg.keyring
        #: lock-step agents apply the membership schedule themselves: they take no
        #: membership command; real-time ones take those the schedule has near now
        self.commands = CommandGate(
            frozenset(rtc.MEMBERSHIP_COMMANDS) if sc.run.clock == "real-time" else frozenset(),
            who=f"a {sc.run.clock} agent")
        self.stall_timeout = sc.run.stall_timeout
        self.control_limit = sc.run.control_limit
        self.status = AgentStatus.STARTING
        self.drops = wire.DropCounter(f"agent {cfg.agent}")
        self.guard = wire.SequenceGuard()
        self.msgs = {"est_out": 0, "est_in": 0, "ctrl_in": 0, "tel_out": 0, "resent": 0}
        self.seq = 0  # status messages
        self.est_seq = 0  # estimates: a gap in the recording means a lost estimate
        self.tel_seq = 0
        self.k = max(0, cfg.start_round or 0)
        self.state = self._initial_state()
        # neighbour id (0-based) -> {round: x}; lock-step keeps at most a couple of rounds
        self.est: dict[int, dict[int, np.ndarray]] = {j: {} for j in self.all_nbrs}
        self.ctrl: dict[int, np.ndarray] = {}  # lock-step: round -> d
        self.alive: set[int] = set()  # 0-based agents whose token is up
        self.tokens = TokenBook()  # every token seen, by agent, and those declared stale
        self.token: Token | None = None
        self.injector_alive = False
        self.started = asyncio.Event()
        self.stop_requested = asyncio.Event()
        # the record of what this incarnation sent, took and refused (its segment)
        self.journal = Journal(cfg.run, ident.agent(cfg.agent), cfg.incarnation)
        #: one row on tel/<i> per AGENT_SAMPLE_EVERY of the monotonic clock; the newest held
        self.sampler: Sampler[tuple] = Sampler(AGENT_SAMPLE_EVERY)
        self.sink: SegmentSink | None = None  # where the journal goes, while the process runs
        self.lateness = Lateness()
        self.detail = ""
        # what the supervisor's decisions read, typed (``detail`` is for people)
        self.halt: tuple[wire.HaltCause, int] | None = None  # why and at which round it stopped
        self.equivocators: set[int] = set()  # neighbours (1-based) caught equivocating
        self.last_pub: tuple[int, np.ndarray] | None = None
        # lock-step fast path: the core is driven on the delivery threads and the loop under
        # this lock; everything the core, the counters and the publishers touch is behind it.
        # Not re-entrant on purpose: nothing under it takes it again. A delivery thread never
        # waits for it: it leaves its decoded message in the inbox, and whoever holds the lock
        # takes the inbox in before letting go (_combine)
        self._lock = threading.Lock()
        self._inbox: deque[tuple] = deque()
        self._init_driving()  # the lock-step drive loop's state (procs/driving.py)
        # lock-step: the core holds the schedule, membership, windows and guard; real-time:
        # the supervisor enacts the events physically, liveliness tells who is there and the
        # real-time core keeps the newest estimates, the guard and the ticks
        self.core: LockstepCore | None = None
        self.rt: RealtimeCore | None = None
        if sc.run.clock == "lock-step":
            self.core = LockstepCore(sc, cfg.agent, cfg.incarnation, self.state, self.k,
                                     drops=self.drops, guard=self.guard)
            # one set of books: what the handlers, the status and the tests read is the core's
            self.core.msgs = self.msgs
            self.est, self.ctrl, self.alive = self.core.est, self.core.ctrl, self.core.alive
        else:
            self.rt = RealtimeCore(sc, cfg.agent, cfg.incarnation, self.state, self.k,
                                   drops=self.drops, guard=self.guard,
                                   checkpoints=cfg.checkpoint_dir is not None)
            self.rt.msgs = self.msgs
            self.alive, self.equivocators = self.rt.alive, self.rt.equivocators
            self.latest = self.rt.latest  # j -> (arrived, x, k), on the monotonic clock
            self.rt_window = self.rt.rt_window

    def __repr__(self) -> str:
        return (f"<Agent {self.cfg.agent} {self.status.value} k={self.k}/{self.K} "
                f"inc={self.cfg.incarnation} drops={self.drops.total}>")

    # ---------------------------------------------------------------- state
    def _initial_state(self) -> laws.LawState:
        cfg = self.cfg
        if cfg.resume and cfg.checkpoint_dir is not None:
            ck = load_checkpoint(cfg.checkpoint_dir, cfg.agent)
            if ck is not None:
                return ck
            log.warning("agent %d: no checkpoint to resume from; starting fresh", cfg.agent)
        if cfg.incarnation == 0:
            z0 = initial_z(self.sc)[self.i:self.i + 1]
        else:
            z0 = rejoin_z(self.sc, self.i, cfg.incarnation)[None]
        return laws.initial_state(self.params, z0)

    # real-time: what the handlers and the tests read is the core's
    @property
    def partitioned(self) -> bool:
        """Links cut (a partition drill): no estimates in or out."""
        return self.rt is not None and self.rt.partitioned

    @property
    def leave_requested(self) -> bool:
        return self.rt is not None and self.rt.leave_requested

    @property
    def ctrl_latest(self) -> tuple[float, float, int, np.ndarray] | None:
        """Real-time: the newest window of control values (arrived, valid for, k0, d)."""
        return None if self.rt is None else self.rt.ctrl_latest

    # ---------------------------------------------------------------- messages
    def on_estimate(self, key: str, payload: bytes, kind: str) -> None:
        if kind != "put" or self.partitioned:
            return
        try:
            j1 = self.est_keys.get(key)  # the subscribed keys; anything else is parsed
            if j1 is None:
                j1 = self.keys.agent_of(key)
            msg = wire.decode_estimate(self.auth.open(key, payload), key_agent=j1, dim=self.p)
        except WireError as e:
            with self._locked():
                self._drop_error(e, key, payload)
            return
        if self.core is not None:  # lock-step: the core's windows, guard and equivocation
            with self._locked():
                self._take_estimate(msg, key, payload)
            return
        # real-time: the core's window by our own tick, guard, equivocation, age by arrival
        assert self.rt is not None
        n = self.drops.n
        accepted = self.rt.on_estimate(msg, time.monotonic(), key)
        self._journal_take(key, payload, n)
        if accepted:
            self._wake()

    # lock-step fast path: the delivery thread's handler (decode and check first, unlocked)
    def on_estimate_direct(self, key: str, payload: bytes, kind: str) -> None:
        """A neighbour's estimate on zenoh's delivery thread: the same checks in the same
        order as :meth:`on_estimate` (the tag before decoding), then into the core."""
        if kind != "put" or self.partitioned:
            return
        try:
            j1 = self.est_keys.get(key)
            if j1 is None:
                j1 = self.keys.agent_of(key)
            msg = wire.decode_estimate(self.auth.open(key, payload), key_agent=j1, dim=self.p)
        except WireError as e:
            self._inbox.append((self._drop_error, e, key, payload))
        else:
            self._inbox.append((self._take_estimate, msg, key, payload))
        self._combine()

    def _drop_error(self, e: WireError, key: str, payload: bytes) -> None:
        self.drops.drop_error(e, key)
        self.journal.dropped(key, e.reason, payload, time.time_ns())

    def _journal_take(self, key: str, payload: bytes, drops_before: int) -> None:
        """Into the journal: taken, or refused for the reason just counted."""
        if self.drops.n > drops_before:
            self.journal.dropped(key, self.drops.last, payload, time.time_ns())
        else:
            self.journal.took(key, payload, time.time_ns())

    def _take_estimate(self, msg: wire.Estimate, key: str, payload: bytes) -> None:
        assert self.core is not None
        seen = self.drops.count("equivocation")
        n = self.drops.n
        accepted = self.core.on_estimate(msg, key)
        self._journal_take(key, payload, n)
        if self.drops.count("equivocation") > seen:  # the sender (authenticated) is named
            self.equivocators.add(msg.sender)
        if accepted or self.core.owed:
            self._progress()

    def _take_control(self, msg: wire.Control, key: str, payload: bytes) -> None:
        assert self.core is not None
        n = self.drops.n
        if not self.injectable:
            self.drops.drop("not_target", f"agent {self.cfg.agent} is no injection target", key)
        elif not self._within_bound(msg, key):
            pass
        elif self.core.on_controls(msg.k, msg.values(self.p), key):
            self._progress()
        self._journal_take(key, payload, n)

    def _within_bound(self, msg: wire.Control, key: str) -> bool:
        """Control values are finite (the decoder checked) and within the scenario's bound
        (``run.control_limit``): beyond it a value is refused (``bound``), never applied."""
        worst = max(map(abs, msg.d), default=0.0)
        if worst > self.control_limit:
            self.drops.drop("bound", f"|d| = {worst:.3g} beyond the control limit "
                            f"{self.control_limit:g}", key)
            return False
        return True

    def on_control(self, key: str, payload: bytes, kind: str) -> None:
        if kind != "put":
            return
        try:
            msg = wire.decode_control(self.auth.open(key, payload), key_agent=self.cfg.agent,
                                      dim=self.p)
        except WireError as e:
            with self._locked():
                self._drop_error(e, key, payload)
            return
        if self.core is not None:  # lock-step: a round still to come, within the window
            with self._locked():
                self._take_control(msg, key, payload)
            return
        n = self.drops.n
        if not self.injectable:
            self.drops.drop("not_target", f"agent {self.cfg.agent} is no injection target", key)
        elif self._within_bound(msg, key):
            # real-time: the window by our tick, the guard, validity from arrival
            assert self.rt is not None
            if self.rt.on_control(msg, time.monotonic(), key):
                self._wake()
        self._journal_take(key, payload, n)

    def on_command(self, key: str, payload: bytes, kind: str) -> None:
        with self._locked():  # the drop counters are shared with the delivery threads
            self._on_command(key, payload, kind)
        self._wake()

    def _on_command(self, key: str, payload: bytes, kind: str) -> None:
        if kind != "put":
            return
        try:
            msg = wire.decode_command(self.auth.open(key, payload))
        except WireError as e:
            self._drop_error(e, key, payload)
            return
        now = time.time()
        no = self.commands.admit(msg.cmd, msg.seq, msg.args.get("epoch"), now, self._scheduled(now))
        if no is not None:
            self.drops.drop(no.reason, no.why, key)
            self.journal.dropped(key, no.reason, payload, time.time_ns())
            return
        self.journal.took(key, payload, time.time_ns())
        if msg.cmd == "start":
            if self.cfg.epoch is None:
                self.cfg.epoch = wire.start_epoch(msg)
            self.started.set()
        elif msg.cmd == "stop":
            if self.k < self.K and self.status is AgentStatus.RUNNING:
                self.detail = f"stopped by command at round {self.k} of {self.K}"
                self.halt = ("command", self.k)
                self.journal.event("halt", time.time_ns(), cause="command", k=self.k, seq=msg.seq)
            self.stop_requested.set()
            self.started.set()
        elif msg.cmd == "gone":  # tokens that outlived their process: as if withdrawn
            a, keys = msg.args.get("agent"), msg.args.get("keys")
            if isinstance(a, int) and isinstance(keys, list):
                changed = self.tokens.declare_stale(a, [k for k in keys if isinstance(k, str)])
                if changed is not None:
                    self._token_changed(a - 1, changed)
                    self._progress()
        elif self.rt is not None:  # leave / partition / heal (admitted by the core)
            for act in self.rt.on_command(msg.cmd):
                if isinstance(act, rtc.Token):
                    self._set_token(act.up)

    def _set_token(self, up: bool) -> None:
        if up and self.token is None:
            self.token = self.tr.declare_token(self.keys.alive_agent(self.cfg.agent,
                                                                     self.tr.session_id()))
        elif not up and self.token is not None:
            self.token.close()
            self.token = None
        else:
            return
        self.journal.event("token", time.time_ns(), up=up, session=self.tr.session_id(),
                           k=self.k)

    def _scheduled(self, now: float) -> Callable[[str], str | None] | None:
        """Real-time: a membership command is obeyed only near an event of that kind for
        this agent (the core's schedule); lock-step agents take none (the gate's ``takes``)."""
        if self.rt is None:
            return None
        rt, t_run = self.rt, now - self.cfg.epoch if self.cfg.epoch is not None else None
        return lambda cmd: rt.refuse_command(cmd, t_run)

    def on_liveliness(self, key: str, alive: bool) -> None:
        with self._locked():  # the core's membership books are shared with the delivery threads
            self._on_liveliness(key, alive)
            self._progress()  # a vanished neighbour may complete the round

    def _on_liveliness(self, key: str, alive: bool) -> None:
        parts = self.keys.parse(key)
        if parts is None:
            return
        if parts.kind == "alive" and parts.agent is not None:
            changed = self.tokens.on_token(parts.agent, key, alive)
            if changed is not None:
                self._token_changed(parts.agent - 1, changed)
        elif key == self.keys.alive_injector():
            self.injector_alive = alive
            if self.core is not None:
                self.core.on_injector_token(alive, time.monotonic())

    def _token_changed(self, j: int, alive: bool) -> None:
        """Agent j (0-based) is there or gone (its tokens, less those declared stale)."""
        if self.core is not None:  # lock-step: the core keeps alive, dead and the guard
            self.core.on_token(j, alive, time.monotonic())
            self.detail = self.core.detail or self.detail
        elif self.rt is not None:  # real-time: a vanished neighbour is dropped at once
            self.rt.on_token(j, alive)

    # ---------------------------------------------------------------- publishing
    def publish_estimate(self, k: int, x: np.ndarray, xdot: np.ndarray | None = None) -> None:
        with self._locked():
            self._publish_estimate(k, x, xdot)

    def _publish_estimate(self, k: int, x: np.ndarray, xdot: np.ndarray | None = None) -> None:
        if self.partitioned:
            return
        self.est_seq += 1
        key = self.keys.est(self.cfg.agent)
        sealed = self.auth.seal(key, wire.encode_estimate(
            self.cfg.agent, k, k * self.h, self.est_seq, x.tolist(), self.cfg.incarnation,
            None if xdot is None else xdot.tolist()))
        self.tr.put(key, sealed)
        self.journal.sent(key, sealed, time.time_ns())
        self.msgs["est_out"] += 1

    def telemetry(self, k: int, x, z, phi, u, d, est, xhat, nbrs) -> None:
        """Round k's row: into the journal (every round), and sampled on ``tel/<i>``."""
        t = time.time_ns()
        ids = [j + 1 for j in nbrs]
        self.journal.row(t, k, x, z, phi, u, d, est, xhat, ids)
        due = self.sampler.offer(time.monotonic(), (k, x, z, phi, u, d, est, xhat, ids))
        if due is not None:
            self._publish_sample(self._row(*due))

    def _row(self, k, x, z, phi, u, d, est, xhat, ids: list[int]) -> dict:
        return telemetry_row(self.params.kind, self.h, k, x, z, phi, u, d, est, xhat, ids)

    def flush_telemetry(self) -> None:
        """The newest row on ``tel/<i>`` now (before a stop, a status, a wait)."""
        with self._locked():
            self._flush_sample()

    def _flush_sample(self) -> None:
        pending = self.sampler.flush()
        if pending is not None:
            self._publish_sample(self._row(*pending))

    def _publish_sample(self, row: dict) -> None:
        self.tel_seq += 1
        payload = telemetry_payload(self.cfg.agent, self.tel_seq, self.cfg.incarnation, row)
        key = self.keys.tel(self.cfg.agent)
        sealed = self.auth.seal(key, payload)
        self.tr.put(key, sealed)
        self.journal.sent(key, sealed, time.time_ns())
        self.msgs["tel_out"] += 1

    def publish_status(self, ctrl_wait: int | None = None) -> None:
        with self._locked():
            self._publish_status(ctrl_wait)

    def _publish_status(self, ctrl_wait: int | None = None) -> None:
        self.seq += 1
        msgs = dict(self.msgs)
        st = wire.Status.model_construct(
            v=wire.VERSION, sender=self.cfg.agent, seq=self.seq, t=self.k * self.h,
            inc=self.cfg.incarnation, state=_wire_state(self.status), rounds=self.k,
            drops=self.drops.as_dict(), msgs=msgs, lateness=self.lateness.stats(),
            detail=self.detail[:2000], halt=None if self.halt is None else self.halt[0],
            halt_round=None if self.halt is None else self.halt[1],
            equivocators=sorted(self.equivocators)[:wire.MAX_SUSPECTS], ctrl_wait=ctrl_wait)
        key = self.keys.status(self.cfg.agent)
        sealed = self.auth.seal(key, wire.encode(st))
        self.tr.put(key, sealed)
        self.journal.sent(key, sealed, time.time_ns())

    # ---------------------------------------------------------------- clocks
    async def run_lockstep(self) -> None:
        """Drive the lock-step core. Rounds complete on the delivery threads (:meth:`_drive`,
        called as the estimates and control values arrive); this loop polls the core at its
        deadline (re-sends, the stall timeout), after a token change, and when a delivery
        thread moved the deadline earlier or reached the end of the run."""
        core = self.core
        assert core is not None
        end = await self._drive_lockstep(core)
        if end is not None:
            await self._lockstep_end(cast("ls.Action", end))

    def _drive(self) -> None:
        """Poll the core and carry out its actions, on whichever thread holds the lock (a
        delivery thread as a message arrives, or the loop at a timer). An action that ends
        the lock-step loop is left for the loop (:meth:`_lockstep_end`)."""
        core = self.core
        assert core is not None
        for act in core.poll(time.monotonic()):
            if isinstance(act, ls.Publish):
                self._publish_estimate(act.k, act.x)
            elif isinstance(act, ls.StepDone):
                self.k, self.state = act.k + 1, core.state
                self.telemetry(act.k, act.x, act.z, act.phi, act.u, act.d, act.est, act.xhat,
                               act.nbrs)
                if self.k % 1000 == 0:
                    self._publish_status()
            elif isinstance(act, ls.CtrlWait):
                self._flush_sample()
                self._publish_status(ctrl_wait=act.k)  # ask the injector again
            else:  # Stalled, Failed, Exit, Done
                self._end = act
                self._driving = False
                break
        self.k, self.state, self.last_pub = core.k, core.state, core.last_pub
        self._rearm(core)

    async def _lockstep_end(self, act: ls.Action) -> None:
        """The end of the lock-step loop: a stall or failure raises, a scheduled exit is
        carried out, the horizon returns."""
        core = self.core
        assert core is not None
        if isinstance(act, ls.Stalled | ls.Failed):
            self.detail = act.detail
            raise RuntimeFailure(act.detail if isinstance(act, ls.Failed)
                                 else f"agent {self.cfg.agent}: {act.detail}")
        if isinstance(act, ls.Exit):
            with self._locked():
                self.k, self.state, self.last_pub = act.k, core.state, core.last_pub
            await self._scheduled_exit(act.k, list(act.kinds))
        elif isinstance(act, ls.Done):
            with self._locked():
                self.k, self.last_pub = act.k, core.last_pub

    async def run_realtime(self) -> None:
        """Drive the real-time core on the monotonic clock (the epoch is wall time: it is
        placed on the monotonic clock once, so the ticks do not follow a wall-clock step)."""
        core = self.rt
        assert core is not None and self.cfg.epoch is not None
        if self.cfg.start_round is not None and self.cfg.start_round < 0:
            core.start_round = None  # a rejoin: the tick due when it starts
        core.start(self.cfg.epoch - time.time() + time.monotonic())
        # the setup's objects never become garbage: out of the collector's sight, so that a
        # collection on the hot path looks at the few objects of the ticks only
        gc.collect()
        gc.freeze()
        gc.set_threshold(RT_GC_THRESHOLD, *gc.get_threshold()[1:])
        while not self.stop_requested.is_set():
            for act in core.poll(time.monotonic()):
                if await self._realtime_action(act):
                    return
            self.k, self.state = core.k, core.state
            if core.waiting:  # its neighbours' samples of the tick: woken by their arrival
                await self._sleep_until_woken(max(0.0, core.deadline - time.monotonic()))
            else:
                await sleep_until(core.deadline)

    async def _realtime_action(self, act: rtc.Action) -> bool:
        """Carry out one action of the real-time core; True when the loop is over."""
        core = self.rt
        assert core is not None
        if isinstance(act, ls.StepDone):
            self.k, self.state = act.k + 1, core.state
            self.telemetry(act.k, act.x, act.z, act.phi, act.u, act.d, act.est, act.xhat,
                           list(act.nbrs))
            self.lateness.add(time.monotonic() - core.due_at(act.k))
        elif isinstance(act, rtc.Ticked):
            self.lateness.catchup_steps += act.catchup
            if act.k % 1000 < act.steps:
                self.publish_status()
        elif isinstance(act, rtc.Publish):
            self.publish_estimate(act.k, act.x, act.xdot)
        elif isinstance(act, rtc.Checkpoint):
            assert self.cfg.checkpoint_dir is not None
            save_checkpoint(self.cfg.checkpoint_dir, self.cfg.agent, act.state, act.k)
        elif isinstance(act, rtc.Token):
            self._set_token(act.up)
        elif isinstance(act, ls.Failed):
            self.detail = act.detail
            raise RuntimeFailure(act.detail)
        elif isinstance(act, rtc.Exit):
            self.k, self.state = act.k, core.state
            await self._scheduled_exit(act.k, list(act.kinds))
            return True
        elif isinstance(act, rtc.Done):
            self.k = act.k
            return True
        return False

    async def _scheduled_exit(self, k: int, kinds: list[str]) -> None:
        """Leave at the scheduled round: checkpoint, say so, and exit (or wait to be killed).

        In lock-step the core has first waited until every live neighbour published round k:
        then none of them still needs this agent's round k-1 estimate, and the leave takes
        effect exactly at round k for everyone, as in the simulator.
        """
        if self.cfg.checkpoint_dir is not None:
            save_checkpoint(self.cfg.checkpoint_dir, self.cfg.agent, self.state, k)
        self.flush_telemetry()
        self.detail = f"{kinds[0]} at round {k}"
        self.halt = (cast("wire.HaltCause", kinds[0]), k)
        self.journal.event("halt", time.time_ns(), cause=kinds[0], k=k)
        self.status = AgentStatus.STOPPED
        if self.sink is not None:  # on disk before the status that lets the supervisor signal
            self.sink.flush()
        self.publish_status()
        if "leave" not in kinds:
            # crash / freeze drills: the supervisor delivers SIGKILL / SIGSTOP to this process
            await self.stop_requested.wait()

    # ---------------------------------------------------------------- lifecycle
    def _sink(self) -> SegmentSink:
        """The journal's way out: the run's segments folder, or the supervisor over zenoh."""
        return process_sink(self.journal, self.cfg.segments, self.tr,
                            self.keys.seg(self.journal.identity), self.auth.seal, self._locked)

    async def run(self) -> int:
        self.journal.event("begin", time.time_ns(), session=self.tr.session_id(), pid=os.getpid(),
                           k=self.k, inc=self.cfg.incarnation)
        self.sink = self._sink()
        with pumping(self.sink):
            try:
                return await self._run()
            finally:
                with self._locked():
                    self.journal.event("end", time.time_ns(), k=self.k, state=self.status.value,
                                       drops=self.drops.as_dict(), msgs=dict(self.msgs),
                                       lateness=self.lateness.stats(), detail=self.detail[:2000])

    async def _run(self) -> int:
        tr, keys, a = self.tr, self.keys, self.cfg.agent
        tr.declare_publisher(keys.tel(a), block=True)
        tr.declare_publisher(keys.status(a), block=True)
        # BLOCK: no estimate is dropped locally (the recording must show none lost)
        tr.declare_publisher(keys.est(a), block=True)
        # who checks what we send (the run's table): neighbours our estimates, the supervisor
        # everything, the injector our progress when it serves us (it paces by it)
        self.auth.declare_puts(RunChannels.of_scenario(self.sc))
        # lock-step: a neighbour's estimate drives the core on its delivery thread. Control
        # values stay on the loop: they come in bursts of a window (16 messages at once) and
        # well ahead of their rounds, and zenoh stops reading a link whose delivery thread
        # falls behind (a callback held up for 3 s here lost 97 % of a burst and the
        # sender's token); an estimate is one message per neighbour per round
        for j in self.all_nbrs:
            if self.core is not None:
                tr.subscribe_direct(keys.est(j + 1), self.on_estimate_direct)
            else:
                tr.subscribe(keys.est(j + 1), self.on_estimate)
        tr.subscribe(keys.ctrl(a), self.on_control)
        tr.subscribe(keys.cmd(a), self.on_command)
        tr.subscribe(keys.cmd_all(), self.on_command)
        tr.watch_liveliness(keys.alive_all(), self.on_liveliness)
        if self.cfg.start_at is not None:
            await self._join_at(self.cfg.start_at)
        self._set_token(True)
        self.status = AgentStatus.READY
        self.publish_status()
        try:
            if self.cfg.start_round is None:
                while not self.started.is_set():
                    try:
                        await asyncio.wait_for(self.started.wait(), 0.5)
                    except TimeoutError:
                        self.publish_status()  # the supervisor may have missed the first one
            if self.stop_requested.is_set():
                self.status = AgentStatus.STOPPED
                return 0
            if self.cfg.epoch is None:
                self.cfg.epoch = time.time()
            self.journal.event("start", time.time_ns(), epoch=self.cfg.epoch, k=self.k)
            self.status = AgentStatus.RUNNING
            self.publish_status()
            if self.sc.run.clock == "lock-step":
                await self._wait_for_peers()
                await self.run_lockstep()
            else:
                await self.run_realtime()
            self.flush_telemetry()
            if self.status is AgentStatus.STOPPED:
                return 0
            self.status = AgentStatus.DONE if self.k >= self.K else AgentStatus.STOPPED
            self.publish_status()
            if self.status is AgentStatus.DONE:
                await self._serve_until_stop()
            self.status = AgentStatus.STOPPED
            return 0
        except RuntimeFailure as e:
            self.status = AgentStatus.FAILED
            self.detail = str(e)
            self.journal.event("failed", time.time_ns(), k=self.k, detail=str(e)[:2000])
            log.error("%s", e)
            return 1
        finally:
            self.flush_telemetry()
            self.publish_status()

    async def _join_at(self, t_join: float) -> None:
        """Pre-spawned rejoin: everything is set up; wait for the instant, and for the
        predecessor's token to be gone, before declaring ours and starting at that tick."""
        assert self.cfg.epoch is not None
        delay = self.cfg.epoch + t_join - time.time()
        if delay > 0:
            try:
                await asyncio.wait_for(self.stop_requested.wait(), delay)
            except TimeoutError:
                pass
        deadline = time.monotonic() + 3.0
        while self.i in self.alive and time.monotonic() < deadline:
            await self._sleep_until_woken(0.01)
        self.cfg.start_round = -1  # the tick due now

    async def _serve_until_stop(self) -> None:
        """After the horizon, keep the last estimate available for slower neighbours."""
        deadline = time.monotonic() + self.cfg.finish_timeout
        while not self.stop_requested.is_set() and time.monotonic() < deadline:
            try:
                await asyncio.wait_for(self.stop_requested.wait(), 0.1)
            except TimeoutError:
                if self.last_pub is not None and self.sc.run.clock == "lock-step":
                    self.publish_estimate(*self.last_pub)
                self.publish_status()

    async def _wait_for_peers(self, timeout: float = 15.0) -> None:
        """Lock-step must start with the same neighbours (and injector) as the simulator."""
        deadline = time.monotonic() + timeout
        while True:
            assert self.core is not None
            with self._locked():
                missing, need_inj = self.core.missing_peers()
            if not missing and not need_inj:
                return
            if time.monotonic() > deadline:
                what = f"neighbours {missing}" if missing else ""
                if need_inj:
                    what += (" and " if what else "") + "the injector"
                raise RuntimeFailure(f"agent {self.cfg.agent}: {what} not live after {timeout:g} s")
            await self._sleep_until_woken(0.1)


_WIRE_STATE: dict[AgentStatus, wire.AgentState] = {
    AgentStatus.STARTING: "starting", AgentStatus.READY: "starting", AgentStatus.RUNNING: "running",
    AgentStatus.DONE: "stopped", AgentStatus.STOPPED: "stopped", AgentStatus.FAILED: "failed"}


def _wire_state(s: AgentStatus) -> wire.AgentState:
    return _WIRE_STATE[s]


# -------------------------------------------------------------------- checkpoints
def _ck_path(d: Path, agent: int) -> Path:
    return d / f"{ident.agent(agent)}.npz"


def save_checkpoint(d: Path, agent: int, st: laws.LawState, k: int) -> None:
    d.mkdir(parents=True, exist_ok=True)
    arrays = {name: a for name, a in zip(("z", "w", "zhat", "deltahat"), st.arrays(), strict=True)
              if a is not None}
    tmp = d / f".agent-{agent}.tmp.npz"
    # numpy's stub matches **arrays against savez's allow_pickle: bool
    np.savez(tmp, k=np.array(k), **arrays)  # type: ignore[arg-type]
    os.replace(tmp, _ck_path(d, agent))


def load_checkpoint(d: Path, agent: int) -> laws.LawState | None:
    p = _ck_path(d, agent)
    if not p.exists():
        return None
    with np.load(p) as f:
        get = {n: (f[n].copy() if n in f.files else None) for n in ("z", "w", "zhat", "deltahat")}
    z = get["z"]
    if z is None:
        raise RuntimeFailure(f"checkpoint {p} has no z")
    return laws.LawState(z, get["w"], get["zhat"], get["deltahat"])


# -------------------------------------------------------------------- process entry
async def scenario_from_meta(tr: Transport, run: str, timeout: float,
                             keyring: Keyring = INSECURE) -> Scenario:
    """The scenario of a run as its supervisor publishes it on ``meta/run`` (with the
    supervisor's overrides), for an agent started without a scenario file."""
    import json

    from dat_mesh.net.meta import read_meta
    from dat_mesh.spec.scenario import loads_scenario, with_overrides

    meta = await read_meta(tr, run, timeout, keyring)
    sc = loads_scenario(meta.scenario, source=f"dat/{run}/meta/run")
    ov = meta.info.get("overrides")
    overrides = json.loads(ov) if isinstance(ov, str) and ov else {}
    return with_overrides(sc, **overrides) if overrides else sc


async def amain(cfg: AgentConfig, make_transport, meta_timeout: float = 60.0) -> int:
    from dat_mesh.procs.child import serve

    async def build(tr: Transport) -> Agent:
        if cfg.scenario is None:
            cfg.scenario = await scenario_from_meta(tr, cfg.run, meta_timeout, cfg.keyring)
        return Agent(cfg, tr)

    return await serve(make_transport, build, "stop_requested")
