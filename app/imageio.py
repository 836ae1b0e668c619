"""Renders as images: the tone map, automatic exposure, and saving a render by its extension.

Every image here is a numpy array ``(H, W, 3)`` with row 0 at the *top* of the
picture (docs/design.md section 4).  Linear images are radiance in the environment
map's units (float32, unclipped, may exceed 1); 8-bit images are ``uint8`` sRGB.
An optional alpha plane ``(H, W)`` in ``[0, 1]`` is the object's coverage.

* ``tonemap``: scale by ``2**exposure_ev``, clip to ``[0, 1]``, sRGB OETF, round.
* ``auto_exposure``: the exposure that puts the bright parts just below white.
* ``save_image``: pick the format from the file extension (:data:`IMAGE_SUFFIXES`):
  ``.exr`` linear float, ``.png`` / ``.jpg`` / ``.tif`` tone-mapped 8-bit.

The files themselves are read and written by ``translume.assets.imageio`` (the one
image IO module: EXR, HDR, PNG, JPEG, TIFF): import readers and writers from there.
Failures a user can cause raise ``translume.errors.ImageError`` (a ``TranslumeError``) with a
one-line message.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from numba import njit, prange

import translume.bake  # noqa: F401  (before the kernels: numba's cache folder, bake.kernel_cache_dir)
from translume.assets.imageio import check_rgb, write_exr, write_jpeg, write_png, write_tiff
from translume.errors import ImageError

#: Output extensions save_image accepts, and what each holds.
IMAGE_SUFFIXES = {".exr": "linear float", ".png": "tone-mapped 8-bit", ".jpg": "tone-mapped 8-bit",
                  ".jpeg": "tone-mapped 8-bit", ".tif": "tone-mapped 8-bit", ".tiff": "tone-mapped 8-bit"}
#: Extensions whose format has an alpha channel.
ALPHA_SUFFIXES = (".exr", ".png", ".tif", ".tiff")

PathLike = str | os.PathLike


# ----------------------------------------------------------------------------- tone map


def srgb_oetf(linear: np.ndarray) -> np.ndarray:
    """sRGB opto-electronic transfer function (IEC 61966-2-1) on values in ``[0, 1]``."""
    x = np.asarray(linear, dtype=np.float64)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(np.maximum(x, 0.0031308), 1.0 / 2.4) - 0.055)


def tonemap_formula(rgb: np.ndarray, exposure_ev: float = 0.0) -> np.ndarray:
    """:func:`tonemap` evaluated by its formula in float64 numpy (the definition; slow)."""
    a = check_rgb(rgb, "rgb").astype(np.float64)
    scaled = np.nan_to_num(a * (2.0 ** float(exposure_ev)), nan=0.0, posinf=1.0, neginf=0.0)
    encoded = srgb_oetf(np.clip(scaled, 0.0, 1.0))
    return np.clip(np.rint(encoded * 255.0), 0, 255).astype(np.uint8)


_THRESHOLDS: list = []  # [thresholds, bucket starts], computed once


def byte_thresholds() -> np.ndarray:
    """(255,) float64: entry ``k - 1`` is the smallest scaled value ``s`` in ``[0, 1]`` whose
    byte ``round(255 * oetf(s))`` is at least ``k``, found by bisection over the float64
    values themselves (their bit patterns order like the values), so the byte of ``s`` is
    exactly the number of thresholds ``<= s``."""
    if _THRESHOLDS:
        return _THRESHOLDS[0]

    def byte(bits):
        x = bits.view(np.float64)
        return np.clip(np.rint(srgb_oetf(x) * 255.0), 0, 255)

    k = np.arange(1, 256, dtype=np.float64)
    lo = np.zeros(255, np.int64)                        # bits of 0.0: byte 0 < k
    hi = np.full(255, np.float64(1.0).view(np.int64))   # bits of 1.0: byte 255 >= k
    while np.any(hi - lo > 1):
        mid = lo + (hi - lo) // 2
        up = byte(mid) >= k
        hi = np.where(up, mid, hi)
        lo = np.where(up, lo, mid)
    t = hi.view(np.float64)
    _THRESHOLDS.extend((t, _bucket_starts(t)))
    return t


#: Buckets of the tone map's start table over [0, 1] (a power of two: s * BUCKETS is exact).
BUCKETS = 4096


def _bucket_starts(thresholds: np.ndarray) -> np.ndarray:
    """(BUCKETS + 1,) int64: the byte at the start ``b / BUCKETS`` of each bucket (the
    number of thresholds at or below it)."""
    return np.searchsorted(thresholds, np.arange(BUCKETS + 1) / BUCKETS, side="right").astype(np.int64)


@njit(cache=True, parallel=True, error_model="numpy")
def _tonemap_kernel(flat, mult, thresholds, starts, out):
    nb = starts.shape[0] - 1
    for i in prange(flat.shape[0]):
        s = np.float64(flat[i]) * mult
        if not s > 0.0:  # NaN (also 0 * inf), zero and below
            out[i] = 0
            continue
        k = starts[nb] if s >= 1.0 else starts[int(s * nb)]  # the byte at the bucket's start <= the byte of s
        while k < 255 and thresholds[k] <= s:              # then the thresholds up to s (a few at most)
            k += 1
        out[i] = k


def tonemap(rgb: np.ndarray, exposure_ev: float = 0.0) -> np.ndarray:
    """Linear radiance to display sRGB bytes: ``round(255 * oetf(clip(rgb * 2**EV, 0, 1)))``.

    Monotone non-decreasing in every input value and in ``exposure_ev``.  NaN
    maps to 0 and +inf to 255.  Evaluated by counting the byte thresholds at or below
    each scaled value (:func:`byte_thresholds`; a numba kernel starts from the byte at
    the value's bucket of :data:`BUCKETS`): the same bytes as the formula
    (:func:`tonemap_formula`, checked by the tests), several times faster.

    Args:
        rgb: ``(H, W, 3)`` linear image (any float dtype).
        exposure_ev: exposure in stops; +1 doubles the brightness before clipping.

    Returns:
        ``(H, W, 3)`` uint8 image.
    """
    a = check_rgb(rgb, "rgb")
    if a.dtype not in (np.float32, np.float64):
        a = a.astype(np.float64)
    flat = np.ascontiguousarray(a).reshape(-1)
    out = np.empty(flat.shape[0], np.uint8)
    t = byte_thresholds()
    _tonemap_kernel(flat, np.float64(2.0 ** float(exposure_ev)), t, _THRESHOLDS[1], out)
    return out.reshape(a.shape)


def alpha_to_uint8(alpha: np.ndarray) -> np.ndarray:
    """Coverage in ``[0, 1]`` (NaN as 0) to 8-bit alpha, rounded."""
    a = np.nan_to_num(np.asarray(alpha, dtype=np.float64), nan=0.0, posinf=1.0, neginf=0.0)
    return np.clip(np.rint(a * 255.0), 0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------- dispatch


def auto_exposure(linear_rgb: np.ndarray, percentile: float = 98.0, target: float = 0.85) -> float:
    """Exposure (stops) that maps the ``percentile``-th luminance of ``linear_rgb`` to ``target``.

    ``linear_rgb`` is any (..., 3) array of linear radiance (an image or per-vertex
    values).  Non-finite and non-positive luminances are ignored; with nothing left the
    exposure is 0.  The result is clamped to [-24, 24] stops.
    """
    a = np.asarray(linear_rgb, dtype=np.float64).reshape(-1, 3)
    lum = a @ np.array([0.2126, 0.7152, 0.0722])
    lum = lum[np.isfinite(lum) & (lum > 0)]
    if lum.size == 0:
        return 0.0
    ref = float(np.percentile(lum, percentile))
    if not ref > 0:
        return 0.0
    return float(np.clip(np.log2(target / ref), -24.0, 24.0))


def unpremultiply(rgb: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Premultiplied colour to straight colour: ``rgb / alpha`` where alpha > 0, else 0."""
    a = np.asarray(alpha, dtype=np.float64)[..., None]
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(a > 0, np.asarray(rgb, dtype=np.float64) / np.where(a > 0, a, 1.0), 0.0)
    return out.astype(np.float32)


def check_image_path(path: PathLike, alpha: bool = False) -> str:
    """The lower-case extension of an output image, checked (ImageError otherwise)."""
    suffix = Path(path).suffix.lower()
    if suffix not in IMAGE_SUFFIXES:
        raise ImageError(f"unsupported image extension {suffix or '(none)'!r} for {path}: use "
                     f"{', '.join(IMAGE_SUFFIXES)}")
    if alpha and suffix not in ALPHA_SUFFIXES:
        raise ImageError(f"{path}: JPEG has no alpha channel; use .png, .tif or .exr with --alpha")
    return suffix


def save_image(path: PathLike, linear_rgb: np.ndarray, exposure_ev: float = 0.0,
               alpha: np.ndarray | None = None) -> None:
    """Save a linear render: ``.exr`` as linear float32, ``.png``/``.jpg``/``.tif`` tone-mapped.

    Args:
        path: output file; its (case-insensitive) extension picks the format.
        linear_rgb: ``(H, W, 3)`` linear radiance, row 0 = top; premultiplied by
            ``alpha`` when one is given (as the renderer produces it).
        exposure_ev: exposure in stops, used for the 8-bit formats only (EXR stays linear).
        alpha: optional ``(H, W)`` coverage in ``[0, 1]``: EXR gets channel ``A`` with the
            premultiplied colour; PNG and TIFF get 8-bit straight alpha (the colour
            divided by the coverage before the tone map); JPEG refuses it.

    Raises:
        ImageError: unsupported extension or the file could not be written.
    """
    suffix = check_image_path(path, alpha is not None)
    if suffix == ".exr":
        write_exr(path, linear_rgb, alpha)
        return
    if alpha is not None:
        rgb8 = tonemap(unpremultiply(linear_rgb, alpha), exposure_ev)
        a8 = alpha_to_uint8(alpha)
    else:
        rgb8, a8 = tonemap(linear_rgb, exposure_ev), None
    if suffix == ".png":
        write_png(path, rgb8, a8)
    elif suffix in (".jpg", ".jpeg"):
        write_jpeg(path, rgb8)
    else:
        write_tiff(path, rgb8, a8)


__all__ = ["ALPHA_SUFFIXES", "IMAGE_SUFFIXES", "alpha_to_uint8", "auto_exposure", "check_image_path", "save_image",
           "srgb_oetf", "tonemap", "unpremultiply"]
