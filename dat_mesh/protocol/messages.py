"""The messages of a run: pydantic v2 models, the one definition of every message kind.

Every message carries ``v`` (schema version, :data:`VERSION`), ``sender``, ``seq`` (per-sender
sequence number, >= 0, increasing) and a round ``k`` and/or a time ``t``. Validation is
pydantic's strict mode (no str -> int coercion, no bool as int; an int is accepted where a
float is expected and becomes a float); encoding and hostile-first decoding are
:mod:`dat_mesh.protocol.codec`'s, the size limits :mod:`dat_mesh.protocol.limits`'. The
recording's JSON schemas are generated from these models.
"""

from __future__ import annotations

from typing import Annotated, Any, Final, Literal

from pydantic import BaseModel, ConfigDict, Field, Strict

VERSION: Final = 1

# --- field types -------------------------------------------------------------------------------
AgentId = Annotated[int, Field(ge=1)]
Seq = Annotated[int, Field(ge=0)]
Round = Annotated[int, Field(ge=0)]
Vec = Annotated[list[float], Field(min_length=1)]
Edge = Annotated[tuple[AgentId, AgentId], Strict(False)]  # msgpack has no tuples: accept a list
#: Values allowed in the free-form dicts (Command.args, Meta.info): finite by model config.
Scalar = int | float | str | bool | None
FreeValue = Scalar | list[Scalar]

_CONFIG: Final = ConfigDict(
    strict=True, extra="forbid", allow_inf_nan=False, frozen=False, validate_default=False
)


#: Most rounds in one Control (a real-time window); span x p is at most max(MAX_DIM, p).
CTRL_SPAN_MAX: Final = 64


class _Msg(BaseModel):
    model_config = _CONFIG
    v: Literal[1] = VERSION


class Estimate(_Msg):
    """Agent ``sender``'s estimate x_i (shape (p,)) for round ``k``, sampled at run time
    ``t = k h`` [s].

    ``xdot`` (optional, shape (p,)): the sender's backward difference ``(x(k) - x(k-1)) / h``,
    what a real-time receiver needs to carry the sample to its own tick (first order, bounded:
    see :mod:`dat_mesh.engine.realtime`); lock-step senders leave it out.
    """

    sender: AgentId
    k: Round
    t: float
    seq: Seq
    inc: Annotated[int, Field(ge=0)] = 0  # incarnation: bumps when the agent rejoins
    x: Vec
    xdot: Vec | None = None


class Control(_Msg):
    """Additive actuation d_i from the injector to agent ``target``, for ``span`` rounds
    from ``k``: ``d`` holds span x p values, round by round (shape (p,) for one round).

    ``valid_for`` [s] is a real-time validity limit counted from arrival; ``active=False``
    withdraws the injection (the agent applies zero). A real-time injector sends a window of
    rounds per message (``span`` > 1): one message where one per round cost every process on
    the path a decode, a check and a record.
    """

    sender: Literal["injector"] = "injector"
    target: AgentId
    k: Round
    t: float
    seq: Seq
    d: Vec
    valid_for: Annotated[float, Field(gt=0)]
    active: bool = True
    span: Annotated[int, Field(ge=1, le=CTRL_SPAN_MAX)] = 1

    def rows(self, p: int) -> list[list[float]]:
        """``d`` as span rows of p values (round k, k + 1, ...)."""
        return [self.d[j * p:(j + 1) * p] for j in range(self.span)]

    def values(self, p: int) -> Any:
        """What the target applies: a float array (span, p), zeros when withdrawn (``active``
        false). ``d`` must hold span x p values: decoded with ``dim=p``, it does."""
        import numpy as np

        return (np.asarray(self.d, float).reshape(self.span, p) if self.active
                else np.zeros((self.span, p)))


class TelemetryRow(BaseModel):
    """One round of one agent: every vector has shape (p,)."""

    model_config = _CONFIG
    k: Round
    t: float
    z: Vec
    x: Vec
    phi: Vec
    u: Vec
    d: Vec  # control-channel input applied that round, as received (zeros if none)
    dhat: Vec | None = None
    xhat: Vec | None = None
    deltahat: Vec | None = None
    nbrs: list[AgentId]  # neighbour ids whose estimates were used that round


class Telemetry(_Msg):
    """A batch of telemetry rows (one or several rounds) from agent ``sender``."""

    sender: AgentId
    seq: Seq
    inc: Annotated[int, Field(ge=0)] = 0
    rows: Annotated[list[TelemetryRow], Field(min_length=1)]


#: ``gone``: the supervisor's notice that an agent's tokens outlived its process
#: (args ``agent``, ``keys``); every process takes it as those tokens' withdrawal
CommandName = Literal["start", "stop", "leave", "rejoin", "pause", "resume", "partition", "heal",
                      "gone"]


class Command(_Msg):
    """A supervisor command; the key (``cmd/<agent>`` or ``cmd/all``) names the target."""

    sender: Literal["supervisor"] = "supervisor"
    seq: Seq
    t: float  # supervisor's run time [s] when issued
    cmd: CommandName
    args: dict[str, FreeValue] = Field(default_factory=dict)


class Meta(_Msg):
    """Run descriptor written by the supervisor on ``meta/<name>``."""

    sender: Literal["supervisor"] = "supervisor"
    seq: Seq
    t: float
    run: str
    scenario: str  # the scenario file, TOML text
    start: float  # start epoch, seconds since the Unix epoch (time.time())
    edges: list[Edge] = Field(default_factory=list)
    live: list[AgentId] = Field(default_factory=list)
    info: dict[str, FreeValue] = Field(default_factory=dict)


AgentState = Literal["starting", "running", "stopped", "failed"]
#: Why an agent stopped before the end of its run, as a typed field (never read from
#: ``detail``): ``command`` (a stop before the horizon), or its scheduled ``leave`` /
#: ``crash`` / ``freeze`` (lock-step: it pauses at that round for the supervisor's signal).
HaltCause = Literal["command", "leave", "crash", "freeze"]
#: Most senders one status names as equivocating (the status unpack limit on arrays).
MAX_SUSPECTS: Final = 64


class Status(_Msg):
    """An agent's (or the injector's) periodic / final status."""

    sender: AgentId | Literal["injector"]
    seq: Seq
    t: float
    inc: Annotated[int, Field(ge=0)] = 0
    state: AgentState
    rounds: Annotated[int, Field(ge=0)] = 0
    drops: dict[str, int] = Field(default_factory=dict)
    msgs: dict[str, int] = Field(default_factory=dict)  # e.g. {"est_out": .., "est_in": ..}
    lateness: dict[str, float] = Field(default_factory=dict)  # tick lateness stats [s]
    detail: str = ""  # for people: decisions read the typed fields below
    halt: HaltCause | None = None  # why it stopped early (None: it did not, or not yet)
    halt_round: Round | None = None  # the round it stopped at
    ctrl_wait: Round | None = None  # lock-step: it waits for this round's control value
    #: neighbours that sent this agent two different estimates for one round (equivocation)
    equivocators: Annotated[list[AgentId], Field(max_length=MAX_SUSPECTS)] = Field(
        default_factory=list)


class HostStatus(_Msg):
    """An agent host's status (``hstatus/<host>``): the block's state and round, and which of
    its agents are out of the run now (``out``: left, by the schedule; they keep their
    identities, their tokens are withdrawn) with the round each went out at."""

    sender: Annotated[int, Field(ge=0)]
    seq: Seq
    t: float
    inc: Annotated[int, Field(ge=0)] = 0
    state: AgentState
    rounds: Annotated[int, Field(ge=0)] = 0
    drops: dict[str, int] = Field(default_factory=dict)
    msgs: dict[str, int] = Field(default_factory=dict)
    lateness: dict[str, float] = Field(default_factory=dict)  # real time: its rounds' [s]
    detail: str = ""
    halt: HaltCause | None = None  # the whole block stopped early (a crash / freeze drill)
    halt_round: Round | None = None
    out: list[AgentId] = Field(default_factory=list)
    out_round: list[Round] = Field(default_factory=list)
    equivocators: Annotated[list[Annotated[int, Field(ge=0)]], Field(max_length=MAX_SUSPECTS)] = Field(
        default_factory=list)  # neighbouring hosts caught sending two values for one round


def start_epoch(cmd: Command) -> float:
    """The run's start epoch carried by a ``start`` command (now, if it carries none)."""
    import time

    ep = cmd.args.get("epoch")
    return float(ep) if isinstance(ep, int | float) else time.time()


Message = Estimate | Control | Telemetry | Command | Meta | Status | HostStatus

#: Message model per key kind (see dat_mesh.protocol.keyexpr).
MODELS: Final[dict[str, type[_Msg]]] = {
    "est": Estimate,
    "ctrl": Control,
    "tel": Telemetry,
    "cmd": Command,
    "meta": Meta,
    "status": Status,
    "hstatus": HostStatus,
}

