"""Environment -> lighting cube -> Haar terms (app/lighting.py)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from translume.app import lighting as lg
from translume.assets import envmaps as em
from translume.bake import cubemap
from translume.bake.haar import ihaar_cube

needs_open3d = pytest.mark.skipif(not em.bundled_environments(), reason="Open3D skyboxes not installed")

# The OpenGL cube-map table (major axis -> sc, tc), written out here independently of
# bake.cubemap: s = (sc/|ma| + 1)/2 -> column, t = (tc/|ma| + 1)/2 -> row.
GL_TABLE = {
    0: lambda x, y, z: (-z, -y), 1: lambda x, y, z: (z, -y), 2: lambda x, y, z: (x, z),
    3: lambda x, y, z: (x, -z), 4: lambda x, y, z: (x, -y), 5: lambda x, y, z: (-x, -y),
}


def gl_texel(d, res):
    """(face, row, col) and the fractional position inside the texel, from the table above."""
    x, y, z = np.asarray(d, float) / np.linalg.norm(d)
    axis = int(np.argmax(np.abs([x, y, z])))
    ma = (x, y, z)[axis]
    face = 2 * axis + (ma < 0)
    sc, tc = GL_TABLE[face](x, y, z)
    s, t = (sc / abs(ma) + 1) / 2 * res, (tc / abs(ma) + 1) / 2 * res
    return (face, int(t), int(s)), (t % 1.0, s % 1.0)


def pixel_solid_angles(h, w):
    """Exact lat-long pixel solid angles by row (independent of the code under test): (h,)."""
    t = np.pi * np.arange(h + 1) / h
    return 2 * np.pi / w * (np.cos(t[:-1]) - np.cos(t[1:]))


@pytest.fixture(scope="module")
def park():
    return em.load_environment("park")


@pytest.fixture(scope="module")
def park_fast(park):
    return lg.LightingSource.from_environment(park, 32)


def test_direction_index_against_the_independent_gl_table():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(4000, 3))
    ties = np.array([[1, 1, 0], [1, 1, 1], [0, 1, 1], [-1, -1, 0], [1, 0, 0], [0, 0, -1], [-1, 1, -1]], float)
    d = np.concatenate([d, ties])  # (directions on texel edges round either way in gl_texel)
    for res in (1, 16, 32):
        want = []
        for x in d:
            (face, row, col), _ = gl_texel(x, res)
            want.append((face * res + min(row, res - 1)) * res + min(col, res - 1))
        np.testing.assert_array_equal(lg.direction_index(d, res), want)


@pytest.mark.parametrize("env", [em.make_white(4), em.make_white(16), em.make_white(64),
                                 em.Environment("equirect", np.ones((5, 13, 3)), "odd", "test"),
                                 em.Environment("cube", np.ones((6, 1, 1, 3)), "c1", "test"),
                                 em.Environment("cube", np.ones((6, 8, 8, 3)), "c8", "test"),
                                 em.Environment("cube", np.ones((6, 64, 64, 3)), "c64", "test")])
def test_source_solid_angles_integrate_to_4pi(env):
    d, dw, rad = lg.source_samples(env, 32)
    assert d.shape == (len(dw), 3) and rad.shape == (len(dw), 3) and rad.dtype == np.float32
    assert dw.sum() == pytest.approx(4 * np.pi, rel=1e-12)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    np.testing.assert_array_equal(rad, 1.0)
    pixels = env.data.size // 3
    assert len(dw) >= pixels  # coarse sources are supersampled, never merged here


@pytest.mark.parametrize("env", [em.make_white(4), em.make_white(32),
                                 em.Environment("cube", np.ones((6, 2, 2, 3)), "c2", "test"),
                                 em.Environment("cube", np.ones((6, 64, 64, 3)), "c64", "test")])
@pytest.mark.parametrize("footprint", [True, False])
def test_uniform_environment_gives_all_ones(env, footprint):
    rot = Rotation.random(random_state=7).as_matrix()
    for res in (8, 32):
        src = lg.LightingSource.from_environment(env, res)
        for r in (None, lg.rotation_y(33.0), rot):
            cube = src.cube(res, r, footprint=footprint)
            assert cube.shape == (6, res, res, 3)
            np.testing.assert_allclose(cube, 1.0, rtol=0, atol=1e-12)


@needs_open3d
def test_power_conservation_park(park, park_fast):
    accurate = lg.LightingSource.from_environment(park, 32, lg.ACCURATE_FOOTPRINT)
    total = park_fast.total_power()
    np.testing.assert_allclose(accurate.total_power(), total, rtol=1e-12)
    d, dw, rad = lg.source_samples(park)
    np.testing.assert_allclose((rad * dw[:, None]).sum(0), total, rtol=1e-6)
    np.testing.assert_allclose(lg.cube_power(park_fast.cube()), total, rtol=1e-12)  # nested texels: exact
    rots = [lg.rotation_y(a) for a in (5, 45, 77, 133, 250)] + \
        [Rotation.random(random_state=k).as_matrix() for k in range(4)]
    errs = {}
    for name, src in (("fast", park_fast), ("accurate", accurate)):
        errs[name] = max(np.abs(lg.cube_power(src.cube(32, r)) / total - 1).max() for r in rots)
    print(f"park power error over rotations: {errs}")
    assert errs["fast"] < 0.01 and errs["accurate"] < 0.005


@needs_open3d
def test_360_degree_rotation_is_identity(park_fast):
    assert np.array_equal(lg.rotation_y(360.0), np.eye(3))
    assert np.array_equal(lg.rotation_y(-90.0), lg.rotation_y(270.0))
    np.testing.assert_array_equal(park_fast.cube(32, lg.rotation_y(360.0)), park_fast.cube(32))
    r = lg.rotation_y(17.0)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-15)
    assert np.linalg.det(r) == pytest.approx(1.0)


def permute_90(cube):
    """What a +90 degree turn about +Y (x, y, z) -> (z, y, -x) does to a cube map, by hand:
    +X -> -Z, -Z -> -X, -X -> +Z, +Z -> +X with (row, col) unchanged; +Y turns by
    np.rot90(k=1), -Y by np.rot90(k=-1)."""
    out = np.empty_like(cube)
    for src, dst in ((0, 5), (5, 1), (1, 4), (4, 0)):
        out[dst] = cube[src]
    out[2] = np.rot90(cube[2], 1)
    out[3] = np.rot90(cube[3], -1)
    return out


@needs_open3d
def test_90_degree_rotation_permutes_texels(park, park_fast):
    r90 = lg.rotation_y(90.0)
    np.testing.assert_array_equal(r90 @ [1, 0, 0], [0, 0, -1])  # light from +X now comes from -Z
    # cube source at 256 binned at 256 (one sample per texel, nearest texel): a pure permutation
    samples = (cubemap.texel_directions(256).reshape(-1, 3), cubemap.texel_solid_angles(256).reshape(-1),
               park.data.reshape(-1, 3))
    src256 = lg.LightingSource.from_samples(*samples, resolution=256)
    c0 = src256.cube(256, footprint=False)
    np.testing.assert_allclose(c0, park.data, rtol=1e-15, atol=0)  # L dw / dw: one rounding
    np.testing.assert_allclose(src256.cube(256, r90, footprint=False), permute_90(c0), rtol=1e-15, atol=0)
    # the 32 target with footprints
    c0, c90 = park_fast.cube(32), park_fast.cube(32, r90)
    np.testing.assert_allclose(c90, permute_90(c0), rtol=1e-12, atol=0)
    # and against rotating texel centres analytically: L'(R d) = L(d)
    centres = cubemap.texel_directions(32).reshape(-1, 3)
    back = np.array([gl_texel(r90.T @ c, 32)[0] for c in centres])
    np.testing.assert_allclose(c90.reshape(-1, 3), c0[back[:, 0], back[:, 1], back[:, 2]], rtol=1e-12)


def test_markers_land_in_the_texel_of_their_direction():
    env = em.load_environment("markers")
    h, w = env.data.shape[:2]
    dw = pixel_solid_angles(h, w)
    src = lg.LightingSource.from_environment(env, 32, max_footprint=0.25)
    cube = src.cube(32)
    area = cubemap.texel_solid_angles(32)
    seen = np.zeros(cube.shape[:3], bool)
    powers = {}
    for name, rgb, d in em.MARKERS:
        d = np.asarray(d) / np.linalg.norm(d)
        # the lat-long pixel at d (inverse of the Mitsuba mapping) has the marker colour
        theta, phi = np.arccos(d[1]), np.arctan2(d[0], -d[2]) % (2 * np.pi)
        np.testing.assert_array_equal(env.data[int(theta / np.pi * h), int(phi / (2 * np.pi) * w)], rgb)
        (f, r, c), frac = gl_texel(d, 32)
        assert min(frac) > 0.2 and max(frac) < 0.8, (name, frac)  # well inside: unambiguous
        disc = np.all(env.data == rgb, axis=-1)
        power = powers[name] = np.asarray(rgb) * (disc * dw[:, None]).sum()
        np.testing.assert_allclose(cube[f, r, c] * area[f, r, c], power, rtol=1e-9, atol=1e-15, err_msg=name)
        seen[f, r, c] = True
    assert np.all(cube[~seen] == 0.0)
    # default settings: colour stays in its texel, >= 99% of the power
    fast = lg.lighting_cube(env, 32)
    for name, rgb, d in em.MARKERS:
        (f, r, c), _ = gl_texel(d, 32)
        got = fast[f, r, c] * area[f, r, c]
        assert np.all((got > 0) == (np.asarray(rgb) > 0)), name
        assert got.sum() > 0.99 * powers[name].sum(), name


def test_rotation_moves_light_from_d_to_rotation_times_d():
    env = em.load_environment("markers")
    rot = lg.rotation_y(90.0)
    cube = lg.lighting_cube(env, 32, rot)
    for name, rgb, d in em.MARKERS:
        (f, r, c), _ = gl_texel(rot @ np.asarray(d), 32)
        assert np.all((cube[f, r, c] > 0) == (np.asarray(rgb) > 0)), name


def test_sun_carries_its_exact_power():
    env = em.load_environment("sun")
    h, w = env.data.shape[:2]
    dw = pixel_solid_angles(h, w)
    lit = env.data[..., 0] == em.SUN_RADIANCE
    sun_dw = (lit * dw[:, None]).sum()
    sun_power = em.SUN_RADIANCE * sun_dw
    area = cubemap.texel_solid_angles(32)
    accurate = lg.LightingSource.from_environment(env, 32, lg.ACCURATE_FOOTPRINT)
    fast = lg.LightingSource.from_environment(env, 32)
    for deg in (0.0, 10.0, 37.0, 90.0):  # the sun lies well inside one texel
        rot = lg.rotation_y(deg)
        (f, r, c), frac = gl_texel(rot @ np.array(em.SUN_DIRECTION), 32)
        assert 0.2 < min(frac) and max(frac) < 0.8
        texel = accurate.cube(32, rot)[f, r, c, 0] * area[f, r, c]
        assert texel - em.SUN_SKY * (area[f, r, c] - sun_dw) == pytest.approx(sun_power, rel=1e-9)
        near = fast.cube(32, rot)[f, max(r - 1, 0):r + 2, max(c - 1, 0):c + 2, 0]  # merged pixels may
        a = area[f, max(r - 1, 0):r + 2, max(c - 1, 0):c + 2]                    # cross the edge
        assert ((near - em.SUN_SKY) * a).sum() + em.SUN_SKY * sun_dw == pytest.approx(sun_power, rel=0.01)
    # point-sampling the map at the texel centres (what the binning avoids) multiplies the
    # sun when a centre hits it (here: it sits on one) and misses it when none does
    for deg, lo, hi in ((0.0, 5.0, np.inf), (10.0, 0.0, 0.5)):
        centres = cubemap.texel_directions(32).reshape(-1, 3) @ lg.rotation_y(deg)
        theta = np.arccos(np.clip(centres[:, 1], -1, 1))
        phi = np.arctan2(centres[:, 0], -centres[:, 2]) % (2 * np.pi)
        point = env.data[(theta / np.pi * h).astype(int), (phi / (2 * np.pi) * w).astype(int), 0]
        excess = ((point - np.where(point > 1, em.SUN_SKY, point)) * area.reshape(-1)).sum()
        assert lo <= excess / sun_power < hi


def test_sun_power_when_it_straddles_texels():
    env = em.load_environment("sun")
    src = lg.LightingSource.from_environment(env, 32, lg.ACCURATE_FOOTPRINT)
    for deg in (45.0, 133.0, 200.0):
        cube = src.cube(32, lg.rotation_y(deg))
        np.testing.assert_allclose(lg.cube_power(cube), src.total_power(), rtol=3e-3)


def test_top_terms_selection_and_ties():
    coeffs = np.zeros((10, 3))
    coeffs[[7, 2, 5, 9], 0] = [3.0, -3.0, 5.0, 1.0]
    coeffs[4] = [0.0, 0.0, 4.0]
    idx, val = lg.top_terms(coeffs, 3)
    np.testing.assert_array_equal(idx, [5, 4, 2])  # |5| > |4| > |3| = |-3| (tie: lower index)
    np.testing.assert_array_equal(val, coeffs[[5, 4, 2]])
    np.testing.assert_array_equal(lg.top_terms(coeffs, 4)[0], [5, 4, 2, 7])
    np.testing.assert_array_equal(lg.top_terms(coeffs, 100)[0][:5], [5, 4, 2, 7, 9])
    assert lg.top_terms(coeffs, 0)[0].shape == (0,)
    weights = np.ones(10)
    weights[9] = 100.0  # heavy transport energy on coefficient 9 (1 * 100 > 25)
    np.testing.assert_array_equal(lg.top_terms(coeffs, 2, weights)[0], [9, 5])
    rng = np.random.default_rng(5)
    big = rng.normal(size=(6144, 3))
    idx, _ = lg.top_terms(big, 100)
    order = np.argsort(-(big ** 2).sum(1), kind="stable")[:100]
    np.testing.assert_array_equal(idx, order)


@needs_open3d
def test_top_terms_reconstruction_error_decreases_with_L(park_fast):
    cube = park_fast.cube(32, lg.rotation_y(30.0))
    vec = lg.lighting_vector(cube)
    assert vec.shape == (6 * 32 * 32, 3)
    assert (vec ** 2).sum() == pytest.approx((cube ** 2).sum(), rel=1e-12)  # orthonormal
    errors = []
    for L in (8, 32, 128, 512, 2048, 6144):
        idx, val = lg.top_terms(vec, L)
        sparse = np.zeros_like(vec)
        sparse[idx] = val
        recon = np.moveaxis(ihaar_cube(sparse.T, 32), 0, -1)
        errors.append(np.sqrt(((recon - cube) ** 2).sum() / (cube ** 2).sum()))
    print("relative L2 error by L:", np.round(errors, 5))
    assert all(a > b for a, b in zip(errors, errors[1:-1]))
    assert errors[-1] < 1e-12 and errors[2] < 0.2


def test_sample_cube_and_prefiltered_cube():
    rng = np.random.default_rng(3)
    cube = rng.random((6, 8, 8, 3))
    np.testing.assert_array_equal(lg.sample_cube(cube, cubemap.texel_directions(8)), cube)
    np.testing.assert_allclose(lg.prefiltered_cube(np.ones((6, 8, 8, 3)), 20.0), 1.0, rtol=1e-12)
    delta = np.zeros((6, 8, 8, 1))
    delta[4, 3, 3] = 1.0  # a point-like light on +Z
    d = cubemap.texel_directions(8)[4, 3, 3]
    out = lg.prefiltered_cube(delta, 50.0)
    assert np.unravel_index(np.argmax(out[..., 0]), out.shape[:3]) == (4, 3, 3)
    cosang = cubemap.texel_directions(8).reshape(-1, 3) @ d
    vals = out.reshape(-1)
    assert np.all(vals[cosang < 0] == 0.0)
    far, near = vals[cosang < 0.5].max(), vals[cosang > 0.99].min()
    assert far < 1e-6 * near
    sharp = lg.prefiltered_cube(delta, 1e6)
    assert sharp[4, 3, 3, 0] == pytest.approx(1.0, rel=1e-6)
    assert lg.prefiltered_cube(delta, roughness=0.3, resolution=4).shape == (6, 4, 4, 1)
    assert lg.roughness_to_exponent(1.0) == 0.0
    with pytest.raises(ValueError):
        lg.prefiltered_cube(delta, 10.0, roughness=0.2)


@needs_open3d
def test_benchmark_rotation_reports_timings():
    result = lg.benchmark_rotation(repeats=3)
    print("rotation timing (ms):", {k: round(v["median_ms"], 2) for k, v in result.items()})
    assert set(result) == {"fast", "accurate"} and all(v["median_ms"] > 0 for v in result.values())


def test_top_terms_by_index_is_the_brute_force_selection():
    """The engine's fast selection (ascending indices) against a stable argsort, with ties and weights."""
    rng = np.random.default_rng(0)
    for trial in range(60):
        c = rng.random((6144, 3)) if trial % 3 else np.round(rng.random((6144, 3)) * 4) / 4  # many ties
        w = rng.random(6144) if trial % 2 else None
        n = int(rng.integers(1, 6145))
        imp = (c * c).sum(1) * (1.0 if w is None else w)
        want = np.sort(np.argsort(-imp, kind="stable")[:n])
        got = lg.top_terms_by_index(c, n, w)
        assert np.array_equal(got, want), trial
        np.testing.assert_array_equal(np.sort(lg.top_terms(c, n, w)[0]), want)
