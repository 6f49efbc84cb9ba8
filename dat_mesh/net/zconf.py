"""Zenoh configuration, in one place.

Every process of a run builds its ``zenoh.Config`` here:

- :func:`router_config` for the embedded router (the supervisor or ``dat-mesh router``);
- :func:`agent_config` for agents, the injector and the supervisor's client session;
- :func:`load_override` to start from a user's zenoh JSON5 file (auth, TLS, ACL, queues...).

Settings are written as leaf paths (``transport/link/tx/lease``) with ``Config.insert_json5``:
inserting a whole subtree (``transport/link/tx``) *replaces* it, silently resetting the
siblings a user's file had set.

Agent mode: peer (default) or client
------------------------------------
Both modes connect to the same router endpoint. In ``peer`` mode the router's gossip tells
every peer the other peers' locators and they open direct TCP links (a full mesh, formed
within ~0.1 s on loopback); data then takes one hop. In ``client`` mode every sample goes
agent -> router -> agent: two hops and a Python router session in the path.

Measured with ``benchmarks/zenoh_hop.py`` / ``dat_mesh.cli.netbench``: one-way latency (the
processes share CLOCK_MONOTONIC) to the subscriber's handler on its asyncio loop, through the
transport bridge and the wire codec; embedded Python router; 2-core VM shared with other
jobs, so the runs were interleaved peer/client and the medians over runs are reported::

    case (runs per mode)                  peer                    client
    hop 1->1 at 1 kHz (~20 runs)          p50 0.14-0.22 ms        p50 0.22-0.30 ms
                                          p99 0.4-1.7 ms          p99 0.4-2.0 ms
    6 agents all-to-all, 200 Hz (25)      p50 1.36 ms, p99 6.2    p50 1.36 ms, p99 6.1
    6 agents all-to-all, 500 Hz (7)       p50 1.14 ms, p99 6.7    p50 1.15 ms, p99 4.9
    CPU, 6 x 200 Hz, 3 s                  agents 3.1-4.2 s        agents 2.5-3.8 s
                                          router 0.03 s           router 0.33-0.52 s
    router SIGKILLed mid-run              20/20 samples still     0/20 delivered; every
                                          delivered, no token     watcher saw every token
                                          reported dead           die

For six agents the two modes are indistinguishable in latency on this machine (the CPU
contention of 7 processes on 2 cores dominates); a single hop is ~0.08 ms faster in peer mode.
Peer mode costs the agents ~15 % more CPU (each put fans out to every peer link) and had the
worse tail in 1 run of 7 at 500 Hz under outside load; client mode moves the fan-out into the
router's process. Peer is the default because it is as fast, faster per hop, and keeps the
router off the data path: a router crash does not stop estimates or fake agent deaths.
``mode="client"`` is one argument away (e.g. across NAT, or to cap agent CPU).
Peers mesh only if the router has gossip enabled (:func:`router_config` does): with gossip off
they neither link nor receive each other's samples through the router.

Security: with an :class:`~dat_mesh.net.security.Identity` every config speaks mutual TLS
(``tls/`` endpoints, the identity's certificate on both sides of every link) and enforces the
identity's access control (see :mod:`dat_mesh.net.security`); without one (``--insecure``) it is
plain TCP and no ACL. Listeners bind 127.0.0.1 unless a host or ``listen`` endpoint is given.

Leases: every agent announces ``lease=1000 ms, keep_alive=4`` so a frozen (SIGSTOPped) agent's
liveliness token disappears within about one second (the lease that counts is the one the
failing process announces; the default 10 s would take ~8.5 s).
"""

from __future__ import annotations

import json
import re
import socket
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import zenoh

from dat_mesh.errors import ScenarioError
from dat_mesh.net.security import Identity

AgentMode = Literal["peer", "client"]
MODES: tuple[str, ...] = ("peer", "client")
DEFAULT_MODE: AgentMode = "peer"
DEFAULT_LEASE_MS = 1000
KEEP_ALIVE = 4


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free on ``host`` right now (the OS picks it; a race is possible)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def tcp_endpoint(port: int, host: str = "127.0.0.1", scheme: str = "tcp") -> str:
    """``<scheme>/<host>:<port>``, the zenoh locator of a TCP (or TLS) listener."""
    if type(port) is not int or not 0 <= port <= 65535:
        raise ScenarioError("port", port, "an integer in 0..65535")
    return f"{scheme}/{host}:{port}"


def accepts(host: str, port: int, timeout: float = 0.5) -> bool:
    """Whether a TCP listener answers on host:port right now (a router is up there)."""
    try:
        socket.create_connection((host, port), timeout=timeout).close()
        return True
    except OSError:
        return False


def endpoint_accepts(endpoint: str) -> bool | None:
    """:func:`accepts` for a zenoh locator ``tcp/host:port`` or ``tls/host:port`` (None: not
    one of those)."""
    m = re.fullmatch(r"(?:tcp|tls)/\[?([^\]]+?)\]?:(\d+)", endpoint.split("#", 1)[0])
    return None if m is None else accepts(m.group(1), int(m.group(2)))


def scheme_of(identity: Identity | None) -> str:
    """``tls`` for a secure session (an identity), ``tcp`` for an insecure one."""
    return "tcp" if identity is None else "tls"


def _security(identity: Identity | None) -> dict[str, Any]:
    return {} if identity is None else identity.zenoh_settings()


def _check_scheme(what: str, endpoint: str, identity: Identity | None) -> None:
    # a secure session must not quietly open a plain link (an insecure one may use anything
    # a user's --zenoh-config sets up, their own TLS included)
    if identity is not None and endpoint.split("/", 1)[0] != "tls":
        raise ScenarioError(what, endpoint, "a tls/ locator: the session is secure (--identity)")


def apply(config: zenoh.Config, settings: Mapping[str, Any]) -> zenoh.Config:
    """Insert ``{"leaf/path": value}`` settings into ``config`` (in place) and return it."""
    for path, value in settings.items():
        try:
            config.insert_json5(path, json.dumps(value))
        except zenoh.ZError as e:
            raise ScenarioError(f"zenoh config {path}", value, f"a valid value ({e})") from e
    return config


def _base(override: str | Path | None) -> zenoh.Config:
    return zenoh.Config() if override is None else load_override(override)


def _lease(lease_ms: int) -> dict[str, Any]:
    if type(lease_ms) is not int or lease_ms < 10:
        raise ScenarioError("lease_ms", lease_ms, "an integer number of milliseconds >= 10")
    return {"transport/link/tx/lease": lease_ms, "transport/link/tx/keep_alive": KEEP_ALIVE,
            # zenoh's implicit shared-memory optimisation maps a 16 MB pool per process and
            # copies large payloads (telemetry batches) into it: +16 MB resident per agent
            # for no gain on messages this small (measured: 69-70 MB per agent without it,
            # 85-98 MB for those that had touched it)
            "transport/shared_memory/enabled": False}


def router_settings(port: int, host: str = "127.0.0.1", lease_ms: int = DEFAULT_LEASE_MS,
                    identity: Identity | None = None) -> dict[str, Any]:
    """The keys :func:`router_config` sets, as ``{"leaf/path": value}``."""
    return {
        "mode": "router",
        "listen/endpoints": [tcp_endpoint(port, host, scheme_of(identity))],
        "scouting/multicast/enabled": False,
        # zenoh holds a router's open for scouting/delay (500 ms by default) to scout before
        # it serves; with multicast off there is nothing to scout, and every run paid it
        "scouting/delay": 0,
        # Gossip lets peers that connect to the router learn each other's locators and mesh.
        "scouting/gossip/enabled": True,
        **_lease(lease_ms),
        **_security(identity),
    }


def router_config(
    port: int,
    host: str = "127.0.0.1",
    *,
    lease_ms: int = DEFAULT_LEASE_MS,
    override: str | Path | None = None,
    identity: Identity | None = None,
) -> zenoh.Config:
    """A router-mode config listening on ``<tcp|tls>/<host>:<port>`` only, multicast off."""
    return apply(_base(override), router_settings(port, host, lease_ms, identity))


def agent_settings(
    endpoint: str,
    mode: AgentMode = DEFAULT_MODE,
    lease_ms: int = DEFAULT_LEASE_MS,
    listen: str | None = None,
    identity: Identity | None = None,
) -> dict[str, Any]:
    """The keys :func:`agent_config` sets, as ``{"leaf/path": value}``."""
    if not isinstance(endpoint, str) or "/" not in endpoint or endpoint.startswith("/"):
        raise ScenarioError("endpoint", endpoint, "a zenoh locator like tcp/127.0.0.1:7447")
    if mode not in MODES:
        raise ScenarioError("mode", mode, f"one of {list(MODES)}")
    _check_scheme("endpoint", endpoint, identity)
    s: dict[str, Any] = {
        "mode": mode,
        "connect/endpoints": [endpoint],
        "scouting/multicast/enabled": False,
        **_lease(lease_ms),
        **_security(identity),
    }
    if mode == "peer":
        # Peers must listen for each other's direct links: on loopback unless told otherwise
        # (the zenoh default, tcp/[::]:0, binds every interface). Several hosts need an
        # explicit ``listen`` such as tls/0.0.0.0:0 (docs/deployment.md).
        listen = listen or tcp_endpoint(0, "127.0.0.1", scheme_of(identity))
        _check_scheme("listen", listen, identity)
        s["listen/endpoints"] = [listen]
        s["scouting/gossip/enabled"] = True
    return s


def agent_config(
    endpoint: str,
    mode: AgentMode = DEFAULT_MODE,
    lease_ms: int = DEFAULT_LEASE_MS,
    *,
    listen: str | None = None,
    override: str | Path | None = None,
    identity: Identity | None = None,
) -> zenoh.Config:
    """Config of an agent (or injector, supervisor) session connecting to ``endpoint``.

    ``mode="peer"`` also listens on ``listen`` (default an ephemeral loopback port) so the
    other peers can link directly; ``lease_ms`` with keep_alive 4 is announced to everyone;
    ``identity`` makes every link mutual TLS with that identity's certificate and ACL.
    """
    return apply(_base(override), agent_settings(endpoint, mode, lease_ms, listen, identity))


def load_override(path: str | Path, settings: Mapping[str, Any] | None = None) -> zenoh.Config:
    """Load a user's zenoh config file (JSON5, JSON or YAML), then insert ``settings``.

    The file supplies everything dat-mesh does not set itself (auth, TLS, access control,
    queue sizes...); ``settings`` - our keys, e.g. :func:`agent_settings` - are inserted after
    it and win. Errors become :class:`ScenarioError` naming the file.
    """
    p = Path(path)
    try:
        config = zenoh.Config.from_file(str(p))
    except zenoh.ZError as e:
        why = " ".join(str(e).split())[:300] or type(e).__name__
        raise ScenarioError("zenoh config file", str(p), f"a readable zenoh config ({why})") from e
    return apply(config, settings or {})
