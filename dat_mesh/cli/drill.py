"""Drills: the baseline DAT against the robust law on the same attack (Fig. 3 vs 4, 7 vs 8)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from rich.markup import escape
from rich.table import Table

from dat_mesh.console import console, fit, fmt
from dat_mesh.errors import ScenarioError
from dat_mesh.spec.scenario import load_scenario, with_overrides

if TYPE_CHECKING:
    from dat_mesh.net.zconf import AgentMode


def attack_drill(path: Path, out: Path, *, networked: bool, overrides: dict,
                 progress: bool = True, mode: AgentMode = "peer") -> dict:
    """Run the scenario twice, with ``law.kind = "dat"`` and with its own (robust) law."""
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
    return results


def drill_table(res: dict) -> Table:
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


def print_drill(res: dict) -> None:
    console.print(drill_table(res))

