"""Running a scenario in-process and writing its run directory (``dat-mesh simulate``)."""

from __future__ import annotations

import time
from pathlib import Path

from dat_mesh.errors import ScenarioError
from dat_mesh.results import output
from dat_mesh.sim.simulator import Record, simulate
from dat_mesh.spec import metrics
from dat_mesh.spec.scenario import Scenario


def summarize(sc: Scenario, rec: Record, *, mode: str, wall: float, **extra: object) -> dict:
    verdict = metrics.judge(sc, rec.t, rec.error(), rec.live, rec.components)
    rounds = sc.n_rounds
    return {
        "scenario": sc.name,
        "description": sc.description,
        "mode": mode,
        "clock": sc.run.clock,
        "law": sc.law.kind,
        "switch": sc.law.switch,
        "width": sc.law.width,
        "dt": sc.run.dt,
        "duration": sc.run.duration,
        "seed": sc.run.seed,
        "agents": sc.network.agents,
        "rounds": rounds,
        "wall_seconds": wall,
        "rounds_per_second": rounds / wall if wall > 0 else None,
        **verdict,
        **extra,
    }


MAX_RECORDED_ROWS = 20_000_000  # recorded rounds x agents: about 1 GB of arrays at p = 1


def check_recording_size(sc: Scenario) -> None:
    """A ScenarioError, before any work, when the recorded trajectory cannot fit in memory."""
    every = sc.run.record_every
    rows = -(-sc.n_rounds // every) * sc.network.agents
    if rows > MAX_RECORDED_ROWS:
        raise ScenarioError("run.record_every", every, "a recording of at most "
                            f"{MAX_RECORDED_ROWS:.2g} agent-rounds (raise run.record_every or "
                            "run.dt, or shorten run.duration)",
                            problem=f"{sc.n_rounds:.3g} rounds x {sc.network.agents} agents "
                                    f"would record {rows:.3g}")


def simulate_to_dir(sc: Scenario, out: Path | None, progress=None) -> tuple[dict, Record]:
    check_recording_size(sc)
    t0 = time.perf_counter()
    rec = simulate(sc, progress=progress)
    wall = time.perf_counter() - t0
    summary = summarize(sc, rec, mode="simulate", wall=wall)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        output.write_summary(out / "summary.json", summary)
        output.write_trajectory(out / "trajectory.csv", rec, sc.offsets())
    return summary, rec
