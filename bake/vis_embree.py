"""Visibility cube maps by ray casting with Embree (Open3D ``RaycastingScene``).

Same signature as :func:`bake.vis_gl.gl_visibility`; the two backends are
checked against each other in ``tests/test_visibility_agree.py``.
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np

from .cubemap import _hemisphere_mask, subtexel_directions, texel_directions
from translume.errors import BackendError

#: Rays per ``test_occlusions`` call; bounds the temporary (rays x 6 float32) buffer.
RAY_BATCH = 1 << 21


def _scene(vertices: np.ndarray, triangles: np.ndarray, purpose: str = "Embree backend"):
    """An Open3D RaycastingScene of the mesh and the open3d module; ``purpose`` names the
    feature in the one-line error when open3d cannot be imported."""
    try:
        import open3d as o3d
    except Exception as exc:  # pragma: no cover - depends on system libraries
        raise BackendError(f"{purpose} needs open3d ({exc}); install libusb-1.0-0") from exc
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(triangles, dtype=np.uint32)))
    return scene, o3d


def embree_visibility(vertices: np.ndarray, triangles: np.ndarray, origins: np.ndarray,
                      normals: np.ndarray, resolution: int = 32, offset: float = 1e-3, *,
                      progress: Callable[[int], None] | None = None) -> np.ndarray:
    """Visibility of every cube texel centre direction from each point.

    vertices : (V, 3) float, triangles : (F, 3) int, mesh units
    origins, normals : (N, 3) points and unit normals; rays start at ``origins + offset * normals``
    resolution : R, cube face size
    progress : called with the number of points finished after each batch

    Returns (N, 6, R, R) bool, True where the ray towards the texel centre
    escapes the mesh.  Texels with ``dot(n, d) <= 0`` are False and not traced.
    """
    origins = np.asarray(origins, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    n = len(origins)
    r = int(resolution)
    dirs = texel_directions(r).reshape(-1, 3)
    out = np.zeros((n, 6 * r * r), dtype=bool)
    if n == 0:
        return out.reshape(n, 6, r, r)
    scene, o3d = _scene(vertices, triangles)
    start = origins + offset * normals
    # Points per batch so that the traced upper hemispheres stay near RAY_BATCH rays.
    per = max(1, RAY_BATCH // (3 * r * r))
    for lo in range(0, n, per):
        hi = min(n, lo + per)
        up = _hemisphere_mask(normals[lo:hi], texel_directions(r)).reshape(hi - lo, -1)  # (b, T)
        pi, ti = np.nonzero(up)
        rays = np.empty((len(pi), 6), dtype=np.float32)
        rays[:, :3] = start[lo + pi]
        rays[:, 3:] = dirs[ti]
        occluded = scene.test_occlusions(o3d.core.Tensor(rays)).numpy()
        block = np.zeros(up.shape, dtype=bool)
        block[pi, ti] = ~occluded
        out[lo:hi] = block
        if progress is not None:
            progress(hi - lo)
    return out.reshape(n, 6, r, r)


def embree_available() -> tuple[bool, str]:
    """Whether the Embree backend can be used here, and why not."""
    try:
        import open3d as o3d  # noqa: F401
        o3d.t.geometry.RaycastingScene()
    except Exception as exc:  # pragma: no cover - depends on system libraries
        return False, f"open3d RaycastingScene unavailable: {exc}"
    return True, "ok"


def benchmark_embree(vertices: np.ndarray, triangles: np.ndarray, n_points: int = 256,
                     resolution: int = 32, seed: int = 0) -> dict:
    """Time :func:`embree_visibility` on random triangle centroids; rays/s and cube maps/s."""
    rng = np.random.default_rng(seed)
    tri = np.asarray(triangles)[rng.integers(0, len(triangles), n_points)]
    v = np.asarray(vertices, dtype=np.float64)
    p = v[tri].mean(axis=1)
    nrm = np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-30)
    diag = float(np.linalg.norm(v.max(0) - v.min(0)))
    t0 = time.perf_counter()
    vis = embree_visibility(v, triangles, p, nrm, resolution, 1e-3 * diag)
    dt = time.perf_counter() - t0
    rays = int((nrm @ texel_directions(resolution).reshape(-1, 3).T > 0).sum())
    return {"backend": "embree", "points": n_points, "seconds": dt, "rays": rays,
            "rays_per_s": rays / dt, "cubes_per_s": n_points / dt,
            "visible_fraction": float(vis.mean())}


def box_filtered_visibility(scene, o3d, points: np.ndarray, texels: np.ndarray, resolution: int,
                            spacing: float) -> np.ndarray:
    """(P, D) float32: the fraction of cube texels ``texels`` (flat indices at ``resolution``)
    that points of a horizontal grid with cell size ``spacing`` see past ``scene``.

    Four rays per point and texel (the ground plane of the renderer and the viewer's
    ground): the texel's four sub-texel directions (:func:`bake.cubemap.subtexel_directions`),
    sub-direction m from quarter 3 - m of the point's x-z cell, so the value is a box filter
    over the cell and the texel's solid angle and a shadow edge is a ramp, not a staircase.
    ``scene, o3d`` as returned by :func:`_scene`.
    """
    pts = np.asarray(points, np.float64)
    sub = subtexel_directions(resolution)[np.asarray(texels)]
    shift = 0.25 * float(spacing) * np.array([[1.0, 1.0], [-1.0, 1.0], [1.0, -1.0], [-1.0, -1.0]])
    seen = np.zeros((len(pts), len(sub)), np.float32)
    for m in range(4):
        rays = np.empty((len(pts) * len(sub), 6), np.float32)
        rays[:, :3] = np.repeat(pts + [shift[3 - m, 0], 0.0, shift[3 - m, 1]], len(sub), axis=0)
        rays[:, 3:] = np.tile(sub[:, m], (len(pts), 1))
        seen += ~scene.test_occlusions(o3d.core.Tensor(rays)).numpy().reshape(len(pts), len(sub))
    return seen / 4.0
