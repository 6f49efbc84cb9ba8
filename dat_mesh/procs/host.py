"""An agent host: one OS process running a block of agents (``dat-mesh-agent --id 1-250``).

The decisions are :class:`dat_mesh.engine.block.BlockCore`'s (no I/O): the block's rows step
with the simulator's compiled kernels, estimates between agents of the block stay in
memory, and those crossing to a neighbouring host travel as one block message per
neighbouring host per round on ``blk/<from>/<to>``. This driver carries out the core's
actions over zenoh, as :class:`dat_mesh.procs.agent.Agent` does for one agent:

- a neighbouring host's block message is authenticated (its pair key ``host-<b>`` >
  ``host-<h>``) and decoded on zenoh's delivery thread of its subscription, fed to the core
  and the core polled under one lock (a delivery thread that finds the lock taken leaves
  the message in an inbox for the holder), so a round completes and the next block
  messages leave without waking the event loop; the loop keeps the timers (re-sends, the
  stall timeout), liveliness, commands and status;
- each hosted agent keeps its identity and its liveliness token ``alive/agent/<i>``,
  declared by the host; a scheduled leave of one agent withdraws its token at its round
  and its rejoin declares it again (the core's ``Token`` actions);
- every round's rows for the whole block go into the host's record (its segment, a batch
  of float64 arrays at a time); ``htel/<h>`` carries one sampled round at most
  :data:`~dat_mesh.engine.telemetry.HOST_SAMPLE_EVERY` apart (progress), status goes as
  ``hstatus/<h>`` (the agents it has out);
- a crash or freeze drill acts on the process, hence on the whole block: the host pauses at
  the round and waits for the supervisor's signal.

The block's control-channel inputs are the scenario's injection plan evaluated here (the
injection module's arithmetic, the same values the injector computes and the simulator
uses): the injector process serves one-agent processes only.

A host may import numba (the compiled kernels); a one-agent process must not
(``tests/test_layers.py`` checks both).
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import os
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dat_mesh.engine import block as blk
from dat_mesh.engine import lockstep as ls
from dat_mesh.engine.block_realtime import RealtimeBlockCore
from dat_mesh.engine.commands import CommandGate
from dat_mesh.engine.journal import Journal
from dat_mesh.engine.telemetry import HOST_SAMPLE_EVERY, Sampler
from dat_mesh.engine.tokens import TokenBook
from dat_mesh.errors import DatMeshError, RuntimeFailure, WireError
from dat_mesh.net.transport import Token, Transport
from dat_mesh.procs.driving import RT_GC_THRESHOLD, LockstepDriving
from dat_mesh.procs.lateness import Lateness
from dat_mesh.procs.segments import SegmentSink, process_sink, pumping
from dat_mesh.protocol import identity as ident
from dat_mesh.protocol import wire
from dat_mesh.protocol.auth import INSECURE, Keyring
from dat_mesh.protocol.channels import RunChannels
from dat_mesh.protocol.keyexpr import RunKeys
from dat_mesh.spec.scenario import Scenario

log = logging.getLogger("dat_mesh.host")

#: A telemetry batch holds at most this many bytes of arrays (and TEL_BATCH rounds), and
#: waits at most TEL_MAX_AGE [s] to be sent.
TEL_BYTES = 512 * 1024
TEL_MAX_AGE = 0.05
STATUS_EVERY = 1000  # rounds


@dataclass
class HostConfig:
    host: int  # 0-based
    run: str
    scenario: Scenario
    keyring: Keyring = field(default_factory=lambda: INSECURE)
    finish_timeout: float = 30.0
    peers_timeout: float = 60.0
    segments: Path | None = None  # where the record goes (None: streamed to the supervisor)


def host_of_range(sc: Scenario, ids: list[int]) -> int:
    """The host whose block is exactly ``ids`` (``--id 1-250``); a clear error otherwise."""
    blocks = sc.host_blocks()
    if blocks is None:
        raise DatMeshError(f"--id {ids[0]}-{ids[-1]}: the scenario has no agent hosts (set "
                           "run.hosts, e.g. --set run.hosts=4)")
    for h, b in enumerate(blocks):
        if b == sorted(ids):
            return h
    shown = ", ".join(f"{b[0]}-{b[-1]}" for b in blocks[:8])
    raise DatMeshError(f"--id {ids[0]}-{ids[-1]} is no host's block; the hosts hold {shown}")


class Host(LockstepDriving):
    """The host process's driver of a :class:`BlockCore`; :meth:`run` until the horizon."""

    def __init__(self, cfg: HostConfig, transport: Transport):
        sc = cfg.scenario
        blocks = sc.host_blocks()
        if blocks is None or not 0 <= cfg.host < len(blocks):
            raise DatMeshError(f"host {cfg.host}: the scenario has "
                               f"{0 if blocks is None else len(blocks)} hosts")
        self.cfg, self.sc, self.tr = cfg, sc, transport
        self.h = cfg.host
        self.keys = RunKeys(cfg.run)
        self.auth = cfg.keyring
        self.agents = blocks[self.h]
        self.drops = wire.DropCounter(f"host {self.h}")
        self.guard = wire.SequenceGuard()
        rows = np.asarray(self.agents) - 1
        self.realtime = sc.run.clock == "real-time"
        kind = RealtimeBlockCore if self.realtime else blk.BlockCore
        self.core = kind(sc, self.h, blocks, blk.initial_block_state(sc, rows),
                         drops=self.drops, guard=self.guard)
        self.epoch: float | None = None  # real time: the run's start epoch (wall time)
        self.lateness = Lateness()
        self.p = sc.signals.dim
        self.K = sc.n_rounds
        self.law = sc.law.kind
        self.fields = wire.host_tel_fields(self.law)
        m = self.core.m
        per_round = 8 * m * self.p * len(self.fields) + m
        self.tel_rows = max(1, min(wire.TEL_BATCH, TEL_BYTES // per_round))
        self._tel = {f: np.zeros((self.tel_rows, m, self.p)) for f in self.fields}
        self._tel_run = np.zeros((self.tel_rows, m), bool)
        self._tel_n = 0
        self._tel_k0 = 0
        self._tel_first = 0.0
        self.tel_seq = 0
        self.sampler: Sampler[int] = Sampler(HOST_SAMPLE_EVERY)  # htel/<h>: one round of the block
        self.journal = Journal(cfg.run, ident.host(self.h), 0)
        self.sink: SegmentSink | None = None
        self.blk_seq = 0
        self.seq = 0
        self.msgs = self.core.msgs
        self.msgs.update({"blk_out": 0, "tel_out": 0})
        self.blk_keys = {b: self.keys.blk(self.h, b) for b in self.core.peers}
        self.in_keys = {self.keys.blk(b, self.h): b for b in self.core.peers}
        self.rows_from = {b: int(self.core.recv_ids[b].size) for b in self.core.peers}
        self.agent_tokens: dict[int, Token] = {}  # our agents' tokens
        self.tokens = TokenBook()  # the other hosts' agents' tokens
        self.out: dict[int, int] = {}  # agents of the block out of the run -> their round
        self.state: wire.AgentState = "starting"
        self.detail = ""
        self.halt: tuple[wire.HaltCause, int] | None = None
        self.equivocators: set[int] = set()
        self.commands = CommandGate(who="an agent host (membership is scheduled)")
        self.started = asyncio.Event()
        self.stop_requested = asyncio.Event()
        self._lock = threading.Lock()
        self._inbox: deque[tuple] = deque()
        self._init_driving()  # the lock-step drive loop's state (procs/driving.py)

    # ---------------------------------------------------------------- messages
    def on_block_direct(self, key: str, payload: bytes, kind: str) -> None:
        """A neighbouring host's block message on zenoh's delivery thread: the tag first,
        then the bounded decode (sender and recipient against the key, the shape against
        the boundary), then into the core under the lock."""
        if kind != "put":
            return
        b = self.in_keys.get(key)
        try:
            if b is None:
                raise WireError("not_neighbour", f"{key} is no neighbouring host's key")
            f = wire.decode_block(self.auth.open(key, payload), key_from=b, key_to=self.h,
                                  rows=self.rows_from[b], dim=self.p)
        except WireError as e:
            self._inbox.append((self._drop_error, e, key, payload))
        else:
            msg = blk.BlockMsg(f["sender"], f["to"], f["k"], f["seq"], f["inc"], f["x"])
            self._inbox.append((self._take_block, msg, key, payload))
        self._combine()

    def _drop_error(self, e: WireError, key: str, payload: bytes) -> None:
        self.drops.drop_error(e, key)
        self.journal.dropped(key, e.reason, payload, time.time_ns())

    def _take_block(self, msg: blk.BlockMsg, key: str, payload: bytes) -> None:
        seen = self.drops.count("equivocation")
        n = self.drops.n
        accepted = self.core.on_block(msg, key)
        if self.drops.n > n:
            self.journal.dropped(key, self.drops.last, payload, time.time_ns())
        else:
            self.journal.took(key, payload, time.time_ns())
        if self.drops.count("equivocation") > seen:
            self.equivocators.add(msg.sender)
        if (accepted or self.core.owed) and self._driving:
            self._drive()

    def on_command(self, key: str, payload: bytes, kind: str) -> None:
        if kind != "put":
            return
        with self._locked():
            try:
                msg = wire.decode_command(self.auth.open(key, payload))
            except WireError as e:
                self._drop_error(e, key, payload)
                return
            no = self.commands.admit(msg.cmd, msg.seq, msg.args.get("epoch"), time.time())
            if no is not None:
                self.drops.drop(no.reason, no.why, key)
                self.journal.dropped(key, no.reason, payload, time.time_ns())
                return
            self.journal.took(key, payload, time.time_ns())
        if msg.cmd == "start":
            if self.epoch is None:
                self.epoch = wire.start_epoch(msg)
            self.started.set()
        elif msg.cmd == "gone":  # tokens that outlived their process: as if withdrawn
            a, keys = msg.args.get("agent"), msg.args.get("keys")
            if isinstance(a, int) and isinstance(keys, list):
                with self._locked():
                    changed = self.tokens.declare_stale(a, [k for k in keys if isinstance(k, str)])
                    if changed is not None:
                        self._external_token(a - 1, changed)
        else:
            if self.core.k < self.K and self.state == "running":
                self.detail = f"stopped by command at round {self.core.k} of {self.K}"
                self.halt = ("command", self.core.k)
                with self._locked():
                    self.journal.event("halt", time.time_ns(), cause="command", k=self.core.k,
                                       seq=msg.seq)
            self.stop_requested.set()
            self.started.set()
        self._wake()

    def on_liveliness(self, key: str, alive: bool) -> None:
        parts = self.keys.parse(key)
        if parts is None or parts.kind != "alive" or parts.agent is None:
            return
        j = parts.agent - 1
        if not 0 <= j < self.sc.network.agents or self.core.local[j] < self.core.m:
            return  # our own agents' tokens, or not an agent
        with self._locked():
            changed = self.tokens.on_token(parts.agent, key, alive)
            if changed is not None:
                self._external_token(j, changed)
        self._wake()

    def _external_token(self, j: int, alive: bool) -> None:
        """Another host's agent j (0-based) is there or gone (lock held)."""
        self.core.on_token(j, alive, time.monotonic())
        if self._driving:
            self._drive()

    # ---------------------------------------------------------------- publishing
    def _publish_block(self, act: blk.PublishBlock) -> None:
        self.blk_seq += 1
        key = self.blk_keys[act.to]
        sealed = self.auth.seal(key, wire.encode_block(self.h, act.to, act.k, self.blk_seq, act.x))
        self.tr.put(key, sealed)
        self.journal.sent(key, sealed, time.time_ns())
        self.msgs["blk_out"] += 1

    def _telemetry(self, act: blk.BlockStep) -> None:
        if self._tel_n == 0:
            self._tel_k0 = act.k
            self._tel_first = time.monotonic()
        r = self._tel_n
        t = self._tel
        t["x"][r], t["z"][r], t["phi"][r], t["u"][r], t["d"][r] = act.x, act.z, act.phi, act.u, act.d
        if "est" in t:
            t["est"][r] = act.est
        if "xhat" in t:
            t["xhat"][r] = act.xhat
        self._tel_run[r] = act.running
        self._tel_n = r + 1
        now = time.monotonic()
        if self.sampler.offer(now, r) is not None:  # (the batch holds the rest)
            self._publish_sample(act.k, r)
        if self._tel_n >= self.tel_rows or now - self._tel_first > TEL_MAX_AGE:
            self._flush_telemetry()

    def _publish_sample(self, k: int, r: int) -> None:
        """Round k (row r of the batch) of the block on htel/<h>, for progress."""
        self.tel_seq += 1
        key = self.keys.htel(self.h)
        payload = wire.encode_host_telemetry(self.h, self.tel_seq, k,
                                             {f: a[r:r + 1] for f, a in self._tel.items()},
                                             self._tel_run[r:r + 1])
        sealed = self.auth.seal(key, payload)
        self.tr.put(key, sealed)
        self.journal.sent(key, sealed, time.time_ns())
        self.msgs["tel_out"] += 1

    def _flush_telemetry(self) -> None:
        """The batch of rows into the record (a claim about every agent of the block)."""
        n = self._tel_n
        if not n:
            return
        payload = wire.encode_host_telemetry(self.h, 0, self._tel_k0,
                                             {f: a[:n] for f, a in self._tel.items()},
                                             self._tel_run[:n])
        self.journal.host_rows(payload, time.time_ns())
        self._tel_n = 0

    def flush_telemetry(self) -> None:
        with self._locked():
            self._flush_telemetry()

    def _publish_status(self) -> None:
        self.seq += 1
        out = sorted(self.out)
        st = wire.HostStatus.model_construct(
            v=wire.VERSION, sender=self.h, seq=self.seq, t=self.core.k * self.sc.run.dt, inc=0,
            state=self.state, rounds=self.core.k, drops=self.drops.as_dict(),
            msgs=self._msgs(), lateness=self._lateness(), detail=self.detail[:2000],
            halt=None if self.halt is None else self.halt[0],
            halt_round=None if self.halt is None else self.halt[1], out=out,
            out_round=[self.out[a] for a in out],
            equivocators=sorted(self.equivocators)[:wire.MAX_SUSPECTS])
        key = self.keys.hstatus(self.h)
        sealed = self.auth.seal(key, wire.encode(st))
        self.tr.put(key, sealed)
        self.journal.sent(key, sealed, time.time_ns())

    def publish_status(self) -> None:
        with self._locked():
            self._publish_status()

    def _msgs(self) -> dict[str, int]:
        """Messages in and out, and in real time the rounds' counts (ticks, catch-ups, rounds
        that went on at the receive deadline, blocks taken after their round)."""
        core = self.core
        if not isinstance(core, RealtimeBlockCore):
            return dict(self.msgs)
        return {**self.msgs, **{f"rt_{k}": v for k, v in core.rt.items()}}

    def _lateness(self) -> dict[str, float]:
        core = self.core
        if not isinstance(core, RealtimeBlockCore):
            return {}
        self.lateness.catchup_steps = core.rt["catchup"]  # the core counts them
        return self.lateness.stats()

    def _token(self, act: blk.Token) -> None:
        a = act.agent
        if act.alive:
            self.out.pop(a, None)
            if a not in self.agent_tokens:
                self.agent_tokens[a] = self.tr.declare_token(
                    self.keys.alive_agent(a, self.tr.session_id()))
        else:
            self.out[a] = act.k
            tok = self.agent_tokens.pop(a, None)
            if tok is not None:
                tok.close()
        self._flush_telemetry()
        if not act.alive and self.sink is not None:
            # a crash or freeze drill pauses the block here and the supervisor may kill it
            # once this status says so: the record up to here is on disk first
            self.sink.flush_locked()
        self._publish_status()

    # ---------------------------------------------------------------- the round engine
    def _drive(self) -> None:
        """Poll the core and carry out its actions (lock held); an action that ends the
        lock-step loop is left for the loop."""
        core = self.core
        for act in core.poll(time.monotonic()):
            if isinstance(act, blk.PublishBlock):
                self._publish_block(act)
            elif isinstance(act, blk.BlockStep):
                self._telemetry(act)
                if isinstance(core, RealtimeBlockCore):
                    self.lateness.add(time.monotonic() - core.due_at(act.k))
                if (act.k + 1) % STATUS_EVERY == 0:
                    self._publish_status()
            elif isinstance(act, blk.Token):
                self._token(act)
            else:  # Stalled, Failed, BlockExit, Done
                self._end = act
                self._driving = False
                break
        self._rearm(core)

    async def run_lockstep(self) -> object:
        return await self._drive_lockstep(self.core)

    async def run_realtime(self) -> object:
        """Drive the real-time block core (:mod:`dat_mesh.engine.block_realtime`) on the
        monotonic clock: the loop sleeps precisely to the next round's due time or, while a
        round waits for a neighbouring host's block, to its receive deadline (a delivery
        thread computes the round as it takes the block)."""
        core = self.core
        assert isinstance(core, RealtimeBlockCore) and self.epoch is not None
        core.start(self.epoch - time.time() + time.monotonic())  # once: no wall-clock steps
        gc.collect()
        gc.freeze()  # the setup's objects, out of the young collections' sight
        gc.set_threshold(RT_GC_THRESHOLD, *gc.get_threshold()[1:])
        return await self._drive_lockstep(core, precise=True)

    # ---------------------------------------------------------------- lifecycle
    def _sink(self) -> SegmentSink:
        """The journal's way out: the run's segments folder, or the supervisor over zenoh."""
        return process_sink(self.journal, self.cfg.segments, self.tr,
                            self.keys.seg(self.journal.identity), self.auth.seal, self._locked)

    async def run(self) -> int:
        self.journal.event("begin", time.time_ns(), session=self.tr.session_id(),
                           pid=os.getpid(), k=self.core.k, inc=0)
        self.sink = self._sink()
        with pumping(self.sink):
            try:
                return await self._run()
            finally:
                with self._locked():
                    self.journal.event("end", time.time_ns(), k=self.core.k, state=self.state,
                                       drops=self.drops.as_dict(), msgs=self._msgs(),
                                       lateness=self._lateness(), detail=self.detail[:2000])

    async def _run(self) -> int:
        tr, keys, h = self.tr, self.keys, self.h
        for key in self.blk_keys.values():
            tr.declare_publisher(key, block=True)
        for key in (keys.htel(h), keys.hstatus(h)):
            tr.declare_publisher(key, block=True)
        self.auth.declare_puts(RunChannels.of_scenario(self.sc))
        for key in self.in_keys:
            tr.subscribe_direct(key, self.on_block_direct)
        tr.subscribe(keys.cmd_all(), self.on_command)
        tr.watch_liveliness(keys.alive_all(), self.on_liveliness)
        for a in self.agents:
            self.agent_tokens[a] = tr.declare_token(keys.alive_agent(a, tr.session_id()))
        self.publish_status()
        try:
            while not self.started.is_set():
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self.started.wait(), 0.5)
                if not self.started.is_set():
                    self.publish_status()
            if self.stop_requested.is_set():
                self.state = "stopped"
                return 0
            self.state = "running"
            self.publish_status()
            await self._wait_for_peers()
            end = await (self.run_realtime() if self.realtime else self.run_lockstep())
            self.flush_telemetry()
            if isinstance(end, ls.Stalled | ls.Failed):
                raise RuntimeFailure(f"host {h}: {end.detail}")
            if isinstance(end, blk.BlockExit):
                self.detail = f"{end.kinds[0]} at round {end.k}"
                self.halt = (end.kinds[0], end.k)  # type: ignore[assignment]
                with self._locked():
                    self.journal.event("halt", time.time_ns(), cause=end.kinds[0], k=end.k)
                self.state = "stopped"
                # the record up to the pause is on disk before the status that lets the
                # supervisor send its signal
                self.flush_telemetry()
                if self.sink is not None:
                    self.sink.flush()
                self.publish_status()
                if "leave" not in end.kinds:
                    await self.stop_requested.wait()  # the supervisor's SIGKILL / SIGSTOP
                return 0
            self.state = "stopped"
            self.publish_status()
            if end is not None:
                await self._serve_until_stop()
            return 0
        except RuntimeFailure as e:
            self.state = "failed"
            self.detail = str(e)
            log.error("%s", e)
            return 1
        finally:
            self.flush_telemetry()
            self.publish_status()

    async def _serve_until_stop(self) -> None:
        """After the horizon: the core keeps our last round available to slower hosts."""
        deadline = time.monotonic() + self.cfg.finish_timeout
        while not self.stop_requested.is_set() and time.monotonic() < deadline:
            with self._locked():
                for act in self.core.poll(time.monotonic()):
                    if isinstance(act, blk.PublishBlock):
                        self._publish_block(act)
                self._publish_status()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.stop_requested.wait(), 0.1)

    async def _wait_for_peers(self) -> None:
        """Lock-step starts with the simulator's neighbours: every external neighbour's
        token up."""
        deadline = time.monotonic() + self.cfg.peers_timeout
        while True:
            with self._locked():
                missing = self.core.missing_peers()
            if not missing:
                return
            if time.monotonic() > deadline:
                raise RuntimeFailure(f"host {self.h}: neighbours {missing[:20]} not live after "
                                     f"{self.cfg.peers_timeout:g} s")
            await self._sleep_until_woken(0.1)


async def amain(cfg: HostConfig, make_transport) -> int:
    from dat_mesh.procs.child import serve

    return await serve(make_transport, lambda tr: Host(cfg, tr), "stop_requested")
