"""The environment drawn behind the object: a lat-long sphere mesh (numpy only, testable headless).

* :func:`sky_sphere` - the environment as a lat-long sphere mesh with per-vertex
  radiance, drawn as the background.  Open3D cannot rotate its own skybox, so the
  window rotates this mesh with the same matrix as the lighting
  (``app.lighting.rotation_y``: light from ``d`` comes from ``R @ d``; the vertex
  of direction ``d`` is moved to ``R @ d``), with :func:`transform`.
* :func:`latlong_directions`, :func:`bin_latlong`, :func:`grid_triangles` - the
  lat-long grid, power-conserving binning of environment samples onto it, and its
  triangles (the mapping and its inverse are :mod:`translume.assets.envmaps`').
* :func:`display_colours` - linear radiance -> float32 colours in [0, 1] that
  Open3D shows unchanged (post-processing off): ``app.imageio.tonemap / 255``.

Directions follow docs/design.md section 4: +Y up, lat-long
``d = (sin phi sin theta, cos theta, -cos phi sin theta)``, ``u = phi / 2 pi``,
``v = theta / pi``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from translume.assets.envmaps import direction_to_latlong, latlong_to_direction

#: Lat-long rows / columns of the background sphere (vertex grid (rows+1) x (cols+1)).
SKY_ROWS, SKY_COLS = 96, 192


def latlong_directions(rows: int, cols: int) -> np.ndarray:
    """Unit directions (rows+1, cols+1, 3) float64 of the vertex grid theta = pi i/rows,
    phi = 2 pi j/cols (:func:`translume.assets.envmaps.latlong_to_direction`)."""
    theta = np.pi * np.arange(rows + 1) / rows
    phi = 2.0 * np.pi * np.arange(cols + 1) / cols
    return latlong_to_direction(theta[:, None], phi[None, :])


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


__all__ = ["SKY_COLS", "SKY_ROWS", "SkySphere", "bin_latlong", "display_colours",
           "grid_triangles", "latlong_directions", "sky_sphere", "transform"]
