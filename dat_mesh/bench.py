"""Benchmarks that print their figures (``dat-mesh bench``); no timing asserts anywhere.

``simulator``: reference-simulator throughput in agent-steps per second on sparse random
graphs of mean degree about 4, one thread, and the wall time of the 30 s Fig. 4 run.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

from dat_mesh.graph import random_sparse_graph
from dat_mesh.scenario import Scenario, load_scenario, parse_scenario
from dat_mesh.simulator import simulate

ROOT = Path(__file__).resolve().parents[1]


def large_scenario(n: int, steps: int, law: str = "ad-dat", seed: int = 7) -> Scenario:
    topo = random_sparse_graph(n, 4.0, seed)
    law_tab: dict = {"kind": law, "alpha": 8.5, "gamma": 0.75}
    if law == "ad-dat":
        law_tab["observer"] = {"A": [[0.0, 2.0], [-2.0, 0.0]], "C": [[5.0, 0.0]], "K": [18.5, 18.5]}
    if law == "aa-dat":
        law_tab["eso"] = {"beta1": 1.5, "beta2": 2.5}
    data = {
        "name": f"bench_n{n}",
        "run": {"dt": 0.001, "duration": steps * 0.001, "seed": seed},
        "network": {"agents": n, "edges": topo.edges_one_based()},
        "law": law_tab,
        "signals": {"dim": 1, "preset": "random"},
        "injections": [{"kind": "harmonic", "A": [[0.0, 2.0], [-2.0, 0.0]], "C": [[5.0, 0.0]],
                        "xi0": [0.42073549240394825, 0.2701511529340699]}],
    }
    return parse_scenario(data, source="bench")


def bench_simulator(sizes: tuple[int, ...] = (6, 1000, 100_000), law: str = "ad-dat",
                    budget_s: float = 3.0) -> list[dict]:
    """Agent-steps per second per N (no recording), the step count adapted to a time budget."""
    rows = []
    for n in sizes:
        probe_steps = 20 if n >= 10_000 else 200
        sc = large_scenario(n, probe_steps, law)
        tm: dict = {}
        simulate(sc, record=False, timings=tm)
        steps = max(probe_steps, int(budget_s / max(tm["loop_s"] / probe_steps, 1e-9)))
        sc = large_scenario(n, steps, law)
        simulate(sc, record=False, timings=tm)
        wall = tm["loop_s"]
        rows.append({"n": n, "law": law, "steps": steps, "setup_s": tm["setup_s"], "loop_s": wall,
                     "agent_steps_per_s": n * steps / wall, "steps_per_s": steps / wall})
    return rows


def bench_fig4() -> dict:
    sc = load_scenario(ROOT / "scenarios" / "fig4_ad_dat.toml")
    t0 = time.perf_counter()
    simulate(sc)
    wall = time.perf_counter() - t0
    return {"scenario": sc.name, "rounds": sc.n_rounds, "wall_s": wall, "recorded": True}


def threads_note() -> str:
    return ", ".join(f"{k}={os.environ.get(k, '-')}" for k in
                     ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "OPENBLAS_CORETYPE"))
