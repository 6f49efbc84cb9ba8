"""Undirected communication graphs: Laplacian, oriented incidence matrix, lambda_2.

Agents are 1-based in scenario files and messages (as in the paper) and 0-based in arrays.
The oriented incidence matrix follows Remark 4 and the example of Section V-A: for the edge
e = (i, j) with i < j, ``B[i, e] = +1`` and ``B[j, e] = -1``; edges are ordered
lexicographically, which reproduces the paper's B for Fig. 2(a) exactly.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import scipy.sparse as sp

from dat_mesh.errors import GraphError


def normalize_edges(edges: Iterable[Sequence[int]], n: int, *, one_based: bool = True) -> np.ndarray:
    """Return a canonical (E, 2) int array of 0-based edges with i < j, sorted, no repeats.

    Raises GraphError naming the offending edge (self loop, agent out of range, duplicate).
    """
    off = 1 if one_based else 0
    arr = np.asarray(edges if not isinstance(edges, np.ndarray) else edges)
    if arr.ndim == 2 and arr.shape[1] == 2 and arr.dtype.kind in "iu" and arr.shape[0] > 1000:
        # large graphs: the same checks, vectorised
        a = arr.astype(np.int64) - off
        if a.min() < 0 or a.max() >= n or np.any(a[:, 0] == a[:, 1]):
            return normalize_edges(arr[: 0].tolist() + _first_bad(arr, n, off), n,
                                   one_based=one_based)
        a = np.sort(a, axis=1)
        u = np.unique(a, axis=0)
        if u.shape[0] != a.shape[0]:
            raise GraphError("an edge is listed twice")
        return u
    out: list[tuple[int, int]] = []
    seen: set[tuple[int, int]] = set()
    for raw in edges:
        if len(raw) != 2:
            raise GraphError(f"edge {tuple(raw)!r} must name exactly two agents")
        i, j = int(raw[0]), int(raw[1])
        for v in (i, j):
            if not off <= v < n + off:
                lo, hi = off, n - 1 + off
                raise GraphError(
                    f"edge ({i}, {j}) names agent {v}, but the network has {n} agents "
                    f"(ids {lo}..{hi})"
                )
        if i == j:
            raise GraphError(f"edge ({i}, {j}) is a self loop")
        e = (min(i, j) - off, max(i, j) - off)
        if e in seen:
            raise GraphError(f"edge ({i}, {j}) is listed twice")
        seen.add(e)
        out.append(e)
    arr = np.array(sorted(out), dtype=np.int64).reshape(-1, 2)
    return arr


def _first_bad(arr: np.ndarray, n: int, off: int) -> list[list[int]]:
    for a, b in arr.tolist():
        if not (off <= a < n + off and off <= b < n + off) or a == b:
            return [[a, b]]
    return []


@dataclass(frozen=True)
class Topology:
    """An undirected graph on ``n`` agents with 0-based canonical ``edges`` of shape (E, 2)."""

    n: int
    edges: np.ndarray
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    @classmethod
    def from_edges(cls, n: int, edges: Iterable[Sequence[int]], *, one_based: bool = True) -> Topology:
        if n < 1:
            raise GraphError(f"a network needs at least one agent, got n = {n}")
        return cls(n=n, edges=normalize_edges(edges, n, one_based=one_based))

    @property
    def n_edges(self) -> int:
        return int(self.edges.shape[0])

    def incidence(self) -> np.ndarray:
        """Oriented incidence matrix B, shape (N, E) (Remark 4)."""
        B = np.zeros((self.n, self.n_edges))
        cols = np.arange(self.n_edges)
        B[self.edges[:, 0], cols] = 1.0
        B[self.edges[:, 1], cols] = -1.0
        return B

    def incidence_sparse(self) -> sp.csr_matrix:
        """B as a CSR matrix (N, E), for the vectorised simulator."""
        import scipy.sparse as sp  # agent processes never need scipy: keep it out of them

        if "Bs" not in self._cache:
            e = self.n_edges
            rows = np.concatenate([self.edges[:, 0], self.edges[:, 1]])
            cols = np.concatenate([np.arange(e), np.arange(e)])
            vals = np.concatenate([np.ones(e), -np.ones(e)])
            self._cache["Bs"] = sp.csr_matrix((vals, (rows, cols)), shape=(self.n, e))
        return self._cache["Bs"]

    def adjacency(self) -> np.ndarray:
        A = np.zeros((self.n, self.n))
        A[self.edges[:, 0], self.edges[:, 1]] = 1.0
        A[self.edges[:, 1], self.edges[:, 0]] = 1.0
        return A

    def laplacian(self) -> np.ndarray:
        """L = D - A = B B^T (Lemma 1), shape (N, N)."""
        A = self.adjacency()
        return np.diag(A.sum(axis=1)) - A

    def lambda2(self) -> float:
        """Algebraic connectivity: the second smallest eigenvalue of L (0 if disconnected)."""
        if self.n < 2:
            return 0.0
        return float(np.linalg.eigvalsh(self.laplacian())[1])

    def neighbours(self, i: int) -> list[int]:
        """0-based neighbours of 0-based agent i, ascending."""
        e = self.edges
        nb = np.concatenate([e[e[:, 0] == i, 1], e[e[:, 1] == i, 0]])
        return sorted(int(v) for v in nb)

    def components(self, live: np.ndarray | None = None) -> list[list[int]]:
        """Connected components (0-based, ascending) of the graph induced by ``live``."""
        live_mask = np.ones(self.n, bool) if live is None else np.asarray(live, bool)
        sub = self.induced(live_mask)
        parent = list(range(self.n))  # union-find: no scipy in agent processes

        def find(a: int) -> int:
            while parent[a] != a:
                parent[a] = parent[parent[a]]
                a = parent[a]
            return a

        for a, b in sub.edges.tolist():
            ra, rb = find(a), find(b)
            if ra != rb:
                parent[max(ra, rb)] = min(ra, rb)
        comps: dict[int, list[int]] = {}
        for i in np.flatnonzero(live_mask).tolist():
            comps.setdefault(find(i), []).append(i)
        return sorted(comps.values())

    def is_connected(self, live: np.ndarray | None = None) -> bool:
        return len(self.components(live)) <= 1

    def induced(self, live: np.ndarray) -> Topology:
        """The graph induced by the live agents (Fig. 2(b)): same n, edges between live agents."""
        live = np.asarray(live, bool)
        keep = live[self.edges[:, 0]] & live[self.edges[:, 1]]
        return Topology(n=self.n, edges=self.edges[keep])

    def sorted_edges(self, live: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(a, b) of the edges induced by ``live``, a < b, in (a, b) order (kernels.couple_edges).

        int32: half the memory traffic of the coupling loop at large N."""
        e = self.edges if live is None else self.induced(live).edges
        e = np.sort(e, axis=1)
        e = e[np.lexsort((e[:, 1], e[:, 0]))]
        return np.ascontiguousarray(e[:, 0], np.int32), np.ascontiguousarray(e[:, 1], np.int32)

    def induced_lambda2(self, live: np.ndarray) -> float:
        """lambda_2 of the Laplacian restricted to the live agents."""
        live = np.asarray(live, bool)
        idx = np.flatnonzero(live)
        if idx.size < 2:
            return 0.0
        L = self.induced(live).laplacian()[np.ix_(idx, idx)]
        return float(np.linalg.eigvalsh(L)[1])

    def edges_one_based(self) -> list[list[int]]:
        return (self.edges + 1).tolist()


def random_sparse_graph(n: int, mean_degree: float, seed: int) -> Topology:
    """A connected random graph: a ring (for connectivity) plus random chords to the mean degree."""
    rng = np.random.default_rng(seed)
    ring = np.stack([np.arange(n), (np.arange(n) + 1) % n], axis=1)
    extra = max(0, int(round(n * mean_degree / 2)) - n)
    a = rng.integers(0, n, size=extra)
    b = rng.integers(0, n, size=extra)
    chords = np.stack([a, b], axis=1)
    allE = np.concatenate([ring, chords])
    allE = allE[allE[:, 0] != allE[:, 1]]
    allE = np.sort(allE, axis=1)
    allE = np.unique(allE, axis=0)
    return Topology(n=n, edges=allE.astype(np.int64))
