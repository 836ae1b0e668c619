"""The open-sky split of single scattering and the baseline (app.opensky, bake version 16)."""

from __future__ import annotations

import numpy as np
import pytest

from translume.app.opensky import OpenSky, azimuth_pairs, bin16, open_sky_exact, vertex_taps
from translume.assets.materials import get_material
from translume.bake.haar import haar_cube
from translume.bake.phase import factor_phase

from tests.test_single import run_kernel


def _sky(mat, factors, flags):
    return OpenSky(flags, factors.light, factors.modes, factors.rho_max, mat.eta, mat.sigma_s / mat.sigma_t)


def _cube(rng, sky_level=1.0):
    """A lighting cube with a bright small patch (a halo) and a smooth sky."""
    from translume.bake.cubemap import texel_directions

    d = texel_directions(32).reshape(-1, 3)
    sun = np.array([0.3, -0.2, -0.93])
    sun /= np.linalg.norm(sun)
    halo = np.exp((d @ sun - 1.0) / 0.02)[:, None] * np.array([40.0, 30.0, 20.0])
    sky = sky_level * ((1.2 + d[:, 1:2]) * np.array([0.4, 0.5, 0.7]) + 0.05 * rng.random((len(d), 3)))
    return (halo + sky).reshape(6, 32, 32, 3)


def _unit(rng, n):
    x = rng.normal(size=(n, 3))
    return x / np.linalg.norm(x, axis=1, keepdims=True)


@pytest.mark.parametrize("name", ["paper-teapot", "ketchup"])
def test_stored_vector_plus_the_open_sky_is_the_transport(name):
    """Untruncated, the vector a split vertex stores (T - A) plus app.opensky's exact <A, L>
    is the plain transport's <T, L>, with random visibility and thickness: the bake's A and
    the run time's are the same function, and bin16 is the lighting the 16 x 16 texels see
    through the 32 x 32 Haar basis."""
    rng = np.random.default_rng(3)
    mat = get_material(name)
    factors = factor_phase(mat.g, 9, mat.eta)
    n = _unit(rng, 24)
    vis = rng.random((24, 6, 16, 16)) < 0.7
    thick = rng.uniform(0.2, 30.0, 24)
    plain, bplain, *_ = run_kernel(vis, n, thick, mat, factors, 0, split=0)
    split, bsplit, *_ = run_kernel(vis, n, thick, mat, factors, 0, split=2)
    cube = _cube(rng)
    L = haar_cube(np.moveaxis(cube, -1, 0)).T                     # (6144, 3)
    k = factors.terms
    chan = np.arange(3 * k) % 3
    want = np.einsum("vjc,jc->vc", plain, L[:, chan])
    sky = _sky(mat, factors, np.ones((24, 2), np.uint8))
    got = np.einsum("vjc,jc->vc", split, L[:, chan]) + open_sky_exact(sky, "single", n, cube, np.arange(24))
    np.testing.assert_allclose(got, want, atol=1e-9 * np.abs(want).max())
    assert np.abs(split).max() > 0.1 * np.abs(plain).max()  # the split changed what is stored
    want_b = bplain @ L
    got_b = bsplit @ L + open_sky_exact(sky, "baseline", n, cube, np.arange(24))
    np.testing.assert_allclose(got_b, want_b, atol=1e-9 * np.abs(want_b).max())


@pytest.fixture(scope="module")
def sphere_bakes(tmp_path_factory):
    """A 2,562-vertex sphere 30 mm across in skin1, baked with and without the split (32 terms
    per vertex, the fixed allocation: the adaptive one, bake version 17, hides part of the leak
    by spending more terms on it)."""
    from translume.assets.shapes import icosphere
    from translume.bake import chunks
    from translume.bake.pipeline import BakeParams, bake
    from translume.cache.store import CacheStore
    from tests.test_robustness import write_ply

    v, t = icosphere(4, 15.0)
    path = write_ply(tmp_path_factory.mktemp("mesh") / "ball.ply", v, t)
    out = {}
    for split in (0, 1):
        chunks.OPEN_SKY_SPLIT = split
        try:
            store = CacheStore(tmp_path_factory.mktemp(f"cache{split}"))
            out[split] = (bake(str(path), get_material("skin1"), BakeParams(max_samples=1500, allocation="fixed"),
                               store=store), store,
                          path)
        finally:
            chunks.OPEN_SKY_SPLIT = 1
    return out


def test_the_split_takes_the_halo_below_the_horizon_out_of_a_sphere(sphere_bakes):
    """park at 270 degrees: the sun low behind one side of a sphere.  Without the split the
    32-term cuts of the vertices facing away from it let its halo in from below their
    horizon (single scattering p99 about 90% against the exact reference on the 10k sphere
    of bench quality); with it every vertex stores T - A (a convex thick part: almost
    nothing) and the open sky is exact."""
    from translume.app.bench_quality import compare
    from translume.app.exact import exact_baseline, exact_single
    from translume.app.lighting import LightingSource, lighting_cube, rotation_y
    from translume.app.relight import RelightEngine, bake_inputs, load_transport
    from translume.assets.envmaps import load_environment
    from translume.bake.mesh import load_mesh
    from translume.bake.single import vertex_thickness

    src = LightingSource.from_environment(load_environment("park"), 32)
    cube = lighting_cube(src, 32, rotation_y(270.0)).astype(np.float32)
    stats = {}
    for split, (res, store, path) in sphere_bakes.items():
        data = load_transport(res)
        assert (data.open_sky is not None) == bool(split)
        m, _, material, _ = bake_inputs(res, store)
        mesh = load_mesh(str(path), m.get("unit_mm"))
        v, nrm = mesh.vertices_mm, mesh.vertex_normals
        eye = v.mean(0) + np.array([0.0, 10.0, 90.0])
        diag = float(np.linalg.norm(v.max(0) - v.min(0)))
        thick = vertex_thickness(v, mesh.triangles, v, nrm, 2e-4 * diag, diag)
        want = exact_single(mesh, nrm, thick, material, cube[None], eye, 2e-4 * diag)[0]
        want_b = exact_baseline(mesh, nrm, data.albedo, cube[None], 2e-4 * diag)[0]
        eng = RelightEngine(data, key_visibility="traced")  # as bench quality and translume render
        eng.set_lighting(cube)
        facing = np.sum((eye - v) * nrm, axis=1) > 0
        stats[split] = (compare(eng.shade(eye, ("single",)).astype(np.float64), want, facing),
                        compare(eng.shade(eye, ("baseline",)).astype(np.float64), want_b, facing))
        if split:
            assert data.open_sky.flags.mean() > 0.99
    assert stats[0][0]["p99"] > 0.3, stats[0]                        # the leak
    assert stats[1][0]["p99"] < 0.1 and stats[1][0]["mean"] < 0.02, stats[1]
    assert stats[1][1]["p99"] < 0.05 and stats[1][1]["p99"] < 0.5 * stats[0][1]["p99"], stats


def test_the_grid_interpolation_follows_the_exact_open_sky():
    """The node grid (bilinear in theta and phi, the azimuthal pairs turned into each vertex's
    tangent frame) against the per-vertex sum, g = 0.5 (K = 8: orders up to 3), at random
    normals and at the poles and the tangent frame's seam (n_z = 0)."""
    rng = np.random.default_rng(5)
    mat = get_material("paper-teapot")
    factors = factor_phase(mat.g, 9, mat.eta)
    assert factors.max_mode >= 2
    n = np.concatenate([_unit(rng, 400), [[0, 0, 1], [0, 0, -1], [1e-7, 0, 1], [0.6, 0.8, 0.0], [0.6, 0.8, 1e-6],
                                          [0.6, 0.8, -1e-6]]])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    sky = _sky(mat, factors, np.ones((len(n), 2), np.uint8))
    cube = _cube(rng)
    sums = sky.node_sums(cube)
    for group, cols in (("single", 3 * factors.terms), ("baseline", 3)):
        got = np.zeros((len(n), cols), np.float32)
        sky.add_products(group, n, sums, got)
        want = open_sky_exact(sky, group, n, cube, np.arange(len(n)))
        # nodes 5.6 degrees apart against a halo that falls by e over 11 degrees: a few
        # percent of each term's largest value at worst, well under 2% at the 99th percentile
        err = np.abs(got - want).max(axis=0) / np.abs(want).max(axis=0)
        assert err.max() < 0.04, (group, err)
        rel = np.abs(got[:, :3] - want[:, :3]) / np.abs(want[:, :3])
        assert np.percentile(rel, 99) < 0.02, (group, np.percentile(rel, 99))
        # the rotation matters: without it the odd orders' products of a frame-seam pair differ
        if group == "single":
            big = np.abs(want[:, 3:]).max() > 0.05 * np.abs(want[:, :3]).max()
            assert big


def test_azimuth_pairs_find_the_cos_and_sin_terms():
    factors = factor_phase(0.5, 9, 1.3)
    pair = azimuth_pairs(factors.modes, factors.light)
    for k, p in enumerate(pair):
        if factors.modes[k] > 0:
            assert factors.modes[p] == -factors.modes[k]
            np.testing.assert_array_equal(factors.light[k], factors.light[p])
        else:
            assert p == -1


def test_vertex_taps_are_a_partition_of_unity_on_the_grid():
    rng = np.random.default_rng(6)
    n = _unit(rng, 1000)
    nodes, w, rot = vertex_taps(n)
    np.testing.assert_allclose(w.sum(1), 1.0)
    assert (w >= 0).all() and nodes.min() >= 0
    np.testing.assert_allclose(np.linalg.norm(rot, axis=1), 1.0)


def test_bin16_is_the_mean_of_each_block():
    c = np.arange(6 * 32 * 32 * 3, dtype=np.float64).reshape(6, 32, 32, 3)
    b = bin16(c).reshape(6, 16, 16, 3)
    np.testing.assert_allclose(b[2, 3, 5], c[2, 6:8, 10:12].mean(axis=(0, 1)))


def test_the_split_keeps_the_bake_colour_tolerance():
    from translume.bake.single import COLOUR_FIT_TOLERANCE
    from translume.bake.single_kernels import SPLIT_COLOUR_TOLERANCE

    assert SPLIT_COLOUR_TOLERANCE == COLOUR_FIT_TOLERANCE
