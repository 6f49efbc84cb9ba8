"""Entry point of one agent process: parse, validate into an AgentConfig, run.

    python -m agents --scenario scenarios/fig4_ad_dat.toml --id 3 --run demo \
        --connect tls/127.0.0.1:7447 --identity creds/agent-3

An agent host (``run.hosts``) runs a block of agents in one process: ``--id 1-250`` (the
block of one host) or ``--host 0``, with the host's identity (``creds/host-0``). The
one-agent path never imports the host's module (nor numba).

Secure by default: ``--identity DIR`` (this agent's certificate, key and ACL) or an explicit
``--insecure``; neither is an error.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from dat_mesh.errors import DatMeshError
from dat_mesh.net.security import add_security_args


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dat-mesh-agent", description="one DAT agent process")
    p.add_argument("--scenario", help="scenario TOML file (default: read it from the run "
                   "metadata the supervisor publishes)")
    p.add_argument("--meta-timeout", type=float, default=60.0,
                   help="without --scenario: seconds to wait for the run metadata")
    p.add_argument("--id", type=_ids, help="agent id, 1-based; or a host's block A-B")
    p.add_argument("--host", type=int, help="agent host: run host H's block (0-based)")
    p.add_argument("--run", required=True, help="run id: the key-expression prefix dat/<run>")
    p.add_argument("--connect", required=True, help="zenoh router endpoint, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--mode", choices=["peer", "client"], default="peer")
    add_security_args(p)
    p.add_argument("--lease-ms", type=int, help="override network.lease_ms")
    p.add_argument("--incarnation", type=int, default=0, help="0 at launch, +1 per rejoin")
    p.add_argument("--start-round", type=int, help="rejoin: start at this round without 'start'")
    p.add_argument("--epoch", type=float, help="real-time: the run's start epoch (time.time())")
    p.add_argument("--start-at", type=float,
                   help="real-time rejoin: set up now, join at this run time [s]")
    p.add_argument("--checkpoint-dir", help="where leave writes / rejoin reads the state")
    p.add_argument("--segments", metavar="DIR",
                   help="write this process's record (its segment) into DIR, as the supervisor's "
                        "run does (default: stream it to the supervisor over zenoh)")
    p.add_argument("--resume", action="store_true", help="rejoin with the checkpointed state")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="scenario override, e.g. run.duration=5 (as given to the supervisor)")
    p.add_argument("--log-level", default="WARNING", help="Python logging level")
    return p


def _ids(text: str) -> int | list[int]:
    """``3`` (an agent: the int) or a block ``1-250`` (its ids)."""
    try:
        if "-" in text:
            lo, hi = (int(v) for v in text.split("-", 1))
            if not 1 <= lo <= hi:
                raise ValueError
            return list(range(lo, hi + 1))
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: an agent id (3) or a block (1-250)") from None


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    a = parser.parse_args(argv)
    if (a.id is None) == (a.host is None):
        parser.error("give --id (an agent, or a host's block A-B) or --host H")
    if a.host is not None or isinstance(a.id, list):
        return _host_main(a)
    logging.basicConfig(level=a.log_level.upper(), stream=sys.stderr,
                        format=f"agent {a.id} %(levelname)s %(message)s")
    try:
        from dat_mesh.net.security import consume, identity_arg
        from dat_mesh.net.transport import ZenohTransport
        from dat_mesh.net.zconf import agent_config
        from dat_mesh.procs.agent import AgentConfig, amain
        from dat_mesh.spec.scenario import load_scenario, parse_set, with_overrides

        sc = None
        if a.scenario:
            sc = load_scenario(a.scenario)
            if a.set:
                sc = with_overrides(sc, **parse_set(a.set))
        lease = a.lease_ms or (sc.network.lease_ms if sc is not None else 1000)
        zcfg = agent_config(a.connect, a.mode, lease, listen=a.listen, override=a.zenoh_config,
                            identity=identity_arg(a.identity, a.insecure))
        from dat_mesh.protocol.auth import keyring_for

        keyring = keyring_for(a.identity, a.insecure, a.run)
        if a.consume_identity:
            consume(a.identity)  # read: the key and the message keys leave the disk
        cfg = AgentConfig(agent=a.id, run=a.run, scenario=sc, incarnation=a.incarnation, keyring=keyring,
                          start_round=a.start_round, epoch=a.epoch, start_at=a.start_at,
                          checkpoint_dir=Path(a.checkpoint_dir) if a.checkpoint_dir else None,
                          resume=a.resume, segments=Path(a.segments) if a.segments else None)
        coro = amain(cfg, lambda loop: ZenohTransport.open(zcfg, loop), a.meta_timeout)
        prof_dir = os.environ.get("DAT_MESH_PROFILE")
        if prof_dir:  # performance work: one cProfile dump per agent process
            import cProfile

            prof = cProfile.Profile()
            try:
                return prof.runcall(asyncio.run, coro)
            finally:
                prof.dump_stats(os.path.join(prof_dir, f"agent-{a.id}.prof"))
        return asyncio.run(coro)
    except DatMeshError as e:
        print(f"agent {a.id}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 0


def _host_main(a: argparse.Namespace) -> int:
    """An agent host: the block of ``--host H`` or of the range ``--id A-B``."""
    who = f"host {a.host}" if a.host is not None else f"agents {a.id[0]}-{a.id[-1]}"
    logging.basicConfig(level=a.log_level.upper(), stream=sys.stderr,
                        format=f"{who} %(levelname)s %(message)s")
    try:
        from dat_mesh.net.security import consume, identity_arg
        from dat_mesh.net.transport import ZenohTransport
        from dat_mesh.net.zconf import agent_config
        from dat_mesh.procs.host import HostConfig, amain, host_of_range
        from dat_mesh.protocol.auth import keyring_for
        from dat_mesh.spec.scenario import load_scenario, parse_set, with_overrides

        if not a.scenario:
            raise DatMeshError("an agent host needs --scenario")
        sc = load_scenario(a.scenario)
        if a.set:
            sc = with_overrides(sc, **parse_set(a.set))
        h = a.host if a.host is not None else host_of_range(sc, a.id)
        lease = a.lease_ms or sc.network.lease_ms
        zcfg = agent_config(a.connect, a.mode, lease, listen=a.listen, override=a.zenoh_config,
                            identity=identity_arg(a.identity, a.insecure))
        keyring = keyring_for(a.identity, a.insecure, a.run)
        if a.consume_identity:
            consume(a.identity)
        cfg = HostConfig(host=h, run=a.run, scenario=sc, keyring=keyring,
                         segments=Path(a.segments) if a.segments else None)
        coro = amain(cfg, lambda loop: ZenohTransport.open(zcfg, loop))
        prof_dir = os.environ.get("DAT_MESH_PROFILE")
        if prof_dir:
            import cProfile

            prof = cProfile.Profile()
            try:
                return prof.runcall(asyncio.run, coro)
            finally:
                prof.dump_stats(os.path.join(prof_dir, f"host-{h}.prof"))
        return asyncio.run(coro)
    except DatMeshError as e:
        print(f"{who}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 0


if __name__ == "__main__":
    sys.exit(main())
