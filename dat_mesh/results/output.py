"""Run directories: ``summary.json`` and the long-form ``trajectory.csv``.

trajectory.csv has one row per agent per recorded round:
``round, t, agent, live, running, x_<k>, z_<k>, phi_<k>, target_<k>, err, u_<k>, d_<k>``
and, by law, ``dhat_<k>`` (AD-DAT) or ``deltahat_<k>, xhat_<k>`` (AA-DAT), and ``pos_<k>``
(x + b_i) for formations; k = 0..p-1 indexes the dimension. Values are written with 17
significant digits so two runs can be compared to round-off.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from dat_mesh.sim.simulator import Record


def clean(o: Any) -> Any:
    """``o`` as summary.json holds it: numpy scalars as numbers, tuples as lists, NaN and
    infinities as None."""
    if isinstance(o, dict):
        return {k: clean(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [clean(v) for v in o]
    if isinstance(o, np.generic):
        o = o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


def write_summary(path: Path, summary: dict) -> None:
    path.write_text(json.dumps(clean(summary), indent=2) + "\n")


def trajectory_columns(rec: Record, offsets: np.ndarray | None) -> tuple[list[str], np.ndarray]:
    R, N, p = rec.x.shape
    target = rec.target()
    cols: list[tuple[str, np.ndarray]] = [
        ("round", np.repeat(rec.rounds, N)),
        ("t", np.repeat(rec.t, N)),
        ("agent", np.tile(np.arange(1, N + 1), R)),
        ("live", rec.live.reshape(-1).astype(int)),
        ("running", rec.running.reshape(-1).astype(int)),
    ]

    def vec(name: str, a: np.ndarray) -> None:
        for k in range(p):
            cols.append((f"{name}_{k}", a[:, :, k].reshape(-1)))

    vec("x", rec.x)
    vec("z", rec.z)
    vec("phi", rec.phi)
    vec("target", target)
    cols.append(("err", rec.error().reshape(-1)))
    vec("u", rec.u)
    vec("d", rec.d)
    if rec.est is not None:  # delta-hat with x-hat (AA-DAT), else d-hat (AD-DAT)
        vec("deltahat" if rec.xhat is not None else "dhat", rec.est)
    if rec.xhat is not None:
        vec("xhat", rec.xhat)
    if offsets is not None and np.any(offsets):
        vec("pos", rec.x + offsets[None])
    names = [c[0] for c in cols]
    return names, np.column_stack([c[1].astype(float) for c in cols])


def write_trajectory(path: Path, rec: Record, offsets: np.ndarray | None = None) -> None:
    names, data = trajectory_columns(rec, offsets)
    ints = {"round", "agent", "live", "running"}
    fmt = ["%d" if n in ints else "%.17g" for n in names]
    with path.open("w") as f:
        f.write(",".join(names) + "\n")
        np.savetxt(f, data, fmt=fmt, delimiter=",")


def read_trajectory(path: Path) -> dict[str, np.ndarray]:
    """Columns of a trajectory.csv as arrays (NaN for empty cells)."""
    with path.open() as f:
        header = next(csv.reader(f))
    try:  # loadtxt is several times faster; genfromtxt copes with empty cells
        data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    except ValueError:
        data = np.genfromtxt(path, delimiter=",", skip_header=1, ndmin=2)
    return {name: data[:, j] for j, name in enumerate(header)}
