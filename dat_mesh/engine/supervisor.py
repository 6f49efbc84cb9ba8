"""The supervisor's decisions, with no I/O: events in, decisions and actions out.

What the supervisor knows and decides lives here: each agent's liveliness, state, progress
and telemetry rows; the injector's; the membership timeline it enacts (the drill plan, the
incarnations); which telemetry and status it believes (the ``ahead`` limit, a ``stopped``
status only from a process that may stop); the hostile messages it saw; the restart policy;
when the run is done, has failed or must go on; and, at the end, the integrity judgement
(commands it did not send, forged stops, a lock-step run off the simulator, an insider's
equivocation). Nothing here opens a socket, sleeps or reads a clock: every event carries
``now`` (seconds since the Unix epoch, the clock the run's start epoch is on). The asyncio +
zenoh process :class:`dat_mesh.procs.supervisor.Supervisor` is the driver (router, processes,
timers, recorder, console); :func:`dat_mesh.results.networked.rebuild_from_recording` feeds a recording
through the same core.

Decisions read typed fields only: a paused agent is ``Status.halt_round``, a stop by command
``Status.halt``, a child is a :class:`Role`, never words taken apart.
"""

from __future__ import annotations

import enum
import logging
import math
import signal
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dat_mesh.engine.tokens import TokenBook
from dat_mesh.errors import WireError
from dat_mesh.protocol import identity as ident
from dat_mesh.protocol import wire
from dat_mesh.protocol.auth import INSECURE, Keyring
from dat_mesh.protocol.channels import sender_of
from dat_mesh.protocol.keyexpr import RunKeys
from dat_mesh.spec.injection import resolve as resolve_injections
from dat_mesh.spec.membership import Transition
from dat_mesh.spec.scenario import Scenario

log = logging.getLogger("dat_mesh.procs.supervisor")

PRESPAWN_S = 4.0  # real-time rejoins start their process this long before the instant
MAX_INTRUSIONS = 64  # distinct (key, reason) pairs remembered in full
REAL_TIME_AHEAD_S = 1.0  # real-time: telemetry up to the tick due now plus this [s]
#: meta/run lists the live graph's edges up to this many; a larger graph's are left to the
#: scenario's text and counted in ``info.edges_omitted`` (a 10,000-agent graph's 20,000 edges
#: with the scenario made a meta that every reader dropped as oversize; see protocol/limits.py)
META_EDGES_MAX = 2000


# ------------------------------------------------------------------------- roles
class RoleKind(enum.Enum):
    AGENT = "agent"
    HOST = "host"  # an agent host: one process, a block of agents
    INJECTOR = "injector"
    ROUTER = "router"
    COMPANION = "companion"  # a drill's extra process (a rogue); its exit is nobody's failure


@dataclass(frozen=True)
class Role:
    """A child process of the run, typed: ``Role.agent(3)``, ``Role.INJECTOR``..."""

    kind: RoleKind
    number: int | None = None  # the agent id (1-based) of an agent
    name: str = ""  # a companion's name

    @staticmethod
    def of_agent(a: int) -> Role:
        return Role(RoleKind.AGENT, a)

    @staticmethod
    def of_host(h: int) -> Role:
        return Role(RoleKind.HOST, h)

    @staticmethod
    def companion(name: str) -> Role:
        return Role(RoleKind.COMPANION, None, name)

    @property
    def is_agent(self) -> bool:
        return self.kind is RoleKind.AGENT

    @property
    def label(self) -> str:
        """How people (logs, ``summary.failures``) name it: ``agent 3``, ``injector``."""
        if self.kind is RoleKind.AGENT:
            return f"agent {self.number}"
        if self.kind is RoleKind.HOST:
            return f"host {self.number}"
        return self.name if self.kind is RoleKind.COMPANION else self.kind.value

    def __str__(self) -> str:
        return self.label


INJECTOR_ROLE = Role(RoleKind.INJECTOR)
#: a real-time injector leaving this close to the horizon [s] has ended its stream (its
#: periods are RT_PERIOD long; a busy machine wakes it late for the last)
INJECTOR_END_SLACK = 0.25
ROUTER_ROLE = Role(RoleKind.ROUTER)


# ------------------------------------------------------------------------- books
class HostBooks:
    """Agent hosts as the supervisor follows them live: each host's newest sampled round
    (its block's x and phi there) and status. The record of the run is the hosts' segments'."""

    def __init__(self, sc: Scenario, blocks: list[list[int]]) -> None:
        self.blocks = blocks
        self.rows = [np.asarray(b, np.int64) - 1 for b in blocks]
        self.latest: dict[int, tuple[int, np.ndarray, np.ndarray, np.ndarray]] = {}
        self.top = np.full(len(blocks), -1)  # newest round each host reported
        self.claimed = np.full(len(blocks), -1)  # ... and claimed, believed or not
        self.status: dict[int, dict] = {}

    def take(self, h: int, f: dict[str, Any]) -> int:
        """One decoded sample of host h (its last round kept); the last round it holds."""
        R = f["rounds"]
        last = f["k0"] + R - 1
        if last > self.top[h]:
            self.latest[h] = (last, f["x"][R - 1], f["phi"][R - 1], f["running"][R - 1])
            self.top[h] = last
        return int(self.top[h])


@dataclass
class AgentView:
    """What the supervisor knows of one agent, from its messages and its token."""

    agent: int
    alive: bool = False
    state: str = "unknown"
    rounds: int = 0
    status: dict = field(default_factory=dict)  # the newest status believed, as received
    halt: wire.HaltCause | None = None
    halt_round: int | None = None
    equivocators: set[int] = field(default_factory=set)  # senders it says it caught (a claim)
    latest: wire.TelemetryRow | None = None  # its newest sampled row (the console's error)
    top: int = -1  # the newest round it sampled
    # the newest round its authenticated samples claimed, believed or not: it bounds how far
    # the others can be (see telemetry_limit), never how far it can be itself
    claimed: int = -1
    incarnation: int = 0
    lateness_trace: list[tuple[float, float]] = field(default_factory=list)  # (t, p99 recent)


@dataclass
class InjectorView:
    alive: bool = False
    status: dict = field(default_factory=dict)
    lost: bool = False
    lost_at: float | None = None

    def as_dict(self) -> dict:
        return {"alive": self.alive, "status": self.status, "lost": self.lost,
                "lost_at": self.lost_at}


@dataclass
class Proc:
    """A spawned child as the core sees it: whether its exit is expected, how it ended."""

    pid: int
    expected_exit: bool = False
    returncode: int | None = None


@dataclass(frozen=True)
class Failure:
    role: Role | None  # None: the supervisor itself (a drill that went wrong)
    pid: int | None
    exit_code: int | None
    t: float
    stderr_tail: str

    def as_dict(self) -> dict:
        out: dict[str, Any] = {"role": "supervisor" if self.role is None else self.role.label,
                               "exit_code": self.exit_code, "t": self.t,
                               "stderr_tail": self.stderr_tail}
        if self.pid is not None:
            out["pid"] = self.pid
        return out


# ------------------------------------------------------------------------- actions
@dataclass(frozen=True)
class PublishMeta:
    """Re-publish the run descriptor (membership changed)."""


@dataclass(frozen=True)
class Restart:
    """Start agent ``agent`` again after ``delay`` s (restart policy, attempt ``attempt``)."""

    agent: int
    delay: float
    attempt: int


@dataclass(frozen=True)
class Progress:
    """The run goes on: round k of K (for the progress bar)."""

    k: int
    K: int
    info: str


@dataclass(frozen=True)
class Finished:
    """Every agent is done (the horizon, a scheduled stop, or its process ended)."""


@dataclass(frozen=True)
class Abort:
    """The run cannot go on: why."""

    why: str


Assessment = Progress | Finished | Abort


# ------------------------------------------------------------------------- the core
class SupervisorCore:
    """The supervisor's state and decisions for one run of scenario ``sc``.

    ``auth`` opens (authenticates) what arrives; ``spawns`` says whether the supervisor
    starts the processes itself (then a ``stopped`` status is believed only from a process
    that may stop), ``tel_batch`` is the agents' telemetry batch.
    """

    def __init__(self, sc: Scenario, run_id: str, *, auth: Keyring = INSECURE,
                 spawns: bool = True, tel_batch: int = wire.TEL_BATCH) -> None:
        self.sc = sc
        self.run_id = run_id
        self.keys = RunKeys(run_id)
        self.auth = auth
        self.spawns = spawns
        self.tel_batch = tel_batch
        n = sc.network.agents
        self.views = {a: AgentView(a) for a in range(1, n + 1)}
        # agent hosts: the processes are the hosts; membership and verdicts stay per agent
        self.blocks = sc.host_blocks()
        self.host_of = ({a: h for h, ids in enumerate(self.blocks) for a in ids}
                        if self.blocks is not None else {})
        self.hosts = HostBooks(sc, self.blocks) if self.blocks is not None else None
        self.injector = InjectorView()
        self.injections = resolve_injections(sc)
        self.drops = wire.DropCounter("supervisor")
        self.partitioned_agents = {a for ev in sc.events if ev.kind == "partition" for a in ev.agents}
        # built once: a run descriptor goes out on every membership change, and building the
        # graph of 10,000 agents (20,000 edges) each time took 40 ms a token
        self.topology = topo = sc.topology()
        self.neighbours = {a: {j + 1 for j in topo.neighbours(a - 1)} for a in self.views}
        self.epoch: float | None = None
        self.started = False  # the start command went out
        self.stopping = False
        self.interrupted = False
        self.pending_events = bool(sc.events)
        self.events_log: list[dict] = []  # liveliness changes
        self.enacted: list[dict] = []  # membership events as carried out
        self.failures: list[Failure] = []
        self.intrusions: list[dict] = []
        self.restarts: dict[int, int] = {}
        self.restarting = 0  # restarts decided and not yet carried out
        self.procs: dict[Role, Proc] = {}
        self.rss_mb: dict[str, float] = {}
        self.rss_trace: dict[str, list[float]] = {}
        self.statuses = 0  # statuses believed: a driver waiting on an agent's state wakes on them
        self.tokens = TokenBook()  # the agents' tokens, by session, and those declared stale
        self._cmd_seq = 0
        self._meta_seq = 0
        self._sent_cmds: set[int] = set()
        #: the seq of the stop that ends the run (sent once every agent looked finished)
        self.final_stop: int | None = None
        self._sent_meta: set[int] = set()

    # ------------------------------------------------------------ clocks
    def run_time(self, now: float) -> float:
        """Run time [s] at wall time ``now``: since the start epoch, or 0 before it."""
        return 0.0 if self.epoch is None else now - self.epoch

    # ------------------------------------------------------------ messages
    def on_sample(self, key: str, payload: bytes, now: float) -> bytes | None:
        """A put on the run's keys. Returns the authenticated payload (what the recording
        keeps), or None when it was refused before decoding (it is counted and remembered)."""
        parts = self.keys.parse(key)
        if parts is None:
            return None
        try:
            payload = self.auth.open(key, payload)
        except WireError as e:
            self.drops.drop_error(e, key)
            self._intrusion(key, e.reason, e.detail, applied=False, now=now)
            return None
        try:
            if parts.kind == "tel":
                self._on_telemetry(wire.decode_telemetry(payload, key_agent=parts.agent,
                                                         dim=self.sc.signals.dim), key, now)
            elif parts.kind == "status":
                self._on_status(wire.decode_status(payload, key_agent=parts.agent), key, now)
            elif parts.kind in ("cmd", "meta"):
                self._on_own_message(parts.kind, payload, key, now)
            elif parts.kind == "htel" and self.hosts is not None:
                self._on_host_telemetry(parts.host, payload, key, now)
            elif parts.kind == "hstatus" and self.hosts is not None:
                self._on_host_status(wire.decode_host_status(payload, key_host=parts.host), key,
                                     now)
        except WireError as e:
            self.drops.drop_error(e, key)
        except KeyError:
            self.drops.drop("not_agent", key, key)
        return payload

    def _on_status(self, msg: wire.Status, key: str, now: float) -> None:
        if msg.sender == "injector":
            self.injector.status = msg.model_dump()
            return
        v = self.views[msg.sender]
        if msg.rounds > self.telemetry_limit(msg.sender, now) + 1:
            # not believed for progress; whether it lies is the evidence's to say
            self.drops.drop("ahead", f"agent {msg.sender} status at round {msg.rounds}", key)
            return
        v.status = msg.model_dump()
        v.state = msg.state
        v.halt, v.halt_round = msg.halt, msg.halt_round
        # an accusation is a claim (the evidence checks it); a receiver takes estimates from
        # its neighbours only, so it can accuse no one else
        v.equivocators.update(s for s in msg.equivocators if s in self.neighbours[msg.sender])
        if "p99_recent" in msg.lateness and len(v.lateness_trace) < 100_000:
            v.lateness_trace.append((self.run_time(now), msg.lateness["p99_recent"]))
        v.incarnation = msg.inc
        v.rounds = max(v.rounds, msg.rounds)
        self.statuses += 1

    def _on_telemetry(self, msg: wire.Telemetry, key: str, now: float) -> None:
        """A sampled row (progress, the live view); one for rounds the run cannot have reached
        yet is not believed for progress (the evidence judges it)."""
        v = self.views[msg.sender]
        limit = self.telemetry_limit(msg.sender, now)
        last = msg.rows[-1]
        v.claimed = max(v.claimed, last.k)
        if last.k > limit:
            self.drops.drop("ahead", f"agent {msg.sender} rows up to round {last.k}, "
                            f"the run can be at {limit} at most", key)
            return
        if last.k >= v.top:
            v.latest = last  # (a dump of each sampled row was a tenth of the intake)
            v.top = last.k
        v.rounds = max(v.rounds, last.k + 1)

    def _on_host_telemetry(self, h: int | None, payload: bytes, key: str, now: float) -> None:
        """A host's telemetry batch (arrays for its whole block), taken in by slices; a batch
        for rounds the run cannot have reached yet is refused (``ahead``)."""
        assert self.hosts is not None and self.blocks is not None
        if h is None or not 0 <= h < len(self.blocks):
            self.drops.drop("not_agent", f"no host {h}", key)
            return
        block = self.blocks[h]
        f = wire.decode_host_telemetry(payload, key_host=h, agents=len(block),
                                       dim=self.sc.signals.dim, law=self.sc.law.kind)
        last = f["k0"] + f["rounds"] - 1
        limit = self.telemetry_limit(block[0], now)
        self.hosts.claimed[h] = max(self.hosts.claimed[h], last)
        if last > limit:
            self.drops.drop("ahead", f"host {h} rows up to round {last}, the run can be at "
                            f"{limit} at most", key)
            return
        top = self.hosts.take(h, f)
        for a in block:
            v = self.views[a]
            v.top = max(v.top, top)
            v.rounds = max(v.rounds, top + 1)

    def _on_host_status(self, msg: wire.HostStatus, key: str, now: float) -> None:
        """A host's status, as each of its agents' state: the agents it has out (left)
        are ``stopped`` at their round, the others share the host's state and halt."""
        assert self.hosts is not None and self.blocks is not None
        if not 0 <= msg.sender < len(self.blocks):
            self.drops.drop("not_agent", f"no host {msg.sender}", key)
            return
        block = self.blocks[msg.sender]
        if msg.rounds > self.telemetry_limit(block[0], now) + 1:
            self.drops.drop("ahead", f"host {msg.sender} status at round {msg.rounds}", key)
            return
        self.hosts.status[msg.sender] = msg.model_dump()
        out = dict(zip(msg.out, msg.out_round, strict=True))
        for a in block:
            v = self.views[a]
            if a in out:
                v.state, v.halt, v.halt_round = "stopped", "leave", out[a]
            else:
                v.state, v.halt, v.halt_round = msg.state, msg.halt, msg.halt_round
            v.rounds = max(v.rounds, msg.rounds)
            v.status = {"host": msg.sender, "state": v.state}
        self.statuses += 1

    def telemetry_limit(self, agent: int, now: float) -> int:
        """The newest round agent ``agent`` can have reached: real-time, the tick due now (plus
        a second); lock-step, a neighbour cannot be more than one round ahead of another, so
        no agent is further than n rounds (plus two telemetry batches in flight) ahead of the
        furthest other agent. A partitioned agent integrates alone: only the horizon holds."""
        K = self.sc.n_rounds
        if self.sc.run.clock == "real-time":
            if self.epoch is None:
                return -1
            return int((now - self.epoch + REAL_TIME_AHEAD_S) / self.sc.run.dt)
        if agent in self.partitioned_agents or len(self.views) == 1:
            return K
        # progress as the telemetry rows show it (a status cannot raise the limit)
        if self.hosts is not None:  # hosts: no host runs more than n rounds ahead of another
            h = self.host_of[agent]
            seen = np.maximum(self.hosts.top, self.hosts.claimed)  # as for agents, below
            others = max((int(t) + 1 for g, t in enumerate(seen) if g != h and t >= 0),
                         default=0)
            if len(self.hosts.blocks) == 1:
                return K
            return min(K, others + 2 * wire.TEL_MAX_ROWS + len(self.views))
        # the others' claims count, not only what was believed: when this supervisor falls
        # behind (a loaded machine: its intake paused for more than the allowance while the
        # agents ran on), every agent's next batch is past what the others' believed rows
        # show, and a limit from believed rows alone would refuse them all, for good
        others = max((max(v.top, v.claimed) + 1 for a, v in self.views.items()
                      if a != agent and (v.top >= 0 or v.claimed >= 0)), default=0)
        return min(K, others + 2 * self.tel_batch + len(self.views))

    def _on_own_message(self, kind: str, payload: bytes, key: str, now: float) -> None:
        """A command or meta on the run's keys that this supervisor did not send is an
        intrusion that reached the agents (it passed authentication, or there is none)."""
        msg = wire.decode_command(payload) if kind == "cmd" else wire.decode_meta(payload)
        sent = self._sent_cmds if kind == "cmd" else self._sent_meta
        if msg.seq not in sent:
            what = msg.cmd if isinstance(msg, wire.Command) else "meta"
            self._intrusion(key, "forged", f"{what} (seq {msg.seq}) not sent by this supervisor",
                            applied=True, now=now)

    def _intrusion(self, key: str, reason: str, detail: str, *, applied: bool, now: float) -> None:
        """Remember a hostile message: the first few in full, the rest counted."""
        item = next((i for i in self.intrusions if i["key"] == key and i["reason"] == reason), None)
        if item is None:
            if len(self.intrusions) >= MAX_INTRUSIONS:
                return
            item = {"key": key, "reason": reason, "detail": detail[:200], "count": 0,
                    "applied": applied, "t": self.run_time(now)}
            self.intrusions.append(item)
            log.warning("hostile message on %s: %s (%s)", key, reason, detail[:200])
        item["count"] += 1

    def on_token(self, key: str, alive: bool, now: float) -> list[PublishMeta]:
        """A liveliness token appeared or vanished."""
        parts = self.keys.parse(key)
        if parts is None:
            return []
        t = self.run_time(now)
        if parts.agent is not None and parts.agent in self.views:
            a = parts.agent
            others = self.tokens.live_keys(a) - {key}
            if alive and others:  # the same identity's token from a second session
                self._intrusion(key, "token", f"a second session holds agent {a}'s token "
                                f"(besides {sorted(k.rsplit('/', 1)[-1] for k in others)})",
                                applied=False, now=now)
            changed = self.tokens.on_token(a, key, alive)
            if changed is None:
                return []
            self.views[a].alive = changed
            self.events_log.append({"t": t, "agent": a, "event": "alive" if changed else "gone"})
            return [PublishMeta()] if self.started and not self.stopping else []
        if key == self.keys.alive_injector():
            if self.injector.alive and not alive and not self.stopping \
                    and not self._injector_done(t):
                self._lose_injector(t)
                log.warning("the injector left the run at t = %.3f s", t)
            self.injector.alive = alive
        return []

    def tokens_of(self, role: Role) -> dict[int, set[str]]:
        """The live tokens of the agents a process runs (an agent's, or a host's block)."""
        if role.kind is RoleKind.AGENT and role.number is not None:
            agents = [role.number]
        elif role.kind is RoleKind.HOST and role.number is not None and self.blocks is not None:
            agents = self.blocks[role.number]
        else:
            return {}
        return {a: self.tokens.live_keys(a) for a in agents}

    def outlived(self, left: dict[int, set[str]], now: float) -> list[tuple[int, list[str]]]:
        """Tokens still up a grace after their process ended (``left``: what was up when it
        ended): someone else's session holds them. Each is an intrusion naming the agent, is
        no longer counted, and goes out as a ``gone`` notice: (agent, keys) to send."""
        out = []
        for a, keys in left.items():
            still = sorted(keys & self.tokens.live_keys(a))
            if not still:
                continue
            self._intrusion(still[0], "token", f"agent {a}'s token outlived its process: "
                            "another session holds its identity", applied=False, now=now)
            changed = self.tokens.declare_stale(a, still)
            if changed is not None:
                self.views[a].alive = changed
                self.events_log.append({"t": self.run_time(now), "agent": a, "event": "gone"})
            out.append((a, still))
        return out

    def _injector_done(self, t: float) -> bool:
        """A real-time injector's stream ends at the horizon (its last period may end just
        before it): going then is no loss, though agents may still be finishing."""
        return (self.sc.run.clock == "real-time" and self.started
                and t >= self.sc.run.duration - INJECTOR_END_SLACK)

    def _lose_injector(self, t: float) -> None:
        if not self.injector.lost:
            self.injector.lost = True
            self.injector.lost_at = t

    # ------------------------------------------------------------ processes
    def on_spawn(self, role: Role, pid: int, expected_exit: bool = False) -> None:
        self.procs[role] = Proc(pid, expected_exit)

    def expect_exit(self, role: Role) -> None:
        """We asked it to stop, leave, or killed it: its exit is nobody's failure."""
        p = self.procs.get(role)
        if p is not None:
            p.expected_exit = True

    def on_exit(self, role: Role, rc: int, tail: str, now: float) -> list[Restart]:
        """A child process ended with exit code ``rc``: a failure, or what was expected;
        an agent's failure may be restarted (the scenario's restart policy)."""
        p = self.procs.get(role)
        if p is None:
            p = self.procs[role] = Proc(-1)
        p.returncode = rc
        if p.expected_exit and rc in (0, -signal.SIGTERM, -signal.SIGKILL):
            return []
        if role.is_agent and rc == 0:
            assert role.number is not None
            v = self.views[role.number]
            if v.state == "stopped" or v.rounds >= self.sc.n_rounds:
                return []  # a scheduled leave, or done with the horizon
        if role.kind is RoleKind.INJECTOR and rc == 0 and self._injector_done(self.run_time(now)):
            return []  # a real-time injector ends with its stream, at the horizon
        if role.kind is RoleKind.HOST and rc == 0 and self.blocks is not None:
            assert role.number is not None
            if all(self.views[a].state == "stopped" or self.views[a].rounds >= self.sc.n_rounds
                   for a in self.blocks[role.number]):
                return []
        t = self.run_time(now)
        f = Failure(role, p.pid, rc, t, tail)
        self.failures.append(f)
        log.error("%s (pid %d) exited with code %s at t = %.3f s; last lines:\n%s",
                  role.label, p.pid, rc, t, tail)
        if role.kind is RoleKind.INJECTOR:
            self._lose_injector(t)
        if role.is_agent and not self.stopping:
            assert role.number is not None
            return self._restart(role.number)
        return []

    def _restart(self, a: int) -> list[Restart]:
        pol = self.sc.run.restart
        n = self.restarts.get(a, 0)
        if pol.policy != "on-failure" or n >= pol.max_restarts or not self.spawns:
            return []
        self.restarts[a] = n + 1
        self.restarting += 1
        return [Restart(a, pol.backoff * (2 ** n), n + 1)]

    def restarted(self, r: Restart, now: float) -> int:
        """A decided restart is carried out now: the new incarnation (it resumes from its
        checkpoint where the run is; see :class:`dat_mesh.engine.drills.Drills`)."""
        self.restarting -= 1
        inc = self.next_incarnation(r.agent)
        t = self.run_time(now)
        self.enacted.append({"t": t, "round": None, "kind": "restart", "agents": [r.agent],
                             "state": "preserved", "t_enacted": t, "attempt": r.attempt})
        log.warning("restarted agent %d (attempt %d of %d)", r.agent, r.attempt,
                    self.sc.run.restart.max_restarts)
        return inc

    def restart_dropped(self) -> None:
        """A decided restart will not happen (the run is stopping)."""
        self.restarting = max(0, self.restarting - 1)

    def next_incarnation(self, a: int, inc: int | None = None) -> int:
        """Agent a's next process is incarnation ``inc`` (default: one more); its state is
        unknown until it reports."""
        v = self.views[a]
        v.incarnation = v.incarnation + 1 if inc is None else inc
        v.state = "unknown"
        v.halt = v.halt_round = None
        return v.incarnation

    def failure(self, why: str, now: float) -> None:
        """The supervisor's own failure (a drill that went wrong): in the summary."""
        self.failures.append(Failure(None, None, None, self.run_time(now), why))

    # ------------------------------------------------------------ phases
    def waiting_for(self) -> tuple[list[int], bool]:
        """Before the start: agents not live and reporting yet, and whether the injector is
        still awaited."""
        missing = [a for a, v in self.views.items() if not (v.alive and v.state != "unknown")]
        # a host evaluates its block's injections itself: no injector process serves hosts
        return missing, bool(self.injections) and not self.injector.alive and self.hosts is None

    def not_started(self) -> list[int]:
        """After ``start``: agents that have not said they run (or stopped)."""
        return [a for a, v in self.views.items() if v.state not in ("running", "stopped")]

    def start(self, now: float) -> float:
        """The start epoch: a little in the future in real time, so that every agent starts
        its schedule together."""
        self.epoch = now + (0.3 if self.sc.run.clock == "real-time" else 0.0)
        self.started = True
        return self.epoch

    def paused(self, a: int, k: int) -> bool:
        """lock-step: agent a reports it stopped at its scheduled round k (a crash or a
        freeze waits there for its signal)."""
        v = self.views[a]
        return v.state == "stopped" and v.halt_round == k

    def token_gone(self, a: int) -> bool:
        return not self.views[a].alive

    def reached(self, k: int) -> bool:
        """lock-step: every running agent's telemetry reached round k (or the run is done)."""
        if k <= 0:
            return True
        ks = [v.top for v in self.views.values() if v.top >= 0 and v.state != "stopped"]
        return bool(ks) and min(ks) >= k or self.done()

    def done(self) -> bool:
        """Every agent finished: the horizon, or a believed stop, or its process ended."""
        if self.pending_events:
            return False
        return all(self._finished(a, v) for a, v in self.views.items())

    def _finished(self, a: int, v: AgentView) -> bool:
        if v.rounds >= self.sc.n_rounds:
            return True
        p = self.procs.get(self.role_of(a))
        # a "stopped" status counts for a process we did not spawn, or one that a drill
        # stops (its pause before SIGKILL / SIGSTOP); a spawned process that says "stopped"
        # but runs on is not believed (a status can be forged)
        if v.state == "stopped" and (p is None or p.expected_exit):
            return True
        if self.restarting:
            return False  # a restart is on its way
        return p is not None and p.returncode is not None  # killed by a drill, or died

    def role_of(self, a: int) -> Role:
        """The process that runs agent a: its own, or its host's."""
        h = self.host_of.get(a)
        return Role.of_agent(a) if h is None else Role.of_host(h)

    def assess(self, now: float, horizon_slack: float) -> Assessment:
        """What the monitor does next: finish, abort (a crash ends a lock-step run without
        events; a real-time run far past its horizon), or show progress."""
        if self.done():
            return Finished()
        # a crash (a non-zero exit) ends a lock-step run; an agent that exited 0 obeyed a
        # stop (perhaps a forged one: the verdict says so) and the run ends as it can
        crashed = [f for f in self.failures if f.role is not None and f.exit_code != 0
                   and f.role.kind in (RoleKind.AGENT, RoleKind.HOST)]
        if crashed and self.sc.run.clock == "lock-step" and not self.sc.events:
            f = crashed[0]
            assert f.role is not None
            return Abort(f"{f.role.label} died (exit {f.exit_code}):\n{f.stderr_tail}")
        if self.sc.run.clock == "real-time" and self.run_time(now) > self.sc.run.duration + horizon_slack:
            return Abort(f"the run passed its horizon by {horizon_slack:g} s")
        K = self.sc.n_rounds
        k, err = self.current_error()
        live = sum(v.alive for v in self.views.values())
        return Progress(min(k + 1, K), K, f"t={k * self.sc.run.dt:.2f}s live {live}/"
                        f"{len(self.views)} err {err:.3g}")

    def current_error(self) -> tuple[int, float]:
        """(round, tracking error) for the console: the oldest newest sample of the running
        agents, and the spread of their sampled x around the mean of their sampled phi (the
        samples are of nearby rounds, not one: a live view, not the verdict's figure)."""
        ks = [v.top for v in self.views.values() if v.top >= 0 and v.state != "stopped"]
        if not ks:
            return 0, math.nan
        k = min(ks)
        if self.hosts is not None:
            xs = [x[run] for _, x, _, run in self.hosts.latest.values() if run.any()]
            phis = [phi[run] for _, _, phi, run in self.hosts.latest.values() if run.any()]
            if not xs:
                return k, math.nan
            x, phi = np.concatenate(xs), np.concatenate(phis)
            return k, float(np.abs(x - phi.mean(axis=0)).max())
        rows = [v.latest for v in self.views.values() if v.latest is not None
                and v.state != "stopped"]
        if not rows:
            return k, math.nan
        x = np.array([r.x for r in rows])
        phi = np.array([r.phi for r in rows])
        return k, float(np.abs(x - phi.mean(axis=0)).max())

    # ------------------------------------------------------------ what the supervisor says
    def command(self, cmd: wire.CommandName, target: int | None, now: float,
                **args: wire.FreeValue) -> tuple[str, wire.Command]:
        """The next command (its seq remembered: a command we did not send is forged)."""
        key = self.keys.cmd_all() if target is None else self.keys.cmd(target)
        self._cmd_seq += 1
        self._sent_cmds.add(self._cmd_seq)
        if cmd == "stop" and target is None and self.stopping and self.final_stop is None:
            self.final_stop = self._cmd_seq
        return key, wire.Command(seq=self._cmd_seq, t=self.run_time(now), cmd=cmd, args=args)

    def meta(self, now: float, *, scenario_text: str, endpoint: str,
             overrides_json: str) -> tuple[str, wire.Meta]:
        """The run descriptor, with the topology induced by the live agents (Fig. 2(b))."""
        live = [a for a, v in self.views.items() if v.alive]
        mask = np.zeros(self.sc.network.agents, bool)
        mask[[a - 1 for a in live]] = True
        edges = self.topology.induced(mask).edges_one_based() if live else []
        omitted = 0
        if len(edges) > META_EDGES_MAX:  # a large graph: its edges are in the scenario's text
            omitted, edges = len(edges), []
        self._meta_seq += 1
        self._sent_meta.add(self._meta_seq)
        return self.keys.meta("run"), wire.Meta(
            seq=self._meta_seq, t=self.run_time(now), run=self.run_id, scenario=scenario_text,
            start=self.epoch or now, edges=[(i, j) for i, j in edges], live=live,
            info={"clock": self.sc.run.clock, "endpoint": endpoint, "overrides": overrides_json,
                  "nonce": self.auth.nonce.hex() if self.auth.secure else "",
                  # before the start ``start`` is a placeholder: a tool that attaches to the
                  # run (dat-mesh inject) waits for the clock
                  "started": self.epoch is not None, "edges_omitted": omitted})

    # ------------------------------------------------------------ membership drills (engine/drills.py)
    def enacted_event(self, t_ev: float, tr: Transition, agents: list[int], now: float) -> None:
        self.enacted.append({"t": t_ev, "round": tr.k, "kind": tr.kind, "agents": agents,
                             "state": tr.state, "t_enacted": self.run_time(now)})
        log.info("%s of %s at t = %.3f s (enacted at %.3f s)", tr.kind, agents, t_ev,
                 self.run_time(now))

    def enacted_net(self, t_ev: float, i: int, phase: str, t_begun: float, now: float) -> None:
        ev = self.sc.events[i]
        kind = ev.kind if phase == "on" else "netloss_end"
        self.enacted.append({"t": t_ev, "round": int(round(t_ev / self.sc.run.dt)), "kind": kind,
                             "agents": list(ev.agents), "state": ev.state,
                             "t_enacted": self.run_time(now), "t_begun": t_begun,
                             "percent": ev.percent})
        log.info("%s of %s at t = %.3f s (enacted at %.3f s)", kind, ev.agents, t_ev,
                 self.run_time(now))

    # ------------------------------------------------------------ memory
    def on_memory(self, role: Role, rss_mb: float) -> None:
        """A resident-memory sample of a child [MB]: the peak, and the first and latest."""
        name = role.label
        self.rss_mb[name] = max(self.rss_mb.get(name, 0.0), rss_mb)
        trace = self.rss_trace.setdefault(name, [])
        if len(trace) < 2:
            trace.append(rss_mb)
        else:
            trace[1] = rss_mb  # the first and the latest sample: what a soak compares

    # ------------------------------------------------------------ judgement
    def live_intrusions(self) -> list[dict]:
        """What this supervisor refused or caught on its own subscriptions, in the form of
        the evidence's findings (the key's sender is who the message claims to be)."""
        out = []
        for i in self.intrusions:
            parts = self.keys.parse(i["key"])
            sender = (sender_of(parts) if parts is not None else None) or "?"
            if parts is not None and parts.kind == "alive" and parts.agent is not None:
                sender = ident.agent(parts.agent)  # a token is its agent's, whoever declared it
            out.append({"sender": sender, "reason": i["reason"], "key": i["key"],
                        "detail": i["detail"], "count": i["count"], "applied": i["applied"],
                        "t": i["t"], "receivers": ["supervisor"]})
        return out

    def judge_integrity(self, summary: dict, security: dict, findings: list[dict],
                        reasons: list[str],
                        command_halts: list[tuple[int, int, int | None]]) -> None:
        """What the verdict must also say: how the run was secured, what the evidence shows
        (``findings``: intrusions by sender, ``reasons``: those that changed what agents
        computed), the agents that stopped early by a command (``command_halts``: (agent,
        round, the command's seq) from their own records), and, in lock-step, any difference
        from the simulator (which must be none). A reason marks the run and fails its verdict.
        An early halt by this supervisor's own final stop means it took progress claims
        (statuses, telemetry) that the agents' records do not bear out: an unauthenticated
        run's forgeries can end it so."""
        summary["security"] = security
        summary["intrusions"] = self.live_intrusions() + findings
        reasons = summary.setdefault("verdict_reasons", []) + list(reasons)
        applied = [i for i in self.intrusions if i["applied"]]
        if applied:
            reasons.append(f"{sum(i['count'] for i in applied)} message(s) this supervisor did "
                           f"not send reached the agents (first: {applied[0]['detail']})")
        diff = summary["simulator"].get("max_abs_diff_x")
        if self.sc.run.clock == "lock-step" and diff is not None and diff > 0.0:
            reasons.append(f"lock-step run differs from the simulator: max |x - x_sim| = {diff:.3g}")
        ended_early = self.interrupted or bool(self.failures)  # then our own stop came early
        K = self.sc.n_rounds
        early = [(a, k, seq) for a, k, seq in command_halts if not ended_early and k < K]
        ours = [f"agent {a} at round {k} of {K}" for a, k, seq in early
                if seq is not None and seq == self.final_stop]
        stopped = [f"agent {a}: stopped by command at round {k} of {K}" for a, k, seq in early
                   if seq is None or seq != self.final_stop]
        if ours:
            reasons.append("ended before the horizon on progress claims (status, telemetry) "
                           "that the agents' own records do not bear out: " + "; ".join(ours))
        if stopped:
            reasons.append("stopped before the horizon by a command this run did not schedule: "
                           + "; ".join(stopped))
        summary["verdict_reasons"] = reasons
        if reasons:
            summary["unmarked_verdict"] = summary.get("verdict")  # what the metrics said
            summary["verdict"] = "fail"
            summary["marked"] = True

    def failures_as_dicts(self) -> list[dict]:
        return [f.as_dict() for f in self.failures]
