"""Image files: linear EXR (float32), tone-mapped 8-bit PNG / JPEG / TIFF, and the tone map.

Every image here is a numpy array ``(H, W, 3)`` with row 0 at the *top* of the
picture (DESIGN.md section 4).  Linear images are radiance in the environment
map's units (float32, unclipped, may exceed 1); 8-bit images are ``uint8`` sRGB.
An optional alpha plane ``(H, W)`` in ``[0, 1]`` is the object's coverage.

* ``write_exr`` / ``read_exr``: OpenEXR 3.x Python API, channels ``R, G, B`` (and
  ``A`` with an alpha plane; colour premultiplied by it, as OpenEXR defines) of pixel
  type FLOAT, lossless ZIP compression, so a round trip is bit-exact.
* ``tonemap``: scale by ``2**exposure_ev``, clip to ``[0, 1]``, sRGB OETF, round.
* ``write_png`` / ``read_png``: Pillow; 8-bit RGB or RGBA (straight alpha), with an
  ``sRGB`` chunk (rendering intent perceptual) and the matching ``gAMA``.
* ``write_jpeg`` / ``write_tiff``: Pillow, 8-bit sRGB (JPEG quality
  :data:`JPEG_QUALITY`, no alpha; TIFF RGB or RGBA, lossless).
* ``save_image``: pick the format from the file extension (:data:`IMAGE_SUFFIXES`).

Failures a user can cause (missing file, bad extension, damaged PNG) raise
``bake.errors.TranslumeError`` with a one-line message.
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np

from translume.errors import TranslumeError

#: The eight bytes every PNG file starts with.
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: zlib level for PNG image data (6 = zlib's default speed/size trade-off).
PNG_ZLIB_LEVEL = 6
#: JPEG quality (Pillow's 1-95 scale).
JPEG_QUALITY = 92
#: Output extensions save_image accepts, and what each holds.
IMAGE_SUFFIXES = {".exr": "linear float", ".png": "tone-mapped 8-bit", ".jpg": "tone-mapped 8-bit",
                  ".jpeg": "tone-mapped 8-bit", ".tif": "tone-mapped 8-bit", ".tiff": "tone-mapped 8-bit"}
#: Extensions whose format has an alpha channel.
ALPHA_SUFFIXES = (".exr", ".png", ".tif", ".tiff")
#: gAMA value written with the sRGB chunk (1/2.2 in units of 1e-5, what the PNG spec asks).
_SRGB_GAMA = 45455

PathLike = str | os.PathLike


def _check_rgb(rgb: np.ndarray, what: str) -> np.ndarray:
    a = np.asarray(rgb)
    if a.ndim != 3 or a.shape[2] != 3 or a.shape[0] < 1 or a.shape[1] < 1:
        raise ValueError(f"{what} must be an (H, W, 3) array, got shape {a.shape}")
    return a


def _check_alpha(alpha, shape: tuple[int, ...]) -> np.ndarray | None:
    if alpha is None:
        return None
    a = np.asarray(alpha)
    if a.shape != tuple(shape[:2]):
        raise ValueError(f"alpha must be an (H, W) array matching the image {shape[:2]}, got {a.shape}")
    return a


# ----------------------------------------------------------------------------- EXR


def write_exr(path: PathLike, rgb: np.ndarray, alpha: np.ndarray | None = None) -> None:
    """Write a linear image as an OpenEXR file with float32 ``R, G, B`` (and ``A``) channels.

    Args:
        path: output file (overwritten).
        rgb: ``(H, W, 3)`` linear radiance, row 0 = top; converted to float32. With
            ``alpha`` it is premultiplied (the colour of a pixel half covered is half the
            object's), which is what OpenEXR readers expect.
        alpha: optional ``(H, W)`` coverage in ``[0, 1]``, written as channel ``A``.

    Raises:
        TranslumeError: the file could not be written.
    """
    import OpenEXR

    a = _check_rgb(rgb, "rgb").astype(np.float32, copy=False)
    cov = _check_alpha(alpha, a.shape)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    channels = {name: np.ascontiguousarray(a[:, :, i]) for i, name in enumerate("RGB")}
    if cov is not None:
        channels["A"] = np.ascontiguousarray(cov, dtype=np.float32)
    try:
        with OpenEXR.File(header, channels) as exr:
            exr.write(str(path))
    except Exception as exc:  # OpenEXR raises RuntimeError / OSError with multi-line text
        raise TranslumeError(f"cannot write EXR {path}: {_one_line(exc)}") from None


def read_exr(path: PathLike, *, alpha: bool = False):
    """Read the ``R, G, B`` channels of an OpenEXR file.

    HALF and FLOAT channels are returned as float32; a luminance-only file
    (single ``Y`` channel) is replicated into three channels.

    Returns:
        ``(H, W, 3)`` float32 linear image, row 0 = top (OpenEXR's first scan line);
        with ``alpha=True`` the pair ``(rgb, a)``, ``a`` the ``(H, W)`` channel ``A``
        (ones when the file has none).

    Raises:
        TranslumeError: missing or unreadable file, or no RGB/Y channels.
    """
    import OpenEXR

    if not Path(path).is_file():
        raise TranslumeError(f"EXR file not found: {path}")
    try:
        with OpenEXR.File(str(path), separate_channels=True) as exr:
            channels = {name: ch.pixels for name, ch in exr.channels().items()}
    except Exception as exc:
        raise TranslumeError(f"cannot read EXR {path}: {_one_line(exc)}") from None
    if all(name in channels for name in "RGB"):
        planes = [channels[name] for name in "RGB"]
    elif "Y" in channels:
        planes = [channels["Y"]] * 3
    else:
        raise TranslumeError(f"EXR {path} has no R, G, B (or Y) channels: {sorted(channels)}")
    rgb = np.stack([np.asarray(p, dtype=np.float32) for p in planes], axis=-1)
    if not alpha:
        return rgb
    a = channels.get("A")
    a = np.ones(rgb.shape[:2], np.float32) if a is None else np.asarray(a, dtype=np.float32)
    return rgb, a


# ----------------------------------------------------------------------------- tone map


def srgb_oetf(linear: np.ndarray) -> np.ndarray:
    """sRGB opto-electronic transfer function (IEC 61966-2-1) on values in ``[0, 1]``."""
    x = np.asarray(linear, dtype=np.float64)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(np.maximum(x, 0.0031308), 1.0 / 2.4) - 0.055)


def tonemap(rgb: np.ndarray, exposure_ev: float = 0.0) -> np.ndarray:
    """Linear radiance to display sRGB bytes: ``round(255 * oetf(clip(rgb * 2**EV, 0, 1)))``.

    Monotone non-decreasing in every input value and in ``exposure_ev``.  NaN
    maps to 0 and +inf to 255.

    Args:
        rgb: ``(H, W, 3)`` linear image (any float dtype).
        exposure_ev: exposure in stops; +1 doubles the brightness before clipping.

    Returns:
        ``(H, W, 3)`` uint8 image.
    """
    a = _check_rgb(rgb, "rgb").astype(np.float64)
    scaled = np.nan_to_num(a * (2.0 ** float(exposure_ev)), nan=0.0, posinf=1.0, neginf=0.0)
    encoded = srgb_oetf(np.clip(scaled, 0.0, 1.0))
    return np.clip(np.rint(encoded * 255.0), 0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------- 8-bit files (Pillow)


def _pillow_image(rgb_uint8: np.ndarray, alpha_uint8: np.ndarray | None = None):
    from PIL import Image

    a = _check_rgb(rgb_uint8, "rgb_uint8")
    if a.dtype != np.uint8:
        raise ValueError(f"8-bit image data must be uint8, got {a.dtype}; use tonemap() for linear images")
    if alpha_uint8 is None:
        return Image.fromarray(np.ascontiguousarray(a), "RGB")
    cov = _check_alpha(alpha_uint8, a.shape)
    if cov.dtype != np.uint8:
        raise ValueError(f"8-bit alpha must be uint8, got {cov.dtype}")
    return Image.fromarray(np.ascontiguousarray(np.dstack([a, cov])), "RGBA")


def _srgb_chunks():
    """PNG ancillary chunks that declare sRGB: ``sRGB`` (intent 0, perceptual) and ``gAMA``."""
    from PIL.PngImagePlugin import PngInfo

    info = PngInfo()
    info.add(b"sRGB", b"\x00")
    info.add(b"gAMA", _SRGB_GAMA.to_bytes(4, "big"))
    return info


def _srgb_icc() -> bytes | None:
    """An sRGB ICC profile for JPEG and TIFF (None when Pillow lacks littleCMS)."""
    try:
        from PIL import ImageCms

        return ImageCms.ImageCmsProfile(ImageCms.createProfile("sRGB")).tobytes()
    except Exception:  # ImageCms is optional in Pillow builds
        return None


def alpha_to_uint8(alpha: np.ndarray) -> np.ndarray:
    """Coverage in ``[0, 1]`` (NaN as 0) to 8-bit alpha, rounded."""
    a = np.nan_to_num(np.asarray(alpha, dtype=np.float64), nan=0.0, posinf=1.0, neginf=0.0)
    return np.clip(np.rint(a * 255.0), 0, 255).astype(np.uint8)


def encode_png(rgb_uint8: np.ndarray, alpha_uint8: np.ndarray | None = None) -> bytes:
    """PNG file bytes for an ``(H, W, 3)`` uint8 sRGB image (8-bit RGB, or RGBA with an
    ``(H, W)`` uint8 straight alpha), with the ``sRGB`` and ``gAMA`` chunks."""
    im = _pillow_image(rgb_uint8, alpha_uint8)
    buf = io.BytesIO()
    im.save(buf, "PNG", pnginfo=_srgb_chunks(), compress_level=PNG_ZLIB_LEVEL)
    return buf.getvalue()


def _write(path: PathLike, data: bytes, kind: str) -> None:
    try:
        Path(path).write_bytes(data)
    except OSError as exc:
        raise TranslumeError(f"cannot write {kind} {path}: {exc.strerror or exc}") from None


def write_png(path: PathLike, rgb_uint8: np.ndarray, alpha_uint8: np.ndarray | None = None) -> None:
    """Write an ``(H, W, 3)`` uint8 sRGB image (row 0 = top) as an 8-bit RGB PNG (RGBA with
    ``alpha_uint8``), tagged sRGB.

    Raises:
        TranslumeError: the file could not be written.
    """
    _write(path, encode_png(rgb_uint8, alpha_uint8), "PNG")


def write_jpeg(path: PathLike, rgb_uint8: np.ndarray) -> None:
    """Write an ``(H, W, 3)`` uint8 sRGB image as a JPEG (quality :data:`JPEG_QUALITY`)."""
    buf = io.BytesIO()
    icc = _srgb_icc()
    _pillow_image(rgb_uint8).save(buf, "JPEG", quality=JPEG_QUALITY, **({"icc_profile": icc} if icc else {}))
    _write(path, buf.getvalue(), "JPEG")


def write_tiff(path: PathLike, rgb_uint8: np.ndarray, alpha_uint8: np.ndarray | None = None) -> None:
    """Write an 8-bit sRGB TIFF (RGB, or RGBA with unassociated alpha), LZW-compressed."""
    buf = io.BytesIO()
    icc = _srgb_icc()
    _pillow_image(rgb_uint8, alpha_uint8).save(buf, "TIFF", compression="tiff_lzw",
                                               **({"icc_profile": icc} if icc else {}))
    _write(path, buf.getvalue(), "TIFF")


def decode_image(data: bytes, name: str = "<bytes>", *, alpha: bool = False):
    """Decode 8-bit image bytes (PNG, JPEG, TIFF, ...) through Pillow.

    Returns ``(H, W, 3)`` uint8, or with ``alpha=True`` the pair ``(rgb, a)`` with ``a``
    the ``(H, W)`` uint8 alpha (255 where the file has none). A PNG's chunk checksums are
    verified first; a damaged or foreign file raises ``TranslumeError``.
    """
    from PIL import Image, UnidentifiedImageError

    is_png = data.startswith(PNG_SIGNATURE)
    try:
        if is_png:
            with Image.open(io.BytesIO(data)) as probe:
                probe.verify()  # every chunk's CRC, IDAT included
        with Image.open(io.BytesIO(data)) as im:
            im.load()
            rgba = np.asarray(im.convert("RGBA"))
    except UnidentifiedImageError:
        raise TranslumeError(f"PNG {name} is corrupt" if is_png else f"{name} is not an image file Pillow can read") from None
    except Exception as exc:  # Pillow raises SyntaxError / OSError / ValueError on damage
        raise TranslumeError(f"{'PNG ' if is_png else ''}{name} is corrupt or truncated: {_one_line(exc)}") from None
    rgb = np.ascontiguousarray(rgba[:, :, :3])
    return (rgb, np.ascontiguousarray(rgba[:, :, 3])) if alpha else rgb


def decode_png(data: bytes, name: str = "<bytes>", *, alpha: bool = False):
    """Decode PNG bytes: ``(H, W, 3)`` uint8 (see :func:`decode_image`)."""
    if not data.startswith(PNG_SIGNATURE):
        raise TranslumeError(f"{name} is not a PNG file")
    return decode_image(data, name, alpha=alpha)


def read_png(path: PathLike, *, alpha: bool = False):
    """Read a PNG: ``(H, W, 3)`` uint8, row 0 = top (with ``alpha=True``: ``(rgb, a)``).

    Raises:
        TranslumeError: missing file or a damaged PNG.
    """
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise TranslumeError(f"cannot read PNG {path}: {exc.strerror or exc}") from None
    return decode_png(data, str(path), alpha=alpha)


def read_image(path: PathLike, *, alpha: bool = False):
    """Read any 8-bit image Pillow knows (PNG, JPEG, TIFF): as :func:`decode_image`."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise TranslumeError(f"cannot read image {path}: {exc.strerror or exc}") from None
    return decode_image(data, str(path), alpha=alpha)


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
    """The lower-case extension of an output image, checked (TranslumeError otherwise)."""
    suffix = Path(path).suffix.lower()
    if suffix not in IMAGE_SUFFIXES:
        raise TranslumeError(f"unsupported image extension {suffix or '(none)'!r} for {path}: use "
                             f"{', '.join(IMAGE_SUFFIXES)}")
    if alpha and suffix not in ALPHA_SUFFIXES:
        raise TranslumeError(f"{path}: JPEG has no alpha channel; use .png, .tif or .exr with --alpha")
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
        TranslumeError: unsupported extension or the file could not be written.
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


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


__all__ = ["IMAGE_SUFFIXES", "alpha_to_uint8", "check_image_path", "decode_image", "decode_png", "encode_png",
           "read_exr", "read_image", "read_png", "save_image", "srgb_oetf", "tonemap", "unpremultiply",
           "write_exr", "write_jpeg", "write_png", "write_tiff"]
