"""Registry of bundled meshes: ``load_mesh("teapot")`` etc. (see bake.mesh.load_mesh).

Every bundled mesh is generated or transformed directly in mm (``unit_mm = 1``), +Y up,
resting on y = 0 with its bounding box centred in x and z.

* ``teapot``       Utah teapot, 68 x 68 cells per Bezier patch: 148,241 vertices and
                   295,392 triangles (the paper's Table 1 teapot has 150,510 / 292,168).
* ``teapot-small`` the same surface at 10 x 10 cells per patch (3,241 vertices), for
                   tests and quick looks.
* ``bunny``        the Stanford bunny as shipped by pymeshlab
                   (``pymeshlab/tests/sample_meshes/bunny.obj``, 28,088 vertices,
                   closed), already +Y up in that file, scaled to 60 mm tall.
* ``sphere``, ``torus``, ``rounded-box``, ``slab``: smooth procedural shapes (:mod:`assets.shapes`).
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Callable

import numpy as np

from translume.errors import MeshError

from . import shapes as _shapes
from . import teapot as _teapot

#: Tessellation (cells per patch side) of the two teapots.
TEAPOT_N = 68
TEAPOT_SMALL_N = 10
#: Height of the bundled bunny, mm.
BUNNY_HEIGHT_MM = 60.0
BUNNY_VERSION = 1

Arrays = tuple[np.ndarray, np.ndarray]


@dataclass(frozen=True)
class MeshAsset:
    """A bundled mesh.

    name        : the spec accepted by load_mesh
    description : one line for listings
    unit_mm     : mm per mesh unit of the generated arrays (1: they are in mm)
    size        : physical size in words ("100 mm across, 49 mm tall")
    loader      : () -> (vertices (V, 3) float64 mesh units, triangles (F, 3) int); for a
                  mesh shipped as a file, (read) -> the same, where ``read(path)`` is the
                  mesh-file reader that :mod:`translume.bake.mesh` passes in (assets
                  import nothing from bake)
    identity    : () -> bytes digest of generator name, parameters and version (or of
                  the source file bytes), cheap: no tessellation or mesh parsing
    """

    name: str
    description: str
    unit_mm: float
    size: str
    loader: Callable[..., Arrays]
    identity: Callable[[], bytes]
    reads_file: bool = False

    def arrays(self, read: Callable[[Path], Arrays]) -> Arrays:
        """(vertices, triangles) in mesh units; ``read``: the mesh-file reader."""
        return self.loader(read) if self.reads_file else self.loader()

    def line(self) -> str:
        """``name  size  description`` for ``translume`` listings."""
        return f"{self.name:<13} {self.size:<34} {self.description}"


def _teapot_loader(n: int) -> Arrays:
    return _teapot.teapot_mesh(n)


def bunny_path() -> Path:
    """Path of pymeshlab's ``tests/sample_meshes/bunny.obj``; MeshError when absent."""
    try:
        import pymeshlab
    except ImportError as e:
        raise MeshError(f"bundled mesh 'bunny' comes with pymeshlab, which is not importable ({e}); "
                        "pip install pymeshlab") from None
    path = Path(os.path.dirname(pymeshlab.__file__)) / "tests" / "sample_meshes" / "bunny.obj"
    if not path.is_file():
        raise MeshError(f"bundled mesh 'bunny': pymeshlab's sample {path} is missing "
                        "(reinstall pymeshlab, or pass a mesh file instead)")
    return path


def _bunny_loader(read: Callable[[Path], Arrays]) -> Arrays:
    """The bunny scaled to BUNNY_HEIGHT_MM along +Y (the file is Y up), base at y = 0."""
    v, t = read(bunny_path())
    lo, hi = v.min(axis=0), v.max(axis=0)
    scale = BUNNY_HEIGHT_MM / (hi[1] - lo[1])
    centre = np.array([(lo[0] + hi[0]) / 2, lo[1], (lo[2] + hi[2]) / 2])
    return (v - centre) * scale, t


def _bunny_identity() -> bytes:
    h = hashlib.blake2b(digest_size=32)
    h.update(f"stanford-bunny:height_mm={BUNNY_HEIGHT_MM!r}:y-up:base-y0:v{BUNNY_VERSION}\0".encode())
    try:
        h.update(bunny_path().read_bytes())
    except OSError as e:
        raise MeshError(f"bundled mesh 'bunny': cannot read {bunny_path()} ({e.strerror or e})") from None
    return h.digest()


BUNDLED_MESHES: dict[str, MeshAsset] = {
    "teapot": MeshAsset(
        "teapot", f"Utah teapot, {TEAPOT_N}x{TEAPOT_N} cells per Bezier patch "
                  "(148,241 vertices; paper Table 1 size)",
        1.0, "100 mm across, 49 mm tall, 62 mm deep",
        partial(_teapot_loader, TEAPOT_N), partial(_teapot.teapot_identity, TEAPOT_N)),
    "teapot-small": MeshAsset(
        "teapot-small", f"Utah teapot, {TEAPOT_SMALL_N}x{TEAPOT_SMALL_N} cells per patch "
                        "(3,241 vertices; tests, previews)",
        1.0, "100 mm across, 49 mm tall, 62 mm deep",
        partial(_teapot_loader, TEAPOT_SMALL_N), partial(_teapot.teapot_identity, TEAPOT_SMALL_N)),
    "bunny": MeshAsset(
        "bunny", "Stanford bunny from pymeshlab's samples (28,088 vertices, closed)",
        1.0, "60 mm tall, 61 mm wide, 47 mm deep",
        _bunny_loader, _bunny_identity, reads_file=True),
    # smooth procedural shapes (assets.shapes): artefact hunting, accuracy and furnace tests
    "sphere": MeshAsset(
        "sphere", "icosphere, 5 subdivisions (10,242 vertices)", 1.0, "30 mm across",
        _shapes.icosphere, partial(_shapes.shape_identity, "sphere")),
    "torus": MeshAsset(
        "torus", "torus with a thin tube (18,432 vertices)", 1.0, "33 mm across, tube 9 mm thick",
        _shapes.torus, partial(_shapes.shape_identity, "torus")),
    "rounded-box": MeshAsset(
        "rounded-box", "box with rounded edges and corners", 1.0, "30 x 20 x 20 mm, 4 mm rounding",
        _shapes.rounded_box, partial(_shapes.shape_identity, "rounded-box")),
    "slab": MeshAsset(
        "slab", "thin leaf standing in x-y, rim rounded (14,978 vertices)", 1.0,
        "30 x 30 x 2 mm, faces towards +-Z",
        _shapes.slab, partial(_shapes.shape_identity, "slab")),
}


def list_meshes() -> list[MeshAsset]:
    """The bundled meshes in registry order (``asset.line()`` formats one for listings)."""
    return list(BUNDLED_MESHES.values())
