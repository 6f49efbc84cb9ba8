"""Derived channels: the paper's figures as Foxglove plots, computed from the recorded messages.

The recorder feeds every message it writes through :class:`Derived`, which reads the scenario
from ``meta/run`` and the per-round telemetry rows, and emits, for each complete round (every
agent the schedule counts as live has reported it, has moved past it, or has lost its
liveliness token ``run.death_grace`` ago, in recording time):

- ``/derived/x``            x_i of every agent that reported the round (``a1``, ``a2``, ...)
- ``/derived/centroid``     the centroid of the live agents' reference signals, the live set
- ``/derived/error``        the tracking error, max and per agent (against the centroid of the
                            agent's connected component of the live graph, as the report does)
- ``/derived/disturbance``  (AD-DAT) d_i, d-hat_i and the observer error per agent
- ``/derived/eso``          (AA-DAT) the ESO errors x-hat_i - x_i and delta-hat_i - d_i
- ``/derived/membership``   the live set, whenever it changes
- ``/derived/events``       membership, liveliness and injection events (foxglove.Log)

The same code runs during a run (fed by the supervisor's recorder), on ``dat-mesh export``
(fed by an older recording) and so both give the same channels. Derived messages are stamped
with the run's start epoch + their run time t, so that the plots' time axis is t.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

#: (topic, schema name, JSON schema, message, log_time [ns])
Emit = Callable[[str, str, dict, dict, int], None]

#: A round is emitted anyway once this many newer rounds are pending (a silent agent).
MAX_PENDING = 4000

LOG_INFO, LOG_WARNING = 2, 3  # foxglove.Log levels

_NUM = {"type": "number"}
_VEC = {"type": "array", "items": _NUM}


def _per_agent(n: int, item: dict) -> dict:
    return {"type": "object", "properties": {f"a{a}": item for a in range(1, n + 1)},
            "additionalProperties": False}


def _obj(props: dict) -> dict:
    base = {"t": _NUM, "k": {"type": "integer", "minimum": 0}}
    return {"type": "object", "properties": {**base, **props}, "required": list(base),
            "additionalProperties": False}


def derived_schemas(n: int, law: str) -> dict[str, tuple[str, dict]]:
    """topic -> (schema name, JSON schema) of every derived channel of an n-agent run."""
    ids = {"type": "array", "items": {"type": "integer", "minimum": 1}}
    out = {
        "/derived/x": ("dat_mesh.results.derived.X", _obj({"x": _per_agent(n, _VEC)})),
        "/derived/centroid": ("dat_mesh.results.derived.Centroid",
                              _obj({"centroid": _VEC, "live": ids, "components": {"type": "integer"}})),
        "/derived/error": ("dat_mesh.results.derived.Error",
                           _obj({"max": _NUM, "per_agent": _per_agent(n, _NUM)})),
        "/derived/membership": ("dat_mesh.results.derived.Membership",
                                _obj({"live": ids, "count": {"type": "integer"}})),
        "/derived/events": ("foxglove.Log", LOG_SCHEMA),
    }
    if law == "ad-dat":
        out["/derived/disturbance"] = ("dat_mesh.results.derived.Disturbance", _obj({
            "d": _per_agent(n, _VEC), "dhat": _per_agent(n, _VEC),
            "error": _per_agent(n, _NUM), "max_error": _NUM}))
    elif law == "aa-dat":
        out["/derived/eso"] = ("dat_mesh.results.derived.EsoError", _obj({
            "x_error": _per_agent(n, _VEC), "delta_error": _per_agent(n, _VEC),
            "max_x_error": _NUM, "max_delta_error": _NUM}))
    return out


_TIME = {"type": "object", "properties": {"sec": {"type": "integer", "minimum": 0},
                                          "nsec": {"type": "integer", "minimum": 0}},
         "required": ["sec", "nsec"]}
#: foxglove.Log as Foxglove documents it (level: 1 debug, 2 info, 3 warning, 4 error, 5 fatal).
LOG_SCHEMA: dict = {
    "type": "object", "title": "foxglove.Log",
    "properties": {"timestamp": _TIME, "level": {"type": "integer", "minimum": 0, "maximum": 5},
                   "message": {"type": "string"}, "name": {"type": "string"},
                   "file": {"type": "string"}, "line": {"type": "integer", "minimum": 0}},
    "required": ["timestamp", "level", "message", "name", "file", "line"],
}


class Derived:
    """Per-round derived values from telemetry rows, emitted once a round is complete."""

    def __init__(self, emit: Emit):
        self.emit = emit
        self.sc: Any = None
        self.epoch: float | None = None
        self.schemas: dict[str, tuple[str, dict]] = {}
        self.pending: dict[int, dict[int, dict]] = {}  # round -> agent -> row
        self.newest: dict[int, int] = {}  # agent -> newest round reported
        self.gone: set[int] = set()  # agents whose token vanished death_grace ago
        # agent -> when its token vanished [ns]: the loss comes on another delivery thread than
        # the telemetry and can overtake the agent's last batch (an agent's last rows, at the
        # end of a run, came after its token's loss under load), so it counts only after a grace
        self.vanished: dict[int, int] = {}
        self.done_k = -1  # newest round emitted
        self.late_rows = 0
        self.bad_rows = 0  # rows the supervisor would drop too (the recorder sees them unchecked)

    # ---------------------------------------------------------------- inputs
    def on_meta(self, obj: dict) -> None:
        """The first meta/run gives the scenario; every later one the current start epoch."""
        start = obj.get("start")
        if isinstance(start, int | float):
            self.epoch = float(start)
        if self.sc is None and isinstance(obj.get("scenario"), str):
            self._load(obj)

    def _load(self, obj: dict) -> None:
        import json

        from dat_mesh.spec.membership import schedule
        from dat_mesh.spec.scenario import loads_scenario, with_overrides

        try:
            sc = loads_scenario(obj["scenario"], source="meta/run")
            ov = (obj.get("info") or {}).get("overrides")
            if isinstance(ov, str) and ov and ov != "{}":
                sc = with_overrides(sc, **json.loads(ov))
        except Exception as e:  # noqa: BLE001 - a bad scenario only costs the derived channels
            log.warning("derived channels off: the recorded scenario does not load (%s)", e)
            return
        self.sc = sc
        self.n = sc.network.agents
        self.topo = sc.topology()
        self.law = sc.law.kind
        self.schemas = derived_schemas(self.n, self.law)
        self.trans = schedule(sc)
        self.ti = 0
        self.running = np.ones(self.n, bool)
        self.linked = np.ones(self.n, bool)
        # the same as plain Python, for the per-round loop
        self.live_mask = [True] * self.n  # running & linked
        self.running_ids = list(range(1, self.n + 1))
        self.names = {a: f"a{a}" for a in range(1, self.n + 1)}
        self.last_live: tuple[int, ...] | None = None
        self.comp_cache: dict[tuple[int, ...], list[list[int]]] = {}
        self.marks = self._marks(sc)

    @staticmethod
    def _marks(sc: Any) -> list[tuple[float, str]]:
        """(t, text) of the scheduled injection windows, in time order."""
        from dat_mesh.spec.injection import resolve

        out = []
        for r in resolve(sc):
            who = [int(a) + 1 for a in r.targets]
            out.append((r.start, f"injection {r.kind} on agents {who} starts"))
            if np.isfinite(r.stop):
                out.append((r.stop, f"injection {r.kind} on agents {who} stops"))
        return sorted(out)

    def on_liveliness(self, agent: int | None, name: str, alive: bool, wall_ns: int) -> None:
        if agent is not None:
            if alive:
                self.gone.discard(agent)
                self.vanished.pop(agent, None)
            elif agent not in self.gone:
                self.vanished.setdefault(agent, wall_ns)
        if self.sc is None:
            return
        what = f"agent {agent}" if agent is not None else name
        self._log(wall_ns, f"{what} {'is live' if alive else 'lost its liveliness token'}",
                  LOG_INFO if alive else LOG_WARNING)
        self._age(wall_ns)
        self.drain()

    def _age(self, now_ns: int | None) -> None:
        """Agents whose token has been gone for ``run.death_grace`` at ``now_ns`` are gone."""
        if not self.vanished or now_ns is None:
            return
        grace = int(self.sc.run.death_grace * 1e9)
        for a, since in list(self.vanished.items()):
            if now_ns - since >= grace:
                del self.vanished[a]
                self.gone.add(a)

    def on_telemetry(self, obj: dict, now_ns: int | None = None) -> None:
        """One telemetry message, recorded at ``now_ns`` (the clock a token's grace is read by)."""
        if self.sc is None:
            return
        self._age(now_ns)
        a = obj.get("sender")
        rows = obj.get("rows")
        if not isinstance(a, int) or not 1 <= a <= self.n or not isinstance(rows, list):
            return
        for row in rows:
            if not _usable(row, self.sc.signals.dim):
                self.bad_rows += 1
                continue
            k = row["k"]
            if k <= self.done_k:
                self.late_rows += 1
                continue
            self.pending.setdefault(k, {})[a] = row
            if k > self.newest.get(a, -1):
                self.newest[a] = k
        self.drain()

    def finish(self) -> None:
        """Emit every round still pending (the end of the run or of the file)."""
        if self.sc is not None:
            self.gone.update(self.vanished)
            self.vanished.clear()
            self.drain(force=True)

    # ---------------------------------------------------------------- rounds
    def drain(self, force: bool = False) -> None:
        while self.pending:
            k = min(self.pending)
            self._advance(k)
            if not (force or len(self.pending) > MAX_PENDING or self._complete(k)):
                return
            self._emit_round(k, self.pending.pop(k))
            self.done_k = k

    def _advance(self, k: int) -> None:
        """Apply the scheduled membership events up to round k (and log them)."""
        while self.ti < len(self.trans) and self.trans[self.ti].k <= k:
            tr = self.trans[self.ti]
            self.ti += 1
            a = tr.agents
            if tr.kind in ("leave", "crash", "freeze"):
                self.running[a] = False
            elif tr.kind == "rejoin":
                self.running[a] = True
                self.linked[a] = True
            elif tr.kind == "partition":
                self.linked[a] = False
            elif tr.kind == "heal":
                self.linked[a] = True
            self.live_mask = (self.running & self.linked).tolist()
            self.running_ids = [int(i) + 1 for i in np.flatnonzero(self.running)]
            t = tr.k * self.sc.run.dt
            self._log(self._ns(t), f"{tr.kind} of agents {[int(i) + 1 for i in a]} at t = {t:g} s "
                      f"(scheduled, round {tr.k})", LOG_WARNING)

    def _complete(self, k: int) -> bool:
        rows = self.pending[k]
        for a in self.running_ids:
            if a not in rows and a not in self.gone and self.newest.get(a, -1) <= k:
                return False
        return True

    def _ns(self, t: float) -> int:
        return int(round(((self.epoch or 0.0) + t) * 1e9))

    def _emit_round(self, k: int, rows: dict[int, dict]) -> None:
        t = float(next(iter(rows.values()))["t"])
        ns = self._ns(t)
        while self.marks and self.marks[0][0] <= t:
            self._log(self._ns(self.marks[0][0]), self.marks.pop(0)[1], LOG_WARNING)
        order = sorted(rows)
        live = tuple(a for a in order if self.live_mask[a - 1])
        head = {"t": t, "k": k}
        nm = self.names
        self._put("/derived/x", {**head, "x": {nm[a]: rows[a]["x"] for a in order}}, ns)
        if live != self.last_live:
            self.last_live = live
            self._put("/derived/membership", {**head, "live": list(live), "count": len(live)}, ns)
        if not live:
            return
        comps = self._components(live)
        err: dict[str, float] = {}
        for comp in comps:
            c = _mean([rows[a]["phi"] for a in comp])
            for a in comp:
                err[nm[a]] = _dist(rows[a]["x"], c)
        centroid = c if len(comps) == 1 else _mean([rows[a]["phi"] for a in live])
        self._put("/derived/centroid", {**head, "centroid": centroid,
                                        "live": list(live), "components": len(comps)}, ns)
        self._put("/derived/error", {**head, "max": max(err.values()), "per_agent": err}, ns)
        if self.law == "ad-dat":
            self._disturbance(head, rows, live, ns)
        elif self.law == "aa-dat":
            self._eso(head, rows, live, ns)

    def _components(self, live: tuple[int, ...]) -> list[list[int]]:
        comps = self.comp_cache.get(live)
        if comps is None:
            mask = np.zeros(self.n, bool)
            mask[[a - 1 for a in live]] = True
            comps = [[i + 1 for i in c] for c in self.topo.components(mask) if mask[c[0]]]
            self.comp_cache[live] = comps
        return comps

    def _disturbance(self, head: dict, rows: dict[int, dict], live: tuple[int, ...], ns: int) -> None:
        have = [a for a in live if rows[a].get("dhat") is not None]
        if not have:
            return
        nm = self.names
        e = {nm[a]: _dist(rows[a]["dhat"], rows[a]["d"]) for a in have}
        self._put("/derived/disturbance", {
            **head, "d": {nm[a]: rows[a]["d"] for a in have},
            "dhat": {nm[a]: rows[a]["dhat"] for a in have}, "error": e,
            "max_error": max(e.values())}, ns)

    def _eso(self, head: dict, rows: dict[int, dict], live: tuple[int, ...], ns: int) -> None:
        have = [a for a in live if rows[a].get("xhat") is not None and rows[a].get("deltahat") is not None]
        if not have:
            return
        ex = {f"a{a}": _sub(rows[a]["xhat"], rows[a]["x"]) for a in have}
        ed = {f"a{a}": _sub(rows[a]["deltahat"], rows[a]["d"]) for a in have}
        self._put("/derived/eso", {
            **head, "x_error": ex, "delta_error": ed,
            "max_x_error": max(abs(v) for vs in ex.values() for v in vs),
            "max_delta_error": max(abs(v) for vs in ed.values() for v in vs)}, ns)

    # ---------------------------------------------------------------- output
    def _put(self, topic: str, msg: dict, ns: int) -> None:
        name, schema = self.schemas[topic]
        self.emit(topic, name, schema, msg, ns)

    def _log(self, ns: int, text: str, level: int) -> None:
        ns = max(ns, 0)
        msg = {"timestamp": {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000},
               "level": level, "message": text, "name": "dat-mesh", "file": "", "line": 0}
        self._put("/derived/events", msg, ns)


def _usable(row: Any, p: int) -> bool:
    """A row with the fields and lengths the derived values read (cheap; not a validation)."""
    return (isinstance(row, dict) and isinstance(row.get("k"), int) and row["k"] >= 0
            and isinstance(row.get("t"), int | float)
            and all(isinstance(row.get(f), list) and len(row[f]) == p for f in ("x", "phi", "d")))


# plain Python on short vectors (p = 1..3): several times faster than numpy at this size
def _mean(vecs: list[list[float]]) -> list[float]:
    n = len(vecs)
    return [sum(col) / n for col in zip(*vecs, strict=True)]


def _sub(a: list[float], b: list[float]) -> list[float]:
    return [x - y for x, y in zip(a, b, strict=True)]


def _dist(a: list[float], b: list[float]) -> float:
    """inf-norm of a - b, as the report's error."""
    return max(abs(x - y) for x, y in zip(a, b, strict=True))
