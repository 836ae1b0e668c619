"""Numba kernels of the single-scattering bake (see :mod:`bake.single` for the physics).

* :func:`build_hemisphere_rays` / :func:`scatter_occlusions`: turn per-vertex
  upper-hemisphere texel masks into one Embree ray batch and the occlusion flags
  back into packed visibility bits (the numpy fancy-indexing version costs about as
  much as the ray casting itself at 10^8 rays).
* :func:`single_kernel`: per vertex, the K x RGB single-scattering transport cubes
  and the colourless baseline cube at 6 x 16 x 16, their Haar transforms and the
  top-k selection (the local frame, the phase lookup, Haar, top-k and refraction are
  :mod:`bake.spherical`'s).

Packed visibility: ``np.packbits`` of the row-major ``(6, R, R)`` bool cube, i.e.
texel ``j = face R^2 + row R + col`` is bit ``7 - j % 8`` of byte ``j // 8``.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from .profiles import fresnel_transmittance_scalar
from .spherical import (cone_radial, cone_taps, cone_trig, fine_index, haar2d_inplace, refracted_cos, tangent_frame,
                        top_k_select)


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


@nb.njit(parallel=True, cache=True)
def edge_texels(packed, mask, nbr, offsets):
    """The texels whose 2 x 2 sub-rays refine the centre visibility ``packed`` (n, ceil(T/8)):
    a traced texel (``mask`` (n, T)) with a traced neighbour (``nbr`` (T, 8)) of the other value.
    With ``offsets`` (n + 1,) zeros: fills ``offsets[1:]`` with the per-row counts and returns
    an empty array; with the prefix sums: returns the texels (offsets[n],) int32, row by row
    in ascending order."""
    n, t = mask.shape
    count_only = offsets[n] == 0
    out = np.empty(0 if count_only else offsets[n], dtype=np.int32)
    for i in nb.prange(n):
        m = offsets[i]
        c = 0
        for j in range(t):
            if not mask[i, j]:
                continue
            a = (packed[i, j >> 3] >> (7 - (j & 7))) & 1
            edge = False
            for q in range(8):
                u = nbr[j, q]
                if mask[i, u] and ((packed[i, u >> 3] >> (7 - (u & 7))) & 1) != a:
                    edge = True
                    break
            if edge:
                if count_only:
                    c += 1
                else:
                    out[m] = j
                    m += 1
        if count_only:
            offsets[i + 1] = c
    return out


@nb.njit(parallel=True, cache=True)
def build_subtexel_rays(starts, normals, sub, texels, offsets, traced):
    """Rays (origin, direction) as (M, 6) float32 for the sub-texel directions ``sub`` (T, 4, 3)
    of ``texels`` (offsets[n],) above each point's horizon; ``traced`` (offsets[n], 4) bool is
    set to which were (the rest are open by definition: the horizon is the kernels' cos_i).
    Rays are in row-major order of ``traced``'s True entries (prefix sums computed here)."""
    n = starts.shape[0]
    cnt = np.zeros(n + 1, dtype=np.int64)
    for i in nb.prange(n):
        c = 0
        for e in range(offsets[i], offsets[i + 1]):
            j = texels[e]
            for q in range(4):
                up = normals[i, 0] * sub[j, q, 0] + normals[i, 1] * sub[j, q, 1] + normals[i, 2] * sub[j, q, 2] > 0.0
                traced[e, q] = up
                c += up
        cnt[i + 1] = c
    for i in range(n):
        cnt[i + 1] += cnt[i]
    out = np.empty((cnt[n], 6), dtype=np.float32)
    for i in nb.prange(n):
        m = cnt[i]
        for e in range(offsets[i], offsets[i + 1]):
            j = texels[e]
            for q in range(4):
                if traced[e, q]:
                    out[m, 0] = starts[i, 0]
                    out[m, 1] = starts[i, 1]
                    out[m, 2] = starts[i, 2]
                    out[m, 3] = sub[j, q, 0]
                    out[m, 4] = sub[j, q, 1]
                    out[m, 5] = sub[j, q, 2]
                    m += 1
    return out


@nb.njit(cache=True)
def subtexel_bits(traced, occluded):
    """(nnz,) uint8 of the 2 x 2 sub-rays' visibility, bit q for sub-direction q
    (:func:`bake.cubemap.subtexel_directions`' order), 1 = open; untraced ones are open."""
    nnz = traced.shape[0]
    out = np.empty(nnz, dtype=np.uint8)
    m = 0
    for e in range(nnz):
        b = 0
        for q in range(4):
            if traced[e, q]:
                if not occluded[m]:
                    b |= 1 << q
                m += 1
            else:
                b |= 1 << q
        out[e] = b
    return out


#: The open-sky split stores T - A at a vertex only where the rank-1 colour fit of what it
#: keeps is within this (relative L2 to T's energy): bake.single.COLOUR_FIT_TOLERANCE.
SPLIT_COLOUR_TOLERANCE = 0.01

#: Nodes of the per-vertex depth-integral table over cos_t (linear interpolation).
DEPTH_TABLE_NODES = 128
#: The table is used only when every refracted cos_t is at least this (eta >= 1.155);
#: otherwise the N-sample sum is evaluated at every texel.
TABLE_MIN_COS = 0.5


@nb.njit(cache=True, inline="always")
def _slab_depth(a, d):
    """``int_0^d exp(-a s) ds = (1 - exp(-a d)) / a`` (mm), d at a -> 0."""
    x = a * d
    if x < 1e-12:
        return d
    return -math.expm1(-x) / a


@nb.njit(parallel=True, cache=True, error_model="numpy")
def single_kernel(vis_bits, sub_off, sub_tex, sub_bits, normals, thickness, dirs, dw, light, tidx, mmax, inv_step, eta, sigma_s, sigma_t,
                  sigma_lum, xi, terms, bl_terms, fine_res, table_nodes, split=1, min_terms=0, tol=0.0,
                  bl_min_terms=0, bl_tol=0.0, stored_tol=0.0, floor_tol=0.0):
    """Single-scattering transport and baseline vectors of n vertices.

    vis_bits : (n, 6 R^2 / 8) uint8 packed visibility of the texel centres; sub_off (n + 1,),
    sub_tex, sub_bits : its edge refinement (:meth:`bake.vis_embree.EmbreeScene.refine_edges`):
    a refined texel counts by the fraction of its four sub-rays that are open (bake version
    17; the rest by the centre ray), so an occluder's edge covers a texel in quarters, not
    all or nothing; normals : (n, 3) unit;
    thickness : (n,) d_m in mm; dirs : (6, R, R, 3) texel centres; dw : (6, R, R) sr;
    light : (M, K) radial tables of the phase light factors g_k (K axis last), tidx (K,) and
    mmax their azimuthal factors (``PhaseFactors.trig_index``, ``max_mode``) and inv_step the
    tables' inverse spacing in rho
    (:class:`bake.phase.PhaseFactors`, looked up in the frame of
    :func:`bake.spherical.tangent_frame` of each normal); eta : relative index;
    sigma_s, sigma_t : (3,) mm^-1; sigma_lum : |sigma_t| (luminance, mm^-1);
    xi : (N,) deterministic sample positions in (0, 1) of the paper's depth estimate, or
    (0,): the depth integral in closed form (the default since bake version 12);
    terms / bl_terms : coefficients kept per vertex (single scattering: at most ``terms``; with
    ``tol`` > 0 the fewest, at least ``min_terms``, whose dropped energy is within ``tol``^2 of
    the transport T's energy: :func:`adaptive_count`, bake version 17; the baseline likewise
    with ``bl_min_terms`` and ``bl_tol``); stored_tol, floor_tol > 0 (single scattering, bake
    version 19): a vertex storing ``T - A`` also drops at most ``stored_tol``^2 of that
    vector's own energy, or ``floor_tol``^2 of T's if that is more (an occluder's shadow with a
    sixth of T's norm can cover the bright part of the sky: within a tenth of T it kept 11-20
    terms and dropped half of itself); fine_res : face size of the basis
    the indices refer to (32); table_nodes : M >= 2 nodes of the depth-integral table
    (0 = evaluate the N-sample sum exactly at every texel).

    Depth factor: ``D_c(cos_t) = (1 + 1/cos_t) int_0^d exp(-sigma_t,c s (1 + 1/cos_t)) ds``
    (the integral along ``-n`` times ``1 + 1/cos_t``: the phase factors carry the view ray's
    ``cos_t / (cos_t + cos_o)``, :mod:`bake.phase`), the integral in closed
    form ``(1 - exp(-a d)) / a``, ``a = sigma_t,c (1 + 1/cos_t)``, or (N > 0) the paper's
    ``sum_i w_i exp(-sigma_t,c s_i (1 + 1/cos_t))``; either is smooth in cos_t: it is tabulated per vertex at M nodes uniform in ``[cos_t_min, 1]``
    (``cos_t_min = sqrt(1 - 1/eta^2)`` for eta > 1, else 0) and interpolated linearly
    (relative error ~1e-5 at eta = 1.3); when ``cos_t_min < TABLE_MIN_COS`` the exact
    per-texel sum is used instead.

    The open-sky split (``split`` = 1, the default since bake version 16; docs/design.md
    section 3): per vertex and group, the vector stored is either the transport T or
    ``T - A``, A the open-sky transport of the same normal (no occluder, an infinitely thick
    part: ``F_t g_k dw sigma_s,c / sigma_t,c``, or ``max(0, n . w) dw`` for the baseline),
    whichever has less energy (so one Haar transform per vertex; ``T - A`` of single
    scattering only where the rank-1 colour fit of its kept values is within
    :data:`SPLIT_COLOUR_TOLERANCE` of T's energy, else T); the run time adds ``<A, L>`` exactly
    (:mod:`translume.app.opensky`) to the products of the vertices that store ``T - A``.
    A convex thick part then stores almost nothing and its cut cannot leak light from below
    the horizon.  ``split`` = 0 stores T everywhere (the flags all 0), 2 stores ``T - A``
    everywhere (the flags all 1; for tests).

    Returns (count (n,), index (n, terms) int32 fine-basis Haar index, values
    (n, terms, 3K) float64 (column k*3 + c, already scaled by R / fine_res),
    bl_count (n,), bl_index (n, bl_terms) int32, bl_values (n, bl_terms) float64,
    open (n,) uint8 and bl_open (n,) uint8: 1 where the vector stored is ``T - A``,
    t_energy (n, 3) float64: per channel the squared sum of T's values (the fine basis's
    scale), the scale of the colour fit's error (bake.single: it is a fit of the transport,
    whichever vector is stored)).
    """
    n = normals.shape[0]
    r = dirs.shape[1]
    size = 6 * r * r
    nk = light.shape[1]
    nodes = light.shape[0]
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
    ss_open = np.zeros(n, dtype=np.uint8)
    t_energy = np.zeros((n, 3), dtype=np.float64)
    bl_open = np.zeros(n, dtype=np.uint8)
    albedo = np.empty(3)
    for c in range(3):
        albedo[c] = sigma_s[c] / sigma_t[c] if sigma_t[c] > 0.0 else 0.0
    inv_eta = 1.0 / eta
    c_min = math.sqrt(1.0 - inv_eta * inv_eta) if eta > 1.0 else 0.0
    if c_min < TABLE_MIN_COS:
        table_nodes = 0  # grazing refracted paths (eta near 1): exp(-b / cos_t) is too steep to tabulate
    nt = max(table_nodes, 2)
    step = (1.0 - c_min) / (nt - 1)
    exact = ns == 0
    for v in nb.prange(n):
        coef = np.empty((6, r, r, kc))
        blc = np.empty((6, r, r, 1))
        ocoef = np.empty((6, r, r, kc))
        oblc = np.empty((6, r, r, 1))
        tmp = np.empty((r, r, kc))
        btmp = np.empty((r, r, 1))
        mag = np.empty(size)
        s = np.empty(ns)
        a = np.empty((3, ns))
        dep = np.empty(3)
        table = np.zeros((nt, 3))
        trig = np.empty(2 * mmax + 1)
        cover = np.empty(size)
        for j in range(size):
            cover[j] = float((vis_bits[v, j >> 3] >> (7 - (j & 7))) & 1)
        for e in range(sub_off[v], sub_off[v + 1]):
            b = sub_bits[e]
            cover[sub_tex[e]] = 0.25 * ((b & 1) + ((b >> 1) & 1) + ((b >> 2) & 1) + ((b >> 3) & 1))
        nx, ny, nz = normals[v, 0], normals[v, 1], normals[v, 2]
        tx, ty, tz, ux, uy, uz = tangent_frame(nx, ny, nz, 1.0)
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
                    if exact:
                        table[m, c] = _slab_depth(sigma_t[c] * (1.0 + inv_t), thickness[v]) * (1.0 + inv_t)
                        continue
                    acc = 0.0
                    for i in range(ns):
                        acc += a[c, i] * math.exp(-sigma_t[c] * s[i] * inv_t)
                    table[m, c] = acc * (1.0 + inv_t)
        coef[:] = 0.0
        blc[:] = 0.0
        ocoef[:] = 0.0
        oblc[:] = 0.0
        for f in range(6):
            for row in range(r):
                for col in range(r):
                    j = (f * r + row) * r + col
                    seen = cover[j]
                    if seen == 0.0 and not split:
                        continue
                    dx, dy, dz = dirs[f, row, col, 0], dirs[f, row, col, 1], dirs[f, row, col, 2]
                    cos_i = nx * dx + ny * dy + nz * dz
                    if cos_i <= 0.0:
                        continue
                    if split:
                        oblc[f, row, col, 0] = cos_i * dw[f, row, col]
                    if seen > 0.0:
                        blc[f, row, col, 0] = seen * cos_i * dw[f, row, col]
                    cos_t = refracted_cos(cos_i, inv_eta, 1.0)
                    if cos_t <= 0.0:
                        continue
                    w0 = fresnel_transmittance_scalar(eta, cos_i) * dw[f, row, col]
                    j0, fr0, c1, s1 = cone_taps((tx * dx + ty * dy + tz * dz) * inv_eta,
                                                (ux * dx + uy * dy + uz * dz) * inv_eta, inv_step, nodes, 1.0)
                    cone_trig(c1, s1, mmax, trig, 1.0)
                    if split:
                        for k in range(nk):
                            gk = cone_radial(light, k, j0, fr0) * trig[tidx[k]] * w0
                            for c in range(3):
                                ocoef[f, row, col, k * 3 + c] = gk * albedo[c]
                    if seen == 0.0:
                        continue
                    w0 *= seen  # the open fraction of the texel (1 but at refined edges)
                    if table_nodes > 0:
                        x = (cos_t - c_min) / step
                        m0 = min(max(int(x), 0), nt - 2)
                        fr = min(max(x - m0, 0.0), 1.0)
                        for c in range(3):
                            dep[c] = ((1.0 - fr) * table[m0, c] + fr * table[m0 + 1, c]) * sigma_s[c] * w0
                    else:
                        inv_t = 1.0 / cos_t
                        for c in range(3):
                            if exact:
                                dep[c] = (_slab_depth(sigma_t[c] * (1.0 + inv_t), thickness[v]) * (1.0 + inv_t)
                                          * sigma_s[c] * w0)
                                continue
                            acc = 0.0
                            for i in range(ns):
                                acc += a[c, i] * math.exp(-sigma_t[c] * s[i] * inv_t)
                            dep[c] = acc * (1.0 + inv_t) * sigma_s[c] * w0
                    # (the refracted light direction's tangential part is (d - cos_i n) / eta: the taps above)
                    for k in range(nk):
                        gk = cone_radial(light, k, j0, fr0) * trig[tidx[k]]
                        for c in range(3):
                            coef[f, row, col, k * 3 + c] = gk * dep[c]
        # texel space: T in coef, A in ocoef -> T - A; the energies are the Haar vectors' too
        e_t = np.zeros(3)
        e_o = 0.0
        eb_t = 0.0
        eb_o = 0.0
        for f in range(6):
            for row in range(r):
                for col in range(r):
                    for c in range(kc):
                        x = coef[f, row, col, c]
                        y = x - ocoef[f, row, col, c]
                        ocoef[f, row, col, c] = y
                        e_t[c % 3] += x * x
                        e_o += y * y
                    x = blc[f, row, col, 0]
                    y = x - oblc[f, row, col, 0]
                    oblc[f, row, col, 0] = y
                    eb_t += x * x
                    eb_o += y * y
        for c in range(3):
            t_energy[v, c] = e_t[c] * to_fine * to_fine
        # the open-sky split: T - A where it has less energy than T (a convex thick part: almost
        # none), kept only if the rank-1 colour fit of what it keeps is within the bake's colour
        # tolerance (T - A of a thin part mixes the albedo's colour with the thickness's)
        pick = split == 2 or (split == 1 and e_o < e_t[0] + e_t[1] + e_t[2])
        sel = np.empty(kk, dtype=np.int64)
        m = 0
        flat = coef.reshape(size, kc)
        for attempt in range(2):
            src = ocoef if pick else coef
            for f in range(6):
                haar2d_inplace(src[f], tmp)
            flat = src.reshape(size, kc)
            for jj in range(size):
                e = 0.0
                for c in range(kc):
                    e += flat[jj, c] * flat[jj, c]
                mag[jj] = e
            m = top_k_select(mag, kk, sel)
            if tol > 0.0:
                et = e_t[0] + e_t[1] + e_t[2]
                budget = tol * tol * et
                if pick and stored_tol > 0.0:
                    budget = min(budget, max(stored_tol * stored_tol * e_o, floor_tol * floor_tol * et))
                m = adaptive_count(mag, sel, m, min_terms, budget)
            if not pick or split == 2:
                break
            if _colour_residual(flat, sel, m, nk) <= SPLIT_COLOUR_TOLERANCE ** 2 * (e_t[0] + e_t[1] + e_t[2]):
                break
            pick = False
        ss_open[v] = 1 if pick else 0
        for e in range(m):
            jj = sel[e]
            out_idx[v, e] = fine_index(jj, r, fine_res)
            for col in range(kc):
                out_val[v, e, col] = flat[jj, col] * to_fine
        out_n[v] = m
        bpick = split == 2 or (split == 1 and eb_o < eb_t)
        bsrc = oblc if bpick else blc
        for f in range(6):
            haar2d_inplace(bsrc[f], btmp)
        blf = bsrc.reshape(size)
        bmag = blf * blf
        bsel = np.empty(bk, dtype=np.int64)
        m = top_k_select(bmag, bk, bsel)
        if bl_tol > 0.0:
            m = adaptive_count(bmag, bsel, m, bl_min_terms, bl_tol * bl_tol * eb_t)
        bl_open[v] = 1 if bpick else 0
        for e in range(m):
            jj = bsel[e]
            bl_idx[v, e] = fine_index(jj, r, fine_res)
            bl_val[v, e] = blf[jj] * to_fine
        bl_n[v] = m
    return out_n, out_idx, out_val, bl_n, bl_idx, bl_val, ss_open, bl_open, t_energy


@nb.njit(cache=True)
def adaptive_count(mag, sel, m, min_terms, budget):
    """Trim the top-k selection ``sel[:m]`` (ascending positions of ``mag``, the per-coefficient
    energies of the stored vector; the Haar transform is orthonormal, so they sum to its texel
    energy) to the fewest largest entries, at least ``min_terms``, whose dropped energy (every
    coefficient not kept) is at most ``budget``; leaves
    ``sel[:m']`` ascending and returns m'.  Ties in ``mag`` keep the lower position first."""
    total = 0.0
    for j in range(mag.shape[0]):
        total += mag[j]
    if m == 0:
        return 0
    vals = np.empty(m)
    for e in range(m):
        vals[e] = -mag[sel[e]]
    order = np.argsort(vals, kind="mergesort")  # largest first; equal values in position order
    keep = m
    acc = 0.0
    for e in range(m):
        acc += mag[sel[order[e]]]
        if e + 1 >= min_terms and total - acc <= budget:
            keep = e + 1
            break
    if keep == m:
        return m
    chosen = np.empty(keep, dtype=np.int64)
    for e in range(keep):
        chosen[e] = sel[order[e]]
    chosen.sort()
    for e in range(keep):
        sel[e] = chosen[e]
    return keep


@nb.njit(cache=True)
def _colour_residual(flat, sel, m, nk):
    """The squared residual of the rank-1 colour fit of the kept rows ``flat[sel[:m]]``
    (columns k*3 + c), summed over the K terms: ``trace(G_k) - lambda_max(G_k)`` of each
    3 x 3 Gram matrix (bake.transport.factor_colour's fit), lambda_max by power iteration."""
    tot = 0.0
    for k in range(nk):
        g00 = g01 = g02 = g11 = g12 = g22 = 0.0
        for e in range(m):
            j = sel[e]
            a, b, c = flat[j, 3 * k], flat[j, 3 * k + 1], flat[j, 3 * k + 2]
            g00 += a * a
            g01 += a * b
            g02 += a * c
            g11 += b * b
            g12 += b * c
            g22 += c * c
        tr = g00 + g11 + g22
        if tr <= 0.0:
            continue
        x, y, z = 1.0, 1.0, 1.0
        lam = 0.0
        for _ in range(40):
            u = g00 * x + g01 * y + g02 * z
            v = g01 * x + g11 * y + g12 * z
            w = g02 * x + g12 * y + g22 * z
            nrm = math.sqrt(u * u + v * v + w * w)
            if nrm <= 0.0:
                break
            x, y, z = u / nrm, v / nrm, w / nrm
            lam = nrm
        tot += max(tr - lam, 0.0)
    return tot
