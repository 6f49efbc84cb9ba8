"""Injection plans: which agents' control channels get which signal, and when.

The plan is resolved once from the scenario (targets, per-target parameters) and evaluated
by pure functions of time. The reference simulator sums every active injection into a dense
(T, N, p) array; the injector process evaluates the same plan for the agents it serves, so a
lock-step networked run sees exactly the simulator's values.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dat_mesh.errors import ScenarioError
from dat_mesh.model import signals as sig
from dat_mesh.spec.scenario import InjectionSpec, Scenario

FDIA_PARAMS = {
    "eq50": ("a", "b", "c"),
    "bias": ("value",),
    "step": ("value",),
    "ramp": ("value", "rise"),
    "decaying": ("value", "amp", "decay", "omega", "phase"),
}


@dataclass(frozen=True)
class ResolvedInjection:
    index: int
    kind: str
    targets: np.ndarray  # 0-based agent indices, ascending
    start: float
    stop: float
    params: dict[str, np.ndarray]  # each broadcastable to (n_targets, p); xi0 (n_targets, p, s)
    exo: sig.Exosystem | None = None

    def values(self, t: np.ndarray) -> np.ndarray:
        """Signal on each target at times t (T,): (T, n_targets, p), zero outside [start, stop)."""
        t = np.asarray(t, float)
        tau = t - self.start
        if self.kind == "harmonic":
            assert self.exo is not None
            v = self.exo.value(tau, self.params["xi0"])
        else:
            v = sig.fdia_value(self.kind, tau, self.params)
        active = (t >= self.start) & (t < self.stop)
        return np.where(active[:, None, None], v, 0.0)

    def active_at(self, t: float) -> bool:
        return self.start <= t < self.stop


def _resolve_targets(spec: InjectionSpec, n: int, seed: int, index: int) -> np.ndarray:
    tg = spec.targets
    if tg == "all":
        return np.arange(n)
    if isinstance(tg, dict):
        if set(tg) != {"random"} or not 1 <= tg["random"] <= n:
            raise ScenarioError(f"injections[{index}].targets", tg,
                                f"'all', a list of agent ids, or {{random = k}} with 1 <= k <= {n}")
        rng = np.random.default_rng([int(seed), 0x1A7, index])
        return np.sort(rng.choice(n, size=tg["random"], replace=False))
    return np.array(sorted(a - 1 for a in tg), dtype=np.int64)


def _param(spec: InjectionSpec, name: str, index: int, nt: int, p: int) -> np.ndarray:
    """A per-target parameter as an array broadcastable to (nt, p)."""
    raw = getattr(spec, name)
    if raw is None:
        return np.zeros((1, 1))
    arr = np.asarray(raw, float)
    field = f"injections[{index}].{name}"
    if arr.ndim == 0:
        return arr.reshape(1, 1)
    if arr.ndim == 1:
        if arr.shape[0] != nt:
            raise ScenarioError(field, raw, f"a scalar or one value per target ({nt} targets)")
        return arr.reshape(nt, 1)
    if arr.shape not in ((nt, p), (nt, 1)):
        raise ScenarioError(field, raw, f"a matrix of shape ({nt}, {p})")
    return arr


def resolve(sc: Scenario) -> list[ResolvedInjection]:
    n, p = sc.network.agents, sc.signals.dim
    out = []
    for i, spec in enumerate(sc.injections):
        targets = _resolve_targets(spec, n, sc.run.seed, i)
        nt = targets.shape[0]
        exo = None
        params: dict[str, np.ndarray] = {}
        if spec.kind == "harmonic":
            A = np.asarray(spec.A, float)
            C = np.asarray(spec.C, float)
            s = A.shape[0]
            if A.shape != (s, s) or C.shape != (1, s):
                raise ScenarioError(f"injections[{i}].A/C", (A.tolist(), C.tolist()),
                                    "A of shape (s, s) and C of shape (1, s)")
            xi0 = np.asarray(spec.xi0, float)
            if xi0.shape == (s,):
                xi0 = xi0.reshape(1, 1, s)  # one initial state for all: evaluate once, broadcast
            elif xi0.shape == (nt, s):
                xi0 = np.broadcast_to(xi0[:, None, :], (nt, p, s)).copy()
            else:
                raise ScenarioError(f"injections[{i}].xi0", spec.xi0,
                                    f"a vector of length {s} or one per target ({nt}, {s})")
            params["xi0"] = xi0
            exo = sig.Exosystem(A, C)
        else:
            for name in FDIA_PARAMS[spec.kind]:
                params[name] = _param(spec, name, i, nt, p)
        out.append(ResolvedInjection(i, spec.kind, targets, spec.start, spec.stop, params, exo))
    return out


def dense(plan: list[ResolvedInjection], t: np.ndarray, n: int, p: int,
          out: np.ndarray | None = None) -> np.ndarray:
    """Sum of every injection at times t: (T, N, p); the simulator's d(t) or delta(t).

    ``out``, if given, is a buffer of at least T rows that is filled and returned (its first
    T rows): the simulator reuses one instead of allocating per chunk.
    """
    t = np.asarray(t, float)
    if out is None:
        out = np.zeros((t.shape[0], n, p))
    else:
        out = out[: t.shape[0]]
        out.fill(0.0)
    for inj in plan:
        tg = inj.targets
        # a run of consecutive ids (often all agents) as a slice: fancy indexing costs ~10x
        sel = slice(int(tg[0]), int(tg[-1]) + 1) if tg.size and tg[-1] - tg[0] + 1 == tg.size else tg
        out[:, sel, :] += np.broadcast_to(inj.values(t), (t.shape[0], tg.size, p))
    return out


def for_agent(plan: list[ResolvedInjection], agent: int, t: np.ndarray, p: int) -> np.ndarray:
    """Sum of the injections on one agent (0-based) at times t: (T, p). Used by the injector."""
    t = np.asarray(t, float)
    out = np.zeros((t.shape[0], p))
    for inj in plan:
        hit = np.flatnonzero(inj.targets == agent)
        if hit.size:
            v = np.broadcast_to(inj.values(t), (t.shape[0], inj.targets.size, p))
            out = out + v[:, hit[0], :]
    return out


def injectable(sc: Scenario) -> set[int]:
    """1-based agents whose control channel may carry a value: the targets of the scenario's
    injections and ``run.injectable``. Anyone else drops every control value."""
    out = {int(a) + 1 for r in resolve(sc) for a in r.targets}
    extra = sc.run.injectable
    out |= set(range(1, sc.network.agents + 1)) if extra == "all" else set(extra)
    return out
