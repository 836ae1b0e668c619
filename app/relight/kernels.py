"""The numba kernels of the relight engine (all ``cache=True``), in three groups.

* **layout** (run once by :func:`translume.app.relight.layout.Group.build`):
  :func:`_block_counts` and :func:`_fill_blocks` cut a group's stored CSR into the
  blocked run-time layout; :func:`_energy_kernel` sums each coefficient's transport
  energy (the transport-weighted lighting selection).
* **lighting change**: :func:`_relight_kernel` (with the inlined dense / sparse cell
  updates) computes one group's per-vertex products ``<T[v, :, j], L>`` over the kept
  lighting coefficients, blocks in parallel.
* **view change**: :func:`_shade_kernel` combines the products per vertex for an eye
  point (Fresnel, the phase tables at the refracted view direction, glossy specular), with
  the float32 cube-map lookups of :mod:`translume.bake.spherical` (``face_uv``,
  ``bilinear_taps``) and :func:`_tap_last`.

Stored codes are the square-root code of ``bake.transport``: value ``q |q|`` times
the per-vertex scale (:func:`_dec`).  The kernels run without bounds checks: the
arrays come from :func:`translume.app.relight.load.load_transport`, which checks them
first.  The formulas are in the package docstring (:mod:`translume.app.relight`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

import translume.bake  # noqa: F401  (before the kernels: numba's cache folder, bake.kernel_cache_dir)
from translume.bake.profiles import fresnel_reflectance_scalar
from translume.bake.spherical import (bilinear_taps, cone_radial, cone_taps, cone_trig, face_uv, refract, refracted_cos,
                                      tangent_frame)

#: Work units of the blocked kernel's parallel loop (each reuses its scratch over its blocks).
CHUNKS = 64


# ----------------------------------------------------------------------------- layout

@njit(cache=True, parallel=True)
def _block_counts(offsets, index, block, size, counts, dups):
    """counts[b, h] = vertices of block b with an entry on coefficient h; dups[b, h] the
    further entries of a vertex repeating a coefficient (the stored CSR may hold some)."""
    nv = offsets.shape[0] - 1
    for b in prange(counts.shape[0]):
        last = np.full(size, -1, np.int64)
        for v in range(b * block, min(nv, (b + 1) * block)):
            for e in range(offsets[v], offsets[v + 1]):
                h = index[e]
                if last[h] == v:
                    dups[b, h] += 1
                else:
                    last[h] = v
                    counts[b, h] += 1


@njit(cache=True, parallel=True)
def _fill_blocks(offsets, index, q, block, cell, col_ptr, local, sq, dq):
    """Scatter the CSR entries into the dense cells and the per-block sparse columns.

    cell (nb, size) int32 dense cell id or -1; col_ptr (nb, size + 1) global sparse
    offsets; local (ns,) uint16; sq (ns, C); dq (nd, block * C) zero-initialised,
    column-major in a cell (dq[d, j * block + r]).
    Sparse entries of a column keep increasing vertex order; a repeated coefficient
    of a vertex goes to the sparse part (so the products add every stored entry).
    """
    nv = offsets.shape[0] - 1
    nb, size = cell.shape
    C = q.shape[1]
    for b in prange(nb):
        v0 = b * block
        v1 = min(nv, v0 + block)
        fill = col_ptr[b, :size].copy()
        last = np.full(size, -1, np.int64)
        for v in range(v0, v1):
            r = v - v0
            for e in range(offsets[v], offsets[v + 1]):
                h = index[e]
                d = cell[b, h]
                first = last[h] != v
                last[h] = v
                if d >= 0 and first:
                    for j in range(C):
                        dq[d, j * block + r] = q[e, j]
                else:
                    p = fill[h]
                    fill[h] = p + 1
                    local[p] = r
                    for j in range(C):
                        sq[p, j] = q[e, j]


@njit(cache=True, inline="always", fastmath=True)
def _dec(x):
    """Stored code -> value in units of the row scale: q |q| (bake.transport's square-root code)."""
    f = np.float32(x)
    return f * abs(f)


@njit(cache=True, parallel=True, fastmath=True)
def _energy_kernel(offsets, index, q, scale, size, nparts):
    """Per-coefficient sum over vertices and value columns of (q |q| scale)^2 (size,) float64.

    Summed per output column, so a colourless group (the baseline) counts once per
    channel, like the RGB groups.
    """
    nv = offsets.shape[0] - 1
    fac = scale.shape[1] == 3 * q.shape[1]  # colour-factored: code column j // 3 (see Group)
    parts = np.zeros((nparts, size), np.float64)
    for p in prange(nparts):
        for v in range(p * nv // nparts, (p + 1) * nv // nparts):
            for e in range(offsets[v], offsets[v + 1]):
                s = 0.0
                for j in range(scale.shape[1]):
                    x = np.float64(_dec(q[e, j // 3 if fac else j])) * np.float64(scale[v, j])
                    s += x * x
                parts[p, index[e]] += s
    return parts.sum(axis=0)


# ----------------------------------------------------------------------------- lighting change

@njit(cache=True, inline="always", fastmath=True, boundscheck=False)
def _dense_update(accd, x, w, block, co, div):
    # column-major cell x: accd[j * block + i] += x[(j // div) * block + i] * w[j]; div = 1 for a
    # full group (Cq = co), 3 for a colour-factored one (code column j // 3 feeds the three
    # channels of output columns 3k..3k+2).  One output column per pass keeps the stores one
    # contiguous, vectorised stream.
    for j in range(co):
        o = j * block
        xs = (j // div) * block
        wj = w[j]
        for i in range(block):
            accd[o + i] += _dec(x[xs + i]) * wj


@njit(cache=True, inline="always", fastmath=True, boundscheck=False)
def _dense_update4(accd, x0, x1, x2, x3, w, t, block, co, div):
    # four cells at once (one accumulator pass for four cells):
    # accd[j * block + i] += sum_m x_m[(j // div) * block + i] * w[t + m, j]
    for j in range(co):
        o = j * block
        xs = (j // div) * block
        w0, w1, w2, w3 = w[t, j], w[t + 1, j], w[t + 2, j], w[t + 3, j]
        for i in range(block):
            accd[o + i] += ((_dec(x0[xs + i]) * w0 + _dec(x1[xs + i]) * w1)
                            + (_dec(x2[xs + i]) * w2 + _dec(x3[xs + i]) * w3))


@njit(cache=True, inline="always", fastmath=True, boundscheck=False)
def _dense_update8(accd, x0, x1, x2, x3, x4, x5, x6, x7, w, t, block, co, div):
    # eight cells at once: accd[j * block + i] += sum_m x_m[(j // div) * block + i] * w[t + m, j]
    for j in range(co):
        o = j * block
        xs = (j // div) * block
        w0, w1, w2, w3 = w[t, j], w[t + 1, j], w[t + 2, j], w[t + 3, j]
        w4, w5, w6, w7 = w[t + 4, j], w[t + 5, j], w[t + 6, j], w[t + 7, j]
        for i in range(block):
            accd[o + i] += (((_dec(x0[xs + i]) * w0 + _dec(x1[xs + i]) * w1)
                             + (_dec(x2[xs + i]) * w2 + _dec(x3[xs + i]) * w3))
                            + ((_dec(x4[xs + i]) * w4 + _dec(x5[xs + i]) * w5)
                               + (_dec(x6[xs + i]) * w6 + _dec(x7[xs + i]) * w7)))


@njit(cache=True, inline="always", fastmath=True, boundscheck=False)
def _factored_update8(a0, a1, a2, x0, x1, x2, x3, x4, x5, x6, x7, w, t, c, block):
    # a colour-factored group's eight cells, one code plane: each code decoded once and applied
    # to the three channel rows a0, a1, a2 (output columns c, c + 1, c + 2):
    # a_ch[i] += sum_m dec(x_m[i]) * w[t + m, c + ch]; about a quarter faster than three
    # _dense_update8 columns that decode every code three times
    p0, p1, p2, p3 = w[t, c], w[t + 1, c], w[t + 2, c], w[t + 3, c]
    p4, p5, p6, p7 = w[t + 4, c], w[t + 5, c], w[t + 6, c], w[t + 7, c]
    q0, q1, q2, q3 = w[t, c + 1], w[t + 1, c + 1], w[t + 2, c + 1], w[t + 3, c + 1]
    q4, q5, q6, q7 = w[t + 4, c + 1], w[t + 5, c + 1], w[t + 6, c + 1], w[t + 7, c + 1]
    r0, r1, r2, r3 = w[t, c + 2], w[t + 1, c + 2], w[t + 2, c + 2], w[t + 3, c + 2]
    r4, r5, r6, r7 = w[t + 4, c + 2], w[t + 5, c + 2], w[t + 6, c + 2], w[t + 7, c + 2]
    for i in range(block):
        y0, y1, y2, y3 = _dec(x0[i]), _dec(x1[i]), _dec(x2[i]), _dec(x3[i])
        y4, y5, y6, y7 = _dec(x4[i]), _dec(x5[i]), _dec(x6[i]), _dec(x7[i])
        a0[i] += ((y0 * p0 + y1 * p1) + (y2 * p2 + y3 * p3)) + ((y4 * p4 + y5 * p5) + (y6 * p6 + y7 * p7))
        a1[i] += ((y0 * q0 + y1 * q1) + (y2 * q2 + y3 * q3)) + ((y4 * q4 + y5 * q5) + (y6 * q6 + y7 * q7))
        a2[i] += ((y0 * r0 + y1 * r1) + (y2 * r2 + y3 * r3)) + ((y4 * r4 + y5 * r5) + (y6 * r6 + y7 * r7))


@njit(cache=True, inline="always", fastmath=True, boundscheck=False)
def _sparse_update(accs, local, sq, e0, e1, w, C):
    for e in range(e0, e1):
        base = np.int64(local[e]) * C
        for j in range(C):
            accs[base + j] += _dec(sq[e, j]) * w[j]


@njit(cache=True, inline="always")
def channel_major(j, lanes):
    """The lane of a colour-factored group's output column ``j = 3 k + c`` in a channel-major
    accumulator row (``c lanes + k``, ``lanes`` >= the group's codes), the row layout of the
    blocked kernel's sparse entries (:func:`_sparse_factored`) and the compact kernel's."""
    return (j % 3) * lanes + j // 3


@njit(cache=True, inline="always", fastmath=True, boundscheck=False)
def _sparse_factored(accs, local, sq, e0, e1, w0, w1, w2, nsrc):
    # colour-factored group: code column k times the lighting's three channels w0, w1, w2.
    # The sparse accumulator of a vertex is channel-major (accs[local * 3 nsrc + c nsrc + k]),
    # so an entry is three contiguous multiply-adds of its nsrc decoded codes, with the
    # weights in registers (about 2.8x faster than 3 nsrc scalar updates whose weights the
    # compiler reloads after every store)
    co = 3 * nsrc
    for e in range(e0, e1):
        base = np.int64(local[e]) * co
        for k in range(nsrc):
            x = _dec(sq[e, k])
            accs[base + k] += x * w0
            accs[base + nsrc + k] += x * w1
            accs[base + 2 * nsrc + k] += x * w2


@njit(cache=True, parallel=True, fastmath=True, boundscheck=False)
def _relight_kernel(cell, col_ptr, local, sq, dq, scale, keep, lvals, chan, block, out):
    """out[v, j] = scale[v, j] * sum over kept h of dec(q[v, h, src(j)]) * lvals[t, chan[j]], dec(q) = q |q|.

    Blocks in parallel, in :data:`CHUNKS` runs that reuse their scratch.  Per block:
    the dense cells of the kept coefficients are gathered first and applied eight
    (then four, then one) at a time, each a contiguous, vectorised multiply-add per
    column into a column-major accumulator (one accumulator pass per eight cells: the
    block's accumulator, up to 221 KB for 27 columns, lives in L2); a sparse column a
    scatter into a vertex-major one (accs[local * C + j]); both float32.  The
    column-major sums are added into the vertex-major ones 16 vertices at a time (read
    vertex by vertex, a vertex's columns lie a block apart: one cache line and page each,
    about half the single-scattering kernel's time before), then scaled into ``out``.
    sq / dq int8 or float32;
    out (V, Co) float32 and scale (V, Co) with Co == Cq (src(j) = j), or Co == 3 Cq
    (colour-factored group: code column k times each lighting channel, src(j) = j // 3,
    the colour in the scales; a colourless group is the case Cq = 1).
    """
    nv = out.shape[0]
    co = out.shape[1]
    nsrc = sq.shape[1]
    fac = 3 * nsrc == co
    nb = cell.shape[0]
    nk = keep.shape[0]
    nch = min(nb, CHUNKS)
    perm = np.arange(co)
    if fac:
        for j in range(co):
            perm[j] = channel_major(j, nsrc)
    for c in prange(nch):
        # per-chunk scratch, reused by its blocks
        accd = np.empty(block * co, np.float32)
        accs = np.empty(block * co, np.float32)
        ids = np.empty(nk, np.int64)      # a block's dense cells among the kept coefficients
        wd = np.empty((nk, co), np.float32)
        w = np.empty(co, np.float32)
        for b in range(c * nb // nch, (c + 1) * nb // nch):
            v0 = b * block
            n = min(nv, v0 + block) - v0
            accd[:] = 0.0
            accs[:] = 0.0
            nd = 0
            for t in range(nk):
                h = keep[t]
                for j in range(co):
                    w[j] = lvals[t, chan[j]]
                d = cell[b, h]
                if d >= 0:
                    ids[nd] = d
                    wd[nd, :] = w
                    nd += 1
                e0 = col_ptr[b, h]
                e1 = col_ptr[b, h + 1]
                if e1 > e0:
                    if fac:
                        _sparse_factored(accs, local, sq, e0, e1, w[0], w[1], w[2], nsrc)
                    elif co == 18:
                        _sparse_update(accs, local, sq, e0, e1, w, 18)
                    elif co == 3:
                        _sparse_update(accs, local, sq, e0, e1, w, 3)
                    else:
                        _sparse_update(accs, local, sq, e0, e1, w, co)
            t = 0
            div = 3 if fac else 1
            # one code (K = 1, the baseline): whole cells (the plane slices below cost ~10% there)
            while fac and nsrc == 1 and t + 8 <= nd:
                _factored_update8(accd[0:block], accd[block:2 * block], accd[2 * block:3 * block], dq[ids[t]],
                                  dq[ids[t + 1]], dq[ids[t + 2]], dq[ids[t + 3]], dq[ids[t + 4]], dq[ids[t + 5]],
                                  dq[ids[t + 6]], dq[ids[t + 7]], wd, t, 0, block)
                t += 8
            while fac and t + 8 <= nd:  # K codes: plane by plane
                for k in range(nsrc):
                    o = 3 * k * block
                    xs = k * block
                    xe = xs + block
                    _factored_update8(accd[o:o + block], accd[o + block:o + 2 * block], accd[o + 2 * block:o + 3 * block],
                                      dq[ids[t]][xs:xe], dq[ids[t + 1]][xs:xe], dq[ids[t + 2]][xs:xe],
                                      dq[ids[t + 3]][xs:xe], dq[ids[t + 4]][xs:xe], dq[ids[t + 5]][xs:xe],
                                      dq[ids[t + 6]][xs:xe], dq[ids[t + 7]][xs:xe], wd, t, 3 * k, block)
                t += 8
            while t + 8 <= nd:
                _dense_update8(accd, dq[ids[t]], dq[ids[t + 1]], dq[ids[t + 2]], dq[ids[t + 3]], dq[ids[t + 4]],
                               dq[ids[t + 5]], dq[ids[t + 6]], dq[ids[t + 7]], wd, t, block, co, div)
                t += 8
            while t + 4 <= nd:
                _dense_update4(accd, dq[ids[t]], dq[ids[t + 1]], dq[ids[t + 2]], dq[ids[t + 3]], wd, t, block, co, div)
                t += 4
            while t < nd:
                _dense_update(accd, dq[ids[t]], wd[t], block, co, div)
                t += 1
            # the column-major dense sums into the vertex-major sparse ones, 16 vertices at a time
            # (a vertex's co columns lie a block apart in accd: read them a tile at a time)
            # (colour-factored: output column j = 3 k + c is accs column perm[j] = c nsrc + k)
            for i0 in range(0, n, 16):
                for j in range(co):
                    sj = perm[j]
                    for i in range(i0, min(n, i0 + 16)):
                        accs[i * co + sj] += accd[j * block + i]
            for i in range(n):
                for j in range(co):
                    out[v0 + i, j] = accs[i * co + perm[j]] * scale[v0 + i, j]


# ----------------------------------------------------------------------------- view

#: Fixed vertex chunks of the shade kernel (its single-scattering sums are per chunk).
SHADE_CHUNKS = 64

_F1 = np.float32(1.0)
_F0 = np.float32(0.0)
_FH = np.float32(0.5)
_F2 = np.float32(2.0)


@njit(cache=True, inline="always", error_model="numpy", fastmath=True)
def _tap_last(table, face, r0, c0, r1, c1, fx, fy, k):
    """Bilinear tap of a channel-last table (6, R, R, C) (the C values of a texel are
    contiguous); float32 in, float32 out for float32 tables and weights."""
    gx = _F1 - fx
    return ((_F1 - fy) * (gx * table[face, r0, c0, k] + fx * table[face, r0, c1, k])
            + fy * (gx * table[face, r1, c0, k] + fx * table[face, r1, c1, k]))


@njit(cache=True, parallel=True, error_model="numpy", boundscheck=False, fastmath=True)
def _shade_kernel(pos, nrm, eye, eta, ms, ss, view, tidx, mmax, vstep, bl, albedo, spec, spec_rot, flags, fresnel,
                  msview, g, key_a, key_dirs, out, sout, area, sums):
    """Per-vertex view-dependent combination (the package docstring's formulas), all float32.

    pos, nrm (V, 3), eye (3,), albedo (3,), spec_rot (3, 3), fresnel: float32 arrays;
    eta float32.  flags: [multiple, single, specular, baseline] as 0/1; view (M, K)
    float32 the radial tables of h_k channel-last, tidx (K,) and mmax their azimuthal
    factors (``PhaseView.trig_index``, ``max_mode``) and vstep (float32) the tables'
    inverse spacing in rho (:class:`bake.phase.PhaseView`, read
    in the vertex's :func:`bake.spherical.tangent_frame`); spec (6, R, R, 3) float32
    channel-last (one texel's values share a cache line); spec_rot maps a world direction into the frame spec was filtered
    in; fresnel (N + 1,) F_r(eta, c) at c = m / N (linear interpolation, see
    :func:`translume.app.relight.view.fresnel_table`); empty: the exact formula per vertex
    (float64, cast).
    msview (M + 1, 3) per-channel factor of the multiple term at c = m / M (linear
    interpolation; :func:`translume.app.relight.view.multiple_view_table`), one row of ones for none.
    g float32 phase asymmetry; key_a (V, J, 3) float32 the key lights' single-scattering
    light side (:func:`translume.app.keylight.key_light_terms`) and key_dirs (J, 3) float32
    their directions (refracted here at each vertex), shaded here with the exact
    Henyey-Greenstein phase function along the refracted view direction (the float32 twin
    of :func:`translume.app.keylight.key_single_shade`); (0, J, 3) for none.
    sout (V, 3), area (V,) float64: when sout has V rows, the single-scattering term
    is added to ``out`` as ``max(x, 0)``, written to ``sout`` as that, and summed per
    chunk of vertices into ``sums (C, 7)`` float64: the area-weighted sums of
    ``max(x, 0)`` and of ``x`` per channel and the count of vertices with a negative
    channel (the engine then scales the clamped term so that its surface integral is
    the signed one: app.positivity's projection); (0, 3) otherwise.  The vertices run in
    ``C = sums.shape[0]`` fixed chunks, so the sums are the same on any thread count.
    """
    nv = pos.shape[0]
    nm = msview.shape[0] - 1
    nmf = np.float32(nm)
    K = view.shape[1]
    nodes = view.shape[0]
    rsf = np.float32(spec.shape[1])
    inv_pi = np.float32(1.0 / math.pi)
    inv_eta = _F1 / eta
    nf = fresnel.shape[0] - 1
    nff = np.float32(nf)
    f_mul, f_sin, f_spec, f_base = flags[0] != 0, flags[1] != 0, flags[2] != 0, flags[3] != 0
    a0, a1, a2 = albedo[0] * inv_pi, albedo[1] * inv_pi, albedo[2] * inv_pi
    nkey = key_a.shape[1] if key_a.shape[0] == nv else 0
    split = sout.shape[0] == nv
    g2 = g * g
    hg1 = _F1 + g2
    hg2 = _F2 * g
    hgn = (_F1 - g2) * np.float32(0.25 / math.pi)
    ex, ey, ez = eye[0], eye[1], eye[2]
    nch = sums.shape[0]
    per = (nv + nch - 1) // nch
    for ch in prange(nch):
        trig = np.empty(2 * mmax + 1, np.float32)
        tot0 = tot1 = tot2 = pos0 = pos1 = pos2 = 0.0  # (p0, p1 are tap rows below)
        neg = 0
        for i in range(ch * per, min(nv, (ch + 1) * per)):
            wx = ex - pos[i, 0]
            wy = ey - pos[i, 1]
            wz = ez - pos[i, 2]
            l2 = wx * wx + wy * wy + wz * wz
            if l2 > _F0:
                il = _F1 / np.sqrt(l2)
                wx *= il
                wy *= il
                wz *= il
            nx, ny, nz = nrm[i, 0], nrm[i, 1], nrm[i, 2]
            c = min(max(nx * wx + ny * wy + nz * wz, _F0), _F1)
            if nf > 0:
                xf = c * nff
                m = min(int(xf), nf - 1)
                tf = xf - np.float32(m)
                fr = fresnel[m] + tf * (fresnel[m + 1] - fresnel[m])
            else:
                fr = np.float32(fresnel_reflectance_scalar(np.float64(eta), np.float64(c)))
            ft = _F1 - fr
            r0 = _F0
            r1 = _F0
            r2 = _F0
            if f_mul:
                s = ft * inv_pi
                if nm > 0:
                    xm = c * nmf
                    mm = min(int(xm), nm - 1)
                    tm = xm - np.float32(mm)
                    r0 += s * ms[i, 0] * (msview[mm, 0] + tm * (msview[mm + 1, 0] - msview[mm, 0]))
                    r1 += s * ms[i, 1] * (msview[mm, 1] + tm * (msview[mm + 1, 1] - msview[mm, 1]))
                    r2 += s * ms[i, 2] * (msview[mm, 2] + tm * (msview[mm + 1, 2] - msview[mm, 2]))
                else:
                    r0 += s * ms[i, 0] * msview[0, 0]
                    r1 += s * ms[i, 1] * msview[0, 1]
                    r2 += s * ms[i, 2] * msview[0, 2]
            if f_sin and ft > _F0:
                # refracted view direction (toward the viewer, inside): cos_t n + (w_o - c n) / eta
                # its tangential part is (w_o - c n) / eta, in the frame the bake used
                tx, ty, tz, bx, by, bz = tangent_frame(nx, ny, nz, _F1)
                j0, t0, cp, sp = cone_taps((tx * wx + ty * wy + tz * wz) * inv_eta,
                                           (bx * wx + by * wy + bz * wz) * inv_eta, vstep, nodes, _F1)
                cone_trig(cp, sp, mmax, trig, _F1)
                s0 = _F0
                s1 = _F0
                s2 = _F0
                for k in range(K):
                    h = cone_radial(view, k, j0, t0) * trig[tidx[k]]
                    s0 += h * ss[i, 3 * k]
                    s1 += h * ss[i, 3 * k + 1]
                    s2 += h * ss[i, 3 * k + 2]
                if nkey > 0:
                    cn = refracted_cos(c, inv_eta, _F1)
                    ox, oy, oz = refract(wx, wy, wz, nx, ny, nz, c, cn, inv_eta)
                    io = _F1 / np.sqrt(ox * ox + oy * oy + oz * oz)
                    for k in range(nkey):
                        ka0, ka1, ka2 = key_a[i, k, 0], key_a[i, k, 1], key_a[i, k, 2]
                        if ka0 == _F0 and ka1 == _F0 and ka2 == _F0:
                            continue
                        dx, dy, dz = key_dirs[k, 0], key_dirs[k, 1], key_dirs[k, 2]
                        ci = min(nx * dx + ny * dy + nz * dz, _F1)  # > 0 where key_a is not zero
                        cti = refracted_cos(ci, inv_eta, _F1)
                        kx, ky, kz = refract(dx, dy, dz, nx, ny, nz, ci, cti, inv_eta)
                        mu = -(kx * ox + ky * oy + kz * oz) * io
                        x = max(hg1 - hg2 * mu, np.float32(1e-12))
                        p = hgn / (x * np.sqrt(x)) * cti / max(cti + cn, np.float32(1e-12))  # depth weight
                        s0 += p * ka0
                        s1 += p * ka1
                        s2 += p * ka2
                if split:
                    x0, x1, x2 = ft * s0, ft * s1, ft * s2
                    a = area[i]
                    tot0 += a * x0
                    tot1 += a * x1
                    tot2 += a * x2
                    if x0 < _F0 or x1 < _F0 or x2 < _F0:
                        neg += 1
                    x0, x1, x2 = max(x0, _F0), max(x1, _F0), max(x2, _F0)
                    pos0 += a * x0
                    pos1 += a * x1
                    pos2 += a * x2
                    sout[i, 0] = x0
                    sout[i, 1] = x1
                    sout[i, 2] = x2
                    r0 += x0
                    r1 += x1
                    r2 += x2
                else:
                    r0 += ft * s0
                    r1 += ft * s1
                    r2 += ft * s2
            elif split:
                sout[i, 0] = _F0
                sout[i, 1] = _F0
                sout[i, 2] = _F0
            if f_base:
                r0 += a0 * bl[i, 0]
                r1 += a1 * bl[i, 1]
                r2 += a2 * bl[i, 2]
            if f_spec:
                c2 = _F2 * c
                mx = c2 * nx - wx
                my = c2 * ny - wy
                mz = c2 * nz - wz
                qx = spec_rot[0, 0] * mx + spec_rot[0, 1] * my + spec_rot[0, 2] * mz
                qy = spec_rot[1, 0] * mx + spec_rot[1, 1] * my + spec_rot[1, 2] * mz
                qz = spec_rot[2, 0] * mx + spec_rot[2, 1] * my + spec_rot[2, 2] * mz
                face, u, v, _ = face_uv(qx, qy, qz)
                p0, q0, p1, q1, fx, fy = bilinear_taps(rsf, u, v, _F1, _FH)
                r0 += fr * _tap_last(spec, face, p0, q0, p1, q1, fx, fy, 0)
                r1 += fr * _tap_last(spec, face, p0, q0, p1, q1, fx, fy, 1)
                r2 += fr * _tap_last(spec, face, p0, q0, p1, q1, fx, fy, 2)
            out[i, 0] = r0
            out[i, 1] = r1
            out[i, 2] = r2
        if split:
            sums[ch, 0] = pos0
            sums[ch, 1] = pos1
            sums[ch, 2] = pos2
            sums[ch, 3] = tot0
            sums[ch, 4] = tot1
            sums[ch, 5] = tot2
            sums[ch, 6] = neg


@njit(cache=True, parallel=True, error_model="numpy", boundscheck=False, fastmath=True)
def _add_scaled(out, x, factor):
    """out[i, c] += factor[c] x[i, c] (float32)."""
    for i in prange(out.shape[0]):
        for c in range(3):
            out[i, c] += factor[c] * x[i, c]
