"""The control laws and observers as one pure forward-Euler step (Remark 10).

One function, :func:`step`, advances any number of agents (the simulator passes all N, an
agent process passes its own one) given each agent's coupling term

    S_i = sum_{j in N_i} sigma(x_i - x_j)         (the sum in eq. 5c, 6d, 24d)

and the additive control-channel input d_i (eq. 6b, 24b; zero when nothing is injected).
Arrays: z, S, d, phi are (n, p); the AD-DAT observer state w is (n, p, s) with one exosystem
copy per dimension (the formation case extends eq. 49 "to a two-dimensional vector").

Products with the small observer matrices are written as explicit sums over s so that the
same element sees the same floating-point operations whatever n is: this is what lets a
lock-step networked run reproduce the simulator to round-off.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from dat_mesh.errors import DatMeshError

# ----------------------------------------------------------------------------- switching


def _sign(v: np.ndarray, width: float) -> np.ndarray:
    return np.sign(v)


def _tanh(v: np.ndarray, width: float) -> np.ndarray:
    return np.tanh(v / width)


def _sat(v: np.ndarray, width: float) -> np.ndarray:
    return np.clip(v / width, -1.0, 1.0)


SWITCHES: dict[str, Callable[[np.ndarray, float], np.ndarray]] = {
    "sign": _sign,  # eq. 5c as written
    "tanh": _tanh,  # Remark 11: a smooth sigmoid of width `width`
    "sat": _sat,  # boundary-layer saturation of width `width`
}


def switch(name: str) -> Callable[[np.ndarray, float], np.ndarray]:
    try:
        return SWITCHES[name]
    except KeyError:
        raise DatMeshError(
            f"switch must be one of {sorted(SWITCHES)}, got {name!r}"
        ) from None


def coupling_from_neighbours(
    x_self: np.ndarray, x_nbrs: list[np.ndarray], sigma: Callable, width: float
) -> np.ndarray:
    """S_i for one agent: sum over neighbours (in the given, ascending-id order) of sigma.

    x_self is (p,), each neighbour estimate (p,). Accumulates from 0.0 left to right, the same
    order the simulator's CSR product uses for ascending neighbour ids.
    """
    acc = np.zeros_like(x_self)
    for xj in x_nbrs:
        acc = acc + sigma(x_self - xj, width)
    return acc


# ----------------------------------------------------------------------------- parameters

LAWS = ("dat", "ad-dat", "aa-dat")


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
    sigma: Callable = field(init=False, repr=False, compare=False)
    AKC: np.ndarray | None = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.kind not in LAWS:
            raise DatMeshError(f"law must be one of {list(LAWS)}, got {self.kind!r}")
        object.__setattr__(self, "sigma", switch(self.switch))
        akc = None
        if self.A is not None and self.C is not None and self.K is not None:
            akc = self.A - np.outer(self.K, self.C[0])
        object.__setattr__(self, "AKC", akc)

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

    def take(self, idx: np.ndarray) -> LawState:
        return LawState(*(None if a is None else a[idx] for a in self.arrays()))

    def arrays(self) -> tuple[np.ndarray | None, ...]:
        return (self.z, self.w, self.zhat, self.deltahat)

    def put(self, idx: np.ndarray, other: LawState) -> LawState:
        """A copy with rows ``idx`` replaced by ``other`` (membership: rejoin, frozen agents)."""
        out = []
        for mine, theirs in zip(self.arrays(), other.arrays(), strict=True):
            if mine is None:
                out.append(None)
                continue
            m = mine.copy()
            m[idx] = theirs
            out.append(m)
        return LawState(*out)

    def is_finite(self) -> bool:
        return all(a is None or bool(np.isfinite(a).all()) for a in self.arrays())


def initial_state(params: LawParams, z0: np.ndarray) -> LawState:
    """Observers start at rest: w = 0 (so xi-hat(0) = K z(0)), z-hat = 0, delta-hat = 0."""
    n, p = z0.shape
    if params.kind == "ad-dat":
        return LawState(z=z0.copy(), w=np.zeros((n, p, params.s)))
    if params.kind == "aa-dat":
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


def _mv(M: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(M v) over the last axis of v, as explicit sums in a fixed order (see module doc)."""
    r, s = M.shape
    out = np.empty(v.shape[:-1] + (r,))
    for a in range(r):
        acc = M[a, 0] * v[..., 0]
        for b in range(1, s):
            acc = acc + M[a, b] * v[..., b]
        out[..., a] = acc
    return out


def observer_estimate(params: LawParams, state: LawState) -> np.ndarray | None:
    """d-hat = C (K z + w) (eq. 8b, 8c) or delta-hat (eq. 25c's state), (n, p)."""
    if params.kind == "ad-dat":
        assert params.K is not None and params.C is not None and state.w is not None
        xi_hat = params.K * state.z[..., None] + state.w
        return _mv(params.C, xi_hat)[..., 0]
    if params.kind == "aa-dat":
        return state.deltahat
    return None


def step(
    params: LawParams, state: LawState, S: np.ndarray, d: np.ndarray, h: float
) -> tuple[LawState, StepOut]:
    """One forward-Euler step of size h of DAT (eq. 5), AD-DAT (eq. 6, 8) or AA-DAT (eq. 24, 25).

    S is the coupling sum (n, p), d the control-channel input (n, p). Returns the state at
    t_{k+1} and the control u_k applied at t_k (before d is added).
    """
    z = state.z
    g = params.gamma
    est = observer_estimate(params, state)
    u = -params.alpha * S if est is None else -params.alpha * S - est
    z_next = z + h * (-g * z + u + d)
    if params.kind == "ad-dat":
        K, AKC = params.K, params.AKC
        assert K is not None and AKC is not None and state.w is not None
        xi_hat = K * z[..., None] + state.w
        # eq. 8a: w' = (A - K C)(K z + w) - K(-gamma z + u)
        w_dot = _mv(AKC, xi_hat) - K * (-g * z + u)[..., None]
        return replace(state, z=z_next, w=state.w + h * w_dot), StepOut(u, est)
    if params.kind == "aa-dat":
        assert state.zhat is not None and state.deltahat is not None
        innov = state.zhat - z  # = x-hat - x (eq. 25b, 24c: phi cancels)
        zhat_dot = -g * state.zhat + u + state.deltahat - params.beta1 * innov  # eq. 25a
        dh_dot = -params.beta2 * innov  # eq. 25c
        new = LawState(z_next, None, state.zhat + h * zhat_dot, state.deltahat + h * dh_dot)
        return new, StepOut(u, est)
    return replace(state, z=z_next), StepOut(u, est)
