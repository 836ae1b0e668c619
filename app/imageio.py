"""Image files: linear EXR (float32), tone-mapped 8-bit PNG, and the tone map between them.

Every image here is a numpy array ``(H, W, 3)`` with row 0 at the *top* of the
picture (DESIGN.md section 4).  Linear images are radiance in the environment
map's units (float32, unclipped, may exceed 1); PNG images are ``uint8`` sRGB.

* ``write_exr`` / ``read_exr``: OpenEXR 3.x Python API, channels ``R, G, B`` of
  pixel type FLOAT, lossless ZIP compression, so a round trip is bit-exact.
* ``tonemap``: scale by ``2**exposure_ev``, clip to ``[0, 1]``, sRGB OETF, round.
* ``write_png`` / ``read_png``: a minimal PNG codec on ``zlib`` + ``struct``
  (8-bit RGB, non-interlaced, filter type 0 on every row).  ``read_png`` reads
  exactly what ``write_png`` writes (plus filter 0 files from other writers).
* ``save_image``: pick the format from the file extension.

Failures a user can cause (missing file, bad extension, foreign PNG) raise
``bake.errors.TranslumeError`` with a one-line message.
"""

from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path

import numpy as np

from bake.errors import TranslumeError

#: The eight bytes every PNG file starts with.
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: zlib level for PNG image data (6 = zlib's default speed/size trade-off).
PNG_ZLIB_LEVEL = 6

PathLike = str | os.PathLike


def _check_rgb(rgb: np.ndarray, what: str) -> np.ndarray:
    a = np.asarray(rgb)
    if a.ndim != 3 or a.shape[2] != 3 or a.shape[0] < 1 or a.shape[1] < 1:
        raise ValueError(f"{what} must be an (H, W, 3) array, got shape {a.shape}")
    return a


# ----------------------------------------------------------------------------- EXR


def write_exr(path: PathLike, rgb: np.ndarray) -> None:
    """Write a linear image as an OpenEXR file with float32 ``R, G, B`` channels.

    Args:
        path: output file (overwritten).
        rgb: ``(H, W, 3)`` linear radiance, row 0 = top; converted to float32.

    Raises:
        TranslumeError: the file could not be written.
    """
    import OpenEXR

    a = _check_rgb(rgb, "rgb").astype(np.float32, copy=False)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    channels = {name: np.ascontiguousarray(a[:, :, i]) for i, name in enumerate("RGB")}
    try:
        with OpenEXR.File(header, channels) as exr:
            exr.write(str(path))
    except Exception as exc:  # OpenEXR raises RuntimeError / OSError with multi-line text
        raise TranslumeError(f"cannot write EXR {path}: {_one_line(exc)}") from None


def read_exr(path: PathLike) -> np.ndarray:
    """Read the ``R, G, B`` channels of an OpenEXR file.

    HALF and FLOAT channels are returned as float32; a luminance-only file
    (single ``Y`` channel) is replicated into three channels.

    Returns:
        ``(H, W, 3)`` float32 linear image, row 0 = top (OpenEXR's first scan line).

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
    return np.stack([np.asarray(p, dtype=np.float32) for p in planes], axis=-1)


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


# ----------------------------------------------------------------------------- PNG


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    crc = zlib.crc32(kind + data) & 0xFFFFFFFF
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", crc)


def encode_png(rgb_uint8: np.ndarray) -> bytes:
    """PNG file bytes for an ``(H, W, 3)`` uint8 image (8-bit RGB, filter 0, no interlace)."""
    a = _check_rgb(rgb_uint8, "rgb_uint8")
    if a.dtype != np.uint8:
        raise ValueError(f"PNG data must be uint8, got {a.dtype}; use tonemap() for linear images")
    h, w, _ = a.shape
    rows = np.empty((h, 1 + 3 * w), dtype=np.uint8)
    rows[:, 0] = 0  # filter type "None" on every scan line
    rows[:, 1:] = a.reshape(h, 3 * w)
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)  # 8 bit, colour type 2 (RGB)
    return (PNG_SIGNATURE + _png_chunk(b"IHDR", ihdr)
            + _png_chunk(b"IDAT", zlib.compress(rows.tobytes(), PNG_ZLIB_LEVEL))
            + _png_chunk(b"IEND", b""))


def write_png(path: PathLike, rgb_uint8: np.ndarray) -> None:
    """Write an ``(H, W, 3)`` uint8 sRGB image (row 0 = top) as an 8-bit RGB PNG.

    Raises:
        TranslumeError: the file could not be written.
    """
    data = encode_png(rgb_uint8)
    try:
        Path(path).write_bytes(data)
    except OSError as exc:
        raise TranslumeError(f"cannot write PNG {path}: {exc.strerror or exc}") from None


def decode_png(data: bytes, name: str = "<bytes>") -> np.ndarray:
    """Decode PNG bytes as written by ``encode_png``: ``(H, W, 3)`` uint8.

    Only 8-bit RGB, non-interlaced files whose rows all use filter type 0 are
    supported; anything else raises ``TranslumeError``.
    """
    if not data.startswith(PNG_SIGNATURE):
        raise TranslumeError(f"{name} is not a PNG file")
    pos, header, idat = len(PNG_SIGNATURE), None, []
    while pos + 8 <= len(data):
        length, kind = struct.unpack(">I4s", data[pos:pos + 8])
        body = data[pos + 8:pos + 8 + length]
        crc_bytes = data[pos + 8 + length:pos + 12 + length]
        if len(body) != length or len(crc_bytes) != 4:
            raise TranslumeError(f"PNG {name} is truncated in chunk {kind!r}")
        if zlib.crc32(kind + body) & 0xFFFFFFFF != struct.unpack(">I", crc_bytes)[0]:
            raise TranslumeError(f"PNG {name} has a bad CRC in chunk {kind!r}")
        pos += 12 + length
        if kind == b"IHDR":
            header = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat.append(body)
        elif kind == b"IEND":
            break
    if header is None or not idat:
        raise TranslumeError(f"PNG {name} lacks an IHDR or IDAT chunk")
    w, h, depth, colour, _, _, interlace = header
    if (depth, colour, interlace) != (8, 2, 0):
        raise TranslumeError(f"PNG {name}: only 8-bit RGB non-interlaced is supported "
                             f"(got bit depth {depth}, colour type {colour}, interlace {interlace})")
    try:
        raw = zlib.decompress(b"".join(idat))
    except zlib.error as exc:
        raise TranslumeError(f"PNG {name} has corrupt image data: {exc}") from None
    if len(raw) != h * (1 + 3 * w):
        raise TranslumeError(f"PNG {name}: image data has {len(raw)} bytes, expected {h * (1 + 3 * w)}")
    rows = np.frombuffer(raw, dtype=np.uint8).reshape(h, 1 + 3 * w)
    if np.any(rows[:, 0] != 0):
        raise TranslumeError(f"PNG {name} uses scan-line filters other than 0 (not supported)")
    return rows[:, 1:].reshape(h, w, 3).copy()


def read_png(path: PathLike) -> np.ndarray:
    """Read a PNG written by ``write_png``: ``(H, W, 3)`` uint8, row 0 = top.

    Raises:
        TranslumeError: missing file or an unsupported / damaged PNG.
    """
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise TranslumeError(f"cannot read PNG {path}: {exc.strerror or exc}") from None
    return decode_png(data, str(path))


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


def save_image(path: PathLike, linear_rgb: np.ndarray, exposure_ev: float = 0.0) -> None:
    """Save a linear render: ``.exr`` as linear float32, ``.png`` tone-mapped with ``exposure_ev``.

    Args:
        path: output file; its (case-insensitive) extension picks the format.
        linear_rgb: ``(H, W, 3)`` linear radiance, row 0 = top.
        exposure_ev: exposure in stops, used for PNG only (EXR stays linear).

    Raises:
        TranslumeError: unsupported extension or the file could not be written.
    """
    suffix = Path(path).suffix.lower()
    if suffix == ".exr":
        write_exr(path, linear_rgb)
    elif suffix == ".png":
        write_png(path, tonemap(linear_rgb, exposure_ev))
    else:
        raise TranslumeError(f"unsupported image extension {suffix or '(none)'!r} for {path}: use .exr or .png")


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


__all__ = ["decode_png", "encode_png", "read_exr", "read_png", "save_image", "srgb_oetf",
           "tonemap", "write_exr", "write_png"]
