"""Closed forms: the step function against exact solutions."""

import numpy as np
import pytest

from dat_mesh import laws
from dat_mesh.simulator import simulate
from tests.conftest import scenario


def test_constant_references_converge_to_the_exact_average():
    sig = {"signals": {"dim": 1, "agent": [
        {"id": i, "terms": [{"kind": "const", "value": float(v)}]}
        for i, v in enumerate([3.0, -1.0, 2.5, 0.0, 7.0, -4.0], start=1)]}}
    sc = scenario("fig4_ad_dat", **sig, **{"law.kind": "dat", "law.observer": None,
                                           "injections": [], "run.duration": 20.0})
    rec = simulate(sc)
    avg = np.mean([3.0, -1.0, 2.5, 0.0, 7.0, -4.0])
    # Euler with sign chatters by at most alpha * h * degree around the average
    bound = sc.law.alpha * sc.run.dt * 4 * 2
    assert np.abs(rec.x[-1, :, 0] - avg).max() < bound
    assert abs(rec.x[-1, :, 0].mean() - avg) < 1e-9 + bound / 6


def test_observer_error_follows_A_minus_KC():
    """e = xi - xi_hat obeys e' = (A - K C) e (eq. 13): with Euler, e_{k+1} = (I + h(A-KC)) e_k."""
    A = np.array([[0.0, 2.0], [-2.0, 0.0]])
    C = np.array([[5.0, 0.0]])
    K = np.array([18.5, 18.5])
    p = laws.LawParams("ad-dat", alpha=8.5, gamma=0.75, A=A, C=C, K=K)
    h = 1e-3
    rng = np.random.default_rng(0)
    st = laws.initial_state(p, rng.uniform(0, 1, (3, 1)))
    xi = rng.normal(size=(3, 1, 2))
    Md = np.eye(2) + h * (A - np.outer(K, C[0]))
    e_prev = e0 = xi - (K * st.z[..., None] + st.w)
    for _ in range(2000):
        S = rng.normal(size=(3, 1))
        d = (xi @ C.T)[..., 0]
        # the exosystem advanced with the same Euler step the observer uses, so the identity is exact
        st, _ = laws.step(p, st, S, d, h)
        xi = xi + h * (xi @ A.T)
        e = xi - (K * st.z[..., None] + st.w)
        np.testing.assert_allclose(e, e_prev @ Md.T, atol=1e-12)
        e_prev = e
    # and it decays at the slow eigenvalue of A - K C (about -2.07 for the paper's K)
    slow = np.linalg.eigvals(A - np.outer(K, C[0])).real.max()
    assert np.abs(e).max() < 2 * np.exp(slow * 2.0) * np.abs(e0).max()
    assert slow < 0


@pytest.mark.parametrize("kind", ["dat", "ad-dat", "aa-dat"])
def test_one_agent_and_n_agents_take_identical_steps(kind):
    A = np.array([[0.0, 2.0], [-2.0, 0.0]])
    p = laws.LawParams(kind, 8.5, 0.75, A=A, C=np.array([[5.0, 0.0]]), K=np.array([18.5, 18.5]),
                       beta1=1.5, beta2=2.5)
    rng = np.random.default_rng(1)
    st = laws.initial_state(p, rng.uniform(0, 1, (6, 2)))
    for _ in range(50):
        S = rng.choice([-2.0, -1.0, 0.0, 1.0, 2.0], size=(6, 2))
        d = rng.normal(size=(6, 2))
        new, out = laws.step(p, st, S, d, 1e-3)
        for i in range(6):
            one, out1 = laws.step(p, st.take(np.array([i])), S[i:i + 1], d[i:i + 1], 1e-3)
            for a, b in zip(one.arrays(), new.arrays(), strict=True):
                if a is not None:
                    assert np.array_equal(a[0], b[i])
            assert np.array_equal(out1.u[0], out.u[i])
        st = new


@pytest.mark.parametrize("sw, width", [("sign", 0.0), ("tanh", 0.1)])
@pytest.mark.parametrize("dense_max", [64, 0])
def test_coupling_from_neighbours_matches_incidence_product(monkeypatch, sw, width, dense_max):
    from dat_mesh import simulator

    monkeypatch.setattr(simulator, "DENSE_MAX", dense_max)
    sc = scenario("fig4_ad_dat")
    topo = sc.topology()
    p = laws.LawParams("dat", 1.0, 1.0, switch=sw, width=width)
    x = np.random.default_rng(2).normal(size=(6, 1))
    S = simulator.Coupler(topo, np.ones(6, bool), p)(x)
    for i in range(6):
        mine = laws.coupling_from_neighbours(x[i], [x[j] for j in topo.neighbours(i)], p.sigma,
                                             p.width)
        if sw == "sign":
            assert np.array_equal(mine, S[i])  # sums of +-1: exact in any order
        else:
            np.testing.assert_allclose(mine, S[i], rtol=0, atol=1e-14)


def test_unknown_switch_lists_the_valid_ones():
    with pytest.raises(Exception, match=r"switch must be one of \['sat', 'sign', 'tanh'\]"):
        laws.switch("sigmoid")


def test_fresh_state_is_a_pure_function_of_seed_agent_incarnation():
    a = laws.fresh_z0(1, 6, 1, 2, 0.0, 1.0)
    assert np.array_equal(a, laws.fresh_z0(1, 6, 1, 2, 0.0, 1.0))
    assert not np.array_equal(a, laws.fresh_z0(1, 6, 2, 2, 0.0, 1.0))
