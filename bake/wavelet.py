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
         ``S_i`` are piecewise linear (the coarse ones hats), and its analysis wavelets have
         two vanishing moments, so a smooth lobe such as F_t max(0, n.w) dw needs far
         fewer coefficients than with Haar's piecewise constants: on ``teapot-small``
         under ``park`` 128 terms give 3.2% against 7.1% (brute-force reference,
         docs/BENCHMARKS.md).

         Two changes of basis make it behave like Haar where Haar is right.  At the face
         borders the symmetric extension leaves synthesis functions with a non-zero texel
         sum, so dropping one would change the transport's integral (a uniform sky would
         light a truncated vector wrongly, by 2-3% on a slab) and a constant sky would need
         ~1,300 lighting terms.  So each ``U_i = S_i / w_i`` (``w_i = |S_i|``) except the
         scaling function ``U_0`` gets ``rho_i U_0`` subtracted, ``rho_i`` = sum U_i /
         sum U_0, and is normalised again: ``B_i = (U_i - rho_i U_0) / n_i``, ``B_0 = U_0``.
         Every ``B_i`` but ``B_0`` sums to zero, every ``|B_i| = 1``.  Coefficients:
         ``c = w * (A x)`` (``A`` the analysis), ``c_0 += sum_i rho_i c_i``, ``c *= n``.
         The lighting vector is ``l_i = <B_i, L>`` (a transposed lifting,
         :func:`cdf53_lighting_faces`),
         so ``<c, l> = <x, L>`` exactly: radiance is still one sparse dot product; a
         constant sky is the six scaling terms, and any cut keeps each face's integral
         as long as its scaling term stays.  The basis is not orthogonal; ``|c_i|`` is the
         L2 size of the term it stands for, so the largest-magnitude cuts stay meaningful.

A 16 x 16 table maps onto the coarse levels of the 32 x 32 basis only in Haar
(:func:`bake.haar.coarse_to_fine_index`): single scattering and the baseline stay Haar.

Both the numpy transforms (the references) and the numba face kernels of the 5/3
(:func:`cdf53_face_inplace` for the bake's ``bake.transport_kernels``,
:func:`cdf53_lighting_faces` for the lighting) live here; the Haar kernels are
``bake.spherical``'s.  Imports go one way: ``bake.transport_kernels`` -> this module ->
``bake.haar``, ``bake.spherical``.
"""

from __future__ import annotations

from functools import lru_cache

import numba as nb
import numpy as np

from .haar import haar2d, ihaar2d
from .spherical import haar_faces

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


#: Largest face resolution of the 5/3 basis (its per-coefficient tables take R^2
#: inverse transforms of O(R^2) each to build; the relight engine uses R = 32).
MAX_CDF53_RESOLUTION = 64


@lru_cache(maxsize=4)
def cdf53_tables(resolution: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(w, rho, n), each (R, R) float64 (the module docstring): w_i = |S_i|, rho_i = sum U_i /
    sum U_0 (0 for i = 0) and n_i = |U_i - rho_i U_0| = sqrt(1 - rho_i^2), since U_0 = S_0 / w_0
    is the constant 1 / R and so <U_i, U_0> = sum U_i / R = rho_i."""
    r = int(resolution)
    if r > MAX_CDF53_RESOLUTION:
        raise ValueError(f"the 5/3 basis supports face resolutions up to {MAX_CDF53_RESOLUTION}, got {r}; "
                         "use --wavelet haar")
    w = np.empty(r * r)
    mass = np.empty(r * r)
    for lo in range(0, r * r, 256):  # batches of unit coefficients: memory O(256 R^2)
        hi = min(r * r, lo + 256)
        unit = np.zeros((hi - lo, r * r))
        unit[np.arange(hi - lo), np.arange(lo, hi)] = 1.0
        synth = icdf53_2d(unit.reshape(-1, r, r)).reshape(hi - lo, -1)
        w[lo:hi] = np.linalg.norm(synth, axis=1)
        mass[lo:hi] = synth.sum(axis=1)
    rho = mass / w / r
    rho[0] = 0.0
    norm = np.sqrt(np.maximum(1.0 - rho * rho, 0.0))
    out = tuple(a.reshape(r, r) for a in (w, rho, norm))
    for a in out:
        a.setflags(write=False)
    return out


def cdf53_basis(resolution: int) -> np.ndarray:
    """(R^2, R^2) float64, row i the basis function B_i over one face's texels, built directly
    from the synthesis functions (for tests and :func:`lighting_coefficients_dense`)."""
    r = int(resolution)
    synth = icdf53_2d(np.eye(r * r).reshape(r * r, r, r)).reshape(r * r, r * r)
    unit = synth / np.linalg.norm(synth, axis=1)[:, None]
    rho = unit.sum(axis=1) / unit[0].sum()
    rho[0] = 0.0
    zero_sum = unit - rho[:, None] * unit[0][None, :]
    return zero_sum / np.linalg.norm(zero_sum, axis=1)[:, None]


def synthesis_norms(resolution: int) -> np.ndarray:
    """(R, R) float64: L2 norm of the 5/3 synthesis function of each coefficient."""
    return cdf53_tables(resolution)[0]


def dc_ratios(resolution: int) -> np.ndarray:
    """(R, R) float64: rho_i, the texel sum of S_i / w_i over that of the scaling function
    (0 at the scaling coefficient itself)."""
    return cdf53_tables(resolution)[1]


def basis_norms(resolution: int) -> np.ndarray:
    """(R, R) float64: norms of S_i / w_i - rho_i S_0 / w_0 (1 at the scaling coefficient)."""
    return cdf53_tables(resolution)[2]


def transport_coefficients(cube: np.ndarray, wavelet: str) -> np.ndarray:
    """Transport cubes (..., 6, R, R) -> basis coefficients (..., 6 R^2) float64."""
    check_wavelet(wavelet)
    x = np.asarray(cube)
    if x.ndim < 3 or x.shape[-3] != 6:
        raise ValueError(f"expected (..., 6, R, R), got {x.shape}")
    if wavelet == "haar":
        c = haar2d(x)
    else:
        r = x.shape[-1]
        c = cdf53_2d(x) * synthesis_norms(r)
        c[..., 0, 0] += np.einsum("...ij,ij->...", c, dc_ratios(r))
        c *= basis_norms(r)
    return c.reshape(*x.shape[:-3], -1)


def transport_from_coefficients(coeffs: np.ndarray, wavelet: str, resolution: int) -> np.ndarray:
    """Inverse of :func:`transport_coefficients`: (..., 6 R^2) -> (..., 6, R, R)."""
    check_wavelet(wavelet)
    r = int(resolution)
    c = np.asarray(coeffs, dtype=np.float64).reshape(*np.shape(coeffs)[:-1], 6, r, r)
    if wavelet == "haar":
        return ihaar2d(c)
    c = c / basis_norms(r)
    c[..., 0, 0] -= np.einsum("...ij,ij->...", c, dc_ratios(r))
    return icdf53_2d(c / synthesis_norms(r))


def lighting_coefficients(cube: np.ndarray, wavelet: str) -> np.ndarray:
    """Lighting cube (6, R, R, C) radiance -> (6 R^2, C) float64 coefficients ``l`` with
    ``<transport_coefficients(x), l> = sum over texels of x L``: for ``cdf53`` the inner
    products l_i = <B_i, L> with the basis functions (module docstring)."""
    check_wavelet(wavelet)
    cube = np.asarray(cube, dtype=np.float64)
    if cube.ndim != 4 or cube.shape[0] != 6:
        raise ValueError(f"expected a (6, R, R, C) lighting cube, got {cube.shape}")
    r, ch = cube.shape[1], cube.shape[3]
    if r & (r - 1):
        raise ValueError(f"cube faces must be a power of two, got {r}")
    faces = np.array(np.moveaxis(cube, -1, 1), copy=True, order="C").reshape(6 * ch, r, r)  # (6 C, R, R), own copy
    if wavelet == "haar":  # orthonormal: the lighting vector is the same transform (bake.haar.haar2d)
        haar_faces(faces.reshape(6 * ch, r, r, 1), False)
    else:
        cdf53_lighting_faces(faces, np.ascontiguousarray(synthesis_norms(r)), np.ascontiguousarray(dc_ratios(r)),
                             np.ascontiguousarray(basis_norms(r)))
    return np.moveaxis(faces.reshape(6, ch, r * r), 1, -1).reshape(6 * r * r, ch)


def lighting_coefficients_dense(cube: np.ndarray) -> np.ndarray:
    """:func:`lighting_coefficients` for ``cdf53`` from the explicit basis functions
    (:func:`cdf53_basis`: a second, matrix implementation of the transposed lifting; for tests)."""
    cube = np.asarray(cube, dtype=np.float64)
    r, ch = cube.shape[1], cube.shape[3]
    op = cdf53_basis(r)
    return np.einsum("ij,fjc->fic", op, cube.reshape(6, r * r, ch)).reshape(6 * r * r, ch)


# ----------------------------------------------------------------------------- numba kernels

@nb.njit(cache=True, inline="always")
def _lift53_line(x, n, buf):
    """One forward 5/3 step (:func:`_lift53`) of x[:n] in place, buf (>= n) scratch."""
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


@nb.njit(cache=True, inline="always")
def _lines53(face, s, line, buf, dual):
    """One 1D 5/3 step along the columns of each row of ``face[:s, :s]`` (a view: pass
    ``face.T`` for the rows of each column): :func:`_lift53_line` or, with ``dual``,
    :func:`_dual_line`."""
    for i in range(s):
        for j in range(s):
            line[j] = face[i, j]
        if dual:
            _dual_line(line, s, buf)
        else:
            _lift53_line(line, s, buf)
        for j in range(s):
            face[i, j] = line[j]


@nb.njit(cache=True)
def _pyramid53(face, line, buf, dual):
    """The 5/3 pyramid of one (R, R) face in place: at every level a 1D step along the columns
    of each row, then along the rows of each column, of the top-left s x s block; the forward
    analysis (:func:`_lift53_line`) or, with ``dual``, the transposed synthesis
    (:func:`_dual_line`, which gives the lighting side).  ``line``, ``buf``: (R,) scratch."""
    s = face.shape[0]
    while s > 1:
        _lines53(face, s, line, buf, dual)
        _lines53(face.T, s, line, buf, dual)
        s //= 2


@nb.njit(cache=True)
def cdf53_face_inplace(face: np.ndarray, weights: np.ndarray, ratio: np.ndarray, norms: np.ndarray,
                       line: np.ndarray, buf: np.ndarray) -> None:
    """Forward 5/3 pyramid of one (R, R) float64 face in place, times the synthesis norms
    ``weights`` (R, R); the scaling coefficient takes ``sum ratio * c`` of the others and
    all are then scaled by ``norms`` (:func:`dc_ratios`, :func:`basis_norms`):
    :func:`transport_coefficients` for one face.  ``line`` and ``buf`` are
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
    minus ``ratio`` times the scaling term, / norms, so face i holds <B_i, L> (module
    docstring; :func:`lighting_coefficients`)."""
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
