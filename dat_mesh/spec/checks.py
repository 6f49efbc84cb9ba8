"""Warnings that do not stop a run: a step too large for an observer, an error that blew up,
a real-time run that fell behind. Each function returns sentences for the user (maybe none)."""

from __future__ import annotations

import math

import numpy as np

from dat_mesh.spec.scenario import EventSpec, Scenario

HUGE_ERROR = 1e6  # a tail error this large is divergence, not a failure to track


def euler_step_limit(M: np.ndarray) -> tuple[float, complex]:
    """The largest step h for which forward Euler on x' = M x is stable (|1 + h lambda| < 1
    for every eigenvalue), and the eigenvalue that sets it: h < -2 Re(lambda) / |lambda|^2,
    2/|lambda| for a real lambda. 0 when M itself has an eigenvalue with Re >= 0."""
    best, which = math.inf, complex(0.0)
    for lam in np.linalg.eigvals(np.asarray(M, float)):
        lim = -2.0 * lam.real / abs(lam) ** 2 if lam.real < 0 else 0.0
        if lim < best:
            best, which = lim, complex(lam)
    return best, which


def linear_parts(sc: Scenario) -> list[tuple[str, np.ndarray]]:
    """The linear dynamics forward Euler integrates: the damping z' = -gamma z of every law
    (eq. 5) and the observer's error dynamics, A - K C (eq. 8) or the ESO's (eq. 25)."""
    law = sc.law
    parts = [("law's damping (z' = -gamma z)", np.array([[-law.gamma]]))]
    if law.kind == "ad-dat" and law.observer is not None:
        A, C = np.asarray(law.observer.A, float), np.asarray(law.observer.C, float)
        K = np.asarray(law.observer.K, float).reshape(-1, 1)
        parts.append(("disturbance observer (A - K C)", A - K @ C))
    if law.kind == "aa-dat" and law.eso is not None:
        b1, b2 = law.eso.beta1, law.eso.beta2
        parts.append(("extended state observer", np.array([[-(law.gamma + b1), 1.0], [-b2, 0.0]])))
    return parts


def observer_step_limits(sc: Scenario) -> list[tuple[str, float, complex]]:
    """(name, largest stable step, the eigenvalue that sets it) per linear part, tightest
    first."""
    return sorted(((name, *euler_step_limit(M)) for name, M in linear_parts(sc)),
                  key=lambda r: r[1])


def scenario_warnings(sc: Scenario) -> list[str]:
    """Before a run: an observer (or the damping) that forward Euler makes unstable at the
    scenario's h; events and injections past the horizon (a shortened run drops them)."""
    h = sc.run.dt
    out = horizon_warnings(sc)
    for name, lim, lam in observer_step_limits(sc):
        if lim == 0.0:
            out.append(f"the {name} is unstable for every step: its matrix has the eigenvalue "
                       f"{_eig(lam)} with a non-negative real part")
        elif h >= lim:
            out.append(f"the {name} is unstable at run.dt = {h:g}: forward Euler needs "
                       f"h < {lim:.4g} (-2 Re(lambda)/|lambda|^2 for lambda = {_eig(lam)}); "
                       "expect the estimates to blow up")
    return out


def describe_event(ev: EventSpec) -> str:
    """``leave of [6] at 6 s``."""
    return f"{ev.kind}{f' of {ev.agents}' if ev.agents else ''} at {ev.t:g} s"


def horizon_warnings(sc: Scenario) -> list[str]:
    """Events whose round the run never reaches, and injections that start after it ends:
    what a ``--duration`` shorter than the scenario's drops, named one by one."""
    T, h = sc.run.duration, sc.run.dt
    out = []
    late = [(j + 1, describe_event(ev)) for j, ev in enumerate(sc.events)
            if round(ev.t / h) >= sc.n_rounds]
    if late:
        j0 = late[0][0]
        out.append(f"{len(late)} event{'s' if len(late) > 1 else ''} past the horizon "
                   f"(run.duration = {T:g} s) will not happen: "
                   f"{'; '.join(f'events[{j}] {what}' for j, what in late)} (to keep one, move "
                   f"it: --set 'events[{j0}].t={T / 2:g}')")
    never = [f"injections[{j + 1}] ({inj.kind}, from {inj.start:g} s)"
             for j, inj in enumerate(sc.injections) if inj.start >= T]
    if never:
        out.append(f"{'; '.join(never)} start{'s' if len(never) == 1 else ''} after the horizon "
                   f"(run.duration = {T:g} s): nothing is injected")
    return out


def _eig(lam: complex) -> str:
    return f"{lam.real:.4g}" if abs(lam.imag) < 1e-12 else f"{lam.real:.4g}{lam.imag:+.4g}j"


def error_warnings(sc: Scenario, summary: dict) -> list[str]:
    """After a run: a tail error that is not finite (no finite error in the tail window) or
    so large that the state diverged. An interrupted run may not have reached its tail."""
    tail = summary.get("tail_max_error")
    if summary.get("interrupted"):
        return []
    if isinstance(tail, (int, float)) and math.isfinite(tail):
        if tail <= HUGE_ERROR:
            return []
        what = f"is {tail:.3g}"
    else:
        what = "is not finite"
    why = "the state diverged"
    limits = [(n, lim) for n, lim, _ in observer_step_limits(sc) if sc.run.dt >= lim]
    if limits:
        name, lim = limits[0]
        why += f": run.dt = {sc.run.dt:g} makes the {name} unstable (needs h < {lim:.4g})"
    else:
        why += " (a step too large for the law's gains, or inputs that grow without bound)"
    return [f"the tracking error {what}: {why}; the verdict says nothing about tracking"]


BEHIND_FRACTION = 0.25  # real-time: an agent that sent fewer estimates than this share of rounds
#: real-time: an agent that took catch-up steps (several steps of h in one wake-up, because
#: it woke late) on this share of its ticks did not keep up. Measured: a run that held 200 Hz
#: took none to a few percent; one on a busy machine 60-80 % (tail 1.63, the simulator 0.106).
CATCHUP_SHARE = 0.10


def catchup_warnings(sc: Scenario, summary: dict) -> list[str]:
    """After a real-time run: agents whose ticks were mostly late, from the lateness their
    statuses report (``lateness[agent]``: ``ticks``, ``catchup_steps``, ``p50`` [s])."""
    if summary.get("clock") != "real-time":
        return []
    behind: list[tuple[int, float, float]] = []
    for agent, lat in sorted((summary.get("lateness") or {}).items(), key=lambda kv: int(kv[0])):
        ticks, steps = (lat or {}).get("ticks"), (lat or {}).get("catchup_steps")
        if not isinstance(ticks, int | float) or not isinstance(steps, int | float) or ticks <= 0:
            continue
        if steps / ticks >= CATCHUP_SHARE:
            behind.append((int(agent), steps / ticks, float(lat.get("p50") or 0.0)))
    if not behind:
        return []
    shares = [b[1] for b in behind]
    p50 = [b[2] for b in behind]
    who = _agents([b[0] for b in behind])
    share = _span_of([f"{x:.0%}" for x in (min(shares), max(shares))])
    late = _span_of([_seconds(x) for x in (min(p50), max(p50))])
    their = "their" if len(behind) > 1 else "its"
    return [f"the run fell behind real time: {who} took catch-up steps on {share} of {their} "
            f"ticks (tick lateness p50 {late} at h = {_seconds(sc.run.dt)}): this machine did "
            "not keep up with h, so the run is not the scenario's and its tail error says "
            "little about the law; use a larger run.dt, fewer agents, a quieter machine or the "
            "lock-step clock"]


def _span_of(ends: list[str]) -> str:
    """``["60%", "80%"]`` -> ``"60-80%"``; equal ends once."""
    lo, hi = ends
    if lo == hi:
        return lo
    unit = next((u for u in ("%", " ms", " s") if lo.endswith(u) and hi.endswith(u)), "")
    return f"{lo.removesuffix(unit)}-{hi}" if unit else f"{lo} to {hi}"


def _seconds(v: float) -> str:
    return f"{v * 1e3:.3g} ms" if v < 1.0 else f"{v:.3g} s"


def _agents(ids: list[int]) -> str:
    if len(ids) == 1:
        return f"agent {ids[0]}"
    if ids == list(range(ids[0], ids[-1] + 1)):
        return f"agents {ids[0]}-{ids[-1]}"
    return f"agents {', '.join(map(str, ids))}"


def behind_warnings(sc: Scenario, summary: dict) -> list[str]:
    """After a real-time run: agents that sent far fewer estimates (``messages`` per agent,
    ``est_out``) than the run had rounds, and agents that took catch-up steps on many of
    their ticks (:func:`catchup_warnings`). Agents that a scenario event stops (leave, crash,
    freeze) or that were restarted are not judged on their estimates: they send fewer by
    design."""
    rounds = summary.get("rounds") or 0
    if summary.get("clock") != "real-time" or rounds <= 0:
        return []
    stopped = {a for ev in sc.events if ev.kind in ("leave", "crash", "freeze") for a in ev.agents}
    stopped |= {int(a) for a in (summary.get("restarts") or {})}
    slow = []
    for agent, m in sorted((summary.get("messages") or {}).items(), key=lambda kv: int(kv[0])):
        sent = m.get("est_out") if isinstance(m, dict) else None
        if int(agent) not in stopped and isinstance(sent, int) and sent < BEHIND_FRACTION * rounds:
            slow.append(f"agent {agent} sent {sent} estimates in {rounds} rounds")
    out = catchup_warnings(sc, summary)
    if not slow:
        return out
    return [f"the run fell far behind real time ({'; '.join(slow)}): this machine did not keep "
            f"up with h = {sc.run.dt:g} s, so the run is not the scenario's; use a larger "
            "run.dt, fewer agents or the lock-step clock", *out]


#: real-time: a membership or network event carried out this long after its time [s] makes
#: the phases around it another run than the scenario's.
LATE_EVENT_S = 0.5


def late_events(summary: dict) -> list[tuple[dict, float]]:
    """A real-time run's events carried out more than LATE_EVENT_S after their time, each
    with when it was begun [s]: ``t_begun`` for a network event (its ``t_enacted`` is when it
    took effect, a restarted router accepting seconds later by nature), else ``t_enacted``."""
    if summary.get("clock") != "real-time":
        return []
    out = []
    for ev in summary.get("events") or []:
        t = ev.get("t_begun", ev.get("t_enacted"))
        if isinstance(t, (int, float)) and t - ev["t"] > LATE_EVENT_S:
            out.append((ev, float(t)))
    return out


def late_event_warnings(sc: Scenario, summary: dict) -> list[str]:
    """After a real-time run: the events of :func:`late_events`. Seen under two CPU-bound
    processes on 2 cores: a heal enacted 4.8 s late, so the phase after it was judged 0.2 s
    after the heal."""
    late = [f"{ev['kind']} of {ev.get('agents')} at {t:.2f} s, {t - ev['t']:.2f} s late"
            for ev, t in late_events(summary)]
    if not late:
        return []
    return [f"events were enacted late ({'; '.join(late)}): the supervisor did not keep up "
            "with real time, so the phases around them are not the scenario's"]
