"""``dat-mesh inject``: stream a signal into named agents' control channels of a live run."""

from __future__ import annotations

import argparse
from pathlib import Path

from dat_mesh.errors import ScenarioError
from dat_mesh.net.security import add_security_args


def cmd_inject(a: argparse.Namespace) -> int:
    import sys

    from dat_mesh.procs.adhoc import inject_adhoc
    from dat_mesh.spec.scenario import parse_set

    n = inject_adhoc(scenario=Path(a.scenario), run_id=a.run_id, router=a.router,
                     agents=agent_ids(a.agents), kind=a.kind,
                     params=parse_set(a.param), duration=a.duration, period=a.period,
                     mode=a.mode, identity=a.identity,
                     insecure=a.insecure, zenoh_config=a.zenoh_config, listen=a.listen,
                     wait=a.wait, notify=lambda line: print(f"dat-mesh inject: {line}",
                                                             file=sys.stderr, flush=True))
    print("\n".join(n.lines()))
    print("every round the agents applied: the run's adhoc_injections (summary.json, its "
          "console and report)")
    return 0


def agent_ids(text: str) -> list[int]:
    """``"2,5"`` -> ``[2, 5]``; anything else is a ScenarioError naming ``--agents``."""
    try:
        ids = [int(x) for x in text.split(",")]
    except ValueError:
        raise ScenarioError("--agents", text, "comma-separated agent ids, e.g. 2,5") from None
    return ids


def add_parser(sub: argparse._SubParsersAction) -> None:
    ij = sub.add_parser("inject", help="inject into named agents of a live real-time run")
    ij.add_argument("scenario", help="the run's scenario (for the dimension)")
    ij.add_argument("--run-id", required=True, help="the live run's id (dat/<run-id>)")
    ij.add_argument("--router", required=True, help="the run's router endpoint")
    ij.add_argument("--agents", required=True, help="comma-separated agent ids, e.g. 2,5")
    ij.add_argument("--kind", default="bias",
                    choices=["harmonic", "eq50", "bias", "step", "ramp", "decaying"],
                    help="signal family, as in [[injections]] (default bias)")
    ij.add_argument("--param", action="append", metavar="NAME=VALUE",
                    help="signal parameter, e.g. value=1.5 or a=2 (JSON values)")
    ij.add_argument("--duration", type=float, help="seconds (default: until Ctrl-C)")
    ij.add_argument("--period", type=float, default=0.005,
                    help="a window of control values leaves every PERIOD s (default 0.005)")
    ij.add_argument("--mode", choices=["peer", "client"], default="peer",
                    help="zenoh mode of this process (default peer)")
    ij.add_argument("--wait", type=float, default=10.0,
                    help="seconds to wait for the run to answer with its clock started "
                         "(default 10)")
    add_security_args(ij)
    ij.set_defaults(func=cmd_inject)
