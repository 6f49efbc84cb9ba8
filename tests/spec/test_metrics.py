"""An interrupted run's verdict: "interrupted" over the rounds it ran, not "fail"."""

from __future__ import annotations

import io
import math

import numpy as np
from rich.console import Console

from dat_mesh.results import tables
from dat_mesh.spec import metrics
from dat_mesh.spec.scenario import load_scenario
from tests.conftest import SCENARIOS


def cut_fig6(k_end: int) -> tuple[dict, dict]:
    """Fig. 6 (30 s, a leave at 6 s and a rejoin at 15 s, tail 20..30 s) judged over its first
    ``k_end`` rounds, and the fields :func:`metrics.interrupted` puts over that judgement."""
    sc = load_scenario(SCENARIOS / "fig6_leave_rejoin.toml")
    h = sc.run.dt
    t = np.arange(k_end) * h
    n = sc.network.agents
    err = np.full((k_end, n), 0.02)
    err[: int(2.0 / h)] = 1.0  # it settles at 2 s
    live = np.ones((k_end, n), bool)
    judged = metrics.judge(sc, t, err, live, [(0, [list(range(n))])])
    return judged, metrics.interrupted(sc, t, err, judged)


def test_an_interrupted_run_is_not_a_failed_one():
    judged, cut = cut_fig6(1026)
    assert judged["verdict"] == "fail" and math.isnan(judged["tail_max_error"])  # what it read
    assert cut["verdict"] == "interrupted"
    assert cut["outcome"] == ("interrupted at t = 1.025 s of 30 s (round 1026 of 30000); "
                              "largest error over its last 1.02 s 1")
    ran = cut["ran"]
    assert ran["rounds"] == 1026 and ran["window"] == [0.0, 1.025] and ran["max_error"] == 1.0
    # cut at 13 s: the last stretch is as long as the tail window (10 s) and had settled
    ran = cut_fig6(13000)[1]["ran"]
    assert math.isclose(ran["window"][0], 2.999) and ran["max_error"] == 0.02
    # the one phase it entered was cut short; phases it never reached are not listed
    assert [p["verdict"] for p in cut["phases"]] == ["interrupted"]
    assert metrics.phase_outcome("track", "interrupted") == "cut short"


def test_phases_the_run_finished_keep_their_verdicts():
    judged, cut = cut_fig6(8000)  # past the leave at 6 s, before the rejoin at 15 s
    assert [p["verdict"] for p in cut["phases"]] == ["track", "interrupted"]
    assert cut["phases"][0] == judged["phases"][0]


def test_the_verdict_table_reads_interrupted(tmp_path):
    judged, cut = cut_fig6(1026)
    s = {**judged, **cut, "scenario": "fig6", "mode": "run", "clock": "lock-step",
         "law": "ad-dat", "rounds": 1026, "wall_seconds": 3.0}
    out = Console(width=100, file=io.StringIO(), record=True)
    out.print(tables.verdict_table(s), tables.phase_table(s) or "")
    text = out.export_text(styles=False)
    assert "interrupted: interrupted at t = 1.025 s of 30 s" in text
    assert "fail" not in text
