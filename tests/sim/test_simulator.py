"""The simulator's two kernel sets: a small run takes the plain functions, a large one
numba's compilation of the same functions; both give the same bits."""

from __future__ import annotations

import numpy as np
import pytest

from dat_mesh.model import kernels
from dat_mesh.sim import simulator
from tests.conftest import SCENARIOS, scenario

NAMES = sorted(p.stem for p in SCENARIOS.glob("*.toml"))


@pytest.mark.parametrize("name", NAMES)
def test_plain_and_compiled_kernels_simulate_the_same_bits(name, monkeypatch):
    # every event of every scenario inside the horizon, at a coarser h: what matters is
    # that each membership transition, injection and law runs through both kernel sets
    sc = scenario(name)
    sc = scenario(name, **{"run.dt": max(sc.run.dt, 0.01)})
    # every shipped scenario at this h is a small run: a process that has not loaded the
    # compiled kernels runs it with the plain ones
    assert sc.n_rounds * sc.network.agents <= kernels.PLAIN_AGENT_ROUNDS
    monkeypatch.setattr(kernels, "for_size", lambda n: kernels.PLAIN)
    small = simulator.simulate(sc)
    monkeypatch.setattr(kernels, "for_size", lambda n: kernels.compiled())
    large = simulator.simulate(sc)
    for f in ("x", "z", "phi", "u", "d", "est", "xhat", "live", "running"):
        a, b = getattr(small, f, None), getattr(large, f, None)
        assert (a is None) == (b is None), f
        if a is not None:
            assert np.array_equal(a, b, equal_nan=True), f"{name}: {f} differs"


def test_the_kernels_follow_the_runs_size(monkeypatch):
    monkeypatch.setattr(kernels, "_compiled", None)  # a process that has not loaded them
    assert kernels.for_size(kernels.PLAIN_AGENT_ROUNDS) is kernels.PLAIN
    big = kernels.for_size(kernels.PLAIN_AGENT_ROUNDS + 1)
    assert big is kernels.compiled() and big is not kernels.PLAIN
    # loaded once, they serve every size: nothing is left to save
    assert kernels.for_size(10) is big
