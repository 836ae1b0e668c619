"""Topology of triangle meshes: half-edges, their undirected keys, boundary edges and loops.

Shared by the mesh generators (``translume.assets.teapot`` caps the teapot's open rims
along its boundary loops) and the loader's validation (``translume.bake.mesh``: open and
non-manifold edges).  Triangles are (F, 3) integer vertex indices; a half-edge (a, b) runs
from corner k to corner k + 1 of a triangle.
"""

from __future__ import annotations

import numpy as np


def edge_keys(triangles: np.ndarray, nv: int) -> tuple[np.ndarray, np.ndarray]:
    """Directed half-edges (3F, 2) int64 in triangle order and their undirected keys."""
    t = triangles.astype(np.int64)
    he = np.stack([t, np.roll(t, -1, axis=1)], axis=2).reshape(-1, 2)
    lo, hi = np.minimum(he[:, 0], he[:, 1]), np.maximum(he[:, 0], he[:, 1])
    return he, lo * nv + hi


def run_counts(keys: np.ndarray) -> np.ndarray:
    """For each element of keys (N,) int64, how many elements share its value."""
    order = np.argsort(keys, kind="stable")
    ks = keys[order]
    starts = np.flatnonzero(np.concatenate([[True], ks[1:] != ks[:-1]]))
    runs = np.diff(np.append(starts, len(ks)))
    out = np.empty(len(keys), dtype=np.int64)
    out[order] = np.repeat(runs, runs)
    return out


def boundary_edges(triangles: np.ndarray, n_vertices: int | None = None) -> np.ndarray:
    """(B, 2) int64 directed boundary half-edges: edges used by exactly one triangle."""
    nv = int(triangles.max()) + 1 if n_vertices is None else int(n_vertices)
    he, key = edge_keys(triangles, nv)
    return he[run_counts(key) == 1]


def boundary_loops(triangles: np.ndarray, n_vertices: int | None = None) -> list[np.ndarray]:
    """Closed boundary walks, each an int64 array of vertex indices (in edge order).

    A vertex with several outgoing boundary edges (a pinch) splits into separate walks;
    chains that do not close (only on broken input) are returned open.
    """
    edges = boundary_edges(triangles, n_vertices)
    outgoing: dict[int, list[int]] = {}
    for i, a in enumerate(edges[:, 0].tolist()):
        outgoing.setdefault(a, []).append(i)
    used = np.zeros(len(edges), bool)
    loops = []
    for start in range(len(edges)):
        if used[start]:
            continue
        walk, e = [], start
        while not used[e]:
            used[e] = True
            walk.append(int(edges[e, 0]))
            nxt = [j for j in outgoing.get(int(edges[e, 1]), []) if not used[j]]
            if not nxt:
                break
            e = nxt[0]
        loops.append(np.array(walk, dtype=np.int64))
    return loops
