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
