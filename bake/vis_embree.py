"""Ray casting with Embree (Open3D ``RaycastingScene``): :class:`EmbreeScene`, the one Embree path.

:func:`embree_visibility` has the signature of :func:`bake.vis_gl.gl_visibility` (the two
backends are checked against each other in ``tests/test_visibility_agree.py``); single
scattering's vertex visibility and thickness (``bake.single``), the render's ground plane
and the viewer's ground shadow cast their rays through an :class:`EmbreeScene` too.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from .cubemap import hemisphere_mask, subtexel_directions, texel_directions, texel_neighbours
from translume.errors import BackendError

#: Rays per ``test_occlusions`` call; bounds the temporary (rays x 6 float32) buffer.
RAY_BATCH = 1 << 21


class EmbreeScene:
    """A triangle mesh in Embree (Open3D's ``RaycastingScene``): the one way the bake, the
    render's ground plane and the viewer cast rays.

    ``purpose`` names the feature in the one-line BackendError when open3d cannot be
    imported. Rays are ``(M, 6)`` float32 rows ``(origin, direction)``.
    """

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray, purpose: str = "Embree backend"):
        try:
            import open3d as o3d
        except Exception as exc:  # pragma: no cover - depends on system libraries
            raise BackendError(f"{purpose} needs open3d ({exc}); install libusb-1.0-0") from exc
        self._o3d = o3d
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)),
                                  o3d.core.Tensor(np.ascontiguousarray(triangles, dtype=np.uint32)))

    def occluded(self, rays: np.ndarray) -> np.ndarray:
        """(M,) bool: whether each ray hits the mesh at all."""
        return self._scene.test_occlusions(self._o3d.core.Tensor(rays)).numpy()

    def first_hits(self, rays: np.ndarray) -> dict[str, np.ndarray]:
        """The first hit of each ray as numpy arrays: ``t_hit`` (M,) float32 (inf where none),
        ``primitive_ids`` (M,) uint32 (``2**32 - 1`` where none), ``primitive_uvs`` (M, 2),
        ``primitive_normals`` (M, 3), ``geometry_ids`` (M,)."""
        return {k: v.numpy() for k, v in self._scene.cast_rays(self._o3d.core.Tensor(rays)).items()}

    def hit_distance(self, rays: np.ndarray) -> np.ndarray:
        """(M,) float32 distance to the first hit along each ray (inf where none)."""
        return self._scene.cast_rays(self._o3d.core.Tensor(rays))["t_hit"].numpy()

    def hemisphere_visibility(self, starts: np.ndarray, normals: np.ndarray, resolution: int, *,
                              packed: bool = False,
                              progress: Callable[[int], None] | None = None) -> tuple[np.ndarray, int]:
        """Visibility of every cube texel centre direction in the upper hemisphere of each point.

        starts : (N, 3) ray origins; normals : (N, 3) unit normals (the horizon test is
        :func:`bake.cubemap.hemisphere_mask`: texels with ``n . d <= 0`` are False, not
        traced); resolution : R. Rays are built and their results scattered by numba
        kernels, in batches of about :data:`RAY_BATCH` rays; ``progress(k)`` is called
        after every batch of k points.

        Returns (visible, rays traced): visible is (N, 6 R^2) bool, or with ``packed``
        (N, ceil(6 R^2 / 8)) uint8 = ``np.packbits`` of it along the texels.
        """
        from .single_kernels import build_hemisphere_rays, scatter_occlusions

        starts = np.ascontiguousarray(starts, dtype=np.float64)
        normals = np.asarray(normals, dtype=np.float64)
        r = int(resolution)
        t = 6 * r * r
        n = len(starts)
        out = np.zeros((n, (t + 7) // 8 if packed else t), dtype=np.uint8 if packed else bool)
        dirs = np.ascontiguousarray(texel_directions(r).reshape(t, 3))
        per = max(1, RAY_BATCH // (t // 2))  # the traced upper hemispheres stay near RAY_BATCH rays
        total = 0
        for lo in range(0, n, per):
            hi = min(n, lo + per)
            mask = np.ascontiguousarray(hemisphere_mask(normals[lo:hi], r).reshape(hi - lo, t))
            offsets = np.zeros(hi - lo + 1, dtype=np.int64)
            np.cumsum(mask.sum(axis=1), out=offsets[1:])
            rays = build_hemisphere_rays(starts[lo:hi], dirs, mask, offsets)
            occluded = self.occluded(rays)
            if packed:
                block = np.empty((hi - lo, out.shape[1]), dtype=np.uint8)
                scatter_occlusions(mask, offsets, occluded, block)
            else:
                block = np.zeros(mask.shape, dtype=bool)
                block[mask] = ~occluded  # rays are in row-major order of the mask's True entries
            out[lo:hi] = block
            total += len(rays)
            if progress is not None:
                progress(hi - lo)
        return out, total

    def refine_edges(self, starts: np.ndarray, normals: np.ndarray, packed: np.ndarray, resolution: int):
        """The 2 x 2 sub-rays of the texels at the edges of the centre visibility ``packed``
        (:meth:`hemisphere_visibility`'s packed result for the same points and resolution R).

        A texel is refined where it and one of its eight neighbours (across face edges too,
        :func:`bake.cubemap.texel_neighbours`), both above the horizon, disagree; its four
        sub-rays go to the centres of the 2R cube's texels inside it
        (:func:`bake.cubemap.subtexel_directions`).  A sub-direction below the horizon is not
        traced and counts as open: the coverage is of the occluders alone, the horizon
        stays the kernels' ``cos_i`` at the texel centre.

        Returns (offsets (N + 1,) int64, texels (nnz,) uint16, bits (nnz,) uint8: bit q set
        where sub-ray q is open, rays traced).
        """
        from .single_kernels import build_subtexel_rays, edge_texels, subtexel_bits

        starts = np.ascontiguousarray(starts, dtype=np.float64)
        normals = np.ascontiguousarray(normals, dtype=np.float64)
        r = int(resolution)
        t = 6 * r * r
        n = len(starts)
        nbr = np.ascontiguousarray(texel_neighbours(r))
        sub = np.ascontiguousarray(subtexel_directions(r))
        offsets = np.zeros(n + 1, dtype=np.int64)
        texels, bits = [], []
        per = max(1, RAY_BATCH // (t // 2))
        total = 0
        for lo in range(0, n, per):
            hi = min(n, lo + per)
            mask = np.ascontiguousarray(hemisphere_mask(normals[lo:hi], r).reshape(hi - lo, t))
            pk = np.ascontiguousarray(packed[lo:hi])
            off = np.zeros(hi - lo + 1, dtype=np.int64)
            edge_texels(pk, mask, nbr, off)
            np.cumsum(off, out=off)
            tex = edge_texels(pk, mask, nbr, off)
            traced = np.zeros((len(tex), 4), dtype=np.bool_)
            rays = build_subtexel_rays(starts[lo:hi], normals[lo:hi], sub, tex, off, traced)
            occluded = self.occluded(rays) if len(rays) else np.zeros(0, dtype=bool)
            bits.append(subtexel_bits(traced, occluded))
            texels.append(tex.astype(np.uint16))
            offsets[lo + 1:hi + 1] = off[1:] + offsets[lo]
            total += len(rays)
        cat = (lambda xs, dt: np.concatenate(xs) if xs else np.zeros(0, dt))
        return offsets, cat(texels, np.uint16), cat(bits, np.uint8), total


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
    if n == 0:
        return np.zeros((n, 6, r, r), dtype=bool)
    scene = EmbreeScene(vertices, triangles)
    vis, _ = scene.hemisphere_visibility(origins + offset * normals, normals, r, progress=progress)
    return vis.reshape(n, 6, r, r)


def embree_available() -> tuple[bool, str]:
    """Whether the Embree backend can be used here, and why not."""
    try:
        import open3d as o3d  # noqa: F401
        o3d.t.geometry.RaycastingScene()
    except Exception as exc:  # pragma: no cover - depends on system libraries
        return False, f"open3d RaycastingScene unavailable: {exc}"
    return True, "ok"


def box_filtered_visibility(scene: EmbreeScene, points: np.ndarray, texels: np.ndarray, resolution: int,
                            spacing: float) -> np.ndarray:
    """(P, D) float32: the fraction of cube texels ``texels`` (flat indices at ``resolution``)
    that points of a horizontal grid with cell size ``spacing`` see past ``scene``.

    Four rays per point and texel (the ground plane that ``render`` and ``view`` draw,
    :class:`translume.app.render.ground.GroundPlane`): the texel's four sub-texel directions (:func:`bake.cubemap.subtexel_directions`),
    sub-direction m from quarter 3 - m of the point's x-z cell, so the value is a box filter
    over the cell and the texel's solid angle and a shadow edge is a ramp, not a staircase.
    """
    pts = np.asarray(points, np.float64)
    sub = subtexel_directions(resolution)[np.asarray(texels)]
    shift = 0.25 * float(spacing) * np.array([[1.0, 1.0], [-1.0, 1.0], [1.0, -1.0], [-1.0, -1.0]])
    seen = np.zeros((len(pts), len(sub)), np.float32)
    for m in range(4):
        rays = np.empty((len(pts) * len(sub), 6), np.float32)
        rays[:, :3] = np.repeat(pts + [shift[3 - m, 0], 0.0, shift[3 - m, 1]], len(sub), axis=0)
        rays[:, 3:] = np.tile(sub[:, m], (len(pts), 1))
        seen += ~scene.occluded(rays).reshape(len(pts), len(sub))
    return seen / 4.0


__all__ = ["EmbreeScene", "RAY_BATCH", "box_filtered_visibility", "embree_available", "embree_visibility"]
