"""Small seeded test graphs (symmetric k-nearest-neighbour waypoint graphs)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from agent.core.graph import CompiledGraph, compile_graph


def knn_graph(n: int, seed: int, half_m: float = 3000.0, k: int = 5, n_targets: int = 3) -> CompiledGraph:
    rng = np.random.default_rng(seed)
    ne = rng.uniform(-half_m, half_m, (n, 2))
    ne[0] = 0.0
    _, idx = cKDTree(ne).query(ne, k=k + 1)
    src = np.repeat(np.arange(n), k)
    dst = idx[:, 1:].ravel()
    pairs = set(zip(src.tolist(), dst.tolist()))
    pairs |= {(b, a) for a, b in pairs}
    pairs = np.array(sorted(pairs))
    targets = np.concatenate([[0], rng.choice(np.arange(1, n), size=n_targets - 1, replace=False)])
    return compile_graph(ne, pairs[:, 0], pairs[:, 1], targets)
