"""Poisson-disk surface samples (pymeshlab) with per-sample area and unit normal.

MeshLab's sampler takes no seed: it draws from one random generator per process, so
a second call in the same process returns different samples.  :func:`poisson_samples`
therefore samples in a fresh child process (``spawn``, ~0.2 s), which starts from the
generator's initial state: the same mesh and radius give the same samples in any
process, after any number of earlier bakes.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import sys
import warnings
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass

import numpy as np

from .errors import MeshError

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
                    max_samples: int = 60000) -> SampleSet:
    """Poisson-disk samples with minimum distance ``spacing_mm`` (coarsened to the cap).

    vertices_mm : (V, 3) float, mm; triangles : (F, 3) int.
    Warns (``UserWarning``) when the cap coarsens the requested spacing.
    Reproducible: the sampler runs in a fresh process (module docstring); where no
    child process can be started it runs here, with a warning that the samples then
    depend on earlier sampling in this process.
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
    main = getattr(sys.modules.get("__main__"), "__file__", None)
    why = f"the main program {main!r} cannot be re-imported" if main and not os.path.exists(main) else None
    if why is None:
        try:
            with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
                pts, nrm = pool.submit(_meshlab_poisson, v, t, r).result()
        except (BrokenProcessPool, OSError, RuntimeError) as e:  # no child process here
            why = f"{type(e).__name__}: {e}"
    if why is not None:
        warnings.warn(f"Poisson-disk sampling in this process ({why}); the samples depend on earlier "
                      "sampling calls in the same process", stacklevel=2)
        pts, nrm = _meshlab_poisson(v, t, r)
    if len(pts) == 0:
        raise MeshError("Poisson-disk sampling produced no samples")
    # pymeshlab's sample normals are not unit length (DESIGN.md section 5).
    ln = np.linalg.norm(nrm, axis=1, keepdims=True)
    bad = ln[:, 0] < 1e-12
    nrm = np.where(bad[:, None], np.array([0.0, 1.0, 0.0]), nrm / np.maximum(ln, 1e-30))
    areas = np.full(len(pts), area / len(pts))
    return SampleSet(pts, nrm, areas, r)


def _meshlab_poisson(v: np.ndarray, t: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray]:
    """MeshLab's Poisson-disk sampler at radius ``r``: (points, raw normals), float64."""
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=v, face_matrix=t))
    ms.generate_sampling_poisson_disk(radius=pymeshlab.PureValue(r), samplenum=0)
    cm = ms.current_mesh()
    return (np.array(cm.vertex_matrix(), dtype=np.float64), np.array(cm.vertex_normal_matrix(), dtype=np.float64))
