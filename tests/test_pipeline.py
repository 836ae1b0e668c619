"""End-to-end bake checks on teapot-small: the hierarchy against a brute-force sum, staged reuse.

The brute-force reference is the paper's eq. 8 done literally: for every vertex, the sum over
*all* samples of R_d(|x_i - x_o|) E(x_i) A_i, with the same decompressed sample vectors the
hierarchy consumes, so the comparison isolates the octree approximation (clustering, node
truncation to ``node_terms``, the solid-angle criterion, the tabulated profile).
"""

import numpy as np
import pytest
import scipy.sparse as sp

from translume.assets.materials import get_material
from translume.bake.wavelet import lighting_coefficients
from translume.bake.hierarchy import apply_near_field, build_octree, evaluate_hierarchy, near_field
from translume.bake.mesh import load_mesh
from translume.bake.pipeline import IRRADIANCE_STAGE, BakeParams, bake, profile_lookup
from translume.bake.profiles import evaluate_profile, profile_params
from translume.bake.transport import SparseVectors

SMALL = dict(max_samples=3000)


def _recorder(messages: list):
    """A progress class whose instances keep the bake's message lines in ``messages``."""
    class Record:
        def start(self, *a): pass
        def advance(self, n): pass
        def finish(self, *a): pass
        def message(self, text): messages.append(text)

    return Record


@pytest.fixture(scope="module")
def teapot_bake(tmp_path_factory):
    from translume.cache.store import CacheStore

    store = CacheStore(tmp_path_factory.mktemp("cache"))
    mat = get_material("marble")
    params = BakeParams(**SMALL, profile="dipole")  # the brute force below is the radial profile's
    res = bake("teapot-small", mat, params, store=store)
    irr = store.load(IRRADIANCE_STAGE, res.entry.meta["irradiance_key"])
    return store, mat, params, res, irr


def _sample_matrix(irr):
    m = irr.meta
    sv = SparseVectors.from_arrays(irr.arrays, "e", m["bits"], m["size"])
    counts = np.diff(sv.offsets)
    rows = np.repeat(np.arange(len(counts)), counts)
    E = sp.csr_matrix((sv.values().astype(np.float64), (rows, sv.index.astype(np.int64))),
                      shape=(len(counts), sv.size))
    return sv, E


def _brute_force(v_mm, points, areas, E, pp):
    """T_d[v, j, c] = sum_i R_d,c(|x_i - x_v|) A_i E[i, j], dense (V, size, 3)."""
    d = np.linalg.norm(v_mm[:, None, :] - points[None, :, :], axis=2)
    w = evaluate_profile(pp, d) * areas[None, :, None]  # (V, N, 3)
    return np.stack([np.asarray((E.T @ w[:, :, c].T).T) for c in range(3)], axis=2)


def test_hierarchy_within_one_percent_of_brute_force(teapot_bake):
    store, mat, params, res, irr = teapot_bake
    mesh = load_mesh("teapot-small")
    sv, E = _sample_matrix(irr)
    a = irr.arrays
    pts, areas = a["points"].astype(np.float64), a["areas"].astype(np.float64)
    values = sv.values().astype(np.float64)
    tree = build_octree(pts, areas, sv.offsets, sv.index, values, sv.size, params.node_terms)
    v_mm = mesh.vertices_mm.astype(np.float64)
    rng = np.random.default_rng(3)
    sub = np.sort(rng.choice(len(v_mm), 160, replace=False))
    table, r_max = profile_lookup(v_mm, pts, mat, params.profile)
    pp = profile_params(mat, params.profile)
    count, idx, val, visited = evaluate_hierarchy(tree, v_mm[sub], pts, areas, sv.offsets, sv.index,
                                                  values, sv.size, table, r_max, params.epsilon, sv.size,
                                                  margin=float(irr.meta["spacing_mm"]))
    hier = np.zeros((len(sub), sv.size, 3))
    for row in range(len(sub)):
        hier[row, idx[row, :count[row]]] = val[row, :count[row]]
    ref = _brute_force(v_mm[sub], pts, areas, E, pp)
    err = np.linalg.norm(hier - ref) / np.linalg.norm(ref)
    # the hierarchy must actually be a hierarchy: far fewer nodes than samples per vertex
    assert visited.mean() < 0.5 * len(pts)
    assert err < 0.01, f"hierarchical T_d off by {err:.4f} (relative L2)"


def test_baked_radiance_matches_brute_force_under_lighting(teapot_bake):
    """The stored (128-term, 8-bit) T_d gives radiance within a few percent of brute force."""
    store, mat, params, res, irr = teapot_bake
    sv, E = _sample_matrix(irr)
    a = irr.arrays
    pts, areas = a["points"].astype(np.float64), a["areas"].astype(np.float64)
    td = SparseVectors.from_arrays(res.entry.arrays, "td", res.entry.meta["bits"], res.entry.meta["size"])
    verts = res.entry.arrays["vertices"].astype(np.float64)
    rng = np.random.default_rng(5)
    sub = np.sort(rng.choice(len(verts), 200, replace=False))
    cube = np.zeros((6, 32, 32))
    cube[:] = 0.2
    cube[2, 10:14, 12:16] = 40.0  # a bright patch overhead (+Y face)
    cube[0, 15:17, 15:17] = 80.0  # a sun toward +X
    L = lighting_coefficients(cube[..., None], irr.meta["wavelet"])[:, 0]  # the bake's basis
    pp = profile_params(mat, params.profile)
    e_l = E @ L  # per-sample irradiance under L
    d = np.linalg.norm(verts[sub][:, None, :] - pts[None, :, :], axis=2)
    # the bake's quadrature: the point rule, rescaled to the profile's disk integral near the vertex
    rd = apply_near_field(evaluate_profile(pp, d), near_field(pp, float(irr.meta["spacing_mm"])),
                          verts[sub], res.entry.arrays["normals"][sub].astype(np.float64), pts,
                          a["normals"].astype(np.float64), areas)
    ref = np.einsum("snc,n->sc", rd, areas * e_l)
    vals = td.values()
    row_of = np.repeat(np.arange(td.rows), np.diff(td.offsets))
    per_entry = vals * L[td.index.astype(np.int64)][:, None]
    full = np.zeros((td.rows, 3))
    np.add.at(full, row_of, per_entry)
    got = full[sub]
    err = np.linalg.norm(got - ref) / np.linalg.norm(ref)
    print(f"\nbaked radiance vs the bake's own samples, summed directly: {100 * err:.2f}%")
    # 128-term truncation dominates under this sharp light (Haar measured ~4.7%)
    assert err < 0.06, f"baked radiance off by {err:.4f}"


def test_stored_rows_are_sorted_and_unique(teapot_bake):
    """Every vertex's T_d indices strictly increase (no duplicates: a duplicate would be summed
    twice by the relight engine but overwritten by a dense scatter)."""
    _, _, _, res, _ = teapot_bake
    a = res.entry.arrays
    off, idx = a["td_offsets"], a["td_index"].astype(np.int64)
    rows = np.repeat(np.arange(len(off) - 1), np.diff(off))
    same_row = np.diff(rows) == 0
    assert np.all(np.diff(idx)[same_row] > 0)
    assert np.all(np.diff(off) >= 1)


def test_hierarchy_selection_keeps_the_largest_unique_coefficients():
    from translume.bake.hierarchy import _select_dense

    rng = np.random.default_rng(2)
    size, nc, k = 300, 3, 40
    acc = rng.standard_normal(size * nc)
    acc[: 30 * nc] = 0.0  # some empty coefficients
    acc[100 * nc:100 * nc + nc] = acc[101 * nc:101 * nc + nc] = 5.0  # an exact tie
    out_idx = np.zeros(k, np.int32)
    out_val = np.zeros((k, nc), np.float32)
    n = _select_dense(acc, nc, k, out_idx, out_val, np.zeros(size))
    mags = (acc.reshape(size, nc) ** 2).sum(1)
    want = np.sort(np.argsort(-mags, kind="stable")[:k])
    assert n == k
    assert np.array_equal(np.sort(out_idx[:n]), want) and np.all(np.diff(out_idx[:n]) > 0)
    np.testing.assert_allclose(out_val[:n], acc.reshape(size, nc)[out_idx[:n]], rtol=1e-6)


def test_foreign_vertex_visibility_entry_is_rebuilt_not_used(tmp_path):
    from translume.bake.mesh import geometry_id
    from translume.bake.pipeline import VERTEX_VIS_STAGE, vertex_visibility_key
    from translume.cache.store import CacheStore

    store = CacheStore(tmp_path / "c")
    params = BakeParams(max_samples=800)
    vkey = vertex_visibility_key(geometry_id(load_mesh("teapot-small")), 1.0, params)
    store.save(VERTEX_VIS_STAGE, vkey, {"vis16": np.zeros((7, 192), np.uint8),
                                        "thickness": np.ones(7, np.float32),
                                        "sub_offsets": np.zeros(8, np.int64), "sub_texel": np.zeros(0, np.uint16),
                                        "sub_bits": np.zeros(0, np.uint8)}, {"vertices": 7})
    messages = []
    Record = _recorder(messages)

    res = bake("teapot-small", get_material("skin1"), params, store=store, progress=Record())
    assert res.single is not None and len(res.single.arrays["ss_scale"]) == res.vertices
    assert any("does not match" in m for m in messages)
    fixed = store.load(VERTEX_VIS_STAGE, vkey)
    assert fixed.arrays["vis16"].shape == (res.vertices, 192)


def test_the_coarsening_warning_says_what_the_span_costs(tmp_path):
    """The cap coarsens the spacing: the warning gives the spans before and after and the
    blotch measured at that span (bake.pipeline.COARSE_BLOTCH), which grows as the span
    shrinks."""
    import re

    from translume.bake.pipeline import COARSE_BLOTCH, coarse_blotch
    from translume.cache.store import CacheStore

    spans = [r[0] for r in COARSE_BLOTCH]
    assert spans == sorted(spans, reverse=True)
    for span, lo, hi in COARSE_BLOTCH:
        assert coarse_blotch(span) == pytest.approx((lo, hi))
    assert coarse_blotch(0.9)[1] < coarse_blotch(0.6)[1] < coarse_blotch(0.3)[1]
    messages = []
    Record = _recorder(messages)

    material = get_material("skin1")
    bake("teapot-small", material, BakeParams(max_samples=300, single=False), store=CacheStore(tmp_path / "c"),
         progress=Record())
    line = next(m for m in messages if "coarsened" in m)
    m = re.search(r"now spans ([\d.]+) sample spacings instead of ([\d.]+).*blotchy: a blotch of (?:at least )?([\d.]+)-([\d.]+)%",
                  line)
    assert m, line
    after, before = float(m[1]), float(m[2])
    assert after < before
    lo, hi = coarse_blotch(after)
    assert float(m[3]) == pytest.approx(lo, rel=0.1) and float(m[4]) == pytest.approx(hi, rel=0.1)
