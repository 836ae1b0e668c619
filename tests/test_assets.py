"""Bundled assets: the Bezier teapot, the bunny, the mesh registry and material presets."""

from __future__ import annotations

import numpy as np
import pytest

import translume.assets.teapot as tp
from translume.assets.materials import PRESETS, get_material, material_from_args
from translume.assets.meshes import BUNDLED_MESHES, TEAPOT_N, TEAPOT_SMALL_N, MeshAsset, list_meshes
from translume.errors import MeshError, TranslumeError
from translume.material import Material
from translume.bake.mesh import load_mesh, signed_volume, triangle_areas
from translume.topology import boundary_loops

SCALE, OFFSET = tp.placement()  # mm per Newell unit; Newell-unit shift after the Y-up turn


def to_newell(p_mm: np.ndarray) -> np.ndarray:
    """Placed mm coordinates (..., 3) -> Newell's Z-up coordinates (..., 3)."""
    q = np.asarray(p_mm) / SCALE - OFFSET
    return np.stack([q[..., 0], -q[..., 2], q[..., 1]], -1)


@pytest.fixture(scope="module")
def teapot():
    return load_mesh("teapot")


@pytest.fixture(scope="module")
def teapot_small():
    return load_mesh("teapot-small")


def test_newell_data():
    points, patches, parts = tp.newell_data()
    assert points.shape == (306, 3) and patches.shape == (32, 16)
    assert [parts.count(p) for p in tp.PARTS] == [4, 8, 4, 4, 8, 4]
    unused = sorted(set(range(306)) - set(patches.ravel().tolist()))
    assert [i + 1 for i in unused] == [205, 206, 216, 223]  # the 0.002 offsets near the lid's pole
    assert np.allclose(points[0], [1.4, 0, 2.4]) and np.allclose(points[305], [1.425, -0.798, 0])


def test_teapot_counts_like_paper_table_1(teapot):
    assert abs(teapot.n_vertices - 150_510) / 150_510 < 0.05
    assert abs(teapot.n_triangles - 292_168) / 292_168 < 0.05
    n = TEAPOT_N
    assert teapot.n_vertices == 32 * n * n + 4 * n + 1
    assert teapot.n_triangles == 64 * n * n - 8 * n
    assert teapot.unit_mm == 1.0 and teapot.name == "teapot"


def test_teapot_small_size(teapot_small):
    assert 2000 <= teapot_small.n_vertices <= 8000
    v, t = tp.teapot_mesh(TEAPOT_SMALL_N)
    # nothing left to repair; the loader keeps float32 precision (bake.mesh)
    np.testing.assert_array_equal(teapot_small.vertices, v.astype(np.float32).astype(np.float64))
    np.testing.assert_array_equal(teapot_small.triangles, t)


@pytest.mark.parametrize("fixture, tol", [("teapot", 0.01), ("teapot_small", 0.3)])
def test_teapot_placement(request, fixture, tol):
    m = request.getfixturevalue(fixture)
    lo, hi = m.bbox_mm
    f32 = 1e-5  # the loader rounds positions to float32 (~6e-8 relative)
    assert 100.0 - tol <= hi[0] - lo[0] <= 100.0 + f32  # largest horizontal extent = 100 mm
    assert hi[2] - lo[2] < hi[0] - lo[0]
    assert lo[1] == pytest.approx(0.0, abs=f32)  # resting on y = 0
    assert hi[1] == pytest.approx(3.15 * SCALE, abs=f32)  # knob top
    assert (lo[2] + hi[2]) / 2 == pytest.approx(0.0, abs=f32)
    assert abs((lo[0] + hi[0]) / 2) < tol
    # +Y up, spout to +X: the spout tip is high, the handle on the -X side
    tip = m.vertices[np.argmax(m.vertices[:, 0])]
    assert tip[1] > 2.3 * SCALE


def test_exact_placement_bounds():
    b = tp._surface_bounds(tp.control_points())
    np.testing.assert_allclose(b[1, 0] - b[0, 0], 100.0, atol=1e-9)
    np.testing.assert_allclose([b[0, 1], b[1, 1]], [0.0, 3.15 * SCALE], atol=1e-9)
    np.testing.assert_allclose(b[1, 2] - b[0, 2], 4.0 * SCALE, atol=1e-6)  # body 4 units across


EXPECTED_LOOPS = {  # part -> edges per loop (in units of n) and loop count
    "rim": (4, 1), "lid": (4, 1), "handle": (2, 2), "spout": (2, 2),
}


@pytest.mark.parametrize("n", [3, 8, TEAPOT_SMALL_N, 24])
def test_seams_welded_no_cracks(n):
    r = tp.teapot_report(n)
    assert r.boundary_edges_unwelded == 32 * 4 * n
    assert r.boundary_edges == 16 * n
    expected = sorted((part, k * n) for part, (k, count) in EXPECTED_LOOPS.items() for _ in range(count))
    assert list(r.loops) == expected
    assert r.pole_triangles_dropped == 8 * n  # 4 lid + 4 bottom patches, n triangles each


def test_boundary_loops_lie_where_the_teapot_is_open(teapot_small):
    """Independent of the report: the six remaining loops are the rim opening (r = 1.4,
    z = 2.4), the lid edge (r = 1.3, z = 2.4), the two handle ends and the two spout
    ends, each in the plane (containing the y axis) of its end row of control points."""
    np.testing.assert_allclose(to_newell(tp.control_points()[0, 0, 0]), [1.4, 0, 2.4], atol=1e-12)
    p_all = to_newell(teapot_small.vertices)
    loops = boundary_loops(teapot_small.triangles)
    assert len(loops) == 6
    ends = {"handle": [((-1.6, 2.025), (-1.5, 2.25)), ((-2.0, 0.9), (-1.9, 0.6))],
            "spout": [((1.7, 1.425), (1.7, 0.6)), ((2.8, 2.4), (3.2, 2.4))]}
    found = []
    for loop in loops:
        x, y, z = p_all[loop].T
        if np.allclose(z, 2.4, atol=1e-6) and np.ptp(np.hypot(x, y)) < 0.01:  # float32 positions
            r = np.hypot(x, y).mean()
            found.append("rim" if abs(r - 1.4) < 0.01 else "lid" if abs(r - 1.3) < 0.01 else "?")
            continue
        for part, segs in ends.items():
            for (x0, z0), (x1, z1) in segs:
                if np.abs((x - x0) * (z1 - z0) - (z - z0) * (x1 - x0)).max() < 1e-6:
                    found.append(part)
    assert sorted(found) == ["handle", "handle", "lid", "rim", "spout", "spout"]


def test_surface_area_converges():
    exact = tp.surface_area_exact(24)
    assert exact == pytest.approx(tp.surface_area_exact(40), rel=1e-7)
    errors = []
    for n in (4, 8, 16, 32):
        v, t = tp.teapot_mesh(n)
        errors.append((exact - triangle_areas(v, t).sum()) / exact)
    assert all(e > 0 for e in errors)  # inscribed facets under-estimate the area
    ratios = [a / b for a, b in zip(errors, errors[1:])]
    assert all(3.0 < q < 5.0 for q in ratios)  # second order
    assert errors[-1] < 1e-3


def test_big_teapot_area(teapot):
    exact = tp.surface_area_exact(24)
    assert teapot.surface_area_mm2 == pytest.approx(exact, rel=2e-4)


def test_teapot_faces_outward(teapot_small, teapot):
    r = tp.teapot_report(TEAPOT_SMALL_N)
    assert [name for name, _ in r.part_volumes_mm3] == ["body+bottom+rim", "handle", "spout", "lid"]
    assert all(vol > 0 for _, vol in r.part_volumes_mm3)
    for m in (teapot_small, teapot):
        assert signed_volume(m.vertices, m.triangles) > 0
        # the body wall away from handle and spout: normals point away from the axis
        c = to_newell(m.vertices[m.triangles].mean(axis=1))
        body = (np.abs(c[:, 1]) > 0.8) & (c[:, 2] > 0.3) & (c[:, 2] < 2.2)
        radial = tp.to_mm(c[body] * [1, 1, 0]) - tp.to_mm(np.zeros(3))
        assert body.sum() > 100
        assert (np.einsum("ij,ij->i", m.triangle_normals[body], radial) > 0).all()
        # vertex normals agree with the winding
        vn = m.vertex_normals[m.triangles[body]].mean(axis=1)
        assert (np.einsum("ij,ij->i", vn, m.triangle_normals[body]) > 0.9).all()
    # the bottom faces down, the knob top up
    tn = teapot_small.triangle_normals
    c = teapot_small.vertices[teapot_small.triangles].mean(axis=1)
    assert (tn[c[:, 1] < 0.02 * SCALE][:, 1] < -0.9).all()
    assert (tn[c[:, 1] > 3.14 * SCALE][:, 1] > 0.9).all()


def test_teapot_mesh_rejects_bad_n():
    for bad in (0, 1, -3, 2.5):
        with pytest.raises(ValueError):
            tp.teapot_mesh(bad)


def test_bunny():
    m = load_mesh("bunny")
    lo, hi = m.bbox_mm
    assert hi[1] - lo[1] == pytest.approx(60.0, abs=1e-9) and lo[1] == pytest.approx(0.0, abs=1e-9)
    assert (lo[0] + hi[0]) / 2 == pytest.approx(0.0, abs=1e-9)
    assert (lo[2] + hi[2]) / 2 == pytest.approx(0.0, abs=1e-9)
    assert m.n_vertices == 28_088 and m.n_triangles == 56_172
    assert m.notes == ()  # closed and clean
    assert m.signed_volume_mm3 > 0
    # +Y up: the flat base faces down and carries more area than anything facing up
    n, a = m.triangle_normals, m.triangle_areas
    assert a[n[:, 1] < -0.95].sum() > 2 * a[n[:, 1] > 0.95].sum()
    top = m.vertices[m.vertices[:, 1] > 54.0]  # the ears: a narrow top
    assert np.ptp(top[:, 0]) < 0.6 * (hi[0] - lo[0])


def test_bunny_missing_sample(monkeypatch, tmp_path):
    import pymeshlab

    monkeypatch.setattr(pymeshlab, "__file__", str(tmp_path / "__init__.py"))
    for call in (load_mesh, __import__("translume.bake.mesh", fromlist=["mesh_identity"]).mesh_identity):
        with pytest.raises(MeshError, match="bunny.obj is missing") as info:
            call("bunny")
        assert "\n" not in str(info.value)


def test_registry():
    assert list(BUNDLED_MESHES) == ["teapot", "teapot-small", "bunny", "sphere", "torus", "rounded-box",
                                   "slab"]
    assert [a.name for a in list_meshes()] == list(BUNDLED_MESHES)
    for asset in list_meshes():
        assert isinstance(asset, MeshAsset) and asset.unit_mm == 1.0
        assert asset.name in asset.line() and asset.size in asset.line()
        assert len(asset.identity()) == 32
    with pytest.raises(AttributeError):
        BUNDLED_MESHES["teapot"].unit_mm = 2.0  # type: ignore[misc]


JENSEN_2001 = {  # docs/design.md section 5: sigma_s' and sigma_a, mm^-1, RGB
    "apple": ((2.29, 2.39, 1.97), (0.0030, 0.0034, 0.046)),
    "cream": ((7.38, 5.47, 3.15), (0.0002, 0.0028, 0.0163)),
    "ketchup": ((0.18, 0.07, 0.03), (0.061, 0.97, 1.45)),
    "marble": ((2.19, 2.62, 3.00), (0.0021, 0.0041, 0.0071)),
    "potato": ((0.68, 0.70, 0.55), (0.0024, 0.0090, 0.12)),
    "skimmilk": ((0.70, 1.22, 1.90), (0.0014, 0.0025, 0.0142)),
    "skin1": ((0.74, 0.88, 1.01), (0.032, 0.17, 0.48)),
    "skin2": ((1.09, 1.59, 1.79), (0.013, 0.070, 0.145)),
    "wholemilk": ((2.55, 3.21, 3.77), (0.0011, 0.0024, 0.014)),
}


def test_presets_match_design():
    assert set(PRESETS) == set(JENSEN_2001) | {"paper-teapot"}
    for name, (ss, sa) in JENSEN_2001.items():
        m = PRESETS[name]
        assert m.sigma_s_prime == ss and m.sigma_a == sa and m.eta == 1.3 and m.g == 0.0 and m.name == name
    t = PRESETS["paper-teapot"]
    assert t.sigma_s_prime == (0.71, 0.79, 1.00) and t.sigma_a == (0.03, 0.38, 0.06)
    assert t.eta == 1.3 and t.g == 0.5


def test_get_material():
    assert get_material("marble") is PRESETS["marble"]
    assert get_material(" Paper_Teapot ") is PRESETS["paper-teapot"]
    with pytest.raises(TranslumeError, match="unknown material 'jade'.*apple, cream") as info:
        get_material("jade")
    assert "\n" not in str(info.value)


def test_material_from_args():
    m = material_from_args("skin1", eta=1.4, g=0.8)
    assert m.sigma_s_prime == PRESETS["skin1"].sigma_s_prime and m.eta == 1.4 and m.g == 0.8
    assert material_from_args("skin1").eta == 1.3
    c = material_from_args(sigma_s=[1, 2, 3], sigma_a="0.01, 0.02 0.03")
    assert isinstance(c, Material) and c.name == "custom"
    assert c.sigma_s_prime == (1.0, 2.0, 3.0) and c.sigma_a == (0.01, 0.02, 0.03) and c.eta == 1.3 and c.g == 0.0
    assert material_from_args(sigma_s=2.0, sigma_a=0.1, eta=1.5).sigma_a == (0.1, 0.1, 0.1)
    cases = [({"name": "marble", "sigma_s": 1.0}, "not both"),
             ({"sigma_s": 1.0}, "needs both"),
             ({}, "no material given"),
             ({"sigma_s": "1 2", "sigma_a": 0.1}, "1 or 3 values"),
             ({"sigma_s": "a b c", "sigma_a": 0.1}, "numbers"),
             ({"sigma_s": -1.0, "sigma_a": 0.1}, "invalid material"),
             ({"name": "marble", "eta": 9.0}, "eta"),
             ({"name": "marble", "g": 1.0}, "g must be"),
             ({"name": "unobtainium"}, "unknown material")]
    for kwargs, fragment in cases:
        with pytest.raises(TranslumeError, match=fragment) as info:
            material_from_args(**kwargs)
        assert "\n" not in str(info.value)


def test_slab_shape():
    """The thin leaf: closed, outward wound, 30 x 30 x 2 mm standing in x-y, an even rim."""
    m = load_mesh("slab")
    assert 10_000 <= m.n_vertices <= 20_000 and m.notes == ()
    lo, hi = m.bbox_mm
    assert np.allclose(hi - lo, [30.0, 30.0, 2.0], atol=1e-9) and lo[1] == pytest.approx(0.0, abs=1e-12)
    assert m.signed_volume_mm3 > 0
    # the rim is a half cylinder of radius 1 mm: every vertex lies on the rounded surface
    v = m.vertices_mm - [0.0, 15.0, 0.0]
    c = np.clip(v, [-14.0, -14.0, 0.0], [14.0, 14.0, 0.0])
    assert np.allclose(np.linalg.norm(v - c, axis=1), 1.0, atol=1e-9)
    # smooth: neighbouring vertex normals never turn by more than ~9 degrees (rim steps 5.6)
    e = m.triangles[:, [0, 1]]
    cos = (m.vertex_normals[e[:, 0]] * m.vertex_normals[e[:, 1]]).sum(1)
    assert cos.min() > np.cos(np.radians(9.0))
