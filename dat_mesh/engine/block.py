"""An agent host's lock-step round engine, with no I/O: one process, a block of agents.

A host runs the agents of its block (``run.hosts``) as rows of the simulator's compiled
kernels (:func:`dat_mesh.model.kernels.compiled`): round k is one :func:`~dat_mesh.model.kernels.couple_edges`
pass (the coupling sums of eq. 5c / 6d / 24d) and one :func:`~dat_mesh.model.kernels.advance_rows`
pass (the law, eq. 5 / 6 + 8 / 24 + 25, then phi and x = z + phi of round k + 1, eq. 5b) over
the block's rows. Estimates between agents of the block stay in memory; those crossing to a
neighbouring host travel as ONE block message per neighbouring host per round
(``blk/<from>/<to>``: the x of the sender's boundary agents towards that host, round k).

Bits. The block's row space is its own agents (rows 0..m-1, ascending) followed by ghost rows,
one per external neighbour (ascending), which hold the x a neighbouring host sent for the
round. The coupling runs over the live edges of the whole graph in the simulator's order
(sorted (a, b), :meth:`~dat_mesh.model.graph.Topology.sorted_edges`) restricted to those touching a
row of the block: restriction keeps the order, so every own row receives the same terms in
the same order as in the simulator, and the arithmetic is the simulator's compiled kernels.
Membership is the simulator's timeline (:mod:`dat_mesh.spec.membership`), a fresh rejoin's state
is :func:`~dat_mesh.model.laws.fresh_z0` of its new incarnation, so a block equals the simulator
to the bit.

Round k completes when the round-k block messages of every neighbouring host that has a live
edge into the block are in (and the round-k control values of its running targets, when they
come from outside); then all rows step at once. The protocol rules are the one-agent core's
(:mod:`dat_mesh.engine.lockstep`, shared from there): the estimate window, the sequence guard
per sending host, equivocation, the re-send back-off, answers to a host left behind, the
``run.death_grace`` rule on liveliness tokens (per external agent),
the stall timeout and its detail. A leave of one agent of the block drops its row from the
coupling at its round and withdraws its token (``Token``); its rejoin brings the row back and
declares the token again. A crash or freeze acts on the host process: the scenario refuses
one that does not name a whole block (:mod:`dat_mesh.spec.scenario`); the core exits at it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dat_mesh.engine.lockstep import (
    EST_AHEAD,
    EXIT_WAIT,
    INFINITY,
    RESEND_AFTER,
    SERVE_EVERY,
    Backoff,
    Done,
    Failed,
    Phase,
    Stalled,
    _stall_detail,
)
from dat_mesh.model import kernels, laws
from dat_mesh.model.signals import PhiClock
from dat_mesh.protocol import wire
from dat_mesh.spec import injection as inj
from dat_mesh.spec.membership import Membership, apply_transition, rejoin_z, schedule
from dat_mesh.spec.scenario import Scenario

#: Controls computed from the plan this many rounds at a time (``local_controls``).
CTRL_CHUNK = 256


# ------------------------------------------------------------------------- actions
@dataclass(frozen=True)
class PublishBlock:
    """Publish to host ``to`` the x of our boundary agents towards it (rows of
    :attr:`BlockCore.send_ids` [to]) of round k (``resend``: a copy again)."""

    to: int
    k: int
    x: np.ndarray  # (len(send_ids[to]), p)
    resend: bool = False


@dataclass(frozen=True)
class BlockStep:
    """Round k computed for the block's rows (arrays (m, p), rows in :attr:`BlockCore.own`
    order); ``running`` / ``live`` (m,) say which rows integrated and which counted."""

    k: int
    x: np.ndarray
    z: np.ndarray
    phi: np.ndarray
    u: np.ndarray
    d: np.ndarray
    est: np.ndarray | None
    xhat: np.ndarray | None
    running: np.ndarray
    live: np.ndarray


@dataclass(frozen=True)
class Token:
    """Declare (``alive``) or withdraw agent ``agent``'s (1-based) liveliness token."""

    agent: int
    alive: bool
    k: int


@dataclass(frozen=True)
class BlockExit:
    """Every agent of the block is out at round k (leave, crash, freeze)."""

    k: int
    kinds: tuple[str, ...]


BlockAction = PublishBlock | BlockStep | Token | BlockExit | Stalled | Failed | Done


@dataclass(frozen=True)
class BlockMsg:
    """A decoded block message: host ``sender``'s boundary x towards us for round k."""

    sender: int
    to: int
    k: int
    seq: int
    inc: int
    x: np.ndarray  # (rows, p)


def host_index(blocks: list[list[int]], n: int) -> np.ndarray:
    """(n,) host of every agent (0-based agents)."""
    out = np.full(n, -1, np.int64)
    for h, ids in enumerate(blocks):
        out[np.asarray(ids, np.int64) - 1] = h
    return out


def boundary(sc: Scenario, blocks: list[list[int]]) -> dict[tuple[int, int], np.ndarray]:
    """(a, b) -> the 0-based agents of host a with a neighbour in host b, ascending: the rows
    of every block message a -> b. The same for sender and receiver (one graph)."""
    n = sc.network.agents
    host = host_index(blocks, n)
    e = sc.topology().edges
    out: dict[tuple[int, int], set[int]] = {}
    for a, b in e:
        ha, hb = int(host[a]), int(host[b])
        if ha != hb:
            out.setdefault((ha, hb), set()).add(int(a))
            out.setdefault((hb, ha), set()).add(int(b))
    return {k: np.array(sorted(v), np.int64) for k, v in out.items()}


@dataclass
class BlockCore:
    """The lock-step decisions of host ``host`` (0-based) over its block of agents.

    ``state`` is the block's law state (rows in ``blocks[host]`` order); ``local_controls``:
    the control-channel input d of the block's targets is the scenario's plan evaluated here
    (the injection module's arithmetic, the simulator's bits), otherwise it comes by
    :meth:`on_control` and a round waits for it."""

    sc: Scenario
    host: int
    blocks: list[list[int]]
    state: laws.LawState
    local_controls: bool = True
    telemetry: bool = True
    drops: wire.DropCounter = field(default_factory=wire.DropCounter)
    guard: wire.SequenceGuard = field(default_factory=wire.SequenceGuard)

    def __post_init__(self) -> None:
        sc = self.sc
        self.kc = kernels.compiled()
        n, self.p, self.h, self.K = sc.network.agents, sc.signals.dim, sc.run.dt, sc.n_rounds
        self.n = n
        self.params = sc.law_params()
        self.topo = sc.topology()
        self.hostof = host_index(self.blocks, n)
        self.own = np.asarray(self.blocks[self.host], np.int64) - 1
        m = self.m = self.own.size
        bnd = boundary(sc, self.blocks)
        self.peers = sorted(b for (a, b) in bnd if a == self.host)  # neighbouring hosts
        self.send_ids = {b: bnd[(self.host, b)] for b in self.peers}
        self.recv_ids = {b: bnd[(b, self.host)] for b in self.peers}
        ghosts = np.array(sorted({int(j) for b in self.peers for j in self.recv_ids[b]}), np.int64)
        self.ghosts = ghosts
        self.local = np.full(n, -1, np.int64)
        self.local[self.own] = np.arange(m)
        self.local[ghosts] = m + np.arange(ghosts.size)
        self.send_rows = {b: self.local[self.send_ids[b]] for b in self.peers}
        self.recv_rows = {b: self.local[self.recv_ids[b]] for b in self.peers}
        self.rows = np.arange(m)
        # the block's arrays: x over own + ghost rows; own rows first (a C-contiguous view)
        p = self.p
        self.x_all = np.zeros((m + ghosts.size, p))
        self.S_all = np.zeros_like(self.x_all)
        self.x_own = self.x_all[:m]
        self.phi = np.zeros((m, p))
        self.u = np.zeros((m, p))
        self.est_out = np.zeros((m, p))
        self.d = np.zeros((m, p))
        self.st = laws.work_arrays(self.params, self.state)
        self.xi = np.zeros(max(1, self.params.s))
        self.phi_clock = PhiClock(sc.reference_bank().subset(self.own.tolist()), self.h, self.kc)
        self.sw, self.width = self.params.sw, float(self.params.width)
        self.plan = inj.resolve(sc)
        targets = np.zeros(n, bool)
        for r in self.plan:
            targets[r.targets] = True
        self.targets = targets[self.own]
        self._ctrl_k0 = -1
        self._ctrl_buf = np.zeros((CTRL_CHUNK, n, p))
        self.ctrl: dict[int, dict[int, np.ndarray]] = {}  # external controls: k -> row -> d
        self.schedule = schedule(sc)
        self.ti = 0
        self.mem = Membership(np.ones(n, bool), np.ones(n, bool), np.zeros(n, int))
        self.k = 0
        self.inbox: dict[int, dict[int, np.ndarray]] = {b: {} for b in self.peers}
        self.alive: set[int] = set()
        self.dead: set[int] = set()
        self.gone: dict[int, float] = {}
        self.history: dict[int, np.ndarray] = {}  # round -> our x_own of that round (copy)
        self.owed: dict[int, set[int]] = {}  # host -> rounds it is stuck at, behind us
        self.answered: dict[tuple[int, int], float] = {}
        self.msgs = {"blk_in": 0, "ctrl_in": 0, "resent": 0}
        self.detail = ""
        self.phase = Phase.ROUND
        self.begun = False
        self.deadline = INFINITY
        self._back = Backoff(0.0, 0.0)
        self._exit: tuple[int, tuple[str, ...], float] | None = None
        self._edges()
        # round 0's phi and x (the simulator's first call)
        self.phi_clock.into(0, self.st.z, self.phi, self.x_own)
        self._bind()

    # ------------------------------------------------------------ the kernels
    def _bind(self) -> None:
        kc = self.kc
        self._couple = kernels.bind(kc.couple_edges, self.x_all, self.ea, self.eb, self.sw,
                                    self.width, self.S_all, True)
        self._io = kernels.RoundIO(self.S_all[:self.m], self.d, self.u, self.est_out)
        self._frame = kernels.Frame(self.phi, self.x_own)
        self._running = np.ones(self.m, np.bool_)
        self._advance = kernels.bind(kc.advance_rows, self.params.law.code, self.params.gains,
                                     self.st, self._io, self._running, self.h, True, self.xi,
                                     self.phi_clock.rotor(), 1, False, self._frame)

    def _edges(self) -> None:
        """The live edges touching the block, in the simulator's order, in local rows; which
        hosts a round waits for. Dead external agents (the token rule) count as not live."""
        live = self.mem.live.copy()
        if self.dead:
            live[list(self.dead)] = False
        ea, eb = self.topo.sorted_edges(live)
        keep = (self.hostof[ea] == self.host) | (self.hostof[eb] == self.host)
        ea, eb = ea[keep], eb[keep]
        self.ea = np.ascontiguousarray(self.local[ea], np.int32)
        self.eb = np.ascontiguousarray(self.local[eb], np.int32)
        ext = np.concatenate([ea[self.hostof[ea] != self.host], eb[self.hostof[eb] != self.host]])
        self.need = sorted({int(h) for h in self.hostof[ext]})

    # ------------------------------------------------------------ events
    def on_block(self, msg: BlockMsg, key: str | None = None) -> bool:
        """A decoded block message (sender and recipient already checked against the key, the
        shape against :attr:`recv_ids`); True when accepted, else counted as a drop."""
        b = msg.sender
        if b not in self.inbox or msg.to != self.host:
            self.drops.drop("not_neighbour", f"host {b}", key)
            return False
        if msg.k < self.k and msg.k in self.history and self._stuck_at(b, msg.k):
            self.owed.setdefault(b, set()).add(msg.k)  # b is behind and may lack our round
        # a round we are past is a copy crossing (re-sends, answers): nothing to store
        lo, hi = self.k, self.k + EST_AHEAD
        if not lo <= msg.k <= hi:
            out = "late" if msg.k < lo else "window"
            self.drops.drop(out, f"host {b} round {msg.k} (at round {self.k})", key)
            return False
        reason = self.guard.check(("blk", b), msg.k, msg.seq, msg.inc)
        if reason == "stale" and self.k <= msg.k and msg.k not in self.inbox[b]:
            reason = None  # reordered behind the sender's next round, and still needed
        if reason is not None:
            self.drops.drop(reason, f"host {b} round {msg.k}", key)
            return False
        prev = self.inbox[b].get(msg.k)
        if prev is not None and not np.array_equal(prev, msg.x):
            self.drops.drop("equivocation", f"host {b} round {msg.k}", key)
            return False
        self.msgs["blk_in"] += 1
        if msg.k >= self.k and prev is None:
            self.inbox[b][msg.k] = msg.x
        return True

    def _stuck_at(self, b: int, k: int) -> bool:
        newest = self.guard.newest(("blk", b))
        return newest is None or newest[1] <= k

    def on_control(self, agent: int, k: int, d: np.ndarray, key: str | None = None) -> bool:
        """A control value of round k for agent ``agent`` (1-based) of this block."""
        row = int(self.local[agent - 1]) if 1 <= agent <= self.n else -1
        if not 0 <= row < self.m or not self.targets[row]:
            self.drops.drop("not_target", f"agent {agent}", key)
            return False
        if k < self.k:
            self.drops.drop("stale", f"control round {k}", key)
            return False
        self.ctrl.setdefault(k, {})[row] = np.asarray(d, float)
        self.msgs["ctrl_in"] += 1
        return True

    def on_token(self, j: int, alive: bool, now: float) -> None:
        """External agent j's (0-based) token appeared or vanished at ``now``."""
        if alive:
            self.alive.add(j)
            self.gone.pop(j, None)
            if j in self.dead:
                self.dead.discard(j)
                self._edges()
            return
        self.alive.discard(j)
        if self.local[j] >= self.m and self.mem.live[j]:
            self.gone.setdefault(j, now)

    def _bury(self, now: float) -> None:
        changed = False
        for j, since in list(self.gone.items()):
            if now - since >= self.sc.run.death_grace:
                del self.gone[j]
                if self.mem.live[j] and j not in self.alive:
                    self.dead.add(j)
                    changed = True
                    self.detail = f"agent {j + 1} of host {self.hostof[j]} lost at round {self.k}"
        if changed:
            self._edges()

    def missing_peers(self) -> list[int]:
        """Before round 0: external neighbours (1-based) whose token is not up yet."""
        live = self.mem.live
        return [int(j) + 1 for j in self.ghosts if live[j] and int(j) not in self.alive]

    # ------------------------------------------------------------ the engine
    def poll(self, now: float) -> list[BlockAction]:
        """Advance as far as the inputs in hand allow; the actions in order (see
        :meth:`dat_mesh.engine.lockstep.LockstepCore.poll`)."""
        out: list[BlockAction] = self._answers(now) if self.owed else []
        if self.gone:
            self._bury(now)
        if not self.begun:
            self.begun = True
            self._begin_round(now, out)
        while self.phase is Phase.ROUND:
            if not self._try_step(out):
                self._wait_round(now, out)
                break
            self._begin_round(now, out)
        if self.phase is Phase.EXITING:
            self._wait_exit(now, out)
        if self.phase is Phase.SERVING:
            self._serve(now, out)
        if self.phase is Phase.FINISHED:
            self.deadline = INFINITY
        elif self.gone:
            self.deadline = min(self.deadline, min(self.gone.values()) + self.sc.run.death_grace)
        return out

    def _begin_round(self, now: float, out: list[BlockAction]) -> None:
        k = self.k
        if k >= self.K:
            self.phase = Phase.SERVING
            self._back = Backoff(now, now)
            out.append(Done(k))
            return
        if self.ti < len(self.schedule) and self.schedule[self.ti].k <= k:
            self._transitions(k, out)
            if self.phase is not Phase.ROUND:
                return
        x = self.x_own.copy()
        self.history[k] = x
        self._trim_history(k)
        for b in self.peers:
            out.append(PublishBlock(b, k, x[self.send_rows[b]]))
        self._back = Backoff(now, now)

    def _transitions(self, k: int, out: list[BlockAction]) -> None:
        """The membership events of round k: the simulator's, in its order."""
        fresh = False
        mine: list[str] = []
        while self.ti < len(self.schedule) and self.schedule[self.ti].k <= k:
            tr = self.schedule[self.ti]
            self.ti += 1
            old = self.mem
            self.mem = apply_transition(old, tr)
            for a in tr.agents:
                row = int(self.local[a])
                if not 0 <= row < self.m:
                    continue
                if tr.kind in ("leave", "crash", "freeze") and old.running[a]:
                    mine.append(tr.kind)
                    out.append(Token(int(a) + 1, False, k))
                elif tr.kind == "rejoin" and not old.running[a]:
                    out.append(Token(int(a) + 1, True, k))
                    if tr.state == "fresh":
                        self._fresh(row, int(a), int(self.mem.incarnation[a]))
                        fresh = True
        self._running[:] = self.mem.running[self.own]
        if fresh:  # fresh states: x again, with phi of this round (the simulator's fix-up)
            self.phi_clock.last = None
            self.phi_clock.into(k, self.st.z, self.phi, self.x_own)
        self._edges()
        if not self._running.any() and mine:
            self.phase = Phase.EXITING
            self._exit = (k, tuple(mine), INFINITY)
            self._back = Backoff(0.0, 0.0)

    def _fresh(self, row: int, agent: int, inc: int) -> None:
        z0 = rejoin_z(self.sc, agent, inc)[None]
        new = laws.work_arrays(self.params, laws.initial_state(self.params, z0))
        for name in ("z", "w", "zhat", "dh"):
            getattr(self.st, name)[row] = getattr(new, name)[0]

    def _controls(self, k: int) -> bool:
        """d of round k into self.d; False when an external control is still awaited."""
        if not self.targets.any():
            return True
        if self.local_controls:
            c = k - self._ctrl_k0
            if self._ctrl_k0 < 0 or not 0 <= c < CTRL_CHUNK:
                self._ctrl_k0 = k
                inj.dense(self.plan, np.arange(k, k + CTRL_CHUNK) * self.h, self.n, self.p,
                          out=self._ctrl_buf)
                c = 0
            self.d[:] = self._ctrl_buf[c][self.own]
            return True
        got = self.ctrl.get(k, {})
        want = np.flatnonzero(self.targets & self._running)
        if any(int(r) not in got for r in want):
            return False
        self.d[:] = 0.0
        for r, v in self.ctrl.pop(k, {}).items():
            self.d[r] = v
        return True

    def _try_step(self, out: list[BlockAction]) -> bool:
        k = self.k
        for b in self.need:
            if k not in self.inbox[b]:
                return False
        if not self._controls(k):
            return False
        return self._step(k, out)

    def _step(self, k: int, out: list[BlockAction]) -> bool:
        """Round k of every row: the ghost rows of each host whose round-k block is in take
        it (in lock-step every one is), the coupling, the law; the round's actions."""
        for b in self.need:
            x = self.inbox[b].get(k)
            if x is not None:
                self.x_all[self.recv_rows[b]] = x
        st = self.st
        pre = (st.z.copy(), st.zhat + self.phi if self.params.law.observer == "eso" else None) \
            if self.telemetry else None
        x_k = self.x_own.copy() if self.telemetry else None
        phi_k = self.phi.copy() if self.telemetry else None
        self._couple(self.x_all, self.ea, self.eb, self.sw, self.width, self.S_all, True)
        self._adjust(k)
        self._advance(self.params.law.code, self.params.gains, st, self._io, self._running,
                      self.h, True, self.xi, self.phi_clock.rotor(), k + 1, False, self._frame)
        self.phi_clock.last = k + 1
        if not np.isfinite(self.x_own).all():
            self.detail = f"host {self.host}: state became non-finite at round {k}"
            out.append(Failed(k, self.detail))
            self.phase = Phase.FINISHED
            return False
        if pre is not None:
            assert x_k is not None and phi_k is not None
            obs = self.params.law.observer
            out.append(BlockStep(k, x_k, pre[0], phi_k, self.u.copy(), self.d.copy(),
                                 self.est_out.copy() if obs is not None else None, pre[1],
                                 self._running.copy(), self.mem.live[self.own]))
        for b in self.peers:
            self.inbox[b].pop(k - 1, None)
            self.inbox[b].pop(k, None)
        self.k = k + 1
        return True

    def _adjust(self, k: int) -> None:
        """Between the coupling and the law of round k (lock-step: nothing to adjust)."""

    def _wait_round(self, now: float, out: list[BlockAction]) -> None:
        if self.phase is not Phase.ROUND:
            return
        k, b = self.k, self._back
        if now - b.start >= self.sc.run.stall_timeout:
            waiting = tuple(int(j) + 1 for h in self.need if k not in self.inbox[h]
                            for j in self.recv_ids[h] if self.mem.live[j])
            ctrl = bool(not self.local_controls and self.targets.any())
            self.detail = _stall_detail(k, self.sc.run.stall_timeout, waiting, ctrl)
            self.phase = Phase.FINISHED
            self.deadline = INFINITY
            out.append(Stalled(k, waiting, ctrl, self.detail))
            return
        if b.due(now):
            self._resend(k, out)
            b.sent(now)
        self.deadline = min(b.last_send + b.gap, b.start + self.sc.run.stall_timeout)

    def _resend(self, k: int, out: list[BlockAction]) -> None:
        """Round k again (and k-1 before it) to the hosts we still wait for."""
        for b in self.need:
            if k in self.inbox[b]:
                continue
            for r in (k - 1, k):
                if r in self.history:
                    out.append(PublishBlock(b, r, self.history[r][self.send_rows[b]], True))
        self.msgs["resent"] += 1

    def _answers(self, now: float) -> list[BlockAction]:
        """Our round m again to a host stuck at m, at most once per RESEND_AFTER (one message
        to that host only: block messages have one recipient, so answers cannot echo)."""
        out: list[BlockAction] = []
        for b, rounds in self.owed.items():
            for m in sorted(rounds):
                if m in self.history and now - self.answered.get((b, m), -INFINITY) >= RESEND_AFTER:
                    self.answered[(b, m)] = now
                    out.append(PublishBlock(b, m, self.history[m][self.send_rows[b]], True))
        self.owed.clear()
        return out

    def _trim_history(self, k: int) -> None:
        floor = k - 1
        for b in self.peers:
            nw = self.guard.newest(("blk", b))
            floor = min(floor, nw[1] if nw is not None else 0)
        for r in [r for r in self.history if r < floor]:
            del self.history[r]
            for b in self.peers:
                self.answered.pop((b, r), None)

    def _wait_exit(self, now: float, out: list[BlockAction]) -> None:
        """All agents out at round k: wait until every neighbouring host that runs has
        published round k (none still needs our k - 1), answering meanwhile."""
        assert self._exit is not None
        k, kinds, until = self._exit
        if until == INFINITY:
            until = now + EXIT_WAIT
            self._exit = (k, kinds, until)
        behind = [b for b in self.peers if self._behind(b, k)]
        if not behind or now >= until:
            self.phase = Phase.FINISHED
            self.detail = f"{kinds[0]} at round {k}"
            out.append(BlockExit(k, kinds))
            return
        if now >= self._back.last_send + RESEND_AFTER and k - 1 in self.history:
            for b in behind:
                out.append(PublishBlock(b, k - 1, self.history[k - 1][self.send_rows[b]], True))
            self._back.last_send = now
        self.deadline = min(self._back.last_send + RESEND_AFTER, until)

    def _behind(self, b: int, k: int) -> bool:
        if not self.mem.running[np.asarray(self.blocks[b]) - 1].any():
            return False
        nw = self.guard.newest(("blk", b))
        return nw is not None and nw[1] < k

    def _serve(self, now: float, out: list[BlockAction]) -> None:
        b = self._back
        last = max(self.history) if self.history else None
        if now >= b.last_send + SERVE_EVERY and last is not None:
            for h in self.peers:
                out.append(PublishBlock(h, last, self.history[last][self.send_rows[h]], True))
            b.last_send = now
        self.deadline = b.last_send + SERVE_EVERY


def initial_block_state(sc: Scenario, rows: np.ndarray) -> laws.LawState:
    """The block's initial law state: the simulator's initial state, rows of the block."""
    from dat_mesh.spec.membership import initial_z

    params = sc.law_params()
    z = np.ascontiguousarray(initial_z(sc)[rows])
    return laws.initial_state(params, z)
