"""Relight engine: exactness against the dense reference, lighting conventions, compression error."""

from types import SimpleNamespace

import numpy as np
import pytest

from translume.app.lighting import LightingSource, lighting_cube, rotation_y
from translume.app.relight import RelightEngine, TransportData, exact_radiance, load_transport
from translume.assets.envmaps import MARKERS, Environment, equirect_directions, load_environment, make_markers
from translume.bake.cubemap import texel_directions, texel_solid_angles
from translume.bake.haar import haar_cube
from translume.bake.phase import factor_phase
from translume.bake.profiles import fresnel_transmittance
from translume.bake.spherical import refract_directions
from translume.bake.transport import decode, pack_sparse, top_k
from translume.bake.wavelet import transport_coefficients

R = 32
S = 6 * R * R


def _sphere(n=400, seed=0):
    rng = np.random.default_rng(seed)
    nrm = rng.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    return 10.0 * nrm, nrm, np.array([[0, 1, 2]], np.int32)


def _cosine_texels(nrm):
    """Unshadowed max(0, n.w) dw of a convex sphere: (V, 6, R, R)."""
    d = texel_directions(R)
    return np.maximum(np.einsum("vk,fijk->vfij", nrm, d), 0.0) * texel_solid_angles(R)


def _random_cube(seed=1):
    rng = np.random.default_rng(seed)
    return rng.uniform(0.0, 2.0, size=(6, R, R, 3)) ** 3


def _dense_data(n=300, K=3, seed=0, wavelet="haar"):
    """Random dense transport of every kind, given in the texel basis and transformed (Haar;
    multiple scattering in ``wavelet``)."""
    v, nrm, tri = _sphere(n, seed)
    rng = np.random.default_rng(seed + 7)
    base = _cosine_texels(nrm)
    col = rng.uniform(0.2, 1.0, size=(1, 1, 1, 1, 3))
    ms_tex = base[..., None] * col * rng.uniform(0.5, 1.5, size=base.shape)[..., None]
    ss_tex = base[..., None, None] * rng.uniform(0, 1, size=(n, 6, R, R, K, 3))
    to_haar = lambda t: np.moveaxis(haar_cube(np.moveaxis(t.reshape(n, 6, R, R, -1), -1, 1)), 1, -1)
    factors = factor_phase(0.5, K, 1.3)
    ms = np.moveaxis(transport_coefficients(np.moveaxis(ms_tex, -1, 1), wavelet), 1, -1)
    data = TransportData.from_dense(v, nrm, tri, 1.3, multiple=ms, multiple_basis=wavelet,
                                    single=to_haar(ss_tex.reshape(n, 6, R, R, 3 * K)),
                                    baseline=haar_cube(base), phase_view=factors.view_side(),
                                    albedo=np.array([0.8, 0.5, 0.3]))
    return data, ms_tex, ss_tex.reshape(n, 6, R, R, 3 * K), base


@pytest.mark.parametrize("wavelet", ["haar", "cdf53"])
def test_exact_path_equals_texel_basis_sum(wavelet):
    """The wavelet-basis reference equals the plain texel-basis sum (independent of the basis)."""
    data, ms_tex, ss_tex, base = _dense_data(60, wavelet=wavelet)
    cube = _random_cube()
    eye = np.array([5.0, 30.0, 40.0])
    w = eye - data.vertices.astype(np.float64)
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    c = np.maximum(np.sum(w * data.normals, axis=1), 0.0)
    ft = fresnel_transmittance(1.3, c)
    want = ft[:, None] / np.pi * np.einsum("vfijc,fijc->vc", ms_tex, cube)
    np.testing.assert_allclose(exact_radiance(data, cube, eye, ("multiple",)), want, rtol=1e-10)
    want_bl = data.albedo / np.pi * np.einsum("vfij,fijc->vc", base, cube)
    np.testing.assert_allclose(exact_radiance(data, cube, eye, ("baseline",)), want_bl, rtol=1e-10)
    K = data.K
    prod = np.einsum("vfijkc,fijc->vkc", ss_tex.reshape(len(w), 6, R, R, K, 3), cube)
    h = factor_phase(0.5, K, 1.3).view_weights(refract_directions(w, data.normals, 1.3)[0], data.normals)
    np.testing.assert_allclose(exact_radiance(data, cube, eye, ("single",)),
                               ft[:, None] * np.einsum("vk,vkc->vc", h, prod), rtol=1e-5, atol=1e-12)  # h_k stored as float32


@pytest.mark.parametrize("wavelet", ["haar", "cdf53"])
def test_engine_with_all_terms_equals_exact_path(wavelet):
    """Also with the multiple scattering in the 5/3 basis beside Haar single scattering (two lighting bases)."""
    data, *_ = _dense_data(300, wavelet=wavelet)
    cube = _random_cube(3)
    eng = RelightEngine(data, light_terms=S, nonnegative=False)  # random transport: single may go negative
    eng.set_lighting(cube)
    for eye in (np.array([0.0, 5.0, 60.0]), np.array([-40.0, -10.0, 3.0])):
        for comps in (("multiple",), ("single",), ("baseline",), ("specular",),
                      ("multiple", "single", "specular", "baseline")):
            got = eng.shade(eye, comps)
            ref = exact_radiance(data, cube, eye, comps)
            np.testing.assert_allclose(got, ref, rtol=2e-5, atol=2e-5 * np.abs(ref).max())


def test_quantised_store_layout_equals_exact_path():
    """load_transport on CSR arrays as the bake stores them (int8, scales) == dense float64 path."""
    v, nrm, tri = _sphere(2500, 5)  # more than one BLOCK of vertices
    rng = np.random.default_rng(2)
    c = haar_cube(_cosine_texels(nrm))
    t = c[:, :, None] * rng.uniform(0.5, 1.0, size=(1, 1, 3))
    idx, vals = top_k(t, 64)
    sv = pack_sparse(idx, vals, 8, S, rng)
    entry = SimpleNamespace(arrays={"vertices": v.astype(np.float32), "normals": nrm.astype(np.float32),
                                    "triangles": tri, **sv.arrays("td")},
                            meta={"size": S, "bits": 8, "material": {"eta": 1.4}})
    data = load_transport(SimpleNamespace(entry=entry, single=None))
    assert data.eta == 1.4 and not data.has_single
    cube = _random_cube(4)
    eye = np.array([20.0, 20.0, 20.0])
    eng = RelightEngine(data, light_terms=S)
    eng.set_lighting(cube)
    rows = np.repeat(np.arange(len(v)), np.diff(sv.offsets))
    dense = np.zeros((len(v), S, 3))
    dense[rows, sv.index.astype(int)] = decode(sv.q).astype(np.float64) * sv.scale[rows].astype(np.float64)
    ref = TransportData.from_dense(data.vertices, data.normals, tri, 1.4, multiple=dense)
    want = exact_radiance(ref, cube, eye, ("multiple",))
    np.testing.assert_allclose(exact_radiance(data, cube, eye, ("multiple",)), want, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(eng.shade(eye, ("multiple",)), want, rtol=2e-5, atol=1e-5 * want.max())
    # the touched count is exactly the stored entries on the kept coefficients
    eng.light_terms = 40
    counts = np.bincount(sv.index.astype(int), minlength=S)
    assert eng.stats["coefficients"] == counts[eng.kept["haar"]].sum()
    assert eng.stats["light_terms"] == 40


def test_uniform_environment_gives_fresnel_times_transport_sum():
    data, ms_tex, *_ = _dense_data(80)
    src = LightingSource.from_environment(load_environment("white"), 32)
    eng = RelightEngine(data)  # default 256 terms: the 6 face averages are all a constant needs
    eng.set_environment(src, 17.0)
    eye = np.array([3.0, 50.0, -20.0])
    w = eye - data.vertices
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    ft = fresnel_transmittance(1.3, np.maximum(np.sum(w * data.normals, axis=1), 0.0))
    want = ft[:, None] / np.pi * ms_tex.sum(axis=(1, 2, 3))  # (1/pi) F_t <T_d, 1>
    np.testing.assert_allclose(eng.shade(eye, ("multiple",)), want, rtol=1e-4)


def test_light_terms_change_with_and_without_a_relight():
    """set_light_terms(n) relights the current cube at once (as the light_terms setter does);
    relight=False only takes effect at the next lighting change, which then gives the same
    products; select_lighting is that change's truncation, without any product."""
    data, *_ = _dense_data(50)
    cube = _random_cube(5).astype(np.float32)
    eng = RelightEngine(data, light_terms=200)
    assert eng.set_light_terms(8, relight=False) == 0.0  # no cube yet: nothing to recompute
    eng.set_lighting(cube)
    sel = eng.select_lighting(cube)
    assert set(sel) == set(data.bases) and all(len(k) == 8 and np.all(np.diff(k) > 0) for k, _ in sel.values())
    assert all(v.shape == (8, 3) and v.dtype == np.float32 for _, v in sel.values())
    assert all(np.array_equal(eng.kept[b], k) for b, (k, _) in sel.items())
    first = {k: v.copy() for k, v in eng.products.items()}
    assert eng.set_light_terms(64, relight=False) == 0.0
    assert eng.light_terms == 64
    for name, p in eng.products.items():  # unchanged until the next lighting change
        np.testing.assert_array_equal(p, first[name])
    eng.set_lighting(cube)
    deferred = {k: v.copy() for k, v in eng.products.items()}
    assert eng.stats["light_terms"] == 64
    eng.set_light_terms(8)  # relights the current cube
    for name, p in eng.products.items():
        np.testing.assert_array_equal(p, first[name])
    eng.light_terms = 64
    for name, p in eng.products.items():
        np.testing.assert_array_equal(p, deferred[name])
    with pytest.raises(Exception, match="light-terms"):
        eng.set_light_terms(0)


def test_rotation_by_360_degrees_changes_nothing_in_the_engine():
    data, *_ = _dense_data(50)
    src = LightingSource.from_environment(load_environment("park"), 32)
    eng = RelightEngine(data)
    eng.set_environment(src, 0.0)
    a = eng.shade([0, 0, 50], ("multiple", "specular"))
    eng.set_environment(src, 360.0)
    np.testing.assert_array_equal(eng.shade([0, 0, 50], ("multiple", "specular")), a)


def _single_marker(name):
    """The markers map with only the named disc left."""
    env = make_markers(256)
    rgb, d = [(m[1], m[2]) for m in MARKERS if m[0] == name][0]
    d = np.asarray(d) / np.linalg.norm(d)
    dirs = equirect_directions(*env.data.shape[:2])
    img = np.where((dirs @ d > np.cos(np.radians(3.0)))[..., None], env.data, 0.0)
    return Environment("equirect", img, name, "test"), d, np.asarray(rgb)


@pytest.mark.parametrize("name", ["red", "green", "blue", "cyan"])
def test_lit_side_of_a_sphere_faces_the_marker(name):
    v, nrm, tri = _sphere(3000, 11)
    data = TransportData.from_dense(v, nrm, tri, 1.3, multiple=haar_cube(_cosine_texels(nrm))[..., None]
                                    .repeat(3, axis=2))
    env, d, rgb = _single_marker(name)
    src = LightingSource.from_environment(env, 32)
    eng = RelightEngine(data)
    for deg in (0.0, 90.0, 33.0):
        eng.set_environment(src, deg)
        dd = rotation_y(deg) @ d
        rad = eng.shade(10.0 * dd * 5, ("multiple",))  # eye far out along the marker
        lum = rad @ rgb
        best = data.normals[np.argmax(lum)]
        assert best @ dd > np.cos(np.radians(8.0)), (name, deg)
        # the dark side really is dark, in the view-independent products too (the eye sits on
        # the lit side, so the shaded radiance there would be zero through F_t alone)
        prod = eng.products["multiple"] @ rgb
        assert prod.max() > 0
        assert np.all(np.abs(prod[data.normals @ dd < -0.1]) < 1e-3 * prod.max())


def test_weighted_selection_keeps_the_transport_relevant_terms():
    data, *_ = _dense_data(100)
    cube = _random_cube(9)
    eye = np.array([0.0, 0.0, 60.0])
    ref = exact_radiance(data, cube, eye, ("multiple",))
    errs = {}
    for weighted in (False, True):
        eng = RelightEngine(data, light_terms=64, weighted=weighted)
        eng.set_lighting(cube)
        errs[weighted] = np.linalg.norm(eng.shade(eye, ("multiple",)) - ref) / np.linalg.norm(ref)
    assert errs[True] < errs[False]


def test_view_change_reuses_the_products():
    data, *_ = _dense_data(60)
    eng = RelightEngine(data)
    eng.set_lighting(_random_cube(2))
    before = {k: v.copy() for k, v in eng.products.items()}
    a = eng.shade([0, 0, 60], ("single", "specular"))
    b = eng.shade([60, 0, 0], ("single", "specular"))
    assert not np.allclose(a, b)
    for k, v in eng.products.items():
        np.testing.assert_array_equal(v, before[k])


def test_bad_requests_are_one_line_errors():
    from translume.errors import TranslumeError

    v, nrm, tri = _sphere(10)
    data = TransportData.from_dense(v, nrm, tri, 1.3, multiple=np.ones((10, S, 3)))
    eng = RelightEngine(data)
    with pytest.raises(TranslumeError, match="set the lighting"):
        eng.shade([0, 0, 1])
    eng.set_lighting(np.ones((6, R, R, 3)))
    with pytest.raises(TranslumeError, match="no 'single'"):
        eng.shade([0, 0, 1], ("single",))
    with pytest.raises(TranslumeError, match="unknown component"):
        eng.shade([0, 0, 1], ("glitter",))
    with pytest.raises(TranslumeError):
        eng.set_lighting(np.ones((6, 16, 16, 3)))
    with pytest.raises(TranslumeError):
        RelightEngine(data, light_terms=0)


# ------------------------------------------------------------------ a real bake

@pytest.fixture(scope="module")
def small_bake(tmp_path_factory):
    from translume.assets.materials import get_material
    from translume.bake.pipeline import BakeParams, bake
    from translume.cache.store import CacheStore

    store = CacheStore(tmp_path_factory.mktemp("cache"))
    res = bake("teapot-small", get_material("marble"), BakeParams(max_samples=3000), store=store)
    return res, store


def test_uniform_environment_on_a_bake(small_bake):
    """(1/pi) F_t <T_d, 1> from the stored scaling coefficients alone: in both bases every other
    basis function sums to zero and the scaling function of a face is the constant 1/32, so
    <T_d, 1> = 32 x the sum of the six scaling coefficients (checked on the 5/3 default bake)."""
    res, _ = small_bake
    data = load_transport(res)
    g = data.groups["multiple"]
    assert g.basis == res.entry.meta["wavelet"] == "cdf53"
    dc = np.isin(g.index, np.arange(6) * 1024)
    rows = g.rows()
    vals = g.values()
    want = np.stack([np.bincount(rows[dc], 32.0 * vals[dc, c], minlength=len(data.vertices)) for c in range(3)], 1)
    # default 256 lighting terms: a constant sky is the six scaling terms in both bases
    eng = RelightEngine(data)
    eng.set_lighting(np.ones((6, R, R, 3), np.float32))
    np.testing.assert_allclose(eng.products["multiple"], want, rtol=1e-4, atol=1e-6 * want.max())
    if data.multiple_view is None:  # the paper's sum: the radiance is F_t / pi times the products
        eye = np.array([0.0, 80.0, 150.0])
        w = eye - data.vertices
        w /= np.linalg.norm(w, axis=1, keepdims=True)
        ft = fresnel_transmittance(data.eta, np.maximum(np.sum(w * data.normals, axis=1), 0.0))
        np.testing.assert_allclose(eng.shade(eye, ("multiple",)), ft[:, None] / np.pi * want, rtol=1e-4,
                                   atol=1e-6 * want.max())


def test_compression_error_on_teapot_small_under_park(small_bake):
    from translume.app.relight import reference_untruncated

    res, store = small_bake
    data = load_transport(res)
    cube = lighting_cube(load_environment("park"))
    eng = RelightEngine(data)  # defaults: 256 lighting terms (bake: 128 terms, 8 bits)
    eng.set_lighting(cube)
    eye = np.array([0.0, 80.0, 150.0])
    got = eng.shade(eye, ("multiple",)).astype(np.float64)
    exact = exact_radiance(data, cube, eye, ("multiple",))
    runtime = np.linalg.norm(got - exact) / np.linalg.norm(exact)
    ref = reference_untruncated(res, cube, store)
    total = np.linalg.norm(eng.products["multiple"] - ref) / np.linalg.norm(ref)
    print(f"\nteapot-small/park: run-time error {100 * runtime:.3f}%, "
          f"compression error vs untruncated transport {100 * total:.2f}%")
    assert runtime < 0.005
    # Issue 4's 3% target at 128 terms, 8 bits (square-root code), 256 lighting terms:
    # 1.7% measured here (3,000 samples, 5/3 basis); the default sampling is checked in
    # test_compression_error_at_the_default_sampling (2.5%, docs/BENCHMARKS.md).
    assert total < 0.03
    from translume.assets.materials import get_material
    from translume.bake.pipeline import BakeParams, bake

    def error_of(params):
        other = bake("teapot-small", get_material("marble"), params, store=store)
        eng_o = RelightEngine(load_transport(other))
        eng_o.set_lighting(cube)
        ref_o = reference_untruncated(other, cube, store)
        return np.linalg.norm(eng_o.products["multiple"] - ref_o) / np.linalg.norm(ref_o)

    total_fixed = error_of(BakeParams(max_samples=3000, allocation="fixed"))
    total_haar = error_of(BakeParams(max_samples=3000, wavelet="haar"))
    print(f"fixed per-vertex top-128: {100 * total_fixed:.2f}%, Haar basis: {100 * total_haar:.2f}%")
    assert total < total_fixed
    assert total < 0.75 * total_haar  # the paper's Haar: 2.56% at these settings


def test_compression_error_at_the_default_sampling(tmp_path):
    """The same 3% target with every bake default (40k samples on teapot-small): the bake's
    own transport, no per-vertex truncation or quantisation, against the engine's products."""
    from translume.app.relight import reference_untruncated
    from translume.assets.materials import get_material
    from translume.bake.pipeline import BakeParams, bake
    from translume.cache.store import CacheStore

    store = CacheStore(tmp_path / "cache")
    res = bake("teapot-small", get_material("marble"), BakeParams(single=False), store=store)
    assert res.samples > 20000  # the default spacing, not a capped test sampling
    cube = lighting_cube(load_environment("park"))
    eng = RelightEngine(load_transport(res))
    eng.set_lighting(cube)
    ref = reference_untruncated(res, cube, store)
    total = np.linalg.norm(eng.products["multiple"] - ref) / np.linalg.norm(ref)
    print(f"\nteapot-small/park, default sampling ({res.samples} samples): {100 * total:.2f}%")
    assert total < 0.03


def test_fresnel_table_interpolates_exact_fresnel():
    from translume.app.relight import FRESNEL_TABLE_SIZE, fresnel_table
    from translume.bake.profiles import fresnel_reflectance

    c = np.random.default_rng(3).random(20000)
    grid = np.arange(FRESNEL_TABLE_SIZE + 1) / FRESNEL_TABLE_SIZE
    for eta in (1.0, 1.3, 1.5, 2.4):
        got = np.interp(c, grid, fresnel_table(eta))
        assert np.abs(got - fresnel_reflectance(eta, c)).max() < 1e-6
    assert len(fresnel_table(0.8)) == 0  # TIR kink: the kernel uses the exact formula


def test_shade_with_eta_below_one_uses_exact_fresnel():
    rng = np.random.default_rng(4)
    v = rng.normal(size=(50, 3))
    n = v / np.linalg.norm(v, axis=1, keepdims=True)
    data = TransportData.from_dense(v, n, np.zeros((0, 3), np.int32), 0.8, multiple=np.ones((50, S, 3)) * 1e-3)
    eng = RelightEngine(data, light_terms=S)
    eng.set_lighting(np.ones((6, R, R, 3), np.float32))
    eye = np.array([0.0, 0.0, 40.0])
    want = exact_radiance(data, np.ones((6, R, R, 3)), eye, ("multiple",))
    np.testing.assert_allclose(eng.shade(eye, ("multiple",)), want, rtol=1e-4)


def test_engine_products_equal_an_independent_scipy_sparse_product(small_bake):
    """The blocked run-time layout against plain scipy.sparse mat-vecs on the same stored data
    (the benchmark's baseline), for every group of a real bake, multiple + single + baseline."""
    from translume.app.bench_relight import scipy_matrices, scipy_products

    res, _ = small_bake
    data = load_transport(res)
    assert {"multiple", "single", "baseline"} <= set(data.groups)
    eng = RelightEngine(data, key_lights=False, nonnegative=False, open_sky=False)  # the layout alone
    eng.set_environment(LightingSource.from_environment(load_environment("park"), 32), 40.0)
    eng.shade(np.array([0.0, 80.0, 150.0]), ("multiple", "single", "baseline"))
    ref = scipy_products(scipy_matrices(data), eng.select_lighting(eng.cube))
    for name, want in ref.items():
        got = eng.products[name]
        assert got.shape == want.shape, name
        np.testing.assert_allclose(got, want, rtol=2e-4, atol=2e-5 * np.abs(want).max(), err_msg=name)


def test_bench_relight_json_smoke(tmp_path, capsys):
    import json

    from translume.app.cli import main

    rc = main(["bench", "relight", "teapot-small", "--max-samples", "800", "--repeats", "3",
               "--reference", "50", "--json", "--cache-dir", str(tmp_path / "c")])
    out = capsys.readouterr().out.strip().splitlines()[-1]
    assert rc == 0
    rep = json.loads(out)
    for key in ("relight_ms", "products_ms", "kernel_ms", "view_ms", "fps", "coefficients", "bytes",
                "achieved_gb_s", "numba_threads_gb_s", "ratio", "scipy_ms", "speedup_vs_scipy",
                "error_vs_exact", "compression_error"):
        assert key in rep, key
    assert rep["error_vs_exact"] < 0.01 and 0 < rep["compression_error"] < 0.2
    assert main(["bench", "relight", "teapot-small", "--reference", "-1"]) == 2


def test_mismatched_entries_are_refused_with_one_error(small_bake):
    """Transport and single entries of different meshes never reach the unchecked kernels."""
    from translume.app.relight import TransportError

    res, _ = small_bake
    short = SimpleNamespace(arrays={k: v for k, v in res.single.arrays.items()}, meta=res.single.meta)
    for key in ("ss_offsets", "bl_offsets"):
        short.arrays[key] = short.arrays[key][:-5]
    short.arrays["ss_scale"] = short.arrays["ss_scale"][:-5]
    short.arrays["bl_scale"] = short.arrays["bl_scale"][:-5]
    with pytest.raises(TransportError):
        load_transport(SimpleNamespace(entry=res.entry, single=short))


def test_engine_on_a_real_bake_matches_the_bake_side_reference_evaluations(small_bake):
    """Single scattering and the baseline of a real bake through load_transport + the engine
    (all lighting terms) against bake.single.evaluate_single / evaluate_baseline, which read
    the stored arrays directly: column order, the 16->32 basis mapping, scales, albedo, the
    refracted view direction and F_t must all agree."""
    from translume.bake.single import evaluate_baseline, evaluate_single
    from translume.bake.transport import SparseVectors

    res, _ = small_bake
    s, sm = res.single.arrays, res.single.meta
    size = int(sm["size"])
    ss = SparseVectors.from_arrays(s, "ss", sm["bits"], size)
    bl = SparseVectors.from_arrays(s, "bl", sm["bits"], size)
    data = load_transport(res)
    # the stored transport alone (the open sky of the split vertices: tests/test_opensky.py)
    eng = RelightEngine(data, light_terms=6144, key_lights=False, nonnegative=False, open_sky=False)
    cube = lighting_cube(load_environment("park"))
    eng.set_lighting(cube)
    L = np.stack([haar_cube(np.asarray(cube, np.float64)[..., c]).ravel() for c in range(3)], axis=1)
    rng = np.random.default_rng(12)
    sub = np.sort(rng.choice(len(data.vertices), 300, replace=False))
    eye = np.array([40.0, 90.0, 160.0])
    w_o = eye[None, :] - data.vertices[sub].astype(np.float64)
    w_o /= np.linalg.norm(w_o, axis=1, keepdims=True)
    def rows(sv):  # dense (len(sub), size[, C]) of the chosen vertices only
        vals = sv.values()
        out = np.zeros((len(sub), size) + vals.shape[1:])
        for i, v in enumerate(sub):
            lo, hi = sv.offsets[v], sv.offsets[v + 1]
            out[i, sv.index[lo:hi].astype(np.int64)] = vals[lo:hi]
        return out

    dense = rows(ss)
    want_single = evaluate_single(dense, data.phase_view, data.normals[sub].astype(np.float64), w_o,
                                  float(sm["eta"]), L)
    got_single = eng.shade(eye, ("single",))[sub]
    np.testing.assert_allclose(got_single, want_single, rtol=2e-3, atol=2e-3 * np.abs(want_single).max())
    want_bl = evaluate_baseline(rows(bl), np.asarray(sm["albedo"]), L)
    got_bl = eng.shade(eye, ("baseline",))[sub]
    np.testing.assert_allclose(got_bl, want_bl, rtol=1e-3, atol=1e-4 * np.abs(want_bl).max())


def test_float32_face_lookup_matches_the_cubemap_face_table():
    """The shade kernel's branch-coded float32 face lookup == bake.cubemap (ties: lower axis wins)."""
    from translume.bake.cubemap import direction_to_face_uv
    from translume.bake.spherical import face_uv

    rng = np.random.default_rng(11)
    d = rng.normal(size=(3000, 3))
    ties = np.array([[1, 1, 0], [1, -1, 1], [-1, 1, 1], [0, -1, -1], [-1, -1, -1], [0, 0, -1], [1, 0, 0],
                     [0, -1, 0], [-2, 2, 1], [0.5, 0.2, -0.5]], np.float64)
    d = np.concatenate([d, ties, -ties]).astype(np.float32)
    face, u, v = direction_to_face_uv(d.astype(np.float64))
    got = np.array([face_uv(*row)[:3] for row in d], np.float64)
    np.testing.assert_array_equal(got[:, 0], face)
    np.testing.assert_allclose(got[:, 1], u, atol=1e-6)
    np.testing.assert_allclose(got[:, 2], v, atol=1e-6)


@pytest.mark.parametrize("cols,out_cols", [(3, 3), (1, 3), (6, 6), (6, 18), (2, 6)])
def test_relight_kernel_grouped_dense_cells_equal_a_float64_sum(cols, out_cols):
    """Blocks with 0..19 dense cells (the 8-, 4- and 1-cell paths), a short last block and sparse
    entries: the products equal a float64 numpy sum over the kept coefficients.  out_cols ==
    3 cols is a colour-factored group (code column j // 3, the colour in the scales)."""
    from translume.app.relight import BLOCK, SIZE
    from translume.app.relight.kernels import _relight_kernel
    from translume.app.relight.layout import _group

    rng = np.random.default_rng(cols)
    nv = 2 * BLOCK + 37
    popular = rng.choice(SIZE, 40, replace=False)
    rows = []
    for vtx in range(nv):
        b = vtx // BLOCK
        ndense = [19, 13, 5][b]  # dense cells of this block (every vertex has these coefficients)
        own = rng.choice(SIZE, 12, replace=False)
        rows.append(np.unique(np.concatenate([popular[:ndense], own])))
    counts = np.array([len(r) for r in rows])
    offsets = np.concatenate([[0], np.cumsum(counts)])
    index = np.concatenate(rows).astype(np.int64)
    q = rng.uniform(-1, 1, size=(len(index), cols)).astype(np.float32)
    scale = rng.uniform(0.5, 2, size=(nv, out_cols)).astype(np.float32)
    g = _group("g", offsets, index, q, scale, SIZE, out_cols)
    assert (g.cell >= 0).sum(axis=1).tolist() == [19, 13, 5]
    keep = np.sort(np.concatenate([popular[:30], rng.choice(SIZE, 200, replace=False)]))
    keep = np.unique(keep)
    lvals = rng.uniform(-1, 1, size=(len(keep), 3)).astype(np.float32)
    out = np.zeros((nv, out_cols), np.float32)
    _relight_kernel(g.cell, g.col_ptr, g.local, g.bq, g.dq, g.scale, keep, lvals, g.chan, BLOCK, out)
    L = np.zeros((SIZE, 3))
    L[keep] = lvals
    vrow = np.repeat(np.arange(nv), counts)
    code = q.astype(np.float64) * np.abs(q)  # the square-root code's q |q|
    want = np.zeros((nv, out_cols))
    for j in range(out_cols):
        src = j if cols == out_cols else j // 3
        want[:, j] = np.bincount(vrow, code[:, src] * scale[vrow, j] * L[index, j % 3], minlength=nv)
    np.testing.assert_allclose(out, want, rtol=1e-5, atol=1e-5 * np.abs(want).max())
    # the per-coefficient energy (transport-weighted lighting selection) over the value columns
    e = np.zeros(SIZE)
    for j in range(out_cols):
        src = j if cols == out_cols else j // 3
        e += np.bincount(index, (code[:, src] * scale[vrow, j]) ** 2, minlength=SIZE)
    np.testing.assert_allclose(g.energy, e, rtol=1e-5)
