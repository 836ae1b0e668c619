"""The viewer's ground plane: a square grid under the object, lit by the rotated environment.

* :func:`ground_grid` - a horizontal n x n vertex grid just under the object;
* :class:`GroundShading` - its radiance: ``albedo / pi`` times the irradiance from the
  upper hemisphere of the rotated lighting cube, with the object's shadow (visibility
  ray cast once, box filtered).

This is a second ground plane beside ``GroundPlane``, the one ``translume render`` draws,
and the two disagree (here 5 bounding radii wide, albedo 0.5, an 8x8-per-face lighting
cube; there 6 radii, albedo 0.6, 16x16).  It is kept in its own module, used only by
``workers.load_for_view`` (build) and ``workers.RelightJob`` (radiance per frame), so
it can be swapped for the single ground plane of the render package.
"""

from __future__ import annotations

import numpy as np

from translume.bake import cubemap

#: Ground: grid vertices per side, side length / bounding radius, albedo, cube resolution of its lighting.
GROUND_N, GROUND_SIZE, GROUND_ALBEDO, GROUND_RES = 48, 5.0, 0.5, 8


def ground_grid(vertices: np.ndarray, n: int = GROUND_N, size_factor: float = GROUND_SIZE):
    """A horizontal n x n vertex grid just under the object: (positions (n^2, 3) float32,
    triangles int32 facing +Y, height, side length)."""
    v = np.asarray(vertices, dtype=np.float64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    centre = 0.5 * (lo + hi)
    radius = float(np.linalg.norm(hi - lo)) / 2.0 or 1.0
    side = size_factor * radius
    h = lo[1] - 1e-3 * radius
    xs = centre[0] + side * (np.arange(n) / (n - 1) - 0.5)
    zs = centre[2] + side * (np.arange(n) / (n - 1) - 0.5)
    zz, xx = np.meshgrid(zs, xs, indexing="ij")
    pos = np.stack([xx, np.full_like(xx, h), zz], axis=-1).reshape(-1, 3)
    # rows run along +z, columns along +x; (a, a+n, a+1) is counter-clockwise seen from +Y.
    r, c = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    a = r * n + c
    tri = np.concatenate([np.stack([a, a + n, a + 1], -1).reshape(-1, 3),
                          np.stack([a + 1, a + n, a + n + 1], -1).reshape(-1, 3)])
    return pos.astype(np.float32), tri.astype(np.int32), float(h), float(side)


class GroundShading:
    """Diffuse ground radiance under a lighting cube, with the object's shadow.

    ``visibility`` (P, D) float: the fraction of upper-hemisphere texel d (of a
    GROUND_RES cube) that ground vertex p sees past the object, ray cast with four
    rays per vertex and texel (the texel's 2x2 sub-directions, each from another
    quarter of the vertex's grid cell when ``spacing`` is given): a box filter, so the
    shadow edge is a ramp rather than a staircase of grid cells.  radiance_p =
    albedo / pi * sum_d V_pd cos_d P_d, P_d the power (radiance x solid angle) of
    the lighting cube gathered into the coarse texel d.  ``shadows=False`` sets V = 1
    (no shadow of the object), like the headless plane of ``translume render --no-shadows``.
    """

    def __init__(self, positions: np.ndarray, vertices: np.ndarray, triangles: np.ndarray,
                 albedo: float = GROUND_ALBEDO, res: int = GROUND_RES, visibility: np.ndarray | None = None,
                 shadows: bool = True, spacing: float = 0.0):
        dirs = cubemap.texel_directions(res).reshape(-1, 3)
        self.res = res
        self.upper = np.flatnonzero(dirs[:, 1] > 0)
        self.dirs = dirs[self.upper]
        self.cos = self.dirs[:, 1]
        self.albedo = float(albedo)
        if visibility is None and not shadows:
            visibility = np.ones((len(positions), len(self.dirs)), dtype=bool)
        elif visibility is None:
            from translume.bake.vis_embree import _scene, box_filtered_visibility

            scene, o3d = _scene(vertices, triangles, "the viewer's ground shadow")
            visibility = box_filtered_visibility(scene, o3d, positions, self.upper, res, spacing)
        self.visibility = np.asarray(visibility, dtype=np.float32)

    def coarse_power(self, cube: np.ndarray) -> np.ndarray:
        """(6, R, R, 3) radiance cube -> (D, 3) power of the upper coarse texels."""
        cube = np.asarray(cube, dtype=np.float64)
        r = cube.shape[1]
        if r % self.res:
            raise ValueError(f"cube resolution {r} is not a multiple of {self.res}")
        a = r // self.res
        p = cube * cubemap.texel_solid_angles(r)[..., None]
        p = p.reshape(6, self.res, a, self.res, a, 3).sum(axis=(2, 4)).reshape(-1, 3)
        return p[self.upper]

    def radiance(self, cube: np.ndarray) -> np.ndarray:
        """Ground radiance (P, 3) float32 under the (already rotated) lighting cube."""
        p = self.coarse_power(cube) * self.cos[:, None]
        return (self.albedo / np.pi * (self.visibility @ p.astype(np.float32))).astype(np.float32)


__all__ = ["GROUND_ALBEDO", "GROUND_N", "GROUND_RES", "GROUND_SIZE", "GroundShading", "ground_grid"]
