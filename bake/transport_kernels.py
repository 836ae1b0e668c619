"""Numba kernels for the per-sample irradiance compression (hot path of the bake).

``compress_visibility`` computes, for every sample, E = F_t V max(0, n.w) dw in the
texel basis, its per-face wavelet transform (orthonormal Haar, :mod:`bake.haar`, or
the normalised LeGall 5/3 of :mod:`bake.wavelet`, same layout), keeps the ``terms`` largest
coefficients and quantises them
with the square-root code (optionally dithered), exactly like
:func:`bake.transport.compress_transport` (which is the numpy reference used in the
tests).  :func:`encode_sqrt` is the one scalar encoder of the code.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from .profiles import fresnel_transmittance_scalar


@nb.njit(cache=True, inline="always")
def encode_sqrt(x: float, inv_scale: float, qm: float, u: float, dither: bool) -> float:
    """Square-root code of ``x`` (see :func:`bake.transport.quantise`), with the sign of ``x``.

    Without dither: round(sqrt(|x| / scale)) clipped to [0, qm].  With dither, ``u``
    uniform in [-1/2, 1/2): stochastic rounding between the two neighbouring levels
    a^2 <= |x| / scale < (a + 1)^2, up with probability proportional to the distance
    from a^2, so the decoded value is unbiased.
    """
    t2 = abs(x) * inv_scale
    if dither:
        a = np.floor(np.sqrt(t2))
        p = (t2 - a * a) / (2.0 * a + 1.0)
        q = a + 1.0 if u + 0.5 < p else a
    else:
        q = np.rint(np.sqrt(t2))
    q = min(max(q, 0.0), qm)
    return -q if x < 0.0 else q


@nb.njit(cache=True)
def haar2d_inplace(face: np.ndarray, tmp: np.ndarray) -> None:
    """Forward orthonormal non-standard Haar of one (R, R) float64 face, in place."""
    s = face.shape[0]
    while s > 1:
        h = s // 2
        for i in range(h):
            for j in range(h):
                a = face[2 * i, 2 * j]
                b = face[2 * i, 2 * j + 1]
                c = face[2 * i + 1, 2 * j]
                d = face[2 * i + 1, 2 * j + 1]
                tmp[i, j] = (a + b + c + d) * 0.5
                tmp[i, h + j] = (a - b + c - d) * 0.5
                tmp[h + i, j] = (a + b - c - d) * 0.5
                tmp[h + i, h + j] = (a - b - c + d) * 0.5
        for i in range(s):
            for j in range(s):
                face[i, j] = tmp[i, j]
        s = h


@nb.njit(cache=True, inline="always")
def _lift53_line(x, n, buf):
    """One forward 5/3 step (bake.wavelet) of x[:n] in place, buf (>= n) scratch."""
    h = n // 2
    for k in range(h):  # predict
        right = x[2 * k + 2] if k + 1 < h else x[2 * k]
        buf[h + k] = x[2 * k + 1] - 0.5 * (x[2 * k] + right)
    for k in range(h):  # update
        left = buf[h + k - 1] if k > 0 else buf[h]
        buf[k] = x[2 * k] + 0.25 * (left + buf[h + k])
    sq = np.sqrt(2.0)
    for k in range(h):
        x[k] = buf[k] * sq
        x[h + k] = buf[h + k] / sq


@nb.njit(cache=True, inline="always")
def _dual_line(x, n, buf):
    """x[:n] <- S^T x[:n] for one 1D 5/3 synthesis step (transposed lifting), buf scratch (>= n)."""
    h = n // 2
    for k in range(h):          # de-interleave: a = even, b = odd
        buf[k] = x[2 * k]
        buf[h + k] = x[2 * k + 1]
    # a += P^T b with (P s)_k = (s_k + s_min(k+1, h-1)) / 2
    prev = 0.0
    for j in range(h):
        bj = buf[h + j]
        extra = bj if j == h - 1 else 0.0
        buf[j] += 0.5 * (bj + prev + extra)
        prev = bj
    # b -= U^T a with (U d)_k = (d_max(k-1, 0) + d_k) / 4
    for j in range(h):
        nxt = buf[j + 1] if j + 1 < h else 0.0
        extra = buf[0] if j == 0 else 0.0
        buf[h + j] -= 0.25 * (buf[j] + nxt + extra)
    sq = np.sqrt(2.0)
    for k in range(h):
        x[k] = buf[k] / sq
        x[h + k] = buf[h + k] * sq


@nb.njit(cache=True)
def _pyramid53(face, line, buf, dual):
    """The 5/3 pyramid of one (R, R) face in place: at every level a 1D step along the columns
    of each row, then along the rows of each column, of the top-left s x s block; the forward
    analysis (:func:`_lift53_line`) or, with ``dual``, the transposed synthesis
    (:func:`_dual_line`, which gives the lighting side).  ``line``, ``buf``: (R,) scratch."""
    s = face.shape[0]
    while s > 1:
        for i in range(s):
            for j in range(s):
                line[j] = face[i, j]
            if dual:
                _dual_line(line, s, buf)
            else:
                _lift53_line(line, s, buf)
            for j in range(s):
                face[i, j] = line[j]
        for j in range(s):
            for i in range(s):
                line[i] = face[i, j]
            if dual:
                _dual_line(line, s, buf)
            else:
                _lift53_line(line, s, buf)
            for i in range(s):
                face[i, j] = line[i]
        s //= 2


@nb.njit(cache=True)
def cdf53_face_inplace(face: np.ndarray, weights: np.ndarray, ratio: np.ndarray, norms: np.ndarray,
                       line: np.ndarray, buf: np.ndarray) -> None:
    """Forward 5/3 pyramid of one (R, R) float64 face in place, times the synthesis norms
    ``weights`` (R, R); the scaling coefficient takes ``sum ratio * c`` of the others and
    all are then scaled by ``norms`` (bake.wavelet.dc_ratios, basis_norms):
    :func:`bake.wavelet.transport_coefficients` for one face.  ``line`` and ``buf`` are
    (R,) scratch."""
    r = face.shape[0]
    _pyramid53(face, line, buf, False)
    dc = 0.0
    for i in range(r):
        for j in range(r):
            face[i, j] *= weights[i, j]
            dc += ratio[i, j] * face[i, j]
    face[0, 0] += dc
    for i in range(r):
        for j in range(r):
            face[i, j] *= norms[i, j]


@nb.njit(cache=True)
def cdf53_lighting_faces(faces, weights, ratio, norms):
    """In place over faces (m, R, R) of lighting: the transposed 5/3 synthesis, then / weights,
    minus ``ratio`` times the scaling term, / norms, so face i holds <B_i, L> (bake.wavelet
    module docstring; :func:`bake.wavelet.lighting_coefficients`)."""
    m, r, _ = faces.shape
    line = np.empty(r)
    buf = np.empty(r)
    for f in range(m):
        face = faces[f]
        _pyramid53(face, line, buf, True)
        dc = face[0, 0] / weights[0, 0]
        for i in range(r):
            for j in range(r):
                face[i, j] = (face[i, j] / weights[i, j] - ratio[i, j] * dc) / norms[i, j]


@nb.njit(cache=True)
def haar_faces(faces):
    """:func:`haar2d_inplace` over faces (m, R, R) in place (the Haar lighting vector)."""
    tmp = np.empty((faces.shape[1], faces.shape[2]))
    for f in range(faces.shape[0]):
        haar2d_inplace(faces[f], tmp)


@nb.njit(parallel=True, cache=True)
def _compress(vis, normals, dirs, dw, eta, use_fresnel, terms, qm, dither, dithered, cdf53, weights, ratio, norms):
    n = vis.shape[0]
    r = vis.shape[2]
    size = 6 * r * r
    out_idx = np.zeros((n, terms), dtype=np.int32)
    out_q = np.zeros((n, terms), dtype=np.int8)
    out_scale = np.zeros(n, dtype=np.float32)
    out_n = np.zeros(n, dtype=np.int64)
    for s in nb.prange(n):
        cube = np.zeros((6, r, r))
        tmp = np.empty((r, r))
        line = np.empty(r)
        buf = np.empty(r)
        nx, ny, nz = normals[s, 0], normals[s, 1], normals[s, 2]
        for f in range(6):
            for i in range(r):
                for j in range(r):
                    if vis[s, f, i, j]:
                        c = nx * dirs[f, i, j, 0] + ny * dirs[f, i, j, 1] + nz * dirs[f, i, j, 2]
                        if c > 0.0:
                            ft = fresnel_transmittance_scalar(eta, c) if use_fresnel else 1.0
                            cube[f, i, j] = ft * c * dw[f, i, j]
            if cdf53:
                cdf53_face_inplace(cube[f], weights, ratio, norms, line, buf)
            else:
                haar2d_inplace(cube[f], tmp)
        flat = cube.reshape(size)
        mags = np.abs(flat)
        k = min(terms, size)
        if k < size:
            thr = np.partition(mags, size - k)[size - k]
        else:
            thr = -1.0
        sel = np.empty(k, dtype=np.int64)
        m = 0
        for j in range(size):
            if mags[j] > thr and m < k:
                sel[m] = j
                m += 1
        for j in range(size):
            if mags[j] == thr and m < k:
                sel[m] = j
                m += 1
        sel[:m].sort()
        peak = 0.0
        for e in range(m):
            peak = max(peak, mags[sel[e]])
        step = np.float32(peak / (qm * qm))
        out_scale[s] = step
        cnt = 0
        if step > 0.0:
            inv = 1.0 / np.float64(step)
            for e in range(m):  # sel is in ascending index order already
                q = encode_sqrt(flat[sel[e]], inv, qm, dither[s, e], dithered)
                if q != 0.0:
                    out_idx[s, cnt] = sel[e]
                    out_q[s, cnt] = np.int8(q)
                    cnt += 1
        out_n[s] = cnt
    return out_n, out_idx, out_q, out_scale


def compress_visibility(vis: np.ndarray, normals: np.ndarray, eta: float, terms: int, bits: int,
                        rng: np.random.Generator | None, wavelet: str = "haar"):
    """Visibility (n, 6, R, R) bool + unit normals (n, 3) -> colourless SparseVectors of E
    in the ``wavelet`` basis (bake.wavelet)."""
    from .cubemap import texel_directions, texel_solid_angles
    from .transport import SparseVectors, qmax
    from .wavelet import basis_norms, check_wavelet, dc_ratios, synthesis_norms

    r = vis.shape[-1]
    n = len(vis)
    size = 6 * r * r
    k = min(terms, size)
    dither = rng.uniform(-0.5, 0.5, size=(n, k)) if rng is not None else np.zeros((n, k))
    cdf53 = check_wavelet(wavelet) == "cdf53"
    weights = np.ascontiguousarray(synthesis_norms(r)) if cdf53 else np.ones((r, r))
    ratio = np.ascontiguousarray(dc_ratios(r)) if cdf53 else np.zeros((r, r))
    norms = np.ascontiguousarray(basis_norms(r)) if cdf53 else np.ones((r, r))
    cnt, idx, q, scale = _compress(np.ascontiguousarray(vis), np.ascontiguousarray(normals, dtype=np.float64),
                                   texel_directions(r), texel_solid_angles(r), float(eta), eta != 1.0,
                                   k, float(qmax(bits)), dither, rng is not None, cdf53, weights, ratio,
                                   norms)
    keep = np.arange(k)[None, :] < cnt[:, None]
    offsets = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(cnt, out=offsets[1:])
    return SparseVectors(offsets, idx[keep].astype(np.uint16), q[keep], scale, bits, size)


@nb.njit(cache=True, inline="always")
def _hash_uniform(seed: np.uint64, counter: np.uint64) -> float:
    """Counter-based uniform in [-1/2, 1/2) (splitmix64 finaliser): order-free, so parallel-safe."""
    z = seed + (counter + np.uint64(1)) * np.uint64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z = z ^ (z >> np.uint64(31))
    return (z >> np.uint64(11)) * (1.0 / 9007199254740992.0) - 0.5


@nb.njit(parallel=True, cache=True)
def _pack_rows(vals, qm, seed, dither):
    n, k, c = vals.shape
    q = np.zeros((n, k, c), dtype=np.int8)
    scale = np.zeros((n, c), dtype=np.float32)
    keep = np.zeros((n, k), dtype=np.bool_)
    for r in nb.prange(n):
        for ch in range(c):
            peak = 0.0
            for e in range(k):
                peak = max(peak, abs(np.float64(vals[r, e, ch])))
            step = np.float32(peak / (qm * qm))
            scale[r, ch] = step
            if step > 0:
                inv = 1.0 / np.float64(step)
                for e in range(k):
                    d = _hash_uniform(seed, np.uint64((r * k + e) * c + ch)) if dither else 0.0
                    v = encode_sqrt(np.float64(vals[r, e, ch]), inv, qm, d, dither)
                    q[r, e, ch] = np.int8(v)
                    if v != 0.0:
                        keep[r, e] = True
    return q, scale, keep


def pack_sparse_parallel(idx: np.ndarray, vals: np.ndarray, bits: int, size: int, seed: int | None):
    """Parallel :func:`bake.transport.pack_sparse`: same semantics and error bound.

    idx (n, k), vals (n, k) or (n, k, C). The dither comes from a counter-based hash of
    ``seed`` and the entry position (``seed=None``: no dither, then the result equals
    ``pack_sparse(..., rng=None)`` exactly).
    """
    from .transport import SparseVectors, qmax

    v = np.asarray(vals)
    flat = v.ndim == 2
    v3 = v[:, :, None] if flat else v
    q, scale, keep = _pack_rows(np.ascontiguousarray(v3), float(qmax(bits)),
                                np.uint64(0 if seed is None else seed), seed is not None)
    counts = keep.sum(axis=1)
    offsets = np.zeros(len(idx) + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    qk = q[keep]
    return SparseVectors(offsets, np.asarray(idx)[keep].astype(np.uint16), qk[:, 0] if flat else qk,
                         scale[:, 0] if flat else scale, bits, size)


@nb.njit(parallel=True, cache=True)
def colour_gram(vals, groups):
    """(n, groups, 3, 3) float64 Gram matrices sum_e vals[r, e, 3g + c] vals[r, e, 3g + d]."""
    n, k, _ = vals.shape
    out = np.zeros((n, groups, 3, 3))
    for r in nb.prange(n):
        for e in range(k):
            for g in range(groups):
                for c in range(3):
                    x = np.float64(vals[r, e, 3 * g + c])
                    for d in range(3):
                        out[r, g, c, d] += x * np.float64(vals[r, e, 3 * g + d])
    return out


@nb.njit(parallel=True, cache=True)
def colour_project(vals, colour):
    """(n, k, groups) float64 projections sum_c vals[r, e, 3g + c] colour[r, g, c]."""
    n, k, _ = vals.shape
    groups = colour.shape[1]
    out = np.empty((n, k, groups))
    for r in nb.prange(n):
        for e in range(k):
            for g in range(groups):
                s = 0.0
                for c in range(3):
                    s += np.float64(vals[r, e, 3 * g + c]) * colour[r, g, c]
                out[r, e, g] = s
    return out
