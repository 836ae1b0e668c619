"""Drag frames of big meshes on a vertex subset (progressive refinement, docs/design.md section 7).

While the user drags the environment of a mesh with hundreds of thousands of vertices,
every per-vertex stage of a lighting change (transport kernels, exact key lights,
non-negative projection, shade, tone map) costs in proportion to the vertices, so fewer
lighting terms barely help.  A drag frame is therefore relit on a **vertex subset**:

* :func:`cluster_vertices` cuts the surface into cubic cells (and, within a cell, by the
  octant of the normal, so the two sides of a thin wall stay apart) and keeps one vertex
  per occupied cell, the one nearest the cell's centroid; every vertex's *parent* is the
  kept vertex of its cell;
* :func:`subset_data` is the :class:`TransportData` of the kept vertices: their rows of
  every transport group (the same stored codes and scales, so a kept vertex's products are
  the full engine's before the non-negative projection, whose per-channel factor comes
  from the subset's own sums), their visibility and thickness;
* :class:`SubsetRelight` runs an engine with the full engine's settings on it, with the
  projection's area weights summed over each cell (so the projection keeps the same
  surface means), and fills every vertex from its parent.

The drag frame is piecewise constant over cells of about ``sqrt(V / target)`` vertex
spacings; the full result replaces it once the drag stops.
"""

from __future__ import annotations

import numpy as np

from translume.app.relight.layout import Group, TransportData

#: Vertices a drag frame relights (the subset's size aimed at).
DRAG_VERTICES = 32_768


def cluster_vertices(vertices: np.ndarray, normals: np.ndarray, triangles: np.ndarray,
                     target: int = DRAG_VERTICES) -> tuple[np.ndarray, np.ndarray]:
    """(rows, parent): the kept vertices ascending (S,) int64, S about ``target``, and for
    every vertex the position in ``rows`` of its cell's kept vertex (V,) int64 (a kept
    vertex is its own parent).  Meshes of at most ``target`` vertices keep every vertex."""
    v = np.asarray(vertices, np.float64)
    n = len(v)
    if n <= target:
        return np.arange(n, dtype=np.int64), np.arange(n, dtype=np.int64)
    t = np.asarray(triangles, np.int64)
    if len(t):
        area = 0.5 * np.linalg.norm(np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]]), axis=1).sum()
    else:
        area = 0.0
    lo = v.min(axis=0)
    extent = float(np.max(v.max(axis=0) - lo)) or 1.0
    h = np.sqrt(area / target) if area > 0 else extent / np.cbrt(target)
    octant = ((np.asarray(normals) >= 0) * np.array([1, 2, 4])).sum(axis=1).astype(np.int64)
    best = None
    for _ in range(6):  # the occupied cells grow as 1/h^2 on a surface: a few corrections of h
        cell = np.floor((v - lo) / h).astype(np.int64)
        dims = cell.max(axis=0) + 1
        if float(dims[0]) * float(dims[1]) * float(dims[2]) * 8 < 2.0 ** 62:
            key = ((cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]) * 8 + octant
            uniq, inverse = np.unique(key, return_inverse=True)
        else:  # too many cells for one int64 key (a tiny surface in a huge box): unique rows
            uniq, inverse = np.unique(np.column_stack([cell, octant]), axis=0, return_inverse=True)
        if best is None or abs(len(uniq) - target) < abs(len(best[0]) - target):
            best = (uniq, inverse.reshape(-1))
        ratio = len(uniq) / target
        if 0.85 < ratio < 1.15:
            break
        h *= np.sqrt(ratio)
    uniq, inverse = best
    m = len(uniq)
    count = np.bincount(inverse, minlength=m).astype(np.float64)
    centroid = np.stack([np.bincount(inverse, weights=v[:, k], minlength=m) for k in range(3)], axis=1)
    centroid /= count[:, None]
    d2 = ((v - centroid[inverse]) ** 2).sum(axis=1)
    order = np.lexsort((np.arange(n), d2, inverse))  # by cell, then nearest the centroid, then index
    first = np.ones(n, bool)
    first[1:] = inverse[order[1:]] != inverse[order[:-1]]
    kept_of_cell = np.empty(m, np.int64)
    kept_of_cell[inverse[order[first]]] = order[first]
    rows = np.sort(kept_of_cell)
    position = np.empty(n, np.int64)
    position[rows] = np.arange(len(rows))
    parent = position[kept_of_cell[inverse]]
    return rows, parent


def take_rows(g: Group, rows: np.ndarray) -> Group:
    """The group of vertices ``rows`` only (their stored entries unchanged), layout built."""
    rows = np.asarray(rows, np.int64)
    counts = g.offsets[rows + 1] - g.offsets[rows]
    off = np.zeros(len(rows) + 1, np.int64)
    np.cumsum(counts, out=off[1:])
    src = np.repeat(g.offsets[rows] - off[:-1], counts) + np.arange(off[-1], dtype=np.int64)
    return Group(g.name, off, g.index[src], np.ascontiguousarray(g.q[src]), np.ascontiguousarray(g.scale[rows]),
                 g.out_cols, g.basis).build()


def subset_data(data: TransportData, rows: np.ndarray) -> TransportData:
    """The :class:`TransportData` of vertices ``rows`` (no triangles: see :class:`SubsetRelight`)."""
    rows = np.asarray(rows, np.int64)

    def pick(x):
        return None if x is None else np.ascontiguousarray(x[rows])

    return TransportData(pick(data.vertices), pick(data.normals), np.zeros((0, 3), np.int32), data.eta,
                         data.material, {k: take_rows(g, rows) for k, g in data.groups.items()}, K=data.K,
                         phase_view=data.phase_view, albedo=data.albedo, name=data.name, vis16=pick(data.vis16),
                         thickness=pick(data.thickness), sigma_s=data.sigma_s, sigma_t=data.sigma_t, g=data.g,
                         multiple_view=data.multiple_view, unit_mm=data.unit_mm,
                         open_sky=None if data.open_sky is None else data.open_sky.subset(rows))


class SubsetRelight:
    """A drag-frame engine on a vertex subset of ``engine``'s data (see the module docstring)."""

    def __init__(self, engine, target: int | None = None) -> None:
        from translume.app.relight.engine import RelightEngine

        d = engine.data
        #: the full engine this subset stands in for
        self.full = engine
        self.rows, self.parent = cluster_vertices(d.vertices, d.normals, d.triangles, target or DRAG_VERTICES)
        self.data = subset_data(d, self.rows)
        self.engine = RelightEngine(self.data, light_terms=engine.light_terms, weighted=engine.weighted,
                                    groups=tuple(sorted(engine.active)), key_lights=engine.key_lights,
                                    nonnegative=engine.nonnegative, layout=engine.layout)
        if engine.weighted:  # select by the whole mesh's transport energy, as the full engine does
            self.engine._weights = engine._weights
        full = engine._vertex_areas()
        self.engine._areas = np.bincount(self.parent, weights=full, minlength=len(self.rows))

    @property
    def vertices(self) -> int:
        return len(self.rows)

    def relight(self, source, rotation_deg: float, light_terms: int, eye, components) -> np.ndarray:
        """(S, 3) float32 radiance of the kept vertices under ``source`` rotated by ``rotation_deg``."""
        eng = self.engine
        eng.compute_only(components)
        if eng.light_terms != light_terms:
            eng.set_light_terms(light_terms, relight=False)
        eng.set_environment(source, rotation_deg)
        if not components:
            return np.zeros((len(self.rows), 3), np.float32)
        return eng.shade(eye, components)

    def fill(self, x: np.ndarray) -> np.ndarray:
        """Per-vertex values of the whole mesh from per-subset values ``x`` (S, ...)."""
        return np.take(x, self.parent, axis=0)  # 5x faster than x[self.parent] for (V, 3) rows here
