import json
import subprocess
import sys

import numpy as np

from dat_mesh.results.output import read_trajectory
from tests.conftest import SCENARIOS


def run_cli(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "dat_mesh.cli.main", *args], capture_output=True,
                          text=True, timeout=timeout)


def test_simulate_writes_summary_and_trajectory(tmp_path):
    out = tmp_path / "run"
    r = run_cli("simulate", str(SCENARIOS / "fig8_aa_dat.toml"), "--out", str(out),
                "--duration", "4", "--quiet")
    assert r.returncode == 0, r.stderr
    s = json.loads((out / "summary.json").read_text())
    for key in ("scenario", "mode", "clock", "dt", "duration", "seed", "converged",
                "tail_max_error", "settling_time", "per_agent", "phases", "verdict"):
        assert key in s
    assert s["mode"] == "simulate" and s["clock"] == "lock-step" and s["duration"] == 4.0
    assert len(s["per_agent"]) == 6
    tr = read_trajectory(out / "trajectory.csv")
    assert tr["round"].size == 4000 * 6
    for col in ("t", "agent", "live", "x_0", "z_0", "phi_0", "u_0", "d_0", "deltahat_0", "xhat_0",
                "err"):
        assert col in tr
    np.testing.assert_allclose(tr["x_0"], tr["z_0"] + tr["phi_0"], atol=1e-12)
    assert "verdict" in r.stdout


def test_gains_json_states_the_papers_two_facts(tmp_path):
    r = run_cli("gains", str(SCENARIOS / "fig4_ad_dat.toml"), "--json")
    assert r.returncode == 0, r.stderr
    g = json.loads(r.stdout)
    assert 15.0 < g["alpha_bound"] < 15.6 and not g["alpha_satisfies_bound"]
    assert not g["lmi11"]["synthesis_as_stated"]["feasible"]
    assert "zero diagonal entry" in g["lmi11"]["synthesis_as_stated"]["reason"]
    assert g["lmi11"]["synthesis_weighted"]["feasible"]
    assert g["lmi11"]["synthesis_weighted"]["margin"] < 0
    r = run_cli("gains", str(SCENARIOS / "fig8_aa_dat.toml"), "--json")
    g = json.loads(r.stdout)
    assert g["lmi26"]["scenario_betas"]["feasible"]
    assert g["lmi26"]["scenario_betas"]["margin"] < 0


def test_bench_sim_prints_its_figures(tmp_path):
    r = run_cli("bench", "sim", "--sizes", "6", "200", "--budget", "0.2", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    res = json.loads((tmp_path / "bench.json").read_text())
    assert [row["n"] for row in res["sim"]] == [6, 200]
    assert all(row["agent_steps_per_s"] > 0 for row in res["sim"])
    assert "agent-steps/s" in r.stdout
    r = run_cli("bench", "nope")
    assert r.returncode == 2 and "unknown benchmark 'nope'" in r.stderr
