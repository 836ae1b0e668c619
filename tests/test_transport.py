"""Irradiance transport and its compression: Haar top-k, square-root quantisation, zero dropping."""

import numpy as np
import pytest

from translume.bake.haar import haar2d
from translume.bake.transport import (compress_transport, concat_sparse, decode, irradiance_transport,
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
    m = qmax(bits)
    q0, s0 = quantise(v, bits, None)
    s = s0[:, None, :].astype(np.float64)
    got = decode(q0) * s
    # rounding in the square-root domain: |sqrt(|v|/s) - |q|| <= 1/2
    assert np.all(np.abs(got - v) <= np.sqrt(np.abs(v) * s) + 0.25 * s + 1e-6 * np.abs(v))
    assert np.abs(q0).max() == m and np.all(np.sign(q0) * np.sign(v) >= 0)
    np.testing.assert_allclose(s0, np.abs(v).max(axis=1) / m**2, rtol=1e-6)
    # dithered: |q| is one of the two levels around sqrt(|v|/s), the decoded value unbiased
    q, scale = quantise(v, bits, rng)
    s = scale[:, None, :].astype(np.float64)
    t = np.sqrt(np.abs(v) / s)
    assert np.all((np.abs(q) == np.floor(t)) | (np.abs(q) == np.floor(t) + 1) | (np.abs(q) == m))
    err = (decode(q) * s - v) / (s * (2 * np.floor(t) + 1))  # in units of the local level gap
    assert np.abs(err).max() <= 1 + 1e-5
    assert abs(err.mean()) < 0.01 and np.abs(err).mean() > 0.1  # unbiased, yet really dithered


def test_square_root_code_round_trips_its_levels_and_beats_a_uniform_step():
    rng = np.random.default_rng(4)
    # values exactly on the code's levels decode exactly
    levels = rng.integers(-127, 128, size=(50, 40)).astype(np.float64)
    levels[:, 0] = 127
    scale = rng.uniform(0.1, 3, size=(50, 1))
    v = levels * np.abs(levels) * scale
    q, s = quantise(v, 8, None)
    np.testing.assert_array_equal(q, levels)
    np.testing.assert_allclose(decode(q) * s[:, None], v, rtol=1e-6)
    # heavy-tailed coefficients (Laplacian, like Haar details): lower squared error than
    # the uniform dithered code with step peak / 127 (an independent 3-line version)
    x = rng.laplace(size=(400, 128)) * np.exp(-np.arange(128) / 20.0)
    qs, ss = quantise(x, 8, None)
    err_sqrt = np.sum((decode(qs) * ss[:, None] - x) ** 2)
    step = np.abs(x).max(axis=1, keepdims=True) / 127
    uni = np.clip(np.rint(x / step + rng.uniform(-0.5, 0.5, x.shape)), -127, 127) * step
    assert err_sqrt < 0.5 * np.sum((uni - x) ** 2)


def test_top_k_keeps_largest():
    rng = np.random.default_rng(5)
    c = rng.normal(size=(10, 100))
    idx, vals = top_k(c, 7)
    for i in range(10):
        ref = set(np.argsort(-np.abs(c[i]))[:7])
        assert set(idx[i]) == ref
        assert np.all(np.diff(idx[i]) > 0)
        assert np.allclose(vals[i], c[i, idx[i]])
    ties = np.round(c * 2) / 2  # many equal magnitudes: the lower index wins
    idx, _ = top_k(ties, 9)
    want = np.sort(np.argsort(-(ties * ties), axis=1, kind="stable")[:, :9], axis=1)
    np.testing.assert_array_equal(idx, want)


def test_compress_roundtrip_and_zero_dropping():
    rng = np.random.default_rng(7)
    e = rng.uniform(size=(5, 6, 8, 8)) * (rng.uniform(size=(5, 6, 8, 8)) > 0.5)
    sv = compress_transport(e, terms=384, bits=8, rng=None, wavelet="haar")  # all terms kept
    dense = sv.dense()
    ref = haar2d(e).reshape(5, -1)
    step = (np.abs(ref).max(axis=1) / 127**2)[:, None]
    assert np.all(np.abs(dense - ref) <= np.sqrt(np.abs(ref) * step) + 0.25 * step + 1e-6 * np.abs(ref))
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
    from translume.bake.transport_kernels import compress_visibility

    rng = np.random.default_rng(11)
    n = rng.normal(size=(40, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    vis = rng.uniform(size=(40, 6, 16, 16)) > 0.3
    for eta, wavelet in ((1.0, "haar"), (1.3, "haar"), (1.3, "cdf53")):
        e = irradiance_transport(vis, n, eta)
        ref = compress_transport(e, 64, 8, None, wavelet).dense()
        got = compress_visibility(vis, n, eta, 64, 8, None, wavelet).dense()
        step = np.abs(ref).max(axis=1, keepdims=True) / 127**2
        # identical selection and quantisation up to float rounding at the threshold
        assert np.mean(np.abs(got - ref) <= step * 1e-3 + 1e-12) > 0.999


def test_parallel_pack_matches_reference_and_bound():
    from translume.bake.transport import pack_sparse
    from translume.bake.transport_kernels import pack_sparse_parallel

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
    # dithered: the decoded value lies on one of the two levels around it, unbiased
    sc = np.broadcast_to(d.scale[:, None, :], vals.shape).astype(np.float64)
    got = d.dense()[np.arange(n)[:, None], idx]
    safe = np.where(sc > 0, sc, 1.0)
    gap = safe * (2 * np.floor(np.sqrt(np.abs(vals) / safe)) + 1)
    err = (got - vals)[sc > 0] / gap[sc > 0]
    assert np.abs(err).max() <= 1 + 1e-4
    assert abs(err.mean()) < 0.01 and np.abs(err).mean() > 0.1
    # colourless (n, k) input keeps its shape conventions
    c = pack_sparse_parallel(idx, vals[:, :, 0], 8, 6144, None)
    ref = pack_sparse(idx, vals[:, :, 0], 8, 6144, None)
    assert np.array_equal(c.q, ref.q) and c.scale.shape == (n,)


def test_adaptive_allocation_budget_floor_and_optimality():
    from translume.bake.transport import allocate_terms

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


def test_colour_factored_pack_is_the_best_rank_one_colour_fit():
    from translume.bake.transport import factor_colour, pack_colour_factored

    rng = np.random.default_rng(21)
    n, k, G = 60, 24, 4
    idx = np.sort(np.argsort(rng.random((n, 6144)), axis=1)[:, :k], axis=1)
    a = rng.laplace(size=(n, k, G))
    colour = rng.uniform(0.1, 1.0, size=(n, G, 3))
    exact = np.einsum("nkg,ngc->nkgc", a, colour).reshape(n, k, 3 * G)
    # exactly rank-1 colour: the factorisation reproduces it to float precision
    fa, fc = factor_colour(exact, G)
    np.testing.assert_allclose(np.einsum("nkg,ngc->nkgc", fa, fc).reshape(n, k, -1), exact, atol=1e-12)
    assert np.all(fc.sum(axis=-1) > 0)
    sv = pack_colour_factored(idx, exact, 8, 6144, None)
    assert sv.factored and sv.q.shape == (sv.nnz, G) and sv.scale.shape == (n, 3 * G)
    got = sv.dense()[np.arange(n)[:, None], idx]  # (n, k, 3G)
    peak = np.abs(fa).max(axis=1)[:, None, :, None] * fc[:, None]  # per-row bound of the code's error
    bound = np.sqrt(np.abs(exact).reshape(n, k, G, 3) * peak / 127**2) + peak / (4 * 127**2)
    assert np.all(np.abs(got - exact).reshape(n, k, G, 3) <= bound * (1 + 1e-5) + 1e-12)
    # colour varying along the vector: the stored values are the best rank-1 fit (SVD per row and group)
    noisy = exact * rng.uniform(0.7, 1.3, size=exact.shape)
    fa, fc, res, tot = factor_colour(noisy, G, with_error=True)
    fit = np.einsum("nkg,ngc->nkgc", fa, fc)
    d = (noisy.reshape(n, k, G, 3) - fit)
    np.testing.assert_allclose(res, (d ** 2).sum(axis=(0, 1, 2)), rtol=1e-8)
    np.testing.assert_allclose(tot, (noisy ** 2).reshape(n, k, G, 3).sum(axis=(0, 1, 2)), rtol=1e-12)
    for r in range(0, n, 7):
        for g in range(G):
            m = noisy[r].reshape(k, G, 3)[:, g]
            u, s_, vt = np.linalg.svd(m)
            np.testing.assert_allclose(fit[r, :, g], s_[0] * np.outer(u[:, 0], vt[0]), atol=1e-9)
