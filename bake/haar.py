"""Orthonormal 2D non-standard Haar transform per cube face.

Layout (fixed; documented in ``docs/cache-format.md``): the coefficients of an
``R x R`` face occupy an ``R x R`` array in the Mallat ("pyramid") layout.  One
decomposition step on the top-left ``s x s`` block takes every 2x2 block
``[[a, b], [c, d]]`` at ``(2i, 2j)`` to

    scaling     (a + b + c + d) / 2   -> [i,        j       ]
    horizontal  (a - b + c - d) / 2   -> [i,        s/2 + j ]
    vertical    (a + b - c - d) / 2   -> [s/2 + i,  j       ]
    diagonal    (a - b - c + d) / 2   -> [s/2 + i,  s/2 + j ]

and steps repeat on the top-left ``s/2 x s/2`` block down to ``1 x 1``.  The
flat coefficient index of a cube is ``face * R^2 + row * R + col`` exactly like
texels.  Because each step is orthonormal, dot products are preserved.

Coarse levels: the first ``R/2 x R/2`` block of a face holds the transform of
the 2x2-*summed* face divided by 2; so a transport vector ``T16`` tabulated at
16x16 maps onto the 32x32 basis as ``haar2d(T16) / 2`` at indices
``face * 1024 + row * 32 + col`` (``row, col < 16``), and zero elsewhere.

The transforms are the numba face kernels of :mod:`bake.spherical` (the one
implementation the bake and relight kernels inline); this module is their numpy front.
"""

from __future__ import annotations

import numpy as np

from .spherical import haar_faces


def _check_square(a: np.ndarray) -> int:
    r = a.shape[-1]
    if a.shape[-2] != r or r & (r - 1) or r == 0:
        raise ValueError(f"Haar transform needs (..., R, R) with R a power of two, got {a.shape}")
    return r


def _transform(x: np.ndarray, inverse: bool) -> np.ndarray:
    out = np.array(x, dtype=np.float64, order="C", copy=True)
    r = _check_square(out)
    haar_faces(out.reshape(-1, r, r, 1), inverse)  # a view: the faces of ``out`` in place
    return out


def haar2d(x: np.ndarray) -> np.ndarray:
    """Forward orthonormal non-standard Haar transform over the last two axes
    (:func:`bake.spherical.haar2d_inplace` per face).

    x : (..., R, R) float; returns a new float64 array of the same shape.
    """
    return _transform(x, False)


def ihaar2d(c: np.ndarray) -> np.ndarray:
    """Inverse of :func:`haar2d` over the last two axes (:func:`bake.spherical.ihaar2d_inplace`)."""
    return _transform(c, True)


def haar_cube(cube: np.ndarray) -> np.ndarray:
    """Haar transform of cube maps ``(..., 6, R, R)`` flattened to ``(..., 6 R^2)``."""
    if cube.shape[-3] != 6:
        raise ValueError(f"expected (..., 6, R, R), got {cube.shape}")
    c = haar2d(cube)
    return c.reshape(*cube.shape[:-3], -1)


def ihaar_cube(coeffs: np.ndarray, resolution: int) -> np.ndarray:
    """Inverse of :func:`haar_cube`: ``(..., 6 R^2) -> (..., 6, R, R)``."""
    c = np.asarray(coeffs).reshape(*coeffs.shape[:-1], 6, resolution, resolution)
    return ihaar2d(c)


def coarse_to_fine_index(resolution_coarse: int, resolution_fine: int) -> np.ndarray:
    """Flat fine-basis index of every flat coarse-basis Haar coefficient.

    A vector with coarse coefficients ``c`` (tabulated at ``resolution_coarse``)
    equals, in the fine basis, ``c * (resolution_coarse / resolution_fine)`` placed
    at these indices (see the module docstring).
    """
    rc, rf = int(resolution_coarse), int(resolution_fine)
    if rf % rc or (rf // rc) & (rf // rc - 1):
        raise ValueError("fine resolution must be the coarse one times a power of two")
    f, r, c = np.meshgrid(np.arange(6), np.arange(rc), np.arange(rc), indexing="ij")
    return ((f * rf + r) * rf + c).reshape(-1)
