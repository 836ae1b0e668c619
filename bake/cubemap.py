"""Cube-map conventions shared by every module.

Faces follow OpenGL order ``+X, -X, +Y, -Y, +Z, -Z`` with the OpenGL
``(sc, tc, ma)`` face table.  A texel is addressed ``(face, row, col)`` with

    s = (col + 0.5) / R,   t = (row + 0.5) / R,
    u = 2 s - 1 = sc / |ma|, v = 2 t - 1 = tc / |ma|.

Row 0 is ``t`` near 0, which is also row 0 of a texture read back from
OpenGL (``glReadPixels`` starts at the bottom row), so a framebuffer rendered
with ``x_ndc = u`` and ``y_ndc = v`` reads back in this layout directly.

The flat texel index used by lighting and transport vectors is
``face * R * R + row * R + col``.

Solid angles are exact: the texel ``[u0, u1] x [v0, v1]`` on the unit-distance
face plane subtends ``F(u1, v1) - F(u0, v1) - F(u1, v0) + F(u0, v0)`` with
``F(x, y) = atan2(x y, sqrt(x^2 + y^2 + 1))``; all texels sum to ``4 pi``.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from .spherical import FACE_TABLE, directions_face_uv, directions_index, directions_taps

FACE_NAMES: tuple[str, ...] = ("+X", "-X", "+Y", "-Y", "+Z", "-Z")
__all__ = ["FACE_NAMES", "FACE_TABLE", "bilinear_taps", "box_downsample", "direction_to_face_uv", "direction_to_index",
           "direction_to_texel", "face_basis", "hemisphere_mask", "subtexel_directions", "texel_directions",
           "texel_neighbours",
           "texel_solid_angles", "uv_to_direction"]


def face_basis(face: int) -> np.ndarray:
    """Return the (3, 3) matrix whose rows are the world axes of ``u``, ``v`` and ``ma``.

    A direction on ``face`` is ``d = u * B[0] + v * B[1] + B[2]`` (unnormalised).
    """
    am, sm, asx, ss, at, st = FACE_TABLE[face]
    basis = np.zeros((3, 3))
    basis[0, asx] = ss
    basis[1, at] = st
    basis[2, am] = sm
    return basis


def uv_to_direction(face: int, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Unit directions for face-plane coordinates ``u, v`` in ``[-1, 1]``; shape ``u.shape + (3,)``."""
    b = face_basis(face)
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    d = u[..., None] * b[0] + v[..., None] * b[1] + b[2]
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


@lru_cache(maxsize=16)
def _texel_directions(resolution: int) -> np.ndarray:
    c = (np.arange(resolution) + 0.5) / resolution * 2.0 - 1.0
    v, u = np.meshgrid(c, c, indexing="ij")  # v varies along rows, u along columns
    out = np.stack([uv_to_direction(f, u, v) for f in range(6)])
    out.setflags(write=False)
    return out


def texel_directions(resolution: int) -> np.ndarray:
    """Unit centre direction of every texel: ``(6, R, R, 3)`` float64 (read-only)."""
    return _texel_directions(int(resolution))


def subtexel_directions(resolution: int) -> np.ndarray:
    """The four texel centres of the ``2R`` cube inside every texel of the ``R`` cube:
    ``(6 R^2, 4, 3)`` float64, rows in the flat texel order ``f R^2 + row R + col``."""
    r = int(resolution)
    return texel_directions(2 * r).reshape(6, r, 2, r, 2, 3).transpose(0, 1, 3, 2, 4, 5).reshape(-1, 4, 3)


@lru_cache(maxsize=8)
def _texel_neighbours(resolution: int) -> np.ndarray:
    r = int(resolution)
    c = (np.arange(r) + 0.5) / r * 2.0 - 1.0
    v, u = np.meshgrid(c, c, indexing="ij")
    steps = [(dv, du) for dv in (-1, 0, 1) for du in (-1, 0, 1) if dv or du]
    out = np.empty((6, r, r, 8), np.int32)
    for f in range(6):
        for m, (dv, du) in enumerate(steps):
            # a step off the face lands on the face plane's extension, whose direction lies in the
            # neighbouring face: its texel is the neighbour across the edge
            out[f, :, :, m] = direction_to_index(uv_to_direction(f, u + du * 2.0 / r, v + dv * 2.0 / r), r)
    out = out.reshape(6 * r * r, 8)
    out.setflags(write=False)
    return out


def texel_neighbours(resolution: int) -> np.ndarray:
    """The eight neighbours of every texel, across face edges too: ``(6 R^2, 8)`` int32 flat
    indices (read-only).  A step of one texel off a face is taken on the face plane's
    extension; at a cube corner two of the eight can be the same texel."""
    return _texel_neighbours(int(resolution))


def _corner_integral(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.arctan2(x * y, np.sqrt(x * x + y * y + 1.0))


@lru_cache(maxsize=16)
def _texel_solid_angles(resolution: int) -> np.ndarray:
    e = np.linspace(-1.0, 1.0, resolution + 1)
    v0, u0 = np.meshgrid(e[:-1], e[:-1], indexing="ij")
    v1, u1 = np.meshgrid(e[1:], e[1:], indexing="ij")
    face = (
        _corner_integral(u1, v1)
        - _corner_integral(u0, v1)
        - _corner_integral(u1, v0)
        + _corner_integral(u0, v0)
    )
    out = np.broadcast_to(face, (6, resolution, resolution)).copy()
    out.setflags(write=False)
    return out


def texel_solid_angles(resolution: int) -> np.ndarray:
    """Exact solid angle (sr) of every texel: ``(6, R, R)`` float64 (read-only)."""
    return _texel_solid_angles(int(resolution))


def _flat_directions(d: np.ndarray) -> tuple[np.ndarray, tuple[int, ...]]:
    d = np.asarray(d, dtype=np.float64)
    if d.shape[-1:] != (3,):
        raise ValueError(f"directions must have shape (..., 3), got {d.shape}")
    return np.ascontiguousarray(d.reshape(-1, 3)), d.shape[:-1]


def direction_to_face_uv(d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Map directions ``(..., 3)`` to ``(face, u, v)`` with the OpenGL major-axis rule
    (:func:`bake.spherical.face_uv`): face int64, u and v float64 in [-1, 1], each ``(...)``.

    Ties between axes go to the lower axis (x before y before z), as in the
    OpenGL specification's selection order.
    """
    flat, lead = _flat_directions(d)
    face = np.empty(len(flat), np.int64)
    u = np.empty(len(flat))
    v = np.empty(len(flat))
    directions_face_uv(flat, face, u, v)
    return face.reshape(lead), u.reshape(lead), v.reshape(lead)


def direction_to_texel(d: np.ndarray, resolution: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Texel ``(face, row, col)`` containing each direction ``(..., 3)``, int64 each."""
    idx = direction_to_index(d, resolution)
    r = int(resolution)
    return idx // (r * r), idx // r % r, idx % r


def direction_to_index(d: np.ndarray, resolution: int) -> np.ndarray:
    """Flat texel index ``face * R^2 + row * R + col`` (int64) for directions ``(..., 3)``
    (:func:`bake.spherical.texel_index`)."""
    flat, lead = _flat_directions(d)
    out = np.empty(len(flat), np.int64)
    directions_index(flat, int(resolution), out)
    return out.reshape(lead)


def bilinear_taps(d: np.ndarray, resolution: int):
    """Bilinear within-face taps of directions ``d (..., 3)`` (non-zero, any length) on
    R x R faces (:func:`bake.spherical.bilinear_taps`): ``(face, r0, c0, r1, c1, fx, fy)``,
    each ``(...)``; face, rows and columns int64, ``fx``, ``fy`` float64 in [0, 1] the
    weights of column c1 and row r1.  Texel centres are the integer coordinates, clamped
    to the border centres (no filtering across faces): at a texel centre ``fx = fy = 0``."""
    flat, lead = _flat_directions(d)
    m = len(flat)
    face = np.empty(m, np.int64)
    rows = np.empty((m, 2), np.int64)
    cols = np.empty((m, 2), np.int64)
    frac = np.empty((m, 2))
    directions_taps(flat, int(resolution), face, rows, cols, frac)
    return tuple(a.reshape(lead) for a in (face, rows[:, 0], cols[:, 0], rows[:, 1], cols[:, 1],
                                           frac[:, 0], frac[:, 1]))


def cube_table_lookup(table: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Bilinear within-face lookup of ``table (K, 6, R, R)`` at ``directions (..., 3)`` -> (..., K)
    (the taps of :func:`bilinear_taps`; float64): the numpy twin of the relight kernels'
    lookups of the prefiltered specular cube."""
    d = np.asarray(directions, dtype=np.float64)
    if d.shape[-1] != 3:
        raise ValueError(f"directions must have shape (..., 3), got {d.shape}")
    lead = d.shape[:-1]
    face, r0, c0, r1, c1, fx, fy = bilinear_taps(d.reshape(-1, 3), table.shape[-1])
    fx, fy = fx[:, None], fy[:, None]
    t = np.moveaxis(np.asarray(table, np.float64), 0, -1)  # (6, R, R, K)
    out = ((1.0 - fy) * ((1.0 - fx) * t[face, r0, c0] + fx * t[face, r0, c1])
           + fy * ((1.0 - fx) * t[face, r1, c0] + fx * t[face, r1, c1]))
    return out.reshape(*lead, table.shape[0])


def box_downsample(cube: np.ndarray, factor: int = 2) -> np.ndarray:
    """Average ``factor x factor`` blocks of texels: ``(..., 6, R, R) -> (..., 6, R/f, R/f)``.

    This is the texel average used for lighting (radiance per texel); a
    transport vector, which already carries ``dw``, is *summed* instead
    (multiply the result by ``factor ** 2``).
    """
    *lead, six, r, r2 = cube.shape
    if six != 6 or r != r2 or r % factor:
        raise ValueError(f"expected (..., 6, R, R) with R divisible by {factor}, got {cube.shape}")
    n = r // factor
    return cube.reshape(*lead, 6, n, factor, n, factor).mean(axis=(-3, -1))


def _hemisphere_mask(normals: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """``dot(n, d) > 0`` for normals ``(N, 3)`` and texel directions ``(6, R, R, 3)`` -> ``(N, 6, R, R)``."""
    return np.einsum("nk,frck->nfrc", normals, dirs) > 0.0


def hemisphere_mask(normals: np.ndarray, resolution: int) -> np.ndarray:
    """Texels in the open upper hemisphere, ``dot(n, d) > 0`` in float64: ``(N, 6, R, R)`` bool.

    The one horizon test shared by every visibility backend (texels within
    round-off of the horizon could otherwise go either way between backends).
    """
    n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    return _hemisphere_mask(n, texel_directions(int(resolution)))
