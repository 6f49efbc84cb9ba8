"""The Python API: scenarios by name with overrides, simulate and run returning a typed
summary, the trajectory as arrays and the run directory; the README's sweep, run as printed."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import warnings

import numpy as np
import pytest

import dat_mesh
from dat_mesh.errors import DatMeshError, DatMeshWarning, ScenarioError
from dat_mesh.results.output import read_trajectory
from tests.conftest import ROOT


def test_import_dat_mesh_is_cheap_and_names_the_api():
    code = ("import sys, dat_mesh; names = dir(dat_mesh); "
            "print(sorted(m for m in ('dat_mesh.api', 'numpy', 'numba', 'scipy', 'pydantic') "
            "if m in sys.modules), 'simulate' in names and 'Scenario' in names)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.stdout.split() == ["[]", "True"], r.stderr
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        dat_mesh.nope  # noqa: B018


def test_scenario_load_with_dotted_and_nested_overrides():
    sc = dat_mesh.Scenario.load("fig4", law={"alpha": np.float64(10)}, **{"run.seed": np.int64(3)})
    assert (sc.law.alpha, sc.law.gamma, sc.run.seed, sc.name) == (10.0, 0.75, 3, "fig4_ad_dat")
    with pytest.raises(ScenarioError, match="law.alpha = 'x': expected a valid number"):
        dat_mesh.Scenario.load("fig4", law={"alpha": "x"})


def test_simulate_returns_typed_summary_and_arrays(tmp_path):
    r = dat_mesh.simulate("fig8", duration=2.0, out=tmp_path / "run")
    s = r.summary
    assert isinstance(s, dat_mesh.Summary) and s.mode == "simulate" and s.law == "aa-dat"
    assert s.rounds == 2000 and s.tail_window == pytest.approx((4 / 3, 2.0))
    assert s.passed == (s.verdict == "pass") and s.tracked == s.raw["converged"]
    assert isinstance(s.phases[0], dat_mesh.Phase) and s.phases[0].live == (1, 2, 3, 4, 5, 6)
    tr = r.trajectory
    assert tr.shape == (2000, 6, 1) and tr.t.shape == (2000,) and tr.live.all()
    np.testing.assert_allclose(tr.x, tr.z + tr.phi, atol=1e-12)
    assert np.nanmax(tr.err[tr.t >= 4 / 3]) == pytest.approx(s.tail_max_error)
    assert {"deltahat", "xhat"} <= set(tr.vectors) and "dhat" not in tr.vectors
    with pytest.raises(AttributeError, match="this run has no 'dhat'"):
        tr.dhat  # noqa: B018
    # the run directory is the CLI's: the same summary and trajectory
    assert r.dir == tmp_path / "run"
    on_disk = json.loads((r.dir / "summary.json").read_text())
    assert on_disk["tail_max_error"] == s.tail_max_error and on_disk["warnings"] == []
    cols = read_trajectory(r.dir / "trajectory.csv")
    back = dat_mesh.Trajectory.from_columns(cols)
    np.testing.assert_array_equal(back.x, tr.x)
    np.testing.assert_array_equal(back.deltahat, tr.deltahat)


def test_simulate_in_memory_writes_nothing(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    r = dat_mesh.simulate(dat_mesh.Scenario.load("fig4"), duration=0.5)
    assert r.dir is None and list(tmp_path.iterdir()) == []
    assert r.scenario.run.duration == 0.5


def test_to_pandas_and_to_xarray(tmp_path):
    r = dat_mesh.simulate("fig4", duration=0.5, out=tmp_path)
    df = r.to_pandas()
    csv = read_trajectory(tmp_path / "trajectory.csv")
    assert set(df.columns) == set(csv) and len(df) == 500 * 6
    np.testing.assert_array_equal(df["x_0"].to_numpy(), csv["x_0"])
    ds = r.to_xarray()
    assert dict(ds.sizes) == {"round": 500, "agent": 6, "component": 1}
    np.testing.assert_array_equal(ds["dhat"].values, r.trajectory.dhat)
    assert ds.attrs["scenario"] == "fig4_ad_dat" and ds["t"].values[-1] == pytest.approx(0.499)


def test_to_pandas_says_what_is_missing(monkeypatch):
    r = dat_mesh.simulate("fig4", duration=0.1)
    monkeypatch.setitem(sys.modules, "pandas", None)  # as where pandas is not installed
    with pytest.raises(DatMeshError, match=r"to_pandas\(\) needs pandas, which is not installed"):
        r.to_pandas()


def test_warnings_are_python_warnings_and_in_the_summary():
    with pytest.warns(DatMeshWarning, match="2 events past the horizon"):
        r = dat_mesh.simulate("fig6_leave_rejoin", duration=3.0)
    assert len(r.summary.warnings) == 1
    seen: list[str] = []
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a callback takes them: none is issued
        dat_mesh.simulate("fig6_leave_rejoin", duration=3.0, warn=seen.append)
    assert seen == list(r.summary.warnings)


def test_bad_arguments_are_errors():
    with pytest.raises(DatMeshError, match="duration = 0: expected a positive"):
        dat_mesh.simulate("fig4", duration=0)
    with pytest.raises(ScenarioError, match="names 3 shipped scenarios"):
        dat_mesh.simulate("fig6")


def test_run_forecast_for_long_runs_only():
    from dat_mesh.api import forecast_note, run_forecast

    fig4 = dat_mesh.Scenario.load("fig4")
    lo, hi = run_forecast(fig4)  # 30,000 lock-step rounds
    assert 40 < lo < hi < 400
    note = forecast_note(fig4)
    assert note is not None and "30,000 lock-step rounds" in note and "wall time" in note
    assert "`dat-mesh simulate` computes the same numbers" in note
    assert forecast_note(fig4.replace(**{"run.duration": 1.0})) is None
    rt = forecast_note(dat_mesh.Scenario.load("rt_dat_six"))
    assert rt is not None and "8 s of real time" in rt and "simulate" not in rt


def readme_sweep() -> str:
    """The README's notebook-style sweep: the python block of its Python API section."""
    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    sweeps = [b for b in blocks if "dat_mesh.simulate" in b and "alpha" in b]
    assert len(sweeps) == 1, f"the README has {len(sweeps)} sweeps"
    return sweeps[0]


def test_the_readme_sweep_runs_as_printed(tmp_path):
    """Run in its own interpreter, in an empty directory, exactly as a user pastes it."""
    code = readme_sweep()
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       cwd=tmp_path, timeout=240, env={**os.environ, "MPLBACKEND": "Agg"})
    assert r.returncode == 0, r.stderr[-3000:]
    rows = [line for line in r.stdout.splitlines() if line.startswith("alpha")]
    assert len(rows) == 10
    tails = [float(line.split()[-1]) for line in rows]
    # the paper's gains track for alpha from 4 up, and alpha = 2 is too small to beat d
    assert tails[0] > 0.5 and all(t < 0.1 for t in tails[1:])
    assert (tmp_path / "alpha_sweep.png").stat().st_size > 10_000


@pytest.mark.network
@pytest.mark.timeout(240)
def test_run_returns_the_networked_result_equal_to_the_simulator(tmp_path, watch):
    from dat_mesh.net.zconf import free_port

    port = free_port()
    # a sweep's value, as numpy gives it: the processes take it as the number it stands for
    r = dat_mesh.run("fig4", duration=0.3, out=tmp_path / "net", port=port,
                     law={"alpha": np.float32(9.5)})
    watch.scan()
    s = r.summary
    assert s.mode == "run" and s.rounds == 300 and not s.interrupted
    assert s.max_abs_diff_x == 0.0 and s.raw["security"]["mode"] == "mtls-acl"
    assert json.loads((tmp_path / "net" / "run.json").read_text())["endpoint"] == (
        f"tls/127.0.0.1:{port}")
    assert r.scenario.law.alpha == 9.5
    sim = dat_mesh.simulate("fig4", duration=0.3, law={"alpha": 9.5})
    assert r.trajectory.shape == sim.trajectory.shape
    np.testing.assert_array_equal(r.trajectory.x, sim.trajectory.x)
    np.testing.assert_array_equal(r.trajectory.dhat, sim.trajectory.dhat)
