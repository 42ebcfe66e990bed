"""Weighted directed graph in the paper's convention (section 2.1).

a_ij > 0 when agent i listens to agent j (edge (j, i) in the paper), d_i = sum_j a_ij is the
in-degree, L = D - A. Pure functions, no I/O.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np

# numpy is imported inside the matrix functions only: agent processes load topologies but
# never need a matrix, and skipping numpy saves ~0.1 s of start-up and ~10 MB per process.


@dataclass(frozen=True)
class Edge:
    """Agent `listener` uses agent `source`'s state with weight a_{listener,source} > 0."""

    listener: str
    source: str
    weight: float


@dataclass(frozen=True)
class Graph:
    ids: tuple[str, ...]
    edges: tuple[Edge, ...]

    @property
    def index(self) -> dict[str, int]:
        return {agent_id: k for k, agent_id in enumerate(self.ids)}

    def in_neighbours(self, agent_id: str) -> tuple[tuple[str, float], ...]:
        """(j, a_ij) for every j that agent i listens to, in the order of `ids` (fixes the
        summation order of xi_i so every runner adds the same floats in the same order)."""
        order = self.index
        found = [(e.source, e.weight) for e in self.edges if e.listener == agent_id]
        return tuple(sorted(found, key=lambda jw: order[jw[0]]))

    def out_neighbours(self, agent_id: str) -> tuple[str, ...]:
        """Agents that listen to `agent_id`."""
        order = self.index
        return tuple(sorted({e.listener for e in self.edges if e.source == agent_id},
                            key=order.__getitem__))


def adjacency(graph: Graph) -> np.ndarray:
    import numpy as np
    index = graph.index
    a = np.zeros((len(graph.ids), len(graph.ids)))
    for e in graph.edges:
        a[index[e.listener], index[e.source]] += e.weight
    return a


def laplacian(graph: Graph) -> np.ndarray:
    """L = D - A with D the in-degree matrix."""
    import numpy as np
    a = adjacency(graph)
    return np.diag(a.sum(axis=1)) - a


def _reachable(start: int, succ: Sequence[Sequence[int]]) -> set[int]:
    seen, stack = {start}, [start]
    while stack:
        for nxt in succ[stack.pop()]:
            if nxt not in seen:
                seen.add(nxt)
                stack.append(nxt)
    return seen


def unreachable_pairs(graph: Graph) -> list[tuple[str, str]]:
    """Pairs (from, to) with no directed path of information flow from `from` to `to`; empty
    exactly when the graph is strongly connected (Assumption 2)."""
    n, index = len(graph.ids), graph.index
    forward: list[list[int]] = [[] for _ in range(n)]   # information flows source -> listener
    backward: list[list[int]] = [[] for _ in range(n)]
    for e in graph.edges:
        forward[index[e.source]].append(index[e.listener])
        backward[index[e.listener]].append(index[e.source])
    root_out, root_in = _reachable(0, forward), _reachable(0, backward)
    missing = [(graph.ids[0], graph.ids[k]) for k in range(n) if k not in root_out]
    missing += [(graph.ids[k], graph.ids[0]) for k in range(n) if k not in root_in]
    return missing


def is_strongly_connected(graph: Graph) -> bool:
    return not unreachable_pairs(graph)


def omega(graph: Graph) -> np.ndarray:
    """Left eigenvector of L for the zero eigenvalue, normalised to sum 1 (section 2.1).

    Solves omega^T L = 0, 1^T omega = 1 as one least-squares system; for a strongly connected
    graph the solution is unique and positive.
    """
    import numpy as np
    lap = laplacian(graph)
    n = lap.shape[0]
    system = np.vstack([lap.T, np.ones((1, n))])
    rhs = np.zeros(n + 1)
    rhs[-1] = 1.0
    w, *_ = np.linalg.lstsq(system, rhs, rcond=None)
    return w
