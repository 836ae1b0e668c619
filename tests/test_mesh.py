"""translume.bake.mesh: file formats, validation errors, repairs, normals, units and identity."""

from __future__ import annotations

import json
import struct
import warnings

import numpy as np
import pytest

from translume.bake import mesh as mesh_mod
from translume.errors import MeshError
from translume.bake.mesh import (Mesh, MeshWarning, load_mesh, mesh_from_arrays, mesh_identity, signed_volume,
                                  vertex_normals)
from translume.topology import boundary_edges, boundary_loops


def octahedron() -> tuple[np.ndarray, np.ndarray]:
    """A closed, outward-wound octahedron with non-trivial coordinates (6 vertices, 8 faces)."""
    v = np.array([[1.5, 0, 0], [-1.5, 0, 0], [0, 2.25, 0], [0, -2.25, 0], [0, 0, 0.75], [0, 0, -0.75]])
    v = v + np.array([0.125, -0.5, 3.0])
    t = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])
    return v, t


def canonical(vertices: np.ndarray, triangles: np.ndarray, decimals: int = 5) -> list:
    """Triangles as sorted position tuples, each rotated to start at its smallest corner
    (winding kept), for comparing meshes whatever their vertex order."""
    out = []
    for tri in triangles:
        pts = [tuple(np.round(vertices[i], decimals) + 0.0) for i in tri]
        k = pts.index(min(pts))
        out.append(tuple(pts[k:] + pts[:k]))
    return sorted(out)


def write_o3d(path, v, t) -> None:
    import open3d as o3d

    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(t))
    if path.suffix == ".stl":
        m.compute_triangle_normals()  # Open3D's STL writer needs them
    assert o3d.io.write_triangle_mesh(str(path), m, write_ascii=path.suffix == ".ply")


def write_glb(path, v, t) -> None:
    """Minimal binary glTF 2.0 (JSON chunk + BIN chunk).  Open3D's own .glb writer embeds
    the buffer as a data URI without a BIN chunk, which its reader then rejects."""
    v32, idx = np.asarray(v, np.float32), np.asarray(t, np.uint32)
    binary = idx.tobytes() + v32.tobytes()
    doc = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
           "meshes": [{"primitives": [{"attributes": {"POSITION": 1}, "indices": 0, "mode": 4}]}],
           "buffers": [{"byteLength": len(binary)}],
           "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": idx.nbytes, "target": 34963},
                           {"buffer": 0, "byteOffset": idx.nbytes, "byteLength": v32.nbytes, "target": 34962}],
           "accessors": [{"bufferView": 0, "componentType": 5125, "count": idx.size, "type": "SCALAR"},
                         {"bufferView": 1, "componentType": 5126, "count": len(v32), "type": "VEC3",
                          "min": v32.min(0).tolist(), "max": v32.max(0).tolist()}]}
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    binary += b"\0" * (-len(binary) % 4)
    body = struct.pack("<II", len(js), 0x4E4F534A) + js + struct.pack("<II", len(binary), 0x004E4942) + binary
    path.write_bytes(struct.pack("<III", 0x46546C67, 2, 12 + len(body)) + body)


@pytest.mark.parametrize("ext", [".obj", ".ply", ".off", ".stl", ".gltf", ".glb"])
def test_format_round_trip(tmp_path, ext):
    v, t = octahedron()
    path = tmp_path / f"octa{ext}"
    (write_glb if ext == ".glb" else write_o3d)(path, v, t)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        m = load_mesh(str(path))
    repairs = [w for w in caught if issubclass(w.category, MeshWarning)]
    if ext == ".stl":  # STL stores a triangle soup: the loader merges its corners
        assert repairs and "merged" in str(repairs[0].message)
    else:
        assert not repairs
    assert m.name == "octa" and m.n_vertices == 6 and m.n_triangles == 8
    assert m.vertices.dtype == np.float64 and m.triangles.dtype == np.int32
    decimals = 5 if ext in (".stl", ".glb") else 9  # float32 formats
    assert canonical(m.vertices, m.triangles, decimals) == canonical(v, t, decimals)
    structural = [n for n in m.notes if not n.startswith(("merged", "glTF positions are metres"))]
    assert structural == []  # closed, manifold, consistent
    assert any(n.startswith("glTF") for n in m.notes) == (ext in (".gltf", ".glb"))
    assert m.signed_volume_mm3 > 0


def _ply(body_vertices: str, body_faces: str, nv: int, nf: int) -> str:
    return ("ply\nformat ascii 1.0\n"
            f"element vertex {nv}\nproperty float x\nproperty float y\nproperty float z\n"
            f"element face {nf}\nproperty list uchar int vertex_indices\nend_header\n"
            f"{body_vertices}{body_faces}")


BROKEN = {
    "empty.obj": (b"", "empty"),
    "garbage.ply": (bytes(np.random.default_rng(1).integers(0, 256, 600, dtype=np.uint8)), "could not be read"),
    "garbage.obj": (bytes(np.random.default_rng(2).integers(0, 256, 600, dtype=np.uint8)), ""),
    "garbage.stl": (bytes(np.random.default_rng(3).integers(0, 256, 600, dtype=np.uint8)), "could not be read"),
    "garbage.glb": (bytes(np.random.default_rng(4).integers(0, 256, 600, dtype=np.uint8)), "could not be read"),
    "text.off": (b"this is not an OFF file\n", ""),
    "nan.ply": (_ply("nan 0 0\n1 0 0\n0 1 0\n", "3 0 1 2\n", 3, 1).encode(), "non-finite"),
    "nan.obj": (b"v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "non-finite"),
    "range.ply": (_ply("0 0 0\n1 0 0\n0 1 0\n", "3 0 1 9\n", 3, 1).encode(), "references vertex 9"),
    "range.off": (b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n", "references vertex 7"),
    "range.obj": (b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n", "out of range"),
    "points.ply": (_ply("0 0 0\n1 0 0\n0 1 0\n", "", 3, 0).encode(), "no triangles"),
    "flat.off": (b"OFF\n3 1 0\n0 0 0\n1 0 0\n2 0 0\n3 0 1 2\n", "degenerate"),
    "cloud.xyz": (b"0 0 0\n1 0 0\n", "unsupported mesh format '.xyz'"),
}


@pytest.mark.parametrize("fname", sorted(BROKEN))
def test_broken_inputs_one_line(tmp_path, fname):
    data, fragment = BROKEN[fname]
    path = tmp_path / fname
    path.write_bytes(data)
    with pytest.raises(MeshError) as info:
        load_mesh(str(path))
    msg = str(info.value)
    assert "\n" not in msg and str(path) in msg and fragment in msg


def test_missing_file_and_unknown_name(tmp_path):
    with pytest.raises(MeshError, match="no such file") as info:
        load_mesh(str(tmp_path / "nope.obj"))
    assert "\n" not in str(info.value)
    with pytest.raises(MeshError, match="not a bundled mesh: teapot, teapot-small, bunny"):
        load_mesh("teapott")
    with pytest.raises(MeshError, match="directory"):
        load_mesh(str(tmp_path))
    with pytest.raises(MeshError, match="no such file"):
        mesh_identity(str(tmp_path / "nope.ply"))


def test_array_validation_errors():
    v, t = octahedron()
    bad = v.copy()
    bad[3, 1] = np.inf
    with pytest.raises(MeshError, match="non-finite.*vertex 3"):
        mesh_from_arrays(bad, t, name="x")
    with pytest.raises(MeshError, match="references vertex -1"):
        mesh_from_arrays(v, np.vstack([t, [0, 1, -1]]), name="x")
    with pytest.raises(MeshError, match="references vertex 6, but there are only 6"):
        mesh_from_arrays(v, np.vstack([t, [0, 1, 6]]), name="x")
    with pytest.raises(MeshError, match="no triangles"):
        mesh_from_arrays(v, np.zeros((0, 3), int), name="x")
    with pytest.raises(MeshError, match="no vertices"):
        mesh_from_arrays(np.zeros((0, 3)), t, name="x")
    with pytest.raises(MeshError, match="shape"):
        mesh_from_arrays(v[:, :2], t, name="x")
    with pytest.raises(MeshError, match="all 2 triangles are degenerate"):
        mesh_from_arrays(v, [[0, 0, 1], [1, 2, 2]], name="x")


def test_repairs_are_reported_and_applied():
    v, t = octahedron()
    # 6: duplicate of 0, 7: unused, 8: midpoint of edge 0-2
    extra_v = np.vstack([v, v[0], [9.0, 9.0, 9.0], v[0] + 0.5 * (v[2] - v[0])])
    extra_t = np.vstack([t, [0, 0, 1],  # repeated index
                         [0, 8, 2],  # collinear: zero area
                         [4, 2, 0],  # duplicate of triangle 0 (reversed winding)
                         [0, 2, 4]])  # exact duplicate
    extra_t[0] = [6, 2, 4]  # use the duplicate vertex instead of vertex 0
    with pytest.warns(MeshWarning) as caught:
        m = mesh_from_arrays(extra_v, extra_t, name="repair-me")
    text = str(caught[0].message)
    assert text.startswith("repair-me: ")
    for fragment in ("merged 1 duplicate vertices", "removed 2 degenerate triangles",
                     "removed 2 duplicate triangles", "removed 2 unreferenced vertices"):
        assert fragment in text and fragment in m.notes
    assert m.n_vertices == 6 and m.n_triangles == 8
    assert canonical(m.vertices, m.triangles) == canonical(v, t)
    np.testing.assert_array_equal(m.vertices, v)  # first-occurrence order kept


def test_clean_mesh_keeps_order_and_open_mesh_is_only_noted():
    v, t = octahedron()
    m = mesh_from_arrays(v[:5], t[:4], name="cap")  # upper half: open, 4 boundary edges
    np.testing.assert_array_equal(m.vertices, v[:5])
    np.testing.assert_array_equal(m.triangles, t[:4])
    assert m.notes == ("open mesh: 4 boundary edges; light leaks at the boundary",)
    loops = boundary_loops(m.triangles)
    assert len(loops) == 1 and sorted(loops[0].tolist()) == [0, 1, 2, 3]
    assert len(boundary_edges(m.triangles)) == 4
    fin = np.vstack([t, [0, 2, 1]])  # third triangle on edge 0-2 (and flipped)
    notes = mesh_from_arrays(v, fin, name="fin").notes
    assert any(n.startswith("non-manifold: ") for n in notes)
    assert any(n.startswith("inconsistent winding: ") for n in notes)


def uv_sphere(radius: float = 2.0, n_lat: int = 24, n_lon: int = 48) -> tuple[np.ndarray, np.ndarray]:
    """Closed UV sphere (poles as single vertices), outward winding."""
    th = np.linspace(0, np.pi, n_lat + 1)[1:-1]
    ph = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    T, P = np.meshgrid(th, ph, indexing="ij")
    ring = np.stack([np.sin(T) * np.cos(P), np.cos(T), -np.sin(T) * np.sin(P)], -1).reshape(-1, 3)
    v = radius * np.vstack([[0, 1, 0], ring, [0, -1, 0]])
    tris = []
    idx = lambda i, j: 1 + i * n_lon + (j % n_lon)  # noqa: E731
    for j in range(n_lon):
        tris.append([0, idx(0, j), idx(0, j + 1)])
        tris.append([len(v) - 1, idx(n_lat - 2, j + 1), idx(n_lat - 2, j)])
        for i in range(n_lat - 2):
            tris += [[idx(i, j), idx(i + 1, j), idx(i + 1, j + 1)], [idx(i, j), idx(i + 1, j + 1), idx(i, j + 1)]]
    t = np.array(tris)
    if signed_volume(v, t) < 0:
        t = t[:, ::-1]
    return v, t


def test_normals_unit_and_outward_on_sphere_and_box():
    v, t = uv_sphere()
    m = mesh_from_arrays(v + [1.0, -2.0, 0.5], t, name="sphere")
    n = m.vertex_normals
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-12)
    radial = (m.vertices - [1.0, -2.0, 0.5]) / 2.0
    assert np.einsum("ij,ij->i", n, radial).min() > 0.99
    assert m.signed_volume_mm3 == pytest.approx(4 / 3 * np.pi * 8, rel=0.03)
    tri_n = m.triangle_normals
    centroids = m.vertices[m.triangles].mean(axis=1) - [1.0, -2.0, 0.5]
    assert (np.einsum("ij,ij->i", tri_n, centroids) > 0).all()

    import open3d as o3d

    box = o3d.geometry.TriangleMesh.create_box(2.0, 1.0, 0.5)
    bv, bt = np.asarray(box.vertices), np.asarray(box.triangles)
    mb = mesh_from_arrays(bv, bt, name="box")
    d = mb.vertices - mb.vertices.mean(axis=0)
    assert (np.einsum("ij,ij->i", mb.vertex_normals, d) > 0).all()
    np.testing.assert_allclose(np.linalg.norm(mb.vertex_normals, axis=1), 1.0, atol=1e-12)
    assert mb.surface_area == pytest.approx(2 * (2.0 * 1.0 + 2.0 * 0.5 + 1.0 * 0.5))


def test_normal_fallback_for_cancelling_neighbourhood():
    # vertex 0 touches two equal triangles of opposite orientation: the weighted sum is 0
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0.0]])
    t = np.array([[0, 1, 2], [0, 4, 3]])
    n = vertex_normals(v, t)
    assert np.isfinite(n).all()
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(n[1], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(n[3], [0, 0, -1], atol=1e-12)


def test_unit_mm_scaling(tmp_path):
    v, t = octahedron()
    path = tmp_path / "o.ply"
    write_o3d(path, v, t)
    m1, m10 = load_mesh(str(path)), load_mesh(str(path), unit_mm=10.0)
    assert m1.unit_mm == 1.0 and m10.unit_mm == 10.0
    np.testing.assert_array_equal(m1.vertices, m10.vertices)
    np.testing.assert_allclose(m10.vertices_mm, 10 * m1.vertices)
    assert m10.surface_area_mm2 == pytest.approx(100 * m1.surface_area_mm2)
    assert m10.diagonal_mm == pytest.approx(10 * m1.diagonal)
    np.testing.assert_allclose(m10.bbox_mm, 10 * m1.bbox)
    assert m10.source_id != m1.source_id
    for bad in (0, -1.0, float("nan"), float("inf"), "abc"):
        with pytest.raises(MeshError, match="unit-mm"):
            load_mesh(str(path), unit_mm=bad)
    small = load_mesh("teapot-small", unit_mm=0.5)
    assert small.extent_mm[0] == pytest.approx(50.0, abs=0.01)


def test_mesh_identity_matches_and_tracks_bytes(tmp_path, monkeypatch):
    v, t = octahedron()
    a, b = tmp_path / "a.obj", tmp_path / "b.obj"
    write_o3d(a, v, t)
    b.write_bytes(a.read_bytes())
    ident = mesh_identity(str(a))
    assert ident == load_mesh(str(a)).source_id and len(ident) == 32
    assert mesh_identity(str(b)) == ident  # content, not path
    assert mesh_identity(str(a), 2.0) == load_mesh(str(a), 2.0).source_id != ident
    assert mesh_identity(str(a), 1.0) == ident  # None means 1 for files
    a.write_bytes(a.read_bytes() + b"# touched\n")
    assert mesh_identity(str(a)) != ident
    for name in ("teapot-small", "bunny"):
        assert mesh_identity(name) == load_mesh(name).source_id
    assert mesh_identity("teapot") != mesh_identity("teapot-small")

    # without loading: no parsing, no tessellation
    def boom(*args, **kwargs):
        raise AssertionError("loaded")

    monkeypatch.setattr(mesh_mod, "read_mesh_file", boom)
    import translume.assets.teapot as tp

    monkeypatch.setattr(tp, "_build", boom)
    tp._cached.cache_clear()
    mesh_identity(str(a))
    mesh_identity("teapot")
    tp._cached.cache_clear()


def test_mesh_is_immutable():
    v, t = octahedron()
    m = mesh_from_arrays(v, t, name="x")
    with pytest.raises(ValueError):
        m.vertices[0, 0] = 1.0
    with pytest.raises(ValueError):
        m.vertices_mm[0, 0] = 1.0
    with pytest.raises(AttributeError):
        m.name = "y"  # type: ignore[misc]
    assert isinstance(m, Mesh) and "6 vertices, 8 triangles" in m.summary()


def test_overlapping_captures_of_native_output_leave_the_descriptors_as_they_were():
    """bake-many loads meshes in threads: a second capture that starts while the first is
    open, and ends after it, must not leave descriptor 1 or 2 on the first's temporary file
    (without the lock it always did: the second restores what it saved, the first's file)."""
    import os
    import threading

    before = [os.fstat(fd) for fd in (1, 2)]
    a_in, b_in, a_out = threading.Event(), threading.Event(), threading.Event()
    texts = {}

    def first():
        with mesh_mod._captured_native_output() as log:
            a_in.set()
            b_in.wait(0.5)  # never set while this capture holds the process's descriptors
            os.write(1, b"first\n")
        a_out.set()
        texts["a"] = log

    def second():
        a_in.wait(5)
        with mesh_mod._captured_native_output() as log:
            b_in.set()
            os.write(1, b"second\n")
            a_out.wait(5)  # end after the first
        texts["b"] = log

    threads = [threading.Thread(target=first), threading.Thread(target=second)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    after = [os.fstat(fd) for fd in (1, 2)]
    assert [(s.st_dev, s.st_ino) for s in after] == [(s.st_dev, s.st_ino) for s in before]
    assert texts["a"].text == "first\n" and texts["b"].text == "second\n"


def test_output_under_the_lock_waits_for_a_capture_and_reaches_the_real_stream(capsys):
    """bake-many's rows, printed by one job while another loads its mesh, go to stdout,
    not into the loader's capture (which is thrown away)."""
    import threading

    a_in = threading.Event()
    texts = {}

    def loader():
        with mesh_mod._captured_native_output() as log:
            a_in.set()
            threading.Event().wait(0.3)
        texts["a"] = log

    def reporter():
        a_in.wait(5)
        with mesh_mod.output_lock():
            print("row of another scene", flush=True)

    threads = [threading.Thread(target=loader), threading.Thread(target=reporter)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    assert "row of another scene" not in texts["a"].text
    assert "row of another scene" in capsys.readouterr().out
