"""Numba kernels of the single-scattering bake (see :mod:`bake.single` for the physics).

* :func:`build_hemisphere_rays` / :func:`scatter_occlusions`: turn per-vertex
  upper-hemisphere texel masks into one Embree ray batch and the occlusion flags
  back into packed visibility bits (the numpy fancy-indexing version costs about as
  much as the ray casting itself at 10^8 rays).
* :func:`cube_lookup`: bilinear within-face lookup of a ``(K, 6, R, R)`` table,
  identical to :meth:`bake.phase.PhaseFactors.light_weights`.
* :func:`single_kernel`: per vertex, the K x RGB single-scattering transport cubes
  and the colourless baseline cube at 6 x 16 x 16, their Haar transforms and the
  shared top-k selection.

Packed visibility: ``np.packbits`` of the row-major ``(6, R, R)`` bool cube, i.e.
texel ``j = face R^2 + row R + col`` is bit ``7 - j % 8`` of byte ``j // 8``.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from .cubemap import FACE_TABLE
from .profiles import fresnel_transmittance_scalar

#: FACE_TABLE as an int64 array (6, 6) for the kernels.
FACE_TABLE_ARRAY = np.array(FACE_TABLE, dtype=np.int64)


@nb.njit(parallel=True, cache=True)
def build_hemisphere_rays(starts, dirs, mask, offsets):
    """Rays (origin, direction) as (M, 6) float32 for every True entry of ``mask`` (n, T).

    starts : (n, 3) ray origins; dirs : (T, 3) directions; offsets : (n + 1,) int64
    prefix sums of the per-row True counts.  Rays of row i occupy offsets[i]:offsets[i+1]
    in ascending texel order.
    """
    n, t = mask.shape
    out = np.empty((offsets[n], 6), dtype=np.float32)
    for i in nb.prange(n):
        m = offsets[i]
        for j in range(t):
            if mask[i, j]:
                out[m, 0] = starts[i, 0]
                out[m, 1] = starts[i, 1]
                out[m, 2] = starts[i, 2]
                out[m, 3] = dirs[j, 0]
                out[m, 4] = dirs[j, 1]
                out[m, 5] = dirs[j, 2]
                m += 1
    return out


@nb.njit(parallel=True, cache=True)
def scatter_occlusions(mask, offsets, occluded, packed):
    """Write ``visible = mask & ~occluded`` into ``packed`` (n, ceil(T/8)) uint8 (np.packbits order)."""
    n, t = mask.shape
    for i in nb.prange(n):
        m = offsets[i]
        for b in range(packed.shape[1]):
            packed[i, b] = 0
        for j in range(t):
            if mask[i, j]:
                if not occluded[m]:
                    packed[i, j >> 3] |= np.uint8(1 << (7 - (j & 7)))
                m += 1


@nb.njit(cache=True, error_model="numpy")
def cube_lookup(table, face_table, x, y, z, out):
    """Bilinear within-face lookup of ``table (6, R, R, K)`` at direction (x, y, z) into ``out (K,)``.

    (The K axis is last so that the four corner reads are contiguous.)

    Same face rule (ties to the lower axis), texel-centre convention and border
    clamping as :func:`bake.phase.cube_table_lookup`.
    """
    ax, ay, az = abs(x), abs(y), abs(z)
    if ax >= ay and ax >= az:
        axis = 0
        ma = x
    elif ay >= az:
        axis = 1
        ma = y
    else:
        axis = 2
        ma = z
    face = 2 * axis + (1 if ma < 0.0 else 0)
    d0 = x
    d1 = y
    d2 = z
    am = face_table[face, 0]
    asx = face_table[face, 2]
    ss = face_table[face, 3]
    at = face_table[face, 4]
    st = face_table[face, 5]
    dm = d0 if am == 0 else (d1 if am == 1 else d2)
    ds = d0 if asx == 0 else (d1 if asx == 1 else d2)
    dt = d0 if at == 0 else (d1 if at == 1 else d2)
    inv = 1.0 / abs(dm)
    u = ss * ds * inv
    v = st * dt * inv
    r = table.shape[2]
    fx = min(max((u + 1.0) * 0.5 * r - 0.5, 0.0), r - 1.0)
    fy = min(max((v + 1.0) * 0.5 * r - 0.5, 0.0), r - 1.0)
    c0 = min(int(math.floor(fx)), r - 1)
    r0 = min(int(math.floor(fy)), r - 1)
    c1 = min(c0 + 1, r - 1)
    r1 = min(r0 + 1, r - 1)
    tx = fx - c0
    ty = fy - r0
    w00 = (1.0 - ty) * (1.0 - tx)
    w01 = (1.0 - ty) * tx
    w10 = ty * (1.0 - tx)
    w11 = ty * tx
    for k in range(table.shape[3]):
        out[k] = (w00 * table[face, r0, c0, k] + w01 * table[face, r0, c1, k]
                  + w10 * table[face, r1, c0, k] + w11 * table[face, r1, c1, k])


@nb.njit(cache=True)
def _worse(mag, a, b):
    """Ranking used by the top-k selection: larger magnitude first, then lower index."""
    return mag[a] < mag[b] or (mag[a] == mag[b] and a > b)


@nb.njit(cache=True)
def top_k_select(mag, k, sel):
    """Indices of the ``k`` largest ``mag`` into ``sel[:m]`` in ascending index order; returns m.

    Ties go to the lower index; zero (or negative) magnitudes are never selected.  A
    binary min-heap on the ranking, so O(size log k) and no copy of ``mag``.
    """
    size = mag.shape[0]
    k = min(k, size)
    m = 0
    for j in range(size):
        if mag[j] <= 0.0:
            continue
        if m < k:
            # push j and sift up (root = worst kept entry)
            pos = m
            sel[pos] = j
            m += 1
            while pos > 0:
                par = (pos - 1) >> 1
                if _worse(mag, sel[pos], sel[par]):
                    t = sel[pos]
                    sel[pos] = sel[par]
                    sel[par] = t
                    pos = par
                else:
                    break
        elif mag[j] > mag[sel[0]]:  # j > every kept index, so equal magnitude never wins
            sel[0] = j
            pos = 0
            while True:
                lc = 2 * pos + 1
                if lc >= m:
                    break
                w = lc
                rc = lc + 1
                if rc < m and _worse(mag, sel[rc], sel[lc]):
                    w = rc
                if _worse(mag, sel[w], sel[pos]):
                    t = sel[pos]
                    sel[pos] = sel[w]
                    sel[w] = t
                    pos = w
                else:
                    break
    sel[:m].sort()
    return m


@nb.njit(cache=True)
def haar_face_vec(face, tmp):
    """Orthonormal non-standard Haar (``bake.haar`` layout) of one face ``(R, R, C)``, in place.

    The transform acts on axes 0 and 1; the last axis holds C independent channels.
    tmp : (R, R, C) scratch.
    """
    nc = face.shape[2]
    s = face.shape[0]
    while s > 1:
        h = s // 2
        for i in range(h):
            for j in range(h):
                for c in range(nc):
                    a = face[2 * i, 2 * j, c]
                    b = face[2 * i, 2 * j + 1, c]
                    cc = face[2 * i + 1, 2 * j, c]
                    d = face[2 * i + 1, 2 * j + 1, c]
                    tmp[i, j, c] = (a + b + cc + d) * 0.5
                    tmp[i, h + j, c] = (a - b + cc - d) * 0.5
                    tmp[h + i, j, c] = (a + b - cc - d) * 0.5
                    tmp[h + i, h + j, c] = (a - b - cc + d) * 0.5
        for i in range(s):
            for j in range(s):
                for c in range(nc):
                    face[i, j, c] = tmp[i, j, c]
        s = h


#: Nodes of the per-vertex depth-integral table over cos_t (linear interpolation).
DEPTH_TABLE_NODES = 128
#: The table is used only when every refracted cos_t is at least this (eta >= 1.155);
#: otherwise the N-sample sum is evaluated at every texel.
TABLE_MIN_COS = 0.5


@nb.njit(parallel=True, cache=True, error_model="numpy")
def single_kernel(vis_bits, normals, thickness, dirs, dw, face_table, light, eta, sigma_s, sigma_t,
                  sigma_lum, xi, terms, bl_terms, fine_res, table_nodes):
    """Single-scattering transport and baseline vectors of n vertices.

    vis_bits : (n, 6 R^2 / 8) uint8 packed visibility; normals : (n, 3) unit;
    thickness : (n,) d_m in mm; dirs : (6, R, R, 3) texel centres; dw : (6, R, R) sr;
    light : (6, R, R, K) phase light factors g_k (K axis last); eta : relative index;
    sigma_s, sigma_t : (3,) mm^-1; sigma_lum : |sigma_t| (luminance, mm^-1);
    xi : (N,) deterministic sample positions in (0, 1);
    terms / bl_terms : coefficients kept per vertex; fine_res : face size of the basis
    the indices refer to (32); table_nodes : M >= 2 nodes of the depth-integral table
    (0 = evaluate the N-sample sum exactly at every texel).

    Depth integral: ``D_c(cos_t) = sum_i w_i exp(-sigma_t,c s_i (1 + 1/cos_t))`` is smooth
    in cos_t; it is tabulated per vertex at M nodes uniform in ``[cos_t_min, 1]``
    (``cos_t_min = sqrt(1 - 1/eta^2)`` for eta > 1, else 0) and interpolated linearly
    (relative error ~1e-5 at eta = 1.3); when ``cos_t_min < TABLE_MIN_COS`` the exact
    per-texel sum is used instead.

    Returns (count (n,), index (n, terms) int32 fine-basis Haar index, values
    (n, terms, 3K) float64 (column k*3 + c, already scaled by R / fine_res),
    bl_count (n,), bl_index (n, bl_terms) int32, bl_values (n, bl_terms) float64).
    """
    n = normals.shape[0]
    r = dirs.shape[1]
    size = 6 * r * r
    nk = light.shape[3]
    kc = nk * 3
    ns = xi.shape[0]
    kk = min(terms, size)
    bk = min(bl_terms, size)
    to_fine = r / fine_res
    out_n = np.zeros(n, dtype=np.int64)
    out_idx = np.zeros((n, kk), dtype=np.int32)
    out_val = np.zeros((n, kk, kc), dtype=np.float64)
    bl_n = np.zeros(n, dtype=np.int64)
    bl_idx = np.zeros((n, bk), dtype=np.int32)
    bl_val = np.zeros((n, bk), dtype=np.float64)
    inv_eta = 1.0 / eta
    c_min = math.sqrt(1.0 - inv_eta * inv_eta) if eta > 1.0 else 0.0
    if c_min < TABLE_MIN_COS:
        table_nodes = 0  # grazing refracted paths (eta near 1): exp(-b / cos_t) is too steep to tabulate
    nt = max(table_nodes, 2)
    step = (1.0 - c_min) / (nt - 1)
    for v in nb.prange(n):
        coef = np.empty((6, r, r, kc))
        blc = np.empty((6, r, r, 1))
        face = np.empty((r, r, kc))
        bface = np.empty((r, r, 1))
        tmp = np.empty((r, r, kc))
        btmp = np.empty((r, r, 1))
        mag = np.empty(size)
        g = np.empty(nk)
        s = np.empty(ns)
        a = np.empty((3, ns))
        dep = np.empty(3)
        table = np.zeros((nt, 3))
        nx, ny, nz = normals[v, 0], normals[v, 1], normals[v, 2]
        lam = -math.expm1(-sigma_lum * thickness[v])
        for i in range(ns):
            s[i] = -math.log1p(-lam * xi[i]) / sigma_lum
            wgt = lam / (ns * sigma_lum * (1.0 - lam * xi[i]))  # 1 / (N pdf(s_i)), mm
            for c in range(3):
                a[c, i] = wgt * math.exp(-sigma_t[c] * s[i])
        if table_nodes > 0:
            for m in range(nt):
                ct = c_min + m * step
                if ct <= 0.0:
                    continue  # grazing: exp(-inf) = 0
                inv_t = 1.0 / ct
                for c in range(3):
                    acc = 0.0
                    for i in range(ns):
                        acc += a[c, i] * math.exp(-sigma_t[c] * s[i] * inv_t)
                    table[m, c] = acc
        for f in range(6):
            face[:] = 0.0
            bface[:] = 0.0
            for row in range(r):
                for col in range(r):
                    j = (f * r + row) * r + col
                    if not (vis_bits[v, j >> 3] >> (7 - (j & 7))) & 1:
                        continue
                    dx, dy, dz = dirs[f, row, col, 0], dirs[f, row, col, 1], dirs[f, row, col, 2]
                    cos_i = nx * dx + ny * dy + nz * dz
                    if cos_i <= 0.0:
                        continue
                    bface[row, col, 0] = cos_i * dw[f, row, col]
                    cos_t = math.sqrt(max(0.0, 1.0 - (1.0 - cos_i * cos_i) * inv_eta * inv_eta))
                    if cos_t <= 0.0:
                        continue
                    w0 = fresnel_transmittance_scalar(eta, cos_i) * dw[f, row, col]
                    if table_nodes > 0:
                        x = (cos_t - c_min) / step
                        m0 = min(max(int(x), 0), nt - 2)
                        fr = min(max(x - m0, 0.0), 1.0)
                        for c in range(3):
                            dep[c] = ((1.0 - fr) * table[m0, c] + fr * table[m0 + 1, c]) * sigma_s[c] * w0
                    else:
                        inv_t = 1.0 / cos_t
                        for c in range(3):
                            acc = 0.0
                            for i in range(ns):
                                acc += a[c, i] * math.exp(-sigma_t[c] * s[i] * inv_t)
                            dep[c] = acc * sigma_s[c] * w0
                    # refracted light direction (inside, pointing back toward the light)
                    rx = cos_t * nx + (dx - cos_i * nx) * inv_eta
                    ry = cos_t * ny + (dy - cos_i * ny) * inv_eta
                    rz = cos_t * nz + (dz - cos_i * nz) * inv_eta
                    cube_lookup(light, face_table, rx, ry, rz, g)
                    for k in range(nk):
                        for c in range(3):
                            face[row, col, k * 3 + c] = g[k] * dep[c]
            haar_face_vec(face, tmp)
            haar_face_vec(bface, btmp)
            for row in range(r):
                for col in range(r):
                    e = 0.0
                    for c in range(kc):
                        x = face[row, col, c]
                        coef[f, row, col, c] = x
                        e += x * x
                    mag[(f * r + row) * r + col] = e
                    blc[f, row, col, 0] = bface[row, col, 0]
        flat = coef.reshape(size, kc)
        sel = np.empty(kk, dtype=np.int64)
        m = top_k_select(mag, kk, sel)
        for e in range(m):
            j = sel[e]
            fc = j // (r * r)
            rem = j - fc * r * r
            out_idx[v, e] = (fc * fine_res + rem // r) * fine_res + rem % r
            for col in range(kc):
                out_val[v, e, col] = flat[j, col] * to_fine
        out_n[v] = m
        blf = blc.reshape(size)
        bmag = np.abs(blf)
        bsel = np.empty(bk, dtype=np.int64)
        m = top_k_select(bmag, bk, bsel)
        for e in range(m):
            j = bsel[e]
            fc = j // (r * r)
            rem = j - fc * r * r
            bl_idx[v, e] = (fc * fine_res + rem // r) * fine_res + rem % r
            bl_val[v, e] = blf[j] * to_fine
        bl_n[v] = m
    return out_n, out_idx, out_val, bl_n, bl_idx, bl_val
