"""Packet-level faults: every process in its own network namespace, nftables on the switch.

``dat-mesh run --netns`` puts each agent and the injector on a host of its own (a namespace
on a private bridge, 10.213.7.0/24, that exists only inside the namespaces the run creates),
the router and the supervisor on the hub, and enacts the scenario's ``netloss``, ``netsplit``,
``netheal`` and ``router_restart`` events with nftables rules on the bridge or by killing the
router process. Needs Linux, root, ``ip`` and ``nft``; each networked test skips saying which
is missing. Every run must leave no namespace and no process behind.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from dat_mesh.errors import ScenarioError
from dat_mesh.net.netns import ip, why_not
from dat_mesh.spec.scenario import loads_scenario
from tests.conftest import RT_LONGER, RT_TANH, SCENARIOS
from tests.netutil import run_cli, run_realtime, summary

#: packet-level faults in network namespaces: fixed names and addresses, one at a time (the
#: schema tests start no run and go with the in-process pass)
one_at_a_time = pytest.mark.realtime


def _needs_netns() -> None:
    why = why_not(nft=True)
    if why:
        pytest.skip(why)


def _scenario(tmp: Path, base: str, name: str, events: str, clock: str | None = None) -> Path:
    """A copy of ``scenarios/<base>.toml`` named ``name`` whose events are ``events``."""
    text = (SCENARIOS / f"{base}.toml").read_text()
    if "[[events]]" in text:
        text = text[:text.index("[[events]]")] + text[text.index("[expect]"):]
    text = text.replace(f'name = "{base}"', f'name = "{name}"')
    if clock:
        text = text.replace('clock = "lock-step"', f'clock = "{clock}"')
    text = text.replace("[expect]", events.strip() + "\n\n[expect]")
    path = tmp / f"{name}.toml"
    path.write_text(text)
    loads_scenario(text, source=str(path))  # valid before any process starts
    return path


def _run(path: Path, out: Path, *extra: str, watch) -> dict:
    t0 = time.monotonic()
    r = run_cli("run", str(path), "--out", str(out), "--quiet", *extra, watch=watch, timeout=400)
    assert r.returncode == 0, r.stderr[-3000:]
    s = summary(out)
    print(f"\n{path.stem}: {time.monotonic() - t0:.0f} s wall, {s['rounds']} rounds, "
          f"{s['rounds_per_second']:.1f} rounds/s")
    return s


def _run_rt(path: Path, out: Path, *extra: str, watch) -> dict:
    """A real-time run, once more if the machine starved it (tests/netutil.run_realtime). Not
    for lost telemetry: a cut host's batches never arrive (6-7 % of them in these drills)."""
    t0 = time.monotonic()
    s = run_realtime(str(path), *extra, out=out, watch=watch, lost_limit=None)
    print(f"\n{path.stem}: {time.monotonic() - t0:.0f} s wall, {s['rounds']} rounds")
    return s


def _assert_cleaned_up(s: dict) -> None:
    tag = s["netns"]["tag"]
    left = [n for n in ip("netns", "list").stdout.split() if n.startswith(tag)]
    assert not left, f"namespaces left behind: {left}"


# ------------------------------------------------------------------ schema (no processes)
@pytest.mark.parametrize("events, expected", [
    ('[[events]]\nt = 1.0\nkind = "netloss"\nagents = [2]', "needs percent"),
    ('[[events]]\nt = 1.0\nkind = "netloss"\nagents = [2]\npercent = 150', "100"),
    ('[[events]]\nt = 1.0\nkind = "netloss"\nagents = [2]\npercent = 5\nuntil = 0.5', "after t"),
    ('[[events]]\nt = 1.0\nkind = "netsplit"\nagents = [1]', "real-time"),
    ('[[events]]\nt = 1.0\nkind = "router_restart"\nagents = [1]', "takes no agents"),
    ('[[events]]\nt = 1.0\nkind = "crash"\nagents = [1]\npercent = 5', "belong to 'netloss'"),
    ('[[events]]\nt = 1.0\nkind = "netloss"\nagents = [1]\npercent = 5\npeers = [9]', "1..6"),
])
def test_packet_events_are_validated(tmp_path, events, expected):
    with pytest.raises(ScenarioError, match=expected):
        _scenario(tmp_path, "fig4_ad_dat", "bad", events)


def test_packet_events_need_netns(tmp_path):
    path = _scenario(tmp_path, "fig4_ad_dat", "loss_no_netns",
                     '[[events]]\nt = 0.0\nkind = "netloss"\nagents = [1]\npercent = 10')
    r = run_cli("run", str(path), "--out", str(tmp_path / "run"), "--quiet", "--duration", "0.1")
    assert r.returncode == 2
    assert "--netns" in r.stderr and "netloss" in r.stderr


# ------------------------------------------------------------------ the hosts themselves
PROBE = """
import socket, sys
s = socket.socket()
s.settimeout(1.0)
try:
    s.connect((sys.argv[1], 9))
    print("open")
except ConnectionRefusedError:
    print("answered")  # a reset: nothing listens on port 9, or a reject
except OSError:
    print("cut")
"""


def _probe(hosts, src: str, dst: str) -> str:
    """From host ``src``, a TCP connect to ``dst``: "answered" (a reset) or "cut" (timeout)."""
    import subprocess
    import sys

    r = subprocess.run([*hosts.prefix(src), sys.executable, "-c", PROBE, hosts.addr(dst)],
                       capture_output=True, text=True, timeout=30)
    return r.stdout.strip()


@one_at_a_time
def test_hosts_faults_are_added_and_removed(watch):
    """Splits (drop and reject) and loss on the switch, between chosen hosts only; healed and
    removed; every namespace gone at the end."""
    _needs_netns()
    from dat_mesh.net.netns import Hosts

    with Hosts(["a", "b", "c"]) as h:
        assert _probe(h, "a", "b") == "answered" and _probe(h, "a", "hub") == "answered"
        h.add_split(["a"])
        assert [_probe(h, "a", x) for x in ("b", "hub")] == ["cut", "cut"]
        assert [_probe(h, x, "a") for x in ("b", "hub")] == ["cut", "cut"]
        assert _probe(h, "b", "c") == "answered" and _probe(h, "b", "hub") == "answered"
        assert h.heal(["a"]) and _probe(h, "a", "b") == "answered"
        h.add_split(["a"], reject=True)  # answered at once, in both directions
        assert "reject with tcp reset" in h.ruleset("a")
        assert _probe(h, "a", "b") == "answered" and _probe(h, "b", "a") == "answered"
        h.heal()
        assert "split" not in h.ruleset("a")
        loss = h.add_loss(["a"], 100, peers=["b"])  # every packet between a and b, no other
        assert _probe(h, "a", "b") == "cut" and _probe(h, "a", "c") == "answered"
        h.remove(loss)
        assert _probe(h, "a", "b") == "answered" and "loss" not in h.ruleset("hub")
        with pytest.raises(ValueError, match="overlap"):
            h.add_loss(["a"], 5, peers=["a"])
        tag = h.tag
    assert not [n for n in ip("netns", "list").stdout.split() if n.startswith(tag)]


# ------------------------------------------------------------------ networked, in namespaces
@one_at_a_time
@pytest.mark.network
@pytest.mark.timeout(420)
def test_lockstep_fig4_under_10pc_loss_equals_simulator(tmp_path, watch):
    """10 % of the TCP packets to or from every agent lost on the wire, for the whole run:
    rounds stall on retransmits, the result does not change by a bit.

    The lease is 10 s here: TCP's retransmission backoff (200, 400, 800 ms, ...) can keep a
    link silent longer than the default 1 s lease, zenoh then closes it, the agent's token
    vanishes and lock-step takes that for a death (measured: the run diverged and stalled).
    """
    _needs_netns()
    path = _scenario(tmp_path, "fig4_ad_dat", "fig4_loss10", """
[[events]]
t = 0.0
kind = "netloss"
agents = [1, 2, 3, 4, 5, 6]
percent = 10
""")
    s = _run(path, tmp_path / "run", "--netns", "--duration", "0.2",
             "--set", "network.lease_ms=10000", watch=watch)
    assert s["rounds"] == 200
    # the last telemetry batch of an agent may still be in retransmission when the run stops
    print(f"compared rows {s['simulator']['compared_rows']} of 1200, telemetry gaps "
          f"{s['telemetry_gaps']}")
    assert s["simulator"]["compared_rows"] >= 0.9 * 6 * 200
    assert s["simulator"]["max_abs_diff_x"] == 0
    assert [(e["kind"], e["percent"]) for e in s["events"]] == [("netloss", 10.0)]
    assert s["endpoint"] == "tls/10.213.7.1:7447"
    _assert_cleaned_up(s)


@one_at_a_time
@pytest.mark.network
@pytest.mark.timeout(900)
def test_packet_partition_gives_the_application_level_verdicts(tmp_path, watch, rt_partition):
    """scenarios/partition_drill.toml run the ordinary way (agent 1's links cut by command)
    against the same drill with agent 1's host cut off on the switch (netsplit, TCP answered
    with resets) and healed: the same phases, the same verdicts.

    The horizon is 10 s, not the scenario's 8: re-established links under load take seconds
    (zenoh's reconnect backoff), and a phase that ended 3 s after the heal judged agent 1's
    reconnection rather than its tracking (seen once under load: [track, track, fail])."""
    _needs_netns()
    app = rt_partition  # the application-level run (tests/conftest.RT_PARTITION)
    path = _scenario(tmp_path, "partition_drill", "netsplit_drill", """
[[events]]
t = 2.0
kind = "netsplit"
agents = [1]
cut = "reject"

[[events]]
t = 5.0
kind = "netheal"
agents = [1]
""", clock="real-time")
    net = _run_rt(path, tmp_path / "net", "--netns", *RT_TANH, *RT_LONGER, watch=watch)
    for name, run in (("application-level", app), ("packet-level", net)):
        print(f"{name:18}", [(p["start"], p["live"], p["verdict"], round(p["tail_max_error"], 3))
                             for p in run["phases"]])
    print("detection:", json.dumps(net["detection"]))
    assert [e["kind"] for e in net["events"]] == ["netsplit", "netheal"]
    assert [(p["start"], p["end"]) for p in net["phases"]] == \
        [(p["start"], p["end"]) for p in app["phases"]]
    assert [p["verdict"] for p in net["phases"]] == [p["verdict"] for p in app["phases"]]
    assert net["verdict"] == app["verdict"]
    assert net["phases"][1]["live"] == app["phases"][1]["live"] == [2, 3, 4, 5, 6]
    assert 1 in net["phases"][2]["live"]  # back after the heal
    det = net["detection"][0]
    assert det["kind"] == "netsplit" and det["liveliness_s"] is not None
    back = [e["t"] for e in net["liveliness_events"]
            if e["agent"] == 1 and e["event"] == "alive" and e["t"] > 5.0]
    assert back, "agent 1 did not come back after the heal"
    _assert_cleaned_up(net)


@one_at_a_time
@pytest.mark.network
@pytest.mark.timeout(420)
def test_router_restart_in_client_mode_the_run_goes_on(tmp_path, watch):
    """Client mode, real time: the router process is SIGKILLed at t = 3 s and started again
    on the same port. Every token vanishes, every agent integrates alone meanwhile, the
    clients reconnect by themselves and the run completes its horizon."""
    _needs_netns()
    path = _scenario(tmp_path, "partition_drill", "router_restart_drill",
                     '[[events]]\nt = 3.0\nkind = "router_restart"', clock="real-time")
    s = _run_rt(path, tmp_path / "run", "--netns", "--mode", "client", *RT_TANH, watch=watch)
    assert [e["kind"] for e in s["events"]] == ["router_restart"]
    print(f"new router accepting at t = {s['events'][0]['t_enacted']:.2f} s")
    assert s["rounds"] == 1600  # every agent reached the horizon
    assert not [f for f in s["failures"] if f["role"].startswith("agent")], s["failures"]
    t_kill = 3.0
    for a in range(1, 7):
        ev = [(e["t"], e["event"]) for e in s["liveliness_events"] if e["agent"] == a]
        gone = [t for t, what in ev if what == "gone" and t >= t_kill - 0.1]
        back = [t for t, what in ev if what == "alive" and gone and t > gone[0]]
        assert gone and back, f"agent {a}: {ev}"
        print(f"agent {a}: gone at {gone[0]:.2f} s, back at {back[0]:.2f} s")
    assert any(tmp_path.glob("run-*/logs/router.2.log"))
    assert s["verdict"] == "pass", s.get("verdict_reasons")
    _assert_cleaned_up(s)


@one_at_a_time
@pytest.mark.network
@pytest.mark.timeout(420)
def test_router_restart_in_lockstep(tmp_path, watch):
    """Lock-step: in peer mode the agents' direct links carry every estimate while the router
    is down, and the run equals the simulator; in client mode the supervisor refuses to
    start (lock-step would take the vanished tokens for deaths), saying why."""
    _needs_netns()
    path = _scenario(tmp_path, "fig4_ad_dat", "router_restart_lockstep",
                     '[[events]]\nt = 0.15\nkind = "router_restart"')
    r = run_cli("run", str(path), "--out", str(tmp_path / "client"), "--quiet", "--netns",
                "--mode", "client", "--duration", "0.3", watch=watch)
    assert r.returncode == 2 and "router_restart in lock-step with --mode client" in r.stderr
    s = _run(path, tmp_path / "peer", "--netns", "--duration", "0.3", watch=watch)
    assert [e["kind"] for e in s["events"]] == ["router_restart"]
    assert s["rounds"] == 300 and s["simulator"]["compared_rows"] == 6 * 300
    assert s["simulator"]["max_abs_diff_x"] == 0
    assert (tmp_path / "peer" / "logs" / "router.2.log").exists()
    ev = s["events"][0]
    print(f"router killed at {ev['t_begun']:.2f} s, new one accepting at {ev['t_enacted']:.2f} s, "
          f"run done at {s['wall_seconds']:.2f} s")
    assert ev["t_begun"] < s["wall_seconds"]  # the router was killed while rounds ran
    _assert_cleaned_up(s)
