"""Procedural smooth meshes in mm: a sphere, a torus and a rounded box.

Smooth, closed, outward-wound, uniform tessellations with no features of their own,
so any spatial structure in a relit image of a uniform material on them is an
artefact (``translume bench quality`` measures it).  Like every bundled mesh they
rest on y = 0 with the bounding box centred in x and z, +Y up.

* ``sphere``      icosphere of radius :data:`SPHERE_RADIUS_MM`, 5 subdivisions
                  (10,242 vertices).
* ``torus``       major radius :data:`TORUS_MAJOR_MM`, tube radius :data:`TORUS_TUBE_MM`
                  (a thin tube: the red diffusion length of the paper-teapot material is
                  about 4 mm), 192 x 96 quads (18,432 vertices), axis +Y.
* ``rounded-box`` 30 x 20 x 20 mm box with edges and corners rounded at
                  :data:`BOX_ROUND_MM`, a cube grid projected onto the rounded
                  surface (24 cells per 10 mm).
* ``slab``        a thin leaf: 30 x 30 x 2 mm (:data:`SLAB_SIZE_MM`), standing in the
                  x-y plane with its faces towards +-Z, the rim rounded with the half
                  thickness (a half cylinder; quarter spheres at the corners), the same
                  projected grid with the rim nodes spaced evenly in angle
                  (:data:`SLAB_RIM_SEGMENTS` per 45 degrees): 14,978 vertices.
"""

from __future__ import annotations

import hashlib

import numpy as np

SPHERE_RADIUS_MM = 15.0
SPHERE_LEVELS = 5
TORUS_MAJOR_MM = 12.0
TORUS_TUBE_MM = 4.5
TORUS_SEGMENTS = (192, 96)
BOX_SIZE_MM = (30.0, 20.0, 20.0)
BOX_ROUND_MM = 4.0
BOX_CELLS_PER_10MM = 24
SLAB_SIZE_MM = (30.0, 30.0, 2.0)
SLAB_SPACING_MM = 0.5
SLAB_RIM_SEGMENTS = 8
#: Bumped whenever a generator's output changes (it is part of the mesh identity).
SHAPES_VERSION = 1


def _rest_on_ground(v: np.ndarray) -> np.ndarray:
    lo, hi = v.min(axis=0), v.max(axis=0)
    return v - np.array([(lo[0] + hi[0]) / 2, lo[1], (lo[2] + hi[2]) / 2])


def icosphere(levels: int = SPHERE_LEVELS, radius: float = SPHERE_RADIUS_MM) -> tuple[np.ndarray, np.ndarray]:
    """Subdivided icosahedron: (10 * 4^levels + 2, 3) float64 vertices, (20 * 4^levels, 3) int64."""
    p = (1.0 + 5 ** 0.5) / 2
    v = np.array([[-1, p, 0], [1, p, 0], [-1, -p, 0], [1, -p, 0], [0, -1, p], [0, 1, p], [0, -1, -p],
                  [0, 1, -p], [p, 0, -1], [p, 0, 1], [-p, 0, -1], [-p, 0, 1]], np.float64)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
                  [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
                  [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]], np.int64)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    for _ in range(levels):
        edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        uniq, inv = np.unique(edges, axis=0, return_inverse=True)
        mid = v[uniq[:, 0]] + v[uniq[:, 1]]
        mid /= np.linalg.norm(mid, axis=1, keepdims=True)
        m = inv.reshape(3, -1).T + len(v)  # midpoints of edges (01, 12, 20) per face
        v = np.concatenate([v, mid])
        a, b, c = f.T
        ab, bc, ca = m.T
        f = np.concatenate([np.stack([a, ab, ca], 1), np.stack([ab, b, bc], 1),
                            np.stack([ca, bc, c], 1), np.stack([ab, bc, ca], 1)])
    return _rest_on_ground(v * radius), f


def torus(major: float = TORUS_MAJOR_MM, tube: float = TORUS_TUBE_MM,
          segments: tuple[int, int] = TORUS_SEGMENTS) -> tuple[np.ndarray, np.ndarray]:
    """Torus about +Y: (nu * nv, 3) vertices, (2 nu nv, 3) triangles, outward wound."""
    nu, nv = segments
    u = 2 * np.pi * np.arange(nu) / nu          # around the axis
    w = 2 * np.pi * np.arange(nv) / nv          # around the tube
    uu, ww = np.meshgrid(u, w, indexing="ij")
    rho = major + tube * np.cos(ww)
    v = np.stack([rho * np.cos(uu), tube * np.sin(ww), -rho * np.sin(uu)], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    a = i * nv + j
    b = ((i + 1) % nu) * nv + j
    c = ((i + 1) % nu) * nv + (j + 1) % nv
    d = i * nv + (j + 1) % nv
    f = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return _rest_on_ground(v), f.astype(np.int64)


def rounded_box(size=BOX_SIZE_MM, rounding: float = BOX_ROUND_MM,
                cells_per_10mm: int = BOX_CELLS_PER_10MM) -> tuple[np.ndarray, np.ndarray]:
    """Box of ``size`` (mm) whose edges and corners are quarter cylinders and spheres of radius ``rounding``.

    A grid on the surface of the box is moved onto the rounded surface: each point q
    goes to c + rounding * (q - c) / |q - c|, with c the nearest point of the inner box
    shrunk by ``rounding`` (flat faces stay flat; edges and corners become round).
    """
    half = np.asarray(size, np.float64) / 2
    n = np.maximum(2, np.round(np.asarray(size) / 10.0 * cells_per_10mm).astype(int))
    nodes = [np.linspace(-half[a], half[a], n[a] + 1) for a in range(3)]
    return _rounded_grid(half, rounding, nodes)


def slab(size=SLAB_SIZE_MM, spacing: float = SLAB_SPACING_MM,
         rim_segments: int = SLAB_RIM_SEGMENTS) -> tuple[np.ndarray, np.ndarray]:
    """Thin slab of ``size`` (mm, the last axis the thickness) rounded with half its thickness.

    The same projection as :func:`rounded_box`, with the grid nodes of each axis laid out
    so that the rim is evenly divided in angle: a node at ``inner + r tan(theta)`` lands
    at angle ``theta`` on the round, so the ``rim_segments`` nodes per 45 degrees use
    equal steps of ``theta``; the flat part has nodes ``spacing`` mm apart.
    """
    half = np.asarray(size, np.float64) / 2
    r = float(half.min())
    steps = r * np.tan(np.linspace(0.0, np.pi / 4, rim_segments + 1)[1:])
    nodes = []
    for a in range(3):
        inner = half[a] - r
        cells = int(np.ceil(2 * inner / spacing - 1e-9))
        core = np.linspace(-inner, inner, cells + 1) if cells > 0 else np.zeros(1)
        nodes.append(np.concatenate([-inner - steps[::-1], core, inner + steps]))
    return _rounded_grid(half, r, nodes)


def _rounded_grid(half: np.ndarray, rounding: float, nodes: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Grid (``nodes[a]``: the coordinates along axis a, from -half to +half) on the six
    faces of the box of half-size ``half``, welded, projected onto the box rounded by
    ``rounding`` and rested on the ground."""
    inner = half - rounding
    verts, faces = [], []
    base = 0
    for axis in range(3):
        for sign in (1.0, -1.0):
            a1, a2 = (axis + 1) % 3, (axis + 2) % 3
            n1, n2 = len(nodes[a1]) - 1, len(nodes[a2]) - 1
            ss, tt = np.meshgrid(nodes[a1], nodes[a2], indexing="ij")
            q = np.zeros(ss.shape + (3,))
            q[..., axis] = sign * half[axis]
            q[..., a1] = ss
            q[..., a2] = tt
            verts.append(q.reshape(-1, 3))
            i, j = np.meshgrid(np.arange(n1), np.arange(n2), indexing="ij")
            k = base + i * (n2 + 1) + j
            quad = [k, k + n2 + 1, k + n2 + 2, k + 1]
            tri = np.concatenate([np.stack([quad[0], quad[1], quad[2]], -1).reshape(-1, 3),
                                  np.stack([quad[0], quad[2], quad[3]], -1).reshape(-1, 3)])
            faces.append(tri if sign > 0 else tri[:, ::-1])
            base += q.shape[0] * q.shape[1]
    q = np.concatenate(verts)
    f = np.concatenate(faces)
    # weld the shared face borders
    key = np.round(q * 1e6).astype(np.int64)
    uniq, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    q = q[first]
    f = inv.ravel()[f]
    c = np.clip(q, -inner, inner)
    d = q - c
    v = c + rounding * d / np.linalg.norm(d, axis=1, keepdims=True)
    return _rest_on_ground(v), f.astype(np.int64)


def shape_identity(name: str) -> bytes:
    """Digest of a generator's name, parameters and version (cheap: nothing is tessellated)."""
    params = {"sphere": (SPHERE_RADIUS_MM, SPHERE_LEVELS),
              "torus": (TORUS_MAJOR_MM, TORUS_TUBE_MM, TORUS_SEGMENTS),
              "rounded-box": (BOX_SIZE_MM, BOX_ROUND_MM, BOX_CELLS_PER_10MM),
              "slab": (SLAB_SIZE_MM, SLAB_SPACING_MM, SLAB_RIM_SEGMENTS)}[name]
    return hashlib.blake2b(f"shape:{name}:{params!r}:v{SHAPES_VERSION}".encode(), digest_size=32).digest()


GENERATORS = {"sphere": icosphere, "torus": torus, "rounded-box": rounded_box, "slab": slab}
