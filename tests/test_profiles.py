"""Tests for bake.profiles: Fresnel terms and the three diffusion profiles."""

from __future__ import annotations

import math

import numba
import numpy as np
import pytest
from scipy.integrate import quad

from translume.material import Material
from translume.bake.profiles import (
    KIND_BETTER_DIPOLE, KIND_BURLEY, KIND_DIPOLE, ORIENTED_PROFILES, PACKED_COLUMNS, PROFILE_NAMES,
    ProfileParams, burley_scaling, diffuse_fresnel_reflectance, disk_reflectance,
    disk_reflectance_scalar, energy_radius, evaluate_profile, fresnel_moments,
    fresnel_reflectance, fresnel_reflectance_scalar, fresnel_transmittance,
    fresnel_transmittance_scalar, profile_params, profile_scalar, total_reflectance,
)

# Jensen et al. 2001 (docs/design.md section 5): sigma_s', sigma_a in mm^-1 (R, G, B)
JENSEN = {
    "marble": ((2.19, 2.62, 3.00), (0.0021, 0.0041, 0.0071)),
    "skimmilk": ((0.70, 1.22, 1.90), (0.0014, 0.0025, 0.0142)),
    "skin1": ((0.74, 0.88, 1.01), (0.032, 0.17, 0.48)),
    "ketchup": ((0.18, 0.07, 0.03), (0.061, 0.97, 1.45)),
    "apple": ((2.29, 2.39, 1.97), (0.0030, 0.0034, 0.046)),
}
ETAS = (1.0, 1.3, 1.5)


def material(name: str, eta: float) -> Material:
    ss, sa = JENSEN[name]
    return Material(ss, sa, eta=eta, name=name)


def plane_integral(params: ProfileParams, channel: int, rho: float = math.inf) -> float:
    """int_0^rho 2 pi r R_d(r) dr by adaptive quadrature, split at the profile's scales."""
    def f(r: float) -> float:
        return 2.0 * math.pi * r * float(evaluate_profile(params, r)[channel])

    if params.kind == "burley":
        d = float(params.burley_d[channel])
        scales = [0.1 * d, d, 3.0 * d, 10.0 * d, 30.0 * d, 100.0 * d]
    else:
        z_r, z_v = float(params.z_r[channel]), float(params.z_v[channel])
        s = float(params.sigma_tr[channel])
        scales = [0.3 * z_r, z_r, 3.0 * z_r, z_v, 3.0 * z_v, 10.0 * z_v]
        if s > 0:
            scales += [1.0 / s, 5.0 / s, 20.0 / s, 60.0 / s]
        elif math.isfinite(rho):  # no absorption: algebraic 1/r^2 tail, split geometrically
            scales += list(np.geomspace(10.0 * z_v, rho, 16)[1:-1])
    edges = sorted({0.0, *[x for x in scales if x < rho]})
    edges.append(rho)
    total = 0.0
    for a, b in zip(edges[:-1], edges[1:]):
        val, _ = quad(f, a, b, epsabs=1e-15, epsrel=1e-12, limit=400)
        total += val
    return total


# ----------------------------------------------------------------- plane integrals
@pytest.mark.parametrize("eta", ETAS)
@pytest.mark.parametrize("name", sorted(JENSEN))
@pytest.mark.parametrize("kind", PROFILE_NAMES)
def test_plane_integral_matches_closed_form_total(kind: str, name: str, eta: float) -> None:
    params = profile_params(material(name, eta), kind)
    closed = total_reflectance(params)
    assert closed.shape == (3,)
    assert np.all(closed > 0.0) and np.all(closed <= 1.0)
    numeric = np.array([plane_integral(params, c) for c in range(3)])
    np.testing.assert_allclose(numeric, closed, rtol=1e-4, atol=0.0)


@pytest.mark.parametrize("kind", PROFILE_NAMES)
@pytest.mark.parametrize("name", ["marble", "skin1", "ketchup"])
def test_disk_integral_matches_quadrature(kind: str, name: str) -> None:
    params = profile_params(material(name, 1.3), kind)
    radii = np.array([0.05, 0.4, 2.0, 15.0])
    closed = disk_reflectance(params, radii)
    assert closed.shape == (4, 3)
    for i, rho in enumerate(radii):
        numeric = [plane_integral(params, c, rho) for c in range(3)]
        np.testing.assert_allclose(numeric, closed[i], rtol=1e-6, atol=1e-14)
    np.testing.assert_allclose(disk_reflectance(params, np.inf), total_reflectance(params),
                               rtol=1e-14)
    np.testing.assert_allclose(disk_reflectance(params, 0.0), 0.0, atol=1e-14)


@pytest.mark.parametrize("eta", ETAS)
@pytest.mark.parametrize("name", sorted(JENSEN))
def test_classical_total_equals_design_closed_form(name: str, eta: float) -> None:
    ss, sa = (np.array(x) for x in JENSEN[name])
    alpha = ss / (ss + sa)
    f_dr = -1.440 / eta**2 + 0.710 / eta + 0.668 + 0.0636 * eta
    a = (1 + f_dr) / (1 - f_dr)
    q = np.sqrt(3 * (1 - alpha))
    expected = (alpha / 2) * (1 + np.exp(-(4 / 3) * a * q)) * np.exp(-q)
    got = total_reflectance(profile_params(material(name, eta), "dipole"))
    np.testing.assert_allclose(got, expected, rtol=1e-12)


@pytest.mark.parametrize("eta", ETAS)
@pytest.mark.parametrize("name", sorted(JENSEN))
def test_better_dipole_total_in_albedo_form(name: str, eta: float) -> None:
    """d'Eon 2012's total written with alpha' only (sigma_tr z_r and sigma_tr D are
    functions of alpha'), moments from the d'Eon & Irving 2011 fits."""
    ss, sa = (np.array(x) for x in JENSEN[name])
    al = ss / (ss + sa)
    two_c1 = (-9.23372 + 22.2272 * eta - 20.9292 * eta**2 + 10.2291 * eta**3
              - 2.54396 * eta**4 + 0.254913 * eta**5)
    three_c2 = (-1641.1 + 135.926 / eta**3 - 656.175 / eta**2 + 1376.53 / eta
                + 1213.67 * eta - 568.556 * eta**2 + 164.798 * eta**3 - 27.0181 * eta**4
                + 1.91826 * eta**5)
    a = (1 + three_c2) / (1 - two_c1)
    c_phi, c_e = (1 - two_c1) / 4, (1 - three_c2) / 2
    str_d = np.sqrt((1 - al) * (2 - al) / 3)
    ex = np.exp(-4 * a * str_d)
    expected = 0.5 * al**2 * np.exp(-np.sqrt(3 * (1 - al) / (2 - al))) * (
        c_e * (1 + ex) + c_phi / str_d * (1 - ex))
    got = total_reflectance(profile_params(material(name, eta), "better-dipole"))
    np.testing.assert_allclose(got, expected, rtol=1e-10)


@pytest.mark.parametrize("name", sorted(JENSEN))
def test_classical_profile_pointwise_matches_design_formula(name: str) -> None:
    eta = 1.3
    ss, sa = (np.array(x) for x in JENSEN[name])
    st = ss + sa
    alpha = ss / st
    s_tr = np.sqrt(3 * sa * st)
    f_dr = -1.440 / eta**2 + 0.710 / eta + 0.668 + 0.0636 * eta
    a = (1 + f_dr) / (1 - f_dr)
    z_r = 1 / st
    z_v = z_r * (1 + 4 * a / 3)
    r = np.array([0.0, 0.01, 0.3, 1.0, 4.0, 20.0])[:, None]
    d_r, d_v = np.sqrt(r**2 + z_r**2), np.sqrt(r**2 + z_v**2)
    expected = alpha / (4 * np.pi) * (
        z_r * (s_tr * d_r + 1) * np.exp(-s_tr * d_r) / (d_r**2 * d_r)
        + z_v * (s_tr * d_v + 1) * np.exp(-s_tr * d_v) / (d_v**2 * d_v))
    got = evaluate_profile(profile_params(material(name, eta), "dipole"), r[:, 0])
    np.testing.assert_allclose(got, expected, rtol=1e-12, atol=0.0)


# 1/d_r - 1/d_v cancels at r >> z_v when sigma_a = 0, so quad reports round-off there
@pytest.mark.filterwarnings("ignore::scipy.integrate.IntegrationWarning")
@pytest.mark.parametrize("kind, eta", [(k, e) for k in PROFILE_NAMES for e in (1.0, 1.3, 1.5, 2.0)]
                         + [("better-dipole", 0.8)])  # Jensen's F_dr fit is for eta > 1 only
def test_no_absorption_reflects_everything(kind: str, eta: float) -> None:
    """sigma_a = 0: every diffusion model must reflect all the light (total = 1)."""
    params = profile_params(Material((0.5, 1.0, 3.0), (0.0, 0.0, 0.0), eta=eta), kind)
    np.testing.assert_allclose(total_reflectance(params), 1.0, rtol=1e-12)
    rho = 1e5  # mm; the tail beyond holds O(z / rho) of the energy
    numeric = [plane_integral(params, c, rho=rho) for c in range(3)]
    np.testing.assert_allclose(numeric, disk_reflectance(params, rho), rtol=1e-8)
    np.testing.assert_allclose(numeric, 1.0, rtol=1e-3)


def test_better_dipole_close_to_but_not_classical_at_eta_one() -> None:
    """High-albedo channels (alpha' > 0.97): within 3 %, yet not identical."""
    for name in ("marble", "skimmilk", "apple"):
        m = material(name, 1.0)
        classical = total_reflectance(profile_params(m, "dipole"))
        better = total_reflectance(profile_params(m, "better-dipole"))
        rel = np.abs(better / classical - 1.0)
        assert np.all(m.alpha_prime > 0.97)
        assert np.all(rel < 0.03), (name, rel)
        assert np.all(rel > 1e-4), (name, rel)


def _mc_half_space(alpha: float, n: int, seed: int) -> tuple[float, float]:
    """Normal-incidence, index-matched, isotropic half-space (sigma_t = 1): (R_single, R_multi)."""
    rng = np.random.default_rng(seed)
    z = rng.exponential(1.0, n)
    w = np.ones(n)
    order = np.zeros(n, dtype=np.int64)
    alive = np.arange(n)
    r1 = rm = 0.0
    while alive.size and w[alive].max() > 1e-9:
        w[alive] *= alpha
        order[alive] += 1
        zn = z[alive] + rng.uniform(-1.0, 1.0, alive.size) * rng.exponential(1.0, alive.size)
        out = alive[zn < 0.0]
        r1 += w[out][order[out] == 1].sum()
        rm += w[out][order[out] >= 2].sum()
        z[alive] = zn
        alive = alive[zn >= 0.0]
    return r1 / n, rm / n


def test_monte_carlo_reference_index_matched() -> None:
    """Single scattering is exact ((alpha/2)(1 - ln 2)); the better dipole tracks MC multiple
    scattering (within 25 %) better than the classical dipole does."""
    for alpha in (0.3, 0.7, 0.9):
        r1, rm = _mc_half_space(alpha, 200_000, seed=7)
        assert r1 == pytest.approx(alpha / 2 * (1 - math.log(2)), rel=0.02)
        m = Material((alpha,) * 3, (1 - alpha,) * 3, eta=1.0)
        better = total_reflectance(profile_params(m, "better-dipole"))[0]
        classical = total_reflectance(profile_params(m, "dipole"))[0]
        assert abs(better / rm - 1) < 0.25, (alpha, better, rm)
        assert abs(better - rm) < abs(classical - rm)


# ---------------------------------------------------------------- params and kernels
@pytest.mark.parametrize("kind", PROFILE_NAMES)
def test_params_layout_and_immutability(kind: str) -> None:
    p = profile_params(material("skin1", 1.3), kind)
    assert p.name == kind and p.kind == ORIENTED_PROFILES.get(kind, kind)
    assert p.kind_code == PROFILE_NAMES.index(p.kind) and p.oriented == (kind in ORIENTED_PROFILES)
    packed = p.as_array()
    assert packed.shape == (3, len(PACKED_COLUMNS)) and packed.dtype == np.float64
    assert packed.flags.c_contiguous
    with pytest.raises(ValueError):
        p.z_r[0] = 1.0
    assert evaluate_profile(p, np.ones((2, 4))).shape == (2, 4, 3)
    assert evaluate_profile(p, 1.0).shape == (3,)
    assert (KIND_DIPOLE, KIND_BETTER_DIPOLE, KIND_BURLEY) == (0, 1, 2)


def test_unknown_kind_rejected() -> None:
    with pytest.raises(ValueError):
        profile_params(material("marble", 1.3), "quadrupole")


def test_burley_albedo_and_shape_follow_the_classical_dipole() -> None:
    m = material("skin1", 1.3)
    p = profile_params(m, "burley")
    albedo = total_reflectance(profile_params(m, "dipole"))
    np.testing.assert_allclose(p.burley_albedo, albedo, rtol=1e-14)
    s = 1.85 - albedo + 7 * np.abs(albedo - 0.8) ** 3
    np.testing.assert_allclose(p.burley_d, 1.0 / (m.sigma_t_prime * s), rtol=1e-14)
    np.testing.assert_allclose(burley_scaling(albedo), s, rtol=1e-14)
    assert np.isinf(evaluate_profile(p, 0.0)).all()


@numba.njit(parallel=True, cache=False)
def _batch_profile(packed: np.ndarray, rs: np.ndarray, kind_code: int) -> np.ndarray:
    out = np.empty((rs.size, 3))
    for i in numba.prange(rs.size):
        for c in range(3):
            out[i, c] = profile_scalar(packed, c, rs[i], kind_code)
    return out


@pytest.mark.parametrize("kind", PROFILE_NAMES)
@pytest.mark.parametrize("name", ["marble", "ketchup"])
def test_profile_scalar_matches_vectorised(kind: str, name: str) -> None:
    p = profile_params(material(name, 1.5), kind)
    rs = np.concatenate([[0.0], np.geomspace(1e-4, 80.0, 400)])
    ref = evaluate_profile(p, rs)
    packed = p.as_array()
    got = _batch_profile(packed, rs, p.kind_code)
    np.testing.assert_allclose(got, ref, rtol=1e-13, atol=0.0)
    assert profile_scalar(packed, 1, 0.7, p.kind_code) == pytest.approx(
        evaluate_profile(p, 0.7)[1], rel=1e-13)
    disk = np.array([[disk_reflectance_scalar(packed, c, r, p.kind_code) for c in range(3)]
                     for r in rs])
    np.testing.assert_allclose(disk, disk_reflectance(p, rs), rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("kind", PROFILE_NAMES)
def test_energy_radius_encloses_fraction(kind: str) -> None:
    p = profile_params(material("skimmilk", 1.3), kind)
    rad = energy_radius(p, 0.95)
    enclosed = disk_reflectance(p, rad)[np.arange(3), np.arange(3)]
    np.testing.assert_allclose(enclosed, 0.95 * total_reflectance(p), rtol=1e-9)


# ------------------------------------------------------------------------- Fresnel
def _fresnel_reference(eta: float, c: np.ndarray) -> np.ndarray:
    """Independent form (Walter et al. 2007): g = sqrt(eta^2 - 1 + c^2)."""
    g = np.sqrt(eta**2 - 1 + c**2)
    return 0.5 * (g - c) ** 2 / (g + c) ** 2 * (1 + (c * (g + c) - 1) ** 2 / (c * (g - c) + 1) ** 2)


def test_fresnel_index_matched_is_zero() -> None:
    c = np.linspace(0.0, 1.0, 101)
    assert np.all(fresnel_reflectance(1.0, c) == 0.0)
    assert np.all(fresnel_transmittance(1.0, c) == 1.0)


@pytest.mark.parametrize("eta", (1.1, 1.3, 1.5, 2.4))
def test_fresnel_normal_grazing_and_reference(eta: float) -> None:
    assert float(fresnel_reflectance(eta, 1.0)) == pytest.approx(((eta - 1) / (eta + 1)) ** 2,
                                                                 rel=1e-12)
    assert float(fresnel_reflectance(eta, 0.0)) == pytest.approx(1.0, abs=1e-12)
    assert float(fresnel_reflectance(eta, 1e-6)) > 0.999
    assert float(fresnel_reflectance(eta, -0.3)) == pytest.approx(1.0)  # clipped to 0
    c = np.linspace(0.01, 1.0, 200)
    np.testing.assert_allclose(fresnel_reflectance(eta, c), _fresnel_reference(eta, c),
                               rtol=1e-10)
    assert np.all(np.diff(fresnel_reflectance(eta, c)) < 0)  # decreasing in cos_i


def test_fresnel_total_internal_reflection() -> None:
    eta = 1 / 1.5  # leaving glass
    cos_crit = math.sqrt(1 - eta**2)
    c = np.linspace(0.0, cos_crit - 1e-9, 50)
    np.testing.assert_array_equal(fresnel_reflectance(eta, c), 1.0)
    above = fresnel_reflectance(eta, np.linspace(cos_crit + 1e-3, 1.0, 50))
    assert np.all(above < 1.0)
    assert float(fresnel_reflectance(eta, 1.0)) == pytest.approx(((eta - 1) / (eta + 1)) ** 2)


def _internal_moment(eta: float, power: int) -> float:
    """int_0^1 F_r(1/eta, mu) mu^power dmu (reflectance seen from inside, eta > 1)."""
    crit = math.sqrt(1 - 1 / eta**2)
    f = lambda mu: float(fresnel_reflectance(1 / eta, mu)) * mu**power  # noqa: E731
    return quad(f, 0, crit, epsabs=1e-13)[0] + quad(f, crit, 1, epsabs=1e-13)[0]


@pytest.mark.parametrize("eta", (1.2, 1.3, 1.4, 1.5, 1.6))
def test_hemispherical_average_matches_diffuse_fit(eta: float) -> None:
    internal = 2 * _internal_moment(eta, 1)
    assert internal == pytest.approx(diffuse_fresnel_reflectance(eta), abs=3e-3)
    two_c1, three_c2 = fresnel_moments(eta)
    assert two_c1 == pytest.approx(internal, abs=1e-2)
    assert three_c2 == pytest.approx(3 * _internal_moment(eta, 2), abs=1e-2)
    # outside-in hemispherical reflectance obeys 1 - r_in = (1 - r_out) / eta^2
    external = 2 * quad(lambda mu: float(fresnel_reflectance(eta, mu)) * mu, 0, 1,
                        epsabs=1e-13)[0]
    assert 1 - internal == pytest.approx((1 - external) / eta**2, abs=1e-9)


def test_fresnel_scalar_matches_vectorised() -> None:
    rng = np.random.default_rng(3)
    etas = np.concatenate([[1.0, 0.5, 0.75, 1.3, 1.5, 3.0], rng.uniform(0.5, 3.0, 30)])
    cos = np.concatenate([[0.0, 1.0, -0.2, 1.2], rng.uniform(0.0, 1.0, 60)])
    vec_r = fresnel_reflectance(etas[:, None], cos[None, :])
    vec_t = fresnel_transmittance(etas[:, None], cos[None, :])
    for i, e in enumerate(etas):
        for j, c in enumerate(cos):
            assert fresnel_reflectance_scalar(e, c) == pytest.approx(vec_r[i, j], abs=1e-14)
            assert fresnel_transmittance_scalar(e, c) == pytest.approx(vec_t[i, j], abs=1e-14)


def test_diffuse_fresnel_formula() -> None:
    eta = np.array([1.0, 1.3, 1.5])
    np.testing.assert_allclose(diffuse_fresnel_reflectance(eta),
                               -1.440 / eta**2 + 0.710 / eta + 0.668 + 0.0636 * eta)
    assert isinstance(diffuse_fresnel_reflectance(1.3), float)
