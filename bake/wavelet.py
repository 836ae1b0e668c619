"""Wavelet bases of the cube-map transport: the paper's Haar and the LeGall 5/3 (CDF 2,2).

Both use the same per-face pyramid layout as :mod:`bake.haar` (one 2D step on the
top-left ``s x s`` block puts the low-pass band at ``[:s/2, :s/2]``, the band that is
high-pass along columns at ``[:s/2, s/2:]``, along rows at ``[s/2:, :s/2]``, both at
``[s/2:, s/2:]``; flat index ``face * R^2 + row * R + col``), so the sparse vectors,
the hierarchy, the cache and the relight kernels do not depend on the basis.

``haar``  orthonormal; the lighting vector is the same transform of the lighting.

``cdf53`` the reversible JPEG 2000 wavelet, here in floating point: one 1D step on an
         even-length signal ``x`` with ``s_k = x_2k``, ``d_k = x_2k+1`` is

             d_k -= (s_k + s_k+1) / 2        (predict; s_n/2 = s_n/2-1 at the end)
             s_k += (d_k-1 + d_k) / 4        (update;  d_-1 = d_0 at the start)
             low = sqrt(2) s, high = d / sqrt(2)

         (whole-sample symmetric extension at both ends).  Its synthesis functions
         are piecewise linear (the coarse ones hats), and its analysis wavelets have
         two vanishing moments, so a smooth lobe such as F_t max(0, n.w) dw needs far
         fewer coefficients than with Haar's piecewise constants: on ``teapot-small``
         under ``park`` 128 terms give 3.1% against 7.1% (brute-force reference,
         docs/BENCHMARKS.md).  The basis is not orthogonal.  Transport coefficients are
         ``c = w * (A x)`` with ``A`` the analysis and ``w`` the norms of the synthesis
         functions (columns of ``S = A^-1``), so ``|c_i|`` is the L2 size of the term it
         stands for and the largest-magnitude truncation everywhere stays meaningful;
         the lighting vector is the dual ``l = (S^T L) / w``, so ``<c, l> = <x, L>``
         exactly: radiance is still one sparse dot product.

A 16 x 16 table maps onto the coarse levels of the 32 x 32 basis only in Haar
(:func:`bake.haar.coarse_to_fine_index`): single scattering and the baseline stay Haar.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from .haar import haar2d, ihaar2d

WAVELETS: tuple[str, ...] = ("haar", "cdf53")
_SQRT2 = float(np.sqrt(2.0))


def check_wavelet(name: str) -> str:
    if name not in WAVELETS:
        raise ValueError(f"unknown --wavelet {name!r}; choose one of {', '.join(WAVELETS)}")
    return name


def _lift53(x: np.ndarray) -> np.ndarray:
    """One forward 5/3 step along the last axis (even length): [low, high]."""
    s = x[..., 0::2].copy()
    d = x[..., 1::2].copy()
    d -= 0.5 * (s + np.concatenate([s[..., 1:], s[..., -1:]], axis=-1))
    s += 0.25 * (np.concatenate([d[..., :1], d[..., :-1]], axis=-1) + d)
    return np.concatenate([s * _SQRT2, d / _SQRT2], axis=-1)


def _unlift53(y: np.ndarray) -> np.ndarray:
    """Inverse of :func:`_lift53` along the last axis."""
    h = y.shape[-1] // 2
    s = y[..., :h] / _SQRT2
    d = y[..., h:] * _SQRT2
    s = s - 0.25 * (np.concatenate([d[..., :1], d[..., :-1]], axis=-1) + d)
    d = d + 0.5 * (s + np.concatenate([s[..., 1:], s[..., -1:]], axis=-1))
    out = np.empty_like(y)
    out[..., 0::2] = s
    out[..., 1::2] = d
    return out


def _check_square(a: np.ndarray) -> int:
    r = a.shape[-1]
    if a.ndim < 2 or a.shape[-2] != r or r & (r - 1) or r == 0:
        raise ValueError(f"wavelet transform needs (..., R, R) with R a power of two, got {a.shape}")
    return r


def cdf53_2d(x: np.ndarray) -> np.ndarray:
    """Forward (unnormalised) 5/3 pyramid over the last two axes: ``A x``, float64."""
    out = np.array(x, dtype=np.float64, copy=True)
    s = _check_square(out)
    while s > 1:
        blk = _lift53(out[..., :s, :s])                                  # along columns (last axis)
        out[..., :s, :s] = np.swapaxes(_lift53(np.swapaxes(blk, -1, -2)), -1, -2)  # along rows
        s //= 2
    return out


def icdf53_2d(c: np.ndarray) -> np.ndarray:
    """Inverse of :func:`cdf53_2d`: ``S c``, float64."""
    out = np.array(c, dtype=np.float64, copy=True)
    r = _check_square(out)
    s = 2
    while s <= r:
        blk = np.swapaxes(_unlift53(np.swapaxes(out[..., :s, :s], -1, -2)), -1, -2)
        out[..., :s, :s] = _unlift53(blk)
        s *= 2
    return out


@lru_cache(maxsize=4)
def cdf53_operators(resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """(w (R, R) synthesis norms, M (R^2, R^2) lighting operator ``diag(1/w) S^T``), float64."""
    r = int(resolution)
    eye = np.eye(r * r).reshape(r * r, r, r)
    synth = icdf53_2d(eye).reshape(r * r, r * r)     # row i = synthesis function of coefficient i
    w = np.linalg.norm(synth, axis=1)
    lighting = synth / w[:, None]                    # l_i = <S_i, L> / w_i
    w.setflags(write=False)
    lighting.setflags(write=False)
    return w.reshape(r, r), lighting


def synthesis_norms(resolution: int) -> np.ndarray:
    """(R, R) float64: L2 norm of the 5/3 synthesis function of each coefficient."""
    return cdf53_operators(resolution)[0]


def transport_coefficients(cube: np.ndarray, wavelet: str) -> np.ndarray:
    """Transport cubes (..., 6, R, R) -> basis coefficients (..., 6 R^2) float64."""
    check_wavelet(wavelet)
    x = np.asarray(cube)
    if x.ndim < 3 or x.shape[-3] != 6:
        raise ValueError(f"expected (..., 6, R, R), got {x.shape}")
    if wavelet == "haar":
        c = haar2d(x)
    else:
        c = cdf53_2d(x) * synthesis_norms(x.shape[-1])
    return c.reshape(*x.shape[:-3], -1)


def transport_from_coefficients(coeffs: np.ndarray, wavelet: str, resolution: int) -> np.ndarray:
    """Inverse of :func:`transport_coefficients`: (..., 6 R^2) -> (..., 6, R, R)."""
    check_wavelet(wavelet)
    r = int(resolution)
    c = np.asarray(coeffs, dtype=np.float64).reshape(*np.shape(coeffs)[:-1], 6, r, r)
    if wavelet == "haar":
        return ihaar2d(c)
    return icdf53_2d(c / synthesis_norms(r))


def _dual_line(x: np.ndarray, n: int, buf: np.ndarray) -> None:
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


def _dual_faces(faces: np.ndarray, weights: np.ndarray) -> None:
    """In place over faces (m, R, R): the 2D pyramid of :func:`_dual_line`, then / weights."""
    m, r, _ = faces.shape
    line = np.empty(r)
    buf = np.empty(r)
    for f in range(m):
        face = faces[f]
        s = r
        while s > 1:
            for i in range(s):
                for j in range(s):
                    line[j] = face[i, j]
                _dual_line(line, s, buf)
                for j in range(s):
                    face[i, j] = line[j]
            for j in range(s):
                for i in range(s):
                    line[i] = face[i, j]
                _dual_line(line, s, buf)
                for i in range(s):
                    face[i, j] = line[i]
            s //= 2
        for i in range(r):
            for j in range(r):
                face[i, j] /= weights[i, j]


def _haar_faces(faces: np.ndarray) -> None:
    """In place over faces (m, R, R): the orthonormal non-standard Haar of bake.haar."""
    m, r, _ = faces.shape
    tmp = np.empty((r, r))
    for f in range(m):
        face = faces[f]
        s = r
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


try:  # numba is a dependency of the bake; the plain-Python loops are the same code
    import numba as _nb

    _dual_line = _nb.njit(cache=True, inline="always")(_dual_line)
    _dual_faces = _nb.njit(cache=True)(_dual_faces)
    _haar_faces = _nb.njit(cache=True)(_haar_faces)
except ImportError:  # pragma: no cover
    pass


def lighting_coefficients(cube: np.ndarray, wavelet: str) -> np.ndarray:
    """Lighting cube (6, R, R, C) radiance -> (6 R^2, C) float64 coefficients ``l`` with
    ``<transport_coefficients(x), l> = sum over texels of x L`` (the dual basis)."""
    check_wavelet(wavelet)
    cube = np.asarray(cube, dtype=np.float64)
    if cube.ndim != 4 or cube.shape[0] != 6:
        raise ValueError(f"expected a (6, R, R, C) lighting cube, got {cube.shape}")
    r, ch = cube.shape[1], cube.shape[3]
    if r & (r - 1):
        raise ValueError(f"cube faces must be a power of two, got {r}")
    faces = np.ascontiguousarray(np.moveaxis(cube, -1, 1)).reshape(6 * ch, r, r)  # (6 C, R, R)
    if wavelet == "haar":  # orthonormal: the lighting vector is the same transform (bake.haar.haar2d)
        _haar_faces(faces)
    else:
        _dual_faces(faces, np.ascontiguousarray(synthesis_norms(r)))
    return np.moveaxis(faces.reshape(6, ch, r * r), 1, -1).reshape(6 * r * r, ch)


def lighting_coefficients_dense(cube: np.ndarray) -> np.ndarray:
    """:func:`lighting_coefficients` for ``cdf53`` from the explicit operator ``diag(1/w) S^T``
    (a second, matrix implementation of the dual transform; for tests)."""
    cube = np.asarray(cube, dtype=np.float64)
    r, ch = cube.shape[1], cube.shape[3]
    _, op = cdf53_operators(r)
    return np.einsum("ij,fjc->fic", op, cube.reshape(6, r * r, ch)).reshape(6 * r * r, ch)


@lru_cache(maxsize=8)
def _mean_weights(resolution: int, wavelet: str) -> np.ndarray:
    w = lighting_coefficients(np.ones((6, resolution, resolution, 1)), wavelet)[:, 0]
    w.setflags(write=False)
    return w


def mean_weights(resolution: int, wavelet: str) -> np.ndarray:
    """(6 R^2,) float64: the texel sum of the term each unit coefficient stands for (the dual
    coefficients of a constant 1).  Haar: R at each face's scaling coefficient, 0 elsewhere
    (details integrate to zero); 5/3: also ~1,300 boundary terms, whose synthesis functions
    do not integrate to zero (see :func:`preserve_face_means`)."""
    return _mean_weights(int(resolution), check_wavelet(wavelet))


def face_integrals(idx: np.ndarray, vals: np.ndarray, weights: np.ndarray, resolution: int) -> np.ndarray:
    """Per face (and channel) texel sums of sparse vectors: idx (n, k), vals (n, k[, C]) ->
    (n, 6[, C]) float64, with ``weights`` = :func:`mean_weights`."""
    r2 = int(resolution) ** 2
    idx = np.asarray(idx, dtype=np.int64)
    v = np.asarray(vals, dtype=np.float64)
    wk = np.asarray(weights, dtype=np.float64)[idx]
    face = idx // r2
    return np.stack([np.einsum("nk...,nk->n...", v, (face == f) * wk) for f in range(6)], axis=1)


def fix_face_means(idx: np.ndarray, vals: np.ndarray, weights: np.ndarray, totals: np.ndarray,
                   resolution: int) -> np.ndarray:
    """Change each face's kept scaling coefficient (index f R^2) so that the sparse vectors
    ``idx``, ``vals`` (n, k[, C]) integrate per face to ``totals`` (n, 6[, C]) (see
    :func:`preserve_face_means`).  A face whose scaling coefficient is not among ``idx`` is
    left as it is.  Returns a new float64 array."""
    r2 = int(resolution) ** 2
    idx = np.asarray(idx, dtype=np.int64)
    v = np.array(vals, dtype=np.float64, copy=True)
    w = np.asarray(weights, dtype=np.float64)
    deficit = np.asarray(totals, dtype=np.float64) - face_integrals(idx, v, w, resolution)
    for f in range(6):
        if w[f * r2] == 0:
            continue
        rows, cols = np.nonzero(idx == f * r2)
        v[rows, cols] += deficit[rows, f] / w[f * r2]
    return v


def preserve_face_means(full: np.ndarray, idx: np.ndarray, vals: np.ndarray, weights: np.ndarray,
                        resolution: int) -> np.ndarray:
    """Mean-preserving truncation: ``vals`` (n, k[, C]) of the coefficients ``idx`` (n, k) kept
    out of ``full`` (n, 6 R^2[, C]) with each face's scaling coefficient (index f R^2) changed
    so that the kept terms integrate, per face and channel, to what all of them did.

    Dropping a 5/3 term changes the transport's integral (Haar details have none), so a
    truncated vector would answer a uniform environment wrong (2-3% on a slab, tests/test_slab.py);
    with this the uniform response is exact again for the price of a slightly larger L2
    error (3.08 -> 3.16% under park, docs/BENCHMARKS.md).  A face whose scaling coefficient
    was not kept is left as it is.  Returns a new float64 array.
    """
    r = int(resolution)
    f = np.asarray(full, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    totals = np.stack([np.einsum("ni...,i->n...", f[:, k * r * r:(k + 1) * r * r], w[k * r * r:(k + 1) * r * r])
                       for k in range(6)], axis=1)
    return fix_face_means(idx, vals, w, totals, r)
