"""``dat-mesh drill``: the baseline DAT against the robust law on the same attack (Fig. 3 vs 4,
7 vs 8, ``drill attack``), and the network attacks of ``drill intrude`` (:mod:`dat_mesh.cli.intrude`).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from dat_mesh.cli import common
from dat_mesh.errors import ScenarioError

if TYPE_CHECKING:
    from rich.table import Table

    from dat_mesh.net.zconf import AgentMode
    from dat_mesh.spec.scenario import Scenario


def attack_drill(path: Path, out: Path, *, networked: bool, overrides: dict,
                 progress: bool = True, mode: AgentMode = "peer") -> dict:
    """Run the scenario twice, with ``law.kind = "dat"`` and with its own (robust) law."""
    from dat_mesh.spec.scenario import load_scenario, with_overrides

    base = load_scenario(path)
    if overrides:
        base = with_overrides(base, **overrides)
    if base.law.kind == "dat":
        raise ScenarioError("law.kind", base.law.kind,
                            "a robust law ('ad-dat' or 'aa-dat'): 'dat' is the baseline itself",
                            str(path))
    if not base.injections:
        raise ScenarioError("injections", [], "at least one [[injections]] table to drill against",
                            str(path))
    results: dict[str, Any] = {}
    for label, kind in (("baseline", "dat"), ("robust", base.law.kind)):
        ov = {**overrides, "law.kind": kind}
        d = out / f"{label}-{kind}"
        if networked:
            from dat_mesh.procs.supervisor import RunOptions, run_networked

            s = run_networked(RunOptions(scenario_path=path, out=d, overrides=ov,
                                         progress=progress, mode=mode))
        else:
            from dat_mesh.results.runs import simulate_to_dir

            s, _ = simulate_to_dir(with_overrides(load_scenario(path), **ov), d)
        results[label] = {"law": kind, "dir": str(d), "tail_max_error": s["tail_max_error"],
                          "settling_time": s["settling_time"], "converged": s["converged"],
                          "error_bound": s["error_bound"], "tail_window": s["tail_window"]}
    results["robust_tracks_where_baseline_fails"] = (results["robust"]["converged"]
                                                     and not results["baseline"]["converged"])
    results["scenario"] = base.name
    results["mode"] = "run" if networked else "simulate"
    results["duration"] = base.run.duration
    results["scenario_duration"] = load_scenario(path).run.duration
    return results


def separation_hint(res: dict) -> str:
    """Why the drill did not separate the laws, as far as its figures tell."""
    b, r = res["baseline"], res["robust"]
    T, full = res.get("duration"), res.get("scenario_duration")
    short = T is not None and full is not None and T < full
    a0, a1 = r["tail_window"]
    if not r["converged"]:
        settled = ("it never settled" if r["settling_time"] is None
                   else f"it settled at {_fmt(r['settling_time'])} s")
        why = (f"the robust law did not track over the tail {a0:.4g}..{a1:.4g} s (error "
               f"{_fmt(r['tail_max_error'])} against {_fmt(r['error_bound'])}; {settled})")
        if short:
            return (f"{why}: the horizon of {T:g} s may be too short for its observer to "
                    f"converge; the scenario's own is {full:g} s (try --duration {full:g})")
        return f"{why} at these gains (`dat-mesh gains` checks them against Theorems 1 and 2)"
    why = (f"the baseline tracked too over the tail {a0:.4g}..{a1:.4g} s (error "
           f"{_fmt(b['tail_max_error'])} against {_fmt(b['error_bound'])})")
    if short:
        return (f"{why}: the horizon of {T:g} s may be too short for the attack to push it "
                f"off; the scenario's own is {full:g} s (try --duration {full:g})")
    return f"{why}: the attack is too weak for these gains"


def drill_table(res: dict) -> Table:
    from rich.markup import escape
    from rich.table import Table

    from dat_mesh.console import fit, fmt

    t = Table(title=f"attack drill {res['scenario']} ({res['mode']})")
    for c in ("", "law", "tail max error", "bound", "settling [s]", "tracks"):
        t.add_column(escape(c))
    for label in ("baseline", "robust"):
        r = res[label]
        t.add_row(label, r["law"], fmt(r["tail_max_error"]), fmt(r["error_bound"]),
                  fmt(r["settling_time"]), "[green]yes" if r["converged"] else "[red]no")
    t.caption = ("the robust law tracks where the baseline fails"
                 if res["robust_tracks_where_baseline_fails"] else
                 "[red]the drill did not separate the laws")
    return fit(t)


def _fmt(v: object) -> str:
    from dat_mesh.console import fmt

    return fmt(v)


def print_drill(res: dict) -> None:
    from dat_mesh.console import console

    console.print(drill_table(res))
    if not res["robust_tracks_where_baseline_fails"]:
        console.print(f"why: {separation_hint(res)}", markup=False, highlight=False)


def cmd_drill(a: argparse.Namespace) -> int:
    ov = common.overrides_from_args(a)  # before any output directory is made
    sc = common.scenario_from_args(a)
    before = common.warn_before(a, sc)
    out = Path(a.out) if a.out else common.default_out(f"drill-{Path(a.scenario).stem}")
    if not a.sim:
        from dat_mesh.api import forecast_note

        note = forecast_note(sc)
        if note is not None:
            print(f"dat-mesh drill: each of the drill's two runs: {note}", file=sys.stderr,
                  flush=True)
    res = attack_drill(Path(a.scenario), out, networked=not a.sim, overrides=ov,
                       progress=not a.quiet, mode=a.mode)
    after = _drill_warnings(sc, res, before)
    (out / "drill.json").write_text(json.dumps(res, indent=2) + "\n")
    if a.json:
        print(json.dumps(res, indent=2))
    else:
        print_drill(res)
        print(f"wrote {out}/drill.json")
    common.warn(a, after)
    return 0 if res["robust_tracks_where_baseline_fails"] or not a.check else 1


def _drill_warnings(sc: Scenario, res: dict, before: list[str]) -> list[str]:
    """The after-run warnings of each of the drill's runs, prefixed with its label."""
    from dat_mesh.spec.scenario import with_overrides

    after = []
    for label in ("baseline", "robust"):
        run = res[label]
        summary = json.loads((Path(run["dir"]) / "summary.json").read_text())
        lines = common.record_warnings(Path(run["dir"]),
                                       with_overrides(sc, **{"law.kind": run["law"]}),
                                       summary, before if label == "robust" else [])
        after += [f"{label} ({run['law']}): {line}" for line in lines]
    return after


def add_parser(sub: argparse._SubParsersAction) -> None:
    from dat_mesh.cli import intrude

    d = sub.add_parser("drill", help="drills: `drill attack` = baseline DAT vs the robust law")
    dsub = d.add_subparsers(dest="drill", required=True)
    da = dsub.add_parser("attack", help="run a scenario with DAT and with its robust law")
    da.add_argument("scenario", help="a scenario with a robust law and [[injections]]")
    da.add_argument("--out", help="drill directory (default runs/drill-<name>-<time>)")
    da.add_argument("--sim", action="store_true", help="in-process simulator instead of processes")
    da.add_argument("--duration", type=float, help="override run.duration (s) of both runs")
    da.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="scenario override for both runs (as simulate --set)")
    da.add_argument("--mode", choices=["peer", "client"], default="peer",
                    help="zenoh mode of the processes (default peer)")
    da.add_argument("--json", action="store_true", help="print drill.json instead of a table")
    da.add_argument("--quiet", action="store_true", help="no progress bars")
    da.add_argument("--check", action="store_true",
                    help="exit 1 unless the robust law tracks where the baseline fails")
    da.set_defaults(func=cmd_drill)
    intrude.add_parser(dsub)

