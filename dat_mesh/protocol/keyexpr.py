"""The key-expression layout of one run.

One run is one prefix, ``dat/<run>``; every process of the run derives its keys from a
:class:`RunKeys` so that nobody spells a key by hand::

    dat/<run>/est/<agent>            estimates x_i, every round / tick          (wire.Estimate)
    dat/<run>/ctrl/<agent>           injector -> agent additive actuation d_i    (wire.Control)
    dat/<run>/tel/<agent>            telemetry rows for the supervisor           (wire.Telemetry)
    dat/<run>/status/<agent>         periodic / final status of an agent         (wire.Status)
    dat/<run>/status/injector        ... of the injector                         (wire.Status)
    dat/<run>/cmd/<agent>            supervisor command to one agent             (wire.Command)
    dat/<run>/cmd/all                supervisor command to every agent           (wire.Command)
    dat/<run>/alive/agent/<agent>/<session>  liveliness token of an agent, declared by the
                                     session of its process (zenoh's zid)
    dat/<run>/alive/injector         liveliness token of the injector
    dat/<run>/alive/supervisor       liveliness token of the supervisor
    dat/<run>/meta/<name>            run descriptor: scenario, topology, start   (wire.Meta)
    dat/<run>/seg/<identity>         a process started by hand: its segment chunks for the
                                     supervisor (dat_mesh.protocol.segment)

Agent hosts (``run.hosts``: one process runs a block of agents; hosts are 0-based)::

    dat/<run>/blk/<from>/<to>        host <from>'s boundary agents' x of round k towards host
                                     <to>: one message per neighbouring host per round
                                     (wire.encode_block; rows fixed by graph and blocks)
    dat/<run>/htel/<host>            a host's telemetry: one batch of rounds for all its agents
                                     as float64 arrays (wire.encode_host_telemetry)
    dat/<run>/hstatus/<host>         a host's status, with the agents it has out (wire.HostStatus)
    dat/<run>/alive/agent/<agent>    each hosted agent keeps its own token, declared by its host

Estimates between agents of one host never reach the network; a hosted agent has no
``est``, ``tel`` or ``status`` key of its own.

``status`` is not in the design brief's sketch: it keeps one message kind per key, so a
subscriber picks its decoder from the key alone (:func:`kind_of`).

Agents are 1-based integer ids, spelled in decimal without leading zeros (``est/3``, never
``est/03``), so that a key and an id map one to one.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Final, Literal

from dat_mesh.errors import ScenarioError
from dat_mesh.protocol import identity as ident

ROOT: Final = "dat"

Kind = Literal["est", "ctrl", "tel", "status", "cmd", "alive", "meta", "blk", "htel", "hstatus",
               "seg"]
KINDS: Final[tuple[str, ...]] = ("est", "ctrl", "tel", "status", "cmd", "alive", "meta", "blk",
                                 "htel", "hstatus", "seg")

#: Run ids: 1-64 characters from [A-Za-z0-9_.-], starting with a letter or a digit. Safe in a
#: zenoh chunk (no '/', '*', '$', '?', '#'), in a file name and on a command line.
RUN_ID_PATTERN: Final = r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}"
_RUN_RE: Final = re.compile(RUN_ID_PATTERN)
#: Meta names follow the same rule as run ids.
_NAME_RE: Final = _RUN_RE
_AGENT_RE: Final = re.compile(r"[1-9][0-9]{0,8}")
_HOST_RE: Final = re.compile(r"0|[1-9][0-9]{0,5}")
#: A session id in a token's key (zenoh's zid: hex), so that two sessions holding one
#: identity's token show as two tokens (one key held by two sessions shows as one).
_SESSION_RE: Final = re.compile(r"[0-9a-zA-Z]{1,64}")
#: Most agent hosts in a run (host ids 0 .. MAX_HOSTS - 1).
MAX_HOSTS: Final = 100_000


def validate_run_id(run: object) -> str:
    """Return ``run`` if it is a safe run id; raise :class:`ScenarioError` otherwise."""
    if not isinstance(run, str) or _RUN_RE.fullmatch(run) is None:
        raise ScenarioError(
            "run", run, "1-64 characters from [A-Za-z0-9_.-], starting with a letter or a digit"
        )
    return run


def validate_agent_id(agent: object) -> int:
    """Return ``agent`` if it is a valid 1-based agent id; raise :class:`ScenarioError`."""
    if type(agent) is not int or not 1 <= agent <= 999_999_999:
        raise ScenarioError("agent", agent, "an integer agent id >= 1")
    return agent


def _valid_host(host: object) -> int:
    if type(host) is not int or not 0 <= host < MAX_HOSTS:
        raise ScenarioError("host", host, f"an integer host id in 0..{MAX_HOSTS - 1}")
    return host


def _validate_name(name: object) -> str:
    if not isinstance(name, str) or _NAME_RE.fullmatch(name) is None:
        raise ScenarioError(
            "meta name",
            name,
            "1-64 characters from [A-Za-z0-9_.-], starting with a letter or digit",
        )
    return name


@dataclass(frozen=True, slots=True)
class KeyParts:
    """A parsed ``dat/<run>/<kind>/...`` key.

    ``agent`` is the agent id the key names (est/ctrl/tel/status/cmd/alive-agent), or None;
    ``name`` is the last chunk when it is not an agent id (``all``, ``injector``,
    ``supervisor``, a meta name), or None.
    """

    run: str
    kind: str
    agent: int | None
    name: str | None
    host: int | None = None  # blk (the sender), htel, hstatus
    to: int | None = None  # blk: the recipient host
    session: str | None = None  # alive/agent/<i>/<session>: whose session declared it


def _host(s: str) -> int | None:
    return int(s) if _HOST_RE.fullmatch(s) and int(s) < MAX_HOSTS else None


def parse_key(key: str) -> KeyParts | None:
    """Parse a concrete key of any run; None if it is not a well-formed dat-mesh key."""
    parts = key.split("/")
    if len(parts) < 4 or parts[0] != ROOT or _RUN_RE.fullmatch(parts[1]) is None:
        return None
    run, kind, rest = parts[1], parts[2], parts[3:]
    if kind in ("est", "ctrl", "tel"):
        if len(rest) == 1 and _AGENT_RE.fullmatch(rest[0]):
            return KeyParts(run, kind, int(rest[0]), None)
        return None
    if kind in ("status", "cmd"):
        if len(rest) != 1:
            return None
        if _AGENT_RE.fullmatch(rest[0]):
            return KeyParts(run, kind, int(rest[0]), None)
        special = "injector" if kind == "status" else "all"
        return KeyParts(run, kind, None, special) if rest[0] == special else None
    if kind == "alive":
        if len(rest) == 2 and rest[0] == "agent" and _AGENT_RE.fullmatch(rest[1]):
            return KeyParts(run, kind, int(rest[1]), "agent")
        if len(rest) == 3 and rest[0] == "agent" and _AGENT_RE.fullmatch(rest[1]) \
                and _SESSION_RE.fullmatch(rest[2]):
            return KeyParts(run, kind, int(rest[1]), "agent", session=rest[2])
        if len(rest) == 1 and rest[0] in ("injector", "supervisor"):
            return KeyParts(run, kind, None, rest[0])
        return None
    if kind == "meta":
        if len(rest) == 1 and _NAME_RE.fullmatch(rest[0]):
            return KeyParts(run, kind, None, rest[0])
        return None
    if kind == "blk":
        if len(rest) == 2:
            a, b = _host(rest[0]), _host(rest[1])
            if a is not None and b is not None and a != b:
                return KeyParts(run, kind, None, None, a, b)
        return None
    if kind in ("htel", "hstatus"):
        if len(rest) == 1 and (h := _host(rest[0])) is not None:
            return KeyParts(run, kind, None, None, h)
        return None
    if kind == "seg":  # a process's segment chunks, named by its identity
        if len(rest) == 1 and ident.parse(rest[0]) is not None:
            return KeyParts(run, kind, ident.agent_of(rest[0]), rest[0], ident.host_of(rest[0]))
        return None
    return None


def agent_of(key: str) -> int | None:
    """The agent id a key names (``.../est/3`` -> 3, ``.../alive/agent/3`` -> 3), else None."""
    p = parse_key(key)
    return p.agent if p is not None else None


def kind_of(key: str) -> str | None:
    """The kind chunk of a well-formed key (one of :data:`KINDS`), else None."""
    p = parse_key(key)
    return p.kind if p is not None else None


@dataclass(frozen=True, slots=True)
class RunKeys:
    """Keys of one run. ``RunKeys("r1").est(3) == "dat/r1/est/3"``.

    Methods ending in ``_all`` return wildcard key expressions for subscriptions.
    """

    run: str
    prefix: str = field(init=False, repr=False)

    def __post_init__(self) -> None:
        validate_run_id(self.run)
        object.__setattr__(self, "prefix", f"{ROOT}/{self.run}")

    # --- concrete keys -------------------------------------------------------------------
    def est(self, agent: int) -> str:
        return f"{self.prefix}/est/{validate_agent_id(agent)}"

    def ctrl(self, agent: int) -> str:
        return f"{self.prefix}/ctrl/{validate_agent_id(agent)}"

    def tel(self, agent: int) -> str:
        return f"{self.prefix}/tel/{validate_agent_id(agent)}"

    def status(self, agent: int) -> str:
        return f"{self.prefix}/status/{validate_agent_id(agent)}"

    def status_injector(self) -> str:
        return f"{self.prefix}/status/injector"

    def cmd(self, agent: int) -> str:
        return f"{self.prefix}/cmd/{validate_agent_id(agent)}"

    def cmd_all(self) -> str:
        """Broadcast command key; every agent subscribes to it and to its own :meth:`cmd`."""
        return f"{self.prefix}/cmd/all"

    def alive_agent(self, agent: int, session: str | None = None) -> str:
        """Agent ``agent``'s token as session ``session`` declares it (every process declares
        its agents' tokens with its own session id); without a session, the bare form."""
        key = f"{self.prefix}/alive/agent/{validate_agent_id(agent)}"
        if session is None:
            return key
        if _SESSION_RE.fullmatch(session) is None:
            raise ScenarioError("session", session, "a session id: 1-64 letters or digits")
        return f"{key}/{session}"

    def alive_injector(self) -> str:
        return f"{self.prefix}/alive/injector"

    def alive_supervisor(self) -> str:
        return f"{self.prefix}/alive/supervisor"

    def meta(self, name: str = "run") -> str:
        return f"{self.prefix}/meta/{_validate_name(name)}"

    def blk(self, frm: int, to: int) -> str:
        """Host ``frm``'s block message towards host ``to`` (0-based hosts)."""
        return f"{self.prefix}/blk/{_valid_host(frm)}/{_valid_host(to)}"

    def htel(self, host: int) -> str:
        return f"{self.prefix}/htel/{_valid_host(host)}"

    def hstatus(self, host: int) -> str:
        return f"{self.prefix}/hstatus/{_valid_host(host)}"

    def seg(self, identity: str) -> str:
        """Where a process started by hand streams its segment chunks to the supervisor."""
        if ident.parse(identity) is None:
            raise ScenarioError("identity", identity, "an identity of the run (agent-3, host-0, ...)")
        return f"{self.prefix}/seg/{identity}"

    # --- wildcard key expressions ----------------------------------------------------------
    def est_all(self) -> str:
        return f"{self.prefix}/est/*"

    def ctrl_all(self) -> str:
        return f"{self.prefix}/ctrl/*"

    def tel_all(self) -> str:
        return f"{self.prefix}/tel/*"

    def status_all(self) -> str:
        return f"{self.prefix}/status/*"

    def cmd_for(self, agent: int) -> tuple[str, str]:
        """The two keys an agent listens to for commands: its own and the broadcast one."""
        return self.cmd(agent), self.cmd_all()

    def alive_agents(self) -> str:
        return f"{self.prefix}/alive/agent/**"

    def alive_all(self) -> str:
        return f"{self.prefix}/alive/**"

    def meta_all(self) -> str:
        return f"{self.prefix}/meta/*"

    def seg_all(self) -> str:
        return f"{self.prefix}/seg/*"

    def everything(self) -> str:
        return f"{self.prefix}/**"

    # --- parsing -------------------------------------------------------------------------
    def parse(self, key: str) -> KeyParts | None:
        """Parse ``key`` if it belongs to this run, else None."""
        p = parse_key(key)
        return p if p is not None and p.run == self.run else None

    def agent_of(self, key: str) -> int | None:
        """Agent id named by a key of this run; None for other runs or keys naming no agent."""
        p = self.parse(key)
        return p.agent if p is not None else None

    def kind_of(self, key: str) -> str | None:
        """Kind of a key of this run; None for other runs or malformed keys."""
        p = self.parse(key)
        return p.kind if p is not None else None
