"""The codec: messages of :mod:`dat_mesh.protocol.messages` as msgpack maps, decoded hostile-first.

Encoding trusts the sender (it packs the model's ``__dict__``; build hot-path messages with
``Model.model_construct`` or use :func:`encode_estimate`). Decoding trusts nobody: a decoded
message is fully validated, and anything that could be applied wrongly raises
:class:`~dat_mesh.errors.WireError` with ``reason`` from :data:`DECODE_REASONS`:

- ``oversize``: the payload is longer than its kind's cap, or a string / array / map / bin /
  ext in it is longer than the kind's unpack limit, or it nests deeper than msgpack's unpacker
  allows (:data:`~dat_mesh.protocol.limits.LIMITS`);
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

1. Size cap per kind, before unpacking (``Limits.max_bytes`` of :mod:`~dat_mesh.protocol.limits`;
   ``p`` = ``dim``, or ``MAX_DIM`` = 1024 when the caller does not know it): est ``256 + 24p``
   bytes (a real one is ``39 + 9p``, at most ``74 + 9p``; ``80 + 18p`` with the real-time ``xdot``); ctrl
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

Hostile payloads (:func:`~dat_mesh.protocol.hostile.hostile_decode_bench`, this 2-core VM): a
2 MB estimate whose ``x`` holds a million one-char strings cost 3.1 s of CPU and ~800 MB of
resident memory (557 MiB tracemalloc peak) before these limits, and now 1.4-2 us and 1.3 KiB; a
million floats in an estimate of p = 2, a 2e6-deep nesting, a 2 MB string in a command, a
100,000-row telemetry cost 1.4-4 us and under 2 KiB (before: up to 5.4 s of CPU and 437 MiB for
the telemetry). Payloads under the caps cost what a real message of their size costs: 2.6-3.4 ms
and ~1 MiB for a thousand hostile telemetry rows (a real 200-row batch decodes in 1.3 ms), 3-300 us
and under 310 KiB for the others.

After decoding, a :class:`~dat_mesh.protocol.guard.SequenceGuard` rejects ``stale`` and
``duplicate`` messages, and a :class:`~dat_mesh.protocol.guard.DropCounter` counts every drop by
reason. Decode first, guard second: the guard only records messages that were valid.

Cost per Estimate (p = 2, :func:`~dat_mesh.protocol.hostile.wire_microbench`, this 2-core VM):
encode_estimate 0.65-1.2 us, model_construct + encode 3.4-5 us (model_construct is the slow
part), decode with all checks 2.3-3.5 us (2.31 us against 2.58 us for the pydantic-only decoder
it replaces, best of 6 interleaved runs); a Control decodes in 2.8-3 us (3-3.2 before), a
one-row Telemetry in 9.8 us (7.6 before: the row prechecks), a 200-row batch in 1.3-1.5 ms (as
before).

Validation is pydantic's strict mode (no str -> int coercion, no bool as int; an int is
accepted where a float is expected and becomes a float).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any, Final, cast

import msgpack
from pydantic import BaseModel, ValidationError

from dat_mesh.errors import WireError
from dat_mesh.protocol.limits import FIELD_MAP, FIELD_STR, LIMITS, MAX_BIN, MAX_DIM
from dat_mesh.protocol.messages import (
    CTRL_SPAN_MAX,
    VERSION,
    Command,
    Control,
    Estimate,
    HostStatus,
    Message,
    Meta,
    Status,
    Telemetry,
    TelemetryRow,
    _Msg,
)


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
        obj = _unpackb(payload, max_str_len=FIELD_STR, max_bin_len=MAX_BIN, max_array_len=max_array,
                       max_map_len=FIELD_MAP, max_ext_len=MAX_BIN)  # fmt: skip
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



def decode_host_status(payload: bytes, *, key_host: int | None) -> HostStatus:
    """Decode a :class:`HostStatus` received on ``hstatus/<key_host>``."""
    m: HostStatus = _validate(HostStatus, _load("hstatus", payload))
    if key_host is not None and m.sender != key_host:
        raise WireError("sender_mismatch", f"host {m.sender} on the key of host {key_host}")
    if len(m.out) != len(m.out_round):
        raise WireError("schema", "out and out_round differ in length")
    return m

