"""Entry point of the injector process (``--identity DIR`` or an explicit ``--insecure``)."""

from __future__ import annotations

import argparse
import asyncio
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from dat_mesh.errors import DatMeshError
from dat_mesh.net.security import add_security_args


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dat-mesh-injector",
                                description="inject disturbances / FDIA on control channels")
    p.add_argument("--scenario", required=True)
    p.add_argument("--run", required=True)
    p.add_argument("--connect", required=True)
    p.add_argument("--mode", choices=["peer", "client"], default="peer")
    add_security_args(p)
    p.add_argument("--set", action="append", metavar="KEY=VALUE")
    p.add_argument("--period", type=float,
                   help="real-time: a window of control values leaves every PERIOD s (default 0.05)")
    p.add_argument("--valid-for", type=float, help="real-time validity of a control value [s]")
    p.add_argument("--segments", metavar="DIR",
                   help="write this process's record (its segment) into DIR (default: stream it "
                        "to the supervisor over zenoh)")
    p.add_argument("--log-level", default="WARNING", help="Python logging level")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    logging.basicConfig(level=a.log_level.upper(), stream=sys.stderr,
                        format="injector %(levelname)s %(message)s")
    try:
        from dat_mesh.net.security import consume, identity_arg
        from dat_mesh.net.transport import ZenohTransport
        from dat_mesh.net.zconf import agent_config
        from dat_mesh.procs.injector import InjectorConfig, amain
        from dat_mesh.spec.scenario import load_scenario, parse_set, with_overrides

        sc = load_scenario(a.scenario)
        if a.set:
            sc = with_overrides(sc, **parse_set(a.set))
        zcfg = agent_config(a.connect, a.mode, sc.network.lease_ms, listen=a.listen,
                            override=a.zenoh_config, identity=identity_arg(a.identity, a.insecure))
        from dat_mesh.protocol.auth import keyring_for

        keyring = keyring_for(a.identity, a.insecure, a.run)
        if a.consume_identity:
            consume(a.identity)  # read: the key and the message keys leave the disk
        cfg = InjectorConfig(run=a.run, scenario=sc, period=a.period, valid_for=a.valid_for,
                             keyring=keyring,
                             segments=Path(a.segments) if a.segments else None)
        return asyncio.run(amain(cfg, lambda loop: ZenohTransport.open(zcfg, loop)))
    except DatMeshError as e:
        print(f"injector: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 0


if __name__ == "__main__":
    sys.exit(main())
