"""The membership timeline: who integrates and who is linked, round by round.

One module for the three places that replay a scenario's events: the reference simulator,
each agent (lock-step applies the schedule itself, at the events' rounds) and the supervisor
(which enacts them on processes). Events take effect at round ``round(t / h)``; ties keep
file order. The initial states (explicit, from formation positions or drawn per seed, agent
and incarnation) live here too, so an agent needs nothing of the simulator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dat_mesh.model import laws
from dat_mesh.spec.scenario import Scenario


@dataclass
class Membership:
    """Who integrates (``running``) and who is linked to the graph (``linked``), per agent."""

    running: np.ndarray
    linked: np.ndarray
    incarnation: np.ndarray

    @property
    def live(self) -> np.ndarray:
        """Agents that count for the centroid and the error: running and linked."""
        return self.running & self.linked


@dataclass(frozen=True)
class Transition:
    """A membership change at a round, computed before any state is touched."""

    k: int
    kind: str
    agents: np.ndarray  # 0-based
    state: str


def schedule(sc: Scenario) -> list[Transition]:
    """Membership events sorted by round; ties keep file order.

    A packet-level split (``netsplit`` / ``netheal``) is a membership change: the cut-off
    agents count as partitioned (the oracle is the application-level partition). Packet loss
    and a router restart change no membership and are not in the schedule.
    """
    h = sc.run.dt
    evs = sorted(((i, ev) for i, ev in enumerate(sc.events)
                  if ev.kind not in ("netloss", "router_restart")),
                 key=lambda e: (int(round(e[1].t / h)), e[0]))
    return [
        Transition(int(round(ev.t / h)), ev.kind, np.array([a - 1 for a in ev.agents]), ev.state)
        for _, ev in evs
    ]


def apply_transition(m: Membership, tr: Transition) -> Membership:
    """Pure membership update for one event."""
    running, linked, inc = m.running.copy(), m.linked.copy(), m.incarnation.copy()
    a = tr.agents
    if tr.kind in ("leave", "crash", "freeze"):
        running[a] = False
    elif tr.kind == "rejoin":
        running[a] = True
        linked[a] = True
        inc[a] += 1
    elif tr.kind in ("partition", "netsplit"):
        linked[a] = False
    elif tr.kind in ("heal", "netheal"):
        linked[a] = True
    return Membership(running, linked, inc)


def initial_z(sc: Scenario, bank=None) -> np.ndarray:
    """z_i(0): explicit, from initial formation positions, or uniform per (seed, agent, 0)."""
    n, p = sc.network.agents, sc.signals.dim
    ini = sc.init
    if ini.z is not None:
        return np.asarray(ini.z, float).reshape(n, p)
    if ini.positions is not None:
        bank = bank or sc.reference_bank()
        return np.asarray(ini.positions, float).reshape(n, p) - bank.value(0.0) - sc.offsets()
    return np.stack([laws.fresh_z0(sc.run.seed, i + 1, 0, p, ini.low, ini.high) for i in range(n)])


def rejoin_z(sc: Scenario, agent: int, incarnation: int) -> np.ndarray:
    """A fresh z for a rejoining agent (0-based), the same draw the agent process makes."""
    return laws.fresh_z0(sc.run.seed, agent + 1, incarnation, sc.signals.dim, sc.init.low,
                         sc.init.high)
