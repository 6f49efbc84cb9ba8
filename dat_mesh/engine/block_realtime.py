"""An agent host's real-time ticker, with no I/O: time-triggered rounds of a block of agents.

The lock-step block core (:class:`dat_mesh.engine.block.BlockCore`) steps round k when the
round-k block messages of its neighbouring hosts are in. This core steps it on the wall
clock, as one-agent real-time processes do (:mod:`dat_mesh.engine.realtime`), but for the
whole block at once (the issue's aim: at h = 1 ms six agent processes cost the machine more
CPU per tick than it has, a host pays one wake-up, one kernel pass and one message per
neighbouring host per tick):

- round k is due at ``epoch + k h`` on the host's clock (drift-free: a late round does not
  move the ones after it). A poll before that computes nothing;
- the receive deadline (Kopetz's time-triggered rounds): a due round whose neighbouring
  hosts' round-k blocks are not all in waits for them until :data:`RT_WAIT` h after it was
  first found due, then goes on without them; the ghost rows of a host whose block is missing
  keep the newest x taken from it (a zero-order hold), and a block that arrives after its
  round was computed is taken as that host's newest x (``late``). A round whose blocks all
  came computes exactly the simulator's step, so a run whose messages are all on time has the
  simulator's bits (``tests/sim/test_hosts.py``);
- pairing (``run.compensate``, on by default): the late block's round is coupled once more,
  exactly: what our rows should have received at that round from that host's edges, less
  what the held x gave them, is owed and paid into the next rounds' coupling (at most
  ``DEBT_MAX`` per component a round). The other end coupled our exact x of that round (it
  had our block), so both ends' terms of the round become equal and opposite again and
  sum(u_i) = 0 over the graph holds whatever was late;
- a poll that finds several rounds due computes them all (a catch-up), each waiting for its
  inputs only while the catch-up gains on the clock (the one-agent core's rule);
- every round's x(k + 1) goes to the neighbouring hosts as soon as round k is computed, so
  their round k + 1 finds it there, a tick ahead.

Membership (leave, rejoin, crash, freeze, partition) is not carried by this core yet: the
scenario refuses events in a real-time run of agent hosts. The token rule (a neighbouring
host's agent whose token is down longer than ``run.death_grace`` is out of the coupling)
and the arithmetic (the simulator's compiled kernels) are the lock-step block core's.

A driver calls :meth:`RealtimeBlockCore.start` with the epoch on the clock it passes to
:meth:`poll`; :attr:`deadline` is when the next round is due, or, while a round waits, its
receive deadline.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from dat_mesh.engine.block import BlockAction, BlockCore, BlockMsg
from dat_mesh.engine.lockstep import INFINITY, Phase, Stalled, _stall_detail
from dat_mesh.engine.realtime import DEBT_MAX, DUE_EPS, RT_WAIT

#: Rounds a held ghost value is kept for, so that its block, arriving late, can still pair it.
PAIR_ROUNDS = 100


@dataclass
class RealtimeBlockCore(BlockCore):
    """The real-time decisions of host ``host`` over its block (see the module)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        assert self.local_controls, "a host evaluates its block's control inputs itself"
        self.epoch: float | None = None
        self.rt_wait = RT_WAIT * self.h
        self._now = 0.0
        self._until = INFINITY
        self._wait_from: tuple[int, float] | None = None  # (round, when first found due)
        self._late_seen = INFINITY
        self._waited = -1
        self.held = {b: -1 for b in self.peers}  # host -> the round its ghost rows hold
        #: rounds computed; of them catch-ups (the next one was due too), at the receive
        #: deadline without a host's block; blocks taken after their round (``late``)
        self.rt = {"ticks": 0, "catchup": 0, "deadline": 0, "late": 0, "paired": 0}
        self.waiting = False  # the round due waits for a host's block (until :attr:`deadline`)
        self.pair = self.sc.run.compensate
        #: (host, round) -> the x its ghost rows held when that round went on without its block
        self.used: dict[tuple[int, int], np.ndarray] = {}
        self._used_order: deque[tuple[int, int]] = deque()
        self.debt = np.zeros((self.m, self.p))  # coupling owed to our rows (see _pair_late)
        self._x_tmp = np.zeros_like(self.x_all)
        self._S_tmp = np.zeros_like(self.S_all)

    def start(self, epoch: float) -> None:
        """The run's epoch on the driver's clock: round k is due at epoch + k h."""
        if self.epoch is None:
            self.epoch = epoch
            self.deadline = epoch

    def due_at(self, k: int) -> float:
        assert self.epoch is not None
        return self.epoch + k * self.h

    def poll(self, now: float) -> list[BlockAction]:
        if self.epoch is None:  # not started: nothing is due
            self.deadline = INFINITY
            return []
        self._now = now
        self.waiting = False
        return super().poll(now)

    def on_block(self, msg: BlockMsg, key: str | None = None) -> bool:
        b = msg.sender
        if (self.epoch is not None and b in self.inbox and msg.to == self.host
                and self.held[b] < msg.k < self.k):
            # its round went on without it: it is this host's newest x from here on
            reason = self.guard.check(("blk", b), msg.k, msg.seq, msg.inc)
            if reason is not None:
                self.drops.drop(reason, f"host {b} round {msg.k}", key)
                return False
            if self.pair:
                self._pair_late(b, msg.k, msg.x)
            self.x_all[self.recv_rows[b]] = msg.x
            self.held[b] = msg.k
            self.rt["late"] += 1
            self.msgs["blk_in"] += 1
            return True
        return super().on_block(msg, key)

    def _try_step(self, out: list[BlockAction]) -> bool:
        k, now, h = self.k, self._now, self.h
        due = self.due_at(k)
        if now < due - DUE_EPS * h:
            self._until = due
            return False
        missing = [b for b in self.need if k not in self.inbox[b]]
        if any(self.held[b] < 0 for b in missing):
            # nothing taken from that host yet: its ghost rows hold no x of it to go on with,
            # so the round waits for it (the start: every host publishes its round 0 when the
            # epoch comes), re-sending ours to it (a lost first block is the one a real-time
            # host re-sends), until the stall timeout
            if now - due >= self.sc.run.stall_timeout:
                waiting = tuple(int(j) + 1 for b in missing if self.held[b] < 0
                                for j in self.recv_ids[b] if self.mem.live[j])
                self.detail = _stall_detail(k, self.sc.run.stall_timeout, waiting, False)
                self.phase = Phase.FINISHED
                out.append(Stalled(k, waiting, False, self.detail))
                return False
            back = self._back
            if back.due(now):
                self._resend(k, out)
                back.sent(now)
            self._until = min(back.last_send + back.gap, due + self.sc.run.stall_timeout)
            self.waiting = True
            return False
        if missing:
            if self._wait_from is None or self._wait_from[0] != k:
                # wait when on time, or in a catch-up that gains on the clock (a round found
                # due later than the one before it, which had to wait, goes on at once)
                late = now - due
                losing = late > self._late_seen and self._waited == k - 1
                self._late_seen = late
                self._wait_from = (k, now if late <= self.rt_wait or not losing else -INFINITY)
            until = self._wait_from[1] + self.rt_wait
            if now < until - DUE_EPS * h:
                self._waited = k
                self._until = until
                self.waiting = True
                return False
            self.rt["deadline"] += 1
        self._controls(k)
        for b in self.need:
            if k in self.inbox[b]:
                self.held[b] = k
            elif self.pair:  # what it goes on with, for the block's late arrival
                self.used[(b, k)] = self.x_all[self.recv_rows[b]].copy()
                self._used_order.append((b, k))
        while self._used_order and self._used_order[0][1] < k - PAIR_ROUNDS:
            self.used.pop(self._used_order.popleft(), None)
        if not self._step(k, out):
            return False
        self.rt["ticks"] += 1
        if now >= self.due_at(k + 1) - DUE_EPS * h:
            self.rt["catchup"] += 1
        return True

    def _pair_late(self, b: int, r: int, x: np.ndarray) -> None:
        """Host b's block of round r came after round r went on with its held x: what our
        rows should have received from b's edges at round r, less what they did, is owed to
        them. Host b coupled our exact x(r) (it had our block): paying the difference makes
        both ends' terms of round r equal and opposite again, so sum(u_i) = 0 over the graph
        holds whatever was late (the pairing of the one-agent core, for a block)."""
        held = self.used.pop((b, r), None)
        own = self.history.get(r)
        if held is None or own is None:
            return
        xt, St = self._x_tmp, self._S_tmp
        xt[:] = self.x_all
        xt[:self.m] = own
        rows = self.recv_rows[b]
        xt[rows] = held
        self._couple(xt, self.ea, self.eb, self.sw, self.width, St, True)
        before = St[:self.m].copy()
        xt[rows] = x
        self._couple(xt, self.ea, self.eb, self.sw, self.width, St, True)
        self.debt += St[:self.m] - before
        self.rt["paired"] += 1

    def _adjust(self, k: int) -> None:
        """The owed coupling, at most DEBT_MAX per component a round (one term's worth)."""
        d = self.debt
        if d.any():
            pay = np.clip(d, -DEBT_MAX, DEBT_MAX)
            self.S_all[:self.m] += pay
            d -= pay

    def _wait_round(self, now: float, out: list[BlockAction]) -> None:
        # no stall timeout and no re-sends: a round goes on at its deadline, a host that is
        # gone is the token rule's
        if self.phase is Phase.ROUND:
            self.deadline = self._until
