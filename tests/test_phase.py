"""HG phase function and its separable (SVD) factorisation on the 6x16x16 cube."""

import math

import numpy as np
import pytest
from scipy import integrate
from scipy.special import eval_legendre

from translume.bake.cubemap import texel_directions, texel_solid_angles, uv_to_direction
from translume.bake.phase import (factor_phase, henyey_greenstein, legendre_spectrum, phase_cosine,
                        reconstruction_errors, tabulate_phase)

R = 16
N = 6 * R * R
INV_4PI = 1.0 / (4.0 * math.pi)


@pytest.fixture(scope="module")
def f05():
    return factor_phase(0.5, 6, R)


@pytest.fixture(scope="module")
def table05():
    return tabulate_phase(0.5, R)


def _weighted(p: np.ndarray) -> np.ndarray:
    w = np.sqrt(texel_solid_angles(R).reshape(-1))
    return w[:, None] * p * w[None, :]


def _antipode_index() -> np.ndarray:
    d = texel_directions(R).reshape(-1, 3)
    return np.argmax(-(d @ d.T), axis=1)


# --- the phase function itself ------------------------------------------------------------


@pytest.mark.parametrize("g", [0.0, 0.5, 0.9, -0.3])
def test_hg_normalised_over_sphere(g):
    # Cube quadrature with exact texel solid angles about an arbitrary axis ...
    rng = np.random.default_rng(7)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    d = texel_directions(128)
    total = np.sum(henyey_greenstein(d @ axis, g) * texel_solid_angles(128))
    assert total == pytest.approx(1.0, rel=2e-4)
    # ... and adaptive quadrature in cos(theta).
    val, _ = integrate.quad(lambda t: 2 * math.pi * henyey_greenstein(t, g), -1, 1,
                            epsabs=1e-13, epsrel=1e-12, limit=200)
    assert val == pytest.approx(1.0, abs=1e-10)


@pytest.mark.parametrize("g", [0.5, -0.3, 0.9])
def test_legendre_moments_are_powers_of_g(g):
    spec = legendre_spectrum(g, 6)
    for ell in range(7):
        val, _ = integrate.quad(lambda t: 2 * math.pi * henyey_greenstein(t, g) * eval_legendre(ell, t),
                                -1, 1, epsabs=1e-13, epsrel=1e-11, limit=400)
        assert val == pytest.approx(spec.coefficients[ell], abs=1e-9)
    assert spec.degrees.tolist() == [l for l in range(7) for _ in range(2 * l + 1)]
    np.testing.assert_allclose(spec.eigenvalues, (-g) ** spec.degrees)
    np.testing.assert_allclose(spec.singular_values, abs(g) ** spec.degrees)


def test_phase_cosine_convention():
    w = np.array([0.0, 0.6, 0.8])
    assert phase_cosine(w, -w) == pytest.approx(1.0)  # straight through: forward
    assert phase_cosine(w, w) == pytest.approx(-1.0)  # back toward the light
    assert henyey_greenstein(phase_cosine(w, -w), 0.9) > henyey_greenstein(phase_cosine(w, w), 0.9)


def test_invalid_arguments():
    with pytest.raises(ValueError):
        henyey_greenstein(0.0, 1.0)
    with pytest.raises(ValueError):
        factor_phase(0.5, 0)
    with pytest.raises(ValueError):
        reconstruction_errors(0.5, 0)


# --- spectrum -----------------------------------------------------------------------------


def test_singular_values_are_hg_multiplets(f05):
    s = f05.all_singular_values
    g = 0.5
    start = 0
    means = []
    for ell in range(4):
        group = s[start:start + 2 * ell + 1]
        start += 2 * ell + 1
        # absolute values: the weighting makes each group exactly g^l in the limit
        np.testing.assert_allclose(group, g ** ell, rtol=0.02)
        # near-equal within the group, clearly separated from the next group
        assert group.max() / group.min() < 1.01
        assert s[start] < 0.8 * group.min()
        means.append(group.mean())
    # ratio pattern between consecutive degrees
    np.testing.assert_allclose(np.array(means[1:]) / np.array(means[:-1]), g, rtol=0.02)
    np.testing.assert_allclose(s[:16], legendre_spectrum(g, 3).singular_values, rtol=0.02)
    assert s[0] == pytest.approx(1.0, rel=1e-3)  # degree 0 = normalisation of p


def test_singular_values_agree_with_general_svd(table05, f05):
    s = np.linalg.svd(_weighted(table05), compute_uv=False)
    np.testing.assert_allclose(f05.all_singular_values, s, rtol=1e-9, atol=1e-12)


def test_eigen_signs_follow_antipodal_convention():
    # p(-w_i . w_o): degree-l eigenvalue (-g)^l, so h_k = (-1)^l g_k for g > 0 ...
    f = factor_phase(0.5, 16, R)
    expected = legendre_spectrum(0.5, 3).eigenvalues
    for k in range(16):
        np.testing.assert_allclose(f.view[k], np.sign(expected[k]) * f.light[k], atol=1e-15)
    # ... and all positive for g < 0 (singular values |g|^l, loosely).
    fn = factor_phase(-0.3, 9, R)
    np.testing.assert_allclose(fn.view, fn.light, atol=1e-15)
    np.testing.assert_allclose(fn.singular_values, legendre_spectrum(-0.3, 2).singular_values, rtol=0.05)


def test_splits_degenerate_group_flag():
    assert factor_phase(0.5, 6, R).splits_degenerate_group  # 1 + 3 + 2 of a 3-fold T2g group
    assert not factor_phase(0.5, 4, R).splits_degenerate_group
    assert not factor_phase(0.5, 9, R).splits_degenerate_group


# --- reconstruction error -----------------------------------------------------------------


def test_errors_fall_monotonically_and_match_attribute():
    errs = reconstruction_errors(0.5, 16, R)
    assert errs.shape == (16,)
    assert np.all(np.diff(errs) < 0)
    assert 0 < errs[-1] < errs[0] < 1
    for k in range(1, 17):
        f = factor_phase(0.5, k, R)
        assert f.terms == k
        assert f.relative_error == pytest.approx(errs[k - 1], rel=1e-12)


def test_pointwise_reconstruction(f05, table05):
    pk = f05.reconstruct()
    assert pk.shape == (N, N)
    weighted = np.linalg.norm(_weighted(table05 - pk)) / np.linalg.norm(_weighted(table05))
    assert weighted == pytest.approx(f05.relative_error, rel=1e-8)
    # unweighted pointwise error: same order (texel solid angles vary ~5x)
    pointwise = np.linalg.norm(table05 - pk) / np.linalg.norm(table05)
    assert 0.5 * f05.relative_error < pointwise < 2.0 * f05.relative_error
    f25 = factor_phase(0.5, 25, R)
    assert f25.relative_error < f05.relative_error
    err25 = np.linalg.norm(_weighted(table05 - f25.reconstruct())) / np.linalg.norm(_weighted(table05))
    assert err25 == pytest.approx(f25.relative_error, rel=1e-8)


def test_full_rank_reconstruction_is_exact(table05):
    # Asking for every term keeps those above COLLAPSE_RTOL (the numerical rank).
    full = factor_phase(0.5, N, R)
    s = full.all_singular_values
    assert full.terms == np.count_nonzero(s > 1e-9 * s[0]) < N
    assert full.relative_error < 1e-8
    diff = np.linalg.norm(full.reconstruct() - table05) / np.linalg.norm(table05)
    assert diff < 1e-8


# --- isotropic case -----------------------------------------------------------------------


def test_isotropic_collapses_to_one_term():
    f1 = factor_phase(0.0, 1, R)
    f6 = factor_phase(0.0, 6, R)
    assert f1.terms == 1 and f6.terms == 1
    assert f6.relative_error < 1e-12
    assert not f6.splits_degenerate_group
    np.testing.assert_allclose(f6.reconstruct(), INV_4PI, rtol=1e-12)
    np.testing.assert_array_equal(f6.reconstruct(), f1.reconstruct())
    np.testing.assert_allclose(f6.light, 1.0 / math.sqrt(4 * math.pi), rtol=1e-12)
    rng = np.random.default_rng(3)
    wi, wo = rng.normal(size=(2, 50, 3))
    np.testing.assert_allclose(f6.evaluate(wi, wo), INV_4PI, rtol=1e-12)
    assert factor_phase(-0.0, 6, R) is f6
    np.testing.assert_allclose(reconstruction_errors(0.0, 4, R), 0.0, atol=1e-12)


# --- lookups and conventions --------------------------------------------------------------


def test_view_weights_at_texel_centres(f05):
    d = texel_directions(R)
    np.testing.assert_allclose(f05.view_weights(d), np.moveaxis(f05.view, 0, -1), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(f05.light_weights(3.7 * d), np.moveaxis(f05.light, 0, -1),
                               rtol=1e-12, atol=1e-15)
    assert f05.view_weights(np.ones((2, 3, 3))).shape == (2, 3, f05.terms)


def test_view_weights_bilinear_within_face(f05):
    # Halfway between texel centres (row 5, col 7) and (row 5, col 8) of face 2.
    u = 2 * (8.0 / R) - 1  # edge between columns 7 and 8
    v = 2 * (5.5 / R) - 1  # centre of row 5
    d = uv_to_direction(2, np.array(u), np.array(v))
    expect = 0.5 * (f05.view[:, 2, 5, 7] + f05.view[:, 2, 5, 8])
    np.testing.assert_allclose(f05.view_weights(d), expect, rtol=1e-12)
    # beyond the outermost centre the lookup clamps to it
    d_edge = uv_to_direction(2, np.array(1.0 - 1e-9), np.array(v))
    np.testing.assert_allclose(f05.view_weights(d_edge), f05.view[:, 2, 5, R - 1], rtol=1e-12)


def test_forward_scattering_peaks_at_antipode():
    anti = _antipode_index()
    rows = np.arange(N)
    assert np.array_equal(np.argmax(tabulate_phase(0.9, R), axis=1), anti)
    # complete multiplets up to l = 3 already put every row's maximum at w_o = -w_i
    assert np.array_equal(np.argmax(factor_phase(0.9, 16, R).reconstruct(), axis=1), anti)
    # the paper's K = 6: forward beats backward for every light direction
    p6 = factor_phase(0.9, 6, R).reconstruct()
    assert np.all(p6[rows, anti] > p6[rows, rows])
    w = np.array([[0.3, -0.2, 0.9]])
    f6 = factor_phase(0.9, 6, R)
    assert f6.evaluate(w, -w)[0] > f6.evaluate(w, w)[0]


def test_cached_and_read_only(f05):
    assert factor_phase(0.5 + 1e-12, 6, R) is f05
    for a in (f05.light, f05.view, f05.singular_values, f05.all_singular_values):
        assert not a.flags.writeable
    with pytest.raises(ValueError):
        f05.light[0, 0, 0, 0] = 1.0
    with pytest.raises(AttributeError):
        f05.terms = 3  # frozen
