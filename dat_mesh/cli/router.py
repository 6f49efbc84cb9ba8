"""``dat-mesh router``: a zenoh router for processes started by hand."""

from __future__ import annotations

import argparse

from dat_mesh.net.security import add_security_args


def cmd_router(a: argparse.Namespace) -> int:
    import signal
    import threading

    from dat_mesh.net.security import consume, identity_arg
    from dat_mesh.net.transport import open_router

    identity = identity_arg(a.identity, a.insecure)
    r = open_router(a.port, a.host, lease_ms=a.lease_ms, override=a.zenoh_config,
                    identity=identity)
    if a.consume_identity:
        consume(identity)
    how = "insecure: plain TCP, no access control" if identity is None else (
        f"mutual TLS as {identity.name}, access control on")
    print(f"zenoh router listening on {r.endpoint} ({how}; Ctrl-C to stop)", flush=True)
    done = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: done.set())
    try:
        while not done.wait(0.5):
            pass
    finally:
        r.close()
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    ro = sub.add_parser("router", help="run a zenoh router (for processes started by hand)")
    ro.add_argument("--port", type=int, default=7447, help="TCP port to listen on (default 7447)")
    ro.add_argument("--host", default="127.0.0.1",
                    help="address to listen on (default 127.0.0.1; e.g. 0.0.0.0 for several hosts)")
    add_security_args(ro, listen=False)
    ro.add_argument("--lease-ms", type=int, default=1000,
                    help="the lease the router announces (a silent router link is closed after it)")
    ro.set_defaults(func=cmd_router)
