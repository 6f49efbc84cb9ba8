"""Hop latency and delivered throughput over zenoh on loopback, peer vs client mode.

    python benchmarks/zenoh_hop.py [--modes peer client] [--rate 1000] [--mesh-rate 200]
                                   [--agents 6] [--duration 3] [--count 20000] [--json]

An embedded router runs in this process; publishers and subscribers are separate processes.
Latency is one-way (sender and receiver read the same system-wide CLOCK_MONOTONIC), measured
at the subscriber's handler on its asyncio loop - not RTT/2. Rows:

- ``hop 1->1``: one publisher at ``--rate`` Hz to one subscriber;
- ``mesh NxN-1``: ``--agents`` processes each publishing at ``--mesh-rate`` Hz and receiving
  all the others (the 6-agent case the agent mode was chosen on);
- ``flood 1->1 DROP|BLOCK``: ``--count`` messages flat out with congestion control DROP (the
  transport's default) or BLOCK; ``msgs_per_s`` reached the event loop, ``lost`` did not.

``cpu_workers_s`` / ``cpu_router_s``: CPU seconds (all threads) spent during the case by the
endpoint processes / by this process, which hosts the router.

The measurement functions live in ``dat_mesh.cli.netbench`` so ``dat-mesh bench`` can call them.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dat_mesh.cli.netbench import format_table, run_suite  # noqa: E402
from dat_mesh.protocol.wire import wire_microbench  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="zenoh hop latency / throughput on loopback")
    ap.add_argument("--modes", nargs="+", default=["peer", "client"], choices=["peer", "client"])
    ap.add_argument("--rate", type=float, default=1000.0, help="hop publisher rate [Hz]")
    ap.add_argument("--mesh-rate", type=float, default=200.0, help="mesh per-agent rate [Hz]")
    ap.add_argument("--agents", type=int, default=6)
    ap.add_argument("--duration", type=float, default=3.0, help="seconds per latency case")
    ap.add_argument("--count", type=int, default=20_000, help="messages in the flood case")
    ap.add_argument(
        "--direct",
        action="store_true",
        help="run zenoh callbacks on the network thread (unstable zenoh option)",
    )
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    ns = ap.parse_args(argv)
    rows = run_suite(
        tuple(ns.modes),
        rate_hz=ns.rate,
        mesh_rate_hz=ns.mesh_rate,
        n_agents=ns.agents,
        duration_s=ns.duration,
        count=ns.count,
        direct=ns.direct,
    )
    wire = wire_microbench()
    if ns.json:
        print(json.dumps({"zenoh": rows, "wire": wire}, indent=2))
    else:
        print(format_table(rows))
        print()
        print(
            "wire codec (µs per Estimate, p=2): "
            + ", ".join(f"{k}={v}" for k, v in wire.items() if k.endswith("_us"))
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
