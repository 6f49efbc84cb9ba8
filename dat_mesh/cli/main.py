"""The ``dat-mesh`` command line: parse, validate into objects, call the library.

One module per command (``dat_mesh/cli/<command>.py``: its parser and its handler); this one
builds the parser from them and turns the errors a user can fix (a bad scenario, an
unreachable router) into one line and exit status 2, without a traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

from dat_mesh.cli import (
    benchmark,
    chaos,
    common,
    compare,
    creds,
    drill,
    export,
    gains,
    inject,
    recover,
    report,
    router,
    run,
    scenarios,
    simulate,
)
from dat_mesh.errors import DatMeshError

Handler = Callable[[argparse.Namespace], int]

#: the commands in the order ``dat-mesh --help`` lists them
COMMANDS = (scenarios, simulate, run, drill, inject, creds, benchmark, recover, export, router,
            chaos, gains, report, compare)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dat-mesh", description=__doc__.splitlines()[0])
    p.add_argument("--version", action="version", version=f"dat-mesh {common.package_version()}",
                   help="print the version and exit")
    sub = p.add_subparsers(dest="command", required=True)
    for command in COMMANDS:
        command.add_parser(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if getattr(args, "scenario", None):
            # a shipped scenario's name (``fig4``) or a path: a path from here on
            from dat_mesh.spec.catalog import resolve

            args.scenario_as_given = args.scenario  # (what a printed command repeats)
            args.scenario = str(resolve(args.scenario))
        return int(args.func(args))
    except DatMeshError as e:
        print(f"dat-mesh {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"dat-mesh {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
