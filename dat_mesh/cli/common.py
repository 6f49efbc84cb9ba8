"""What several commands share: the scenario and its overrides from the command line, the
warnings before and after a run, the summary's tables and the report.

Kept free of heavy imports at module level: ``dat-mesh --help`` imports every command module.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from dat_mesh.errors import ScenarioError

if TYPE_CHECKING:
    from dat_mesh.spec.scenario import Scenario


#: the help of every command's ``--set``
SET_HELP = ("scenario override, repeatable: a path into the scenario (an array's items in "
            "brackets from 1: events[1].t) and a TOML or JSON value, e.g. run.duration=5, "
            "law.switch=tanh, 'events[1].t=4.5'")


def default_out(name: str) -> Path:
    """``runs/<name>-<time>``: a run directory nobody asked to name."""
    from dat_mesh.api import default_out as api_default

    return api_default(name)


def scenario_from_args(a: argparse.Namespace) -> Scenario:
    """The scenario file of ``a`` with its ``--set``/``--duration``/``--clock`` overrides."""
    from dat_mesh.spec.scenario import load_scenario, with_overrides

    sc = load_scenario(a.scenario)
    ov = overrides_from_args(a)
    return with_overrides(sc, **ov) if ov else sc


def overrides_from_args(a: argparse.Namespace) -> dict:
    """``--set``, ``--duration`` and ``--clock`` as dotted scenario overrides."""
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


def warn(a: argparse.Namespace, lines: list[str]) -> None:
    for line in lines:
        print(f"dat-mesh {a.command}: warning: {line}", file=sys.stderr)


def warn_before(a: argparse.Namespace, sc: Scenario) -> list[str]:
    """Print (and return) what is wrong with the scenario but does not stop the run."""
    from dat_mesh.spec.checks import scenario_warnings

    lines = scenario_warnings(sc)
    warn(a, lines)
    return lines


def record_warnings(out: Path, sc: Scenario, summary: dict, before: list[str]) -> list[str]:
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


def print_summary(out: Path, a: argparse.Namespace, summary: dict, wrote: str) -> None:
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
            con.console.print(tables.network_legend(summary), style="dim")
            for w in summary.get("adhoc_injections") or []:
                con.console.print(f"ad hoc injection (dat-mesh inject): agents "
                                  f"{','.join(map(str, w['agents']))} applied it over t = "
                                  f"{w['start']:.3g}..{w['stop']:.3g} s ({w['rounds']} rounds)")
        con.console.print(f"wrote {wrote} in {out}")
    auto_report(out, a)


def auto_report(out: Path, a: argparse.Namespace) -> None:
    if getattr(a, "no_report", False):
        return
    from dat_mesh import console as con
    from dat_mesh.results.report import render_report

    res = render_report(out)
    if not getattr(a, "json", False):
        con.console.print(f"report: {res.html}")


def package_version() -> str:
    """The installed distribution's version (the package's own when not installed)."""
    from importlib import metadata

    try:
        return metadata.version("dat-mesh")
    except metadata.PackageNotFoundError:
        from dat_mesh import __version__

        return __version__
