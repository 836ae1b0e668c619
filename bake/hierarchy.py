"""Jensen-Buhler two-pass hierarchy in the space of sparse wavelet transport vectors (any basis).

Pass 1 (elsewhere) gives per-sample irradiance transport vectors ``E_i``.  Here:

* an octree over the samples (``bake.octree``: Morton order, single-child chains
  collapsed), each node holding its area, area-weighted centroid, bounding box and the
  clustered vector ``sum_i A_i E_i`` truncated to its ``node_terms`` largest
  coefficients in the bake's wavelet basis (``bake.wavelet``: LeGall 5/3 by default,
  Haar with ``--wavelet haar``; colourless: only ``R_d`` carries colour);
* per vertex, a traversal that uses a node's cluster when the node is
  farther than its own box and subtends a solid angle ``A_node / d^2 <
  epsilon``, recurses otherwise, and sums single samples at the leaves (the
  oriented profiles add the node's normal lever to ``A_node``: :data:`NORMAL_LEVER`):

      T_d(x_o) = sum_nodes R_d(|c_node - x_o|) * V_node   (per RGB channel)

``epsilon = 0`` opens every node: the exact sum over all samples.

``R_d`` enters as a table over ``t = sqrt(r / r_max)`` (linear interpolation),
so any radial profile can be used (:func:`profile_lookup` builds it); the oriented
profiles (``thin-*``) are evaluated per pair from both points' geometry instead.
Samples within a few spacings of the vertex follow the near-field disk rule
(:func:`near_field`, docs/design.md section 8).  :class:`Integrator` ties it together
for the bake.
"""

from __future__ import annotations

import copy
import math

import numba as nb
import numpy as np

from .octree import MAX_LEVEL, Octree, build_octree, build_tree, with_vectors  # noqa: F401 (build_octree: API)
from .oriented import FADE_DEPTH, far_face_axis, far_face_disk, far_face_weight, oriented_scalar, slab_disk_scalar
from .spherical import top_k_select

TABLE_SIZE = 8192
#: Oriented profiles: a cluster is used only if its mean normal is at least this long.
ORIENTED_COHERENCE = 0.7
#: Near-field disk radius in sample spacings (:func:`near_field`).
NEAR_SPACINGS = 5.0
#: Sampled share of the near disk's area above which it counts as complete.
NEAR_FULL = 0.85
#: The far face of a thin part joins the near rule while its depth is below this
#: fraction of the near radius (its disk then keeps a lateral radius >= 0.6 of it).
NEAR_FAR_DEPTH = 0.8
#: Most samples one vertex's near disk can hold (the rest get the point rule).
NEAR_CAPACITY = 256
#: Oriented profiles: a cluster read at its mean normal puts its image source z_v along
#: that normal, where a sample at angle theta from it puts its own z_v sin(theta) away.
#: A node counts as the disk A_node + pi (NORMAL_LEVER z_v sin(theta_max))^2 against
#: epsilon d^2 (z_v the largest channel's, theta_max the node's widest normal;
#: docs/design.md section 8, bake version 18).  On teapot-small in ketchup (z_v 18.5 mm
#: in red) the rim's vertices were 25% too dark in red with the bare area, at any epsilon
#: down to 0.05 (docs/BENCHMARKS.md, "Bake version 18").
NORMAL_LEVER = 1.0


def profile_lookup(vertices_mm: np.ndarray, points: np.ndarray, params) -> tuple[np.ndarray, float]:
    """(table, r_max) of the tabulated profile ``params`` (``bake.profiles.ProfileParams``) that
    the hierarchy evaluates for these vertices and samples: r_max spans both point sets."""
    from .profiles import evaluate_profile

    lo = np.minimum(vertices_mm.min(0), points.min(0))
    hi = np.maximum(vertices_mm.max(0), points.max(0))
    r_max = 1.01 * float(np.linalg.norm(hi - lo)) + 1e-9
    return profile_table(lambda r: evaluate_profile(params, r), r_max), r_max


def near_field(params, spacing_mm: float, spacings: float = NEAR_SPACINGS) -> tuple[float, np.ndarray]:
    """``near`` argument of :func:`evaluate_hierarchy`: (radius mm, disk integral (3,)).

    The disk integral is the base profile's closed form (for the oriented profiles the
    near samples are coplanar to first order, where they equal their base profile).
    """
    from .profiles import disk_reflectance

    radius = float(spacings) * float(spacing_mm)
    return radius, np.asarray(disk_reflectance(params, radius), np.float64).reshape(3)


def profile_table(profile, r_max: float, size: int = TABLE_SIZE) -> np.ndarray:
    """Tabulate ``profile(r) -> (..., 3)`` at ``r = r_max t^2`` for ``t`` uniform in [0, 1].

    Returns (3, size) float64.
    """
    t = np.linspace(0.0, 1.0, size)
    r = r_max * t * t
    # Profiles with an integrable 1/r pole at 0 (Burley) get a finite first entry.
    r[0] = 0.25 * r[1]
    vals = np.asarray(profile(r), dtype=np.float64)
    return np.ascontiguousarray(vals.T)


@nb.njit(cache=True, inline="always")
def _fade_range(x, xn, v, cen, nnrm, spread, node, z_f):
    """Bounds (lo, hi) of the fade's argument a_f = (x_o - x_i) . n_o + z_f n_i . n_o
    (``bake.oriented.evaluate_oriented``) over the samples of ``node``, from its
    ``Octree.spread``: the position term within t |n_o . m| + r sqrt(1 - (n_o . m)^2) of
    the centroid's, the angle between n_i and n_o within the angle between n_o and the
    unit mean normal m plus the samples' widest angle from m (cosines by the sum rule,
    no inverse cosine: this runs at every node a vertex visits)."""
    cm = 0.0
    a = 0.0
    for k in range(3):
        a += (x[v, k] - cen[node, k]) * xn[v, k]
        cm += nnrm[node, k] * xn[v, k]
    cm = min(max(cm * spread[node, 4], -1.0), 1.0)
    sm = math.sqrt(1.0 - cm * cm)
    pos = spread[node, 0] * abs(cm) + spread[node, 1] * sm
    c, sn = spread[node, 2], spread[node, 3]
    c_lo = -1.0 if cm < -c else cm * c - sm * sn   # cos(min(angle_o + angle_n, pi))
    c_hi = 1.0 if cm > c else cm * c + sm * sn     # cos(max(angle_o - angle_n, 0))
    return a - pos + z_f * c_lo, a + pos + z_f * c_hi


@nb.njit(cache=True, inline="always")
def _rd(table, c, r, inv_rmax):
    t = np.sqrt(min(r * inv_rmax, 1.0)) * (table.shape[1] - 1)
    i = min(int(t), table.shape[1] - 2)
    f = t - i
    return table[c, i] * (1.0 - f) + table[c, i + 1] * f


@nb.njit(cache=True, inline="always")
def _pair_weights(x, xn, v, pos, pnrm, j, d2, scale, oriented, packed, kind_code, table, inv_rmax):
    """float32 RGB weights of source j (a sample or a cluster: position pos[j], normal pnrm[j])
    at vertex v (x[v], normal xn[v]), d2 their squared distance, times ``scale``: the
    oriented profile from the pair's invariants, or the radial table."""
    if oriented:
        dno = 0.0
        dni = 0.0
        cio = 0.0
        nn_i = 0.0
        for a in range(3):
            dd = x[v, a] - pos[j, a]
            dno += dd * xn[v, a]
            dni += dd * pnrm[j, a]
            cio += pnrm[j, a] * xn[v, a]
            nn_i += pnrm[j, a] * pnrm[j, a]
        return (np.float32(oriented_scalar(packed, 0, d2, dno, dni, cio, nn_i, kind_code) * scale),
                np.float32(oriented_scalar(packed, 1, d2, dno, dni, cio, nn_i, kind_code) * scale),
                np.float32(oriented_scalar(packed, 2, d2, dno, dni, cio, nn_i, kind_code) * scale))
    r = np.sqrt(d2)
    return (np.float32(_rd(table, 0, r, inv_rmax) * scale), np.float32(_rd(table, 1, r, inv_rmax) * scale),
            np.float32(_rd(table, 2, r, inv_rmax) * scale))


@nb.njit(cache=True)
def _add_near(acc, near, near_rw, near_side, near_depth, near_lat2, nnear, areas, s_off, s_idx, s_val, near_r2,
              near_w, packed, kind_code):
    """The near-field rule (:func:`near_field`) for one vertex: add its near samples to ``acc``.

    The samples in the disk keep their point weights' shape but are scaled to the
    profile's exact integral over the disk, times its sampled coverage when that is
    clearly short (as at a thin edge).  Side 0 (the vertex's own face): ``near_w``.
    Side 1 (the far face of a thin part, oriented profiles): a flat slab of the samples'
    mean depth T through a disk of lateral radius sqrt(near_r2 - T^2)
    (``bake.oriented.slab_disk_scalar``), times the face's coverage of that disk weighed
    per channel by the slab's transmission kernel about the point below the vertex
    (``bake.oriented.far_face_weight``, at least a spacing wide, ``far_face_disk``), so that a far face
    lying off to one side (the inner wall of a rim beside the vertex) counts for the
    share of the transmission it carries, not for its bare area (that was 2-16x too
    bright); when T > NEAR_FAR_DEPTH * radius the point rule stays.
    """
    for side in range(2):
        a_near = 0.0
        t = np.zeros(3)
        depth = 0.0
        for e in range(nnear):
            if near_side[e] == side:
                a_near += areas[near[e]]
                lum = near_rw[e, 0] + near_rw[e, 1] + near_rw[e, 2]
                for c in range(3):
                    t[c] += near_rw[e, c]
                depth += lum * near_depth[e]
        if a_near == 0.0:
            continue
        f = np.ones(3)
        if side == 0:
            cover = min(1.0, a_near / (np.pi * near_r2 * NEAR_FULL))
            for c in range(3):
                f[c] = near_w[c] * cover / t[c] if t[c] > 0.0 else 0.0
        else:
            lum = t[0] + t[1] + t[2]
            depth = depth / lum if lum > 0.0 else 0.0
            rho2 = near_r2 - depth * depth
            if lum > 0.0 and depth * depth < NEAR_FAR_DEPTH * NEAR_FAR_DEPTH * near_r2:
                spacing = np.sqrt(near_r2) / NEAR_SPACINGS
                for c in range(3):
                    b = far_face_axis(packed, c, depth, spacing)
                    g_near = 0.0
                    for e in range(nnear):
                        if near_side[e] == side:
                            g_near += areas[near[e]] * far_face_weight(packed, c, b, near_lat2[e])
                    full = far_face_disk(packed, c, b, rho2)
                    cover = min(1.0, g_near / (full * NEAR_FULL)) if full > 0.0 else 0.0
                    want = slab_disk_scalar(packed, c, depth, np.sqrt(rho2), kind_code)
                    f[c] = want * cover / t[c] if t[c] > 0.0 else 0.0
        for e in range(nnear):
            if near_side[e] != side:
                continue
            i = near[e]
            w0 = np.float32(near_rw[e, 0] * f[0])
            w1 = np.float32(near_rw[e, 1] * f[1])
            w2 = np.float32(near_rw[e, 2] * f[2])
            for q in range(s_off[i], s_off[i + 1]):
                base = s_idx[q] * 3
                val = s_val[q]
                acc[base] += w0 * val
                acc[base + 1] += w1 * val
                acc[base + 2] += w2 * val


@nb.njit(cache=True)
def _select_dense(acc, nc, k, out_idx, out_val, mags):
    """Top-k (sum of squares over channels) nonzero entries of a dense (size * nc) accumulator
    into out_idx[:n] (ascending) and out_val[:n]; returns n.  mags: (size,) scratch."""
    size = acc.shape[0] // nc
    for j in range(size):
        m = 0.0
        for c in range(nc):
            a = acc[j * nc + c]
            m += a * a
        mags[j] = m
    n = top_k_select(mags, k, out_idx, True)
    for e in range(n):
        for c in range(nc):
            out_val[e, c] = acc[out_idx[e] * nc + c]
    return n


@nb.njit(parallel=True, cache=True, fastmath=True)
def _evaluate(x, xn, points, snrm, areas, s_off, s_idx, s_val, order, lo, hi, child0, nchild,
              narea, cen, bmin, bmax, nnrm, spread, vcount, vidx, vval, table, r_max, epsilon, margin,
              size, terms, chunk, packed, kind_code, oriented, coherence2, near_r2, near_w, use_normals):
    nv = x.shape[0]
    nc = 3  # RGB; the kernel is specialised for three channels
    out_n = np.zeros(nv, dtype=np.int64)
    out_idx = np.zeros((nv, terms), dtype=np.int32)
    out_val = np.zeros((nv, terms, nc), dtype=np.float32)
    visited = np.zeros(nv, dtype=np.int64)
    inv_rmax = 1.0 / r_max
    z_f = max(packed[0, 1], packed[1, 1], packed[2, 1])  # the fade's depth (bake.oriented, column z_r)
    lever = NORMAL_LEVER * max(packed[0, 2], packed[1, 2], packed[2, 2])  # z_v (column 2)
    nchunks = (nv + chunk - 1) // chunk
    for ck in nb.prange(nchunks):
        acc = np.zeros(size * nc, dtype=np.float32)
        mags = np.empty(size)
        stack = np.empty(8 * (MAX_LEVEL + 2) + 64, dtype=np.int64)
        near = np.empty(NEAR_CAPACITY, dtype=np.int64)
        near_rw = np.empty((NEAR_CAPACITY, 3))
        near_side = np.empty(NEAR_CAPACITY, dtype=np.int64)   # 0: the vertex's face, 1: the far face
        near_depth = np.empty(NEAR_CAPACITY)                   # far face: (x_o - x_i) . n_o
        near_lat2 = np.empty(NEAR_CAPACITY)                    # its squared lateral distance
        for v in range(ck * chunk, min(nv, (ck + 1) * chunk)):
            acc[:] = 0.0
            sp = 1
            stack[0] = 0
            nvis = 0
            nnear = 0
            while sp > 0:
                sp -= 1
                node = stack[sp]
                nvis += 1
                d2 = 0.0
                inside = True
                for a in range(3):
                    dd = cen[node, a] - x[v, a]
                    d2 += dd * dd
                    if x[v, a] < bmin[node, a] - margin or x[v, a] > bmax[node, a] + margin:
                        inside = False
                coherent = True
                extent = narea[node]
                if oriented:
                    arm = lever * spread[node, 3]  # z_v sin(theta_max)
                    extent += math.pi * arm * arm
                    nn_i = nnrm[node, 0] ** 2 + nnrm[node, 1] ** 2 + nnrm[node, 2] ** 2
                    coherent = nn_i >= coherence2
                    if coherent and not inside:
                        # the fade is a ramp: a node across it is opened, a node beyond it is nothing
                        f_lo, f_hi = _fade_range(x, xn, v, cen, nnrm, spread, node, z_f)
                        if f_hi <= -z_f * FADE_DEPTH:
                            continue
                        coherent = f_lo >= 0.0
                if (not inside) and coherent and extent < epsilon * d2:
                    w0, w1, w2 = _pair_weights(x, xn, v, cen, nnrm, node, d2, 1.0, oriented, packed, kind_code,
                                               table, inv_rmax)
                    for e in range(vcount[node]):
                        base = vidx[node, e] * 3
                        val = vval[node, e]
                        acc[base] += w0 * val
                        acc[base + 1] += w1 * val
                        acc[base + 2] += w2 * val
                elif nchild[node] == 0:
                    for s in range(lo[node], hi[node]):
                        i = order[s]
                        d2 = 0.0
                        for a in range(3):
                            dd = points[i, a] - x[v, a]
                            d2 += dd * dd
                        side = -1
                        if d2 < near_r2 and nnear < NEAR_CAPACITY:
                            cio = 0.0
                            dno = 0.0
                            for a in range(3):
                                cio += snrm[i, a] * xn[v, a]
                                dno += (x[v, a] - points[i, a]) * xn[v, a]
                            if cio > 0.5 or not use_normals:
                                side = 0
                            elif oriented and cio < -0.5 and dno > 0.0:
                                side = 1
                        w0, w1, w2 = _pair_weights(x, xn, v, points, snrm, i, d2, areas[i], oriented, packed,
                                                   kind_code, table, inv_rmax)
                        if side >= 0:  # weighed again after the traversal
                            near[nnear] = i
                            near_rw[nnear, 0] = w0
                            near_rw[nnear, 1] = w1
                            near_rw[nnear, 2] = w2
                            near_side[nnear] = side
                            near_depth[nnear] = dno
                            near_lat2[nnear] = max(d2 - dno * dno, 0.0)
                            nnear += 1
                            continue
                        for e in range(s_off[i], s_off[i + 1]):
                            base = s_idx[e] * 3
                            val = s_val[e]
                            acc[base] += w0 * val
                            acc[base + 1] += w1 * val
                            acc[base + 2] += w2 * val
                else:
                    for ch in range(child0[node], child0[node] + nchild[node]):
                        stack[sp] = ch
                        sp += 1
            if nnear > 0:
                _add_near(acc, near, near_rw, near_side, near_depth, near_lat2, nnear, areas, s_off, s_idx,
                          s_val, near_r2, near_w, packed, kind_code)
            visited[v] = nvis
            out_n[v] = _select_dense(acc, nc, terms, out_idx[v], out_val[v], mags)
    return out_n, out_idx, out_val, visited


def evaluate_hierarchy(tree: Octree, vertices_mm: np.ndarray, points: np.ndarray, areas: np.ndarray,
                       offsets: np.ndarray, index: np.ndarray, values: np.ndarray, size: int,
                       table: np.ndarray, r_max: float, epsilon: float, terms: int,
                       margin: float = 0.0, chunk: int = 64, oriented=None,
                       coherence: float = ORIENTED_COHERENCE, near: tuple | None = None,
                       normals: tuple | None = None):
    """Per-vertex T_d by hierarchical evaluation.

    vertices_mm (V, 3); samples and their CSR vectors as for :func:`build_octree`;
    table (C, T) from :func:`profile_table` with the same ``r_max``.
    oriented: None for a radial profile (the table), or ``(params, vertex_normals (V, 3),
    sample_normals (S, 3))`` for an oriented ``bake.profiles.ProfileParams``; the tree
    must then have been built with the sample normals.  A cluster is used only if its
    mean normal is at least ``coherence`` long (its samples roughly face one way).
    Returns (count (V,), index (V, terms) int32, values (V, terms, C) float32,
    visited nodes (V,)), entries beyond ``count`` being zero.  Pass
    ``terms=size`` to keep every touched coefficient (no truncation).
    near: None (a point rule everywhere) or ``(radius_mm, disk (3,))`` from
    :func:`near_field`: the point weights of the samples within ``radius_mm`` of a
    vertex (and facing its way: n_i . n_o > 0.5, when normals are known) are scaled
    so that they sum to ``disk``, the profile's exact integral over that disk, times
    the disk's sampled coverage (sum of their areas / (pi radius^2 NEAR_FULL), at most
    1).  normals: ``(vertex_normals (V, 3), sample_normals (S, 3))`` for that facing
    test when the profile is not oriented (oriented profiles pass them in ``oriented``).
    """
    nv = len(vertices_mm)
    near_r2, near_w = (0.0, np.zeros(3)) if near is None else (float(near[0]) ** 2,
                                                               np.asarray(near[1], np.float64).reshape(3))
    if oriented is None:
        packed, kind, flag = np.zeros((3, 7)), 0, False
        xn, sn = (np.zeros((nv, 3)), np.zeros((1, 3))) if normals is None else normals
    else:
        pp, xn, sn = oriented
        packed, kind, flag = pp.as_array(), pp.kind_code, True
    return _evaluate(np.ascontiguousarray(vertices_mm, dtype=np.float64),
                     np.ascontiguousarray(xn, dtype=np.float64),
                     np.ascontiguousarray(points, dtype=np.float64),
                     np.ascontiguousarray(sn, dtype=np.float64), np.asarray(areas, np.float64),
                     np.asarray(offsets, np.int64), np.asarray(index, np.int32),
                     np.asarray(values, np.float32), tree.order, tree.lo, tree.hi, tree.child0,
                     tree.nchild, tree.area, tree.centroid, tree.bmin, tree.bmax, tree.normal, tree.spread,
                     tree.vcount, tree.vidx, tree.vval, np.ascontiguousarray(table, dtype=np.float64),
                     float(r_max), float(epsilon), float(margin), int(size), int(terms), int(chunk),
                     packed, int(kind), flag, float(coherence) ** 2, near_r2, near_w,
                     bool(oriented is not None or normals is not None))


def apply_near_field(rd: np.ndarray, near: tuple, x_o: np.ndarray, n_o: np.ndarray, points: np.ndarray,
                     normals: np.ndarray, areas: np.ndarray, params=None) -> np.ndarray:
    """The near-field rule of :func:`evaluate_hierarchy` on dense point weights (numpy reference).

    rd (V, S, 3) profile values R(x_o, x_i) of vertices x_o (V, 3) with normals n_o and
    samples (S, 3) with normals and areas (S,); near from :func:`near_field`; params the
    ``ProfileParams`` (its far-face rule applies when it is oriented).  Returns rd with
    the near samples' values rescaled (a new array).
    """
    radius, disk = near
    r2 = radius * radius
    delta = x_o[:, None, :] - points[None, :, :]
    dist2 = (delta ** 2).sum(-1)
    cos_io = np.asarray(n_o) @ np.asarray(normals).T
    depth = np.einsum("vsk,vk->vs", delta, np.asarray(n_o, np.float64))
    ar = np.asarray(areas, np.float64)[None, :]
    out = np.array(rd, dtype=np.float64)
    sides = [(dist2 < r2) & (cos_io > 0.5)]
    if params is not None and params.oriented:
        sides.append((dist2 < r2) & (cos_io < -0.5) & (depth > 0.0))
    w = rd * ar[..., None]                                                    # point weights (V, S, 3)
    for side, inside in enumerate(sides):
        a_near = (inside * ar).sum(1)
        t = np.einsum("vs,vsc->vc", inside.astype(np.float64), w)
        if side == 0:
            cover = np.minimum(1.0, a_near / (np.pi * r2 * NEAR_FULL))
            want = np.asarray(disk)[None, :] * cover[:, None]
        else:
            lum = t.sum(1)
            mean_depth = np.einsum("vs,vs->v", inside * w.sum(-1), depth) / np.where(lum > 0, lum, 1.0)
            rho2 = r2 - mean_depth ** 2
            ok = (lum > 0) & (mean_depth ** 2 < NEAR_FAR_DEPTH ** 2 * r2)
            packed = params.as_array()
            lat2 = np.maximum(dist2 - depth ** 2, 0.0)
            spacing = radius / NEAR_SPACINGS
            # bake.oriented.far_face_axis / far_face_weight / far_face_disk, vectorised (V, S, 3)
            sg, zr = params.sigma_tr[None, None, :], params.z_r[None, None, :]
            b = np.maximum(np.maximum(mean_depth[:, None, None] - zr, zr), spacing)
            dd = np.sqrt(lat2[..., None] + b * b)
            g_near = np.einsum("vs,vsc->vc", inside * ar, b * (1.0 + sg * dd) * np.exp(-sg * dd) / dd ** 3)
            d_rho = np.sqrt(np.maximum(rho2, 0.0)[:, None] + b[:, 0] ** 2)
            full = 2.0 * np.pi * (np.exp(-sg[0] * b[:, 0]) - b[:, 0] * np.exp(-sg[0] * d_rho) / d_rho)
            cover = np.where(full > 0, np.minimum(1.0, g_near / np.where(full > 0, full, 1.0) / NEAR_FULL), 0.0)
            slab = np.array([[slab_disk_scalar(packed, c, float(mean_depth[k]), float(np.sqrt(max(rho2[k], 0.0))),
                                               params.kind_code) if ok[k] else 0.0 for c in range(3)]
                             for k in range(len(x_o))])
            want = np.where(ok[:, None], slab * cover, t)                       # not ok: the point rule
        scale = np.where(t > 0, want / np.where(t > 0, t, 1.0), 0.0)
        out = np.where(inside[..., None], out * scale[:, None, :], out)
    return out


class Integrator:
    """Everything the per-vertex hierarchical integration of one bake needs, built once.

    points, normals, areas: the samples (mm, unit, mm^2); offsets, index, values, size:
    their transport vectors in CSR form (``offsets`` None: the tree only, for
    :meth:`with_values`); vertices_mm, vertex_normals (V, 3); material
    and profile name; spacing_mm the sample spacing (the near-field disk and the
    octree's margin); epsilon the solid-angle criterion.  ``evaluate(rows, terms)`` runs
    :func:`evaluate_hierarchy` on a slice or index array of vertices.  The bake
    (bake.pipeline), the untruncated reference (app.relight) and the key lights'
    multiple scattering (app.keylight.KeyMultiple) share it, so all integrate with the
    same tree, profile table, orientation and near field.
    """

    def __init__(self, points, normals, areas, offsets, index, values, size: int, node_terms: int,
                 vertices_mm, vertex_normals, material, profile: str, spacing_mm: float, epsilon: float):
        from .profiles import profile_params

        self.params = profile_params(material, profile)
        self.points = np.ascontiguousarray(points, np.float64)
        self.normals = np.ascontiguousarray(normals, np.float64)
        self.areas = np.asarray(areas, np.float64)
        self.vertices = np.ascontiguousarray(vertices_mm, np.float64)
        self.vertex_normals = np.ascontiguousarray(vertex_normals, np.float64)
        self.tree = build_tree(self.points, self.areas, normals=self.normals if self.params.oriented else None)
        self.table, self.r_max = profile_lookup(self.vertices, self.points, self.params)
        self.near = near_field(self.params, spacing_mm)
        # every node within the near disk is opened, so that its samples join the disk's rule
        self.margin = max(float(spacing_mm), self.near[0])
        self.epsilon = float(epsilon)
        self.offsets = self.index = self.values = None
        self.size = 0
        if offsets is not None:
            self._set_values(offsets, index, values, size, node_terms)

    def _set_values(self, offsets, index, values, size: int, node_terms: int) -> None:
        self.offsets, self.index, self.values, self.size = offsets, index, values, int(size)
        self.tree = with_vectors(self.tree, self.areas, offsets, index, values, self.size, node_terms)

    def with_values(self, offsets, index, values, size: int, node_terms: int) -> "Integrator":
        """A shallow copy integrating other sample vectors (CSR, dense length ``size``) on the
        same tree, profile table and near field (only the node vectors are new)."""
        other = copy.copy(self)
        other._set_values(offsets, index, values, size, node_terms)
        return other

    def evaluate(self, rows, terms: int):
        """``evaluate_hierarchy`` for ``self.vertices[rows]`` keeping ``terms`` coefficients."""
        if self.offsets is None:
            raise ValueError("Integrator.evaluate: no sample vectors (with_values first)")
        xn = self.vertex_normals[rows]
        oriented = (self.params, xn, self.normals) if self.params.oriented else None
        return evaluate_hierarchy(self.tree, self.vertices[rows], self.points, self.areas, self.offsets,
                                  self.index, self.values, self.size, self.table, self.r_max, self.epsilon,
                                  terms, margin=self.margin, oriented=oriented, near=self.near,
                                  normals=(xn, self.normals))
