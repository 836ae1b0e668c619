"""The two visibility backends (OpenGL raster, Embree ray casting) agree on a real mesh."""

from __future__ import annotations

import os

import numpy as np
import pytest

from translume.bake.vis_gl import gl_available, gl_visibility, hemisphere_mask

_GL_OK, _GL_WHY = gl_available()
if not _GL_OK:
    pytest.skip(f"EGL OpenGL context unavailable ({_GL_WHY})", allow_module_level=True)

vis_embree = pytest.importorskip("translume.bake.vis_embree", reason="bake/vis_embree.py not available")
pymeshlab = pytest.importorskip("pymeshlab")

pytestmark = pytest.mark.gl

N_POINTS = 64
R = 32


@pytest.fixture(scope="module")
def bunny() -> tuple[np.ndarray, np.ndarray]:
    """pymeshlab's sample bunny: vertices (V, 3) float64, triangles (F, 3) int64."""
    path = os.path.join(os.path.dirname(pymeshlab.__file__), "tests", "sample_meshes", "bunny.obj")
    if not os.path.exists(path):
        pytest.skip(f"pymeshlab sample mesh missing: {path}")
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(path)
    mesh = ms.current_mesh()
    return np.asarray(mesh.vertex_matrix(), dtype=np.float64), np.asarray(mesh.face_matrix(), dtype=np.int64)


def surface_samples(vertices: np.ndarray, triangles: np.ndarray, n: int, seed: int):
    """Seeded triangle centroids and unit face normals, skipping degenerate triangles."""
    p = vertices[triangles]
    cross = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    area2 = np.linalg.norm(cross, axis=1)
    candidates = np.flatnonzero(area2 > 1e-9 * area2.max())
    pick = np.random.default_rng(seed).choice(candidates, size=n, replace=False)
    return p[pick].mean(axis=1), cross[pick] / area2[pick, None]


def test_gl_matches_embree_on_bunny(bunny):
    ok, why = vis_embree.embree_available()
    if not ok:
        pytest.skip(why)
    vertices, triangles = bunny
    origins, normals = surface_samples(vertices, triangles, N_POINTS, seed=2024)
    offset = 1e-3 * float(np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0)))

    gl = gl_visibility(vertices, triangles, origins, normals, R, offset)
    em = vis_embree.embree_visibility(vertices, triangles, origins, normals, R, offset)

    assert gl.shape == em.shape == (N_POINTS, 6, R, R)
    up = hemisphere_mask(normals, R)
    assert not gl[~up].any() and not em[~up].any()
    agree = float((gl == em)[up].mean())
    visible = float(em[up].mean())
    assert 0.2 < visible < 0.99, f"samples should be partly occluded (visible fraction {visible:.3f})"
    assert agree >= 0.99, f"GL and Embree agree on only {agree:.4%} of upper-hemisphere texels"
    # No single sample may be badly off (a wrong face, flip or tile would show up here).
    per_point = ((gl == em) & up).reshape(N_POINTS, -1).sum(1) / up.reshape(N_POINTS, -1).sum(1)
    assert per_point.min() >= 0.95, f"worst sample agrees on {per_point.min():.3f} of its texels"
