"""``dat-mesh bench``: the benchmarks of :mod:`dat_mesh.cli.bench`, their figures printed and
written to ``bench.json``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from dat_mesh.errors import DatMeshError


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
        results["lockstep"] = bench.bench_lockstep(out, seconds=a.seconds or 4.0)
        table("lock-step Fig. 4, six agents + injector + recording, next to the bare exchange "
              "in the same session (efficiency = rounds/s x hop p50)", results["lockstep"])
    if "realtime" in which:
        rows = tuple(r for r in bench.RT_ROWS if not a.rt_rows or any(
            w in r.label for w in a.rt_rows))
        if not rows:
            raise DatMeshError(f"bench realtime: --rt-rows {a.rt_rows} matches none of "
                               f"{sorted({r.label for r in bench.RT_ROWS})}")
        results["realtime"] = bench.bench_realtime(out, runs=a.runs, seconds=a.seconds,
                                                   rows=rows)
        table(f"real-time, {a.runs} runs per row, against the simulator at the same h and a "
              "bare asyncio loop", results["realtime"])
    if "security" in which:
        results["security"] = bench.bench_security(out, seconds=a.seconds or 4.0)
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


def add_parser(sub: argparse._SubParsersAction) -> None:
    b = sub.add_parser("bench", help="benchmarks that print their figures")
    b.add_argument("which", nargs="*",
                   metavar="{sim,lockstep,realtime,recorder,security,soak,scale}",
                   help="which benchmarks (default all)")
    b.add_argument("--sizes", type=int, nargs="+", default=[6, 1000, 100_000],
                   help="simulator benchmark: numbers of agents (default 6 1000 100000)")
    b.add_argument("--budget", type=float, default=2.0, help="seconds per simulator size")
    b.add_argument("--seconds", type=float, default=None,
                   help="simulated seconds per network run (default 4; realtime: each "
                        "scenario's own duration)")
    b.add_argument("--runs", type=int, default=5, help="realtime: runs per row (default 5)")
    b.add_argument("--rt-rows", nargs="+", default=[], metavar="TEXT",
                   help="realtime: only the rows whose label holds one of these (e.g. '1 ms')")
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
