"""The identities of a run, printed and parsed in one place.

An identity is who a process speaks as: its certificate's common name, the subject of the
access-control rules about it, the name of its message keys and of its directory of
credentials. ``agent-<i>`` (1-based), ``host-<h>`` (an agent host, 0-based), ``injector``,
``inject`` (the operator's ad-hoc tool, which speaks as the injector on the wire),
``supervisor`` and ``router``. Nothing else in the project takes these strings apart.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Final, Literal

from dat_mesh.errors import DatMeshError

SUPERVISOR: Final = "supervisor"
INJECTOR: Final = "injector"
INJECT: Final = "inject"
ROUTER: Final = "router"
#: identities that speak as another one on the wire: `dat-mesh inject` seals control values
#: as the injector does (its certificate, and so the access control, is its own)
ALIASES: Final = {INJECT: INJECTOR}

Kind = Literal["agent", "host", "injector", "inject", "supervisor", "router"]
_SERVICES: Final = {SUPERVISOR, INJECTOR, INJECT, ROUTER}


@dataclass(frozen=True, slots=True)
class Parsed:
    """An identity taken apart: its kind and, for an agent or a host, its number."""

    kind: Kind
    number: int | None = None


def agent(i: int) -> str:
    """Agent ``i`` (1-based): ``agent-3``."""
    return f"agent-{i}"


def host(h: int) -> str:
    """Agent host ``h`` (0-based): ``host-0``."""
    return f"host-{h}"


@lru_cache(maxsize=4096)  # a run has tens of identities; a record names one per entry
def parse(name: str) -> Parsed | None:
    """``agent-3`` -> Parsed("agent", 3), ``injector`` -> Parsed("injector"); None for anything
    that is no identity of a run (``agent-03``, ``agent-0``, ``host-x``...)."""
    if name in _SERVICES:
        return Parsed(name)  # type: ignore[arg-type]  # one of the service kinds
    for kind, low in (("agent", 1), ("host", 0)):
        prefix = kind + "-"
        if name.startswith(prefix):
            num = name[len(prefix):]
            if num.isdigit() and num.isascii() and str(int(num)) == num and int(num) >= low:
                return Parsed(kind, int(num))  # type: ignore[arg-type]
            return None
    return None


def agent_of(name: str) -> int | None:
    """The agent id of ``agent-<i>``, else None."""
    p = parse(name)
    return p.number if p is not None and p.kind == "agent" else None


def host_of(name: str) -> int | None:
    """The host id of ``host-<h>``, else None."""
    p = parse(name)
    return p.number if p is not None and p.kind == "host" else None


def on_wire(name: str) -> str:
    """Who ``name`` speaks as in sealed messages (``inject`` -> ``injector``)."""
    return ALIASES.get(name, name)


#: Recipient codes on the wire (u32): agents by id, hosts from HOST_CODE, the two services
#: that receive sealed messages by reserved codes.
HOST_CODE: Final = 0x80000000
_CODES: Final = {SUPERVISOR: 0, INJECTOR: 0xFFFFFFFF}


def code_of(name: str) -> int:
    """The u32 recipient code of an identity in a sealed envelope."""
    c = _CODES.get(name)
    if c is not None:
        return c
    p = parse(name)
    if p is not None and p.kind == "agent" and p.number is not None:
        return p.number
    if p is not None and p.kind == "host" and p.number is not None:
        return HOST_CODE + p.number
    raise DatMeshError(f"{name!r} receives no sealed messages (not an agent, host, injector "
                       "or supervisor)")
