"""The Utah teapot, tessellated from Newell's 32 bicubic Bezier patches.

Data: ``assets/data/teapot.txt`` (306 control points, 32 patches of 16 indices: rim,
body, handle, spout, lid and bottom; public data, Z up).

Placement of the generated mesh (all bundled teapots share it, whatever ``n``):

* rotated to +Y up: (x, y, z)_Newell -> (x, z, -y), a proper rotation; the spout
  points to +X and the handle to -X;
* scaled uniformly so that the largest horizontal extent of the *exact* surface (the
  X extent, handle to spout tip) is ``WIDTH_MM`` = 100 mm (1 Newell unit = 15.542 mm);
  the teapot is then 48.96 mm tall (y) and 62.17 mm deep (z);
* resting on y = 0 (the bottom's centre, its lowest point) with its bounding box
  centred in x and z (so the pot's axis is not at x = 0 but at x = -3.37 mm).

Tessellation: each patch gets an (n+1) x (n+1) grid of parameter values, two
triangles per cell; coincident seam vertices are welded (tolerance ``WELD_TOL_MM``),
the triangles that collapse at the poles of the lid and the bottom are dropped, and
the patch orientations are made consistent across seams and then outward per
connected part (signed volume with the open boundaries capped).  With our grid order
Newell's (u, v) parametrisation faces inward on all 32 patches, so all are reversed.
The classic teapot is not watertight: the lid sits loosely in the rim opening and the
handle and spout are open tubes that pierce the body.  After welding exactly six boundary loops remain
(rim opening, lid edge, two handle ends, two spout ends), 16 n edges in all.  The
handle's lower end touches the body in exactly one point, where the weld joins them.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

#: Bump when the generated geometry changes (it is part of the cache identity).
TEAPOT_VERSION = 1
#: Largest horizontal extent of the placed teapot, mm.
WIDTH_MM = 100.0
#: Seam vertices closer than this (mm) are welded.
WELD_TOL_MM = 1e-6
DATA_FILE = Path(__file__).with_name("data") / "teapot.txt"
#: Parts in file order.
PARTS = ("rim", "body", "handle", "spout", "lid", "bottom")


@dataclass(frozen=True)
class TeapotReport:
    """How a tessellation was welded and oriented (for tests and diagnostics).

    boundary_edges_unwelded : boundary edges of the 32 separate patch grids (128 n)
    boundary_edges          : boundary edges after welding (16 n expected)
    loops                   : (part, edge count) for each remaining boundary loop
    pole_triangles_dropped  : triangles collapsed at the lid and bottom poles
    flipped_patches         : patch indices whose winding was reversed
    part_volumes_mm3        : (parts, volume) of each connected part, boundary capped
    """

    n: int
    vertices: int
    triangles: int
    boundary_edges_unwelded: int
    boundary_edges: int
    loops: tuple[tuple[str, int], ...]
    pole_triangles_dropped: int
    flipped_patches: tuple[int, ...]
    part_volumes_mm3: tuple[tuple[str, float], ...]


@lru_cache(maxsize=1)
def newell_data() -> tuple[np.ndarray, np.ndarray, tuple[str, ...]]:
    """(points (306, 3) float64 Z-up, patches (32, 16) int64 0-based, part name per patch)."""
    lines = [s.split() for s in DATA_FILE.read_text().splitlines() if s.strip() and not s.startswith("#")]
    k = lines.index(["points"])
    patches = np.array([[int(x) - 1 for x in s[1:]] for s in lines[1:k]], dtype=np.int64)
    parts = tuple(s[0] for s in lines[1:k])
    points = np.array([[float(x) for x in s] for s in lines[k + 1:]], dtype=np.float64)
    if points.shape != (306, 3) or patches.shape != (32, 16) or patches.min() < 0 or patches.max() >= 306:
        raise ValueError(f"{DATA_FILE}: damaged teapot data")
    return points, patches, parts


def bernstein(t: np.ndarray) -> np.ndarray:
    """(len(t), 4) cubic Bernstein basis values at parameters t in [0, 1]."""
    t = np.asarray(t, dtype=np.float64)[:, None]
    s = 1.0 - t
    return np.concatenate([s**3, 3 * t * s**2, 3 * t**2 * s, t**3], axis=1)


def bernstein_derivative(t: np.ndarray) -> np.ndarray:
    """(len(t), 4) derivatives d/dt of the cubic Bernstein basis."""
    t = np.asarray(t, dtype=np.float64)[:, None]
    s = 1.0 - t
    return np.concatenate([-3 * s**2, 3 * s**2 - 6 * t * s, 6 * t * s - 3 * t**2, 3 * t**2], axis=1)


def evaluate(control: np.ndarray, bu: np.ndarray, bv: np.ndarray) -> np.ndarray:
    """Tensor-product evaluation: control (P, 4, 4, 3), bu (U, 4), bv (W, 4) -> (P, U, W, 3)."""
    return np.einsum("ia,pabk,jb->pijk", bu, control, bv, optimize=True)


def _y_up(p: np.ndarray) -> np.ndarray:
    """Newell's Z-up (x, y, z) -> Y-up (x, z, -y) (a rotation about +X by -90 degrees)."""
    return np.stack([p[..., 0], p[..., 2], -p[..., 1]], axis=-1)


def _surface_bounds(control: np.ndarray) -> np.ndarray:
    """(2, 3) exact bounding box of the union of Bezier patches (P, 4, 4, 3).

    A coarse grid finds each patch's extreme in each of the six directions; three zooms
    of a 33 x 33 grid around it refine the parameter to ~4e-6 (the bound to ~1e-10).
    """
    t = np.linspace(0.0, 1.0, 65)
    grid = evaluate(control, bernstein(t), bernstein(t))  # (P, 65, 65, 3)
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for axis in range(3):
        for sign in (1.0, -1.0):
            vals = sign * grid[..., axis].reshape(len(control), -1)
            for p in range(len(control)):
                i, j = divmod(int(np.argmax(vals[p])), 65)
                u, v, h = t[i], t[j], 1.0 / 64
                best = vals[p].max()
                for _ in range(3):
                    us = np.linspace(max(u - h, 0.0), min(u + h, 1.0), 33)
                    vs = np.linspace(max(v - h, 0.0), min(v + h, 1.0), 33)
                    g = sign * evaluate(control[p:p + 1], bernstein(us), bernstein(vs))[0, ..., axis]
                    a, b = divmod(int(np.argmax(g)), 33)
                    u, v, h, best = us[a], vs[b], h / 16, max(best, g[a, b])
                if sign > 0:
                    hi[axis] = max(hi[axis], best)
                else:
                    lo[axis] = min(lo[axis], -best)
    return np.stack([lo, hi])


@lru_cache(maxsize=1)
def placement() -> tuple[float, np.ndarray]:
    """(scale mm per Newell unit, offset (3,) Newell units): mm = (y_up(p) + offset) * scale."""
    points, patches, _ = newell_data()
    b = _surface_bounds(_y_up(points[patches].reshape(32, 4, 4, 3)))
    scale = WIDTH_MM / max(b[1, 0] - b[0, 0], b[1, 2] - b[0, 2])
    offset = np.array([-(b[0, 0] + b[1, 0]) / 2, -b[0, 1], -(b[0, 2] + b[1, 2]) / 2])
    offset.setflags(write=False)
    return float(scale), offset


def to_mm(p_newell: np.ndarray) -> np.ndarray:
    """Newell Z-up coordinates (..., 3) -> placed mm coordinates (..., 3), Y up."""
    scale, offset = placement()
    return (_y_up(np.asarray(p_newell, dtype=np.float64)) + offset) * scale


@lru_cache(maxsize=1)
def control_points() -> np.ndarray:
    """(32, 4, 4, 3) float64 control points in mm, Y up, placed (see module docstring)."""
    points, patches, _ = newell_data()
    out = to_mm(points[patches].reshape(32, 4, 4, 3))
    out.setflags(write=False)
    return out


def surface_area_exact(order: int = 24) -> float:
    """Area of the Bezier surface in mm^2 by Gauss-Legendre quadrature (order^2 per patch)."""
    x, w = np.polynomial.legendre.leggauss(order)
    t, w = (x + 1) / 2, w / 2
    cp = control_points()
    su = evaluate(cp, bernstein_derivative(t), bernstein(t))
    sv = evaluate(cp, bernstein(t), bernstein_derivative(t))
    da = np.linalg.norm(np.cross(su, sv), axis=-1)
    return float(np.einsum("pij,i,j->", da, w, w))


def _weld(points: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Merge points closer than tol: (representative index per point, unique points)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    pairs = cKDTree(points).query_pairs(tol, output_type="ndarray")
    n = len(points)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    # Number the groups by their first point, so the output order follows the patches.
    first = np.full(label.max() + 1, n, dtype=np.int64)
    np.minimum.at(first, label, np.arange(n))
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return rank[label], points[first[order]]


def _grid_triangles(n: int, n_patches: int) -> np.ndarray:
    """(n_patches * 2 n^2, 3) triangles over per-patch (n+1)^2 grids, index u * (n+1) + v."""
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    a = (i * (n + 1) + j).ravel()
    b, c, d = a + (n + 1), a + (n + 2), a + 1
    cell = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    offsets = (np.arange(n_patches) * (n + 1) ** 2)[:, None, None]
    return (cell[None] + offsets).reshape(-1, 3)


def _consistent_flips(tris: np.ndarray, patch_of: np.ndarray, n_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-patch flips making windings agree across seams, and the patch components.

    Two triangles of different patches sharing an edge must traverse it in opposite
    directions; breadth-first search over that patch graph assigns the flips.
    Returns (flip (32,) bool, component label per patch (32,) int).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import breadth_first_order, connected_components

    he = np.stack([tris, np.roll(tris, -1, axis=1)], axis=2).reshape(-1, 2)
    owner = np.repeat(patch_of, 3)
    key = np.minimum(he[:, 0], he[:, 1]) * n_vertices + np.maximum(he[:, 0], he[:, 1])
    order = np.argsort(key, kind="stable")
    k, h, o = key[order], he[order], owner[order]
    pair = np.flatnonzero((k[1:] == k[:-1]) & (o[1:] != o[:-1]))  # edge seen in two patches
    same = h[pair, 0] == h[pair + 1, 0]  # same direction: the patches disagree
    pa, pb = o[pair], o[pair + 1]
    n_p = int(patch_of.max()) + 1
    rel = np.zeros((n_p, n_p), dtype=np.int8)  # +1 agree, -1 disagree
    rel[pa, pb] = rel[pb, pa] = np.where(same, -1, 1)
    n_comp, comp = connected_components(coo_matrix(rel != 0), directed=False)
    flip = np.zeros(n_p, bool)
    for c in range(n_comp):
        root = int(np.flatnonzero(comp == c)[0])
        nodes, pred = breadth_first_order(coo_matrix(rel != 0).tocsr(), root, directed=False)
        for p in nodes[1:]:
            flip[p] = flip[pred[p]] ^ (rel[p, pred[p]] < 0)
    bad = rel[pa, pb] * np.where(flip[pa] ^ flip[pb], -1, 1)
    if np.any(bad < 0):
        raise RuntimeError("teapot patches cannot be oriented consistently (damaged data?)")
    return flip, comp


def _loop_caps(vertices: np.ndarray, loops: list[np.ndarray]) -> np.ndarray:
    """(len(loops),) signed volume of the fan closing each boundary loop at its centroid."""
    out = np.empty(len(loops))
    for i, loop in enumerate(loops):
        a, b = vertices[loop], vertices[np.roll(loop, -1)]
        c = a.mean(axis=0)
        # cap triangles (b, a, c) traverse each boundary edge a -> b backwards
        out[i] = np.einsum("ij,ij->", b, np.cross(a, c[None, :])) / 6.0
    return out


def _check_n(n: int) -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 2:
        raise ValueError(f"teapot tessellation n must be an integer >= 2 (n = 1 flattens the "
                         f"handle and spout), got {n!r}")
    return int(n)


def _build(n: int) -> tuple[np.ndarray, np.ndarray, TeapotReport]:
    n = _check_n(n)
    from translume.topology import boundary_edges, boundary_loops

    cp = control_points()
    _, _, parts = newell_data()
    t = np.linspace(0.0, 1.0, n + 1)
    grid = evaluate(cp, bernstein(t), bernstein(t)).reshape(-1, 3)
    tris = _grid_triangles(n, len(cp))
    patch_of = np.repeat(np.arange(len(cp)), 2 * n * n)
    unwelded = len(boundary_edges(tris, len(grid)))

    label, vertices = _weld(grid, WELD_TOL_MM)
    tris = label[tris]
    keep = (tris[:, 0] != tris[:, 1]) & (tris[:, 1] != tris[:, 2]) & (tris[:, 0] != tris[:, 2])
    dropped = int((~keep).sum())
    tris, patch_of = tris[keep], patch_of[keep]

    # 1. windings consistent across seams; 2. each connected part outward (capped volume > 0).
    flip, comp = _consistent_flips(tris, patch_of, len(vertices))
    tris[flip[patch_of]] = tris[flip[patch_of]][:, ::-1]
    nv = len(vertices)
    loops = boundary_loops(tris, nv)
    he = np.stack([tris, np.roll(tris, -1, axis=1)], axis=2).reshape(-1, 2)
    he_key = he[:, 0].astype(np.int64) * nv + he[:, 1]
    order = np.argsort(he_key)
    loop_patch = [int(patch_of[order[np.searchsorted(he_key, int(lp[0]) * nv + int(lp[1 % len(lp)]),
                                                     sorter=order)] // 3]) for lp in loops]
    caps = _loop_caps(vertices, loops)
    v0, v1, v2 = (vertices[tris[:, k]] for k in range(3))
    tri_vol = np.einsum("ij,ij->i", v0, np.cross(v1, v2)) / 6.0
    part_vol = np.bincount(comp[patch_of], weights=tri_vol, minlength=comp.max() + 1)
    part_vol += np.bincount(comp[loop_patch], weights=caps, minlength=len(part_vol))
    flip_more = (part_vol < 0)[comp]  # per patch: its part faces inward
    if flip_more.any():
        sel = flip_more[patch_of]
        tris[sel] = tris[sel][:, ::-1]
    flip ^= flip_more

    names = [tuple(sorted({parts[p] for p in np.flatnonzero(comp == c)})) for c in range(len(part_vol))]
    report = TeapotReport(
        n, nv, len(tris), unwelded, sum(len(lp) for lp in loops),
        tuple(sorted((parts[p], len(lp)) for p, lp in zip(loop_patch, loops))), dropped,
        tuple(np.flatnonzero(flip).tolist()),
        tuple(("+".join(nm), float(abs(v))) for nm, v in zip(names, part_vol)))
    return vertices, tris.astype(np.int32), report


@lru_cache(maxsize=4)
def _cached(n: int) -> tuple[np.ndarray, np.ndarray, TeapotReport]:
    v, t, r = _build(n)
    v.setflags(write=False)
    t.setflags(write=False)
    return v, t, r


def teapot_mesh(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Tessellate the teapot with an n x n grid per patch.

    Returns (vertices (V, 3) float64 mm, triangles (F, 3) int32), outward winding.
    V = 32 n^2 + 4 n + 1 and F = 64 n^2 - 8 n after welding (n >= 2); about 0.45 s for n = 68.
    """
    v, t, _ = _cached(_check_n(n))
    return v.copy(), t.copy()


def teapot_report(n: int) -> TeapotReport:
    """Welding/orientation statistics of ``teapot_mesh(n)``."""
    return _cached(_check_n(n))[2]


def teapot_identity(n: int) -> bytes:
    """Digest of the generator name, parameters and version (for mesh_identity)."""
    h = hashlib.blake2b(digest_size=32)
    h.update(f"utah-teapot:n={_check_n(n)}:width_mm={WIDTH_MM!r}:weld={WELD_TOL_MM!r}:v{TEAPOT_VERSION}\0".encode())
    h.update(DATA_FILE.read_bytes())
    return h.digest()
