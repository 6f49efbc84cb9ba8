"""Closed forms: the step function against exact solutions."""

import numpy as np
import pytest

from dat_mesh import laws
from dat_mesh.graph import random_sparse_graph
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


@pytest.mark.parametrize("sw, width", [("sign", 0.0), ("tanh", 0.1), ("sat", 0.5)])
def test_one_agents_coupling_equals_the_simulators_compiled_rows(sw, width):
    """An agent's plain-Python sum over its neighbours and the simulator's compiled sum over the
    edges are the same bits (tanh included: same order, libm on both sides)."""
    from dat_mesh import kernels

    topo = random_sparse_graph(200, 4.0, 3)
    code = laws.switch(sw)
    x = np.random.default_rng(2).normal(size=(200, 2))
    ea, eb = topo.sorted_edges()
    S = np.empty_like(x)
    kernels.compiled().couple_edges(x, ea, eb, code, width, S)
    for i in range(200):
        nb = topo.neighbours(i)
        mine = laws.coupling_from_neighbours(x[i], [x[j] for j in nb], code, width, i, nb)
        assert np.array_equal(mine, S[i])
    # and the direct row sum (what eq. 5c says) agrees: exactly for sign, to round-off else
    for i in range(200):
        direct = sum(laws.coupling_from_neighbours(x[i], [x[j]], code, width) for j in
                     topo.neighbours(i))
        np.testing.assert_allclose(direct, S[i], rtol=0, atol=0 if sw == "sign" else 1e-14)


@pytest.mark.parametrize("kind", ["dat", "ad-dat", "aa-dat"])
def test_compiled_law_equals_plain_law_bitwise(kind):
    from dat_mesh import kernels

    A = np.array([[0.0, 2.0], [-2.0, 0.0]])
    p = laws.LawParams(kind, 8.5, 0.75, A=A, C=np.array([[5.0, 0.0]]), K=np.array([18.5, 18.5]),
                       beta1=1.5, beta2=2.5)
    rng = np.random.default_rng(4)
    st = laws.initial_state(p, rng.uniform(-1, 1, (50, 2)))
    wk = laws.work_arrays(p, laws.LawState(*(None if a is None else a.copy()
                                              for a in st.arrays())))
    u, est = np.empty((50, 2)), np.empty((50, 2))
    running = np.ones(50, bool)
    running[7] = False  # a stopped agent keeps its state
    for _ in range(300):
        S = rng.normal(size=(50, 2))
        d = rng.normal(size=(50, 2))
        plain, out = laws.step(p, st, S, d, 1e-3)
        kernels.compiled().advance_rows(True, *p.kernel_args(), 1e-3, running, wk.z, wk.w,
                                        wk.zhat, wk.dh, S, d, u, est, wk.xi_hat, True,
                                        *kernels.idle_phi(50, 2))
        keep = plain.put(np.array([7]), st.take(np.array([7])))
        assert np.array_equal(wk.z, keep.z)
        if kind == "ad-dat":
            assert np.array_equal(wk.w, keep.w)
        if kind == "aa-dat":
            assert np.array_equal(wk.zhat, keep.zhat) and np.array_equal(wk.dh, keep.deltahat)
        assert np.array_equal(u, out.u)
        st = keep


def test_unknown_switch_lists_the_valid_ones():
    with pytest.raises(Exception, match=r"switch must be one of \['sat', 'sign', 'tanh'\]"):
        laws.switch("sigmoid")


def test_fresh_state_is_a_pure_function_of_seed_agent_incarnation():
    a = laws.fresh_z0(1, 6, 1, 2, 0.0, 1.0)
    assert np.array_equal(a, laws.fresh_z0(1, 6, 1, 2, 0.0, 1.0))
    assert not np.array_equal(a, laws.fresh_z0(1, 6, 2, 2, 0.0, 1.0))


def test_agent_and_injector_processes_do_not_load_numba():
    """They run the kernels as plain Python: numba and LLVM would add ~40 MB to each process."""
    import subprocess
    import sys

    code = ("import sys, agents.agent, injector.injector; "
            "print(sorted(m for m in ('numba', 'llvmlite', 'scipy') if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"
