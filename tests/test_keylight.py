"""Key lights (app.keylight) and the non-negative projection (app.positivity).

The split is checked texel by texel; the exact per-vertex terms against a plain numpy
evaluation of the same formulas from the unpacked visibility; and on a real bake with
the paper's g = 0.5 under a sun, the engine's single scattering against the brute-force
reference of app.exact (exact HG phase, visibility at the lighting resolution, closed-form
depth integral): the pure wavelet path shows bands and negative speckle there, the key
lights do not.
"""

import math

import numpy as np
import pytest

from translume.app.keylight import KEY_FRACTION, key_light_terms, split_key_lights, visibility_taps
from translume.app.positivity import project_nonnegative, vertex_areas
from translume.bake.cubemap import texel_directions, texel_solid_angles


def sun_cube(direction=(0.3, 0.8, -0.5), sky=0.2, sun=5e3, r=32):
    cube = np.full((6, r, r, 3), sky, np.float64)
    cube[..., 2] *= 1.5  # a bluish sky
    d = np.asarray(direction, np.float64)
    d /= np.linalg.norm(d)
    dots = texel_directions(r) @ d
    f, i, j = np.unravel_index(np.argmax(dots), dots.shape)
    cube[f, i, j] = [sun, 0.9 * sun, 0.8 * sun]
    return cube, (f, i, j)


def test_split_is_exact_texel_by_texel():
    cube, (f, i, j) = sun_cube()
    rem, dirs, dw, excess = split_key_lights(cube)
    assert len(dirs) == 1
    back = rem.astype(np.float64).copy()
    back[f, i, j] += excess[0]
    np.testing.assert_allclose(back, cube, rtol=1e-6)
    np.testing.assert_allclose(dirs[0], texel_directions(32)[f, i, j])
    assert dw[0] == pytest.approx(texel_solid_angles(32)[f, i, j])
    # the remainder is the sky: the sun texel now holds its neighbourhood's median
    np.testing.assert_allclose(rem[f, i, j], cube[f, i, j - 1 if j else j + 1], rtol=1e-6)


@pytest.mark.parametrize("cube", [np.ones((6, 32, 32, 3)), np.zeros((6, 32, 32, 3))])
def test_no_key_light_in_a_smooth_or_black_sky(cube):
    rem, dirs, _, _ = split_key_lights(cube)
    assert len(dirs) == 0
    np.testing.assert_array_equal(rem, cube)


def test_a_dim_spot_is_not_a_key_light():
    cube, (f, i, j) = sun_cube(sun=1.0)  # 5x the sky, but far below KEY_FRACTION of the power
    power = (cube @ [0.2126, 0.7152, 0.0722]) * texel_solid_angles(32)
    assert power[f, i, j] < KEY_FRACTION * power.sum()
    assert len(split_key_lights(cube)[1]) == 0


def test_key_terms_match_a_numpy_evaluation_of_the_same_formulas():
    """Baseline products and single-scattering light side from key_light_terms against numpy,
    on random normals, random visibility bits, random thickness; the visibility from the
    bits (the table) and from a traced (V, M) array."""
    from translume.bake.single import unpack_visibility

    rng = np.random.default_rng(5)
    nv = 200
    n = rng.normal(size=(nv, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    vis = rng.integers(0, 256, (nv, 192), dtype=np.uint8)
    thick = rng.uniform(0.2, 20.0, nv)
    dirs = rng.normal(size=(3, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    dw = np.array([1e-3, 2e-3, 5e-4])
    excess = rng.uniform(1.0, 100.0, (3, 3))
    eta, s_s, s_t = 1.3, np.array([1.4, 1.6, 2.0]), np.array([1.5, 2.0, 2.1])
    taps, tapw = visibility_taps(dirs)
    bits = unpack_visibility(vis).reshape(nv, -1).astype(np.float64)
    table = np.einsum("vmt,mt->vm", bits[:, taps], tapw)                 # bilinear visibility
    traced = rng.integers(0, 2, (nv, 3)).astype(np.float64)              # a traced one (0/1 per key)
    for kvis, v in ((np.zeros((0, 3)), table), (traced, traced)):
        _check_key_light_terms(n, vis, thick, dirs, dw, excess, eta, s_s, s_t, taps, tapw, kvis, v)


def _check_key_light_terms(n, vis, thick, dirs, dw, excess, eta, s_s, s_t, taps, tapw, kvis, v):
    from translume.bake.profiles import fresnel_transmittance
    from translume.bake.spherical import refract_directions

    nv = len(n)
    base = np.zeros((nv, 3), np.float32)
    ka = np.zeros((nv, 3, 3), np.float32)
    key_light_terms(n.astype(np.float32), vis, thick, dirs, dw, excess, taps, tapw, kvis, eta, s_s, s_t,
                    base, ka)
    cos = n @ dirs.T
    lit = cos > 0
    want_base = np.einsum("vm,mc->vc", np.where(lit, v * cos, 0.0) * dw, excess)
    np.testing.assert_allclose(base, want_base, rtol=1e-5, atol=1e-6)
    for m in range(3):  # (unlit vertices give junk below the horizon: masked out)
        wi = refract_directions(dirs[m], n, eta)[0]
        cos_t = np.sum(wi * n, axis=1)
        a = s_t[None, :] * (1.0 + 1.0 / np.where(lit[:, m], cos_t, 1.0))[:, None]
        depth = -np.expm1(-a * thick[:, None]) / a * (1.0 + 1.0 / np.where(lit[:, m], cos_t, 1.0))[:, None]
        want = (v[:, m] * fresnel_transmittance(eta, np.clip(cos[:, m], 0, 1)) * dw[m])[:, None] * s_s * depth \
            * excess[m]
        want = np.where(lit[:, m, None], want, 0.0)
        np.testing.assert_allclose(ka[:, m], want, rtol=2e-5, atol=1e-6)


def test_projection_keeps_the_mean_and_removes_negatives():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [2, 0, 0], [2, 1, 0]], np.float64)
    t = np.array([[0, 1, 2], [1, 3, 2], [1, 4, 3], [4, 5, 3]])
    area = vertex_areas(v, t)
    assert area.sum() == pytest.approx(2.0)
    x = np.array([[1.0, 2.0], [-0.1, 2.0], [0.5, -0.3], [2.0, 1.0], [0.3, 0.0], [1.0, 1.0]], np.float32)
    before = area @ x.astype(np.float64)
    assert project_nonnegative(x, area) == 2
    assert (x >= 0).all()
    np.testing.assert_allclose(area @ x.astype(np.float64), before, rtol=1e-6)
    y = np.ones((6, 2), np.float32)
    assert project_nonnegative(y, area) == 0 and (y == 1).all()  # nothing negative: untouched


# ----------------------------------------------------------------------------- on a real bake

@pytest.fixture(scope="module")
def paper_bake(tmp_path_factory):
    from translume.assets.materials import get_material
    from translume.bake.pipeline import BakeParams, bake
    from translume.cache.store import CacheStore

    store = CacheStore(tmp_path_factory.mktemp("cache"))
    res = bake("teapot-small", get_material("paper-teapot"), BakeParams(max_samples=800), store=store)
    return res, store


def test_single_scattering_under_a_sun_has_no_bands_with_g_one_half(paper_bake):
    """g = 0.5, the sun behind the teapot (forward scattering toward the eye): the 32-term
    Haar cut read at the sun's direction rings (bands, negative speckle); with key lights
    the engine follows the exact reference."""
    from translume.app.bench_quality import compare
    from translume.app.render.camera import frame_object
    from translume.app.exact import exact_single
    from translume.app.relight import RelightEngine, bake_inputs, load_transport
    from translume.bake.mesh import load_mesh
    from translume.bake.single import vertex_thickness

    res, store = paper_bake
    data = load_transport(res)
    assert data.has_key_lights and data.g == 0.5
    m, _, material, _ = bake_inputs(res, store)
    mesh = load_mesh(m["mesh"], m.get("unit_mm"))
    v, nrm = mesh.vertices_mm, mesh.vertex_normals
    eye = np.asarray(frame_object(data.vertices, 320, 240).eye, np.float64)
    sun_dir = -(eye - v.mean(0)) / np.linalg.norm(eye - v.mean(0)) + np.array([0.0, 0.6, 0.0])
    cube, _ = sun_cube(direction=sun_dir)
    diag = float(np.linalg.norm(v.max(0) - v.min(0)))
    offset = 2e-4 * diag
    thick = vertex_thickness(v, mesh.triangles, v, nrm, offset, diag)
    exact = exact_single(mesh, nrm, thick, material, cube, eye, offset)[0]
    facing = np.sum((eye - v) * nrm, axis=1) > 0
    stats = {}
    for keys in (False, True):
        eng = RelightEngine(data, key_lights=keys, nonnegative=keys)
        eng.set_lighting(cube.astype(np.float32))
        stats[keys] = compare(eng.shade(eye, ("single",)).astype(np.float64), exact, facing)
    # the bands (negative speckle: 1-2% of the vertices with version 17's cap of 128 terms,
    # 0.56% with version 19's 256)
    assert stats[False]["p99"] > 0.5 and stats[False]["negative"] > 0.003, stats[False]
    assert stats[True]["negative"] == 0.0, stats[True]
    # what remains is the sky's share through the K = 9 phase products (about 20% at
    # p99 on a white sky alone, docs/BENCHMARKS.md): the sun's share is exact
    assert stats[True]["p99"] < 0.5 * stats[False]["p99"], stats
    assert stats[True]["mean"] < 0.5 * stats[False]["mean"], stats


def test_engine_products_are_never_negative_and_keep_the_mean(paper_bake):
    from translume.app.relight import RelightEngine, load_transport

    res, _ = paper_bake
    data = load_transport(res)
    cube, _ = sun_cube(direction=(-0.4, 0.3, 0.9))
    plain = RelightEngine(data, key_lights=False, nonnegative=False)
    plain.set_lighting(cube.astype(np.float32))
    eng = RelightEngine(data, key_lights=False)
    eng.set_lighting(cube.astype(np.float32))
    area = vertex_areas(data.vertices, data.triangles)
    for name in ("multiple", "baseline"):
        got = eng.products[name].astype(np.float64)
        assert got.min() >= 0.0, name
        np.testing.assert_allclose(area @ got, area @ plain.products[name].astype(np.float64), rtol=1e-4)


def test_shade_kernel_key_lights_equal_the_float64_formula(paper_bake):
    """The view change shades the key lights inside the shade kernel, in float32; the float64
    key_single_shade (a separate pass with the exact Fresnel) gives the same radiance."""
    from translume.app.keylight import key_single_shade
    from translume.app.relight import RelightEngine, load_transport

    res, _ = paper_bake
    data = load_transport(res)
    cube, _ = sun_cube(direction=(-0.4, 0.3, 0.9))
    eng = RelightEngine(data)
    eng.set_lighting(cube.astype(np.float32))
    assert eng._keys is not None and eng._keys[0].shape[1] == 1
    eye = data.vertices.mean(0) + np.array([-40.0, 30.0, 90.0])
    got = eng.shade(eye, ("single",)).astype(np.float64)
    keys, eng._keys = eng._keys, None
    want = eng.shade(eye, ("single",))               # the wavelet path alone
    key_single_shade(data.vertices, data.normals, eye, float(data.eta), float(data.g), keys[0], keys[1], want)
    lit = want.max(1) > 1e-3 * want.max()
    keyed = np.abs(got - eng.shade(eye, ("single",))).max(1) > 1e-3 * want.max()
    assert keyed.sum() > 100  # the key light changes the image
    np.testing.assert_allclose(got[lit], want[lit], rtol=2e-4, atol=1e-6 * want.max())


def test_traced_key_visibility_gives_the_sun_shadows_of_the_exact_reference(paper_bake):
    """A low sun that makes the spout and handle cast shadows on the body: the 16x16 table
    spreads each shadow edge over four texel directions up to 5.6 degrees apart (shifted
    copies of the shadow, a staircase); a ray along the sun gives the exact reference's
    edge, so the baseline's tail at the shadow edges goes."""
    from translume.app.bench_quality import compare
    from translume.app.exact import exact_baseline
    from translume.app.keylight import ray_offset, traced_key_visibility
    from translume.app.relight import RelightEngine, bake_inputs, load_transport
    from translume.bake.mesh import load_mesh
    from translume.bake.vis_embree import EmbreeScene

    res, store = paper_bake
    data = load_transport(res)
    m, _, _, _ = bake_inputs(res, store)
    mesh = load_mesh(m["mesh"], m.get("unit_mm"))
    v, nrm = mesh.vertices_mm, mesh.vertex_normals
    cube, _ = sun_cube(direction=(-0.9, 0.35, 0.25))
    exact = exact_baseline(mesh, nrm, data.albedo, cube, 2e-4 * float(np.linalg.norm(v.max(0) - v.min(0))))[0]
    everywhere = np.ones(len(v), bool)
    stats = {}
    for kv in ("table", "edges", "traced"):
        eng = RelightEngine(data, key_visibility=kv)
        eng.set_lighting(cube.astype(np.float32))
        eye = v.mean(0)  # the baseline is view independent
        stats[kv] = compare(eng.shade(eye, ("baseline",)).astype(np.float64), exact, everywhere)
    # the traced rays are the reference's own rays toward the key texel (mesh units here,
    # millimetres there: the same rays scaled)
    _, kd, _, _ = split_key_lights(cube.astype(np.float32))
    traced, rays = traced_key_visibility(EmbreeScene(data.vertices, data.triangles), data.vertices, data.normals,
                                         kd, ray_offset(data.vertices))
    assert traced.shape == (len(v), 1) and 0.05 < traced.mean() < 0.6
    assert rays == int(np.count_nonzero(data.normals.astype(np.float64) @ kd.T > 0))  # one per lit vertex
    assert stats["table"]["p99"] > 0.15 and stats["table"]["max"] > 1.0, stats  # the staircase at the edges
    assert stats["traced"]["p99"] < 0.05 and stats["traced"]["max"] < 0.1, stats  # about 2% and 4% here
    assert stats["traced"]["mean"] < stats["table"]["mean"], stats
    # rays only where the table's bits disagree: the same edges (the viewer's sharpening)
    assert stats["edges"]["p99"] < 0.05 and stats["edges"]["max"] < 0.1, stats
    with pytest.raises(Exception, match="key_visibility"):
        RelightEngine(data, key_visibility="rays")
    print({k: {f: round(v[f], 4) for f in ("mean", "p99", "max")} for k, v in stats.items()})


def test_shaded_single_scattering_is_projected_to_non_negative_keeping_its_mean(paper_bake):
    """park at 270 degrees: the remainder (the sun's halo and the sky) read through the
    cut shades some vertices' single scattering below zero (14 here at bake version 16, one
    since version 17 keeps more terms where a vertex needs them); the engine sets
    them to zero and scales the rest by one factor per channel, so the surface integral of
    the single scattering toward the eye is unchanged."""
    from translume.app.lighting import LightingSource
    from translume.app.positivity import vertex_areas
    from translume.app.relight import RelightEngine, load_transport
    from translume.app.render.camera import frame_object
    from translume.assets.envmaps import load_environment

    res, _ = paper_bake
    data = load_transport(res)
    src = LightingSource.from_environment(load_environment("park"), 32)
    eye = np.asarray(frame_object(data.vertices, 320, 240).eye, np.float64)
    got = {}
    for proj in (False, True):
        eng = RelightEngine(data, nonnegative=proj)
        eng.set_environment(src, 270.0)
        got[proj] = eng.shade(eye, ("single",)).astype(np.float64)
    area = vertex_areas(data.vertices, data.triangles)
    plain, projected = got[False], got[True]
    assert (plain < 0).any(axis=1).sum() >= 1, "no negative single scattering to project here"
    assert not (projected < 0).any()
    np.testing.assert_allclose(area @ projected, area @ plain, rtol=1e-5)
    for c in range(3):  # one factor per channel, within a fraction of a percent of 1
        pos = plain[:, c] > 0
        r = projected[pos, c] / plain[pos, c]
        assert np.ptp(r) < 1e-4 and abs(r.mean() - 1) < 5e-3


# ----------------------------------------------------------------------------- the sun's multiple scattering

def _exact_multiple(res, store, cube):
    from translume.app.exact import exact_multiple
    from translume.app.relight import bake_inputs
    from translume.bake.mesh import load_mesh

    m, irr, material, params = bake_inputs(res, store)
    mesh = load_mesh(m["mesh"], m.get("unit_mm"))
    a = irr.arrays
    return exact_multiple(mesh, a["points"], a["normals"], a["areas"], material, params.get("profile", "dipole"),
                          np.asarray(cube, np.float64)[None], float(irr.meta["offset_mm"]),
                          spacing_mm=float(irr.meta["spacing_mm"]))[0]


@pytest.mark.parametrize("unit_mm", [None, 0.5])
def test_key_multiple_without_clustering_is_the_brute_force_sum(paper_bake, unit_mm):
    """epsilon = 0 opens every octree node: the hierarchy's sum over the samples of a ray
    per sample along the key light must be app.exact's brute force over the key texel
    alone (numpy, its own visibility, Fresnel and near-field rule), to float32 rounding;
    also for a mesh whose unit is not the millimetre (the samples are in mm, the
    transport's vertices in mesh units)."""
    from translume.app.keylight import KeyMultiple

    res, store = paper_bake
    if unit_mm is not None:
        from translume.assets.materials import get_material
        from translume.bake.pipeline import BakeParams, bake

        res = bake("teapot-small", get_material("paper-teapot"), BakeParams(max_samples=800), unit_mm=unit_mm,
                   store=store)
        assert res.entry.meta["unit_mm"] == unit_mm
    cube, _ = sun_cube(direction=(-0.9, 0.35, 0.25))  # low: the spout and handle shadow the body
    rem, kd, kw, kl = split_key_lights(cube.astype(np.float32))
    km = KeyMultiple.from_bake(res, store)
    km.integ.epsilon = 0.0
    got = km.products(kd, kw, kl).astype(np.float64)
    want = _exact_multiple(res, store, cube - rem)
    assert km.rays == int(np.count_nonzero(km.integ.normals @ kd.T > 0))  # a ray per sample facing the sun
    assert 0.05 < np.mean(km.sample_irradiance(kd, kw) > 0) < 0.6  # some samples in shadow
    np.testing.assert_allclose(got, want, rtol=2e-4, atol=1e-6 * want.max())
    assert km.products(kd, kw, kl, interrupt=lambda: True) is None


def test_multiple_scattering_under_a_sun_follows_the_exact_reference(paper_bake, tmp_path):
    """The sun read through the 128-term per-vertex wavelet cut rings (p99 of 20-70% in
    bench quality, even on a sphere); with the key light's multiple scattering integrated
    from a ray per sample, the engine meets the issue's bar (mean <= 1.5%, p99 <= 5%)."""
    from translume.app.bench_quality import compare
    from translume.app.keylight import KeyMultiple
    from translume.app.relight import RelightEngine, load_transport
    from translume.app.relight.engine import RelightInterrupted
    from translume.cache.store import CacheStore

    res, store = paper_bake
    data = load_transport(res)
    cube, _ = sun_cube(direction=(-0.4, 0.3, 0.9))
    exact = _exact_multiple(res, store, cube)
    everywhere = np.ones(len(exact), bool)
    km = KeyMultiple.from_bake(res, store)
    stats = {}
    for kv in ("table", "traced", "edges"):
        eng = RelightEngine(data, key_visibility=kv, key_multiple=km)
        eng.set_lighting(cube.astype(np.float32))
        stats[kv] = compare(eng.products["multiple"].astype(np.float64), exact, everywhere)
        assert (eng.stats["key_sample_rays"] > 0) == (kv != "table") == eng.stats["key_multiple"]
        if kv == "table":
            table_products = eng.products["multiple"].copy()
    assert stats["table"]["p99"] > 0.1, stats      # the wavelets' ringing at the sun
    for kv in ("traced", "edges"):
        assert stats[kv]["p99"] < 0.05 and stats[kv]["mean"] < 0.015, stats
    assert RelightEngine(data, key_multiple=km).sharp_groups() == ("multiple", "single", "baseline")
    # given up between chunks: RelightInterrupted, before anything changed
    eng = RelightEngine(data, key_visibility="traced", key_multiple=KeyMultiple.for_engine(res, store))
    eng.interrupt = lambda: True
    with pytest.raises(RelightInterrupted):
        eng.set_lighting(cube.astype(np.float32))
    assert eng.cube is None and not eng.products["multiple"].any()
    eng.interrupt = None
    eng.set_lighting(cube.astype(np.float32))  # the factory's KeyMultiple, built on first use
    assert eng.stats["key_multiple"] and eng.stats["key_lights"] == 1
    assert compare(eng.products["multiple"].astype(np.float64), exact, everywhere)["p99"] < 0.05
    # a factory without samples: the wavelets, said once
    said = []
    eng = RelightEngine(data, key_visibility="traced",
                        key_multiple=KeyMultiple.for_engine(res.entry, CacheStore(tmp_path), said.append))
    eng.set_lighting(cube.astype(np.float32))
    assert not eng.stats["key_multiple"] and eng.key_multiple is None and len(said) == 1
    eng.set_lighting(cube.astype(np.float32))
    assert len(said) == 1  # not tried again
    np.testing.assert_allclose(eng.products["multiple"], table_products, rtol=0, atol=0)
    print({k: {f: round(v[f], 4) for f in ("mean", "p99", "max")} for k, v in stats.items()})


@pytest.mark.parametrize("shape", ["sphere", "torus"])
def test_no_blotches_on_a_uniform_sphere_or_torus_under_the_sun(tmp_path, shape):
    """Issue 10's blotch measure (app.bench_quality: the relative RMS of the high-pass of
    engine - exact over the surface, at 3 sample spacings) of multiple scattering on a smooth,
    uniform sphere and torus (tube 4.5 mm) in paper-teapot under the synthetic sun. Read
    through the per-vertex wavelet cut (the key light's table path, without its multiple
    scattering) the sun leaves blotches of a few percent; integrated from a ray per sample
    (``translume render``'s traced key light) the surface is within 1%."""
    from translume.app.bench_quality import blotch_sigma, compare
    from translume.app.exact import exact_multiple
    from translume.app.relight import RelightEngine, bake_inputs, load_transport
    from translume.app.relight.reference import bake_mesh
    from translume.assets.materials import get_material
    from translume.assets.shapes import icosphere, torus
    from translume.app.bench_scale import write_ply
    from translume.app.keylight import KeyMultiple
    from translume.bake.pipeline import BakeParams, bake
    from translume.cache.store import CacheStore

    v, f = icosphere(4, 15.0) if shape == "sphere" else torus(12.0, 4.5, (80, 40))
    path = tmp_path / f"{shape}.ply"
    write_ply(path, v, f)
    store = CacheStore(tmp_path / "cache")
    res = bake(str(path), get_material("paper-teapot"), BakeParams(single=False), store=store)
    _, irr, mat, bp = bake_inputs(res, store)
    mesh = bake_mesh(res)
    assert mesh.n_vertices == len(v)
    cube, _ = sun_cube(direction=(-0.4, 0.3, 0.9))
    a = irr.arrays
    spacing = float(irr.meta["spacing_mm"])
    exact = exact_multiple(mesh, a["points"], a["normals"], a["areas"], mat, bp["profile"], cube[None],
                           float(irr.meta["offset_mm"]), True, spacing_mm=spacing)[0]
    data = load_transport(res)
    rows = {}
    for kv in ("table", "traced"):
        eng = RelightEngine(data, key_visibility=kv, key_multiple=KeyMultiple.for_engine(res, store))
        eng.set_lighting(cube.astype(np.float32))
        assert eng.stats["key_multiple"] == (kv == "traced")
        rows[kv] = compare(eng.products["multiple"].astype(np.float64), exact, np.ones(len(exact), bool),
                           mesh.vertices_mm, blotch_sigma(mesh, spacing))
    assert rows["traced"]["blotch"] < 0.01, rows
    assert rows["table"]["blotch"] > 2.0 * rows["traced"]["blotch"] and rows["table"]["blotch"] > 0.01, rows
    assert rows["traced"]["p99"] < 0.05 and rows["traced"]["negative"] == 0.0, rows
    print({k: {f: round(r[f], 4) for f in ("mean", "p99", "blotch")} for k, r in rows.items()})


def _snell(w, n, eta):
    """Refraction within the plane of w and n, sin(theta_t) = sin(theta_i) / eta
    (independent of bake.spherical.refract)."""
    cos_i = np.clip(np.sum(w * n, axis=-1), -1.0, 1.0)
    tang = w - cos_i[..., None] * n
    norm = np.linalg.norm(tang, axis=-1, keepdims=True)
    tang = np.where(norm > 1e-12, tang / np.maximum(norm, 1e-300), 0.0)
    theta_t = np.arcsin(np.sqrt(1.0 - cos_i ** 2) / eta)
    return np.cos(theta_t)[..., None] * n + np.sin(theta_t)[..., None] * tang


def test_key_single_shade_refracts_the_key_directions_as_snell_does():
    """The refracted key directions are not stored (key_light_terms writes only the light
    side); key_single_shade and the shade kernel refract each key light at each vertex.
    A numpy evaluation with Snell's law by rotation, HG and the depth weight agrees."""
    from translume.app.keylight import key_single_shade
    from translume.bake.phase import henyey_greenstein
    from translume.bake.profiles import fresnel_transmittance

    rng = np.random.default_rng(21)
    nv, m, eta, g = 300, 3, 1.3, 0.5
    nrm = rng.normal(size=(nv, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    pos = rng.normal(size=(nv, 3))
    eye = np.array([0.0, 0.0, 30.0])
    dirs = rng.normal(size=(m, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    key_a = rng.uniform(0.1, 1.0, (nv, m, 3)).astype(np.float32)
    key_a[(nrm @ dirs.T) <= 0.0] = 0.0  # as key_light_terms leaves a light below the horizon
    got = np.zeros((nv, 3), np.float32)
    key_single_shade(pos, nrm, eye, eta, g, key_a, dirs, got)
    w_o = eye - pos
    w_o /= np.linalg.norm(w_o, axis=1, keepdims=True)
    c = np.sum(w_o * nrm, axis=1)
    o_in = _snell(w_o, nrm, eta)
    want = np.zeros((nv, 3))
    for k in range(m):
        t_in = _snell(np.broadcast_to(dirs[k], nrm.shape), nrm, eta)
        p = henyey_greenstein(-np.sum(t_in * o_in, axis=1), g)
        ct, co = np.sum(t_in * nrm, axis=1), np.sum(o_in * nrm, axis=1)
        p *= ct / (ct + co)  # the view ray's depth weight (bake.phase.angular_kernel)
        want += p[:, None] * key_a[:, k].astype(np.float64)
    want *= np.where(c > 0, fresnel_transmittance(eta, np.clip(c, 0, 1)), 0.0)[:, None]
    assert (want > 0).any(axis=1).sum() > 100
    np.testing.assert_allclose(got, want, rtol=2e-5, atol=1e-7 * want.max())


# ------------------------------------------------------- the key lights' single scattering, traced

def _slab_top(depth):
    """A 60 x depth x 60 mm box (tests.meshgen), its top-centre vertex and normal."""
    from tests.meshgen import box_mesh

    v, f = box_mesh(60.0, depth, 60.0, 8, 2, (2, 1))
    top = int(np.argmin(np.abs(v[:, 0]) + np.abs(v[:, 2]) - v[:, 1]))
    assert np.allclose(v[top], [0.0, 0.0, 0.0])
    return v, f, v[top:top + 1], np.array([[0.0, 1.0, 0.0]])


@pytest.mark.parametrize("eta", [1.0, 1.3])
def test_traced_key_single_is_the_slab_model_on_a_thick_slab(eta):
    """Lit from above through a flat top: the traced light paths are the slab model's, so the
    traced sum equals key_light_terms + key_single_shade (the view ray's depth weight) on a
    slab thick enough to be a half-space."""
    from translume.app.keylight import key_single_shade, traced_key_single
    from translume.bake.vis_embree import EmbreeScene

    v, f, p, n = _slab_top(30.0)
    scene = EmbreeScene(v, f)
    s_s, s_t = np.array([1.2, 1.0, 0.6]), np.array([1.3, 1.4, 1.5])
    dirs = np.array([[0.5, 0.7, 0.2], [-0.3, 0.4, 0.6]])
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    dw, excess = np.array([1e-3, 2e-3]), np.array([[50.0, 40.0, 30.0], [10.0, 20.0, 30.0]])
    eye = np.array([-40.0, 60.0, 25.0])
    got, rays = traced_key_single(scene, p, n, eye, eta, 0.5, s_s, s_t, dirs, dw, excess, 1e-4, samples=24)
    assert rays > 0
    taps, tapw = visibility_taps(dirs)
    ka = np.zeros((1, 2, 3), np.float32)
    key_light_terms(n.astype(np.float32), np.zeros((1, 192), np.uint8), np.array([1e4]), dirs, dw, excess,
                    taps, tapw, np.ones((1, 2)), eta, s_s, s_t, np.zeros((0, 3), np.float32), ka)
    want = np.zeros((1, 3), np.float32)
    key_single_shade(p, n, eye, eta, 0.5, ka, dirs, want)
    np.testing.assert_allclose(got, want, rtol=2e-3)


def test_traced_key_single_lets_a_backlight_through_a_thin_slab():
    """A 1 mm slab lit from below (the light under the top vertex's horizon): the slab model
    gives nothing; the traced sum is the closed form of single scattering transmitted through
    a slab at eta = 1, sigma_s p dw dL exp(-sigma_t d / mu) (1 - exp(-b)) / (sigma_t (1 - c / mu)),
    b = sigma_t (d / c) (1 - c / mu), for view cosine c and light cosine -mu."""
    from translume.app.keylight import traced_key_single
    from translume.bake.phase import henyey_greenstein
    from translume.bake.vis_embree import EmbreeScene

    d_m = 1.0
    v, f, p, n = _slab_top(d_m)
    scene = EmbreeScene(v, f)
    s_s, s_t = np.array([1.2, 1.0, 0.6]), np.array([1.3, 1.6, 2.5])
    light = np.array([[0.4, -0.8, 0.1]])
    light /= np.linalg.norm(light)
    dw, excess = np.array([1e-3]), np.array([[50.0, 40.0, 30.0]])
    w_o = np.array([0.3, 0.9, -0.2])
    w_o /= np.linalg.norm(w_o)
    got, _ = traced_key_single(scene, p, n, 1e4 * w_o, 1.0, 0.5, s_s, s_t, light, dw, excess, 1e-4, samples=16)
    c, mu = w_o[1], -light[0, 1]
    b = s_t * (d_m / c) * (1 - c / mu)
    want = (s_s * henyey_greenstein(-(light[0] @ w_o), 0.5) * dw[0] * excess[0] * np.exp(-s_t * d_m / mu)
            * -np.expm1(-b) / (s_t * (1 - c / mu)))
    np.testing.assert_allclose(got[0], want, rtol=2e-3)
    # the slab model: the light is below the horizon, nothing
    ka = np.zeros((1, 1, 3), np.float32)
    taps, tapw = visibility_taps(light)
    key_light_terms(n.astype(np.float32), np.zeros((1, 192), np.uint8), np.array([d_m]), light, dw, excess,
                    taps, tapw, np.ones((1, 1)), 1.0, s_s, s_t, np.zeros((0, 3), np.float32), ka)
    assert not ka.any()


def test_engine_traces_the_key_single_when_asked(paper_bake):
    """key_single="traced": the view change shades the wavelet path's single scattering and
    adds traced_key_single for the key lights (not the slab model's light side); a convex
    front-lit part gets nearly the same, the backlit teapot's thin parts more."""
    from translume.app.keylight import ray_offset, traced_key_single
    from translume.app.relight import RelightEngine, load_transport
    from translume.bake.vis_embree import EmbreeScene
    from translume.errors import TranslumeError

    res, _ = paper_bake
    data = load_transport(res)
    cube, _ = sun_cube(direction=(0.2, 0.3, -0.9))               # behind the teapot
    eye = data.vertices.mean(0) + np.array([-40.0, 30.0, 90.0])
    slab = RelightEngine(data, key_visibility="traced")
    traced = RelightEngine(data, key_visibility="traced", key_single="traced")
    for e in (slab, traced):
        e.set_lighting(cube.astype(np.float32))
    got = traced.shade(eye, ("single",)).astype(np.float64)
    assert traced.stats["key_single_rays"] > 0
    keys, slab._keys = slab._keys, None
    rest = slab.shade(eye, ("single",)).astype(np.float64)          # the wavelet path alone
    assert slab.stats["key_single_rays"] == 0
    kd, kw, kl = traced._key_lights
    add, _ = traced_key_single(EmbreeScene(data.vertices, data.triangles), data.vertices, data.normals, eye,
                               float(data.eta), float(data.g), data.sigma_s, data.sigma_t, kd, kw, kl,
                               ray_offset(data.vertices), float(data.unit_mm))
    np.testing.assert_allclose(got, rest + add, rtol=1e-5, atol=1e-6 * got.max())
    slab._keys = keys
    assert (got >= 0).all() and got.sum() > slab.shade(eye, ("single",)).sum()
    with pytest.raises(TranslumeError):
        RelightEngine(data, key_single="exact")


def test_traced_key_single_on_an_open_sheet_is_the_slab_model_everywhere():
    """An open mesh (one flat sheet, every vertex on its boundary or its plane): no light path
    finds an exit, so each takes the slab model's; the traced sum then equals the slab model
    at every vertex, the boundary included (it was 0 at half of them)."""
    from translume.app.keylight import key_single_shade, ray_offset, traced_key_single
    from translume.bake.vis_embree import EmbreeScene

    xs = np.linspace(-10.0, 10.0, 5)
    v = np.array([[x, y, 0.0] for y in xs for x in xs])
    f = np.array([[j * 5 + i, j * 5 + i + 1, j * 5 + i + 6] for j in range(4) for i in range(4)]
                 + [[j * 5 + i, j * 5 + i + 6, j * 5 + i + 5] for j in range(4) for i in range(4)], np.int32)
    n = np.tile([0.0, 0.0, 1.0], (len(v), 1))
    d = np.array([[-0.3, 0.2, 0.93]])
    d /= np.linalg.norm(d)
    s_s, s_t, dw, excess = np.array([0.71, 0.79, 1.0]), np.array([0.74, 1.17, 1.06]), np.array([1e-3]), np.ones((1, 3))
    eye = np.array([5.0, 10.0, 100.0])
    got, _ = traced_key_single(EmbreeScene(v, f), v, n, eye, 1.3, 0.5, s_s, s_t, d, dw, excess, ray_offset(v),
                               samples=24)
    taps, tapw = visibility_taps(d)
    ka = np.zeros((len(v), 1, 3), np.float32)
    key_light_terms(n.astype(np.float32), np.zeros((len(v), 192), np.uint8), np.full(len(v), 1e4), d, dw, excess,
                    taps, tapw, np.ones((len(v), 1)), 1.3, s_s, s_t, np.zeros((0, 3), np.float32), ka)
    want = np.zeros((len(v), 3), np.float32)
    key_single_shade(v, n, eye, 1.3, 0.5, ka, d, want)
    np.testing.assert_allclose(got, want, rtol=3e-3)
