"""The in-process reference simulator: the oracle of every networked test.

All N agents at once with the kernels of :mod:`dat_mesh.model.kernels` (the coupling edge
by edge over the live graph: the compact form B sigma(B^T x), eq. 12c), the same arithmetic
an agent process runs as plain Python: compiled by numba for a large run, the plain
functions themselves for a small one (:func:`~dat_mesh.model.kernels.for_size`; same bits).
Deterministic for a seed.
Membership events take effect at round ``round(t / h)``: an agent that leaves, crashes or
freezes stops integrating and drops out of its neighbours' sums from that round on; a rejoin
brings it back with its preserved state or a fresh random one; a partition cuts its links but
it keeps integrating alone.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from dat_mesh.errors import DatMeshError
from dat_mesh.model import kernels, laws
from dat_mesh.spec import injection as inj
from dat_mesh.spec.membership import Membership, Transition, apply_transition, initial_z, rejoin_z, schedule
from dat_mesh.spec.scenario import Scenario

__all__ = ["Membership", "Record", "Transition", "apply_transition", "initial_z", "rejoin_z",
           "schedule", "simulate"]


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
                ix = np.ix_(sel, np.asarray(comp))
                out[ix] = self.phi[ix].mean(axis=1, keepdims=True)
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

    Each round: the law for every agent with the coupling sums and inputs of round k, then
    phi, x = z + phi and the coupling sums of round k+1 (:mod:`dat_mesh.model.kernels`,
    :func:`~dat_mesh.model.kernels.for_size`, in place; phi by
    :class:`~dat_mesh.model.signals.PhiClock`'s rotation). ``timings``, if given, receives
    ``setup_s`` and ``loop_s`` (the stepping, with the compiled kernels' first-call compile
    or load from numba's cache).
    """
    import time

    from dat_mesh.model.signals import PhiClock

    t_setup = time.perf_counter()
    n, p, h = sc.network.agents, sc.signals.dim, sc.run.dt
    K = sc.n_rounds
    kc = kernels.for_size(K * n)
    every = record_every or sc.run.record_every
    topo = sc.topology()
    params = sc.law_params()
    law, gains = params.law, params.gains  # the registry's law (laws.LAWS) and its gains
    sw, width = params.sw, float(params.width)
    phi_clock = PhiClock(sc.reference_bank(), h, kc)
    plan = inj.resolve(sc)
    trans = schedule(sc)
    st = laws.work_arrays(params, laws.initial_state(params, initial_z(sc)))
    mem = Membership(np.ones(n, bool), np.ones(n, bool), np.zeros(n, int))
    ea, eb = topo.sorted_edges(mem.live)

    R = (K + every - 1) // every if record else 0
    rec_k = np.arange(0, K, every)[:R]
    shp = (R, n, p)
    X = np.empty(shp)
    Z = np.empty(shp)
    PHI = np.empty(shp)
    U = np.empty(shp)
    D = np.empty(shp)
    EST = np.empty(shp) if law.observer is not None else None
    XH = np.empty(shp) if law.observer == "eso" else None
    LIVE = np.empty((R, n), bool)
    RUN = np.empty((R, n), bool)
    comps: list[tuple[int, list[list[int]]]] = [(0, topo.components(mem.live))]

    phi = np.empty((n, p))
    x = np.empty((n, p))
    S = np.empty((n, p))
    u = np.empty((n, p))
    est = np.empty((n, p))
    xi = np.zeros(max(1, params.s))
    rot = phi_clock.rotor()
    frame = kernels.Frame(phi, x)
    chunk = max(1, min(K, 2_000_000 // max(1, n * p)))
    d_buf = np.zeros((chunk, n, p))
    t_loop = time.perf_counter()
    ti = 0
    r = 0
    fixup = False
    # round 0's phi, x and S; each round then ends with the next round's
    phi_clock.into(0, st.z, phi, x)
    kc.couple_edges(x, ea, eb, sw, width, S)
    # the two per-round kernels bound to their argument types once (see kernels.bind)
    couple = kernels.bind(kc.couple_edges, x, ea, eb, sw, width, S, False)
    advance = kernels.bind(kc.advance_rows, law.code, gains, st,
                           kernels.RoundIO(S, d_buf[0], u, est), mem.running, h, True, xi, rot, 1,
                           False, frame)
    for k0 in range(0, K, chunk):
        k1 = min(K, k0 + chunk)
        ds = inj.dense(plan, np.arange(k0, k1) * h, n, p, out=d_buf)
        for j, k in enumerate(range(k0, k1)):
            changed = False
            while ti < len(trans) and trans[ti].k <= k:
                tr = trans[ti]
                ti += 1
                old = mem
                mem = apply_transition(mem, tr)
                fixup = _fresh_rejoin(sc, params, st, old, mem, tr) or fixup
                changed = True
            if fixup:  # fresh states: x again, with phi of this round (not kept unrecorded)
                phi_clock.last = None
                phi_clock.into(k, st.z, phi, x)
                fixup = False
            if changed:
                ea, eb = topo.sorted_edges(mem.live)
                couple(x, ea, eb, sw, width, S, True)
                comps.append((k, topo.components(mem.live)))
            rec = record and k % every == 0 and r < R
            if rec:
                X[r], Z[r], PHI[r], D[r] = x, st.z, phi, ds[j]
                if XH is not None:
                    XH[r] = st.zhat + phi
                LIVE[r] = mem.live
                RUN[r] = mem.running
            # the law at t_k, then phi and x at t_{k+1} in the same pass; then S of round k+1
            # u, est of this round and phi of the next are written only when recorded
            out = rec or (record and (k + 1) % every == 0)
            advance(law.code, gains, st, kernels.RoundIO(S, ds[j], u, est), mem.running, h, out, xi,
                    rot, k + 1, False, frame)
            couple(x, ea, eb, sw, width, S, False)  # S was cleared as it was read
            if rec:
                U[r] = u
                if EST is not None:
                    EST[r] = est
                r += 1
        if not all(np.isfinite(a).all() for a in (st.z, st.w, st.zhat, st.dh)):
            raise DatMeshError(f"state became non-finite before round {k1}: step h={h} too "
                               "large for the gains?")
        if progress is not None:
            progress(k1, K)
    if timings is not None:
        timings["setup_s"] = t_loop - t_setup
        timings["loop_s"] = time.perf_counter() - t_loop
    return Record(rec_k, rec_k * h, X, Z, PHI, U, D, EST, XH, LIVE, RUN, comps)


def _fresh_rejoin(sc: Scenario, params: laws.LawParams, st: kernels.LawArrays, old: Membership,
                  mem: Membership, tr: Transition) -> bool:
    """A rejoin "with a fresh state": the returning agents' states (z and the observers) drawn
    anew for their new incarnation, in place in st. True if any was."""
    if tr.kind != "rejoin" or tr.state != "fresh":
        return False
    back = tr.agents[~old.running[tr.agents]]
    if not back.size:
        return False
    fresh = np.stack([rejoin_z(sc, int(a), int(mem.incarnation[a])) for a in back])
    new = laws.work_arrays(params, laws.initial_state(params, fresh))
    for name in ("z", "w", "zhat", "dh"):
        getattr(st, name)[back] = getattr(new, name)
    return True
