"""Agent hosts as real processes on a loopback Zenoh router: lock-step equals the simulator.

Secure as every run (per-run CA, one mTLS identity per host, deny-by-default ACL, sealed
envelopes with host pair keys). Short horizons: a few hundred rounds, generous timeouts.
"""

from __future__ import annotations

import msgpack
import pytest

from dat_mesh.results.recorder import iter_messages
from dat_mesh.spec.scenario import dumps_toml
from tests.netutil import run_cli, scenario_path, summary
from tests.sim.test_hosts import leave_rejoin_300

pytestmark = [pytest.mark.network, pytest.mark.timeout(600)]


def _equal_to_simulator(s: dict, rows: int) -> None:
    assert s["failures"] == [] and s["supervisor_drops"] == {} and s["intrusions"] == []
    assert s["security"]["mode"] == "mtls-acl"
    sim = s["simulator"]
    assert sim["max_abs_diff_x"] <= 1e-9 and sim["max_abs_diff_z"] <= 1e-9
    assert sim["max_abs_diff_est"] <= 1e-9
    assert sim["compared_rows"] == rows
    assert s["verdict_reasons"] == []


def test_300_agents_on_3_hosts_leave_rejoin_equals_simulator(tmp_path, watch):
    """300 agents (random sparse graph, mean degree 4, AD-DAT) as 3 host processes; agent 150
    leaves inside host 1's block at round 80 and rejoins fresh at 160, agent 120 leaves at 200
    and rejoins preserved at 240: every row equals the simulator's."""
    path = tmp_path / "lr300.toml"
    path.write_text(dumps_toml(leave_rejoin_300(300)))
    out = tmp_path / "run"
    r = run_cli("run", str(path), "--out", str(out), "--quiet", watch=watch, timeout=500)
    assert r.returncode == 0, r.stderr[-3000:]
    s = summary(out)
    _equal_to_simulator(s, 300 * 300 - 80 - 40)
    assert sorted(s["rss_mb"]) == ["host 0", "host 1", "host 2"]
    assert s["hosts"]["blocks"] == ["1..100", "101..200", "201..300"]
    assert [e["kind"] for e in s["events"]] == ["leave", "rejoin", "leave", "rejoin"]
    # the leaver's token went and came back: liveliness is per agent, inside the block
    # (every token goes at the end of the run, in any order: the first three changes count)
    ev = [(e["agent"], e["event"]) for e in s["liveliness_events"]]
    for a in (120, 150):
        assert [what for who, what in ev if who == a][:3] == ["alive", "gone", "alive"], a
    assert [what for who, what in ev if who == 1][:2] == ["alive", "gone"]
    # one block message per neighbouring host per round, sealed, in sequence
    topics: dict[str, list[int]] = {}
    for topic, _, payload in iter_messages(out / "recording.mcap"):
        if "/blk/" in topic:
            topics.setdefault(topic, []).append(msgpack.unpackb(payload)["k"])  # as opened
    assert topics and all(len(set(ks)) == 300 for ks in topics.values()), \
        {t: len(set(k)) for t, k in topics.items()}


def test_fig4_on_two_hosts_equals_simulator(tmp_path, watch):
    out = tmp_path / "fig4"
    r = run_cli("run", scenario_path("fig4_ad_dat"), "--set", "run.hosts=2", "--duration", "1",
                "--out", str(out), "--quiet", watch=watch, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    s = summary(out)
    _equal_to_simulator(s, 1000 * 6)
    assert s["hosts"]["blocks"] == ["1..3", "4..6"]
    assert s["verdict"] == s["simulator"]["verdict"]


def test_crash_drill_on_a_host_kills_its_block(tmp_path, watch):
    """A crash names a whole host's block: the host pauses at the round, the supervisor
    SIGKILLs it and says so; the other host runs on, equal to the simulator."""
    out = tmp_path / "crash"
    ev = 'events=[{"t": 0.3, "kind": "crash", "agents": [4, 5, 6]}]'
    r = run_cli("run", scenario_path("fig4_ad_dat"), "--set", "run.hosts=2", "--duration", "0.6",
                "--set", ev, "--out", str(out), "--quiet", watch=watch, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "is a crash of host 1: it takes the whole block (agents 4-6)" in r.stderr
    s = summary(out)
    _equal_to_simulator(s, 600 * 3 + 300 * 3)
    assert [e["kind"] for e in s["events"]] == ["crash"]
    # carried out within seconds, even on a loaded machine: a supervisor that waited for the
    # statuses of agents 5 and 6 after it had killed their host took 120 s here
    assert s["events"][0]["t_enacted"] < 30.0, s["events"]


@pytest.mark.realtime
def test_fig4_on_three_hosts_in_real_time_keeps_the_clock_and_tracks(tmp_path, watch):
    """Agent hosts in real time (:mod:`dat_mesh.engine.block_realtime`): three host processes
    tick Fig. 4 on the wall clock, one block message per neighbouring host per round. At a
    step a loaded machine keeps (h = 5 ms; the paper's 1 ms is `bench realtime`'s figure),
    every host computes every round, the verdict is the simulator's (the bound 0.5 judges the
    network, not the scheduler: the simulator's tail at this h is 0.151), and each host says how
    its rounds went: how many were catch-ups, went on at the receive deadline, took a block
    after its round, and how late they ran."""
    out = tmp_path / "rt-hosts"
    r = run_cli("run", scenario_path("fig4_ad_dat"), "--set", "run.hosts=3", "--set",
                'run.clock="real-time"', "--set", "run.dt=0.005", "--duration", "4", "--set",
                "expect.tail=[3.0, 4.0]", "--set", "expect.error_bound=0.5", "--out", str(out),
                "--quiet", watch=watch, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    s = summary(out)
    assert s["failures"] == [] and s["intrusions"] == [] and s["supervisor_drops"] == {}
    assert s["hosts"]["blocks"] == ["1..2", "3..4", "5..6"]
    assert s["verdict"] == s["simulator"]["verdict"] == "pass", s["verdict_reasons"]
    K = 800
    for h in range(3):
        m = s["process_messages"][f"host-{h}"]
        assert m["rt_ticks"] == K and m["blk_out"] >= K, m
        # with pairing on (the default), a block taken after its round is paired with it
        assert m["rt_paired"] <= m["rt_late"], m
    for a in map(str, range(1, 7)):  # each agent ticks with its host
        lat = s["lateness"][a]
        assert lat["ticks"] == K and 0.0 <= lat["p50"] <= lat["p99"] <= lat["max"], lat
