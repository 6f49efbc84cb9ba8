"""``dat-mesh run``: a scenario as networked processes over Zenoh."""

from __future__ import annotations

import argparse
from pathlib import Path

from dat_mesh.cli import common
from dat_mesh.errors import DatMeshError


def cmd_run(a: argparse.Namespace) -> int:
    from dat_mesh.procs.supervisor import RunOptions, run_networked
    from dat_mesh.results.runs import check_recording_size

    sc = common.scenario_from_args(a)  # fail fast, before any process starts
    check_recording_size(sc)  # the supervisor also runs the simulator as its oracle
    before = common.warn_before(a, sc)
    out = Path(a.out) if a.out else common.default_out(sc.name)
    if a.insecure and (a.creds or a.identity):
        raise DatMeshError("--insecure excludes --creds and --identity")
    if a.creds and a.identity:
        raise DatMeshError("--creds (every identity) or --identity (the supervisor's), not both")
    run_id = a.run_id
    if a.creds and not run_id:
        from dat_mesh.net.security import RunCredentials

        run_id = RunCredentials.load(Path(a.creds)).run  # the credentials name their run
    opts = RunOptions(scenario_path=Path(a.scenario), out=out, router=a.router, mode=a.mode,
                      spawn=not a.attach, run_id=run_id, zenoh_config=a.zenoh_config,
                      progress=not a.quiet, overrides=common.overrides_from_args(a),
                      live_timeout=a.live_timeout, insecure=a.insecure,
                      creds=Path(a.creds) if a.creds else None,
                      identity=Path(a.identity) if a.identity else None,
                      live=a.live, netns=a.netns, fork=not a.no_fork)
    summary = run_networked(opts)
    after = common.record_warnings(out, sc, summary, before)
    common.print_summary(out, a, summary, "summary.json, trajectory.csv and recording.mcap")
    common.warn(a, after)
    if summary.get("interrupted"):
        return 130
    return 0 if summary["verdict"] == "pass" or not a.check else 1


def add_parser(sub: argparse._SubParsersAction) -> None:
    r = sub.add_parser("run", help="run a scenario as networked processes over Zenoh")
    r.add_argument("scenario", help="a scenario TOML file (see scenarios/)")
    r.add_argument("--out", help="run directory (default runs/<name>-<time>)")
    r.add_argument("--duration", type=float, help="override run.duration (s)")
    r.add_argument("--clock", choices=["lock-step", "real-time"], help="override run.clock")
    r.add_argument("--set", action="append", metavar="KEY=VALUE", help="scenario override")
    r.add_argument("--router", help="external router endpoint (default: an embedded router)")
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
