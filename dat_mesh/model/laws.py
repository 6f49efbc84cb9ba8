"""The control laws and observers as one pure forward-Euler step (Remark 10).

One function, :func:`step`, advances any number of agents (the simulator passes all N, an
agent process passes its own one) given each agent's coupling term

    S_i = sum_{j in N_i} sigma(x_i - x_j)         (the sum in eq. 5c, 6d, 24d)

and the additive control-channel input d_i (eq. 6b, 24b; zero when nothing is injected).
Arrays: z, S, d, phi are (n, p); the AD-DAT observer state w is (n, p, s) with one exosystem
copy per dimension (the formation case extends eq. 49 "to a two-dimensional vector").

The arithmetic itself lives in :mod:`dat_mesh.model.kernels` as loops with a fixed operation order
per element: this module runs them as plain Python (one agent, or tests), the simulator runs the
same functions compiled, and the two agree bit for bit, which is what lets a lock-step networked
run reproduce the simulator exactly.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from dat_mesh.errors import DatMeshError
from dat_mesh.model import kernels

# ----------------------------------------------------------------------------- switching

SWITCHES = kernels.SWITCH_CODES  # name -> code; the arithmetic is in kernels.couple_rows


def switch(name: str) -> int:
    try:
        return SWITCHES[name]
    except KeyError:
        raise DatMeshError(
            f"switch must be one of {sorted(SWITCHES)}, got {name!r}"
        ) from None


def coupling_from_neighbours(x_self: np.ndarray, x_nbrs: list[np.ndarray], sw: int,
                             width: float, self_id: int = 0,
                             nbr_ids: list[int] | None = None) -> np.ndarray:
    """S_i for one agent: the sum over its neighbours of sigma(x_i - x_j), (p,).

    x_self is (p,), each neighbour estimate (p,), neighbours in ascending id order; with their
    ids given (``self_id``, ``nbr_ids``) the agent's edges run through the simulator's kernel in
    the simulator's order, so the sum has the simulator's bits.
    """
    m = len(x_nbrs)
    ids = tuple(range(1, m + 1)) if nbr_ids is None else tuple(nbr_ids)
    xs = np.empty((m + 1, x_self.shape[0]))
    xs[0] = x_self
    for q, xj in enumerate(x_nbrs):
        xs[q + 1] = xj
    ea, eb = _local_edges(self_id, ids)
    S = np.empty_like(xs)
    kernels.PLAIN.couple_edges(xs, ea, eb, sw, width, S)
    return S[0]


def coupling_row(x_self: list[float], x_nbrs: list[list[float]], sw: int, width: float,
                 self_id: int, nbr_ids: list[int]) -> list[float]:
    """:func:`coupling_from_neighbours` on Python floats, the same bits: the simulator's edge
    order (the lower neighbours first, then the higher ones, each in the order given), edge
    (a, b), a < b, adding sigma(x_a - x_b) at a and subtracting it at b."""
    S = [0.0] * len(x_self)
    below = [(xj, True) for xj, j in zip(x_nbrs, nbr_ids, strict=True) if j < self_id]
    above = [(xj, False) for xj, j in zip(x_nbrs, nbr_ids, strict=True) if j >= self_id]
    for xj, lower in below + above:
        for q, (a, b) in enumerate(zip(x_self, xj, strict=True)):
            if lower:  # edge (j, i): sigma(x_j - x_i) subtracted at i
                S[q] -= kernels.sigma(b - a, sw, width)
            else:  # edge (i, j): sigma(x_i - x_j) added at i
                S[q] += kernels.sigma(a - b, sw, width)
    return S


@lru_cache(maxsize=256)
def _local_edges(self_id: int, ids: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """One agent's edges over local rows (0 = itself, q + 1 = neighbour q) in the simulator's
    (min, max) lexicographic order: the lower neighbours first, then the higher ones."""
    lo = [q + 1 for q, j in enumerate(ids) if j < self_id]
    hi = [q + 1 for q, j in enumerate(ids) if j >= self_id]
    return (np.array(lo + [0] * len(hi), np.int64), np.array([0] * len(lo) + hi, np.int64))


# ----------------------------------------------------------------------------- the laws


@dataclass(frozen=True)
class Law:
    """One law of the registry: its name, equations, the kernels' code and its observer."""

    name: str
    title: str
    equations: str
    code: int  # kernels.DAT, AD_DAT, AA_DAT
    observer: str | None  # "dobc" (eq. 8), "eso" (eq. 25) or none
    needs: str | None  # the scenario table the observer's gains come from


LAWS: dict[str, Law] = {law.name: law for law in (
    Law("dat", "DAT", "eq. 5", kernels.DAT, None, None),
    Law("ad-dat", "AD-DAT", "eq. 6 and the disturbance observer eq. 8", kernels.AD_DAT, "dobc",
        "law.observer"),
    Law("aa-dat", "AA-DAT", "eq. 24 and the extended state observer eq. 25", kernels.AA_DAT,
        "eso", "law.eso"),
)}


def lookup(name: str) -> Law:
    """The registered law called ``name``; an unknown name lists the valid ones."""
    try:
        return LAWS[name]
    except KeyError:
        raise DatMeshError(f"law must be one of {list(LAWS)}, got {name!r}") from None


# ----------------------------------------------------------------------------- parameters


@dataclass(frozen=True)
class LawParams:
    """Gains of one law. ``A, C, K`` for AD-DAT (eq. 7, 8); ``beta1, beta2`` for AA-DAT (eq. 25)."""

    kind: str
    alpha: float
    gamma: float
    switch: str = "sign"
    width: float = 0.0
    A: np.ndarray | None = None  # (s, s)
    C: np.ndarray | None = None  # (1, s)
    K: np.ndarray | None = None  # (s,)
    beta1: float = 0.0
    beta2: float = 0.0
    law: Law = field(init=False, repr=False, compare=False)
    sw: int = field(init=False, repr=False, compare=False)  # kernels.SWITCH_CODES
    AKC: np.ndarray | None = field(init=False, repr=False, compare=False)
    gains: kernels.Gains = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "law", lookup(self.kind))
        object.__setattr__(self, "sw", switch(self.switch))
        akc = None
        if self.A is not None and self.C is not None and self.K is not None:
            akc = self.A - np.outer(self.K, self.C[0])
        object.__setattr__(self, "AKC", akc)
        object.__setattr__(self, "gains", self._gains())

    def _gains(self) -> kernels.Gains:
        if self.law.observer == "dobc":  # K, C, A - KC matter to the disturbance observer alone
            assert self.K is not None and self.C is not None and self.AKC is not None
            K = np.ascontiguousarray(self.K, np.float64)
            C = np.ascontiguousarray(self.C[0], np.float64)
            AKC = np.ascontiguousarray(self.AKC, np.float64)
        else:
            K, C, AKC = np.zeros(0), np.zeros(0), np.zeros((0, 0))
        return kernels.Gains(float(self.alpha), float(self.gamma), K, C, AKC, float(self.beta1),
                             float(self.beta2))

    @property
    def s(self) -> int:
        return 0 if self.A is None else int(self.A.shape[0])


@dataclass(frozen=True)
class LawState:
    """Per-agent state: z (n, p); AD-DAT w (n, p, s); AA-DAT zhat, deltahat (n, p)."""

    z: np.ndarray
    w: np.ndarray | None = None
    zhat: np.ndarray | None = None
    deltahat: np.ndarray | None = None

    def map(self, f: Callable[[np.ndarray], np.ndarray]) -> LawState:
        """``f`` applied to each array that is present."""
        return LawState(f(self.z), *(None if a is None else f(a) for a in (self.w, self.zhat, self.deltahat)))

    def take(self, idx: np.ndarray) -> LawState:
        return self.map(lambda a: a[idx])

    def arrays(self) -> tuple[np.ndarray | None, ...]:
        return (self.z, self.w, self.zhat, self.deltahat)

    def put(self, idx: np.ndarray, other: LawState) -> LawState:
        """A copy with rows ``idx`` replaced by ``other`` (membership: rejoin, frozen agents)."""
        def put1(mine: np.ndarray, theirs: np.ndarray | None) -> np.ndarray:
            m = mine.copy()
            m[idx] = theirs
            return m

        return LawState(put1(self.z, other.z),
                        *(None if mine is None else put1(mine, theirs)
                          for mine, theirs in zip(self.arrays()[1:], other.arrays()[1:], strict=True)))

    def is_finite(self) -> bool:
        return all(a is None or bool(np.isfinite(a).all()) for a in self.arrays())


def initial_state(params: LawParams, z0: np.ndarray) -> LawState:
    """Observers start at rest: w = 0 (so xi-hat(0) = K z(0)), z-hat = 0, delta-hat = 0."""
    n, p = z0.shape
    if params.law.observer == "dobc":
        return LawState(z=z0.copy(), w=np.zeros((n, p, params.s)))
    if params.law.observer == "eso":
        return LawState(z=z0.copy(), zhat=np.zeros((n, p)), deltahat=np.zeros((n, p)))
    return LawState(z=z0.copy())


def fresh_z0(seed: int, agent: int, incarnation: int, dim: int, low: float, high: float) -> np.ndarray:
    """Random internal state of one agent, a pure function of (seed, agent, incarnation).

    The simulator and an agent process draw the same numbers, so a rejoin "with a fresh random
    internal state" stays reproducible across processes. Shape (p,).
    """
    rng = np.random.default_rng([int(seed), int(agent), int(incarnation)])
    return rng.uniform(low, high, size=dim)


# ----------------------------------------------------------------------------- the step


@dataclass(frozen=True)
class StepOut:
    """What one step produced at time t_k: u (n, p) and the observer's estimate (n, p)."""

    u: np.ndarray
    est: np.ndarray | None  # d-hat (AD-DAT) or delta-hat (AA-DAT); None for DAT


def work_arrays(params: LawParams, state: LawState) -> kernels.LawArrays:
    """The arrays the kernels update in place (the state's own), with empty or zero stand-ins
    for the observers the law does not have."""
    n, p = state.z.shape
    return kernels.LawArrays(
        state.z,
        state.w if state.w is not None else np.zeros((n, p, 0)),
        state.zhat if state.zhat is not None else np.zeros((n, p)),
        state.deltahat if state.deltahat is not None else np.zeros((n, p)),
    )


def step(
    params: LawParams, state: LawState, S: np.ndarray, d: np.ndarray, h: float
) -> tuple[LawState, StepOut]:
    """One forward-Euler step of size h of DAT (eq. 5), AD-DAT (eq. 6, 8) or AA-DAT (eq. 24, 25).

    S is the coupling sum (n, p), d the control-channel input (n, p). Returns the state at
    t_{k+1} and the control u_k applied at t_k (before d is added). The arithmetic is
    :func:`dat_mesh.model.kernels.step_rows` (the law of ``params.kind`` from :data:`LAWS`), run as
    plain Python; the simulator runs it compiled.
    """
    new = state.map(np.copy)
    n, p = new.z.shape
    u = np.empty((n, p))
    est = np.empty((n, p))
    io = kernels.RoundIO(np.ascontiguousarray(S, float), np.ascontiguousarray(d, float), u, est)
    kernels.PLAIN.step_rows(params.law.code, params.gains, work_arrays(params, new), io,
                            _all_running(n), h, True, _scratch(params.s))
    return new, StepOut(u, None if params.law.observer is None else est)


@lru_cache(maxsize=64)
def _all_running(n: int) -> np.ndarray:
    return np.ones(n, np.bool_)  # read only


def _scratch(s: int) -> np.ndarray:
    return np.zeros(max(1, s))  # xi-hat of one element: written, so one per call


def step_row(params: LawParams, state: LawState, S: list[float], d: list[float],
             h: float) -> tuple[LawState, list[float], list[float] | None, bool]:
    """:func:`step` for one agent (n = 1) on Python floats: the same element functions
    (:func:`dat_mesh.model.kernels.law_element`) in the same order, so the same bits, without
    numpy's per-element cost (what a real-time agent pays every tick). S and d are (p,)
    lists; returns the state at t_{k+1}, u_k, the observer's estimate (None for DAT) and
    whether every value of the new state is finite. An exosystem of size s != 2 takes
    :func:`step` (the array path)."""
    law, g = params.law.code, params.gains
    if law == kernels.AD_DAT and g.K.shape[0] != 2:
        new, out = step(params, state, np.array([S]), np.array([d]), h)
        return (new, out.u[0].tolist(), None if out.est is None else out.est[0].tolist(),
                new.is_finite())
    o = kernels.Dobc2(*(float(v) for v in kernels.dobc2(g)))  # floats, the same values
    alpha, gamma, beta1, beta2 = g.alpha, g.gamma, g.beta1, g.beta2
    z = state.z[0].tolist()
    p = len(z)
    w = state.w[0].tolist() if law == kernels.AD_DAT and state.w is not None else None
    zh = state.zhat[0].tolist() if state.zhat is not None else [0.0] * p
    dh = state.deltahat[0].tolist() if state.deltahat is not None else [0.0] * p
    u = [0.0] * p
    est = [0.0] * p
    for q in range(p):
        w0, w1 = (w[q][0], w[q][1]) if w is not None else (0.0, 0.0)
        u[q], est[q], z[q], w0, w1, zh[q], dh[q] = kernels.law_element(
            law, o, alpha, gamma, beta1, beta2, h, True, z[q], S[q], d[q], w0, w1, zh[q], dh[q])
        if w is not None:
            w[q] = [w0, w1]
    finite = all(math.isfinite(v) for v in z)
    if w is not None:
        finite = finite and all(math.isfinite(a) and math.isfinite(b) for a, b in w)
    if state.zhat is not None:
        finite = finite and all(math.isfinite(v) for v in zh + dh)
    new = LawState(np.array([z]), None if w is None else np.array([w]),
                   None if state.zhat is None else np.array([zh]),
                   None if state.deltahat is None else np.array([dh]))
    return new, u, None if params.law.observer is None else est, finite

