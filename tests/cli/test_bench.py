"""The benchmarks' figures are well-formed (no timing is asserted: the figures are printed)."""

from __future__ import annotations

import numpy as np
import pytest

from dat_mesh.cli import bench
from dat_mesh.errors import DatMeshError
from dat_mesh.results.runs import simulate_to_dir
from dat_mesh.sim.simulator import simulate
from tests.conftest import scenario


def test_a_run_equal_to_the_simulator_has_its_figures_and_no_drift(tmp_path):
    """The simulator's own run directory read as a run: the p99 error is the simulator's,
    within the max; sum(z) drifts by nothing, over every round (a crash and rejoin too)."""
    sc = scenario("fig6_crash_rt", **{"run.duration": 16.0, "expect.tail": [15.5, 16.0]})
    summary, rec = simulate_to_dir(sc, tmp_path / "run")
    run = bench.run_arrays(tmp_path / "run", sc.network.agents, sc.signals.dim)
    fig = bench.tracking_figures(sc, run, rec)
    assert fig["tail_p99_error"] == fig["sim_tail_p99_error"]
    assert 0 < fig["tail_p99_error"] <= summary["tail_max_error"]
    assert fig["zsum_drift"] == fig["zsum_drift_max"] == fig["zsum_drift_tail"] == 0.0
    assert fig["zsum_rounds_compared"] == sc.n_rounds


def test_a_bias_of_the_states_shows_as_drift_and_a_one_round_jolt_in_the_max_only(tmp_path):
    """A run whose agent 1 is moved by 0.3 from 3 s on drifts by 0.3; one round moved by
    2 in the tail sets the max, not the p99 (the two are told apart)."""
    sc = scenario("rt_dat_six", **{"run.duration": 6.0, "expect.tail": [3.0, 6.0]})
    rec = simulate(sc)
    simulate_to_dir(sc, tmp_path / "run")
    run = bench.run_arrays(tmp_path / "run", sc.network.agents, sc.signals.dim)
    k3 = int(3.0 / sc.run.dt)
    run["z"][k3:, 0, 0] += 0.3
    run["err"][k3 + 100, 2] = 2.0
    fig = bench.tracking_figures(sc, run, rec)
    assert fig["zsum_drift"] == pytest.approx(0.3) and fig["zsum_drift_tail"] == pytest.approx(0.3)
    run["z"][20, 1, 0] += 5.0  # one round's transient: the max, not the tail's median
    fig = bench.tracking_figures(sc, run, rec)
    assert fig["zsum_drift_max"] == pytest.approx(5.0) and fig["zsum_drift"] == pytest.approx(0.3)
    run["z"][20, 1, 0] -= 5.0
    assert abs(fig["tail_p99_error"] - fig["sim_tail_p99_error"]) < 1e-3  # the jolt was 2
    # rows that did not all arrive are left out of the comparison, not counted as drift
    run["z"][10, 4, 0] = np.nan
    assert bench.tracking_figures(sc, run, rec)["zsum_rounds_compared"] == sc.n_rounds - 1


def test_cpu_per_round_by_process_kind():
    cpu = {"agent 1": 1.0, "agent 2": 3.0, "injector": 0.5, "supervisor": 1.5}
    per = bench.cpu_per_round(cpu, 1000)
    assert per == {"agent": 2.0, "agents": 4.0, "injector": 0.5, "supervisor": 1.5, "all": 6.0}
    assert bench.cpu_per_round(cpu, 0) == {}


def test_realtime_rows_and_their_overrides(tmp_path):
    labels = {(r.scenario, r.h, r.compensate) for r in bench.RT_ROWS}
    for name in ("rt_dat_six", "fig6_crash_rt"):
        assert {(name, 0.005, True), (name, 0.005, False)} <= labels
    one_ms = [r for r in bench.RT_ROWS if r.h == 0.001]
    assert one_ms and all(scenario(r.scenario).injections for r in one_ms)  # + the injector
    for row in bench.RT_ROWS:
        sc = scenario(row.scenario, **bench.rt_overrides(row, None))
        assert sc.run.clock == "real-time" and sc.run.dt == row.h
        assert sc.run.compensate is row.compensate
    short = bench.rt_overrides(bench.RT_ROWS[0], 6.0)
    assert short["run.duration"] == 6.0 and short["expect.tail"] == [3.0, 6.0]
    with pytest.raises(DatMeshError, match="--runs 0"):
        bench.bench_realtime(tmp_path, runs=0)



def test_a_10000_agent_runs_meta_fits_its_limits_its_edges_counted_not_listed():
    """bench scale's 10,000 agents: meta/run (the scenario's text, 10,000 live ids, 20,000
    edges) was over the meta limits and every reader dropped it. Now the text and the ids fit,
    and past META_EDGES_MAX the edges are left to the scenario and counted. A small graph's
    meta still lists them."""
    from dat_mesh.engine.supervisor import META_EDGES_MAX, SupervisorCore
    from dat_mesh.protocol import wire

    sc = bench.large_scenario(10_000, 2)
    c = SupervisorCore(sc, "big")
    for a in range(1, 10_001):
        c.on_token(c.keys.alive_agent(a), True, 0.0)
    from dat_mesh.spec.scenario import dumps_toml

    text = dumps_toml(sc)  # as bench scale writes it: every edge spelt out
    assert len(text) > 256 * 1024
    key, m = c.meta(0.0, scenario_text=text, endpoint="e", overrides_json="{}")
    assert m.edges == [] and m.info["edges_omitted"] == len(sc.topology().edges) > META_EDGES_MAX
    back = wire.decode("meta", wire.encode(m))  # the hostile-first decoder every reader uses
    assert back.info["edges_omitted"] == m.info["edges_omitted"] and len(m.live) == 10_000
    small = SupervisorCore(scenario("fig4_ad_dat"), "small")
    for a in range(1, 7):
        small.on_token(small.keys.alive_agent(a), True, 0.0)
    _, m6 = small.meta(0.0, scenario_text="x", endpoint="e", overrides_json="{}")
    assert len(m6.edges) == len(scenario("fig4_ad_dat").topology().edges)
    assert m6.info["edges_omitted"] == 0
