"""Secure by default: per-run certificates, mutual TLS and deny-by-default access control.

Real zenoh sessions on free loopback ports against an embedded router with the run's router
identity. An attacker here holds a real identity's certificate and key but sets no access
control of its own (it controls its own config): what stops it is the ACL of the honest nodes
it links to, the router's and, in peer mode, each peer's.
"""

from __future__ import annotations

import os
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
import zenoh

from dat_mesh.errors import DatMeshError, ScenarioError
from dat_mesh.net.security import (
    IDENTITY_FILES,
    Identity,
    RunCredentials,
    acl_for,
    identity_arg,
)
from dat_mesh.net.transport import RouterHandle, open_router
from dat_mesh.net.zconf import agent_config, apply
from dat_mesh.protocol.channels import RunChannels
from tests.conftest import READER_TIMEOUT, scenario
from tests.netutil import run_cli, scenario_path, summary

RUN = "sec"
# Fig. 2(a): 1-2, 1-3, 2-4, 3-4, 4-5, 4-6, 5-6; agent 4 is a neighbour of both 3 and 5
EDGES = [(1, 2), (1, 3), (2, 4), (3, 4), (4, 5), (4, 6), (5, 6)]
NBRS = {i: sorted({b for a, b in EDGES if a == i} | {a for a, b in EDGES if b == i})
        for i in range(1, 7)}
#: seconds a peer that cannot connect is given to try
SETTLE = 1.5


@pytest.fixture(scope="module")
def creds(tmp_path_factory) -> RunCredentials:
    """Six agents; the injector targets agent 2 only."""
    return RunCredentials.create(tmp_path_factory.mktemp("creds"), RUN, RunChannels(6, NBRS, {2}, {2}))


@pytest.fixture
def router(creds) -> Iterator[RouterHandle]:
    r = open_router(identity=creds.identity("router"))
    try:
        yield r
    finally:
        r.close()


class Sessions:
    """zenoh sessions of one test, every one closed at the end."""

    def __init__(self) -> None:
        self.open: list[zenoh.Session] = []
        self.got: dict[str, list[tuple[str, bytes]]] = {}
        self.lock = threading.Lock()

    def add(self, config: zenoh.Config) -> zenoh.Session:
        s = zenoh.open(config)
        self.open.append(s)
        return s

    def subscribe(self, s: zenoh.Session, tag: str, keys: list[str]) -> None:
        def on(sample: zenoh.Sample) -> None:
            with self.lock:
                self.got.setdefault(tag, []).append((str(sample.key_expr),
                                                     sample.payload.to_bytes()))
        for k in keys:
            s.declare_subscriber(k, on)

    def received(self, tag: str) -> list[tuple[str, bytes]]:
        with self.lock:
            return list(self.got.get(tag, []))

    def wait_for(self, tag: str, item: tuple[str, bytes], timeout: float = 30.0) -> None:
        deadline = time.monotonic() + timeout
        while item not in self.received(tag):
            assert time.monotonic() < deadline, f"{tag} never received {item}: {self.received(tag)}"
            time.sleep(0.05)

    def heard(self, s: zenoh.Session, key: str, payload: bytes, tags: list[str],
              timeout: float = 30.0) -> None:
        """Put ``payload`` on ``key`` from ``s`` every 0.1 s until every one of ``tags`` has
        received it: the routes from ``s`` to them are up (a put before them goes nowhere, and
        a forgery sent then would be "refused" by nobody). Waiting for this, not for a fixed
        time, is what a loaded machine needs."""
        deadline = time.monotonic() + timeout
        while not all((key, payload) in self.received(t) for t in tags):
            assert time.monotonic() < deadline, f"{tags} never received {payload!r} on {key}"
            s.put(key, payload)
            time.sleep(0.1)

    def close(self) -> None:
        for s in self.open:
            try:
                s.close()
            except zenoh.ZError:
                pass


@contextmanager
def sessions() -> Iterator[Sessions]:
    ss = Sessions()
    try:
        yield ss
    finally:
        ss.close()


def honest(creds: RunCredentials, who: str, endpoint: str, mode: str) -> zenoh.Config:
    """A process's config as dat-mesh builds it: its certificate and its ACL."""
    return agent_config(endpoint, mode, identity=creds.identity(who))


def rogue(creds: RunCredentials, who: str, endpoint: str, mode: str) -> zenoh.Config:
    """``who``'s certificate and key, but no access control: what a thief would run."""
    settings = creds.identity(who).zenoh_settings()
    del settings["access_control"]
    return apply(_plain(endpoint, mode), settings)


def _plain(endpoint: str, mode: str) -> zenoh.Config:
    """A bare session: no certificate, no access control."""
    return apply(zenoh.Config(), {"mode": mode, "connect/endpoints": [endpoint],
                       "scouting/multicast/enabled": False,
                       **({"listen/endpoints": ["tls/127.0.0.1:0"]} if mode == "peer" else {})})


def _k(key: str) -> str:
    return f"dat/{RUN}/{key}"


# ------------------------------------------------------------------ credentials on disk
def test_credentials_layout_and_modes(tmp_path):
    t0 = time.perf_counter()
    c = RunCredentials.create(tmp_path / "c", "r", RunChannels(6, NBRS, {2}, {2}))
    dt = time.perf_counter() - t0
    print(f"\n6 agents: {len(c.identities)} identities in {dt * 1000:.0f} ms")
    assert set(c.identities) == {"supervisor", "router", "injector", "inject",
                                 *(f"agent-{i}" for i in range(1, 7))}
    for name in c.identities:
        d = tmp_path / "c" / name
        assert sorted(os.listdir(d)) == sorted(IDENTITY_FILES)
        assert stat.S_IMODE(os.stat(d / "key.pem").st_mode) == 0o600
        assert stat.S_IMODE(os.stat(d).st_mode) == 0o700
    assert not list((tmp_path / "c").rglob("*ca*key*")), "the CA key is never written"
    from cryptography import x509

    cert = x509.load_pem_x509_certificate((tmp_path / "c" / "agent-3" / "cert.pem").read_bytes())
    assert cert.subject.rfc4514_string() == "CN=agent-3"
    sans = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "localhost" in sans.get_values_for_type(x509.DNSName)
    c.forget_private_keys()
    assert not list((tmp_path / "c").rglob("key.pem"))


def test_secrets_leave_the_disk_and_come_back_only_for_the_process_that_reads_them(tmp_path):
    from dat_mesh.net.security import consume, forget_secrets
    from dat_mesh.protocol.auth import load_keyring, write_run_keys

    ch = RunChannels(6, NBRS, {2}, {2})
    c = RunCredentials.create(tmp_path / "c", "r", ch)
    write_run_keys(c.root, "r", ch)
    held = c.take_secrets()
    assert set(held) == set(c.identities) and set(held["supervisor"]) == {"key.pem", "keys.json"}
    assert not [p for p in (tmp_path / "c").rglob("*") if p.name in ("key.pem", "keys.json")]
    with pytest.raises(DatMeshError, match="no message keys"):
        load_keyring(c.root / "agent-3", "r")
    c.restore("agent-3", held)  # for the process about to start as agent 3, and no other
    ident = c.identity("agent-3")
    settings = ident.zenoh_settings()  # read now, inline: the files can go
    kr = load_keyring(c.root / "agent-3", "r")
    consume(ident)
    assert kr.me == "agent-3" and settings["transport/link/tls/connect_private_key_base64"]
    assert sorted(os.listdir(c.root / "agent-3")) == ["acl.json", "ca.pem", "cert.pem"]
    c.restore("agent-4", held)
    assert sorted(str(p.relative_to(c.root)) for p in forget_secrets(c.root)) == [
        "agent-4/key.pem", "agent-4/keys.json"]


def test_acl_names_only_the_peers_a_node_deals_with():
    ch = RunChannels(6, NBRS, {2}, {2})
    subjects = {s["id"] for s in acl_for("agent-3", RUN, ch)["subjects"]}
    assert subjects == {"supervisor", "router", "agent-1", "agent-4"}
    # agent 2 is the injector's target: the injector and `inject` may reach it
    subjects = {s["id"] for s in acl_for("agent-2", RUN, ch)["subjects"]}
    assert subjects == {"supervisor", "router", "agent-1", "agent-4", "injector", "inject"}
    sup = {s["id"] for s in acl_for("supervisor", RUN, ch)["subjects"]}
    assert sup == set(ch.identities()) - {"supervisor"}
    acl = acl_for("agent-4", RUN, ch)
    assert acl["default_permission"] == "deny"
    puts = {r["id"]: r["key_exprs"] for r in acl["rules"]}
    # from a neighbour, only its estimate; to a neighbour, only ours (peers forward nothing)
    assert puts["agent-4-agent-3-put"] == [_k("est/3")]
    assert puts["agent-4-agent-6-recv"] == [_k("est/4")]
    # from the router what agent 4 takes, to it what agent 4 puts
    assert set(puts["agent-4-router-put"]) == {_k(k) for k in ("est/2", "est/3", "est/5",
                                                                "est/6", "cmd/4", "cmd/all",
                                                                "meta/run")}
    assert puts["agent-4-router-recv"] == [_k("seg/agent-4"), _k("est/4"), _k("tel/4"),
                                           _k("status/4")]


def test_identity_argument_is_required_or_explicitly_insecure(tmp_path, creds):
    with pytest.raises(ScenarioError, match="--insecure"):
        identity_arg(None, False)
    assert identity_arg(None, True) is None
    with pytest.raises(ScenarioError):
        identity_arg(creds.root / "agent-1", True)
    with pytest.raises(ScenarioError, match="missing"):
        identity_arg(tmp_path, False)
    assert identity_arg(creds.root / "agent-1", False) == Identity(creds.root / "agent-1")
    with pytest.raises(ScenarioError, match="tls/"):
        agent_config("tcp/127.0.0.1:7447", identity=creds.identity("agent-1"))


@pytest.mark.slow
def test_thousand_agents_credentials_are_practical(tmp_path):
    nbrs = {i: [j for j in (i - 1, i + 1) if 1 <= j <= 1000] for i in range(1, 1001)}
    t0 = time.perf_counter()
    c = RunCredentials.create(tmp_path / "c", "big", RunChannels(1000, nbrs, {1}, {1}))
    dt = time.perf_counter() - t0
    size = sum(f.stat().st_size for f in (tmp_path / "c").rglob("acl.json"))
    print(f"\n1000 agents: {len(c.identities)} identities in {dt:.2f} s, ACLs {size / 1e6:.1f} MB")
    assert len(c.identities) == 1004


# ------------------------------------------------------------------ who gets in
@pytest.mark.network
@pytest.mark.timeout(120)
def test_no_certificate_or_another_cas_cannot_connect(tmp_path, creds, router):
    other = RunCredentials.create(tmp_path / "other", RUN, RunChannels(6, NBRS, {2}, {2}))
    with sessions() as ss:
        sup = ss.add(honest(creds, "supervisor", router.endpoint, "client"))
        ss.subscribe(sup, "sup", [_k("**")])
        for bad in (_plain(router.endpoint, "client"),  # no certificate at all
                    rogue(other, "agent-1", router.endpoint, "client")):  # another run's CA
            with pytest.raises(zenoh.ZError):
                ss.add(bad)
        # a peer does not give up at open: it retries, and gets nowhere
        lurker = ss.add(rogue(other, "agent-1", router.endpoint, "peer"))
        ss.subscribe(lurker, "lurker", [_k("**")])
        time.sleep(SETTLE)
        assert not lurker.info.routers_zid() and not lurker.info.peers_zid()
        ok = ss.add(honest(creds, "agent-1", router.endpoint, "peer"))
        ss.heard(ok, _k("est/1"), b"genuine", ["sup"])
        lurker.put(_k("est/1"), b"forged")
        ok.put(_k("est/1"), b"genuine")
        time.sleep(0.5)
        assert (_k("est/1"), b"forged") not in ss.received("sup")
        # it hears only itself (zenoh delivers a session's own puts locally)
        assert ss.received("lurker") == [(_k("est/1"), b"forged")]


@pytest.mark.network
@pytest.mark.timeout(120)
@pytest.mark.parametrize("mode", ["peer", "client"])
def test_an_agent_identity_puts_only_its_own_keys(creds, router, mode):
    with sessions() as ss:
        a4 = ss.add(honest(creds, "agent-4", router.endpoint, mode))  # neighbour of 3 and 5
        ss.subscribe(a4, "agent-4", [_k("est/3"), _k("est/5"), _k("cmd/all"), _k("cmd/4"),
                                     _k("meta/run"), _k("ctrl/4")])
        a6 = ss.add(honest(creds, "agent-6", router.endpoint, mode))  # neighbour of 5, not of 3
        ss.subscribe(a6, "agent-6", [_k("est/5"), _k("cmd/all"), _k("meta/run")])
        sup = ss.add(honest(creds, "supervisor", router.endpoint, mode))
        ss.subscribe(sup, "sup", [_k("**")])
        thief = ss.add(rogue(creds, "agent-3", router.endpoint, mode))
        ss.heard(thief, _k("est/3"), b"own", ["agent-4", "sup"])
        ss.heard(sup, _k("cmd/all"), b"supervisor", ["agent-4", "agent-6"])
        if mode == "peer":  # the peers meshed directly, over mutual TLS, through router gossip
            want = {str(a6.zid()), str(sup.zid()), str(thief.zid())}
            deadline = time.monotonic() + 30
            while not want <= (peers := {str(z) for z in a4.info.peers_zid()}):
                assert time.monotonic() < deadline, peers
                time.sleep(0.1)
        for key in ("est/5", "cmd/all", "cmd/4", "meta/run", "ctrl/4"):
            thief.put(_k(key), b"forged")
        thief.put(_k("est/3"), b"own")
        sup.put(_k("cmd/all"), b"supervisor")
        sup.put(_k("meta/run"), b"supervisor")
        ss.wait_for("agent-4", (_k("est/3"), b"own"))
        for tag in ("agent-4", "agent-6"):
            ss.wait_for(tag, (_k("cmd/all"), b"supervisor"))
            ss.wait_for(tag, (_k("meta/run"), b"supervisor"))
        ss.wait_for("sup", (_k("est/3"), b"own"))
        time.sleep(0.5)
        for tag in ("agent-4", "agent-6", "sup"):
            forged = [k for k, p in ss.received(tag) if p == b"forged"]
            assert forged == [], f"{tag} received agent-3's forgeries on {forged}"


@pytest.mark.network
@pytest.mark.timeout(120)
@pytest.mark.parametrize("mode", ["peer", "client"])
def test_the_injector_identity_puts_only_its_targets_control(creds, router, mode):
    with sessions() as ss:
        agents = {}
        for a in (2, 3):
            agents[a] = ss.add(honest(creds, f"agent-{a}", router.endpoint, mode))
            ss.subscribe(agents[a], f"agent-{a}", [_k(f"ctrl/{a}"), _k("cmd/all")])
        thief = ss.add(rogue(creds, "injector", router.endpoint, mode))
        ss.heard(thief, _k("ctrl/2"), b"target", ["agent-2"])
        for _ in range(3):
            thief.put(_k("ctrl/3"), b"forged")
            thief.put(_k("cmd/all"), b"forged")
            thief.put(_k("ctrl/2"), b"target")
        ss.wait_for("agent-2", (_k("ctrl/2"), b"target"))
        time.sleep(0.5)
        assert ss.received("agent-3") == []
        assert all(p == b"target" for _, p in ss.received("agent-2"))


@pytest.mark.network
@pytest.mark.timeout(120)
def test_the_inject_identity_reaches_the_injectable_agents_control_and_nothing_else(creds, router):
    """`inject` may put the control channel of the agents the scenario opens to it (agent 2
    here) and nothing else: not another agent's control, estimates or commands."""
    with sessions() as ss:
        a2 = ss.add(honest(creds, "agent-2", router.endpoint, "peer"))
        ss.subscribe(a2, "agent-2", [_k("ctrl/2"), _k("est/1"), _k("cmd/all")])
        a3 = ss.add(honest(creds, "agent-3", router.endpoint, "peer"))
        ss.subscribe(a3, "agent-3", [_k("ctrl/3")])
        op = ss.add(rogue(creds, "inject", router.endpoint, "peer"))
        ss.heard(op, _k("ctrl/2"), b"operator", ["agent-2"])
        op.put(_k("est/1"), b"forged")
        op.put(_k("cmd/all"), b"forged")
        op.put(_k("ctrl/3"), b"not open to inject")
        op.put(_k("ctrl/2"), b"operator")
        ss.wait_for("agent-2", (_k("ctrl/2"), b"operator"))
        time.sleep(0.5)
        assert set(ss.received("agent-2")) == {(_k("ctrl/2"), b"operator")}
        assert ss.received("agent-3") == []


@pytest.mark.network
@pytest.mark.timeout(120)
@pytest.mark.parametrize("mode", ["peer", "client"])
def test_liveliness_tokens_only_under_ones_own_name(creds, router, mode):
    with sessions() as ss:
        watcher = ss.add(honest(creds, "agent-4", router.endpoint, mode))
        early = ss.add(honest(creds, "agent-1", router.endpoint, mode))  # a neighbour of 3
        seen: list[str] = []
        live: list[str] = []
        # one agent watches from before the tokens are declared, as they appear
        early.liveliness().declare_subscriber(_k("alive/**"), lambda s: live.append(str(s.key_expr)))
        thief = ss.add(rogue(creds, "agent-3", router.endpoint, mode))
        # kept in a list: a dropped token object is undeclared
        # an agent's token names the session that declares it: agent 3's identity may
        # declare alive/agent/3/<any session>, nothing else (not even the bare alive/agent/3)
        own = "alive/agent/3/" + str(thief.info.zid())

        def until(names: list[str], timeout: float = 30.0) -> None:
            deadline = time.monotonic() + timeout
            while _k(own) not in names:
                assert time.monotonic() < deadline, names
                time.sleep(0.05)

        tokens = [thief.liveliness().declare_token(_k(k))
                  for k in ("alive/agent/5/abc", "alive/supervisor", "alive/agent/3", own)]
        until(live)  # the tokens got through, as far as they get
        # the other, as agents start: with the tokens already alive (history)
        watcher.liveliness().declare_subscriber(_k("alive/**"),
                                                lambda s: seen.append(str(s.key_expr)), history=True)
        until(seen)
        time.sleep(0.5)
        assert set(seen) == {_k(own)}, seen
        assert set(live) == {_k(own)}, live
        assert len(tokens) == 4


# ------------------------------------------------------------------ whole runs
def _assert_secure_run(out: Path, rounds: int) -> None:
    s = summary(out)
    assert s["security"]["mode"] == "mtls-acl" and s["security"]["link"] == "tls"
    assert s["endpoint"].startswith("tls/127.0.0.1:")
    assert s["rounds"] == rounds
    assert s["simulator"]["max_abs_diff_x"] == 0
    left = [p for p in (out / "creds").rglob("*") if p.name in ("key.pem", "keys.json")]
    assert not left, f"the run's secrets outlived it: {left}"
    assert (out / "creds" / "agent-1" / "cert.pem").is_file()


@pytest.mark.network
@pytest.mark.timeout(READER_TIMEOUT)
def test_run_is_secure_by_default_and_equals_the_simulator(fig4_drill):
    """Peer mode, no security option given: the robust run of the Fig. 4 drill."""
    for run in ("baseline", "robust"):
        _assert_secure_run(Path(fig4_drill["drill"][run]["dir"]), fig4_drill["scenario"].n_rounds)


@pytest.mark.network
@pytest.mark.timeout(300)
def test_run_in_client_mode_is_secure_by_default_and_equals_the_simulator(tmp_path, watch):
    out = tmp_path / "run"
    r = run_cli("run", scenario_path("fig4_ad_dat"), "--duration", "1.0", "--out", str(out),
                "--quiet", "--mode", "client", watch=watch)
    assert r.returncode == 0, r.stderr[-3000:]
    _assert_secure_run(out, 1000)


@pytest.mark.network
@pytest.mark.timeout(300)
def test_insecure_run_says_so(tmp_path, watch):
    out = tmp_path / "run"
    r = run_cli("run", scenario_path("fig4_ad_dat"), "--duration", "1.0", "--out", str(out),
                "--quiet", "--insecure", watch=watch)
    assert r.returncode == 0, r.stderr[-3000:]
    s = summary(out)
    assert s["security"] == {"mode": "insecure", "link": "tcp", "access_control": None,
                             "message_auth": None}
    assert s["endpoint"].startswith("tcp/127.0.0.1:")
    assert s["simulator"]["max_abs_diff_x"] == 0
    assert not (out / "creds").exists()


def test_external_router_without_credentials_is_refused(tmp_path, watch):
    r = run_cli("run", scenario_path("fig4_ad_dat"), "--duration", "0.1", "--out",
                str(tmp_path / "o"), "--quiet", "--router", "tls/127.0.0.1:1", watch=watch)
    assert r.returncode == 2 and "--creds" in r.stderr and "Traceback" not in r.stderr


def test_scenario_credentials_match_the_scenario(tmp_path):
    sc = scenario("fig4_ad_dat")
    c = RunCredentials.for_scenario(tmp_path / "c", "r", sc)
    assert "injector" in c.identities  # eq. 49 disturbs every agent
    assert Path(c.root / "run.json").is_file()
    assert RunCredentials.load(c.root).run == "r"


def _get(config: zenoh.Config, key: str) -> object:
    import json

    return json.loads(config.get_json(key))


def test_secure_configs_listen_on_loopback_tls_with_mtls_and_the_acl(tmp_path, creds):
    from dat_mesh.net.zconf import router_config

    r = router_config(7447, identity=creds.identity("router"))
    assert _get(r, "listen/endpoints") == ["tls/127.0.0.1:7447"]
    assert _get(r, "transport/link/tls/enable_mtls") is True
    assert _get(r, "access_control/default_permission") == "deny"
    peer = agent_config("tls/10.0.0.5:7447", "peer", identity=creds.identity("agent-2"))
    assert _get(peer, "listen/endpoints") == ["tls/127.0.0.1:0"]  # loopback unless told
    # the certificate and the key inline: the files may go once the session is open
    import base64

    cert = (creds.root / "agent-2" / "cert.pem").read_bytes()
    assert base64.b64decode(str(_get(peer, "transport/link/tls/connect_certificate_base64"))) == cert
    wide = agent_config("tls/10.0.0.5:7447", "peer", listen="tls/0.0.0.0:0",
                        identity=creds.identity("agent-2"))
    assert _get(wide, "listen/endpoints") == ["tls/0.0.0.0:0"]
    insecure = agent_config("tcp/10.0.0.5:7447", "peer")
    assert _get(insecure, "listen/endpoints") == ["tcp/127.0.0.1:0"]
    # a user's zenoh file reaches the router too, under our settings
    f = tmp_path / "z.json5"
    f.write_text('{ transport: { link: { tx: { batch_size: 4096 } } }, mode: "peer" }')
    ro = router_config(7447, override=f, identity=creds.identity("router"))
    assert _get(ro, "transport/link/tx/batch_size") == 4096 and _get(ro, "mode") == "router"


def test_every_program_takes_the_same_security_options():
    import agents.__main__
    import injector.__main__
    from dat_mesh.cli.main import build_parser

    d = "/c/x"
    for argv in (["router", "--identity", d, "--zenoh-config", "z"],
                 ["inject", "s.toml", "--run-id", "r", "--router", "tls/h:1", "--agents", "1",
                  "--identity", d, "--zenoh-config", "z", "--listen", "tls/0.0.0.0:0"],
                 ["run", "s.toml", "--creds", "/c", "--zenoh-config", "z"]):
        build_parser().parse_args(argv)
    agents.__main__.build_parser().parse_args(["--id", "1", "--run", "r", "--connect", "tls/h:1",
                                               "--identity", d, "--zenoh-config", "z",
                                               "--listen", "tls/0.0.0.0:0"])
    injector.__main__.build_parser().parse_args(["--scenario", "s", "--run", "r", "--connect",
                                                 "tls/h:1", "--insecure", "--zenoh-config", "z"])
    r = subprocess.run([sys.executable, "-m", "agents", "--id", "1", "--run", "r", "--connect",
                        "tcp/127.0.0.1:1", "--scenario", scenario_path("fig4_ad_dat")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--insecure" in r.stderr, r.stderr


def test_processes_do_not_load_the_crypto_library():
    """Only credential generation needs it: an agent reads paths and an ACL file, zenoh does TLS."""
    code = ("import sys, agents.__main__, dat_mesh.procs.agent, injector.__main__, dat_mesh.net.zconf; "
            "print('cryptography' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == "False", r.stderr
