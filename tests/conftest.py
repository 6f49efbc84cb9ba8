from __future__ import annotations

from pathlib import Path

import pytest

from dat_mesh.spec.scenario import Scenario, load_scenario, with_overrides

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
    # 3 s: the simulator gives tails of 1.12 (Fig. 3) and 0.032 (Fig. 4) over [2, 3], and
    # |d-hat - d| under 4e-4 after 2 s (Fig. 5)
    "fig4": ("fig4_ad_dat", {"run.duration": 3.0, "expect.tail": [2.0, 3.0]}),
    # h = 2 ms halves the rounds; the sign law's chattering grows with h, so the bound is 0.1
    # (the simulator over [6, 7]: Fig. 7 tail 2.73, Fig. 8 0.092, ESO errors 2.4e-3 and
    # 7.6e-3; the paper's h and horizon are tested in-process)
    "fig8": ("fig8_aa_dat", {"run.duration": 7.0, "run.dt": 0.002,
                             "expect.error_bound": 0.1, "expect.tail": [6.0, 7.0]}),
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


#: real-time drills at h = 5 ms with the smooth switch of Remark 11 (the sign law chatters at
#: a real-time step). The bound judges the runtime's membership handling, not the scheduler
#: of a shared machine: the simulator's phases are 0.12-0.30; beside two CPU burners, runs
#: not judged starved ended phases at 0.3-1.01; a heal not carried out leaves 3-3.7.
RT_TANH = ["--set", "run.dt=0.005", "--set", 'law.switch="tanh"', "--set", "law.width=0.05",
           "--set", "expect.error_bound=1.5"]
#: a 10 s horizon: the phase after a heal at 5 s must judge tracking, not how long the links
#: take to come back on a loaded machine
RT_LONGER = ["--duration", "10", "--set", "expect.tail=[9.0, 10.0]"]
#: the partition drill in real time (agent 1's links cut at 2 s, healed at 5 s), read by the
#: application-level checks (tests/procs/test_drills.py) and as the reference of the same drill cut
#: at the packet level (tests/net/test_netfault.py)
RT_PARTITION = ["--clock", "real-time", *RT_TANH, *RT_LONGER]


@pytest.fixture(scope="session")
def rt_partition(tmp_path_factory):
    """scenarios/partition_drill.toml in real time (``RT_PARTITION``), made once per session
    (once more when the machine starved it: tests/netutil.run_realtime)."""
    from tests.netutil import ProcessWatch, run_realtime, scenario_path

    w = ProcessWatch()
    try:
        s = run_realtime(scenario_path("partition_drill"), *RT_PARTITION,
                         out=tmp_path_factory.mktemp("rt-partition") / "run", watch=w)
    finally:
        left = w.leftovers()
        w.kill_leftovers()
    assert not left, f"processes left behind: {left}"
    return s
