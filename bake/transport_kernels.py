"""Numba kernels for the per-sample irradiance compression (hot path of the bake).

``compress_visibility`` computes, for every sample, E = F_t V max(0, n.w) dw in the
texel basis, its per-face wavelet transform (orthonormal Haar, :mod:`bake.spherical`, or
the normalised LeGall 5/3 of :mod:`bake.wavelet`, same layout), keeps the ``terms`` largest
coefficients (:func:`bake.spherical.top_k_select`) and quantises them
with the square-root code (optionally dithered), exactly like
:func:`bake.transport.compress_transport` (which is the numpy reference used in the
tests).  :func:`encode_sqrt` is the one scalar encoder of the code.

Imports go one way: ``bake.transport`` -> this module -> ``bake.wavelet``,
``bake.sparse``, ``bake.spherical``.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from .cubemap import texel_directions, texel_solid_angles
from .profiles import fresnel_transmittance_scalar
from .sparse import SparseVectors, qmax
from .spherical import haar2d_inplace, top_k_select
from .wavelet import basis_norms, cdf53_face_inplace, check_wavelet, dc_ratios, synthesis_norms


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
        tmp = np.empty((r, r, 1))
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
                haar2d_inplace(cube[f].reshape(r, r, 1), tmp)
        flat = cube.reshape(size)
        mags = np.abs(flat)
        sel = np.empty(min(terms, size), dtype=np.int64)
        m = top_k_select(mags, terms, sel, False)  # zeros too: the dither is indexed by position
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
                        rng: np.random.Generator | None, wavelet: str):
    """Visibility (n, 6, R, R) bool + unit normals (n, 3) -> colourless SparseVectors of E
    in the ``wavelet`` basis (bake.wavelet: "haar" or "cdf53"; no default, the caller passes
    ``BakeParams.wavelet``)."""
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
