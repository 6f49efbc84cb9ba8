"""``dat-mesh inject`` as docs/drills.md tells it: a shipped real-time scenario open to it, a
run whose router port is pinned and whose endpoint is printed at the start, an injection given
at once that waits for the run's clock, into two named agents that only those agents apply,
and the window as they applied it in the run's summary."""

from __future__ import annotations

import json
import os
import re
import subprocess
import time

import numpy as np
import pytest

from dat_mesh.cli.main import main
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
    # the user's credentials (a run's own are deleted from disk once its processes hold them)
    creds, port, out = tmp_path / "creds", free_port(), tmp_path / "rt-demo"
    assert main(["creds", "rt", "--run-id", "rt-demo", "--out", str(creds)]) == 0
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    # 9 s, not the docs' 60: inject's 2 s start as soon as the run's clock does, and a
    # loaded machine takes a few seconds to start it
    run = subprocess.Popen(cli_argv("run", "rt", "--duration", "9", "--port", str(port),
                                    "--creds", str(creds), "--out", str(out), "--quiet"),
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
        # given at once: inject waits for the run's clock before it sends anything
        inj = subprocess.run(cli_argv("inject", "rt", "--run-id", "rt-demo", "--router",
                                      f"tls/127.0.0.1:{port}", "--identity",
                                      str(creds / "inject"), "--agents", "2,5",
                                      "--kind", "bias", "--param", "value=1.5", "--duration",
                                      "2", "--wait", "60"),
                             capture_output=True, text=True, cwd=ROOT, env=env, timeout=120)
        watch.scan()
        assert inj.returncode == 0, inj.stderr
        print(inj.stdout)
        assert "'s clock is at t = " in inj.stderr
        said = re.match(r"sent (\d+) control samples to agents 2,5 over run time "
                        r"([\d.]+)\.\.([\d.]+) s\n", inj.stdout)
        assert said, inj.stdout
        t0, t1 = float(said[2]), float(said[3])
        assert int(said[1]) > 0 and 1.9 <= t1 - t0 <= 4.0
        # what the agents applied, from their sampled telemetry (at most 30 rows a second)
        applied = {int(m[1]): (int(m[2]), int(m[3]), m[4]) for m in re.finditer(
            r"  agent (\d): applied a nonzero d in (\d+) of (\d+) sampled rows of that "
            r"window; last d = \[(.*)\]", inj.stdout)}
        assert set(applied) == {2, 5}, inj.stdout
        for a, (on, rows, last) in applied.items():
            # the first rows may precede the first sample's arrival (a busy machine's delay)
            assert rows > 0 and on >= rows // 2 and float(last) in (0.0, 1.5), (a, inj.stdout)
        assert "adhoc_injections" in inj.stdout.splitlines()[-1]
        console, err = run.communicate(timeout=90)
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
        assert span.max() - span.min() <= 2.5  # the injection's 2 s (and a sample's validity)
    # the summary and the console list the window as the agents applied it
    (w,) = json.loads((out / "summary.json").read_text())["adhoc_injections"]
    assert w["agents"] == [2, 5] and w["rounds"] == took[2].size + took[5].size
    assert t0 - 0.5 <= w["start"] <= w["stop"] <= t1 + 0.5
    assert "ad hoc injection (dat-mesh inject): agents 2,5 applied it over t = " in console
    assert (creds / "inject" / "key.pem").exists()  # the user's credentials are theirs
