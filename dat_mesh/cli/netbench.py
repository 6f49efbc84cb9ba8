"""Network micro-benchmarks: hop latency, mesh latency and delivered throughput over zenoh.

Topology: this process opens an embedded router on a free loopback port; every measured
endpoint is a separate OS process (``python -m dat_mesh.cli.netbench --worker ...``) using
:class:`~dat_mesh.net.transport.ZenohTransport` with :func:`~dat_mesh.net.zconf.agent_config`, so the
numbers include the asyncio delivery bridge and the wire codec, as an agent sees them.

Latency is measured ONE-WAY, not as RTT/2: the sender stamps ``t`` with ``time.monotonic()``
and the receiver subtracts it from ``time.monotonic()`` in its handler on the event loop. On
Linux this clock (CLOCK_MONOTONIC) is one system-wide clock, shared by the processes of the
host, so no ping-pong is needed. Not valid across hosts.

Every function returns a plain dict so that ``dat-mesh bench`` can merge it with other
benchmarks. All processes are bounded in time and killed if they overrun.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from dat_mesh.errors import RuntimeFailure
from dat_mesh.net.transport import ZenohTransport, open_router
from dat_mesh.net.zconf import agent_config
from dat_mesh.protocol.wire import decode_estimate, encode_estimate

_ROOT = Path(__file__).resolve().parents[2]
_GO_DELAY_S = 0.5  # from "go" to the first sample: lets peers mesh and subscriptions spread


# --- worker (child process) -------------------------------------------------------------------
def _wake(fut: asyncio.Future[None]) -> None:
    """Resolve ``fut`` unless the message handler already did."""
    if not fut.done():
        fut.set_result(None)


async def _worker(cfg: dict[str, Any]) -> dict[str, Any]:
    me: int = cfg["id"]
    run = cfg["run"]
    role: str = cfg["role"]  # "mesh" (publish + receive), "pub", "sub", "flood", "sink"
    p: int = cfg.get("p", 2)
    t = ZenohTransport.open(agent_config(cfg["endpoint"], cfg["mode"]), direct=cfg["direct"])
    try:
        loop = asyncio.get_running_loop()
        go: asyncio.Future[float] = loop.create_future()
        lat: list[float] = []
        received = 0
        first = last = 0.0
        done = asyncio.Event()
        expect = cfg.get("count", 0)

        def on_go(_k: str, payload: bytes, _kind: str) -> None:
            if not go.done():
                go.set_result(float(payload.decode()))

        def on_est(_k: str, payload: bytes, _kind: str) -> None:
            nonlocal received, first, last
            now = time.monotonic()
            m = decode_estimate(payload, dim=p)
            if m.sender == me:
                return
            received += 1
            if received == 1:
                first = now
            last = now
            lat.append(now - m.t)
            if expect and received >= expect:
                done.set()

        # lock-step: round -> estimates of that round received from the neighbours
        nbrs: list[int] = cfg.get("nbrs", [])
        got: dict[int, set[int]] = {}
        waiting: list[asyncio.Future[None]] = []

        def on_round(_k: str, payload: bytes, _kind: str) -> None:
            m = decode_estimate(payload, dim=p)
            have = got.setdefault(m.k, set())
            have.add(m.sender)
            if waiting and not waiting[0].done() and len(have) >= len(nbrs):
                waiting[0].set_result(None)

        t.subscribe(f"bench/{run}/go", on_go)
        if role in ("mesh", "sub", "sink"):
            t.subscribe(f"bench/{run}/est/*", on_est)
        if role == "lockstep":
            for j in nbrs:
                t.subscribe(f"bench/{run}/est/{j}", on_round)
        key = f"bench/{run}/est/{me}"
        if role in ("mesh", "pub", "flood", "lockstep"):
            t.declare_publisher(key, block=cfg.get("block", False))
        t.declare_token(f"bench/{run}/ready/{me}")
        start = await asyncio.wait_for(go, cfg["timeout_s"])
        cpu0 = time.process_time()
        x = [0.5] * p
        sent = 0
        await asyncio.sleep(max(0.0, start - time.monotonic()))
        if role in ("mesh", "pub"):
            period = 1.0 / cfg["rate_hz"]
            end = start + cfg["duration_s"]
            nxt = time.monotonic()
            while nxt < end:
                t.put(key, encode_estimate(me, sent, time.monotonic(), sent, x))
                sent += 1
                nxt += period
                delay = nxt - time.monotonic()
                if delay > 0:
                    await asyncio.sleep(delay)
                elif sent % 64 == 0:
                    await asyncio.sleep(0)  # behind schedule: still let the loop breathe
        elif role == "lockstep":
            # the bare exchange of a lock-step agent: publish round k, wait for the round-k
            # estimates of every neighbour, next round; no law, no checks, no telemetry
            # (re-sent after 5 ms without progress, as an agent does: a lost sample would stall)
            for k in range(cfg["rounds"]):
                msg = encode_estimate(me, k, time.monotonic(), k, x)
                t.put(key, msg)
                sent += 1
                while len(got.get(k, ())) < len(nbrs):
                    # the agent's wait: a future the handler resolves, or a timer after 5 ms
                    fut: asyncio.Future[None] = loop.create_future()
                    waiting[:] = [fut]
                    timer = loop.call_later(0.005, _wake, fut)
                    await fut
                    timer.cancel()
                    if len(got.get(k, ())) < len(nbrs):
                        t.put(key, msg)
                got.pop(k - 1, None)
            await asyncio.sleep(0.2)  # the last round stays available to slower neighbours
            first, last = start, time.monotonic()
        elif role == "flood":
            for i in range(expect):
                t.put(key, encode_estimate(me, i, time.monotonic(), i, x))
                sent += 1
                if i % 256 == 255:
                    await asyncio.sleep(0)
        if role == "sink":
            # until everything arrived, or 1 s of silence after the first arrival (drops)
            give_up = time.monotonic() + cfg["timeout_s"] / 2
            while not done.is_set() and time.monotonic() < give_up:
                if received and time.monotonic() - last > 1.0:
                    break
                try:
                    await asyncio.wait_for(done.wait(), 0.2)
                except TimeoutError:
                    pass
        else:
            # receivers keep listening a little after the senders stop
            await asyncio.sleep(max(0.0, start + cfg.get("duration_s", 0) + 0.3 - time.monotonic()))
        return {
            "id": me,
            "sent": sent,
            "received": received,
            "lat_us": [round(v * 1e6, 1) for v in lat],
            "span_s": last - first,
            "cpu_s": time.process_time() - cpu0,  # this process, all threads, since "go"
        }
    finally:
        t.close()


def _raw_lockstep_worker(cfg: dict[str, Any]) -> dict[str, Any]:
    """The lock-step exchange on zenoh-python alone: no asyncio, no codec. Subscriber
    callbacks count the neighbours' rounds under a lock; the main thread waits on a condition
    and publishes the next round. The floor of zenoh-python itself on this machine."""
    import struct
    import threading

    import zenoh

    me, run, nbrs = cfg["id"], cfg["run"], cfg["nbrs"]
    got: dict[int, set[int]] = {}
    cond = threading.Condition()
    go: list[float] = []
    session = zenoh.open(agent_config(cfg["endpoint"], cfg["mode"]))
    try:
        def on_est(sample: zenoh.Sample) -> None:
            sender, k = struct.unpack("<ii", sample.payload.to_bytes())
            with cond:
                got.setdefault(k, set()).add(sender)
                cond.notify()

        def on_go(sample: zenoh.Sample) -> None:
            with cond:
                go.append(float(sample.payload.to_bytes().decode()))
                cond.notify()

        subs = [session.declare_subscriber(f"bench/{run}/est/{j}", on_est) for j in nbrs]
        subs.append(session.declare_subscriber(f"bench/{run}/go", on_go))
        pub = session.declare_publisher(f"bench/{run}/est/{me}")
        token = session.liveliness().declare_token(f"bench/{run}/ready/{me}")
        with cond:
            if not cond.wait_for(lambda: go, cfg["timeout_s"]):
                raise RuntimeFailure("no go signal")
        time.sleep(max(0.0, go[0] - time.monotonic()))
        cpu0 = time.process_time()
        t0 = time.monotonic()
        for k in range(cfg["rounds"]):
            msg = struct.pack("<ii", me, k)
            pub.put(msg)
            with cond:
                while len(got.get(k, ())) < len(nbrs):
                    if not cond.wait(0.005):
                        pub.put(msg)  # re-sent after 5 ms, as an agent does
                got.pop(k - 1, None)
        t1 = time.monotonic()
        time.sleep(0.2)  # the last round stays available to slower neighbours
        token.undeclare()
        del subs
        return {"id": me, "sent": cfg["rounds"], "received": 0, "lat_us": [],
                "span_s": t1 - t0, "cpu_s": time.process_time() - cpu0}
    finally:
        session.close()


def _worker_main(arg: str) -> None:
    cfg = json.loads(arg)
    out = _raw_lockstep_worker(cfg) if cfg["role"] == "lockstep-raw" else asyncio.run(_worker(cfg))
    sys.stdout.write(json.dumps(out) + "\n")
    sys.stdout.flush()


# --- orchestration (parent) ---------------------------------------------------------------------
def _run_workers(workers: list[dict[str, Any]], timeout_s: float) -> list[dict[str, Any]]:
    """Start the workers against a fresh embedded router, give the start signal, collect."""
    run = f"b{os.getpid()}x{time.monotonic_ns() % 10**9}"
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(_ROOT), env.get("PYTHONPATH")]))
    router = open_router()
    procs: list[subprocess.Popen[str]] = []
    try:
        for w in workers:
            cfg = {**w, "run": run, "endpoint": router.endpoint, "timeout_s": timeout_s}
            procs.append(
                subprocess.Popen(
                    [sys.executable, "-m", "dat_mesh.cli.netbench", "--worker", json.dumps(cfg)],
                    stdout=subprocess.PIPE,
                    stderr=subprocess.PIPE,
                    text=True,
                    env=env,
                )
            )
        deadline = time.monotonic() + timeout_s
        ready: set[str] = set()
        live = router.session.liveliness()
        while len(ready) < len(workers):
            if time.monotonic() > deadline:
                raise RuntimeFailure(f"benchmark workers not ready: {len(ready)}/{len(workers)}")
            for pr in procs:
                if pr.poll() is not None:
                    err = pr.stderr.read() if pr.stderr is not None else ""
                    raise RuntimeFailure(f"benchmark worker died: {err[-2000:]}")
            ready = {
                str(r.ok.key_expr) for r in live.get(f"bench/{run}/ready/*", timeout=1.0) if r.ok is not None
            }
            time.sleep(0.05)
        router.session.put(f"bench/{run}/go", str(time.monotonic() + _GO_DELAY_S).encode())
        cpu0 = time.process_time()
        results = []
        for pr in procs:
            left = max(1.0, deadline - time.monotonic())
            out, err = pr.communicate(timeout=left)
            if pr.returncode != 0:
                raise RuntimeFailure(f"benchmark worker failed ({pr.returncode}): {err[-2000:]}")
            results.append(json.loads(out.strip().splitlines()[-1]))
        # CPU of this process (the router's zenoh threads + polling), for the mode comparison
        results[0]["router_cpu_s"] = time.process_time() - cpu0
        return results
    finally:
        for pr in procs:
            if pr.poll() is None:
                pr.kill()
                pr.wait(5)
        router.close()


def _stats(lat_us: list[float], warm: int = 0) -> dict[str, float]:
    a = np.asarray(lat_us[warm:], float) / 1000.0
    if a.size == 0:
        return {"samples": 0}
    p50, p90, p99 = np.percentile(a, [50, 90, 99])
    return {
        "samples": int(a.size),
        "p50_ms": round(float(p50), 3),
        "p90_ms": round(float(p90), 3),
        "p99_ms": round(float(p99), 3),
        "max_ms": round(float(a.max()), 3),
    }


def _cpu(res: list[dict[str, Any]]) -> dict[str, float]:
    return {
        "cpu_workers_s": round(sum(r["cpu_s"] for r in res), 3),
        "cpu_router_s": round(res[0].get("router_cpu_s", 0.0), 3),
    }


def measure_hop_latency(
    mode: str = "peer",
    *,
    rate_hz: float = 1000.0,
    duration_s: float = 3.0,
    warmup_s: float = 0.3,
    direct: bool = False,
    timeout_s: float = 60.0,
) -> dict[str, Any]:
    """One-way latency of one publisher -> one subscriber (separate processes) at ``rate_hz``.

    Returns ``{"case", "mode", "rate_hz", "sent", "received", "lost", "samples", "p50_ms",
    "p90_ms", "p99_ms", "max_ms", "method"}``; the first ``warmup_s`` of samples are dropped.
    """
    common = {"mode": mode, "rate_hz": rate_hz, "duration_s": duration_s, "direct": direct}
    pub, sub = _run_workers(
        [{"id": 1, "role": "pub", **common}, {"id": 2, "role": "sub", **common}], timeout_s
    )
    warm = int(warmup_s * rate_hz)
    return {
        "case": "hop 1->1",
        "mode": mode,
        "direct": direct,
        "rate_hz": rate_hz,
        "sent": pub["sent"],
        "received": sub["received"],
        "lost": pub["sent"] - sub["received"],
        **_stats(sub["lat_us"], warm),
        **_cpu([pub, sub]),
        "method": "one-way, shared CLOCK_MONOTONIC, to the handler on the asyncio loop",
    }


def measure_lockstep_floor(
    edges: list[tuple[int, int]],
    mode: str = "peer",
    *,
    rounds: int = 3000,
    direct: bool = False,
    raw: bool = False,
    timeout_s: float = 120.0,
) -> dict[str, Any]:
    """The bare lock-step exchange on a graph (1-based edges), one process per node: publish
    round k, wait for every neighbour's round k, go on. The same transport and codec as an
    agent but no law, checks, telemetry, injector or recording: the rounds/s this machine's
    processes and zenoh allow before any of the runtime's own work. ``raw``: zenoh-python
    alone, threads and a condition instead of asyncio, 8-byte payloads."""
    n = max(max(e) for e in edges)
    nb: dict[int, list[int]] = {i: [] for i in range(1, n + 1)}
    for a, b in edges:
        nb[a].append(b)
        nb[b].append(a)
    role = "lockstep-raw" if raw else "lockstep"
    res = _run_workers([{"id": i, "role": role, "mode": mode, "direct": direct,
                         "rounds": rounds, "nbrs": sorted(nb[i])} for i in range(1, n + 1)],
                       timeout_s)
    wall = max(r["span_s"] for r in res)
    cpu = _cpu(res)
    return {
        "case": f"bare lock-step, {n} processes" + (", zenoh-python alone" if raw else ""),
        "mode": mode,
        "direct": direct,
        "rounds": rounds,
        "wall_s": round(wall, 3),
        "rounds_per_s": round(rounds / wall, 1) if wall > 0 else None,
        "cpu_ms_per_round": round(1e3 * (cpu["cpu_workers_s"] + cpu["cpu_router_s"]) / rounds,
                                  3),
        **cpu,
    }


def measure_mesh_latency(
    n_agents: int = 6,
    mode: str = "peer",
    *,
    rate_hz: float = 200.0,
    duration_s: float = 3.0,
    warmup_s: float = 0.3,
    direct: bool = False,
    timeout_s: float = 90.0,
) -> dict[str, Any]:
    """``n_agents`` processes, each publishing at ``rate_hz`` and receiving all the others
    (all-to-all, the worst case of a topology): one-way latency over every delivery."""
    common = {"mode": mode, "rate_hz": rate_hz, "duration_s": duration_s, "direct": direct}
    res = _run_workers([{"id": i, "role": "mesh", **common} for i in range(1, n_agents + 1)], timeout_s)
    warm = int(warmup_s * rate_hz * (n_agents - 1))
    lat = [v for r in res for v in r["lat_us"][warm:]]
    sent = sum(r["sent"] for r in res)
    received = sum(r["received"] for r in res)
    return {
        "case": f"mesh {n_agents}x{n_agents - 1}",
        "mode": mode,
        "direct": direct,
        "rate_hz": rate_hz,
        "sent": sent,
        "received": received,
        "lost": sent * (n_agents - 1) - received,
        **_stats(lat),
        **_cpu(res),
        "method": "one-way, shared CLOCK_MONOTONIC, to the handler on the asyncio loop",
    }


def measure_throughput(
    mode: str = "peer",
    *,
    count: int = 20_000,
    block: bool = False,
    direct: bool = False,
    timeout_s: float = 60.0,
) -> dict[str, Any]:
    """One process publishes ``count`` estimates flat out; the other counts what reaches its
    event loop. ``msgs_per_s`` = received / (last - first arrival)."""
    common = {"mode": mode, "count": count, "direct": direct, "block": block}
    pub, sub = _run_workers(
        [{"id": 1, "role": "flood", **common}, {"id": 2, "role": "sink", **common}], timeout_s
    )
    span = sub["span_s"]
    return {
        "case": "flood 1->1 BLOCK" if block else "flood 1->1 DROP",
        "mode": mode,
        "direct": direct,
        "block": block,
        "sent": pub["sent"],
        "received": sub["received"],
        "lost": pub["sent"] - sub["received"],
        "msgs_per_s": round(sub["received"] / span) if span > 0 else 0,
        **_cpu([pub, sub]),
    }


def run_suite(
    modes: tuple[str, ...] = ("peer", "client"),
    *,
    rate_hz: float = 1000.0,
    mesh_rate_hz: float = 200.0,
    n_agents: int = 6,
    duration_s: float = 3.0,
    count: int = 20_000,
    direct: bool = False,
) -> list[dict[str, Any]]:
    """Every measurement for every mode, as a list of result dicts."""
    out: list[dict[str, Any]] = []
    for mode in modes:
        out.append(measure_hop_latency(mode, rate_hz=rate_hz, duration_s=duration_s, direct=direct))
        out.append(
            measure_mesh_latency(n_agents, mode, rate_hz=mesh_rate_hz, duration_s=duration_s, direct=direct)
        )
        out.append(measure_throughput(mode, count=count, direct=direct))
        out.append(measure_throughput(mode, count=count, block=True, direct=direct))
    return out


def format_table(rows: list[dict[str, Any]]) -> str:
    cols = [
        "case",
        "mode",
        "rate_hz",
        "sent",
        "received",
        "lost",
        "p50_ms",
        "p90_ms",
        "p99_ms",
        "max_ms",
        "msgs_per_s",
        "cpu_workers_s",
        "cpu_router_s",
    ]
    cells = [[str(r.get(c, "")) for c in cols] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(cols)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(cols, widths, strict=True))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(v.ljust(w) for v, w in zip(row, widths, strict=True)) for row in cells]
    return "\n".join(lines)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ns = ap.parse_args()
    if ns.worker:
        _worker_main(ns.worker)
    else:
        print(format_table(run_suite()))
