"""``recording.mcap`` from a run's evidence: the segments merged into one Foxglove-ready file.

The raw channels hold every message of the run once, as its sender sent it (a forger's
messages too, as receivers took them), at its send (or receive) time; refused messages go to
``<key>#invalid`` with their reason; liveliness changes are the supervisor's record of them.
The derived channels (x_i, centroid, errors, observers, membership, events) are computed from
the judged record itself (:func:`dat_mesh.results.evidence.record`), so the plots show what the
verdict was made of: x from the sealed estimates, phi from the scenario.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dat_mesh.protocol.identity import SUPERVISOR
from dat_mesh.results.evidence import Evidence, recorded_messages
from dat_mesh.results.recorder import Recorder
from dat_mesh.sim.simulator import Record

#: rounds of derived rows fed at a time (raw messages up to their time go first)
BATCH = 200


def _rows(rec: Record, k0: int, k1: int, law: str) -> dict[int, list[dict]]:
    """Per agent, the rows of rounds k0..k1-1 it was running, as the derived channels read them."""
    out: dict[int, list[dict]] = {}
    for i in range(rec.x.shape[1]):
        ks = np.nonzero(rec.running[k0:k1, i])[0] + k0
        if not ks.size:
            continue
        rows = []
        for k in ks:
            x = rec.x[k, i]
            if not np.isfinite(x).all():
                continue
            row = {"k": int(k), "t": float(rec.t[k]), "x": x.tolist(),
                   "phi": rec.phi[k, i].tolist(), "d": np.nan_to_num(rec.d[k, i]).tolist()}
            if rec.est is not None and np.isfinite(rec.est[k, i]).all():
                row["dhat" if law == "ad-dat" else "deltahat"] = rec.est[k, i].tolist()
            if rec.xhat is not None and np.isfinite(rec.xhat[k, i]).all():
                row["xhat"] = rec.xhat[k, i].tolist()
            rows.append(row)
        if rows:
            out[i + 1] = rows
    return out


def write_recording(path: Path, ev: Evidence, rec: Record, meta: tuple[str, bytes] | None,
                    epoch: float | None) -> int:
    """Write ``path`` from the evidence and the judged record; the messages written.

    ``meta``: the run descriptor's key and payload (it carries the scenario for the derived
    channels); ``epoch``: the start epoch (the derived messages' time axis)."""
    w = Recorder(path, derive_from_telemetry=False)
    try:
        if meta is not None:
            w.record(meta[0], meta[1], "put", int((epoch or 0.0) * 1e9))
        msgs = recorded_messages(ev)
        tokens = [(t, f["key"], bool(f["alive"])) for t, name, f in ev.events.get(SUPERVISOR, [])
                  if name == "token" and isinstance(f.get("key"), str)]
        refused = sorted(ev.refused, key=lambda r: r[0])
        stream = sorted([(t, 0, key, payload) for t, key, payload in msgs]
                        + [(t, 1, key, b"" if alive else b"-") for t, key, alive in tokens]
                        + [(t, 2, key, reason.encode() + b"\0" + head)
                           for t, key, reason, head in refused], key=lambda m: m[0])
        j = 0
        K = rec.x.shape[0]
        base = int((epoch or 0.0) * 1e9)
        law = ev.sc.law.kind
        for k0 in range(0, K, BATCH):
            k1 = min(K, k0 + BATCH)
            until = base + int(rec.t[k1 - 1] * 1e9)
            while j < len(stream) and stream[j][0] <= until:
                _write(w, stream[j])
                j += 1
            for a, rows in _rows(rec, k0, k1, law).items():
                w.derive_rows(a, rows, until)
        while j < len(stream):
            _write(w, stream[j])
            j += 1
        return w.count
    finally:
        w.close()


def _write(w: Recorder, item: tuple[int, int, str, bytes]) -> None:
    t, what, key, data = item
    if what == 0:
        w.record(key, data, "put", t)
    elif what == 1:
        w.record(key, b"", "put" if data == b"" else "delete", t)
    else:
        reason, _, head = data.partition(b"\0")
        w.record_refused(key, reason.decode(), head, t)

