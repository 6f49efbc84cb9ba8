"""Agent hosts: a block of agents per process (``run.hosts``), in the simulated world.

The block cores (:mod:`dat_mesh.engine.block`) exchange real encoded block messages in virtual
time (:class:`dat_mesh.sim.world.HostWorld`); lock-step with hosts equals the simulator to the
bit, with leaves and rejoins of agents inside a block, lost and duplicated messages.
"""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from dat_mesh.cli.bench import large_scenario
from dat_mesh.engine.block import boundary
from dat_mesh.errors import ScenarioError, WireError
from dat_mesh.protocol import wire
from dat_mesh.sim.simulator import simulate
from dat_mesh.sim.world import HostWorld
from dat_mesh.spec.scenario import load_scenario, with_overrides


def _max_diff(sc, out) -> float:
    rec = simulate(sc, record_every=1)
    assert np.array_equal(out.running, rec.running), "membership timeline differs"
    run = rec.running
    assert not np.isnan(out.x[run]).any(), "a running agent's round is missing"
    return float(max(np.abs(out.x[run] - rec.x[run]).max(), np.abs(out.u[run] - rec.u[run]).max(),
                     np.abs(out.z[run] - rec.z[run]).max()))


def test_fig4_on_two_hosts_equals_simulator():
    sc = with_overrides(load_scenario("scenarios/fig4_ad_dat.toml"),
                        **{"run.duration": 0.6, "run.hosts": 2})
    out = HostWorld(sc, seed=3).run()
    assert out.finished
    assert _max_diff(sc, out) <= 1e-9
    assert out.drops == {0: {}, 1: {}}


def leave_rejoin_300(rounds: int = 300):
    """300 agents (random sparse graph, mean degree 4, AD-DAT) on 3 hosts; agent 150 (host 1,
    agents 101-200) leaves at round 80 and rejoins with a fresh state at round 160, agent 120
    leaves at 200 and rejoins preserved at 240."""
    sc = large_scenario(300, rounds, "ad-dat")
    h = sc.run.dt
    return with_overrides(sc, **{"run.hosts": 3, "events": [
        {"t": 80 * h, "kind": "leave", "agents": [150]},
        {"t": 160 * h, "kind": "rejoin", "agents": [150], "state": "fresh"},
        {"t": 200 * h, "kind": "leave", "agents": [120]},
        {"t": 240 * h, "kind": "rejoin", "agents": [120], "state": "preserved"},
    ]})


def test_300_agents_three_hosts_leave_rejoin_equals_simulator():
    sc = leave_rejoin_300()
    assert sc.host_blocks()[1][0] == 101 and 150 in sc.host_blocks()[1]
    out = HostWorld(sc, seed=1).run()
    assert out.finished
    assert _max_diff(sc, out) <= 1e-9
    assert not out.running[100, 149] and out.running[170, 149]


def test_300_agents_three_hosts_lossy_network_equals_simulator():
    """5 % of block messages lost, 5 % duplicated: re-sends and answers carry the rounds."""
    sc = leave_rejoin_300(200)
    out = HostWorld(sc, seed=7, loss=0.05, dup=0.05).run()
    assert out.finished
    assert _max_diff(sc, out) <= 1e-9
    reasons = {r for d in out.drops.values() for r in d}
    assert reasons <= {"late", "duplicate", "stale"}, out.drops


def test_one_host_per_agent_blocks_equal_simulator():
    sc = with_overrides(load_scenario("scenarios/fig4_ad_dat.toml"),
                        **{"run.duration": 0.3, "run.hosts": 6})
    out = HostWorld(sc, seed=2).run()
    assert out.finished and _max_diff(sc, out) <= 1e-9


# ------------------------------------------------------------------ scenario validation
def test_hosts_crash_must_name_a_whole_host():
    sc = load_scenario("scenarios/fig4_ad_dat.toml")
    with pytest.raises(ScenarioError) as e:
        with_overrides(sc, **{"run.hosts": 2, "events": [{"t": 0.1, "kind": "crash", "agents": [2]}]})
    assert "events[1].agents" in str(e.value) and "whole block" in str(e.value)
    ok = with_overrides(sc, **{"run.hosts": 2, "events": [{"t": 0.1, "kind": "crash",
                                                            "agents": [1, 2, 3]}]})
    assert ok.host_blocks() == [[1, 2, 3], [4, 5, 6]]


def test_hosts_explicit_mapping_and_bounds():
    sc = load_scenario("scenarios/fig4_ad_dat.toml")
    assert with_overrides(sc, **{"run.hosts": [[6, 1], [2, 3, 4, 5]]}).host_blocks() == [
        [1, 6], [2, 3, 4, 5]]
    for bad in ([[1, 2], [2, 3, 4, 5, 6]], [[1, 2, 3]], 7):
        with pytest.raises(ScenarioError, match="run.hosts"):
            with_overrides(sc, **{"run.hosts": bad})
    assert sc.host_blocks() is None


# ------------------------------------------------------------------ the block codec
def test_block_codec_drops_malformed_and_forged():
    x = np.arange(6.0).reshape(3, 2)
    good = wire.encode_block(1, 0, 5, 9, x)
    f = wire.decode_block(good, key_from=1, key_to=0, rows=3, dim=2)
    assert f["k"] == 5 and np.array_equal(f["x"], x)

    def reason(payload: bytes, **kw) -> str:
        args = {"key_from": 1, "key_to": 0, "rows": 3, "dim": 2, **kw}
        with pytest.raises(WireError) as e:
            wire.decode_block(payload, **args)
        return e.value.reason

    assert reason(good, key_from=2) == "sender_mismatch"  # another host's message on our key
    assert reason(good, key_to=2) == "sender_mismatch"
    assert reason(good, rows=4) == "dimension"
    assert reason(wire.encode_block(1, 0, 5, 9, x[:2]), rows=3) == "dimension"
    assert reason(wire.encode_block(1, 0, 5, 9, np.full((3, 2), np.nan))) == "non_finite"
    assert reason(b"\xc1garbage") == "undecodable"
    assert reason(b"\x00" * 10_000) == "oversize"
    obj = msgpack.unpackb(good)
    assert reason(msgpack.packb({**obj, "extra": 1})) == "schema"
    assert reason(msgpack.packb({**obj, "k": -1})) == "schema"
    assert reason(msgpack.packb({**obj, "v": 9})) == "version"
    assert reason(msgpack.packb({**obj, "x": [1.0] * 6})) == "schema"


def test_boundary_rows_are_one_graph_for_both_ends():
    sc = with_overrides(large_scenario(100, 10), **{"run.hosts": 4})
    bnd = boundary(sc, sc.host_blocks())
    host = {a - 1: h for h, ids in enumerate(sc.host_blocks()) for a in ids}
    for (a, b), rows in bnd.items():
        assert all(host[int(r)] == a for r in rows) and (b, a) in bnd


# ------------------------------------------------------------------ identities and keys
def test_host_identities_acl_and_pair_keys(tmp_path):
    from dat_mesh.net.security import acl_for
    from dat_mesh.protocol.auth import RunSecrets, load_keyring, write_keys
    from dat_mesh.protocol.channels import RunChannels

    sc = with_overrides(large_scenario(30, 10), **{"run.hosts": 3})
    blocks = sc.host_blocks()
    ch = RunChannels.of_scenario(sc)
    assert not any(r.startswith("agent-") for r in ch.identities())
    peers = ch.host_peers()
    h0 = ch.role("host-0")
    assert set(h0.puts) == {f"blk/0/{b}" for b in peers[0]} | {"htel/0", "hstatus/0",
                                                                "seg/host-0"}
    assert set(h0.tokens) == {f"alive/agent/{a}/*" for a in blocks[0]}
    assert set(h0.receives) == {f"blk/{b}/0" for b in peers[0]} | {"cmd/all", "meta/run"}
    acl = acl_for("host-0", "r1", ch)
    assert acl["default_permission"] == "deny"
    assert {s["id"] for s in acl["subjects"]} == {"supervisor", "router",
                                                  *(f"host-{b}" for b in peers[0])}
    # pair keys: host 1 opens host 0's block message; another host's key cannot forge it
    sec = RunSecrets.new("r1")
    write_keys(tmp_path, sec, ch)
    k0, k1 = load_keyring(tmp_path / "host-0", "r1"), load_keyring(tmp_path / "host-1", "r1")
    assert peers[0] and 1 in peers[0]
    key = "dat/r1/blk/0/1"
    k0.set_recipients(key, ["host-1", "supervisor"])
    sealed = k0.seal(key, b"payload")
    assert k1.open(key, sealed) == b"payload"
    assert sec.keyring("supervisor").open(key, sealed) == b"payload"
    # holding host 1's keys does not let anyone speak as host 0 (the key names the sender)
    k1.set_recipients(key, ["supervisor"])
    with pytest.raises(WireError, match="auth"):
        sec.keyring("supervisor").open(key, k1.seal(key, b"forged"))
    with pytest.raises(WireError, match="auth"):
        k1.open("dat/r1/blk/2/1", sealed)  # moved to another host's key: the tag fails


def test_crash_of_a_whole_host_equals_simulator():
    """A crash names a whole block (the scenario demands it): that host exits at the round,
    the others run on without its agents, as the simulator's crash of those agents."""
    sc = large_scenario(60, 200)
    h = sc.run.dt
    sc = with_overrides(sc, **{"run.hosts": 3, "events": [
        {"t": 90 * h, "kind": "crash", "agents": list(range(41, 61))}]})
    out = HostWorld(sc, seed=4).run()
    assert out.finished
    assert _max_diff(sc, out) <= 1e-9
    assert not out.running[100:, 40:].any() and out.running[100:, :40].all()


# ------------------------------------------------------------------ agent hosts in real time
def _rt(sc, **more):
    return with_overrides(sc, **{"run.clock": "real-time", **more})


@pytest.mark.parametrize("hosts", [2, 3])
def test_realtime_hosts_with_every_block_on_time_have_the_simulators_bits(hosts):
    """Time-triggered rounds: a round whose neighbouring hosts' blocks all came before its
    receive deadline is the simulator's step, so with the links well inside a tick (50 us +
    jitter at h = 1 ms) the whole run is the simulator's, bit for bit."""
    sc = _rt(load_scenario("scenarios/fig4_ad_dat.toml"),
             **{"run.duration": 0.6, "run.hosts": hosts})
    w = HostWorld(sc, seed=3)
    out = w.run()
    assert out.finished
    rec = simulate(sc, record_every=1)
    assert np.array_equal(out.x, rec.x) and np.array_equal(out.z, rec.z)
    assert np.array_equal(out.u, rec.u)
    for core in w.cores:
        assert core.rt["ticks"] == sc.n_rounds and core.rt["deadline"] == 0, core.rt
        assert core.rt["catchup"] == 0
    # virtual time: the last round was computed when it was due, not sooner
    assert out.t_end == pytest.approx((sc.n_rounds - 1) * sc.run.dt, abs=2 * sc.run.dt)


def test_realtime_hosts_go_on_at_the_deadline_without_a_lost_block():
    """5 % of block messages lost (none re-sent in real time, but a first one): a round whose
    block is missing goes on at its receive deadline with the newest x of that host; the run
    keeps its clock, stays finite and tracks within twice the simulator's error (measured:
    1.35x over 1 s, 1.47x over 3 s; 10 % loss 2.2-2.3x)."""
    sc = _rt(load_scenario("scenarios/fig4_ad_dat.toml"),
             **{"run.duration": 1.0, "run.hosts": 3})
    w = HostWorld(sc, seed=5, loss=0.05)
    out = w.run()
    assert out.finished and np.isfinite(out.x).all()
    assert all(c.rt["ticks"] == sc.n_rounds for c in w.cores)
    deadline = sum(c.rt["deadline"] for c in w.cores)
    assert deadline > 0.02 * sc.n_rounds, [c.rt for c in w.cores]
    rec = simulate(sc, record_every=1)
    tail = sc.n_rounds // 2
    target = rec.target()[tail:]
    err, sim = np.abs(out.x[tail:] - target).max(), np.abs(rec.x[tail:] - target).max()
    assert sim < err <= 2 * sim, (err, sim)


def test_realtime_hosts_refuse_membership_events():
    sc = load_scenario("scenarios/fig6_leave_rejoin.toml")
    with pytest.raises(ScenarioError, match="events") as e:
        _rt(sc, **{"run.hosts": 2})
    assert "real time" in str(e.value)
