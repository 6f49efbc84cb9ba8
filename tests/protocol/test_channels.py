"""The one table of channels: ACLs, message keys and the per-key sender rule all come from it
and agree, identity by identity and key by key."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from dat_mesh.net.security import RunCredentials
from dat_mesh.protocol import identity as ident
from dat_mesh.protocol.auth import load_keyring
from dat_mesh.protocol.channels import RunChannels, sender_of
from dat_mesh.protocol.keyexpr import parse_key
from dat_mesh.spec.scenario import with_overrides
from tests.conftest import scenario

RUN = "chan"


def _scenarios():
    fig4 = scenario("fig4_ad_dat")
    return {
        "fig4": fig4,  # injections on some agents: an injector with targets
        "fig8": scenario("fig8_aa_dat"),
        "fig6": scenario("fig6_leave_rejoin"),
        "open": with_overrides(scenario("rt_dat_six"), **{"run.injectable": [2, 5]}),
        "hosts": with_overrides(fig4, **{"run.hosts": 3}),
    }


def _acl_rules(root: Path, name: str) -> dict[str, list[str]]:
    acl = json.loads((root / name / "acl.json").read_text())
    return {r["id"]: [k.removeprefix(f"dat/{RUN}/") for k in r["key_exprs"]] for r in acl["rules"]}


@pytest.mark.parametrize("which", ["fig4", "fig8", "fig6", "open", "hosts"])
def test_acls_and_keys_generated_from_the_table_agree(tmp_path, which):
    """Read back what was written: the router's ACL (what each identity may put and take),
    every identity's keys file, and the sender rule of the keys. For every key an identity may
    put, it holds a key towards each identity the router forwards it to (and the supervisor,
    the notary), and each of those holds the same pair; no keys file holds a pair that no
    flow of the ACL uses; the sender rule names the putter."""
    sc = _scenarios()[which]
    ch = RunChannels.of_scenario(sc)
    RunCredentials.for_scenario(tmp_path, RUN, sc)
    router = _acl_rules(tmp_path, ident.ROUTER)
    rings = {n: load_keyring(tmp_path / n, RUN) for n in ch.identities() if n != ident.ROUTER}
    used: dict[str, set[tuple[str, str]]] = {n: set() for n in rings}
    puts_seen = 0
    for name in rings:
        for key in router.get(f"router-{name}-put", []):
            if key.startswith("alive/"):
                continue
            me = ident.on_wire(name)
            assert sender_of(parse_key(f"dat/{RUN}/{key}")) == me, (name, key)
            takers = [p for p in rings if key in router.get(f"router-{p}-recv", [])
                      or (p == ident.SUPERVISOR and p != name)]
            assert takers, f"nobody takes {key} from {name}"
            assert set(ch.recipients(key)) == {ident.on_wire(p) for p in takers} | {ident.SUPERVISOR}
            for p in takers:
                pair = (me, ident.on_wire(p))
                assert rings[name].key(*pair) is not None, (name, key, p)
                assert rings[p].key(*pair) is not None, (p, key, name)
                assert rings[name].key(*pair) == rings[p].key(*pair)
                used[name].add(pair)
                used[p].add(pair)
            puts_seen += 1
    assert puts_seen >= len(rings) - 2  # every process puts something (inject may not)
    for name, ring in rings.items():
        if ring.master is not None:
            continue  # the supervisor derives any pair
        held = {pair for pair in ring.pairs}
        # a file holds both directions of each pair it uses
        wanted = used[name] | {(b, a) for a, b in used[name]}
        assert held == wanted, (name, sorted(held ^ wanted))


def test_only_the_supervisor_holds_the_master_and_the_router_no_keys(tmp_path):
    sc = scenario("fig4_ad_dat")
    RunCredentials.for_scenario(tmp_path, RUN, sc)
    assert not (tmp_path / ident.ROUTER / "keys.json").exists()
    for d in tmp_path.iterdir():
        if (d / "keys.json").exists():
            doc = json.loads((d / "keys.json").read_text())
            assert ("master" in doc) == (d.name == ident.SUPERVISOR)


def test_the_injector_seals_only_for_its_targets():
    """The disagreement that was: keys gave every agent an injector pair while the ACL let the
    injector take only its targets' progress."""
    ch = RunChannels(6, {1: [2], 2: [1, 3], 3: [2], 4: [5], 5: [4, 6], 6: [5]}, {2}, {2, 5})
    assert ch.recipients("status/2") == ["supervisor", "injector"]
    assert ch.recipients("status/3") == ["supervisor"]
    assert "injector" not in ch.wire_peers("agent-3")
    assert "injector" in ch.wire_peers("agent-5")  # injectable: `inject` speaks as the injector
    assert ch.recipients("est/2") == ["agent-1", "agent-3", "supervisor"]
    assert ch.recipients("ctrl/5") == ["agent-5", "supervisor"]
    assert ch.role("inject").puts == ("seg/injector", "ctrl/2", "ctrl/5")
    # `inject` reads the telemetry of the agents open to it (what they applied), nothing else
    assert ch.role("inject").receives == ("cmd/all", "meta/run", "tel/2", "tel/5")
    assert ch.recipients("tel/5") == ["supervisor", "injector"]
    assert ch.recipients("status/5") == ch.recipients("tel/3") == ["supervisor"]
    assert "tel/5" not in ch.role("injector").receives  # the injector serves agent 2 only
    assert ch.role("injector").puts == ("seg/injector", "ctrl/2", "status/injector")
    with pytest.raises(KeyError):
        ch.recipients("ctrl/3")  # nobody may put it


def test_hosts_have_no_injector_and_declare_their_agents_tokens():
    ch = RunChannels(4, {1: [2], 2: [1, 3], 3: [2, 4], 4: [3]}, {1}, {1}, blocks=[[1, 2], [3, 4]])
    assert ch.processes() == ["host-0", "host-1"]
    assert ch.role("host-0").tokens == ("alive/agent/1/*", "alive/agent/2/*")
    assert ch.recipients("blk/0/1") == ["host-1", "supervisor"]
    assert "injector" not in ch.identities()


@pytest.mark.parametrize("name, parsed", [
    ("agent-3", ident.Parsed("agent", 3)), ("host-0", ident.Parsed("host", 0)),
    ("host-12", ident.Parsed("host", 12)), ("supervisor", ident.Parsed("supervisor")),
    ("inject", ident.Parsed("inject")), ("router", ident.Parsed("router")),
    ("agent-0", None), ("agent-03", None), ("agent-", None), ("agent-x", None), ("host--1", None),
    ("agent-٣", None), ("Agent-3", None), ("injector2", None)])
def test_identities_parse_and_print_in_one_place(name, parsed):
    assert ident.parse(name) == parsed
    if parsed is not None and parsed.number is not None:
        printed = ident.agent(parsed.number) if parsed.kind == "agent" else ident.host(parsed.number)
        assert printed == name


def test_recipient_codes_are_distinct():
    names = [ident.agent(a) for a in (1, 2, 999)] + [ident.host(h) for h in (0, 1)] + [
        ident.SUPERVISOR, ident.INJECTOR]
    codes = [ident.code_of(n) for n in names]
    assert len(set(codes)) == len(codes)
    with pytest.raises(Exception, match="receives no sealed"):
        ident.code_of(ident.ROUTER)
