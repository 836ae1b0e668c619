"""Irradiance transport and its compression: Haar top-k, dithered quantisation, zero dropping."""

import numpy as np
import pytest

from bake.haar import haar2d
from bake.transport import (compress_transport, concat_sparse, irradiance_transport,
                            irradiance_weights, pack_sparse, qmax, quantise, top_k)


def test_unshadowed_irradiance_integrates_to_pi():
    # sum_j max(0, n.w_j) dw_j over the cube approximates the cosine integral pi
    rng = np.random.default_rng(0)
    n = rng.normal(size=(50, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    e = irradiance_weights(n, 32, eta=1.0)
    np.testing.assert_allclose(e.sum(axis=(1, 2, 3)), np.pi, rtol=2e-3)


def test_fresnel_reduces_irradiance():
    n = np.array([[0.0, 1.0, 0.0]])
    e1 = irradiance_weights(n, 16, 1.0).sum()
    e13 = irradiance_weights(n, 16, 1.3).sum()
    # hemispherical average transmittance for eta=1.3 is 1 - F_dr-ish (about 0.9)
    assert 0.85 < e13 / e1 < 0.95


def test_visibility_masks_transport():
    n = np.array([[0.0, 1.0, 0.0]])
    vis = np.zeros((1, 6, 8, 8), dtype=bool)
    vis[0, 2] = True  # only +Y face visible
    e = irradiance_transport(vis, n, 1.0)
    assert e[0, 2].sum() > 0 and e.sum() == e[0, 2].sum()


@pytest.mark.parametrize("bits", [6, 7, 8])
def test_quantisation_error_within_bound(bits):
    rng = np.random.default_rng(bits)
    v = rng.normal(size=(200, 64, 3)) * rng.uniform(0.01, 10, size=(200, 1, 1))
    q, scale = quantise(v, bits, rng)
    err = np.abs(q * scale[:, None, :] - v)
    assert np.all(err <= scale[:, None, :] * (1 + 1e-6))  # dithered: at most one step
    assert np.abs(q).max() <= qmax(bits)
    q0, s0 = quantise(v, bits, None)
    assert np.all(np.abs(q0 * s0[:, None, :] - v) <= 0.5 * s0[:, None, :] * (1 + 1e-6))
    # dither is unbiased: the mean error over many entries is far below one step
    rel = (q * scale[:, None, :] - v) / scale[:, None, :]
    assert abs(rel.mean()) < 0.02


def test_top_k_keeps_largest():
    rng = np.random.default_rng(5)
    c = rng.normal(size=(10, 100))
    idx, vals = top_k(c, 7)
    for i in range(10):
        ref = set(np.argsort(-np.abs(c[i]))[:7])
        assert set(idx[i]) == ref
        assert np.all(np.diff(idx[i]) > 0)
        assert np.allclose(vals[i], c[i, idx[i]])


def test_compress_roundtrip_and_zero_dropping():
    rng = np.random.default_rng(7)
    e = rng.uniform(size=(5, 6, 8, 8)) * (rng.uniform(size=(5, 6, 8, 8)) > 0.5)
    sv = compress_transport(e, terms=384, bits=8, rng=None)  # all terms kept
    dense = sv.dense()
    ref = haar2d(e).reshape(5, -1)
    step = np.abs(ref).max(axis=1) / 127
    assert np.all(np.abs(dense - ref) <= 0.5 * step[:, None] + 1e-12)
    assert sv.nnz < ref.size  # zeros were dropped
    assert np.all(sv.q != 0)


def test_pack_and_concat():
    rng = np.random.default_rng(9)
    idx = np.sort(rng.choice(50, size=(4, 6), replace=False), axis=1)
    vals = rng.normal(size=(4, 6, 3))
    a = pack_sparse(idx[:2], vals[:2], 8, 50, None)
    b = pack_sparse(idx[2:], vals[2:], 8, 50, None)
    c = concat_sparse([a, b])
    whole = pack_sparse(idx, vals, 8, 50, None)
    assert np.array_equal(c.offsets, whole.offsets)
    assert np.allclose(c.dense(), whole.dense())
    assert c.dense().shape == (4, 50, 3)


def test_numba_compression_matches_numpy_reference():
    from bake.transport_kernels import compress_visibility

    rng = np.random.default_rng(11)
    n = rng.normal(size=(40, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    vis = rng.uniform(size=(40, 6, 16, 16)) > 0.3
    for eta in (1.0, 1.3):
        e = irradiance_transport(vis, n, eta)
        ref = compress_transport(e, 64, 8, None).dense()
        got = compress_visibility(vis, n, eta, 64, 8, None).dense()
        step = np.abs(ref).max(axis=1, keepdims=True) / 127
        # identical selection and quantisation up to float rounding at the threshold
        assert np.mean(np.abs(got - ref) <= step * 1e-3 + 1e-12) > 0.999


def test_parallel_pack_matches_reference_and_bound():
    from bake.transport import pack_sparse
    from bake.transport_kernels import pack_sparse_parallel

    rng = np.random.default_rng(11)
    n, k = 400, 64
    idx = np.sort(np.argsort(rng.random((n, 6144)), axis=1)[:, :k], axis=1)  # distinct per row
    vals = rng.standard_normal((n, k, 3)) * np.exp(-np.arange(k) / 10.0)[None, :, None]
    vals[5] = 0.0  # an all-zero row stays empty
    a = pack_sparse(idx, vals, 8, 6144, None)
    b = pack_sparse_parallel(idx, vals, 8, 6144, None)
    for f in ("offsets", "index", "q", "scale"):
        assert np.array_equal(getattr(a, f), getattr(b, f)), f
    d = pack_sparse_parallel(idx, vals, 7, 6144, seed=3)
    assert d.offsets[6] == d.offsets[5]
    dense = np.zeros((n, 6144, 3))
    for r in range(n):
        dense[r, idx[r]] = vals[r]
    err = np.abs(d.dense() - dense)
    assert np.all(err <= d.scale[:, None, :] * (1 + 1e-6) + 1e-12)
    # dithered rounding is unbiased: the mean signed error is tiny compared with one step
    nz = np.abs(vals) > 0
    signed = (d.dense()[np.arange(n)[:, None], idx] - vals)[nz] / np.broadcast_to(d.scale[:, None, :], vals.shape)[nz]
    assert abs(signed.mean()) < 0.02
    # colourless (n, k) input keeps its shape conventions
    c = pack_sparse_parallel(idx, vals[:, :, 0], 8, 6144, None)
    ref = pack_sparse(idx, vals[:, :, 0], 8, 6144, None)
    assert np.array_equal(c.q, ref.q) and c.scale.shape == (n,)


def test_adaptive_allocation_budget_floor_and_optimality():
    from bake.transport import allocate_terms

    rng = np.random.default_rng(4)
    n, k, terms, floor = 300, 64, 32, 8
    # rows of very different complexity: decay rates from fast (smooth) to slow (detailed)
    decay = rng.uniform(2.0, 40.0, size=n)
    vals = rng.standard_normal((n, k, 3)) * np.exp(-np.arange(k)[None, :] / decay[:, None])[:, :, None]
    count = np.full(n, k)
    count[:10] = 5  # a few rows with fewer candidates than the floor
    keep = allocate_terms(count, vals, terms, floor)
    per_row = keep.sum(axis=1)
    assert per_row.sum() <= n * terms and per_row.sum() >= n * terms - 3
    assert np.all(per_row[:10] == 5) and not keep[:10, 5:].any()
    assert np.all(per_row >= np.minimum(floor, count))
    assert per_row.max() > terms and per_row[10:].min() < terms  # it really redistributes
    energy = (vals ** 2).sum(axis=2)
    valid = np.arange(k)[None, :] < count[:, None]
    # every dropped non-forced candidate is no larger than every kept non-forced one
    forced = np.zeros_like(keep)
    for r in range(n):
        top = np.argsort(-np.where(valid[r], energy[r], -1))[:floor]
        forced[r, top[valid[r, top]]] = True
    free_kept = energy[keep & ~forced]
    free_dropped = energy[valid & ~keep]
    assert free_dropped.max() <= free_kept.min() + 1e-12
    # and it keeps at least as much energy as the per-row top-k with the same budget
    fixed = np.zeros_like(keep)
    for r in range(n):
        top = np.argsort(-np.where(valid[r], energy[r], -1))[:terms]
        fixed[r, top[valid[r, top]]] = True
    assert energy[keep].sum() >= energy[fixed].sum() - 1e-9
