"""``translume compare A.exr B.exr``: how far an image A is from a reference B, over the object.

Metrics (``compare_images``; luminance is Rec. 709, ``Y = 0.2126 R + 0.7152 G + 0.0722 B``):

* **mean error**: ``mean Y(A) / mean Y(B) - 1`` over the region (signed; +0.05 is A 5%
  too bright).  Monte Carlo noise of B averages out here, so it needs no blur.
* **relative MAE**: ``sum |Y(A') - Y(B')| / sum Y(B')`` over the region, where ``'`` is a
  small Gaussian blur (``blur`` pixels, default 1) that takes the per-pixel noise of a
  path-traced reference down before the differences are taken.  The blur is normalised
  within the mask (``blur(Y m) / blur(m)``), so no background leaks into the object.
  The unblurred value is reported too.
* **channel ratios**: ``mean A_c / mean B_c`` for R, G, B, and the **colour error**
  ``max_c |ratio_c / (mean Y(A) / mean Y(B)) - 1|``: how much one channel is off beyond
  the overall brightness.

The region is the mask (``--mask``, as ``translume reference --mask`` writes it; the whole
image without one) eroded by ``erode`` pixels (default 1), because pixels along the
silhouette are partly background in one renderer and not in the other.

The noise of a reference itself: compare two references that differ only in ``--seed``;
the mean error is then the noise of the mean (about sqrt(2) times that of either).

The false-colour image (``--png``) shows the blurred signed difference
``(Y(A') - Y(B')) / mean Y(B)`` over the region: red where A is brighter, blue where it is
darker, white where they agree, saturated at +-``scale`` (default 0.25); outside the
region the reference is drawn in dim grey.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from translume.errors import TranslumeError

LUMINANCE = np.array([0.2126, 0.7152, 0.0722])
DEFAULT_BLUR = 1.0
DEFAULT_ERODE = 1
DEFAULT_SCALE = 0.25


def luminance(rgb: np.ndarray) -> np.ndarray:
    """Rec. 709 luminance (..., 3) -> (...) float64."""
    return np.asarray(rgb, np.float64) @ LUMINANCE


def _masked_blur(y: np.ndarray, mask: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur of ``y`` normalised inside ``mask`` (values outside stay unused)."""
    if sigma <= 0:
        return y.copy()
    from scipy.ndimage import gaussian_filter

    m = mask.astype(np.float64)
    num = gaussian_filter(y * m, sigma, mode="constant")
    den = gaussian_filter(m, sigma, mode="constant")
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 1e-12, num / den, 0.0)


def _region(mask: np.ndarray | None, shape: tuple[int, int], erode: int) -> np.ndarray:
    if mask is None:
        return np.ones(shape, bool)
    m = np.asarray(mask, bool)
    if m.shape != shape:
        raise TranslumeError(f"the mask is {m.shape[1]}x{m.shape[0]}, the images {shape[1]}x{shape[0]}")
    if erode > 0:
        from scipy.ndimage import binary_erosion

        m = binary_erosion(m, iterations=int(erode), border_value=0)
    return m


def _check_pair(a, b) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    for name, x in (("A", a), ("B", b)):
        if x.ndim != 3 or x.shape[2] < 3:
            raise TranslumeError(f"image {name} must be (H, W, 3), got shape {x.shape}")
    a, b = a[..., :3], b[..., :3]
    if a.shape != b.shape:
        raise TranslumeError(f"the images differ in size: A is {a.shape[1]}x{a.shape[0]}, "
                             f"B is {b.shape[1]}x{b.shape[0]}")
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        raise TranslumeError("the images hold NaN or infinite values")
    return a, b


def compare_images(a, b, mask=None, *, blur: float = DEFAULT_BLUR, erode: int = DEFAULT_ERODE) -> dict:
    """Metrics of image ``a`` against the reference ``b`` over ``mask`` (see the module docstring).

    a, b : (H, W, 3) linear images; mask: (H, W) bool or None (whole image).
    Returns a dict: ``pixels``, ``mean_error``, ``mae``, ``mae_unblurred``, ``channel_ratios``
    (3), ``colour_error``, ``mean_rgb_a``/``mean_rgb_b`` (3), ``mean_luminance_a``/``_b``,
    ``blur``, ``erode``.  TranslumeError (one line) for mismatched sizes, an empty region or
    a black reference.
    """
    a, b = _check_pair(a, b)
    if not (np.isfinite(blur) and blur >= 0):
        raise TranslumeError(f"--blur must be a finite number >= 0, got {blur}")
    if int(erode) != erode or erode < 0:
        raise TranslumeError(f"--erode must be an integer >= 0, got {erode}")
    full = None if mask is None else np.asarray(mask, bool)
    region = _region(full, a.shape[:2], int(erode))
    if not region.any():
        raise TranslumeError("the mask (after erosion) holds no pixels: nothing to compare"
                             + (" (try --erode 0)" if erode else ""))
    src = region if full is None else full
    ya, yb = luminance(a), luminance(b)
    ma, mb = a[region].mean(axis=0), b[region].mean(axis=0)
    la, lb = float(ya[region].mean()), float(yb[region].mean())
    if not lb > 0:
        raise TranslumeError("the reference B is black (or negative) over the region: no relative error")
    ba, bb = _masked_blur(ya, src, blur), _masked_blur(yb, src, blur)
    mae = float(np.abs(ba - bb)[region].sum() / bb[region].sum())
    mae0 = float(np.abs(ya - yb)[region].sum() / yb[region].sum())
    ratio = la / lb
    with np.errstate(invalid="ignore", divide="ignore"):
        ch = np.where(mb > 0, ma / np.where(mb > 0, mb, 1.0), np.nan)
    colour = float(np.nanmax(np.abs(ch / ratio - 1.0))) if ratio > 0 and np.isfinite(ch).any() else float("nan")
    return {"pixels": int(region.sum()), "mean_error": ratio - 1.0, "mae": mae, "mae_unblurred": mae0,
            "channel_ratios": [float(x) for x in ch], "colour_error": colour,
            "mean_rgb_a": [float(x) for x in ma], "mean_rgb_b": [float(x) for x in mb],
            "mean_luminance_a": la, "mean_luminance_b": lb, "blur": float(blur), "erode": int(erode)}


def difference_image(a, b, mask=None, *, blur: float = DEFAULT_BLUR, erode: int = DEFAULT_ERODE,
                     scale: float = DEFAULT_SCALE) -> np.ndarray:
    """False-colour (H, W, 3) uint8 of the blurred signed relative difference (module docstring)."""
    a, b = _check_pair(a, b)
    if not (np.isfinite(scale) and scale > 0):
        raise TranslumeError(f"--scale must be a number > 0, got {scale}")
    full = None if mask is None else np.asarray(mask, bool)
    region = _region(full, a.shape[:2], int(erode))
    src = region if full is None else full
    ya, yb = luminance(a), luminance(b)
    lb = float(yb[region].mean()) if region.any() else 0.0
    if not lb > 0:
        raise TranslumeError("the reference B is black (or negative) over the region: no relative error")
    d = (_masked_blur(ya, src, blur) - _masked_blur(yb, src, blur)) / lb
    t = np.clip(d / scale, -1.0, 1.0)[..., None]
    white = np.ones(3)
    red, blue = np.array([0.85, 0.1, 0.1]), np.array([0.1, 0.25, 0.85])
    col = np.where(t >= 0, white + t * (red - white), white - t * (blue - white))
    grey = np.clip(yb / (2.0 * max(float(np.percentile(yb, 99)), 1e-30)), 0.0, 0.5)
    out = np.where(region[..., None], col, np.repeat(grey[..., None], 3, axis=-1))
    return np.round(np.clip(out, 0.0, 1.0) * 255.0).astype(np.uint8)


# ----------------------------------------------------------------- command line

def _read_linear(path: str, what: str) -> np.ndarray:
    from translume.assets.imageio import read_exr

    p = Path(path)
    if p.suffix.lower() != ".exr":
        raise TranslumeError(f"{what} must be a linear .exr image (a PNG is tone-mapped), got {path!r}")
    return read_exr(p)


def cmd_compare(ns: argparse.Namespace) -> int:
    """``translume compare``: print the metrics (and write the difference image)."""
    from translume.app.reference import read_mask

    if ns.png is not None:
        out = Path(ns.png)
        if out.suffix.lower() != ".png":
            raise TranslumeError(f"--png must end in .png, got {ns.png!r}")
        if not out.parent.exists():
            raise TranslumeError(f"output folder {str(out.parent)!r} does not exist")
    a = _read_linear(ns.a, "A")
    b = _read_linear(ns.b, "B")
    mask = read_mask(ns.mask) if ns.mask is not None else None
    res = compare_images(a, b, mask, blur=ns.blur, erode=ns.erode)
    if ns.png is not None:
        from translume.assets.imageio import write_png

        write_png(ns.png, difference_image(a, b, mask, blur=ns.blur, erode=ns.erode, scale=ns.scale))
    if ns.json:
        print(json.dumps({"a": ns.a, "b": ns.b, "mask": ns.mask, "png": ns.png, **res}))
        return 0
    where = f"mask {ns.mask}, eroded {res['erode']} px" if ns.mask else "the whole image (no --mask)"
    r = res["channel_ratios"]
    print(f"{ns.a} against the reference {ns.b}: {res['pixels']} pixels ({where})\n"
          f"  mean luminance  A {res['mean_luminance_a']:.6g}  B {res['mean_luminance_b']:.6g}  "
          f"error {100 * res['mean_error']:+.2f}%\n"
          f"  relative MAE    {100 * res['mae']:.2f}% after a {res['blur']:g} px blur "
          f"({100 * res['mae_unblurred']:.2f}% unblurred)\n"
          f"  channel ratios  R {r[0]:.4f}  G {r[1]:.4f}  B {r[2]:.4f}  "
          f"(colour error {100 * res['colour_error']:.2f}%)"
          + (f"\n  difference image {ns.png} (red: A brighter, blue: darker, full at +-{100 * ns.scale:g}%)"
             if ns.png else ""))
    return 0


__all__ = ["cmd_compare", "compare_images", "difference_image", "luminance"]
