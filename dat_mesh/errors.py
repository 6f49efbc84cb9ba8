"""The project's one errors module.

Foreign errors (pydantic, msgpack, zenoh, cvxpy) are translated at the edge into these and
chained with ``from e``, so callers catch one family and the CLI can print one clear line.
"""

from __future__ import annotations


class DatMeshError(Exception):
    """Base of every error the project raises on purpose."""


class ScenarioError(DatMeshError):
    """A scenario file or value is invalid: names the field, the value and what was expected.

    ``problem`` says what is wrong when "expected ..." alone would not; ``shown`` replaces
    ``repr(value)`` in the message (``""`` leaves the value out, e.g. a whole edge list)."""

    def __init__(self, field: str, value: object, expected: str, source: str | None = None, *,
                 problem: str | None = None, shown: str | None = None):
        self.field = field
        self.value = value
        self.expected = expected
        self.source = source
        self.problem = problem
        where = f"{source}: " if source else ""
        text = repr(value) if shown is None else shown
        what = f"{field} = {text}" if text else field
        why = f"{problem}; " if problem else ""
        super().__init__(f"{where}{what}: {why}expected {expected}")


class ScenarioErrors(ScenarioError):
    """Several problems of one scenario at once, one :class:`ScenarioError` each (``errors``),
    the first standing for the whole (``field``, ``value``, ...); the message is a line per
    problem under one naming the source."""

    def __init__(self, errors: list[ScenarioError], source: str | None = None):
        first = errors[0]
        super().__init__(first.field, first.value, first.expected, problem=first.problem)
        self.errors = errors
        self.source = source
        where = f"{source}: " if source else ""
        lines = [str(e).removeprefix(f"{e.source}: ") if e.source else str(e) for e in errors]
        self.args = (f"{where}{len(errors)} problems\n" + "\n".join(f"  {x}" for x in lines),)

    def __str__(self) -> str:
        return str(self.args[0])


class GraphError(DatMeshError):
    """An edge list or membership that does not form the graph the caller needs."""


#: Longest ``WireError.detail`` kept [characters]: a hostile payload must never be echoed into logs.
WIRE_DETAIL_MAX = 200


class WireError(DatMeshError):
    """A network message that cannot be decoded or validated; carries the drop reason.

    ``detail`` is cut to :data:`WIRE_DETAIL_MAX` characters (the cut says how long it was), so a
    drop logged with its detail stays one short line whatever the payload held.
    """

    def __init__(self, reason: str, detail: str = ""):
        if len(detail) > WIRE_DETAIL_MAX:
            detail = f"{detail[:WIRE_DETAIL_MAX]}... ({len(detail)} chars)"
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}" if detail else reason)


class InfeasibleError(DatMeshError):
    """An LMI had no certificate; carries the solver status."""

    def __init__(self, what: str, status: str):
        self.what = what
        self.status = status
        super().__init__(f"{what}: solver status {status!r}")


class DatMeshWarning(UserWarning):
    """Something about a run that does not stop it (an unstable step, events past the
    horizon, a diverged error, a real-time run that fell behind): the Python API issues these;
    the command line prints them as ``warning:`` lines."""


class RuntimeFailure(DatMeshError):
    """A networked run could not proceed (a child died, a router could not start, a timeout)."""
