"""The router identity's configuration for the official router: ``zenohd -c zenohd.json5``.

``dat-mesh creds`` writes ``<creds>/router/zenohd.json5`` beside the router's certificate: the
settings :func:`dat_mesh.net.zconf.router_settings` gives the embedded router (mode router,
the ``tls/`` listener, multicast off, gossip on so that peers mesh, the lease, shared memory
off) with the router identity's mutual TLS and access control
(:meth:`dat_mesh.net.security.Identity.zenoh_settings`, the ACL of ``acl.json`` as it is), as
one nested JSON5 document in the form zenoh's configuration files take (``listen.endpoints``,
``transport.link.tls``, ``access_control``). The certificates and the key are inline
(``root_ca_certificate_base64``, ``listen_private_key_base64``, ...), so the file works
wherever it is mounted (docker-compose mounts the router's directory at /identity of the
``eclipse/zenoh`` image) and holds the router's private key: mode 0600, like ``key.pem``.

The tests load it with zenoh's own ``zenoh.Config.from_file``, the parser zenohd uses, into a
router-mode session, and run a secure run through it (tests/net/test_zenohd.py,
tests/procs/test_compose.py).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from dat_mesh.errors import ScenarioError
from dat_mesh.net.security import ROUTER, Identity, RunCredentials
from dat_mesh.net.zconf import DEFAULT_LEASE_MS, router_settings

ZENOHD_FILE = "zenohd.json5"
#: where the router listens unless told: as ``dat-mesh router`` does (a container: 0.0.0.0)
DEFAULT_LISTEN = "tls/127.0.0.1:7447"


def parse_listen(endpoint: str) -> tuple[str, int]:
    """``tls/0.0.0.0:7447`` -> ``("0.0.0.0", 7447)``; a secure router listens on tls/ only."""
    scheme, _, rest = endpoint.partition("/")
    host, _, port = rest.rpartition(":")
    if scheme != "tls" or not host or not port.isdigit():
        raise ScenarioError("--router-listen", endpoint,
                            "a tls/HOST:PORT endpoint, e.g. tls/0.0.0.0:7447")
    return host.strip("[]"), int(port)


def nest(settings: dict[str, Any]) -> dict[str, Any]:
    """``{"transport/link/tx/lease": 1000}`` -> ``{"transport": {"link": {"tx": {"lease":
    1000}}}}``: zconf's leaf paths as the nested document a config file holds."""
    out: dict[str, Any] = {}
    for path, value in settings.items():
        cur = out
        *tables, leaf = path.split("/")
        for t in tables:
            cur = cur.setdefault(t, {})
        cur[leaf] = value
    return out


def zenohd_config(identity: Identity, listen: str = DEFAULT_LISTEN,
                  lease_ms: int = DEFAULT_LEASE_MS) -> dict[str, Any]:
    """The router's zenoh configuration for ``identity`` (the run's ``router``), listening on
    ``listen``, with its certificates and key inline."""
    host, port = parse_listen(listen)
    # Identity.zenoh_settings gives the certificates and the key inline already (the
    # ``*_base64`` keys zenoh's TLS link reads), so the file names no path of this machine
    return nest(router_settings(port, host, lease_ms, identity))


def write_zenohd_config(creds: RunCredentials, listen: str = DEFAULT_LISTEN,
                        lease_ms: int = DEFAULT_LEASE_MS) -> Path:
    """``<creds>/router/zenohd.json5`` for ``zenohd -c``; returns its path."""
    identity = creds.identity(ROUTER)
    doc = zenohd_config(identity, listen, lease_ms)
    head = (f"// The zenoh router of run {creds.run!r}: `zenohd -c {ZENOHD_FILE}` (or zenoh's "
            "Config.from_file).\n// Written by `dat-mesh creds`: mutual TLS with the run's "
            "router identity, inline, and its access control\n// (deny by default). It holds "
            "the router's private key: keep it as key.pem is kept (mode 0600).\n")
    path = identity.dir / ZENOHD_FILE
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(head + json.dumps(doc, indent=2) + "\n")
    os.chmod(path, 0o600)
    return path
