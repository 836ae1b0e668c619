"""The octree over the surface samples of the Jensen-Buhler hierarchy (``bake.hierarchy``).

Morton order, single-child chains collapsed; each node holds its area, area-weighted
centroid and mean normal, bounding box, the spread of its samples about the centroid
and mean normal (the oriented profiles' fade test), and the clustered vector
``sum_i A_i E_i`` truncated to its ``node_terms`` largest coefficients.  The topology
and geometry (:func:`build_tree`) are built once; :func:`with_vectors` clusters a set of
sample vectors on them (the bake's irradiance, a key light's).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from .spherical import morton_codes, top_k_select

MAX_LEVEL = 10  # Morton bits per axis (bake.spherical.morton_codes)


@dataclass(frozen=True)
class Octree:
    """Octree arrays (node order: breadth first, children contiguous, parents first).

    order      : (S,) int64 sample permutation (Morton order)
    lo, hi     : (N,) int64 range of sorted samples under each node
    child0, nchild : (N,) int64 first child and child count (0 for leaves)
    area       : (N,) float64 mm^2;  centroid, bmin, bmax : (N, 3) float64 mm
    vcount     : (N,) int64 number of stored coefficients;  vidx (N, K) int32;  vval (N, K) float32
    normal     : (N, 3) float64 area-weighted mean sample normal (length <= 1; zeros
                 when the tree was built without normals)
    spread     : (N, 5) float64 per node (t, r, c, sqrt(1 - c^2), 1 / |normal|): the samples'
                 largest distance from the plane through the centroid normal to the mean
                 normal (mm), from the centroid (mm), and the smallest n_i . (unit mean
                 normal); the bounds of the oriented profiles' fade test
                 (``bake.hierarchy._fade_range``; a node without a mean normal has c = -1)
    """

    order: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    child0: np.ndarray
    nchild: np.ndarray
    area: np.ndarray
    centroid: np.ndarray
    bmin: np.ndarray
    bmax: np.ndarray
    vcount: np.ndarray
    vidx: np.ndarray
    vval: np.ndarray
    normal: np.ndarray
    spread: np.ndarray

    @property
    def nodes(self) -> int:
        return len(self.lo)


@nb.njit(cache=True)
def _build_topology(codes: np.ndarray, leaf_size: int):
    n = codes.shape[0]
    cap = (MAX_LEVEL + 1) * n + 1
    lo = np.empty(cap, dtype=np.int64)
    hi = np.empty(cap, dtype=np.int64)
    level = np.empty(cap, dtype=np.int64)
    child0 = np.zeros(cap, dtype=np.int64)
    nchild = np.zeros(cap, dtype=np.int64)
    lo[0], hi[0], level[0] = 0, n, 0
    count = 1
    head = 0
    while head < count:
        a, b, lev = lo[head], hi[head], level[head]
        if b - a > leaf_size:
            # descend through levels where all samples share one octant
            while lev < MAX_LEVEL:
                shift = 3 * (MAX_LEVEL - lev - 1)
                if (codes[a] >> shift) & 7 != (codes[b - 1] >> shift) & 7:
                    break
                lev += 1
            if lev < MAX_LEVEL:
                shift = 3 * (MAX_LEVEL - lev - 1)
                child0[head] = count
                s = a
                while s < b:
                    digit = (codes[s] >> shift) & 7
                    e = s
                    while e < b and (codes[e] >> shift) & 7 == digit:
                        e += 1
                    lo[count], hi[count], level[count] = s, e, lev + 1
                    count += 1
                    s = e
                nchild[head] = count - child0[head]
        head += 1
    return lo[:count].copy(), hi[:count].copy(), child0[:count].copy(), nchild[:count].copy()


@nb.njit(cache=True)
def _select(acc, touched, nt, k, out_idx, out_val, mags):
    """Write the k largest (sum of squares over channels) touched entries, sorted by index
    (ties to the earlier touched; :func:`bake.spherical.top_k_select`)."""
    nc = acc.shape[1]
    for j in range(nt):
        m = 0.0
        for c in range(nc):
            m += acc[touched[j], c] * acc[touched[j], c]
        mags[j] = m
    pos = np.empty(min(k, nt), dtype=np.int64)
    n = top_k_select(mags[:nt], k, pos, False)
    sel = np.sort(touched[pos[:n]])
    for j in range(n):
        out_idx[j] = sel[j]
        for c in range(nc):
            out_val[j, c] = acc[sel[j], c]
    return n


@nb.njit(cache=True)
def _node_geometry(points, normals, areas, order, lo, hi, child0, nchild):
    nn = lo.shape[0]
    area = np.zeros(nn)
    cen = np.zeros((nn, 3))
    nrm = np.zeros((nn, 3))
    bmin = np.full((nn, 3), np.inf)
    bmax = np.full((nn, 3), -np.inf)
    for node in range(nn - 1, -1, -1):
        if nchild[node] == 0:
            for s in range(lo[node], hi[node]):
                i = order[s]
                area[node] += areas[i]
                for a in range(3):
                    cen[node, a] += areas[i] * points[i, a]
                    nrm[node, a] += areas[i] * normals[i, a]
                    bmin[node, a] = min(bmin[node, a], points[i, a])
                    bmax[node, a] = max(bmax[node, a], points[i, a])
        else:
            for ch in range(child0[node], child0[node] + nchild[node]):
                area[node] += area[ch]
                for a in range(3):
                    cen[node, a] += area[ch] * cen[ch, a]
                    nrm[node, a] += area[ch] * nrm[ch, a]
                    bmin[node, a] = min(bmin[node, a], bmin[ch, a])
                    bmax[node, a] = max(bmax[node, a], bmax[ch, a])
        for a in range(3):
            cen[node, a] /= max(area[node], 1e-300)
            nrm[node, a] /= max(area[node], 1e-300)
    return area, cen, bmin, bmax, nrm


@nb.njit(cache=True)
def _node_spread(points, normals, order, lo, hi, cen, nrm):
    """(N, 5) ``Octree.spread``: each node's samples against its centroid and mean normal."""
    nn = lo.shape[0]
    out = np.zeros((nn, 5))
    for node in range(nn):
        ln = math.sqrt(nrm[node, 0] ** 2 + nrm[node, 1] ** 2 + nrm[node, 2] ** 2)
        mx, my, mz = (nrm[node, 0] / ln, nrm[node, 1] / ln, nrm[node, 2] / ln) if ln > 0.0 else (0.0, 0.0, 0.0)
        t = 0.0
        r2 = 0.0
        c = 1.0
        for s in range(lo[node], hi[node]):
            i = order[s]
            dx = points[i, 0] - cen[node, 0]
            dy = points[i, 1] - cen[node, 1]
            dz = points[i, 2] - cen[node, 2]
            t = max(t, abs(dx * mx + dy * my + dz * mz))
            r2 = max(r2, dx * dx + dy * dy + dz * dz)
            c = min(c, normals[i, 0] * mx + normals[i, 1] * my + normals[i, 2] * mz)
        out[node, 0] = t
        out[node, 1] = math.sqrt(r2)
        if ln <= 0.0:
            c = -1.0
        out[node, 2] = c
        out[node, 3] = math.sqrt(max(1.0 - c * c, 0.0))
        out[node, 4] = 1.0 / ln if ln > 0.0 else 0.0
    return out


@nb.njit(cache=True)
def _node_vectors(s_off, s_idx, s_val, areas, order, lo, hi, child0, nchild, size, k):
    nn = lo.shape[0]
    vcount = np.zeros(nn, dtype=np.int64)
    vidx = np.zeros((nn, k), dtype=np.int32)
    vval = np.zeros((nn, k), dtype=np.float32)
    acc = np.zeros((size, 1))
    stamp = np.full(size, -1, dtype=np.int64)
    touched = np.empty(size, dtype=np.int64)
    mags = np.empty(size)
    oi = np.empty(k, dtype=np.int64)
    ov = np.empty((k, 1))
    for node in range(nn - 1, -1, -1):
        nt = 0
        if nchild[node] == 0:
            for s in range(lo[node], hi[node]):
                i = order[s]
                for e in range(s_off[i], s_off[i + 1]):
                    j = s_idx[e]
                    if stamp[j] != node:
                        stamp[j] = node
                        acc[j, 0] = 0.0
                        touched[nt] = j
                        nt += 1
                    acc[j, 0] += areas[i] * s_val[e]
        else:
            for ch in range(child0[node], child0[node] + nchild[node]):
                for e in range(vcount[ch]):
                    j = vidx[ch, e]
                    if stamp[j] != node:
                        stamp[j] = node
                        acc[j, 0] = 0.0
                        touched[nt] = j
                        nt += 1
                    acc[j, 0] += vval[ch, e]
        m = _select(acc, touched, nt, k, oi, ov, mags)
        vcount[node] = m
        for e in range(m):
            vidx[node, e] = oi[e]
            vval[node, e] = ov[e, 0]
    return vcount, vidx, vval


def build_tree(points: np.ndarray, areas: np.ndarray, leaf_size: int = 8,
               normals: np.ndarray | None = None) -> Octree:
    """The octree's topology and node geometry, without node vectors (``vcount`` zero,
    ``vidx``/``vval`` of width 0): :func:`with_vectors` clusters a set of sample vectors
    on it, so that several sets (the bake's irradiance, a key light's) share one tree."""
    points = np.ascontiguousarray(points, dtype=np.float64)
    lo_c = points.min(axis=0)
    extent = float((points.max(axis=0) - lo_c).max()) or 1.0
    codes = morton_codes(points, lo_c, (1 << MAX_LEVEL) / (extent * (1 + 1e-9)), MAX_LEVEL)
    order = np.argsort(codes, kind="stable")
    lo, hi, child0, nchild = _build_topology(codes[order], leaf_size)
    nrm_s = (np.zeros_like(points) if normals is None
             else np.ascontiguousarray(normals, dtype=np.float64).reshape(points.shape))
    area, cen, bmin, bmax, nrm = _node_geometry(points, nrm_s, np.asarray(areas, np.float64), order, lo, hi,
                                                child0, nchild)
    nn = len(lo)
    spread = _node_spread(points, nrm_s, order, lo, hi, cen, nrm)
    return Octree(order, lo, hi, child0, nchild, area, cen, bmin, bmax, np.zeros(nn, np.int64),
                  np.zeros((nn, 0), np.int32), np.zeros((nn, 0), np.float32), nrm, spread)


def with_vectors(tree: Octree, areas: np.ndarray, offsets: np.ndarray, index: np.ndarray, values: np.ndarray,
                 size: int, node_terms: int) -> Octree:
    """``tree`` with the clustered node vectors of the sample vectors (CSR ``offsets``,
    ``index``, ``values`` of dense length ``size``, area weighted), each node keeping its
    ``node_terms`` largest coefficients; the topology arrays are shared, not copied."""
    vcount, vidx, vval = _node_vectors(np.asarray(offsets, np.int64), np.asarray(index, np.int64),
                                       np.asarray(values, np.float64), np.asarray(areas, np.float64),
                                       tree.order, tree.lo, tree.hi, tree.child0, tree.nchild, int(size),
                                       int(node_terms))
    return Octree(tree.order, tree.lo, tree.hi, tree.child0, tree.nchild, tree.area, tree.centroid, tree.bmin,
                  tree.bmax, vcount, vidx, vval, tree.normal, tree.spread)


def build_octree(points: np.ndarray, areas: np.ndarray, offsets: np.ndarray, index: np.ndarray,
                 values: np.ndarray, size: int, node_terms: int = 128, leaf_size: int = 8,
                 normals: np.ndarray | None = None) -> Octree:
    """Build the octree and its clustered, truncated node vectors.

    points (S, 3) mm, areas (S,) mm^2, sample vectors in CSR form
    (offsets (S+1,), index (nnz,), values (nnz,) float) of dense length ``size``;
    normals (S, 3) unit sample normals for oriented profiles (None: zeros).
    """
    tree = build_tree(points, areas, leaf_size, normals)
    return with_vectors(tree, areas, offsets, index, values, size, node_terms)
