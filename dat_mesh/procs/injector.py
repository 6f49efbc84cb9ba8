"""Adds harmonic disturbances (eq. 7, 49) and FDIA signals (eq. 50, Assumption 3) to chosen
agents' control channels ``ctrl/<i>``, as an adversary or the environment would.

The signal values come from :mod:`dat_mesh.spec.injection`, the same plan the reference simulator
sums, so a lock-step drill stays equal to the simulator. What to send when is decided by
:class:`dat_mesh.engine.pacing.PacingCore` (no I/O), the code the simulated world runs too;
this process is its zenoh driver.

- lock-step: the injector keeps WINDOW rounds of control values in flight ahead of each
  target (in messages of up to 64 rounds), sent when the target's token appears and topped up
  as its telemetry shows progress; a target stalled on a missing value says so in its status
  and the value is sent again. The
  injector is off the per-round path: it receives one message per telemetry batch, not per
  round.
- real-time: it streams a window of control values per target every period (``rt_period``:
  50 ms, shorter where a window could not cover it, e.g. 31 ms at h = 1 ms: the period's
  ticks and one more, each evaluated at its tick's time); each is valid
  for ``valid_for`` seconds, so a dead feed expires at the agent instead of holding its last
  value.
"""

from __future__ import annotations

import asyncio
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dat_mesh.engine.commands import CommandGate
from dat_mesh.engine.journal import Journal
from dat_mesh.engine.pacing import RESEND, WINDOW, PacingCore, Send, next_period, rt_period, rt_span
from dat_mesh.errors import WireError
from dat_mesh.net.transport import Transport
from dat_mesh.procs.segments import SegmentSink, process_sink, pumping
from dat_mesh.protocol import identity as ident
from dat_mesh.protocol import wire
from dat_mesh.protocol.auth import INSECURE, Keyring
from dat_mesh.protocol.channels import RunChannels
from dat_mesh.protocol.keyexpr import RunKeys
from dat_mesh.spec.scenario import Scenario

log = logging.getLogger("dat_mesh.injector")

__all__ = ["RESEND", "WINDOW", "Injector", "InjectorConfig", "amain"]

VALID_FOR = 0.25  # real-time: a sample older than this expires at the agent (applies zero) [s]


@dataclass
class InjectorConfig:
    run: str
    scenario: Scenario
    period: float | None = None  # real-time: a window of values every period [s]; rt_period
    valid_for: float | None = None  # real-time validity of a sample [s]; default VALID_FOR
    only: list[int] | None = None  # 1-based agents to serve (default: every target in the plan)
    duration: float | None = None  # stop after this long (ad hoc injection)
    token: bool = True  # the run's injector takes part in liveliness; an ad hoc one does not
    keyring: Keyring = field(default_factory=lambda: INSECURE)  # the injector identity's keys
    identity: str = ident.INJECTOR  # whose record it keeps (`dat-mesh inject`: inject)
    segments: Path | None = None  # where the record goes (None: streamed to the supervisor)


class Injector:
    def __init__(self, cfg: InjectorConfig, tr: Transport):
        self.cfg = cfg
        self.sc = cfg.scenario
        self.tr = tr
        self.keys = RunKeys(cfg.run)
        self.pacing = PacingCore(self.sc, only=cfg.only)
        self.p = self.sc.signals.dim
        self.h = self.sc.run.dt
        self.targets = self.pacing.targets  # 0-based
        self.seq = 0
        self.sent = 0
        self.drops = wire.DropCounter("injector")
        self.stop = asyncio.Event()
        self.started = asyncio.Event()
        self.epoch: float | None = None
        self.auth = cfg.keyring
        self.commands = CommandGate(who="the injector")
        self.journal = Journal(cfg.run, cfg.identity, 0)

    def __repr__(self) -> str:
        return f"<Injector targets={[a + 1 for a in self.targets]} sent={self.sent}>"

    def send(self, a: int, k: int, t: float, d: np.ndarray, valid_for: float) -> None:
        """Agent a's control value(s) from round k: d of shape (p,), or (span, p) for a window."""
        self.seq += 1
        key = self.keys.ctrl(a + 1)
        sealed = self.auth.seal(key, wire.encode_control(a + 1, k, t, self.seq, d, valid_for))
        self.tr.put(key, sealed)
        self.journal.sent(key, sealed, time.time_ns())
        self.sent += 1

    def send_rounds(self, sends: list[Send]) -> None:
        """lock-step: the pacing core's messages, each for its rounds (valid 1 s: moot there)."""
        for a, k, d in sends:
            self.send(a, k, k * self.h, d, 1.0)

    # lock-step pacing: telemetry tells how far each target got, a status naming the round it
    # waits for asks for a re-send, a token appearing asks for the first window
    def on_telemetry(self, key: str, payload: bytes, kind: str) -> None:
        if kind != "put" or self.sc.run.clock != "lock-step":
            return
        try:
            msg = wire.decode_telemetry(self.auth.open(key, payload),
                                        key_agent=self.keys.agent_of(key), dim=self.p)
        except WireError as e:
            self._dropped(e, key, payload)
            return
        self.journal.took(key, payload, time.time_ns())
        self.send_rounds(self.pacing.on_progress(msg.sender - 1, msg.rows[-1].k + 1))

    def on_status(self, key: str, payload: bytes, kind: str) -> None:
        if kind != "put" or self.sc.run.clock != "lock-step":
            return
        try:
            msg = wire.decode_status(self.auth.open(key, payload), key_agent=self.keys.agent_of(key))
        except WireError as e:
            self._dropped(e, key, payload)
            return
        self.journal.took(key, payload, time.time_ns())
        if msg.sender != "injector" and msg.ctrl_wait is not None:
            self.send_rounds(self.pacing.resend(msg.sender - 1, msg.ctrl_wait))

    def _dropped(self, e: WireError, key: str, payload: bytes) -> None:
        self.drops.drop_error(e, key)
        self.journal.dropped(key, e.reason, payload, time.time_ns())

    def on_liveliness(self, key: str, alive: bool) -> None:
        a1 = self.keys.agent_of(key)
        if alive and a1 is not None and self.sc.run.clock == "lock-step":
            self.send_rounds(self.pacing.on_token(a1 - 1))

    def on_command(self, key: str, payload: bytes, kind: str) -> None:
        if kind != "put":
            return
        try:
            msg = wire.decode_command(self.auth.open(key, payload))
        except WireError as e:
            self._dropped(e, key, payload)
            return
        t = time.time_ns()
        no = self.commands.admit(msg.cmd, msg.seq, msg.args.get("epoch"), time.time())
        if no is not None:
            self.drops.drop(no.reason, no.why, key)
            self.journal.dropped(key, no.reason, payload, t)
            return
        self.journal.took(key, payload, t)
        if msg.cmd == "start":
            self.epoch = wire.start_epoch(msg)
            self.started.set()
        elif msg.cmd == "stop":
            self.stop.set()

    def publish_status(self, state: wire.AgentState) -> None:
        self.seq += 1
        st = wire.Status.model_construct(
            v=wire.VERSION, sender="injector", seq=self.seq, t=time.time(), inc=0, state=state,
            rounds=0, drops=self.drops.as_dict(), msgs={"ctrl_out": self.sent}, lateness={},
            detail=f"targets {[a + 1 for a in self.targets]}")
        key = self.keys.status_injector()
        sealed = self.auth.seal(key, wire.encode(st))
        self.tr.put(key, sealed)
        self.journal.sent(key, sealed, time.time_ns())

    async def stream(self) -> None:
        """Real-time: a window of values per target per period, on a drift-free schedule."""
        await self.started.wait()
        assert self.epoch is not None
        period = self.cfg.period or rt_period(self.h)
        span = rt_span(period, self.h)
        valid = self.cfg.valid_for or max(VALID_FOR, 5 * period)
        n = 0
        end = self.sc.run.duration if self.cfg.duration is None else time.time() - self.epoch + \
            self.cfg.duration
        while not self.stop.is_set():
            t_due = n * period
            delay = self.epoch + t_due - time.time()
            if delay > 0:
                await asyncio.sleep(delay)
            t = time.time() - self.epoch
            if t > end:
                return
            for a, k, d in self.pacing.window(t, span):
                self.send(a, k, k * self.h, d, valid)
            n = next_period(n, t, period)

    def _sink(self) -> SegmentSink:
        """The journal's way out: the run's segments folder, or the supervisor over zenoh."""
        return process_sink(self.journal, self.cfg.segments, self.tr,
                            self.keys.seg(ident.on_wire(self.cfg.identity)), self.auth.seal)

    async def run(self) -> int:
        self.journal.event("begin", time.time_ns(), session=self.tr.session_id(), pid=os.getpid())
        with pumping(self._sink()):
            try:
                return await self._run()
            finally:
                self.journal.event("end", time.time_ns(), drops=self.drops.as_dict(),
                                   msgs={"ctrl_out": self.sent})

    async def _run(self) -> int:
        tr, keys = self.tr, self.keys
        lock = self.sc.run.clock == "lock-step"
        for a in self.targets:
            # lock-step: bursts of a window must not be dropped locally: BLOCK. Real-time: a
            # sample is superseded one period later, and a put blocked on one target's dead
            # link (a packet-level partition fills its queue until the lease closes it, ~1 s)
            # would starve every other target: DROP
            tr.declare_publisher(keys.ctrl(a + 1), block=lock)
            tr.subscribe(keys.tel(a + 1), self.on_telemetry)
            tr.subscribe(keys.status(a + 1), self.on_status)
        tr.watch_liveliness(keys.alive_agents(), self.on_liveliness)
        tr.declare_publisher(keys.status_injector(), block=True)
        # an ad-hoc injection (`dat-mesh inject`) puts only its targets' control values: its
        # keys may be for fewer agents than the scenario file it was given opens to it
        self.auth.declare_puts(RunChannels.of_scenario(self.sc), None if self.cfg.only is None
                               else {*(f"ctrl/{a}" for a in self.cfg.only), "status/injector"})
        tr.subscribe(keys.cmd_all(), self.on_command)
        if self.cfg.token:
            tr.declare_token(keys.alive_injector())
        self.publish_status("running")
        try:
            if self.sc.run.clock == "real-time":
                task = asyncio.ensure_future(self.stream())
                await asyncio.wait([task, asyncio.ensure_future(self.stop.wait())],
                                   return_when=asyncio.FIRST_COMPLETED)
                task.cancel()
            else:
                while not self.stop.is_set():
                    try:
                        await asyncio.wait_for(self.stop.wait(), 1.0)
                    except TimeoutError:
                        self.publish_status("running")
            return 0
        finally:
            self.publish_status("stopped")


async def amain(cfg: InjectorConfig, make_transport) -> int:
    from dat_mesh.procs.child import serve

    return await serve(make_transport, lambda tr: Injector(cfg, tr), "stop")
