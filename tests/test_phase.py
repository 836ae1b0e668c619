"""HG phase function and its separable factorisation on the refraction cone (bake.phase)."""

import math

import numba as nb
import numpy as np
import pytest
from scipy import integrate
from scipy.special import eval_legendre

from translume.bake.cubemap import texel_directions, texel_solid_angles
from translume.bake.phase import (MAX_MODE, PHASE_TOLERANCE, TABLE_NODES, PhaseView, angular_kernel, cone_lookup,
                                  cone_radius, depth_weight, factor_phase, henyey_greenstein, phase_cosine)
from translume.bake.profiles import fresnel_transmittance
from translume.bake.spherical import cone_radial, cone_taps, cone_trig, tangent_frame, tangent_frames

INV_4PI = 1.0 / (4.0 * math.pi)
ETA = 1.3


def unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def cone_directions(rng, normals, rho_max, fraction=0.999):
    """Random unit directions inside the refraction cone about each normal (uniform in the disk)."""
    t, b = tangent_frames(normals)
    n = len(normals)
    rho = np.sqrt(rng.uniform(0.0, 1.0, n)) * rho_max * fraction
    phi = rng.uniform(0.0, 2.0 * math.pi, n)
    return (np.sqrt(1.0 - rho ** 2)[:, None] * normals + (rho * np.cos(phi))[:, None] * t
            + (rho * np.sin(phi))[:, None] * b)


# --- the phase function itself ------------------------------------------------------------


@pytest.mark.parametrize("g", [0.0, 0.5, 0.9, -0.3])
def test_hg_normalised_over_sphere(g):
    # Cube quadrature with exact texel solid angles about an arbitrary axis ...
    rng = np.random.default_rng(7)
    axis = unit(rng.normal(size=3))
    d = texel_directions(128)
    total = np.sum(henyey_greenstein(d @ axis, g) * texel_solid_angles(128))
    assert total == pytest.approx(1.0, rel=2e-4)
    # ... and adaptive quadrature in cos(theta).
    val, _ = integrate.quad(lambda t: 2 * math.pi * henyey_greenstein(t, g), -1, 1,
                            epsabs=1e-13, epsrel=1e-12, limit=200)
    assert val == pytest.approx(1.0, abs=1e-10)


@pytest.mark.parametrize("g", [0.5, -0.3, 0.9])
def test_legendre_moments_are_powers_of_g(g):
    for ell in range(7):
        val, _ = integrate.quad(lambda t: 2 * math.pi * henyey_greenstein(t, g) * eval_legendre(ell, t),
                                -1, 1, epsabs=1e-13, epsrel=1e-11, limit=400)
        assert val == pytest.approx(g ** ell, abs=1e-9)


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
        factor_phase(0.5, 9, eta=0.0)
    with pytest.raises(ValueError):
        PhaseView(np.zeros((2, 5), np.float32), np.zeros(3, np.int32), 0.7)
    with pytest.raises(ValueError):
        PhaseView(np.zeros((2, 5), np.float32), np.zeros(2, np.int32), 1.5)


# --- the local frame ----------------------------------------------------------------------


@nb.njit
def _frame(n):
    out = np.empty((n.shape[0], 6))
    for i in range(n.shape[0]):
        out[i, 0], out[i, 1], out[i, 2], out[i, 3], out[i, 4], out[i, 5] = tangent_frame(n[i, 0], n[i, 1],
                                                                                         n[i, 2], 1.0)
    return out


def test_tangent_frames_are_orthonormal_and_the_kernels_agree():
    rng = np.random.default_rng(2)
    n = np.concatenate([unit(rng.normal(size=(500, 3))),
                        [[0, 0, 1.0], [0, 0, -1.0], [1.0, 0, 0], [0, 1.0, 0], [0.6, 0.8, -0.0]]])
    t, b = tangent_frames(n)
    for x, y in ((t, t), (b, b), (n, n)):
        np.testing.assert_allclose(np.sum(x * y, -1), 1.0, atol=1e-12)
    for x, y in ((t, b), (t, n), (b, n)):
        np.testing.assert_allclose(np.sum(x * y, -1), 0.0, atol=1e-12)
    k = _frame(n)
    np.testing.assert_allclose(k[:, :3], t, atol=1e-15)
    np.testing.assert_allclose(k[:, 3:], b, atol=1e-15)


# --- the factorisation --------------------------------------------------------------------


def test_the_depth_weight_is_the_half_space_integral_along_the_view_ray():
    """sigma_t int_0^inf exp(-sigma_t z / cos_i) exp(-sigma_t z / cos_o) dz / cos_o (light
    reaching depth z after z / cos_i, leaving after z / cos_o): the weight, by quadrature."""
    for ci, co in ((1.0, 1.0), (0.3, 0.9), (0.9, 0.05), (0.05, 0.7), (0.6, 0.6)):
        val, _ = integrate.quad(lambda z: 1.7 * math.exp(-1.7 * z * (1 / ci + 1 / co)) / co, 0, np.inf,
                                epsabs=1e-13, epsrel=1e-11)
        assert float(depth_weight(ci, co)) == pytest.approx(val, rel=1e-8)
    assert float(depth_weight(0.0, 0.0)) == 0.0 and float(depth_weight(0.4, 1.0)) == pytest.approx(0.4 / 1.4)
    # the paper's path along -n is the view ray at normal view
    w = unit(np.array([0.3, 0.1, 0.8]))
    n = np.array([0.0, 0.0, 1.0])
    assert float(angular_kernel(w, n, n, 0.5)) == pytest.approx(
        float(henyey_greenstein(phase_cosine(w, n), 0.5)) * w[2] / (w[2] + 1.0))


@pytest.mark.parametrize("g, worst", [(0.5, 0.015), (0.9, 0.03), (0.3, 0.02)])
def test_nine_terms_hold_the_kernel_at_every_pair_of_cone_directions(g, worst):
    """Against the kernel itself at random pairs of refracted directions about random normals.
    (The nine spherical harmonics of degree <= 2, the sphere's optimum, are off by a
    factor 2-3 in the back-scattering that these pairs span at g = 0.5.)  The
    factorisation stops within PHASE_TOLERANCE (0.5% in L2): eight terms at g = 0.5 and 0.9,
    six at g = 0.3, whose largest pointwise error is then 1.3% (nine terms held HG alone
    within 0.5%)."""
    f = factor_phase(g, 9, ETA)
    assert f.terms <= 9 and f.rho_max == pytest.approx(1 / ETA)
    assert f.relative_error <= PHASE_TOLERANCE
    rng = np.random.default_rng(5)
    n = unit(rng.normal(size=(20000, 3)))
    wi, wo = cone_directions(rng, n, f.rho_max), cone_directions(rng, n, f.rho_max)
    exact = angular_kernel(wi, wo, n, g)
    err = np.abs(f.evaluate(wi, wo, n) / exact - 1.0)
    assert err.max() < worst


def test_half_space_single_scattering_under_a_white_sky_keeps_its_kernel():
    """The first-order scattering of a half-space under uniform light (the integrand of
    bake.single.halfspace_single: Fresnel in, refraction, the depth integral along the
    view ray) through the terms and through the kernel: within 0.1% at every view angle
    (the sphere's nine terms of HG alone: +53% at normal view, -12% at grazing)."""
    g = 0.5
    f = factor_phase(g, 9, ETA)
    normal = np.array([0.0, 0.0, 1.0])
    x, wq = np.polynomial.legendre.leggauss(64)
    mu, w_mu = 0.5 * (x + 1.0), 0.5 * wq
    phi = (np.arange(128) + 0.5) * (math.pi / 64)
    sin_t = np.sqrt(1.0 - mu * mu) / ETA
    cos_t = np.sqrt(1.0 - sin_t ** 2)
    wi = np.stack([sin_t[:, None] * np.cos(phi), sin_t[:, None] * np.sin(phi),
                   np.broadcast_to(cos_t[:, None], (64, 128))], -1)
    weight = (fresnel_transmittance(ETA, mu) * w_mu)[:, None] * (math.pi / 64)
    for cos_o in (1.0, 0.8, 0.5, 0.2, 0.05):
        s_o = math.sqrt(1.0 - cos_o ** 2) / ETA
        wo = np.broadcast_to(np.array([0.6 * s_o, 0.8 * s_o, math.sqrt(1.0 - s_o ** 2)]), wi.shape)
        exact = np.sum(weight * angular_kernel(wi, wo, normal, g))
        got = np.sum(weight * f.evaluate(wi, wo, normal))
        assert got == pytest.approx(exact, rel=1e-3)


@pytest.mark.parametrize("terms", [4, 8, 9, 12])
def test_pairs_are_kept_whole_so_the_tangent_does_not_matter(terms):
    """Every m > 0 comes with its cos and sin term, so the kernel depends on the azimuth
    difference alone: rotating both directions about the normal changes nothing."""
    f = factor_phase(0.5, terms, ETA)
    assert f.terms <= terms
    for m in f.modes[f.modes > 0]:
        assert -m in f.modes
    assert 0 < np.count_nonzero(f.modes == 0)
    rng = np.random.default_rng(8)
    n = unit(rng.normal(size=(300, 3)))
    wi, wo = cone_directions(rng, n, f.rho_max), cone_directions(rng, n, f.rho_max)
    a = rng.uniform(0, 2 * math.pi, (300, 1))

    def turn(w):  # Rodrigues about each normal
        return (w * np.cos(a) + np.cross(n, w) * np.sin(a) + n * np.sum(n * w, -1, keepdims=True) * (1 - np.cos(a)))

    np.testing.assert_allclose(f.evaluate(turn(wi), turn(wo), n), f.evaluate(wi, wo, n), rtol=1e-9)


def test_error_falls_with_terms_until_the_tolerance_and_the_sides_differ():
    errs = [factor_phase(0.5, k, ETA).relative_error for k in range(1, 17)]
    assert all(b <= a for a, b in zip(errs, errs[1:])) and errs[-1] <= PHASE_TOLERANCE < errs[0] < 1
    f = factor_phase(0.5, 16, ETA)
    assert f.terms == factor_phase(0.5, 9, ETA).terms == 8  # no term past the tolerance
    # the depth weight is not symmetric: the view side is not the light side
    assert np.abs(np.abs(f.view) - np.abs(f.light)).max() > 0.01 * np.abs(f.light).max()
    rng = np.random.default_rng(9)
    n = unit(rng.normal(size=(2000, 3)))
    wi, wo = cone_directions(rng, n, f.rho_max), cone_directions(rng, n, f.rho_max)
    swapped = angular_kernel(wo, wi, n, 0.5)
    assert np.abs(f.evaluate(wi, wo, n) / swapped - 1.0).max() > 0.05
    assert np.all(np.diff(f.singular_values) <= 0)
    assert f.light.shape == (8, TABLE_NODES) and np.abs(f.modes).max() <= MAX_MODE
    assert factor_phase(0.5 + 1e-12, 16, ETA) is f
    for arr in (f.light, f.view, f.modes, f.singular_values):
        assert not arr.flags.writeable


def test_isotropic_keeps_the_depth_weight_in_few_terms():
    """g = 0: the kernel is the depth weight over 4 pi, radial only (m = 0): one term at
    eta = 1.3 (cos_t >= 0.64, the weight varies little), four on the hemisphere."""
    rng = np.random.default_rng(3)
    n = unit(rng.normal(size=(5000, 3)))
    for eta, terms, worst in ((ETA, 1, 0.015), (1.0, 4, 0.015)):
        f = factor_phase(0.0, 9, eta)
        assert f.terms == terms and set(f.modes.tolist()) == {0} and f.relative_error <= PHASE_TOLERANCE
        wi, wo = cone_directions(rng, n, f.rho_max, 0.99), cone_directions(rng, n, f.rho_max, 0.99)
        err = np.abs(f.evaluate(wi, wo, n) / (depth_weight(np.sum(wi * n, -1), np.sum(wo * n, -1)) * INV_4PI) - 1)
        assert err.max() < worst
    # the grazing band left out above (the radial tables' last interval spans cos 0-0.044 at
    # eta = 1, and the weight has no limit where both cosines reach 0): single directions
    # there are far off (up to ~55%), a vanishing share of the cone
    f = factor_phase(0.0, 9, 1.0)
    wi, wo = cone_directions(rng, n, 1.0, 0.99999), cone_directions(rng, n, 1.0, 0.99999)
    err = np.abs(f.evaluate(wi, wo, n) / (depth_weight(np.sum(wi * n, -1), np.sum(wo * n, -1)) * INV_4PI) - 1)
    assert np.percentile(err, 99) < 0.015 and err.mean() < 0.003
    assert factor_phase(-0.0, 9, ETA) is factor_phase(0.0, 9, ETA)


def test_index_one_or_below_uses_the_whole_hemisphere():
    """The cone is the hemisphere: scattering cosines from -1 to 0 and the depth weight's
    corner at grazing light and view, a larger domain, so the error is larger at equal
    terms (p99 6.7% at nine terms, 1.8% at sixteen) and falls."""
    assert cone_radius(1.0) == 1.0 and cone_radius(0.8) == 1.0 and cone_radius(2.0) == 0.5
    rng = np.random.default_rng(4)
    n = unit(rng.normal(size=(5000, 3)))
    wi, wo = cone_directions(rng, n, 1.0, 0.99), cone_directions(rng, n, 1.0, 0.99)
    exact = angular_kernel(wi, wo, n, 0.3)
    p99 = [np.percentile(np.abs(factor_phase(0.3, k, 1.0).evaluate(wi, wo, n) / exact - 1.0), 99) for k in (9, 16)]
    assert p99[1] < 0.025 and p99[1] < 0.35 * p99[0] < 0.03


@nb.njit
def _kernel_lookup(table_last, tidx, mmax, inv_step, d, n):
    out = np.empty((d.shape[0], table_last.shape[1]))
    trig = np.empty(2 * mmax + 1)
    for i in range(d.shape[0]):
        tx, ty, tz, bx, by, bz = tangent_frame(n[i, 0], n[i, 1], n[i, 2], 1.0)
        j, t, c, s = cone_taps(tx * d[i, 0] + ty * d[i, 1] + tz * d[i, 2], bx * d[i, 0] + by * d[i, 1] + bz * d[i, 2],
                               inv_step, table_last.shape[0], 1.0)
        cone_trig(c, s, mmax, trig, 1.0)
        for k in range(table_last.shape[1]):
            out[i, k] = cone_radial(table_last, k, j, t) * trig[tidx[k]]
    return out


def test_numpy_lookup_matches_the_kernels_helpers_and_interpolates_the_tables():
    f = factor_phase(0.9, 16, ETA)
    rng = np.random.default_rng(6)
    n = unit(rng.normal(size=(2000, 3)))
    d = cone_directions(rng, n, f.rho_max, 1.0)
    d[:3] = n[:3]  # rho = 0
    want = f.view_weights(d, n)
    np.testing.assert_allclose(_kernel_lookup(np.ascontiguousarray(f.view.T), f.trig_index, f.max_mode, f.inv_step,
                                              d, n), want, rtol=1e-9, atol=1e-12)
    assert f.trig_index.tolist() == [m if m >= 0 else f.max_mode - m for m in f.modes]
    # at a table node along the tangent (phi = 0) a cos term reads its node, a sin term 0
    t, _ = tangent_frames(n[:1])
    rho = 7 * f.rho_max / (TABLE_NODES - 1)
    w = math.sqrt(1 - rho ** 2) * n[:1] + rho * t
    got = cone_lookup(f.view, f.modes, f.rho_max, w, n[:1])[0]
    np.testing.assert_allclose(got, np.where(f.modes >= 0, f.view[:, 7], 0.0), atol=1e-12)
    view = f.view_side()
    assert view.terms == f.terms and view.inv_step == pytest.approx(f.inv_step)
    np.testing.assert_allclose(view.view_weights(d, n), want, rtol=1e-6, atol=1e-7)


def test_the_cache_schema_knows_the_tables_and_refuses_what_would_read_out_of_bounds():
    """The shade kernel runs without bounds checks: the schema must admit every mode a
    factorisation can keep (|m| <= MAX_MODE) and no cone edge so small that the table
    index overflows; the lookup itself clamps a NaN or huge radius into the table."""
    from translume.cache import validate

    assert validate.PHASE_NODES == TABLE_NODES and validate.MAX_PHASE_MODE == MAX_MODE
    lo, hi = validate.SCHEMAS["single"]["values"]["phase_modes"]
    validate._check_range("phase_modes", np.array([-MAX_MODE, 0, MAX_MODE], np.int32), lo, hi, {})
    with pytest.raises(validate.EntryInvalid):
        validate._check_range("phase_modes", np.array([MAX_MODE + 1], np.int32), lo, hi, {})
    assert validate._meta_ok("radius", 1 / 1.3) and validate._meta_ok("radius", 1 / 3) and validate._meta_ok("radius", 1)
    assert not validate._meta_ok("radius", 1e-30) and not validate._meta_ok("radius", 1.5)
    with pytest.raises(ValueError):
        PhaseView(np.zeros((1, TABLE_NODES), np.float32), np.zeros(1, np.int32), 1e-30)
    for rho in (np.nan, 1e30):
        j, t, _, _ = _taps(rho, 1e9)
        assert 0 <= j <= TABLE_NODES - 2


@nb.njit
def _taps(x, inv_step):
    return cone_taps(x, 0.0, inv_step, TABLE_NODES, 1.0)
