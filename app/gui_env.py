"""Geometry and colours for the viewer that do not need a window (numpy only, testable headless).

* :func:`sky_sphere` - the environment as a lat-long sphere mesh with per-vertex
  radiance, drawn as the background.  Open3D cannot rotate its own skybox, so the
  window rotates this mesh with the same matrix as the lighting
  (``app.lighting.rotation_y``: light from ``d`` comes from ``R @ d``; the vertex
  of direction ``d`` is moved to ``R @ d``).
* :func:`ground_grid` / :class:`GroundShading` - a square under the object whose
  radiance is ``albedo / pi`` times the irradiance from the upper hemisphere of the
  rotated lighting cube, with the object's shadow (visibility ray-cast once).
* :func:`marble_factor` - the procedural marble pattern of ``shaders/display.glsl``
  evaluated per vertex (the same hash, noise, turbulence and stripes), so the GUI
  and the headless renderer show the same stone.
* :func:`display_colours` - linear radiance -> float32 colours in [0, 1] that
  Open3D shows unchanged (post-processing off): ``app.imageio.tonemap / 255``.

Directions follow DESIGN.md section 4: +Y up, lat-long
``d = (sin phi sin theta, cos theta, -cos phi sin theta)``, ``u = phi / 2 pi``,
``v = theta / pi``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from translume.bake import cubemap

#: Lat-long rows / columns of the background sphere (vertex grid (rows+1) x (cols+1)).
SKY_ROWS, SKY_COLS = 96, 192


def latlong_directions(rows: int, cols: int) -> np.ndarray:
    """Unit directions (rows+1, cols+1, 3) of the grid theta = pi i/rows, phi = 2 pi j/cols."""
    theta = np.pi * np.arange(rows + 1) / rows
    phi = 2.0 * np.pi * np.arange(cols + 1) / cols
    st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
    sp, cp = np.sin(phi)[None, :], np.cos(phi)[None, :]
    return np.stack(np.broadcast_arrays(sp * st, ct, -cp * st), axis=-1)


def direction_to_latlong(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(theta, phi) in [0, pi] x [0, 2 pi) of unit directions (..., 3) (inverse of the mapping)."""
    d = np.asarray(d, dtype=np.float64)
    theta = np.arccos(np.clip(d[..., 1], -1.0, 1.0))
    phi = np.mod(np.arctan2(d[..., 0], -d[..., 2]), 2.0 * np.pi)
    return theta, phi


def bin_latlong(directions: np.ndarray, solid_angles: np.ndarray, radiance: np.ndarray,
                rows: int, cols: int) -> tuple[np.ndarray, np.ndarray]:
    """Average radiance of samples over the vertex-centred cells of a lat-long grid.

    Cell (i, j) collects the samples whose theta rounds to row i and phi to column j
    (the two pole rows are single cells).  Returns (radiance (rows+1, cols+1, 3),
    weight (rows+1, cols+1) = solid angle collected); column ``cols`` repeats column 0.
    Empty cells have weight 0 and radiance 0.
    """
    theta, phi = direction_to_latlong(directions)
    i = np.clip(np.rint(theta * rows / np.pi).astype(np.int64), 0, rows)
    j = np.rint(phi * cols / (2.0 * np.pi)).astype(np.int64) % cols
    j = np.where((i == 0) | (i == rows), 0, j)
    cell = i * cols + j
    n = (rows + 1) * cols
    dw = np.asarray(solid_angles, dtype=np.float64).reshape(-1)
    rad = np.asarray(radiance, dtype=np.float64).reshape(-1, 3)
    w = np.bincount(cell, weights=dw, minlength=n)
    s = np.stack([np.bincount(cell, weights=dw * rad[:, c], minlength=n) for c in range(3)], axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        avg = np.where(w[:, None] > 0, s / w[:, None], 0.0)
    avg = avg.reshape(rows + 1, cols, 3)
    w = w.reshape(rows + 1, cols)
    for pole in (0, rows):  # one cell per pole, shared by its whole row
        avg[pole] = avg[pole, 0]
        w[pole] = w[pole, 0]
    return np.concatenate([avg, avg[:, :1]], axis=1), np.concatenate([w, w[:, :1]], axis=1)


def grid_triangles(rows: int, cols: int, inward: bool = True) -> np.ndarray:
    """Triangles (2 rows cols, 3) int32 of a (rows+1) x (cols+1) vertex grid, row-major.

    With the lat-long directions, ``inward=True`` orders them counter-clockwise seen
    from the centre (their normals point inwards), so the sphere is seen from inside.
    """
    r, c = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    a = r * (cols + 1) + c                       # (row r, column c)
    right, down, diag = a + 1, a + cols + 1, a + cols + 2
    # (a, right, diag) turns from +phi to +theta: counter-clockwise seen from outside.
    tri = np.concatenate([np.stack([a, right, diag], axis=-1).reshape(-1, 3),
                          np.stack([a, diag, down], axis=-1).reshape(-1, 3)])
    if inward:
        tri = tri[:, ::-1]
    return np.ascontiguousarray(tri, dtype=np.int32)


@dataclass(frozen=True, eq=False)
class SkySphere:
    """Unit-sphere mesh of an environment: directions (N, 3) float32 (= positions),
    triangles (M, 3) int32 facing inwards, radiance (N, 3) float32 (linear)."""

    directions: np.ndarray
    triangles: np.ndarray
    radiance: np.ndarray
    name: str = ""


def sky_sphere(env, rows: int = SKY_ROWS, cols: int = SKY_COLS) -> SkySphere:
    """The environment ``env`` (assets.envmaps.Environment) binned onto a lat-long sphere.

    Every source pixel is binned with its solid angle (a bright sun is kept, not
    point-sampled away); cells that received nothing (near the poles, or a source
    coarser than the grid) take the radiance of the source pixel in their direction.
    """
    from translume.app.lighting import sample_cube, source_samples

    dirs = latlong_directions(rows, cols)
    # Split source pixels so each is finer than a grid cell (res 2 cols / 8 ~ cell size).
    res = max(32, int(2 ** np.ceil(np.log2(cols / 3.0))))
    d, dw, rad = source_samples(env, res)
    avg, w = bin_latlong(d, dw, rad, rows, cols)
    empty = w <= 0
    if np.any(empty):
        if env.kind == "cube":
            avg[empty] = sample_cube(env.data, dirs[empty])
        else:
            h, wd = env.data.shape[:2]
            theta, phi = direction_to_latlong(dirs[empty])
            ii = np.clip((theta / np.pi * h).astype(np.int64), 0, h - 1)
            jj = np.clip((phi / (2 * np.pi) * wd).astype(np.int64), 0, wd - 1)
            avg[empty] = env.data[ii, jj]
    return SkySphere(dirs.reshape(-1, 3).astype(np.float32), grid_triangles(rows, cols, inward=True),
                     avg.reshape(-1, 3).astype(np.float32), env.name)


def display_colours(radiance: np.ndarray, exposure_ev: float = 0.0) -> np.ndarray:
    """(N, 3) linear radiance -> (N, 3) float32 in [0, 1]: exactly ``tonemap(radiance, ev) / 255``."""
    from translume.app.imageio import tonemap

    r = np.asarray(radiance).reshape(1, -1, 3)
    return (tonemap(r, exposure_ev)[0].astype(np.float32) / np.float32(255.0))


def transform(rotation: np.ndarray, translation=(0.0, 0.0, 0.0), scale: float = 1.0) -> np.ndarray:
    """4x4 float64 matrix x -> translation + scale * rotation @ x."""
    m = np.eye(4)
    m[:3, :3] = float(scale) * np.asarray(rotation, dtype=np.float64)
    m[:3, 3] = np.asarray(translation, dtype=np.float64).reshape(3)
    return m


# ----------------------------------------------------------------------------- marble

#: Constants of shaders/display.glsl (also in app.render_gl).
_MARBLE_OCTAVES = 5
_OCTAVE_OFFSET = np.array([17.13, 3.71, 29.97])


def _pcg3d(v: np.ndarray) -> np.ndarray:
    """The pcg3d hash on uint32 (..., 3) (wrap-around arithmetic, as in GLSL)."""
    v = v.astype(np.uint32) * np.uint32(1664525) + np.uint32(1013904223)
    x, y, z = v[..., 0].copy(), v[..., 1].copy(), v[..., 2].copy()
    x += y * z
    y += z * x
    z += x * y
    x ^= x >> np.uint32(16)
    y ^= y >> np.uint32(16)
    z ^= z >> np.uint32(16)
    x += y * z
    y += z * x
    z += x * y
    return np.stack([x, y, z], axis=-1)


def _gradient(c: np.ndarray) -> np.ndarray:
    h = _pcg3d((c.astype(np.int64) & 0xFFFFFFFF).astype(np.uint32))
    g = (h & np.uint32(0xFFFF)).astype(np.float64) / 32767.5 - 1.0 + 1e-4
    return g / np.linalg.norm(g, axis=-1, keepdims=True)


def _noise(p: np.ndarray) -> np.ndarray:
    fl = np.floor(p)
    i = fl.astype(np.int64)
    f = p - fl
    w = f * f * f * (f * (f * 6.0 - 15.0) + 10.0)
    n = {}
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                o = np.array([dx, dy, dz])
                n[dx, dy, dz] = np.sum(_gradient(i + o) * (f - o), axis=-1)

    def mix(a, b, t):
        return a + (b - a) * t

    wx, wy, wz = w[..., 0], w[..., 1], w[..., 2]
    x00, x10 = mix(n[0, 0, 0], n[1, 0, 0], wx), mix(n[0, 1, 0], n[1, 1, 0], wx)
    x01, x11 = mix(n[0, 0, 1], n[1, 0, 1], wx), mix(n[0, 1, 1], n[1, 1, 1], wx)
    return 1.6 * mix(mix(x00, x10, wy), mix(x01, x11, wy), wz)


def marble_factor(points: np.ndarray, centre, scale: float, stripes: float | None = None,
                  turbulence: float | None = None, vein=None) -> np.ndarray:
    """Marble colour factor (N, 3) float32 at object-space points (N, 3) (mesh units).

    ``p = (points - centre) * scale``; defaults are app.render_gl's constants
    (scale should be MARBLE_CELLS_PER_RADIUS / bounding radius).  1 on the light
    stone, ``vein`` in the darkest veins.
    """
    from translume.app import render_gl as rg

    stripes = rg.MARBLE_STRIPES if stripes is None else stripes
    turbulence = rg.MARBLE_TURBULENCE if turbulence is None else turbulence
    vein = np.asarray(rg.MARBLE_VEIN_COLOUR if vein is None else vein, dtype=np.float64)
    p = (np.asarray(points, dtype=np.float64) - np.asarray(centre, dtype=np.float64)) * float(scale)
    turb = np.zeros(len(p))
    q = p.copy()
    amp = 1.0
    for _ in range(_MARBLE_OCTAVES):
        turb += amp * np.abs(_noise(q))
        q = q * 2.0 + _OCTAVE_OFFSET
        amp *= 0.5
    light = 0.5 + 0.5 * np.sin(stripes * p[:, 0] + turbulence * turb)
    v = (1.0 - light) ** 4
    return (1.0 + (vein[None, :] - 1.0) * v[:, None]).astype(np.float32)


# ----------------------------------------------------------------------------- ground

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


def ray_visibility(origins: np.ndarray, directions: np.ndarray, vertices: np.ndarray,
                   triangles: np.ndarray) -> np.ndarray:
    """(P, D) bool: the ray origin_p + t d_d (t > 0) misses the mesh (Open3D / Embree)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(triangles, np.uint32)))
    o = np.repeat(np.asarray(origins, np.float32), len(directions), axis=0)
    d = np.tile(np.asarray(directions, np.float32), (len(origins), 1))
    rays = o3d.core.Tensor(np.concatenate([o, d], axis=1))
    hit = scene.test_occlusions(rays).numpy()
    return ~hit.reshape(len(origins), len(directions))


__all__ = ["GroundShading", "SkySphere", "bin_latlong", "direction_to_latlong", "display_colours",
           "grid_triangles", "ground_grid", "latlong_directions", "marble_factor", "ray_visibility",
           "sky_sphere", "transform"]
