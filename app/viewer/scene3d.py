"""Open3D scene objects of the viewer: tensor meshes, in-place colour updates, the unlit material.

Every mesh in the window (object, ground, sky sphere) is a ``t.geometry.TriangleMesh``
with positions, vertex normals and float32 colours only (docs/design.md section 5), drawn
with the unlit shader so its colours reach the screen unchanged; a new frame replaces
the colours in place (:func:`update_colours`) instead of adding the mesh again.
"""

from __future__ import annotations

import numpy as np


def o3d():
    """The open3d module (imported on first use: the window needs it, the CLI does not)."""
    import open3d

    return open3d


def unlit(rendering):
    """A ``rendering.MaterialRecord`` with the "defaultUnlit" shader (vertex colours as they are)."""
    mat = rendering.MaterialRecord()
    mat.shader = "defaultUnlit"
    return mat


def tmesh(positions, normals, triangles, colours):
    """t.geometry.TriangleMesh of positions, normals, colours (N, 3) float32 and triangles (M, 3) int32."""
    m3d = o3d()
    m = m3d.t.geometry.TriangleMesh()
    m.vertex.positions = m3d.core.Tensor(np.ascontiguousarray(positions, dtype=np.float32))
    m.vertex.normals = m3d.core.Tensor(np.ascontiguousarray(normals, dtype=np.float32))
    m.vertex.colors = m3d.core.Tensor(np.ascontiguousarray(colours, dtype=np.float32))
    m.triangle.indices = m3d.core.Tensor(np.ascontiguousarray(triangles, dtype=np.int32))
    return m


def update_colours(scene, name: str, positions, colours, rendering):
    """Replace the vertex colours (N, 3) of geometry ``name`` of the Open3DScene ``scene`` in place.

    Returns the PointCloud handed to Open3D, which the caller keeps alive until the next frame.
    """
    m3d = o3d()
    pc = m3d.t.geometry.PointCloud(m3d.core.Tensor(np.ascontiguousarray(positions, dtype=np.float32)))
    pc.point.colors = m3d.core.Tensor(np.ascontiguousarray(colours, dtype=np.float32))
    scene.scene.update_geometry(name, pc, rendering.Scene.UPDATE_COLORS_FLAG)
    return pc


__all__ = ["o3d", "tmesh", "unlit", "update_colours"]
