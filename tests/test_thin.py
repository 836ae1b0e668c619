"""The two-plane ("thin-*") profiles, the near-field disk rule and the first-order
subtraction: analytic identities, a brute-force cross-check and the white furnace."""

from __future__ import annotations

import math

import numpy as np
import pytest

from translume.assets.materials import get_material
from translume.material import Material
from translume.bake.oriented import evaluate_oriented, oriented_scalar
from translume.bake.profiles import ORIENTED_PROFILES, SUBTRACTS_SINGLE, evaluate_profile, profile_params
from translume.bake.single import halfspace_single, transmitted_irradiance


@pytest.mark.parametrize("kind", sorted(ORIENTED_PROFILES))
def test_coplanar_pairs_are_the_base_profile(kind):
    mat = get_material("skin1")
    pp, base = profile_params(mat, kind), profile_params(mat, ORIENTED_PROFILES[kind])
    r = np.linspace(0.0, 12.0, 61)
    x_o = np.stack([r * 0.6, r * 0.8, np.zeros_like(r)], axis=1)
    n = np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(evaluate_oriented(pp, x_o, n, np.zeros(3), n), evaluate_profile(base, r),
                               rtol=1e-12, atol=0.0)


def _multipole_transmittance(base, thickness: float, poles: int) -> np.ndarray:
    """Total transmittance of a slab, Donner & Jensen 2005 pole pairs -poles..poles (flux term):
    each pole at height z contributes 2 pi w_e sign(T - z) e^{-s |T - z|} (the plane integral
    of z (1 + s d) e^{-s d} / d^3)."""
    s, l = base.sigma_tr, base.z_r
    z_b = 0.5 * (base.z_v - base.z_r)
    total = np.zeros(3)
    for i in range(-poles, poles + 1):
        z_r = 2 * i * (thickness + 2 * z_b) + l
        z_v = 2 * i * (thickness + 2 * z_b) - l - 2 * z_b
        total += (np.sign(thickness - z_r) * np.exp(-s * abs(thickness - z_r))
                  - np.sign(thickness - z_v) * np.exp(-s * np.abs(thickness - z_v)))
    return 2 * math.pi * base.w_e * total


def test_slab_transmission_is_the_multipole_first_two_pairs():
    """Receivers on the far face of a flat slab (n_o = -n_i): the plane integral of the
    thin dipole equals the multipole's pole pairs 0 and 1 in closed form, and is several
    times the classical dipole at the Euclidean distance (the light it loses)."""
    mat = get_material("paper-teapot")
    pp, base = profile_params(mat, "thin-dipole"), profile_params(mat, "dipole")
    thickness = 9.0
    r = np.linspace(0.0, 400.0, 400001)
    x_o = np.stack([r, np.zeros_like(r), np.full_like(r, -thickness)], axis=1)
    vals = evaluate_oriented(pp, x_o, np.array([0, 0, -1.0]), np.zeros(3), np.array([0, 0, 1.0]))
    total = np.trapezoid(vals * 2 * math.pi * r[:, None], r, axis=0)
    want = _multipole_transmittance(base, thickness, 1)  # pairs -1, 0, 1
    # the closed form of pairs 0 and 1 alone (1: the receiver-plane images)
    s, l = base.sigma_tr, base.z_r
    z_b = 0.5 * (base.z_v - base.z_r)
    pair0 = np.exp(-s * (thickness - l)) - np.exp(-s * (thickness + l + 2 * z_b))
    pair1 = np.exp(-s * (thickness + 2 * z_b - l)) - np.exp(-s * (thickness + 4 * z_b + l))
    np.testing.assert_allclose(total, 2 * math.pi * base.w_e * (pair0 + pair1), rtol=2e-3)
    # the far pair -1 adds < 1% here: the two pairs are the slab's transmission
    np.testing.assert_allclose(total, want, rtol=1e-2)
    classical = np.trapezoid(evaluate_profile(base, np.hypot(r, thickness)) * 2 * math.pi * r[:, None], r, axis=0)
    assert np.all(total > 2.5 * classical)


def test_scalar_kernel_matches_numpy_and_air_gaps_carry_nothing():
    rng = np.random.default_rng(5)
    mat = get_material("marble")
    for kind in sorted(ORIENTED_PROFILES):
        pp = profile_params(mat, kind)
        packed = pp.as_array()
        x_o, x_i = rng.normal(size=(300, 3)) * 3, rng.normal(size=(300, 3)) * 3
        n_o = rng.normal(size=(300, 3))
        n_o /= np.linalg.norm(n_o, axis=1, keepdims=True)
        n_i = rng.normal(size=(300, 3))
        n_i *= rng.uniform(0.4, 1.0, (300, 1)) / np.linalg.norm(n_i, axis=1, keepdims=True)
        want = evaluate_oriented(pp, x_o, n_o, x_i, n_i)
        d = x_o - x_i
        got = np.array([[oriented_scalar(packed, c, d[j] @ d[j], d[j] @ n_o[j], d[j] @ n_i[j], n_i[j] @ n_o[j],
                                         n_i[j] @ n_i[j], pp.kind_code) for c in range(3)] for j in range(300)])
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-300)
        assert np.all(want >= 0.0) and (want > 0).mean() > 0.2
    # two faces looking at each other across 2 mm of air: no subsurface transport
    pp = profile_params(mat, "thin-dipole")
    assert np.all(evaluate_oriented(pp, [0, 0, 2.0], [0, 0, -1.0], [0, 0, 0.0], [0, 0, 1.0]) == 0.0)


def _slab_kernel(pp, thickness, r):
    """Thin-dipole values (r.size, 3) at lateral distances r on the far face of a flat slab."""
    x_o = np.stack([r, np.zeros_like(r), np.full_like(r, thickness)], axis=1)
    return evaluate_oriented(pp, x_o, np.array([0, 0, 1.0]), np.zeros(3), np.array([0, 0, -1.0]))


def test_real_source_at_the_receivers_plane_is_no_spike():
    """A slab just thicker than z_r puts the real source just below the receiver.  The
    point source's flux there is a spike of width T - z_r holding the whole transmission,
    so one sample carried 99% of a vertex's light (the paper teapot's rim).  Now the
    real source is widened to depth z_r with its plane integral kept: the transmission
    is the same closed form, and a disk half a spacing wide holds less than 15% of it."""
    from translume.bake.oriented import slab_disk_scalar

    mat = get_material("paper-teapot")
    pp = profile_params(mat, "thin-dipole")
    packed = pp.as_array()
    spacing = float(np.min(mat.mean_free_path))
    r = np.concatenate([np.linspace(0.0, 2.0, 200001)[:-1], np.linspace(2.0, 400.0, 200001)])
    for thickness in (pp.z_r[0] + 0.02, 1.5, 2.0 * pp.z_r[0] - 0.01):
        vals = _slab_kernel(pp, thickness, r)
        ring = vals * 2 * math.pi * r[:, None]
        total = np.trapezoid(ring, r, axis=0)
        want = [slab_disk_scalar(packed, c, thickness, 1e4, pp.kind_code) for c in range(3)]
        # (the profile's clamp at zero, beyond 13 mm in red, adds 0.25% to the quadrature)
        np.testing.assert_allclose(total, want, rtol=4e-3)
        # the unwidened real pole's plane integral, 2 pi e^{-s (T - z_r)}, is what the widening keeps
        s, z_r, z_b = pp.sigma_tr, pp.z_r, 0.5 * (pp.z_v - pp.z_r)
        a_r, a_v = thickness - z_r, thickness + pp.z_v
        poles = (np.exp(-s * a_r) - np.exp(-s * a_v) + np.exp(-s * (a_r + 2 * z_b)) - np.exp(-s * (a_v + 2 * z_b)))
        np.testing.assert_allclose(total, 2 * math.pi * pp.w_e * poles, rtol=4e-3)
        inner = r <= 0.5 * spacing
        share = np.trapezoid(ring[inner], r[inner], axis=0) / total
        assert share[0] < 0.15, (thickness, share)


def test_no_pair_outshines_the_coplanar_peak():
    """Receivers put where a pole would be singular: just past the real source of a thin
    slab's far face, and on the virtual source z_v above a face (a lid's edge above the
    body's rim), with random normals.  No pair exceeds the coplanar profile's peak R(0)
    by more than 4x in any channel (before: up to 1 / distance^2 without bound)."""
    mat = get_material("paper-teapot")
    pp, base = profile_params(mat, "thin-dipole"), profile_params(mat, "dipole")
    peak = evaluate_profile(base, np.array([0.0]))[0]
    rng = np.random.default_rng(11)
    n = 4000
    n_o = rng.normal(size=(n, 3))
    n_o /= np.linalg.norm(n_o, axis=1, keepdims=True)
    jitter = rng.normal(size=(n, 3)) * 0.02
    for c in range(3):
        near_real = np.array([0.0, 0.0, pp.z_r[c] + 0.01]) + jitter        # far face of a slab
        vals = evaluate_oriented(pp, near_real, np.array([0, 0, 1.0]), np.zeros(3), np.array([0, 0, -1.0]))
        assert np.all(vals < 4 * peak), (c, vals.max(0) / peak)
        on_virtual = np.array([0.0, 0.0, pp.z_v[c]]) + jitter               # the virtual source
        vals = evaluate_oriented(pp, on_virtual, n_o, np.zeros(3), np.array([0, 0, 1.0]))
        assert np.all(vals < 4 * peak), (c, vals.max(0) / peak)


def test_oriented_profile_is_continuous_where_the_real_source_crosses_the_plane():
    """Moving the receiver along its normal through a_r = z_r and a_r = 0 (where the real
    source reaches the receiver's plane and goes beyond it, light crossing air): every
    channel changes continuously, and is zero once a_r <= -z_r.  Before, each channel
    jumped from its largest value to zero at its own a_r = 0 (the cyan of the rim)."""
    mat = get_material("paper-teapot")
    pp = profile_params(mat, "thin-dipole")
    lateral = 0.6
    heights = np.linspace(-0.5, 3.0, 7001)      # receiver at height h above a face with normal -z
    x_o = np.stack([np.full_like(heights, lateral), np.zeros_like(heights), heights], axis=1)
    vals = evaluate_oriented(pp, x_o, np.array([0, 0, 1.0]), np.zeros(3), np.array([0, 0, -1.0]))
    steps = np.abs(np.diff(vals, axis=0)).max(0)
    assert np.all(steps < 2e-3 * vals.max(0)), steps / vals.max(0)
    assert np.all(vals[heights <= 0.0] == 0.0)   # a_r = h - z_r <= -z_r
    assert np.all(vals[(heights > 0.05) & (heights < pp.z_r.min())] > 0.0)
    # the fade is one factor for all channels (per channel it coloured the blotches)
    import translume.bake.oriented as oriented

    rng = np.random.default_rng(8)
    x_i = rng.uniform(-3, 3, (500, 3))
    n_i = rng.normal(size=(500, 3))
    n_i /= np.linalg.norm(n_i, axis=1, keepdims=True)
    faded = evaluate_oriented(pp, np.zeros(3), np.array([0, 0, 1.0]), x_i, n_i)
    a_f = -x_i[:, 2] + pp.z_r.max() * n_i[:, 2]
    zone = (a_f < 0) & (a_f > -pp.z_r.max()) & np.all(faded > 1e-12, axis=1)
    assert zone.sum() > 20
    keep = oriented.FADE_DEPTH
    try:
        oriented.FADE_DEPTH = 1e12
        unfaded = evaluate_oriented(pp, np.zeros(3), np.array([0, 0, 1.0]), x_i, n_i)
    finally:
        oriented.FADE_DEPTH = keep
    ratio = faded[zone] / unfaded[zone]
    np.testing.assert_allclose(ratio, np.repeat(1.0 + a_f[zone, None] / pp.z_r.max(), 3, axis=1), rtol=1e-9)


def _far_strip_case(lo, hi, thickness=1.5):
    """Vertices on the front face of a slab whose back face is only the strip lo <= x <= hi
    (jittered grid one spacing apart), lit from behind: (near rule, fine-grid truth), (3, 3)."""
    from translume.bake.hierarchy import apply_near_field, near_field

    mat = get_material("paper-teapot")
    pp = profile_params(mat, "thin-dipole")
    h = float(np.min(mat.mean_free_path))
    rng = np.random.default_rng(3)
    g = np.arange(-12, 13) * h

    def face(xs, z):
        gx, gy = np.meshgrid(xs, g)
        return np.stack([(gx + rng.uniform(-.3, .3, gx.shape) * h).ravel(),
                         (gy + rng.uniform(-.3, .3, gx.shape) * h).ravel(), np.full(gx.size, z)], axis=1)

    front, strip = face(g, 0.0), face(g[(g >= lo) & (g <= hi)], -thickness)
    pts = np.concatenate([front, strip])
    nrm = np.concatenate([np.tile([0, 0, 1.0], (len(front), 1)), np.tile([0, 0, -1.0], (len(strip), 1))])
    areas = np.full(len(pts), h * h)
    lit = (np.arange(len(pts)) >= len(front)).astype(np.float64)
    x = np.array([[0.0, 0.0, 0.0], [0.3, 0.2, 0.0], [-0.4, 0.1, 0.0]])
    xn = np.tile([0, 0, 1.0], (3, 1))
    rd = evaluate_oriented(pp, x[:, None], xn[:, None], pts[None], nrm[None])
    got = np.einsum("vsc,s->vc", apply_near_field(rd, near_field(pp, h), x, xn, pts, nrm, areas, pp), areas * lit)
    f = h / 8
    fx, fy = np.meshgrid(np.arange(lo - 0.5 * h + f / 2, hi + 0.5 * h, f), np.arange(-12.5 * h + f / 2, 12.5 * h, f))
    fine = np.stack([fx.ravel(), fy.ravel(), np.full(fx.size, -thickness)], axis=1)
    truth = np.array([(evaluate_oriented(pp, p, [0, 0, 1.0], fine, [0, 0, -1.0]) * f * f).sum(0) for p in x])
    return got, truth


def test_far_face_rule_weighs_an_off_centre_face_by_the_transmission_it_carries():
    """The far-face near rule scales a thin part's far samples to a flat slab's exact
    transmission times the face's coverage of the disk.  Counted by bare area, a far
    face lying off to one side (the inner wall of the teapot's rim, 2.5-6 mm beside the
    vertex) got the transmission of the slab right below it: 2-16x too bright.  Weighed
    by the transmission kernel, it is within 15% of a fine-grid integral of the strip."""
    got, truth = _far_strip_case(2.5, 6.0)
    np.testing.assert_allclose(got / truth, 1.0, atol=0.15)
    got, truth = _far_strip_case(-1.0, 1.0)          # a narrow strip right below
    np.testing.assert_allclose(got / truth, 1.0, atol=0.3)
    got, truth = _far_strip_case(-20.0, 20.0)        # the whole face: the slab rule as before
    np.testing.assert_allclose(got / truth, 1.0, atol=0.02)


def test_halfspace_single_analytic_and_brute_force():
    # g = 0, eta = 1, sigma_a = 0, along the view ray (Hanrahan-Krueger):
    # (1/4pi) 2pi int mu / (mu + mu_o) dmu = (1 - mu_o ln((1 + mu_o) / mu_o)) / 2
    iso = Material((1.0, 1.0, 1.0), (0.0, 0.0, 0.0), eta=1.0, g=0.0)
    views = np.array([1.0, 0.5, 0.05])
    want = 0.5 * (1 - views * np.log((1 + views) / views))
    np.testing.assert_allclose(halfspace_single(iso, views), want[:, None] * np.ones(3), rtol=1e-6)
    assert transmitted_irradiance(1.0) == pytest.approx(math.pi, rel=1e-12)
    # eta < 1: past the critical angle both refracted cosines reach 0 (the weight is 0/0 there)
    from translume.app.relight import multiple_view_table
    for eta, g in ((0.8, 0.0), (0.95, 0.5)):
        low = Material((1.0, 1.0, 1.0), (0.1, 0.1, 0.1), eta=eta, g=g)
        assert np.isfinite(halfspace_single(low, np.linspace(0.01, 1.0, 40))).all()
        assert np.isfinite(multiple_view_table(low, np.ones(3), size=64)).all()
    # g = 0.5, eta = 1.3: Monte Carlo over uniform outside directions (independent of the quadrature)
    mat = Material((1.0, 0.8, 0.5), (0.02, 0.1, 0.3), eta=1.3, g=0.5)
    rng = np.random.default_rng(2)
    n = 400000
    mu = rng.random(n)
    phi = rng.random(n) * 2 * math.pi
    w = np.stack([np.sqrt(1 - mu * mu) * np.cos(phi), np.sqrt(1 - mu * mu) * np.sin(phi), mu], axis=1)
    from translume.bake.profiles import fresnel_transmittance
    cos_t = np.sqrt(1 - (1 - mu * mu) / 1.69)
    w_in = np.stack([w[:, 0] / 1.3, w[:, 1] / 1.3, cos_t], axis=1)
    for c_o in (0.9, 0.4):
        s_o = math.sqrt(1 - c_o * c_o)
        wo_in = np.array([s_o / 1.3, 0.0, math.sqrt(1 - s_o * s_o / 1.69)])
        cs = -(w_in @ wo_in)
        p = (1 - 0.25) / (4 * math.pi * (1 + 0.25 - 2 * 0.5 * cs) ** 1.5)
        f = fresnel_transmittance(1.3, mu) * p
        depth = mat.sigma_s / (mat.sigma_t * (1 + wo_in[2] / cos_t)[:, None])
        mc = 2 * math.pi * np.mean(f[:, None] * depth, axis=0)
        np.testing.assert_allclose(halfspace_single(mat, [c_o])[0], mc, rtol=1.5e-2)


def test_first_order_subtraction_restores_the_furnace_on_a_half_space():
    from translume.app.relight import multiple_view_table
    from translume.bake.profiles import total_reflectance

    mat = Material((1.5, 1.5, 1.5), (0.0, 0.0, 0.0), eta=1.0, g=0.5)
    pp = profile_params(mat, "thin-dipole")
    rd = total_reflectance(pp)
    np.testing.assert_allclose(rd, 1.0, rtol=1e-12)  # all orders, exactly 1
    k = multiple_view_table(mat, rd, size=16)
    c = np.maximum(np.arange(17) / 16, 1 / 32)
    total = k * rd * transmitted_irradiance(1.0) / math.pi + halfspace_single(mat, c)
    np.testing.assert_allclose(total, 1.0, atol=2e-6)  # float32 table
    assert set(SUBTRACTS_SINGLE) == set(ORIENTED_PROFILES)


def test_near_disk_rule_matches_the_disk_integral_on_a_dense_plane():
    """A uniformly lit flat square of samples: with the near rule every interior vertex gets
    the profile's plane integral to within the far-field point rule's error, much closer
    than the point rule alone on samples one mean free path apart."""
    from translume.bake.hierarchy import build_octree, evaluate_hierarchy, near_field, profile_table

    mat = get_material("marble")
    pp = profile_params(mat, "dipole")
    spacing = float(np.min(mat.mean_free_path))
    g = np.arange(-30, 31) * spacing
    xx, yy = np.meshgrid(g, g)
    jitter = np.random.default_rng(0).uniform(-0.3, 0.3, (2,) + xx.shape) * spacing
    pts = np.stack([(xx + jitter[0]).ravel(), (yy + jitter[1]).ravel(), np.zeros(xx.size)], axis=1)
    areas = np.full(len(pts), spacing * spacing)
    offsets = np.arange(len(pts) + 1)
    index = np.zeros(len(pts), np.int32)
    values = np.ones(len(pts))
    tree = build_octree(pts, areas, offsets, index, values, 1, node_terms=1)
    rng = np.random.default_rng(1)
    x = np.concatenate([rng.uniform(-5 * spacing, 5 * spacing, (200, 2)), np.zeros((200, 1))], axis=1)
    r_max = 100.0
    table = profile_table(lambda r: evaluate_profile(pp, r), r_max)
    nrm = (np.tile([0, 0, 1.0], (200, 1)), np.tile([0, 0, 1.0], (len(pts), 1)))
    # the plane integral over the square by a fine midpoint rule (spacing / 8)
    h = spacing / 8
    f = (np.arange(-30 * 8 - 4, 30 * 8 + 4) + 0.5) * h
    fx, fy = np.meshgrid(f, f)
    fine = np.stack([fx.ravel(), fy.ravel()], axis=1)
    want = np.array([(evaluate_profile(pp, np.hypot(*(fine - p[:2]).T)) * h * h).sum(0) for p in x])
    got = {}
    for label, near in (("point", None), ("near", near_field(pp, spacing))):
        count, idx, val, _ = evaluate_hierarchy(tree, x, pts, areas, offsets, index, values, 1, table, r_max,
                                                0.0, 1, margin=spacing, near=near, normals=nrm)
        got[label] = val[:, 0, :] / want
    spread = {k: float(np.abs(v - 1).max()) for k, v in got.items()}
    assert spread["near"] < 0.02 < spread["point"], spread


def test_white_furnace_on_a_sphere(tmp_path):
    """Issue 11's furnace: a sphere of radius 20 mean free paths, sigma_a = 0, eta = 1, under a
    uniform white sky returns 1 within 3% at every vertex the eye sees, for the thin dipole
    with single scattering on (multiple + single, the first order counted once)."""
    from translume.app.relight import RelightEngine, load_transport
    from translume.assets.envmaps import load_environment
    from translume.assets.shapes import SPHERE_RADIUS_MM
    from translume.bake.pipeline import BakeParams, bake
    from translume.cache.store import CacheStore

    s = 20.0 / SPHERE_RADIUS_MM  # mean free path = radius / 20
    mat = Material((s, s, s), (0.0, 0.0, 0.0), eta=1.0, g=0.0, name="furnace")
    res = bake("sphere", mat, BakeParams(profile="thin-dipole"), store=CacheStore(tmp_path))
    data = load_transport(res)
    eng = RelightEngine(data)
    eng.set_environment(load_environment("white"))
    v = data.vertices.astype(np.float64)
    eye = v.mean(0) + np.array([0.0, 0.0, 10 * SPHERE_RADIUS_MM])
    w = eye - v
    seen = np.sum(data.normals * w, axis=1) > 0.05 * np.linalg.norm(w, axis=1)
    total = eng.shade(eye, ("multiple", "single"))[seen]
    assert np.abs(total - 1.0).max() < 0.03, (total.min(), total.max())
    # without the subtraction the first order is counted twice: 15% too bright
    paper = RelightEngine(load_transport(bake("sphere", mat, BakeParams(profile="dipole"),
                                              store=CacheStore(tmp_path))))
    paper.set_environment(load_environment("white"))
    assert paper.shade(eye, ("multiple", "single"))[seen].mean() > 1.08


def test_far_face_rule_removes_the_mottling_of_a_backlit_thin_slab():
    """Two faces of a flat slab 2 mm thick (skin1: samples 0.7 mm apart, so the far face's
    kernel is a few samples wide), light entering only through the back face: the
    transmission at the front vertices is uniform to 2% with the far-face rule, against
    the plane integral by a fine midpoint rule, and blotchy without it."""
    from translume.bake.hierarchy import apply_near_field, build_octree, evaluate_hierarchy, near_field, profile_lookup

    mat = get_material("skin1")
    pp = profile_params(mat, "thin-dipole")
    spacing = float(np.min(mat.mean_free_path))
    thick = 2.0
    g = np.arange(-25, 26) * spacing
    xx, yy = np.meshgrid(g, g)
    rng = np.random.default_rng(4)
    faces = []
    for z, nz in ((0.0, 1.0), (-thick, -1.0)):
        j = rng.uniform(-0.3, 0.3, (2,) + xx.shape) * spacing
        faces.append((np.stack([(xx + j[0]).ravel(), (yy + j[1]).ravel(), np.full(xx.size, z)], axis=1),
                      np.tile([0.0, 0.0, nz], (xx.size, 1))))
    pts = np.concatenate([f[0] for f in faces])
    nrm = np.concatenate([f[1] for f in faces])
    back = np.arange(len(pts)) >= xx.size
    areas = np.full(len(pts), spacing * spacing)
    offsets = np.arange(len(pts) + 1)
    index = np.zeros(len(pts), np.int32)
    values = back.astype(np.float64)        # unit irradiance on the back face only
    tree = build_octree(pts, areas, offsets, index, values, 1, node_terms=1, normals=nrm)
    x = np.concatenate([rng.uniform(-4 * spacing, 4 * spacing, (120, 2)), np.zeros((120, 1))], axis=1)
    xn = np.tile([0.0, 0.0, 1.0], (len(x), 1))
    table, r_max = profile_lookup(x, pts, pp)
    h = spacing / 4   # the transmission kernel is about 2 mm wide: h = spacing / 8 agrees to 1e-8
    f = (np.arange(-25 * 4 - 2, 25 * 4 + 2) + 0.5) * h
    fx, fy = np.meshgrid(f, f)
    fine = np.stack([fx.ravel(), fy.ravel(), np.full(fx.size, -thick)], axis=1)
    want = np.array([(evaluate_oriented(pp, p, [0, 0, 1.0], fine, [0, 0, -1.0]) * h * h).sum(0) for p in x])
    got = {}
    for label, near in (("point", None), ("near", near_field(pp, spacing))):
        _, _, val, _ = evaluate_hierarchy(tree, x, pts, areas, offsets, index, values, 1, table, r_max, 0.0, 1,
                                          margin=5 * spacing, oriented=(pp, xn, nrm), near=near)
        got[label] = val[:, 0, :].astype(np.float64)
    red = {k: float(np.abs(v[:, 0] / want[:, 0] - 1).max()) for k, v in got.items()}
    assert red["near"] < 0.02 < red["point"], red
    # the numpy reference of the rule (app.exact) gives the same numbers
    rd = evaluate_oriented(pp, x[:, None, :], xn[:, None, :], pts[None], nrm[None])
    ref = np.einsum("vsc,s->vc", apply_near_field(rd, near_field(pp, spacing), x, xn, pts, nrm, areas, pp),
                    areas * values)
    np.testing.assert_allclose(got["near"], ref, rtol=2e-4)


def test_the_default_profile_is_the_accuracy_tables_choice():
    """docs/ACCURACY.md chooses the default from its table: the lowest mean error (within the
    references' noise of better-dipole's since the traced key lights), the lowest MAE, and the
    only profile that passes the white furnace."""
    from translume.bake.params import BakeParams
    from translume.bake.profiles import DEFAULT_PROFILE, SUBTRACTS_SINGLE

    assert BakeParams().profile == DEFAULT_PROFILE == "thin-dipole"
    assert DEFAULT_PROFILE in SUBTRACTS_SINGLE  # the first order counted once (the furnace)
