"""Gains and sufficient conditions of Theorems 1 and 2: the alpha bound and the LMIs (11) and (26).

Paper: "Robust Distributed Average Tracking With Disturbance Observer Control".

* Assumption 2 / eq. (9) / Remark 3: ``signal_bounds`` measures varphi and rho on sampled signals.
* eq. (11) / (20) / (35): ``alpha_lower_bound`` = (rho + gamma varphi) / lambda_2, with the
  conservative lambda_2 >= 4 / (N (N - 1)) of Remark 11 in ``conservative_lambda2``.
* Theorem 1, LMI (11) / (23) for the AD-DAT disturbance observer (8):
  ``check_lmi11`` (the condition exactly as stated, V2 = e'e/2), ``synthesize_lmi11`` (unweighted
  or weighted V2 = e'Pe/2) and ``check_lmi11_weighted`` (weighted, for a given K).
* Theorem 2, LMI (26) / (42) with eq. (27) for the AA-DAT extended state observer (25):
  ``check_lmi26`` (given beta1, beta2) and ``synthesize_lmi26`` (search over beta1, beta2).

Every function is pure: no I/O, no global state (solver options are passed per ``solve()``
call). Every certificate a solver returns is verified numerically (eigenvalues of the full
N-agent matrix) before it is called feasible.

Units: time in seconds; gamma, beta1 and alpha * lambda_2 are rates (1/s), beta2 is 1/s^2; the
reported ``margin`` is the largest eigenvalue of the Psi in question, a rate in 1/s
(V' <= y' Psi y <= margin |y|^2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import cvxpy as cp
import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from dat_mesh.errors import DatMeshError, GraphError, InfeasibleError

if TYPE_CHECKING:
    from dat_mesh.model.signals import ReferenceBank

FloatArray = NDArray[np.float64]

#: A certificate counts as strict (Psi < 0, P > 0) only if its eigenvalues clear this margin.
VERIFY_TOL: float = 1e-9
#: Normalisation box for P in LMI (26): P_MIN_26 I <= P <= P_MAX_26 I.
P_MIN_26: float = 1e-3
P_MAX_26: float = 1e3

_OK_STATUSES = (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)


# --------------------------------------------------------------------------------------------
# Result type
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LmiResult:
    """Outcome of one LMI check or synthesis.

    feasible: the certificate was verified numerically (largest eigenvalue of Psi below
        ``-VERIFY_TOL`` and, where there is a P, smallest eigenvalue of P above ``VERIFY_TOL``).
    status: the cvxpy solver status (``optimal``, ``optimal_inaccurate``, ``infeasible``, ...),
        or ``"analytic"`` when no solver was involved.
    margin: largest eigenvalue of the Psi in question at the certificate (1/s); ``nan`` if
        there is no certificate.
    certificate: matrices as nested lists (vectors as flat lists), JSON-serialisable,
        e.g. ``{"K": [...], "P": [[...]]}``.
    reason: a human-readable account of why the result is what it is.
    """

    feasible: bool
    status: str
    margin: float
    certificate: dict[str, list[Any]] = field(default_factory=dict)
    reason: str = ""

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict; a ``nan`` margin becomes ``None`` (strict JSON has no NaN)."""
        return {
            "feasible": bool(self.feasible),
            "status": str(self.status),
            "margin": None if math.isnan(self.margin) else float(self.margin),
            "certificate": {k: _plain(v) for k, v in self.certificate.items()},
            "reason": str(self.reason),
        }


def _plain(value: Any) -> Any:
    """Nested lists of Python floats (no numpy scalars), for JSON."""
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return float(value)


def _vec(x: ArrayLike) -> list[float]:
    return [float(v) for v in np.asarray(x, dtype=float).ravel()]


def _mat(x: ArrayLike) -> list[list[float]]:
    return [[float(v) for v in row] for row in np.asarray(x, dtype=float)]


# --------------------------------------------------------------------------------------------
# Input normalisation at the boundary
# --------------------------------------------------------------------------------------------


def _as_positive(value: float, name: str) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError) as e:
        raise DatMeshError(f"{name} = {value!r}: expected a positive finite number") from e
    if not math.isfinite(out) or out <= 0.0:
        raise DatMeshError(f"{name} = {value!r}: expected a positive finite number")
    return out


def _as_nonnegative(value: float, name: str) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError) as e:
        raise DatMeshError(f"{name} = {value!r}: expected a non-negative finite number") from e
    if not math.isfinite(out) or out < 0.0:
        raise DatMeshError(f"{name} = {value!r}: expected a non-negative finite number")
    return out


def _as_count(n: int, name: str = "n", minimum: int = 1) -> int:
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or int(n) < minimum:
        raise DatMeshError(f"{name} = {n!r}: expected an integer >= {minimum}")
    return int(n)


def _as_matrix(x: ArrayLike, name: str) -> FloatArray:
    try:
        arr = np.array(x, dtype=float)
    except (TypeError, ValueError) as e:
        raise DatMeshError(f"{name} = {x!r}: expected a real matrix") from e
    if not np.all(np.isfinite(arr)):
        raise DatMeshError(f"{name} has non-finite entries: {arr.tolist()}")
    return arr


def _margin_target(margin_target: float | None, gamma: float) -> float:
    """The strictness mu of Psi <= -mu I; default gamma / 2. Must lie in (0, gamma)."""
    mu = gamma / 2.0 if margin_target is None else _as_positive(margin_target, "margin_target")
    if mu >= gamma:
        raise DatMeshError(
            f"margin_target = {mu!r}: expected 0 < margin_target < gamma = {gamma!r} "
            "(the -gamma I_N block bounds the largest eigenvalue of Psi below by -gamma)"
        )
    return mu


def observability_matrix(A: FloatArray, C: FloatArray) -> FloatArray:
    """[C; C A; ...; C A^(s-1)], shape (s * m, s), for A of shape (s, s) and C of shape (m, s)."""
    s = A.shape[0]
    blocks = [C]
    for _ in range(s - 1):
        blocks.append(blocks[-1] @ A)
    return np.vstack(blocks)


def normalise_observer_model(
    A: ArrayLike, C: ArrayLike, K: ArrayLike | None = None
) -> tuple[FloatArray, FloatArray, FloatArray | None]:
    """Canonical float arrays for the exosystem (7) and observer gain (8), or a DatMeshError.

    A: (s, s), the exosystem matrix A_i (1/s). C: (1, s), the disturbance output row C_i
    (a 1-D C is rejected as ambiguous). K: (s,) or (s, 1), returned as a column (s, 1).
    The pair (A, C) must be observable (Assumption 1): the observability matrix has rank s.
    """
    A_ = _as_matrix(A, "A")
    if A_.ndim != 2 or A_.shape[0] != A_.shape[1] or A_.shape[0] == 0:
        raise DatMeshError(f"A has shape {A_.shape}, expected a non-empty square matrix (s, s)")
    s = A_.shape[0]
    C_ = _as_matrix(C, "C")
    if C_.shape != (1, s):
        raise DatMeshError(f"C has shape {C_.shape}, expected (1, {s}) for A of shape {A_.shape}")
    rank = int(np.linalg.matrix_rank(observability_matrix(A_, C_)))
    if rank < s:
        raise DatMeshError(
            f"(A, C) is not observable (Assumption 1): the observability matrix "
            f"[C; CA; ...; CA^{s - 1}] has rank {rank} < s = {s}; A = {A_.tolist()}, "
            f"C = {C_.tolist()}"
        )
    if K is None:
        return A_, C_, None
    K_ = _as_matrix(K, "K")
    if K_.shape not in ((s,), (s, 1)):
        raise DatMeshError(
            f"K has shape {K_.shape}, expected ({s}, 1) or ({s},) for A of shape {A_.shape}"
        )
    return A_, C_, K_.reshape(s, 1)


def _as_edges(edges: ArrayLike, n: int) -> NDArray[np.int64]:
    arr = np.asarray(edges)
    if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] == 0:
        raise GraphError(f"edges has shape {arr.shape}, expected (E, 2) with E >= 1")
    if not np.issubdtype(arr.dtype, np.integer):
        raise GraphError(f"edges has dtype {arr.dtype}, expected integer agent indices")
    for u, v in arr.tolist():
        if not (0 <= u < n and 0 <= v < n):
            raise GraphError(
                f"edge ({u}, {v}) names agent {max(u, v) if max(u, v) >= n else min(u, v)}, "
                f"but the signals have {n} agents (0-based indices 0..{n - 1})"
            )
        if u == v:
            raise GraphError(f"edge ({u}, {v}) is a self-loop")
    return arr.astype(np.int64)


def _sym(M: ArrayLike) -> FloatArray:
    M_ = np.asarray(M, dtype=float)
    return (M_ + M_.T) / 2.0


def _max_eig(M: ArrayLike) -> float:
    return float(np.linalg.eigvalsh(_sym(M))[-1])


def _min_eig(M: ArrayLike) -> float:
    return float(np.linalg.eigvalsh(_sym(M))[0])


# --------------------------------------------------------------------------------------------
# Assumption 2, Remark 11, eq. (11)/(20)/(35)
# --------------------------------------------------------------------------------------------


def conservative_lambda2(n: int) -> float:
    """Remark 11: the conservative lower bound lambda_2 >= 4 / (N (N - 1)) for a connected graph.

    n: number of agents N >= 2. Returns a dimensionless lower bound on the algebraic
    connectivity of the Laplacian.
    """
    n_ = _as_count(n, "n", minimum=2)
    return 4.0 / (n_ * (n_ - 1))


def signal_bounds(phi: ArrayLike, dphi: ArrayLike, edges: ArrayLike) -> tuple[float, float]:
    """(varphi, rho) of Assumption 2 / eq. (9) / Remark 3, measured on sampled signals.

    phi, dphi: samples of phi_i(t) and its time derivative, shape (T, N, p) (a (T, N) array is
    read as p = 1); units of the signal and signal/s. edges: (E, 2) 0-based agent indices.
    varphi = max over t, edges (i, j), dimensions of |phi_i - phi_j|, i.e. sup ||B' phi||_inf;
    rho likewise for dphi. A sampled maximum is a lower estimate of the supremum.
    """
    ph = _as_matrix(phi, "phi")
    dph = _as_matrix(dphi, "dphi")
    if ph.ndim == 2:
        ph = ph[:, :, None]
    if dph.ndim == 2:
        dph = dph[:, :, None]
    if ph.ndim != 3 or ph.shape[0] == 0:
        raise DatMeshError(f"phi has shape {ph.shape}, expected (T, N, p) with T >= 1")
    if dph.shape != ph.shape:
        raise DatMeshError(f"dphi has shape {dph.shape}, expected {ph.shape} like phi")
    e = _as_edges(edges, ph.shape[1])
    varphi = float(np.max(np.abs(ph[:, e[:, 0], :] - ph[:, e[:, 1], :])))
    rho = float(np.max(np.abs(dph[:, e[:, 0], :] - dph[:, e[:, 1], :])))
    return varphi, rho


def difference_period(bank: ReferenceBank, edges: ArrayLike, *, max_denominator: int = 1000,
                      rtol: float = 1e-9) -> float | None:
    """The common period (s) of phi_i - phi_j over the edges (0-based), 0.0 when those
    differences are constant, None when they are not periodic: a polynomial term of degree >= 1
    that does not cancel along an edge, or frequencies that are not rational multiples of one
    another (to ``rtol``, denominators up to ``max_denominator``)."""
    import fractions

    e = _as_edges(edges, bank.n)
    if bank.poly.shape[-1] > 1:
        slope = bank.poly[..., 1:]
        if np.any(np.abs(slope[e[:, 0]] - slope[e[:, 1]]) > 0):
            return None
    on_edges = np.zeros(bank.n, bool)
    on_edges[e.ravel()] = True
    w = np.abs(bank.omega[on_edges])[np.abs(bank.amp[on_edges]) > 0]
    w = np.unique(w[w > 0])
    if w.size == 0:
        return 0.0
    w0 = float(w[0])
    fracs = []
    for wi in w:
        q = fractions.Fraction(float(wi) / w0).limit_denominator(max_denominator)
        if abs(float(q) - wi / w0) > rtol * wi / w0:
            return None
        fracs.append(q)
    den = math.lcm(*(q.denominator for q in fracs))
    num = math.gcd(*(q.numerator * den // q.denominator for q in fracs))
    return 2 * math.pi / (w0 * num / den)


def alpha_lower_bound(lambda2: float, varphi: float, rho: float, gamma: float) -> float:
    """Sufficient control gain of eq. (11) / (20) / (35): alpha >= (rho + gamma varphi) / lambda2.

    lambda2: algebraic connectivity (> 0); varphi, rho: the bounds of eq. (9) (>= 0);
    gamma: design parameter (1/s, > 0). Returns alpha in signal units per second.
    """
    l2 = _as_positive(lambda2, "lambda2")
    vp = _as_nonnegative(varphi, "varphi")
    r = _as_nonnegative(rho, "rho")
    g = _as_positive(gamma, "gamma")
    return (r + g * vp) / l2


# --------------------------------------------------------------------------------------------
# Solver plumbing
# --------------------------------------------------------------------------------------------


def _solver() -> tuple[str, dict[str, Any]]:
    """CLARABEL with per-call options; SCS only if CLARABEL is not installed."""
    installed = cp.installed_solvers()
    if cp.CLARABEL in installed:
        # 1e-7 instead of Clarabel's 1e-8: the margin optimum of LMI (26) is a repeated
        # eigenvalue on which the default stalls at "AlmostSolved"; certificates are verified
        # by eigenvalues here anyway.
        return cp.CLARABEL, {
            "max_iter": 500,
            "tol_gap_abs": 1e-7,
            "tol_gap_rel": 1e-7,
            "tol_feas": 1e-7,
        }
    if cp.SCS in installed:
        return cp.SCS, {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iters": 200_000}
    raise DatMeshError(
        f"no SDP solver: expected CLARABEL (or SCS) among cvxpy's installed solvers {installed}"
    )


def _solve(problem: cp.Problem, what: str) -> str:
    """Solve with an explicitly named solver; SolverError becomes InfeasibleError (chained)."""
    name, options = _solver()
    try:
        problem.solve(solver=name, verbose=False, **options)
    except cp.error.SolverError as e:
        raise InfeasibleError(what, f"solver_error ({name}): {e}") from e
    return str(problem.status)


# --------------------------------------------------------------------------------------------
# Theorem 1, LMI (11)
# --------------------------------------------------------------------------------------------


def psi_lmi11(A: ArrayLike, C: ArrayLike, K: ArrayLike, gamma: float, n: int) -> FloatArray:
    """Psi of eq. (11) / (23), shape (N + N s, N + N s), with K_i = K for all agents (Remark 5).

    Psi = [[Lambda, Theta_1], [Theta_1', Omega_1]], Lambda = -gamma I_N, Theta_1 = Xi_C / 2,
    Omega_1 = (Xi_{A-KC} + Xi_{A-KC}') / 2, Xi_C = diag(C, ..., C) (N x N s),
    Xi_{A-KC} = diag(A - K C, ..., A - K C) (N s x N s); y = [epsilon; e_1; ...; e_N].
    """
    A_, C_, K_ = normalise_observer_model(A, C, K)
    assert K_ is not None
    g = _as_positive(gamma, "gamma")
    n_ = _as_count(n)
    I_n = np.eye(n_)
    xi_c = np.kron(I_n, C_)
    omega1 = np.kron(I_n, _sym(A_ - K_ @ C_))
    return np.block([[-g * I_n, xi_c / 2.0], [xi_c.T / 2.0, omega1]])


def psi_lmi11_weighted(
    A: ArrayLike, C: ArrayLike, K: ArrayLike, P: ArrayLike, gamma: float, n: int
) -> FloatArray:
    """Psi_w for the weighted V2 = e' (I_N kron P) e / 2, shape (N + N s, N + N s).

    Psi_w = [[-gamma I_N, Xi_C / 2], [Xi_C' / 2, I_N kron sym(P (A - K C))]], P: (s, s) the
    per-agent block. With P = I this is Psi of eq. (23).
    """
    A_, C_, K_ = normalise_observer_model(A, C, K)
    assert K_ is not None
    s = A_.shape[0]
    P_ = _as_matrix(P, "P")
    if P_.shape != (s, s):
        raise DatMeshError(f"P has shape {P_.shape}, expected ({s}, {s}) for A of shape {A_.shape}")
    g = _as_positive(gamma, "gamma")
    n_ = _as_count(n)
    I_n = np.eye(n_)
    xi_c = np.kron(I_n, C_)
    omega = np.kron(I_n, _sym(P_ @ (A_ - K_ @ C_)))
    return np.block([[-g * I_n, xi_c / 2.0], [xi_c.T / 2.0, omega]])


def unweighted_obstruction(A: ArrayLike, C: ArrayLike) -> str | None:
    """Why LMI (11) with V2 = e'e/2 is infeasible for EVERY K, or None if no such reason is found.

    For v in ker C, v' sym(A - K C) v = v' sym(A) v, whatever K. So if sym(A) is not negative
    definite on ker C, Omega_1 (hence Psi) has a non-negative direction for every K. The
    simplest case: column j of C is zero and A[j, j] >= 0, so the (j, j) entry of
    sym(A - K C) equals A[j, j] for every K (indices 1-based in the message, as in the paper).
    """
    A_, C_, _ = normalise_observer_model(A, C)
    s = A_.shape[0]
    parts: list[str] = []
    for j in range(s):
        if np.all(C_[:, j] == 0.0) and A_[j, j] >= 0.0:
            parts.append(
                f"sym(A - K C) has ({j + 1},{j + 1}) entry A[{j + 1},{j + 1}] - k{j + 1} "
                f"C[{j + 1}] = {A_[j, j]:g} for every K (C[{j + 1}] = 0), so Omega_1 has a "
                f"{'zero' if A_[j, j] == 0.0 else 'positive'} diagonal entry"
            )
    Z = scipy.linalg.null_space(C_)
    if Z.shape[1] > 0:
        worst = _max_eig(Z.T @ _sym(A_) @ Z)
        if worst >= 0.0:
            parts.append(
                f"on ker C (dimension {Z.shape[1]}) v' sym(A - K C) v = v' sym(A) v does not "
                f"depend on K and its largest value is {worst:.3g} >= 0"
            )
    if not parts:
        return None
    return (
        "structurally infeasible for every K: "
        + "; ".join(parts)
        + "; a negative definite Psi needs a negative definite Omega_1"
    )


def check_lmi11(A: ArrayLike, C: ArrayLike, K: ArrayLike, gamma: float, n: int) -> LmiResult:
    """Theorem 1, LMI (11) / (23) exactly as stated (V2 = e'e/2) for a given K; no solver.

    A: (s, s), C: (1, s), K: (s,) or (s, 1), shared by all N agents; gamma in 1/s.
    Feasible iff the largest eigenvalue of Psi (size N + N s) is below -VERIFY_TOL.
    """
    A_, C_, K_ = normalise_observer_model(A, C, K)
    assert K_ is not None
    margin = _max_eig(psi_lmi11(A_, C_, K_, gamma, n))
    feasible = margin < -VERIFY_TOL
    reason = f"largest eigenvalue of Psi (eq. 23, size {_as_count(n) * (1 + A_.shape[0])}) is "
    reason += f"{margin:.6g}" + (" < 0" if feasible else " >= 0: condition (11) fails")
    obstruction = unweighted_obstruction(A_, C_)
    if obstruction is not None:
        reason += f"; {obstruction}"
    return LmiResult(feasible, "analytic", margin, {"K": _vec(K_)}, reason)


def synthesize_lmi11(
    A: ArrayLike,
    C: ArrayLike,
    gamma: float,
    n: int,
    weighted: bool,
    *,
    margin_target: float | None = None,
) -> LmiResult:
    """Synthesise the observer gain K of Theorem 1 by an SDP over the full N-agent Psi.

    Unweighted (V2 = e'e/2, Psi of eq. 23): an LMI in K. Solved as: find K with
    Psi(K) <= -mu I, minimising ||K||_2. ``reason`` also states any structural obstruction
    (``unweighted_obstruction``), e.g. the zero (2,2) entry of sym(A - K C) for the paper's
    A = [[0, 2], [-2, 0]], C = [5, 0].

    Weighted (V2 = e'(I_N kron P)e/2): Psi_w = [[-gamma I_N, Xi_C/2], [Xi_C'/2,
    I_N kron sym(P A - Y C)]] is an LMI in P and Y = P K. Solved as: P >= I (normalisation:
    V2 >= |e|^2/2, so P cannot shrink to 0 and the certificate is comparable to V1),
    Psi_w <= -mu I (strictness), minimise trace(P) + ||Y||_2 (the smallest weighting, and
    among those the smallest Y, which makes K unique); K = P^-1 Y.

    mu = ``margin_target`` in (0, gamma), default gamma/2 (a margin of -mu at most is
    required; -gamma is the best any Psi can have because of its -gamma I_N block).
    Returns certificate {"K": (s,), and if weighted "P": (N s, N s) = I_N kron P_block,
    "P_block": (s, s)}; feasible only after numerical verification of the full matrix.
    """
    A_, C_, _ = normalise_observer_model(A, C)
    g = _as_positive(gamma, "gamma")
    n_ = _as_count(n)
    mu = _margin_target(margin_target, g)
    s = A_.shape[0]
    I_n = np.eye(n_)
    size = n_ * (1 + s)
    xi_c = np.kron(I_n, C_)
    # The gain variable is Y = P K in the weighted case, K itself in the unweighted one.
    K_var = cp.Variable((s, 1), name="Y" if weighted else "K")
    if weighted:
        P_var = cp.Variable((s, s), symmetric=True, name="P")
        S = P_var @ A_ - K_var @ C_
        constraints = [P_var >> np.eye(s)]
        # trace(P) alone leaves Y (hence K) non-unique; the ||Y|| term picks the smallest gain.
        objective = cp.Minimize(cp.trace(P_var) + cp.norm(K_var, 2))
        what = "LMI (11), weighted V2 = e'Pe/2, synthesis of P and Y = P K"
    else:
        S = A_ - K_var @ C_
        constraints = []
        objective = cp.Minimize(cp.norm(K_var, 2))
        what = "LMI (11), unweighted V2 = e'e/2, synthesis of K"
    S_sym = (S + S.T) / 2.0
    psi = cp.bmat([[-g * I_n, xi_c / 2.0], [xi_c.T / 2.0, cp.kron(I_n, S_sym)]])
    constraints.append((psi + psi.T) / 2.0 << -mu * np.eye(size))
    problem = cp.Problem(objective, constraints)
    status = _solve(problem, what)
    obstruction = None if weighted else unweighted_obstruction(A_, C_)
    suffix = f"; {obstruction}" if obstruction else ""
    if status not in _OK_STATUSES or K_var.value is None:
        reason = f"{what}: no certificate with margin <= -{mu:g} (solver status {status!r})"
        return LmiResult(False, status, math.nan, {}, reason + suffix)
    if weighted:
        assert P_var.value is not None
        P_b = _sym(np.asarray(P_var.value))
        K_ = np.linalg.solve(P_b, np.asarray(K_var.value))
        margin = _max_eig(psi_lmi11_weighted(A_, C_, K_, P_b, g, n_))
        p_min = _min_eig(P_b)
        feasible = margin < -VERIFY_TOL and p_min > VERIFY_TOL
        cert: dict[str, list[Any]] = {
            "K": _vec(K_),
            "P": _mat(np.kron(I_n, P_b)),
            "P_block": _mat(P_b),
        }
        detail = f"min eig P = {p_min:.6g}, "
    else:
        K_ = np.asarray(K_var.value)
        margin = _max_eig(psi_lmi11(A_, C_, K_, g, n_))
        feasible = margin < -VERIFY_TOL
        cert = {"K": _vec(K_)}
        detail = ""
    verdict = "verified" if feasible else "FAILS numerical verification"
    reason = (
        f"{what}: solver status {status!r}; certificate {verdict}: {detail}largest eigenvalue "
        f"of the full Psi (size {size}) = {margin:.6g} (target <= -{mu:g}); "
        f"eig(A - K C) = {np.round(np.linalg.eigvals(A_ - K_ @ C_), 6).tolist()}"
    )
    return LmiResult(feasible, status, margin, cert, reason + suffix)


def check_lmi11_weighted(
    A: ArrayLike,
    C: ArrayLike,
    K: ArrayLike,
    gamma: float,
    n: int,
    *,
    margin_target: float | None = None,
) -> LmiResult:
    """For a GIVEN K, search P > 0 certifying the weighted Theorem 1 condition (LMI in P alone).

    Psi_w = [[-gamma I_N, Xi_C/2], [Xi_C'/2, I_N kron sym(P (A - K C))]] (V2 = e'(I_N kron P)e/2).
    Solved as: P >= I (normalisation), Psi_w <= -mu I with mu = ``margin_target`` in
    (0, gamma), default gamma/2; minimise trace(P).

    Analytic fact stated in ``reason``: for any mu in (0, gamma) this is feasible iff A - K C is
    Hurwitz (necessity: sym(P(A-KC)) < 0 is a Lyapunov inequality; sufficiency: by the Schur
    complement it is sym(P(A-KC)) <= -(mu I + C'C / (4 (gamma - mu))), solvable by a scaled
    Lyapunov equation). Certificate {"K": (s,), "P": (N s, N s), "P_block": (s, s)}.
    """
    A_, C_, K_ = normalise_observer_model(A, C, K)
    assert K_ is not None
    g = _as_positive(gamma, "gamma")
    n_ = _as_count(n)
    mu = _margin_target(margin_target, g)
    s = A_.shape[0]
    I_n = np.eye(n_)
    size = n_ * (1 + s)
    F = A_ - K_ @ C_
    eig_f = np.linalg.eigvals(F)
    hurwitz = bool(np.all(eig_f.real < 0.0))
    xi_c = np.kron(I_n, C_)
    P_var = cp.Variable((s, s), symmetric=True, name="P")
    S = P_var @ F
    psi = cp.bmat([[-g * I_n, xi_c / 2.0], [xi_c.T / 2.0, cp.kron(I_n, (S + S.T) / 2.0)]])
    problem = cp.Problem(
        cp.Minimize(cp.trace(P_var)),
        [P_var >> np.eye(s), (psi + psi.T) / 2.0 << -mu * np.eye(size)],
    )
    what = "LMI (11), weighted V2 = e'Pe/2, for a given K"
    status = _solve(problem, what)
    fact = f"eig(A - K C) = {np.round(eig_f, 6).tolist()}: " + (
        "Hurwitz, so a weighting P exists" if hurwitz else "not Hurwitz, so no P exists"
    )
    if status not in _OK_STATUSES or P_var.value is None:
        reason = f"{what}: no P with margin <= -{mu:g} (solver status {status!r}); {fact}"
        return LmiResult(False, status, math.nan, {"K": _vec(K_)}, reason)
    P_b = _sym(np.asarray(P_var.value))
    margin = _max_eig(psi_lmi11_weighted(A_, C_, K_, P_b, g, n_))
    p_min = _min_eig(P_b)
    feasible = margin < -VERIFY_TOL and p_min > VERIFY_TOL
    verdict = "verified" if feasible else "FAILS numerical verification"
    reason = (
        f"{what}: solver status {status!r}; certificate {verdict}: min eig P = {p_min:.6g}, "
        f"largest eigenvalue of the full Psi_w (size {size}) = {margin:.6g} "
        f"(target <= -{mu:g}); {fact}"
    )
    cert: dict[str, list[Any]] = {
        "K": _vec(K_),
        "P": _mat(np.kron(I_n, P_b)),
        "P_block": _mat(P_b),
    }
    return LmiResult(feasible, status, margin, cert, reason)


# --------------------------------------------------------------------------------------------
# Theorem 2, LMI (26) / (42)
# --------------------------------------------------------------------------------------------


def theorem2_matrices(
    beta1: float, beta2: float, gamma: float, n: int
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(Abar, Cbar, Q) of eq. (27) / (37): the extended-observer error dynamics e' = Abar e + Q h.

    Abar = [[-(gamma + beta1) I_N, I_N], [-beta2 I_N, O_N]] (2N x 2N), Cbar = [O_N I_N]
    (N x 2N), Q = [O_N; -I_N] (2N x N); e = [e_x; e_delta]. beta1 in 1/s, beta2 in 1/s^2.
    """
    b1 = _as_positive(beta1, "beta1")
    b2 = _as_positive(beta2, "beta2")
    g = _as_positive(gamma, "gamma")
    I_n = np.eye(_as_count(n))
    abar = np.kron(np.array([[-(g + b1), 1.0], [-b2, 0.0]]), I_n)
    cbar = np.kron(np.array([[0.0, 1.0]]), I_n)
    q = np.kron(np.array([[0.0], [-1.0]]), I_n)
    return abar, cbar, q


def psi_lmi26(beta1: float, beta2: float, gamma: float, P: ArrayLike, n: int) -> FloatArray:
    """Psi_1 of eq. (26) / (42), shape (4N, 4N), for a symmetric P of shape (2N, 2N).

    Psi_1 = [[-gamma I_N, -Cbar/2, O_N], [-Cbar'/2, sym(P Abar), P Q / sqrt(2)],
    [O_N, Q' P / sqrt(2), -I_N]] with Abar, Cbar, Q of eq. (27).
    """
    n_ = _as_count(n)
    abar, cbar, q = theorem2_matrices(beta1, beta2, gamma, n_)
    g = float(gamma)
    P_ = _as_matrix(P, "P")
    if P_.shape != (2 * n_, 2 * n_):
        raise DatMeshError(f"P has shape {P_.shape}, expected ({2 * n_}, {2 * n_}) for n = {n_}")
    I_n = np.eye(n_)
    Z = np.zeros((n_, n_))
    gam = P_ @ q / math.sqrt(2.0)
    return np.block(
        [
            [-g * I_n, -cbar / 2.0, Z],
            [-cbar.T / 2.0, _sym(P_ @ abar), gam],
            [Z, gam.T, -I_n],
        ]
    )


@dataclass(frozen=True)
class _Lmi26Problem:
    """A parametrised (DPP) margin-maximisation SDP for LMI (26) with m agents' worth of P."""

    problem: cp.Problem
    beta1: cp.Parameter
    beta2: cp.Parameter
    P: cp.Variable
    t: cp.Variable


def _lmi26_problem(gamma: float, m: int) -> _Lmi26Problem:
    """minimise t s.t. Psi_1(P; beta) <= t I_{4m}, P_MIN_26 I <= P <= P_MAX_26 I.

    beta enters as P @ Abar = P @ A0 + beta1 P @ E1 + beta2 P @ E2 (parameter times affine),
    so the problem is DPP and re-solves cheaply across a grid.
    """
    I_m = np.eye(m)
    Z = np.zeros((m, m))
    a0 = np.kron(np.array([[-gamma, 1.0], [0.0, 0.0]]), I_m)
    e1 = np.kron(np.array([[-1.0, 0.0], [0.0, 0.0]]), I_m)
    e2 = np.kron(np.array([[0.0, 0.0], [-1.0, 0.0]]), I_m)
    cbar = np.kron(np.array([[0.0, 1.0]]), I_m)
    q = np.kron(np.array([[0.0], [-1.0]]), I_m)
    b1 = cp.Parameter(nonneg=True, name="beta1")
    b2 = cp.Parameter(nonneg=True, name="beta2")
    P = cp.Variable((2 * m, 2 * m), symmetric=True, name="P")
    t = cp.Variable(name="t")
    pa = P @ a0 + b1 * (P @ e1) + b2 * (P @ e2)
    gam = P @ q / math.sqrt(2.0)
    psi = cp.bmat(
        [
            [-gamma * I_m, -cbar / 2.0, Z],
            [-cbar.T / 2.0, (pa + pa.T) / 2.0, gam],
            [Z, gam.T, -I_m],
        ]
    )
    constraints = [
        (psi + psi.T) / 2.0 << t * np.eye(4 * m),
        P >> P_MIN_26 * np.eye(2 * m),
        P << P_MAX_26 * np.eye(2 * m),
    ]
    return _Lmi26Problem(cp.Problem(cp.Minimize(t), constraints), b1, b2, P, t)


def _solve_lmi26(prob: _Lmi26Problem, beta1: float, beta2: float, what: str) -> tuple[str, float]:
    prob.beta1.value = beta1
    prob.beta2.value = beta2
    status = _solve(prob.problem, what)
    if status not in _OK_STATUSES or prob.t.value is None:
        return status, math.nan
    return status, float(prob.t.value)


def check_lmi26(
    beta1: float, beta2: float, gamma: float, n: int, *, kron: bool = True
) -> LmiResult:
    """Theorem 2, LMI (26) / (42) for given beta1 (1/s), beta2 (1/s^2), gamma (1/s), N agents.

    Solves: minimise t s.t. Psi_1(P) <= t I_{4N}, P_MIN_26 I <= P <= P_MAX_26 I (the box
    normalises P; Psi_1's fixed -I_N and -gamma I_N blocks make the optimum finite), then
    verifies the full (4N, 4N) Psi_1 and P numerically: feasible iff max eig Psi_1 < 0 and
    P > 0. ``kron=True`` (default) searches P = P_block kron I_N with P_block (2, 2): lossless,
    because every matrix of eq. (27) is X kron I_N, so averaging any feasible P over
    I_2 kron U (U orthogonal N x N) gives a feasible P_block kron I_N (convexity). ``kron=False``
    searches a general symmetric (2N, 2N) P.
    Certificate {"beta": [beta1, beta2], "P": (2N, 2N), and with kron "P_block": (2, 2)}.
    """
    b1 = _as_positive(beta1, "beta1")
    b2 = _as_positive(beta2, "beta2")
    g = _as_positive(gamma, "gamma")
    n_ = _as_count(n)
    what = f"LMI (26) at beta1 = {b1:g}, beta2 = {b2:g}, gamma = {g:g}"
    prob = _lmi26_problem(g, 1 if kron else n_)
    status, t_opt = _solve_lmi26(prob, b1, b2, what)
    if math.isnan(t_opt) or prob.P.value is None:
        reason = f"{what}: no P found (solver status {status!r})"
        return LmiResult(False, status, math.nan, {"beta": [b1, b2]}, reason)
    P_small = _sym(np.asarray(prob.P.value))
    P_full = np.kron(P_small, np.eye(n_)) if kron else P_small
    margin = _max_eig(psi_lmi26(b1, b2, g, P_full, n_))
    p_min = _min_eig(P_full)
    feasible = margin < -VERIFY_TOL and p_min > VERIFY_TOL
    if feasible:
        verdict = "feasible, certificate verified"
    elif t_opt >= 0.0:
        verdict = "infeasible: the best margin over the P box is >= 0"
    else:
        verdict = "the solver's certificate FAILS numerical verification"
    reason = (
        f"{what}: solver status {status!r}, solver margin {t_opt:.6g}; {verdict}: largest "
        f"eigenvalue of the full Psi_1 (size {4 * n_}) = {margin:.6g}, min eig P = {p_min:.6g}"
        f" (P searched as {'P_block kron I_N' if kron else 'a general symmetric 2N x 2N'})"
    )
    cert: dict[str, list[Any]] = {"beta": [b1, b2], "P": _mat(P_full)}
    if kron:
        cert["P_block"] = _mat(P_small)
    return LmiResult(feasible, status, margin, cert, reason)


def synthesize_lmi26(
    gamma: float,
    n: int,
    *,
    beta_range: tuple[float, float] = (0.1, 10.0),
    grid: int = 9,
    refinements: int = 2,
) -> LmiResult:
    """Search beta1, beta2 and P for Theorem 2 (LMI 26 is bilinear in beta and P).

    Method: for fixed (beta1, beta2) the condition is an LMI in P; ``_lmi26_problem`` finds the
    best margin t*(beta) (minimise the largest eigenvalue of Psi_1 over the P box). The outer
    search evaluates t* on a ``grid`` x ``grid`` log-spaced grid over ``beta_range`` (both
    gains, 1/s and 1/s^2), then ``refinements`` times re-grids log-spaced between the
    neighbours of the best point. The best point is re-solved by ``check_lmi26`` and verified
    on the full (4N, 4N) Psi_1. The margin is bounded below by -min(gamma, 1) (the diagonal
    blocks of Psi_1) and approaches it only for large gains with beta2 >> beta1 (observed at
    gamma = 0.75: -0.111 at (1.5, 2.5), -0.052 at (10, 10), -0.71 at (10, 100)), so the best
    point often lies on the box's upper edge: ``beta_range`` is the designer's bound on the
    observer gains. Returns the best point's LmiResult (``reason`` names the
    search); not feasible if no grid point has a negative margin.
    """
    g = _as_positive(gamma, "gamma")
    n_ = _as_count(n)
    lo = _as_positive(beta_range[0], "beta_range[0]")
    hi = _as_positive(beta_range[1], "beta_range[1]")
    if not lo < hi:
        raise DatMeshError(f"beta_range = {beta_range!r}: expected (low, high) with low < high")
    grid_ = _as_count(grid, "grid", minimum=2)
    refinements_ = _as_count(refinements, "refinements", minimum=0)
    prob = _lmi26_problem(g, 1)
    what = f"LMI (26) synthesis, gamma = {g:g}"
    best = (math.inf, math.nan, math.nan)
    solves = 0
    ranges = ((lo, hi), (lo, hi))
    for _ in range(refinements_ + 1):
        xs = np.geomspace(*ranges[0], grid_)
        ys = np.geomspace(*ranges[1], grid_)
        for x in xs:
            for y in ys:
                _, t_opt = _solve_lmi26(prob, float(x), float(y), what)
                solves += 1
                if not math.isnan(t_opt) and t_opt < best[0]:
                    best = (t_opt, float(x), float(y))
        if math.isinf(best[0]):
            break
        ranges = (_neighbours(xs, best[1]), _neighbours(ys, best[2]))
    if math.isinf(best[0]):
        reason = f"{what}: no grid point over beta_range = {beta_range} gave a margin"
        return LmiResult(False, "infeasible", math.nan, {}, reason)
    result = check_lmi26(best[1], best[2], g, n_)
    edge = [
        name
        for name, v in (("beta1", best[1]), ("beta2", best[2]))
        if math.isclose(v, hi, rel_tol=1e-9) or math.isclose(v, lo, rel_tol=1e-9)
    ]
    note = (
        f"; best point on the edge of beta_range for {', '.join(edge)}: widen it to trade "
        "larger gains for a better margin"
        if edge
        else ""
    )
    reason = (
        f"{what}: log grid {grid_}x{grid_} over beta_range = {beta_range}, {refinements_} "
        f"refinement(s), {solves} LMI solves in P; best beta1 = {best[1]:.6g}, "
        f"beta2 = {best[2]:.6g}{note}. {result.reason}"
    )
    return LmiResult(result.feasible, result.status, result.margin, result.certificate, reason)


def _neighbours(points: FloatArray, value: float) -> tuple[float, float]:
    """The grid points either side of ``value`` (clamped at the ends), for the next refinement."""
    i = int(np.argmin(np.abs(points - value)))
    return float(points[max(i - 1, 0)]), float(points[min(i + 1, len(points) - 1)])
