"""Networked runs: real processes on a real Zenoh router on loopback, against the simulator."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import psutil
import pytest

from dat_mesh.results.output import read_trajectory
from dat_mesh.results.recorder import iter_messages
from dat_mesh.results.runs import simulate_to_dir
from tests.conftest import READER_TIMEOUT, ROOT, scenario
from tests.netutil import cli_argv, run_cli, run_realtime, scenario_path, started, summary

pytestmark = [pytest.mark.network, pytest.mark.timeout(300)]



def assert_equal_to_simulator(out, sc, tmp_path, cols=("x_0", "z_0")):
    simulate_to_dir(sc, tmp_path / "sim")
    net = read_trajectory(out / "trajectory.csv")
    sim = read_trajectory(tmp_path / "sim" / "trajectory.csv")
    assert net["round"].size == sim["round"].size == sc.n_rounds * sc.network.agents
    np.testing.assert_array_equal(net["round"], sim["round"])
    np.testing.assert_array_equal(net["agent"], sim["agent"])
    for c in cols:
        assert np.isfinite(net[c]).all(), c
        err = np.abs(net[c] - sim[c]).max()
        assert err <= 1e-9, f"{c}: max |net - sim| = {err:g}"


@pytest.mark.parametrize("drill, cols", [
    pytest.param("fig4_drill", ("x_0", "z_0", "dhat_0", "u_0", "d_0")),
    pytest.param("fig8_drill", ("x_0", "z_0", "deltahat_0", "xhat_0", "u_0", "d_0")),
])
@pytest.mark.timeout(READER_TIMEOUT)
def test_lockstep_equals_simulator(request, tmp_path, drill, cols):
    """The robust run of a drill (tests/conftest.py DRILLS): every column of every agent's
    every round equals the simulator's, the injector ran as its own process, every message
    is in the recording."""
    made = request.getfixturevalue(drill)
    sc = made["scenario"]
    out = Path(made["drill"]["robust"]["dir"])
    s = summary(out)
    assert s["mode"] == "run" and s["clock"] == "lock-step" and not s["interrupted"]
    assert s["rounds"] == sc.n_rounds and s["rounds_per_second"] > 0
    assert s["simulator"]["max_abs_diff_x"] <= 1e-9
    assert all(g == 0 for g in s["telemetry_gaps"].values())
    assert_equal_to_simulator(out, sc, tmp_path, cols)
    assert any(" -m injector" in c for c in made["processes"].values())
    assert all(m["est_out"] >= sc.n_rounds for m in s["messages"].values())
    # every message went to the recording, readable with the mcap library
    topics = {t for t, _, _ in iter_messages(out / "recording.mcap")}
    assert {f"dat/{s['run_id']}/est/{a}" for a in range(1, 7)} <= topics
    assert {f"dat/{s['run_id']}/ctrl/{a}" for a in range(1, 7)} <= topics


def test_loaded_run_records_every_round_of_every_agent(tmp_path, watch):
    """Beside two CPU burners (the machine busy as CI's and users' are): the record holds
    every round of every agent, each segment complete, and the run equals the simulator."""
    burners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        out = tmp_path / "loaded"
        r = run_cli("run", scenario_path("fig4_ad_dat"), "--duration", "1.5", "--out", str(out),
                    "--quiet", watch=watch)
    finally:
        for b in burners:
            b.kill()
            b.wait()
    assert r.returncode == 0, r.stderr[-3000:]
    s = summary(out)
    rounds, n = 1500, 6
    assert s["rounds"] == rounds
    assert s["simulator"]["compared_rows"] == rounds * n  # every agent-round, from the record
    assert s["simulator"]["max_abs_diff_x"] == 0.0
    assert s["evidence"]["incomplete_segments"] == [], s["evidence"]["incomplete_segments"]
    assert all(g == 0 for g in s["telemetry_gaps"].values()), s["telemetry_gaps"]
    tr = read_trajectory(out / "trajectory.csv")
    assert tr["round"].size == rounds * n and np.isfinite(tr["x_0"]).all()


@pytest.mark.realtime
def test_realtime_six_agents_converge(tmp_path, watch):
    """Six agent processes on their own clocks at h = 5 ms, with the real-time compensation
    (``run.compensate``, on by default: neighbours' samples coupled by their round; the
    first-order fill, ``run.comp_ticks`` > 0, is checked in the simulated world and its
    ``xdot`` on the wire in test_wire). A generous bound: on a loaded machine late ticks cost
    tracking (0.12-0.35 quiet, 0.47-0.53 seen under load, against 0.5 in the scenario); the
    precise figures, with and without compensation, are in ``dat-mesh bench realtime``."""
    s = run_realtime(scenario_path("rt_dat_six"), "--set", "expect.error_bound=1.5",
                     "--duration", "6", "--set", "expect.tail=[3.0, 6.0]",
                     out=tmp_path / "rt", watch=watch)
    assert s["clock"] == "real-time"
    print(f"\nreal-time tail error {s['tail_max_error']:.4f} (simulator at the same h: "
          f"{s['simulator']['tail_max_error']:.4f}); lateness agent 1: {s['lateness']['1']}")
    assert s["converged"], s["tail_max_error"]
    assert s["simulator"]["tail_max_error"] < 0.2
    for a, lat in s["lateness"].items():
        assert lat["ticks"] > 0 and "p99" in lat, a
    drops: Counter[str] = Counter()
    for per in s["drops"].values():
        drops.update(per)
    # nothing malformed came from a genuine agent
    assert "derivative" not in drops and "non_finite" not in drops and "dimension" not in drops


def test_sigterm_stops_everything_and_keeps_the_recording(tmp_path, watch):
    out = tmp_path / "term"
    proc = subprocess.Popen(cli_argv("run", scenario_path("fig4_ad_dat"), "--out", str(out),
                                     "--quiet"), cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        # under way: all agents spawned and their records growing (the recording is written
        # at the end, from the records)
        kids = started(proc, out, watch, 7, min_bytes=200_000)
        pids = [k.pid for k in kids]
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        gone, alive = psutil.wait_procs(kids, timeout=5)
        assert not alive, f"children alive 5 s after SIGTERM: {[p.pid for p in alive]}"
        t_kids = time.monotonic() - t0
        proc_out, _ = proc.communicate(timeout=60)
        print(f"\nall {len(pids)} children gone {t_kids:.2f} s after SIGTERM, the supervisor "
              f"{time.monotonic() - t0:.2f} s")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130
    s = summary(out)
    assert s["interrupted"] is True
    assert 0 < s["rounds"] < 30000
    # it stopped, it did not fail: judged over the rounds it ran, none padded
    assert s["verdict"] == "interrupted" and s["ran"]["rounds"] == s["rounds"]
    assert s["outcome"].startswith("interrupted at t = ")
    tr = read_trajectory(out / "trajectory.csv")
    assert int(tr["round"].max()) + 1 == s["rounds"] and np.isfinite(tr["err"]).all()
    assert "interrupted:" in proc_out  # the verdict table's cell (it may wrap after it)
    # the recording holds what ran: every agent's estimates of every round it reached
    n = sum(1 for _ in iter_messages(out / "recording.mcap"))
    assert n == s["recorded_messages"] and n >= 6 * s["rounds"], (n, s["rounds"])


def test_a_second_ctrl_c_stops_the_judging_and_recover_judges_later(tmp_path, watch):
    """Judging a long run takes seconds and holds the supervisor's loop: the second Ctrl-C
    must stop it there and then (it once waited for the whole judging, SIGTERM too), leaving
    the segments for `dat-mesh recover`, which judges the rounds that ran."""
    import queue

    out = tmp_path / "twice"
    proc = subprocess.Popen(cli_argv("run", scenario_path("fig4_ad_dat"), "--out", str(out),
                                     "--quiet"), cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: [lines.put(ln) for ln in proc.stderr], daemon=True).start()
    try:
        # the agents record ~1.8 KB a round: ~4,500 rounds, which take a second or more to
        # judge on any machine (25 MB, ~14,000 rounds, took 29 s of the suite)
        started(proc, out, watch, 7, min_bytes=8_000_000, timeout=180)
        proc.send_signal(signal.SIGINT)
        deadline = time.monotonic() + 120
        seen: list[str] = []
        while not any("judging the run" in ln for ln in seen):
            assert time.monotonic() < deadline and proc.poll() is None, seen[-20:]
            with contextlib.suppress(queue.Empty):
                seen.append(lines.get(timeout=0.5))
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert rc == 130
    assert not (out / "summary.json").exists()  # stopped while judging
    assert "dat-mesh recover" in "".join(seen)  # the line says how to judge it later
    r = run_cli("recover", str(out), watch=watch, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    s = summary(out)
    assert s["interrupted"] is True and s["rounds"] > 1000 and s["verdict"] == "interrupted"


def test_malformed_estimates_are_dropped_and_counted(tmp_path, watch):
    """An insecure run (anyone may put): what reaches the agents is decoded or dropped."""
    import zenoh

    from dat_mesh.net.transport import open_router
    from dat_mesh.net.zconf import agent_config

    router = open_router()
    run_id = "malformed"
    stop = threading.Event()
    sent = [0]

    def attacker() -> None:
        s = zenoh.open(agent_config(router.endpoint, "client"))
        try:
            junk = [b"\xc1garbage", b"\x81\xa1v\x02", b""]
            while not stop.is_set():
                for j in junk:
                    s.put(f"dat/{run_id}/est/3", j)
                    sent[0] += 1
                time.sleep(0.005)
        finally:
            s.close()

    th = threading.Thread(target=attacker, daemon=True)
    th.start()
    out = tmp_path / "mal"
    try:
        r = run_cli("run", scenario_path("fig4_ad_dat"), "--duration", "1.0", "--out", str(out),
                    "--quiet", "--router", router.endpoint, "--run-id", run_id, "--insecure",
                    watch=watch)
    finally:
        stop.set()
        th.join(10)
        router.close()
    assert r.returncode == 0, r.stderr[-3000:]
    s = summary(out)
    assert sent[0] > 50
    # agent 3's neighbours (1 and 4) dropped what they could not decode, by reason
    for a in ("1", "4"):
        d = s["drops"][a]
        assert d.get("undecodable", 0) + d.get("schema", 0) + d.get("version", 0) > 0, d
    assert s["security"]["mode"] == "insecure"
    assert s["simulator"]["max_abs_diff_x"] <= 1e-9  # and nothing of it was applied
    assert_equal_to_simulator(out, scenario("fig4_ad_dat", **{"run.duration": 1.0}), tmp_path)


def test_bad_scenario_spawns_nothing(tmp_path, watch):
    bad = tmp_path / "bad.toml"
    bad.write_text((ROOT / "scenarios" / "fig4_ad_dat.toml").read_text()
                   .replace('kind = "ad-dat"', 'kind = "pid"'))
    r = run_cli("run", str(bad), "--out", str(tmp_path / "o"), watch=watch)
    assert r.returncode == 2 and "law.kind" in r.stderr and "Traceback" not in r.stderr
    assert not watch.seen or all("dat_mesh.cli.main" in c for c in watch.seen.values())
    assert os.path.exists(tmp_path / "o") is False


def test_agents_started_by_hand_read_the_scenario_from_the_run_metadata(tmp_path, watch):
    """The by-hand topology: a router, agents given only --id/--run/--connect, the injector,
    and a supervisor attaching to them; the result still equals the simulator."""
    import sys

    from dat_mesh.net.security import RunCredentials
    from dat_mesh.net.transport import open_router

    run_id = "byhand"
    creds = tmp_path / "creds"  # secure by hand: `dat-mesh creds`, one identity per process
    r = run_cli("creds", scenario_path("fig4_ad_dat"), "--run-id", run_id, "--out", str(creds))
    assert r.returncode == 0, r.stderr[-2000:]
    router = open_router(identity=RunCredentials.load(creds).identity("router"))
    procs = []
    try:
        out = tmp_path / "hand"
        sup = subprocess.Popen(cli_argv("run", scenario_path("fig4_ad_dat"), "--attach",
                                        "--router", router.endpoint, "--run-id", run_id,
                                        "--duration", "1.0", "--out", str(out), "--quiet",
                                        "--live-timeout", "90", "--creds", str(creds)),
                               cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True)
        procs.append(sup)
        for a in range(1, 7):
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "agents", "--id", str(a), "--run", run_id, "--connect",
                 router.endpoint, "--identity", str(creds / f"agent-{a}")],
                cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE))
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "injector", "--scenario", scenario_path("fig4_ad_dat"),
             "--set", "run.duration=1.0", "--run", run_id, "--connect", router.endpoint,
             "--identity", str(creds / "injector")],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE))
        watch.scan()
        _, err = sup.communicate(timeout=200)
        assert sup.returncode == 0, err[-3000:]
        for p in procs[1:]:
            p.wait(timeout=30)  # the supervisor's stop ends them
            assert p.returncode == 0
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(5)
                except subprocess.TimeoutExpired:
                    p.kill()
        router.close()
    s = summary(out)
    assert s["simulator"]["max_abs_diff_x"] <= 1e-9
    assert s["rounds"] == 1000
