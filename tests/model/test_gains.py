"""Tests of dat_mesh.model.gains: the alpha bound, LMI (11) of Theorem 1 and LMI (26) of Theorem 2."""

from __future__ import annotations

import json
import math

import cvxpy as cp
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from dat_mesh.errors import DatMeshError, GraphError, InfeasibleError
from dat_mesh.model import gains

# Section V-A of the paper.
A_PAPER = [[0.0, 2.0], [-2.0, 0.0]]
C_PAPER = [[5.0, 0.0]]
K_PAPER = [18.5, 18.5]
GAMMA = 0.75
ALPHA_PAPER = 8.5
N = 6
# Fig. 2(a), 1-based as in the paper.
EDGES_FIG2A = [(1, 2), (1, 3), (2, 4), (3, 4), (4, 5), (4, 6), (5, 6)]


def _edges0() -> np.ndarray:
    return np.array(EDGES_FIG2A, dtype=np.int64) - 1


def _laplacian(edges: np.ndarray, n: int) -> np.ndarray:
    L = np.zeros((n, n))
    for u, v in edges:
        L[u, v] = L[v, u] = -1.0
        L[u, u] += 1.0
        L[v, v] += 1.0
    return L


def _eq48(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """phi_i and dphi_i of eq. (48), shape (T, 6, 1)."""
    i = np.arange(1, 7)
    a = (i - 1) / 2 - 4
    w = (i + 1) / 4
    psi = np.pi * i / 3 - np.pi
    arg = np.outer(t, w) + psi
    sin_rows = i <= 3
    phi = np.where(sin_rows, a * np.sin(arg), a * np.cos(arg))
    dphi = np.where(sin_rows, a * w * np.cos(arg), -a * w * np.sin(arg))
    return phi[:, :, None], dphi[:, :, None]


# ------------------------------------------------------------------------------------------
# Remark 11, Assumption 2, eq. (11)
# ------------------------------------------------------------------------------------------


def test_conservative_lambda2() -> None:
    assert gains.conservative_lambda2(6) == pytest.approx(4.0 / 30.0)
    assert gains.conservative_lambda2(2) == pytest.approx(2.0)
    with pytest.raises(DatMeshError, match="n = 1"):
        gains.conservative_lambda2(1)


def test_paper_alpha_bound_exceeds_papers_alpha() -> None:
    t = np.linspace(0.0, 30.0, 300_001)
    phi, dphi = _eq48(t)
    edges = _edges0()
    lambda2 = float(np.sort(np.linalg.eigvalsh(_laplacian(edges, N)))[1])
    assert lambda2 == pytest.approx(0.7639, abs=1e-4)
    varphi, rho = gains.signal_bounds(phi, dphi, edges)
    bound = gains.alpha_lower_bound(lambda2, varphi, rho, GAMMA)
    conservative = gains.alpha_lower_bound(gains.conservative_lambda2(N), varphi, rho, GAMMA)
    print(
        f"\nvarphi = {varphi:.4f}, rho = {rho:.4f}, lambda2 = {lambda2:.4f}, "
        f"alpha bound = {bound:.4f} (with Remark 11's lambda2 = 4/30: {conservative:.2f}); "
        f"paper alpha = {ALPHA_PAPER}"
    )
    assert bound == pytest.approx(15.3, rel=0.03)
    # The paper's alpha = 8.5 is below the sufficient bound of Theorem 1.
    assert ALPHA_PAPER < bound
    assert conservative > bound


def test_signal_bounds_closed_form() -> None:
    # Two agents, phi_1 = sin t, phi_2 = 0: varphi = 1, rho = 1 (as t covers a period).
    t = np.linspace(0.0, 2 * np.pi, 10_001)
    phi = np.stack([np.sin(t), np.zeros_like(t)], axis=1)
    dphi = np.stack([np.cos(t), np.zeros_like(t)], axis=1)
    varphi, rho = gains.signal_bounds(phi, dphi, np.array([[0, 1]]))
    assert varphi == pytest.approx(1.0, abs=1e-6)
    assert rho == pytest.approx(1.0, abs=1e-6)
    # Max over dimensions p as well.
    phi3 = np.zeros((3, 2, 2))
    phi3[1, 0, 1] = -4.0
    varphi3, rho3 = gains.signal_bounds(phi3, np.zeros_like(phi3), np.array([[1, 0]]))
    assert (varphi3, rho3) == (4.0, 0.0)


def test_signal_bounds_rejects_bad_inputs() -> None:
    phi = np.zeros((5, 3, 1))
    with pytest.raises(DatMeshError, match=r"dphi has shape \(5, 2, 1\), expected \(5, 3, 1\)"):
        gains.signal_bounds(phi, np.zeros((5, 2, 1)), np.array([[0, 1]]))
    with pytest.raises(GraphError, match="names agent 3, but the signals have 3 agents"):
        gains.signal_bounds(phi, phi, np.array([[0, 3]]))
    with pytest.raises(GraphError, match="self-loop"):
        gains.signal_bounds(phi, phi, np.array([[1, 1]]))
    with pytest.raises(GraphError, match=r"expected \(E, 2\)"):
        gains.signal_bounds(phi, phi, np.array([0, 1]))


def test_alpha_lower_bound_formula_and_errors() -> None:
    assert gains.alpha_lower_bound(0.5, 2.0, 1.0, 0.75) == pytest.approx((1.0 + 1.5) / 0.5)
    with pytest.raises(DatMeshError, match="lambda2"):
        gains.alpha_lower_bound(0.0, 1.0, 1.0, 0.75)
    with pytest.raises(DatMeshError, match="gamma"):
        gains.alpha_lower_bound(1.0, 1.0, 1.0, -1.0)
    with pytest.raises(DatMeshError, match="rho"):
        gains.alpha_lower_bound(1.0, 1.0, -1.0, 1.0)


# ------------------------------------------------------------------------------------------
# Theorem 1, LMI (11)
# ------------------------------------------------------------------------------------------


def test_psi_lmi11_structure() -> None:
    psi = gains.psi_lmi11(A_PAPER, C_PAPER, K_PAPER, GAMMA, N)
    assert psi.shape == (N * 3, N * 3)
    np.testing.assert_allclose(psi, psi.T)
    np.testing.assert_allclose(np.diag(psi)[:N], -GAMMA)
    # Omega_1 = I_N kron sym(A - K C): the second state of each agent has a zero diagonal.
    np.testing.assert_allclose(np.diag(psi)[N + 1 :: 2], 0.0)
    np.testing.assert_allclose(np.diag(psi)[N::2], -5 * 18.5)
    # Theta_1 = Xi_C / 2: agent i's epsilon couples only to its own e_i, with C / 2.
    np.testing.assert_allclose(psi[2, N + 4 : N + 6], [2.5, 0.0])
    assert np.count_nonzero(psi[2, N:]) == 1


def test_check_lmi11_paper_gain_is_not_feasible() -> None:
    result = gains.check_lmi11(A_PAPER, C_PAPER, K_PAPER, GAMMA, N)
    print(f"\ncheck_lmi11(K = [18.5, 18.5]): margin = {result.margin:.4f}")
    assert not result.feasible
    assert result.status == "analytic"
    assert result.margin >= 0.0
    assert result.certificate == {"K": [18.5, 18.5]}
    assert "(2,2)" in result.reason


def test_synthesize_lmi11_unweighted_paper_is_infeasible() -> None:
    result = gains.synthesize_lmi11(A_PAPER, C_PAPER, GAMMA, N, weighted=False)
    assert not result.feasible
    assert result.status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE)
    assert math.isnan(result.margin)
    assert "(2,2)" in result.reason and "zero diagonal entry" in result.reason
    obstruction = gains.unweighted_obstruction(A_PAPER, C_PAPER)
    assert obstruction is not None and "for every K" in obstruction


def test_synthesize_lmi11_unweighted_feasible_when_no_obstruction() -> None:
    # sym(A) is negative on ker C = span(e2): the unweighted LMI is solvable.
    A = [[0.0, 1.0], [-1.0, -1.0]]
    C = [[1.0, 0.0]]
    assert gains.unweighted_obstruction(A, C) is None
    result = gains.synthesize_lmi11(A, C, GAMMA, 4, weighted=False)
    assert result.feasible, result.reason
    assert result.margin <= -GAMMA / 2 + 1e-6
    check = gains.check_lmi11(A, C, result.certificate["K"], GAMMA, 4)
    assert check.feasible and check.margin == pytest.approx(result.margin)


def test_synthesize_lmi11_weighted_paper_is_feasible_and_verified() -> None:
    result = gains.synthesize_lmi11(A_PAPER, C_PAPER, GAMMA, N, weighted=True)
    print(f"\nweighted synthesis: {result.to_dict()['certificate']['K']}, margin {result.margin}")
    assert result.feasible, result.reason
    assert result.status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)
    assert result.margin < 0.0
    K = np.array(result.certificate["K"])
    P_block = np.array(result.certificate["P_block"])
    P = np.array(result.certificate["P"])
    np.testing.assert_allclose(P, np.kron(np.eye(N), P_block))
    assert np.linalg.eigvalsh(P_block)[0] >= 1.0 - 1e-6  # the normalisation P >= I
    psi_w = gains.psi_lmi11_weighted(A_PAPER, C_PAPER, K, P_block, GAMMA, N)
    assert np.linalg.eigvalsh(psi_w)[-1] == pytest.approx(result.margin)
    assert np.linalg.eigvalsh(psi_w)[-1] < -GAMMA / 2 + 1e-6
    F = np.array(A_PAPER) - K[:, None] @ np.array(C_PAPER)
    assert np.all(np.linalg.eigvals(F).real < 0)
    # The found K still fails the unweighted condition as stated (structural).
    assert not gains.check_lmi11(A_PAPER, C_PAPER, K, GAMMA, N).feasible


def test_check_lmi11_weighted_paper_gain_is_feasible() -> None:
    # Finding: with a weighting P the paper's K = [18.5, 18.5] IS certified (A - KC is
    # Hurwitz, eigenvalues about -90.4 and -2.09), though the stated LMI (11) fails.
    result = gains.check_lmi11_weighted(A_PAPER, C_PAPER, K_PAPER, GAMMA, N)
    print(f"\nK = [18.5, 18.5], weighted: P_block = {result.certificate['P_block']}")
    assert result.feasible, result.reason
    assert result.margin < 0.0
    P_block = np.array(result.certificate["P_block"])
    assert np.linalg.eigvalsh(P_block)[0] > 0.0
    psi_w = gains.psi_lmi11_weighted(A_PAPER, C_PAPER, K_PAPER, P_block, GAMMA, N)
    assert np.linalg.eigvalsh(psi_w)[-1] < 0.0
    assert "Hurwitz" in result.reason


def test_check_lmi11_weighted_unstable_gain_is_infeasible() -> None:
    result = gains.check_lmi11_weighted(A_PAPER, C_PAPER, [-1.0, 0.0], GAMMA, N)
    assert not result.feasible
    assert result.status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE)
    assert "not Hurwitz" in result.reason


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(
    k1=st.floats(-5.0, 30.0, allow_nan=False),
    k2=st.floats(-5.0, 30.0, allow_nan=False),
)
def test_check_lmi11_weighted_feasible_iff_hurwitz(k1: float, k2: float) -> None:
    F = np.array(A_PAPER) - np.array([[k1], [k2]]) @ np.array(C_PAPER)
    real = np.linalg.eigvals(F).real
    assume(np.min(np.abs(real)) > 0.1)  # stay away from the stability boundary
    result = gains.check_lmi11_weighted(A_PAPER, C_PAPER, [k1, k2], GAMMA, 2)
    assert result.feasible == bool(np.all(real < 0))


# ------------------------------------------------------------------------------------------
# Theorem 2, LMI (26)
# ------------------------------------------------------------------------------------------


def test_theorem2_matrices_eq27() -> None:
    abar, cbar, q = gains.theorem2_matrices(1.5, 2.5, GAMMA, 2)
    np.testing.assert_allclose(
        abar, [[-2.25, 0, 1, 0], [0, -2.25, 0, 1], [-2.5, 0, 0, 0], [0, -2.5, 0, 0]]
    )
    np.testing.assert_allclose(cbar, [[0, 0, 1, 0], [0, 0, 0, 1]])
    np.testing.assert_allclose(q, [[0, 0], [0, 0], [-1, 0], [0, -1]])


def _assert_lmi26_certificate(result: gains.LmiResult, n: int) -> None:
    b1, b2 = result.certificate["beta"]
    P = np.array(result.certificate["P"])
    assert P.shape == (2 * n, 2 * n)
    np.testing.assert_allclose(P, P.T)
    assert np.linalg.eigvalsh(P)[0] > 0.0
    psi1 = gains.psi_lmi26(b1, b2, GAMMA, P, n)
    assert psi1.shape == (4 * n, 4 * n)
    assert np.linalg.eigvalsh(psi1)[-1] == pytest.approx(result.margin)
    assert np.linalg.eigvalsh(psi1)[-1] < 0.0


def test_check_lmi26_paper_betas_feasible() -> None:
    result = gains.check_lmi26(1.5, 2.5, GAMMA, N)
    print(
        f"\ncheck_lmi26(1.5, 2.5): margin = {result.margin:.4f}, P_block = "
        f"{result.certificate['P_block']}"
    )
    assert result.feasible, result.reason
    assert result.status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)
    assert result.margin < 0.0
    _assert_lmi26_certificate(result, N)
    json.dumps(result.to_dict(), allow_nan=False)


def test_check_lmi26_margin_worsens_and_fails_for_small_beta2() -> None:
    margins = [gains.check_lmi26(1.5, b2, GAMMA, N).margin for b2 in (2.5, 0.5, 0.05)]
    assert margins[0] < margins[1] < margins[2]
    low = gains.check_lmi26(1.5, 0.05, GAMMA, N)
    assert not low.feasible
    assert low.margin > 0.0
    assert "infeasible" in low.reason


def test_check_lmi26_kron_reduction_is_lossless() -> None:
    reduced = gains.check_lmi26(1.5, 2.5, GAMMA, 3)
    full = gains.check_lmi26(1.5, 2.5, GAMMA, 3, kron=False)
    assert reduced.feasible and full.feasible
    assert full.margin == pytest.approx(reduced.margin, abs=1e-4)
    _assert_lmi26_certificate(full, 3)


def test_synthesize_lmi26_finds_feasible_point() -> None:
    result = gains.synthesize_lmi26(GAMMA, N)
    print(f"\nsynthesize_lmi26: beta = {result.certificate['beta']}, margin = {result.margin:.4f}")
    assert result.feasible, result.reason
    _assert_lmi26_certificate(result, N)
    # It searches a box containing the paper's point, so it does at least as well.
    assert result.margin <= gains.check_lmi26(1.5, 2.5, GAMMA, N).margin + 1e-6
    lo, hi = 0.1, 10.0
    assert all(lo <= b <= hi for b in result.certificate["beta"])


def test_check_lmi26_rejects_non_positive_betas() -> None:
    with pytest.raises(DatMeshError, match="beta2"):
        gains.check_lmi26(1.5, 0.0, GAMMA, N)
    with pytest.raises(DatMeshError, match="beta_range"):
        gains.synthesize_lmi26(GAMMA, N, beta_range=(5.0, 1.0))


# ------------------------------------------------------------------------------------------
# Boundary: shapes, observability, solver errors, JSON
# ------------------------------------------------------------------------------------------


def test_wrong_shapes_raise_clear_messages() -> None:
    with pytest.raises(DatMeshError, match=r"C has shape \(2,\), expected \(1, 2\) for A of shape"):
        gains.check_lmi11(A_PAPER, [5.0, 0.0], K_PAPER, GAMMA, N)
    with pytest.raises(DatMeshError, match=r"K has shape \(3,\), expected \(2, 1\) or \(2,\)"):
        gains.check_lmi11(A_PAPER, C_PAPER, [1.0, 2.0, 3.0], GAMMA, N)
    with pytest.raises(DatMeshError, match=r"A has shape \(2, 3\), expected a non-empty square"):
        gains.synthesize_lmi11([[0, 1, 2], [3, 4, 5]], C_PAPER, GAMMA, N, weighted=True)
    with pytest.raises(DatMeshError, match="non-finite"):
        gains.check_lmi11(A_PAPER, [[np.nan, 0.0]], K_PAPER, GAMMA, N)
    with pytest.raises(DatMeshError, match="gamma"):
        gains.check_lmi11(A_PAPER, C_PAPER, K_PAPER, 0.0, N)
    with pytest.raises(DatMeshError, match="margin_target"):
        gains.synthesize_lmi11(A_PAPER, C_PAPER, GAMMA, N, weighted=True, margin_target=GAMMA)
    # Both spellings of K are accepted.
    _, _, K = gains.normalise_observer_model(A_PAPER, C_PAPER, [[18.5], [18.5]])
    assert K is not None and K.shape == (2, 1)


def test_non_observable_pair_is_rejected() -> None:
    with pytest.raises(DatMeshError, match=r"not observable \(Assumption 1\).*rank 1 < s = 2"):
        gains.synthesize_lmi11([[1.0, 0.0], [0.0, 2.0]], [[1.0, 0.0]], GAMMA, N, weighted=True)
    with pytest.raises(DatMeshError, match="not observable"):
        gains.check_lmi11([[0.0, 1.0], [0.0, 0.0]], [[0.0, 1.0]], [1.0, 1.0], GAMMA, N)


def test_solver_error_becomes_infeasible_error(monkeypatch: pytest.MonkeyPatch) -> None:
    def broken_solve(self: cp.Problem, *args: object, **kwargs: object) -> None:
        raise cp.error.SolverError("simulated failure")

    monkeypatch.setattr(cp.Problem, "solve", broken_solve)
    with pytest.raises(InfeasibleError) as info:
        gains.check_lmi26(1.5, 2.5, GAMMA, N)
    assert isinstance(info.value.__cause__, cp.error.SolverError)
    assert "solver_error" in info.value.status


def test_lmi_result_to_dict_is_strict_json() -> None:
    infeasible = gains.synthesize_lmi11(A_PAPER, C_PAPER, GAMMA, N, weighted=False)
    d = infeasible.to_dict()
    assert d["margin"] is None and d["feasible"] is False
    json.dumps(d, allow_nan=False)
    feasible = gains.check_lmi11_weighted(A_PAPER, C_PAPER, K_PAPER, GAMMA, N)
    text = json.dumps(feasible.to_dict(), allow_nan=False)
    assert json.loads(text)["certificate"]["K"] == [18.5, 18.5]
    with pytest.raises(AttributeError):
        feasible.feasible = False  # type: ignore[misc]
