"""The compose topology across network namespaces: every process on its own "host".

A hub namespace holds a bridge (10.213.7.1/24) and the router; the supervisor, each agent and
the injector get a namespace of their own, joined to the bridge by a veth pair with an address
in 10.213.7.0/24. The subnet exists only inside the namespaces this test creates (nothing is
added to the root namespace), so it reaches nothing else. The drill is the one of
``test_compose.py`` (the compose file's commands), with ``ip netns exec NS`` in front.
Needs root and ``ip`` with netns support; skipped otherwise. The hosts are
:class:`dat_mesh.net.netns.Hosts`, which ``dat-mesh run --netns`` uses too.
"""

from __future__ import annotations

import pytest

from dat_mesh.net.netns import SUBNET, Hosts, ip, why_not
from tests.procs.test_compose import Procs, assert_equals_simulator, load_compose, project_services, run_drill

pytestmark = [pytest.mark.network, pytest.mark.realtime]

ROUTER_PORT = 7447  # free by construction: the hub namespace is new


@pytest.mark.timeout(150)
def test_compose_topology_across_namespaces(tmp_path):
    why = why_not(nft=False)
    if why:
        pytest.skip(why)
    compose = load_compose()
    # supervisor, injector, agent1..agent6 (the router runs in the hub, creds on the host)
    names = sorted(n for n in project_services(compose) if n not in ("creds", "router"))
    with Hosts(names) as hosts, Procs(tmp_path / "logs") as procs:
        s = run_drill(procs, compose, router_host=f"{SUBNET}.1", router_port=ROUTER_PORT,
                      out=tmp_path / "run", where=hosts.prefix, budget=120.0)
        netns = set(ip("netns", "list").stdout.split())
        assert {hosts.ns(n) for n in ["hub", *names]} <= netns
    assert_equals_simulator(s)
    assert s["endpoint"] == f"tls/{SUBNET}.1:{ROUTER_PORT}"
    assert s["security"]["mode"] == "mtls-acl"
    assert not {hosts.ns(n) for n in ["hub", *names]} & set(ip("netns", "list").stdout.split())
