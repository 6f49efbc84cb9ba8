"""The in-process reference simulator: the oracle of every networked test.

Vectorised over N agents with the sparse incidence matrix: S = B sigma(B^T x) over the live
edges, then one call of :func:`dat_mesh.laws.step` for all agents. Deterministic for a seed.
Membership events take effect at round ``round(t / h)``: an agent that leaves, crashes or
freezes stops integrating and drops out of its neighbours' sums from that round on; a rejoin
brings it back with its preserved state or a fresh random one; a partition cuts its links but
it keeps integrating alone.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from dat_mesh import injection as inj
from dat_mesh import laws
from dat_mesh.errors import DatMeshError
from dat_mesh.graph import Topology
from dat_mesh.scenario import Scenario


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
    """Events sorted by round; ties keep file order."""
    h = sc.run.dt
    evs = sorted(enumerate(sc.events), key=lambda e: (int(round(e[1].t / h)), e[0]))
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
    elif tr.kind == "partition":
        linked[a] = False
    elif tr.kind == "heal":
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


DENSE_MAX = 64  # below this many agents a dense B is faster than a sparse one


class Coupler:
    """S = B sigma(B^T x) over the live edges, (N, p) (the compact form eq. 12c).

    B and B^T are built once per membership change. Row i of the CSR product sums agent i's
    live neighbours in ascending id order, the order an agent process uses.
    """

    def __init__(self, topo: Topology, live: np.ndarray, params: laws.LawParams):
        import scipy.sparse as sp  # lazily: agent processes import this module, not scipy

        sub = topo.induced(live)
        e = sub.n_edges
        rows = np.concatenate([sub.edges[:, 0], sub.edges[:, 1]])
        cols = np.concatenate([np.arange(e), np.arange(e)])
        vals = np.concatenate([np.ones(e), -np.ones(e)])
        B = sp.csr_matrix((vals, (rows, cols)), shape=(topo.n, e))
        if topo.n <= DENSE_MAX:
            self.B = B.toarray()
            self.BT = np.ascontiguousarray(self.B.T)
        else:
            self.B, self.BT = B, B.T.tocsr()
        self.sigma = params.sigma
        self.width = params.width

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return self.B @ self.sigma(self.BT @ x, self.width)


@dataclass
class Record:
    """Recorded rounds: arrays of shape (R,) for t and round, (R, N, p) for states."""

    rounds: np.ndarray
    t: np.ndarray
    x: np.ndarray
    z: np.ndarray
    phi: np.ndarray
    u: np.ndarray
    d: np.ndarray
    est: np.ndarray | None  # d-hat or delta-hat
    xhat: np.ndarray | None  # AA-DAT
    live: np.ndarray  # (R, N) bool
    running: np.ndarray
    components: list[tuple[int, list[list[int]]]] = field(default_factory=list)  # (round, comps)

    def target(self) -> np.ndarray:
        """Per agent, the centroid of the live phi of its live component: (R, N, p)."""
        out = np.full_like(self.phi, np.nan)
        bounds = [c[0] for c in self.components] + [int(self.rounds[-1]) + 1]
        for (k0, comps), k1 in zip(self.components, bounds[1:], strict=True):
            sel = (self.rounds >= k0) & (self.rounds < k1)
            if not sel.any():
                continue
            for comp in comps:
                out[np.ix_(sel, comp)] = self.phi[np.ix_(sel, comp)].mean(axis=1, keepdims=True)
        return out

    def error(self) -> np.ndarray:
        """|x_i - target_i| (inf-norm over dimensions) for live agents, NaN otherwise: (R, N)."""
        e = np.abs(self.x - self.target()).max(axis=-1)
        return np.where(self.live, e, np.nan)


ProgressFn = Callable[[int, int], None]


def simulate(
    sc: Scenario, *, record_every: int | None = None, progress: ProgressFn | None = None,
    record: bool = True, timings: dict | None = None,
) -> Record:
    """Run the scenario in-process. ``progress(k, n_rounds)`` is called now and then.

    ``timings``, if given, receives ``setup_s`` and ``loop_s`` (the stepping alone).
    """
    import time

    t_setup = time.perf_counter()
    n, p, h = sc.network.agents, sc.signals.dim, sc.run.dt
    K = sc.n_rounds
    every = record_every or sc.run.record_every
    topo = sc.topology()
    params = sc.law_params()
    bank = sc.reference_bank()
    plan = inj.resolve(sc)
    trans = schedule(sc)
    state = laws.initial_state(params, initial_z(sc, bank))
    mem = Membership(np.ones(n, bool), np.ones(n, bool), np.zeros(n, int))
    couple = Coupler(topo, mem.live, params)

    R = (K + every - 1) // every if record else 0
    rec_k = np.arange(0, K, every)[:R]
    shp = (R, n, p)
    X = np.empty(shp)
    Z = np.empty(shp)
    PHI = np.empty(shp)
    U = np.empty(shp)
    D = np.empty(shp)
    EST = np.empty(shp) if params.kind != "dat" else None
    XH = np.empty(shp) if params.kind == "aa-dat" else None
    LIVE = np.empty((R, n), bool)
    RUN = np.empty((R, n), bool)
    comps: list[tuple[int, list[list[int]]]] = [(0, topo.components(mem.live))]

    chunk = max(1, min(K, 2_000_000 // max(1, n * p)))
    t_loop = time.perf_counter()
    ti = 0
    r = 0
    frozen_state = state
    for k0 in range(0, K, chunk):
        k1 = min(K, k0 + chunk)
        ks = np.arange(k0, k1)
        tt = ks * h
        phis = bank.value(tt)
        ds = inj.dense(plan, tt, n, p)
        for j, k in enumerate(range(k0, k1)):
            changed = False
            while ti < len(trans) and trans[ti].k <= k:
                tr = trans[ti]
                ti += 1
                old = mem
                mem = apply_transition(mem, tr)
                if tr.kind == "rejoin":
                    back = tr.agents[~old.running[tr.agents]]
                    if tr.state == "fresh" and back.size:
                        fresh = np.stack([rejoin_z(sc, int(a), int(mem.incarnation[a]))
                                          for a in back])
                        state = state.put(back, laws.initial_state(params, fresh))
                changed = True
            if changed:
                couple = Coupler(topo, mem.live, params)
                comps.append((k, topo.components(mem.live)))
            x = state.z + phis[j]
            S = couple(x)
            frozen_state = state
            state, out = laws.step(params, state, S, ds[j], h)
            stopped = ~mem.running
            if stopped.any():
                idx = np.flatnonzero(stopped)
                state = state.put(idx, frozen_state.take(idx))
            if record and k % every == 0 and r < R:
                X[r], Z[r], PHI[r], U[r], D[r] = x, frozen_state.z, phis[j], out.u, ds[j]
                if EST is not None:
                    EST[r] = out.est
                if XH is not None:
                    XH[r] = frozen_state.zhat + phis[j]
                LIVE[r] = mem.live
                RUN[r] = mem.running
                r += 1
        if not state.is_finite():
            raise DatMeshError(f"state became non-finite before round {k1}: step h={h} too "
                               "large for the gains?")
        if progress is not None:
            progress(k1, K)
    if timings is not None:
        timings["setup_s"] = t_loop - t_setup
        timings["loop_s"] = time.perf_counter() - t_loop
    return Record(rec_k, rec_k * h, X, Z, PHI, U, D, EST, XH, LIVE, RUN, comps)
