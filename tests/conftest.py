from __future__ import annotations

from pathlib import Path

import pytest

from dat_mesh.scenario import Scenario, load_scenario, with_overrides

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"


def scenario(name: str, **overrides: object) -> Scenario:
    sc = load_scenario(SCENARIOS / f"{name}.toml")
    return with_overrides(sc, **overrides) if overrides else sc


@pytest.fixture
def scen():
    return scenario


@pytest.fixture
def watch():
    """Every descendant process a test starts must be gone at its end (checked by PID)."""
    from tests.netutil import ProcessWatch

    w = ProcessWatch()
    yield w
    left = w.leftovers()
    w.kill_leftovers()
    assert not left, f"processes left behind: {left}"



# ------------------------------------------------------------------ runs shared by tests
#: `dat-mesh drill attack` runs that several tests read (each a pair of networked lock-step
#: runs, secure by default, peer mode): made once per session, by the first test that reads
#: one. What each test asserts of them is its own.
DRILLS = {
    # 4 s: the simulator gives tails of 1.22 (Fig. 3) and 0.031 (Fig. 4) over [3, 4]
    "fig4": ("fig4_ad_dat", {"run.duration": 4.0, "expect.tail": [3.0, 4.0]}),
    # h = 2 ms halves the rounds; the sign law's chattering grows with h, so the bound is 0.1
    # (the simulator: Fig. 7 tail 2.73, Fig. 8 0.070; the paper's h is tested in-process)
    "fig8": ("fig8_aa_dat", {"run.duration": 10.0, "run.dt": 0.002,
                             "expect.error_bound": 0.1, "expect.tail": [8.0, 10.0]}),
}


#: a drill is two runs: under two CPU burners the Fig. 8 pair takes minutes; the tests that
#: read one (and may be the first to, paying for it) carry ``READER_TIMEOUT``
DRILL_TIMEOUT = 360.0
READER_TIMEOUT = 420


def _drill(name: str, tmp_path_factory):
    import json

    from tests.netutil import ProcessWatch, run_cli, scenario_path

    figure, overrides = DRILLS[name]
    out = tmp_path_factory.mktemp(f"drill-{name}")
    sets = [a for k, v in overrides.items()
            for a in ("--set", f"{k}={json.dumps(v)}")]
    w = ProcessWatch()
    try:
        r = run_cli("drill", "attack", scenario_path(figure), *sets, "--out", str(out),
                    "--quiet", timeout=DRILL_TIMEOUT, watch=w)
    finally:
        left = w.leftovers()
        w.kill_leftovers()
    assert not left, f"processes left behind: {left}"
    assert r.returncode == 0, r.stderr[-3000:]
    d = json.loads((out / "drill.json").read_text())
    return {"drill": d, "scenario": scenario(figure, **overrides), "figure": figure,
            "processes": dict(w.seen)}


@pytest.fixture(scope="session")
def fig4_drill(tmp_path_factory):
    """Fig. 3 against Fig. 4 as networked runs (``DRILLS["fig4"]``)."""
    return _drill("fig4", tmp_path_factory)


@pytest.fixture(scope="session")
def fig8_drill(tmp_path_factory):
    """Fig. 7 against Fig. 8 as networked runs (``DRILLS["fig8"]``)."""
    return _drill("fig8", tmp_path_factory)
