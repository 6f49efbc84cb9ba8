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
     ["injections.0.stop = 2.0: expected a time after start (5)"]),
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
