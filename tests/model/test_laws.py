"""Closed forms: the step function against exact solutions."""

import numpy as np
import pytest

from dat_mesh.model import laws
from dat_mesh.model.graph import random_sparse_graph
from dat_mesh.sim.simulator import simulate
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
    from dat_mesh.model import kernels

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


def _params(kind: str, s: int = 2) -> laws.LawParams:
    A = np.array([[0.0, 2.0], [-2.0, 0.0]])
    C = np.array([[5.0, 0.0]])
    K = np.array([18.5, 18.5])
    if s == 3:  # a general exosystem size: the kernels' loops, not the unrolled eq. 49 case
        A = np.array([[0.0, 2.0, 0.0], [-2.0, 0.0, 0.5], [0.0, -0.5, -0.1]])
        C = np.array([[5.0, 0.0, 1.0]])
        K = np.array([18.5, 18.5, 3.0])
    return laws.LawParams(kind, 8.5, 0.75, A=A, C=C, K=K, beta1=1.5, beta2=2.5)


@pytest.mark.parametrize("kind, s", [("dat", 2), ("ad-dat", 2), ("ad-dat", 3), ("aa-dat", 2)])
def test_compiled_law_equals_plain_law_bitwise(kind, s):
    from dat_mesh.model import kernels

    p = _params(kind, s)
    rng = np.random.default_rng(4)
    st = laws.initial_state(p, rng.uniform(-1, 1, (50, 2)))
    wk = laws.work_arrays(p, laws.LawState(*(None if a is None else a.copy()
                                              for a in st.arrays())))
    u, est = np.empty((50, 2)), np.empty((50, 2))
    xi = np.zeros(max(1, p.s))
    running = np.ones(50, bool)
    running[7] = False  # a stopped agent keeps its state
    for _ in range(300):
        S = rng.normal(size=(50, 2))
        d = rng.normal(size=(50, 2))
        plain, out = laws.step(p, st, S, d, 1e-3)
        kernels.compiled().step_rows(p.law.code, p.gains, wk, kernels.RoundIO(S, d, u, est),
                                     running, 1e-3, True, xi)
        keep = plain.put(np.array([7]), st.take(np.array([7])))
        assert np.array_equal(wk.z, keep.z)
        if kind == "ad-dat":
            assert np.array_equal(wk.w, keep.w)
        if kind == "aa-dat":
            assert np.array_equal(wk.zhat, keep.zhat) and np.array_equal(wk.dh, keep.deltahat)
        assert np.array_equal(u, out.u)
        if out.est is not None:
            assert np.array_equal(est, out.est)
        st = keep


@pytest.mark.parametrize("kind, s", [("dat", 2), ("ad-dat", 2), ("ad-dat", 3), ("aa-dat", 2)])
@pytest.mark.parametrize("p_dim", [1, 2])
def test_one_agents_step_on_floats_equals_the_array_step_bitwise(kind, s, p_dim):
    """laws.step_row (one agent, Python floats: what a real-time agent runs) has the bits of
    laws.step (the kernels on arrays), round after round, and says when a value is not
    finite."""
    p = _params(kind, s)
    rng = np.random.default_rng(7)
    st = laws.initial_state(p, rng.uniform(-1, 1, (1, p_dim)))
    if st.w is not None:
        st = laws.LawState(st.z, rng.normal(size=st.w.shape))
    if st.zhat is not None:
        st = laws.LawState(st.z, None, rng.normal(size=(1, p_dim)), rng.normal(size=(1, p_dim)))
    for _ in range(200):
        S = rng.choice([-2.0, -0.5, 0.0, 1.0, 3.0], size=p_dim).tolist()
        d = rng.normal(size=p_dim).tolist()
        ref, out = laws.step(p, st, np.array([S]), np.array([d]), 1e-3)
        new, u, est, finite = laws.step_row(p, st, S, d, 1e-3)
        assert finite
        for a, b in zip(ref.arrays(), new.arrays(), strict=True):
            assert (a is None and b is None) or (a is not None and b is not None
                                                 and np.array_equal(a, b))
        assert u == out.u[0].tolist()
        assert (est is None) == (out.est is None)
        if est is not None and out.est is not None:
            assert est == out.est[0].tolist()
        st = new
    _, _, _, finite = laws.step_row(p, st, [float("nan")] * p_dim, [0.0] * p_dim, 1e-3)
    assert not finite


@pytest.mark.parametrize("kind", ["dat", "ad-dat", "aa-dat"])
def test_compiled_fused_pass_equals_plain_law_then_references_bitwise(kind):
    """The simulator's one pass (law, then phi and x of the next round) has the bits of an
    agent's two plain steps: laws.step, then PhiClock; round 256 and a late start included."""
    from dat_mesh.model import kernels
    from dat_mesh.model.signals import PhiClock

    sc = scenario("fig11_formation_ad_dat")  # two dimensions, two sinusoids per agent
    bank, h, n = sc.reference_bank(), sc.run.dt, sc.network.agents
    p = _params(kind)
    rng = np.random.default_rng(5)
    st = laws.initial_state(p, rng.uniform(-1, 1, (n, 2)))
    wk = laws.work_arrays(p, laws.LawState(*(None if a is None else a.copy()
                                              for a in st.arrays())))
    fused, plain = PhiClock(bank, h, kernels.compiled()), PhiClock(bank, h)
    phi, x = np.empty((n, 2)), np.empty((n, 2))
    u, est, xi = np.empty((n, 2)), np.empty((n, 2)), np.zeros(2)
    running = np.ones(n, bool)
    running[2] = False
    rot = fused.rotor()
    k0 = 200
    fused.into(k0, wk.z, phi, x)  # anchors the rotor at a round reached out of order
    for k in range(k0, k0 + 120):
        S = np.where(rng.random((n, 2)) < 0.5, 1.0, -1.0)
        d = rng.normal(size=(n, 2))
        S_plain = S.copy()
        kernels.compiled().advance_rows(p.law.code, p.gains, wk, kernels.RoundIO(S, d, u, est),
                                        running, h, True, xi, rot, k + 1, False,
                                        kernels.Frame(phi, x))
        assert not S.any()  # cleared as read, for the next coupling pass
        new, out = laws.step(p, st, S_plain, d, h)
        st = new.put(np.array([2]), st.take(np.array([2])))
        x_plain, phi_plain = plain.x_phi(k + 1, st.z)
        assert np.array_equal(wk.z, st.z) and np.array_equal(u, out.u)
        assert np.array_equal(phi, phi_plain) and np.array_equal(x, x_plain)


def test_the_registry_resolves_every_law_and_lists_the_valid_ones():
    from dat_mesh.model import kernels

    assert list(laws.LAWS) == ["dat", "ad-dat", "aa-dat"]
    assert [laws.lookup(k).code for k in laws.LAWS] == [kernels.DAT, kernels.AD_DAT,
                                                         kernels.AA_DAT]
    assert laws.lookup("ad-dat").observer == "dobc" and laws.lookup("aa-dat").observer == "eso"
    with pytest.raises(Exception, match=r"law must be one of \['dat', 'ad-dat', 'aa-dat'\], "
                                        r"got 'pid'"):
        laws.lookup("pid")
    with pytest.raises(Exception, match="law.kind"):
        scenario("fig4_ad_dat", **{"law.kind": "pid"})


def test_unknown_switch_lists_the_valid_ones():
    with pytest.raises(Exception, match=r"switch must be one of \['sat', 'sign', 'tanh'\]"):
        laws.switch("sigmoid")


def test_fresh_state_is_a_pure_function_of_seed_agent_incarnation():
    a = laws.fresh_z0(1, 6, 1, 2, 0.0, 1.0)
    assert np.array_equal(a, laws.fresh_z0(1, 6, 1, 2, 0.0, 1.0))
    assert not np.array_equal(a, laws.fresh_z0(1, 6, 2, 2, 0.0, 1.0))


@pytest.mark.parametrize("sw, width", [(0, 0.0), (1, 0.05), (2, 0.1)])
def test_coupling_row_has_the_array_paths_bits(sw, width):
    """laws.coupling_row (Python floats: what a lock-step agent runs each round) gives the bits
    of coupling_from_neighbours, which runs the simulator's edge kernel: neighbours below and
    above, in order or not, ties with x_i (sigma(0)), dimensions 1-3."""
    rng = np.random.default_rng(7)
    for _ in range(2000):
        p, m, me = int(rng.integers(1, 4)), int(rng.integers(0, 7)), int(rng.integers(0, 10))
        ids = [int(j) for j in rng.choice([j for j in range(12) if j != me], m, replace=False)]
        if rng.random() < 0.7:
            ids.sort()
        x = np.round(rng.uniform(-5, 5, p), int(rng.integers(1, 8)))
        nbrs = [np.where(rng.random(p) < 0.3, x, rng.uniform(-5, 5, p)) for _ in ids]
        want = laws.coupling_from_neighbours(x, nbrs, sw, width, me, ids)
        got = laws.coupling_row(x.tolist(), [v.tolist() for v in nbrs], sw, width, me, ids)
        assert np.array(got).tobytes() == want.tobytes()
