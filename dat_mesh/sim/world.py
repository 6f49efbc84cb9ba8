"""A simulated world: the cores of a run, in one process, in virtual time.

Lock-step (:class:`World`, below) and real-time (:class:`RealtimeWorld`, at the end: the
real-time cores on per-process skewed clocks with tick jitter) share the network model and
the rogue.

Deterministic for a seed (one :class:`random.Random`, one heap of timed events, ties broken
by insertion order). N :class:`~dat_mesh.engine.lockstep.LockstepCore` agents and the
injector's :class:`~dat_mesh.engine.pacing.PacingCore` exchange *encoded* messages
(:func:`dat_mesh.protocol.wire.encode_estimate` and the real decoders, so the validation path is the
one processes run) through a network model: per-link latency (a fixed base plus an
exponential jitter), loss, duplication, reordering, delay spikes and partitions with heals.
Liveliness tokens appear and vanish with a delay; a crashed agent's state is lost (its
checkpoint at the pause is what a preserved rejoin resumes from), a frozen one stops and its
token lasts until the lease runs out. A rogue node taps the estimates on the network and
sends hostile ones: garbage, malformed, exact replays, far-future rounds, absurd sequence
numbers and incarnation jumps.

The scenario's membership events are enacted by the supervisor's own engines, as in a
networked run: a :class:`~dat_mesh.engine.supervisor.SupervisorCore` follows the agents'
sampled telemetry, their statuses, their tokens (one per session, as the router shows them)
and their processes' exits, and :class:`~dat_mesh.engine.drills.Drills` decides: an agent
pauses at its round by itself and says so; the drills SIGKILL or SIGSTOP it, and a rejoin
starts a new incarnation (incarnation + 1, at the rejoin round, fresh
(:func:`dat_mesh.spec.membership.rejoin_z`) or from the checkpoint at the pause) once the
predecessor's exit and then its token's withdrawal are seen. A killed process's token
outlives it by ``Net.kill_delay`` (the router's notice of the closed connection), by the
lease when a partition cuts it off. So fault campaigns judge the supervisor's rules too.

What is modelled more simply than the processes: telemetry and status reach the injector as
typed values (with the link's latency and loss) and the supervisor as encoded samples over a
lossless link; no message authentication (the rogue has no keys and forges no values: what
it sends is what the decoder, the windows and the sequence guard must stop). The real-time
world (:class:`RealtimeWorld`) drives the same core and drills on the supervisor's clock.
"""

from __future__ import annotations

import bisect
import heapq
import math
import random
import signal
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np

from dat_mesh.engine import drills as dr
from dat_mesh.engine import realtime as rtc
from dat_mesh.engine.commands import CommandGate
from dat_mesh.engine.lockstep import (
    EST_AHEAD,
    CtrlWait,
    Done,
    Exit,
    Failed,
    Knobs,
    LockstepCore,
    Memo,
    Phase,
    Publish,
    Stalled,
    StepDone,
)
from dat_mesh.engine.pacing import PacingCore, Send, next_period, rt_period, rt_span
from dat_mesh.engine.realtime import RealtimeCore
from dat_mesh.engine.supervisor import Role, SupervisorCore
from dat_mesh.engine.telemetry import AGENT_SAMPLE_EVERY, Sampler, telemetry_payload, telemetry_row
from dat_mesh.errors import WireError
from dat_mesh.model import laws
from dat_mesh.protocol import identity as ident
from dat_mesh.protocol import wire
from dat_mesh.spec.injection import injectable
from dat_mesh.spec.membership import initial_z, rejoin_z
from dat_mesh.spec.scenario import Scenario, with_overrides


class _Parcel:
    """One published payload on its way to every neighbour: decoded once, by the first
    receiver, with the receivers' own decoder (the same bytes decode to the same message
    everywhere, so the others take that result)."""

    __slots__ = ("flows", "msg", "payload")

    def __init__(self, payload: bytes) -> None:
        self.payload = payload
        self.msg: wire.Estimate | None = None
        self.flows: tuple = ()  # the running-sums prototype's sums, beside the payload


_ENDS = (Phase.SERVING, Phase.FINISHED)
INJ = -1  # the injector's node id on the network (agents are 0..N-1)
ROGUE = -2
SUP = -3  # the supervisor (real time: its membership commands)


# ------------------------------------------------------------------------- the network
@dataclass(frozen=True)
class Net:
    """Every link's behaviour: base latency drawn per link in [lat_lo, lat_hi], an
    exponential jitter of mean ``jitter``; per message loss, duplication and reordering
    (an extra uniform delay up to ``reorder_delay``) with the given probabilities."""

    lat_lo: float = 0.0002
    lat_hi: float = 0.001
    jitter: float = 0.0002
    loss: float = 0.0
    dup: float = 0.0
    reorder: float = 0.0
    reorder_delay: float = 0.004
    token_delay: float = 0.001  # a token change reaches every observer this much later
    kill_delay: float = 0.002  # a killed process's token vanishes this much later
    reap_delay: float = 0.001  # the supervisor learns of a child's exit this much later
    lease: float = 0.05  # a frozen process's token lasts this long
    spawn_delay: float = 0.005  # a new incarnation starts this long after the token is gone


@dataclass(frozen=True)
class Fault:
    """One fault of a schedule over virtual time [t0, t1).

    kinds: ``link`` (``a`` -> ``b``: extra loss / dup / reorder), ``noise`` (the same on
    every link), ``spike`` (extra delay
    ``amount`` on every link from or to ``a``), ``partition`` (``group`` cut from the rest),
    ``rogue`` (hostile estimates to ``a`` at ``amount`` per second).
    """

    kind: str
    t0: float
    t1: float
    a: int = 0
    b: int = 0
    group: tuple[int, ...] = ()
    loss: float = 0.0
    dup: float = 0.0
    reorder: float = 0.0
    amount: float = 0.0

    def active(self, t: float) -> bool:
        return self.t0 <= t < self.t1


@dataclass
class Node:
    """One agent process: its core and what its driver keeps (sequence, telemetry)."""

    core: LockstepCore
    inc: int
    seq: int = 0
    #: its rows on the wire, sampled as the agent process samples them (virtual time)
    sampler: Sampler[StepDone] = field(default_factory=lambda: Sampler(AGENT_SAMPLE_EVERY))
    started: bool = False
    frozen: bool = False  # paused at its round (waiting for its signal) or SIGSTOPped
    gone: bool = False
    token: bool = False  # its session's token is up (as the supervisor will learn it)
    tel_seq: int = 0
    status_seq: int = 0
    timer_at: float = math.inf  # the pending timer, so a poll does not schedule it twice


@dataclass
class Outcome:
    """What a world run produced and what went wrong, if anything."""

    x: np.ndarray  # (K, N, p): x of every agent every round it computed, NaN elsewhere
    done: bool  # every running agent reached the horizon
    t_end: float  # virtual time at the end [s]
    stalled: list[str] = field(default_factory=list)  # "agent a: round k ... waiting for ..."
    failed: list[str] = field(default_factory=list)
    duplicates: int = 0  # rows computed twice for one (round, agent)
    nonfinite: int = 0
    uncounted: int = 0  # messages neither accepted nor counted as a drop
    drops: dict[str, int] = field(default_factory=dict)  # receivers' drops, by reason
    lost: dict[str, int] = field(default_factory=dict)  # the network's, by reason
    delivered: int = 0
    events: int = 0
    livelock: str = ""  # the event budget ran out: the run keeps busy without finishing
    z: np.ndarray | None = None  # real time: (K, N, p) z of every row computed, NaN elsewhere
    #: lock-step: what the supervisor's core refused or caught, and its drills left undone
    supervisor: list[str] = field(default_factory=list)


class _Network:
    """What both worlds share: the event heap, the links and their faults, the rogue."""

    nodes: dict
    owner: dict  # agent -> the process whose token is up
    tokens: set[int]  # agents whose token is up
    checkpoints: dict[int, laws.LawState]  # agent -> its last checkpoint

    def __init__(self, sc: Scenario, seed: int, net: Net, faults: tuple[Fault, ...]):
        self.sc = sc
        self.rng = random.Random(seed)
        self.net = net
        self.faults = faults
        self.n, self.p, self.K, self.h = sc.network.agents, sc.signals.dim, sc.n_rounds, sc.run.dt
        self.heap: list[tuple[float, int, Callable[..., None], tuple]] = []
        self.tick = 0
        self.now = 0.0
        self.base: dict[tuple[int, int], float] = {}
        self.captured: list[tuple[int, bytes]] = []  # the rogue's tap: (sender, payload)
        self._active: tuple[float, list[Fault]] = (-1.0, [])
        self.lost = wire.DropCounter("network")
        self.nbrs = [sc.topology().neighbours(i) for i in range(self.n)]

    def at(self, t: float, fn: Callable[..., None], *args: object) -> None:
        self.tick += 1
        heapq.heappush(self.heap, (t, self.tick, fn, args))

    def _capture(self, i: int, payload: bytes) -> None:
        self.captured.append((i, payload))
        if len(self.captured) > 512:
            del self.captured[:256]

    def _deliver_est(self, j: int, sender: int, parcel: _Parcel) -> None:
        raise NotImplementedError

    # ------------------------------------------------------------ the supervisor
    def _supervise(self, sc: Scenario, knobs: dr.Knobs | None) -> None:
        """The supervisor of the run: its core's books and its drills, fed what the process
        is fed (samples, each session's token as the router shows it, exits)."""
        self.sup = SupervisorCore(sc, "world")
        self.drills = dr.Drills(self.sup, knobs)
        self.drill_at = math.inf  # the pending drill timer
        self.pids = 0

    def _held(self, fn: Callable[..., None], *args: object) -> bool:
        """Whether a machine stall holds ``fn(*args)`` back (the real-time world's)."""
        return False

    def _adopt(self, i: int) -> None:
        """Agent i's process is started (the supervisor's books: it is ours)."""
        self.pids += 1
        self.sup.on_spawn(Role.of_agent(i + 1), self.pids)

    def _sup_token(self, i: int, inc: int, up: bool) -> None:
        self.sup.on_token(self.sup.keys.alive_agent(i + 1, f"w{inc}"), up, self.now)
        self._drive()

    def _sup_exit(self, i: int, rc: int) -> None:
        for r in self.sup.on_exit(Role.of_agent(i + 1), rc, "", self.now):
            self.drills.restart(r, self.now)
        self._drive()

    def _drive(self) -> None:
        """Carry out what the drills decide now, on the supervisor's clock (virtual time; a
        machine stall holds the supervisor too); poll them again when they are due."""
        if self._held(self._drive):
            return
        for act in self.drills.poll(self.now):
            self._carry_out(act)
        due = self.drills.due(self.now)
        if due < self.drill_at:
            self.drill_at = due
            self.at(due, self._drill_timer, due)

    def _drill_timer(self, when: float) -> None:
        if self.drill_at == when:
            self.drill_at = math.inf
            self._drive()

    def _carry_out(self, act: dr.Action) -> None:
        raise NotImplementedError

    # ------------------------------------------------------------ processes and their tokens
    def _signal(self, act: dr.Signal) -> None:
        """The drills' signal to an agent's process: SIGKILL ends it (its token outlives it
        by :meth:`_close_delay`), SIGSTOP freezes it (its token lasts the lease)."""
        nd = self.nodes.get(act.role.number - 1) if act.role.number is not None else None
        if nd is None or nd.gone:
            return
        if act.sig == signal.SIGKILL:
            self._end(nd, -signal.SIGKILL, self._close_delay(nd.core.i))
        elif act.sig == signal.SIGSTOP:
            nd.frozen = True
            self._token(nd.core.i, False, self.net.lease, nd)

    def _close_delay(self, i: int) -> float:
        """How long agent i's killed process's token outlives it (the router's notice)."""
        return self.net.kill_delay

    def _poll(self, nd: Any) -> None:
        raise NotImplementedError

    def _tell_token(self, nd: Any, i: int, up: bool) -> None:
        raise NotImplementedError

    def _end(self, nd: Any, rc: int, token_delay: float) -> None:
        """Process ``nd`` ends with exit code ``rc``: its token vanishes ``token_delay``
        later; the supervisor sees the exit (its driver's check of its children)."""
        if nd.gone:
            return
        nd.gone = True
        self._token(nd.core.i, False, token_delay, nd)
        self.at(self.now + self.net.reap_delay, self._sup_exit, nd.core.i, rc)

    def _token(self, i: int, up: bool, delay: float, nd: Any) -> None:
        """Agent i's token (held by process ``nd``) appears / vanishes after ``delay``;
        observers learn it later. A token already gone, or taken over by a newer incarnation,
        does not vanish again (a frozen process's lease runs out after it was killed). The
        supervisor sees each session's token, as the router shows it."""
        def change() -> None:
            if nd.token != up:
                nd.token = up
                self.at(self.now + self.net.token_delay, self._sup_token, i, nd.inc, up)
            if up:
                self.owner[i] = nd
            elif self.owner.get(i) is nd:
                del self.owner[i]
            else:
                return
            (self.tokens.add if up else self.tokens.discard)(i)
            for j, other in self.nodes.items():
                if j != i and not other.gone:
                    self.at(self.now + self.net.token_delay, self._tell_token, other, i, up)
            self._token_changed(i, up)
        self.at(self.now + delay, change)

    def _token_changed(self, i: int, up: bool) -> None:
        """What else follows agent i's token appearing or vanishing (the lock-step world's)."""

    def _timer(self, nd: Any, when: float) -> None:
        if nd.timer_at == when:  # an earlier one may have taken its place
            nd.timer_at = math.inf
            self._poll(nd)

    def _rejoin_state(self, i: int, inc: dr.Incarnation) -> laws.LawState:
        """A rejoining agent's state: its checkpoint where it resumes, else a fresh start."""
        ck = self.checkpoints.get(i)
        if inc.resume and ck is not None:
            return ck
        return laws.initial_state(self.sc.law_params(), rejoin_z(self.sc, i, inc.inc)[None])

    def _decoded(self, drops: wire.DropCounter, sender: int, parcel: _Parcel) -> wire.Estimate | None:
        """The parcel's estimate, decoded once for all its receivers; None, counted under its
        reason at this receiver, when it does not decode."""
        if parcel.msg is None:
            try:
                parcel.msg = wire.decode_estimate(parcel.payload, key_agent=sender + 1,
                                                  dim=self.p)
            except WireError as e:
                drops.drop_error(e)
        return parcel.msg

    # ------------------------------------------------------------ the network
    def _send(self, a: int, b: int, fn: Callable[..., None], args: tuple) -> None:
        """One message from node a to node b, through the link's faults. (A probability of
        zero draws nothing: most links are clean most of the time.)"""
        net, now, rng = self.net, self.now, self.rng
        loss, dup, reorder, extra = net.loss, net.dup, net.reorder, 0.0
        if self._active[0] != now:
            self._active = (now, [f for f in self.faults if f.active(now)])
        for f in self._active[1]:
            if f.kind == "partition" and ((a in f.group) != (b in f.group)):
                self.lost.drop("partition")
                return
            if f.kind == "noise" or (f.kind == "link" and f.a == a and f.b == b):
                loss, dup, reorder = max(loss, f.loss), max(dup, f.dup), max(reorder, f.reorder)
            elif f.kind == "spike" and f.a in (a, b):
                extra += f.amount
        if loss and rng.random() < loss:
            self.lost.drop("loss")
            return
        base = self.base.get((a, b))
        if base is None:
            base = self.base[(a, b)] = rng.uniform(net.lat_lo, net.lat_hi)
        jitter, rand = net.jitter, rng.random
        for _ in range(2 if dup and rand() < dup else 1):
            d = base - math.log(1.0 - rand()) * jitter + extra  # random.expovariate, inlined
            if reorder and rng.random() < reorder:
                d += rng.uniform(0.0, net.reorder_delay)
            self.tick += 1
            heapq.heappush(self.heap, (now + d, self.tick, fn, args))

    # ------------------------------------------------------------ the rogue
    def _rogue(self, f: Fault) -> None:
        """One hostile estimate to agent f.a on a neighbour's key, then the next one."""
        if self.now >= f.t1 or not self.nbrs[f.a]:
            return
        victim = self.nodes.get(f.a)
        if victim is not None and not victim.gone:
            j = self.rng.choice(self.nbrs[f.a])
            payload = self._hostile(victim.core, j)
            if payload is not None:
                self._send(ROGUE, f.a, self._deliver_est, (f.a, j, _Parcel(payload)))
        self.at(self.now + self.rng.expovariate(max(f.amount, 1.0)), self._rogue, f)

    def _hostile(self, victim: LockstepCore | RealtimeCore, j: int) -> bytes | None:
        """A message no genuine sender sends, each of a kind the receiver must stop."""
        rng, p = self.rng, self.p
        kind = rng.randrange(8)
        if kind == 0:
            return rng.randbytes(rng.randrange(1, 64))
        if kind == 1:
            return wire.encode_estimate(j + 1, victim.k, 0.0, 1, [math.nan] * p)
        if kind == 2:
            return wire.encode_estimate(j + 1, victim.k, 0.0, 1, [0.0] * (p + 1))
        if kind == 3:  # another agent's id on j's key
            return wire.encode_estimate((j + 1) % self.n + 1, victim.k, 0.0, 1, [0.0] * p)
        mine = [pl for s, pl in self.captured if s == j]
        if not mine:
            return None
        if kind == 4:  # an exact replay of an earlier genuine estimate
            return rng.choice(mine)
        newest = victim.guard.newest(("est", j))
        if newest is None:
            return None  # (without keys a first message could be forged: see the docstring)
        m = wire.decode_estimate(mine[-1], key_agent=j + 1, dim=p)
        if kind == 5:  # far in the future
            k = self.K + max(EST_AHEAD, getattr(victim, "rt_window", 0)) + rng.randrange(1, 10**6)
            return wire.encode_estimate(j + 1, k, k * self.h, m.seq, m.x, m.inc)
        if kind == 6:  # an absurd sequence number
            return wire.encode_estimate(j + 1, m.k, m.t, m.seq + 2**40, m.x, m.inc)
        return wire.encode_estimate(j + 1, m.k, m.t, m.seq, m.x, m.inc + 10**6)


class World(_Network):
    """A lock-step run of ``sc`` under ``faults`` on network ``net``, seeded by ``seed``."""

    def __init__(self, sc: Scenario, seed: int, *, net: Net = Net(), faults: tuple[Fault, ...] = (),
                 knobs: Knobs | None = None, max_time: float | None = None,
                 memo: Memo | None = None, drills: dr.Knobs | None = None):
        super().__init__(sc, seed, net, faults)
        self.knobs = knobs or Knobs()
        self.memo = memo
        self.max_time = max_time if max_time is not None else 10.0 + 0.1 * self.K * self.h * 1000
        self.max_events = 200 * self.K * self.n  # a clean run takes about 7 per agent a round
        self.injectable = injectable(sc)
        self.nodes: dict[int, Node] = {}
        self.tokens: set[int] = set()  # agents whose token is up (as the router sees it)
        self.checkpoints: dict[int, laws.LawState] = {}
        self.pacing = PacingCore(sc)
        self.ctrl_seq = 0
        self.out = Outcome(np.full((self.K, self.n, self.p), np.nan), False, 0.0)
        self.rows: list[tuple[int, int, np.ndarray, np.ndarray]] = []  # (k, agent, x, z)
        self._all_nodes: list[Node] = []  # every incarnation, for the drop counts
        self.owner: dict[int, Node] = {}  # agent -> the process whose token is up
        self.settled = False
        # (a real-time scenario in this world runs in lock-step: so do its drills)
        self._supervise(sc if sc.run.clock == "lock-step" else
                        with_overrides(sc, **{"run.clock": "lock-step"}), drills)
        self.spawning = 0  # incarnations started and not yet up

    # ------------------------------------------------------------ the event heap
    def run(self) -> Outcome:
        """Run until every agent is done (or stalled, failed, or time is up)."""
        z0 = initial_z(self.sc)
        params = self.sc.law_params()
        self.sup.start(0.0)
        for i in range(self.n):
            self._adopt(i)
            self._spawn(i, 0, 0, laws.initial_state(params, z0[i:i + 1]))
        self._drive()
        for f in self.faults:
            if f.kind == "rogue":
                self.at(f.t0, self._rogue, f)
        heap = self.heap
        while heap:
            t, _, fn, args = heapq.heappop(heap)
            if t > self.max_time:
                break
            self.now = t
            fn(*args)
            self.out.events += 1
            if self.out.events > self.max_events:
                self.out.livelock = (f"{self.out.events} events by t = {t:.4f} s (virtual): "
                                     "messages without progress")
                break
            if self.settled:  # a core reached its end: is the run over?
                if self._finished() or self.out.stalled or self.out.failed:
                    break
                self.settled = False
        return self._outcome()

    def _finished(self) -> bool:
        return all(nd.gone or nd.frozen or nd.core.phase in (Phase.SERVING, Phase.FINISHED)
                   for nd in self.nodes.values()) and not self._pending_rejoins()

    def _pending_rejoins(self) -> bool:
        """A drill step still to carry out (a leaver will come back) or an incarnation
        starting: the run is not over."""
        return self.spawning > 0 or not self.drills.finished

    def _outcome(self) -> Outcome:
        o = self.out
        o.t_end = self.now
        if self.rows:
            k = np.fromiter((r[0] for r in self.rows), int, len(self.rows))
            i = np.fromiter((r[1] for r in self.rows), int, len(self.rows))
            x = np.stack([r[2] for r in self.rows])
            z = np.stack([r[3] for r in self.rows])
            o.nonfinite = int((~(np.isfinite(x).all(axis=1) & np.isfinite(z).all(axis=1))).sum())
            cell = k * self.n + i
            o.duplicates = len(cell) - len(np.unique(cell))
            o.x[k, i] = x
        o.done = not o.stalled and not o.failed and all(
            nd.gone or nd.frozen or nd.core.k >= self.K for nd in self.nodes.values())
        counts: dict[str, int] = {}
        for nd in self._all_nodes:
            for r, c in nd.core.drops.as_dict().items():
                counts[r] = counts.get(r, 0) + c
        o.drops = counts
        o.lost = self.lost.as_dict()
        o.supervisor = _supervisor_findings(self.sup, self.drills)
        return o

    # ------------------------------------------------------------ processes
    def _spawn(self, i: int, inc: int, k0: int, state: laws.LawState) -> None:
        core = LockstepCore(self.sc, i + 1, inc, state, k0, drops=wire.DropCounter(f"agent {i + 1}"),
                            knobs=self.knobs, memo=self.memo)
        nd = Node(core, inc)
        self._all_nodes.append(nd)
        self.nodes[i] = nd
        for j in self.tokens:  # liveliness tells a new subscriber who is there
            core.on_token(j, True, self.now)
        core.on_injector_token(True, self.now)
        self._token(i, True, 0.0, nd)

    def _token_changed(self, i: int, up: bool) -> None:
        if up:
            self.at(self.now + self.net.token_delay, self._sends, self.pacing.on_token(i))
        self.at(self.now + self.net.token_delay, self._maybe_start, i)

    def _tell_token(self, nd: Node, i: int, up: bool) -> None:
        if nd.gone or nd.frozen:
            return
        nd.core.on_token(i, up, self.now)
        self._poll(nd)

    def _maybe_start(self, _i: int) -> None:
        for nd in list(self.nodes.values()):
            if not nd.started and not nd.gone:
                self._poll(nd)

    # ------------------------------------------------------------ driving one core
    def _poll(self, nd: Node) -> None:
        if nd.gone or nd.frozen:
            return
        core = nd.core
        if not nd.started:
            missing, need_inj = core.missing_peers()
            if missing or need_inj:
                return  # _wait_for_peers: start with the simulator's neighbours
            nd.started = True
        for act in core.poll(self.now):
            self._act(nd, act)
        if nd.gone or nd.frozen or core.phase in _ENDS:
            self.settled = True
        # one pending timer per node, the earliest: a deadline that moved later is met by a
        # poll at the earlier time, which does nothing but set the timer again (each round
        # moves the deadline, and a timer event per round was a sixth of all events)
        if core.deadline < nd.timer_at and not nd.gone:
            nd.timer_at = core.deadline
            self.at(core.deadline, self._timer, nd, core.deadline)

    def _act(self, nd: Node, act: object) -> None:
        core = nd.core
        i = core.i
        if isinstance(act, Publish):
            nd.seq += 1
            payload = wire.encode_estimate(i + 1, act.k, act.k * self.h, nd.seq, act.x.tolist(),
                                           nd.inc)
            self._capture(i, payload)
            parcel = _Parcel(payload)
            for j in self.nbrs[i]:
                self._send(i, j, self._deliver_est, (j, i, parcel))
        elif isinstance(act, StepDone):
            self._row(nd, act)
        elif isinstance(act, CtrlWait):
            self._flush(nd)
            self._send(i, INJ, self._ctrl_wait, (i, act.k))
        elif isinstance(act, Stalled):
            self.out.stalled.append(f"agent {i + 1}: {act.detail}")
        elif isinstance(act, Failed):
            self.out.failed.append(act.detail)
        elif isinstance(act, Exit):
            self._flush(nd)
            self._exit(nd, act)
        elif isinstance(act, Done):
            self._flush(nd)

    def _row(self, nd: Node, act: StepDone) -> None:
        """Round k's row: sampled on the wire as the agent process samples it (the injector
        paces its windows by the samples, the supervisor follows progress by them)."""
        self.rows.append((act.k, nd.core.i, act.x, act.z))  # checked at the end, at once
        due = nd.sampler.offer(self.now, act)
        if due is not None:
            self._sample(nd, due)

    def _flush(self, nd: Node) -> None:
        """The held row, before a stop or an exit (the agent's flush_telemetry)."""
        due = nd.sampler.flush()
        if due is not None:
            self._sample(nd, due)

    def _sample(self, nd: Node, act: StepDone) -> None:
        i = nd.core.i
        self._send(i, INJ, self._progress, (i, act.k + 1))
        nd.tel_seq += 1
        row = telemetry_row(self.sc.law.kind, self.h, act.k, act.x, act.z, act.phi, act.u,
                            act.d, act.est, act.xhat, [j + 1 for j in act.nbrs])
        self._to_sup(self.sup.keys.tel(i + 1), telemetry_payload(i + 1, nd.tel_seq, nd.inc, row))

    # ------------------------------------------------------------ membership (supervisor)
    def _exit(self, nd: Node, act: Exit) -> None:
        """A scheduled leave / crash / freeze paused at its round, as the agent process does:
        its checkpoint, then its status (``stopped`` at round k); a leaver exits, a crash or
        freeze waits for the supervisor's signal. The supervisor's drills do the rest."""
        i = nd.core.i
        self.checkpoints[i] = nd.core.state
        kind = act.kinds[0]
        nd.status_seq += 1
        self._to_sup(self.sup.keys.status(i + 1), wire.encode(wire.Status.model_construct(
            v=wire.VERSION, sender=i + 1, seq=nd.status_seq, t=act.k * self.h, inc=nd.inc,
            state="stopped", rounds=act.k, drops={}, msgs={}, lateness={},
            detail=f"{kind} at round {act.k}", halt=cast("wire.HaltCause", kind),
            halt_round=act.k, ctrl_wait=None, equivocators=[])))
        nd.frozen = True  # it computes nothing more
        if "leave" in act.kinds:
            self._end(nd, 0, 0.0)


    # ------------------------------------------------------------ the supervisor
    def _to_sup(self, key: str, payload: bytes) -> None:
        """A sample towards the supervisor: the slowest link's latency, no loss (a status
        that says "paused" is what a drill waits for; a process re-sends it until then)."""
        self.at(self.now + self.net.lat_hi, self._sup_sample, key, payload)

    def _sup_sample(self, key: str, payload: bytes) -> None:
        self.sup.on_sample(key, payload, self.now)
        self._drive()

    def _carry_out(self, act: dr.Action) -> None:
        if isinstance(act, dr.Spawn):
            inc = act.incarnation
            if inc.start_round is None or act.early:
                raise NotImplementedError("the lock-step world starts incarnations at a round")
            self._adopt(inc.agent - 1)
            self.spawning += 1
            self.at(self.now + self.net.spawn_delay, self._rejoin, inc)
        elif isinstance(act, dr.Signal):
            self._signal(act)
        elif isinstance(act, dr.Send | dr.Adopt):
            raise NotImplementedError(f"{act}: a real-time drill in the lock-step world")
        # ExpectExit: the core's books already say so; NetFault: the scenario's packet-level
        # faults are nftables rules of a --netns run (the world's own faults are its Fault list)

    def _close_delay(self, i: int) -> float:
        """How long a killed agent's token outlives it: the router sees the connection close
        after ``kill_delay`` (plus a delay spike on its links); an agent cut off by a
        partition cannot tell it, and its token lasts until the lease runs out."""
        delay = self.net.kill_delay
        for f in self.faults:
            if f.active(self.now):
                if f.kind == "partition" and i in f.group:
                    return max(delay, self.net.lease)
                if f.kind == "spike" and f.a == i:
                    delay += f.amount
        return delay

    def _rejoin(self, inc: dr.Incarnation) -> None:
        self.spawning -= 1
        i = inc.agent - 1
        assert inc.start_round is not None
        self._spawn(i, inc.inc, inc.start_round, self._rejoin_state(i, inc))

    def _node(self, i: int) -> Node | None:
        nd = self.nodes.get(i)
        if nd is None or nd.gone or nd.frozen:
            self.lost.drop("no_receiver")
            return None
        return nd

    def _deliver_est(self, j: int, sender: int, parcel: _Parcel) -> None:
        """Agent j receives an estimate on key est/<sender+1>: decode, then the core."""
        nd = self._node(j)
        if nd is None:
            return
        self.out.delivered += 1
        core = nd.core
        drops = core.drops
        before = drops.n
        msg = self._decoded(drops, sender, parcel)
        ok = msg is not None and core.on_estimate(msg)
        if not ok and drops.n != before + 1:
            self.out.uncounted += 1
        if core.owed or (ok and msg is not None and _may_act(core, msg.k)):
            self._poll(nd)

    def _sends(self, sends: list[Send]) -> None:
        for a, k, d in sends:
            self.ctrl_seq += 1
            payload = wire.encode_control(a + 1, k, k * self.h, self.ctrl_seq, d, 1.0)
            self._send(INJ, a, self._deliver_ctrl, (a, payload))

    def _deliver_ctrl(self, a: int, payload: bytes) -> None:
        nd = self._node(a)
        if nd is None:
            return
        self.out.delivered += 1
        core = nd.core
        drops = core.drops
        before = drops.n
        try:
            msg = wire.decode_control(payload, key_agent=a + 1, dim=self.p)
        except WireError as e:
            core.drops.drop_error(e)
            ok = False
        else:
            if a + 1 not in self.injectable:
                core.drops.drop("not_target", f"agent {a + 1} is no injection target")
                ok = False
            else:
                ok = core.on_controls(msg.k, msg.values(self.p))
        if not ok and drops.n != before + 1:
            self.out.uncounted += 1
        if ok and _may_act(core, min(max(msg.k, core.k), msg.k + msg.span - 1)):
            self._poll(nd)

    def _progress(self, a: int, k_next: int) -> None:
        self._sends(self.pacing.on_progress(a, k_next))

    def _ctrl_wait(self, a: int, k: int) -> None:
        self._sends(self.pacing.resend(a, k))


def _supervisor_findings(sup: SupervisorCore, drills: dr.Drills) -> list[str]:
    """What the supervisor's core caught, and the drill steps it left undone."""
    out = [f"{i['reason']} on {i['key']}: {i['detail']} (x{i['count']})" for i in sup.intrusions]
    out += [f"drill not carried out: {w}" for w in drills.describe()]
    if drills.step is not None or drills.plan:
        out.append(f"drill steps left: {len(drills.plan) + (drills.step is not None)}")
    return out


def _may_act(core: LockstepCore, k: int) -> bool:
    """Whether an input of round k can let ``core`` act: a waiting round completes only
    with its own round's inputs (most arrive ahead: a window of control values, a faster
    neighbour's next round), while a leaver waits for its neighbours' newer rounds."""
    return k == core.k or core.phase is not Phase.ROUND


def run_world(sc: Scenario, seed: int = 0, **kw: object) -> Outcome:
    """One lock-step run of ``sc`` in a simulated world (see :class:`World`)."""
    return World(sc, seed, **kw).run()  # type: ignore[arg-type]


# ------------------------------------------------------------------------- real time
@dataclass(frozen=True)
class Clock:
    """A process's clock: it reads ``offset + (1 + rate) t`` at virtual time t (a constant
    offset [s] and a rate error, e.g. 1e-4 = 100 ppm fast)."""

    offset: float = 0.0
    rate: float = 0.0

    def read(self, t: float) -> float:
        return self.offset + (1.0 + self.rate) * t

    def when(self, reading: float) -> float:
        """The virtual time at which this clock reads ``reading``."""
        return (reading - self.offset) / (1.0 + self.rate)


@dataclass(frozen=True)
class Jitter:
    """How late a process wakes for its timer [s]: an exponential delay of mean ``mean``,
    and with probability ``pause_p`` a pause of up to ``pause`` (a busy machine); and what a
    tick costs it: ``step_cost`` [s] of its time per step computed (0: nothing), during which
    it sends and receives nothing (a process whose CPU a tick outlasts, as on two cores
    shared by eight processes)."""

    mean: float = 0.0
    pause_p: float = 0.0
    pause: float = 0.0
    step_cost: float = 0.0


@dataclass(frozen=True)
class Stalls:
    """Whole-machine stalls: every ``every`` seconds on average (exponential gaps), the
    machine stands still for a uniform [lo, hi] seconds; no process runs meanwhile (timers
    and deliveries due in a stall happen at its end, in order). Measured on the shared 2-core
    machine: five agents 38-47 ms late at the same instant."""

    every: float = 0.0  # 0: none
    lo: float = 0.020
    hi: float = 0.045


@dataclass
class RtNode:
    """One real-time agent process: its core, its clock and what its driver keeps."""

    core: RealtimeCore
    inc: int
    clock: Clock
    seq: int = 0
    frozen: bool = False
    gone: bool = False
    token: bool = False  # its session's token is up (as the supervisor will learn it)
    timer_at: float = math.inf
    #: which commands it obeys, as a real-time agent process's (engine/commands.py)
    commands: CommandGate = field(default_factory=lambda: CommandGate(
        frozenset(rtc.MEMBERSHIP_COMMANDS), who="a real-time agent"))
    busy_until: float = 0.0  # computing its ticks (Jitter.step_cost) until then


EPOCH = 0.3  # the supervisor's start epoch (its clock; the processes read their own)
VALID_FOR = 0.25  # the injector's sample validity (injector.VALID_FOR)


class RealtimeWorld(_Network):
    """A real-time run of ``sc`` in virtual time: every agent a
    :class:`~dat_mesh.engine.realtime.RealtimeCore` on its own :class:`Clock` (``clocks[i]``;
    the same clock for every incarnation of agent i), waking ``jitter`` late for each of its
    ticks, all of them held by the machine's ``stalls``; the injector's real-time pacing
    (:meth:`PacingCore.window` every :func:`~dat_mesh.engine.pacing.rt_period` on the
    drift-free schedule of :func:`~dat_mesh.engine.pacing.next_period`); links as
    :class:`Net` and ``faults`` say.

    The scenario's events are the supervisor's drills (:class:`~dat_mesh.engine.drills.Drills`
    over a :class:`~dat_mesh.engine.supervisor.SupervisorCore`), at their run time on the
    supervisor's clock (virtual time): leave, partition and heal are commands over the
    network (each agent judges them on its own clock); a crash kills the process (its token
    vanishes ``kill_delay`` later), a freeze stops it (the token lasts the lease); a rejoin's
    process is started early and joins at the tick due at its instant, once its
    predecessor's token is gone (a frozen predecessor is killed first), fresh or from the
    last checkpoint. Estimates reaching a partitioned agent are counted
    by the network (``partitioned``): its links are cut, they are no drop of its own.
    """

    def __init__(self, sc: Scenario, seed: int, *, net: Net = Net(), faults: tuple[Fault, ...] = (),
                 clocks: tuple[Clock, ...] = (), jitter: Jitter = Jitter(),
                 stalls: Stalls = Stalls(), max_time: float | None = None,
                 core_type: type[RealtimeCore] = RealtimeCore, drills: dr.Knobs | None = None):
        if sc.run.clock != "real-time":
            raise ValueError(f"scenario {sc.name!r} is {sc.run.clock}: the real-time world runs "
                             "real-time scenarios (--set run.clock=real-time)")
        super().__init__(sc, seed, net, faults)
        if clocks and len(clocks) != self.n:
            raise ValueError(f"{len(clocks)} clocks for {self.n} agents")
        self.clocks = clocks or tuple(Clock() for _ in range(self.n))
        self.jitter = jitter
        self.core_type = core_type  # a prototype's core (engine/realtime_sums.py) or the core
        self.max_time = max_time if max_time is not None else EPOCH + sc.run.duration + 5.0
        self.nodes: dict[int, RtNode] = {}
        self._all_nodes: list[RtNode] = []
        self.tokens: set[int] = set()
        self.owner: dict[int, RtNode] = {}
        self.checkpoints: dict[int, laws.LawState] = {}
        self.pacing = PacingCore(sc)
        self.ctrl_seq = 0
        self.cmd_seq = 0
        self.out = Outcome(np.full((self.K, self.n, self.p), np.nan), False, 0.0)
        self.rows: list[tuple[int, int, np.ndarray, np.ndarray]] = []
        self.late: list[float] = []  # tick lateness on each process's clock [s]
        self.catchup_steps = 0
        self._supervise(sc, drills)
        self.early: dict[int, dr.Incarnation] = {}  # rejoins started early, not yet adopted
        self.token_down_at: dict[int, float] = {}  # agent -> when its last token went
        # the machine's stalls, [start, end) in virtual time, drawn once (none: no draw)
        self.stalls: list[tuple[float, float]] = []
        t = 0.0
        while stalls.every > 0.0:
            t += self.rng.expovariate(1.0 / stalls.every)
            if t > self.max_time:
                break
            self.stalls.append((t, t + self.rng.uniform(stalls.lo, stalls.hi)))
            t = self.stalls[-1][1]
        self._stall_starts = [a for a, _ in self.stalls]

    def run(self) -> Outcome:
        z0 = initial_z(self.sc)
        params = self.sc.law_params()
        for i in range(self.n):
            self._adopt(i)
            self._spawn(i, 0, 0, laws.initial_state(params, z0[i:i + 1]))
        for i in range(self.n):
            self.at(EPOCH / 2, self._start, self.nodes[i])  # "start", with the epoch
        if self.pacing.targets:
            self.at(EPOCH, self._inject, 0)
        epoch = self.sup.start(0.0)  # the scenario's events are its drills' steps
        assert epoch == EPOCH
        self._drive()
        for f in self.faults:
            if f.kind == "rogue":
                self.at(f.t0, self._rogue, f)
        heap = self.heap
        while heap:
            t, _, fn, args = heapq.heappop(heap)
            if t > self.max_time:
                break
            self.now = t
            fn(*args)
            self.out.events += 1
        return self._outcome()

    def _outcome(self) -> Outcome:
        o = self.out
        o.t_end = self.now
        if self.rows:
            k = np.fromiter((r[0] for r in self.rows), int, len(self.rows))
            i = np.fromiter((r[1] for r in self.rows), int, len(self.rows))
            x = np.stack([r[2] for r in self.rows])
            z = np.stack([r[3] for r in self.rows])
            o.nonfinite = int((~(np.isfinite(x).all(axis=1) & np.isfinite(z).all(axis=1))).sum())
            cell = k * self.n + i
            o.duplicates = len(cell) - len(np.unique(cell))
            o.x[k, i] = x
            o.z = np.full_like(o.x, np.nan)
            o.z[k, i] = z
        o.done = not o.failed and all(nd.gone or nd.frozen or nd.core.k >= self.K
                                      for nd in self.nodes.values())
        counts: dict[str, int] = {}
        for nd in self._all_nodes:
            for r, c in nd.core.drops.as_dict().items():
                counts[r] = counts.get(r, 0) + c
        o.drops = counts
        o.lost = self.lost.as_dict()
        o.supervisor = _supervisor_findings(self.sup, self.drills)
        return o

    def _stalled(self, t: float) -> float | None:
        """The end of the machine stall that holds virtual time t, or None."""
        q = bisect.bisect_right(self._stall_starts, t) - 1
        if q >= 0 and t < self.stalls[q][1]:
            return self.stalls[q][1]
        return None

    def _held(self, fn: Callable[..., None], *args: object) -> bool:
        """In a machine stall nothing runs: ``fn(*args)`` again at its end (True)."""
        if not self.stalls:
            return False
        end = self._stalled(self.now)
        if end is None:
            return False
        self.at(end, fn, *args)
        return True

    # ------------------------------------------------------------ processes
    def _spawn(self, i: int, inc: int, k0: int | None, state: laws.LawState) -> RtNode:
        core = self.core_type(self.sc, i + 1, inc, state, k0,
                              drops=wire.DropCounter(f"agent {i + 1}"), checkpoints=True)
        nd = RtNode(core, inc, self.clocks[i])
        self._all_nodes.append(nd)
        self.nodes[i] = nd
        for j in self.tokens:
            core.on_token(j, True)
        self._token(i, True, 0.0, nd)
        return nd

    def _start(self, nd: RtNode) -> None:
        nd.core.start(EPOCH)  # the supervisor's epoch, read on this process's clock
        self._arm(nd)

    def _token(self, i: int, up: bool, delay: float, nd: Any) -> None:
        if not up:
            self.token_down_at[i] = self.now + delay
        super()._token(i, up, delay, nd)

    def _tell_token(self, nd: RtNode, i: int, up: bool) -> None:
        if self._held(self._tell_token, nd, i, up):
            return
        if not (nd.gone or nd.frozen):
            nd.core.on_token(i, up)

    def _arm(self, nd: RtNode) -> None:
        """The timer for the core's deadline, on the process's clock, woken late by the
        jitter (one pending timer per process)."""
        core = nd.core
        if core.deadline == math.inf or nd.gone or nd.frozen:
            return
        j, rng = self.jitter, self.rng
        t = max(self.now, nd.busy_until, nd.clock.when(core.deadline))
        if j.mean:
            t += rng.expovariate(1.0 / j.mean)
        if j.pause_p and rng.random() < j.pause_p:
            t += rng.uniform(0.0, j.pause)
        if self.stalls:
            t = self._stalled(t) or t
        if t < nd.timer_at:
            nd.timer_at = t
            self.at(t, self._timer, nd, t)

    def _poll(self, nd: RtNode) -> None:
        if nd.gone or nd.frozen:
            return
        if nd.busy_until > self.now:  # still computing: it looks again when done
            self.at(nd.busy_until, self._poll, nd)
            return
        core = nd.core
        now = nd.clock.read(self.now)
        cost, steps = self.jitter.step_cost, 0
        for act in core.poll(now):
            if cost and isinstance(act, rtc.Publish):  # sent once the steps before it are done
                self.at(self.now + steps * cost, self._act_later, nd, act, now + steps * cost)
            else:
                self._act(nd, act, now + steps * cost)
            steps += isinstance(act, StepDone)
            if nd.gone:
                return
        if cost and steps:
            nd.busy_until = self.now + steps * cost
        self._arm(nd)

    def _act_later(self, nd: RtNode, act: rtc.Action, now: float) -> None:
        if not (nd.gone or nd.frozen):
            self._act(nd, act, now)

    def _act(self, nd: RtNode, act: rtc.Action, now: float) -> None:
        core = nd.core
        i = core.i
        if isinstance(act, rtc.Publish):
            nd.seq += 1
            payload = wire.encode_estimate(i + 1, act.k, act.k * self.h, nd.seq, act.x.tolist(),
                                           nd.inc, None if act.xdot is None else act.xdot.tolist())
            self._capture(i, payload)
            parcel = _Parcel(payload)
            parcel.flows = getattr(act, "flows", ())
            for j in self.nbrs[i]:
                self._send(i, j, self._deliver_est, (j, i, parcel))
        elif isinstance(act, StepDone):
            self.rows.append((act.k, i, act.x, act.z))
            self.late.append(now - core.due_at(act.k))
        elif isinstance(act, rtc.Ticked):
            self.catchup_steps += act.catchup
        elif isinstance(act, rtc.Checkpoint):
            self.checkpoints[i] = act.state
        elif isinstance(act, rtc.Token):
            self._token(i, act.up, 0.0, nd)
        elif isinstance(act, Failed):
            self.out.failed.append(act.detail)
        elif isinstance(act, rtc.Exit):
            self.checkpoints[i] = core.state
            self._end(nd, 0, 0.0)

    # ------------------------------------------------------------ the supervisor

    def _carry_out(self, act: dr.Action) -> None:
        if isinstance(act, dr.Send):
            _, cmd = self.sup.command(act.cmd, act.target, self.now)
            self._send(SUP, act.target - 1, self._deliver_cmd, (act.target - 1, act.cmd, cmd.seq))
        elif isinstance(act, dr.Signal):
            self._signal(act)
        elif isinstance(act, dr.Spawn):
            inc = act.incarnation
            self._adopt(inc.agent - 1)
            if act.early:  # it sets up, then joins by itself at its instant (the Adopt)
                self.early[inc.agent - 1] = inc
            else:  # a restart, or a rejoin without an early start: at the tick due then
                self.at(self.now + self.net.spawn_delay, self._rejoin, inc)
        elif isinstance(act, dr.Adopt):
            inc = self.early.pop(act.agent - 1)
            # it joins once its predecessor's token is gone (the agent waits for that itself)
            gone = self.token_down_at.get(act.agent - 1, 0.0) + self.net.token_delay
            self.at(max(self.now, gone) + self.net.spawn_delay, self._rejoin, inc)
        # ExpectExit: the core's books already say so; NetFault: see World._carry_out

    def _rejoin(self, inc: dr.Incarnation) -> None:
        i = inc.agent - 1
        nd = self._spawn(i, inc.inc, None, self._rejoin_state(i, inc))
        self._start(nd)

    def _deliver_cmd(self, i: int, cmd: str, seq: int) -> None:
        if self._held(self._deliver_cmd, i, cmd, seq):
            return
        nd = self.nodes.get(i)
        if nd is None or nd.gone or nd.frozen:
            self.lost.drop("no_receiver")
            return
        core = nd.core
        t_run = nd.clock.read(self.now) - EPOCH
        # the agents' own gate (sequence, schedule); the run's start is the world's, not a command
        no = nd.commands.admit(cmd, seq, None, nd.clock.read(self.now),
                               lambda c: core.refuse_command(c, t_run))
        if no is not None:
            core.drops.drop(no.reason, no.why)
            return
        for act in core.on_command(cmd):
            self._act(nd, act, nd.clock.read(self.now))

    # ------------------------------------------------------------ the injector
    def _inject(self, n: int) -> None:
        """Period n of the injector's stream (its clock is the supervisor's)."""
        period = rt_period(self.h)
        span = rt_span(period, self.h)
        t = self.now - EPOCH
        if t > self.sc.run.duration:
            return
        valid = max(VALID_FOR, 5 * period)
        for a, k, d in self.pacing.window(t, span):
            self.ctrl_seq += 1
            payload = wire.encode_control(a + 1, k, k * self.h, self.ctrl_seq, d, valid)
            self._send(INJ, a, self._deliver_ctrl, (a, payload))
        n = next_period(n, t, period)
        late = self.rng.expovariate(1.0 / self.jitter.mean) if self.jitter.mean else 0.0
        when = EPOCH + n * period + late
        self.at((self._stalled(when) or when) if self.stalls else when, self._inject, n)

    # ------------------------------------------------------------ deliveries
    def _receiver(self, j: int) -> RtNode | None:
        nd = self.nodes.get(j)
        if nd is None or nd.gone or nd.frozen:
            self.lost.drop("no_receiver")
            return None
        if nd.core.partitioned:
            self.lost.drop("partitioned")
            return None
        return nd

    def _deliver_est(self, j: int, sender: int, parcel: _Parcel) -> None:
        if self._held(self._deliver_est, j, sender, parcel):
            return
        nd = self._receiver(j)
        if nd is None:
            return
        if nd.busy_until > self.now:  # it reads its messages once its ticks are done
            self.at(nd.busy_until, self._deliver_est, j, sender, parcel)
            return
        self.out.delivered += 1
        core = nd.core
        drops = core.drops
        before = drops.n
        msg = self._decoded(drops, sender, parcel)
        ok = msg is not None and core.on_estimate(msg, nd.clock.read(self.now))
        if not ok and drops.n != before + 1:
            self.out.uncounted += 1
        if ok and parcel.flows:
            core.on_flows(sender, parcel.flows)  # type: ignore[attr-defined]
        if ok and core.waiting:  # a tick waits for its neighbours: the driver wakes up
            self._poll(nd)

    def _deliver_ctrl(self, a: int, payload: bytes) -> None:
        if self._held(self._deliver_ctrl, a, payload):
            return
        nd = self._receiver(a)
        if nd is None:
            return
        self.out.delivered += 1
        core = nd.core
        drops = core.drops
        before = drops.n
        try:
            msg = wire.decode_control(payload, key_agent=a + 1, dim=self.p)
        except WireError as e:
            drops.drop_error(e)
            ok = False
        else:
            ok = core.on_control(msg, nd.clock.read(self.now))
        if not ok and drops.n != before + 1:
            self.out.uncounted += 1


def run_realtime_world(sc: Scenario, seed: int = 0, **kw: object) -> Outcome:
    """One real-time run of ``sc`` in a simulated world (see :class:`RealtimeWorld`)."""
    return RealtimeWorld(sc, seed, **kw).run()  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- agent hosts
@dataclass
class HostOutcome:
    """What a world of agent hosts computed: x, z, u (K, N, p) with NaN where an agent did
    not run that round, the drops per host, and the virtual time it took."""

    x: np.ndarray
    z: np.ndarray
    u: np.ndarray
    running: np.ndarray  # (K, N) bool
    drops: dict[int, dict[str, int]]
    t_end: float
    finished: bool
    messages: int


class HostWorld:
    """The block cores of a run of agent hosts (:mod:`dat_mesh.engine.block`) in virtual time.

    One heap of timed events, one ``random.Random(seed)``: block messages are encoded and
    decoded by the real codec (:func:`dat_mesh.protocol.wire.encode_block`, ``decode_block``) and cross
    links with a base latency plus an exponential jitter, each lost with ``loss`` and
    duplicated with ``dup`` (a lost one is re-sent by the core). Hosts' agents' tokens stay up
    (a leave's token change is told to the other hosts as the processes' liveliness would).
    """

    def __init__(self, sc: Scenario, seed: int = 0, *, latency: float = 50e-6,
                 jitter: float = 50e-6, loss: float = 0.0, dup: float = 0.0,
                 max_time: float = 600.0) -> None:
        from dat_mesh.engine import block as blk

        self.blk = blk
        self.sc = sc
        blocks = sc.host_blocks()
        if blocks is None:
            raise ValueError("HostWorld needs run.hosts")
        self.blocks = blocks
        self.rng = random.Random(seed)
        self.latency, self.jitter, self.loss, self.dup = latency, jitter, loss, dup
        self.max_time = max_time
        self.now = 0.0
        self.heap: list[tuple[float, int, Callable[..., None], tuple]] = []
        self.seq = 0
        from dat_mesh.engine.block_realtime import RealtimeBlockCore

        kind = RealtimeBlockCore if sc.run.clock == "real-time" else blk.BlockCore
        self.cores = [kind(sc, h, blocks, blk.initial_block_state(
            sc, np.asarray(ids) - 1), drops=wire.DropCounter(ident.host(h))) for h, ids in enumerate(blocks)]
        self.out_seq = [0] * len(blocks)
        n, p, K = sc.network.agents, sc.signals.dim, sc.n_rounds
        self.X = np.full((K, n, p), np.nan)
        self.Z = np.full((K, n, p), np.nan)
        self.U = np.full((K, n, p), np.nan)
        self.RUN = np.zeros((K, n), bool)
        self.timer = [math.inf] * len(blocks)
        self.done = [False] * len(blocks)
        self.messages = 0

    def at(self, t: float, fn: Callable[..., None], *args: object) -> None:
        self.seq += 1
        heapq.heappush(self.heap, (t, self.seq, fn, args))

    def run(self) -> HostOutcome:
        from dat_mesh.engine.block_realtime import RealtimeBlockCore

        for h, core in enumerate(self.cores):
            for j in core.ghosts:
                core.on_token(int(j), True, 0.0)
            if isinstance(core, RealtimeBlockCore):  # every host's epoch is virtual time 0
                core.start(0.0)
            self.at(0.0, self._poll, h)
        while self.heap and not all(self.done):
            t, _, fn, args = heapq.heappop(self.heap)
            if t > self.max_time:
                break
            self.now = t
            fn(*args)
        return HostOutcome(self.X, self.Z, self.U, self.RUN,
                           {h: c.drops.as_dict() for h, c in enumerate(self.cores)}, self.now,
                           all(self.done), self.messages)

    def _poll(self, h: int, timer: bool = False) -> None:
        core = self.cores[h]
        if timer and self.now < self.timer[h]:
            return  # a superseded timer
        blk = self.blk
        for act in core.poll(self.now):
            if isinstance(act, blk.PublishBlock):
                self.out_seq[h] += 1
                payload = wire.encode_block(h, act.to, act.k, self.out_seq[h], act.x)
                self._send(h, act.to, payload)
            elif isinstance(act, blk.BlockStep):
                own = core.own
                self.X[act.k, own] = act.x
                self.Z[act.k, own] = act.z
                self.U[act.k, own] = act.u
                self.RUN[act.k, own] = act.running
            elif isinstance(act, blk.Token):
                for g, other in enumerate(self.cores):
                    if g != h and act.agent - 1 in set(other.ghosts.tolist()):
                        self.at(self.now + self.latency, other.on_token, act.agent - 1, act.alive,
                                self.now + self.latency)
            elif isinstance(act, (Done, blk.BlockExit, Stalled, Failed)):
                self.done[h] = isinstance(act, (Done, blk.BlockExit))
                if isinstance(act, (Stalled, Failed)):
                    raise AssertionError(act.detail)
        if core.deadline < math.inf:
            self.timer[h] = core.deadline
            self.at(core.deadline, self._poll, h, True)

    def _send(self, a: int, b: int, payload: bytes) -> None:
        self.messages += 1
        if self.loss and self.rng.random() < self.loss:
            return
        copies = 2 if self.dup and self.rng.random() < self.dup else 1
        for _ in range(copies):
            delay = self.latency + self.rng.expovariate(1.0 / self.jitter)
            self.at(self.now + delay, self._deliver, a, b, payload)

    def _deliver(self, a: int, b: int, payload: bytes) -> None:
        core = self.cores[b]
        rows = core.recv_ids.get(a)
        if rows is None:
            core.drops.drop("not_neighbour", f"host {a}")
            return
        try:
            f = wire.decode_block(payload, key_from=a, key_to=b, rows=rows.size, dim=core.p)
        except WireError as e:
            core.drops.drop_error(e)
            return
        msg = self.blk.BlockMsg(f["sender"], f["to"], f["k"], f["seq"], f["inc"], f["x"])
        if core.on_block(msg):
            self._poll(b)
