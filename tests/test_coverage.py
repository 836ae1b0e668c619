"""Bake version 17: the vertex visibility's edge refinement and the adaptive single-scattering
allocation.

References here are independent of the kernels: the 2 x 2 sub-rays against
``compute_visibility`` at 32 x 32 (whose texel centres they are), the edge rule against a
numpy pass over the unpacked bits, the neighbour table against the angular distances, the
trimmed selection against a sort.
"""

from __future__ import annotations

import numpy as np
import pytest

from translume.bake.cubemap import hemisphere_mask, subtexel_directions, texel_directions, texel_neighbours
from translume.bake.single import single_allocation, stored_rule, unpack_visibility, vertex_visibility
from translume.bake.single_kernels import adaptive_count
from translume.bake.spherical import top_k_select


def test_neighbours_are_the_nearest_texels_across_face_edges():
    d = texel_directions(16).reshape(-1, 3)
    nbr = texel_neighbours(16)
    assert nbr.shape == (1536, 8) and not (nbr == np.arange(1536)[:, None]).any()
    cos = d @ d.T
    np.fill_diagonal(cos, -2.0)
    nearest = np.argsort(-cos, axis=1, kind="stable")
    for t in range(1536):
        assert set(nbr[t]) <= set(nearest[t, :12]), t  # 8 of the 12 closest (corners are 7)
    # inside a face the eight are the 3 x 3 block's
    f, i, j = 2, 5, 9
    block = {f * 256 + (i + a) * 16 + (j + b) for a in (-1, 0, 1) for b in (-1, 0, 1) if a or b}
    assert set(nbr[f * 256 + i * 16 + j]) == block
    # every texel has a neighbour on each side of a face edge: the relation is symmetric off corners
    sym = np.array([[t in nbr[u] for u in nbr[t]] for t in range(1536)])
    assert sym.mean() > 0.99


def _torus(nu=48, nv=24):
    """A torus 33 mm across, tube radius 4.5 mm, and its analytic normals."""
    from translume.assets.shapes import torus

    v, t = torus(12.0, 4.5, (nu, nv))
    u = 2 * np.pi * np.arange(nu) / nu
    w = 2 * np.pi * np.arange(nv) / nv
    uu, ww = np.meshgrid(u, w, indexing="ij")
    n = np.stack([np.cos(ww) * np.cos(uu), np.sin(ww), -np.cos(ww) * np.sin(uu)], -1).reshape(-1, 3)
    return v, t, n


@pytest.fixture(scope="module")
def torus_refined():
    from translume.bake.vis_embree import EmbreeScene

    v, t, n = _torus()
    rng = np.random.default_rng(3)
    sel = rng.choice(len(v), 400, replace=False)
    p, nrm = v[sel], n[sel]
    off = 2e-4 * float(np.linalg.norm(v.max(0) - v.min(0)))
    packed, _ = vertex_visibility(v, t, p, nrm, off)
    scene = EmbreeScene(v, t, "test")
    offsets, texels, bits, rays = scene.refine_edges(p + off * nrm, nrm, packed, 16)
    return v, t, p, nrm, off, packed, (offsets, texels, bits, rays)


def test_refined_texels_are_the_edges_and_their_sub_rays_the_32_visibility(torus_refined):
    from translume.bake.visibility import compute_visibility

    v, t, p, nrm, off, packed, (offsets, texels, bits, rays) = torus_refined
    vis = unpack_visibility(packed).reshape(len(p), -1)
    up = hemisphere_mask(nrm, 16).reshape(len(p), -1)
    nbr = texel_neighbours(16)
    # the rule, in numpy: traced, with a traced neighbour of the other value
    other = up[:, nbr] & (vis[:, nbr] != vis[:, :, None])
    want = up & other.any(axis=2)
    assert offsets[0] == 0 and offsets[-1] == len(texels) == len(bits)
    assert want.sum() > 20 * len(p)  # the inner ring sees the other side of the tube
    for i in range(len(p)):
        np.testing.assert_array_equal(texels[offsets[i]:offsets[i + 1]], np.flatnonzero(want[i]))
    # the sub-rays are the 32 x 32 texel centres inside: the same rays as compute_visibility's
    vis32 = compute_visibility(v, t, p, nrm, 32, off, "embree").reshape(len(p), 6, 16, 2, 16, 2)
    sub32 = vis32.transpose(0, 1, 2, 4, 3, 5).reshape(len(p), 1536, 4)
    up32 = (np.einsum("nk,tqk->ntq", nrm, subtexel_directions(16)) > 0)
    row = np.repeat(np.arange(len(p)), np.diff(offsets))
    got = (bits[:, None] >> np.arange(4)) & 1
    ref = np.where(up32[row, texels], sub32[row, texels], True)  # below the horizon: open
    np.testing.assert_array_equal(got.astype(bool), ref)
    assert rays == int(up32[row, texels].sum())
    # partly covered texels exist: what the centre ray alone cannot say
    cover = got.sum(axis=1)
    assert ((cover > 0) & (cover < 4)).mean() > 0.2


def test_coverage_takes_the_occluders_edge_out_of_the_baseline(torus_refined):
    """The baseline of the torus's vertices, untruncated, under park without its sun (the key
    light, exact at run time), against the sum over the 32 x 32 visibility: the centre bits
    alone are off by 10-20% at p99 where the far side of the tube cuts the sky; the refined
    coverage comes within a third of that (fails on bake version 16, which had no sub-rays)."""
    from translume.app.keylight import split_key_lights
    from translume.app.lighting import LightingSource, lighting_cube, rotation_y
    from translume.assets.envmaps import load_environment
    from translume.assets.materials import get_material
    from translume.bake.cubemap import texel_solid_angles
    from translume.bake.phase import factor_phase
    from translume.bake.visibility import compute_visibility
    from tests.test_single import run_kernel

    v, t, p, nrm, off, packed, (offsets, texels, bits, _) = torus_refined
    mat = get_material("paper-teapot")
    factors = factor_phase(mat.g, 2, mat.eta)
    thick = np.full(len(p), 9.0)
    vis = unpack_visibility(packed)
    _, b_centre, *_ = run_kernel(vis, nrm, thick, mat, factors, 0, terms=8, bl_terms=1536)
    _, b_cover, *_ = run_kernel(vis, nrm, thick, mat, factors, 0, terms=8, bl_terms=1536,
                                refinement=(offsets, texels, bits))
    src = LightingSource.from_environment(load_environment("park"), 32)
    from translume.bake.haar import haar_cube

    d32 = texel_directions(32).reshape(-1, 3)
    w32 = texel_solid_angles(32).reshape(-1)
    vis32 = compute_visibility(v, t, p, nrm, 32, off, "embree").reshape(len(p), -1)
    errs = {}
    for deg in (0.0, 90.0, 150.0):
        rem, *_ = split_key_lights(lighting_cube(src, 32, rotation_y(deg)))
        lum = rem.astype(np.float64) @ np.array([0.2126, 0.7152, 0.0722])
        want = (vis32 * np.maximum(nrm @ d32.T, 0.0) * w32) @ lum.reshape(-1)
        hl = haar_cube(lum)
        lit = want > 0.1 * want.mean()
        for name, b in (("centre", b_centre), ("cover", b_cover)):
            e = np.abs(b @ hl - want)[lit] / want[lit]
            errs.setdefault(name, []).append(float(np.percentile(e, 99)))
    assert max(errs["centre"]) > 0.08, errs
    assert max(errs["cover"]) < 0.05 and max(errs["cover"]) < 0.4 * max(errs["centre"]), errs


def test_adaptive_count_keeps_the_fewest_largest_within_the_budget():
    rng = np.random.default_rng(5)
    for trial in range(200):
        mag = rng.random(300) ** 4
        mag[rng.random(300) < 0.3] = 0.0
        if trial % 3 == 0:
            mag = np.round(mag * 8) / 8  # ties
        k = int(rng.integers(1, 120))
        sel = np.empty(k, np.int64)
        m = top_k_select(mag, k, sel)
        lo = int(rng.integers(0, 20))
        budget = float(rng.random() * mag.sum() * 0.5)
        if trial % 4 == 1:
            lo, budget = int(rng.integers(2, 40)), float(mag.sum())  # the floor binds: min(lo, m) kept
        top = sel[:m].copy()
        got = adaptive_count(mag, sel, m, lo, budget)
        # reference: the m selected, largest first (ties by position), the shortest prefix
        order = sorted(top, key=lambda j: (-mag[j], j))
        want = m
        for c in range(1, m + 1):
            if c >= lo and mag.sum() - sum(mag[j] for j in order[:c]) <= budget:
                want = c
                break
        assert got == want
        if trial % 4 == 1:
            assert got == min(lo, m)
        np.testing.assert_array_equal(sel[:got], np.sort(order[:want]))


def test_a_vertex_storing_its_occluders_shadow_keeps_enough_of_it(torus_refined):
    """Single scattering of the torus's vertices under park without its sun (the key light,
    exact at run time), the kept terms against every coefficient of the same stored vectors,
    relative to the vertex's whole single scattering (T's product), seen from +z: with the
    rule of bake version 17 alone (dropped energy within a tenth of T's) a vertex storing
    T - A, the shadow of the tube's far side in its sky, kept too little of it (p99 13-37%);
    bake version 19 also bounds the drop by a fraction of the stored vector's own energy."""
    from translume.app.keylight import split_key_lights
    from translume.app.lighting import LightingSource, lighting_cube, rotation_y
    from translume.assets.envmaps import load_environment
    from translume.assets.materials import get_material
    from translume.bake.haar import haar_cube
    from translume.bake.phase import PhaseView, cone_radius, factor_phase
    from translume.bake.spherical import refract_directions
    from translume.material import LUMINANCE
    from tests.test_single import run_kernel

    v, t, p, nrm, off, packed, refinement = torus_refined
    mat = get_material("paper-teapot")
    f = factor_phase(mat.g, 2, mat.eta)
    thick = np.full(len(p), 9.0)
    vis = unpack_visibility(packed)
    most, fewest, tol = single_allocation(32)
    runs = {"T": dict(split=0), "X": dict(), "old": dict(terms=128, allocation=(fewest, tol, 1, 0.0)),
            "new": dict(terms=most, allocation=(fewest, tol, 1, 0.0, *stored_rule()))}
    out = {k: run_kernel(vis, nrm, thick, mat, f, 0, **({"terms": 1536, "split": 1} | kw), bl_terms=1,
                         refinement=refinement[:3], sparse=True) for k, kw in runs.items()}
    assert (out["new"][0] > out["old"][0]).any() and out["new"][0].mean() < 2 * out["old"][0].mean()
    eye = np.broadcast_to(np.array([0.0, 0.0, 1.0]), nrm.shape)
    view = PhaseView(np.asarray(f.view, np.float32), np.asarray(f.modes, np.int32), cone_radius(mat.eta))
    h = view.view_weights(refract_directions(eye, nrm, mat.eta)[0], nrm)
    facing = nrm[:, 2] > 0.2
    src = LightingSource.from_environment(load_environment("park"), 32)
    p99 = {"old": [], "new": []}
    for deg in (0.0, 90.0, 150.0, 270.0):
        rem = split_key_lights(lighting_cube(src, 32, rotation_y(deg)))[0].astype(np.float64)
        hl = np.stack([haar_cube(rem[..., c]) for c in range(3)], -1).reshape(6144, 3)

        def radiance(cnt, idx, val):
            keep = np.arange(idx.shape[1])[None] < cnt[:, None]
            prod = val.reshape(*val.shape[:2], f.terms, 3) * hl[idx][:, :, None, :] * keep[..., None, None]
            return np.einsum("vk,vekc->vc", h, prod) @ LUMINANCE

        whole = radiance(*out["T"])
        lit = facing & (whole > 0.1 * whole[facing].mean())
        every = radiance(*out["X"])
        for k in p99:
            p99[k].append(float(np.percentile(np.abs(radiance(*out[k]) - every)[lit] / whole[lit], 99)))
    assert max(p99["old"]) > 0.12, p99
    assert max(p99["new"]) < 0.7 * max(p99["old"]) and all(a < 1.02 * b for a, b in zip(p99["new"], p99["old"])), p99


def test_single_allocation_bounds():
    assert single_allocation(32, "fixed") == (32, 32, 0.0)
    most, fewest, tol = single_allocation(32, "adaptive")
    assert (most, fewest) == (256, 8) and 0 < tol < 1  # 8 x since bake version 19
    assert single_allocation(128, "adaptive", baseline=True)[:2] == (512, 32)  # the baseline's cap stays 4 x
    assert stored_rule("fixed") == (0.0, 0.0) and 0 < stored_rule()[1] < tol < stored_rule()[0] < 1
    assert single_allocation(1000, "adaptive")[0] == 1536
    assert single_allocation(2, "adaptive")[1] == 1


def test_the_cache_schema_checks_the_refinement_all_or_none():
    from translume.cache.validate import EntryInvalid, check_arrays

    v = 3
    base = {"vis16": np.zeros((v, 192), np.uint8), "thickness": np.ones(v, np.float32)}
    sub = {"sub_offsets": np.array([0, 2, 2, 3], np.int64), "sub_texel": np.array([4, 9, 1535], np.uint16),
           "sub_bits": np.array([0, 15, 7], np.uint8)}
    meta = {"vertices": v}
    check_arrays("vertex-visibility", base, meta)  # an older bake version's entry: valid, rebuilt by the bake
    check_arrays("vertex-visibility", base | sub, meta)
    bad = [({"sub_texel": np.array([4, 9, 1536], np.uint16)}, "1536"),
           ({"sub_bits": np.array([0, 16, 7], np.uint8)}, "16"),
           ({"sub_offsets": np.array([0, 2, 1, 3], np.int64)}, "decreases"),
           ({"sub_offsets": np.array([0, 2, 2, 2], np.int64)}, "ends at"),
           ({"sub_offsets": np.array([0, 2, 3], np.int64)}, "sub_offsets"),
           ({"sub_bits": np.zeros(2, np.uint8)}, "sub_bits")]
    for change, words in bad:
        with pytest.raises(EntryInvalid, match=words):
            check_arrays("vertex-visibility", base | sub | change, meta)
    with pytest.raises(EntryInvalid, match="sub_bits"):
        check_arrays("vertex-visibility", base | {"sub_offsets": sub["sub_offsets"], "sub_texel": sub["sub_texel"]},
                     meta)


def test_an_entry_without_the_refinement_is_rebuilt(tmp_path):
    """A vertex-visibility entry of the right size but an older layout (no sub_* arrays) under
    this key is reported and rebuilt, never read as 'no texel refined'."""
    from translume.assets.materials import get_material
    from translume.bake.mesh import geometry_id, load_mesh
    from translume.bake.pipeline import VERTEX_VIS_STAGE, BakeParams, bake, vertex_visibility_key
    from translume.cache.store import CacheStore
    from tests.test_pipeline import _recorder

    store = CacheStore(tmp_path / "c")
    params = BakeParams(max_samples=800)
    mesh = load_mesh("teapot-small")
    vkey = vertex_visibility_key(geometry_id(mesh), 1.0, params)
    nv = len(mesh.vertices)
    store.save(VERTEX_VIS_STAGE, vkey, {"vis16": np.zeros((nv, 192), np.uint8),
                                        "thickness": np.ones(nv, np.float32)}, {"vertices": nv})
    messages = []
    res = bake("teapot-small", get_material("skin1"), params, store=store, progress=_recorder(messages)())
    assert any("has no edge refinement" in m for m in messages), messages
    fixed = store.load(VERTEX_VIS_STAGE, vkey)
    assert "sub_offsets" in fixed.arrays and int(fixed.arrays["sub_offsets"][-1]) > 0
    assert res.single is not None
