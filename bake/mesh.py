"""Triangle meshes: loading, validation, repair and vertex normals.

A :class:`Mesh` holds positions in *mesh units* plus ``unit_mm`` (mm per mesh unit,
docs/design.md section 4).  :func:`load_mesh` accepts a bundled asset name
(``assets.meshes.BUNDLED_MESHES``: ``teapot``, ``teapot-small``, ``bunny``) or a file
path (OBJ, PLY, OFF, STL, glTF/GLB, read with Open3D).  Every problem is a
:class:`~bake.errors.MeshError` whose message is one line naming the file.

Positions are rounded to float32 precision first (the precision of STL, glTF and the
cached transport), so one geometry read from any format gives the same arrays.
Repairs (a :class:`MeshWarning` plus an entry in ``Mesh.notes`` and ``Mesh.repairs``):
vertices at exactly the same position are merged, zero-area and duplicate triangles
removed, unreferenced vertices dropped, and a closed, consistently wound mesh whose
signed volume is negative (inward-facing) is turned outward.  Open or non-manifold
meshes are accepted; that is only noted ("open mesh: N boundary edges; light leaks at
the boundary").

:func:`mesh_identity` gives the ``source_id`` of a spec without loading it (hash of the
file bytes or of the generator parameters); :func:`geometry_id` the digest of the loaded
arrays, which the bake keys on (``bake.pipeline``), so the same geometry saved as OBJ,
PLY, STL or glTF shares one bake.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import os
import re
import sys
import tempfile
import threading
import warnings
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Iterator

import numpy as np

from translume.errors import MeshError
from translume.topology import edge_keys

#: Bumped whenever loading/repair can produce different arrays from the same input.
#: 2: positions rounded to float32; inward-facing closed meshes reoriented.
LOADER_VERSION = 2
#: File formats read through ``open3d.io.read_triangle_mesh`` (lower-case suffixes).
SUPPORTED_EXTENSIONS = (".obj", ".ply", ".off", ".stl", ".gltf", ".glb")
#: A triangle is degenerate when |e1 x e2| <= DEGENERATE_RTOL * (longest edge)^2.
DEGENERATE_RTOL = 1e-12
#: Coordinates beyond this magnitude (mesh units) overflow the area computations.
MAX_COORDINATE = 1e15


class MeshWarning(UserWarning):
    """A mesh was repaired while loading (merged vertices, dropped triangles)."""


@dataclass(frozen=True, eq=False)
class Mesh:
    """A validated triangle mesh.

    vertices       : (V, 3) float64 positions, mesh units (read-only)
    triangles      : (F, 3) int32 vertex indices, counter-clockwise = front (read-only)
    vertex_normals : (V, 3) float64 unit normals, area-weighted (read-only)
    name           : display name (bundled name or file stem)
    source_id      : bytes identifying the source content (cache keys), see mesh_identity
    unit_mm        : mm per mesh unit (finite, > 0)
    notes          : repairs made and structural remarks (open, non-manifold, ...)
    repairs        : the notes that are repairs (warned once, when loading)
    """

    vertices: np.ndarray
    triangles: np.ndarray
    vertex_normals: np.ndarray
    name: str
    source_id: bytes
    unit_mm: float = 1.0
    notes: tuple[str, ...] = ()
    repairs: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        v = np.array(self.vertices, dtype=np.float64, order="C")
        t = np.array(self.triangles, dtype=np.int32, order="C")
        n = np.array(self.vertex_normals, dtype=np.float64, order="C")
        if v.ndim != 2 or v.shape[1] != 3 or t.ndim != 2 or t.shape[1] != 3 or n.shape != v.shape:
            raise ValueError("Mesh needs vertices (V,3), triangles (F,3), vertex_normals (V,3)")
        for a in (v, t, n):
            a.setflags(write=False)
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "triangles", t)
        object.__setattr__(self, "vertex_normals", n)
        object.__setattr__(self, "unit_mm", _check_unit(self.unit_mm))
        object.__setattr__(self, "source_id", bytes(self.source_id))
        object.__setattr__(self, "notes", tuple(self.notes))
        object.__setattr__(self, "repairs", tuple(self.repairs))

    @property
    def remarks(self) -> tuple[str, ...]:
        """The notes that are not repairs: open or non-manifold structure, units."""
        return tuple(n for n in self.notes if n not in self.repairs)

    # --- sizes ------------------------------------------------------------------------
    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_triangles(self) -> int:
        return int(self.triangles.shape[0])

    @cached_property
    def vertices_mm(self) -> np.ndarray:
        """(V, 3) float64 positions in mm (read-only)."""
        out = self.vertices * self.unit_mm
        out.setflags(write=False)
        return out

    @property
    def bbox(self) -> np.ndarray:
        """(2, 3) float64 [min, max] corners, mesh units."""
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])

    @property
    def bbox_mm(self) -> np.ndarray:
        """(2, 3) float64 [min, max] corners, mm."""
        return self.bbox * self.unit_mm

    @property
    def extent_mm(self) -> np.ndarray:
        """(3,) float64 bounding-box size, mm."""
        return np.ptp(self.vertices, axis=0) * self.unit_mm

    @property
    def diagonal(self) -> float:
        """Bounding-box diagonal, mesh units."""
        return float(np.linalg.norm(np.ptp(self.vertices, axis=0)))

    @property
    def diagonal_mm(self) -> float:
        """Bounding-box diagonal, mm."""
        return self.diagonal * self.unit_mm

    @cached_property
    def triangle_areas(self) -> np.ndarray:
        """(F,) float64 triangle areas, mesh units^2 (read-only)."""
        out = triangle_areas(self.vertices, self.triangles)
        out.setflags(write=False)
        return out

    @property
    def surface_area(self) -> float:
        """Total area, mesh units^2."""
        return float(self.triangle_areas.sum())

    @property
    def surface_area_mm2(self) -> float:
        """Total area, mm^2."""
        return self.surface_area * self.unit_mm**2

    @property
    def triangle_normals(self) -> np.ndarray:
        """(F, 3) float64 unit face normals (right-hand rule on the index order)."""
        c = _face_cross(self.vertices, self.triangles)
        return c / np.linalg.norm(c, axis=1, keepdims=True)

    @property
    def signed_volume_mm3(self) -> float:
        """Enclosed volume in mm^3 (> 0 for a closed, outward-facing mesh)."""
        return signed_volume(self.vertices, self.triangles) * self.unit_mm**3

    def summary(self) -> str:
        """One line: name, counts, size in mm."""
        e = self.extent_mm
        return (f"{self.name}: {self.n_vertices} vertices, {self.n_triangles} triangles, "
                f"{e[0]:.4g} x {e[1]:.4g} x {e[2]:.4g} mm, area {self.surface_area_mm2:.4g} mm^2")


# --- geometry helpers (numpy in, numpy out) ------------------------------------------------
def _face_cross(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(F, 3) (v1 - v0) x (v2 - v0): twice the area times the unit normal."""
    v0 = vertices[triangles[:, 0]]
    return np.cross(vertices[triangles[:, 1]] - v0, vertices[triangles[:, 2]] - v0)


def triangle_areas(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(F,) areas of triangles (F, 3) int over vertices (V, 3), in units^2."""
    return 0.5 * np.linalg.norm(_face_cross(vertices, triangles), axis=1)


def signed_volume(vertices: np.ndarray, triangles: np.ndarray) -> float:
    """Sum of det(v0, v1, v2) / 6: the enclosed volume of a closed oriented mesh."""
    v0, v1, v2 = (vertices[triangles[:, k]] for k in range(3))
    return float(np.einsum("ij,ij->", v0, np.cross(v1, v2)) / 6.0)


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(V, 3) unit area-weighted vertex normals.

    Each vertex sums the cross products (2 x area x normal) of its triangles.  Where
    that sum vanishes (cancelling or zero-area neighbourhoods) the fallback is the mean
    of the unit face normals, then the direction from the area centroid, then +Y.
    """
    nv = len(vertices)
    cross = _face_cross(vertices, triangles)
    idx = triangles.ravel()

    def accumulate(face_vectors: np.ndarray) -> np.ndarray:
        w = np.repeat(face_vectors, 3, axis=0)
        return np.stack([np.bincount(idx, weights=w[:, c], minlength=nv) for c in range(3)], axis=1)

    acc = accumulate(cross)
    fa = np.linalg.norm(cross, axis=1)
    bad = np.linalg.norm(acc, axis=1) <= 1e-12 * fa.max(initial=0.0)
    if bad.any():
        unit = np.divide(cross, fa[:, None], out=np.zeros_like(cross), where=fa[:, None] > 0)
        centre = (vertices[triangles].mean(axis=1) * fa[:, None]).sum(0) / max(fa.sum(), 1e-300)
        for cand in (accumulate(unit), vertices - centre):
            length = np.linalg.norm(cand, axis=1)
            use = bad & (length > 1e-12 * max(length.max(initial=0.0), 1e-300))
            acc[use], bad = cand[use], bad & ~use
        acc[bad] = (0.0, 1.0, 0.0)
    return acc / np.linalg.norm(acc, axis=1)[:, None]


# --- validation and repair --------------------------------------------------------------------
def clean_arrays(vertices: np.ndarray, triangles: np.ndarray, where: str) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Validate and repair raw arrays; returns (vertices (V,3) f8, triangles (F,3) i4, repairs).

    ``where`` names the source in error messages ("path/to/file.obj").  Raises MeshError
    for: no vertices, no triangles, bad shapes, non-finite or huge coordinates, indices
    out of range, all triangles degenerate.
    """
    v = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(triangles)
    if v.size == 0:
        raise MeshError(f"{where}: no vertices (empty or unreadable mesh)")
    if v.ndim != 2 or v.shape[1] != 3:
        raise MeshError(f"{where}: vertices must have shape (V, 3), got {v.shape}")
    if t.size == 0:
        raise MeshError(f"{where}: has no triangles ({len(v)} vertices only; point clouds are not meshes)")
    if t.ndim != 2 or t.shape[1] != 3 or not np.issubdtype(t.dtype, np.integer):
        raise MeshError(f"{where}: triangles must be integer indices of shape (F, 3), got {t.shape} {t.dtype}")
    finite = np.isfinite(v).all(axis=1)
    if not finite.all():
        bad = np.flatnonzero(~finite)
        raise MeshError(f"{where}: {len(bad)} vertices have non-finite coordinates (NaN/inf), first is vertex {bad[0]}")
    if np.abs(v).max() > MAX_COORDINATE:
        raise MeshError(f"{where}: coordinates exceed {MAX_COORDINATE:g} mesh units")
    # float32 precision: what STL, glTF and the cached transport hold, so one geometry
    # gives the same arrays (and the same bake) from every format
    v = v.astype(np.float32).astype(np.float64)
    t = t.astype(np.int64)
    out = (t < 0) | (t >= len(v))
    if out.any():
        i = int(np.flatnonzero(out.any(axis=1))[0])
        raise MeshError(f"{where}: triangle {i} references vertex {int(t[i][out[i]][0])}, "
                        f"but there are only {len(v)} vertices")
    repairs: list[str] = []
    n_in = len(v)

    # Merge vertices at exactly the same position (STL soups, split OBJ seams).
    # Keep first-occurrence order so untouched meshes keep their vertex order.
    _, first, inv = np.unique(v + 0.0, axis=0, return_index=True, return_inverse=True)
    if len(first) < len(v):
        order = np.argsort(first)
        rank = np.empty_like(order)
        rank[order] = np.arange(len(order))
        t = rank[inv.reshape(-1)][t]
        v = v[first[order]]
        repairs.append(f"merged {n_in - len(v)} duplicate vertices")

    # Degenerate triangles: repeated index or (numerically) zero area.
    cross = _face_cross(v, t)
    e2 = np.max([np.sum((v[t[:, (k + 1) % 3]] - v[t[:, k]]) ** 2, axis=1) for k in range(3)], axis=0)
    rep = (t[:, 0] == t[:, 1]) | (t[:, 1] == t[:, 2]) | (t[:, 0] == t[:, 2])
    degenerate = rep | (np.linalg.norm(cross, axis=1) <= DEGENERATE_RTOL * e2)
    if degenerate.all():
        raise MeshError(f"{where}: all {len(t)} triangles are degenerate (zero area)")
    if degenerate.any():
        t = t[~degenerate]
        repairs.append(f"removed {int(degenerate.sum())} degenerate triangles")

    # Duplicate triangles: the same three vertices (either winding); keep the first.
    s = np.sort(t, axis=1)
    if len(v) < 2_000_000:
        keys = (s[:, 0] * len(v) + s[:, 1]) * len(v) + s[:, 2]
        _, keep = np.unique(keys, return_index=True)
    else:
        _, keep = np.unique(s, axis=0, return_index=True)
    if len(keep) < len(t):
        repairs.append(f"removed {len(t) - len(keep)} duplicate triangles")
        t = t[np.sort(keep)]

    # Unreferenced vertices.
    used = np.zeros(len(v), bool)
    used[t.ravel()] = True
    if not used.all():
        remap = np.cumsum(used) - 1
        repairs.append(f"removed {int((~used).sum())} unreferenced vertices")
        v, t = v[used], remap[t]
    return np.ascontiguousarray(v), t.astype(np.int32), repairs


def edge_structure(triangles: np.ndarray, n_vertices: int) -> tuple[int, int, int]:
    """(boundary edges, non-manifold edges, edges traversed twice in the same direction)."""
    he, key = edge_keys(triangles, n_vertices)
    ks = np.sort(key)
    starts = np.flatnonzero(np.concatenate([[True], ks[1:] != ks[:-1]]))
    counts = np.diff(np.append(starts, len(ks)))
    directed = np.sort(he[:, 0] * n_vertices + he[:, 1])
    return (int((counts == 1).sum()), int((counts > 2).sum()),
            int(np.count_nonzero(directed[1:] == directed[:-1])))


def structure_notes(triangles: np.ndarray, n_vertices: int) -> list[str]:
    """Remarks that are not errors: open boundary, non-manifold edges, flipped neighbours."""
    n_boundary, n_nonmanifold, same_dir = edge_structure(triangles, n_vertices)
    notes = []
    if n_boundary:
        notes.append(f"open mesh: {n_boundary} boundary edges; light leaks at the boundary")
    if n_nonmanifold:
        notes.append(f"non-manifold: {n_nonmanifold} edges shared by more than two triangles; "
                     "light leaks there")
    if same_dir:
        notes.append(f"inconsistent winding: {same_dir} edges traversed twice in the same direction")
    return notes


def orient_outward(vertices: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, str | None]:
    """Flip every triangle of a closed, manifold, consistently wound mesh whose signed
    volume is negative (wound inward, so its normals point into the object and it would
    render black); returns (triangles, the repair note or None).  Open or inconsistent
    meshes have no well-defined inside and are returned unchanged."""
    if any(edge_structure(triangles, len(vertices))):
        return triangles, None
    vol = signed_volume(vertices, triangles)
    if not vol < 0:
        return triangles, None
    return (np.ascontiguousarray(triangles[:, [0, 2, 1]]),
            f"reoriented an inward-facing closed mesh (signed volume {vol:.4g} units^3): triangles flipped")


def mesh_from_arrays(vertices: np.ndarray, triangles: np.ndarray, *, name: str, unit_mm: float = 1.0,
                     source_id: bytes | None = None, where: str | None = None, warn: bool = True) -> Mesh:
    """Validate, repair and wrap arrays as a Mesh.

    vertices : (V, 3) float positions, mesh units; triangles : (F, 3) int indices
    source_id: default is a blake2b digest of the cleaned arrays and unit_mm
    where    : source named in errors/warnings (default: name)
    warn     : emit a MeshWarning when anything was repaired
    """
    where = where or name
    unit = _check_unit(unit_mm)
    v, t, repairs = clean_arrays(vertices, triangles, where)
    t, flipped = orient_outward(v, t)
    if flipped:
        repairs.append(flipped)
    if repairs and warn:
        warnings.warn(f"{where}: " + "; ".join(repairs), MeshWarning, stacklevel=2)
    notes = tuple(repairs) + tuple(structure_notes(t, len(v)))
    if source_id is None:
        h = _hasher(b"arrays", unit)
        h.update(v.tobytes())
        h.update(t.tobytes())
        source_id = h.digest()
    return Mesh(v, t, vertex_normals(v, t), name, source_id, unit, notes, tuple(repairs))


def geometry_id(mesh: Mesh) -> bytes:
    """Digest (32 bytes) of the loaded geometry: positions (float32-exact, mesh units) and
    triangles after loading and repair, with the loader version.  Not the unit (the bake
    keys carry it) nor the name or file format: one geometry saved as OBJ, PLY, STL or
    glTF has one id when the files list the vertices in the same order (an STL soup's
    merged vertices come in the order the triangles first use them)."""
    h = hashlib.blake2b(digest_size=32, person=b"translume-geom")
    h.update(b"geometry\0loader=%d\0v=%d\0t=%d\0" % (LOADER_VERSION, mesh.n_vertices, mesh.n_triangles))
    h.update(np.ascontiguousarray(mesh.vertices, dtype="<f8").tobytes())
    h.update(np.ascontiguousarray(mesh.triangles, dtype="<i4").tobytes())
    return h.digest()


# --- loading ----------------------------------------------------------------------------------
def _check_unit(unit_mm: float) -> float:
    try:
        u = float(unit_mm)
    except (TypeError, ValueError):
        raise MeshError(f"--unit-mm must be a number, got {unit_mm!r}") from None
    if not (np.isfinite(u) and u > 0):
        raise MeshError(f"--unit-mm must be a finite number > 0, got {unit_mm!r}")
    return u


def _hasher(kind: bytes, unit_mm: float) -> "hashlib._Hash":
    h = hashlib.blake2b(digest_size=32, person=b"translume-mesh")
    h.update(b"%s\0loader=%d\0unit_mm=%s\0" % (kind, LOADER_VERSION, float(unit_mm).hex().encode()))
    return h


def _resolve(spec: str) -> tuple[str, object]:
    """('bundled', MeshAsset) or ('file', Path); raises MeshError for missing/unsupported."""
    from translume.assets.meshes import BUNDLED_MESHES

    if not isinstance(spec, (str, os.PathLike)) or not str(spec).strip():
        raise MeshError(f"mesh must be a bundled name or a file path, got {spec!r}")
    if isinstance(spec, str) and spec in BUNDLED_MESHES:
        return "bundled", BUNDLED_MESHES[spec]
    path = Path(spec).expanduser()
    if not path.exists():
        hint = "" if path.suffix else f" (and not a bundled mesh: {', '.join(BUNDLED_MESHES)})"
        raise MeshError(f"{path}: no such file{hint}")
    if path.is_dir():
        raise MeshError(f"{path}: is a directory, not a mesh file")
    ext = path.suffix.lower()
    if ext not in SUPPORTED_EXTENSIONS:
        raise MeshError(f"{path}: unsupported mesh format '{ext or '(none)'}' "
                        f"(supported: {', '.join(SUPPORTED_EXTENSIONS)})")
    return "file", path


def _file_identity(path: Path, unit_mm: float) -> bytes:
    h = _hasher(b"file" + path.suffix.lower().encode(), unit_mm)
    try:
        with open(path, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
    except OSError as e:
        raise MeshError(f"{path}: cannot read file ({e.strerror or e})") from None
    return h.digest()


def mesh_identity(spec: str, unit_mm: float | None = None) -> bytes:
    """The ``source_id`` that ``load_mesh(spec, unit_mm)`` will carry, without loading.

    Files: blake2b(file bytes, suffix, LOADER_VERSION, unit_mm); bundled meshes:
    blake2b(generator name + parameters + version, LOADER_VERSION, unit_mm).  32 bytes.
    """
    kind, target = _resolve(spec)
    if kind == "bundled":
        unit = _check_unit(target.unit_mm if unit_mm is None else unit_mm)
        h = _hasher(b"bundled", unit)
        h.update(target.identity())
        return h.digest()
    return _file_identity(target, _check_unit(1.0 if unit_mm is None else unit_mm))


def load_mesh(spec: str, unit_mm: float | None = None) -> Mesh:
    """Load, validate and repair a bundled mesh or a mesh file.

    spec    : bundled name (see assets.meshes.BUNDLED_MESHES) or path (.obj .ply .off
              .stl .gltf .glb)
    unit_mm : mm per mesh unit; None = the asset's own unit (bundled meshes are in mm)
              or 1 for files (also for glTF, whose unit is the metre: that is noted).
              Must be finite and > 0.
    Raises MeshError (one line) on any problem; repairs emit a MeshWarning.
    """
    kind, target = _resolve(spec)
    if kind == "bundled":
        unit = _check_unit(target.unit_mm if unit_mm is None else unit_mm)
        v, t = target.arrays(read_mesh_file)
        return mesh_from_arrays(v, t, name=target.name, unit_mm=unit, source_id=mesh_identity(spec, unit),
                                where=f"bundled mesh '{target.name}'")
    path: Path = target
    unit = _check_unit(1.0 if unit_mm is None else unit_mm)
    source_id = _file_identity(path, unit)
    v, t = read_mesh_file(path)
    m = mesh_from_arrays(v, t, name=path.stem, unit_mm=unit, source_id=source_id, where=str(path))
    if unit_mm is None and path.suffix.lower() in (".gltf", ".glb"):  # glTF specifies metres
        object.__setattr__(m, "notes", m.notes + ("glTF positions are metres by specification: "
                                                  "pass --unit-mm 1000 if this file follows it",))
    return m


def read_mesh_file(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Raw (vertices (V,3) float64, triangles (F,3) int64) of a mesh file via Open3D.

    Open3D reports unreadable files only by printing a warning and returning an empty
    mesh; that output is captured and becomes the MeshError's reason.
    """
    path = Path(path)
    if path.stat().st_size == 0:
        raise MeshError(f"{path}: file is empty")
    try:
        import open3d as o3d
    except ImportError as e:
        raise MeshError(f"{path}: reading mesh files needs open3d ({e}); pip install open3d") from None
    with _captured_native_output() as log:
        m = o3d.io.read_triangle_mesh(str(path), enable_post_processing=False, print_progress=False)
    v = np.asarray(m.vertices, dtype=np.float64).copy()
    t = np.asarray(m.triangles, dtype=np.int64).copy()
    if len(v) == 0 or len(t) == 0:
        # the native readers stop at the first token they cannot parse and say so
        # vaguely (or not at all): find out what the text file really holds
        problem = _text_problem(path)
        if problem:
            raise MeshError(f"{path}: {problem}")
    if len(v) == 0:
        reason = _reason(log.text) or "corrupt file or unsupported content"
        raise MeshError(f"{path}: could not be read as {path.suffix.lower()[1:].upper()} ({reason})")
    return v, t


def _text_problem(path: Path) -> str | None:
    """What is wrong with a text OBJ or ASCII PLY that the reader returned without
    triangles: a coordinate that is not a finite number, or no faces at all."""
    ext = path.suffix.lower()
    try:
        with open(path, "rb") as f:
            head = f.read(4096)
            if ext == ".ply" and (not head.startswith(b"ply") or b"format ascii" not in head):
                return None
            text = (head + f.read()).decode("utf-8", "replace")
    except OSError:
        return None
    if ext == ".obj":
        counts: dict[str, int] = {}
        for line in text.splitlines():
            tok = line.split(None, 1)
            if tok:
                counts[tok[0]] = counts.get(tok[0], 0) + 1
        nv, nf = counts.get("v", 0), counts.get("f", 0)
        if nv and not nf:
            other = [f"{counts[k]} {name}" for k, name in (("l", "lines"), ("p", "points")) if counts.get(k)]
            extra = f" and {', '.join(other)}" if other else ""
            return (f"has no triangles ({nv} vertices{extra} only, no 'f' faces; "
                    "point clouds are not meshes)")
        return None
    if ext != ".ply":
        return None
    lines = text.splitlines()
    n_vertex = n_face = 0
    body = None
    for i, line in enumerate(lines):
        words = line.split()
        if words[:2] == ["element", "vertex"] and len(words) > 2 and words[2].isdigit():
            n_vertex = int(words[2])
        elif words[:2] == ["element", "face"] and len(words) > 2 and words[2].isdigit():
            n_face = int(words[2])
        elif words[:1] == ["end_header"]:
            body = i + 1
            break
    if body is None:
        return None
    for k in range(min(n_vertex, len(lines) - body)):
        for tok in lines[body + k].split()[:3]:
            try:
                x = float(tok)
            except ValueError:
                return f"vertex {k} (line {body + k + 1}) has the coordinate {tok[:20]!r}, which is not a number"
            if not np.isfinite(x):
                return (f"vertex {k} (line {body + k + 1}) has the non-finite coordinate {tok[:20]!r}; "
                        "coordinates must be finite numbers")
    if n_vertex and not n_face:
        return f"has no triangles ({n_vertex} vertices only; point clouds are not meshes)"
    return None


class _Log:
    text = ""


#: One capture at a time in this process: descriptors 1 and 2 and sys.stdout are the
#: process's, and two overlapping captures (``bake-many``'s jobs load meshes in threads)
#: would each restore the other's temporary file. Another thread's output during a
#: capture goes into it too: hold :func:`output_lock` to print while others may load.
_CAPTURE_LOCK = threading.RLock()


def output_lock() -> threading.RLock:
    """The lock a mesh load holds while it captures the process's stdout and stderr: a
    thread that holds it prints to the real streams (``bake-many``'s rows)."""
    return _CAPTURE_LOCK


@contextlib.contextmanager
def _captured_native_output() -> Iterator[_Log]:
    """Capture what a native reader prints: Open3D routes its log through Python's
    ``sys.stdout``, other libraries write to file descriptors 1/2 directly."""
    log, py_out, saved = _Log(), io.StringIO(), []
    with _CAPTURE_LOCK, tempfile.TemporaryFile(mode="w+b") as tmp:
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                stream.flush()
        _flush_c_stdio()
        for fd in (1, 2):
            with contextlib.suppress(OSError):
                saved.append((fd, os.dup(fd)))
                os.dup2(tmp.fileno(), fd)
        try:
            with contextlib.redirect_stdout(py_out), contextlib.redirect_stderr(py_out):
                yield log
        finally:
            _flush_c_stdio()
            for fd, copy in saved:
                os.dup2(copy, fd)
                os.close(copy)
            tmp.seek(0)
            log.text = tmp.read().decode("utf-8", "replace") + py_out.getvalue()


def _flush_c_stdio() -> None:
    """fflush(NULL): native libraries buffer stdout when it is not a terminal."""
    try:
        import ctypes

        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError, TypeError):
        pass


def _reason(text: str) -> str:
    """The last warning/error line of a native log, without ANSI codes and prefixes."""
    lines = [re.sub(r"\x1b\[[0-9;]*m", "", s).strip() for s in text.splitlines()]
    lines = [s for s in lines if s]
    if not lines:
        return ""
    s = lines[-1]
    s = re.sub(r"^\[Open3D [A-Z]+\]\s*", "", s)
    s = re.sub(r"^Unable to load file .* with ASSIMP:\s*", "", s)
    return s[:200]
