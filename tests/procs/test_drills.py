"""Attack and membership drills with real processes on a real Zenoh router (loopback)."""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import msgpack
import numpy as np
import psutil
import pytest

from dat_mesh.model.signals import eq49
from dat_mesh.results.output import read_trajectory
from dat_mesh.results.recorder import iter_messages
from tests.conftest import READER_TIMEOUT, ROOT
from tests.netutil import (
    assert_unattacked,
    cli_argv,
    run_cli,
    run_realtime,
    scenario_path,
    started,
    summary,
)

pytestmark = [pytest.mark.network, pytest.mark.timeout(400)]



# ------------------------------------------------------------------ attacks (issue: injector)


@pytest.mark.timeout(READER_TIMEOUT)
def test_drill_fig3_vs_fig4_networked(fig4_drill):
    d = fig4_drill["drill"]
    print(f"\nfig3 (DAT) tail {d['baseline']['tail_max_error']:.3f}, "
          f"fig4 (AD-DAT) tail {d['robust']['tail_max_error']:.4f}")
    assert d["baseline"]["tail_max_error"] > 1.0  # Fig. 3: fails
    assert d["robust"]["tail_max_error"] < 0.06  # Fig. 4: tracks
    assert d["robust_tracks_where_baseline_fails"]
    # Fig. 5 from the networked run: |d-hat - d| < 1e-3 after 2 s, d being eq. 49 as injected
    tr = read_trajectory(Path(d["robust"]["dir"]) / "trajectory.csv")
    after = tr["t"] >= 2.0
    np.testing.assert_allclose(tr["d_0"][after], eq49(tr["t"][after]), atol=1e-12)
    assert np.abs(tr["dhat_0"][after] - tr["d_0"][after]).max() < 1e-3
    for run in ("baseline", "robust"):
        s = summary(Path(d[run]["dir"]))
        assert s["simulator"]["max_abs_diff_x"] <= 1e-9
        assert_unattacked(s)  # the disturbance is the scenario's, not an attack


@pytest.mark.timeout(READER_TIMEOUT)
def test_drill_fig7_vs_fig8_networked(fig8_drill):
    d = fig8_drill["drill"]
    print(f"\nfig7 (DAT) tail {d['baseline']['tail_max_error']:.3f}, "
          f"fig8 (AA-DAT) tail {d['robust']['tail_max_error']:.4f}")
    assert d["baseline"]["tail_max_error"] > 2.0  # Fig. 7: fails
    assert d["robust"]["tail_max_error"] < 0.1  # Fig. 8: tracks
    # Fig. 9 from the networked run: the ESO errors decay below 1e-2
    tr = read_trajectory(Path(d["robust"]["dir"]) / "trajectory.csv")
    late = tr["t"] >= 6.0
    assert np.abs(tr["xhat_0"] - tr["x_0"])[late].max() < 1e-2
    assert np.abs(tr["deltahat_0"] - tr["d_0"])[late].max() < 1e-2
    for run in ("baseline", "robust"):
        s = summary(Path(d[run]["dir"]))
        assert s["simulator"]["max_abs_diff_x"] <= 1e-9
        assert_unattacked(s)  # the FDIA of eq. 50 is the scenario's injector, not an intruder


def test_injection_reaches_only_its_targets(tmp_path, watch):
    out = tmp_path / "targets"
    r = run_cli("run", scenario_path("fig8_aa_dat"), "--duration", "0.5", "--out", str(out),
                "--quiet", "--set",
                'injections=[{"kind": "bias", "targets": [2, 5], "value": 1.5, "start": 0.1}]',
                watch=watch)
    assert r.returncode == 0, r.stderr[-3000:]
    s = summary(out)
    ctrl = {}
    for topic, _, payload in iter_messages(out / "recording.mcap"):
        if "/ctrl/" in topic:
            m = msgpack.unpackb(payload)
            ctrl.setdefault(int(topic.rsplit("/", 1)[1]), []).append(m)
    assert set(ctrl) == {2, 5}, f"control channels used: {sorted(ctrl)}"
    assert all(m["target"] == a for a, ms in ctrl.items() for m in ms)
    assert {m["d"][0] for m in ctrl[2]} == {0.0, 1.5}  # zero before start, the bias after
    tr = read_trajectory(out / "trajectory.csv")
    hit = np.isin(tr["agent"], [2, 5])
    assert np.all(tr["d_0"][~hit] == 0.0) and np.abs(tr["d_0"][hit]).max() == 1.5
    assert s["simulator"]["max_abs_diff_x"] <= 1e-9


def test_injector_killed_mid_run_the_run_goes_on(tmp_path, watch):
    out = tmp_path / "kill-inj"
    # a 3 s grace for the vanished injector token (10 s by default: a paused machine)
    proc = subprocess.Popen(cli_argv("run", scenario_path("fig4_ad_dat"), "--duration", "2",
                                     "--set", "run.death_grace=3", "--out", str(out), "--quiet"),
                            cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        kids = started(proc, out, watch, 7)
        inj = [k for k in kids if k.cmdline()[1:3] == ["-m", "injector"]]
        assert len(inj) == 1
        inj[0].send_signal(signal.SIGKILL)
        _, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err[-3000:]
    assert "injector" in err  # the supervisor said so
    s = summary(out)
    assert s["injector"]["lost"] is True and s["injector"]["lost_at"] is not None
    assert any(f["role"] == "injector" for f in s["failures"])
    assert s["rounds"] == 2000  # the agents went on to the horizon (after the grace)
    assert not s["interrupted"]


# ------------------------------------------------------------------ membership


def test_lockstep_fresh_rejoin_equals_simulator(tmp_path, watch):
    """A rejoin with a fresh random state (a new incarnation, drawn by the agent process and by
    the simulator independently) still gives the simulator's bits in lock-step."""
    out = tmp_path / "fresh"
    events = ('events=[{"t": 1.0, "kind": "leave", "agents": [6]}, '
              '{"t": 2.0, "kind": "rejoin", "agents": [6], "state": "fresh"}]')
    r = run_cli("run", scenario_path("fig6_leave_rejoin"), "--duration", "3", "--set", events,
                "--set", "run.dt=0.004", "--out", str(out), "--quiet", watch=watch)
    assert r.returncode == 0, r.stderr[-3000:]
    s = summary(out)
    assert [(e["kind"], e["state"]) for e in s["events"]] == [("leave", "preserved"),
                                                              ("rejoin", "fresh")]
    assert s["simulator"]["max_abs_diff_x"] <= 1e-9 and s["simulator"]["max_abs_diff_z"] <= 1e-9
    assert s["simulator"]["compared_rows"] > 600 * 5
    assert_unattacked(s)


def test_lockstep_fig6_leave_rejoin_equals_simulator(tmp_path, watch):
    out = tmp_path / "fig6"
    # h = 10 ms: equality with the simulator does not depend on h (the paper's h is tested
    # in-process), and the sign law's chattering (alpha h) stays under a 0.5 bound (the
    # simulator: 0.357, 0.280, 0.354)
    r = run_cli("run", scenario_path("fig6_leave_rejoin"), "--set", "run.dt=0.01",
                "--set", "expect.error_bound=0.5", "--duration", "18", "--out", str(out),
                "--quiet", watch=watch)
    assert r.returncode == 0, r.stderr[-3000:]
    s = summary(out)
    assert s["simulator"]["max_abs_diff_x"] <= 1e-9 and s["simulator"]["max_abs_diff_z"] <= 1e-9
    assert s["simulator"]["compared_rows"] > 1700 * 5
    assert [p["verdict"] for p in s["phases"]] == ["track"] * 3  # (the rejoin is in the tail)
    kinds = [e["kind"] for e in s["events"]]
    assert kinds == ["leave", "rejoin"]
    assert_unattacked(s)  # the rejoining agent's own status is no intrusion
    assert [p["live"] for p in s["phases"]] == [[1, 2, 3, 4, 5, 6], [1, 2, 3, 4, 5],
                                                [1, 2, 3, 4, 5, 6]]
    # nothing recorded from live agents is lost: sequence numbers without gaps
    seqs: dict[tuple[str, int], list[int]] = {}
    for topic, _, payload in iter_messages(out / "recording.mcap"):
        kind = topic.split("/")[2]
        if kind in ("tel", "est") and not topic.endswith("#delete"):
            m = msgpack.unpackb(payload)
            seqs.setdefault((topic, m["inc"]), []).append(m["seq"])
    assert len(seqs) >= 12 + 2  # six agents' est and tel, plus agent 6's second incarnation
    for (topic, inc), ss in seqs.items():
        ss.sort()
        assert ss == list(range(ss[0], ss[0] + len(ss))), f"gap in {topic} (inc {inc})"


def test_hub_leaving_splits_the_graph_and_the_verdict_says_so(tmp_path, watch):
    out = tmp_path / "hub"
    # h = 10 ms (the simulator's component errors: 0.19 and 0.29)
    r = run_cli("run", scenario_path("hub_leave"), "--set", "run.dt=0.01",
                "--set", "expect.error_bound=0.5", "--out", str(out), "--quiet", watch=watch)
    assert r.returncode == 0, r.stderr[-3000:]
    s = summary(out)
    assert s["disconnected"] is True
    split = s["phases"][1]
    assert split["split"] and split["components"] == [[1, 2, 3], [5, 6]]
    assert len(split["component_errors"]) == 2 and all(e < 1.0 for e in split["component_errors"])
    assert s["simulator"]["max_abs_diff_x"] <= 1e-9
    assert_unattacked(s)


@pytest.mark.realtime
def test_realtime_fig6_crash_and_rejoin(tmp_path, watch):
    # the crash at 4 s and the rejoin 3 s after it, not at 6 and 15 (the scenario's): 2 s
    # after a fresh rejoin the tail error was back to 0.12 (a quiet run); the simulator's
    # phases here are 0.096, 0.174 and 0.110; the whole scenario runs in the simulated world
    events = ('events=[{"t": 4.0, "kind": "crash", "agents": [6]}, '
              '{"t": 7.0, "kind": "rejoin", "agents": [6], "state": "fresh"}]')
    s = run_realtime(scenario_path("fig6_crash_rt"), "--set", events, "--duration", "10",
                     "--set", "expect.tail=[8.5, 10.0]", out=tmp_path / "crash", watch=watch,
                     wanted=lambda s: s["verdict"] == "pass"
                     and all(p["verdict"] == "track" for p in s["phases"]))
    out = Path(s["_dir"])
    det = s["detection"]
    print("\ndetection:", json.dumps(det), "phases:",
          [(p["start"], p["tail_max_error"], p["verdict"]) for p in s["phases"]])
    assert [e["kind"] for e in s["events"]] == ["crash", "rejoin"]
    assert det[0]["agent"] == 6 and set(det[0]["neighbours"]) == {"4", "5"}
    # detected within seconds even on a loaded machine (tens of ms on a quiet one: the precise
    # latencies are in the summary and docs/drills.md, not in a test)
    assert det[0]["max_neighbour_s"] < 3.0, det
    assert det[0]["liveliness_s"] is not None and det[0]["liveliness_s"] < 3.0, det
    assert [p["live"] for p in s["phases"]][1] == [1, 2, 3, 4, 5]
    assert all(p["verdict"] == "track" for p in s["phases"]), s["phases"]
    assert s["verdict"] == "pass"
    assert_unattacked(s)  # a crash the drill made, and its rejoin
    tr = read_trajectory(out / "trajectory.csv")
    six = tr["agent"] == 6
    assert tr["running"][six & (tr["t"] > 8.0)].all()  # the new incarnation is there


@pytest.mark.realtime
def test_freeze_detected_through_the_lease(tmp_path, watch):
    # the scenario's events, 1.5 s of tracking after the rejoin judged, not 3 (the
    # simulator's phases: 0.195, 0.090, 0.095)
    s = run_realtime(scenario_path("freeze_drill"), "--duration", "11",
                     "--set", "expect.tail=[9.5, 11.0]", out=tmp_path / "freeze", watch=watch,
                     wanted=lambda s: s["phases"][2]["verdict"] == "track")
    det = s["detection"][0]
    print("\nfreeze detection:", det)
    assert det["kind"] == "freeze" and det["agent"] == 3
    assert det["liveliness_s"] is not None and det["liveliness_s"] <= 4.0  # lease 1000 ms
    assert det["max_neighbour_s"] <= 1.2
    assert s["phases"][2]["verdict"] == "track"
    assert_unattacked(s)


@pytest.mark.realtime
def test_restart_policy_brings_a_dead_agent_back(tmp_path, watch):
    out = tmp_path / "restart"
    proc = subprocess.Popen(cli_argv("run", scenario_path("rt_dat_six"), "--out", str(out),
                                     "--quiet", "--set", 'run.restart.policy="on-failure"',
                                     "--set", "run.restart.backoff=0.2", "--duration", "6",
                                     "--set", "expect.tail=[4.0, 6.0]"),
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        kids = started(proc, out, watch, 6)
        victim = [k for k in kids if k.cmdline()[1:3] == ["-m", "agents"] and "--id" in k.cmdline()
                  and k.cmdline()[k.cmdline().index("--id") + 1] == "2"]
        assert victim
        time.sleep(1.0)
        victim[0].send_signal(signal.SIGKILL)
        _, err = proc.communicate(timeout=200)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err[-3000:]
    s = summary(out)
    assert s["restarts"] == {"2": 1}
    assert any(f["role"] == "agent 2" and f["exit_code"] == -9 for f in s["failures"])
    assert any(e["kind"] == "restart" for e in s["events"])
    # the killed incarnation's record lost at most its last chunk, and the summary says so
    cut = [c for c in s["evidence"]["incomplete_segments"] if c["identity"] == "agent-2"]
    assert [c["inc"] for c in cut] == [0] and "killed" in cut[0]["why"], cut
    assert cut[0]["last_round"] is not None and cut[0]["ends_at_t"] is not None, cut
    others = [c for c in s["evidence"]["incomplete_segments"] if c["identity"] != "agent-2"]
    assert others == [], others
    tr = read_trajectory(out / "trajectory.csv")
    assert tr["running"][(tr["agent"] == 2) & (tr["t"] > 5.0)].all()


def test_supervisor_sigkill_leaves_a_recoverable_run(tmp_path, watch):
    """The children take SIGTERM with their supervisor and close their records; `dat-mesh
    recover` judges the run from them (unverified: the run's secret went with it)."""
    out = tmp_path / "sk"
    proc = subprocess.Popen(cli_argv("run", scenario_path("fig4_ad_dat"), "--out", str(out),
                                     "--quiet"), cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        kids = started(proc, out, watch, 7, min_bytes=1_500_000)
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
        _, alive = psutil.wait_procs(kids, timeout=10)
        assert not alive, f"children outlived the supervisor: {[p.pid for p in alive]}"
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate()
    segs = sorted(p.name for p in (out / "segments").glob("*.seg"))
    assert len(segs) == 8, segs  # six agents, the injector, the supervisor
    # the supervisor held the secrets in memory; each child deleted its own once read
    left = sorted(str(p.relative_to(out)) for p in (out / "creds").rglob("*")
                  if p.name in ("key.pem", "keys.json"))
    assert left == [], left
    r = run_cli("recover", str(out), watch=watch)
    assert r.returncode == 0, r.stderr[-3000:]
    s = summary(out)
    assert s["mode"] == "segments" and s["interrupted"] is True
    assert s["evidence"]["authenticated"] is False and s["rounds"] > 100
    assert s["simulator"]["max_abs_diff_x"] == 0.0  # what ran, ran as the simulator
    n = sum(1 for _ in iter_messages(out / "recording.mcap"))
    assert n == s["recorded_messages"] > 1000


# ------------------------------------------------------------------ formation (Section V-C)


@pytest.mark.parametrize("name", ["fig11_formation_ad_dat", "fig13_formation_aa_dat"])
def test_formation_networked(tmp_path, watch, name):
    out = tmp_path / name
    # 4 s at h = 2 ms: the networked run equals the simulator, whose tracking over the paper's
    # horizon is tested in-process (test_paper_figures); the simulator's tails over [3, 4]
    # are 0.053 (Fig. 11) and 0.085 (Fig. 13)
    r = run_cli("run", scenario_path(name), "--set", "run.dt=0.002", "--duration", "4",
                "--set", "expect.tail=[3.0, 4.0]", "--out", str(out), "--quiet", watch=watch)
    assert r.returncode == 0, r.stderr[-3000:]
    s = summary(out)
    assert s["tail_max_error"] < 0.1 and s["verdict"] == s["simulator"]["verdict"] == "pass"
    assert s["simulator"]["max_abs_diff_x"] <= 1e-9
    assert_unattacked(s)
    tr = read_trajectory(out / "trajectory.csv")
    late = tr["t"] >= 3.0
    # UAV positions p_i = x_i + b_i sit on the rectangle around the UGV centroid
    for k in (0, 1):
        np.testing.assert_allclose(np.abs(tr[f"pos_{k}"] - tr[f"x_{k}"]), 4.0, atol=1e-12)
        assert np.abs(tr[f"x_{k}"][late] - tr[f"target_{k}"][late]).max() < 0.1


def test_lockstep_partition_equals_simulator(tmp_path, watch):
    out = tmp_path / "part"
    # h = 10 ms (a fifth of the rounds; the simulator's phase errors 0.34, 0.48, 0.32)
    r = run_cli("run", scenario_path("partition_drill"), "--set", "run.dt=0.01",
                "--set", "expect.error_bound=0.6", "--out", str(out), "--quiet", watch=watch)
    assert r.returncode == 0, r.stderr[-3000:]
    s = summary(out)
    assert s["simulator"]["max_abs_diff_x"] <= 1e-9
    assert s["phases"][1]["live"] == [2, 3, 4, 5, 6]
    tr = read_trajectory(out / "trajectory.csv")
    cut = (tr["t"] > 2.1) & (tr["t"] < 4.9)
    one = tr["agent"] == 1
    assert tr["running"][one & cut].all() and not tr["live"][one & cut].any()
    assert_unattacked(s)


@pytest.mark.realtime
def test_inject_attaches_to_a_live_realtime_run(tmp_path, watch):
    """Secure: the run's credentials from `dat-mesh creds`, `inject` speaks as its identity."""
    from dat_mesh.net.security import RunCredentials
    from dat_mesh.net.transport import open_router

    creds = tmp_path / "creds"
    r = run_cli("creds", scenario_path("rt_dat_six"), "--run-id", "adhoc", "--out", str(creds),
                "--set", "run.injectable=[2]")
    assert r.returncode == 0, r.stderr[-2000:]
    router = open_router(identity=RunCredentials.load(creds).identity("router"))
    out = tmp_path / "adhoc"
    proc = subprocess.Popen(cli_argv("run", scenario_path("rt_dat_six"), "--out", str(out),
                                     "--quiet", "--router", router.endpoint, "--run-id", "adhoc",
                                     "--set", "run.injectable=[2]", "--creds", str(creds)),
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        started(proc, out, watch, 6)
        r = run_cli("inject", scenario_path("rt_dat_six"), "--run-id", "adhoc", "--router",
                    router.endpoint, "--agents", "2", "--kind", "bias", "--param", "value=2.0",
                    "--duration", "2.0", "--identity", str(creds / "inject"), watch=watch)
        assert r.returncode == 0, r.stderr[-2000:]
        assert "control samples" in r.stdout
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
        router.close()
    assert proc.returncode == 0, err[-3000:]
    tr = read_trajectory(out / "trajectory.csv")
    two = tr["agent"] == 2
    assert (tr["d_0"][two] == 2.0).sum() > 100  # agent 2 applied the bias for a while
    assert np.all(tr["d_0"][~two] == 0.0)  # and nobody else got anything
    from dat_mesh.results.report import adhoc_bands, load_run

    run = load_run(out)
    (band,) = adhoc_bands(run, run.summary)  # the report shades the ad-hoc window
    assert band.label == "dat-mesh inject on 2" and 1.0 < band.stop - band.start < 3.0


@pytest.mark.realtime
def test_realtime_partition_cuts_and_heals_links(rt_partition):
    s = rt_partition  # tests/conftest.RT_PARTITION
    out = Path(s["_dir"])
    print("phases:", [(p["start"], p["live"], p["verdict"], round(p["tail_max_error"], 3))
                      for p in s["phases"]])
    assert [e["kind"] for e in s["events"]] == ["partition", "heal"]
    rows = read_trajectory(out / "trajectory.csv")
    cut = (rows["t"] > 2.3) & (rows["t"] < 4.8)
    one = rows["agent"] == 1
    assert rows["running"][one & cut].all()  # the process lives on, alone
    det = s["detection"][0]
    assert det["kind"] == "partition" and det["max_neighbour_s"] < 3.0, det
    assert det["liveliness_s"] is not None and det["liveliness_s"] < 3.0, det
    assert s["phases"][2]["verdict"] == "track"
    assert_unattacked(s)  # a partition the drill made: its refusals are no intrusion
