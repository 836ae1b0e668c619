"""Transport bases (bake.wavelet): LeGall 5/3 against analytic properties and a second implementation."""

import numpy as np
import pytest

from translume.bake.wavelet import (WAVELETS, cdf53_2d, icdf53_2d, lighting_coefficients, lighting_coefficients_dense,
                          synthesis_norms, transport_coefficients, transport_from_coefficients)

R = 32


def _random_cubes(n, seed=0, r=R):
    return np.random.default_rng(seed).normal(size=(n, 6, r, r))


@pytest.mark.parametrize("wavelet", WAVELETS)
def test_round_trip_and_duality(wavelet):
    """Perfect reconstruction, and <coefficients(x), lighting(L)> = sum over texels x L for any x, L."""
    x = _random_cubes(3, 1)
    c = transport_coefficients(x, wavelet)
    assert c.shape == (3, 6 * R * R)
    np.testing.assert_allclose(transport_from_coefficients(c, wavelet, R), x, atol=1e-12)
    L = np.random.default_rng(2).normal(size=(6, R, R, 3))
    got = c @ lighting_coefficients(L, wavelet)
    want = np.einsum("nfij,fijc->nc", x, L)
    np.testing.assert_allclose(got, want, rtol=1e-11, atol=1e-10)


def test_linear_functions_have_no_interior_details():
    """Two vanishing moments: a plane a + b i + c j has zero finest-level details away from the
    right and bottom ends (where the symmetric extension folds the ramp)."""
    i, j = np.meshgrid(np.arange(R), np.arange(R), indexing="ij")
    c = cdf53_2d(0.3 + 0.05 * i - 0.02 * j)
    h = R // 2
    assert np.abs(c[:h - 1, h:-1]).max() < 1e-12      # high along columns
    assert np.abs(c[h:-1, :h - 1]).max() < 1e-12      # high along rows
    assert np.abs(c[h:-1, h:-1]).max() < 1e-12        # both
    assert np.abs(c[:h, h:]).max() > 1e-3            # the boundary terms are there (not a vacuous check)


def test_coarse_terms_synthesise_piecewise_linear_functions():
    """Without the finest details the 5/3 synthesis interpolates linearly: odd rows and columns are the
    mean of their neighbours (Haar would repeat the even ones)."""
    c = np.random.default_rng(3).normal(size=(R, R))
    h = R // 2
    c[:, h:] = 0.0
    c[h:, :] = 0.0
    x = icdf53_2d(c)
    np.testing.assert_allclose(x[1:-1:2], 0.5 * (x[0:-2:2] + x[2::2]), atol=1e-12)
    np.testing.assert_allclose(x[:, 1:-1:2], 0.5 * (x[:, 0:-2:2] + x[:, 2::2]), atol=1e-12)
    assert np.abs(x[1:-1:2] - x[0:-2:2]).max() > 1e-3  # not constant in pairs


def test_dual_transform_two_implementations():
    """The lighting vector by transposed lifting (numba) equals the inner products with the explicit
    basis functions B_i built from the synthesis functions; the input is left untouched."""
    for r in (2, 8, 32):
        for ch in (1, 3):
            cube = np.random.default_rng(r).random((6, r, r, ch))
            keep = cube.copy()
            np.testing.assert_allclose(lighting_coefficients(cube, "cdf53"), lighting_coefficients_dense(cube),
                                       rtol=1e-12, atol=1e-12)
            np.testing.assert_array_equal(cube, keep)
            np.testing.assert_array_equal(lighting_coefficients(cube, "haar")[:, 0],
                                          lighting_coefficients(keep, "haar")[:, 0])


def test_closed_form_tables_match_the_explicit_basis():
    """rho and n from the closed form (U_0 constant) against the basis built from synthesis functions."""
    from translume.bake.wavelet import basis_norms, cdf53_basis, dc_ratios

    for r in (4, 16, 32):
        b = cdf53_basis(r)
        np.testing.assert_allclose(np.linalg.norm(b, axis=1), 1.0, atol=1e-12)
        np.testing.assert_allclose(np.abs(b[1:].sum(axis=1)), 0.0, atol=1e-12)
        assert dc_ratios(r)[0, 0] == 0.0 and basis_norms(r)[0, 0] == 1.0
        x = np.random.default_rng(r).normal(size=(2, 6, r, r))
        c = transport_coefficients(x, "cdf53").reshape(2, 6, r * r)
        np.testing.assert_allclose(np.einsum("nfi,ij->nfj", c, b).reshape(x.shape), x, atol=1e-11)


def test_basis_functions_are_unit_and_sum_to_zero_except_the_scaling_one():
    """Each coefficient's term c_i B_i has L2 norm |c_i|, and every B_i but the scaling function
    has texel sum 0: a constant sky is six lighting terms, and a cut keeps the face integrals."""
    rng = np.random.default_rng(4)
    for k in [0, 1, 31, 32 * 16 + 3, 1023] + list(rng.integers(0, 6 * R * R, 6)):
        c = np.zeros(6 * R * R)
        c[k] = -2.5
        term = transport_from_coefficients(c, "cdf53", R)
        assert np.linalg.norm(term) == pytest.approx(2.5, rel=1e-12)
        if k % (R * R):
            assert abs(term.sum()) < 1e-12
        else:
            assert abs(term.sum()) > 1.0
    sky = lighting_coefficients(np.full((6, R, R, 3), 0.7), "cdf53")
    assert np.count_nonzero(np.abs(sky) > 1e-12 * np.abs(sky).max()) == 6 * 3
    w = synthesis_norms(R)
    assert w.min() > 0.3 and w.max() < 2.0  # well conditioned: no term is nearly free or nearly invisible


def test_numba_face_transform_matches_numpy():
    from translume.bake.wavelet import cdf53_face_inplace

    x = _random_cubes(1, 5)[0]
    want = transport_coefficients(x[None], "cdf53").reshape(6, R, R)
    from translume.bake.wavelet import basis_norms, dc_ratios

    w, rho, nrm = (np.ascontiguousarray(a(R)) for a in (synthesis_norms, dc_ratios, basis_norms))
    for f in range(6):
        face = x[f].copy()
        cdf53_face_inplace(face, w, rho, nrm, np.empty(R), np.empty(R))
        np.testing.assert_allclose(face, want[f], atol=1e-12)


def test_smooth_irradiance_lobes_compress_better_than_haar():
    """The reason for the basis: the unshadowed lobe F_t max(0, n.w) dw of random normals keeps far
    more of its energy in 128 coefficients (relative L2 in the texel basis)."""
    from translume.bake.transport import irradiance_weights

    rng = np.random.default_rng(6)
    n = rng.normal(size=(40, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    e = irradiance_weights(n, R, 1.3)
    err = {}
    for wavelet in WAVELETS:
        c = transport_coefficients(e, wavelet)
        thr = -np.partition(-np.abs(c), 127, axis=1)[:, 127:128]
        kept = np.where(np.abs(c) >= thr, c, 0.0)
        back = transport_from_coefficients(kept, wavelet, R)
        err[wavelet] = np.linalg.norm(back - e) / np.linalg.norm(e)
    assert err["cdf53"] < 0.5 * err["haar"], err


def test_truncation_keeps_face_integrals():
    """Any cut that keeps a face's scaling coefficient keeps the face's texel sum (what a uniform
    environment sees); in the numpy reference and the per-sample numba kernel up to quantisation."""
    from translume.bake.transport import compress_transport, irradiance_weights
    from translume.bake.transport_kernels import compress_visibility

    rng = np.random.default_rng(8)
    n = rng.normal(size=(30, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    vis = rng.random((30, 6, R, R)) > 0.2
    e = irradiance_weights(n, R, 1.3) * vis
    want = e.reshape(30, 6, -1).sum(axis=2)
    c = transport_coefficients(e, "cdf53")
    keep = rng.random(c.shape) < 0.05
    keep[:, np.arange(6) * R * R] = True
    got = transport_from_coefficients(np.where(keep, c, 0.0), "cdf53", R).reshape(30, 6, -1).sum(axis=2)
    np.testing.assert_allclose(got, want, atol=1e-12 * np.abs(want).max())
    for sv in (compress_transport(e, 40, 8, None, "cdf53"), compress_visibility(vis, n, 1.3, 40, 8, None, "cdf53")):
        back = transport_from_coefficients(sv.dense(), "cdf53", R).reshape(30, 6, -1).sum(axis=2)
        dc = np.array([[np.isin(f * R * R, sv.index[sv.offsets[i]:sv.offsets[i + 1]]) for f in range(6)]
                       for i in range(30)])
        assert dc.mean() > 0.5
        # what is left is the 8-bit code of the scaling terms: a fraction of a percent
        assert np.abs(back - want)[dc].max() < 5e-3 * np.abs(want).max()
