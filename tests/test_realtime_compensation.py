"""Real processes on loopback: the real-time compensation (``run.compensate``, on by default)
and its first-order fill (``run.comp_ticks`` > 0, xdot on the wire) keep six agents
converging. Bounds are generous (the machine is shared); nothing is timed."""

from __future__ import annotations

import pytest

from tests.netutil import run_realtime, scenario_path

pytestmark = [pytest.mark.network, pytest.mark.realtime, pytest.mark.timeout(600)]


@pytest.mark.parametrize("sets", [(), ("run.comp_ticks=2",)], ids=["paired", "first-order"])
def test_compensated_realtime_run_converges(tmp_path, watch, sets):
    # the scenario's bound is 0.5 (the simulator: 0.12); under load 27 on 2 cores the runs gave
    # 0.47, so the test asks for tracking within twice that: a run that diverges is far off
    args = [scenario_path("rt_dat_six"), "--set", "run.duration=6", "--set", "expect.tail=[3.0, 6.0]",
            "--set", "expect.error_bound=1.0"]
    for kv in sets:
        args += ["--set", kv]
    s = run_realtime(*args, out=tmp_path / "rt", watch=watch)
    print("\ntail error", s["tail_max_error"], "simulator", s["simulator"]["tail_max_error"])
    assert s["verdict"] == "pass", s.get("verdict_reasons")
    assert s["tail_max_error"] < 1.0
    drops: dict[str, int] = {}
    for per in s["drops"].values():
        for reason, n in per.items():
            drops[reason] = drops.get(reason, 0) + n
    assert "derivative" not in drops and "non_finite" not in drops and "dimension" not in drops
