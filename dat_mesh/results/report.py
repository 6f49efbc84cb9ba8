"""Figures and a one-page HTML report of a run directory (``dat-mesh report``).

Works from the two files every run writes, ``summary.json`` and ``trajectory.csv``, so a
simulated run and a networked run are reported the same way. The figures follow Section V of
the paper: state evolution with the target dashed black (Figs. 3, 4, 6, 7, 8), disturbance
against its estimate (Fig. 5), observer estimation errors (Fig. 9), tracking errors, and for
planar formations the UGV/UAV trajectories (Figs. 11, 13) and per-axis errors (Figs. 12, 14).
Membership events and finite injection windows are shaded, and so are injections made with
``dat-mesh inject`` during a run (nonzero d that no scenario injection explains).

Figures are drawn on :class:`matplotlib.figure.Figure` with an explicit Agg canvas: no pyplot,
no global backend switch, so importing this module never changes anyone else's matplotlib.
Long runs are decimated per line (min/max per bucket) to about :data:`MAX_POINTS` points.
"""

from __future__ import annotations

import csv
import html
import json
import math
import re
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dat_mesh.errors import DatMeshError
from dat_mesh.results import output
from dat_mesh.results.adhoc import adhoc_windows, agents_of
from dat_mesh.spec.metrics import INTERRUPTED, phase_outcome, summary_outcome

if TYPE_CHECKING:  # matplotlib is loaded when a figure is drawn: every CLI call imports this
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

MAX_POINTS = 5000
"""Points per plotted line after decimation (min/max per bucket keeps the envelope)."""

FORMATS = ("png", "svg", "pdf")
DPI = 120
_META = ("round", "t", "agent", "live", "running")
VEC_COLUMN = re.compile(r"^(?P<fam>[a-z]+)_(?P<k>\d+)$")
_OUT_KINDS = ("leave", "crash", "freeze", "partition")
_BACK_KINDS = ("rejoin", "heal")


# ------------------------------------------------------------------------------ loading
@dataclass(frozen=True)
class Run:
    """A run directory pivoted to arrays: one row per recorded round, one column per agent.

    ``cols[name]`` is (R, N) with NaN where the (round, agent) row is absent; ``present`` says
    which rows the CSV had. Agents are the 1-based ids found in the CSV, ascending.
    """

    path: Path
    summary: dict[str, Any]
    rounds: np.ndarray  # (R,) int
    t: np.ndarray  # (R,) s
    agents: np.ndarray  # (N,) int, 1-based
    cols: dict[str, np.ndarray]  # name -> (R, N)
    present: np.ndarray  # (R, N) bool
    n_rows: int

    @property
    def dim(self) -> int:
        return len(self.family("x"))

    def family(self, fam: str) -> list[str]:
        """Column names ``fam_0 .. fam_{p-1}`` present in the trajectory, in k order."""
        ks = sorted(int(m["k"]) for c in self.cols if (m := VEC_COLUMN.match(c)) and m["fam"] == fam)
        return [f"{fam}_{k}" for k in ks]

    def has(self, fam: str) -> bool:
        return bool(self.family(fam))

    def vec(self, fam: str) -> np.ndarray:
        """The family stacked over dimensions: (R, N, p)."""
        names = self.family(fam)
        if not names:
            raise DatMeshError(f"{self.path}: trajectory has no {fam}_<k> columns")
        return np.stack([self.cols[n] for n in names], axis=-1)

    @property
    def live(self) -> np.ndarray:
        """(R, N) bool; a run without a live column counts every present row as live."""
        if "live" in self.cols:
            return np.nan_to_num(self.cols["live"]) > 0.5
        return self.present.copy()

    def __repr__(self) -> str:
        return (f"Run({str(self.path)!r}, scenario={self.summary.get('scenario')!r}, "
                f"rounds={self.rounds.size}, agents={self.agents.tolist()}, dim={self.dim})")


def _read_csv(path: Path) -> tuple[list[str], np.ndarray]:
    """Header and (rows, cols) data; the fast C reader first, the NaN-tolerant one if needed."""
    with path.open(newline="") as f:
        try:
            header = next(csv.reader(f))
        except StopIteration:
            raise DatMeshError(f"{path} is empty: expected a header line") from None
    try:
        data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    except ValueError:
        # empty cells (a networked run may leave some) defeat loadtxt; genfromtxt reads them
        # as NaN but is ~6x slower, so it is only the fallback
        cols = output.read_trajectory(path)
        data = np.column_stack([cols[h] for h in header]) if cols else np.empty((0, 0))
    if data.size and data.shape[1] != len(header):
        raise DatMeshError(f"{path}: rows have {data.shape[1]} fields, header has {len(header)}")
    return header, data


def load_run(run_dir: Path | str) -> Run:
    """Read ``summary.json`` and ``trajectory.csv`` of a run directory into a :class:`Run`."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise DatMeshError(f"run directory {str(run_dir)!r} does not exist")
    spath, tpath = run_dir / "summary.json", run_dir / "trajectory.csv"
    for p in (spath, tpath):
        if not p.is_file():
            raise DatMeshError(f"{run_dir} has no {p.name}: expected a run directory written "
                               "by 'dat-mesh simulate' or 'dat-mesh run'")
    try:
        summary = json.loads(spath.read_text())
    except json.JSONDecodeError as e:
        raise DatMeshError(f"{spath} is not valid JSON ({e})") from e
    if not isinstance(summary, dict):
        raise DatMeshError(f"{spath} holds a {type(summary).__name__}, expected an object")
    header, data = _read_csv(tpath)
    missing = [c for c in ("round", "t", "agent", "x_0") if c not in header]
    if missing:
        raise DatMeshError(f"{tpath} lacks columns {missing}; header is {header}")
    if data.shape[0] == 0:
        raise DatMeshError(f"{tpath} has a header but no rows")
    col = {h: data[:, j] for j, h in enumerate(header)}
    # pivot the long form (one row per agent per round) to (R, N) by searchsorted: rows may
    # be missing or out of order in a networked run, so no reshape is assumed
    rounds = np.unique(col["round"]).astype(int)
    agents = np.unique(col["agent"]).astype(int)
    ri = np.searchsorted(rounds, col["round"].astype(int))
    ai = np.searchsorted(agents, col["agent"].astype(int))
    R, N = rounds.size, agents.size
    t = np.full(R, np.nan)
    t[ri] = col["t"]
    present = np.zeros((R, N), bool)
    present[ri, ai] = True
    cols: dict[str, np.ndarray] = {}
    for h in header:
        if h in ("round", "t", "agent"):
            continue
        a = np.full((R, N), np.nan)
        a[ri, ai] = col[h]
        cols[h] = a
    return Run(run_dir, summary, rounds, t, agents, cols, present, int(data.shape[0]))


# ------------------------------------------------------------------------------ decimation
def decimate(t: np.ndarray, y: np.ndarray, max_points: int = MAX_POINTS
             ) -> tuple[np.ndarray, np.ndarray]:
    """At most ``max_points`` samples of the line (t, y): the min and the max of each bucket,
    in time order, so spikes and the envelope survive. NaN gaps stay gaps."""
    n = t.size
    if n <= max_points:
        return t, y
    nb = max(1, max_points // 2)
    s = math.ceil(n / nb)
    nb = math.ceil(n / s)
    flat = np.full(nb * s, np.nan)
    flat[:n] = y
    yp = flat.reshape(nb, s)
    fin = np.isfinite(yp)
    lo = np.where(fin, yp, np.inf).argmin(axis=1)
    hi = np.where(fin, yp, -np.inf).argmax(axis=1)
    base = np.arange(nb) * s
    idx = np.stack([base + np.minimum(lo, hi), base + np.maximum(lo, hi)], axis=1).reshape(-1)
    idx = np.minimum(idx, n - 1)
    yy = y[idx].astype(float)
    yy[np.repeat(~fin.any(axis=1), 2)] = np.nan
    return t[idx], yy


def envelope(t: np.ndarray, y: np.ndarray, max_points: int = MAX_POINTS // 4
             ) -> tuple[np.ndarray, np.ndarray, int]:
    """The upper envelope of (t, y): the max of each bucket at the bucket's first time, and
    the bucket size (1 when the line is short enough to draw as is). For chattering errors on
    a log axis, where the min of a bucket is meaningless noise near zero."""
    n = t.size
    if n <= max_points:
        return t, y, 1
    s = math.ceil(n / max_points)
    nb = math.ceil(n / s)
    flat = np.full(nb * s, np.nan)
    flat[:n] = y
    yp = flat.reshape(nb, s)
    fin = np.isfinite(yp)
    top = np.where(fin, yp, -np.inf).max(axis=1)
    top[~fin.any(axis=1)] = np.nan
    return t[::s][:nb], top, s


def _stride(n: int, max_points: int = MAX_POINTS) -> slice:
    """A stride for curves whose coordinates must stay paired (planar trajectories)."""
    return slice(None, None, max(1, math.ceil(n / max_points)))


# ------------------------------------------------------------------------------ bands
@dataclass(frozen=True)
class Band:
    """A shaded time window: an agent out of the network, or an injection active."""

    start: float
    stop: float
    kind: str  # "membership" | "injection"
    label: str


def membership_bands(summary: dict, t_end: float) -> list[Band]:
    """Windows during which an agent is out: from ``summary["events"]`` (leave/crash/freeze/
    partition until rejoin/heal or the end) if present, else from the agents missing in
    each of ``summary["phases"]``. Agents out over the same window share one band."""
    spans: list[tuple[float, float, int, str]] = []
    events = summary.get("events")
    if isinstance(events, list) and events:
        opened: dict[int, tuple[float, str]] = {}
        evs = [e for e in events if isinstance(e, dict) and isinstance(e.get("t"), int | float)]
        for ev in sorted(evs, key=lambda e: float(e["t"])):
            kind = str(ev.get("kind", ""))
            for a in agents_of(ev.get("agents", ev.get("agent"))):
                if kind in _OUT_KINDS and a not in opened:
                    opened[a] = (float(ev["t"]), kind)
                elif kind in _BACK_KINDS and a in opened:
                    t0, k0 = opened.pop(a)
                    spans.append((t0, float(ev["t"]), a, k0))
        spans += [(t0, t_end, a, k0) for a, (t0, k0) in opened.items()]
    else:
        phases = [p for p in summary.get("phases") or [] if isinstance(p, dict)]
        n = summary.get("agents")
        everyone = set(range(1, int(n) + 1)) if isinstance(n, int) else set()
        for p in phases:
            everyone |= set(agents_of(p.get("live")))
        current: dict[int, float] = {}
        steps: list[tuple[float, set[int]]] = [
            (float(p["start"]), set(agents_of(p.get("live")))) for p in phases
            if isinstance(p.get("start"), int | float)]
        for t_here, live in steps + [(t_end, everyone)]:
            for a in sorted(everyone):
                if a not in live and a not in current:
                    current[a] = t_here
                elif a in live and a in current:
                    spans.append((current.pop(a), t_here, a, "out"))
    groups: dict[tuple[float, float, str], list[int]] = {}
    for t0, t1, a, k in spans:
        groups.setdefault((t0, t1, k), []).append(a)
    out = []
    for (t0, t1, k), ags in sorted(groups.items()):
        who = f"agent {ags[0]}" if len(ags) == 1 else "agents " + ",".join(map(str, sorted(ags)))
        out.append(Band(t0, t1, "membership", f"{who} out" + ("" if k == "out" else f" ({k})")))
    return out


def injection_bands(summary: dict, t0: float, t_end: float) -> tuple[list[Band], list[str]]:
    """Finite injection windows to shade, and the injections active over the whole run
    (shading those would tint the whole plot, so they are named in the title instead)."""
    bands: list[Band] = []
    whole: list[str] = []
    for inj in summary.get("injections") or []:
        if not isinstance(inj, dict):
            continue
        start = inj.get("start")
        stop = inj.get("stop")
        start = float(start) if isinstance(start, int | float) else t0
        stop = float(stop) if isinstance(stop, int | float) and math.isfinite(stop) else t_end
        tg = inj.get("targets", "all")
        tg = ",".join(map(str, tg)) if isinstance(tg, list) else str(tg)
        label = f"{inj.get('kind', 'injection')} on {tg}"
        if start <= t0 and stop >= t_end:
            whole.append(label)
        elif stop > start:
            bands.append(Band(start, min(stop, t_end), "injection", label))
    return bands, whole


def adhoc_bands(run: Run, summary: dict) -> list[Band]:
    """Windows in which an agent applied a nonzero d that no scenario injection explains:
    injections made with ``dat-mesh inject`` during the run (:mod:`dat_mesh.results.adhoc`).
    Only for networked runs whose summary lists the scenario's injections (a simulation has
    none)."""
    if summary.get("mode") != "run" or "injections" not in summary:
        return []
    if not run.has("d") or run.t.size == 0:
        return []
    return [Band(w["start"], w["stop"], "adhoc",
                 f"dat-mesh inject on {','.join(map(str, w['agents']))}")
            for w in adhoc_windows(run.t, run.agents, run.vec("d"), run.present,
                                   summary.get("injections") or [])]


def event_times(summary: dict) -> list[float]:
    """Interior phase boundaries and event times: where the dotted vertical lines go."""
    ts = {float(p["start"]) for p in summary.get("phases") or []
          if isinstance(p, dict) and isinstance(p.get("start"), int | float)}
    ts |= {float(e["t"]) for e in summary.get("events") or []
           if isinstance(e, dict) and isinstance(e.get("t"), int | float)}
    return sorted(ts)


# ------------------------------------------------------------------------------ drawing
_BAND_STYLE: dict[str, dict[str, Any]] = {"membership": {"color": "0.5", "alpha": 0.18},
               "injection": {"color": "tab:red", "alpha": 0.10},
               "adhoc": {"color": "tab:purple", "alpha": 0.14}}


@dataclass
class _Ctx:
    """What every figure needs, computed once per report."""

    run: Run
    bands: list[Band]
    lines: list[float]
    whole_injections: list[str]
    colors: list[Any]
    title: str
    t_span: tuple[float, float]
    formats: tuple[str, ...]
    out_dir: Path
    written: dict[str, list[Path]] = field(default_factory=dict)


def agent_colors(n: int) -> list[Any]:
    from matplotlib import colormaps

    cmap = colormaps["tab10"] if n <= 10 else colormaps["viridis"]
    return [cmap(i if n <= 10 else i / max(1, n - 1)) for i in range(n)]


def new_figure(nrows: int = 1, ncols: int = 1, *, size: tuple[float, float] = (8.0, 4.2),
            sharex: bool = True) -> tuple[Figure, np.ndarray]:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, layout="constrained")
    FigureCanvasAgg(fig)  # the explicit Agg canvas: headless, no pyplot state
    axes = fig.subplots(nrows, ncols, sharex=sharex, squeeze=False)
    return fig, axes


def _save(ctx: _Ctx, fig: Figure, stem: str) -> None:
    paths = []
    for fmt in ctx.formats:
        p = ctx.out_dir / f"{stem}.{fmt}"
        fig.savefig(p, dpi=DPI)
        paths.append(p)
    ctx.written[stem] = paths


def _decorate_time(ctx: _Ctx, ax: Axes, *, legend: bool = True, ncol: int = 4) -> None:
    """Shading, event lines, grid, limits and legend of a time-axis panel."""
    seen: set[str] = set()
    for b in ctx.bands:
        lab = b.label if b.label not in seen else None
        seen.add(b.label)
        ax.axvspan(b.start, b.stop, lw=0, label=lab, zorder=0, **_BAND_STYLE[b.kind])
    for tl in ctx.lines:
        if ctx.t_span[0] < tl < ctx.t_span[1]:
            ax.axvline(tl, color="0.35", lw=0.8, ls=":", zorder=1)
    ax.set_xlim(*ctx.t_span)
    ax.grid(True, alpha=0.3)
    if legend:
        ax.legend(ncol=ncol, fontsize=7.5, loc="best", framealpha=0.85)


def _line(ax: Axes, t: np.ndarray, y: np.ndarray, **kw: Any) -> None:
    tt, yy = decimate(t, y)
    ax.plot(tt, yy, **kw)


def _logline(ax: Axes, t: np.ndarray, y: np.ndarray, **kw: Any) -> None:
    """|y| on a log axis; zeros (exact agreement) are left out rather than clipped."""
    a = np.abs(y)
    _line(ax, t, np.where(a > 0, a, np.nan), **kw)


def _finish_log(ax: Axes) -> None:
    ax.set_yscale("log")
    lo, hi = ax.dataLim.y0, ax.dataLim.y1
    if not (np.isfinite(lo) and np.isfinite(hi) and hi > 0):
        ax.set_ylim(1e-16, 1.0)


def _target_series(target: np.ndarray, live: np.ndarray) -> list[np.ndarray]:
    """The distinct centroid curves among the agents' target columns (R, N): one curve while
    the live graph is connected, one per component when it is not."""
    out: list[np.ndarray] = []
    masked = [np.where(live[:, i] & np.isfinite(target[:, i]), target[:, i], np.nan)
              for i in range(target.shape[1])]
    for i, yi in enumerate(masked):
        yi = yi.copy()
        for yj in masked[:i]:
            same = np.isfinite(yj) & (np.abs(yi - yj) <= 1e-9 * (1.0 + np.abs(yj)))
            yi[same] = np.nan
        if np.isfinite(yi).any():
            out.append(yi)
    return out


def _ax_label(fam: str, k: int, p: int) -> str:
    sub = "i" if p == 1 else f"i,{k}"
    return {"x": f"$x_{{{sub}}}(t)$", "e": f"$e_{{{sub}}}(t)$"}.get(fam, fam)


def fig_states(ctx: _Ctx) -> None:
    """x_i(t) per agent with the target dashed black (Figs. 3, 4, 6, 7, 8)."""
    r = ctx.run
    X, live = r.vec("x"), r.live
    T = r.vec("target") if r.has("target") else None
    p = X.shape[2]
    fig, axes = new_figure(p, 1, size=(8.0, 3.6 * p + 0.6))
    for k in range(p):
        ax = axes[k, 0]
        for i, a in enumerate(r.agents):
            y = X[:, i, k]
            _line(ax, r.t, np.where(live[:, i], y, np.nan), color=ctx.colors[i], lw=1.1,
                  label=f"$x_{{{a}}}$")
            if not live[:, i].all():
                # an agent out of the network keeps its own (frozen) state: faded, dotted
                _line(ax, r.t, np.where(live[:, i], np.nan, y), color=ctx.colors[i], lw=0.9,
                      ls=":", alpha=0.6)
        if T is not None:
            for j, y in enumerate(_target_series(T[:, :, k], live)):
                _line(ax, r.t, y, color="black", ls="--", lw=1.8,
                      label=r"$\bar\phi(t)$" if j == 0 else None)
        ax.set_ylabel(_ax_label("x", k, p))
        _decorate_time(ctx, ax, legend=(k == 0))
    axes[-1, 0].set_xlabel("t [s]")
    axes[0, 0].set_title(f"{ctx.title}: state evolution")
    _save(ctx, fig, "states")


def fig_error(ctx: _Ctx) -> None:
    """Tracking error |x_i - target_i| (inf-norm over axes) per agent, log axis."""
    r = ctx.run
    if "err" in r.cols:
        E = r.cols["err"]
    else:
        E = np.where(r.live, np.abs(r.vec("x") - r.vec("target")).max(axis=-1), np.nan)
    fig, axes = new_figure()
    ax = axes[0, 0]
    bucket = 1
    for i, a in enumerate(r.agents):
        # the sign law chatters at the step rate: min/max buckets would fill the log axis
        # down to round-off, so long runs draw the upper envelope
        te, ee, bucket = envelope(r.t, np.abs(E[:, i]))
        ax.plot(te, np.where(ee > 0, ee, np.nan), color=ctx.colors[i], lw=1.0,
                label=f"agent {a}")
    if bucket > 1:
        ax.text(0.01, 0.01, f"upper envelope over {bucket}-sample buckets", fontsize=7,
                color="0.4", transform=ax.transAxes, va="bottom")
    bound = r.summary.get("error_bound")
    if isinstance(bound, int | float):
        ax.axhline(bound, color="tab:red", ls="--", lw=1.0, label=f"bound {bound:g}")
    _finish_log(ax)
    ax.set_ylabel(r"$|x_i(t) - \bar\phi(t)|$")
    ax.set_xlabel("t [s]")
    ax.set_title(f"{ctx.title}: tracking error")
    _decorate_time(ctx, ax)
    _save(ctx, fig, "error")


def _dedupe(D: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """Columns of (R, N) that differ from every earlier one: identical disturbances on all
    agents (the paper's eq. 49) are drawn once."""
    keep: list[tuple[int, np.ndarray]] = []
    for i in range(D.shape[1]):
        if not any(np.allclose(D[:, i], d, rtol=1e-12, atol=1e-12, equal_nan=True)
                   for _, d in keep):
            keep.append((i, D[:, i]))
    return keep


def fig_disturbance(ctx: _Ctx, est: str) -> None:
    """The injected signal d_i against its estimate (Fig. 5 for d-hat; the FDIA against
    delta-hat for AA-DAT), with the log |estimate - signal| below."""
    r = ctx.run
    D, H = r.vec("d"), r.vec(est)
    p = D.shape[2]
    sym = r"\hat d" if est == "dhat" else r"\hat\delta"
    sig = "d" if est == "dhat" else r"\delta"
    fig, axes = new_figure(p + 1, 1, size=(8.0, 3.0 * (p + 1) + 0.6))
    for k in range(p):
        ax = axes[k, 0]
        for i, a in enumerate(r.agents):
            _line(ax, r.t, np.where(r.live[:, i], H[:, i, k], np.nan), color=ctx.colors[i],
                  lw=1.0, label=f"${sym}_{{{a}}}$")
        uniq = _dedupe(D[:, :, k])
        if len(uniq) == 1:  # one signal on every agent (eq. 49): one dashed black line
            _line(ax, r.t, uniq[0][1], color="black", ls="--", lw=1.4,
                  label=f"${sig}_i$ (all agents)")
        else:  # per-agent signals (eq. 50): dashed in the agent's colour
            for i, d in uniq:
                _line(ax, r.t, d, color=ctx.colors[i], ls="--", lw=1.0, alpha=0.9)
            ax.plot([], [], color="0.3", ls="--", label=f"${sig}_i$ (dashed)")
        ax.set_ylabel(f"${sig}_{{i}}$, ${sym}_{{i}}$" + (f" (axis {k})" if p > 1 else ""))
        _decorate_time(ctx, ax, legend=(k == 0))
    ax = axes[p, 0]
    err = np.abs(H - D).max(axis=-1)
    for i, a in enumerate(r.agents):
        _logline(ax, r.t, np.where(r.live[:, i], err[:, i], np.nan), color=ctx.colors[i],
                 lw=1.0, label=f"agent {a}")
    _finish_log(ax)
    ax.set_ylabel(f"$|{sym}_i - {sig}_i|$")
    ax.set_xlabel("t [s]")
    _decorate_time(ctx, ax, legend=False)
    what = "disturbance and its observer" if est == "dhat" else "injected data and its estimate"
    axes[0, 0].set_title(f"{ctx.title}: {what}")
    _save(ctx, fig, "disturbance")


def fig_estimation(ctx: _Ctx) -> None:
    """ESO estimation errors e_x = x-hat - x and e_delta = delta-hat - delta (Fig. 9), signed
    per axis on top and |e| (inf-norm) on a log axis below."""
    r = ctx.run
    ex = r.vec("xhat") - r.vec("x")
    ed = r.vec("deltahat") - r.vec("d")
    p = ex.shape[2]
    fig, axes = new_figure(p + 1, 2, size=(11.0, 3.0 * (p + 1) + 0.6))
    for c, (e, name) in enumerate(((ex, "x"), (ed, r"\delta"))):
        for k in range(p):
            ax = axes[k, c]
            for i, a in enumerate(r.agents):
                _line(ax, r.t, np.where(r.live[:, i], e[:, i, k], np.nan), color=ctx.colors[i],
                      lw=1.0, label=f"agent {a}")
            ax.axhline(0.0, color="black", lw=0.6)
            ax.set_ylabel(f"$e_{{{name},i}}(t)$" + (f" (axis {k})" if p > 1 else ""))
            _decorate_time(ctx, ax, legend=(k == 0 and c == 0))
        ax = axes[p, c]
        mag = np.abs(e).max(axis=-1)
        for i in range(len(r.agents)):
            _logline(ax, r.t, np.where(r.live[:, i], mag[:, i], np.nan), color=ctx.colors[i],
                     lw=1.0)
        _finish_log(ax)
        ax.set_ylabel(f"$|e_{{{name},i}}(t)|$")
        ax.set_xlabel("t [s]")
        _decorate_time(ctx, ax, legend=False)
    axes[0, 0].set_title(r"$e_{x_i} = \hat x_i - x_i$")
    axes[0, 1].set_title(r"$e_{\delta_i} = \hat\delta_i - \delta_i$")
    fig.suptitle(f"{ctx.title}: extended state observer estimation errors")
    _save(ctx, fig, "estimation")


def _polygon_order(b: np.ndarray) -> np.ndarray:
    """Agents ordered by the angle of their offset b_i: draws the formation shape closed."""
    c = b - b.mean(axis=0)
    return np.argsort(np.arctan2(c[:, 1], c[:, 0]))


def fig_formation(ctx: _Ctx, instants: int = 4) -> None:
    """UGV (phi, circles) and UAV (pos, triangles) paths in the plane, the UGV centre
    (crosses) and the UAV formation at a few instants (Figs. 11, 13)."""
    r = ctx.run
    phi, pos, X = r.vec("phi"), r.vec("pos"), r.vec("x")
    T = r.vec("target") if r.has("target") else None
    live = r.live
    offs = np.nanmedian(pos - X, axis=0)  # b_i (eq. 51c): pos = x + b
    order = _polygon_order(offs)
    R = r.t.size
    snap = np.unique(np.searchsorted(r.t, np.linspace(r.t[0], r.t[-1], instants)).clip(0, R - 1))
    fig, axes = new_figure(size=(8.0, 7.0), sharex=False)
    ax = axes[0, 0]
    s = _stride(R)
    for i, a in enumerate(r.agents):
        c = ctx.colors[i]
        ax.plot(phi[s, i, 0], phi[s, i, 1], color=c, lw=0.9, alpha=0.55)
        ax.plot(pos[s, i, 0], pos[s, i, 1], color=c, lw=1.3, label=f"UAV {a}")
        ax.plot(phi[snap, i, 0], phi[snap, i, 1], "o", ms=6, mfc="none", mec=c)
        ax.plot(pos[snap, i, 0], pos[snap, i, 1], "^", ms=7, color=c)
    centre = (np.nanmean(np.where(live[..., None], phi, np.nan), axis=1) if T is None
              else np.nanmean(np.where(live[..., None], T, np.nan), axis=1))
    ax.plot(centre[s, 0], centre[s, 1], color="black", ls="--", lw=1.0, label="UGV centre")
    ax.plot(centre[snap, 0], centre[snap, 1], "x", color="black", ms=9, mew=2)
    for j, k in enumerate(snap):
        ring = np.append(order, order[0])
        ax.plot(pos[k, ring, 0], pos[k, ring, 1], color="0.25", lw=1.0,
                label="UAV formation" if j == 0 else None)
        want = centre[k] + offs[ring]
        ax.plot(want[:, 0], want[:, 1], color="tab:gray", ls=":", lw=0.9,
                label="desired rectangle" if j == 0 else None)
        ax.annotate(f"t={r.t[k]:.3g} s", centre[k], textcoords="offset points", xytext=(6, -12),
                    fontsize=8)
    # proxies so the legend explains the markers
    ax.plot([], [], "o", mfc="none", mec="0.3", label="UGVs")
    ax.plot([], [], "^", color="0.3", label="UAVs")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    # the paths run diagonally in the paper's scenarios: the lower right corner stays free
    ax.legend(fontsize=7.5, ncol=2, loc="lower right", framealpha=0.85)
    ax.set_title(f"{ctx.title}: UGV and UAV trajectories")
    _save(ctx, fig, "formation")


def fig_formation_error(ctx: _Ctx) -> None:
    """Per-axis tracking errors e_i = p_i - b_i - centroid of the UAVs (Figs. 12, 14)."""
    r = ctx.run
    E = r.vec("x") - r.vec("target")
    p = E.shape[2]
    fig, axes = new_figure(p, 1, size=(8.0, 3.2 * p + 0.6))
    # the initial transient dwarfs the chattering that follows: an inset zooms on the rest,
    # from the settling time (or a tenth of the run) on
    t0, t1 = ctx.t_span
    st = r.summary.get("settling_time")
    z0 = float(st) if isinstance(st, int | float) and t0 < st < t1 else t0 + 0.1 * (t1 - t0)
    zoom = r.t >= z0
    for k in range(p):
        ax = axes[k, 0]
        ins = ax.inset_axes((0.42, 0.40, 0.56, 0.50)) if zoom.sum() > 1 else None
        for i, a in enumerate(r.agents):
            y = np.where(r.live[:, i], E[:, i, k], np.nan)
            _line(ax, r.t, y, color=ctx.colors[i], lw=1.0, label=f"UAV {a}")
            if ins is not None:
                _line(ins, r.t[zoom], y[zoom], color=ctx.colors[i], lw=0.8)
        ax.axhline(0.0, color="black", lw=0.6)
        ax.set_ylabel(f"$e_{{i,{'xy'[k] if p == 2 else k}}}(t)$")
        _decorate_time(ctx, ax, legend=False)
        if ins is not None:
            ins.axhline(0.0, color="black", lw=0.5)
            ins.set_xlim(z0, t1)
            ins.tick_params(labelsize=7)
            ins.grid(True, alpha=0.3)
            ins.set_title(f"t >= {z0:.3g} s", fontsize=7, pad=2)
    axes[0, 0].legend(ncol=len(r.agents), fontsize=7.5, loc="lower right", framealpha=0.85)
    axes[-1, 0].set_xlabel("t [s]")
    axes[0, 0].set_title(f"{ctx.title}: tracking errors of the UAVs per axis")
    _save(ctx, fig, "formation_error")


# ------------------------------------------------------------------------------ html
_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,sans-serif;margin:1.5em auto;max-width:1100px;
color:#222;padding:0 1em}
h1{font-size:1.4em;margin-bottom:.2em} h2{font-size:1.1em;margin-top:1.6em;border-bottom:1px solid
#ddd} p.desc{color:#555;margin-top:0}
table{border-collapse:collapse;margin:.5em 0;font-size:.9em}
th,td{border:1px solid #ccc;padding:.25em .6em;text-align:right} th{background:#f3f3f3}
td.l,th.l{text-align:left} .pass,.track{color:#137333;font-weight:600}
.fail{color:#b3261e;font-weight:600} .interrupted{color:#a05a00;font-weight:600}
figure{margin:1em 0} figure img{max-width:100%;border:1px solid #eee}
figcaption{font-size:.85em;color:#555} pre{background:#f7f7f7;padding:.6em;overflow:auto;
font-size:.8em}
"""

_CAPTIONS = {
    "states": "State evolution x_i(t) of every agent; the target (centroid of the references "
              "of the live agents of each component) dashed black (paper Figs. 3, 4, 6, 7, 8).",
    "error": "Tracking error |x_i - target| per agent, log scale (upper envelope for long "
             "runs), with the scenario's bound.",
    "disturbance": "The injected signal against its estimate, and the estimation error "
                   "(paper Fig. 5 for the disturbance observer).",
    "estimation": "Estimation errors of the extended state observer, e_x = x-hat - x and "
                  "e_delta = delta-hat - delta (paper Fig. 9).",
    "formation": "Trajectories of the UGVs (circles) and UAVs (triangles), the UGV centre "
                 "(crosses) and the formation at a few instants (paper Figs. 11, 13).",
    "formation_error": "Tracking errors of the UAVs per axis (paper Figs. 12, 14).",
}


def _fmt(v: object, digits: int = 4) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.{digits}g}"
    if isinstance(v, list):
        return ", ".join(_fmt(x, digits) for x in v)
    return str(v)


@dataclass(frozen=True)
class _Mark:
    """A table value to colour: a verdict (pass/track green, fail red), or ``cls`` for a
    sentence such as "pass: failed as expected"."""

    value: object
    cls: str = ""


def _cell(v: object, cls: str = "") -> str:
    text = _fmt(v.value if isinstance(v, _Mark) else v)
    word = (v.cls or (text if text in ("pass", "fail", "track") else "")) if isinstance(v, _Mark) else ""
    c = " ".join(x for x in (cls, word) if x)
    return f"<td class=\"{c}\">{html.escape(text)}</td>" if c else f"<td>{html.escape(text)}</td>"


def _table(head: Sequence[str], rows: Sequence[Sequence[object]], left: int = 0) -> str:
    h = "".join(f"<th class=\"l\">{html.escape(x)}</th>" if j < left
                else f"<th>{html.escape(x)}</th>" for j, x in enumerate(head))
    body = "".join("<tr>" + "".join(_cell(v, "l" if j < left else "") for j, v in enumerate(r))
                   + "</tr>" for r in rows)
    return f"<table><thead><tr>{h}</tr></thead><tbody>{body}</tbody></table>"


def _phase_mark(s: dict, p: dict) -> _Mark:
    """A phase's verdict in words, green when it is what the run expects."""
    v = str(p.get("verdict"))
    expected = str(s.get("expected", "track"))
    if v == INTERRUPTED:
        return _Mark(phase_outcome(expected, v), INTERRUPTED)
    return _Mark(phase_outcome(expected, v), "pass" if (v == "track") == (expected == "track")
                 else "fail")


def _html(run: Run, figures: dict[str, list[Path]], whole: list[str], out_dir: Path,
          adhoc: Sequence[Band] = ()) -> str:
    s = run.summary
    tw = s.get("tail_window")
    verdict_rows = [
        ("scenario", s.get("scenario")), ("mode", s.get("mode")), ("clock", s.get("clock")),
        ("law", s.get("law")), ("switch", s.get("switch")), ("dt [s]", s.get("dt")),
        ("duration [s]", s.get("duration")), ("seed", s.get("seed")),
        ("agents", s.get("agents")), ("rounds", s.get("rounds")),
        ("tail window [s]", f"{tw[0]:g}..{tw[1]:g}" if isinstance(tw, list) and len(tw) == 2
         else tw),
        ("tail max error", s.get("tail_max_error")), ("error bound", s.get("error_bound")),
        ("settling time [s]", s.get("settling_time")), ("settle tol", s.get("settle_tol")),
        ("disconnected", s.get("disconnected")), ("expected", s.get("expected")),
        ("tracked", None if s.get("converged") is None else "yes" if s["converged"] else "no"),
        ("verdict", _Mark(f"{s['verdict']}: {summary_outcome(s)}", s["verdict"])
         if s.get("verdict") else None),
        ("wall seconds", s.get("wall_seconds")),
    ]
    parts = [
        "<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\">",
        f"<title>{html.escape(str(s.get('scenario', run.path.name)))} report</title>",
        f"<style>{_CSS}</style></head><body>",
        f"<h1>{html.escape(str(s.get('scenario', run.path.name)))}</h1>",
        f"<p class=\"desc\">{html.escape(str(s.get('description', '')))}</p>",
        "<p><a href=\"../summary.json\">summary.json</a> &middot; "
        "<a href=\"../trajectory.csv\">trajectory.csv</a> &middot; "
        f"{run.n_rows} rows, {run.rounds.size} rounds, agents {run.agents.tolist()}</p>",
        "<h2>Verdict</h2>",
        _table(("figure", "value"), [r for r in verdict_rows
                                     if r[1] is not None and r[1] != _Mark(None)], left=1),
    ]
    if whole:
        parts.append(f"<p>Active over the whole run: {html.escape('; '.join(whole))}.</p>")
    pa = [p for p in s.get("per_agent") or [] if isinstance(p, dict)]
    if pa:
        parts += ["<h2>Per agent</h2>", _table(
            ("agent", "tail max error", "final error", "settling time [s]", "live at end"),
            [(p.get("agent"), p.get("tail_max_error"), p.get("final_error"),
              p.get("settling_time"), p.get("live_at_end")) for p in pa])]
    ph = [p for p in s.get("phases") or [] if isinstance(p, dict)]
    if ph:
        parts += ["<h2>Phases</h2>", _table(
            ("from [s]", "to [s]", "live", "components", "settling [s]", "tail max error",
             "verdict"),
            [(p.get("start"), p.get("end"), _fmt(p.get("live")),
              " | ".join(",".join(map(str, c)) for c in p.get("components") or []),
              p.get("settling_time"), p.get("tail_max_error"), _phase_mark(s, p)) for p in ph])]
    ev = [e for e in s.get("events") or [] if isinstance(e, dict)]
    if ev:
        parts += ["<h2>Events</h2>", _table(
            ("t [s]", "kind", "agents"),
            [(e.get("t"), e.get("kind"), _fmt(e.get("agents"))) for e in ev])]
    inj = [e for e in s.get("injections") or [] if isinstance(e, dict)]
    rows = [(e.get("kind"), _fmt(e.get("targets")), e.get("start"), e.get("stop")) for e in inj]
    rows += [("ad hoc (dat-mesh inject)", b.label.rsplit(" on ", 1)[-1], b.start, b.stop)
             for b in adhoc]
    if rows:
        parts += ["<h2>Injections</h2>", _table(("kind", "targets", "start [s]", "stop [s]"),
                                                rows, left=2)]
    parts.append("<h2>Figures</h2>")
    for stem, paths in figures.items():
        rel = [p.relative_to(out_dir).as_posix() for p in paths]
        img = next((x for x in rel if x.endswith(".png")), None) or next(
            (x for x in rel if x.endswith(".svg")), None)
        links = " &middot; ".join(f"<a href=\"{html.escape(x)}\">{html.escape(x)}</a>"
                                  for x in rel)
        inner = (f"<a href=\"{html.escape(img)}\"><img src=\"{html.escape(img)}\" "
                 f"alt=\"{html.escape(stem)}\"></a>" if img else "")
        parts.append(f"<figure id=\"{stem}\">{inner}<figcaption><b>{stem}</b>: "
                     f"{html.escape(_CAPTIONS.get(stem, ''))} [{links}]</figcaption></figure>")
    parts += ["<h2>summary.json</h2><details><summary>raw</summary><pre>",
              html.escape(json.dumps(s, indent=2)), "</pre></details></body></html>\n"]
    return "\n".join(parts)


# ------------------------------------------------------------------------------ report
@dataclass
class ReportResult:
    """What :func:`render_report` wrote: figures by kind (one path per format) and the page."""

    run_dir: Path
    out_dir: Path
    figures: dict[str, list[Path]]
    html: Path
    seconds: float

    @property
    def files(self) -> list[Path]:
        return [p for ps in self.figures.values() for p in ps] + [self.html]

    def __repr__(self) -> str:
        return (f"ReportResult({str(self.out_dir)!r}, figures={list(self.figures)}, "
                f"files={len(self.files)}, seconds={self.seconds:.2f})")


def _formats(formats: Sequence[str]) -> tuple[str, ...]:
    fm = tuple(dict.fromkeys(str(f).lower().lstrip(".") for f in formats))
    bad = [f for f in fm if f not in FORMATS]
    if bad or not fm:
        raise DatMeshError(f"report formats {list(formats)!r}: expected one or more of "
                           f"{list(FORMATS)}")
    return fm


def render_report(run_dir: Path | str, *, formats: Sequence[str] = ("png",),
                  out_dir: Path | str | None = None) -> ReportResult:
    """Draw every figure the run's columns allow into ``run_dir/report/`` and write
    ``index.html`` there. Which figures: ``states`` and ``error`` always; ``disturbance``
    with d-hat or delta-hat columns; ``estimation`` with x-hat and delta-hat; ``formation``
    and ``formation_error`` with pos columns in two dimensions."""
    t0 = time.perf_counter()
    fm = _formats(formats)
    run_dir = Path(run_dir)
    if not (run_dir / "trajectory.csv").exists() and (run_dir / "segments").is_dir():
        from dat_mesh.results.networked import rebuild_from_segments

        rebuild_from_segments(run_dir)  # a networked run cut short: work from its segments
    run = load_run(run_dir)
    out = Path(out_dir) if out_dir is not None else run.path / "report"
    out.mkdir(parents=True, exist_ok=True)
    s = run.summary
    ts, te = float(run.t[0]), float(run.t[-1])
    dur = s.get("duration")
    te_run = float(dur) if isinstance(dur, int | float) else te
    inj, whole = injection_bands(s, ts, max(te, te_run))
    title = str(s.get("scenario") or run.path.name)
    if s.get("law"):
        title += f" ({s['law']})"
    adhoc = adhoc_bands(run, s)
    ctx = _Ctx(run, membership_bands(s, te) + inj + adhoc, event_times(s), whole,
               agent_colors(run.agents.size), title, (ts, te if te > ts else ts + 1.0), fm, out)
    fig_states(ctx)
    fig_error(ctx)
    if run.has("dhat"):
        fig_disturbance(ctx, "dhat")
    elif run.has("deltahat"):
        fig_disturbance(ctx, "deltahat")
    if run.has("xhat") and run.has("deltahat"):
        fig_estimation(ctx)
    if run.has("pos") and run.dim == 2:
        fig_formation(ctx)
        fig_formation_error(ctx)
    page = out / "index.html"
    page.write_text(_html(run, ctx.written, whole, out, adhoc))
    return ReportResult(run.path, out, ctx.written, page, time.perf_counter() - t0)


__all__ = ["Band", "ReportResult", "Run", "adhoc_bands", "decimate",
           "injection_bands",
           "load_run", "membership_bands", "render_report"]
