"""PROTOTYPE (measured in the simulated world only): edge flows exchanged as running sums.

Robust average consensus by running sums (Hadjicostis, Dominguez-Garcia, Vaidya, IEEE TAC
2016) applied to the real-time core's pairs: on each edge (a, b), a < b, the lower end is
authoritative. It sends with every estimate the running sum ``F`` of the terms it applied on
the edge for its rounds up to ``R`` (every round up to R paired); the higher end keeps the
running sum ``P`` of its own terms by round and, once it has paired through R too, adds the
difference ``-F - P(R) - C`` to its coupling sum (``C``: the corrections applied so far), so
that its total on the edge is exactly minus the lower end's through R. A lost or late
message is made up by the next one (the sums are cumulative), and where one end filled a
lost round from the nearest sample the other follows it: sum_i u_i = 0 holds over the
edge's rounds whatever the network did. With every round in hand both ends' terms are the
same values of opposite signs, the sums cancel exactly and the corrections are zero (the
simulator's bits are kept).

Not wired into the processes: an estimate would carry the sums (one (p,) vector per higher
neighbour), a field :mod:`dat_mesh.protocol.wire` does not have. The simulated world passes
them beside the encoded payload (``RealtimeWorld(core_type=SumsCore)``).
"""

from __future__ import annotations

from dataclasses import dataclass

from dat_mesh.engine.realtime import Publish, RealtimeCore
from dat_mesh.protocol import wire

#: (the lower end's last round paired through, its running sum of terms through it)
Flow = tuple[int, list[float]]


@dataclass(frozen=True)
class PublishSums(Publish):
    """:class:`~dat_mesh.engine.realtime.Publish` with the running sums towards the higher
    neighbours (0-based ids)."""

    flows: tuple[tuple[int, Flow], ...] = ()


class SumsCore(RealtimeCore):
    """:class:`~dat_mesh.engine.realtime.RealtimeCore` with per-edge running sums (module
    docstring); ``on_flows`` takes a neighbour's sums as they arrive with its estimate."""

    def __post_init__(self) -> None:
        super().__post_init__()
        self._F: dict[int, list[float]] = {}  # higher neighbour j -> our running sum on (i, j)
        self._P: dict[int, dict[int, list[float]]] = {}  # lower j -> round -> our running sum
        self._Ptot: dict[int, list[float]] = {}  # lower j -> our running sum, all rounds
        self._C: dict[int, list[float]] = {}  # lower j -> corrections applied so far
        self._in: dict[int, Flow] = {}  # lower j -> its newest running sum, to be matched
        self.corrections = 0  # non-zero corrections applied

    # -------------------------------------------------------------- books
    def _forget_edge(self, j: int) -> None:
        for books in (self._F, self._P, self._Ptot, self._C, self._in):
            books.pop(j, None)

    def on_estimate(self, msg: wire.Estimate, now: float, key: str | None = None) -> bool:
        j = msg.sender - 1
        before = self.est_inc.get(j)
        ok = super().on_estimate(msg, now, key)
        if ok and before is not None and before != msg.inc:
            self._forget_edge(j)  # a new incarnation: a new edge
        return ok

    def on_token(self, j: int, alive: bool) -> None:
        super().on_token(j, alive)
        if not alive:
            self._forget_edge(j)

    def on_command(self, cmd: str) -> list:
        out = super().on_command(cmd)
        if cmd == "partition":
            for j in list(self.all_nbrs):
                self._forget_edge(j)
        return out

    def on_flows(self, sender: int, flows: tuple[tuple[int, Flow], ...]) -> None:
        """The running sums that came with an estimate of lower neighbour ``sender``
        (0-based): the one towards us, if it is newer than what we hold."""
        if sender >= self.i or self.partitioned or sender not in self.hist:
            return
        for j, flow in flows:
            if j == self.i:
                held = self._in.get(sender)
                if held is None or flow[0] > held[0]:
                    self._in[sender] = flow

    # -------------------------------------------------------------- the sum
    def _coupling(self, k: int, xk: list[float], nbrs: list[int],
                  now: float) -> tuple[list[float], list[int]]:
        S = [0.0] * self.p
        ids: list[int] = []
        for j in nbrs:
            pairs = self._pairs(j, k, xk, now)
            r0 = self.next_round[j] - len(pairs) if j in self.next_round else 0
            for n, (xi, xj) in enumerate(pairs):
                t = self._term(j, xi, xj)
                for q in range(self.p):
                    S[q] = S[q] + t[q]
                ids.append(j)
                self._book(j, r0 + n, t)
            if j < self.i:
                c = self._correction(j)
                if c is not None:
                    for q in range(self.p):
                        S[q] = S[q] + c[q]
        return S, ids

    def _book(self, j: int, r: int, t: list[float]) -> None:
        """Our term of round r on edge (i, j) into the running sums (a round skipped adds
        nothing: the correction then brings the lower end's term for it)."""
        if j > self.i:
            F = self._F.setdefault(j, [0.0] * self.p)
            for q in range(self.p):
                F[q] = F[q] + t[q]
            return
        tot = self._Ptot.setdefault(j, [0.0] * self.p)
        for q in range(self.p):
            tot[q] = tot[q] + t[q]
        P = self._P.setdefault(j, {})
        P[r] = list(tot)
        if len(P) > self.history:
            del P[next(iter(P))]

    def _correction(self, j: int) -> list[float] | None:
        """What makes our total on edge (j, i) minus the lower end's, through the newest
        round it reported that we have paired too; None when there is nothing to add."""
        flow = self._in.get(j)
        P = self._P.get(j)
        if flow is None or not P:
            return None
        R, F = flow
        ours = P.get(R)
        if ours is None:
            return None  # not paired through R yet (or too long ago)
        C = self._C.setdefault(j, [0.0] * self.p)
        c = [-f - o - a for f, o, a in zip(F, ours, C, strict=True)]
        if not any(c):
            return None
        for q in range(self.p):
            C[q] = C[q] + c[q]
        self.corrections += 1
        return c

    def flows(self) -> tuple[tuple[int, Flow], ...]:
        """Our running sums towards the higher neighbours, through the last round paired."""
        out = []
        for j, F in self._F.items():
            nxt = self.next_round.get(j)
            if nxt is not None:
                out.append((j, (nxt - 1, list(F))))
        return tuple(out)

    def poll(self, now: float) -> list:
        acts = super().poll(now)
        return [PublishSums(a.k, a.x, a.xdot, self.flows()) if isinstance(a, Publish) else a
                for a in acts]
