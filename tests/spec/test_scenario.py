"""Bad scenario files get an error naming the field, the value and what was expected."""

import subprocess
import sys
from pathlib import Path

import pytest

from dat_mesh.errors import ScenarioError
from dat_mesh.spec.scenario import load_scenario
from tests.conftest import SCENARIOS

BASE = (SCENARIOS / "fig4_ad_dat.toml").read_text()


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "bad.toml"
    p.write_text(text)
    return p


CASES = [
    ("disconnected graph",
     ("edges = [[1, 2], [1, 3], [2, 4], [3, 4], [4, 5], [4, 6], [5, 6]]",
      "edges = [[1, 2], [3, 4], [5, 6]]"),
     ["network.edges: the graph is disconnected: components [1, 2], [3, 4], [5, 6]"]),
    ("edge to a missing agent",
     ("[4, 6], [5, 6]]", "[4, 6], [5, 9]]"),
     ["network.edges = (5, 9): names agent 9, but the network has 6 agents"]),
    ("non-observable (A, C)",
     ('C = [[5.0, 0.0]]\nK', 'C = [[0.0, 0.0]]\nK'),
     ["law.observer.C = [[0.0, 0.0]]", "not observable", "Assumption 1"]),
    ("negative gain",
     ("alpha = 8.5", "alpha = -8.5"),
     ["law.alpha", "-8.5", "greater than or equal to 0"]),
    ("unknown law",
     ('kind = "ad-dat"', 'kind = "pid"'),
     ["law.kind", "'pid'", "must be one of ['dat', 'ad-dat', 'aa-dat']"]),
    ("missing field",
     ("gamma = 0.75\n", ""),
     ["law.gamma", "required"]),
    ("NaN",
     ("gamma = 0.75", "gamma = nan"),
     ["law.gamma", "nan", "finite"]),
    ("misspelt field",
     ("duration = 30.0", "duraton = 30.0"),
     ["run.duraton = 30.0: unknown field duraton (did you mean duration?)"]),
    ("wrong type",
     ("seed = 1", 'seed = "one"'),
     ["run.seed", "'one'", "integer"]),
    ("bad injection window",
     ('targets = "all"\nA', 'targets = "all"\nstart = 5.0\nstop = 2.0\nA'),
     ["injections[1].stop = 2.0: expected a time after start (5)"]),
]


@pytest.mark.parametrize("label, edit, words", CASES, ids=[c[0] for c in CASES])
def test_bad_scenario_names_field_value_and_expectation(tmp_path, label, edit, words):
    old, new = edit
    assert old in BASE, label
    p = write(tmp_path, BASE.replace(old, new, 1))
    with pytest.raises(ScenarioError) as ei:
        load_scenario(p)
    msg = str(ei.value)
    for w in words:
        assert w in msg, f"{label}: {w!r} not in {msg!r}"
    assert str(p) in msg


def test_invalid_toml(tmp_path):
    p = write(tmp_path, BASE + "\n[run\n")
    with pytest.raises(ScenarioError, match="valid TOML"):
        load_scenario(p)


def test_every_shipped_scenario_loads():
    files = sorted(SCENARIOS.glob("*.toml"))
    assert len(files) >= 7
    for f in files:
        load_scenario(f)


def test_cli_exits_2_without_traceback(tmp_path):
    p = write(tmp_path, BASE.replace("alpha = 8.5", "alpha = -8.5"))
    r = subprocess.run([sys.executable, "-m", "dat_mesh.cli.main", "simulate", str(p), "--out",
                        str(tmp_path / "o")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert "law.alpha = -8.5" in r.stderr
    assert not (tmp_path / "o").exists()


def scenario_text_error(*edits: tuple[str, str]) -> ScenarioError:
    from dat_mesh.spec.scenario import loads_scenario

    text = BASE
    for old, new in edits:
        assert old in text, old
        text = text.replace(old, new, 1)
    with pytest.raises(ScenarioError) as ei:
        loads_scenario(text, source="s.toml")
    return ei.value


def test_a_string_is_not_a_number():
    e = scenario_text_error(("gamma = 0.75", 'gamma = "0.75"'))
    assert str(e) == "s.toml: law.gamma = '0.75': expected a valid number"
    e = scenario_text_error(("seed = 1", "seed = 1.0"))  # an integer field takes no float
    assert "run.seed = 1.0: expected a valid integer" in str(e)


def test_a_sigmoid_switch_without_a_width_names_the_width():
    from dat_mesh.spec.scenario import with_overrides

    sc = load_scenario(SCENARIOS / "fig4_ad_dat.toml")
    with pytest.raises(ScenarioError) as e:
        with_overrides(sc, law={"switch": "tanh"})
    assert e.value.field == "law.width" and e.value.value == 0.0
    assert "a width > 0 for switch = 'tanh'" in str(e.value) and "law.width = 0.01" in str(e.value)
    assert with_overrides(sc, law={"switch": "tanh", "width": 0.01}).law.width == 0.01


def test_integers_are_floats_and_arrays_are_pairs():
    from dat_mesh.spec.scenario import loads_scenario

    sc = loads_scenario(BASE.replace("alpha = 8.5", "alpha = 9"))
    assert sc.law.alpha == 9.0 and isinstance(sc.law.alpha, float)
    assert sc.network.edges[0] == (1, 2)


def test_every_problem_of_the_fields_at_once():
    from dat_mesh.errors import ScenarioErrors

    e = scenario_text_error(("alpha = 8.5", "alpha = -8.5"), ("gamma = 0.75", 'gamma = "x"'),
                            ("seed = 1", "seed = true"))
    assert isinstance(e, ScenarioErrors) and len(e.errors) == 3
    lines = str(e).splitlines()
    assert lines[0] == "s.toml: 3 problems"
    assert lines[1:] == ["  run.seed = True: expected a valid integer",
                         "  law.alpha = -8.5: expected a number greater than or equal to 0",
                         "  law.gamma = 'x': expected a valid number"]


def test_every_problem_across_tables_at_once():
    e = scenario_text_error(("[4, 6], [5, 6]]", "[4, 6], [5, 9], [3, 3]]"))
    assert [x.field for x in e.errors] == ["network.edges", "network.edges"]
    assert "(5, 9): names agent 9" in str(e) and "(3, 3): a self loop" in str(e)


def test_field_errors_and_problems_across_tables_in_one_report():
    """A field error stops pydantic before the checks across sections; they run over the
    sections sound on their own, so one report names both (a bad step and an event naming an
    agent the network does not have), and a section that is not sound is not checked."""
    events = '\n[[events]]\nt = 1.0\nkind = "leave"\nagents = [7]\n'
    e = scenario_text_error(("seed = 1", "seed = true"), ('preset = "eq48"', f'preset = "eq48"{events}'))
    assert [x.field for x in e.errors] == ["run.seed", "events[1].agents"], str(e)
    assert "events[1].agents = [7]: expected agent ids in 1..6 (event at t = 1 names [7])" in str(e)
    # the network itself unsound: the agents an event names are not judged against it
    e = scenario_text_error(("agents = 6", "agents = 0"), ('preset = "eq48"', f'preset = "eq48"{events}'))
    assert [x.field for x in ([e] if not hasattr(e, "errors") else e.errors)] == ["network.agents"]


def test_paths_count_array_items_from_1():
    e = scenario_text_error(('targets = "all"\nA', 'targets = "all"\nstart = 5.0\nstop = 2.0\nA'))
    assert "injections[1].stop = 2.0" in str(e)
    two = BASE.replace('preset = "eq48"', "\n".join(
        f'[[signals.agent]]\nid = {i}\nterms = [{{kind = "sin", amp = 1.0, omega = {i}.0}}]'
        for i in range(1, 7)))
    from dat_mesh.spec.scenario import loads_scenario

    assert loads_scenario(two).signals.agent[1].id == 2
    with pytest.raises(ScenarioError) as ei:  # the second table is agent 2's: [2]
        loads_scenario(two.replace("amp = 1.0, omega = 2.0", 'amp = "1", omega = 2.0'))
    assert str(ei.value) == "signals.agent[2].terms[1].amp = '1': expected a valid number"


def test_a_missing_reference_signal_is_named():
    e = scenario_text_error(('preset = "eq48"', '[[signals.agent]]\nid = 1\nterms = []\n'
                             '[[signals.agent]]\nid = 3\nterms = []'))
    assert "no [[signals.agent]] table for agents [2, 4, 5, 6], whose reference would be 0" in str(e)
    e = scenario_text_error(('preset = "eq48"', '[[signals.agent]]\nid = 1\nterms = []\n'
                             '[[signals.agent]]\nid = 1\nterms = []'))
    assert "signals.agent[2].id = 1: expected one table per agent (signals.agent[1] is agent 1's" \
        in str(e)


def test_overrides_take_paths_into_arrays_and_tables_as_mappings():
    from dat_mesh.spec.scenario import Scenario, parse_set, with_overrides

    sc = load_scenario("fig6_leave_rejoin")
    moved = with_overrides(sc, **parse_set(["events[1].t=4.5"]))
    assert [e.t for e in moved.events] == [4.5, 15.0] and [e.t for e in sc.events] == [6.0, 15.0]
    s2 = Scenario.load("fig4", law={"alpha": 10}, **{"run.duration": 2})
    assert (s2.law.alpha, s2.law.gamma, s2.law.kind, s2.run.duration) == (10.0, 0.75, "ad-dat", 2.0)
    assert s2.replace(law={"alpha": 3}).law.alpha == 3.0 and s2.law.alpha == 10.0
    for argv, words in [
        (["events.0.t=1.5"], "events[1] is item 1"),
        (["events[3].t=1"], "events has 2 (give the whole array to add one"),
        (["events[1].t.x=1"], "events[1].t is not a table"),
        (["events[0].t=1"], "items counted from 1"),
    ]:
        with pytest.raises(ScenarioError) as ei:
            with_overrides(sc, **parse_set(argv))
        assert words in str(ei.value), str(ei.value)


@pytest.mark.parametrize("text, value", [
    ("5", 5), ('"tanh"', "tanh"), ("tanh", "tanh"), ("'tanh'", "tanh"), ("[1, 2]", [1, 2]),
    ('{"t": 1.5}', {"t": 1.5}), ("{t = 1.5, agents = [6]}", {"t": 1.5, "agents": [6]}),
    ('[{t = 1.5, kind = "leave", agents = [6]}]', [{"t": 1.5, "kind": "leave", "agents": [6]}]),
    ("true", True), ("inf", float("inf")),
])
def test_set_values_are_json_or_toml_or_a_bare_string(text, value):
    from dat_mesh.spec.scenario import parse_value

    assert parse_value(text) == value
