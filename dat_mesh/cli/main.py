"""The ``dat-mesh`` command line: parse, validate into objects, call the library.

Errors the user can fix (a bad scenario, an unreachable router) print one line and exit 2,
without a traceback.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from dat_mesh.errors import DatMeshError, ScenarioError
from dat_mesh.net.security import add_security_args

if TYPE_CHECKING:
    from dat_mesh.spec.scenario import Scenario

Handler = Callable[[argparse.Namespace], int]


def _default_out(name: str) -> Path:
    import time

    return Path("runs") / f"{name}-{time.strftime('%Y%m%d-%H%M%S')}"


def cmd_simulate(a: argparse.Namespace) -> int:
    from dat_mesh import console as con
    from dat_mesh.results.runs import simulate_to_dir

    sc = _scenario(a)
    before = _warn_before(a, sc)
    out = Path(a.out) if a.out else _default_out(sc.name)
    with con.progress_bar(f"simulate {sc.name}", sc.n_rounds, not a.quiet) as upd:
        summary, _ = simulate_to_dir(sc, out, progress=lambda k, n: upd(k, n))
    after = _record_warnings(out, sc, summary, before)
    _print_summary(out, a, summary, "summary.json and trajectory.csv")
    _warn(a, after)
    return 0 if summary["verdict"] == "pass" or not a.check else 1


def _scenario(a: argparse.Namespace) -> Scenario:
    """The scenario file of ``a`` with its ``--set``/``--duration``/``--clock`` overrides."""
    from dat_mesh.spec.scenario import load_scenario, with_overrides

    sc = load_scenario(a.scenario)
    ov = _overrides(a)
    return with_overrides(sc, **ov) if ov else sc


def _warn(a: argparse.Namespace, lines: list[str]) -> None:
    for line in lines:
        print(f"dat-mesh {a.command}: warning: {line}", file=sys.stderr)


def _warn_before(a: argparse.Namespace, sc: Scenario) -> list[str]:
    """Print (and return) what is wrong with the scenario but does not stop the run."""
    from dat_mesh.spec.checks import scenario_warnings

    lines = scenario_warnings(sc)
    _warn(a, lines)
    return lines


def _record_warnings(out: Path, sc: Scenario, summary: dict, before: list[str]) -> list[str]:
    """Warnings about the finished run, added with ``before`` to the summary (field
    ``warnings``) and to summary.json; returns the new ones."""
    from dat_mesh.results.output import write_summary
    from dat_mesh.spec.checks import behind_warnings, error_warnings, late_event_warnings

    after = (error_warnings(sc, summary) + behind_warnings(sc, summary)
             + late_event_warnings(sc, summary))
    summary["warnings"] = before + after
    if (out / "summary.json").exists():
        write_summary(out / "summary.json", summary)
    return after


def _print_summary(out: Path, a: argparse.Namespace, summary: dict, wrote: str) -> None:
    from dat_mesh import console as con
    from dat_mesh.results import tables

    if a.json:
        print(json.dumps(json.loads((out / "summary.json").read_text()), indent=2))
    else:
        con.console.print(tables.verdict_table(summary))
        pt = tables.phase_table(summary)
        if pt is not None:
            con.console.print(pt)
        if summary["mode"] == "run":
            con.console.print(tables.network_table(summary))
        con.console.print(f"wrote {wrote} in {out}")
    _auto_report(out, a)


def _auto_report(out: Path, a: argparse.Namespace) -> None:
    if getattr(a, "no_report", False):
        return
    from dat_mesh import console as con
    from dat_mesh.results.report import render_report

    res = render_report(out)
    if not getattr(a, "json", False):
        con.console.print(f"report: {res.html}")


def cmd_chaos(a: argparse.Namespace) -> int:
    """Fault campaigns in the simulated world (see dat_mesh.sim.chaos); exit 1 on any failure."""
    import json

    from dat_mesh import console as con
    from dat_mesh.engine.lockstep import Knobs
    from dat_mesh.sim import chaos
    from dat_mesh.spec.scenario import load_scenario

    base = chaos.shorten(load_scenario(a.scenario), a.duration)
    off = set(a.disable or [])
    knobs = Knobs(resend="resend" not in off, answer_limit="answer-limit" not in off,
                  answer_next="answer-next" not in off)
    extra = (f" --duration {a.duration:g}" if a.duration != chaos.DURATION else "") + "".join(
        f" --disable {d}" for d in (a.disable or []))
    if a.replay is not None:
        r = chaos.replay(base, a.replay, a.keep, knobs)
        sched = chaos.parse_keep(chaos.draw(base, a.replay), a.keep)
        if a.json:
            print(json.dumps({"seed": a.replay, "failed": r.failed, "faults": sched.describe(),
                              "drops": r.drops, "virtual_seconds": r.t_virtual}, indent=2))
        else:
            for line in sched.describe() or ["no faults"]:
                print(f"  {line}")
            for inv, why in r.failed.items():
                print(f"FAIL {inv}: {why}")
            print("pass" if not r.failed else "fail", f"({r.t_virtual:.3f} s virtual, "
                  f"{r.wall:.2f} s wall)")
        return 1 if r.failed else 0
    with con.progress_bar(f"chaos {base.name}", a.schedules, not a.json) as upd:
        c = chaos.campaign(base, a.scenario, a.schedules, a.seed, knobs=knobs, progress=upd,
                           cli_extra=extra, jobs=a.jobs)
    if a.json:
        print(json.dumps(c.to_dict(), indent=2))
    else:
        _chaos_table(c)
    return 0 if c.ok else 1


def _chaos_table(c) -> None:
    from rich.table import Table

    from dat_mesh import console as con

    t = Table(title=f"chaos {c.scenario}: {c.schedules} schedules, "
                    f"{c.schedules / c.wall if c.wall else 0:.1f} schedules/s")
    t.add_column("invariant")
    t.add_column("passed", justify="right")
    t.add_column("failed", justify="right")
    for inv in c.passed:
        t.add_row(inv, str(c.passed[inv]), str(c.failed[inv]))
    t.caption = (f"slowest run: seed {c.slowest[1]}, {c.slowest[0]:.2f} s wall; "
                 f"{c.virtual:.1f} s virtual in {c.wall:.1f} s wall")
    con.console.print(con.fit(t))
    for f in c.failures:
        print(f"seed {f['seed']}: " + "; ".join(f"{k}: {v}" for k, v in f["invariants"].items()))
        for line in f["faults"]:
            print(f"    {line}")
        print(f"  replay: {f['replay']}")


def cmd_gains(a: argparse.Namespace) -> int:
    from dat_mesh.cli.gain_report import print_report, scenario_gains
    from dat_mesh.spec.scenario import load_scenario

    sc = load_scenario(a.scenario)
    if a.horizon is not None and not (math.isfinite(a.horizon) and a.horizon > 0):
        raise ScenarioError("--horizon", a.horizon, "a positive, finite number of seconds")
    rep = scenario_gains(sc, a.horizon)
    if a.json:
        print(json.dumps(rep, indent=2))
    else:
        print_report(rep)
    return 0


def _overrides(a: argparse.Namespace) -> dict:
    from dat_mesh.spec.scenario import parse_set

    ov = parse_set(getattr(a, "set", None))
    duration = getattr(a, "duration", None)
    if duration is not None:
        if not (math.isfinite(duration) and duration > 0):
            raise ScenarioError("--duration", duration, "a positive, finite number of seconds")
        ov["run.duration"] = duration
    if getattr(a, "clock", None):
        ov["run.clock"] = a.clock
    return ov


def cmd_run(a: argparse.Namespace) -> int:
    from dat_mesh.procs.supervisor import RunOptions, run_networked
    from dat_mesh.results.runs import check_recording_size

    sc = _scenario(a)  # fail fast, before any process starts
    check_recording_size(sc)  # the supervisor also runs the simulator as its oracle
    before = _warn_before(a, sc)
    out = Path(a.out) if a.out else _default_out(sc.name)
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
                      progress=not a.quiet, overrides=_overrides(a), live_timeout=a.live_timeout,
                      insecure=a.insecure, creds=Path(a.creds) if a.creds else None,
                      identity=Path(a.identity) if a.identity else None,
                      live=a.live, netns=a.netns, fork=not a.no_fork)
    summary = run_networked(opts)
    after = _record_warnings(out, sc, summary, before)
    _print_summary(out, a, summary, "summary.json, trajectory.csv and recording.mcap")
    _warn(a, after)
    if summary.get("interrupted"):
        return 130
    return 0 if summary["verdict"] == "pass" or not a.check else 1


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


def cmd_creds(a: argparse.Namespace) -> int:
    import time

    from dat_mesh.net.security import DEFAULT_HOSTS, RunCredentials
    from dat_mesh.spec.scenario import load_scenario, with_overrides

    sc = load_scenario(a.scenario)
    ov = _overrides(a)
    if ov:
        sc = with_overrides(sc, **ov)
    t0 = time.perf_counter()
    creds = RunCredentials.for_scenario(Path(a.out), a.run_id, sc,
                                        hosts=(*DEFAULT_HOSTS, *(a.host or ())))
    dt = time.perf_counter() - t0
    print(f"wrote {len(creds.identities)} identities for run {creds.run} in {creds.root} "
          f"({dt:.2f} s): {', '.join(creds.identities)}")
    return 0


def cmd_drill(a: argparse.Namespace) -> int:
    from dat_mesh.cli.drill import attack_drill, print_drill

    ov = _overrides(a)  # before any output directory is made
    sc = _scenario(a)
    before = _warn_before(a, sc)
    out = Path(a.out) if a.out else _default_out(f"drill-{Path(a.scenario).stem}")
    res = attack_drill(Path(a.scenario), out, networked=not a.sim, overrides=ov,
                       progress=not a.quiet, mode=a.mode)
    after = _drill_warnings(sc, res, before)
    (out / "drill.json").write_text(json.dumps(res, indent=2) + "\n")
    if a.json:
        print(json.dumps(res, indent=2))
    else:
        print_drill(res)
        print(f"wrote {out}/drill.json")
    _warn(a, after)
    return 0 if res["robust_tracks_where_baseline_fails"] or not a.check else 1


def cmd_intrude(a: argparse.Namespace) -> int:
    from dat_mesh.cli.intrude import intrude_drill, print_intrude

    out = Path(a.out) if a.out else _default_out(f"intrude-{Path(a.scenario).stem}")
    res = intrude_drill(Path(a.scenario), out, duration=a.duration, overrides=_overrides(a),
                        progress=not a.quiet, mode=a.mode)
    (out / "intrude.json").write_text(json.dumps(res, indent=2) + "\n")
    if a.json:
        print(json.dumps(res, indent=2))
    else:
        print_intrude(res)
        print(f"wrote {out}/intrude.json")
    return 0 if res["secure_held"] or not a.check else 1


def _drill_warnings(sc: Scenario, res: dict, before: list[str]) -> list[str]:
    """The after-run warnings of each of the drill's runs, prefixed with its label."""
    from dat_mesh.spec.scenario import with_overrides

    after = []
    for label in ("baseline", "robust"):
        run = res[label]
        summary = json.loads((Path(run["dir"]) / "summary.json").read_text())
        lines = _record_warnings(Path(run["dir"]), with_overrides(sc, **{"law.kind": run["law"]}),
                                 summary, before if label == "robust" else [])
        after += [f"{label} ({run['law']}): {line}" for line in lines]
    return after


def cmd_inject(a: argparse.Namespace) -> int:
    from dat_mesh.procs.adhoc import inject_adhoc

    n = inject_adhoc(scenario=Path(a.scenario), run_id=a.run_id, router=a.router,
                     agents=_agent_ids(a.agents), kind=a.kind,
                     params=_overrides_params(a.param), duration=a.duration, period=a.period,
                     mode=a.mode, identity=a.identity,
                     insecure=a.insecure, zenoh_config=a.zenoh_config, listen=a.listen,
                     wait=a.wait)
    print(f"sent {n} control samples")
    return 0


def _agent_ids(text: str) -> list[int]:
    """``"2,5"`` -> ``[2, 5]``; anything else is a ScenarioError naming ``--agents``."""
    try:
        ids = [int(x) for x in text.split(",")]
    except ValueError:
        raise ScenarioError("--agents", text, "comma-separated agent ids, e.g. 2,5") from None
    return ids


def _overrides_params(items: list[str] | None) -> dict:
    from dat_mesh.spec.scenario import parse_set

    return parse_set(items)


def cmd_bench(a: argparse.Namespace) -> int:
    import tempfile

    from rich.table import Table

    from dat_mesh.cli import bench
    from dat_mesh.console import console, fit, fmt

    known = ["sim", "lockstep", "realtime", "recorder", "security", "soak", "scale"]
    bad = [w for w in a.which if w not in known]
    if bad:
        raise DatMeshError(f"bench: unknown benchmark {bad[0]!r}; expected one of {known}")
    # a soak and the scaling table (hundreds of processes) only when asked
    which = a.which or [w for w in known if w not in ("soak", "scale")]
    results: dict = {}
    out = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="dat-mesh-bench-"))

    def table(title: str, rows: list[dict]) -> None:
        # one column per case, one row per figure: long names stay readable
        t = Table(title=title)
        t.add_column("")
        for _ in rows:
            t.add_column("", justify="right")
        for key in rows[0]:
            t.add_row(key, *(fmt(r.get(key)) for r in rows))
        console.print(fit(t))

    if "sim" in which:
        results["fig4"] = bench.bench_fig4()
        table("reference simulator: Fig. 4 (30 s at h = 1 ms, recorded)", [results["fig4"]])
        results["sim"] = bench.bench_simulator(tuple(a.sizes), budget_s=a.budget)
        table("reference simulator: agent-steps/s (AD-DAT, random graph, mean degree ~4)",
              results["sim"])
    if "recorder" in which:
        results["recorder"] = bench.bench_recorder()
        table("recorder: received messages/s, six-agent lock-step stream (Fig. 4, 2000 rounds)",
              results["recorder"])
    if "lockstep" in which:
        results["lockstep"] = bench.bench_lockstep(out, seconds=a.seconds)
        table("lock-step Fig. 4, six agents + injector + recording, next to the bare exchange "
              "in the same session (efficiency = rounds/s x hop p50)", results["lockstep"])
    if "realtime" in which:
        results["realtime"] = bench.bench_realtime(out, seconds=a.seconds)
        table("real-time, six agents (rt_dat_six) vs a bare asyncio loop", results["realtime"])
    if "security" in which:
        results["security"] = bench.bench_security(out, seconds=a.seconds)
        table("security: lock-step Fig. 4, secure (default) vs --insecure, medians", [
            {k: v for k, v in results["security"].items() if not k.startswith("runs_")}])
    if "scale" in which:
        results["scale"] = bench.bench_scale(out, sizes=tuple(a.scale_sizes),
                                             per_process_max=a.per_process_max, hosts=a.hosts,
                                             rounds_scale=a.rounds_scale)
        table("scale: lock-step AD-DAT, random graph (mean degree 4), secure, recorded; "
              "one agent per process vs agent hosts", results["scale"])
    if "soak" in which:
        results["soak"] = bench.bench_soak(out, minutes=a.minutes)
        console.print_json(data=results["soak"])
    if a.json:
        print(json.dumps(results, indent=2))
    (out / "bench.json").parent.mkdir(parents=True, exist_ok=True)
    (out / "bench.json").write_text(json.dumps(results, indent=2) + "\n")
    console.print(f"wrote {out}/bench.json")
    return 0


def cmd_recover(a: argparse.Namespace) -> int:
    from dat_mesh.results.recorder import recover

    src = Path(a.recording)
    if src.is_dir() and (src / "creds").is_dir():
        from dat_mesh.net.security import forget_secrets

        for f in forget_secrets(src / "creds"):  # a killed supervisor's run left them
            print(f"removed {f}")
    if src.is_dir() and (src / "segments").is_dir() and not (src / "summary.json").exists():
        # a networked run whose supervisor died: judge it from its processes' records
        from dat_mesh.results.networked import rebuild_from_segments

        s = rebuild_from_segments(src)
        print(f"rebuilt {src} from its segments: {s['rounds']} rounds, verdict {s['verdict']} "
              f"(unverified: the run's secret went with its supervisor); recorded "
              f"{s['recorded_messages']} messages")
        return 0
    if src.is_dir():
        src = src / "recording.mcap"
    if not src.exists():
        raise DatMeshError(f"{src}: no such recording")
    dst = Path(a.out) if a.out else src.with_suffix(".recovered.mcap")
    n = recover(src, dst)
    print(f"recovered {n} messages from {src} into {dst}")
    return 0


def cmd_export(a: argparse.Namespace) -> int:
    from dat_mesh.results.recorder import export_foxglove

    if not a.foxglove:
        raise DatMeshError("export: say which form: --foxglove (the only one so far)")
    src = Path(a.run)
    if src.is_dir():
        src = src / "recording.mcap"
    if not src.exists():
        raise DatMeshError(f"{src}: no such recording")
    dst = Path(a.out) if a.out else src.with_name("recording.foxglove.mcap")
    n = export_foxglove(src, dst)
    print(f"wrote {n} messages and the derived channels from {src} into {dst} (open it in Foxglove)")
    return 0


def package_version() -> str:
    """The installed distribution's version (the package's own when not installed)."""
    from importlib import metadata

    try:
        return metadata.version("dat-mesh")
    except metadata.PackageNotFoundError:
        from dat_mesh import __version__

        return __version__


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dat-mesh", description=__doc__.splitlines()[0])
    p.add_argument("--version", action="version", version=f"dat-mesh {package_version()}",
                   help="print the version and exit")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("simulate", help="run a scenario in the in-process reference simulator")
    s.add_argument("scenario", help="a scenario TOML file (see scenarios/)")
    s.add_argument("--out", help="run directory (default runs/<name>-<time>)")
    s.add_argument("--duration", type=float, help="override run.duration (s)")
    s.add_argument("--json", action="store_true", help="print summary.json instead of tables")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.add_argument("--check", action="store_true", help="exit 1 if the verdict is not pass")
    s.add_argument("--set", action="append", metavar="KEY=VALUE", help="scenario override")
    s.add_argument("--no-report", action="store_true", help="skip the PNG/HTML report")
    s.set_defaults(func=cmd_simulate)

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

    d = sub.add_parser("drill", help="drills: `drill attack` = baseline DAT vs the robust law")
    dsub = d.add_subparsers(dest="drill", required=True)
    da = dsub.add_parser("attack", help="run a scenario with DAT and with its robust law")
    da.add_argument("scenario", help="a scenario with a robust law and [[injections]]")
    da.add_argument("--out", help="drill directory (default runs/drill-<name>-<time>)")
    da.add_argument("--sim", action="store_true", help="in-process simulator instead of processes")
    da.add_argument("--duration", type=float, help="override run.duration (s) of both runs")
    da.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="scenario override for both runs")
    da.add_argument("--mode", choices=["peer", "client"], default="peer",
                    help="zenoh mode of the processes (default peer)")
    da.add_argument("--json", action="store_true", help="print drill.json instead of a table")
    da.add_argument("--quiet", action="store_true", help="no progress bars")
    da.add_argument("--check", action="store_true",
                    help="exit 1 unless the robust law tracks where the baseline fails")
    da.set_defaults(func=cmd_drill)
    di = dsub.add_parser("intrude", help="network-level attacks (spoofed estimates, replay, "
                         "forged commands and telemetry, flood, fuzz) against the secure "
                         "runtime and --insecure, side by side")
    di.add_argument("scenario", help="a scenario (e.g. scenarios/fig4_ad_dat.toml; lock-step "
                    "or, with --set run.clock=\"real-time\", real time)")
    di.add_argument("--out", help="drill directory (default runs/intrude-<name>-<time>)")
    di.add_argument("--duration", type=float, default=3.0,
                    help="simulated seconds of each run (default 3)")
    di.add_argument("--set", action="append", metavar="KEY=VALUE", help="scenario override")
    di.add_argument("--mode", choices=["peer", "client"], default="peer",
                    help="zenoh mode of the run's processes")
    di.add_argument("--json", action="store_true", help="print the result as JSON")
    di.add_argument("--quiet", action="store_true", help="no progress bars")
    di.add_argument("--check", action="store_true",
                    help="exit 1 unless the secure run held (lock-step: equal to the "
                    "simulator; real time: passing, as the unattacked warm-up)")
    di.set_defaults(func=cmd_intrude)

    ij = sub.add_parser("inject", help="inject into named agents of a live real-time run")
    ij.add_argument("scenario", help="the run's scenario (for the dimension)")
    ij.add_argument("--run-id", required=True, help="the live run's id (dat/<run-id>)")
    ij.add_argument("--router", required=True, help="the run's router endpoint")
    ij.add_argument("--agents", required=True, help="comma-separated agent ids, e.g. 2,5")
    ij.add_argument("--kind", default="bias",
                    choices=["harmonic", "eq50", "bias", "step", "ramp", "decaying"],
                    help="signal family, as in [[injections]] (default bias)")
    ij.add_argument("--param", action="append", metavar="NAME=VALUE",
                    help="signal parameter, e.g. value=1.5 or a=2 (JSON values)")
    ij.add_argument("--duration", type=float, help="seconds (default: until Ctrl-C)")
    ij.add_argument("--period", type=float, default=0.005,
                    help="a window of control values leaves every PERIOD s (default 0.005)")
    ij.add_argument("--mode", choices=["peer", "client"], default="peer",
                    help="zenoh mode of this process (default peer)")
    ij.add_argument("--wait", type=float, default=10.0,
                    help="seconds to wait for the run's metadata to answer (default 10)")
    add_security_args(ij)
    ij.set_defaults(func=cmd_inject)

    cr = sub.add_parser("creds", help="generate a run's credentials (CA, one identity per "
                        "process, access control) for processes started by hand or compose")
    cr.add_argument("scenario", help="the run's scenario (agents, graph, injection targets)")
    cr.add_argument("--run-id", required=True, help="the run id the credentials are for")
    cr.add_argument("--out", required=True, help="directory: one sub-directory per identity")
    cr.add_argument("--host", action="append", metavar="NAME",
                    help="a host name or address the certificates are valid for, besides "
                         "127.0.0.1 and localhost (repeatable; e.g. router)")
    cr.add_argument("--set", action="append", metavar="KEY=VALUE", help="scenario override")
    cr.set_defaults(func=cmd_creds)

    b = sub.add_parser("bench", help="benchmarks that print their figures")
    b.add_argument("which", nargs="*",
                   metavar="{sim,lockstep,realtime,recorder,security,soak,scale}",
                   help="which benchmarks (default all)")
    b.add_argument("--sizes", type=int, nargs="+", default=[6, 1000, 100_000],
                   help="simulator benchmark: numbers of agents (default 6 1000 100000)")
    b.add_argument("--budget", type=float, default=2.0, help="seconds per simulator size")
    b.add_argument("--seconds", type=float, default=4.0, help="simulated seconds per network run")
    b.add_argument("--out", help="where the benchmark runs are written")
    b.add_argument("--minutes", type=float, default=10.0, help="soak: minutes of real time")
    b.add_argument("--scale-sizes", type=int, nargs="+", default=[6, 30, 100, 300, 1000],
                   help="scale: numbers of agents (default 6 30 100 300 1000)")
    b.add_argument("--per-process-max", type=int, default=100,
                   help="scale: largest N run as one process per agent (default 100)")
    b.add_argument("--hosts", type=int, default=4, help="scale: agent hosts (default 4)")
    b.add_argument("--rounds-scale", type=float, default=1.0,
                   help="scale: multiply each run's rounds (default 1)")
    b.add_argument("--json", action="store_true", help="print the figures as JSON too")
    b.set_defaults(func=cmd_bench)

    rc = sub.add_parser("recover", help="a run whose supervisor died: judge it from its "
                        "segments; or make a cut-short recording.mcap readable again")
    rc.add_argument("recording", help="a run directory, or a recording.mcap")
    rc.add_argument("--out", help="default: recording.recovered.mcap beside it")
    rc.set_defaults(func=cmd_recover)

    ex = sub.add_parser("export", help="convert a run's recording (e.g. an older msgpack one)")
    ex.add_argument("run", help="a run directory or a recording.mcap")
    ex.add_argument("--foxglove", action="store_true",
                    help="JSON messages, a schema per channel and the derived channels")
    ex.add_argument("--out", help="default: recording.foxglove.mcap beside the recording")
    ex.set_defaults(func=cmd_export)

    ro = sub.add_parser("router", help="run a zenoh router (for processes started by hand)")
    ro.add_argument("--port", type=int, default=7447, help="TCP port to listen on (default 7447)")
    ro.add_argument("--host", default="127.0.0.1",
                    help="address to listen on (default 127.0.0.1; e.g. 0.0.0.0 for several hosts)")
    add_security_args(ro, listen=False)
    ro.add_argument("--lease-ms", type=int, default=1000,
                    help="the lease the router announces (a silent router link is closed after it)")
    ro.set_defaults(func=cmd_router)

    ch = sub.add_parser("chaos", help="random fault schedules in the simulated world, "
                        "with invariants checked after each")
    ch.add_argument("scenario", help="a scenario TOML file (see scenarios/): lock-step, or "
                    "real-time (clocks with skew and jitter, judged by its bound)")
    ch.add_argument("--schedules", type=int, default=100, help="how many schedules (default 100)")
    ch.add_argument("--seed", type=int, default=0, help="schedule s uses seed SEED + s")
    ch.add_argument("--duration", type=float, default=0.2,
                    help="run time of the shortened lock-step scenario, s (its events scaled "
                    "into it; a real-time one keeps its own)")
    ch.add_argument("--replay", type=int, metavar="SEED", help="run exactly one schedule")
    ch.add_argument("--keep", help="with --replay: only these faults (as a failure prints)")
    ch.add_argument("--jobs", type=int, default=1,
                    help="worker processes (default 1; the results do not depend on it)")
    ch.add_argument("--disable", action="append",
                    choices=["resend", "answer-limit", "answer-next"],
                    help=argparse.SUPPRESS)  # break the core on purpose: the campaign's own test
    ch.add_argument("--json", action="store_true", help="print the results as JSON")
    ch.set_defaults(func=cmd_chaos)

    g = sub.add_parser("gains", help="Theorem 1/2 gain conditions and LMI certificates")
    g.add_argument("scenario", help="a scenario TOML file (see scenarios/)")
    g.add_argument("--horizon", type=float,
                   help="sample the signals over [0, HORIZON] s (default run.duration; one whole "
                        "period when the signals are periodic with a longer one)")
    g.add_argument("--json", action="store_true", help="print the report as JSON")
    g.set_defaults(func=cmd_gains)

    from dat_mesh.results.compare import add_compare_parser
    from dat_mesh.results.report import add_report_parser

    add_report_parser(sub)
    add_compare_parser(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except DatMeshError as e:
        print(f"dat-mesh {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"dat-mesh {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
