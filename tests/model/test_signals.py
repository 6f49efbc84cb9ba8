import numpy as np
import pytest

from dat_mesh.model import signals as sig
from dat_mesh.spec.injection import dense, for_agent, resolve
from tests.conftest import scenario


def test_eq48_values():
    bank = sig.build_bank(sig.eq48_terms(), 1)
    t = np.linspace(0, 30, 301)
    phi = bank.value(t)[:, :, 0]
    for i in range(1, 7):
        a, w, psi = (i - 1) / 2 - 4, (i + 1) / 4, np.pi * i / 3 - np.pi
        f = np.sin if i <= 3 else np.cos
        np.testing.assert_allclose(phi[:, i - 1], a * f(w * t + psi), atol=1e-12)


def test_derivatives_match_finite_differences():
    bank = sig.build_bank(sig.ugv_terms(), 2)
    t = np.linspace(0.1, 20, 50)
    eps = 1e-6
    fd = (bank.value(t + eps) - bank.value(t - eps)) / (2 * eps)
    np.testing.assert_allclose(bank.derivative(t), fd, atol=1e-7)


def test_ugv_trajectory_phi1():
    bank = sig.build_bank(sig.ugv_terms(), 2)
    t = np.array([0.0, 3.0, 10.0])
    phi1 = bank.value(t)[:, 0, :]
    np.testing.assert_allclose(phi1[:, 0], np.sin(0.2 * t) + 0.75 * t + 2.0, atol=1e-12)
    np.testing.assert_allclose(phi1[:, 1], -np.sin(0.1 * t) + 0.4 * t + 1.0, atol=1e-12)


def test_exosystem_reproduces_eq49():
    exo = sig.Exosystem(np.array([[0.0, 2.0], [-2.0, 0.0]]), np.array([[5.0, 0.0]]))
    xi0 = np.array([0.5 * np.sin(1), 0.5 * np.cos(1)])
    t = np.linspace(0, 30, 3001)
    np.testing.assert_allclose(exo.value(t, xi0), sig.eq49(t), atol=1e-12)


def test_exosystem_defective_matrix_falls_back_to_expm():
    # A Jordan block: d = C expm(A t) xi0 = xi0[0] + t xi0[1] for C = [1, 0]
    exo = sig.Exosystem(np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[1.0, 0.0]]))
    t = np.array([0.0, 1.0, 2.5])
    np.testing.assert_allclose(exo.value(t, np.array([1.0, 2.0])), 1 + 2 * t, atol=1e-12)


def test_eq50_and_families_satisfy_assumption3():
    t = np.linspace(0, 60, 60001)
    par = {"a": np.array([[1.0]]), "b": np.array([[2.0]]), "c": np.array([[0.5]])}
    v = sig.fdia_value("eq50", t, par)[:, 0, 0]
    np.testing.assert_allclose(v, 1 - np.cos(2 * t) * np.exp(-0.5 * t))
    for kind, p in [
        ("eq50", par),
        ("ramp", {"value": np.array([[2.0]]), "rise": np.array([[3.0]])}),
        ("decaying", {"value": np.array([[1.0]]), "amp": np.array([[1.0]]),
                      "decay": np.array([[0.7]]), "omega": np.array([[3.0]]),
                      "phase": np.array([[0.0]])}),
        ("bias", {"value": np.array([[1.5]])}),
    ]:
        y = sig.fdia_value(kind, t, p)[:, 0, 0]
        dy = np.diff(y) / np.diff(t)
        assert np.all(np.isfinite(y)) and np.abs(y).max() < 10  # bounded
        assert np.sum(dy**2) * (t[1] - t[0]) < 100  # derivative in L2 (finite energy)
        assert abs(y[-1] - y[-1000]) < 1e-3  # tends to a constant


def test_single_instant_matches_chunk_bitwise():
    """The agent (one instant, its own row) and the simulator (a chunk, all rows) agree exactly."""
    sc = scenario("fig4_ad_dat")
    bank = sc.reference_bank()
    h = sc.run.dt
    ks = np.arange(0, 5000, 7)
    chunk = bank.value(ks * h)
    one = bank.subset([3])
    for j, k in enumerate(ks[:50]):
        assert np.array_equal(one.value(k * h)[0], chunk[j, 3])
    plan = resolve(sc)
    d_all = dense(plan, ks * h, 6, 1)
    for j, k in enumerate(ks[:50]):
        assert np.array_equal(for_agent(plan, 3, np.array([k * h]), 1)[0], d_all[j, 3])


def test_targets_random_subset_is_seeded():
    sc = scenario("fig8_aa_dat", **{"injections": [{"kind": "bias", "value": 1.0,
                                                    "targets": {"random": 2}}]})
    a = resolve(sc)[0].targets
    b = resolve(sc)[0].targets
    assert a.size == 2 and np.array_equal(a, b)


def test_phi_clock_tracks_the_exact_references_and_is_a_function_of_the_round():
    """Rotation between exact anchors stays within a few ulps of sin, and a round reached out
    of order (an agent joining late) has the same bits as the sequential one."""
    from dat_mesh.model import kernels
    from dat_mesh.model.signals import PhiClock

    for name in ("fig4_ad_dat", "fig11_formation_ad_dat"):
        sc = scenario(name)
        bank, h = sc.reference_bank(), sc.run.dt
        seq = PhiClock(bank, h, kernels.compiled())
        ks = np.arange(0, 3000)
        got = np.stack([seq(k) for k in ks])
        np.testing.assert_allclose(got, bank.value(ks * h), rtol=0, atol=1e-12)
        late = PhiClock(bank.subset([1]), h)  # plain Python, one agent
        for k in (0, 1, 255, 256, 257, 1000, 1001, 2999):
            assert np.array_equal(late(k)[0], got[k, 1])
        for k in range(1500, 1800):  # sequential again from there
            assert np.array_equal(late(k)[0], got[k, 1])
        for k in (1799, 1799, 1800, 1800):  # asked twice: the same bits, no re-anchoring
            assert np.array_equal(late(k)[0], got[k, 1])


def test_one_agents_clock_on_floats_has_the_phi_clocks_bits():
    """RowPhi (one agent on Python floats: what a real-time agent runs) gives PhiClock's
    bits in order, across anchors, out of order (a rejoin) and asked twice; polynomial
    references (the formation) too; a bank of several agents is refused."""
    from dat_mesh.errors import DatMeshError
    from dat_mesh.model.signals import PhiClock, RowPhi

    for name in ("fig4_ad_dat", "fig11_formation_ad_dat"):
        sc = scenario(name)
        h = sc.run.dt
        for i in range(sc.network.agents):
            bank = sc.reference_bank().subset([i])
            ref, row = PhiClock(bank, h), RowPhi(bank, h)
            z = np.random.default_rng(i).normal(size=(1, sc.signals.dim))
            for k in [*range(600), 1000, 1001, 5000, 5000, 5001, 300, 301, 2**20 + 3]:
                x, phi = ref.x_phi(k, z)
                xr, phr = row.x_phi(k, z[0].tolist())
                assert xr == x[0].tolist() and phr == phi[0].tolist()
    with pytest.raises(DatMeshError, match="one agent"):
        RowPhi(scenario("fig4_ad_dat").reference_bank(), 1e-3)
