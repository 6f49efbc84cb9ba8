"""The live view opened by a real Foxglove client library: ``@foxglove/ws-protocol``'s
``FoxgloveClient`` (npm; the protocol library the Foxglove and Lichtblick apps are built on),
run by node against ``dat-mesh run --live``.

It subscribes to every channel, decodes every message by its channel's encoding, and the test
validates each against its channel's JSON Schema and checks the figures it saw against the
run's own trajectory and summary. A client offering only the older subprotocol name
``foxglove.websocket.v1`` is refused at the handshake (HTTP 400: foxglove-sdk's server speaks
``foxglove.sdk.v1``), which is what the README says older clients see.

Needs node and the npm packages ``@foxglove/ws-protocol`` and ``ws`` in
``$DAT_MESH_NPM_DIR/node_modules`` (default ``~/.cache/dat-mesh/npm``), where ``.ci/run`` puts
them; skipped, saying which is missing, where they are not.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from dat_mesh.engine.telemetry import AGENT_SAMPLE_EVERY
from dat_mesh.net.zconf import free_port
from dat_mesh.procs.supervisor import DELIVERY_BATCH
from dat_mesh.results.output import read_trajectory
from tests.conftest import ROOT
from tests.netutil import cli_argv, summary

CLIENT = Path(__file__).with_name("foxglove_ws_client.js")
NPM_DIR = Path(os.environ.get("DAT_MESH_NPM_DIR", Path.home() / ".cache" / "dat-mesh" / "npm"))
PACKAGES = ("@foxglove/ws-protocol", "ws")


def client_env() -> dict[str, str]:
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed (the Foxglove client test runs @foxglove/ws-protocol)")
    modules = NPM_DIR / "node_modules"
    missing = [p for p in PACKAGES if not (modules / p / "package.json").is_file()]
    if missing:
        pytest.skip(f"{', '.join(missing)} not installed in {modules}: .ci/run installs them "
                    f"(npm install --prefix {NPM_DIR} @foxglove/ws-protocol ws)")
    return {**os.environ, "NODE_PATH": str(modules)}


def lines(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]


def wait_for_live_view(proc: subprocess.Popen, port: int, timeout: float) -> str:
    """The run's stderr up to the line with the live view's URL."""
    assert proc.stderr is not None
    seen, deadline = "", time.monotonic() + timeout
    while f"live view: ws://127.0.0.1:{port}" not in seen:
        if proc.poll() is not None or time.monotonic() > deadline:
            pytest.fail(f"the run printed no live view (exit {proc.poll()}):\n{seen}")
        seen += proc.stderr.readline()
    return seen


@pytest.mark.network
@pytest.mark.timeout(420)
def test_a_foxglove_client_decodes_every_channel_and_sees_the_runs_figures(tmp_path, watch):
    env = client_env()
    port, out = free_port(), tmp_path / "live"
    url = f"ws://127.0.0.1:{port}"
    run = subprocess.Popen(cli_argv("run", "fig4", "--duration", "2", "--out", str(out),
                                    "--quiet", "--live", str(port)),
                           cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for_live_view(run, port, timeout=120)
        new = tmp_path / "sdk.jsonl"
        client = subprocess.Popen(["node", str(CLIENT), url, "foxglove.sdk.v1", "360", str(new)],
                                  env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True)
        old = subprocess.run(["node", str(CLIENT), url, "foxglove.websocket.v1", "60",
                              str(tmp_path / "old.jsonl")], env=env, capture_output=True,
                             text=True, timeout=90)
        watch.scan()
        _, err = run.communicate(timeout=360)
        assert run.returncode == 0, err[-3000:]
        c_out, c_err = client.communicate(timeout=60)  # it ends when the server closes
        assert client.returncode == 0, c_err + c_out
    finally:
        for p in (run, locals().get("client")):
            if p is not None and p.poll() is None:
                p.kill()
                p.communicate()

    # an older client offering only foxglove.websocket.v1: refused at the handshake
    assert old.returncode == 0, old.stderr
    assert lines(tmp_path / "old.jsonl") == [{"handshake": 400, "protocol": "foxglove.websocket.v1"}]

    got = lines(new)
    assert not [x for x in got if "error" in x or "timeout" in x], [
        x for x in got if "error" in x or "timeout" in x][:5]
    assert got[0] == {"open": "foxglove.sdk.v1"} and "serverInfo" in got[1]
    assert "close" in got[-1]
    channels = {x["channel"]["topic"]: x["channel"] for x in got if "channel" in x}
    with (out / "recording.mcap").open("rb") as f:
        recorded = {ch.topic for ch in make_reader(f).get_summary().channels.values()}
    # the live view serves what the supervisor takes while the run goes on (telemetry,
    # statuses, tokens, meta, commands) and the derived channels; the recording, written from
    # every process's record at the end, has the estimates and control messages besides
    unseen = {t.rsplit("/", 2)[-2] for t in recorded - set(channels)}
    assert set(channels) <= recorded and unseen <= {"est", "ctrl"}, (
        set(channels) - recorded, unseen)
    validators = {}
    for topic, ch in channels.items():
        assert ch["encoding"] == "json" and ch["schemaEncoding"] == "jsonschema", topic
        doc = json.loads(ch["schema"])
        jsonschema.Draft202012Validator.check_schema(doc)
        validators[topic] = jsonschema.Draft202012Validator(doc)
    messages = [x for x in got if "topic" in x]
    by_topic: dict[str, list[dict]] = {}
    for m in messages:
        errors = [e.message for e in validators[m["topic"]].iter_errors(m["message"])]
        assert not errors, (m["topic"], errors[:2])
        by_topic.setdefault(m["topic"], []).append(m["message"])
    print(f"\nlive view: {len(channels)} channels, {len(messages)} messages to the client")
    assert {"/derived/x", "/derived/error", "/derived/centroid"} <= set(by_topic)

    # the figures the client saw are the run's: x and the tracking error of each round it got
    s, tr = summary(out), read_trajectory(out / "trajectory.csv")
    assert not s["interrupted"] and s["simulator"]["max_abs_diff_x"] == 0.0
    agents = s["agents"]
    x = tr["x_0"].reshape(-1, agents)
    rounds = tr["round"].reshape(-1, agents)[:, 0].astype(int)
    assert (rounds == np.arange(rounds.size)).all()
    # The live view's frames carry each running agent's newest sampled row (tel/<i> is sampled
    # at most once per AGENT_SAMPLE_EVERY at each agent's own rounds, and the supervisor takes
    # them in batches of DELIVERY_BATCH), labelled the oldest of their rounds: each agent's x in
    # frame k is exactly its x at a round from k on, no further on than the rounds run in one
    # sample period and one batch (twice, at the run's mean rate, for a margin). Measured: up
    # to 36 rounds at 873 rounds/s, often the next frame's own round.
    near = int(2 * s["rounds_per_second"] * (AGENT_SAMPLE_EVERY + DELIVERY_BATCH)) + 8
    frames = by_topic["/derived/x"]
    at: dict[int, list[int]] = {}  # frame k -> the round each agent's value is from
    for m in frames:
        k = m["k"]
        at[k] = []
        for a in range(1, agents + 1):
            v = m["x"][f"a{a}"][0]
            r = [j for j in range(k, min(k + near, rounds.size)) if x[j, a - 1] == v]
            assert r, (k, a, v, near)
            at[k].append(r[0])
    # the tracking error of a frame is each agent's distance to the centroid of the frame's own
    # rows' references, which are of the rounds found above: exactly that, from the trajectory
    phi = tr["phi_0"].reshape(-1, agents)
    errors = by_topic["/derived/error"]
    # the client subscribes channel by channel: an error frame it got before its x channel's
    # subscription took hold has no x frame beside it, and that is only at the start
    assert all(m["k"] < min(at) for m in errors if m["k"] not in at), (min(at), [
        m["k"] for m in errors if m["k"] not in at][:5])
    for m in errors:
        if m["k"] not in at:
            continue
        rs = at[m["k"]]
        c = float(np.mean([phi[r, i] for i, r in enumerate(rs)]))
        for a in range(1, agents + 1):
            want = abs(float(x[rs[a - 1], a - 1]) - c)
            assert m["per_agent"][f"a{a}"] == pytest.approx(want, abs=1e-9), (m["k"], a)
    # and a frame's largest error is the run's own error at those rows, give or take how far
    # the frame's centroid (of rows of different rounds) is from each row's round's centroid:
    # by the triangle inequality, whatever the rounds the machine's load spread the rows over
    a, b = s["tail_window"]
    target = phi.mean(axis=1)
    tail = [m for m in errors if a <= m["t"] <= b and m["k"] in at]
    assert tail, "the client saw no round of the tail window"
    for m in tail:
        rs = at[m["k"]]
        assert m["max"] == pytest.approx(max(m["per_agent"].values()), abs=1e-12), m["k"]
        c = float(np.mean([phi[r, i] for i, r in enumerate(rs)]))
        skew = max(abs(float(target[r]) - c) for r in rs)
        assert m["max"] <= s["tail_max_error"] + skew + 1e-9, (m["k"], m["max"], skew)
