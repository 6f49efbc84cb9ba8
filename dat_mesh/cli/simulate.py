"""``dat-mesh simulate``: a scenario in the in-process reference simulator (over
:func:`dat_mesh.api.simulate`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from dat_mesh.cli import common


def cmd_simulate(a: argparse.Namespace) -> int:
    from dat_mesh import console as con
    from dat_mesh.api import simulate

    sc = common.scenario_from_args(a)
    out = Path(a.out) if a.out else common.default_out(sc.name)
    with con.progress_bar(f"simulate {sc.name}", sc.n_rounds, not a.quiet) as upd:
        res = simulate(sc, out=out, progress=lambda k, n: upd(k, n),
                       warn=lambda line: common.warn(a, [line]))
    summary = dict(res.summary.raw)
    common.print_summary(out, a, summary, "summary.json and trajectory.csv")
    return 0 if summary["verdict"] == "pass" or not a.check else 1


def add_parser(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("simulate", help="run a scenario in the in-process reference simulator")
    s.add_argument("scenario", help="a shipped scenario's name (`dat-mesh scenarios`) or a "
                   "scenario TOML file")
    s.add_argument("--out", help="run directory (default runs/<name>-<time>)")
    s.add_argument("--duration", type=float, help="override run.duration (s)")
    s.add_argument("--json", action="store_true", help="print summary.json instead of tables")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.add_argument("--check", action="store_true", help="exit 1 if the verdict is not pass")
    s.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help=common.SET_HELP)
    s.add_argument("--no-report", action="store_true", help="skip the PNG/HTML report")
    s.set_defaults(func=cmd_simulate)
