"""Comparing two run directories (``dat-mesh compare``): how far apart are two trajectories?

The use is the oracle check: a networked lock-step run against the reference simulator
should agree to round-off. Rows are aligned by (round, agent); when the two runs number
their rounds differently (another step, another recording stride) they are aligned by the
time of each round instead. The answer is the max |difference| per column family (x, z,
the observer columns, ...) overall and per agent, plus an overlay and difference figure.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from dat_mesh.errors import DatMeshError
from dat_mesh.results.report import (
    VEC_COLUMN,
    Run,
    agent_colors,
    decimate,
    envelope,
    load_run,
    new_figure,
)

OBSERVER_FAMILIES = ("dhat", "deltahat", "xhat")
_ORDER = ("x", "z", *OBSERVER_FAMILIES, "phi", "target", "err", "u", "d", "pos")
_T_TOL = 1e-9  # s: two rounds are the same instant when their times agree to this


def _families(run: Run) -> dict[str, list[str]]:
    """Compared columns grouped by family (``x`` -> ``x_0, x_1``; ``err`` alone)."""
    fams: dict[str, list[str]] = {}
    for c in run.cols:
        m = VEC_COLUMN.match(c)
        if m:
            fams.setdefault(m["fam"], []).append(c)
        elif c == "err":
            fams["err"] = [c]
    rank = {f: j for j, f in enumerate(_ORDER)}
    return {f: sorted(fams[f], key=lambda n: int(n.rsplit("_", 1)[1]) if "_" in n else 0)
            for f in sorted(fams, key=lambda f: (rank.get(f, len(rank)), f))}


def _align(a: Run, b: Run) -> tuple[np.ndarray, np.ndarray, str]:
    """Row indices (ia, ib) of the instants both runs recorded, and how they were matched."""
    common, ia, ib = np.intersect1d(a.rounds, b.rounds, return_indices=True)
    if common.size:
        dt = np.abs(a.t[ia] - b.t[ib])
        if np.all(dt <= _T_TOL * np.maximum(1.0, np.abs(a.t[ia]))):
            return ia, ib, "round"
    # different round numbering: match the instants themselves
    ka = np.round(a.t / _T_TOL).astype(np.int64)
    kb = np.round(b.t / _T_TOL).astype(np.int64)
    _, ia, ib = np.intersect1d(ka, kb, return_indices=True)
    if ia.size == 0:
        raise DatMeshError(
            f"{a.path} (t {a.t[0]:g}..{a.t[-1]:g} s, {a.t.size} rounds) and {b.path} "
            f"(t {b.t[0]:g}..{b.t[-1]:g} s, {b.t.size} rounds) share no round and no instant")
    return ia, ib, "t"


def _max_at(d: np.ndarray) -> tuple[float, int, int]:
    """Max of a (R, N) array ignoring NaN, with its (row, agent) position; NaN if empty."""
    fin = np.isfinite(d)
    if not fin.any():
        return math.nan, -1, -1
    flat = int(np.argmax(np.where(fin, d, -np.inf)))
    r, i = divmod(flat, d.shape[1])
    return float(d[r, i]), r, i


def _json_float(v: float) -> float | None:
    return v if math.isfinite(v) else None


def compare_runs(dir_a: Path | str, dir_b: Path | str, *, out_dir: Path | str | None = None,
                 plot: bool = True) -> dict[str, Any]:
    """Max |a - b| per column family, overall and per agent, and the figure ``compare.png``
    in ``out_dir`` (default ``dir_b/compare_<name of dir_a>/``).

    Rows present in both runs are compared; a value NaN in one run only is counted in
    ``nan_mismatch``. Raises :class:`DatMeshError` when a directory lacks its files, the
    agent sets differ, the x columns differ in dimension, or the runs share no instant.
    """
    a, b = load_run(dir_a), load_run(dir_b)
    if not np.array_equal(a.agents, b.agents):
        raise DatMeshError(f"agent sets differ: {a.path} has agents {a.agents.tolist()}, "
                           f"{b.path} has {b.agents.tolist()}")
    if a.dim != b.dim:
        raise DatMeshError(f"state dimensions differ: {a.path} has x_0..x_{a.dim - 1}, "
                           f"{b.path} has x_0..x_{b.dim - 1}")
    ia, ib, how = _align(a, b)
    both = a.present[ia] & b.present[ib]  # (R', N)
    fa, fb = _families(a), _families(b)
    families: dict[str, dict[str, Any]] = {}
    diffs: dict[str, np.ndarray] = {}
    t = a.t[ia]
    for fam, cols in fa.items():
        if fam not in fb or fb[fam] != cols:
            continue
        d = np.zeros(both.shape)
        nan_mismatch = 0
        for c in cols:
            va, vb = a.cols[c][ia], b.cols[c][ib]
            na, nb = np.isnan(va), np.isnan(vb)
            nan_mismatch += int(((na ^ nb) & both).sum())
            dc = np.abs(va - vb)
            dc[na & nb] = 0.0  # NaN in both (an agent out of the network) agrees
            d = np.fmax(d, dc)  # fmax: a one-sided NaN does not hide the other columns
        d[~both] = np.nan
        diffs[fam] = d
        mx, r, i = _max_at(d)
        per_agent = {}
        for j, ag in enumerate(a.agents):
            m, _, _ = _max_at(d[:, j : j + 1])
            per_agent[str(int(ag))] = _json_float(m)
        families[fam] = {
            "columns": cols,
            "max_abs_diff": _json_float(mx),
            "at": None if r < 0 or not mx > 0 else {"t": float(t[r]), "round": int(a.rounds[ia][r]),
                                      "agent": int(a.agents[i])},
            "per_agent": per_agent,
            "nan_mismatch": nan_mismatch,
        }
    live_mismatch = 0
    if "live" in a.cols and "live" in b.cols:
        live_mismatch = int(((a.live[ia] != b.live[ib]) & both).sum())
    out = Path(out_dir) if out_dir is not None else b.path / f"compare_{a.path.resolve().name}"
    res: dict[str, Any] = {
        "a": str(a.path),
        "b": str(b.path),
        "scenario_a": a.summary.get("scenario"),
        "scenario_b": b.summary.get("scenario"),
        "aligned_by": how,
        "rounds": int(ia.size),
        "rows": int(both.sum()),
        "rows_a": a.n_rows,
        "rows_b": b.n_rows,
        "agents": [int(x) for x in a.agents],
        "families": families,
        "max_abs_diff": {f: v["max_abs_diff"] for f, v in families.items()},
        "live_mismatch": live_mismatch,
        "only_in_a": sorted(set(fa) - set(fb)),
        "only_in_b": sorted(set(fb) - set(fa)),
        "out_dir": None,
        "figures": [],
        "warnings": _length_warnings(a, b, ia),
    }
    if plot:
        out.mkdir(parents=True, exist_ok=True)
        res["out_dir"] = str(out)
        res["figures"] = [str(_plot(a, b, ia, ib, diffs, res, out))]
    return res


def _length_warnings(a: Run, b: Run, ia: np.ndarray) -> list[str]:
    """Two runs of different lengths are compared over the instants both recorded; say so,
    with what each covers, rather than let the overlap pass for the whole."""
    if a.t.size == b.t.size and ia.size == a.t.size:
        return []
    t = a.t[ia]

    def span(r: Run) -> str:
        return f"t = {r.t[0]:g}..{r.t[-1]:g} s, {r.t.size} rounds"

    return [f"the runs differ in length ({a.path.name}: {span(a)}; {b.path.name}: {span(b)}): "
            f"compared over the {ia.size} rounds both recorded, t = {t[0]:g}..{t[-1]:g} s, only"]


def _plot(a: Run, b: Run, ia: np.ndarray, ib: np.ndarray, diffs: dict[str, np.ndarray],
          res: dict[str, Any], out: Path) -> Path:
    """Overlay of x (a solid, b dashed) per axis, then |x_a - x_b| and the observer
    differences per agent on log axes."""
    t = a.t[ia]
    p = a.dim
    obs = [f for f in OBSERVER_FAMILIES if f in diffs]
    rows = p + 1 + (1 if obs else 0)
    fig, axes = new_figure(rows, 1, size=(8.0, 2.8 * rows + 0.6))
    colors = agent_colors(a.agents.size)
    for k in range(p):
        ax = axes[k, 0]
        for i, ag in enumerate(a.agents):
            ax.plot(*decimate(t, a.cols[f"x_{k}"][ia, i]), color=colors[i], lw=1.2,
                    label=f"$x_{{{ag}}}$")
            ax.plot(*decimate(t, b.cols[f"x_{k}"][ib, i]), color=colors[i], lw=1.2, ls="--",
                    alpha=0.8)
        ax.plot([], [], color="0.3", label="a (solid)")
        ax.plot([], [], color="0.3", ls="--", label="b (dashed)")
        ax.set_ylabel(f"$x_{{i,{k}}}$" if p > 1 else "$x_i$")
        ax.grid(True, alpha=0.3)
        ax.legend(ncol=4, fontsize=7.5, loc="best", framealpha=0.85)
    panels = [("x", ["x"])] + ([("observer", obs)] if obs else [])
    for j, (name, fams) in enumerate(panels):
        ax = axes[p + j, 0]
        d = np.fmax.reduce([diffs[f] for f in fams]) if len(fams) > 1 else diffs[fams[0]]
        for i in range(a.agents.size):
            te, ee, _ = envelope(t, d[:, i])
            ax.plot(te, np.where(ee > 0, ee, np.nan), color=colors[i], lw=1.0)
        mx = max((res["max_abs_diff"][f] or 0.0) for f in fams)
        label = name if name == "x" else "/".join(fams)
        ax.set_yscale("log")
        if not mx > 0:
            ax.set_ylim(1e-18, 1.0)
        ax.text(0.01, 0.95, f"max |{label}_a - {label}_b| = {mx:.3g}", transform=ax.transAxes,
                va="top", fontsize=8, bbox={"facecolor": "white", "alpha": 0.8, "lw": 0})
        ax.set_ylabel(f"|Δ {label}|")
        ax.grid(True, alpha=0.3)
    if t.size > 1:
        axes[-1, 0].set_xlim(t[0], t[-1])  # shared x: limits every panel
    axes[-1, 0].set_xlabel("t [s]")
    axes[0, 0].set_title(f"{a.path.name} (a) vs {b.path.name} (b), aligned by "
                         f"{res['aligned_by']}")
    path = out / "compare.png"
    fig.savefig(path, dpi=120)
    return path


__all__ = ["OBSERVER_FAMILIES", "compare_runs"]
