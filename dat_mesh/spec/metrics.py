"""Convergence judgement: tail errors, settling times, phases and verdicts.

The target of agent i at round k is the centroid of the reference signals of the live agents
in i's connected component of the live graph (eq. 3 restricted to the component). When the
live graph is disconnected every component is judged against its own centroid and the summary
says so.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dat_mesh.spec.scenario import Scenario


def tail_window(sc: Scenario) -> tuple[float, float]:
    """The scenario's tail window; the last third of the run when none is given or when the
    run was shortened (e.g. ``--duration`` in CI) so that the window lies past its end."""
    d = sc.run.duration
    if sc.expect.tail is not None and sc.expect.tail[0] < d:
        return float(sc.expect.tail[0]), min(float(sc.expect.tail[1]), d)
    return 2 * d / 3, d


def settling_time(t: np.ndarray, err: np.ndarray, tol: float) -> float | None:
    """First time after which ``err`` (R,) or (R, N) stays <= tol to the end (NaN = not live)."""
    e = err if err.ndim == 1 else np.nanmax(np.where(np.isnan(err), -np.inf, err), axis=1)
    bad = np.flatnonzero(~(e <= tol) & np.isfinite(e))
    if bad.size == 0:
        return float(t[0]) if t.size else None
    last = bad[-1]
    return float(t[last + 1]) if last + 1 < t.size else None


def _nanmax(a: np.ndarray) -> float:
    a = a[np.isfinite(a)]
    return float(a.max()) if a.size else math.nan


@dataclass
class Phase:
    start: float
    end: float
    live: list[int]
    components: list[list[int]]
    settling_time: float | None
    tail_max_error: float
    component_errors: list[float]
    verdict: str
    split: bool = False  # the live graph is disconnected: each component judged on its own

    def to_dict(self) -> dict:
        return self.__dict__.copy()


_OUTCOMES = {
    ("track", True): "tracked as expected",
    ("fail", False): "failed as expected",
    ("track", False): "did not track (expected to track)",
    ("fail", True): "tracked (expected to fail)",
}


def outcome(expected: str, converged: bool) -> str:
    """The verdict in words: an expected failure that fails "failed as expected"."""
    return _OUTCOMES[(expected, bool(converged))]


def summary_outcome(summary: dict) -> str:
    """:func:`outcome` of a summary (older summaries have no ``outcome`` field)."""
    if summary.get("outcome"):
        return str(summary["outcome"])
    return outcome(str(summary.get("expected", "track")), bool(summary.get("converged")))


def phase_outcome(expected: str, phase_verdict: str) -> str:
    """A phase's "track"/"fail" in words, saying when failing is what the run expects (a
    phase an interrupted run did not finish is "cut short")."""
    if phase_verdict == INTERRUPTED:
        return "cut short"
    if phase_verdict == "track":
        return "tracks" if expected == "track" else "tracks (expected to fail)"
    return "fails as expected" if expected == "fail" else "fails"


#: the verdict of a run stopped before its horizon (SIGINT, SIGTERM, a supervisor that died)
INTERRUPTED = "interrupted"


def interrupted(sc: Scenario, t: np.ndarray, err: np.ndarray, judged: dict) -> dict:
    """The verdict of a run stopped at ``t[-1]`` before its horizon, over the rounds it ran:
    "interrupted", not "fail" (a run that stopped did not fail to track). ``judged`` is what
    :func:`judge` said of those rounds; its figures stay (a tail window the run never reached
    has no error), and the returned fields replace the verdict and its words, mark the phases
    the cut shortened "interrupted", and add ``ran``: how far it got and the largest error over
    its last stretch as long as the tail window (what the run showed before it stopped)."""
    t_end = float(t[-1]) if t.size else 0.0
    a, b = judged["tail_window"]
    since = max(0.0, t_end - (b - a))
    last = _nanmax(err[t >= since]) if t.size else math.nan
    h = sc.run.dt
    phases = [{**p, "verdict": INTERRUPTED} if p["end"] > t_end + h / 2 else p
              for p in judged["phases"]]
    words = (f"interrupted at t = {t_end:.4g} s of {sc.run.duration:g} s (round {t.size} of "
             f"{sc.n_rounds}); ")
    words += (f"largest error over its last {t_end - since:.3g} s {last:.3g}" if math.isfinite(last)
              else "no finite error recorded")
    return {"verdict": INTERRUPTED, "outcome": words, "phases": phases,
            "ran": {"rounds": int(t.size), "t_end": t_end, "window": [since, t_end],
                    "max_error": last}}


def phase_bounds(sc: Scenario) -> list[float]:
    cuts = {0.0, sc.run.duration}
    for ev in sc.events:
        cuts.add(float(ev.t))
        if ev.until is not None:  # the end of a packet-loss window
            cuts.add(float(ev.until))
    for inj in sc.injections:
        cuts.add(float(inj.start))
        if math.isfinite(inj.stop):
            cuts.add(float(inj.stop))
    return sorted(c for c in cuts if 0.0 <= c <= sc.run.duration)


def judge(sc: Scenario, t: np.ndarray, err: np.ndarray, live: np.ndarray,
          components: list[tuple[int, list[list[int]]]]) -> dict:
    """Summary figures of a run from its recorded error (R, N) and live mask (R, N)."""
    a, b = tail_window(sc)
    tail = (t >= a) & (t <= b)
    tail_err = _nanmax(err[tail]) if tail.any() else math.nan
    bound = sc.expect.error_bound
    converged = bool(np.isfinite(tail_err) and tail_err < bound)
    expected_track = sc.expect.verdict == "track"
    n = err.shape[1]
    per_agent = []
    for i in range(n):
        ei = err[:, i]
        per_agent.append({
            "agent": i + 1,
            "tail_max_error": _nanmax(ei[tail]) if tail.any() else math.nan,
            "final_error": float(ei[-1]) if np.isfinite(ei[-1]) else None,
            "settling_time": settling_time(t, ei, sc.expect.settle_tol),
            "live_at_end": bool(live[-1, i]),
        })
    phases = []
    bounds = phase_bounds(sc)
    h = sc.run.dt
    for p0, p1 in zip(bounds[:-1], bounds[1:], strict=True):
        sel = (t >= p0) & (t < p1)
        if not sel.any():
            continue
        k0 = int(round(p0 / h))
        comps = components[0][1]
        for kc, cc in components:
            if kc <= k0:
                comps = cc
        span = p1 - p0
        ptail = sel & (t >= p1 - min(3.0, span / 2))
        cerr = [_nanmax(err[np.ix_(ptail, np.asarray(c))]) for c in comps] if ptail.any() else []
        perr = max(cerr) if cerr else math.nan
        st = settling_time(t[sel], err[sel], sc.expect.settle_tol)
        ok = bool(np.isfinite(perr) and perr < bound)
        phases.append(Phase(p0, p1, [int(i) + 1 for i in np.flatnonzero(live[sel][-1])],
                            [[i + 1 for i in c] for c in comps],
                            None if st is None else st - p0 if st >= p0 else 0.0,
                            perr, cerr, "track" if ok else "fail", len(comps) > 1).to_dict())
    disconnected = any(len(c) > 1 for _, c in components)
    return {
        "tail_window": [a, b],
        "tail_max_error": tail_err,
        "error_bound": bound,
        "expected": sc.expect.verdict,
        "converged": converged,
        "verdict": "pass" if converged == expected_track else "fail",
        "outcome": outcome(sc.expect.verdict, converged),
        "settling_time": settling_time(t, err, sc.expect.settle_tol),
        "settle_tol": sc.expect.settle_tol,
        "disconnected": disconnected,
        "per_agent": per_agent,
        "phases": phases,
    }
