"""``dat-mesh creds``: a run's credentials for processes started by hand or by compose."""

from __future__ import annotations

import argparse
from pathlib import Path

from dat_mesh.cli import common


def cmd_creds(a: argparse.Namespace) -> int:
    import time

    from dat_mesh.net.security import DEFAULT_HOSTS, RunCredentials
    from dat_mesh.net.zenohd import write_zenohd_config
    from dat_mesh.spec.scenario import load_scenario, with_overrides

    sc = load_scenario(a.scenario)
    ov = common.overrides_from_args(a)
    if ov:
        sc = with_overrides(sc, **ov)
    t0 = time.perf_counter()
    creds = RunCredentials.for_scenario(Path(a.out), a.run_id, sc,
                                        hosts=(*DEFAULT_HOSTS, *(a.host or ())))
    dt = time.perf_counter() - t0
    zenohd = write_zenohd_config(creds, a.router_listen, sc.network.lease_ms)
    print(f"wrote {len(creds.identities)} identities for run {creds.run} in {creds.root} "
          f"({dt:.2f} s): {', '.join(creds.identities)}")
    print(f"wrote the router's zenoh config in {zenohd} (listening on {a.router_listen}): "
          f"`zenohd -c {zenohd}` runs the official router with this run's TLS and access "
          "control")
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    cr = sub.add_parser("creds", help="generate a run's credentials (CA, one identity per "
                        "process, access control) for processes started by hand or compose")
    cr.add_argument("scenario", help="the run's scenario (agents, graph, injection targets)")
    cr.add_argument("--run-id", required=True, help="the run id the credentials are for")
    cr.add_argument("--out", required=True, help="directory: one sub-directory per identity")
    cr.add_argument("--host", action="append", metavar="NAME",
                    help="a host name or address the certificates are valid for, besides "
                         "127.0.0.1 and localhost (repeatable; e.g. router)")
    cr.add_argument("--router-listen", default="tls/127.0.0.1:7447", metavar="ENDPOINT",
                    help="where the router's zenohd config (ROUTER/zenohd.json5, for `zenohd "
                         "-c`) listens (default tls/127.0.0.1:7447; in a container "
                         "tls/0.0.0.0:7447)")
    cr.add_argument("--set", action="append", metavar="KEY=VALUE", help=common.SET_HELP)
    cr.set_defaults(func=cmd_creds)
