"""Section V of the paper, reproduced by the reference simulator (h = 1 ms, 30 s)."""

import numpy as np
import pytest

from dat_mesh.model.signals import eq49
from dat_mesh.sim.simulator import simulate
from dat_mesh.spec import metrics
from tests.conftest import scenario


def tail_error(rec, a=20.0, b=30.0):
    sel = (rec.t >= a) & (rec.t <= b)
    return float(np.nanmax(rec.error()[sel]))


@pytest.fixture(scope="module")
def runs():
    names = ["fig3_dat_disturbed", "fig4_ad_dat", "fig6_leave_rejoin", "fig7_dat_fdia",
             "fig8_aa_dat", "fig11_formation_ad_dat", "fig13_formation_aa_dat"]
    return {n: (scenario(n), simulate(scenario(n))) for n in names}


def test_fig3_dat_fails_under_harmonic_disturbance(runs):
    _, rec = runs["fig3_dat_disturbed"]
    assert tail_error(rec) > 1.0


def test_fig4_ad_dat_tracks(runs):
    sc, rec = runs["fig4_ad_dat"]
    assert tail_error(rec) < 0.06
    v = metrics.judge(sc, rec.t, rec.error(), rec.live, rec.components)
    assert v["verdict"] == "pass" and v["converged"]


def test_fig5_disturbance_observer_tracks_eq49(runs):
    _, rec = runs["fig4_ad_dat"]
    after = rec.t >= 5.0
    d = eq49(rec.t[after])[:, None]
    # the injected signal is eq. 49
    np.testing.assert_allclose(rec.d[after, :, 0], np.broadcast_to(d, (d.shape[0], 6)), atol=1e-12)
    assert np.abs(rec.est[after, :, 0] - d).max() < 1e-3


def test_fig7_dat_fails_under_fdia(runs):
    _, rec = runs["fig7_dat_fdia"]
    assert tail_error(rec) > 2.0


def test_fig8_aa_dat_tracks_and_fig9_eso_errors_decay(runs):
    _, rec = runs["fig8_aa_dat"]
    assert tail_error(rec) < 0.06
    late = rec.t >= 20.0
    e_x = np.abs(rec.xhat - rec.x)[late].max()
    e_delta = np.abs(rec.est - rec.d)[late].max()
    assert e_x < 1e-2 and e_delta < 1e-2
    early = rec.t < 1.0
    assert np.abs(rec.est - rec.d)[early].max() > 0.1  # it had something to estimate


def test_fig6_leave_and_rejoin_without_reinitialisation(runs):
    sc, rec = runs["fig6_leave_rejoin"]
    err = rec.error()
    # agent 6 is out between 6 s and 15 s, and the five track their own centroid
    out = (rec.t >= 6.0) & (rec.t < 15.0)
    assert not rec.live[out, 5].any() and rec.live[out, :5].all()
    np.testing.assert_allclose(rec.target()[out, 0, 0], rec.phi[out, :5, 0].mean(axis=1))
    assert np.nanmax(err[(rec.t >= 12.0) & (rec.t < 15.0)]) < 0.06
    assert np.nanmax(err[rec.t >= 25.0]) < 0.06
    # the leave itself disturbs the five: the target jumps
    assert np.nanmax(err[(rec.t >= 6.0) & (rec.t < 6.1)]) > 0.1
    # agent 6's state was preserved while it was away
    k6, k15 = np.searchsorted(rec.t, [6.0, 15.0])
    assert rec.z[k6, 5, 0] == rec.z[k15 - 1, 5, 0]
    v = metrics.judge(sc, rec.t, err, rec.live, rec.components)
    assert [ph["verdict"] for ph in v["phases"]] == ["track", "track", "track"]
    assert [ph["live"] for ph in v["phases"]][1] == [1, 2, 3, 4, 5]


@pytest.mark.parametrize("name", ["fig11_formation_ad_dat", "fig13_formation_aa_dat"])
def test_formation_uavs_settle_on_the_rectangle(runs, name):
    sc, rec = runs[name]
    late = rec.t >= 20.0
    pos = rec.x + sc.offsets()[None]
    centroid = rec.phi.mean(axis=1, keepdims=True)
    np.testing.assert_array_less(np.abs(pos - centroid - sc.offsets()[None])[late], 0.1)
    # initial positions are the paper's
    np.testing.assert_allclose(pos[0], [[4.2, 3.8], [-2.0, 1.8], [-2.0, -1.0], [4.2, -1.5]])


def test_remark11_smoothing_sweep_beats_sign_by_2x():
    base = simulate(scenario("fig4_ad_dat"))
    sign_err = tail_error(base)
    table = []
    for width in (0.003, 0.01, 0.03, 0.1):
        rec = simulate(scenario("fig4_ad_dat", **{"law.switch": "tanh", "law.width": width}))
        table.append((width, tail_error(rec)))
    print("\nRemark 11 sweep (fig4, h = 1 ms): sign", f"{sign_err:.4f}",
          " ".join(f"tanh w={w}: {e:.4f}" for w, e in table))
    best = min(e for _, e in table)
    assert best * 2 <= sign_err
