"""Single scattering (K-term separable HG), per-vertex visibility/thickness and the baseline.

The factorisation's accuracy on the refraction cone and its monotone K-term error are
tested in tests/test_phase.py; here the bake reports that error.

References used here are independent of bake/single.py and bake/single_kernels.py:
closed forms (Hanrahan-Krueger semi-infinite slab, exact depth integrals), numpy
brute force of the paper's eq. 9-10 built from bake.phase's own lookup and
bake.haar, and a fine-quadrature evaluation of the full (unfactorised) HG integral.
"""

import math
import warnings

import numpy as np
import pytest

from translume.bake.cubemap import box_downsample, texel_directions, texel_solid_angles
from translume.bake.haar import coarse_to_fine_index, haar_cube
from translume.material import LUMINANCE, Material
from translume.bake.phase import TABLE_NODES, factor_phase, henyey_greenstein
from translume.bake.profiles import fresnel_transmittance
from translume.bake.single import (depth_samples, evaluate_baseline, evaluate_single, single_transport,
                                   unpack_visibility, vertex_thickness, vertex_visibility)
from translume.bake.single import empty_refinement
from translume.bake.single_kernels import single_kernel
from translume.bake.spherical import refract_directions, top_k_select
from translume.bake.transport import SparseVectors
from tests.meshgen import box_mesh

R = 16
WHITE = haar_cube(np.ones((6, 32, 32)))  # uniform environment of radiance 1, 32x32 Haar basis


# ------------------------------------------------------------------------------- helpers
def slab_mesh(sx=40.0, depth=10.0, n=8):
    """Closed box [-sx/2, sx/2] x [-depth, 0] x [-sx/2, sx/2]; top face (+Y) an n x n grid."""
    return box_mesh(sx, depth, sx, n, 2, (2, 1))


def snell(w, n, eta):
    """Independent refraction: rotate w about n x w so that sin(theta_t) = sin(theta_i) / eta."""
    w = np.asarray(w, float)
    n = np.broadcast_to(np.asarray(n, float), w.shape)
    cos_i = np.clip(np.sum(w * n, axis=-1), -1, 1)
    theta_t = np.arcsin(np.sqrt(1 - cos_i ** 2) / eta)
    tang = w - cos_i[..., None] * n
    norm = np.linalg.norm(tang, axis=-1, keepdims=True)
    tang = np.where(norm > 1e-12, tang / np.maximum(norm, 1e-300), 0.0)
    return np.cos(theta_t)[..., None] * n + np.sin(theta_t)[..., None] * tang


def reference_transport(vis, n, d_m, mat, factors, N):
    """Dense T (6144, 3K) of one vertex: the paper's eq. 9-10 in numpy (texel basis -> Haar 16 -> 32),
    the depth integral along -n times 1 + 1/cos_t (bake.single: the phase factors hold the rest)."""
    d = texel_directions(R).reshape(-1, 3)
    dw = texel_solid_angles(R).reshape(-1)
    cos_i = d @ n
    up = (cos_i > 0) & vis.reshape(-1)
    wt = snell(d, n, mat.eta)
    cos_t = wt @ n
    g = factors.light_weights(wt, n)  # (T, K), bake.phase's numpy lookup
    sig_s = mat.sigma_sp / (1 - mat.g)
    sig_t = mat.sigma_a_arr + sig_s
    lum = float(LUMINANCE @ sig_t)
    if N == 0:  # D[j, c] = int_0^d exp(-a s) ds by scipy's quadrature, a = sig_t,c (1 + 1/cos_t_j)
        from scipy.integrate import quad

        a = sig_t[None, :] * (1 + 1 / np.maximum(cos_t, 1e-300))[:, None]
        D = np.array([[quad(lambda x: math.exp(-aa * x), 0.0, d_m)[0] for aa in row] for row in a])
    else:
        xi = (np.arange(N) + 0.5) / N
        lam = 1 - math.exp(-lum * d_m)
        s = -np.log(1 - lam * xi) / lum
        pdf = lum * np.exp(-lum * s) / lam
        # D[j, c] = (1/N) sum_i exp(-sig_t,c s_i (1 + 1/cos_t_j)) / pdf_i
        att = np.exp(-sig_t[None, :, None] * s[None, None, :] * (1 + 1 / np.maximum(cos_t, 1e-300))[:, None, None])
        D = (att / pdf).mean(axis=2)
    D = D * (1 + 1 / np.maximum(cos_t, 1e-300))[:, None]
    base = np.where(up, fresnel_transmittance(mat.eta, np.maximum(cos_i, 0)) * dw, 0.0)
    T = base[:, None, None] * g[:, :, None] * (sig_s * D)[:, None, :]  # (T, K, 3)
    k = g.shape[1]
    cube = np.moveaxis(T.reshape(6, R, R, k * 3), -1, 0)
    coarse = haar_cube(cube)  # (3K, 1536)
    out = np.zeros((6144, 3 * k))
    out[coarse_to_fine_index(R, 32)] = coarse.T * 0.5
    return out


def run_kernel(vis, normals, thick, mat, factors, N, terms=1536, bl_terms=1536, table_nodes=128, split=0,
               refinement=None, allocation=(), sparse=False):
    sig_s = mat.sigma_sp / (1 - mat.g)
    sig_t = mat.sigma_a_arr + sig_s
    xi = (np.arange(1, N + 1) - 0.5) / N if N else np.zeros(0)
    packed = np.packbits(vis.reshape(len(vis), -1), axis=1)
    light = np.ascontiguousarray(np.asarray(factors.light, float).T)
    cnt, idx, val, bcnt, bidx, bval, *_ = single_kernel(
        packed, *(empty_refinement(len(normals)) if refinement is None else refinement),
        np.ascontiguousarray(normals, float), np.asarray(thick, float), texel_directions(R),
        texel_solid_angles(R), light, factors.trig_index, factors.max_mode, float(factors.inv_step), mat.eta,
        sig_s, sig_t, float(LUMINANCE @ sig_t),
        xi, terms, bl_terms, 32, table_nodes, split, *allocation)
    if sparse:  # (count, index, values) of single scattering as the kernel returns them
        return cnt, idx, val
    dense = np.zeros((len(normals), 6144, val.shape[2]))
    bdense = np.zeros((len(normals), 6144))
    for v in range(len(normals)):
        dense[v, idx[v, :cnt[v]]] = val[v, :cnt[v]]
        bdense[v, bidx[v, :bcnt[v]]] = bval[v, :bcnt[v]]
    return dense, bdense, cnt, idx


def random_unit(rng, n):
    x = rng.normal(size=(n, 3))
    return x / np.linalg.norm(x, axis=1, keepdims=True)


MAT = Material((1.2, 1.0, 0.8), (0.05, 0.02, 0.1), eta=1.0, g=0.0)  # sigma_t within 0.85-1.2 of |sigma_t|


# ------------------------------------------------------------------------------ geometry
def test_refract_obeys_snell():
    rng = np.random.default_rng(1)
    n = random_unit(rng, 200)
    w = random_unit(rng, 200)
    w = np.where((np.sum(w * n, 1) < 0)[:, None], -w, w)
    for eta in (1.0, 1.3, 1.5):
        t = refract_directions(w, n, eta)[0]
        np.testing.assert_allclose(np.linalg.norm(t, axis=1), 1, atol=1e-12)
        np.testing.assert_allclose(t, snell(w, n, eta), atol=1e-9)
    np.testing.assert_allclose(refract_directions(w, n, 1.0)[0], w, atol=1e-12)


def test_depth_samples_exact_for_the_sampling_density():
    d = np.array([0.5, 3.0, 50.0])
    for lum in (0.3, 2.0):
        s, w = depth_samples(d, lum, 5)
        assert np.all((s > 0) & (s < d[:, None]))
        # pdf proportional to exp(-lum s): the estimator of int exp(-lum s) is exact
        np.testing.assert_allclose(np.sum(w * np.exp(-lum * s), 1), -np.expm1(-lum * d) / lum, rtol=1e-12)


@pytest.mark.parametrize("mu", [1.0, 0.6, 0.25])
def test_deterministic_samples_converge_to_exact_depth_integral(mu):
    # int_0^d exp(-sigma_c s (1 + 1/mu)) ds in closed form, sampling with |sigma_t| != sigma_c
    d_m, lum, sigma_c = 4.0, 1.0, 1.3
    a = sigma_c * (1 + 1 / mu)
    exact = -math.expm1(-a * d_m) / a
    errs = []
    for n in (1, 2, 4, 8, 16, 32, 64, 256):
        s, w = depth_samples(np.array([d_m]), lum, n)
        errs.append(abs(np.sum(w * np.exp(-a * s)) / exact - 1))
    assert all(e2 <= e1 for e1, e2 in zip(errs, errs[1:]))
    assert errs[-1] < 2e-4 and errs[-1] < errs[0] / 100


def test_thickness_of_slab():
    v, f = slab_mesh(depth=10.0)
    top = v[:, 1] > -1e-9
    inner = top & (np.abs(v[:, 0]) < 15) & (np.abs(v[:, 2]) < 15)
    n = np.tile([0.0, 1.0, 0.0], (inner.sum(), 1))
    d = vertex_thickness(v, f, v[inner], n, 1e-3, 1e3)
    np.testing.assert_allclose(d, 10.0, rtol=1e-5)
    # nothing hit (pointing out of the box): the cap
    assert vertex_thickness(v, f, v[inner][:2], -n[:2], 1e-3, 77.0).tolist() == [77.0, 77.0]


def test_fast_visibility_equals_compute_visibility_and_box_filtered_32():
    from translume.bake.mesh import load_mesh
    from translume.bake.visibility import compute_visibility

    mesh = load_mesh("teapot-small")
    v, nrm = mesh.vertices_mm, mesh.vertex_normals
    sel = np.arange(0, len(v), 4)
    diag = float(np.linalg.norm(v.max(0) - v.min(0)))
    off = 2e-4 * diag
    packed, rays = vertex_visibility(v, mesh.triangles, v[sel], nrm[sel], off)
    vis16 = unpack_visibility(packed)
    assert packed.shape == (len(sel), 192) and packed.dtype == np.uint8
    assert rays == int((nrm[sel] @ texel_directions(R).reshape(-1, 3).T > 0).sum())
    ref16 = compute_visibility(v, mesh.triangles, v[sel], nrm[sel], 16, off, "embree")
    np.testing.assert_array_equal(vis16, ref16)
    # 16x16 point samples against the 2x2 mean of the 32x32 visibility (majority vote)
    vis32 = compute_visibility(v, mesh.triangles, v[sel], nrm[sel], 32, off, "embree")
    frac = box_downsample(vis32.astype(np.float64))
    decided = frac != 0.5
    agree = (vis16 == (frac > 0.5))[decided].mean()
    assert decided.mean() > 0.95
    assert agree >= 0.97
    # no shadows: exactly the upper hemisphere
    flat, zero = vertex_visibility(v, mesh.triangles, v[sel], nrm[sel], off, shadows=False)
    assert zero == 0
    np.testing.assert_array_equal(unpack_visibility(flat),
                                  np.einsum("nk,frck->nfrc", nrm[sel], texel_directions(R)) > 0)


# --------------------------------------------------------------------------- kernels
def test_top_k_select_matches_sort():
    rng = np.random.default_rng(2)
    for k in (1, 5, 32, 200):
        mag = np.round(rng.random(300) * 20) / 20  # many ties
        mag[rng.random(300) < 0.2] = 0.0
        sel = np.empty(k, np.int64)
        m = top_k_select(mag, k, sel)
        order = sorted(np.nonzero(mag > 0)[0], key=lambda j: (-mag[j], j))[:k]
        assert m == len(order)
        assert sel[:m].tolist() == sorted(order)


@pytest.mark.parametrize("eta, g, K", [(1.3, 0.5, 6), (1.0, 0.0, 6), (1.5, -0.3, 4)])
def test_kernel_matches_numpy_reference(eta, g, K):
    mat = Material((1.2, 1.0, 0.8), (0.05, 0.4, 0.1), eta=eta, g=g)
    factors = factor_phase(g, K, eta)
    rng = np.random.default_rng(5)
    normals = random_unit(rng, 4)
    vis = rng.random((4, 6, R, R)) < 0.8
    thick = np.array([0.3, 2.0, 8.0, 100.0])
    exact, bexact, cnt, _ = run_kernel(vis, normals, thick, mat, factors, 8, table_nodes=0)
    tabled, _, _, _ = run_kernel(vis, normals, thick, mat, factors, 8, table_nodes=128)
    for v in range(4):
        ref = reference_transport(vis[v], normals[v], thick[v], mat, factors, 8)
        np.testing.assert_allclose(exact[v], ref, rtol=1e-9, atol=1e-14 * np.abs(ref).max())
        np.testing.assert_allclose(tabled[v], ref, atol=2e-4 * np.abs(ref).max())
        # baseline: V max(0, n.w) dw, no Fresnel
        d = texel_directions(R)
        b = vis[v] * np.maximum(d @ normals[v], 0) * texel_solid_angles(R)
        bref = np.zeros(6144)
        bref[coarse_to_fine_index(R, 32)] = haar_cube(b) * 0.5
        np.testing.assert_allclose(bexact[v], bref, rtol=1e-9, atol=1e-15)
    assert factors.terms * 3 == exact.shape[2]


def test_closed_form_depth_integral_matches_quadrature_and_the_paper_estimate_does_not():
    """--single-samples 0 (the default): the depth integral in closed form, against scipy's
    quadrature of the same integrand, tabulated over cos_t or not. For a chromatic medium
    (ketchup-like sigma_t 0.6-10 mm^-1) the paper's 8 samples, placed for the luminance's
    sigma_t, are off by far more in the channel whose sigma_t is furthest from it."""
    mat = Material((0.2, 3.0, 12.0), (0.4, 0.8, 4.0), eta=1.3, g=0.5)
    factors = factor_phase(mat.g, 9, mat.eta)
    rng = np.random.default_rng(9)
    normals = random_unit(rng, 3)
    vis = rng.random((3, 6, R, R)) < 0.8
    thick = np.array([0.4, 3.0, 60.0])
    exact, _, _, _ = run_kernel(vis, normals, thick, mat, factors, 0, table_nodes=0)
    tabled, _, _, _ = run_kernel(vis, normals, thick, mat, factors, 0, table_nodes=128)
    paper, _, _, _ = run_kernel(vis, normals, thick, mat, factors, 8, table_nodes=0)
    worst = 0.0
    for v in range(3):
        ref = reference_transport(vis[v], normals[v], thick[v], mat, factors, 0)
        np.testing.assert_allclose(exact[v], ref, rtol=1e-7, atol=1e-12 * np.abs(ref).max())
        np.testing.assert_allclose(tabled[v], ref, atol=2e-4 * np.abs(ref).max())
        for c in range(3):
            col = slice(c, None, 3)
            worst = max(worst, abs(paper[v][:, col][0].sum() / ref[:, col][0].sum() - 1.0))
    assert worst > 0.03


def test_isotropic_terms_hold_the_view_ray_kernel():
    """g = 0 at eta = 1.3: one term (bake.phase), whose radiance is within 1.5% of the
    unfactorised kernel's (p / 4 pi times the depth weight) at any view direction."""
    mat = Material((1.2, 1.0, 0.8), (0.05, 0.4, 0.1), eta=1.3, g=0.0)
    f = factor_phase(0.0, 6, mat.eta)
    assert f.terms == 1
    rng = np.random.default_rng(8)
    normals = random_unit(rng, 3)
    vis = rng.random((3, 6, R, R)) < 0.7
    thick = np.array([0.5, 3.0, 40.0])
    got, _, _, _ = run_kernel(vis, normals, thick, mat, f, 0, table_nodes=0)
    wo = random_unit(rng, 3)
    wo = np.where((np.sum(wo * normals, 1) < 0)[:, None], -wo, wo)
    L = evaluate_single(got, f, normals, wo, mat.eta, WHITE)
    d = texel_directions(R).reshape(-1, 3)
    dw = texel_solid_angles(R).reshape(-1)
    sig_s = mat.sigma_sp / (1 - mat.g)
    sig_t = mat.sigma_a_arr + sig_s
    for v in range(3):
        n = normals[v]
        cos_i = d @ n
        up = (cos_i > 0) & vis[v].reshape(-1)
        wt = snell(d[up], n, mat.eta)
        ct = wt @ n
        co = snell(wo[v][None], n, mat.eta)[0] @ n
        a = sig_t[None, :] * (1 + 1 / ct[:, None])
        depth = -np.expm1(-a * thick[v]) / a * (1 + 1 / ct[:, None])
        w = fresnel_transmittance(mat.eta, cos_i[up]) * dw[up] * ct / (ct + co) / (4 * math.pi)
        want = fresnel_transmittance(mat.eta, wo[v] @ n) * sig_s * (w[:, None] * depth).sum(0)
        np.testing.assert_allclose(L[v], want, rtol=0.015)


def test_hanrahan_krueger_semi_infinite_at_every_view_angle(slab):
    """A semi-infinite medium under uniform light, g = 0, eta = 1: single scattering along
    the view ray is (sigma_s / sigma_t) / 2 (1 - mu ln((1 + mu) / mu)) at view cosine mu
    (Hanrahan and Krueger 1993; (1 - ln 2) / 2 at normal view).  The paper's path along -n
    gives the normal view's value at every angle: 44% too dark at mu = 0.15."""
    v, f, p, n = slab
    mat = MAT
    thick = vertex_thickness(v, f, p, n, 1e-3, 1e3)
    vis, _ = vertex_visibility(v, f, p, n, 1e-3)
    factors = factor_phase(mat.g, 9, mat.eta)
    assert factors.terms == 4
    ss, *_ = single_transport(vis, n, thick, mat, factors, 0, 1536, 8, 8, seed=0, split=False)
    paper = (1 - math.log(2)) / 2
    for mu in (1.0, 0.7, 0.4, 0.15):
        w_o = np.array([math.sqrt(1 - mu * mu), mu, 0.0])
        want = (1 - mu * math.log((1 + mu) / mu)) / 2 * mat.sigma_s / mat.sigma_t
        got = evaluate_single(ss, factors, n, w_o, mat.eta, WHITE)[0]
        np.testing.assert_allclose(got, want, rtol=0.015)
        if mu < 0.2:
            assert np.all(paper * mat.sigma_s / mat.sigma_t < 0.6 * got)


# ------------------------------------------------------------------------------- physics
@pytest.fixture(scope="module")
def slab():
    v, f = slab_mesh(sx=40.0, depth=10.0, n=8)
    top = np.nonzero((v[:, 1] > -1e-9) & (np.abs(v[:, 0]) < 1e-9) & (np.abs(v[:, 2]) < 1e-9))[0]
    assert len(top) == 1
    return v, f, v[top], np.array([[0.0, 1.0, 0.0]])


def test_hanrahan_krueger_slab_normal_view(slab):
    v, f, p, n = slab
    mat = MAT
    thick = vertex_thickness(v, f, p, n, 1e-3, 1e3)
    vis, _ = vertex_visibility(v, f, p, n, 1e-3)
    assert unpack_visibility(vis).sum() == 768  # the top centre sees its whole hemisphere
    factors = factor_phase(mat.g, 6, mat.eta)
    want = (1 - math.log(2)) / 2 * mat.sigma_s / mat.sigma_t  # HK: (sigma_s/sigma_t)(1 - ln 2)/2
    for samples, tol in ((8, 0.03), (64, 0.01)):
        ss, bl, _ = single_transport(vis, n, thick, mat, factors, samples, 32, 128, 8, seed=0, split=False)
        k = factors.terms
        assert ss.q.shape[1] == k and ss.scale.shape == (1, 3 * k) and ss.index.dtype == np.uint16  # colour-factored
        got = evaluate_single(ss, factors, n, n[0], mat.eta, WHITE)[0]
        np.testing.assert_allclose(got, want, rtol=tol)
    # baseline under white light: albedo / pi * int cos = albedo
    got_bl = evaluate_baseline(bl, np.array([0.3, 0.5, 0.7]), WHITE)[0]
    np.testing.assert_allclose(got_bl, [0.3, 0.5, 0.7], rtol=0.01)


def _brute_force_hg(w_o, n, mat, env, res=64):
    """Full HG integral of the same model (path along the refracted view ray, semi-infinite,
    exact depth integral).

    L_1 = F_t(cos_o) int_{n.w>0} sigma_s p(-w' . w_o') F_t(cos_i) L(w) / (sigma_t (1 + cos_to/cos_t)) dw
    on a fine cube quadrature; w' and w_o' refracted (snell() of this file), cos_to = n . w_o'.
    """
    d = texel_directions(res).reshape(-1, 3)
    dw = texel_solid_angles(res).reshape(-1)
    cos_i = d @ n
    up = cos_i > 0
    d, dw, cos_i = d[up], dw[up], cos_i[up]
    wt = snell(d, n, mat.eta)
    wo_t = snell(w_o[None], n, mat.eta)[0]
    p = henyey_greenstein(-(wt @ wo_t), mat.g)
    cos_t = wt @ n
    sig_s, sig_t = mat.sigma_sp / (1 - mat.g), mat.sigma_a_arr + mat.sigma_sp / (1 - mat.g)
    depth = 1 / (sig_t[None, :] * (1 + (wo_t @ n) / cos_t)[:, None])
    integrand = (p * fresnel_transmittance(mat.eta, cos_i) * dw)[:, None] * sig_s * depth * env(d)
    return fresnel_transmittance(mat.eta, w_o @ n) * integrand.sum(0)


def test_tilted_view_g05_matches_brute_force_hg_integral(slab):
    v, f, p, n = slab
    mat = Material((1.2, 1.0, 0.8), (0.05, 0.02, 0.1), eta=1.3, g=0.5)
    thick = vertex_thickness(v, f, p, n, 1e-3, 1e3)
    vis, _ = vertex_visibility(v, f, p, n, 1e-3)
    # a smooth, strongly directional environment (a broad lobe from the -x side, low in the sky)
    lobe = np.array([-0.8, 0.45, 0.2])
    lobe /= np.linalg.norm(lobe)

    def env(d):
        return (np.exp(4.0 * (d @ lobe - 1)) + 0.05)[:, None] * np.array([1.0, 0.8, 0.6])

    from translume.bake.cubemap import texel_directions as td
    light = haar_cube(np.moveaxis(env(td(32).reshape(-1, 3)).reshape(6, 32, 32, 3), -1, 0)).T  # (6144, 3)
    theta = math.radians(50)
    # Back-scattering geometry (light and viewer above) is where HG g = 0.5 is small; the
    # sphere's spherical harmonics converged slowly there (K = 6 off by a factor ~2, K = 25
    # by ~15%, K = 64 needed). The factorisation on the refraction cone holds at the
    # default K = 9.
    factors = factor_phase(mat.g, 9, mat.eta)
    ss, *_ = single_transport(vis, n, thick, mat, factors, 64, 1536, 1, 8, seed=0, split=False)
    res = {}
    for side in (1.0, -1.0):  # viewer on the far side of the lobe (forward scattering), then near
        w_o = np.array([side * math.sin(theta), math.cos(theta), 0.0])
        want = _brute_force_hg(w_o, n[0], mat, env)
        got = evaluate_single(ss, factors, n, w_o, mat.eta, light)[0]
        np.testing.assert_allclose(got, want, rtol=0.05)
        res[side] = want
    # the two views differ far more than the tolerance: a mirrored w_o' would fail above
    assert np.all(res[1.0] > 1.3 * res[-1.0])


@pytest.mark.parametrize("depth", [1.0, 12.0])
def test_exact_single_is_the_bake_model_and_the_view_ray_integral_on_a_thick_slab(depth):
    """app.exact.exact_single (bench quality's judge) against an independent numpy sum: a slab
    under a white sky, eta = 1.3, g = 0.5, a view 73 degrees from the normal.  Per texel,
    sigma_s F_t(cos_i) p dw times the depth integral: 12 mm thick, the integral along the
    refracted view ray, (1/cos_to) int_0^d exp(-sigma_t z (1/cos_to + 1/cos_t)) dz by
    Gauss-Legendre in z (cos_t, cos_to refracted by Snell's rotation); 1 mm thick, the bake's
    model, (1 - exp(-sigma_t d (1 + 1/cos_t))) / sigma_t cos_t / (cos_t + cos_to)."""
    from translume.app.exact import exact_single
    from translume.bake.mesh import mesh_from_arrays

    v, f = box_mesh(40.0, depth, 40.0, 8, 2, (2, 1))
    with warnings.catch_warnings():  # the box's faces share their edge vertices: merged
        warnings.simplefilter("ignore")
        mesh = mesh_from_arrays(v, f, name="slab")
    top = int(np.argmin(np.abs(mesh.vertices_mm[:, 0]) + np.abs(mesh.vertices_mm[:, 2]) - mesh.vertices_mm[:, 1]))
    n = np.array([0.0, 1.0, 0.0])
    assert np.allclose(mesh.vertex_normals[top], n, atol=1e-9)
    thick = vertex_thickness(mesh.vertices_mm, mesh.triangles, mesh.vertices_mm, mesh.vertex_normals, 1e-4, 1e3)
    mat = Material((1.2, 1.0, 0.8), (0.05, 0.3, 0.1), eta=1.3, g=0.5)
    mu = 0.3
    eye = mesh.vertices_mm[top] + 1e5 * np.array([math.sqrt(1 - mu * mu), mu, 0.0])
    cube = np.ones((1, 6, 32, 32, 3))
    normals = np.tile(n, (len(mesh.vertices_mm), 1))
    got = exact_single(mesh, normals, thick, mat, cube, eye, 1e-4, shadows=False)[0, top]
    d = texel_directions(32).reshape(-1, 3)
    dw = texel_solid_angles(32).reshape(-1)
    up = d @ n > 0
    d, dw = d[up], dw[up]
    wt = snell(d, n, mat.eta)
    w_o = (eye - mesh.vertices_mm[top]) / np.linalg.norm(eye - mesh.vertices_mm[top])
    wo_t = snell(w_o[None], n, mat.eta)[0]
    ct, cto = wt @ n, float(wo_t @ n)
    p = henyey_greenstein(-(wt @ wo_t), mat.g)
    dm = float(thick[top])
    assert dm == pytest.approx(depth, abs=1e-3)
    sig_s, sig_t = mat.sigma_sp / (1 - mat.g), mat.sigma_a_arr + mat.sigma_sp / (1 - mat.g)
    if depth > 10:
        x, wq = np.polynomial.legendre.leggauss(96)
        z, wz = 0.5 * dm * (x + 1), 0.5 * dm * wq
        att = np.exp(-sig_t[None, None, :] * z[None, :, None] * (1 / cto + 1 / ct)[:, None, None])  # (T, z, 3)
        integral = np.einsum("tzc,z->tc", att, wz) / cto
    else:
        integral = (-np.expm1(-sig_t[None, :] * dm * (1 + 1 / ct)[:, None]) / sig_t[None, :]
                    * (ct / (ct + cto))[:, None])
    want = fresnel_transmittance(mat.eta, mu) * np.sum(
        (fresnel_transmittance(mat.eta, d @ n) * dw * p)[:, None] * sig_s * integral, axis=0)
    np.testing.assert_allclose(got, want, rtol=1e-6)
    # the path along -n (the paper's) is far off at this view
    paper = -np.expm1(-sig_t[None, :] * dm * (1 + 1 / ct)[:, None]) / (sig_t[None, :] * (1 + 1 / ct)[:, None])
    old = fresnel_transmittance(mat.eta, mu) * np.sum((fresnel_transmittance(mat.eta, d @ n) * dw * p)[:, None]
                                                     * sig_s * paper, axis=0)
    assert np.all(got > 1.15 * old)


# ------------------------------------------------------------------------------ pipeline
SMALL = dict(max_samples=600, terms=32, node_terms=32)


@pytest.fixture(scope="module")
def baked(tmp_path_factory):
    from translume.assets.materials import get_material
    from translume.bake.pipeline import BakeParams, bake
    from translume.cache.store import CacheStore

    store = CacheStore(tmp_path_factory.mktemp("single-cache"))
    mat = get_material("paper-teapot")
    res = bake("teapot-small", mat, BakeParams(**SMALL), store=store)
    return store, mat, res


def test_pipeline_single_entry_layout(baked):
    from translume.bake.profiles import profile_params, total_reflectance

    store, mat, res = baked
    assert not res.cache_hit and res.single is not None
    a, m = res.single.arrays, res.single.meta
    V, K = res.vertices, 8  # --phase-terms 9 asked, eight within bake.phase.PHASE_TOLERANCE
    assert m["phase_terms"] == K and m["size"] == 6144 and m["bits"] == 8
    assert a["ss_offsets"].shape == (V + 1,) and a["ss_offsets"].dtype == np.int64
    nnz = int(a["ss_offsets"][-1])
    assert a["ss_index"].shape == (nnz,) and a["ss_index"].dtype == np.uint16
    assert int(a["ss_index"].max()) < 6144
    assert a["ss_q"].shape == (nnz, K) and a["ss_q"].dtype == np.int8
    assert a["ss_scale"].shape == (V, 3 * K) and a["ss_scale"].dtype == np.float32
    counts = np.diff(a["ss_offsets"])
    assert counts.max() <= 256 and (counts >= 8).mean() > 0.9  # adaptive: 32 / 4 to 8 x 32 (bake version 19)
    assert m["single_allocation"] == "adaptive" and len(np.unique(counts)) > 10
    assert a["bl_q"].ndim == 1 and a["bl_scale"].shape == (V,) and a["bl_offsets"].shape == (V + 1,)
    assert a["phase_light"].shape == a["phase_view"].shape == (K, TABLE_NODES)
    f = factor_phase(mat.g, K, mat.eta)
    np.testing.assert_allclose(a["phase_view"], f.view, rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(a["phase_modes"], f.modes)
    assert m["phase_rho_max"] == pytest.approx(1 / 1.3)
    assert m["phase_error"] == pytest.approx(f.relative_error)
    assert m["g"] == 0.5 and m["eta"] == 1.3 and m["single_samples"] == 0 and m["single_terms"] == 32
    np.testing.assert_allclose(m["albedo"], total_reflectance(profile_params(mat)), rtol=1e-12)
    # rows are sorted; the thickness/visibility entry lies beside it
    for v in range(0, V, 97):
        row = a["ss_index"][a["ss_offsets"][v]:a["ss_offsets"][v + 1]]
        assert np.all(np.diff(row.astype(int)) > 0)
    rep = res.report()
    assert rep["single_bytes"] == res.single.nbytes and rep["bytes"] == res.entry.nbytes + res.single.nbytes
    assert rep["phase_terms"] == K and rep["phase_error"] == pytest.approx(f.relative_error)
    for name in ("thickness", "vertex-visibility", "phase", "single", "baseline", "integration"):
        assert rep["stages"][name]["reused"] is False, name
    assert rep["stages"]["vertex-visibility"]["rays"] > 0
    # decoded values agree with a fresh, undithered bake of the same vertices
    vis = store.load("vertex-visibility", m["vertex_visibility_key"])
    assert vis.arrays["vis16"].shape == (V, 192) and vis.arrays["thickness"].dtype == np.float32
    ss = SparseVectors.from_arrays(a, "ss", 8, 6144)
    sel = np.arange(0, V, 50)
    so = vis.arrays["sub_offsets"]
    pick = np.concatenate([np.arange(so[v], so[v + 1]) for v in sel])
    sub = (np.concatenate([[0], np.cumsum(so[sel + 1] - so[sel])]), vis.arrays["sub_texel"][pick],
           vis.arrays["sub_bits"][pick])
    assert len(pick) > 0
    ref, *_ = single_transport(vis.arrays["vis16"][sel], res.entry.arrays["normals"][sel].astype(float),
                              vis.arrays["thickness"][sel], mat, f, 0, 32, 128, 8, seed=None, refinement=sub,
                              allocation="adaptive")
    light = WHITE + 0.3 * np.random.default_rng(0).normal(size=6144)
    got = np.stack([ss.dense(slice(v, v + 1))[0].T @ light for v in sel])
    want = ref.dense().transpose(0, 2, 1) @ light
    np.testing.assert_allclose(got, want, atol=0.02 * np.abs(want).max())


def test_cache_hit_loads_single(baked):
    from translume.bake.pipeline import BakeParams, bake

    store, mat, res = baked
    again = bake("teapot-small", mat, BakeParams(**SMALL), store=store)
    assert again.cache_hit and again.single is not None
    assert again.single.path == res.single.path and again.bytes == res.bytes
    assert all(st["reused"] for st in again.stages.values())
    assert {"vertex-visibility", "single", "thickness"} <= set(again.stages)


def test_material_change_reuses_vertex_visibility(baked):
    from translume.assets.materials import get_material
    from translume.bake.pipeline import BakeParams, bake

    store, mat, res = baked
    skin = bake("teapot-small", get_material("skin1"), BakeParams(**SMALL), store=store)
    assert not skin.cache_hit and skin.single.path != res.single.path
    assert skin.stages["vertex-visibility"]["reused"] is True
    assert skin.stages["thickness"]["reused"] is True
    assert skin.stages["single"]["reused"] is False
    assert skin.single.meta["vertex_visibility_key"] == res.single.meta["vertex_visibility_key"]
    assert skin.single.meta["phase_terms"] == 1  # skin1 has g = 0
    assert skin.single.arrays["ss_q"].shape[1] == 1 and skin.single.arrays["ss_scale"].shape[1] == 3


def test_no_shadows_is_a_separate_entry(baked):
    from translume.bake.pipeline import BakeParams, bake

    store, mat, res = baked
    flat = bake("teapot-small", mat, BakeParams(**SMALL, shadows=False), store=store)
    assert flat.stages["vertex-visibility"]["reused"] is False
    vkey = flat.single.meta["vertex_visibility_key"]
    assert vkey != res.single.meta["vertex_visibility_key"]
    vis = store.load("vertex-visibility", vkey)
    normals = flat.entry.arrays["normals"].astype(np.float64)
    np.testing.assert_array_equal(unpack_visibility(vis.arrays["vis16"]),
                                  np.einsum("nk,frck->nfrc", normals, texel_directions(R)) > 0)
    assert len(store.find("vertex-visibility", lambda m: True)) == 2


def test_no_single_skips_it_and_keeps_the_transport_key(baked):
    from translume.bake.pipeline import BakeParams, bake

    store, mat, res = baked
    only = bake("teapot-small", mat, BakeParams(**SMALL, single=False), store=store)
    assert only.single is None and only.cache_hit  # the transport entry is shared
    assert only.cache_path == res.cache_path and only.bytes == res.entry.nbytes
    assert "single" not in only.stages
    assert only.report()["single_bytes"] == 0


def test_phase_error_in_bake_meta_falls_with_k(baked):
    from translume.bake.pipeline import BakeParams, bake

    store, mat, res = baked
    errs = []
    for k in (1, 3, 6):
        r = bake("teapot-small", mat, BakeParams(**SMALL, phase_terms=k), store=store)
        assert r.stages["integration"]["reused"] is True and r.stages["vertex-visibility"]["reused"] is True
        assert r.single.meta["phase_terms"] == k
        errs.append(r.single.meta["phase_error"])
    np.testing.assert_allclose(errs, [factor_phase(0.5, k, mat.eta).relative_error for k in (1, 3, 6)], rtol=1e-9)
    assert errs[0] > errs[1] > errs[2] > res.single.meta["phase_error"]  # the default (eight terms) below


def test_cli_flags_and_bad_input(capsys):
    from translume.app.cli import build_parser, main, params_from

    ns = build_parser().parse_args(["bake", "teapot-small", "--no-single", "--phase-terms", "4",
                                    "--single-samples", "16", "--single-terms", "48"])
    p = params_from(ns)
    assert (p.single, p.phase_terms, p.single_samples, p.single_terms) == (False, 4, 16, 48)
    d = params_from(build_parser().parse_args(["bake", "teapot-small"]))
    assert (d.single, d.phase_terms, d.single_samples, d.single_terms) == (True, 9, 0, 32)
    for bad, needle in ((["--phase-terms", "0"], "--phase-terms"), (["--single-terms", "5000"], "--single-terms"),
                        (["--single-samples", "-1"], "--single-samples")):
        assert main(["bake", "teapot-small", *bad]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0]


def test_kernel_depth_sum_converges_to_the_exact_depth_integral():
    """The bake kernel itself (not only depth_samples): a finite slab of thickness d under white
    light, eta = 1, g = 0, normal view.  Per texel of direction mu = n.w the exact depth integral
    is int_0^d exp(-sigma_t s (1 + 1/mu)) ds = (1 - exp(-a d)) / a, a = sigma_t (1 + 1/mu), which
    the bake keeps times 1 + 1/mu, so the reference on the same 16x16 texels is
    sigma_s sum_t dw_t K_t (1 + 1/mu_t) (1 - exp(-a_t d)) / a_t, K_t the factorised kernel at
    normal view."""
    mat = MAT
    n = np.array([[0.0, 1.0, 0.0]])
    d_m = 1.5  # mm: sigma_t d ~ 1.2 - 1.8, far from semi-infinite
    vis = (texel_directions(R) @ n[0] > 0)[None]
    factors = factor_phase(0.0, 9, mat.eta)
    d = texel_directions(R)[vis[0]]
    mu = d @ n[0]
    dw = texel_solid_angles(R)[vis[0]]
    sig_s = mat.sigma_sp / (1 - mat.g)
    sig_t = mat.sigma_a_arr + sig_s
    a = sig_t[None, :] * (1 + 1 / mu[:, None])
    # the factorised kernel at normal view (its own accuracy is test_phase's), times the light side
    kern = factors.evaluate(d, np.broadcast_to(n[0], d.shape), n[0])
    want = sig_s * np.sum((dw * kern * (1 + 1 / mu))[:, None] * -np.expm1(-a * d_m) / a, axis=0)
    errs = []
    for N in (1, 2, 4, 8, 16, 64, 256):
        dense, _, _, _ = run_kernel(vis, n, np.array([d_m]), mat, factors, N, table_nodes=0)
        got = evaluate_single(dense, factors, n, n[0], mat.eta, WHITE)[0]
        errs.append(np.abs(got / want - 1).max())
    assert all(e2 <= e1 * 1.0001 for e1, e2 in zip(errs, errs[1:])), errs
    assert errs[-1] < 1e-3 and errs[-1] < errs[0] / 20, errs


def test_colour_fit_falls_back_to_rgb_codes_when_the_colour_varies(monkeypatch):
    """The bake keeps colour-factored codes only while the rank-1 colour fit is within
    COLOUR_FIT_TOLERANCE per channel; a strongly chromatic medium gets RGB codes."""
    import translume.bake.single as single
    from translume.assets.materials import Material
    from translume.bake.phase import factor_phase

    rng = np.random.default_rng(8)
    nv = 300
    n = rng.normal(size=(nv, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    vis = rng.integers(0, 256, size=(nv, 192), dtype=np.uint8)  # random packed visibility
    thick = rng.uniform(0.5, 50.0, size=nv)
    white = np.ones(6144)
    for mat, factored in ((Material((1.0, 1.0, 1.0), (0.01, 0.01, 0.01), 1.3, 0.0), True),
                          (Material((0.05, 2.0, 40.0), (0.001, 0.5, 5.0), 1.0, 0.0), False)):
        f = factor_phase(mat.g, 1, mat.eta)
        report = {}
        ss, *_ = single.single_transport(vis, n, thick, mat, f, 8, 32, 32, 8, seed=None, report=report)
        assert report["colour_factored"] is factored and ss.factored is factored
        assert (max(report["colour_fit_error"]) <= single.COLOUR_FIT_TOLERANCE) is factored
        if factored:  # the factored codes decode to the radiance of RGB codes (forced here)
            monkeypatch.setattr(single, "COLOUR_FIT_TOLERANCE", -1.0)
            rgb, *_ = single.single_transport(vis, n, thick, mat, f, 8, 32, 32, 8, seed=None)
            monkeypatch.undo()
            assert not rgb.factored and rgb.q.shape[1] == 3
            got = single.evaluate_single(ss, f, n, n, mat.eta, white)
            want = single.evaluate_single(rgb, f, n, n, mat.eta, white)
            np.testing.assert_allclose(got, want, atol=0.02 * np.abs(want).max())
