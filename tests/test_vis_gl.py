"""OpenGL (EGL) visibility backend against a brute-force numpy ray caster."""

from __future__ import annotations

import numpy as np
import pytest

from translume.bake.cubemap import texel_directions
from translume.bake.vis_gl import create_gl_context, gl_available, gl_visibility, hemisphere_mask
from translume.shaders import list_programs, load_program_source, program_stages

_GL_OK, _GL_WHY = gl_available()
if not _GL_OK:
    pytest.skip(f"EGL OpenGL context unavailable ({_GL_WHY}); GL tests need Mesa/EGL",
                allow_module_level=True)

pytestmark = pytest.mark.gl

R = 16


def reference_visibility(vertices: np.ndarray, triangles: np.ndarray, origins: np.ndarray,
                         normals: np.ndarray, resolution: int, offset: float) -> np.ndarray:
    """Moller-Trumbore brute force: every texel-centre ray of every point against every triangle.

    Vectorised over (point, direction, triangle); returns ``(N, 6, R, R)`` bool, True = no hit,
    False outside the open upper hemisphere.  Meant for scenes of a few dozen triangles.
    """
    dirs = texel_directions(resolution).reshape(-1, 3)  # (M, 3)
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(triangles)]  # (F, 3, 3)
    o = np.asarray(origins, dtype=np.float64) + offset * np.asarray(normals, dtype=np.float64)
    e1 = tri[:, 1] - tri[:, 0]
    e2 = tri[:, 2] - tri[:, 0]
    pvec = np.cross(dirs[:, None, :], e2[None, :, :])  # (M, F, 3)
    det = np.einsum("fk,mfk->mf", e1, pvec)  # (M, F)
    ok = np.abs(det) > 1e-14
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    tvec = o[:, None, :] - tri[None, :, 0]  # (N, F, 3)
    qvec = np.cross(tvec, e1[None])  # (N, F, 3)
    u = np.einsum("nfk,mfk->nmf", tvec, pvec) * inv  # (N, M, F)
    v = np.einsum("mk,nfk->nmf", dirs, qvec) * inv
    t = np.einsum("fk,nfk->nf", e2, qvec)[:, None, :] * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-9)
    up = hemisphere_mask(normals, resolution)  # the same float64 horizon test as the backend
    return ~hit.any(axis=2).reshape(up.shape) & up


def quad(centre, a, b) -> tuple[np.ndarray, np.ndarray]:
    """Parallelogram ``centre +- a +- b`` as 4 vertices and 2 triangles."""
    c, a, b = (np.asarray(x, dtype=np.float64) for x in (centre, a, b))
    verts = np.array([c - a - b, c + a - b, c + a + b, c - a + b])
    return verts, np.array([[0, 1, 2], [0, 2, 3]])


def cube_mesh(half: float = 1.0, flip: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Closed axis-aligned cube ``[-half, half]^3``: 8 vertices, 12 outward (or inward) triangles."""
    v = np.array([[x, y, z] for x in (-half, half) for y in (-half, half) for z in (-half, half)])
    t = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return v, (t[:, ::-1].copy() if flip else t)


def unit(x) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def assert_agrees(vis: np.ndarray, ref: np.ndarray, normals: np.ndarray, min_agree: float = 0.99):
    mask = hemisphere_mask(normals, vis.shape[-1])
    assert vis.shape == ref.shape and vis.dtype == bool
    assert not vis[~mask].any(), "texels with dot(n, d) <= 0 must be False"
    agree = float((vis == ref)[mask].mean())
    assert agree >= min_agree, f"GL agrees with the reference on only {agree:.4%} of hemisphere texels"
    return agree


# --- shader sources -----------------------------------------------------------------------------

def test_program_source_layout():
    assert "visibility" in list_programs()
    src = load_program_source("visibility", "vertex", {"FOO": 3, "BAR": "x"})
    lines = src.splitlines()
    assert lines[0] == "#version 330"
    assert lines[1] == "#define VERTEX_SHADER"
    assert "#define FOO 3" in lines and "#define BAR x" in lines
    assert load_program_source("visibility", "vertex") is load_program_source("visibility", "vertex")
    assert set(program_stages("visibility")) == {"vertex", "fragment"}
    with pytest.raises(ValueError):
        load_program_source("visibility", "compute")
    with pytest.raises(ValueError):
        load_program_source("visibility", "pixel")
    with pytest.raises(FileNotFoundError):
        load_program_source("no_such_program", "vertex")


def test_every_shader_compiles_on_egl():
    ctx = create_gl_context()
    try:
        for name in list_programs():
            stages = program_stages(name)
            assert stages, f"{name}.glsl has no stage sections"
            if "compute" in stages:
                ctx.compute_shader(load_program_source(name, "compute")).release()
                stages = [s for s in stages if s != "compute"]
            if stages:
                kwargs = {f"{s}_shader": load_program_source(name, s) for s in stages}
                ctx.program(**kwargs).release()
    finally:
        ctx.release()


# --- scenes against the brute-force reference ---------------------------------------------------

def test_point_under_floating_square():
    verts, tris = quad([0, 0, 1], [0.5, 0, 0], [0, 0.5, 0])
    n = np.array([[0.0, 0.0, 1.0]])
    vis = gl_visibility(verts, tris, np.zeros((1, 3)), n, R, 1e-3)
    assert_agrees(vis, reference_visibility(verts, tris, np.zeros((1, 3)), n, R, 1e-3), n)
    # +Z face (4): sc = +x, tc = -y, so |u|, |v| < 0.5 <=> cols/rows 4..11 are blocked.
    expected = np.ones((R, R), dtype=bool)
    expected[4:12, 4:12] = False
    np.testing.assert_array_equal(vis[0, 4], expected)
    assert not vis[0, 5].any()  # -Z face is entirely below the horizon
    # Side faces: the upper half (towards +z) is open, the lower half is below the horizon.
    assert vis[0, 0][:, : R // 2].all() and not vis[0, 0][:, R // 2:].any()  # +X: sc = -z


@pytest.mark.parametrize("flip", [False, True])
def test_point_inside_closed_cube_sees_nothing(flip):
    verts, tris = cube_mesh(1.0, flip)
    origins = np.array([[0.1, 0.2, -0.3], [0.0, 0.0, 0.0], [0.9, -0.8, 0.7]])
    normals = unit([[0.3, -0.5, 0.8], [0.0, 1.0, 0.0], [-1.0, -1.0, 1.0]])
    vis = gl_visibility(verts, tris, origins, normals, R, 1e-3)
    assert vis.shape == (3, 6, R, R)
    assert not vis.any(), "both windings must occlude (no face culling)"


def test_open_space_sees_full_hemisphere():
    verts, tris = quad([0, 0, -10], [1, 0, 0], [0, 1, 0])  # far behind the sample
    origins = np.array([[0.0, 0.0, 5.0], [2.0, -1.0, 3.0]])
    normals = unit([[0.3, 0.2, 0.93], [0.0, 0.0, 1.0]])
    vis = gl_visibility(verts, tris, origins, normals, R, 1e-3)
    mask = hemisphere_mask(normals, R)
    np.testing.assert_array_equal(vis, mask)


def test_off_axis_occluder_hits_one_known_texel():
    face, row, col = 1, 3, 10  # -X face, asymmetric row/col: a wrong table or flip moves it
    d0 = texel_directions(R)[face, row, col]
    a = unit(np.cross(d0, [0.0, 0.0, 1.0]))
    b = np.cross(d0, a)
    origin = np.array([0.2, -0.1, 0.3])
    # A tiny square across the centre ray (off its diagonal), far smaller than a texel.
    verts, tris = quad(origin + 3.0 * d0 + 0.01 * a + 0.013 * b, 0.05 * a, 0.05 * b)
    normals = d0[None]
    vis = gl_visibility(verts, tris, origin[None] - 1e-3 * normals, normals, R, 1e-3)
    mask = hemisphere_mask(normals, R)
    blocked = np.argwhere(mask & ~vis)
    assert blocked.tolist() == [[0, face, row, col]]
    assert vis[0, face, R - 1 - row, col] and vis[0, face, row, R - 1 - col]


def test_random_triangle_soup_matches_reference():
    rng = np.random.default_rng(7)
    centres = rng.uniform(-2, 2, size=(40, 1, 3))
    verts = (centres + rng.normal(scale=0.5, size=(40, 3, 3))).reshape(-1, 3)
    tris = np.arange(120).reshape(40, 3)
    origins = rng.uniform(-1, 1, size=(5, 3))
    normals = unit(rng.normal(size=(5, 3)))
    vis = gl_visibility(verts, tris, origins, normals, R, 1e-3)
    ref = reference_visibility(verts, tris, origins, normals, R, 1e-3)
    agree = assert_agrees(vis, ref, normals)
    assert 0.05 < ref.mean() < 0.5, "scene should be partly occluded"
    assert agree > 0.995


def _soup(seed: int, n_tri: int, n_pts: int):
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-2, 2, size=(n_tri, 1, 3))
    verts = (centres + rng.normal(scale=0.4, size=(n_tri, 3, 3))).reshape(-1, 3)
    tris = np.arange(3 * n_tri).reshape(n_tri, 3)
    origins = rng.uniform(-1.5, 1.5, size=(n_pts, 3))
    return verts, tris, origins, unit(rng.normal(size=(n_pts, 3)))


def test_batches_progress_and_shared_context(monkeypatch):
    """Several small atlases (non-square) give the same answer; progress increments sum to N."""
    import translume.bake.vis_gl as vis_gl

    verts, tris, origins, normals = _soup(3, 60, 9)
    ctx = create_gl_context()
    try:
        whole = gl_visibility(verts, tris, origins, normals, R, 1e-3, ctx=ctx)
        monkeypatch.setattr(vis_gl, "MAX_ATLAS_SIDE", 3 * R)  # 9 tiles per batch
        calls: list[int] = []
        batched = gl_visibility(verts, tris, origins, normals, R, 1e-3, ctx=ctx,
                                progress=calls.append)
        ctx.finish()  # the caller's context is still alive
    finally:
        ctx.release()
    np.testing.assert_array_equal(batched, whole)
    assert len(calls) > 2 and sum(calls) == len(origins) and min(calls) > 0
    assert_agrees(whole, reference_visibility(verts, tris, origins, normals, R, 1e-3), normals)


def test_cluster_culling_is_exact(monkeypatch):
    """Clustered multi-draw (tiny clusters, culling active) == one plain instanced draw."""
    import translume.bake.vis_gl as vis_gl

    verts, tris, origins, normals = _soup(11, 80, 12)
    monkeypatch.setattr(vis_gl, "INDIRECT_GL_VERSION", 10 ** 6)  # force the plain path
    plain, st_plain = vis_gl._render_visibility(verts, tris, origins, normals, R, 1e-3, None, None)
    assert not st_plain["indirect"] and st_plain["clusters"] == 1
    monkeypatch.setattr(vis_gl, "INDIRECT_GL_VERSION", 430)
    monkeypatch.setattr(vis_gl, "CLUSTER_TRIANGLES", 4)
    with create_gl_context() as probe:
        if probe.version_code < 430:
            pytest.skip("multi-draw indirect needs OpenGL 4.3")
    clustered, st = vis_gl._render_visibility(verts, tris, origins, normals, R, 1e-3, None, None)
    assert st["indirect"] and st["clusters"] == 20
    assert st["drawn_triangle_instances"] < 0.8 * st["tiles"] * len(tris), "culling should drop work"
    np.testing.assert_array_equal(clustered, plain)
    assert_agrees(clustered, reference_visibility(verts, tris, origins, normals, R, 1e-3), normals)


def test_empty_inputs_and_validation():
    verts, tris = quad([0, 0, 1], [1, 0, 0], [0, 1, 0])
    out = gl_visibility(verts, tris, np.zeros((0, 3)), np.zeros((0, 3)), 8)
    assert out.shape == (0, 6, 8, 8) and out.dtype == bool
    n = np.array([[0.0, 1.0, 0.0]])
    free = gl_visibility(np.zeros((0, 3)), np.zeros((0, 3), dtype=int), np.zeros((1, 3)), n, 8)
    np.testing.assert_array_equal(free, hemisphere_mask(n, 8))
    with pytest.raises(ValueError):
        gl_visibility(verts, tris[:, :2], np.zeros((1, 3)), n, 8)
    with pytest.raises(ValueError):
        gl_visibility(verts, tris + 10, np.zeros((1, 3)), n, 8)
