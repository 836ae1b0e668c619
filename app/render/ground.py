"""The ground: the glazed plane under the object, for ``render`` and the viewer.

The ground plane (the paper's "glazed plane") is a horizontal square just under
the object (``y = min y`` of the mesh), :data:`PLANE_SIZE` bounding-sphere radii
wide, centred under the bounding-sphere centre.  Its radiance image is computed on
the CPU and drawn by :class:`translume.app.render.gl.HeadlessRenderer` (``PlaneSpec``):

* **diffuse base with the object's soft shadow**: on a ``PLANE_SHADOW_GRID``-square
  grid of cells, the visible fraction of every upper-hemisphere texel of a 6x16x16
  cube is ray cast against the object with Embree (once per mesh; four rays per cell
  and texel, a box filter over both, so the shadow edge is a smooth ramp), and
  ``E(p) = sum_j V(p, w_j) max(0, w_j . y) dw_j L16(w_j)`` with ``L16`` the 16x16
  area average of the (rotated) lighting cube, so the shadow follows the
  environment, sun included (its direction quantised to a 16x16 texel, ~5 degrees).
  Radiance ``PLANE_ALBEDO / pi * E``, bilinearly upsampled to the plane image.
* **faint reflection** (a clear glaze over the base): per plane texel the
  mirrored view ray is cast against the object; a hit takes the object's
  radiance interpolated at the hit (barycentric, from the per-vertex radiance), a
  miss the environment along the ray; weighted by Schlick's Fresnel with
  ``F0 = PLANE_F0`` (glaze of index 1.5), the base by ``1 - F``.

For a viewer that draws the ground as a mesh with per-vertex colours,
:func:`ground_mesh` (or :meth:`GroundPlane.mesh` and
:meth:`GroundPlane.vertex_radiance`) gives the same square and the same diffuse
base: vertices at the shadow grid's cell centres, where ``E`` is computed, plus a
border ring on the square's edges repeating the nearest cell; the triangles
interpolate linearly between them (``render``'s image upsamples the same grid
bilinearly, corner-aligned, so the two differ by a fraction of a cell in where the
values sit).  The view-dependent glaze is left out.

Not modelled (documented limits): the plane does not light or shadow the object
(the bake knows only the object), and the shadow/reflection rays see the object
only.  ``shadows=False`` drops the plane's visibility (V = 1).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit, prange

import translume.bake  # noqa: F401  (numba's cache folder, bake.kernel_cache_dir)
from translume.app.lighting import sample_cube
from translume.app.render.camera import Camera, bounding_sphere
from translume.app.render.gl import PlaneSpec
from translume.bake.cubemap import texel_directions, texel_solid_angles

PLANE_SIZE = 6.0           # side of the plane in bounding-sphere radii
PLANE_SHADOW_GRID = 64     # shadow (visibility) grid per side
PLANE_IMAGE = 128          # plane radiance image per side
PLANE_ALBEDO = 0.6         # diffuse reflectance of the base
PLANE_F0 = 0.04            # glaze Fresnel reflectance at normal incidence (eta 1.5)
PLANE_VIS_RES = 16         # cube resolution of the plane visibility


@dataclass
class GroundPlane:
    """Geometry and per-mesh visibility of the glazed plane (see module docstring)."""

    height: float
    size: float
    center: tuple[float, float]
    visibility: np.ndarray | None   # (G*G, 6*16*16) float32 visible fraction, or None (unshadowed)
    scene: object = None            # bake.vis_embree.EmbreeScene of the object (shadow and glaze rays)

    @classmethod
    def for_mesh(cls, vertices: np.ndarray, triangles: np.ndarray, shadows: bool = True) -> "GroundPlane":
        v = np.asarray(vertices, np.float64)
        centre, radius = bounding_sphere(v)
        height = float(v[:, 1].min()) - 1e-4 * radius
        size = PLANE_SIZE * radius
        plane = cls(height, size, (float(centre[0]), float(centre[2])), None)
        from translume.bake.vis_embree import EmbreeScene

        plane.scene = EmbreeScene(v, triangles, "the ground plane")
        if shadows:
            plane.visibility = plane._soft_visibility(radius)
        return plane

    def _soft_visibility(self, radius: float) -> np.ndarray:
        """(G*G, 6*16*16) float32 fraction of each upper-hemisphere texel seen past the object
        (a box filter over the cell and the texel: bake.vis_embree.box_filtered_visibility)."""
        from translume.bake.vis_embree import box_filtered_visibility

        g = PLANE_SHADOW_GRID
        centre_dirs = texel_directions(PLANE_VIS_RES).reshape(-1, 3)
        up = np.flatnonzero(centre_dirs[:, 1] > 0)
        pts = self.grid(g).reshape(-1, 3) + [0.0, 1e-3 * radius, 0.0]
        vis = np.zeros((len(pts), len(centre_dirs)), np.float32)
        vis[:, up] = box_filtered_visibility(self.scene, pts, up, PLANE_VIS_RES, self.size / g)
        return vis

    def grid(self, n: int) -> np.ndarray:
        """(n, n, 3) texel centres: columns along +x, rows along +z (PlaneSpec layout)."""
        c = (np.arange(n) + 0.5) / n * self.size - 0.5 * self.size
        z, x = np.meshgrid(self.center[1] + c, self.center[0] + c, indexing="ij")
        return np.stack([x, np.full_like(x, self.height), z], axis=-1)

    def irradiance(self, cube: np.ndarray) -> np.ndarray:
        """(G, G, 3) irradiance of the base under the lighting cube (6, 32, 32, 3)."""
        r = PLANE_VIS_RES
        c = np.asarray(cube, np.float64)
        f = c.shape[1] // r
        dw_in = texel_solid_angles(c.shape[1])
        power = (c * dw_in[..., None]).reshape(6, r, f, r, f, 3).sum(axis=(2, 4))
        d = texel_directions(r).reshape(-1, 3)
        w = (power.reshape(-1, 3) * np.maximum(d[:, 1], 0.0)[:, None])  # L dw cos
        g = PLANE_SHADOW_GRID
        if self.visibility is None:
            return np.broadcast_to(w.sum(0), (g, g, 3)).copy()
        out = np.empty((g * g, 3), np.float64)
        _apply_visibility(self.visibility, np.ascontiguousarray(w.T, np.float32), out)
        return out.reshape(g, g, 3)

    def _mesh_axis(self, centre: float) -> np.ndarray:
        """(G + 2,) vertex coordinates along one side: the square's edge, the G cell centres, the edge."""
        g = PLANE_SHADOW_GRID
        c = np.concatenate([[0.0], (np.arange(g) + 0.5) / g, [1.0]])
        return centre + (c - 0.5) * self.size

    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """The square as a vertex grid: (positions (N, 3) float32, triangles (T, 3) int32).

        N = (G + 2)^2 with G = PLANE_SHADOW_GRID: the G x G cell centres of
        :meth:`grid` (where :attr:`visibility` is) and a ring on the square's edges;
        rows along +z, columns along +x (row-major, row 0 at the smallest z), at
        y = height.  T = 2 (G + 1)^2 triangles, counter-clockwise seen from +Y.
        """
        n = PLANE_SHADOW_GRID + 2
        z, x = np.meshgrid(self._mesh_axis(self.center[1]), self._mesh_axis(self.center[0]), indexing="ij")
        pos = np.stack([x, np.full_like(x, self.height), z], axis=-1).reshape(-1, 3)
        r, c = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
        a = (r * n + c).reshape(-1)
        tri = np.concatenate([np.stack([a, a + n, a + 1], -1), np.stack([a + 1, a + n, a + n + 1], -1)])
        return pos.astype(np.float32), tri.astype(np.int32)

    def vertex_radiance(self, cube: np.ndarray) -> np.ndarray:
        """Diffuse base radiance (N, 3) float32 at the vertices of :meth:`mesh` under the
        (rotated) lighting cube (6, 32, 32, 3): ``PLANE_ALBEDO / pi * E`` of the cell
        centres, the border ring repeating its nearest cell (the clamp of ``PlaneSpec``)."""
        base = PLANE_ALBEDO / np.pi * self.irradiance(cube)
        g = PLANE_SHADOW_GRID
        idx = np.clip(np.arange(g + 2) - 1, 0, g - 1)
        return np.ascontiguousarray(base[idx][:, idx].reshape(-1, 3), np.float32)

    def radiance(self, cube: np.ndarray, camera: Camera, vertices: np.ndarray, triangles: np.ndarray,
                 vertex_radiance: np.ndarray, env_cube: np.ndarray) -> PlaneSpec:
        """The plane's radiance image for this lighting, view and object radiance."""
        from scipy.ndimage import zoom

        base = PLANE_ALBEDO / np.pi * self.irradiance(cube)
        n = PLANE_IMAGE
        base = zoom(base, (n / base.shape[0], n / base.shape[1], 1), order=1, mode="nearest")
        pts = self.grid(n).reshape(-1, 3)
        v = pts - np.asarray(camera.eye)
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        r = v * [1.0, -1.0, 1.0]
        cos = np.clip(r[:, 1], 0.0, 1.0)
        fres = PLANE_F0 + (1.0 - PLANE_F0) * (1.0 - cos) ** 5
        rays = np.concatenate([pts + r * 1e-4 * self.size, r], axis=1).astype(np.float32)
        hit = self.scene.first_hits(rays)
        prim = hit["primitive_ids"].astype(np.int64)
        uv = hit["primitive_uvs"].astype(np.float64)
        refl = sample_cube(env_cube, r).astype(np.float64)
        ok = prim != np.iinfo(np.uint32).max
        ok &= prim < len(triangles)
        if np.any(ok):
            tri = np.asarray(triangles)[prim[ok]]
            rad = np.asarray(vertex_radiance, np.float64)
            u, w = uv[ok, 0:1], uv[ok, 1:2]
            refl[ok] = (1.0 - u - w) * rad[tri[:, 0]] + u * rad[tri[:, 1]] + w * rad[tri[:, 2]]
        img = (1.0 - fres[:, None]) * base.reshape(-1, 3) + fres[:, None] * refl
        return PlaneSpec(img.reshape(n, n, 3).astype(np.float32), self.height, self.size, self.center)


@dataclass(frozen=True, eq=False)
class GroundMesh:
    """The ground as a mesh with per-vertex radiance (:func:`ground_mesh`).

    positions (N, 3) float32 and triangles (T, 3) int32: :meth:`GroundPlane.mesh`;
    radiance (N, 3) float32 linear: :meth:`GroundPlane.vertex_radiance` of the cube;
    plane: the :class:`GroundPlane` (its visibility is traced once per mesh: call
    ``plane.vertex_radiance(cube)`` again for a new lighting).
    """

    positions: np.ndarray
    triangles: np.ndarray
    radiance: np.ndarray
    plane: GroundPlane


def ground_mesh(vertices: np.ndarray, triangles: np.ndarray, cube: np.ndarray, *, shadows: bool = True,
                plane: GroundPlane | None = None) -> GroundMesh:
    """The ground of ``render`` under an object (mesh units) for a lighting cube.

    vertices (V, 3), triangles (F, 3): the object; cube (6, 32, 32, 3): the rotated
    lighting cube (texel-average radiance, ``app.lighting.lighting_cube``);
    shadows: trace the object's shadow (False: V = 1).  ``plane``: a GroundPlane of
    this object from an earlier call (skips the ray casting).
    """
    if plane is None:
        plane = GroundPlane.for_mesh(vertices, triangles, shadows)
    pos, tri = plane.mesh()
    return GroundMesh(pos, tri, plane.vertex_radiance(cube), plane)


__all__ = ["GroundMesh", "GroundPlane", "PLANE_ALBEDO", "PLANE_F0", "PLANE_IMAGE", "PLANE_SHADOW_GRID",
           "PLANE_SIZE", "PLANE_VIS_RES", "ground_mesh"]


@njit(cache=True, parallel=True, fastmath=True)
def _apply_visibility(vis, wt, out):
    """out[i, c] = sum_j vis[i, j] wt[c, j]: vis (N, D) float32, wt (3, D) float32, out (N, 3) float64.

    The ground's irradiance per lighting change.  As ``vis @ w`` it was an OpenBLAS sgemm,
    whose threads keep spinning after the call and took a core from the next frame's
    numba kernels for about 0.1 s (docs/design.md section 5); here it is a numba kernel
    like the rest of a frame.
    """
    n, d = vis.shape
    for i in prange(n):
        s0 = np.float32(0.0)
        s1 = np.float32(0.0)
        s2 = np.float32(0.0)
        for j in range(d):
            x = vis[i, j]
            s0 += x * wt[0, j]
            s1 += x * wt[1, j]
            s2 += x * wt[2, j]
        out[i, 0] = s0
        out[i, 1] = s1
        out[i, 2] = s2
