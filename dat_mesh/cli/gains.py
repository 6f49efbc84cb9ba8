"""``dat-mesh gains``: the scenario's gains against Theorems 1 and 2 (the report is
:mod:`dat_mesh.cli.gain_report`)."""

from __future__ import annotations

import argparse
import json
import math

from dat_mesh.errors import ScenarioError


def cmd_gains(a: argparse.Namespace) -> int:
    from dat_mesh.cli.gain_report import print_report, scenario_gains
    from dat_mesh.spec.scenario import load_scenario

    sc = load_scenario(a.scenario)
    if a.horizon is not None and not (math.isfinite(a.horizon) and a.horizon > 0):
        raise ScenarioError("--horizon", a.horizon, "a positive, finite number of seconds")
    rep = scenario_gains(sc, a.horizon)
    if a.json:
        print(json.dumps(rep, indent=2))
    else:
        print_report(rep)
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    g = sub.add_parser("gains", help="Theorem 1/2 gain conditions and LMI certificates")
    g.add_argument("scenario", help="a shipped scenario's name (`dat-mesh scenarios`) or a TOML file")
    g.add_argument("--horizon", type=float,
                   help="sample the signals over [0, HORIZON] s (default run.duration; one whole "
                        "period when the signals are periodic with a longer one)")
    g.add_argument("--json", action="store_true", help="print the report as JSON")
    g.set_defaults(func=cmd_gains)
