"""``dat-mesh inject`` as docs/drills.md tells it: a shipped real-time scenario open to it, a
run whose router port is pinned and whose endpoint is printed at the start, and an injection
into two named agents that only those agents apply."""

from __future__ import annotations

import json
import os
import subprocess
import time

import numpy as np
import pytest

from dat_mesh.net.zconf import free_port
from dat_mesh.results.output import read_trajectory
from dat_mesh.spec.scenario import load_scenario
from tests.conftest import ROOT
from tests.netutil import cli_argv


def test_a_shipped_realtime_scenario_is_open_to_inject():
    from dat_mesh.spec.injection import injectable

    sc = load_scenario("rt")
    assert sc.run.clock == "real-time" and not sc.injections
    assert injectable(sc) == set(range(1, sc.network.agents + 1))


@pytest.mark.network
@pytest.mark.realtime
@pytest.mark.timeout(180)
def test_inject_into_a_live_run_as_the_docs_say(tmp_path, watch):
    port, out = free_port(), tmp_path / "rt-demo"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    run = subprocess.Popen(cli_argv("run", "rt", "--duration", "25", "--port", str(port),
                                    "--run-id", "rt-demo", "--out", str(out), "--quiet"),
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                           env=env)
    try:
        # the run says where it is before anything else of it happens
        first = ""
        deadline = time.monotonic() + 60
        while "run rt-demo on" not in first and time.monotonic() < deadline:
            first += run.stderr.readline()
            watch.scan()
        assert f"run rt-demo on tls/127.0.0.1:{port}" in first, first
        assert json.loads((out / "run.json").read_text())["endpoint"] == f"tls/127.0.0.1:{port}"
        time.sleep(3.0)  # the docs: once the run has started
        inj = subprocess.run(cli_argv("inject", "rt", "--run-id", "rt-demo", "--router",
                                      f"tls/127.0.0.1:{port}", "--identity",
                                      str(out / "creds" / "inject"), "--agents", "2,5",
                                      "--kind", "bias", "--param", "value=1.5", "--duration",
                                      "3", "--wait", "30"),
                             capture_output=True, text=True, cwd=ROOT, env=env, timeout=90)
        watch.scan()
        assert inj.returncode == 0, inj.stderr
        assert inj.stdout.startswith("sent ") and "control samples" in inj.stdout
        _, err = run.communicate(timeout=90)
        assert run.returncode == 0, err[-3000:]
    finally:
        if run.poll() is None:
            run.kill()
            run.communicate()
    tr = read_trajectory(out / "trajectory.csv")
    took = {a: np.flatnonzero((tr["agent"] == a) & (tr["d_0"] != 0)) for a in range(1, 7)}
    assert [a for a, rows in took.items() if rows.size] == [2, 5], {a: r.size for a, r in
                                                                   took.items()}
    for a in (2, 5):
        assert set(tr["d_0"][took[a]]) == {1.5}
        span = tr["t"][took[a]]
        assert span.max() - span.min() <= 3.5  # the injection's 3 s (and a sample's validity)
