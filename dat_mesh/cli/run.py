"""``dat-mesh run``: a scenario as networked processes over Zenoh."""

from __future__ import annotations

import argparse
from pathlib import Path

from dat_mesh.cli import common


def cmd_run(a: argparse.Namespace) -> int:
    import sys

    from dat_mesh.api import run

    sc = common.scenario_from_args(a)  # fail fast, before any process starts
    out = Path(a.out) if a.out else common.default_out(sc.name)
    res = run(a.scenario, out=out, router=a.router, port=a.port, mode=a.mode, attach=a.attach,
              run_id=a.run_id, zenoh_config=a.zenoh_config, creds=a.creds, identity=a.identity,
              insecure=a.insecure, live=a.live, live_timeout=a.live_timeout, netns=a.netns,
              fork=not a.no_fork, progress=not a.quiet, warn=lambda line: common.warn(a, [line]),
              notify=lambda line: print(f"dat-mesh run: {line}", file=sys.stderr, flush=True),
              **common.overrides_from_args(a))
    summary = dict(res.summary.raw)
    common.print_summary(out, a, summary, "summary.json, trajectory.csv and recording.mcap")
    if summary.get("interrupted"):
        return 130
    return 0 if summary["verdict"] == "pass" or not a.check else 1


def add_parser(sub: argparse._SubParsersAction) -> None:
    from dat_mesh.results.legend import LEGEND

    r = sub.add_parser("run", help="run a scenario as networked processes over Zenoh",
                       epilog=f"The network table, per agent: est out / est in (estimates sent "
                       f"and received), resent (re-sends of a round that waited). {LEGEND}")
    r.add_argument("scenario", help="a shipped scenario's name (`dat-mesh scenarios`) or a "
                   "scenario TOML file")
    r.add_argument("--out", help="run directory (default runs/<name>-<time>)")
    r.add_argument("--duration", type=float, help="override run.duration (s)")
    r.add_argument("--clock", choices=["lock-step", "real-time"], help="override run.clock")
    r.add_argument("--set", action="append", metavar="KEY=VALUE", help=common.SET_HELP)
    r.add_argument("--router", help="external router endpoint (default: an embedded router)")
    r.add_argument("--port", type=int,
                   help="the embedded router's TCP port (default: a free one; the endpoint is "
                        "printed at the start and written to OUT/run.json)")
    r.add_argument("--mode", choices=["peer", "client"], default="peer",
                   help="zenoh mode of the processes (default peer)")
    r.add_argument("--attach", action="store_true",
                   help="do not spawn agents: supervise agents started by hand")
    r.add_argument("--run-id", help="key-expression prefix dat/<run-id> (default: name + random)")
    r.add_argument("--zenoh-config", help="a zenoh JSON5 file applied under our settings "
                   "(the embedded router's and every process's)")
    r.add_argument("--creds", metavar="DIR",
                   help="the run's credentials from `dat-mesh creds` (needed with --router or "
                        "--attach; default: fresh ones in OUT/creds, private keys removed at the end)")
    r.add_argument("--identity", metavar="DIR",
                   help="with --router and --attach: the supervisor's own identity directory "
                        "(CREDS/supervisor) instead of every identity")
    r.add_argument("--insecure", action="store_true",
                   help="opt out of security: plain TCP, no certificates, no access control, no "
                        "message authentication; the summary says so")
    r.add_argument("--json", action="store_true", help="print summary.json instead of tables")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.add_argument("--check", action="store_true", help="exit 1 if the verdict is not pass")
    r.add_argument("--no-report", action="store_true", help="skip the PNG/HTML report")
    r.add_argument("--netns", action="store_true",
                   help="each process in its own network namespace on a private bridge (root): "
                        "needed by the packet-level events netloss, netsplit, netheal, "
                        "router_restart")
    r.add_argument("--no-fork", action="store_true",
                   help="start every agent and the injector as its own interpreter instead of "
                        "forking it from the run's fork server (which has imported them once)")
    r.add_argument("--live-timeout", type=float, default=120.0,
                   help="seconds to wait for every process to be live (default 120; a dead "
                   "child is reported at once)")
    r.add_argument("--live", type=int, nargs="?", const=0, default=None, metavar="PORT",
                   help="serve the run's channels to Foxglove over WebSocket on 127.0.0.1:PORT "
                        "while it runs (PORT 0 or omitted: a free port; the URL is printed)")
    r.set_defaults(func=cmd_run)
