"""``dat-mesh scenarios``: the scenarios that ship with dat-mesh, one line each."""

from __future__ import annotations

import argparse
import json
import shutil
import textwrap


def _fit(text: str, room: int) -> str:
    """``text`` in ``room`` columns: whole, or cut at the last word that fits, with an ellipsis."""
    if len(text) <= room:
        return text
    cut = text[:max(room - 1, 1)].rsplit(" ", 1)[0].rstrip(" ,;:")
    return cut + "\u2026"


def cmd_scenarios(a: argparse.Namespace) -> int:
    from dat_mesh.spec.catalog import shipped, shipped_dir
    from dat_mesh.spec.scenario import load_scenario

    rows: list[dict[str, str | int]] = []
    for e in shipped():
        sc = load_scenario(e.path)
        rows.append({"name": e.short, "stem": e.stem, "path": str(e.path), "clock": sc.run.clock,
                     "law": sc.law.kind, "agents": sc.network.agents,
                     "description": sc.description})
    if a.json:
        print(json.dumps(rows, indent=2))
        return 0
    if not rows:
        print("no shipped scenarios found (the package has no scenarios folder)")
        return 0
    # one line each, within the terminal: the file stems where there is room for them, a long
    # description cut between words (--json and the scenario file have it whole)
    width = max(60, shutil.get_terminal_size((100, 24)).columns)
    w_name = max(len(str(r["name"])) for r in rows)
    w_stem = max(len(str(r["stem"])) for r in rows)
    longest = max(len(str(r["description"])) for r in rows)
    stems = w_name + w_stem + 13 + longest <= width
    for r in rows:
        stem = "" if r["stem"] == r["name"] else r["stem"]
        head = f"{r['name']!s:<{w_name}}  " + (f"{stem!s:<{w_stem}}  " if stems else "")
        head += f"{r['clock']!s:<9}  "
        print(head + _fit(str(r["description"]), width - len(head)))
    print()
    print(textwrap.fill(f"{len(rows)} scenarios in {shipped_dir()}; give a name (first column, "
                        "or the file stem) or a path to any command, e.g. `dat-mesh simulate "
                        "fig4`; `dat-mesh scenarios --json` has each file and description",
                        width=width, break_on_hyphens=False, break_long_words=False))
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("scenarios", help="list the scenarios that ship with dat-mesh (each "
                       "command takes one by name, e.g. `dat-mesh run fig4`)")
    s.add_argument("--json", action="store_true",
                   help="print name, file stem, path, clock, law, agents and description as JSON")
    s.set_defaults(func=cmd_scenarios)
