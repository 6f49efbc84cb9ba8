"""The ``dat-mesh`` command line: parse, validate into objects, call the library.

Errors the user can fix (a bad scenario, an unreachable router) print one line and exit 2,
without a traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from dat_mesh.errors import DatMeshError

Handler = Callable[[argparse.Namespace], int]


def _default_out(name: str) -> Path:
    import time

    return Path("runs") / f"{name}-{time.strftime('%Y%m%d-%H%M%S')}"


def cmd_simulate(a: argparse.Namespace) -> int:
    from dat_mesh import console as con
    from dat_mesh.runs import simulate_to_dir
    from dat_mesh.scenario import load_scenario, with_overrides

    sc = load_scenario(a.scenario)
    if a.duration:
        sc = with_overrides(sc, **{"run.duration": a.duration})
    out = Path(a.out) if a.out else _default_out(sc.name)
    with con.progress_bar(f"simulate {sc.name}", sc.n_rounds, not a.quiet) as upd:
        summary, _ = simulate_to_dir(sc, out, progress=lambda k, n: upd(k, n))
    if a.json:
        print(json.dumps(json.loads((out / "summary.json").read_text()), indent=2))
    else:
        con.console.print(con.verdict_table(summary))
        pt = con.phase_table(summary)
        if pt is not None:
            con.console.print(pt)
        con.console.print(f"wrote {out}/summary.json and {out}/trajectory.csv")
    return 0 if summary["verdict"] == "pass" or not a.check else 1


def cmd_gains(a: argparse.Namespace) -> int:
    from dat_mesh.gain_report import print_report, scenario_gains
    from dat_mesh.scenario import load_scenario

    sc = load_scenario(a.scenario)
    rep = scenario_gains(sc)
    if a.json:
        print(json.dumps(rep, indent=2))
    else:
        print_report(rep)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dat-mesh", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("simulate", help="run a scenario in the in-process reference simulator")
    s.add_argument("scenario")
    s.add_argument("--out", help="run directory (default runs/<name>-<time>)")
    s.add_argument("--duration", type=float, help="override run.duration (s)")
    s.add_argument("--json", action="store_true", help="print summary.json instead of tables")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.add_argument("--check", action="store_true", help="exit 1 if the verdict is not pass")
    s.set_defaults(func=cmd_simulate)

    g = sub.add_parser("gains", help="Theorem 1/2 gain conditions and LMI certificates")
    g.add_argument("scenario")
    g.add_argument("--json", action="store_true")
    g.set_defaults(func=cmd_gains)

    from dat_mesh.compare import add_compare_parser
    from dat_mesh.report import add_report_parser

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
