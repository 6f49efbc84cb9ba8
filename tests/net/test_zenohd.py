"""The router's configuration for the official router (``zenohd -c``), as ``dat-mesh creds``
writes it: read by zenoh's own ``Config.from_file`` (zenohd's parser), it is a router with
the run's mutual TLS and access control. The secure run through it, agents as its clients,
is tests/procs/test_compose.py's local drill."""

from __future__ import annotations

import base64
import json
import stat
import threading
import time
from pathlib import Path

import pytest
import zenoh

from dat_mesh.cli.main import main
from dat_mesh.errors import ScenarioError
from dat_mesh.net.security import Identity
from dat_mesh.net.zconf import agent_config, free_port
from dat_mesh.net.zenohd import ZENOHD_FILE, parse_listen


def creds_with_zenohd(tmp_path: Path, listen: str) -> Path:
    out = tmp_path / "creds"
    assert main(["creds", "fig4", "--run-id", "zd", "--out", str(out), "--router-listen",
                 listen]) == 0
    return out


def get(config: zenoh.Config, path: str) -> object:
    return json.loads(config.get_json(path))


def test_creds_writes_a_zenohd_config_that_zenoh_reads_as_the_routers(tmp_path, capsys):
    out = creds_with_zenohd(tmp_path, "tls/0.0.0.0:7447")
    assert f"`zenohd -c {out / 'router' / ZENOHD_FILE}`" in capsys.readouterr().out
    f = out / "router" / ZENOHD_FILE
    assert stat.S_IMODE(f.stat().st_mode) == 0o600  # it holds the router's private key
    c = zenoh.Config.from_file(str(f))
    assert get(c, "mode") == "router"
    assert get(c, "listen/endpoints") == ["tls/0.0.0.0:7447"]
    assert get(c, "scouting/multicast/enabled") is False
    assert get(c, "scouting/gossip/enabled") is True  # peers learn each other and mesh
    assert get(c, "transport/link/tx/lease") == 1000
    tls = get(c, "transport/link/tls")
    assert isinstance(tls, dict) and tls["enable_mtls"] is True
    for key in ("root_ca_certificate", "listen_certificate", "connect_certificate",
                "listen_private_key", "connect_private_key"):
        assert tls.get(key) is None  # inline, so the file works wherever it is mounted
    text = f.read_text()
    doc = json.loads(text[text.index("{"):])
    inline = doc["transport"]["link"]["tls"]
    for key, file in (("root_ca_certificate", "ca.pem"), ("listen_certificate", "cert.pem"),
                      ("listen_private_key", "key.pem")):
        assert base64.b64decode(inline[f"{key}_base64"]) == (out / "router" / file).read_bytes()
    # the router identity's own access control, as security.py generated it
    assert doc["access_control"] == json.loads((out / "router" / "acl.json").read_text())
    assert get(c, "access_control/default_permission") == "deny"


@pytest.mark.parametrize("bad", ["tcp/0.0.0.0:7447", "tls/0.0.0.0", "0.0.0.0:7447"])
def test_the_router_listens_on_tls_only(bad):
    with pytest.raises(ScenarioError, match="a tls/HOST:PORT endpoint"):
        parse_listen(bad)
    assert parse_listen("tls/[::]:7447") == ("::", 7447)


@pytest.mark.network
@pytest.mark.timeout(120)
def test_a_router_from_the_file_enforces_the_runs_identities(tmp_path):
    port = free_port()
    out = creds_with_zenohd(tmp_path, f"tls/127.0.0.1:{port}")
    router = zenoh.open(zenoh.Config.from_file(str(out / "router" / ZENOHD_FILE)))
    opened: list[zenoh.Session] = []
    try:
        ep = f"tls/127.0.0.1:{port}"
        sup = zenoh.open(agent_config(ep, "client", identity=Identity(out / "supervisor")))
        opened.append(sup)
        got: list[str] = []
        seen = threading.Event()

        def on(sample: zenoh.Sample) -> None:
            got.append(str(sample.key_expr))
            seen.set()

        sub = sup.declare_subscriber("dat/zd/**", on)
        agent = zenoh.open(agent_config(ep, "client", identity=Identity(out / "agent-1")))
        opened.append(agent)
        time.sleep(0.5)  # the subscription reaches the router
        agent.put("dat/zd/est/2", b"forged: agent 1 speaking for agent 2")
        agent.put("dat/zd/est/1", b"its own")
        assert seen.wait(10.0), "nothing arrived through the router"
        time.sleep(0.5)
        assert got == ["dat/zd/est/1"]  # the forged put was dropped by the router's ACL
        sub.undeclare()
        # without a certificate of the run's CA there is no link at all
        with pytest.raises(zenoh.ZError):
            opened.append(zenoh.open(agent_config(ep, "client")))
    finally:
        for s in opened:
            s.close()
        router.close()
