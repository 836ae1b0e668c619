"""Image files, the one place that reads and writes them: OpenEXR, Radiance HDR, PNG, JPEG, TIFF.

Every image here is a numpy array ``(H, W, 3)`` with row 0 at the *top* of the picture
(docs/design.md section 4). Linear images are float32 radiance (unclipped); 8-bit images are
``uint8`` sRGB; an optional alpha plane is ``(H, W)``.

* ``read_exr`` / ``write_exr``: OpenEXR 3.x Python API. Channels ``R, G, B`` (also
  ``layer.R`` ...; a lone ``Y`` is grey) of pixel type HALF or FLOAT, read as float32;
  ``A`` with an alpha plane (colour premultiplied by it, as OpenEXR defines). Written
  as FLOAT (or HALF) scanlines, lossless ZIP, so a float round trip is bit-exact.
  :func:`open_exr` gives the header and the raw planes (the environment maps check the
  header's ``envmap`` layout).
* ``read_hdr`` / ``write_hdr``: Radiance RGBE (``.hdr``/``.pic``), flat or new-style RLE
  scanlines, any of the eight resolution-line orientations, EXPOSURE and COLORCORR.
* ``encode_png`` / ``write_png`` / ``write_jpeg`` / ``write_tiff`` and
  ``decode_image`` / ``read_png`` / ``read_image``: 8-bit files through Pillow (PNG
  tagged sRGB with the matching ``gAMA``; JPEG and TIFF with an sRGB ICC profile when
  Pillow has littleCMS).

Every failure a user can cause (missing or damaged file, unwritable folder) raises
:class:`translume.errors.ImageError` with a one-line message; a wrong array shape or
dtype is a ``ValueError`` (a bug of the caller). The tone map and the choice of format
by extension for renders live in ``app.imageio``; environment maps (validation, the
registry, KTX) in ``assets.envmaps``. This module imports nothing of translume but the
error types.
"""

from __future__ import annotations

import io
import os
import re
from pathlib import Path

import numpy as np

from translume.errors import ImageError, one_line

#: The eight bytes every PNG file starts with.
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: The four bytes every OpenEXR file starts with.
EXR_MAGIC = b"\x76\x2f\x31\x01"
#: zlib level for PNG image data (6 = zlib's default speed/size trade-off).
PNG_ZLIB_LEVEL = 6
#: JPEG quality (Pillow's 1-95 scale).
JPEG_QUALITY = 92
#: gAMA value written with the sRGB chunk (1/2.2 in units of 1e-5, what the PNG spec asks).
_SRGB_GAMA = 45455

PathLike = str | os.PathLike


def check_rgb(rgb: np.ndarray, what: str = "rgb") -> np.ndarray:
    """``rgb`` as an array, checked to be ``(H, W, 3)`` with H, W >= 1 (ValueError otherwise)."""
    a = np.asarray(rgb)
    if a.ndim != 3 or a.shape[2] != 3 or a.shape[0] < 1 or a.shape[1] < 1:
        raise ValueError(f"{what} must be an (H, W, 3) array, got shape {a.shape}")
    return a


def check_alpha(alpha, shape: tuple[int, ...]) -> np.ndarray | None:
    """``alpha`` (or None) as an array, checked to be ``(H, W)`` of an image of ``shape``."""
    if alpha is None:
        return None
    a = np.asarray(alpha)
    if a.shape != tuple(shape[:2]):
        raise ValueError(f"alpha must be an (H, W) array matching the image {shape[:2]}, got {a.shape}")
    return a


def read_bytes(path: PathLike) -> bytes:
    """The bytes of an image file (ImageError: ``PATH: file not found`` or ``cannot read``)."""
    with _open(path) as f:
        try:
            return f.read()
        except OSError as exc:  # e.g. a folder opened on some systems, an I/O error
            raise ImageError(f"{path}: cannot read ({exc.strerror or exc})") from None


def _open(path: PathLike):
    """``open(path, "rb")``, failures as one-line ImageErrors."""
    try:
        return open(path, "rb")
    except FileNotFoundError:
        raise ImageError(f"{path}: file not found") from None
    except OSError as exc:
        raise ImageError(f"{path}: cannot read ({exc.strerror or exc})") from None


def write_bytes(path: PathLike, data: bytes, kind: str) -> None:
    """Write a whole image file (ImageError ``cannot write KIND PATH: ...`` on failure)."""
    try:
        Path(path).write_bytes(data)
    except OSError as exc:
        raise ImageError(f"cannot write {kind} {path}: {exc.strerror or exc}") from None


# ----------------------------------------------------------------------------- OpenEXR


def _openexr():
    try:
        import OpenEXR
    except ImportError:
        raise ImageError("reading and writing .exr needs the OpenEXR package (pip install OpenEXR)") from None
    return OpenEXR


def open_exr(path: PathLike) -> tuple[dict, dict[str, np.ndarray]]:
    """The header and the channel planes (name -> ``(H, W)`` array as stored) of an OpenEXR file.

    Raises:
        ImageError: missing file, not an OpenEXR file (bad magic), or damaged.
    """
    with _open(path) as f:
        magic = f.read(4)
    if magic != EXR_MAGIC:
        raise ImageError(f"{path}: not an OpenEXR file (bad magic)")
    OpenEXR = _openexr()
    try:
        with OpenEXR.File(str(path), separate_channels=True) as exr:
            return dict(exr.header()), {name: ch.pixels for name, ch in exr.channels().items()}
    except Exception as exc:  # OpenEXR raises RuntimeError / ValueError / OSError, multi-line
        raise ImageError(f"{path}: damaged or unreadable OpenEXR ({one_line(exc)})") from None


def _channel(channels: dict, name: str) -> str | None:
    return next((k for k in channels if k == name or k.endswith("." + name)), None)


def exr_rgb_planes(channels: dict[str, np.ndarray], path: PathLike) -> list[np.ndarray]:
    """The three planes R, G, B of :func:`open_exr`'s channels (``Y`` three times for a grey
    file), as stored (HALF or FLOAT). ImageError when there are none or they are not floats."""
    pick = [_channel(channels, c) for c in "RGB"]
    if None in pick:
        grey = _channel(channels, "Y")
        if grey is None:
            raise ImageError(f"{path}: no R, G, B (or Y) channels; found {sorted(channels)}")
        pick = [grey] * 3
    planes = [channels[k] for k in pick]
    if any(p.dtype.kind != "f" for p in planes):
        raise ImageError(f"{path}: unsupported EXR pixel type {planes[0].dtype} (need half or float)")
    return planes


def read_exr(path: PathLike, *, alpha: bool = False):
    """Read the colour of an OpenEXR file as float32.

    Returns:
        ``(H, W, 3)`` float32 linear image, row 0 = top (OpenEXR's first scan line);
        with ``alpha=True`` the pair ``(rgb, a)``, ``a`` the ``(H, W)`` channel ``A``
        (ones when the file has none).

    Raises:
        ImageError: missing, foreign or damaged file, or no float RGB/Y channels.
    """
    _, channels = open_exr(path)
    rgb = np.stack([np.asarray(p, dtype=np.float32) for p in exr_rgb_planes(channels, path)], axis=-1)
    if not alpha:
        return rgb
    name = _channel(channels, "A")
    a = np.ones(rgb.shape[:2], np.float32) if name is None else np.asarray(channels[name], dtype=np.float32)
    return rgb, a


def write_exr(path: PathLike, rgb: np.ndarray, alpha: np.ndarray | None = None, *, half: bool = False) -> None:
    """Write a linear image as a ZIP-compressed scanline OpenEXR with ``R, G, B`` (and ``A``).

    Args:
        path: output file (overwritten).
        rgb: ``(H, W, 3)`` linear radiance, row 0 = top. With ``alpha`` it is
            premultiplied (what OpenEXR readers expect).
        alpha: optional ``(H, W)`` coverage in ``[0, 1]``, written as channel ``A``.
        half: write HALF channels instead of FLOAT.

    Raises:
        ImageError: the file could not be written.
    """
    OpenEXR = _openexr()
    dtype = np.float16 if half else np.float32
    a = check_rgb(rgb).astype(dtype, copy=False)
    cov = check_alpha(alpha, a.shape)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    channels = {name: np.ascontiguousarray(a[:, :, i]) for i, name in enumerate("RGB")}
    if cov is not None:
        channels["A"] = np.ascontiguousarray(cov, dtype=dtype)
    try:
        with OpenEXR.File(header, channels) as exr:
            exr.write(str(path))
    except Exception as exc:  # OpenEXR raises RuntimeError / OSError with multi-line text
        raise ImageError(f"cannot write EXR {path}: {one_line(exc)}") from None


# ----------------------------------------------------------------------------- Radiance RGBE

_RES_RE = re.compile(rb"^([+-])([XY]) (\d+) ([+-])([XY]) (\d+)$")


def read_hdr(path: PathLike) -> np.ndarray:
    """Read a Radiance RGBE (.hdr/.pic) image: ``(H, W, 3)`` float32, row 0 = top.

    Flat or new-style RLE scanlines; any of the eight resolution-line orientations;
    radiance is divided by the cumulative EXPOSURE and COLORCORR of the header (the
    format's definition). RGBE decodes as ``(m + 0.5) 2^(e - 136)`` like Radiance itself.

    Raises:
        ImageError: missing, foreign, truncated or corrupt file.
    """
    raw = read_bytes(path)
    if not raw.startswith(b"#?"):
        raise ImageError(f"{path}: not a Radiance HDR file (bad magic)")
    end = raw.find(b"\n\n")
    eol = raw.find(b"\n", end + 2) if end >= 0 else -1
    if eol < 0:
        raise ImageError(f"{path}: truncated Radiance header")
    scale = np.ones(3)
    for line in raw[:end].split(b"\n")[1:]:
        if line.startswith(b"FORMAT=") and line.strip() != b"FORMAT=32-bit_rle_rgbe":
            raise ImageError(f"{path}: unsupported {line.decode(errors='replace')} (need 32-bit_rle_rgbe)")
        try:
            if line.startswith(b"EXPOSURE="):
                scale *= float(line[9:])
            elif line.startswith(b"COLORCORR="):
                scale *= np.array([float(x) for x in line[10:].split()[:3]])
        except ValueError:
            raise ImageError(f"{path}: bad header line {line[:40]!r}") from None
    m = _RES_RE.match(raw[end + 2:eol].strip())
    if not m or m.group(2) == m.group(5):
        raise ImageError(f"{path}: bad resolution line {raw[end + 2:eol][:40]!r}")
    n_slow, n_fast = int(m.group(3)), int(m.group(6))
    if n_slow == 0 or n_fast == 0:
        raise ImageError(f"{path}: empty image (zero size)")
    rgbe = _decode_scanlines(raw, eol + 1, n_slow, n_fast, str(path))
    if m.group(1) == (b"+" if m.group(2) == b"Y" else b"-"):
        rgbe = rgbe[::-1]  # slow axis runs bottom-to-top (Y) or right-to-left (X)
    if m.group(4) == (b"+" if m.group(5) == b"Y" else b"-"):
        rgbe = rgbe[:, ::-1]
    if m.group(2) == b"X":
        rgbe = rgbe.transpose(1, 0, 2)
    return rgbe_to_float(rgbe) / scale.astype(np.float32)


def _decode_scanlines(buf: bytes, pos: int, n: int, width: int, src: str) -> np.ndarray:
    """Decode ``n`` scanlines of ``width`` RGBE pixels starting at ``pos`` -> (n, width, 4) uint8."""
    out = np.empty((n, width, 4), np.uint8)
    rle_ok = 8 <= width < 0x8000
    try:
        for y in range(n):
            if rle_ok and buf[pos] == 2 and buf[pos + 1] == 2 and buf[pos + 2] < 128:
                if (buf[pos + 2] << 8 | buf[pos + 3]) != width:
                    raise ImageError(f"{src}: RLE scanline {y} has the wrong length")
                pos += 4
                for c in range(4):
                    line, x = bytearray(), 0
                    while x < width:
                        count = buf[pos]
                        if count > 128:
                            line += bytes((buf[pos + 1],)) * (count - 128)
                            x, pos = x + count - 128, pos + 2
                        else:
                            chunk = buf[pos + 1:pos + 1 + count]
                            if count == 0 or len(chunk) != count:
                                raise IndexError
                            line += chunk
                            x, pos = x + count, pos + 1 + count
                    if x != width:
                        raise ImageError(f"{src}: corrupt RLE data in scanline {y}")
                    out[y, :, c] = np.frombuffer(bytes(line), np.uint8)
            else:
                if pos + 4 * width > len(buf):
                    raise IndexError
                out[y] = np.frombuffer(buf, np.uint8, 4 * width, pos).reshape(width, 4)
                pos += 4 * width
    except IndexError:
        raise ImageError(f"{src}: truncated Radiance pixel data") from None
    return out


def rgbe_to_float(rgbe: np.ndarray) -> np.ndarray:
    """(..., 4) uint8 RGBE -> (..., 3) float32 radiance ((m + 0.5) 2^(e-136); e = 0 is black)."""
    e = rgbe[..., 3].astype(np.int32)
    f = np.ldexp(np.float32(1.0), e - 136).astype(np.float32)
    return np.where(e[..., None] > 0, (rgbe[..., :3].astype(np.float32) + 0.5) * f[..., None], 0.0).astype(np.float32)


def float_to_rgbe(img: np.ndarray) -> np.ndarray:
    """(..., 3) non-negative float -> (..., 4) uint8 RGBE (Radiance's truncating encoder)."""
    img = np.asarray(img, dtype=np.float64)
    mx = img.max(axis=-1)
    mant, ex = np.frexp(mx)
    ok = mx >= 1e-38
    if np.any(ex[ok] > 127):
        raise ImageError("value too large for RGBE (> 1.7e38)")
    scale = np.where(ok, mant * 256.0 / np.where(ok, mx, 1.0), 0.0)
    out = np.zeros(img.shape[:-1] + (4,), np.uint8)
    out[..., :3] = np.clip(np.floor(img * scale[..., None]), 0, 255)
    out[..., 3] = np.where(ok, np.clip(ex + 128, 0, 255), 0)
    return out


def _rle_channel(v: np.ndarray) -> bytes:
    """New-style RLE of one channel of one scanline (runs of >= 4 equal bytes)."""
    starts = np.flatnonzero(np.r_[True, v[1:] != v[:-1]])
    lengths = np.diff(np.r_[starts, v.size])
    out, pos = bytearray(), 0
    for s, n in zip(starts[lengths >= 4].tolist(), lengths[lengths >= 4].tolist()):
        for p in range(pos, s, 128):
            k = min(128, s - p)
            out += bytes((k,)) + v[p:p + k].tobytes()
        for p in range(s, s + n, 127):
            out += bytes((128 + min(127, s + n - p), int(v[s])))
        pos = s + n
    for p in range(pos, v.size, 128):
        k = min(128, v.size - p)
        out += bytes((k,)) + v[p:p + k].tobytes()
    return bytes(out)


def write_hdr(path: PathLike, rgb: np.ndarray, *, rle: bool = True) -> None:
    """Write non-negative linear RGB ``(H, W, 3)`` as Radiance RGBE, ``-Y H +X W``;
    new-style RLE scanlines when ``rle`` (and the width allows it).

    Raises:
        ImageError: a value too large for RGBE, or the file could not be written.
    """
    img = check_rgb(rgb)
    h, w = img.shape[:2]
    rgbe = float_to_rgbe(img)
    parts = [b"#?RADIANCE\n# written by translume\nFORMAT=32-bit_rle_rgbe\n\n", f"-Y {h} +X {w}\n".encode()]
    if rle and 8 <= w < 0x8000:
        for y in range(h):
            parts.append(bytes((2, 2, w >> 8, w & 0xFF)))
            parts.extend(_rle_channel(rgbe[y, :, c]) for c in range(4))
    else:
        parts.append(rgbe.tobytes())
    write_bytes(path, b"".join(parts), "HDR")


# ----------------------------------------------------------------------------- 8-bit files (Pillow)


def _pillow_image(rgb_uint8: np.ndarray, alpha_uint8: np.ndarray | None = None):
    from PIL import Image

    a = check_rgb(rgb_uint8, "rgb_uint8")
    if a.dtype != np.uint8:
        raise ValueError(f"8-bit image data must be uint8, got {a.dtype}; use tonemap() for linear images")
    if alpha_uint8 is None:
        return Image.fromarray(np.ascontiguousarray(a), "RGB")
    cov = check_alpha(alpha_uint8, a.shape)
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


def encode_png(rgb_uint8: np.ndarray, alpha_uint8: np.ndarray | None = None) -> bytes:
    """PNG file bytes for an ``(H, W, 3)`` uint8 sRGB image (8-bit RGB, or RGBA with an
    ``(H, W)`` uint8 straight alpha), with the ``sRGB`` and ``gAMA`` chunks."""
    im = _pillow_image(rgb_uint8, alpha_uint8)
    buf = io.BytesIO()
    im.save(buf, "PNG", pnginfo=_srgb_chunks(), compress_level=PNG_ZLIB_LEVEL)
    return buf.getvalue()


def write_png(path: PathLike, rgb_uint8: np.ndarray, alpha_uint8: np.ndarray | None = None) -> None:
    """Write an ``(H, W, 3)`` uint8 sRGB image (row 0 = top) as an 8-bit RGB PNG (RGBA with
    ``alpha_uint8``), tagged sRGB. ImageError when the file could not be written."""
    write_bytes(path, encode_png(rgb_uint8, alpha_uint8), "PNG")


def write_jpeg(path: PathLike, rgb_uint8: np.ndarray) -> None:
    """Write an ``(H, W, 3)`` uint8 sRGB image as a JPEG (quality :data:`JPEG_QUALITY`)."""
    buf = io.BytesIO()
    icc = _srgb_icc()
    _pillow_image(rgb_uint8).save(buf, "JPEG", quality=JPEG_QUALITY, **({"icc_profile": icc} if icc else {}))
    write_bytes(path, buf.getvalue(), "JPEG")


def write_tiff(path: PathLike, rgb_uint8: np.ndarray, alpha_uint8: np.ndarray | None = None) -> None:
    """Write an 8-bit sRGB TIFF (RGB, or RGBA with unassociated alpha), LZW-compressed."""
    buf = io.BytesIO()
    icc = _srgb_icc()
    _pillow_image(rgb_uint8, alpha_uint8).save(buf, "TIFF", compression="tiff_lzw",
                                               **({"icc_profile": icc} if icc else {}))
    write_bytes(path, buf.getvalue(), "TIFF")


def decode_image(data: bytes, name: str = "<bytes>", *, alpha: bool = False):
    """Decode 8-bit image bytes (PNG, JPEG, TIFF, ...) through Pillow.

    Returns ``(H, W, 3)`` uint8, or with ``alpha=True`` the pair ``(rgb, a)`` with ``a``
    the ``(H, W)`` uint8 alpha (255 where the file has none). A PNG's chunk checksums are
    verified first; a damaged or foreign file raises ImageError.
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
        raise ImageError(f"PNG {name} is corrupt" if is_png else f"{name} is not an image file Pillow can read") from None
    except Exception as exc:  # Pillow raises SyntaxError / OSError / ValueError on damage
        raise ImageError(f"{'PNG ' if is_png else ''}{name} is corrupt or truncated: {one_line(exc)}") from None
    rgb = np.ascontiguousarray(rgba[:, :, :3])
    return (rgb, np.ascontiguousarray(rgba[:, :, 3])) if alpha else rgb


def decode_png(data: bytes, name: str = "<bytes>", *, alpha: bool = False):
    """Decode PNG bytes: ``(H, W, 3)`` uint8 (see :func:`decode_image`)."""
    if not data.startswith(PNG_SIGNATURE):
        raise ImageError(f"{name} is not a PNG file")
    return decode_image(data, name, alpha=alpha)


def read_png(path: PathLike, *, alpha: bool = False):
    """Read a PNG: ``(H, W, 3)`` uint8, row 0 = top (with ``alpha=True``: ``(rgb, a)``).
    ImageError for a missing file or a damaged PNG."""
    return decode_png(read_bytes(path), str(path), alpha=alpha)


def read_image(path: PathLike, *, alpha: bool = False):
    """Read any 8-bit image Pillow knows (PNG, JPEG, TIFF): as :func:`decode_image`."""
    return decode_image(read_bytes(path), str(path), alpha=alpha)


__all__ = ["EXR_MAGIC", "JPEG_QUALITY", "PNG_SIGNATURE", "check_alpha", "check_rgb", "decode_image", "decode_png",
           "encode_png", "exr_rgb_planes", "float_to_rgbe", "open_exr", "read_bytes", "read_exr", "read_hdr",
           "read_image", "read_png", "rgbe_to_float", "write_bytes", "write_exr", "write_hdr", "write_jpeg",
           "write_png", "write_tiff"]
