"""``dat-mesh scenarios``: the scenarios that ship with dat-mesh, one line each."""

from __future__ import annotations

import argparse
import json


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
    w_name = max(len(str(r["name"])) for r in rows)
    w_stem = max(len(str(r["stem"])) for r in rows)
    for r in rows:
        stem = "" if r["stem"] == r["name"] else r["stem"]
        print(f"{r['name']!s:<{w_name}}  {stem!s:<{w_stem}}  {r['clock']!s:<9}  {r['description']}")
    print(f"\n{len(rows)} scenarios in {shipped_dir()}; give a name (first column, or the "
          "file stem) or a path to any command, e.g. `dat-mesh simulate fig4`")
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("scenarios", help="list the scenarios that ship with dat-mesh (each "
                       "command takes one by name, e.g. `dat-mesh run fig4`)")
    s.add_argument("--json", action="store_true",
                   help="print name, file stem, path, clock, law, agents and description as JSON")
    s.set_defaults(func=cmd_scenarios)
