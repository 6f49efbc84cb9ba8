"""The results of a networked run, from the supervisor core's books.

The trajectory in the simulator's shape (:func:`record`), ``summary.json``'s figures
(:func:`summary`), the oracle next to it (:func:`reference_comparison`), and the same from a
recording alone (:func:`rebuild_from_recording`: the recorded messages are fed into a
:class:`~dat_mesh.engine.supervisor.SupervisorCore`, no process driver involved), with the cut
of a recording that has no clean end (:func:`last_complete_round`, :func:`truncate_record`).
"""

from __future__ import annotations

import json
from concurrent.futures import Future
from pathlib import Path

import numpy as np

from dat_mesh.engine.supervisor import SupervisorCore
from dat_mesh.errors import RuntimeFailure
from dat_mesh.protocol import identity as ident
from dat_mesh.protocol import wire
from dat_mesh.protocol.keyexpr import parse_key
from dat_mesh.results import output
from dat_mesh.results.runs import summarize
from dat_mesh.sim.simulator import Record
from dat_mesh.spec.membership import Membership, apply_transition, schedule
from dat_mesh.spec.scenario import Scenario, with_overrides


def record(core: SupervisorCore) -> Record:
    """The networked trajectory assembled from telemetry, in the simulator's shape."""
    sc = core.sc
    n, p, h = sc.network.agents, sc.signals.dim, sc.run.dt
    K = max([sc.n_rounds] + [0])
    kind = sc.law.kind
    X, Z, PHI, U, D = (np.full((K, n, p), np.nan) for _ in range(5))
    EST = np.full((K, n, p), np.nan) if kind != "dat" else None
    XH = np.full((K, n, p), np.nan) if kind == "aa-dat" else None
    RUN = np.zeros((K, n), bool)
    hb = core.hosts
    if hb is not None:  # agent hosts: the telemetry is in arrays already
        X, Z, PHI, U, D = (hb.arrays[f].copy() for f in ("x", "z", "phi", "u", "d"))
        if EST is not None:
            EST = hb.arrays["est"].copy()
        if XH is not None:
            XH = hb.arrays["xhat"].copy()
        RUN = hb.running.copy()
        # a row counts where the agent integrated; the others are the simulator's NaN
        for A in (X, Z, PHI, U, D, EST, XH):
            if A is not None:
                A[~RUN] = np.nan
    for a, v in core.views.items():
        i = a - 1
        for k, r in v.rows.items():
            if not 0 <= k < K:
                continue
            X[k, i], Z[k, i], PHI[k, i], U[k, i], D[k, i] = r["x"], r["z"], r["phi"], r["u"], r["d"]
            RUN[k, i] = True
            if EST is not None:
                EST[k, i] = r["dhat"] if kind == "ad-dat" else r["deltahat"]
            if XH is not None:
                XH[k, i] = r["xhat"]
    # rows an agent ran but whose batch was lost: it was a member all the same, so its phi
    # (the scenario's reference) counts in its component's centroid, and its own error there
    # is unknown (NaN), not judged against a centroid without it
    LOST = unrecorded_rounds(core, K)
    if LOST.any():
        ks, ids = np.nonzero(LOST)
        PHI[ks, ids] = sc.reference_bank().value(ks * h)[np.arange(ks.size), ids]
    # membership: the scenario's schedule, intersected with who actually reported (or ran
    # rounds whose rows were lost)
    trans = schedule(sc)
    mem = Membership(np.ones(n, bool), np.ones(n, bool), np.zeros(n, int))
    topo = sc.topology()
    LIVE = np.zeros((K, n), bool)
    comps: list[tuple[int, list[list[int]]]] = []
    ti = 0
    prev = None
    for k in range(K):
        while ti < len(trans) and trans[ti].k <= k:
            mem = apply_transition(mem, trans[ti])
            ti += 1
        LIVE[k] = mem.live & (RUN[k] | LOST[k])
        key = LIVE[k].tobytes()
        if key != prev:
            comps.append((k, topo.components(LIVE[k])))
            prev = key
    if not comps:
        comps = [(0, topo.components())]
    rounds = np.arange(K)
    return Record(rounds, rounds * h, X, Z, PHI, U, D, EST, XH, LIVE, RUN, comps)


def detection_latencies(core: SupervisorCore) -> list[dict]:
    """Per leave/crash/freeze: event time to the first round each live neighbour ran
    without the agent (from telemetry ``nbrs``), and to its token's disappearance."""
    out = []
    topo = core.sc.topology()
    for ev in core.enacted:
        if ev["kind"] not in ("leave", "crash", "freeze", "partition", "netsplit"):
            continue
        for a in ev["agents"]:
            item = {"agent": a, "kind": ev["kind"], "t": ev["t"], "neighbours": {}}
            for b in (j + 1 for j in topo.neighbours(a - 1)):
                rows = core.views[b].rows
                ks = sorted(k for k in rows if rows[k]["t"] >= ev["t"] - 1e-9)
                hit = next((k for k in ks if a not in rows[k]["nbrs"]), None)
                if hit is not None:
                    item["neighbours"][str(b)] = rows[hit]["t"] - ev["t"]
            gone = [e["t"] for e in core.events_log
                    if e["agent"] == a and e["event"] == "gone" and e["t"] >= ev["t"] - 0.5]
            item["liveliness_s"] = (gone[0] - ev["t"]) if gone else None
            lat = list(item["neighbours"].values())
            item["max_neighbour_s"] = max(lat) if lat else None
            out.append(item)
    return out


def lateness_drift(core: SupervisorCore) -> dict[str, dict[str, float]]:
    """Per agent: the worst recent-p99 tick lateness in the first and in the last minute."""
    out = {}
    for a, v in core.views.items():
        tr = v.lateness_trace
        if not tr:
            continue
        t0, t1 = tr[0][0], tr[-1][0]
        first = [p for t, p in tr if t <= t0 + 60.0]
        last = [p for t, p in tr if t >= t1 - 60.0]
        out[str(a)] = {"first_minute_p99_s": max(first), "last_minute_p99_s": max(last)}
    return out


def unrecorded_rounds(core: SupervisorCore, K: int) -> np.ndarray:
    """(K, N) bool: the rounds an agent ran whose rows never reached the supervisor (lost on
    the way, or refused). Its own books say it ran them: within one incarnation, the rounds
    between two batches whose sequence numbers are not consecutive, before the first batch
    when that is not the first (seq 1) of the agent's first incarnation (no more batches
    missing than rounds, in both cases), and after the last up to the rounds its newest
    status of that incarnation says it has done."""
    lost = np.zeros((K, core.sc.network.agents), bool)
    for a, v in core.views.items():
        by_inc: dict[int, list[tuple[int, int, int]]] = {}
        for inc, s, k0, k1 in v.tel_seq:
            by_inc.setdefault(inc, []).append((s, k0, k1))
        for inc, batches in by_inc.items():
            batches.sort()
            for (s0, _, end), (s1, start, _) in zip(batches[:-1], batches[1:], strict=True):
                # each lost batch held a row at least: a sequence that jumps further (a
                # forged seq of 10^6, unauthenticated) says nothing of the rounds between
                if 0 < s1 - s0 - 1 <= start - end - 1:
                    lost[max(0, end + 1):min(K, start), a - 1] = True
            if inc == 0 and 0 < batches[0][0] - 1 <= batches[0][1]:  # it starts at round 0
                lost[:min(K, batches[0][1]), a - 1] = True
            if v.status.get("inc") == inc:
                end = max(k1 for _, _, k1 in batches)
                lost[max(0, end + 1):min(K, int(v.status.get("rounds", 0))), a - 1] = True
    if lost.any():  # what did arrive is recorded, whatever the sequence says
        for a, v in core.views.items():
            if v.rows:
                ks = np.fromiter((k for k in v.rows if 0 <= k < K), int)
                lost[ks, a - 1] = False
    return lost


def telemetry_gaps(core: SupervisorCore) -> dict[str, int]:
    gaps = {}
    if core.hosts is not None:  # per host: its batches carry all its agents
        for h, seqs in enumerate(core.hosts.tel_seq):
            got = sorted(set(seqs))
            gaps[ident.host(h)] = (got[-1] - got[0] + 1 - len(got)) if got else 0
        return gaps
    for a, v in core.views.items():
        missing = 0
        by_inc: dict[int, list[int]] = {}
        for inc, s, _, _ in v.tel_seq:
            by_inc.setdefault(inc, []).append(s)
        for seqs in by_inc.values():
            seqs.sort()
            missing += (seqs[-1] - seqs[0] + 1) - len(set(seqs))
        gaps[str(a)] = missing
    return gaps


def summary(core: SupervisorCore, rec: Record, wall: float, *, endpoint: str = "",
            recorded_messages: int = 0) -> dict:
    """``summary.json`` of a networked run: the verdict and the figures of the run."""
    rounds_done = min((v.rounds for v in core.views.values()), default=0)
    per_agent_msgs = {str(a): v.status.get("msgs", {}) for a, v in core.views.items()}
    per_agent_drops = {str(a): v.status.get("drops", {}) for a, v in core.views.items()}
    lateness = {str(a): v.status.get("lateness", {}) for a, v in core.views.items()}
    s = summarize(core.sc, rec, mode="run", wall=wall,
                  run_id=core.run_id, endpoint=endpoint, interrupted=core.interrupted,
                  rounds_completed=rounds_done, messages=per_agent_msgs, drops=per_agent_drops,
                  supervisor_drops=core.drops.as_dict(), lateness=lateness,
                  telemetry_gaps=telemetry_gaps(core), failures=core.failures_as_dicts(),
                  injector=core.injector.as_dict(),
                  liveliness_events=core.events_log, events=core.enacted,
                  detection=detection_latencies(core),
                  injections=[{"kind": r.kind, "targets": [int(x) + 1 for x in r.targets],
                               "start": r.start, "stop": r.stop} for r in core.injections],
                  recorded_messages=recorded_messages,
                  rss_mb=core.rss_mb, restarts=core.restarts)
    s["rounds"] = rounds_done
    # rounds judged without the agent's own rows (it counted in the centroid as a member)
    s["telemetry_unrecorded_rounds"] = {str(i + 1): int(c) for i, c in
                                        enumerate((rec.live & ~rec.running).sum(0)) if c}
    if core.hosts is not None:
        s["hosts"] = {"blocks": [f"{b[0]}..{b[-1]}" if b == list(range(b[0], b[-1] + 1)) else b
                                 for b in core.hosts.blocks],
                      "status": {str(h): st for h, st in sorted(core.hosts.status.items())}}
    s["rss_trace"] = core.rss_trace
    s["lateness_drift"] = lateness_drift(core)
    s["rounds_per_second"] = rounds_done / wall if wall > 0 else None
    return s


def reference_comparison(sc: Scenario, rec: Record, ref: Record | None = None) -> dict:
    """The oracle next to the networked run: the simulator's verdict for the same scenario and,
    over the rounds both have, the largest |x_net - x_sim| (round-off in lock-step). ``ref``
    is the simulator's record of ``sc`` when it was made already (:func:`reference_in_background`)."""
    from dat_mesh.sim.simulator import simulate
    from dat_mesh.spec import metrics

    if ref is None:
        ref = simulate(sc)
    v = metrics.judge(sc, ref.t, ref.error(), ref.live, ref.components)
    both = rec.running & ref.running[: rec.running.shape[0]]
    k = min(ref.x.shape[0], rec.x.shape[0])
    diff = np.abs(rec.x[:k] - ref.x[:k]).max(axis=-1)[both[:k]]
    out = {"tail_max_error": v["tail_max_error"], "verdict": v["verdict"],
           "settling_time": v["settling_time"],
           "max_abs_diff_x": float(diff.max()) if diff.size else None,
           "compared_rows": int(diff.size)}
    for name in ("z", "est"):
        a, b = getattr(rec, name), getattr(ref, name)
        if a is not None and b is not None:
            dd = np.abs(a[:k] - b[:k]).max(axis=-1)[both[:k]]
            out[f"max_abs_diff_{name}"] = float(dd.max()) if dd.size else None
    return out


#: agent-rounds up to which the reference is made beside the run (Fig. 4 whole: 180,000);
#: a larger one would take a core from the run it is measured against (``bench scale``)
BACKGROUND_REFERENCE = 250_000


def reference_in_background(sc: Scenario) -> Future | None:
    """The simulator's record of ``sc``, made in a thread while the networked run goes on: it
    depends on the scenario alone, and loading the compiled kernels (numba, about half a second)
    then overlaps the children's start instead of holding up the summary at the end. None for
    a scenario over :data:`BACKGROUND_REFERENCE` agent-rounds (made at the end instead)."""
    from concurrent.futures import ThreadPoolExecutor

    from dat_mesh.sim.simulator import simulate

    if sc.n_rounds * sc.network.agents > BACKGROUND_REFERENCE:
        return None

    pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="reference")
    try:
        return pool.submit(simulate, sc)
    finally:
        pool.shutdown(wait=False)  # the thread ends with the simulation


def rebuild_from_recording(run_dir: Path) -> dict:
    """Write ``summary.json`` and ``trajectory.csv`` of a run from its ``recording.mcap`` alone
    (e.g. after the supervisor was SIGKILLed): the scenario comes from the recorded run
    metadata, the trajectory from the recorded telemetry, fed in order into a supervisor core
    (the recorded payloads are the ones the supervisor authenticated, so none is opened again;
    each is judged at its log time). A cut-short recording is recovered first; the run then
    counts as interrupted (the file has no clean end) and its horizon is cut at the last
    complete round. Returns the summary (mode "recording")."""
    from dat_mesh.results.recorder import iter_messages, readable
    from dat_mesh.spec.scenario import loads_scenario

    rec_path = run_dir / "recording.mcap"
    if not rec_path.exists():
        raise RuntimeFailure(f"{run_dir} has no recording.mcap")
    path, clean = readable(rec_path, run_dir / "recording.recovered.mcap")
    msgs = list(iter_messages(path))
    kinds = [None if (k := parse_key(topic)) is None else k.kind for topic, _, _ in msgs]
    meta = None
    for (_, _, payload), kind in zip(msgs, kinds, strict=True):
        if kind == "meta":
            meta = wire.decode_meta(payload)  # the last one carries the start epoch
    if meta is None:
        raise RuntimeFailure(f"{rec_path} holds no run metadata (meta/run)")
    sc = loads_scenario(meta.scenario, source=f"{rec_path} (meta/run)")
    ov = meta.info.get("overrides")
    overrides = json.loads(ov) if isinstance(ov, str) and ov else {}
    if overrides:
        sc = with_overrides(sc, **overrides)
    core = SupervisorCore(sc, meta.run, spawns=False)
    core.epoch = meta.start
    for (topic, log_ns, payload), kind in zip(msgs, kinds, strict=True):
        if kind in ("tel", "status"):  # the rest holds nothing for the results
            core.on_sample(topic, payload, log_ns / 1e9)
    rec = record(core)
    if not clean:
        rec = truncate_record(rec, last_complete_round(sc, rec) + 1)
    times = [t for _, t, _ in msgs]
    wall = (max(times) - min(times)) / 1e9 if times else 0.0
    core.interrupted = not clean
    s = summary(core, rec, wall)
    s["mode"] = "recording"
    s["recorded_messages"] = len(msgs)
    if not clean:
        s["rounds"] = int(rec.rounds.size)
        s["rounds_per_second"] = rec.rounds.size / wall if wall > 0 else None
    output.write_summary(run_dir / "summary.json", s)
    output.write_trajectory(run_dir / "trajectory.csv", rec, sc.offsets())
    return s


def last_complete_round(sc: Scenario, rec: Record) -> int:
    """The newest round that every agent the schedule counts as running reported (-1: none):
    past it, a cut-short recording holds only the rows some agents sent before the cut."""
    n = sc.network.agents
    mem = Membership(np.ones(n, bool), np.ones(n, bool), np.zeros(n, int))
    trans, ti, last = schedule(sc), 0, -1
    for k in range(rec.rounds.size):
        while ti < len(trans) and trans[ti].k <= k:
            mem = apply_transition(mem, trans[ti])
            ti += 1
        if not rec.running[k][mem.running].all():
            break
        last = k
    return last


def truncate_record(rec: Record, K: int) -> Record:
    """The first K rounds of a record."""
    K = max(K, 1)
    cut = [(k, c) for k, c in rec.components if k < K] or rec.components[:1]
    opt = [None if a is None else a[:K] for a in (rec.est, rec.xhat)]
    return Record(rec.rounds[:K], rec.t[:K], rec.x[:K], rec.z[:K], rec.phi[:K], rec.u[:K], rec.d[:K],
                  opt[0], opt[1], rec.live[:K], rec.running[:K], cut)
