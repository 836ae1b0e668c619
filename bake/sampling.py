"""Poisson-disk surface samples (pymeshlab) with per-sample area and unit normal.

MeshLab's sampler takes no seed: it draws from one random generator per process, so
a second call in the same process returns different samples.  :func:`poisson_samples`
therefore samples in a fresh child interpreter (``python -c``, ~0.3 s; it imports only
this module, never the caller's main program), which starts from the generator's
initial state: the same mesh and radius give the same samples in any process, after
any number of earlier bakes.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import tempfile
import warnings
from dataclasses import dataclass

import numpy as np

from translume.errors import MeshError

#: Surface area per sample of MeshLab's Poisson-disk sampler, in units of radius^2
#: (measured: 1.51 on a finely tessellated sphere at two radii).
AREA_PER_SAMPLE = 1.51


@dataclass(frozen=True)
class SampleSet:
    """Irradiance sample points on the surface.

    points  : (S, 3) float64, mm
    normals : (S, 3) float64, unit
    areas   : (S,) float64, mm^2 (sum = surface area)
    spacing_mm : Poisson-disk radius actually used (mm)
    """

    points: np.ndarray
    normals: np.ndarray
    areas: np.ndarray
    spacing_mm: float

    def __len__(self) -> int:
        return len(self.points)


def surface_area(vertices: np.ndarray, triangles: np.ndarray) -> float:
    """Total area of a triangle mesh (units of vertices squared)."""
    v = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(triangles)
    cr = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    return float(0.5 * np.linalg.norm(cr, axis=1).sum())


def effective_spacing(area_mm2: float, spacing_mm: float, max_samples: int) -> tuple[float, bool]:
    """Spacing after applying the sample cap; returns (spacing, coarsened?).

    The expected count at radius r is ``area / (AREA_PER_SAMPLE r^2)``; when it
    exceeds ``max_samples`` the radius grows to meet the cap.
    """
    if not (spacing_mm > 0 and math.isfinite(spacing_mm)):
        raise ValueError(f"sample spacing must be a positive number of mm, got {spacing_mm}")
    if max_samples < 1:
        raise ValueError("the sample cap must be at least 1")
    cap_r = math.sqrt(area_mm2 / (AREA_PER_SAMPLE * max_samples))
    if cap_r > spacing_mm:
        # Round up to 4 significant digits so that cache keys are stable.
        r = float(f"{cap_r * 1.0001:.4g}")
        return r, True
    return float(spacing_mm), False


def poisson_samples(vertices_mm: np.ndarray, triangles: np.ndarray, spacing_mm: float,
                    max_samples: int = 40000) -> SampleSet:
    """Poisson-disk samples with minimum distance ``spacing_mm`` (coarsened to the cap).

    vertices_mm : (V, 3) float, mm; triangles : (F, 3) int.
    Warns (``UserWarning``) when the cap coarsens the requested spacing.
    Reproducible: the sampler runs in a fresh interpreter (module docstring); where none
    can be started it runs here, with a warning that the samples then depend on earlier
    sampling in this process.  A failure or crash of the sampler is a MeshError.
    """
    v = np.ascontiguousarray(vertices_mm, dtype=np.float64)
    t = np.ascontiguousarray(triangles, dtype=np.int32)
    area = surface_area(v, t)
    if area <= 0:
        raise MeshError("mesh has zero surface area")
    r, coarsened = effective_spacing(area, spacing_mm, max_samples)
    if coarsened:
        warnings.warn(f"sample spacing coarsened from {spacing_mm:.4g} mm to {r:.4g} mm "
                      f"to stay within {max_samples} samples (raise --max-samples for accuracy)",
                      stacklevel=2)
    try:
        pts, nrm = _sample_in_child(v, t, r)
    except _NoChild as e:
        warnings.warn(f"Poisson-disk sampling in this process ({e}); the samples depend on earlier "
                      "sampling calls in the same process", stacklevel=2)
        pts, nrm = _meshlab_poisson(v, t, r)
    if len(pts) == 0:
        raise MeshError("Poisson-disk sampling produced no samples")
    # pymeshlab's sample normals are not unit length (docs/design.md section 5).
    ln = np.linalg.norm(nrm, axis=1, keepdims=True)
    bad = ln[:, 0] < 1e-12
    nrm = np.where(bad[:, None], np.array([0.0, 1.0, 0.0]), nrm / np.maximum(ln, 1e-30))
    areas = np.full(len(pts), area / len(pts))
    return SampleSet(pts, nrm, areas, r)


class _NoChild(Exception):
    """No child interpreter could be started here."""


#: The child's program: the parent's import path first (argv[3], JSON), then the sampler.
_CHILD = ("import json, sys; sys.path[:0] = json.loads(sys.argv[3]); "
          "from bake.sampling import _child_main; _child_main(sys.argv[1], sys.argv[2])")


def _sample_in_child(v: np.ndarray, t: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_meshlab_poisson` in a fresh interpreter.

    Raises _NoChild when none can be started, MeshError when the sampler fails, crashes
    or leaves no readable result.  The child gets this process's ``sys.path`` (so it
    imports the same ``bake`` and ``pymeshlab``), its own working folder, no stdin.
    """
    import json

    if not sys.executable:
        raise _NoChild("no Python executable to start")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    path = [root] + [p for p in sys.path if p and os.path.isdir(p) and p != root]
    with tempfile.TemporaryDirectory(prefix="translume-sampling-") as d:
        src, dst = os.path.join(d, "mesh.npz"), os.path.join(d, "samples.npz")
        np.savez(src, v=v, t=t, r=np.float64(r))
        try:
            proc = subprocess.run([sys.executable, "-c", _CHILD, src, dst, json.dumps(path)], cwd=d,
                                  stdin=subprocess.DEVNULL, capture_output=True, text=True, errors="replace")
        except OSError as e:
            raise _NoChild(str(e)) from None
        last = (proc.stderr.strip().splitlines() or ["no message"])[-1]
        if proc.returncode != 0 or not os.path.exists(dst):
            raise MeshError(f"Poisson-disk sampling failed (child exit code {proc.returncode}): {last}")
        try:
            with np.load(dst) as z:
                if "error" in z:
                    raise MeshError(f"Poisson-disk sampling failed: {z['error']}")
                return np.array(z["points"]), np.array(z["normals"])
        except (OSError, ValueError, EOFError, KeyError) as e:  # unreadable result
            raise MeshError(f"Poisson-disk sampling left no readable result ({type(e).__name__}: {e})") from None


def _child_main(src: str, dst: str) -> None:
    """Entry point of the sampling child: mesh from ``src`` (.npz), samples or the error to ``dst``
    (written under another name and renamed, so the parent never reads half a file)."""
    with np.load(src) as z:
        v, t, r = z["v"], z["t"], float(z["r"])
    part = dst + ".part.npz"
    try:
        pts, nrm = _meshlab_poisson(v, t, r)
    except Exception as e:  # reported by the parent as one MeshError line
        np.savez(part, error=np.array(f"{type(e).__name__}: {e}"))
    else:
        np.savez(part, points=pts, normals=nrm)
    os.replace(part, dst)


def _meshlab_poisson(v: np.ndarray, t: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray]:
    """MeshLab's Poisson-disk sampler at radius ``r``: (points, raw normals), float64."""
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=v, face_matrix=t))
    ms.generate_sampling_poisson_disk(radius=pymeshlab.PureValue(r), samplenum=0)
    cm = ms.current_mesh()
    return (np.array(cm.vertex_matrix(), dtype=np.float64), np.array(cm.vertex_normal_matrix(), dtype=np.float64))
