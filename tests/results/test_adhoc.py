"""The ad-hoc injections of a run, from what its agents applied: the scenario's own
injections apart, agents injected together in one window, its rounds counted."""

from __future__ import annotations

import numpy as np

from dat_mesh.results.adhoc import adhoc_windows


def test_windows_of_applied_d_outside_the_scenarios_injections():
    h = 0.005
    t = np.arange(2000) * h  # 10 s
    agents = np.arange(1, 7)
    d = np.zeros((t.size, 6, 1))
    d[(t >= 1.0) & (t < 2.0), 0] = 0.3  # agent 1: the scenario's own injection
    on = (t >= 4.0) & (t < 6.0)
    d[on, 1] = 1.5  # agents 2 and 5: dat-mesh inject
    d[on & (t >= 4.1), 4] = 1.5  # its first sample came 0.1 s later: the same injection
    present = np.ones((t.size, 6), bool)
    gap = (t >= 5.0) & (t < 5.1)
    present[gap, 4] = False  # rows agent 5's record lacks: bridged, not counted
    scenario = [{"kind": "bias", "targets": [1], "start": 1.0, "stop": 2.0}]
    (w,) = adhoc_windows(t, agents, d, present, scenario)
    assert w["agents"] == [2, 5]
    assert abs(w["start"] - 4.0) < h / 2 and abs(w["stop"] - (6.0 - h)) < h / 2
    assert w["rounds"] == int(on.sum()) + int((on & (t >= 4.1) & ~gap).sum())
    # without the scenario's window, agent 1's is an ad-hoc one too
    assert [x["agents"] for x in adhoc_windows(t, agents, d, present, [])] == [[1], [2, 5]]
    assert adhoc_windows(t[:0], agents, d[:0], present[:0], scenario) == []
