"""Rough edges a new user hits: each bad input is one line with exit 2, each silent surprise
gets a warning."""

from __future__ import annotations

import pytest

from dat_mesh.cli.main import main
from tests.conftest import SCENARIOS

FIG4 = str(SCENARIOS / "fig4_ad_dat.toml")


def one_line_error(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    """Run the CLI in-process; it must exit 2 with exactly one line on stderr."""
    assert main(argv) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


@pytest.mark.parametrize("command", [["simulate", FIG4], ["run", FIG4],
                                     ["drill", "attack", FIG4, "--sim"]])
def test_duration_zero_is_rejected(capsys, tmp_path, command):
    out = tmp_path / "o"
    line = one_line_error(capsys, [*command, "--duration", "0", "--out", str(out), "--quiet"])
    assert "--duration = 0.0" in line and "positive" in line
    assert not out.exists()


def test_inject_bad_agent_list_is_one_line(capsys):
    line = one_line_error(capsys, ["inject", FIG4, "--run-id", "r", "--router",
                                   "tcp/127.0.0.1:9", "--agents", "x"])
    assert "--agents = 'x'" in line and "comma-separated" in line


def test_inject_without_a_live_run_says_no_run_answered(capsys):
    # nothing listens on this loopback port and no run "nobody" exists
    line = one_line_error(capsys, ["inject", FIG4, "--run-id", "nobody", "--router",
                                   "tcp/127.0.0.1:9", "--agents", "2", "--param", "value=1",
                                   "--duration", "1", "--wait", "0.5", "--insecure"])
    assert "no run answered" in line and "'nobody'" in line and "nothing was sent" in line


BASE = (SCENARIOS / "fig4_ad_dat.toml").read_text()
EDGES = "edges = [[1, 2], [1, 3], [2, 4], [3, 4], [4, 5], [4, 6], [5, 6]]"


def scenario_error(old: str, new: str) -> str:
    """The ScenarioError text of fig4 with ``old`` replaced by ``new`` (must be invalid)."""
    from dat_mesh.errors import ScenarioError
    from dat_mesh.spec.scenario import loads_scenario

    assert old in BASE
    with pytest.raises(ScenarioError) as ei:
        loads_scenario(BASE.replace(old, new, 1), source="s.toml")
    return str(ei.value)


@pytest.mark.parametrize("old, new, words", [
    ("duration = 30.0", "duration = 0.0004",
     "run.duration = 0.0004: expected at least one step of run.dt = 0.001 s (this duration "
     "gives 0 rounds)"),
    ("dt = 0.001", "dt = 1e-300", "run.dt = 1e-300: expected a step giving at most 9e+15 rounds"),
])
def test_zero_or_absurdly_many_rounds_name_the_field(old, new, words):
    assert words in scenario_error(old, new)


def test_zero_rounds_from_the_cli_is_one_line(capsys, tmp_path):
    line = one_line_error(capsys, ["simulate", FIG4, "--duration", "0.0004", "--quiet",
                                   "--out", str(tmp_path / "o")])
    assert "run.duration = 0.0004" in line


def test_a_recording_too_large_for_memory_is_refused_before_the_run(capsys, tmp_path):
    line = one_line_error(capsys, ["simulate", FIG4, "--set", "run.dt=1e-9", "--quiet",
                                   "--out", str(tmp_path / "o")])
    assert "run.record_every = 1" in line and "3e+10 rounds x 6 agents" in line


@pytest.mark.parametrize("new, words", [
    (EDGES.replace("[5, 6]]", "[5, 9]]"),
     "s.toml: network.edges = (5, 9): names agent 9, but the network has 6 agents; "
     "expected agent ids 1..6"),
    ("edges = [[1, 2], [3, 4], [5, 6]]",
     "s.toml: network.edges: the graph is disconnected: components [1, 2], [3, 4], [5, 6]; "
     "expected a connected graph"),
    (EDGES.replace("[5, 6]]", "[5, 5]]"), "network.edges = (5, 5): a self loop"),
    (EDGES.replace("[5, 6]]", "[6, 5]]").replace("[4, 6],", "[4, 6], [5, 6],"),
     "network.edges = (6, 5): listed twice"),
])
def test_graph_errors_name_the_field_and_the_edge_only(new, words):
    msg = scenario_error(EDGES, new)
    assert words in msg
    assert "(root)" not in msg and "fig4_ad_dat" not in msg and len(msg) < 160, msg


def test_misspelt_required_field_names_the_misspelling():
    msg = scenario_error("alpha = 8.5", "alpah = 8.5")
    assert "law.alpah = 8.5: unknown field alpah (did you mean alpha?)" in msg
    assert "None" not in msg


def test_unknown_field_far_from_any_gets_the_list_of_fields():
    msg = scenario_error("gamma = 0.75", "gamma = 0.75\nzzz = 1")
    assert "unknown field zzz;" in msg and "did you mean" not in msg
    assert "kind, alpha, gamma, switch, width, observer, eso" in msg




def injection_error(kind_table: str) -> str:
    """The error of fig4 with its injection replaced by ``kind_table`` (TOML lines)."""
    from dat_mesh.errors import ScenarioError
    from dat_mesh.spec.scenario import loads_scenario

    head = BASE[:BASE.index("[[injections]]")]
    tail = BASE[BASE.index("[expect]"):]
    with pytest.raises(ScenarioError) as ei:
        loads_scenario(f"{head}[[injections]]\n{kind_table}\n{tail}", source="s.toml")
    return str(ei.value)


HARMONIC = 'kind = "harmonic"\nA = [[0.0, 2.0], [-2.0, 0.0]]\nC = [[5.0, 0.0]]\n'


@pytest.mark.parametrize("table, words", [
    (HARMONIC + "xi0 = [nan, 0.27]", "injections[1].xi0 = [nan, 0.27]: expected finite numbers"),
    (HARMONIC + "xi0 = [inf, 0.27]", "injections[1].xi0 = [inf, 0.27]: expected finite numbers"),
    ('kind = "eq50"\na = nan\nb = 1.0\nc = 1.0', "injections[1].a = nan: expected finite"),
    ('kind = "eq50"\na = 1.0\nb = 1.0\nc = [1.0, inf]', "injections[1].c = [1.0, inf]: expected"),
    ('kind = "eq50"\na = 1.0\nb = 1.0\nc = -1.0', "injections[1].c = -1.0: expected c >= 0"),
    ('kind = "bias"\nvalue = -inf', "injections[1].value = -inf: expected finite numbers"),
    ('kind = "ramp"\nvalue = 1.0\nrise = 0.0', "injections[1].rise = 0.0: expected a rise time > 0"),
    ('kind = "ramp"\nvalue = 1.0\nrise = [1.0, -2.0]',
     "injections[1].rise = [1.0, -2.0]: expected a rise time > 0"),
    ('kind = "bias"', "injections[1].value = None: expected a value (injection kind 'bias' needs"),
])
def test_injection_parameters_are_validated_at_the_scenario(table, words):
    assert words in injection_error(table)


def test_inject_cli_rejects_a_flat_ramp(capsys):
    line = one_line_error(capsys, ["inject", FIG4, "--run-id", "r", "--router", "tcp/127.0.0.1:9",
                                   "--agents", "2", "--kind", "ramp", "--param", "value=1",
                                   "--param", "rise=0", "--wait", "0.5"])
    assert "injections[1].rise = 0" in line


def run_simulate(capsys, tmp_path, *args: str) -> tuple[int, str, dict]:
    """simulate in-process with --no-report; returns (exit status, stderr, summary.json)."""
    import json

    out = tmp_path / "run"
    rc = main(["simulate", *args, "--out", str(out), "--quiet", "--no-report"])
    return rc, capsys.readouterr().err, json.loads((out / "summary.json").read_text())


def test_euler_step_limit_of_the_papers_observer():
    from dat_mesh.spec.checks import observer_step_limits
    from tests.conftest import scenario

    name, lim, lam = observer_step_limits(scenario("fig4_ad_dat"))[0]
    assert name == "disturbance observer (A - K C)"
    assert lim == pytest.approx(0.02212, abs=1e-5) and lam.real == pytest.approx(-90.41, abs=0.01)


def test_unstable_observer_step_warns_before_and_after_the_run(capsys, tmp_path):
    rc, err, s = run_simulate(capsys, tmp_path, FIG4, "--set", "run.dt=0.025")
    assert rc == 0
    assert ("warning: the disturbance observer (A - K C) is unstable at run.dt = 0.025: forward "
            "Euler needs h < 0.02212") in err
    assert "warning: the tracking error is 1.22e+120: the state diverged" in err
    assert len(s["warnings"]) == 2


def test_exploding_error_of_an_expected_failure_is_not_a_quiet_pass(capsys, tmp_path):
    # the baseline DAT is expected to fail; with h just past 2/gamma its error grows to 1e59
    rc, err, s = run_simulate(capsys, tmp_path, str(SCENARIOS / "fig3_dat_disturbed.toml"),
                              "--set", "law.gamma=100", "--set", "run.dt=0.021")
    assert s["verdict"] == "pass" and s["tail_max_error"] > 1e50
    assert "the law's damping (z' = -gamma z) is unstable at run.dt = 0.021" in err
    assert "the verdict says nothing about tracking" in err


def test_a_sound_run_has_no_warnings(capsys, tmp_path):
    rc, err, s = run_simulate(capsys, tmp_path, FIG4, "--duration", "2")
    assert "warning" not in err and s["warnings"] == []


RING10 = """name = "ring10"
[run]
duration = 30.0
[network]
agents = 10
edges = [[1, 2], [2, 3], [3, 4], [4, 5], [5, 6], [6, 7], [7, 8], [8, 9], [9, 10], [10, 1]]
[law]
kind = "dat"
alpha = 8.5
gamma = 0.75
[signals]
preset = "random"
"""


def test_difference_period_of_the_shipped_signals():
    import math

    from dat_mesh.model import gains
    from tests.conftest import scenario

    fig4 = scenario("fig4_ad_dat")  # omega_i = (i + 1)/4: period 2 pi / 0.25
    assert gains.difference_period(fig4.reference_bank(), fig4.topology().edges) == (
        pytest.approx(8 * math.pi))
    uav = scenario("fig11_formation_ad_dat")  # the UGVs' common ramps cancel along edges
    assert gains.difference_period(uav.reference_bank(), uav.topology().edges) == (
        pytest.approx(20 * math.pi))
    from dat_mesh.spec.scenario import loads_scenario

    ring = loads_scenario(RING10)
    assert gains.difference_period(ring.reference_bank(), ring.topology().edges) is None


def test_alpha_bound_says_over_what_window_it_holds(capsys, tmp_path):
    import json

    ring = tmp_path / "ring10.toml"
    ring.write_text(RING10)
    assert main(["gains", str(ring), "--json"]) == 0
    short = json.loads(capsys.readouterr().out)
    assert short["bound_window"] == [0.0, 30.0] and not short["bound_holds_for_all_t"]
    assert "holds over t in [0, 30] only" in short["bound_window_note"]
    assert main(["gains", str(ring), "--json", "--horizon", "300"]) == 0
    long = json.loads(capsys.readouterr().out)
    assert long["bound_window"] == [0.0, 300.0]
    assert long["alpha_bound"] > short["alpha_bound"]  # the supremum over 30 s was too low
    assert main(["gains", FIG4]) == 0
    text = capsys.readouterr().out
    assert "0..25.13 (all t)" not in text and "0..30 (all t)" in text
    assert "the bound holds for all t" in text


def test_a_period_longer_than_the_horizon_is_sampled_whole(capsys):
    import json

    assert main(["gains", str(SCENARIOS / "fig11_formation_ad_dat.toml"), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["bound_holds_for_all_t"] and rep["bound_window"][1] == pytest.approx(62.83, 1e-3)


def test_expected_failure_reads_failed_as_expected(capsys, tmp_path):
    import json

    from dat_mesh.results.report import render_report

    out = tmp_path / "fig3"
    assert main(["simulate", str(SCENARIOS / "fig3_dat_disturbed.toml"), "--duration", "8",
                 "--set", "expect.tail=[5.0, 8.0]", "--set",
                 'events=[{"t": 4.0, "kind": "leave", "agents": [6]}]', "--out", str(out),
                 "--quiet", "--no-report"]) == 0
    text = capsys.readouterr().out
    s = json.loads((out / "summary.json").read_text())
    assert s["verdict"] == "pass" and not s["converged"]  # field names kept
    assert s["outcome"] == "failed as expected"
    assert "pass: failed as expected" in text and "False" not in text
    assert text.count("fails as expected") == 2  # both phases, none a bare "fail"
    page = render_report(out).html.read_text()
    assert ">pass: failed as expected</td>" in page
    assert page.count(">fails as expected</td>") == 2


def test_outcome_wording_of_all_four_cases():
    from dat_mesh.spec.metrics import outcome, phase_outcome

    assert outcome("track", True) == "tracked as expected"
    assert outcome("fail", False) == "failed as expected"
    assert outcome("track", False) == "did not track (expected to track)"
    assert outcome("fail", True) == "tracked (expected to fail)"
    assert phase_outcome("track", "fail") == "fails"
    assert phase_outcome("fail", "track") == "tracks (expected to fail)"


def realtime_summary(sent: dict[str, int], rounds: int = 3000, **extra: object) -> dict:
    return {"clock": "real-time", "rounds": rounds, "tail_max_error": 0.1, "per_agent": [],
            "messages": {a: {"est_out": n, "est_in": 2 * n} for a, n in sent.items()}, **extra}


def test_a_realtime_run_far_behind_is_warned_about():
    from dat_mesh.spec.checks import behind_warnings
    from tests.conftest import scenario

    sc = scenario("rt_dat_six")
    ok = {str(a): 2990 for a in range(1, 7)}
    assert behind_warnings(sc, realtime_summary(ok)) == []
    (w,) = behind_warnings(sc, realtime_summary({**ok, "3": 200}))
    assert "fell far behind real time (agent 3 sent 200 estimates in 3000 rounds)" in w
    assert "h = 0.005 s" in w
    # lock-step never falls behind; a restarted agent sends fewer by design
    assert behind_warnings(sc, {**realtime_summary({**ok, "3": 200}), "clock": "lock-step"}) == []
    assert behind_warnings(sc, realtime_summary({**ok, "3": 200}, restarts={"3": 1})) == []


def test_an_agent_that_a_scenario_event_stops_is_not_behind():
    from dat_mesh.spec.checks import behind_warnings
    from tests.conftest import scenario

    sc = scenario("fig6_crash_rt")
    crashed = sc.events[0].agents[0]
    sent = {str(a): 2990 for a in range(1, 7)} | {str(crashed): 100}
    assert behind_warnings(sc, realtime_summary(sent)) == []


def test_events_enacted_late_in_real_time_are_warned_about():
    from dat_mesh.spec.checks import late_event_warnings
    from tests.conftest import scenario

    sc = scenario("partition_drill")
    ev = [{"t": 2.0, "kind": "partition", "agents": [1], "t_enacted": 2.14},
          {"t": 5.0, "kind": "heal", "agents": [1], "t_enacted": 9.77}]
    (w,) = late_event_warnings(sc, realtime_summary({}, events=ev))
    assert "heal of [1] at 9.77 s, 4.77 s late" in w and "partition" not in w
    assert late_event_warnings(sc, realtime_summary({}, events=ev[:1])) == []
    assert late_event_warnings(sc, {**realtime_summary({}, events=ev), "clock": "lock-step"}) == []
    # a router restart takes effect seconds after it begins: judged by when it began
    restart = [{"t": 3.0, "kind": "router_restart", "agents": [], "t_begun": 3.01,
                "t_enacted": 4.65}]
    assert late_event_warnings(sc, realtime_summary({}, events=restart)) == []


def test_the_behind_warning_reaches_summary_json(tmp_path):
    import json

    from dat_mesh.cli.common import record_warnings
    from tests.conftest import scenario

    (tmp_path / "summary.json").write_text("{}")
    s = realtime_summary({"1": 2990, "2": 200})
    after = record_warnings(tmp_path, scenario("rt_dat_six"), s, [])
    assert len(after) == 1 and "agent 2 sent 200" in after[0]
    assert json.loads((tmp_path / "summary.json").read_text())["warnings"] == after


def _arguments_without_help(parser, path: str):
    import argparse

    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _arguments_without_help(sub, f"{path} {name}")
        elif not action.help:
            yield f"{path} {'/'.join(action.option_strings) or action.dest}"


def test_every_option_of_every_command_has_help():
    from dat_mesh.cli.main import build_parser

    missing = list(_arguments_without_help(build_parser(), "dat-mesh"))
    assert not missing, f"arguments without help: {missing}"


def test_version_comes_from_the_package_metadata(capsys):
    from importlib import metadata

    with pytest.raises(SystemExit) as ei:
        main(["--version"])
    assert ei.value.code == 0
    assert capsys.readouterr().out.strip() == f"dat-mesh {metadata.version('dat-mesh')}"


def test_make_says_what_it_installs_and_how_long_tests_take(tmp_path):
    import re
    import shutil
    import subprocess

    from tests.conftest import ROOT

    if shutil.which("make") is None:
        pytest.skip("make is not installed")
    # -n prints the recipe without running it; a missing VENV makes the setup recipe due
    venv = tmp_path / "venv"
    r = subprocess.run(["make", "-n", "-C", str(ROOT), "test", f"VENV={venv}"],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    install = next(i for i, x in enumerate(lines) if "pip install" in x and "-e" in x)
    assert any("couple of minutes" in x for x in lines[:install])
    # the suite's time as the README states it
    said = [m for x in lines[install:]
            if (m := re.search(r"\((\d+(?:-\d+)?) minutes on 2 quiet cores", x))]
    assert said, lines[install:]
    readme = " ".join((ROOT / "README.md").read_text().split())
    assert f"`make test` takes {said[0].group(1)} minutes on 2 quiet cores" in readme


def test_pyproject_license_is_an_spdx_string_with_a_setuptools_that_reads_it():
    import re
    import tomllib

    from tests.conftest import ROOT

    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert meta["project"]["license"] == "Apache-2.0"  # a table is deprecated by setuptools
    (req,) = [r for r in meta["build-system"]["requires"] if r.startswith("setuptools")]
    assert int(re.search(r">=(\d+)", req).group(1)) >= 77  # PEP 639 strings: setuptools 77


def _fake_run_summary() -> dict:
    per = {str(a): {"est_out": 30000, "est_in": 60000, "resent": 0} for a in range(1, 7)}
    return {"scenario": "fig6_leave_rejoin", "mode": "run", "clock": "lock-step", "law": "ad-dat",
            "rounds": 30000, "tail_window": [20.0, 30.0], "tail_max_error": 0.04426,
            "error_bound": 0.06, "settling_time": 15.55, "expected": "track", "converged": True,
            "verdict": "pass", "wall_seconds": 62.9, "run_id": "fig6_leave_rejoin-3f9a2c71d4",
            "messages": per, "drops": {}, "telemetry_gaps": {}, "rounds_per_second": 477.0,
            "recorded_messages": 1234567,
            "simulator": {"tail_max_error": 0.04426, "verdict": "pass", "max_abs_diff_x": 0.0},
            "phases": [{"start": 0.0, "end": 6.0, "live": [1, 2, 3, 4, 5, 6],
                        "components": [[1, 2, 3, 4, 5, 6]], "settling_time": 0.226,
                        "tail_max_error": 0.0398, "verdict": "track"},
                       {"start": 6.0, "end": 15.0, "live": [1, 2, 3, 5, 6],
                        "components": [[1, 2, 3], [5, 6]], "settling_time": 1.91,
                        "tail_max_error": 0.2343, "component_errors": [0.0675, 0.2343],
                        "verdict": "track", "split": True}]}


def test_titles_and_captions_are_not_wrapped_at_80_columns(monkeypatch):
    import io

    from rich.console import Console
    from rich.text import Text

    from dat_mesh import console as con
    from dat_mesh.cli.drill import drill_table
    from dat_mesh.results import tables

    narrow = Console(width=80, file=io.StringIO(), record=True)
    monkeypatch.setattr(con, "console", narrow)
    s = _fake_run_summary()
    run = {"law": "dat", "tail_max_error": 1.2, "error_bound": 0.06, "settling_time": None,
           "converged": False}
    drill = {"scenario": "fig8_aa_dat", "mode": "simulate", "baseline": run,
             "robust": {**run, "law": "aa-dat", "converged": True},
             "robust_tracks_where_baseline_fails": True}
    for table in (tables.verdict_table(s), tables.phase_table(s), tables.network_table(s),
                  drill_table(drill)):
        narrow.print(table)
        lines = [x.strip() for x in narrow.export_text().splitlines()]
        whole = [table.title, *str(table.caption or "").splitlines()]
        for piece in whole:
            plain = Text.from_markup(piece).plain
            assert plain in lines, f"{plain!r} wrapped: {lines}"
        assert max(map(len, narrow.export_text(clear=False).splitlines() or [""])) <= 80


def _networked_looking_run(tmp_path, injections: list[dict], adhoc: tuple[int, float, float]):
    """A simulated rt_dat_six run made to look like a networked one in which ``dat-mesh inject``
    put d = 2 on agent ``adhoc[0]`` over [adhoc[1], adhoc[2]) (what its telemetry records)."""
    import csv
    import json

    out = tmp_path / "run"
    assert main(["simulate", str(SCENARIOS / "rt_dat_six.toml"), "--duration", "4", "--out",
                 str(out), "--quiet", "--no-report"]) == 0
    s = json.loads((out / "summary.json").read_text())
    (out / "summary.json").write_text(json.dumps({**s, "mode": "run", "injections": injections}))
    rows = list(csv.reader((out / "trajectory.csv").open()))
    head = rows[0]
    ti, ai, di = head.index("t"), head.index("agent"), head.index("d_0")
    agent, t0, t1 = adhoc
    for r in rows[1:]:
        if int(r[ai]) == agent and t0 <= float(r[ti]) < t1:
            r[di] = "2.0"
    with (out / "trajectory.csv").open("w", newline="") as f:
        csv.writer(f).writerows(rows)
    return out


def test_adhoc_injections_get_a_band_in_the_report(tmp_path):
    from dat_mesh.results.report import adhoc_bands, load_run, render_report

    out = _networked_looking_run(tmp_path, [], (2, 1.0, 3.0))
    (band,) = adhoc_bands(load_run(out), load_run(out).summary)
    assert band.kind == "adhoc" and band.label == "dat-mesh inject on 2"
    assert band.start == pytest.approx(1.0) and band.stop == pytest.approx(3.0, abs=0.01)
    page = render_report(out).html.read_text()
    assert "ad hoc (dat-mesh inject)</td><td class=\"l\">2</td>" in page


def test_scenario_injections_are_not_taken_for_adhoc_ones(tmp_path):
    from dat_mesh.results.report import adhoc_bands, load_run

    window = [{"kind": "bias", "targets": [2], "start": 1.0, "stop": 3.0}]
    run = load_run(_networked_looking_run(tmp_path, window, (2, 1.0, 3.0)))
    assert adhoc_bands(run, run.summary) == []
    # a simulated run (no injections listed) is never searched for ad-hoc injections
    assert adhoc_bands(run, {**run.summary, "mode": "simulate"}) == []


def test_error_warning_for_a_tail_without_a_finite_error_but_not_for_an_interrupted_run():
    from dat_mesh.spec.checks import error_warnings
    from tests.conftest import scenario

    sc = scenario("fig3_dat_disturbed")
    (w,) = error_warnings(sc, {"tail_max_error": float("nan")})
    assert w.startswith("the tracking error is not finite: the state diverged")
    assert error_warnings(sc, {"tail_max_error": None, "interrupted": True}) == []
    assert error_warnings(sc, {"tail_max_error": 1.2}) == []


@pytest.mark.parametrize("old, new, words", [
    ("K = [18.5", "k = [18.5", "law.observer.k = [18.5, 18.5]: unknown field k (did you mean K?)"),
    ("xi0 = [", "xio = [", "injections[1].xio = [0.42073549240394825, 0.2701511529340699]: "
                           "unknown field xio (did you mean xi0?)"),
    ('name = "fig4', 'nmae = "fig4', "nmae = 'fig4_ad_dat': unknown field nmae (did you mean name?)"),
])
def test_misspellings_in_nested_tables_and_at_the_top_get_a_suggestion(old, new, words):
    assert words in scenario_error(old, new)


def test_network_table_shows_late_copies_apart_from_the_drops():
    """Re-sends crossing on the wire leave late copies in every healthy run: their own column,
    so that the drops column says something when it is not 0."""
    import io

    from rich.console import Console

    from dat_mesh.results import tables

    s = {"run_id": "r", "messages": {"1": {"est_out": 10, "est_in": 20, "resent": 2}},
         "drops": {"1": {"late": 7, "auth": 3}}, "telemetry_gaps": {"1": 0}, "rounds": 10}
    out = Console(width=120, file=io.StringIO(), record=True)
    out.print(tables.network_table(s))
    rows = [[c.strip() for c in line.strip().strip("│┃").split("│")]
            for line in out.export_text().splitlines() if "│" in line]
    row = next(r for r in rows if r[0] == "1")
    assert row[4] == "7" and row[5] == "auth=3", row


def test_a_duration_that_drops_events_says_which(capsys, tmp_path):
    rc, err, s = run_simulate(capsys, tmp_path, "fig6_leave_rejoin", "--duration", "4")
    assert rc == 0
    (w,) = [x for x in err.splitlines() if "warning" in x]
    assert ("2 events past the horizon (run.duration = 4 s) will not happen: events[1] leave "
            "of [6] at 6 s; events[2] rejoin of [6] at 15 s (to keep one, move it: --set "
            "'events[1].t=2')") in w
    assert s["warnings"] == [w.split("warning: ", 1)[1]]


def test_moving_an_event_with_set_drops_nothing(capsys, tmp_path):
    rc, err, s = run_simulate(capsys, tmp_path, "fig6_leave_rejoin", "--duration", "4",
                              "--set", "events[1].t=1.5", "--set", "events[2].t=3.0")
    assert rc == 0 and "warning" not in err and s["warnings"] == []
    assert [p["start"] for p in s["phases"]] == [0.0, 1.5, 3.0]


def test_set_takes_toml_values(capsys, tmp_path):
    rc, err, s = run_simulate(capsys, tmp_path, FIG4, "--duration", "1", "--set",
                              "law.switch=tanh", "--set", "law.width=0.01", "--set",
                              "events=[{t = 0.5, kind = 'leave', agents = [6]}]")
    assert rc == 0, err
    assert s["switch"] == "tanh" and s["width"] == 0.01
    assert [p["live"] for p in s["phases"]] == [[1, 2, 3, 4, 5, 6], [1, 2, 3, 4, 5]]


def test_a_bad_set_path_is_one_line(capsys, tmp_path):
    line = one_line_error(capsys, ["simulate", "fig6_leave_rejoin", "--set", "events.0.t=1.5",
                                   "--quiet", "--out", str(tmp_path / "o")])
    assert "events[1] is item 1" in line


def test_several_problems_are_reported_together(capsys, tmp_path):
    assert main(["simulate", FIG4, "--set", 'law.alpha="8"', "--set", "law.gamma=-1",
                 "--quiet", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err[0].endswith("2 problems") and err[0].startswith("dat-mesh simulate: error: ")
    assert err[1].strip().startswith("law.alpha = '8': expected a valid number")
    assert err[2].strip().startswith("law.gamma = -1: expected a number greater than 0")


def test_chaos_says_where_the_shortened_events_went(capsys):
    assert main(["chaos", "fig6_leave_rejoin", "--schedules", "1", "--json"]) == 0
    err = capsys.readouterr().err
    assert ("run.duration 30 s -> 0.2 s moves the events with it: leave of [6] at 6 s -> "
            "0.04 s; rejoin of [6] at 15 s -> 0.1 s") in err


def test_chaos_explain_is_refused_where_it_cannot_explain_before_any_schedule_runs(monkeypatch):
    from dat_mesh.sim import chaos

    def no_campaign(*_a, **_k):
        raise AssertionError("a campaign ran")

    monkeypatch.setattr(chaos, "campaign", no_campaign)
    monkeypatch.setattr(chaos, "replay", no_campaign)
    for argv, says in (
            (["fig4_ad_dat", "--schedules", "500", "--explain", "3"],
             "--explain needs a real-time scenario (it explains tail errors past the "
             "simulator's); fig4_ad_dat is lock-step"),
            (["rt_dat_six", "--explain", "-3"], "--explain -3: N must be >= 1"),
            (["rt_dat_six", "--replay", "62", "--explain", "2"],
             "--explain 2 explains a campaign's schedules, not a --replay")):
        with pytest.raises(SystemExit) as e:
            main(["chaos", *argv])
        assert says in str(e.value), (argv, str(e.value))


def lateness(ticks: int, steps: int, p50: float) -> dict:
    return {"ticks": float(ticks), "catchup_steps": float(steps), "p50": p50, "p99": 3 * p50}


def test_a_realtime_run_whose_ticks_were_mostly_catch_ups_warns_with_the_share():
    from dat_mesh.spec.checks import behind_warnings
    from tests.conftest import scenario

    sc = scenario("rt_dat_six")
    ok = {str(a): 790 for a in range(1, 7)}  # every agent sent its estimates ...
    late = {str(a): lateness(800, 480 + 40 * a, 0.015 + 0.003 * a) for a in range(1, 7)}
    (w,) = behind_warnings(sc, realtime_summary(ok, rounds=800, lateness=late))
    # ... but as the issue measured it: 60-80 % of 800 ticks were catch-ups, p50 15-30 ms
    assert ("the run fell behind real time: agents 1-6 took catch-up steps on 65-90% of their "
            "ticks (tick lateness p50 18-33 ms at h = 5 ms)") in w
    held = {str(a): lateness(800, 3, 0.0012) for a in range(1, 7)}  # a run that kept up
    assert behind_warnings(sc, realtime_summary(ok, rounds=800, lateness=held)) == []
    one = {**held, "4": lateness(800, 200, 0.006)}
    (w,) = behind_warnings(sc, realtime_summary(ok, rounds=800, lateness=one))
    assert "agent 4 took catch-up steps on 25% of its ticks (tick lateness p50 6 ms" in w
    assert behind_warnings(sc, {**realtime_summary(ok, rounds=800, lateness=late),
                                "clock": "lock-step"}) == []


@pytest.mark.network
@pytest.mark.realtime
@pytest.mark.timeout(180)
def test_a_realtime_run_that_cannot_keep_up_says_so(tmp_path, watch):
    """Six agents at h = 0.5 ms (2 kHz) on two cores: no machine here keeps that up (1 kHz
    needed catch-ups on 41 % of the ticks on a quiet one), so the warning must come."""
    from tests.netutil import run_cli, summary

    out = tmp_path / "rt"
    r = run_cli("run", "rt", "--duration", "1", "--set", "run.dt=0.0005", "--out", str(out),
                "--quiet", watch=watch)
    assert r.returncode == 0, r.stderr[-3000:]
    s = summary(out)
    (w,) = [x for x in s["warnings"] if "catch-up steps" in x]
    assert w in r.stderr and "of their ticks" in w and "at h = 0.5 ms" in w


def test_compare_warns_when_the_runs_differ_in_length(capsys, tmp_path):
    import json

    for d in ("0.5", "0.2"):
        assert main(["simulate", FIG4, "--duration", d, "--out", str(tmp_path / d), "--quiet",
                     "--no-report", "--json"]) == 0
    capsys.readouterr()
    assert main(["compare", str(tmp_path / "0.5"), str(tmp_path / "0.2"), "--no-plot",
                 "--json"]) == 0
    cap = capsys.readouterr()
    res = json.loads(cap.out)
    (w,) = res["warnings"]
    assert w == ("the runs differ in length (0.5: t = 0..0.499 s, 500 rounds; 0.2: t = "
                 "0..0.199 s, 200 rounds): compared over the 200 rounds both recorded, "
                 "t = 0..0.199 s, only")
    assert f"dat-mesh compare: warning: {w}" in cap.err
    assert main(["compare", str(tmp_path / "0.2"), str(tmp_path / "0.2"), "--no-plot",
                 "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["warnings"] == []
