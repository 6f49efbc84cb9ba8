"""Injections made with ``dat-mesh inject`` during a networked run, found in what the agents
applied: windows of nonzero control input d that no scenario injection explains. The summary
lists them (``adhoc_injections``) and the report shades them; both read this module."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

ADHOC_MARGIN = 0.3  # s past a scenario window during which an agent may still apply its last sample
ADHOC_GAP = 0.3  # s: samples closer than this belong to one ad-hoc injection


def agents_of(v: object) -> list[int]:
    """The agent ids in a summary field (one id or a list of them; anything else: none)."""
    if isinstance(v, int | float):
        return [int(v)]
    if isinstance(v, list | tuple):
        return [int(a) for a in v if isinstance(a, int | float)]
    return []


def scenario_mask(t: np.ndarray, agents: np.ndarray, injections: Sequence[object]) -> np.ndarray:
    """(R, N): rows inside a scenario injection's window (plus ADHOC_MARGIN) for its targets;
    ``injections`` as summary.json lists them (targets 1-based, "all" or a random draw: any)."""
    mask = np.zeros((t.size, agents.size), bool)
    for inj in injections:
        if not isinstance(inj, dict):
            continue
        start = float(inj["start"]) if isinstance(inj.get("start"), int | float) else -math.inf
        stop = float(inj["stop"]) if isinstance(inj.get("stop"), int | float) else math.inf
        rows = (t >= start) & (t < stop + ADHOC_MARGIN)
        tg = inj.get("targets")
        cols = (np.isin(agents, agents_of(tg)) if isinstance(tg, list)
                else np.ones(agents.size, bool))
        mask |= rows[:, None] & cols[None, :]
    return mask


def spans(t: np.ndarray, on: np.ndarray) -> list[tuple[float, float]]:
    """Maximal [t0, t1] over which ``on`` holds, bridging gaps shorter than ADHOC_GAP."""
    idx = np.flatnonzero(on)
    if idx.size == 0:
        return []
    cut = np.flatnonzero(np.diff(t[idx]) > ADHOC_GAP)
    starts = np.r_[idx[0], idx[cut + 1]]
    stops = np.r_[idx[cut], idx[-1]]
    return [(float(t[a]), float(t[b])) for a, b in zip(starts, stops, strict=True) if b > a]


def adhoc_windows(t: np.ndarray, agents: np.ndarray, d: np.ndarray, present: np.ndarray,
                  injections: Sequence[object]) -> list[dict]:
    """The windows in which agents applied a nonzero d (``d``: (R, N, p), ``present``: (R, N)
    rows the agent has) outside every scenario injection: ``{"agents", "start", "stop",
    "rounds"}`` (1-based agents injected together share one window; ``rounds``: the rounds in
    it with a nonzero d applied, over those agents)."""
    if t.size == 0:
        return []
    active = np.any(np.nan_to_num(d) != 0.0, axis=2) & present
    active &= ~scenario_mask(t, agents, injections)
    found = [span + (int(agents[j]),) for j in range(agents.size)
             for span in spans(t, active[:, j])]
    groups: list[tuple[list[float], list[int]]] = []  # ([start, stop], agents)
    for t0, t1, a in sorted(found):
        g = next((g for g in groups if abs(g[0][0] - t0) <= ADHOC_GAP
                  and abs(g[0][1] - t1) <= ADHOC_GAP), None)
        if g is None:
            groups.append(([t0, t1], [a]))
        else:
            g[0][1] = max(g[0][1], t1)
            g[1].append(a)
    out = []
    for (t0, t1), ags in groups:
        rows = (t >= t0) & (t <= t1)
        cols = np.isin(agents, ags)
        out.append({"agents": sorted(ags), "start": t0, "stop": t1,
                    "rounds": int(active[np.ix_(rows, cols)].sum())})
    return out
