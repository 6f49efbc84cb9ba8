"""``dat-mesh compare``: two runs side by side (:mod:`dat_mesh.results.compare`)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def cmd_compare(a: argparse.Namespace) -> int:
    """``dat-mesh compare A B``: print the max differences; exit 1 above ``--tol``."""
    from dat_mesh.results.compare import OBSERVER_FAMILIES, compare_runs

    res = compare_runs(Path(a.run_a), Path(a.run_b), out_dir=Path(a.out) if a.out else None,
                       plot=not a.no_plot)
    worst = res["max_abs_diff"].get("x")
    for line in res["warnings"]:
        print(f"dat-mesh compare: warning: {line}", file=sys.stderr)
    if a.json:
        print(json.dumps(res, indent=2))
    else:
        from rich.markup import escape
        from rich.table import Table

        from dat_mesh.console import console, fit, fmt

        console.print(f"max |x_a - x_b| = {fmt(worst, 3)} over {res['rows']} rows "
                      f"(aligned by {res['aligned_by']})")
        tab = Table(title=f"{res['a']} vs {res['b']}")
        for c in ("family", "columns", "max |a - b|", "at t [s]", "agent", "NaN mismatch"):
            tab.add_column(escape(c), justify="left" if c in ("family", "columns") else "right")
        for fam, v in res["families"].items():
            at = v["at"] or {}
            tab.add_row(fam, ",".join(v["columns"]), fmt(v["max_abs_diff"], 3),
                        fmt(at.get("t")), fmt(at.get("agent")), str(v["nan_mismatch"]))
        console.print(fit(tab))
        show = [f for f in ("x", "z", *OBSERVER_FAMILIES) if f in res["families"]]
        pa = Table(title="max |a - b| per agent")
        pa.add_column("agent", justify="right")
        for f in show:
            pa.add_column(f, justify="right")
        for ag in res["agents"]:
            pa.add_row(str(ag), *(fmt(res["families"][f]["per_agent"][str(ag)], 3)
                                  for f in show))
        console.print(fit(pa))
        notes = []
        if res["live_mismatch"]:
            notes.append(f"live flags differ on {res['live_mismatch']} rows")
        if res["only_in_a"] or res["only_in_b"]:
            notes.append(f"not compared: only in a {res['only_in_a']}, only in b "
                         f"{res['only_in_b']}")
        for n in notes:
            console.print(f"[yellow]{n}")
        if res["figures"]:
            console.print(f"wrote {res['figures'][0]}")
    if a.tol is not None and not (worst is not None and worst <= a.tol):
        return 1
    return 0


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``compare`` to the CLI's subparsers."""
    p = sub.add_parser("compare", help="max differences between two runs' trajectories")
    p.add_argument("run_a", help="first run directory (e.g. the reference simulation)")
    p.add_argument("run_b", help="second run directory (e.g. a networked run)")
    p.add_argument("--out", help="figure directory (default RUN_B/compare_<name of RUN_A>)")
    p.add_argument("--tol", type=float, help="exit 1 if max |x_a - x_b| exceeds this")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--no-plot", action="store_true", help="skip the figure")
    p.set_defaults(func=cmd_compare)
    return p
