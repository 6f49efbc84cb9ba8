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
    """Per agent, the rows of rounds k0..k1-1 it was running, as the derived channels read them
    (a batch's arrays made lists at once: a row at a time cost a third of a long run's writing)."""
    est_name = "dhat" if law == "ad-dat" else "deltahat"
    x, t = rec.x[k0:k1], rec.t[k0:k1].tolist()
    keep = rec.running[k0:k1] & np.isfinite(x).all(axis=-1)
    phi, d = rec.phi[k0:k1], np.nan_to_num(rec.d[k0:k1])
    extra = [(name, a[k0:k1], np.isfinite(a[k0:k1]).all(axis=-1))
             for name, a in ((est_name, rec.est), ("xhat", rec.xhat)) if a is not None]
    out: dict[int, list[dict]] = {}
    for i in range(x.shape[1]):
        ks = np.nonzero(keep[:, i])[0]
        if not ks.size:
            continue
        xs, phis, ds = x[ks, i].tolist(), phi[ks, i].tolist(), d[ks, i].tolist()
        rows = [{"k": k0 + int(b), "t": t[b], "x": xs[n], "phi": phis[n], "d": ds[n]}
                for n, b in enumerate(ks.tolist())]
        for name, a, ok in extra:
            vals, oks = a[ks, i].tolist(), ok[ks, i].tolist()
            for row, v, good in zip(rows, vals, oks, strict=True):
                if good:
                    row[name] = v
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

