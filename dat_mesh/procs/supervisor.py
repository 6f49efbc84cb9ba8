"""The supervisor: router, processes, recording, progress and the verdict of a networked run.

``dat-mesh run SCENARIO`` = :func:`run_networked`. The supervisor opens an embedded
router-mode zenoh session on 127.0.0.1 (or uses an external router), publishes the run
metadata, spawns one process per agent (and the injector when the scenario injects), waits
until all are live (liveliness), starts the clock and shows live progress from the agents'
sampled rows. Every process keeps its own record (its segment, in ``<out>/segments/``); the
supervisor, off the per-round path, keeps its own of what it sent and saw, and at the end
judges the run from the evidence in all of them (:mod:`dat_mesh.results.evidence`), writes
``summary.json`` and ``trajectory.csv`` in the same format as ``dat-mesh simulate`` and merges
the segments into ``recording.mcap``.

:class:`Supervisor` is a thin asyncio + zenoh driver: what it knows and decides (liveliness,
membership timeline, progress, which messages it believes, restarts, when the run is done,
the verdict's integrity) is :class:`dat_mesh.engine.supervisor.SupervisorCore`'s, which has no
I/O; the driver feeds it messages, token changes, process exits and the time, and carries out
what it decides (spawn, signal, send, wait, write).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import os
import signal
import sys
import time
import uuid
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from dat_mesh.engine import drills
from dat_mesh.engine import supervisor as core
from dat_mesh.engine.journal import Journal
from dat_mesh.engine.supervisor import INJECTOR_ROLE, ROUTER_ROLE, Role, SupervisorCore
from dat_mesh.errors import RuntimeFailure
from dat_mesh.net.security import DEFAULT_HOSTS, Identity, RunCredentials
from dat_mesh.net.transport import RouterHandle, ZenohTransport, open_router
from dat_mesh.net.zconf import AgentMode, accepts, agent_config
from dat_mesh.procs.forkserver import ForkServer, Preforked, prefork
from dat_mesh.procs.launch import Launch
from dat_mesh.procs.segments import SegmentSink, clear_stale
from dat_mesh.procs.spawn import Child, child_env, spawn, stop_all
from dat_mesh.protocol import identity as ident
from dat_mesh.protocol import wire
from dat_mesh.protocol.auth import UNCHECKED, Keyring
from dat_mesh.protocol.channels import RunChannels
from dat_mesh.protocol.identity import ROUTER, SUPERVISOR
from dat_mesh.results import networked as results
from dat_mesh.results import output
from dat_mesh.results.recorder import Recorder
from dat_mesh.spec.scenario import Scenario, load_scenario, with_overrides

if TYPE_CHECKING:
    from dat_mesh.net.netns import Hosts
    from dat_mesh.procs.live import LiveView  # imported at run time only for --live (foxglove-sdk)

#: the supervisor takes what arrived at most every this many seconds: it follows progress,
#: statuses and tokens, none of which needs a faster answer (net/transport.py)
DELIVERY_BATCH = 0.05

log = logging.getLogger("dat_mesh.procs.supervisor")

#: children's resident memory is sampled this often [s] (the summary keeps each one's peak)
MEMORY_EVERY = 1.0

#: What the supervisor takes during a run: the agents' sampled rows and statuses, its own
#: commands and metadata (a forged one is caught as it passes), the hosts' samples and
#: statuses, and the segment chunks of processes started by hand. Never an estimate or a
#: control value: those are in the segments.
LIVE_KINDS = ("tel", "status", "cmd", "meta", "htel", "hstatus", "seg")
#: After the start command, every process must say it runs within this long [s].
START_TIMEOUT = 30.0


NETNS_ROUTER_PORT = 7447  # --netns: free by construction, the hub namespace is new
#: --netns (unless --zenoh-config is given): retry a lost router link every 0.2-1 s, not
#: zenoh's 1-4 s, so a healed split or a restarted router is rejoined within about a second
NETNS_ZENOH = {"connect": {"retry": {"period_init_ms": 200, "period_max_ms": 1000,
                                     "period_increase_factor": 2}}}


@dataclass
class RunOptions:
    scenario_path: Path
    out: Path
    router: str | None = None  # external router endpoint; None = embedded
    port: int | None = None  # the embedded router's port (None: a free one)
    mode: AgentMode = "peer"
    spawn: bool = True  # False: attach to agents started by hand
    run_id: str | None = None
    zenoh_config: str | None = None
    progress: bool = True
    live_timeout: float = 120.0  # generous: on a loaded machine, 6 Python start-ups take a while
    horizon_slack: float = 60.0  # real-time: give up this long after the horizon
    overrides: dict[str, object] = field(default_factory=dict)  # dotted scenario overrides
    insecure: bool = False  # True: plain TCP, no certificates, no access control, no MACs
    creds: Path | None = None  # credentials from `dat-mesh creds`; None = generate them
    identity: Path | None = None  # the supervisor's own identity only (--router and --attach)
    netns: bool = False  # every process on its own network namespace (packet-level faults)
    #: extra processes of a drill, (role, argv) with {endpoint} {run} {out} {creds} filled in;
    #: started with the agents, stopped at the end, their exit is nobody's failure
    companions: list[tuple[str, list[str]]] = field(default_factory=list)
    live: int | None = None  # serve a Foxglove live view on this port (0: a free one); None: off
    #: agents and the injector forked from a process that has imported them (fork server,
    #: dat_mesh/procs/forkserver.py); False: each its own interpreter (``dat-mesh run --no-fork``)
    fork: bool = True


class Supervisor:
    """The asyncio + zenoh driver of a :class:`SupervisorCore` (``self.core``)."""

    def __init__(self, sc: Scenario, opts: RunOptions, scenario_text: str):
        self.sc = sc
        self.opts = opts
        self.scenario_text = scenario_text
        self.run_id = opts.run_id or f"{sc.name}-{uuid.uuid4().hex[:6]}"
        self.core = SupervisorCore(sc, self.run_id, spawns=opts.spawn)
        self.drills = drills.Drills(self.core)
        self.keys = self.core.keys
        self.children: dict[Role, Child] = {}
        self.stop_event = asyncio.Event()
        self.wake = asyncio.Event()
        self.retired: list[Child] = []  # earlier incarnations' processes
        self._bg: list[asyncio.Future] = []
        self.reference: Future | None = None  # the simulator's record, made meanwhile
        self.prespawned: dict[int, tuple[int, Child]] = {}
        self._meta_at = 0.0
        self._memory_at = -math.inf  # the last memory sample (monotonic)
        self._psutil: dict[int, Any] = {}  # pid -> psutil.Process, made once per child
        self.router: RouterHandle | None = None
        self.endpoint: str = ""
        self.tr: ZenohTransport | None = None
        # the supervisor's own record: what it sent and took, the tokens it saw
        self.journal = Journal(self.run_id, SUPERVISOR, 0)
        self.seg_dir = opts.out / "segments"
        self.sink: SegmentSink | None = None
        self._sink_task: asyncio.Future | None = None
        self._streams: dict[str, int] = {}  # identity -> fd of the chunks it streams
        self._meta: tuple[str, bytes] | None = None  # the last run descriptor sent
        self._meta_pending = False  # one is due once the loop is free (_meta_soon)
        self._drills_over = False  # the running phase ended: the drills loop stops
        self.live_rec: Recorder | None = None  # --live: the view's channels (no file)
        self.recorded = 0  # messages in recording.mcap
        self.aborted: str | None = None  # why the run could not go on
        self.live: LiveView | None = None  # while --live serves
        self.t_start: float | None = None
        self.t_end: float | None = None
        self.creds: RunCredentials | None = None  # None: an explicitly insecure run
        self.own_creds = False  # generated by this run (their private keys go at the end)
        self.hosts: Hosts | None = None  # netns.Hosts of a --netns run (set by run_networked)
        self.router_child: Child | None = None  # --netns: the router, a process on the hub
        #: the children's command lines (made once the credentials are); it holds an own
        #: run's secrets (private keys, message keys) in memory, off the disk
        self.launch: Launch
        self.forks: ForkServer | None = None  # the run's fork server, when it has one
        #: the fork server forked from this process before its loop (run_networked)
        self.preforked: Preforked | None = None
        self._losses: dict[int, str] = {}  # netloss event index -> installed fault
        self._router_starts = 0
        self.cpu_running: dict[str, float] = {}  # CPU s of each child while the rounds ran

    def _forkserver_log(self) -> Path:
        return self.opts.out / "logs" / "forkserver.log"

    @property
    def _forks_children(self) -> bool:
        """Whether this run's agents and injector come from a fork server (not --no-fork,
        --attach or --netns)."""
        return self.opts.spawn and self.opts.fork and self.hosts is None

    def prefork(self) -> None:
        """Fork the run's fork server from this process while it has no loop, thread or
        zenoh session yet (:func:`dat_mesh.procs.forkserver.prefork`); :meth:`run` then
        attaches to it. Where this process cannot fork (a second run in one process: the
        first run's zenoh runtime lives on), :meth:`run` starts the exec'd server."""
        if self._forks_children:
            self.preforked = prefork(self._forkserver_log(), child_env())

    # the core's books, under the names the tools and tests read
    @property
    def views(self) -> dict[int, core.AgentView]:
        return self.core.views

    @property
    def drops(self) -> wire.DropCounter:
        return self.core.drops

    @property
    def intrusions(self) -> list[dict]:
        return self.core.intrusions

    @property
    def auth(self) -> Keyring:
        return self.core.auth

    @property
    def epoch(self) -> float | None:
        return self.core.epoch

    def now(self) -> float:
        """Run time [s]: since the start epoch, or 0 before the start."""
        return self.core.run_time(time.time())

    # ------------------------------------------------------------ messages
    def on_sample(self, key: str, payload: bytes, kind: str, log_time: int | None = None) -> None:
        """A sample of the kinds the supervisor takes (:data:`LIVE_KINDS`): into its books and
        its record; a streamed segment chunk into the segments folder."""
        if kind != "put":
            return
        t_ns = time.time_ns() if log_time is None else log_time
        seen, n = self.core.statuses, self.core.drops.n
        opened = self.core.on_sample(key, payload, t_ns / 1e9)
        parts = self.keys.parse(key)
        if parts is not None and parts.kind == "seg":
            if opened is not None and parts.name is not None:
                self._stream_chunk(parts.name, opened)
            elif self.core.drops.n > n:
                self.journal.dropped(key, self.core.drops.last, payload, t_ns)
            return
        if self.core.drops.n > n:
            self.journal.dropped(key, self.core.drops.last, payload, t_ns)
        else:
            self.journal.took(key, payload, t_ns)
        if opened is not None and self.live_rec is not None:
            self.live_rec.record(key, opened, kind, t_ns)
        if self.core.statuses != seen:
            self.wake.set()  # what the phases wait for (states, pauses) comes by status

    def _stream_chunk(self, identity: str, chunk: bytes) -> None:
        """A chunk a process started by hand streamed: appended to its streamed segment (the
        evidence reader checks that every chunk in it is that identity's)."""
        fd = self._streams.get(identity)
        if fd is None:
            self.seg_dir.mkdir(parents=True, exist_ok=True)
            fd = self._streams[identity] = os.open(
                self.seg_dir / f"{identity}.streamed.seg", os.O_WRONLY | os.O_CREAT | os.O_APPEND,
                0o600)
        os.write(fd, chunk)

    def on_liveliness(self, key: str, alive: bool) -> None:
        t_ns = time.time_ns()
        self.journal.event("token", t_ns, key=key, alive=alive)
        if self.live_rec is not None:
            self.live_rec.record(key, b"", "put" if alive else "delete", t_ns)
        if self.core.on_token(key, alive, t_ns / 1e9):
            self._meta_soon()
        self.wake.set()

    def _meta_soon(self) -> None:
        """One run descriptor for a burst of membership changes, once the loop is free: the
        tokens of 10,000 hosted agents arrive by thousands, and a descriptor each (the
        scenario and the live graph, sealed: hundreds of kB) held the supervisor's loop for
        minutes."""
        if self._meta_pending:
            return
        self._meta_pending = True

        def publish() -> None:
            self._meta_pending = False
            self.publish_meta()

        asyncio.get_running_loop().call_soon(publish)

    async def _nap(self, timeout: float) -> None:
        """Until a message or liveliness change wakes the supervisor, or ``timeout``. Not
        asyncio.wait_for: on Python 3.11 it swallows a cancel that comes as the event is set,
        and the cancelled loop goes on (asyncio.wait lets the cancel through)."""
        self.wake.clear()
        waiter = asyncio.ensure_future(self.wake.wait())
        try:
            await asyncio.wait({waiter}, timeout=timeout)
        finally:
            waiter.cancel()

    # ------------------------------------------------------------ processes
    def _adopt(self, role: Role, c: Child) -> None:
        """``c`` is now role's process (an earlier one retires)."""
        old = self.children.get(role)
        if old is not None and old is not c:
            self.retired.append(old)
        self.children[role] = c
        self.core.on_spawn(role, c.pid, c.expected_exit)

    async def spawn_agent(self, a: int, extra: list[str] | None = None) -> Child:
        inc = self.views[a].incarnation if extra else 0
        name = f"{ident.agent(a)}.log" if not extra else f"{ident.agent(a)}.{inc}.log"
        role = Role.of_agent(a)
        c = await spawn(role.label, self.launch.agent(a, extra), self.opts.out / "logs" / name,
                        forks=self.forks)
        self._adopt(role, c)
        return c

    async def spawn_all(self) -> None:
        if self.core.blocks is not None:  # agent hosts: one process per block, no injector
            for h in range(len(self.core.blocks)):
                role = Role.of_host(h)
                self._adopt(role, await spawn(role.label, self.launch.host(h),
                                              self.opts.out / "logs" / f"{ident.host(h)}.log",
                                              forks=self.forks))
            return
        if self.core.injections:
            self._adopt(INJECTOR_ROLE, await spawn(INJECTOR_ROLE.label, self.launch.injector(),
                                                   self.opts.out / "logs" / "injector.log",
                                                   forks=self.forks))
        for a in self.views:
            await self.spawn_agent(a)

    async def spawn_companions(self) -> None:
        fill = {"endpoint": self.endpoint, "run": self.run_id, "out": str(self.opts.out),
                "creds": str(self.creds.root) if self.creds else ""}
        if self.creds is not None and self.launch.secrets is not None:
            # a companion holding an identity (a rogue insider) gets a copy of its own: the
            # genuine process deletes its files once it has read them
            copies = self.creds.root / "copies"
            fill["creds"] = str(copies)
            words = {w for _, argv in self.opts.companions for w in argv}
            for who in self.creds.identities:
                if "{creds}/" + who in words:
                    self.creds.copy_identity(who, copies / who, self.launch.secrets)
        for name, argv in self.opts.companions:
            role = Role.companion(name)
            c = await spawn(name, self.launch.where("hub") + [a.format(**fill) for a in argv],
                            self.opts.out / "logs" / f"{name}.log", forks=self.forks)
            c.expected_exit = True
            self._adopt(role, c)

    def _expect_exit(self, role: Role, c: Child | None) -> None:
        if c is not None:
            c.expected_exit = True
        self.core.expect_exit(role)

    def check_children(self) -> None:
        """Tell the core of every child that ended; carry out the restarts it decides; look
        again, a grace later, at the tokens it held."""
        for role, c in self.children.items():
            if c.returncode is None or c.reported:
                continue
            c.reported = True
            now = time.time()
            for r in self.core.on_exit(role, c.returncode, c.tail(), now):
                self.drills.restart(r, now)
            left = {a: keys for a, keys in self.core.tokens_of(role).items() if keys}
            if left:
                self._bg.append(asyncio.ensure_future(self._outlived(left)))

    async def _outlived(self, left: dict[int, set[str]]) -> None:
        """Tokens a dead process held that are still up a grace later: the core names them
        and every process is told they are gone (``gone``: authenticated, like any command)."""
        await asyncio.sleep(2 * self.sc.network.lease_ms / 1000 + 0.5)
        if self.tr is None or self.tr.closed:
            return
        for a, keys in self.core.outlived(left, time.time()):
            self.send("gone", None, agent=a, keys=list[wire.Scalar](keys))
        self.wake.set()

    # ------------------------------------------------------------ phases
    async def wait_live(self) -> None:
        deadline = time.monotonic() + self.opts.live_timeout
        last_meta = 0.0
        while True:
            if time.monotonic() - last_meta > 0.5:
                self.publish_meta()  # agents started without a scenario file read it from here
                last_meta = time.monotonic()
            missing, need_inj = self.core.waiting_for()
            if not missing and not need_inj:
                return
            self.check_children()
            dead = self.core.failures_as_dicts()
            if dead or time.monotonic() > deadline or self.stop_event.is_set():
                what = _agents_text(missing) if missing else "-"
                tails = "\n".join(f"--- {f['role']} exit {f['exit_code']}:\n{f['stderr_tail']}"
                                  for f in dead)
                if self.stop_event.is_set():
                    raise RuntimeFailure("interrupted while waiting for the agents")
                raise RuntimeFailure(
                    f"not live after {self.opts.live_timeout:g} s: {what}"
                    + (" and the injector" if need_inj else "") + (f"\n{tails}" if tails else ""))
            await self._nap(0.1)

    def send(self, cmd: wire.CommandName, target: int | None = None, **args: wire.FreeValue) -> None:
        assert self.tr is not None
        key, msg = self.core.command(cmd, target, time.time(), **args)
        sealed = self.auth.seal(key, wire.encode(msg))
        # stamped before the put: the receiver can act on it (and record that) before put returns
        t_ns = time.time_ns()
        self.tr.put(key, sealed)
        self.journal.sent(key, sealed, t_ns)

    async def start_clock(self) -> None:
        epoch = self.core.start(time.time())
        self.t_start = time.monotonic()
        self.publish_meta()
        # generous: on a loaded shared machine a process can be starved for seconds
        deadline = time.monotonic() + START_TIMEOUT
        while True:
            self.send("start", epoch=epoch)
            slow = self.core.not_started()
            if not slow:
                return
            if time.monotonic() > deadline:
                raise RuntimeFailure(f"{_agents_text(slow)} did not start within "
                                     f"{START_TIMEOUT:g} s")
            await self._nap(0.2)

    def publish_meta(self) -> None:
        """The run descriptor; re-published on every membership change."""
        if self.tr is None or self.tr.closed:
            return
        key, meta = self.core.meta(time.time(), scenario_text=self.scenario_text,
                                   endpoint=self.endpoint,
                                   overrides_json=json.dumps(self.opts.overrides))
        self._meta_at = time.monotonic()
        payload = wire.encode(meta)
        sealed = self.auth.seal(key, payload)
        self.tr.put(key, sealed)
        self.journal.sent(key, sealed, time.time_ns())
        self._meta = (key, payload)

    # ------------------------------------------------------------ membership drills
    async def enact_events(self) -> None:
        """Carry out what the drills decide (:class:`dat_mesh.engine.drills.Drills`): the
        plan's steps at their round or time, rejoins in their order, restarts; until the run
        stops."""
        d = self.drills
        while not self.stop_event.is_set() and not self._drills_over:
            self.check_children()  # exits first: a rejoin waits on its predecessor's
            for act in d.poll(time.time()):
                await self._carry_out(act)
            delay = d.due(time.time()) - time.time()
            if delay == math.inf:
                delay = 0.25  # nothing due: a restart may be decided meanwhile
            await self._nap(min(max(delay, 0.0), 0.25))

    async def _carry_out(self, act: drills.Action) -> None:
        if isinstance(act, drills.Spawn):
            inc = act.incarnation
            if act.early:
                role = Role.of_agent(inc.agent)
                c = await spawn(role.label, self.launch.agent(inc.agent, inc.argv()),
                                self.opts.out / "logs" / f"{ident.agent(inc.agent)}.{inc.inc}.log",
                                forks=self.forks)
                self.prespawned[inc.agent] = (inc.inc, c)
            else:
                await self.spawn_agent(inc.agent, inc.argv())
        elif isinstance(act, drills.Adopt):
            got = self.prespawned.pop(act.agent, None)
            if got is not None:
                self._adopt(Role.of_agent(act.agent), got[1])
        elif isinstance(act, drills.ExpectExit):
            self._expect_exit(act.role, self.children.get(act.role))
        elif isinstance(act, drills.Signal):
            child = self.children.get(act.role)
            if child is not None and child.returncode is None:
                child.signal(act.sig)
        elif isinstance(act, drills.Send):
            self.send(act.cmd, act.target)
        elif isinstance(act, drills.NetFault):
            await self._enact_net(act.t, act.index, act.phase)

    # ------------------------------------------------------------ packet-level faults
    async def _start_router(self) -> str:
        """--netns: the router as a process on the hub (so it can be killed and restarted),
        listening on the bridge address; returns its endpoint once it accepts connections."""
        assert self.hosts is not None
        host = self.hosts.addr("hub")
        argv = self.launch.router(host, NETNS_ROUTER_PORT, self.sc.network.lease_ms)
        self._router_starts += 1
        self.router_child = await spawn(ROUTER_ROLE.label, argv, self.opts.out / "logs" /
                                        f"router.{self._router_starts}.log")
        deadline = time.monotonic() + 30.0
        while not await asyncio.to_thread(accepts, host, NETNS_ROUTER_PORT):
            if self.router_child.returncode is not None or time.monotonic() > deadline:
                raise RuntimeFailure(f"the router on {host}:{NETNS_ROUTER_PORT} did not come up:"
                                     f"\n{self.router_child.tail()}")
            await asyncio.sleep(0.05)
        return f"{'tcp' if self.creds is None else 'tls'}/{host}:{NETNS_ROUTER_PORT}"

    async def _enact_net(self, t_ev: float, i: int, phase: str) -> None:
        """Install or remove one packet-level fault (nftables in the namespaces), or restart
        the router; the nft calls run off the event loop."""
        assert self.hosts is not None
        ev = self.sc.events[i]
        names = [f"agent{a}" for a in ev.agents]
        t_begun = self.now()
        if ev.kind == "netloss" and phase == "on":
            peers = None if ev.peers is None else [f"agent{a}" for a in ev.peers]
            assert ev.percent is not None  # a netloss event has one (the scenario checks)
            self._losses[i] = await asyncio.to_thread(self.hosts.add_loss, names, ev.percent, peers)
        elif ev.kind == "netloss":
            fault = self._losses.pop(i, None)  # None: the run ended before the loss began
            if fault is not None:
                await asyncio.to_thread(self.hosts.remove, fault)
        elif ev.kind == "netsplit":
            await asyncio.to_thread(self.hosts.add_split, names, None, ev.cut == "reject")
        elif ev.kind == "netheal":
            await asyncio.to_thread(self.hosts.heal, names)
        elif ev.kind == "router_restart":
            await self._restart_router(lambda: self.core.enacted_net(t_ev, i, phase, t_begun,
                                                                     time.time()))
            return
        self.core.enacted_net(t_ev, i, phase, t_begun, time.time())

    async def _restart_router(self, killed: Callable[[], None]) -> None:
        """SIGKILL the router process and start a new one on the same port. The restart is
        enacted once the old one is dead (``killed``): a lock-step run may reach its horizon
        while the new one starts, and the summary still names the restart."""
        old = self.router_child
        assert old is not None
        old.expected_exit = True
        old.signal(signal.SIGKILL)
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(old.proc.wait(), 10.0)
        killed()
        await self._start_router()

    def done(self) -> bool:
        return self.core.done()

    async def monitor(self, update) -> None:
        while not self.stop_event.is_set():
            self.check_children()
            step = self.core.assess(time.time(), self.opts.horizon_slack)
            if isinstance(step, core.Finished):
                return
            if isinstance(step, core.Abort):
                raise RuntimeFailure(step.why)
            update(step.k, step.K, info=step.info)
            if time.monotonic() - self._meta_at > 1.0:
                self.publish_meta()  # for tools that attach to a live run (dat-mesh inject)
            self.sample_memory()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.stop_event.wait(), 0.25)

    def cpu_times(self) -> dict[str, float]:
        """User + system CPU seconds of every running child so far (psutil), by role."""
        import psutil

        out = {}
        for role, c in self.children.items():
            if c.returncode is None:
                try:
                    t = psutil.Process(c.pid).cpu_times()
                except psutil.Error:
                    continue
                out[role.label] = t.user + t.system
        return out

    def sample_memory(self) -> None:
        """Peak resident memory per child process [MB] (psutil), sampled by the monitor at
        most every MEMORY_EVERY (each sample reads /proc for every child: at the monitor's
        4 Hz it was a fifth of the supervisor's work while the rounds ran)."""
        import psutil

        now = time.monotonic()
        if now - self._memory_at < MEMORY_EVERY:
            return
        self._memory_at = now
        for role, c in self.children.items():
            if c.returncode is not None:
                continue
            try:
                proc = self._psutil.get(c.pid)
                if proc is None:
                    proc = self._psutil[c.pid] = psutil.Process(c.pid)
                rss = proc.memory_info().rss / 2**20
            except psutil.Error:
                continue
            self.core.on_memory(role, rss)

    # ------------------------------------------------------------ results
    def summary(self, wall: float) -> dict:
        """Judge the run from its segments: summary.json, trajectory.csv, recording.mcap."""
        from dat_mesh.results.evidence import collector_paused

        with collector_paused():
            return self._summary(wall)

    def _summary(self, wall: float) -> dict:
        from dat_mesh.results.evidence import foreign_commands, verdict_reasons
        from dat_mesh.results.merge import write_recording

        ref = self.reference.result() if self.reference is not None else None
        t0 = time.perf_counter()  # after the reference: what the judging itself costs
        auth = self.auth if self.auth.secure else UNCHECKED
        ev, rec, counts = results.judge(self.core, self.seg_dir, auth, ref)
        self.recorded = write_recording(self.opts.out / "recording.mcap", ev, rec, self._meta,
                                        self.epoch)
        s = results.summary(self.core, ev, rec, counts, wall, endpoint=self.endpoint,
                            recorded_messages=self.recorded)
        if self.hosts is not None:  # --netns: where each process ran
            s["netns"] = {"tag": self.hosts.tag,
                          "hosts": {h: self.hosts.addr(h) for h in self.hosts.everyone()}}
        s["simulator"] = results.reference_comparison(self.sc, rec, ref)
        if self.cpu_running:  # from the start command to the end of the rounds
            s["cpu_running_s"] = {k: round(v, 3) for k, v in self.cpu_running.items()}
        reasons = verdict_reasons(ev) + [
            f"{who} took a command this supervisor did not send (seq {seq})"
            for who, seq in foreign_commands(ev)]
        if self.aborted is not None:
            s["aborted"] = self.aborted
            reasons.append(f"the run could not go on: {self.aborted}")
        self.judge_integrity(s, s.pop("intrusions", []), reasons, results.command_halts(ev))
        # reading the segments, checking every tag, the record, the recording, the verdict
        s["judged_seconds"] = round(time.perf_counter() - t0, 3)
        output.write_summary(self.opts.out / "summary.json", s)
        output.write_trajectory(self.opts.out / "trajectory.csv", rec, self.sc.offsets())
        return s

    def judge_integrity(self, summary: dict, findings: list[dict] | None = None,
                        reasons: list[str] | None = None,
                        command_halts: list[tuple[int, int, int | None]] | None = None) -> None:
        """The core's integrity judgement, with how this run was secured."""
        security = {**self._security_summary(),
                    "message_auth": "keyed blake2b-128 per sender-recipient pair"
                    if self.auth.secure else None}
        self.core.judge_integrity(summary, security, findings or [], reasons or [],
                                  command_halts or [])

    # ------------------------------------------------------------ the whole run
    async def run(self) -> dict:
        opts = self.opts
        opts.out.mkdir(parents=True, exist_ok=True)
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, self._interrupt)
        wall = 0.0
        self.reference = results.reference_in_background(self.sc)
        try:
            if self.preforked is not None:
                self.forks = await ForkServer.attach(self.preforked)
            elif self._forks_children:  # its imports overlap _open
                self.forks = await ForkServer.start(self._forkserver_log(), child_env())
            await self._open(loop)
            if opts.spawn:
                await self.spawn_all()
            await self.spawn_companions()
            await self.wait_live()
            await self._reference_made()
            await self.start_clock()
            cpu0 = self.cpu_times()
            try:
                await self._watch()
            except RuntimeFailure as e:  # the run cannot go on: it is still judged
                self.aborted = str(e)
            self.t_end = time.monotonic()
            cpu1 = self.cpu_times()
            self.cpu_running = {k: cpu1[k] - cpu0[k] for k in cpu1 if k in cpu0}
        finally:
            if self.t_start is not None:
                wall = (self.t_end or time.monotonic()) - self.t_start
            await self._shutdown()
        before = self._judging_is_interruptible(loop)
        try:
            s = self.summary(wall)
        finally:
            for sig, handler in before.items():
                signal.signal(sig, handler)
        if self.aborted is not None:
            raise RuntimeFailure(f"{self.aborted}\n(summary.json written: verdict {s['verdict']})")
        return s

    def _judging_is_interruptible(self, loop: asyncio.AbstractEventLoop) -> dict:
        """Judging holds the loop (tens of seconds for a long run), so the loop's handlers
        would keep a Ctrl-C or SIGTERM waiting until it ends: from here either stops the
        process at once (KeyboardInterrupt, through every ``finally``). The segments stay:
        ``dat-mesh recover`` judges them later."""
        def stop_now(signum: int, _frame: object) -> None:
            raise KeyboardInterrupt(signal.Signals(signum).name)

        before = {}
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.remove_signal_handler(sig)
            before[sig] = signal.signal(sig, stop_now)
        if self.opts.progress or self.core.interrupted:
            print(f"judging the run from its segments (Ctrl-C again stops now; `dat-mesh "
                  f"recover {self.opts.out}` judges it later)", file=sys.stderr, flush=True)
        return before

    async def _reference_made(self, timeout: float = 60.0) -> None:
        """Wait, before the start, for the simulator's reference made in the background.

        Loading the compiled kernels holds the GIL for about a second. With the children
        forked ready-imported they are live before that is over, and a run started then had
        its supervisor's loop starved while the first rounds flew: the spool of estimates
        waited seconds to be recorded (a recording cut by SIGKILL then lost them) and the
        run's first second was measured on a core the reference took. The wait is what is
        left of that second; a reference that takes longer than ``timeout`` goes on beside
        the run, as before (its errors are reported at the end, where it is used)."""
        if self.reference is None or self.reference.done():
            return
        with contextlib.suppress(Exception):
            await asyncio.wait_for(asyncio.shield(asyncio.wrap_future(self.reference)), timeout)

    async def _open(self, loop: asyncio.AbstractEventLoop) -> None:
        """Credentials, router, session, keys, recorder and subscriptions; run.json."""
        from dat_mesh.procs.child import quiet_gc

        opts = self.opts
        stale = clear_stale(self.seg_dir, self.run_id)
        if stale:
            print(f"removed {len(stale)} segments of an earlier run from {self.seg_dir}",
                  file=sys.stderr, flush=True)
        self.creds = self._credentials()
        self.launch = Launch(opts.scenario_path, self.run_id, opts.mode, opts.out, self.seg_dir,
                             opts.zenoh_config, dict(opts.overrides), self.creds, hosts=self.hosts)
        if self.hosts is not None:
            self.endpoint = await self._start_router()
        elif opts.router is None:
            self.router = router = open_router(opts.port, lease_ms=self.sc.network.lease_ms,
                                               override=opts.zenoh_config, identity=self._id(ROUTER))
            self.endpoint = router.endpoint
        else:
            self.endpoint = opts.router
        self.launch.endpoint = self.endpoint
        self.tr = ZenohTransport.open(
            agent_config(self.endpoint, opts.mode, self.sc.network.lease_ms,
                         override=opts.zenoh_config, identity=self._id(SUPERVISOR)), loop)
        self.tr.coalesce_deliveries(DELIVERY_BATCH)
        self._set_up_keys()
        if self.own_creds and self.creds is not None:
            # router and session open, keys loaded: every secret leaves the disk
            self.launch.secrets = self.creds.take_secrets()
        self.open_live()
        if self.live is not None:
            self.live_rec = Recorder(None, live=self.live, align_samples=True)
        self.sink = SegmentSink(self.journal, self.seg_dir)
        self._sink_task = asyncio.ensure_future(self.sink.run())
        quiet_gc()
        self.tr.declare_publisher(self.keys.cmd_all(), block=True)
        self._subscribe()
        self.tr.watch_liveliness(self.keys.alive_all(), self.on_liveliness)
        self.tr.declare_token(self.keys.alive_supervisor())
        self.publish_meta()
        output.write_summary(opts.out / "run.json", {
            "run_id": self.run_id, "endpoint": self.endpoint, "pid": os.getpid(),
            "creds": str(self.creds.root) if self.creds else None,
            "creds_made_by_run": self.own_creds})
        print(f"run {self.run_id} on {self.endpoint} (written to {opts.out / 'run.json'})",
              file=sys.stderr, flush=True)

    # ------------------------------------------------------------ what the supervisor takes
    def _subscribe(self) -> None:
        """The kinds of :data:`LIVE_KINDS`, on the loop as they arrive: a few dozen samples a
        second per agent, none of the per-round traffic."""
        assert self.tr is not None
        for kind in LIVE_KINDS:
            self.tr.subscribe(f"{self.keys.prefix}/{kind}/*", self.on_sample)

    async def _watch(self) -> None:
        """The running phase: the drills beside the monitor, until the core says done."""
        from dat_mesh.console import progress_bar

        drills = asyncio.ensure_future(self._drills())
        try:
            with progress_bar(f"run {self.sc.name}", self.sc.n_rounds, self.opts.progress) as upd:
                await self.monitor(upd)
        finally:
            # the flag as well as the cancel: on Python 3.11 asyncio.wait_for (the drills'
            # nap) swallows a cancel that comes as the event it waits for is set, and the
            # drills' loop went on for ever (a real-time crash drill's run hung after its end)
            self._drills_over = True
            drills.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await drills

    def _set_up_keys(self) -> None:
        """Secure by default: the run's message keys, one identity per process; the
        supervisor keeps the master and checks every message it records."""
        from dat_mesh.protocol.auth import load_keyring

        if self.opts.insecure:
            return
        if self.opts.identity is not None:  # attach through a router: `dat-mesh creds` made them
            auth = load_keyring(self.opts.identity, self.run_id)
        else:
            assert self.creds is not None  # RunCredentials.for_scenario wrote the keys too
            auth = load_keyring(self.creds.root / SUPERVISOR, self.run_id)
        if auth.master is None:
            raise RuntimeFailure(f"{auth.me}: not the supervisor's message keys")
        auth.declare_puts(RunChannels.of_scenario(self.sc))
        self.core.auth = auth

    def open_live(self) -> None:
        """--live: the Foxglove WebSocket server the recorder mirrors its channels to."""
        if self.opts.live is None:
            return
        from dat_mesh.procs.live import LiveView

        try:
            self.live = LiveView(self.opts.live)
        except Exception as e:  # noqa: BLE001 - the SDK raises its own types (port in use...)
            raise RuntimeFailure(f"--live: cannot serve on 127.0.0.1:{self.opts.live}: {e}") from e
        print(f"live view: {self.live.url} (Foxglove: Open connection > Foxglove WebSocket)",
              file=sys.stderr, flush=True)

    def _credentials(self) -> RunCredentials | None:
        """This run's credentials: none (--insecure), the given ones (--creds, for a router
        or processes started by hand), or fresh ones in ``<out>/creds`` for this run only."""
        opts = self.opts
        if opts.insecure:
            return None
        if opts.identity is not None:
            if opts.spawn or opts.router is None:
                raise RuntimeFailure("--identity (the supervisor's own) serves --router with "
                                     "--attach only; spawning or an embedded router needs --creds")
            return None
        if opts.creds is not None:
            creds = RunCredentials.load(opts.creds)
            if creds.run != self.run_id:
                raise RuntimeFailure(f"--creds {opts.creds} are for run {creds.run!r}, "
                                     f"not {self.run_id!r} (give --run-id {creds.run})")
            return creds
        if opts.router is not None or not opts.spawn:
            raise RuntimeFailure("an external router or agents started by hand need the run's "
                                 "credentials: --creds DIR (from `dat-mesh creds`), or --insecure")
        self.own_creds = True
        hosts = DEFAULT_HOSTS
        if self.hosts is not None:  # --netns: certificates name the bridge addresses dialled
            hosts = (*hosts, self.hosts.addr("hub"), *(self.hosts.addr(n) for n in self.hosts.names))
        return RunCredentials.for_scenario(opts.out / "creds", self.run_id, self.sc, hosts=hosts)

    def _id(self, who: str) -> Identity | None:
        if who == SUPERVISOR and self.opts.identity is not None and not self.opts.insecure:
            return Identity(self.opts.identity).check()
        return None if self.creds is None else self.creds.identity(who)

    def _security_summary(self) -> dict:
        if self.opts.insecure:
            return {"mode": "insecure", "link": "tcp", "access_control": None}
        where = self.creds.root if self.creds is not None else self.opts.identity
        return {"mode": "mtls-acl", "link": "tls", "access_control": "deny-by-default",
                "identities": len(self.creds.identities) if self.creds is not None else None,
                "creds": str(where), "generated": self.own_creds}

    async def _drills(self) -> None:
        try:
            await self.enact_events()
        except Exception as e:  # noqa: BLE001 - reported in the summary, the run goes on
            log.error("membership drill failed: %s", e)
            self.core.failure(f"membership drill failed: {e}", time.time())
        finally:
            self.drills.stop()
            self.wake.set()

    def _interrupt(self) -> None:
        if not self.core.interrupted:  # in its own record: `recover` reads it from there
            self.journal.event("interrupted", time.time_ns())
        self.core.interrupted = True
        self.stop_event.set()

    async def _shutdown(self) -> None:
        """Stop agents (command, then signals), close the recording, the session, the router."""
        self.core.stopping = True
        self.drills.stop()
        for f in self._bg:
            f.cancel()
        try:
            if self.tr is not None and not self.tr.closed:
                with contextlib.suppress(Exception):
                    self.send("stop")
            kids = (list(self.children.values()) + self.retired
                    + [c for _, c in self.prespawned.values()])
            if kids:
                deadline = time.monotonic() + 2.0
                while any(c.returncode is None for c in kids) and time.monotonic() < deadline:
                    await asyncio.sleep(0.05)
                await stop_all(kids, grace=2.0)
            # let the last telemetry in flight arrive before closing the recording
            await asyncio.sleep(0.1)
        finally:
            if self.tr is not None:
                self.tr.close()
            if self._sink_task is not None:
                self._sink_task.cancel()
            if self.sink is not None:
                self.sink.close()  # the supervisor's own record, complete
            for fd in self._streams.values():
                os.close(fd)
            self._streams.clear()
            if self.live_rec is not None:
                self.live_rec.close()
            if self.live is not None:
                self.live.close()
            if self.router is not None:
                self.router.close()
            if self.router_child is not None:
                await stop_all([self.router_child], grace=2.0)
            if self.forks is not None:
                await self.forks.close()
            if self.own_creds and self.creds is not None:
                self.creds.forget_secrets()  # a finished run's keys serve nobody



#: the longest list of agents an error line spells out [characters]
AGENTS_TEXT_MAX = 160


def _agents_text(ids: list[int]) -> str:
    """``agents 2,5`` or ``10000 agents: 1..10000``: an error line names a large run's agents
    as runs of ids, cut at :data:`AGENTS_TEXT_MAX` characters (it once listed 10,000)."""
    from dat_mesh.results.tables import id_ranges

    text = id_ranges(list(ids))
    if len(text) > AGENTS_TEXT_MAX:
        text = text[:AGENTS_TEXT_MAX].rsplit(",", 1)[0] + ",..."
    return f"agents {text}" if len(ids) <= 12 else f"{len(ids)} agents: {text}"


def run_networked(opts: RunOptions) -> dict:
    text = opts.scenario_path.read_text()
    sc = load_scenario(opts.scenario_path)
    if opts.overrides:
        sc = with_overrides(sc, **opts.overrides)
    net = sc.net_events()
    if net and not opts.netns:
        kinds = ", ".join(sorted({e.kind for e in net}))
        raise RuntimeFailure(f"the scenario has packet-level events ({kinds}):"
                             " they need every process in its own network namespace "
                             "(dat-mesh run --netns, as root with nftables)")
    sup = Supervisor(sc, opts, text)
    if opts.netns:
        return _run_in_namespaces(sup)
    sup.prefork()
    try:
        return asyncio.run(sup.run())
    finally:
        if sup.preforked is not None:
            sup.preforked.discard()


def _run_in_namespaces(sup: Supervisor) -> dict:
    """--netns: one namespace per agent and the injector on a private bridge; the router and
    this supervisor on the hub. Everything is deleted afterwards, processes killed by PID."""
    from dat_mesh.net import netns

    opts = sup.opts
    why = netns.why_not(nft=bool(sup.sc.net_events()))
    if why:
        raise RuntimeFailure(f"--netns is not available here: {why}")
    if opts.router is not None or not opts.spawn:
        raise RuntimeFailure("--netns starts its own router and processes: "
                             "it does not combine with --router or --attach")
    if opts.zenoh_config is None:
        opts.out.mkdir(parents=True, exist_ok=True)
        path = opts.out / "zenoh-netns.json5"
        path.write_text(json.dumps(NETNS_ZENOH) + "\n")
        opts.zenoh_config = str(path)
    restarts = any(e.kind == "router_restart" for e in sup.sc.events)
    if restarts and sup.sc.run.clock == "lock-step" and opts.mode == "client":
        raise RuntimeFailure(
            "router_restart in lock-step with --mode client: every token vanishes with the "
            "router, lock-step agents take that for their neighbours' deaths and finish alone "
            "(measured: the rounds after the restart were neither the simulator's nor "
            "recorded); use peer mode, or clock real-time")
    names = [f"agent{a}" for a in sup.views] + ["injector"]
    with netns.Hosts(names) as hosts:
        sup.hosts = hosts
        with hosts.entered("hub"):
            return asyncio.run(sup.run())
