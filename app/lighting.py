"""Environment -> lighting cube -> lighting vector (Haar or 5/3 dual; the per-frame front of relighting).

Binning (:func:`lighting_cube`).  Every source pixel is a sample with a unit
direction, its exact solid angle ``dw`` (sr), its radiance and a footprint
(two tangent vectors spanning the pixel, radians).  A rotation moves the
direction and the footprint; the sample's box footprint on the target face
(size from the projected tangents, variance matched, at most one texel) is
split over the up to 2x2 texels it overlaps, parts beyond a face edge going
to the neighbouring face.  Per texel ``t`` we accumulate
``S_t = sum w L dw``, ``W_t = sum w dw`` and the same over the samples whose
footprint was split (``Sb, Wb``: the texel's boundary band), then

    L_t = S_t / A_t + B_t (1 - W_t / A_t),   B_t = Sb_t / Wb_t,

``A_t`` the exact texel solid angle: the area average with the first-order
fix for the boundary band being under- or over-covered.  A uniform map gives
exactly 1 everywhere, a sun (or marker) inside a texel gives that texel
exactly its power, and sum_t L_t A_t matches the source power to ~0.1% for
park under any rotation (plain ``S_t / W_t`` is off by up to 7%; nearest-
texel binning with ``footprint=False`` is kept for reference).  Texels that
receive nothing (a source far coarser than the target) take the radiance of
the nearest sample.

Speed: a :class:`LightingSource` holds the samples once; one rotation of park
(393k samples) into 6x32x32 is a single numba pass, a few ms.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np
import numba
from numba import njit, prange

from translume.assets.envmaps import Environment, latlong_to_direction, load_environment
from translume.bake import cubemap
from translume.bake.spherical import face_coords, face_point, face_uv, texel_index, top_k_select

_FACE_BASES = np.stack([cubemap.face_basis(f) for f in range(6)])
#: Worst-case stretch of an angular footprint on a face plane (corner: sqrt(3 * 2)).
_MAX_STRETCH = np.sqrt(6.0)
#: Largest merged-pixel footprint (target texels) for interactive use / for reference results.
FAST_FOOTPRINT, ACCURATE_FOOTPRINT = 1.0, 0.5


@njit(cache=True, inline="always", error_model="numpy")
def _split(x, h):
    """Box [x - h/2, x + h/2] on the texel grid -> (n parts, centre0, w0, centre1, w1)."""
    lo, hi = x - 0.5 * h, x + 0.5 * h
    b = np.floor(lo) + 1.0
    if hi <= b or h <= 0.0:
        return 1, x, 1.0, x, 0.0
    w1 = (hi - b) / h
    return 2, 0.5 * (lo + b), 1.0 - w1, 0.5 * (b + hi), w1


@njit(cache=True, inline="always", error_model="numpy")
def _mul(rot, a):
    return (rot[0, 0] * a[0] + rot[0, 1] * a[1] + rot[0, 2] * a[2],
            rot[1, 0] * a[0] + rot[1, 1] * a[1] + rot[1, 2] * a[2],
            rot[2, 0] * a[0] + rot[2, 1] * a[1] + rot[2, 2] * a[2])


@njit(cache=True, inline="always", error_model="numpy")
def _extent2(t, face, u, v, m):
    """Squared (du, dv) of a tangent vector t projected onto ``face`` at (u, v), |ma| = m."""
    ts, tt, tm = face_coords(face, t[0], t[1], t[2])
    du = (ts - u * tm) / m
    dv = (tt - v * tm) / m
    return du * du, dv * dv


@njit(cache=True, error_model="numpy")
def _bin(dirs, tan_a, tan_b, dw, power, rot, res, footprint, acc):
    """Accumulate samples into acc (6 res^2, 8): S_rgb, W, Sb_rgb, Wb (see module docstring)."""
    half = 0.5 * res
    for i in range(dirs.shape[0]):
        x, y, z = _mul(rot, dirs[i])
        face, u, v, m = face_uv(x, y, z)
        if not footprint:
            k = texel_index(face, u, v, res)
            for c in range(3):
                acc[k, c] += power[i, c]
            acc[k, 3] += dw[i]
            continue
        ua, va = _extent2(_mul(rot, tan_a[i]), face, u, v, m)
        ub, vb = _extent2(_mul(rot, tan_b[i]), face, u, v, m)
        nx, x0, wx0, x1, wx1 = _split((u + 1.0) * half, min(np.sqrt(ua + ub) * half, 1.0))
        ny, y0, wy0, y1, wy1 = _split((v + 1.0) * half, min(np.sqrt(va + vb) * half, 1.0))
        boundary = nx * ny > 1
        for jx in range(nx):
            xx, wx = (x0, wx0) if jx == 0 else (x1, wx1)
            for jy in range(ny):
                yy, wy = (y0, wy0) if jy == 0 else (y1, wy1)
                uu, vv = xx / half - 1.0, yy / half - 1.0
                if abs(uu) <= 1.0 and abs(vv) <= 1.0:
                    k = texel_index(face, uu, vv, res)
                else:  # this part lies across a face edge: re-bin its direction
                    qx, qy, qz = face_point(face, uu, vv)
                    f2, u2, v2, _ = face_uv(qx, qy, qz)
                    k = texel_index(f2, u2, v2, res)
                w = wx * wy
                for c in range(3):
                    acc[k, c] += w * power[i, c]
                acc[k, 3] += w * dw[i]
                if boundary:
                    for c in range(3):
                        acc[k, 4 + c] += w * power[i, c]
                    acc[k, 7] += w * dw[i]


@njit(cache=True, error_model="numpy")
def _finish_bins(accs, area, out):
    """Sum the partial accumulators and normalise (module docstring): out (n, 3) radiance;
    returns the (n,) mask of texels no sample reached (their ``out`` is undefined)."""
    parts, n, _ = accs.shape
    empty = np.zeros(n, np.bool_)
    for k in range(n):
        a = np.zeros(8)
        for p in range(parts):
            for c in range(8):
                a[c] += accs[p, k, c]
        w, wb = a[3], a[7]
        if w <= 0.0:
            empty[k] = True
            continue
        rest = 1.0 - w / area[k]
        for c in range(3):
            band = a[4 + c] / wb if wb > 0.0 else a[c] / w
            out[k, c] = a[c] / area[k] + band * rest
    return empty


@lru_cache(maxsize=8)
def _texel_areas(res: int) -> np.ndarray:
    return cubemap.texel_solid_angles(res).reshape(-1)


@njit(cache=True, parallel=True, error_model="numpy")
def _bin_parallel(dirs, tan_a, tan_b, dw, power, rot, res, footprint, acc):
    """:func:`_bin` over ``acc.shape[0]`` slices of the samples at once, one accumulator each."""
    n = dirs.shape[0]
    parts = acc.shape[0]
    for p in prange(parts):
        lo = (n * p) // parts
        hi = (n * (p + 1)) // parts
        _bin(dirs[lo:hi], tan_a[lo:hi], tan_b[lo:hi], dw[lo:hi], power[lo:hi], rot, res, footprint, acc[p])


#: Flat cube texel index of directions (..., 3) (bake.cubemap.direction_to_index, numba).
direction_index = cubemap.direction_to_index


def rotation_y(deg: float) -> np.ndarray:
    """(3, 3) right-handed rotation by ``deg`` degrees about +Y (+X -> -Z at 90); exact at multiples of 90."""
    q, r = divmod(float(deg) % 360.0, 90.0)
    if r == 0.0:
        c, s = ((1, 0), (0, 1), (-1, 0), (0, -1))[int(q)]
    else:
        c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]], dtype=np.float64)


# ------------------------------------------------------------------ samples

def _factor(pixel_angle: float, resolution: int, size: int, max_footprint: float) -> tuple[int, int]:
    """(merge a, split s): split pixels of ``pixel_angle`` rad wider than 1 target texel in the
    worst case; merge a x a blocks (a | size) while that stays <= ``max_footprint`` texels."""
    h = 0.5 * _MAX_STRETCH * resolution * pixel_angle  # worst-case footprint in target texels
    if h > 1.0:
        return 1, int(np.ceil(h))
    a = 1
    while size % (2 * a) == 0 and 2 * a * h <= max_footprint:
        a *= 2
    return a, 1


def _merge(x: np.ndarray, a: int, axes: tuple[int, int]) -> np.ndarray:
    """Sum a x a blocks over two axes of x."""
    if a == 1:
        return x
    shape = list(x.shape)
    i, j = axes
    shape[j:j + 1] = [shape[j] // a, a]
    shape[i:i + 1] = [shape[i] // a, a]
    return x.reshape(shape).sum(axis=(i + 1, j + 2))


def _equirect_samples(img: np.ndarray, resolution: int, max_footprint: float):
    """Lat-long pixels -> (dirs, tangent_a, tangent_b, dw, power), split or merged (see _factor)."""
    h, w = img.shape[:2]
    a, s = _factor(max(np.pi / h, 2.0 * np.pi / w), resolution, np.gcd(h, w), max_footprint)
    t_fine = np.pi * np.arange(h + 1) / h
    dw_px = (2.0 * np.pi / w) * (np.cos(t_fine[:-1]) - np.cos(t_fine[1:]))
    hs, ws = h // a * s, w // a * s
    t_edges = np.pi * np.arange(hs + 1) / hs
    theta = 0.5 * (t_edges[:-1] + t_edges[1:])
    phi = 2.0 * np.pi * (np.arange(ws) + 0.5) / ws
    dth, dph = np.pi / hs, 2.0 * np.pi / ws
    st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
    sp, cp = np.sin(phi)[None, :], np.cos(phi)[None, :]

    def stack(*xyz):
        return np.stack(np.broadcast_arrays(*xyz), axis=-1).reshape(-1, 3)

    dirs = latlong_to_direction(theta[:, None], phi[None, :]).reshape(-1, 3)
    tan_a = stack(sp * ct * dth, -st * dth, -cp * ct * dth)
    tan_b = stack(cp * st * dph, np.zeros((1, 1)), sp * st * dph)
    dw_row = dph * (np.cos(t_edges[:-1]) - np.cos(t_edges[1:]))
    if s > 1:  # split pixels keep their radiance: power = radiance * exact sub-solid angle
        power = np.repeat(np.repeat(img.astype(np.float64), s, axis=0), s, axis=1) * dw_row[:, None, None]
    else:
        power = _merge(img.astype(np.float64) * dw_px[:, None, None], a, (0, 1))
    dw = np.broadcast_to(dw_row[:, None], (hs, ws)).reshape(-1)
    return dirs, tan_a, tan_b, dw, power.reshape(-1, 3)


def _cube_samples(faces: np.ndarray, resolution: int, max_footprint: float):
    """Cube texels -> (dirs, tangent_a, tangent_b, dw, power), split or merged (see _factor)."""
    n = faces.shape[1]
    a, s = _factor(2.0 / n, resolution, n, max_footprint)
    power = _merge(faces.astype(np.float64) * cubemap.texel_solid_angles(n)[..., None], a, (1, 2))
    ns = n // a * s
    c = (np.arange(ns) + 0.5) / ns * 2.0 - 1.0
    v, u = np.meshgrid(c, c, indexing="ij")
    bases = _FACE_BASES[:, None, None]
    p = u[None, ..., None] * bases[..., 0, :] + v[None, ..., None] * bases[..., 1, :] + bases[..., 2, :]
    norm = np.linalg.norm(p, axis=-1, keepdims=True)
    d = p / norm
    tans = []
    for k in (0, 1):  # d(d)/du * du and d(d)/dv * dv
        b = bases[..., k, :]
        tans.append(((b - d * np.sum(d * b, axis=-1, keepdims=True)) / norm * (2.0 / ns)).reshape(-1, 3))
    dw = cubemap.texel_solid_angles(ns)
    if s > 1:  # split texels share their power in proportion to the exact sub-solid angles
        parent = _merge(dw, s, (1, 2))
        power = np.repeat(np.repeat(power / parent[..., None], s, axis=1), s, axis=2) * dw[..., None]
    return d.reshape(-1, 3), tans[0], tans[1], dw.reshape(-1), power.reshape(-1, 3)


def source_samples(env: Environment, resolution: int = 32) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every source pixel (supersampled for a ``resolution`` target) as samples.

    Returns directions (M, 3) float64 unit, solid angles (M,) float64 sr
    (summing to 4 pi; lat-long: dphi (cos theta0 - cos theta1), cube: exact
    texel solid angles) and radiance (M, 3) float32.  Where the source is too
    coarse for a pixel's footprint to stay within one target texel under any
    rotation, a lat-long pixel is split into s x s sub-pixels and a cube
    texel into s x s, each with its exact sub-solid angle and the pixel's
    radiance.  (:class:`LightingSource` also merges pixels that are needlessly
    fine; this function never does.)
    """
    d, _, _, dw, power = _samples(env, resolution, 0.0)
    return d, dw, (power / dw[:, None]).astype(np.float32)


def _samples(env: Environment, resolution: int, max_footprint: float):
    if env.kind == "equirect":
        return _equirect_samples(env.data, int(resolution), max_footprint)
    return _cube_samples(env.data, int(resolution), max_footprint)


@dataclass(frozen=True, eq=False)
class LightingSource:
    """Precomputed samples of one environment, ready to rotate and bin many times.

    directions, tangent_a, tangent_b : (M, 3) float64 (unit; footprint edges, rad)
    solid_angles : (M,) float64 sr;  power : (M, 3) float64 radiance * sr
    resolution : the target resolution the samples were supersampled for
    """

    directions: np.ndarray
    tangent_a: np.ndarray
    tangent_b: np.ndarray
    solid_angles: np.ndarray
    power: np.ndarray
    resolution: int
    name: str = ""

    @classmethod
    def from_environment(cls, env: Environment, resolution: int = 32,
                         max_footprint: float = FAST_FOOTPRINT) -> "LightingSource":
        """Samples of ``env`` for a ``resolution`` target.

        Pixels wider than one target texel are split; finer ones are merged in
        exact a x a blocks (power and solid angle summed) while their worst-case
        footprint stays <= ``max_footprint`` target texels.  FAST_FOOTPRINT (1.0):
        park at 32 is 256 -> 128 per face, 98k samples, ~5 ms a rotation, power
        within 0.4%.  ACCURATE_FOOTPRINT (0.5): park unmerged, 393k samples,
        ~16 ms, power within 0.15%, a sun inside a texel gives it its power to 1e-9.
        """
        d, ta, tb, dw, power = _samples(env, int(resolution), float(max_footprint))
        return cls(d, ta, tb, dw, power, int(resolution), env.name)

    @classmethod
    def from_samples(cls, directions: np.ndarray, solid_angles: np.ndarray, radiance: np.ndarray,
                     resolution: int = 32, name: str = "") -> "LightingSource":
        """Samples without footprint shape: an isotropic footprint of area dw is assumed."""
        d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        dw = np.asarray(solid_angles, dtype=np.float64).reshape(-1)
        helper = np.where(np.abs(d[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
        ta = np.cross(d, helper)
        ta /= np.linalg.norm(ta, axis=1, keepdims=True)
        tb = np.cross(d, ta)
        side = np.sqrt(dw)[:, None]
        power = np.asarray(radiance, dtype=np.float64).reshape(-1, 3) * dw[:, None]
        return cls(d, ta * side, tb * side, dw, power, int(resolution), name)

    @cached_property
    def _tree(self):
        from scipy.spatial import cKDTree

        return cKDTree(self.directions)

    def total_power(self) -> np.ndarray:
        """Source power sum(L dw) per channel: (3,) float64."""
        return self.power.sum(axis=0)

    def cube(self, resolution: int | None = None, rotation: np.ndarray | None = None,
             footprint: bool = True) -> np.ndarray:
        """Texel-averaged radiance (6, R, R, 3) float64 of the rotated environment."""
        res = int(resolution or self.resolution)
        rot = np.eye(3) if rotation is None else np.ascontiguousarray(rotation, dtype=np.float64)
        parts = max(1, min(numba.get_num_threads() * 2, len(self.directions) // 4096))
        accs = np.zeros((parts, 6 * res * res, 8))
        _bin_parallel(self.directions, self.tangent_a, self.tangent_b, self.solid_angles, self.power, rot,
                      res, bool(footprint), accs)
        out = np.empty((6 * res * res, 3))
        empty = _finish_bins(accs, _texel_areas(res), out)
        if np.any(empty):
            centres = cubemap.texel_directions(res).reshape(-1, 3)[empty] @ rot  # back to the source frame
            _, j = self._tree.query(centres)
            out[empty] = self.power[j] / self.solid_angles[j, None]
        return out.reshape(6, res, res, 3)


Source = Environment | LightingSource | tuple[np.ndarray, np.ndarray, np.ndarray]


def lighting_cube(env_or_samples: Source, resolution: int = 32, rotation: np.ndarray | None = None,
                  *, footprint: bool = True) -> np.ndarray:
    """Lighting cube (6, R, R, 3) float64: texel-averaged radiance of the rotated environment.

    ``rotation`` (3, 3): light that came from d now comes from ``rotation @ d``.
    An Environment is converted on every call (with ACCURATE_FOOTPRINT), a
    ``source_samples`` tuple too; in interactive loops build a
    :class:`LightingSource` once (FAST_FOOTPRINT) and pass that.
    """
    if isinstance(env_or_samples, Environment):
        src = LightingSource.from_environment(env_or_samples, resolution, ACCURATE_FOOTPRINT)
    elif isinstance(env_or_samples, LightingSource):
        src = env_or_samples
    else:
        src = LightingSource.from_samples(*env_or_samples, resolution=resolution)
    return src.cube(resolution, rotation, footprint)


def cube_power(cube: np.ndarray) -> np.ndarray:
    """sum over texels of radiance * texel solid angle: (..., 6, R, R, 3) -> (..., 3)."""
    area = cubemap.texel_solid_angles(cube.shape[-2])
    return np.einsum("...fijc,fij->...c", cube, area)


# --------------------------------------------------------------- wavelets

def lighting_vector(cube: np.ndarray, basis: str = "haar") -> np.ndarray:
    """Lighting coefficients (6 R^2, 3) float64 of a lighting cube (6, R, R, 3) (bake.haar layout):
    Haar, or against the LeGall 5/3 basis functions of the transport (``basis="cdf53"``,
    bake.wavelet.lighting_coefficients)."""
    from translume.bake.wavelet import lighting_coefficients

    return lighting_coefficients(cube, basis)


def _importance(coeffs: np.ndarray, weights: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """(coefficients (n, C) float64, importance (n,)): sum over RGB of coeff^2, times ``weights``."""
    c = np.asarray(coeffs, dtype=np.float64).reshape(len(coeffs), -1)
    imp = np.einsum("ij,ij->i", c, c)
    if weights is not None:
        imp = imp * np.asarray(weights, dtype=np.float64).reshape(-1)
    return c, imp


def top_terms(coeffs: np.ndarray, L: int, weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Keep the ``L`` largest coefficients: indices (L,) int64 and values (L, 3).

    Importance = sum over RGB of coeff^2, times ``weights`` (n,) if given
    (a per-coefficient transport energy, e.g. the sum over vertices of T^2:
    Ng et al. 2003's transport-weighted selection).  Sorted by decreasing
    importance; ties go to the lower index, so the choice is deterministic.
    """
    c, imp = _importance(coeffs, weights)
    idx = _top_set(imp, L)
    idx = idx[np.lexsort((idx, -imp[idx]))]
    return idx, c[idx]


def _top_set(imp: np.ndarray, L: int) -> np.ndarray:
    """Ascending indices of the ``L`` largest ``imp``; at the threshold the lower indices
    (bake.spherical.top_k_select)."""
    n = min(max(int(L), 0), len(imp))
    if n == 0:
        return np.zeros(0, np.int64)
    if n == len(imp):
        return np.arange(n, dtype=np.int64)
    out = np.empty(n, np.int64)
    top_k_select(np.ascontiguousarray(imp, dtype=np.float64), n, out, False)
    return out


def top_terms_by_index(coeffs: np.ndarray, L: int, weights: np.ndarray | None = None) -> np.ndarray:
    """The indices of :func:`top_terms` (same set, same tie rule), ascending: (L,) int64."""
    return _top_set(_importance(coeffs, weights)[1], L)


# ------------------------------------------------------------- lookups

def sample_cube(cube: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Nearest-texel lookup: cube (6, R, R, C), directions (..., 3) -> (..., C)."""
    cube = np.asarray(cube)
    idx = direction_index(directions, cube.shape[1])
    return cube.reshape(-1, cube.shape[-1])[idx]


def roughness_to_exponent(roughness: float) -> float:
    """Phong exponent of a Beckmann-like roughness alpha: n = 2 / alpha^2 - 2 (Walter et al. 2007)."""
    a = max(float(roughness), 1e-3)
    return max(2.0 / (a * a) - 2.0, 0.0)


def prefiltered_cube(cube: np.ndarray, exponent: float | None = None, *, roughness: float | None = None,
                     resolution: int | None = None) -> np.ndarray:
    """Phong-lobe pre-convolved radiance for glossy specular: (6, R, R, 3) -> (6, R', R', 3).

    out(r) = sum_j L_j dw_j max(0, r.d_j)^n / sum_j dw_j max(0, r.d_j)^n, over
    input texels j, so a uniform map stays uniform.  Give ``exponent`` n or
    ``roughness`` (see :func:`roughness_to_exponent`).  Brute force: a
    (6R'^2 x 6R^2) weight matrix in blocks of 1024 rows; 32 -> 32 is 38M
    weights, about 0.5 s here; ``resolution=16`` is 4x cheaper.
    """
    if (exponent is None) == (roughness is None):
        raise ValueError("give exactly one of exponent and roughness")
    n = float(exponent) if exponent is not None else roughness_to_exponent(roughness)
    cube = np.asarray(cube, dtype=np.float64)
    r_in = cube.shape[1]
    r_out = int(resolution or r_in)
    d_in = cubemap.texel_directions(r_in).reshape(-1, 3)
    dw = cubemap.texel_solid_angles(r_in).reshape(-1)
    rad = cube.reshape(-1, cube.shape[-1])
    d_out = cubemap.texel_directions(r_out).reshape(-1, 3)
    out = np.empty((len(d_out), rad.shape[1]))
    for a in range(0, len(d_out), 1024):
        cos = np.clip(d_out[a:a + 1024] @ d_in.T, 0.0, None)
        wgt = np.power(cos, n) * dw
        out[a:a + 1024] = (wgt @ rad) / wgt.sum(axis=1, keepdims=True)
    return out.reshape(6, r_out, r_out, -1)


# ------------------------------------------------------------- benchmark

def benchmark_rotation(name: str = "park", resolution: int = 32, repeats: int = 30) -> dict[str, dict[str, float]]:
    """Time one rotation + binning of ``name`` (ms, wall clock) for both footprint settings.

    Not a test (timings depend on the machine's load); call by hand:
    ``python -m app.lighting``.
    """
    env = load_environment(name)
    out = {}
    for label, fp in (("fast", FAST_FOOTPRINT), ("accurate", ACCURATE_FOOTPRINT)):
        t0 = time.perf_counter()
        src = LightingSource.from_environment(env, resolution, fp)
        setup = time.perf_counter() - t0
        src.cube(resolution, rotation_y(1.0))  # compile / warm up
        times = []
        for k in range(repeats):
            t = time.perf_counter()
            src.cube(resolution, rotation_y(7.3 * k + 0.5))
            times.append(time.perf_counter() - t)
        ms = np.array(times) * 1e3
        out[label] = {"samples": float(len(src.solid_angles)), "setup_ms": setup * 1e3,
                      "median_ms": float(np.median(ms)), "min_ms": float(ms.min()), "max_ms": float(ms.max())}
    return out


# --- a check of cube maps read from files (assets/envmaps.py: the KTX orientation) --------------
def cube_seam_error(faces: np.ndarray) -> float:
    """Seam discontinuity of a cube map (6, N, N, C) in bake.cubemap's layout.

    Mean |log1p(Y_a) - log1p(Y_b)| (Y = channel mean) over all texel pairs
    that touch across the 12 cube edges, divided by the same mean over
    horizontally and vertically adjacent pairs inside faces.  About 1 for a
    continuous map; a wrongly oriented face gives several times more.
    """
    f = np.asarray(faces, dtype=np.float64)
    lum = np.log1p(np.maximum(f.mean(axis=-1), 0.0))
    a, b = _seam_pairs(lum.shape[1])
    seam = np.abs(lum.reshape(-1)[a] - lum.reshape(-1)[b]).mean()
    inner = 0.5 * (np.abs(np.diff(lum, axis=1)).mean() + np.abs(np.diff(lum, axis=2)).mean())
    return float(seam / max(inner, 1e-12))


@lru_cache(maxsize=8)
def _seam_pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Flat texel indices (a, b) of pairs adjacent across cube edges (each pair once)."""
    i = np.arange(n)
    z, e = np.zeros(n, int), np.full(n, n - 1)
    pa, pb = [], []
    for face in range(6):
        for r, c, dr, dc in ((z, i, -1, 0), (e, i, 1, 0), (i, z, 0, -1), (i, e, 0, 1)):
            u = (c + 0.5 + dc) / n * 2.0 - 1.0  # one texel beyond the border
            v = (r + 0.5 + dr) / n * 2.0 - 1.0
            pa.append((face * n + r) * n + c)
            pb.append(cubemap.direction_to_index(cubemap.uv_to_direction(face, u, v), n))
    a, b = np.concatenate(pa), np.concatenate(pb)
    keep = a < b
    return a[keep], b[keep]


# ------------------------------------------------------------------- OpenEXR


if __name__ == "__main__":
    for key, row in benchmark_rotation().items():
        print(key, ", ".join(f"{k} {v:.1f}" for k, v in row.items()))
