"""``translume reference``: the same scene path traced with Mitsuba 3, for measuring translume against.

What it renders (docs/reference.md has the details and the checks behind them):

* **Object**: the mesh as loaded by translume (``bake.mesh.load_mesh``: the same repairs,
  the same smooth vertex normals), a closed surface around a homogeneous medium with
  ``sigma_s = sigma_s' / (1 - g)``, ``sigma_t = sigma_s + sigma_a`` per RGB channel and a
  Henyey-Greenstein phase function of mean cosine ``g``.  Coefficients are in mm^-1 and
  the scene in mesh units, so ``sigma_t`` is multiplied by ``unit_mm`` (mm per mesh unit).
  Mitsuba reads an RGB ``sigma_t`` as a reflectance (each channel at most 1), so it gets
  ``sigma_t / max(sigma_t)`` and the medium's ``scale`` (a factor on ``sigma_t`` only)
  is ``max(sigma_t)``.  The boundary is a smooth dielectric of relative
  index ``eta`` (``int_ior = eta``, ``ext_ior = 1``), or Mitsuba's ``null`` BSDF (no
  boundary at all) for ``eta = 1``.
* **Light**: the environment, in translume's mapping (DESIGN section 4 of the project
  notes, ``assets.envmaps``: +Y up, ``d = (sin phi sin theta, cos theta, -cos phi sin
  theta)``) and turned by ``--env-rotate`` about +Y exactly as ``translume render`` turns
  it (``app.lighting.rotation_y``: light from ``d`` then comes from ``R d``).  Mitsuba's
  ``envmap`` reads its bitmap with pixel centres across but the first and last rows *on*
  the poles, so the map is resampled onto that grid (box-filtered, power kept) rather
  than passed as is; cube maps (the KTX skyboxes) are resampled the same way.
* **Camera**: ``translume render``'s camera (``app.render_cmd.make_camera``: the look-at
  camera, vertical field of view, framing when no camera is given), as a ``perspective``
  sensor with ``fov_axis = y`` and a box pixel filter (each pixel is the average over
  its area, as the renderer's multisampling), row 0 at the top.
* **Outside the object**: the environment, as ``render`` draws behind the object.  No
  ground plane by default: ``render``'s glazed plane neither lights nor shadows the
  object, so comparisons render translume without it (``--components`` without
  ``plane``).  ``ground=True`` (``--ground``) adds a plane of the same size, height,
  diffuse albedo and glaze (a ``plastic`` BSDF of index 1.5) for looks only: in the
  path tracer it does light the object.

Integrator: ``volpath`` with Mitsuba's Russian roulette; ``max_depth`` limits the
number of interactions (``-1``: unlimited, the default; ``2`` keeps at most one
scattering event inside the object, i.e. isolates single scattering for ``eta = 1``).

Variants: the LLVM (and CUDA) variants are tried first, each in a subprocess (the
LLVM ones abort inside LLVM 15 of Debian 12), and ``scalar_rgb`` is the fallback;
``TRANSLUME_MITSUBA_VARIANT`` or ``variant=`` names one.  The variant that ran is in
:class:`ReferenceResult` and in ``--json``.

The object mask (pixel centres whose camera ray hits the mesh, Embree through
Open3D) comes with every render; ``--mask`` writes it.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from translume.errors import BackendError, TranslumeError, one_line

#: One line telling how to get Mitsuba.
INSTALL_HINT = "install the optional extra: pip install 'translume[reference]' (or: pip install mitsuba)"
#: Fast variants tried (in a subprocess each) before the scalar fallback.
PROBED_VARIANTS = ("cuda_ad_rgb", "llvm_ad_rgb")
FALLBACK_VARIANT = "scalar_rgb"
#: Seconds a variant probe may take.
PROBE_TIMEOUT_S = 120.0
#: Height of the resampled environment bitmap: rows per face side for cube maps, per source
#: row for lat-long maps, capped.
ENV_ROWS_PER_FACE_TEXEL = 4
ENV_ROWS_PER_ROW = 2
ENV_MAX_ROWS = 2048
ENV_SUPERSAMPLE = 2
#: Sub-samples per cell side in the cells of compact bright sources: ENV_REFINE in those over
#: 10 ENV_BRIGHT x the mean radiance (a sun) and their neighbours, ENV_REFINE / 6 in those over
#: ENV_BRIGHT x; at most ENV_REFINE_BUDGET sub-samples in each of the two sets.
ENV_REFINE = 96
ENV_BRIGHT = 10.0
ENV_REFINE_BUDGET = 10_000_000
#: Seconds between progress lines of a long render (``--progress lines``).
PROGRESS_EVERY_S = 15.0


@dataclass
class ReferenceResult:
    """A reference render.

    rgb     : (H, W, 3) float32 linear radiance, row 0 at the top (the env map's units)
    mask    : (H, W) bool, pixel centres that see the object
    variant : the Mitsuba variant that ran
    spp     : samples per pixel; seed: the first pass's seed
    seconds : wall time of the path tracing (not the set-up)
    notes   : what was tried or changed (variant probes, ...)
    """

    rgb: np.ndarray
    mask: np.ndarray
    variant: str
    spp: int
    seed: int
    seconds: float
    setup_seconds: float
    camera: object
    material: object
    notes: list[str] = field(default_factory=list)

    def report(self) -> dict:
        cam = self.camera
        m = self.material
        return {"variant": self.variant, "spp": self.spp, "seed": self.seed,
                "seconds": round(self.seconds, 3), "setup_seconds": round(self.setup_seconds, 3),
                "seconds_per_spp": round(self.seconds / max(self.spp, 1), 5),
                "size": [cam.width, cam.height], "eye": list(cam.eye), "target": list(cam.target),
                "up": list(cam.up), "fov": cam.fov_deg,
                "material": {"name": m.name, "sigma_s_prime": list(m.sigma_s_prime), "sigma_a": list(m.sigma_a),
                             "eta": m.eta, "g": m.g},
                "mask_pixels": int(self.mask.sum()),
                "mean_rgb_object": [float(x) for x in (self.rgb[self.mask].mean(0) if self.mask.any()
                                                       else np.zeros(3))],
                "notes": list(self.notes)}


# ----------------------------------------------------------------- Mitsuba and its variants

def import_mitsuba():
    """The ``mitsuba`` module; BackendError (one line, with the install hint) when it is missing."""
    try:
        import mitsuba
    except ImportError as exc:
        raise BackendError(f"translume reference needs Mitsuba 3, which is not importable "
                           f"({one_line(exc)}); {INSTALL_HINT}") from None
    return mitsuba


_PROBE = """
import sys
import mitsuba as mi
mi.set_variant(sys.argv[1])
mi.set_log_level(mi.LogLevel.Error)
scene = mi.load_dict({
    "type": "scene",
    "integrator": {"type": "volpath", "max_depth": 8},
    "sensor": {"type": "perspective", "fov": 40, "to_world": mi.ScalarTransform4f().look_at(
        origin=[0, 0, 4], target=[0, 0, 0], up=[0, 1, 0]),
        "film": {"type": "hdrfilm", "width": 8, "height": 8, "rfilter": {"type": "box"}},
        "sampler": {"type": "independent", "sample_count": 2}},
    "env": {"type": "constant"},
    "ball": {"type": "sphere", "bsdf": {"type": "dielectric", "int_ior": 1.3},
             "interior": {"type": "homogeneous", "scale": 3.0, "sigma_t": {"type": "rgb", "value": [0.3, 0.6, 1.0]},
                          "albedo": {"type": "rgb", "value": [0.9, 0.8, 0.7]},
                          "phase": {"type": "hg", "g": 0.5}}},
})
img = mi.render(scene, spp=2)
import numpy as np
a = np.array(img)
assert a.shape == (8, 8, 3) and np.isfinite(a).all() and a.mean() > 0.05
print("translume-probe-ok")
"""


def _describe_failure(rc: int, stderr: str) -> str:
    if rc < 0:
        import signal

        try:
            return f"crashed ({signal.Signals(-rc).name})"
        except ValueError:
            return f"crashed (signal {-rc})"
    lines = [s for s in stderr.strip().splitlines() if s.strip()]
    return f"failed: {lines[-1].strip()[:160]}" if lines else f"failed (exit {rc})"


@lru_cache(maxsize=8)
def probe_variant(variant: str, timeout: float = PROBE_TIMEOUT_S) -> tuple[bool, str]:
    """Render a tiny volumetric scene with ``variant`` in a subprocess: (works, one-line detail)."""
    try:
        proc = subprocess.run([sys.executable, "-c", _PROBE, variant], capture_output=True, text=True,
                              timeout=timeout, env={**os.environ, "PYTHONFAULTHANDLER": ""})
    except subprocess.TimeoutExpired:
        return False, f"did not finish within {timeout:.0f} s"
    except OSError as exc:
        return False, f"could not start a probe: {one_line(exc)}"
    if proc.returncode == 0 and "translume-probe-ok" in proc.stdout:
        return True, "works"
    return False, _describe_failure(proc.returncode, proc.stderr)


@lru_cache(maxsize=8)
def choose_variant(requested: str | None = None) -> tuple[str, tuple[str, ...]]:
    """(variant, notes).  ``requested`` (or $TRANSLUME_MITSUBA_VARIANT) is checked and used;
    otherwise the first of PROBED_VARIANTS that this Mitsuba build has and that renders the
    probe scene in a subprocess, else FALLBACK_VARIANT."""
    mi = import_mitsuba()
    have = tuple(mi.variants())
    requested = requested or os.environ.get("TRANSLUME_MITSUBA_VARIANT") or None
    if requested and requested != "auto":
        if requested not in have:
            raise BackendError(f"Mitsuba variant {requested!r} is not in this build ({', '.join(have)})")
        if requested == FALLBACK_VARIANT:
            return requested, ()
        ok, why = probe_variant(requested)
        if not ok:
            raise BackendError(f"Mitsuba variant {requested} does not work here: {why}; "
                               f"use {FALLBACK_VARIANT}")
        return requested, ()
    notes = []
    for v in PROBED_VARIANTS:
        if v not in have:
            continue
        ok, why = probe_variant(v)
        if ok:
            return v, tuple(notes)
        notes.append(f"Mitsuba variant {v} {why}")
    if FALLBACK_VARIANT not in have:
        raise BackendError(f"this Mitsuba build has no {FALLBACK_VARIANT} variant ({', '.join(have)})")
    return FALLBACK_VARIANT, tuple(notes)


# ----------------------------------------------------------------- environment

def _source_lookup(env):
    """(directions (M, 3)) -> radiance (M, 3), nearest source pixel in translume's mapping."""
    from translume.app.lighting import direction_index

    data = np.asarray(env.data, np.float32)
    if env.kind == "cube":
        flat = data.reshape(-1, 3)
        res = data.shape[1]
        return lambda d: flat[direction_index(d, res)]
    from translume.assets.envmaps import direction_to_latlong

    h, w = data.shape[:2]

    def lookup(d):
        theta, phi = direction_to_latlong(d)
        row = np.clip((theta / np.pi * h).astype(np.int64), 0, h - 1)
        col = np.clip((phi / (2.0 * np.pi) * w).astype(np.int64), 0, w - 1)
        return data[row, col]

    return lookup


def _cell_average(lookup, k: np.ndarray, c: np.ndarray, rows: int, width: int, s: int) -> np.ndarray:
    """Mean source radiance (n, 3) over the cells (row k, column c) of the Mitsuba grid: an
    s x s grid of sub-samples per cell, the sub-rows weighted by their solid angle (sin theta)."""
    from translume.assets.envmaps import latlong_to_direction

    off = (np.arange(s) + 0.5) / s - 0.5
    out = np.empty((len(k), 3), np.float64)
    step = max(1, 2_000_000 // (s * s))
    for i0 in range(0, len(k), step):
        kk, cc = k[i0:i0 + step], c[i0:i0 + step]
        v = np.clip((kk[:, None] + off[None, :]) / (rows - 1), 0.0, 1.0)          # (n, s) sub-rows
        phi = 2.0 * np.pi * (cc[:, None] + 0.5 + off[None, :]) / width             # (n, s) sub-columns
        st = np.sin(np.pi * v)
        d = latlong_to_direction(np.pi * v[:, :, None], phi[:, None, :])          # (n, s, s, 3)
        vals = lookup(d.reshape(-1, 3)).reshape(len(kk), s, s, 3).astype(np.float64)
        wgt = np.maximum(st, 1e-12)[:, :, None, None]
        out[i0:i0 + step] = (vals * wgt).sum(axis=(1, 2)) / (s * wgt.sum(axis=1)[:, :, 0])
    return out


def _grid_average(lookup, rows: int, width: int, s: int) -> np.ndarray:
    """:func:`_cell_average` of every cell of the (rows, width) grid, a band of rows at a time."""
    from translume.assets.envmaps import latlong_to_direction

    off = (np.arange(s) + 0.5) / s - 0.5
    phi = 2.0 * np.pi * ((np.arange(width)[:, None] + 0.5 + off[None, :]) / width).reshape(-1)
    out = np.empty((rows, width, 3), np.float64)
    band = max(1, 2_000_000 // (width * s * s))
    for k0 in range(0, rows, band):
        k = np.arange(k0, min(rows, k0 + band))
        v = np.clip((k[:, None] + off[None, :]) / (rows - 1), 0.0, 1.0).reshape(-1)
        st = np.sin(np.pi * v)
        d = latlong_to_direction(np.pi * v[:, None], phi[None, :])                  # (v, phi, 3)
        vals = lookup(d.reshape(-1, 3)).reshape(len(k), s, width, s, 3).astype(np.float64)
        wgt = np.maximum(st.reshape(len(k), s), 1e-12)
        out[k] = np.einsum("kiwjc,ki->kwc", vals, wgt) / (s * wgt.sum(axis=1))[:, None, None]
    return out


def _equirect_halves(src: np.ndarray) -> np.ndarray:
    """Exact cell averages of an (H, W) lat-long map on the (2H + 1, 2W) Mitsuba grid.

    Cell (k, c) spans source rows y in [k/2 - 1/4, k/2 + 1/4] (clipped to [0, H]) and lies
    inside source column c // 2: odd k inside row (k - 1) / 2, even k half in each of two rows.
    The parts are weighted by their solid angle (the integral of sin theta)."""
    h = src.shape[0]
    k = np.arange(2 * h + 1)
    lo = np.clip(k / 2 - 0.25, 0.0, h)
    hi = np.clip(k / 2 + 0.25, 0.0, h)
    split = np.clip(np.floor(k / 2 + 0.25), 0.0, h)  # the row border inside the cell, if any
    mid = np.clip(split, lo, hi)

    def band(a, b):
        return np.cos(np.pi * a / h) - np.cos(np.pi * b / h)

    w0, w1 = band(lo, mid), band(mid, hi)
    r0 = np.clip(np.floor(lo).astype(int), 0, h - 1)
    r1 = np.clip(np.ceil(hi).astype(int) - 1, 0, h - 1)
    tot = np.maximum(w0 + w1, 1e-300)
    rowmix = (w0 / tot)[:, None, None] * src[r0] + (w1 / tot)[:, None, None] * src[r1]
    return np.repeat(rowmix, 2, axis=1).astype(np.float32)


def environment_bitmap(env, rows: int | None = None, supersample: int = ENV_SUPERSAMPLE,
                       refine: int = ENV_REFINE) -> np.ndarray:
    """The environment resampled for Mitsuba's ``envmap``: (rows, 2 (rows - 1), 3) float32.

    Mitsuba reads column ``c`` at ``u = (c + 0.5) / W`` and row ``k`` at ``v = k / (rows - 1)``
    (first and last rows on the poles), bilinearly in between.  Each pixel here is the
    average of the source (nearest pixel in translume's mapping) over its cell around that
    point, from ``supersample x supersample`` sub-samples, and from up to ``refine x refine``
    in the cells of compact bright sources (a sun: over 10 ENV_BRIGHT times the map's mean
    radiance, and their neighbours; fewer over ENV_BRIGHT times), whose power would
    otherwise alias by ~0.5%.  Lat-long maps of H rows on a grid of 2H + 1 rows are
    averaged exactly instead (each cell is half a source pixel wide and lies in one or two
    source rows).
    """
    if rows is None:
        if env.kind == "cube":
            rows = ENV_ROWS_PER_FACE_TEXEL * env.data.shape[1]
        else:
            rows = ENV_ROWS_PER_ROW * env.data.shape[0]
        rows = int(min(max(rows, 32), ENV_MAX_ROWS)) + 1
    width = 2 * (rows - 1)
    if env.kind == "equirect" and rows - 1 == 2 * env.data.shape[0] and width == 2 * env.data.shape[1]:
        return _equirect_halves(np.asarray(env.data, np.float64))
    lookup = _source_lookup(env)
    out = _grid_average(lookup, rows, width, int(supersample))
    if refine > supersample:
        lum = out.max(axis=-1)
        dw = np.sin(np.pi * np.arange(rows) / (rows - 1))[:, None]
        mean = float((lum * dw).sum() / max(dw.sum() * width, 1e-30))
        done = np.zeros(lum.shape, bool)
        for factor, sub in ((ENV_BRIGHT * 10.0, int(refine)), (ENV_BRIGHT, max(int(refine) // 6, supersample + 1))):
            bright = lum > factor * mean
            grow = bright.copy()
            for dr in (-1, 0, 1):
                for dc in (-1, 0, 1):
                    grow |= np.roll(np.roll(bright, dr, axis=0), dc, axis=1)
            grow &= ~done
            n = int(grow.sum())
            if n == 0:
                continue
            sub = min(sub, int(np.sqrt(ENV_REFINE_BUDGET / n)))
            if sub > supersample:
                kk, cc = np.nonzero(grow)
                out[kk, cc] = _cell_average(lookup, kk, cc, rows, width, sub)
                done |= grow
    return out.astype(np.float32)


_BITMAPS: dict[bytes, np.ndarray] = {}


def _cached_bitmap(env) -> np.ndarray:
    """environment_bitmap(env), kept for the last few maps (the resampling takes seconds)."""
    import hashlib

    h = hashlib.blake2b(digest_size=16)
    h.update(f"{env.kind}:{env.data.shape}:{ENV_SUPERSAMPLE}:{ENV_REFINE}:{ENV_BRIGHT}:{ENV_REFINE_BUDGET}".encode())
    h.update(np.ascontiguousarray(env.data).tobytes())
    key = h.digest()
    if key not in _BITMAPS:
        while len(_BITMAPS) >= 3:
            _BITMAPS.pop(next(iter(_BITMAPS)))
        _BITMAPS[key] = environment_bitmap(env)
    return _BITMAPS[key]


def bitmap_power(bitmap: np.ndarray, rows_fine: int = 2048) -> np.ndarray:
    """Power sum(L dw) (3,) of a bitmap as Mitsuba's envmap reads it (bilinear, rows on the
    poles, wrapped columns), integrated on a finer grid: a check of :func:`environment_bitmap`."""
    rows, width = bitmap.shape[:2]
    fine = max(rows_fine, 4 * rows)
    v = (np.arange(fine) + 0.5) / fine
    y = v * (rows - 1)
    r0 = np.minimum(np.floor(y).astype(int), rows - 2)
    t = (y - r0)[:, None, None]
    col_mean = bitmap.astype(np.float64).mean(axis=1)  # bilinear in u integrates to the row mean
    row_vals = (1 - t[:, 0]) * col_mean[r0] + t[:, 0] * col_mean[r0 + 1]
    dw = 2.0 * np.pi * np.pi / fine * np.sin(np.pi * v)
    return (row_vals * dw[:, None]).sum(axis=0)


# ----------------------------------------------------------------- scene

def _write_ply(path: Path, vertices: np.ndarray, normals: np.ndarray, triangles: np.ndarray) -> None:
    v = np.ascontiguousarray(vertices, np.float32)
    n = np.ascontiguousarray(normals, np.float32)
    t = np.ascontiguousarray(triangles, np.int32)
    head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(v)}\n"
            "property float x\nproperty float y\nproperty float z\n"
            "property float nx\nproperty float ny\nproperty float nz\n"
            f"element face {len(t)}\nproperty list uchar int vertex_indices\nend_header\n").encode("ascii")
    vert = np.concatenate([v, n], axis=1).astype("<f4")
    face = np.zeros(len(t), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face["n"] = 3
    face["i"] = t
    with open(path, "wb") as f:
        f.write(head)
        f.write(vert.tobytes())
        f.write(face.tobytes())


def medium_coefficients(material, unit_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """(sigma_t per mesh unit (3,), single-scattering albedo (3,)) of the material."""
    sigma_s = np.asarray(material.sigma_s, np.float64)
    sigma_t = np.asarray(material.sigma_t, np.float64)
    return sigma_t * float(unit_mm), sigma_s / sigma_t


def scene_dict(mi, ply_path: Path, material, unit_mm: float, env_bitmap: np.ndarray, env_rotate_deg: float,
               camera, spp: int, max_depth: int = -1, ground=None) -> dict:
    """The Mitsuba scene description (see the module docstring)."""
    from translume.app.lighting import rotation_y

    sigma_t, albedo = medium_coefficients(material, unit_mm)
    rot = np.eye(4)
    rot[:3, :3] = rotation_y(env_rotate_deg)
    if abs(material.eta - 1.0) < 1e-9:
        bsdf = {"type": "null"}
    else:
        bsdf = {"type": "dielectric", "int_ior": float(material.eta), "ext_ior": 1.0}
    T = mi.ScalarTransform4f
    scene = {
        "type": "scene",
        "integrator": {"type": "volpath", "max_depth": int(max_depth), "hide_emitters": False},
        "sensor": {
            "type": "perspective", "fov": float(camera.fov_deg), "fov_axis": "y",
            "near_clip": float(camera.near), "far_clip": float(camera.far),
            "to_world": T().look_at(origin=list(camera.eye), target=list(camera.target), up=list(camera.up)),
            "film": {"type": "hdrfilm", "width": int(camera.width), "height": int(camera.height),
                     "rfilter": {"type": "box"}, "pixel_format": "rgb", "component_format": "float32"},
            "sampler": {"type": "independent", "sample_count": int(spp)},
        },
        "environment": {"type": "envmap", "bitmap": mi.Bitmap(np.ascontiguousarray(env_bitmap, np.float32)),
                        "to_world": T(rot.tolist())},
        "object": {
            "type": "ply", "filename": str(ply_path), "face_normals": False,
            "bsdf": bsdf,
            # Mitsuba reads an RGB sigma_t as a reflectance in [0, 1]: pass sigma_t / max and
            # the medium's scale = max (the scale multiplies sigma_t, nothing else)
            "interior": {"type": "homogeneous", "scale": float(sigma_t.max()),
                         "sigma_t": {"type": "rgb", "value": [float(x) for x in sigma_t / sigma_t.max()]},
                         "albedo": {"type": "rgb", "value": [float(x) for x in albedo]},
                         "phase": {"type": "hg", "g": float(material.g)}},
        },
    }
    if ground is not None:
        from translume.app.render.ground import PLANE_ALBEDO

        height, size, (cx, cz) = ground
        scene["ground"] = {
            "type": "rectangle",
            "to_world": T().translate([cx, height, cz]) @ T().rotate([1, 0, 0], -90.0) @ T().scale(0.5 * size),
            "bsdf": {"type": "plastic", "diffuse_reflectance": {"type": "rgb", "value": [PLANE_ALBEDO] * 3},
                     "int_ior": 1.5, "ext_ior": 1.0},
        }
    return scene


def _ground_geometry(vertices: np.ndarray) -> tuple[float, float, tuple[float, float]]:
    """Height, side and centre (x, z) of render's ground plane (app.render.ground.GroundPlane)."""
    from translume.app.render.camera import bounding_sphere
    from translume.app.render.ground import PLANE_SIZE

    centre, radius = bounding_sphere(vertices)
    return float(vertices[:, 1].min()) - 1e-4 * radius, PLANE_SIZE * radius, (float(centre[0]), float(centre[2]))


def object_mask(vertices: np.ndarray, triangles: np.ndarray, camera) -> np.ndarray:
    """(H, W) bool: the pixel centres whose camera ray hits the mesh."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(triangles, np.uint32)))
    d = camera.ray_directions().reshape(-1, 3)
    o = np.broadcast_to(np.asarray(camera.eye), d.shape)
    rays = np.concatenate([o, d], axis=1).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    return np.isfinite(hit).reshape(camera.height, camera.width)


def _camera_for(camera, vertices: np.ndarray, size) -> object:
    from translume.app.render.camera import Camera, frame_object

    if camera is None:
        w, h = (640, 480) if size is None else size
        return frame_object(vertices, int(w), int(h), 35.0)
    if not isinstance(camera, Camera):
        raise TranslumeError(f"camera must be an app.render.camera.Camera or None, got {type(camera).__name__}")
    if size is not None and tuple(size) != (camera.width, camera.height):
        raise TranslumeError(f"size {tuple(size)} disagrees with the camera's {camera.width}x{camera.height}")
    return camera


def _passes(spp: int, target: int = 16) -> list[int]:
    """Split spp into about ``target`` passes (for progress), each at least 1 spp."""
    n = max(1, min(spp, target))
    base, extra = divmod(spp, n)
    return [base + (1 if i < extra else 0) for i in range(n)]


def reference_render(mesh, material, env, env_rotate_deg: float = 0.0, camera=None, size=None, spp: int = 64,
                     seed: int = 0, *, unit_mm: float | None = None, max_depth: int = -1, ground: bool = False,
                     variant: str | None = None, progress=None) -> ReferenceResult:
    """Path trace ``mesh`` in ``material`` under ``env`` (see the module docstring).

    mesh     : bundled name, mesh file path or a bake.mesh.Mesh
    material : translume.material.Material (coefficients in mm^-1)
    env      : environment name/path or an assets.envmaps.Environment
    env_rotate_deg : turn of the environment about +Y (as ``render --env-rotate``)
    camera   : app.render.camera.Camera, or None to frame the object as ``render`` does (fov 35)
    size     : (W, H) when ``camera`` is None (default 640 x 480)
    spp, seed: samples per pixel and the seed (equal seeds give equal images with a variant)
    unit_mm  : mm per mesh unit (None: the mesh's own, 1 for files)
    max_depth: Mitsuba's path depth limit (-1 unlimited)
    ground   : add render's ground plane (it lights the object here, unlike in render)
    variant  : Mitsuba variant, None = automatic (see choose_variant)
    progress : object with start(stage, total)/advance(n)/finish(stage, seconds, reused), or None
    """
    from translume.assets.envmaps import Environment, load_environment
    from translume.bake.mesh import Mesh, load_mesh

    t0 = time.perf_counter()
    if int(spp) != spp or spp < 1:
        raise TranslumeError(f"--spp must be a positive integer, got {spp!r}")
    if int(seed) != seed or seed < 0:
        raise TranslumeError(f"--seed must be a non-negative integer, got {seed!r}")
    if int(max_depth) != max_depth or (max_depth < 1 and max_depth != -1):
        raise TranslumeError(f"--max-depth must be -1 (unlimited) or >= 1, got {max_depth!r}")
    if not math.isfinite(float(env_rotate_deg)):
        raise TranslumeError("--env-rotate must be a finite number")
    mi = import_mitsuba()
    m = mesh if isinstance(mesh, Mesh) else load_mesh(mesh, unit_mm)
    e = env if isinstance(env, Environment) else load_environment(env)
    cam = _camera_for(camera, m.vertices, size)
    chosen, notes = choose_variant(variant)
    mi.set_variant(chosen)
    mi.set_log_level(mi.LogLevel.Warn)
    bitmap = _cached_bitmap(e)
    mask = object_mask(m.vertices, m.triangles, cam)
    ground_geom = _ground_geometry(m.vertices) if ground else None
    with tempfile.TemporaryDirectory(prefix="translume-ref-") as tmp:
        ply = Path(tmp) / "object.ply"
        _write_ply(ply, m.vertices, m.vertex_normals, m.triangles)
        try:
            scene = mi.load_dict(scene_dict(mi, ply, material, m.unit_mm, bitmap, env_rotate_deg, cam, spp,
                                            max_depth, ground_geom))
        except Exception as exc:  # Mitsuba raises RuntimeError with its own multi-line text
            raise TranslumeError(f"Mitsuba could not build the scene: {one_line(exc)}") from None
    setup = time.perf_counter() - t0
    t1 = time.perf_counter()
    passes = _passes(int(spp))
    acc = np.zeros((cam.height, cam.width, 3), np.float64)
    if progress is not None:
        progress.start("reference", int(spp))
    done, last = 0, t1
    lines = progress is not None and not hasattr(progress, "_bar") and hasattr(progress, "message")
    for i, n in enumerate(passes):
        s = (int(seed) * 1_000_003 + i) & 0xFFFFFFFF
        img = np.array(mi.render(scene, spp=n, seed=s), dtype=np.float64)
        acc += img[..., :3] * n
        done += n
        if progress is not None:
            progress.advance(n)
            now = time.perf_counter()
            if lines and now - last >= PROGRESS_EVERY_S and done < spp:
                last = now
                left = (now - t1) / done * (spp - done)
                progress.message(f"reference {done}/{spp} spp, {now - t1:.0f} s, about {left:.0f} s left")
    seconds = time.perf_counter() - t1
    if progress is not None:
        progress.finish("reference", seconds, False)
    rgb = (acc / spp).astype(np.float32)
    return ReferenceResult(rgb, mask, chosen, int(spp), int(seed), seconds, setup, cam, material, list(notes))


def render_reference(mesh_name_or_path, material, env, env_rotate_deg: float = 0.0, camera=None, size=None,
                     spp: int = 64, seed: int = 0, **kw) -> tuple[np.ndarray, np.ndarray]:
    """``(rgb (H, W, 3) float32, mask (H, W) bool)`` of :func:`reference_render` (same arguments)."""
    res = reference_render(mesh_name_or_path, material, env, env_rotate_deg, camera, size, spp, seed, **kw)
    return res.rgb, res.mask


# ----------------------------------------------------------------- mask files

def write_mask(path, mask: np.ndarray) -> None:
    """A mask as ``.png`` (white = object) or ``.exr`` (1 = object, all three channels)."""
    from translume.assets.imageio import write_exr, write_png

    p = Path(path)
    m = np.asarray(mask, bool)
    if p.suffix.lower() == ".png":
        write_png(p, np.repeat((m * 255).astype(np.uint8)[..., None], 3, axis=-1))
    elif p.suffix.lower() == ".exr":
        write_exr(p, np.repeat(m.astype(np.float32)[..., None], 3, axis=-1))
    else:
        raise TranslumeError(f"--mask must end in .png or .exr, got {str(path)!r}")


def read_mask(path) -> np.ndarray:
    """(H, W) bool from a mask written by :func:`write_mask` (or any image: > half grey is object)."""
    from translume.assets.imageio import read_exr, read_png

    p = Path(path)
    if not p.is_file():
        raise TranslumeError(f"mask file not found: {path}")
    if p.suffix.lower() == ".png":
        img = read_png(p).astype(np.float32) / 255.0
    elif p.suffix.lower() == ".exr":
        img = read_exr(p)
    else:
        raise TranslumeError(f"mask must be a .png or .exr file, got {str(path)!r}")
    img = np.asarray(img)
    if img.ndim == 3:
        img = img[..., :3].mean(axis=-1)
    return img > 0.5


# ----------------------------------------------------------------- command line (options: app.cli.reference)

def _check_out(path: str, what: str, suffixes: tuple[str, ...]) -> Path:
    out = Path(path)
    if out.suffix.lower() not in suffixes:
        raise TranslumeError(f"{what} must end in {' or '.join(suffixes)}, got {path!r}")
    if not out.parent.exists():
        raise TranslumeError(f"output folder {str(out.parent)!r} does not exist")
    return out


def cmd_reference(ns: argparse.Namespace) -> int:
    """``translume reference``: render, write the image (and mask), report."""
    from translume.app.cli.common import material_from, progress_from
    from translume.app.imageio import auto_exposure, save_image
    from translume.app.render_cmd import check_view_args, make_camera
    from translume.assets.envmaps import load_environment
    from translume.bake.mesh import load_mesh

    out = _check_out(ns.out, "--out", (".exr", ".png"))
    if ns.mask is not None:
        _check_out(ns.mask, "--mask", (".png", ".exr"))
    if ns.exposure is not None and not math.isfinite(ns.exposure):
        raise TranslumeError("--exposure must be a finite number")
    check_view_args(ns)
    import_mitsuba()  # the install hint before any work
    material = material_from(ns)
    env = load_environment(ns.env)
    mesh = load_mesh(ns.mesh, ns.unit_mm)
    camera = make_camera(ns, mesh.vertices)
    progress = progress_from(ns)
    res = reference_render(mesh, material, env, ns.env_rotate, camera, None, ns.spp, ns.seed,
                           max_depth=ns.max_depth, ground=ns.ground, variant=ns.variant, progress=progress)
    ev = ns.exposure
    if ev is None:
        ev = auto_exposure(res.rgb[res.mask] if res.mask.any() else res.rgb)
    save_image(out, res.rgb, ev)
    if ns.mask is not None:
        write_mask(ns.mask, res.mask)
    if ns.json:
        rep = res.report()
        rep.update({"mesh": ns.mesh, "env": ns.env, "env_rotate": ns.env_rotate, "out": str(out),
                    "mask": ns.mask, "max_depth": ns.max_depth, "ground": bool(ns.ground)})
        print(json.dumps(rep))
        return 0
    if getattr(ns, "verbose", 0):
        for note in res.notes:
            progress.message(note)
    if getattr(ns, "quiet", False):
        return 0
    print(f"reference {ns.mesh} ({material.name}) under {ns.env}: {res.spp} spp with Mitsuba {res.variant}, "
          f"{res.seconds:.1f} s ({res.seconds / res.spp:.3g} s/spp) -> {out}" + (f", mask {ns.mask}" if ns.mask else ""))
    return 0


__all__ = ["INSTALL_HINT", "ReferenceResult", "choose_variant", "cmd_reference",
           "environment_bitmap", "import_mitsuba", "object_mask", "read_mask", "reference_render",
           "render_reference", "write_mask"]
