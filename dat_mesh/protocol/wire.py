"""Wire schema and codec: pydantic v2 models, encoded as msgpack maps.

Every message carries ``v`` (schema version, :data:`VERSION`), ``sender``, ``seq`` (per-sender
sequence number, >= 0, increasing) and a round ``k`` and/or a time ``t``.

Encoding trusts the sender (it packs the model's ``__dict__``; build hot-path messages with
``Model.model_construct`` or use :func:`encode_estimate`). Decoding trusts nobody: a decoded
message is fully validated, and anything that could be applied wrongly raises
:class:`~dat_mesh.errors.WireError` with ``reason`` from :data:`DECODE_REASONS`:

- ``oversize``: the payload is longer than its kind's cap, or a string / array / map / bin /
  ext in it is longer than the kind's unpack limit, or it nests deeper than msgpack's unpacker
  allows (:data:`LIMITS`);
- ``undecodable``: not msgpack, or not a map at the top level;
- ``schema``: pydantic's strict validation fails (missing / unknown / mistyped field), unknown kind;
- ``version``: ``v`` is not :data:`VERSION` (``True``, ``"1"``, 2...); a missing ``v`` is ``schema``;
- ``non_finite``: NaN or +-Inf in any float field, free-form dicts included;
- ``sender_mismatch``: the id in the message contradicts the agent id in the key (``sender``
  for est/tel/status; ``target`` for ctrl, whose key names the target agent);
- ``dimension``: a vector's length is not the run's dimension ``p``.

When several apply, the first in this order wins: oversize, undecodable, version, dimension
(a list of the wrong length is refused before any of its elements is read), non_finite,
schema, sender_mismatch.

Limits, cheapest first (a hostile payload must cost its receiver nothing):

1. Size cap per kind, before unpacking (:meth:`Limits.max_bytes`; ``p`` = ``dim``, or
   :data:`MAX_DIM` = 1024 when the caller does not know it): est ``256 + 24p`` bytes (a real
   one is ``39 + 9p``, at most ``74 + 9p``; ``80 + 18p`` with the real-time ``xdot``); ctrl
   ``512 + 1024p`` (95 B for p = 2 and one round, ~1.3 KB for a window of 64); tel
   ``256 + 1024 * (512 + 128p)``, at most 4 MiB (up to :data:`TEL_MAX_ROWS` = 1024 rows, 5x the
   agents' batch of 200 rows, ~190 B per row for p = 2); cmd 16 KiB; meta 256 KiB (the scenario's
   TOML is ~1 KB); status 32 KiB.
2. msgpack's length limits (a longer item is refused from its header, before allocation):
   strings 16 chars in est / ctrl / tel (field names only), 1 KiB in cmd, 8 KiB in status
   (``detail``), 128 KiB in meta (``scenario``); arrays MAX_DIM, TEL_MAX_ROWS, 1024 in cmd, 4096
   in meta (edges), 64 in status; maps 16 (est, ctrl, tel rows), 64 (cmd args, status), 256
   (meta info); bin and ext 64 bytes (no field is binary). Nesting: msgpack's own stack limit
   (1024 levels; deeper is ``oversize``), and no decoder descends further than its schema:
   every list element and free-dict value is checked to be a scalar.
3. Plain loops before pydantic, with no allocation per element: Estimate and Control are
   validated by hand (pydantic's strict rules, checked against pydantic by the fuzz test);
   every field of every telemetry row, meta's edges, live and info, and command args are
   prechecked, so that pydantic only ever sees lists and dicts that are already right: its
   errors are at most the top-level fields and Status's counters (a few hundred, by the map
   limits), never one per element. :class:`~dat_mesh.errors.WireError` cuts its
   ``detail`` to 200 characters and received values are described, never echoed.

Hostile payloads (:func:`hostile_decode_bench`, this 2-core VM): a 2 MB estimate whose ``x``
holds a million one-char strings cost 3.1 s of CPU and ~800 MB of resident memory (557 MiB
tracemalloc peak) before these limits, and now 1.4-2 us and 1.3 KiB; a million floats in an
estimate of p = 2, a 2e6-deep nesting, a 2 MB string in a command, a 100,000-row telemetry cost
1.4-4 us and under 2 KiB (before: up to 5.4 s of CPU and 437 MiB for the telemetry). Payloads
under the caps cost what a real message of their size costs: 2.6-3.4 ms and ~1 MiB for a
thousand hostile telemetry rows (a real 200-row batch decodes in 1.3 ms), 3-300 us and under
310 KiB for the others.

After decoding, a :class:`SequenceGuard` rejects ``stale`` and ``duplicate`` messages, and a
:class:`DropCounter` counts every drop by reason. Decode first, guard second: the guard only
records messages that were valid.

Cost per Estimate (p = 2, :func:`wire_microbench`, this 2-core VM): encode_estimate 0.65-1.2 us,
model_construct + encode 3.4-5 us (model_construct is the slow part), decode with all checks
2.3-3.5 us (2.31 us against 2.58 us for the pydantic-only decoder it replaces, best of 6
interleaved runs); a Control decodes in 2.8-3 us (3-3.2 before), a one-row Telemetry in
9.8 us (7.6 before: the row prechecks), a 200-row batch in 1.3-1.5 ms (as before).

Validation is pydantic's strict mode (no str -> int coercion, no bool as int; an int is
accepted where a float is expected and becomes a float).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Hashable
from dataclasses import dataclass
from typing import Annotated, Any, Final, Literal, cast

import msgpack
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, Strict, ValidationError

from dat_mesh.errors import WireError

log = logging.getLogger(__name__)

VERSION: Final = 1

DECODE_REASONS: Final[tuple[str, ...]] = (
    "undecodable",
    "schema",
    "version",
    "non_finite",
    "sender_mismatch",
    "dimension",
    "oversize",
)
GUARD_REASONS: Final[tuple[str, ...]] = ("stale", "duplicate", "jump")
#: Reasons of the receivers' own checks after decoding: ``auth`` (not sealed for us by the key's
#: sender in this run, checked before decoding), ``late`` (an authenticated copy of a round the
#: receiver is already past: re-sends crossing on the wire, expected in every run and shown apart
#: from the drops that mean something, see :data:`EXPECTED_REASONS`), ``window`` (a round or time
#: the receiver cannot use: far ahead or far behind its own), ``not_target`` (a control value for
#: an agent the scenario does not inject into), ``command`` (a command refused: unscheduled, or a
#: start epoch far from now), ``ahead`` (telemetry for rounds beyond what the run can have
#: reached), ``equivocation`` (a second, different value for a round in hand: someone speaks with
#: the sender's keys), ``not_neighbour``, ``not_agent``, ``derivative`` (a real-time estimate's
#: ``xdot`` absurd: not applied, the estimate's x is taken).
CHECK_REASONS: Final[tuple[str, ...]] = (
    "auth", "late", "window", "not_target", "command", "ahead", "equivocation", "not_neighbour",
    "not_agent", "derivative")
#: SequenceGuard bounds: an incarnation grows by at most INC_JUMP across one token loss; seq
#: by at most SEQ_JUMP plus SEQ_PER_ROUND per round (re-sends of a stalled round included).
INC_JUMP: Final = 2
SEQ_JUMP: Final = 10_000
SEQ_PER_ROUND: Final = 1_000
DROP_REASONS: Final[tuple[str, ...]] = DECODE_REASONS + GUARD_REASONS + CHECK_REASONS
#: Drops every healthy run has (counted, never applied, but no sign of trouble).
EXPECTED_REASONS: Final[frozenset[str]] = frozenset({"late"})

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


CommandName = Literal["start", "stop", "leave", "rejoin", "pause", "resume", "partition", "heal"]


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


# --- encoding ------------------------------------------------------------------------------------
def _default(obj: Any) -> Any:
    """msgpack fallback: nested models and numpy values (arrays, np.int64, ...)."""
    if isinstance(obj, BaseModel):
        return obj.__dict__
    tolist = getattr(obj, "tolist", None)  # numpy arrays and scalars
    if tolist is not None:
        return tolist()
    raise TypeError(f"cannot encode {type(obj).__name__}")


_tls = threading.local()


def _packer() -> msgpack.Packer:
    p = getattr(_tls, "packer", None)
    if p is None:
        p = _tls.packer = msgpack.Packer(default=_default, use_bin_type=True)
    return p


def encode(msg: BaseModel) -> bytes:
    """Encode a message (validated or built with ``model_construct``) as a msgpack map (an
    Estimate without ``xdot`` leaves the field out, as :func:`encode_estimate` does; a Control
    of one round its ``span``, as the injector does)."""
    d = msg.__dict__
    if type(msg) is Estimate and d.get("xdot", 0) is None:
        d = {k: v for k, v in d.items() if k != "xdot"}
    elif type(msg) is Control and d.get("span", 0) == 1:
        d = {k: v for k, v in d.items() if k != "span"}
    return _packer().pack(d)


def encode_control(target: int, k: int, t: float, seq: int, d: Any, valid_for: float) -> bytes:
    """Hot path: the bytes of ``encode(Control(...))`` without building a model; ``d`` is an
    array of shape (p,) for round k or (span, p) for rounds k .. k + span - 1."""
    m = {"v": VERSION, "sender": "injector", "target": target, "k": k, "t": t, "seq": seq,
         "d": d.ravel().tolist(), "valid_for": valid_for, "active": True}
    if d.ndim == 2 and len(d) > 1:
        m["span"] = len(d)
    return _packer().pack(m)


def encode_estimate(sender: int, k: int, t: float, seq: int, x: Any, inc: int = 0,
                    xdot: Any = None) -> bytes:
    """Hot path: the bytes of ``encode(Estimate(...))`` without building a model.

    ``x`` (and ``xdot``, left out when None) is a sequence of floats of length p.
    """
    m = {"v": VERSION, "sender": sender, "k": k, "t": t, "seq": seq, "inc": inc, "x": x}
    if xdot is not None:
        m["xdot"] = xdot
    return _packer().pack(m)


# --- decoding: limits ----------------------------------------------------------------------------
#: Longest vector accepted when the caller does not say the run's dimension ``dim``.
MAX_DIM: Final = 1024
#: Telemetry rows an agent sends per message in lock-step (the supervisor's bound on how far
#: an agent's rows can run ahead counts two batches in flight).
TEL_BATCH: Final = 200
#: Most rows in one Telemetry batch: 5x the agents' batch.
TEL_MAX_ROWS: Final = 1024
#: Longest bin / ext value: no field is binary, so these only need to reach ``schema``.
MAX_BIN: Final = 64


@dataclass(frozen=True, slots=True)
class Limits:
    """What a payload of one message kind may be, checked before and while unpacking.

    ``max_bytes(dim) = min(base_bytes + dim_bytes * dim, ceiling)``, with ``dim`` = :data:`MAX_DIM`
    when the caller does not know it; ``max_str``, ``max_array`` and ``max_map`` go to
    ``msgpack.unpackb`` (a longer string, array or map is refused from its header, before
    anything is allocated).
    """

    base_bytes: int
    dim_bytes: int
    ceiling: int
    max_str: int
    max_array: int
    max_map: int

    def max_bytes(self, dim: int | None) -> int:
        return min(self.base_bytes + self.dim_bytes * (MAX_DIM if dim is None else dim), self.ceiling)

    def unpack_kwargs(self) -> dict[str, Any]:
        return {
            "raw": False,
            "use_list": True,
            "strict_map_key": True,
            "max_str_len": self.max_str,
            "max_bin_len": MAX_BIN,
            "max_array_len": self.max_array,
            "max_map_len": self.max_map,
            "max_ext_len": MAX_BIN,
        }


_KiB: Final = 1024
_FIELD_STR: Final = 16  # est, ctrl, tel: the only strings are field names ("deltahat", "valid_for")
_FIELD_MAP: Final = 16  # est, ctrl, a tel row: at most 11 fields
#: Per kind. Real sizes (p = dimension): est 39 + 9p bytes at most 74 + 9p (57 B for p = 2),
#: with the real-time ``xdot`` 45 + 18p at most 80 + 18p;
#: ctrl 95 B for p = 2; a 200-row telemetry batch ~190 B per row for p = 2 (35-39 KB);
#: the scenario files are ~1 KB of TOML; status and commands a few hundred bytes.
LIMITS: Final[dict[str, Limits]] = {
    "est": Limits(256, 24, 64 * 1024 * _KiB, max_str=_FIELD_STR, max_array=MAX_DIM, max_map=_FIELD_MAP),
    "ctrl": Limits(512, 16 * CTRL_SPAN_MAX, 64 * 1024 * _KiB, max_str=_FIELD_STR, max_array=MAX_DIM,
                   max_map=_FIELD_MAP),
    "tel": Limits(
        256 + 512 * TEL_MAX_ROWS,  # row keys, k, t and up to ~150 neighbour ids
        8 * 16 * TEL_MAX_ROWS,  # 8 vectors of <= 16 B per component
        4096 * _KiB,
        max_str=_FIELD_STR,
        max_array=max(TEL_MAX_ROWS, MAX_DIM),
        max_map=_FIELD_MAP,
    ),
    "cmd": Limits(16 * _KiB, 0, 16 * _KiB, max_str=1024, max_array=1024, max_map=64),
    "meta": Limits(256 * _KiB, 0, 256 * _KiB, max_str=128 * _KiB, max_array=4096, max_map=256),
    "status": Limits(32 * _KiB, 0, 32 * _KiB, max_str=8 * _KiB, max_array=64, max_map=64),
    # a host's status lists the agents of its block that are out (left): up to a whole block
    "hstatus": Limits(256 * _KiB, 0, 256 * _KiB, max_str=8 * _KiB, max_array=16_384, max_map=64),
}
_UNPACK: Final = {kind: lim.unpack_kwargs() for kind, lim in LIMITS.items()}
_unpackb = msgpack.unpackb
_EST_CAPS: Final[dict[int | None, int]] = {}  # dim -> LIMITS["est"].max_bytes(dim), filled on use
_CTRL_CAPS: Final[dict[int | None, int]] = {}


def _cap(kind: str, dim: int | None, caps: dict[int | None, int]) -> int:
    """``LIMITS[kind].max_bytes(dim)``, remembered in ``caps`` (the hot paths look it up)."""
    cap = caps[dim] = LIMITS[kind].max_bytes(dim)
    return cap


# --- decoding: unpacking -------------------------------------------------------------------------
def _brief(value: object) -> str:
    """A short, cheap description of a received value for an error detail (never a huge repr)."""
    if value is None or type(value) in (bool, int, float):
        return repr(value)
    n = len(value) if isinstance(value, str | bytes | list | dict) else 0
    if type(value) is str and n <= 32:
        return repr(value)
    return f"{type(value).__name__} of length {n}" if n else type(value).__name__


def _check_size(kind: str, payload: bytes, limit: int) -> None:
    """``oversize`` before unpacking: a payload's size is the one thing known for free."""
    if len(payload) > limit:
        raise WireError("oversize", f"{kind} payload of {len(payload)} bytes; at most {limit}")


def _unpack_failed(e: Exception) -> WireError:
    """msgpack's errors, sorted: a limit hit is ``oversize``, anything else ``undecodable``."""
    if isinstance(e, msgpack.StackError):
        return WireError("oversize", "nested deeper than the unpacker allows")
    if isinstance(e, ValueError) and "exceeds max_" in str(e):
        return WireError("oversize", str(e))
    return WireError("undecodable", f"{type(e).__name__}: {e}")


def _top(obj: object) -> dict[str, Any]:
    """The top level must be a map with ``v`` = :data:`VERSION`."""
    if not isinstance(obj, dict):
        raise WireError("undecodable", f"top level is {type(obj).__name__}, expected a map")
    if "v" not in obj:
        raise WireError("schema", "missing field v (schema version)")
    v = obj["v"]
    if not (type(v) is int and v == VERSION):
        raise WireError("version", f"v = {_brief(v)}, expected {VERSION}")
    return obj


def _unpack(kind: str, payload: bytes, dim: int | None = None) -> dict[str, Any]:
    """Unpack with the limits of ``kind`` (the size is checked by the caller); arrays may be as
    long as the run's dimension ``dim`` when it is larger than the kind's limit."""
    kwargs = _UNPACK[kind]
    if dim is not None and dim > kwargs["max_array_len"]:
        kwargs = {**kwargs, "max_array_len": dim}
    try:
        obj = msgpack.unpackb(payload, **kwargs)
    except Exception as e:  # msgpack raises several unrelated types (ValueError, ExtraData...)
        raise _unpack_failed(e) from e
    return _top(obj)


def _unpack_vector_msg(payload: bytes, max_array: int) -> dict[str, Any]:
    """Hot path (est, ctrl): the limits of ``_UNPACK["est"]``, written out (``**`` costs); raw,
    use_list and strict_map_key are left at msgpack's defaults, which are ours. ``max_array``
    is MAX_DIM, or the run's dimension when larger."""
    try:
        obj = _unpackb(payload, max_str_len=_FIELD_STR, max_bin_len=MAX_BIN, max_array_len=max_array,
                       max_map_len=_FIELD_MAP, max_ext_len=MAX_BIN)  # fmt: skip
    except Exception as e:
        raise _unpack_failed(e) from e
    v = obj.get("v") if type(obj) is dict else None
    return obj if type(v) is int and v == VERSION else _top(obj)


# --- decoding: field checks in plain loops -------------------------------------------------------
# A check's code: _OK, _BAD (wrong type or range: ``schema``) or _NON_FINITE, which outranks
# _BAD as in pydantic's errors (any NaN/Inf in a float field makes the message ``non_finite``).
_OK: Final = 0
_BAD: Final = 1
_NON_FINITE: Final = 2
_HAS_INT: Final = 4  # a valid vector holding ints (to be converted to float)
_SCALARS: Final = frozenset({int, str, bool, type(None)})  # FreeValue scalars besides float


def _vec_code(x: object) -> int:
    """A vector field: a non-empty list of finite floats or ints (never bool), in one loop.

    Stops at the first non-finite value; otherwise looks at every element (the list's length is
    already bounded by the unpack limits and, where known, by the dimension).
    """
    if type(x) is not list or not x:
        return _BAD
    code = _OK
    for e in x:
        t = type(e)
        if t is float:
            if e - e != 0.0:  # NaN or +-Inf
                return _NON_FINITE
        elif t is int:
            code |= _HAS_INT
        else:
            code = _BAD
    return code


def _free_code(d: object) -> int:
    """A free-form dict (Command.args, Meta.info): str keys, scalar or list-of-scalar values."""
    if type(d) is not dict:
        return _BAD
    code = _OK
    for key, value in d.items():
        if type(key) is not str:
            code = _BAD
        for e in value if type(value) is list else (value,):
            t = type(e)
            if t is float:
                if e - e != 0.0:
                    return _NON_FINITE
            elif t not in _SCALARS:
                code = _BAD
    return code


def _ids_code(ids: object) -> int:
    """A list of agent ids (ints >= 1, never bool)."""
    if type(ids) is not list:
        return _BAD
    for e in ids:
        if type(e) is not int or e < 1:
            return _BAD
    return _OK


def _float_code(v: object) -> int:
    if type(v) is float:
        return _OK if v - v == 0.0 else _NON_FINITE
    return _OK if type(v) is int else _BAD


# --- decoding: Estimate and Control by hand ------------------------------------------------------
_REQUIRED: Final = object()
_new = object.__new__
_set = object.__setattr__


def _f_float(v: object) -> tuple[int, Any]:
    code = _float_code(v)
    return code, float(v) if code == _OK else v  # type: ignore[arg-type]


def _f_positive(v: object) -> tuple[int, Any]:
    code, f = _f_float(v)
    return (_BAD if code == _OK and not f > 0 else code), f


def _f_uint(v: object) -> tuple[int, Any]:
    return (_OK if type(v) is int and v >= 0 else _BAD), v


def _f_id(v: object) -> tuple[int, Any]:
    return (_OK if type(v) is int and v >= 1 else _BAD), v


def _f_bool(v: object) -> tuple[int, Any]:
    return (_OK if type(v) is bool else _BAD), v


def _f_span(v: object) -> tuple[int, Any]:
    return (_OK if type(v) is int and 1 <= v <= CTRL_SPAN_MAX else _BAD), v


def _f_injector(v: object) -> tuple[int, Any]:
    return (_OK if v == "injector" and type(v) is str else _BAD), v


def _f_vec(v: object) -> tuple[int, Any]:
    code = _vec_code(v)
    if code & (_BAD | _NON_FINITE):
        return code & (_BAD | _NON_FINITE), v
    return _OK, [float(e) for e in cast("list[Any]", v)]  # _vec_code: a list


def _f_vec_opt(v: object) -> tuple[int, Any]:
    return (_OK, None) if v is None else _f_vec(v)


Check = Any  # (name, checker, default or _REQUIRED, what is expected)
_EST_SPEC: Final[tuple[Check, ...]] = (
    ("sender", _f_id, _REQUIRED, "an int >= 1"),
    ("k", _f_uint, _REQUIRED, "an int >= 0"),
    ("t", _f_float, _REQUIRED, "a finite float"),
    ("seq", _f_uint, _REQUIRED, "an int >= 0"),
    ("inc", _f_uint, 0, "an int >= 0"),
    ("x", _f_vec, _REQUIRED, "a non-empty list of finite floats"),
    ("xdot", _f_vec_opt, None, "a non-empty list of finite floats or nil"),
)
_CTRL_SPEC: Final[tuple[Check, ...]] = (
    ("sender", _f_injector, "injector", "'injector'"),
    ("target", _f_id, _REQUIRED, "an int >= 1"),
    ("k", _f_uint, _REQUIRED, "an int >= 0"),
    ("t", _f_float, _REQUIRED, "a finite float"),
    ("seq", _f_uint, _REQUIRED, "an int >= 0"),
    ("d", _f_vec, _REQUIRED, "a non-empty list of finite floats"),
    ("valid_for", _f_positive, _REQUIRED, "a finite float > 0"),
    ("active", _f_bool, True, "a bool"),
    ("span", _f_span, 1, f"an int from 1 to {CTRL_SPAN_MAX}"),
)


_set_fields_set = BaseModel.__dict__["__pydantic_fields_set__"].__set__  # slot descriptors:
_set_extra = BaseModel.__dict__["__pydantic_extra__"].__set__  # faster than object.__setattr__
_set_private = BaseModel.__dict__["__pydantic_private__"].__set__


def _build(model: type[_Msg], fields: dict[str, Any], given: set[str]) -> Any:
    """A model from fields already validated here (what model_construct does, 5x faster)."""
    m = _new(model)
    _set(m, "__dict__", fields)
    _set_fields_set(m, given)
    _set_extra(m, None)
    _set_private(m, None)
    return m


def _check_fields(model: type[_Msg], obj: dict[str, Any], spec: tuple[Check, ...]) -> Any:
    """Validate ``obj`` field by field, as pydantic would (strict, finite, no extra fields).

    Every field is looked at, so that a NaN anywhere makes the message ``non_finite`` even when
    another field is also wrong (pydantic's order); the error names the first field at fault.
    """
    fields: dict[str, Any] = {"v": VERSION}
    non_finite = bad = None
    for name, check, default, what in spec:
        if name in obj:
            code, value = check(obj[name])
        elif default is _REQUIRED:
            code, value = _BAD, None
        else:
            code, value = _OK, default
        if code == _NON_FINITE and non_finite is None:
            non_finite = name
        elif code == _BAD and bad is None:
            bad = f"{name}: expected {what}, got {_brief(obj[name]) if name in obj else 'nothing'}"
        fields[name] = value
    if non_finite is not None:
        raise WireError("non_finite", f"{model.__name__}.{non_finite} is NaN or infinite")
    extra = next((key for key in obj if key not in fields), None)
    if bad is None and extra is not None:
        bad = f"{_brief(extra)}: unknown field"
    if bad is not None:
        raise WireError("schema", f"{model.__name__}.{bad}")
    return _build(model, fields, set(obj))


def _check_dim(name: str, vec: object, dim: int | None) -> None:
    """``dimension`` when ``vec`` is a list of the wrong length (before its elements are read)."""
    if dim is not None and type(vec) is list and len(vec) != dim:
        raise WireError("dimension", f"{name} has length {len(vec)}; expected {dim}")


def _check_key(what: str, value: object, key_agent: int | None) -> None:
    if key_agent is not None and value != key_agent:
        raise WireError("sender_mismatch", f"{what} = {_brief(value)} but the key names agent {key_agent}")


def decode_estimate(payload: bytes, *, key_agent: int | None = None, dim: int | None = None) -> Estimate:
    """Decode and validate an :class:`Estimate` received on ``est/<key_agent>``.

    The hot path, validated by hand with pydantic's strict rules: the exact common case (all
    fields of the right type, ``x`` all finite floats) in straight-line code, anything else
    by :func:`_check_fields`, which finds the reason.
    """
    cap = _EST_CAPS.get(dim) or _cap("est", dim, _EST_CAPS)
    if len(payload) > cap:
        _check_size("est", payload, cap)
    obj = _unpack_vector_msg(payload, MAX_DIM if dim is None or dim <= MAX_DIM else dim)
    x: Any = obj.get("x")
    xdot: Any = obj.get("xdot")
    if dim is not None and type(x) is list and len(x) != dim:
        _check_dim("x", x, dim)
    if dim is not None and type(xdot) is list and len(xdot) != dim:
        _check_dim("xdot", xdot, dim)
    sender, k, t, seq, inc = obj.get("sender"), obj.get("k"), obj.get("t"), obj.get("seq"), obj.get("inc", 0)
    exact = (
        type(sender) is int and sender >= 1
        and type(k) is int and k >= 0
        and type(t) is float and t - t == 0.0
        and type(seq) is int and seq >= 0
        and type(inc) is int and inc >= 0
        and type(x) is list and len(x) > 0
        and (xdot is None or type(xdot) is list and len(xdot) == len(x))
        and len(obj) == 6 + ("inc" in obj) + ("xdot" in obj)
    )  # fmt: skip
    if exact:
        for e in x:
            if type(e) is not float or e - e != 0.0:
                exact = False
                break
    if exact and xdot is not None:
        for e in xdot:
            if type(e) is not float or e - e != 0.0:
                exact = False
                break
    if exact:
        m: Estimate = _build(Estimate, {"v": VERSION, "sender": sender, "k": k, "t": t, "seq": seq,
                                        "inc": inc, "x": x, "xdot": xdot}, set(obj))  # fmt: skip
    else:
        m = _check_fields(Estimate, obj, _EST_SPEC)
        if m.xdot is not None and len(m.xdot) != len(m.x):
            raise WireError("dimension", f"xdot has length {len(m.xdot)}; x has {len(m.x)}")
    if key_agent is not None and m.sender != key_agent:
        _check_key("sender", m.sender, key_agent)
    return m


def decode_control(payload: bytes, *, key_agent: int | None = None, dim: int | None = None) -> Control:
    """Decode a :class:`Control` received on ``ctrl/<key_agent>`` (the key names the target).

    Validated by hand like :func:`decode_estimate`: the exact common case straight, the rest by
    :func:`_check_fields`.
    """
    cap = _CTRL_CAPS.get(dim) or _cap("ctrl", dim, _CTRL_CAPS)
    if len(payload) > cap:
        _check_size("ctrl", payload, cap)
    obj = _unpack_vector_msg(payload, MAX_DIM if dim is None or dim <= MAX_DIM else dim)
    d: Any = obj.get("d")
    span: Any = obj.get("span", 1)
    if dim is not None and type(d) is list and type(span) is int and len(d) != dim * span:
        _check_dim("d", d, dim * span)
    target, k, t, seq = obj.get("target"), obj.get("k"), obj.get("t"), obj.get("seq")
    valid_for, sender, active = obj.get("valid_for"), obj.get("sender", "injector"), obj.get("active", True)
    exact = (
        type(target) is int and target >= 1
        and type(k) is int and k >= 0
        and type(t) is float and t - t == 0.0
        and type(seq) is int and seq >= 0
        and type(valid_for) is float and valid_for - valid_for == 0.0 and valid_for > 0
        and type(active) is bool
        and type(sender) is str and sender == "injector"
        and type(span) is int and 1 <= span <= CTRL_SPAN_MAX
        and type(d) is list and len(d) > 0 and len(d) % span == 0
        and len(obj) == 7 + ("sender" in obj) + ("active" in obj) + ("span" in obj)
    )  # fmt: skip
    if exact:
        for e in d:
            if type(e) is not float or e - e != 0.0:
                exact = False
                break
    if exact:
        fields = {"v": VERSION, "sender": sender, "target": target, "k": k, "t": t, "seq": seq, "d": d,
                  "valid_for": valid_for, "active": active, "span": span}  # fmt: skip
        m: Control = _build(Control, fields, set(obj))
    else:
        m = _check_fields(Control, obj, _CTRL_SPEC)
        if len(m.d) % m.span:
            raise WireError("dimension", f"d has length {len(m.d)}, not a multiple of span {m.span}")
    if key_agent is not None and m.target != key_agent:
        _check_key("target", m.target, key_agent)
    return m


# --- decoding: the other kinds, pydantic behind plain-loop prechecks -----------------------------
def _validate(model: type[_Msg], obj: dict[str, Any]) -> Any:
    """pydantic validation; only ever sees inputs whose lists and free dicts were prechecked,
    so its error list is at most the top-level fields and Status's counters long."""
    try:
        return model.__pydantic_validator__.validate_python(obj)  # model_validate, minus overhead
    except ValidationError as e:
        errs = e.errors(include_url=False, include_input=False, include_context=False)
        bad = next((er for er in errs if er["type"] == "finite_number"), None)
        if bad is not None:
            loc = ".".join(str(p) for p in bad["loc"])
            raise WireError("non_finite", f"{model.__name__}.{loc} is NaN or infinite") from None
        first = errs[0]
        loc = ".".join(str(p) for p in first["loc"]) or "<message>"
        raise WireError("schema", f"{model.__name__}.{loc}: {first['msg']} ({len(errs)} error(s))") from None


def _verdict(model: type[_Msg], obj: dict[str, Any], code: int, where: str, floats: tuple[str, ...]) -> None:
    """Raise for a precheck's ``code``: ``non_finite`` if it or a float field ``floats`` is
    NaN/Inf (pydantic's precedence), else ``schema``; nothing when ``code`` is _OK."""
    if code == _OK:
        return
    if code & _NON_FINITE or any(_float_code(obj.get(f)) == _NON_FINITE for f in floats):
        raise WireError("non_finite", f"{model.__name__}.{where} holds NaN or infinity")
    raise WireError("schema", f"{model.__name__}.{where}: wrong type or value")


_ROW_VECS: Final = ("z", "x", "phi", "u", "d", "dhat", "xhat", "deltahat")


_ROW_FIELDS: Final = frozenset(TelemetryRow.model_fields)
_ROW_OPTIONAL: Final = frozenset({"dhat", "xhat", "deltahat"})


def _rows_code(rows: object, dim: int | None) -> tuple[int, str]:
    """Every field of every row in plain loops; ``dimension`` raised at once.

    Returns the worst code and where it was found. A clean code leaves pydantic only the few
    top-level fields to reject: a thousand bad rows never become a thousand errors.
    """
    if type(rows) is not list or not rows:
        return _BAD, "rows"
    worst, where = _OK, ""
    for i, row in enumerate(rows):
        if type(row) is not dict:
            code, at = _BAD, ""
        else:
            code, at = _row_code(row, dim, i)
        if code > worst:
            worst, where = code, f"rows.{i}{at}"
    return worst, where


def _row_code(row: dict[str, Any], dim: int | None, i: int) -> tuple[int, str]:
    """One row: ``k``, ``t``, the vectors (wrong length raises ``dimension``), ``nbrs``, no
    unknown field; the worst code and the field it was found in."""
    worst, where = _float_code(row.get("t")), ".t"
    k = row.get("k")
    if not (type(k) is int and k >= 0) and worst == _OK:
        worst, where = _BAD, ".k"
    for name in _ROW_VECS:
        vec = row.get(name)
        if vec is None:
            if name not in _ROW_OPTIONAL and worst == _OK:
                worst, where = _BAD, f".{name}"
            continue
        if dim is not None and type(vec) is list and len(vec) != dim:
            _check_dim(f"rows.{i}.{name}", vec, dim)
        code = _vec_code(vec) & (_BAD | _NON_FINITE)
        if code > worst:
            worst, where = code, f".{name}"
    if worst == _OK and (_ids_code(row.get("nbrs")) or any(key not in _ROW_FIELDS for key in row)):
        worst, where = _BAD, ".nbrs or an unknown field"
    return worst, (where if worst else "")


def _load(kind: str, payload: bytes, dim: int | None = None) -> dict[str, Any]:
    _check_size(kind, payload, LIMITS[kind].max_bytes(dim))
    return _unpack(kind, payload, dim)


def decode_telemetry(payload: bytes, *, key_agent: int | None = None, dim: int | None = None) -> Telemetry:
    """Decode a :class:`Telemetry` batch received on ``tel/<key_agent>``."""
    obj = _load("tel", payload, dim)
    code, where = _rows_code(obj.get("rows"), dim)
    _verdict(Telemetry, obj, code, where, ())
    m: Telemetry = _validate(Telemetry, obj)
    _check_key("sender", m.sender, key_agent)
    return m


def decode_command(payload: bytes, *, key_agent: int | None = None, dim: int | None = None) -> Command:
    """Decode a :class:`Command` (``key_agent`` and ``dim`` do not apply and are ignored)."""
    obj = _load("cmd", payload)
    _verdict(Command, obj, _free_code(obj.get("args", {})), "args", ("t",))
    return _validate(Command, obj)


def decode_meta(payload: bytes, *, key_agent: int | None = None, dim: int | None = None) -> Meta:
    """Decode a :class:`Meta` (``key_agent`` and ``dim`` do not apply and are ignored)."""
    obj = _load("meta", payload)
    code, where = _free_code(obj.get("info", {})), "info"
    if code == _OK:
        edges = obj.get("edges", [])
        code, where = _ids_code(obj.get("live", [])), "live"
        if code == _OK and type(edges) is list:
            if any(not (type(e) is list and len(e) == 2 and _ids_code(e) == _OK) for e in edges):
                code, where = _BAD, "edges"
    _verdict(Meta, obj, code, where, ("t", "start"))
    return _validate(Meta, obj)


def decode_status(payload: bytes, *, key_agent: int | None = None, dim: int | None = None) -> Status:
    """Decode a :class:`Status` received on ``status/<key_agent>`` (or ``status/injector``).

    No precheck: its one list (``equivocators``) and its maps are at most 64 entries long
    (the unpack limits), so pydantic's errors stay few.
    """
    m: Status = _validate(Status, _load("status", payload))
    _check_key("sender", m.sender, key_agent)
    return m


_DECODERS: Final[dict[str, Callable[..., Message]]] = {
    "est": decode_estimate,
    "ctrl": decode_control,
    "tel": decode_telemetry,
    "cmd": decode_command,
    "meta": decode_meta,
    "status": decode_status,
    # agent hosts: the "key agent" is the host the key names
    "hstatus": lambda payload, key_agent=None, dim=None: decode_host_status(payload,
                                                                             key_host=key_agent),
}


def decode(kind: str, payload: bytes, *, key_agent: int | None = None, dim: int | None = None) -> Message:
    """Decode a message of ``kind`` (a key kind: one of :data:`MODELS`)."""
    dec = _DECODERS.get(kind)
    if dec is None:
        raise WireError("schema", f"unknown kind {kind!r}; expected one of {sorted(_DECODERS)}")
    return dec(payload, key_agent=key_agent, dim=dim)


def decode_key(key: str, payload: bytes, *, dim: int | None = None) -> Message:
    """Decode a sample by its key: kind and key agent are read from ``key`` (dat_mesh.protocol.keyexpr)."""
    from dat_mesh.protocol.keyexpr import parse_key

    parts = parse_key(key)
    if parts is None:
        raise WireError("schema", f"{key!r} is not a dat-mesh message key")
    return decode(parts.kind, payload,
                  key_agent=parts.host if parts.kind == "hstatus" else parts.agent, dim=dim)


# --- sequence guard and drop counter -----------------------------------------------------------
class SequenceGuard:
    """Per-sender freshness check, applied to messages that decoded cleanly.

    State per sender: incarnation, newest accepted round ``k`` and last accepted ``seq``.
    :meth:`check` returns None and records the message when it is accepted, otherwise a
    reason without recording anything:

    - ``stale``: an older incarnation, a round older than the newest accepted, or, within the
      newest round, a sequence number older than the last accepted (a late, reordered copy);
    - ``duplicate``: the last accepted sequence number again (a replay);
    - ``jump``: a jump no genuine sender makes: a newer incarnation while the current one is
      still alive (a sender's incarnation changes only after its token vanished, see
      :meth:`forget`; then it may grow by at most :data:`INC_JUMP`), or a sequence number
      further ahead than :data:`SEQ_JUMP` plus :data:`SEQ_PER_ROUND` per round advanced.

    A later message of the same round (same ``k``, higher ``seq``) is accepted: a re-send
    supersedes. Sequence numbers order copies *within* a round only: a message of a newer round
    is accepted whatever its seq (within the jump bound), so one message with an absurd seq
    cannot make the sender's genuine messages "stale" beyond its round. Rounds far ahead are
    the receiver's business (it knows where it is: see the agents' windows).
    """

    __slots__ = ("_open", "_state")

    def __init__(self) -> None:
        self._state: dict[Hashable, tuple[int, int, int]] = {}  # sender -> (inc, k, seq)
        self._open: dict[Hashable, int] = {}  # sender -> incarnation floor after a forget

    def check(self, sender: Hashable, k: int, seq: int, inc: int = 0) -> str | None:
        cur = self._state.get(sender)
        if cur is None:
            floor = self._open.get(sender)
            if floor is not None:
                if inc < floor:
                    return "stale"
                if inc > floor + INC_JUMP:
                    return "jump"
                del self._open[sender]
            self._state[sender] = (inc, k, seq)
            return None
        c_inc, c_k, c_seq = cur
        if inc != c_inc:
            return "stale" if inc < c_inc else "jump"
        if k < c_k:
            return "stale"
        if k == c_k:
            if seq == c_seq:
                return "duplicate"
            if seq < c_seq:
                return "stale"
        if seq - c_seq > SEQ_JUMP + SEQ_PER_ROUND * (k - c_k):
            return "jump"
        self._state[sender] = (inc, k, seq)
        return None

    def forget(self, sender: Hashable) -> None:
        """The sender's token vanished: its next process may restart its rounds and seqs and
        bump its incarnation (by at most :data:`INC_JUMP`)."""
        cur = self._state.pop(sender, None)
        if cur is not None:
            self._open[sender] = cur[0]

    def newest(self, sender: Hashable) -> tuple[int, int, int] | None:
        """(inc, k, seq) of the newest accepted message of ``sender``, or None."""
        return self._state.get(sender)

    def __repr__(self) -> str:
        return f"SequenceGuard(senders={len(self._state)})"


class DropCounter:
    """Counts dropped messages per reason; logs the first occurrence of each reason once."""

    __slots__ = ("_counts", "_logger", "name")

    def __init__(self, name: str = "", logger: logging.Logger | None = None) -> None:
        self.name = name
        self._counts: dict[str, int] = {}
        self._logger = logger or log

    def drop(self, reason: str, detail: str = "", key: str | None = None) -> None:
        n = self._counts.get(reason, 0)
        self._counts[reason] = n + 1
        if n == 0:
            where = f" on {key}" if key else ""
            who = f"{self.name}: " if self.name else ""
            self._logger.warning(
                "%sdropped a message%s: %s%s (further '%s' drops are only counted)",
                who,
                where,
                reason,
                f" ({detail})" if detail else "",
                reason,
            )

    def drop_error(self, err: WireError, key: str | None = None) -> None:
        self.drop(err.reason, err.detail, key)

    def count(self, reason: str) -> int:
        return self._counts.get(reason, 0)

    @property
    def total(self) -> int:
        return sum(self._counts.values())

    def as_dict(self) -> dict[str, int]:
        return dict(self._counts)

    def __repr__(self) -> str:
        return f"DropCounter({self.name!r}, {self._counts})"


# --- micro-benchmark ---------------------------------------------------------------------------
def wire_microbench(n: int = 20_000, p: int = 2) -> dict[str, float]:
    """Time encode / decode of one Estimate with ``p`` components; microseconds per message.

    Returns ``encode_construct_us`` (model_construct + encode), ``encode_fast_us``
    (:func:`encode_estimate`), ``decode_us`` (:func:`decode_estimate` with key and dimension
    checks), ``roundtrip_us`` (encode_fast + decode), ``telemetry_decode_us`` (one row) and the
    payload size in bytes.
    """

    def per_call(fn: Any) -> float:
        best = math.inf
        for _ in range(3):  # best of 3: the VMs are jittery
            t0 = time.perf_counter()
            for _ in range(n):
                fn()
            best = min(best, (time.perf_counter() - t0) / n * 1e6)
        return best

    x = [0.1 * (i + 1) for i in range(p)]
    payload = encode_estimate(3, 100, 1.25, 100, x)

    def enc_construct() -> bytes:
        return encode(Estimate.model_construct(sender=3, k=100, t=1.25, seq=100, inc=0, x=x))

    def enc_fast() -> bytes:
        return encode_estimate(3, 100, 1.25, 100, x)

    def dec() -> Estimate:
        return decode_estimate(payload, key_agent=3, dim=p)

    row = TelemetryRow.model_construct(
        k=1, t=0.1, z=x, x=x, phi=x, u=x, d=x, dhat=x, xhat=None, deltahat=None, nbrs=[1, 2]
    )
    tel = encode(Telemetry.model_construct(sender=3, seq=1, inc=0, rows=[row]))
    enc_c, enc_f, dec_us = per_call(enc_construct), per_call(enc_fast), per_call(dec)
    tel_us = per_call(lambda: decode_telemetry(tel, key_agent=3, dim=p))
    return {
        "n": float(n),
        "p": float(p),
        "bytes": float(len(payload)),
        "encode_construct_us": round(enc_c, 3),
        "encode_fast_us": round(enc_f, 3),
        "decode_us": round(dec_us, 3),
        "roundtrip_us": round(enc_f + dec_us, 3),
        "telemetry_decode_us": round(tel_us, 3),
    }


#: (name, kind, payload, key_agent, dim, reason)
HostileCase = tuple[str, str, bytes, int | None, int | None, str]


def hostile_payloads(p: int = 2) -> list[HostileCase]:
    """Hostile payloads and the reason each must be dropped under: (name, kind, payload,
    key_agent, dim, reason). The first six are 100 KB to 13 MB; the rest stay under their
    kind's size cap, to reach the unpack limits and the plain-loop prechecks."""
    pk = msgpack.packb
    est = {"v": VERSION, "sender": 3, "k": 7, "t": 0.07, "seq": 12, "inc": 0}
    cmd = {"v": VERSION, "sender": "supervisor", "seq": 1, "t": 0.5, "cmd": "leave"}
    meta = {"v": VERSION, "sender": "supervisor", "seq": 0, "t": 0.0, "run": "r", "scenario": ""}
    meta["start"] = 0.0
    vec = [0.0] * p
    row = {"k": 1, "t": 0.1, "z": vec, "x": vec, "phi": vec, "u": vec, "d": vec, "nbrs": [1]}
    tel = {"v": VERSION, "sender": 3, "seq": 1, "inc": 0}
    deep = b"\x91" * 2_000_000 + b"\x00"  # [[[...[0]...]]], two million levels
    x_deep = bytes([0x80 | (len(est) + 1)]) + pk(est)[1:] + pk("x") + deep  # est fields, "x": [[[...
    args_deep = pk({**cmd, "args": {"a": 1}})[:-1] + deep[-1001:]
    info_deep = pk({**meta, "info": {"a": 1}})[:-1] + deep[-100_001:]
    status = {"v": VERSION, "sender": 3, "seq": 1, "t": 0.0, "state": "running"}
    big, one_nan = ["a"] * 1_000_000, [0.5] * 999 + [math.nan]
    last_long = [row] * 999 + [{**row, "u": [0.0] * (p + 1)}]
    bad_rows = [{**row, "k": "a", **{f"e{i}": 0 for i in range(8)}}] * TEL_MAX_ROWS  # 9 errors each
    return [
        ("est: x holds 1e6 one-char strings", "est", pk({**est, "x": big}), 3, p, "oversize"),
        ("est: x holds 1e6 floats (p = 2)", "est", pk({**est, "x": [0.5] * 1_000_000}), 3, p, "oversize"),
        ("est: x nested 2e6 deep", "est", x_deep, 3, p, "oversize"),
        ("cmd: a 2 MB string in args", "cmd", pk({**cmd, "args": {"at": "a" * 2_000_000}}), None, None,
         "oversize"),
        ("tel: 100,000 rows", "tel", pk({**tel, "rows": [row] * 100_000}), 3, p, "oversize"),
        ("tel: 100,000 empty rows", "tel", pk({**tel, "rows": [{}] * 100_000}), 3, p, "oversize"),
        ("est: 1000 strings in x, no dim", "est", pk({**est, "x": ["a"] * 1000}), 3, None, "schema"),
        ("est: x of 20 floats (p = 2)", "est", pk({**est, "x": [0.5] * 20}), 3, p, "dimension"),
        ("est: 1000 floats, one NaN, no dim", "est", pk({**est, "x": one_nan}), 3, None, "non_finite"),
        ("cmd: 10 KB string in args", "cmd", pk({**cmd, "args": {"at": "a" * 10_000}}), None, None,
         "oversize"),
        ("cmd: args nested 1000 deep", "cmd", args_deep, None, None, "schema"),
        ("meta: info nested 100,000 deep", "meta", info_deep, None, None, "oversize"),
        ("meta: 4000 bad edges", "meta", pk({**meta, "edges": [["a", "b"]] * 4000}), None, None, "schema"),
        ("tel: 1000 rows of string vectors", "tel", pk({**tel, "rows": [{**row, "x": ["a"] * p}] * 1000}), 3,
         p, "schema"),
        ("tel: 1000 rows, the last one too long", "tel", pk({**tel, "rows": last_long}), 3, p, "dimension"),
        ("tel: 1024 rows of bad k, unknown fields", "tel", pk({**tel, "rows": bad_rows}), 3, p, "schema"),
        ("status: 64 string counters", "status", pk({**status, "drops": {str(i): "a" for i in range(64)}}), 3,
         None, "schema"),
    ]  # fmt: skip


def hostile_decode_bench(
    p: int = 2, repeat: int = 5, payloads: list[HostileCase] | None = None
) -> list[dict[str, Any]]:
    """Decode each of :func:`hostile_payloads` (or ``payloads``): best time [us] of ``repeat`` and
    the tracemalloc peak [KiB] of one decode, with the reason it was dropped under. Prints one
    line each."""
    import tracemalloc

    out = []
    for name, kind, payload, key_agent, dim, _ in payloads or hostile_payloads(p):
        best, reason = math.inf, ""
        for _ in range(repeat):
            t0 = time.perf_counter()
            try:
                decode(kind, payload, key_agent=key_agent, dim=dim)
            except WireError as e:
                reason = e.reason
            best = min(best, time.perf_counter() - t0)
        tracemalloc.start()
        try:
            decode(kind, payload, key_agent=key_agent, dim=dim)
        except WireError:
            pass
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        row = {"name": name, "bytes": len(payload), "reason": reason, "us": round(best * 1e6, 1),
               "peak_kib": round(peak / 1024, 1)}  # fmt: skip
        print(f"{name:40s} {len(payload):>9d} B {reason:11s} {best * 1e6:>8.1f} us {peak / 1024:>7.1f} KiB")
        out.append(row)
    return out

# --- agent hosts: block messages -----------------------------------------------------------------
#: Most rows (boundary agents) one block message may carry, and the fixed part of its payload.
BLOCK_MAX_ROWS: Final = 1_000_000
_BLK_FIELDS: Final = frozenset({"v", "sender", "to", "k", "seq", "inc", "x"})
_BLK_BASE: Final = 128


def encode_block(sender: int, to: int, k: int, seq: int, x: np.ndarray, inc: int = 0) -> bytes:
    """A block message ``blk/<sender>/<to>``: host ``sender``'s boundary x (rows, p) towards
    host ``to`` for round k, as one msgpack map whose ``x`` is the float64 array's bytes
    (little-endian, C order) in a msgpack bin; the rows are fixed by the graph and the blocks
    (:func:`dat_mesh.engine.block.boundary`), so the shape is not sent."""
    buf = np.ascontiguousarray(x, "<f8").tobytes()
    return _packer().pack({"v": VERSION, "sender": sender, "to": to, "k": k, "seq": seq,
                           "inc": inc, "x": buf})


def decode_block(payload: bytes, *, key_from: int, key_to: int, rows: int, dim: int) -> dict[str, Any]:
    """Decode and validate a block message received on ``blk/<key_from>/<key_to>``; the
    receiver knows its shape (``rows`` boundary agents of dimension ``dim``). Bounded: the size
    is checked before unpacking, and the unpacker refuses any longer string, array, map or
    bin from its header. Returns the fields, ``x`` as an (rows, dim) float64 array; raises
    :class:`WireError` with the drop reason."""
    want = 8 * rows * dim
    cap = _BLK_BASE + want
    if len(payload) > cap:
        _check_size("blk", payload, cap)
    try:
        obj = _unpackb(payload, max_str_len=_FIELD_STR, max_bin_len=want, max_array_len=8,
                       max_map_len=_FIELD_MAP, max_ext_len=0)
    except Exception as e:
        raise _unpack_failed(e) from e
    obj = _top(obj)
    if set(obj) != _BLK_FIELDS:
        raise WireError("schema", f"block message fields {sorted(map(str, obj))[:8]}")
    for name in ("sender", "to", "k", "seq", "inc"):
        val = obj[name]
        if type(val) is not int or val < 0:
            raise WireError("schema", f"{name} = {_brief(val)}")
    if obj["sender"] != key_from or obj["to"] != key_to:
        raise WireError("sender_mismatch", f"hosts {obj['sender']} -> {obj['to']} on the key "
                        f"of {key_from} -> {key_to}")
    buf = obj["x"]
    if type(buf) is not bytes:
        raise WireError("schema", f"x is {type(buf).__name__}, expected bin")
    if len(buf) != want:
        raise WireError("dimension", f"x of {len(buf)} bytes, expected {rows} x {dim} float64")
    x = np.frombuffer(buf, "<f8").reshape(rows, dim)
    if not np.isfinite(x).all():
        raise WireError("non_finite", "x holds NaN or infinity")
    obj["x"] = x
    return obj


#: The arrays of a host's telemetry batch, in order; ``est`` (d-hat or delta-hat) only for a
#: law with an observer, ``xhat`` only for AA-DAT.
HOST_TEL_FIELDS: Final = ("x", "z", "phi", "u", "d", "est", "xhat")
_HTEL_FIXED: Final = frozenset({"v", "sender", "seq", "k0", "rounds", "running"})


def host_tel_fields(law: str) -> tuple[str, ...]:
    """The arrays a host's telemetry carries for law ``law``."""
    return HOST_TEL_FIELDS[:5] + (("est",) if law != "dat" else ()) + (("xhat",) if law == "aa-dat" else ())


def encode_host_telemetry(sender: int, seq: int, k0: int, arrays: dict[str, np.ndarray],
                          running: np.ndarray) -> bytes:
    """Host ``sender``'s telemetry for rounds k0 .. k0 + R - 1 of all its agents: each array
    (R, m, p) float64 as a msgpack bin (little-endian, C order), ``running`` (R, m) as bytes
    of 0 / 1. One message per batch for the whole block (``htel/<host>``), instead of one row
    per agent per round: the supervisor takes them in by slices."""
    R = int(running.shape[0])
    obj: dict[str, Any] = {"v": VERSION, "sender": sender, "seq": seq, "k0": k0, "rounds": R,
                           "running": np.ascontiguousarray(running, np.uint8).tobytes()}
    for name, a in arrays.items():
        obj[name] = np.ascontiguousarray(a, "<f8").tobytes()
    return _packer().pack(obj)


def decode_host_telemetry(payload: bytes, *, key_host: int, agents: int, dim: int,
                          law: str) -> dict[str, Any]:
    """Decode a host's telemetry batch received on ``htel/<key_host>`` for a block of
    ``agents`` agents of dimension ``dim``: sizes checked before unpacking (at most
    :data:`TEL_MAX_ROWS` rounds), every array's length from R, m, p, all finite. Returns the
    fields with the arrays shaped (R, m, p) and ``running`` (R, m) bool."""
    names = host_tel_fields(law)
    row = 8 * agents * dim
    cap = 256 + TEL_MAX_ROWS * (len(names) * row + agents)
    if len(payload) > cap:
        _check_size("htel", payload, cap)
    try:
        obj = _unpackb(payload, max_str_len=_FIELD_STR, max_bin_len=TEL_MAX_ROWS * max(row, agents),
                       max_array_len=8, max_map_len=_FIELD_MAP, max_ext_len=0)
    except Exception as e:
        raise _unpack_failed(e) from e
    obj = _top(obj)
    if set(obj) != _HTEL_FIXED | set(names):
        raise WireError("schema", f"host telemetry fields {sorted(map(str, obj))[:12]}")
    for name in ("sender", "seq", "k0", "rounds"):
        if type(obj[name]) is not int or obj[name] < 0:
            raise WireError("schema", f"{name} = {_brief(obj[name])}")
    if obj["sender"] != key_host:
        raise WireError("sender_mismatch", f"host {obj['sender']} on the key of host {key_host}")
    R = obj["rounds"]
    if not 1 <= R <= TEL_MAX_ROWS:
        raise WireError("schema", f"rounds = {R}, expected 1..{TEL_MAX_ROWS}")
    run = obj["running"]
    if type(run) is not bytes or len(run) != R * agents:
        raise WireError("dimension", f"running of {_brief(run)}, expected {R} x {agents} bytes")
    obj["running"] = np.frombuffer(run, np.uint8).reshape(R, agents).astype(bool)
    for name in names:
        buf = obj[name]
        if type(buf) is not bytes or len(buf) != R * row:
            raise WireError("dimension", f"{name} of {_brief(buf)}, expected {R} x {agents} x "
                            f"{dim} float64")
        a = np.frombuffer(buf, "<f8").reshape(R, agents, dim)
        if not np.isfinite(a).all():
            raise WireError("non_finite", f"{name} holds NaN or infinity")
        obj[name] = a
    return obj


def decode_host_status(payload: bytes, *, key_host: int | None) -> HostStatus:
    """Decode a :class:`HostStatus` received on ``hstatus/<key_host>``."""
    m: HostStatus = _validate(HostStatus, _load("hstatus", payload))
    if key_host is not None and m.sender != key_host:
        raise WireError("sender_mismatch", f"host {m.sender} on the key of host {key_host}")
    if len(m.out) != len(m.out_round):
        raise WireError("schema", "out and out_round differ in length")
    return m


__all__ = [
    "DECODE_REASONS",
    "DROP_REASONS",
    "EXPECTED_REASONS",
    "GUARD_REASONS",
    "LIMITS",
    "MAX_DIM",
    "MODELS",
    "TEL_MAX_ROWS",
    "VERSION",
    "Command",
    "Control",
    "DropCounter",
    "Estimate",
    "HostStatus",
    "Limits",
    "Message",
    "Meta",
    "SequenceGuard",
    "Status",
    "Telemetry",
    "TelemetryRow",
    "decode",
    "decode_block",
    "decode_host_status",
    "decode_host_telemetry",
    "decode_command",
    "decode_control",
    "decode_estimate",
    "decode_key",
    "decode_meta",
    "decode_status",
    "decode_telemetry",
    "encode",
    "encode_block",
    "encode_host_telemetry",
    "encode_control",
    "encode_estimate",
    "hostile_decode_bench",
    "hostile_payloads",
    "wire_microbench",
]
