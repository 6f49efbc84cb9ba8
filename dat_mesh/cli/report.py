"""``dat-mesh report``: the paper's figures and an HTML page for a run directory
(:mod:`dat_mesh.results.report`)."""

from __future__ import annotations

import argparse
from pathlib import Path


def cmd_report(a: argparse.Namespace) -> int:
    """``dat-mesh report RUN_DIR``: render and list the files written."""
    from rich.table import Table

    from dat_mesh.console import console, fit
    from dat_mesh.results.report import render_report

    res = render_report(Path(a.run_dir), formats=a.format or ("png",),
                        out_dir=Path(a.out) if a.out else None)
    if not a.quiet:
        tab = Table(title=f"report of {res.run_dir}")
        tab.add_column("figure")
        tab.add_column("files")
        for stem, paths in res.figures.items():
            tab.add_row(stem, ", ".join(p.name for p in paths))
        tab.add_row("page", str(res.html))
        console.print(fit(tab))
        console.print(f"wrote {len(res.files)} files to {res.out_dir} in {res.seconds:.2f} s")
    return 0


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``report`` to the CLI's subparsers."""
    from dat_mesh.results.report import FORMATS

    p = sub.add_parser("report", help="the paper's figures and an HTML summary of a run")
    p.add_argument("run_dir", help="a run directory holding summary.json and trajectory.csv")
    p.add_argument("--format", action="append", choices=FORMATS,
                   help="figure format, repeatable (default png)")
    p.add_argument("--out", help="output directory (default RUN_DIR/report)")
    p.add_argument("--quiet", action="store_true", help="print nothing on success")
    p.set_defaults(func=cmd_report)
    return p
