"""Benchmarks that print their figures (``dat-mesh bench``); no timing asserts anywhere.

``simulator``: reference-simulator throughput in agent-steps per second on sparse random
graphs of mean degree about 4, one thread, and the wall time of the 30 s Fig. 4 run.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, cast

import numpy as np

from dat_mesh.errors import DatMeshError
from dat_mesh.model.graph import random_sparse_graph
from dat_mesh.sim.simulator import Record, simulate
from dat_mesh.spec.scenario import Scenario, load_scenario, parse_scenario, with_overrides

if TYPE_CHECKING:
    from dat_mesh.net.zconf import AgentMode
    from dat_mesh.procs.supervisor import RunOptions
    from dat_mesh.protocol import wire

ROOT = Path(__file__).resolve().parents[2]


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
                    budget_s: float = 3.0, repeats: int = 3) -> list[dict]:
    """Agent-steps per second per N (no recording), the step count adapted to a time budget
    split over ``repeats`` timed runs: the best of them (what the code can do; a shared
    machine only ever slows a run down) and their median (what a busy moment gives)."""
    import statistics

    simulate(large_scenario(6, 10, law), record=False)  # the kernels' compile or cache load
    rows = []
    for n in sizes:
        probe_steps = 20 if n >= 10_000 else 200
        sc = large_scenario(n, probe_steps, law)
        tm: dict = {}
        simulate(sc, record=False, timings=tm)
        per_run = budget_s / max(1, repeats)
        steps = max(probe_steps, int(per_run / max(tm["loop_s"] / probe_steps, 1e-9)))
        sc = large_scenario(n, steps, law)
        walls = []
        for _ in range(max(1, repeats)):
            simulate(sc, record=False, timings=tm)
            walls.append(tm["loop_s"])
        best, med = min(walls), statistics.median(walls)
        rows.append({"n": n, "law": law, "steps": steps, "repeats": len(walls),
                     "setup_s": tm["setup_s"], "loop_s_best": best,
                     "agent_steps_per_s": n * steps / best,
                     "agent_steps_per_s_median": n * steps / med, "steps_per_s": steps / best})
    return rows


def bench_fig4() -> dict:
    sc = load_scenario(ROOT / "scenarios" / "fig4_ad_dat.toml")
    t0 = time.perf_counter()
    simulate(sc)
    wall = time.perf_counter() - t0
    return {"scenario": sc.name, "rounds": sc.n_rounds, "wall_s": wall, "recorded": True}


def asyncio_sleep_lateness(h: float, seconds: float) -> dict:
    """A bare asyncio loop on the same drift-free schedule as a real-time agent: the floor of
    tick lateness that the machine and asyncio give before any zenoh or numpy work."""
    import asyncio

    import numpy as np

    async def loop() -> list[float]:
        t0 = time.time() + 0.05
        late = []
        k = 0
        n = int(seconds / h)
        while k < n:
            delay = t0 + k * h - time.time()
            if delay > 0:
                await asyncio.sleep(delay)
            late.append(time.time() - (t0 + k * h))
            k += 1
        return late

    a = np.asarray(asyncio.run(loop()))
    return {"h": h, "ticks": int(a.size), "p50_ms": float(np.percentile(a, 50) * 1e3),
            "p99_ms": float(np.percentile(a, 99) * 1e3), "max_ms": float(a.max() * 1e3)}


def run_measured(opts: RunOptions) -> tuple[dict, dict[str, float]]:
    """:func:`~dat_mesh.procs.supervisor.run_networked` (no network namespaces), with the
    CPU seconds of every process over the rounds: the children's as the supervisor measured
    them (``cpu_running_s``, from the start command to the end of the rounds) and the
    supervisor's own (this process, all its threads) over the same span, sampled every 10 ms
    beside it and interpolated at the span's ends."""
    import asyncio
    import threading

    from dat_mesh.procs.supervisor import Supervisor

    sc = load_scenario(opts.scenario_path)
    if opts.overrides:
        sc = with_overrides(sc, **opts.overrides)
    sup = Supervisor(sc, opts, opts.scenario_path.read_text())
    samples: list[tuple[float, float]] = []
    stop = threading.Event()

    def sample() -> None:
        while not stop.wait(0.01):
            samples.append((time.monotonic(), time.process_time()))

    th = threading.Thread(target=sample, name="bench-cpu", daemon=True)
    th.start()
    try:
        s = asyncio.run(sup.run())
    finally:
        stop.set()
        th.join()
    cpu = dict(s.get("cpu_running_s", {}))
    if sup.t_start is not None and sup.t_end is not None and len(samples) > 1:
        import numpy as np

        ts, cs = np.asarray(samples).T
        c0, c1 = np.interp([sup.t_start, sup.t_end], ts, cs)
        cpu["supervisor"] = round(float(c1 - c0), 3)
    return s, cpu


def cpu_per_round(cpu: dict[str, float], rounds: int) -> dict[str, float | None]:
    """CPU [ms] per round by process kind from :func:`run_measured`'s seconds: one agent
    (the mean over the agents), all agents, the injector, the supervisor and the whole run."""
    if rounds <= 0:
        return {}
    agents = [v for k, v in cpu.items() if k.startswith("agent")]
    per = {"agent": sum(agents) / len(agents) if agents else None,
           "agents": sum(agents) if agents else None,
           "injector": cpu.get("injector"), "supervisor": cpu.get("supervisor")}
    out: dict[str, float | None] = {k: None if v is None else 1e3 * v / rounds
                                    for k, v in per.items()}
    out["all"] = 1e3 * sum(cpu.values()) / rounds
    return out


def bench_lockstep(out: Path, *, seconds: float = 4.0, modes: tuple[AgentMode, ...] = ("peer", "client"),
                   rounds_bare: int = 3000, progress: bool = False) -> list[dict]:
    """Lock-step Fig. 4 (six agents, one process each, the injector and the recording), per
    zenoh mode, beside the bare lock-step exchange on the same graph in the same session.

    Per mode, in this order: the bare exchange on zenoh-python alone (threads, 8-byte
    payloads), the full run secure (the default: mutual TLS, ACL, sealed messages), the same
    ``--insecure``, the bare exchange again, then the bare exchange through the agents'
    asyncio hand-off and codec. ``full_over_bare_zenoh`` compares the secure run with the mean
    of the two bare zenoh runs around it (the machine's load drifts). CPU per round [ms] by
    process kind (:func:`cpu_per_round`): the runs' processes over their rounds, and the bare
    exchange's (per process, and the router: this process)."""
    from dat_mesh.cli.netbench import measure_hop_latency, measure_lockstep_floor
    from dat_mesh.procs.supervisor import RunOptions

    path = ROOT / "scenarios" / "fig4_ad_dat.toml"
    edges = [(i, j) for i, j in load_scenario(path).topology().edges_one_based()]
    n = max(max(e) for e in edges)
    rows = []
    for mode in modes:
        load0 = os.getloadavg()[0]
        hop = measure_hop_latency(mode, rate_hz=1000.0, duration_s=2.0)
        raw0 = measure_lockstep_floor(edges, mode, rounds=rounds_bare, raw=True)
        full: dict[str, dict] = {}
        for label in ("secure", "insecure"):
            t0 = time.perf_counter()
            s, cpu = run_measured(RunOptions(
                scenario_path=path, out=out / f"lockstep-{mode}-{label}", mode=mode,
                progress=progress, insecure=label == "insecure",
                overrides={"run.duration": seconds}))
            full[label] = {"summary": s, "cpu": cpu_per_round(cpu, s["rounds"] or 0),
                           "total_s": time.perf_counter() - t0}
        raw1 = measure_lockstep_floor(edges, mode, rounds=rounds_bare, raw=True)
        bare = measure_lockstep_floor(edges, mode, rounds=rounds_bare)
        s = full["secure"]["summary"]
        rps = s["rounds_per_second"] or 0.0
        rps_ins = full["insecure"]["summary"]["rounds_per_second"] or 0.0
        raws = [r["rounds_per_s"] or 0.0 for r in (raw0, raw1)]
        raw_rps = sum(raws) / 2
        bare_rps = bare["rounds_per_s"] or 0.0
        hop_s = hop.get("p50_ms", float("nan")) / 1e3
        rss = [v for k, v in s["rss_mb"].items() if k.startswith("agent")]
        sec, ins = full["secure"]["cpu"], full["insecure"]["cpu"]

        def per_process(r: dict) -> float:
            return round(1e3 * r["cpu_workers_s"] / n / r["rounds"], 4)

        rows.append({
            "mode": mode, "rounds": s["rounds"], "wall_s": s["wall_seconds"],
            "total_s": full["secure"]["total_s"], "judged_s": s.get("judged_seconds"),
            "rounds_per_s": rps, "insecure_rounds_per_s": rps_ins,
            "bare_zenoh_rounds_per_s": raw_rps, "bare_zenoh_runs": raws,
            "bare_asyncio_rounds_per_s": bare_rps,
            "full_over_bare_zenoh": rps / raw_rps if raw_rps else None,
            "insecure_over_bare_zenoh": rps_ins / raw_rps if raw_rps else None,
            "full_over_bare_asyncio": rps / bare_rps if bare_rps else None,
            # CPU [ms] per round: one process of each kind, then the whole system
            "cpu_ms_agent": sec.get("agent"), "cpu_ms_injector": sec.get("injector"),
            "cpu_ms_supervisor": sec.get("supervisor"), "cpu_ms_all": sec.get("all"),
            "insecure_cpu_ms_agent": ins.get("agent"),
            "insecure_cpu_ms_supervisor": ins.get("supervisor"),
            "insecure_cpu_ms_all": ins.get("all"),
            "bare_zenoh_cpu_ms_process": per_process(raw1),
            "bare_zenoh_cpu_ms_router": round(1e3 * raw1["cpu_router_s"] / raw1["rounds"], 4),
            "bare_zenoh_cpu_ms_all": raw1["cpu_ms_per_round"],
            "bare_asyncio_cpu_ms_process": per_process(bare),
            "bare_asyncio_cpu_ms_all": bare["cpu_ms_per_round"],
            "hop_p50_ms": hop.get("p50_ms"), "hop_p99_ms": hop.get("p99_ms"),
            "efficiency": rps * hop_s,
            "max_abs_diff_x": s["simulator"]["max_abs_diff_x"],
            "insecure_max_abs_diff_x": full["insecure"]["summary"]["simulator"]["max_abs_diff_x"],
            "agent_rss_mb_max": max(rss) if rss else None,
            "resent": sum(m.get("resent", 0) for m in s["messages"].values()),
            "loadavg_1min_before": load0, "loadavg_1min_after": os.getloadavg()[0]})
    return rows


def bare_loop_until(h: float, stop: str, out: str, max_seconds: float = 600.0) -> None:
    """The bare asyncio loop of :func:`asyncio_sleep_lateness`, run until the file ``stop``
    exists (or ``max_seconds``); writes each tick's due wall time and lateness [s] to ``out``
    (JSON), so that the caller can keep the ticks of a window of its choice."""
    import asyncio
    import json

    async def loop() -> tuple[list[float], list[float]]:
        t0 = time.time() + 0.05
        due_at, late = [], []
        k = 0
        while True:
            due = t0 + k * h
            delay = due - time.time()
            if delay > 0:
                await asyncio.sleep(delay)
            now = time.time()
            due_at.append(due)
            late.append(now - due)
            k += 1
            if k % 50 == 0 and (os.path.exists(stop) or now - t0 > max_seconds):
                return due_at, late

    due_at, late = asyncio.run(loop())
    Path(out).write_text(json.dumps({"due": due_at, "late": late}))


def _bare_loop_cmd(h: float, stop: Path, out: Path) -> list[str]:
    """A child process running :func:`bare_loop_until`."""
    import sys

    code = ("from dat_mesh.cli.bench import bare_loop_until as f; "
            f"f({h!r}, {str(stop)!r}, {str(out)!r})")
    return [sys.executable, "-c", code]


def _bare_window(path: Path, t0: float, t1: float) -> dict:
    """p50 / p99 / max tick lateness [ms] of the bare loop's ticks due in [t0, t1]."""
    import json

    import numpy as np

    d = json.loads(path.read_text())
    due, late = np.asarray(d["due"]), np.asarray(d["late"])
    a = late[(due >= t0) & (due <= t1)]
    if not a.size:
        return {}
    return {"ticks": int(a.size), "p50_ms": float(np.percentile(a, 50) * 1e3),
            "p99_ms": float(np.percentile(a, 99) * 1e3), "max_ms": float(a.max() * 1e3)}


@dataclass(frozen=True)
class RtRow:
    """One row of ``bench realtime``: a real-time scenario at period ``h``, compensation on
    or off (``run.compensate``), with further scenario overrides."""

    label: str
    scenario: str
    h: float
    compensate: bool = True
    overrides: tuple[tuple[str, object], ...] = ()


#: The rows of ``bench realtime`` (issue goals: h = 5 ms for rt_dat_six and fig6_crash_rt,
#: compensation on and off; the paper's h = 1 ms with six agents and the injector: Fig. 4
#: in real time, its last 3 of 8 s as the tail, one process per agent and on agent hosts,
#: which evaluate the block's disturbance themselves, as the injector would).
RT_ROWS = (
    RtRow("rt_dat_six 5 ms", "rt_dat_six", 0.005, True),
    RtRow("rt_dat_six 5 ms", "rt_dat_six", 0.005, False),
    RtRow("fig6_crash_rt 5 ms", "fig6_crash_rt", 0.005, True),
    RtRow("fig6_crash_rt 5 ms", "fig6_crash_rt", 0.005, False),
    RtRow("fig4 real-time 1 ms", "fig4_ad_dat", 0.001, True,
          (("run.clock", "real-time"), ("run.duration", 8.0), ("run.age_limit", 0.05),
           ("expect.tail", [5.0, 8.0]))),
    *(RtRow(f"fig4 real-time 1 ms, {n} hosts", "fig4_ad_dat", 0.001, comp,
            (("run.clock", "real-time"), ("run.duration", 8.0), ("run.hosts", n),
             ("expect.tail", [5.0, 8.0]))) for n in (2, 3) for comp in (True, False)),
)


def rt_overrides(row: RtRow, seconds: float | None) -> dict[str, object]:
    """The scenario overrides of one row; ``seconds`` shortens the run (the tail is then its
    last 3 s)."""
    ov: dict[str, object] = {**dict(row.overrides), "run.dt": row.h,
                             "run.compensate": row.compensate}
    if seconds is not None:
        seconds = max(seconds, 4.0)
        ov["run.duration"] = seconds
        ov["expect.tail"] = [seconds - 3.0, seconds]
    return ov


def run_arrays(run_dir: Path, n: int, p: int) -> dict[str, np.ndarray]:
    """A run directory's trajectory.csv as arrays: t (R,), live and err (R, N), z (R, N, p)
    (the file holds every round of every agent, round by round; NaN where nothing came)."""
    from dat_mesh.results.output import read_trajectory

    tr = read_trajectory(run_dir / "trajectory.csv")
    R = tr["round"].size // n
    z = np.stack([tr[f"z_{q}"].reshape(R, n) for q in range(p)], axis=-1)
    return {"t": tr["t"].reshape(R, n)[:, 0], "live": tr["live"].reshape(R, n) > 0,
            "err": tr["err"].reshape(R, n), "z": z}


def tracking_figures(sc: Scenario, run: dict[str, np.ndarray], sim: Record) -> dict:
    """Tail error figures of a run (:func:`run_arrays`) beside the simulator's ``sim``.

    ``tail_p99_error``: the 99th percentile over the tail's rounds of the round's largest
    error (the max is one round: a single stall sets it; the p99 moves only with a steady
    error). The drift of sum(z): |sum_i z_i - the simulator's sum_i z_i| (inf-norm over
    dimensions) over the rounds where the run's live agents are the simulator's and all of
    them reported; the coupling's antisymmetry (sum_i u_i = 0) is what keeps the average of
    the x on the average of the references, so a drift of delta moves every x by delta / N.
    ``zsum_drift``: its median over the tail (a lasting drift: a pairing broken for good);
    ``zsum_drift_max``: its largest over the run (a transient too: an edge's term applied
    at one end a tick before the other); ``zsum_drift_tail``: its largest over the tail."""
    from dat_mesh.spec.metrics import tail_window

    a, b = tail_window(sc)
    t = run["t"]
    K = min(t.size, sim.t.size)
    tail = (t[:K] >= a) & (t[:K] <= b)

    def p99(err: np.ndarray) -> float | None:
        e = np.where(np.isnan(err), -np.inf, err).max(axis=1)[tail]
        e = e[np.isfinite(e)]
        return float(np.percentile(e, 99)) if e.size else None

    live, slive = run["live"][:K], sim.live[:K]
    z = np.where(live[..., None], run["z"][:K], 0.0)
    zs = np.where(slive[..., None], sim.z[:K], 0.0)
    same = (live == slive).all(axis=1) & np.isfinite(z).all(axis=(1, 2))
    drift = np.abs(z.sum(axis=1) - zs.sum(axis=1)).max(axis=1)
    both = same & tail
    return {"tail_p99_error": p99(run["err"][:K]), "sim_tail_p99_error": p99(sim.error()[:K]),
            "zsum_drift": float(np.median(drift[both])) if both.any() else None,
            "zsum_drift_max": float(drift[same].max()) if same.any() else None,
            "zsum_drift_tail": float(drift[both].max()) if both.any() else None,
            "zsum_rounds_compared": int(same.sum())}


def _lateness_figures(s: dict) -> dict:
    """Tick lateness and catch-up over the agents' statuses (the lateness of every agent
    process's last status)."""
    lat = [v for v in s.get("lateness", {}).values() if v]
    if not lat:
        return {}
    ticks = sum(v["ticks"] for v in lat)
    catch = sum(v["catchup_steps"] for v in lat)
    return {"lateness_p50_ms": 1e3 * float(np.median([v["p50"] for v in lat])),
            "lateness_p99_ms": 1e3 * float(np.median([v["p99"] for v in lat])),
            "lateness_p99_ms_worst": 1e3 * float(np.max([v["p99"] for v in lat])),
            "lateness_max_ms": 1e3 * float(np.max([v["max"] for v in lat])),
            "catchup_share": catch / ticks if ticks else None,
            "steps_per_agent": ticks / len(lat)}


def _networked(opts: RunOptions) -> dict:
    """A benchmark's networked run. Ctrl-C (or SIGTERM) ends the benchmark, not only the run
    it interrupts (which is judged as interrupted, as any run is)."""
    from dat_mesh.procs.supervisor import run_networked

    s = run_networked(opts)
    if s.get("interrupted"):
        raise KeyboardInterrupt
    return s


def _ratio(a: float | None, b: float | None) -> float | None:
    return a / b if a is not None and b else None


def bench_realtime(out: Path, *, runs: int = 5, seconds: float | None = None,
                   rows: tuple[RtRow, ...] = RT_ROWS, progress: bool = False) -> list[dict]:
    """Real-time runs, ``runs`` per row (:data:`RT_ROWS`), the rows taken in turn in each
    round of runs (so that the machine's drifting load falls on every row alike): per row the
    median and the worst tail error and their ratios to the simulator's at the same h, the
    p99 error beside the max (:func:`tracking_figures`), the drift of sum(z_i) from the
    simulator's, the share of catch-up steps and the agents' tick lateness, next to a bare
    asyncio loop on the same schedule in a process of its own over the same run (the
    machine's floor). ``seconds`` (None: each scenario's own duration) shortens every run.
    Every run's figures are appended to ``out/realtime-runs.jsonl`` as it ends."""
    import json
    import statistics
    import subprocess

    from dat_mesh.procs.supervisor import RunOptions

    if runs < 1:
        raise DatMeshError(f"bench realtime: --runs {runs}: expected 1 or more")
    out.mkdir(parents=True, exist_ok=True)
    sims: dict[int, tuple[Scenario, Record]] = {}
    for r, row in enumerate(rows):
        sc = with_overrides(load_scenario(ROOT / "scenarios" / f"{row.scenario}.toml"),
                            **rt_overrides(row, seconds))
        sims[r] = (sc, simulate(sc))
    per_row: dict[int, list[dict]] = {r: [] for r in range(len(rows))}
    for i in range(runs):
        for r, row in enumerate(rows):
            sc, sim = sims[r]
            hosts = dict(row.overrides).get("run.hosts")
            name = (f"rt-{row.scenario}-{row.h:g}-{'comp' if row.compensate else 'nocomp'}"
                    f"{f'-{hosts}hosts' if hosts else ''}-{i}")
            d = out / name
            stop, data = out / f"bare-{name}.stop", out / f"bare-{name}.json"
            stop.unlink(missing_ok=True)
            load0 = os.getloadavg()[0]
            bare_p = subprocess.Popen(_bare_loop_cmd(row.h, stop, data))
            try:
                s = _networked(RunOptions(
                    scenario_path=ROOT / "scenarios" / f"{row.scenario}.toml", out=d,
                    progress=progress, overrides=rt_overrides(row, seconds)))
            finally:
                stop.touch()
                bare_p.wait(timeout=60.0)
            # the bare loop's ticks due while the agents ticked: the run's last `duration`
            # seconds before its recording was last written (the final telemetry)
            end = (d / "recording.mcap").stat().st_mtime
            span = sc.run.duration
            bare = _bare_window(data, end - span, end - 0.2) if bare_p.returncode == 0 else {}
            fig = {"run": i, "dir": name, "verdict": s.get("verdict"),
                   "tail_max_error": s["tail_max_error"],
                   "sim_tail_max_error": s["simulator"]["tail_max_error"],
                   **tracking_figures(sc, run_arrays(d, sc.network.agents, sc.signals.dim), sim),
                   **_lateness_figures(s),
                   "phase_errors": [ph["tail_max_error"] for ph in s.get("phases", [])],
                   "bare_asyncio_p99_ms": bare.get("p99_ms"),
                   "loadavg_1min_before": load0, "loadavg_1min_after": os.getloadavg()[0]}
            per_row[r].append(fig)
            with (out / "realtime-runs.jsonl").open("a") as f:
                f.write(json.dumps({"row": row.label, "compensate": row.compensate, **fig}) + "\n")
            if progress:
                print(row.label, row.compensate, {k: fig[k] for k in (
                    "tail_max_error", "tail_p99_error", "zsum_drift", "catchup_share")},
                      flush=True)

    def med(xs: list) -> float | None:
        v = [x for x in xs if x is not None]
        return float(statistics.median(v)) if v else None

    def worst(xs: list) -> float | None:
        v = [x for x in xs if x is not None]
        return float(max(v)) if v else None

    table = []
    for r, row in enumerate(rows):
        figs, (sc, _) = per_row[r], sims[r]
        sim_tail = figs[0]["sim_tail_max_error"] if figs else None
        sim_p99 = figs[0]["sim_tail_p99_error"] if figs else None

        def col(key: str, figs: list[dict] = figs) -> list:
            return [f.get(key) for f in figs]

        tails = col("tail_max_error")
        table.append({
            "row": row.label, "h": row.h, "compensate": row.compensate, "runs": len(figs),
            "duration_s": sc.run.duration,
            "tail_error_median": med(tails), "tail_error_worst": worst(tails),
            "sim_tail_error": sim_tail,
            "median_over_sim": _ratio(med(tails), sim_tail),
            "worst_over_sim": _ratio(worst(tails), sim_tail),
            "p99_error_median": med(col("tail_p99_error")),
            "p99_error_worst": worst(col("tail_p99_error")), "sim_p99_error": sim_p99,
            "p99_median_over_sim": _ratio(med(col("tail_p99_error")), sim_p99),
            "zsum_drift_median": med(col("zsum_drift")), "zsum_drift_worst": worst(col("zsum_drift")),
            "zsum_drift_max_worst": worst(col("zsum_drift_max")),
            "catchup_share_median": med(col("catchup_share")),
            "catchup_share_worst": worst(col("catchup_share")),
            "lateness_p50_ms": med(col("lateness_p50_ms")),
            "lateness_p99_ms": med(col("lateness_p99_ms")),
            "lateness_p99_ms_worst": worst(col("lateness_p99_ms_worst")),
            "bare_asyncio_p99_ms": med(col("bare_asyncio_p99_ms")),
            "verdicts_failed": sum(1 for f in figs if f["verdict"] != "pass"),
            "tail_errors": [round(x, 4) for x in tails if x is not None],
            "loadavg_1min": [round(f["loadavg_1min_before"], 2) for f in figs]})
    return table


def threads_note() -> str:
    return ", ".join(f"{k}={os.environ.get(k, '-')}" for k in
                     ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "OPENBLAS_CORETYPE"))


def bench_security(out: Path, *, seconds: float = 3.0, repeats: int = 3,
                   progress: bool = False) -> dict:
    """What security costs: lock-step Fig. 4 rounds/s secure (the default) against
    ``--insecure``, alternating in one session (the machine's load drifts), medians; and the
    per-message cost of sealing and opening (:func:`dat_mesh.protocol.auth.auth_microbench`)."""
    import statistics

    from dat_mesh.procs.supervisor import RunOptions
    from dat_mesh.protocol.auth import auth_microbench

    rps: dict[str, list[float]] = {"secure": [], "insecure": []}
    for i in range(repeats):
        for label in ("secure", "insecure"):
            s = _networked(RunOptions(scenario_path=ROOT / "scenarios" / "fig4_ad_dat.toml",
                                         out=out / f"security-{label}-{i}", progress=progress,
                                         insecure=label == "insecure",
                                         overrides={"run.duration": seconds}))
            rps[label].append(s["rounds_per_second"] or 0.0)
    sec, ins = statistics.median(rps["secure"]), statistics.median(rps["insecure"])
    return {"secure_rounds_per_s": sec, "insecure_rounds_per_s": ins,
            "secure_over_insecure": sec / ins if ins else None,
            "runs_secure": rps["secure"], "runs_insecure": rps["insecure"],
            **{f"auth_{k}": v for k, v in auth_microbench().items()},
            "hostile_decode": _hostile_summary()}


def _hostile_summary() -> dict:
    """The costliest hostile payload to decode, and the memory it took."""
    from dat_mesh.protocol.wire import hostile_decode_bench

    rows = hostile_decode_bench()
    big = [r for r in rows if r["bytes"] >= 1_000_000]
    return {"cases": len(rows), "worst": max(rows, key=lambda r: r["us"], default=None),
            "over_1mb_worst_us": max((r["us"] for r in big), default=None),
            "over_1mb_worst_peak_kib": max((r["peak_kib"] for r in big), default=None)}


def bench_soak(out: Path, *, minutes: float = 10.0, progress: bool = True) -> dict:
    """Six real-time agents (rt_dat_six) for ``minutes``: resident memory per process at the
    start and at the end, drops, and the drift of tick lateness (p99 of the first minute
    against the last). Printed, not a test."""
    from dat_mesh.procs.supervisor import RunOptions

    s = _networked(RunOptions(scenario_path=ROOT / "scenarios" / "rt_dat_six.toml",
                                 out=out / "soak", progress=progress,
                                 overrides={"run.duration": minutes * 60.0}))
    drops: dict[str, int] = {}
    for per in s["drops"].values():
        for reason, n in (per or {}).items():
            drops[reason] = drops.get(reason, 0) + n
    rss = s.get("rss_trace", {})
    return {"minutes": minutes, "verdict": s["verdict"], "tail_max_error": s["tail_max_error"],
            "rss_start_mb": {k: v[0] for k, v in rss.items() if v},
            "rss_end_mb": {k: v[-1] for k, v in rss.items() if v},
            "drops": drops, "lateness_drift": s.get("lateness_drift", {})}
def recorder_stream(sc: Scenario, text: str, rounds: int,
                    run_id: str = "bench") -> list[tuple[str, bytes, str]]:
    """The messages a supervisor records in ``rounds`` lock-step rounds of ``sc``, encoded by
    the wire module: the run metadata (scenario ``text``), one estimate per agent per round
    and a telemetry batch per agent every 200 rounds (as agents send them), with smooth
    made-up values."""
    import math

    from dat_mesh.protocol import wire
    from dat_mesh.protocol.keyexpr import RunKeys

    keys, n, p, h = RunKeys(run_id), sc.network.agents, sc.signals.dim, sc.run.dt
    kind = sc.law.kind
    meta = wire.Meta(seq=1, t=0.0, run=run_id, scenario=text, start=time.time(),
                     edges=[(i, j) for i, j in sc.topology().edges_one_based()],
                     live=list(range(1, n + 1)), info={"clock": sc.run.clock, "overrides": "{}"})
    out = [(keys.meta("run"), wire.encode(meta), "put")]
    out += [(keys.alive_agent(a), b"", "put") for a in range(1, n + 1)]
    rows: dict[int, list[dict]] = {a: [] for a in range(1, n + 1)}
    for k in range(rounds):
        for a in range(1, n + 1):
            x = [math.sin(k * h + a + j) for j in range(p)]
            out.append((keys.est(a), wire.encode_estimate(a, k, k * h, k + 1, x), "put"))
            row = {"k": k, "t": k * h, "z": x, "x": x, "phi": x, "u": x, "d": x,
                   "nbrs": [b for b in (a - 1, a + 1) if 1 <= b <= n]}
            if kind == "ad-dat":
                row["dhat"] = x
            elif kind == "aa-dat":
                row["deltahat"], row["xhat"] = x, x
            rows[a].append(row)
            if len(rows[a]) == 200 or k == rounds - 1:
                # rows stay plain dicts, as an agent sends them: encode() packs them as they are
                tel = wire.Telemetry.model_construct(
                    sender=a, seq=k, inc=0, rows=cast("list[wire.TelemetryRow]", rows[a]))
                out.append((keys.tel(a), wire.encode(tel), "put"))
                rows[a] = []
    return out


def bench_recorder(rounds: int = 2000, scenario: str = "fig4_ad_dat", repeats: int = 3) -> list[dict]:
    """Recorder throughput [received messages/s] on the message stream of a six-agent
    lock-step run (``rounds`` rounds: 6 estimates per round and a telemetry batch per agent
    per 200 rounds), best of ``repeats``, with and without the derived channels; also the
    file size per received message."""
    import tempfile

    from dat_mesh.results.recorder import Recorder

    path = ROOT / "scenarios" / f"{scenario}.toml"
    stream = recorder_stream(load_scenario(path), path.read_text(), rounds)
    rows = []
    with tempfile.TemporaryDirectory(prefix="dat-mesh-rec-") as d:
        for derived in (False, True):
            best, size = float("inf"), 0
            for i in range(repeats):
                out = Path(d) / f"r{i}.mcap"
                t0 = time.perf_counter()
                rec = Recorder(out, derived=derived)
                for key, payload, kind in stream:
                    rec.record(key, payload, kind)
                rec.close()
                best = min(best, time.perf_counter() - t0)
                size = out.stat().st_size
            rows.append({"derived channels": derived, "rounds": rounds, "messages": len(stream),
                         "messages_per_s": round(len(stream) / best), "seconds": round(best, 4),
                         "file_bytes": size, "bytes_per_message": round(size / len(stream), 1)})
    return rows


#: ``bench scale``: rounds per run by N (long enough to time, short enough to finish on a
#: shared machine), for one agent per process and for agent hosts.
SCALE_ROUNDS_PROCESS = {6: 2000, 30: 1000, 100: 300, 300: 200, 1000: 100}
PEER_MAX = 30  # bench scale: agent processes past this many are zenoh clients of the router
#: bench scale: agent hosts of more agents than this in all are zenoh clients of the router.
#: Each host declares one liveliness token per agent; four zenoh peers (1.10.2) declaring
#: 2,500 each through a router saw only 8,194-9,112 of the 10,000 after 60 s, as clients all
#: 10,000 in 13.5 s (measured with bare zenoh sessions), and a peer-mode run of 10,000 agents
#: on 4 hosts never started (its hosts waited 60 s for neighbours' tokens). As clients, with
#: the supervisor publishing one run descriptor per burst of token changes and a lease of
#: SCALE_CLIENT_LEASE_MS, 10,000 agents on 4 hosts ran 1,000 rounds at 179 rounds/s.
HOST_PEER_AGENTS_MAX = 2000
SCALE_CLIENT_LEASE_MS = 10_000
SCALE_ROUNDS_HOSTS = {6: 2000, 30: 2000, 100: 2000, 300: 2000, 1000: 1000, 10000: 1000}


def bench_scale(out: Path, *, sizes: tuple[int, ...] = (6, 30, 100, 300, 1000),
                per_process_max: int = 100, hosts: int = 4, progress: bool = False,
                rounds_scale: float = 1.0) -> list[dict]:
    """Lock-step AD-DAT on random sparse graphs (mean degree 4, :func:`large_scenario`), as
    real processes over zenoh (secure: mTLS, ACL, sealed messages; recorded): one agent per
    process for N <= ``per_process_max``, and ``hosts`` agent hosts for every N.

    Per run: rounds/s over the run's rounds; CPU per agent-round: the agent processes' (or
    hosts') user + system time while the rounds ran (psutil, from the start command to the
    last round) over N x rounds (``cpu_us_per_agent_round``); the same with their start-up
    and shutdown (``..._with_startup``: this process's children's ``RUSAGE_CHILDREN``, the
    supervisor runs here and reaps them); and with the supervisor's own CPU added (router,
    recording, the simulator comparison at the end: ``all_cpu_us_per_agent_round``);
    resident memory, the agent processes' peaks summed and per process (psutil, sampled
    every 0.25 s)."""
    import json
    import resource

    from dat_mesh.procs.supervisor import RunOptions
    from dat_mesh.spec.scenario import dumps_toml, with_overrides

    rows = []
    out.mkdir(parents=True, exist_ok=True)
    for n in sizes:
        for mode in ("process", "hosts"):
            if mode == "process" and n > per_process_max:
                continue
            table = SCALE_ROUNDS_PROCESS if mode == "process" else SCALE_ROUNDS_HOSTS
            rounds = max(50, int(table.get(n, 200) * rounds_scale))
            sc = large_scenario(n, rounds)
            if mode == "hosts":
                sc = with_overrides(sc, **{"run.hosts": min(hosts, n)})
            # peers mesh (N (N - 1) / 2 TLS links): 100 peer processes did not come up within
            # 5 min on two cores, so past PEER_MAX processes go through the router (client)
            peer_max = HOST_PEER_AGENTS_MAX if mode == "hosts" else PEER_MAX
            zmode: AgentMode = "peer" if n <= peer_max else "client"
            if mode == "hosts" and zmode == "client":
                # every host's 2,500 tokens and the run descriptor through the router, in
                # the supervisor's process: with the 1 s lease its links (its own session's
                # too) timed out while it routed them, and 2,096 tokens came and went
                sc = with_overrides(sc, **{"network.lease_ms": SCALE_CLIENT_LEASE_MS})
            d = out / f"scale-{mode}-{n}"
            d.mkdir(parents=True, exist_ok=True)
            path = d / "scenario.toml"
            path.write_text(dumps_toml(sc))
            c0, s0, t0 = (resource.getrusage(resource.RUSAGE_CHILDREN),
                          resource.getrusage(resource.RUSAGE_SELF), time.perf_counter())
            s = _networked(RunOptions(scenario_path=path, out=d / "run", progress=progress,
                                         live_timeout=900.0, mode=zmode))
            c1, s1, wall = (resource.getrusage(resource.RUSAGE_CHILDREN),
                            resource.getrusage(resource.RUSAGE_SELF), time.perf_counter() - t0)
            kids = (c1.ru_utime + c1.ru_stime) - (c0.ru_utime + c0.ru_stime)
            sup = (s1.ru_utime + s1.ru_stime) - (s0.ru_utime + s0.ru_stime)
            agent_rounds = n * (s["rounds"] or 0)
            running = sum(v for k, v in s.get("cpu_running_s", {}).items()
                          if k.startswith(("agent", "host")))
            rss = {k: v for k, v in s.get("rss_mb", {}).items()
                   if k.startswith(("agent", "host"))}
            per = sorted(rss.values())
            rows.append({
                "mode": "one agent per process" if mode == "process" else f"{min(hosts, n)} hosts",
                "agents": n, "processes": len(rss), "zenoh_mode": zmode, "rounds": s["rounds"],
                "rounds_per_s": s["rounds_per_second"],
                # while the rounds ran (psutil, start command to the last round), and with the
                # processes' start-up (imports, zenoh, TLS) and shutdown
                "cpu_us_per_agent_round": 1e6 * running / agent_rounds if agent_rounds else None,
                "cpu_us_per_agent_round_with_startup": (1e6 * kids / agent_rounds
                                                        if agent_rounds else None),
                "all_cpu_us_per_agent_round": (1e6 * (kids + sup) / agent_rounds
                                               if agent_rounds else None),
                "process_cpu_s": round(kids, 2), "supervisor_cpu_s": round(sup, 2),
                "total_rss_mb": round(sum(per), 1),
                "rss_mb_per_process_max": round(per[-1], 1) if per else None,
                "rss_mb_per_process_median": round(per[len(per) // 2], 1) if per else None,
                "max_abs_diff_x": s["simulator"]["max_abs_diff_x"],
                "wall_s_with_setup": round(wall, 1),
                "loadavg": os.getloadavg()[0],
            })
            with (out / "scale.jsonl").open("a") as f:  # what is done survives an interrupt
                f.write(json.dumps(rows[-1]) + "\n")
            if progress:
                print(rows[-1], flush=True)
    return rows
