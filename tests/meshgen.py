"""Closed box meshes for the slab tests (shared by test_slab.py and test_single.py)."""

import numpy as np


def box_mesh(sx: float, sy: float, sz: float, top: int, bottom: int, side: tuple[int, int]):
    """Box [-sx/2, sx/2] x [-sy, 0] x [-sz/2, sz/2], outward-facing triangles.

    top : the +Y face is a top x top grid (the face the slab tests look at);
    bottom : grid of the -Y face; side : (along, down) grid of the four sides.
    Returns vertices (N, 3) float64 and triangles (M, 3) int64 (faces do not share vertices).
    """
    verts, faces = [], []

    def grid(origin, du, dv, nu, nv):
        base = len(verts)
        for j in range(nv + 1):
            for i in range(nu + 1):
                verts.append(origin + du * i / nu + dv * j / nv)
        for j in range(nv):
            for i in range(nu):
                a = base + j * (nu + 1) + i
                b, c, d = a + 1, a + nu + 1, a + nu + 2
                faces.extend([(a, c, b), (b, c, d)])

    X, Y, Z = np.eye(3)
    hx, hz = sx / 2, sz / 2
    su, sv = side
    grid(np.array([-hx, 0, -hz]), sx * X, sz * Z, top, top)               # top (+Y)
    grid(np.array([-hx, -sy, -hz]), sz * Z, sx * X, bottom, bottom)       # bottom (-Y)
    # a cell's triangles face dv x du, so the sides take (down, along)
    grid(np.array([-hx, -sy, hz]), sy * Y, sx * X, sv, su)                # +Z side
    grid(np.array([hx, -sy, -hz]), sy * Y, -sx * X, sv, su)               # -Z side
    grid(np.array([hx, -sy, hz]), sy * Y, -sz * Z, sv, su)                # +X side
    grid(np.array([-hx, -sy, -hz]), sy * Y, sz * Z, sv, su)               # -X side
    return np.array(verts), np.array(faces, dtype=np.int64)
