"""The results of a networked run: its record and summary from the evidence.

The trajectory in the simulator's shape and the figures of ``summary.json`` are made from the
run's segments, checked by :mod:`dat_mesh.results.evidence` (:func:`judge`); the supervisor
core's books add what only the supervisor saw (liveliness, process exits, the events it
enacted, memory). :func:`reference_comparison` puts the oracle next to it;
:func:`rebuild_from_segments` makes the same from a run directory alone (a supervisor that was
killed: its secret is gone, so the segments are read as written, unverified).
"""

from __future__ import annotations

import json
import time
from concurrent.futures import Future
from pathlib import Path

import numpy as np

from dat_mesh.engine.supervisor import RoleKind, SupervisorCore
from dat_mesh.errors import RuntimeFailure
from dat_mesh.protocol import identity as ident
from dat_mesh.protocol import segment as seg
from dat_mesh.protocol import wire
from dat_mesh.protocol.auth import UNCHECKED, Keyring
from dat_mesh.results import evidence, output
from dat_mesh.results.adhoc import adhoc_windows
from dat_mesh.results.evidence import Evidence
from dat_mesh.results.runs import summarize
from dat_mesh.sim.simulator import Record
from dat_mesh.spec import metrics
from dat_mesh.spec.membership import Membership, apply_transition, schedule
from dat_mesh.spec.scenario import Scenario, loads_scenario, with_overrides


def judge(core: SupervisorCore, folder: Path, auth: Keyring, ref: Record | None) -> tuple[
        Evidence, Record, dict]:
    """The run's evidence from its segments in ``folder``, the record made from it, and where
    each agent's rounds came from. An interrupted run's record ends at the last round every
    agent the schedule counts as running reached: past it the run did not happen, it did not
    fail."""
    phi = evidence.reference_phi(core.sc, ref)
    ev = evidence.gather(core.sc, core.run_id, folder, auth, phi, core.epoch)
    rec, counts = evidence.record(ev, deaths(core))
    if core.interrupted:
        rec = truncate_record(rec, last_complete_round(core.sc, rec) + 1)
    return ev, rec, counts


def deaths(core: SupervisorCore) -> dict[int, list[float]]:
    """Agent -> the run times its process (or its host) ended unexpectedly (a failure)."""
    out: dict[int, list[float]] = {}
    for f in core.failures:
        if f.role is None or f.role.number is None:
            continue
        if f.role.kind is RoleKind.AGENT:
            out.setdefault(f.role.number, []).append(f.t)
        elif f.role.kind is RoleKind.HOST and core.blocks is not None:
            for a in core.blocks[f.role.number]:
                out.setdefault(a, []).append(f.t)
    return out


def detection_latencies(core: SupervisorCore, ev: Evidence) -> list[dict]:
    """Per leave/crash/freeze: event time to the first round each live neighbour ran
    without the agent (from the neighbours' own rows: whom they coupled), and to its token's
    disappearance."""
    out = []
    topo = core.sc.topology()
    h = core.sc.run.dt
    for e in core.enacted:
        if e["kind"] not in ("leave", "crash", "freeze", "partition", "netsplit"):
            continue
        for a in e["agents"]:
            item = {"agent": a, "kind": e["kind"], "t": e["t"], "neighbours": {}}
            for b in (j + 1 for j in topo.neighbours(a - 1)):
                rows = ev.rows.get(b, {})
                ks = sorted(k for k in rows if k * h >= e["t"] - 1e-9)
                hit = next((k for k in ks if a not in rows[k][10]), None)
                if hit is not None:
                    item["neighbours"][str(b)] = hit * h - e["t"]
            gone = [x["t"] for x in core.events_log
                    if x["agent"] == a and x["event"] == "gone" and x["t"] >= e["t"] - 0.5]
            item["liveliness_s"] = (gone[0] - e["t"]) if gone else None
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


def _final_events(ev: Evidence) -> dict[str, dict]:
    """Each process's ``end`` event from its own record (its counters, its word)."""
    out: dict[str, dict] = {}
    for who, events in ev.events.items():
        for _, name, f in events:
            if name == "end":
                out[who] = f
    return out


def _by_agent(per_identity: dict[str, dict]) -> tuple[dict[str, dict], dict[str, dict]]:
    """A per-identity table split as the summary holds it: the agents by their id, and the
    other processes (injector, hosts, supervisor) by their identity."""
    agents, others = {}, {}
    for who, v in per_identity.items():
        a = ident.agent_of(who)
        if a is not None:
            agents[str(a)] = v
        else:
            others[who] = v
    return agents, others


def command_halts(ev: Evidence) -> list[tuple[int, int, int | None]]:
    """(agent, round, the command's seq) of every stop by command an agent's own record
    tells of."""
    out: list[tuple[int, int, int | None]] = []
    for who, events in ev.events.items():
        a = ident.agent_of(who)
        for _, name, f in events:
            if a is not None and name == "halt" and f.get("cause") == "command":
                seq = f.get("seq")
                out.append((a, int(f.get("k", 0)), seq if isinstance(seq, int) else None))
    return out


def summary(core: SupervisorCore, ev: Evidence, rec: Record, counts: dict, wall: float, *,
            endpoint: str = "", recorded_messages: int = 0) -> dict:
    """``summary.json`` of a networked run: the verdict and the figures of the run."""
    ran = rec.running
    per_agent = [int(np.nonzero(ran[:, i])[0].max()) + 1 if ran[:, i].any() else 0
                 for i in range(ran.shape[1])]
    rounds_done = min(per_agent, default=0)
    ends = _final_events(ev)
    fields = evidence.summary_fields(ev, counts)
    # an agent of a host ticks when its host does: the host's lateness is each of its agents'
    host_of = {a: ident.host(h) for h, ids in enumerate(core.sc.host_blocks() or []) for a in ids}
    lateness = {str(a): (ends.get(host_of.get(a, ident.agent(a)), {}).get("lateness")
                         or v.status.get("lateness", {})) for a, v in core.views.items()}
    msgs = {who: {**dict(c), **{k: v for k, v in ends.get(who, {}).get("msgs", {}).items()}}
            for who, c in ev.msgs.items()}
    for m in msgs.values():
        for k in [k for k in m if k.startswith("cmd:")]:
            del m[k]
    gaps = {str(a): len(i.missing) for i in ev.segments.values()
            if (a := ident.agent_of(i.identity)) is not None}
    agent_msgs, other_msgs = _by_agent(msgs)
    agent_drops, other_drops = _by_agent(fields.pop("drops"))
    s = summarize(core.sc, rec, mode="run", wall=wall,
                  run_id=core.run_id, endpoint=endpoint, interrupted=core.interrupted,
                  rounds_completed=rounds_done, messages=agent_msgs, drops=agent_drops,
                  process_messages=other_msgs, process_drops=other_drops,
                  supervisor_drops=core.drops.as_dict(), lateness=lateness,
                  telemetry_gaps=gaps, failures=core.failures_as_dicts(),
                  injector=core.injector.as_dict(),
                  liveliness_events=core.events_log, events=core.enacted,
                  detection=detection_latencies(core, ev),
                  injections=[{"kind": r.kind, "targets": [int(x) + 1 for x in r.targets],
                               "start": r.start, "stop": r.stop} for r in core.injections],
                  recorded_messages=recorded_messages,
                  rss_mb=core.rss_mb, restarts=core.restarts)
    s.update(fields)
    # what `dat-mesh inject` did, as the agents applied it (the scenario's injections apart)
    s["adhoc_injections"] = adhoc_windows(rec.t, np.arange(1, rec.x.shape[1] + 1), rec.d,
                                          rec.running, s["injections"])
    s["rounds"] = int(rec.rounds.size) if core.interrupted else rounds_done
    if core.interrupted:  # over the rounds it ran: it stopped, it did not fail
        s.update(metrics.interrupted(core.sc, rec.t, rec.error(), s))
    if core.hosts is not None:
        s["hosts"] = {"blocks": [f"{b[0]}..{b[-1]}" if b == list(range(b[0], b[-1] + 1)) else b
                                 for b in core.hosts.blocks],
                      "status": {str(h): st for h, st in sorted(core.hosts.status.items())}}
    s["rss_trace"] = core.rss_trace
    s["lateness_drift"] = lateness_drift(core)
    s["rounds_per_second"] = s["rounds"] / wall if wall > 0 else None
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
    diff = diff[np.isfinite(diff)]  # rounds no record knows x of
    out = {"tail_max_error": v["tail_max_error"], "verdict": v["verdict"],
           "settling_time": v["settling_time"],
           "max_abs_diff_x": float(diff.max()) if diff.size else None,
           "compared_rows": int(diff.size)}
    for name in ("z", "est"):
        a, b = getattr(rec, name), getattr(ref, name)
        if a is not None and b is not None:
            dd = np.abs(a[:k] - b[:k]).max(axis=-1)[both[:k]]
            dd = dd[np.isfinite(dd)]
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


def rebuild_from_segments(run_dir: Path) -> dict:
    """Write ``summary.json``, ``trajectory.csv`` and ``recording.mcap`` of a run from its
    ``segments/`` alone (e.g. after the supervisor was SIGKILLed). The scenario and the start
    epoch come from the supervisor's record of its run metadata; the run's secret went with the
    supervisor, so the segments are read as written (``evidence.authenticated`` is false). A
    supervisor's record without its final chunk means the run was cut short: it counts as
    interrupted, judged up to the last round every running agent reached. Returns the summary
    (mode "segments")."""
    from dat_mesh.results.merge import write_recording

    folder = run_dir / "segments"
    if not folder.is_dir():
        raise RuntimeFailure(f"{run_dir} has no segments/ (not a networked run of this version)")
    meta = None
    meta_key = None
    for read in seg.iter_segments(folder):
        for c in read.chunks:
            if c.identity != ident.SUPERVISOR:
                continue
            for r in c.recs:
                if r[0] == seg.SENT and "/meta/" in r[2]:
                    try:
                        meta = wire.decode_meta(UNCHECKED.open(r[2], r[3]))
                        meta_key = r[2]
                    except Exception:  # noqa: BLE001 - a damaged record: try the next
                        continue
    if meta is None or meta_key is None:
        raise RuntimeFailure(f"{folder} holds no run metadata (the supervisor's meta/run)")
    sc = loads_scenario(meta.scenario, source=f"{folder} (meta/run)")
    ov = meta.info.get("overrides")
    overrides = json.loads(ov) if isinstance(ov, str) and ov else {}
    if overrides:
        sc = with_overrides(sc, **overrides)
    core = SupervisorCore(sc, meta.run, spawns=False)
    core.epoch = meta.start
    ev, rec, counts = judge(core, folder, UNCHECKED, None)
    sup = ev.segments.get((ident.SUPERVISOR, 0))
    # the supervisor did not finish, or was stopped (Ctrl-C, SIGTERM) and said so in its record
    core.interrupted = sup is None or not sup.clean_end or any(
        name == "interrupted" for _, name, _ in ev.events.get(ident.SUPERVISOR, []))
    if core.interrupted:  # as judge() cuts a run it knew was interrupted
        rec = truncate_record(rec, last_complete_round(sc, rec) + 1)
    t1 = max((i.t1 for i in ev.segments.values() if i.t1 is not None), default=None)
    wall = max(0.0, t1 / 1e9 - meta.start) if t1 is not None else 0.0
    n = write_recording(run_dir / "recording.mcap", ev, rec,
                        (meta_key, wire.encode(meta)), meta.start)
    s = summary(core, ev, rec, counts, wall, recorded_messages=n)
    s["mode"] = "segments"
    s["simulator"] = reference_comparison(sc, rec)
    s["rebuilt_at"] = time.time()
    output.write_summary(run_dir / "summary.json", s)
    output.write_trajectory(run_dir / "trajectory.csv", rec, sc.offsets())
    return s


def last_complete_round(sc: Scenario, rec: Record) -> int:
    """The newest round whose x every agent the schedule counts as running has in the record
    (-1: none): past it, a cut-short run holds only what some agents did before the cut."""
    n = sc.network.agents
    mem = Membership(np.ones(n, bool), np.ones(n, bool), np.zeros(n, int))
    trans, ti, last = schedule(sc), 0, -1
    for k in range(rec.rounds.size):
        while ti < len(trans) and trans[ti].k <= k:
            mem = apply_transition(mem, trans[ti])
            ti += 1
        if not np.isfinite(rec.x[k]).all(axis=-1)[mem.running].all():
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
