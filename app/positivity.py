"""Mean-preserving non-negative projection of per-vertex products.

A truncated, quantised transport read by a sun can come out below zero at a few
vertices (ringing of the cut at one direction), which a renderer shows as black or
dark-teal dots.  Clamping them would brighten the image on average and hide the
bias.  Instead, per channel, the negative values are set to zero and the positive
ones are scaled by one factor so that the surface integral (the vertex-area-weighted
sum) is unchanged:

    x'_v = max(x_v, 0) * s,   s = sum_v A_v x_v / sum_v A_v max(x_v, 0)

(``x' = 0`` everywhere when the integral itself is not positive).  The engine projects
the multiple-scattering and baseline products (view independent) at each lighting
change, and the single-scattering radiance toward the eye (view dependent: its
products, read through the K-term phase table, can sum below zero) at each view change.  The mean of the
component over the surface is kept exactly; the values of vertices that were
positive change by the factor ``s``, which is 1 - (negative mass / positive mass)
and, with the few small negatives the engine produces, within a fraction of a
percent of 1 (``translume bench quality`` measures the result against exact
references).
"""

from __future__ import annotations

import numpy as np

import translume.bake  # noqa: F401  (before the kernels: numba's cache folder, bake.kernel_cache_dir)
from numba import njit, prange


def vertex_areas(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(V,) float64: one third of the area of the triangles around each vertex."""
    v = np.asarray(vertices, np.float64)
    t = np.asarray(triangles, np.int64)
    area = 0.5 * np.linalg.norm(np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]]), axis=1)
    out = np.zeros(len(v))
    for k in range(3):
        np.add.at(out, t[:, k], area / 3.0)
    return out


@njit(cache=True, parallel=True)
def project_nonnegative(x, area):
    """In place on ``x`` (V, C) float32: the projection of the module docstring, per column.

    Returns the number of negative entries that were projected.
    """
    nv, nc = x.shape
    count = 0
    scale = np.empty(nc)  # filled by plain loops: np.ones / np.zeros would be parallel regions here
    touch = np.empty(nc, np.bool_)
    for c in range(nc):
        scale[c] = 1.0
        touch[c] = False
    for c in range(nc):  # the sums in vertex order, one column at a time (the same numbers on any thread count)
        tot = 0.0
        pos = 0.0
        neg = 0
        for v in range(nv):
            a = area[v] * x[v, c]
            tot += a
            if x[v, c] > 0:
                pos += a
            elif x[v, c] < 0:
                neg += 1
        if neg:
            count += neg
            touch[c] = True
            scale[c] = tot / pos if tot > 0 and pos > 0 else 0.0
    if count == 0:
        return 0
    for v in prange(nv):  # one parallel region for every projected column
        for c in range(nc):
            if touch[c]:
                x[v, c] = x[v, c] * scale[c] if x[v, c] > 0 else 0.0
    return count
