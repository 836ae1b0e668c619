"""Irradiance transport vectors and their compression (wavelets, top-k, square-root quantisation).

A *sparse vector set* (:class:`bake.sparse.SparseVectors`, re-exported here) is stored
CSR-style; its layout is in :mod:`bake.sparse`.

The quantiser (:func:`quantise`) is a square-root compander: ``q = round(sqrt(|v| /
scale))`` with the sign of ``v`` and ``scale = peak / m^2`` (``m`` = 127 at 8 bits),
decoded as ``q |q| scale``.  Wavelet coefficients are heavy-tailed (a few large scaling
and coarse terms, many small details), and a uniform step of ``peak / m`` spends its
levels on the large ones: on ``teapot-small`` under ``park`` the uniform dithered
8-bit code of the paper adds ~2% to the relighting error, the square-root code ~0.8%
(``docs/BENCHMARKS.md``).  The decode stays one multiply per entry in the relight
kernels, and per-row linear, so the scales are applied once per vertex.
"""

from __future__ import annotations

import numpy as np

from .cubemap import texel_directions, texel_solid_angles
from .sparse import SparseVectors, decode, qmax
from .spherical import top_k_indices
from .transport_kernels import colour_gram, colour_project, pack_sparse_parallel
from .wavelet import transport_coefficients

__all__ = ["SparseVectors", "allocate_terms", "compress_transport", "concat_sparse", "decode", "factor_colour",
           "fresnel_transmittance", "irradiance_transport", "irradiance_weights", "pack_colour_factored",
           "pack_factored", "pack_sparse", "qmax", "quantise", "top_k"]


def fresnel_transmittance(eta: float, cos_i: np.ndarray) -> np.ndarray:
    """Unpolarised dielectric Fresnel transmittance from outside (index 1) into index ``eta``."""
    from .profiles import fresnel_transmittance as ft

    return ft(eta, cos_i)


def irradiance_weights(normals: np.ndarray, resolution: int, eta: float) -> np.ndarray:
    """Unshadowed irradiance transport per texel, F_t(eta, n.w) max(0, n.w) dw.

    normals : (N, 3) unit; returns (N, 6, R, R) float64 (E with V = 1).
    """
    d = texel_directions(resolution)
    dw = texel_solid_angles(resolution)
    cos = np.einsum("nk,fijk->nfij", np.asarray(normals, dtype=np.float64), d)
    cos = np.maximum(cos, 0.0)
    return fresnel_transmittance(eta, cos) * cos * dw


def irradiance_transport(visibility: np.ndarray, normals: np.ndarray, eta: float) -> np.ndarray:
    """E(x_i, w_j) = F_t(eta, w_j) V(x_i, w_j) max(0, n_i . w_j) dw_j (paper eq. 8).

    visibility : (N, 6, R, R) bool; normals : (N, 3) unit.  Returns (N, 6, R, R) float64.
    """
    r = visibility.shape[-1]
    return irradiance_weights(normals, r, eta) * visibility


def quantise(values: np.ndarray, bits: int, rng: np.random.Generator | None) -> tuple[np.ndarray, np.ndarray]:
    """Square-root quantisation with one scale per row (per channel).

    values : (n, k) or (n, k, C) float.  Returns q (int8, same shape) and scale
    (n,) or (n, C) float32 with ``scale = peak / m^2``, value ``q |q| scale``.
    Without dither (``rng=None``, the default of the bake) ``|sqrt(|v| / scale) - |q||
    <= 1/2``, so ``|q |q| scale - v| <= sqrt(|v| scale) + scale / 4``: the error grows
    with the coefficient, fine steps near zero.  With ``rng`` the rounding is
    stochastic between the two neighbouring levels ``a^2 <= |v| / scale < (a + 1)^2``
    (up with probability ``(|v| / scale - a^2) / (2a + 1)``), so the decoded value is
    unbiased (the paper's dithered rounding, for this code); then ``|q|`` is within one
    of ``sqrt(|v| / scale)``.
    """
    m = qmax(bits)
    v = np.asarray(values, dtype=np.float64)
    peak = np.abs(v).max(axis=1)
    scale = (peak / (m * m)).astype(np.float32)
    safe = np.where(scale > 0, scale, 1.0).astype(np.float64)
    t2 = np.abs(v) * (1.0 / safe)[:, None]  # as bake.transport_kernels.encode_sqrt
    if rng is None:
        q = np.rint(np.sqrt(t2))
    else:
        a = np.floor(np.sqrt(t2))
        up = rng.uniform(-0.5, 0.5, size=t2.shape) + 0.5 < (t2 - a * a) / (2.0 * a + 1.0)
        q = a + up
    q = np.sign(v) * np.clip(q, 0, m)
    return q.astype(np.int8), scale


def top_k(coeffs: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices (sorted ascending) and values of the ``k`` largest-magnitude entries per row
    (:func:`bake.spherical.top_k_select`: ties to the lower index).

    coeffs : (n, D) or (n, D, C); magnitude is the sum of squares over channels.
    Returns idx (n, k) int64 and vals (n, k) or (n, k, C).
    """
    mag = coeffs * coeffs if coeffs.ndim == 2 else (coeffs * coeffs).sum(axis=2)
    idx = top_k_indices(mag, k)
    vals = np.take_along_axis(coeffs, idx if coeffs.ndim == 2 else idx[:, :, None], axis=1)
    return idx, vals


def pack_sparse(idx: np.ndarray, vals: np.ndarray, bits: int, size: int,
                rng: np.random.Generator | None) -> SparseVectors:
    """Quantise ``vals`` (n, k[, C]) and drop entries that quantise to zero in every channel."""
    q, scale = quantise(vals, bits, rng)
    keep = q != 0 if q.ndim == 2 else np.any(q != 0, axis=2)
    counts = keep.sum(axis=1)
    offsets = np.zeros(len(idx) + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    return SparseVectors(offsets, idx[keep].astype(np.uint16), q[keep], scale, bits, size)


def factor_colour(vals: np.ndarray, groups: int, with_error: bool = False):
    """Rank-1 colour factorisation per row and group: vals[r, e, 3g + ch] ~ a[r, e, g] * c[r, g, ch].

    vals (n, k, 3 groups) float.  ``c[r, g]`` is the dominant right singular vector of
    the (k, 3) block of row r and group g (unit length, sign chosen so that its sum is
    >= 0) and ``a = vals . c`` the projection, which is the best rank-1 fit in L2.
    Returns a (n, k, groups) float64 and c (n, groups, 3) float64; with ``with_error``
    also the fit's squared residual and the values' squared sum per channel, (3,) each,
    summed over rows, entries and groups (from the Gram matrices: the residual of
    channel ch is G[ch, ch] - lambda c[ch]^2).
    """
    v = np.ascontiguousarray(vals)  # the kernels accumulate in float64 whatever the input type
    n, k, cols = v.shape
    if cols != 3 * groups:
        raise ValueError(f"expected {3 * groups} columns (groups x RGB), got {cols}")
    gram = colour_gram(v, groups)             # (n, groups, 3, 3)
    lam, vec = np.linalg.eigh(gram)           # ascending eigenvalues
    c = vec[..., :, -1]                        # (n, groups, 3)
    c = np.where(c.sum(axis=-1, keepdims=True) < 0, -c, c)
    zero = ~np.any(gram.reshape(n, groups, 9) != 0, axis=-1)
    c[zero] = 1.0 / np.sqrt(3.0)
    a = colour_project(v, np.ascontiguousarray(c))
    if not with_error:
        return a, c
    diag = np.einsum("ngcc->ngc", gram)
    res = np.maximum(diag - lam[..., -1:] * c * c, 0.0).sum(axis=(0, 1))
    return a, c, res, diag.sum(axis=(0, 1))


def pack_colour_factored(idx: np.ndarray, vals: np.ndarray, bits: int, size: int,
                         seed: int | None) -> SparseVectors:
    """Pack (n, k, 3G) RGB vectors whose colour is (nearly) constant per row and group.

    One colourless code per entry and group (:func:`factor_colour`), quantised like
    :func:`pack_sparse`; the colour goes into the scales, (n, 3G).  Storage and the
    run-time reads fall by 3x; the rank-1 colour fit is the only extra approximation
    (0.17% relative L2 on the paper teapot's single scattering, docs/BENCHMARKS.md; the
    bake checks it per channel and keeps RGB codes where it is worse, bake.single).
    """
    v = np.asarray(vals)
    a, colour = factor_colour(v, v.shape[2] // 3)
    return pack_factored(idx, a, colour, bits, size, seed)


def pack_factored(idx: np.ndarray, a: np.ndarray, colour: np.ndarray, bits: int, size: int,
                  seed: int | None) -> SparseVectors:
    """Pack the factors of :func:`factor_colour`: codes of ``a`` (n, k, G), scales x ``colour``."""
    sv = pack_sparse_parallel(idx, a, bits, size, seed)
    scale = (sv.scale[:, :, None] * colour).reshape(len(colour), 3 * colour.shape[1]).astype(np.float32)
    return SparseVectors(sv.offsets, sv.index, sv.q, scale, bits, size)


def concat_sparse(parts: list[SparseVectors]) -> SparseVectors:
    """Concatenate row blocks."""
    if not parts:
        raise ValueError("nothing to concatenate")
    offs = [parts[0].offsets]
    base = parts[0].offsets[-1]
    for p in parts[1:]:
        offs.append(p.offsets[1:] + base)
        base += p.offsets[-1]
    return SparseVectors(np.concatenate(offs), np.concatenate([p.index for p in parts]),
                         np.concatenate([p.q for p in parts]),
                         np.concatenate([p.scale for p in parts]), parts[0].bits, parts[0].size)


def compress_transport(e: np.ndarray, terms: int, bits: int, rng: np.random.Generator | None,
                       wavelet: str = "cdf53") -> SparseVectors:
    """Wavelet-transform per face (bake.wavelet), keep the ``terms`` largest coefficients,
    quantise, drop zeros.

    e : (n, 6, R, R) transport in the texel basis.  Returns a colourless SparseVectors.
    """
    c = transport_coefficients(e, wavelet).reshape(len(e), -1)
    idx, vals = top_k(c, terms)
    return pack_sparse(idx, vals, bits, c.shape[1], rng)


def allocate_terms(count: np.ndarray, vals: np.ndarray, terms: int, min_terms: int) -> np.ndarray:
    """Adaptive per-vertex truncation with a global budget of ``terms`` coefficients per row on average.

    count (n,) valid candidates per row; vals (n, k) or (n, k, C) candidate values,
    each row sorted by nothing in particular, entries past ``count`` ignored.
    Keeps the ``n * terms`` candidates of largest energy (sum of squares over
    channels) over *all* rows together, but never fewer than ``min_terms`` (or
    ``count``) per row: rows with detailed transport (visibility edges, close
    occluders) get more coefficients, smooth rows fewer.  For the relative L2
    error over rows of any lighting this is the best split of a fixed budget
    under the per-coefficient energy model that per-row top-k also relies on.
    Returns a boolean keep mask (n, k).
    """
    v = np.asarray(vals)
    e = (v * v if v.ndim == 2 else np.einsum("nkc,nkc->nk", v, v)).astype(np.float32)
    n, k = e.shape
    valid = np.arange(k)[None, :] < np.asarray(count)[:, None]
    e = np.where(valid, e, np.float32(-1.0))
    if min_terms <= 0:
        forced = np.zeros_like(valid)
    elif min_terms >= k:
        forced = valid
    else:  # each row's min_terms largest (ties may add a few)
        row_thr = -np.partition(-e, min_terms - 1, axis=1)[:, min_terms - 1]
        forced = valid & (e >= np.maximum(row_thr, 0.0)[:, None])
    budget = max(0, int(n) * int(terms) - int(forced.sum()))
    rest = np.where(valid & ~forced, e, np.float32(-1.0)).ravel()
    avail = int((rest >= 0).sum())
    if budget >= avail:
        return valid
    if budget == 0:
        return forced
    thr = np.partition(rest, rest.size - budget)[rest.size - budget]
    keep = forced | (valid & (e > thr))
    # ties at the threshold: take them in order until the budget is met
    short = budget - int((valid & ~forced & (e > thr)).sum())
    if short > 0:
        ties = np.flatnonzero((valid & ~forced & (e == thr)).ravel())[:short]
        keep.ravel()[ties] = True
    return keep
