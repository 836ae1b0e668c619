"""Environment maps: readers, writers, synthetic maps and the registry.

Every map becomes an :class:`Environment` holding linear radiance (float32):

* ``kind="equirect"``: ``(H, W, 3)``, the Mitsuba 3 ``envmap`` mapping of
  DESIGN.md section 4: pixel ``(row, col)`` has centre ``u = (col+0.5)/W``,
  ``v = (row+0.5)/H``, ``phi = 2 pi u``, ``theta = pi v`` and direction
  ``d = (sin phi sin theta, cos theta, -cos phi sin theta)``; +Y is up, row 0
  the zenith.
* ``kind="cube"``: ``(6, N, N, 3)`` in :mod:`bake.cubemap`'s layout (faces
  ``+X..-Z``, row index = ``t``, column = ``s``, OpenGL face table).

KTX orientation (Open3D / Filament ``*_skybox.ktx``).  The file's faces and
rows are used exactly as stored: file face ``k`` is cube face ``k`` and file
row ``r`` (first row first) is ``t``-row ``r``; no flip, transpose or swap.
Evidence (``tests/test_envmaps.py`` keeps the first two as tests):

1. Seams: :func:`cube_seam_error` is ~0.6-1.0 for park, pillars and hall read
   this way (a jump across an edge no larger than one step inside a face).
   Searching all 8^6 per-face flips/transposes, with and without swapping
   +-X, +-Z or +-Y, every orientation that is not a symmetry of this one
   scores at least 1.8x worse (park 1.81, pillars 1.89, hall 1.59 against
   0.86, 0.60, 1.03).  Seams cannot see a symmetry of the whole cube: mirror
   X (+-X swapped, all faces flipped in s), mirror Z, mirror Y and the 180
   degree turn about Y score exactly the same.
2. Up: +Y is sky: the upper hemisphere of park carries the sun (texel
   ``(+Z, t-row 93, col 40)``, about 13 degrees above the horizon), side faces
   show sky in their low rows, -Y shows grass.  This rules out mirror Y.
3. Handedness: Open3D's own renderer (OffscreenRenderer on lavapipe,
   ``set_indirect_light(park)`` + ``show_skybox``, 90 degree camera at the
   origin looking along +X, -X, +Z, -Z, +Y; a red sphere at (5, 2, 3) showed
   that image right = forward x up) matches this reading with correlation
   0.96/0.87/0.67 (sun saturates)/0.96/0.95 and the X-mirror, Z-mirror and
   Y-180 readings with |r| < 0.33.  So Filament's well-known mirroring is
   already baked into the files by cmgen: in world coordinates Open3D shows
   what the OpenGL table reads.  (Run by hand; too slow for the test suite.)

Bad input raises :class:`bake.errors.EnvMapError` with one line.  Policy:
NaN/inf -> error; negative radiance -> clamped to 0 with a note (and an
:class:`EnvMapWarning`); zero size -> error; an equirect map with ``W < H``
-> error (not a lat-long map), any other ratio than 2:1 -> accepted with a
note.
"""

from __future__ import annotations

import importlib.util
import re
import struct
import warnings
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from translume.bake import cubemap
from translume.errors import EnvMapError

SYNTHETIC_NAMES: tuple[str, ...] = ("white", "sun", "markers")
FILE_EXTENSIONS: tuple[str, ...] = (".ktx", ".exr", ".hdr", ".pic")

#: Synthetic ``sun``: direction (unit, +Y up; elevation ~32.7 deg, centre of
#: texel (+X, row 5, col 12) at 32x32), disc radius and radiance, sky radiance
#: above / below the horizon.  Sun power = SUN_RADIANCE x solid angle of the
#: pixels whose centre lies in the disc.
SUN_DIRECTION: tuple[float, float, float] = tuple(float(x) for x in np.array([1.0, 0.65625, 0.21875]) / np.linalg.norm([1.0, 0.65625, 0.21875]))
SUN_RADIUS_DEG = 0.5
#: Largest radiance a map may hold: the lighting cube, the plane and the exposure sum up
#: to ~1e8 texels in float32 (max 3.4e38), so larger values overflow to inf.  A sun in
#: physical units (W m^-2 sr^-1) is ~1e9.
MAX_RADIANCE = 1e20
SUN_RADIANCE = 20000.0
SUN_SKY, SUN_GROUND = 0.2, 0.05

#: Synthetic ``markers``: (name, RGB, unnormalised direction) discs of radius
#: MARKER_RADIUS_DEG and radiance RGB on black; each direction is the centre of
#: one 32x32 cube texel, near the axis its colour names.
MARKERS: tuple[tuple[str, tuple[float, float, float], tuple[float, float, float]], ...] = (
    ("red", (1.0, 0.0, 0.0), (1.0, 0.21875, -0.28125)),          # near +X
    ("magenta", (1.0, 0.0, 1.0), (-1.0, -0.15625, -0.40625)),    # near -X
    ("green", (0.0, 1.0, 0.0), (-0.09375, 1.0, 0.21875)),        # near +Y
    ("cyan", (0.0, 1.0, 1.0), (0.40625, -1.0, 0.53125)),         # near -Y
    ("yellow", (1.0, 1.0, 0.0), (-0.28125, 0.34375, 1.0)),       # near +Z
    ("blue", (0.0, 0.0, 1.0), (-0.09375, -0.34375, -1.0)),       # near -Z
)
MARKER_RADIUS_DEG = 0.75


class EnvMapWarning(UserWarning):
    """A map was loaded but altered (negative values clamped, unusual aspect)."""


@dataclass(frozen=True, eq=False)
class Environment:
    """Linear radiance environment (units of the source file; read-only data).

    kind   : "equirect" with data (H, W, 3) or "cube" with data (6, N, N, 3), float32
    name   : short name (registry name or file stem)
    source : file path or "synthetic:<name>"
    notes  : what the loader changed or noticed, one line each
    """

    kind: str
    data: np.ndarray
    name: str
    source: str
    notes: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        a = np.ascontiguousarray(self.data, dtype=np.float32)
        if self.kind == "equirect":
            ok = a.ndim == 3 and a.shape[2] == 3
        elif self.kind == "cube":
            ok = a.ndim == 4 and a.shape[0] == 6 and a.shape[1] == a.shape[2] and a.shape[3] == 3
        else:
            raise EnvMapError(f"environment kind must be 'equirect' or 'cube', got {self.kind!r}")
        if not ok or a.size == 0:
            raise EnvMapError(f"{self.source}: bad {self.kind} data shape {a.shape}")
        if a is self.data:
            a = a.copy()
        a.setflags(write=False)
        object.__setattr__(self, "data", a)


# ----------------------------------------------------------------- validation

def _sanitize(img: np.ndarray, source: str) -> tuple[np.ndarray, list[str]]:
    """Check finiteness, clamp negatives; returns (float32 copy, notes)."""
    img = np.array(img, dtype=np.float32)
    if img.size == 0:
        raise EnvMapError(f"{source}: empty image (zero size)")
    bad = int(np.count_nonzero(~np.isfinite(img)))
    if bad:
        raise EnvMapError(f"{source}: {bad} non-finite values (NaN/inf); repair the map")
    notes = []
    neg = int(np.count_nonzero(img < 0))
    if neg:
        img = np.maximum(img, 0.0)
        notes.append(f"clamped {neg} negative values to 0")
    return img, notes


def _check_range(img: np.ndarray, source: str) -> None:
    """An environment's radiance must stay summable in float32 (MAX_RADIANCE)."""
    big = np.abs(img) > MAX_RADIANCE
    if big.any():
        where = np.unravel_index(int(np.argmax(np.abs(img))), img.shape)
        at = "face {}, row {}, column {}".format(*where[:3]) if img.ndim == 4 else "row {}, column {}".format(*where[:2])
        raise EnvMapError(f"{source}: {int(big.sum())} values above {MAX_RADIANCE:.0e} (largest "
                          f"{float(np.abs(img).max()):.3g} at {at}); sums of them overflow 32-bit floats: "
                          "rescale the map")


def _finish(kind: str, img: np.ndarray, name: str, source: str, notes: list[str]) -> Environment:
    img, more = _sanitize(img, source)
    _check_range(img, source)
    notes = notes + more
    if kind == "equirect":
        h, w = img.shape[:2]
        if w < h:
            raise EnvMapError(f"{source}: {w}x{h} is not a lat-long map (width < height)")
        if w != 2 * h:
            notes.append(f"aspect {w}x{h} is not 2:1; mapped as lat-long anyway")
    for n in notes:
        warnings.warn(f"{source}: {n}", EnvMapWarning, stacklevel=3)
    return Environment(kind, img, name, source, tuple(notes))


def _read_bytes(path: str | Path) -> bytes:
    try:
        return Path(path).read_bytes()
    except FileNotFoundError:
        raise EnvMapError(f"{path}: file not found") from None
    except OSError as e:
        raise EnvMapError(f"{path}: cannot read ({e.strerror or e})") from None


# ------------------------------------------------------------------------ KTX

_KTX1_MAGIC = b"\xabKTX 11\xbb\r\n\x1a\n"
_KTX2_MAGIC = b"\xabKTX 20\xbb\r\n\x1a\n"
#: glInternalFormat -> (name, bytes per texel).  Filament writes the internal
#: format into glType/glFormat too (and GL_RGB in default_skybox), so only
#: glInternalFormat is trusted.
_KTX_FORMATS = {0x8C3A: ("R11F_G11F_B10F", 4), 0x8C3D: ("RGB9_E5", 4), 0x881B: ("RGB16F", 6),
                0x881A: ("RGBA16F", 8), 0x8815: ("RGB32F", 12), 0x8814: ("RGBA32F", 16)}


def _unsigned_small_float(bits: np.ndarray, mbits: int) -> np.ndarray:
    """Decode unsigned floats with a 5-bit exponent (bias 15) and ``mbits`` mantissa bits."""
    e = (bits >> mbits).astype(np.int32)
    m = (bits & ((1 << mbits) - 1)).astype(np.int32)
    val = np.ldexp((m + ((e > 0) << mbits)).astype(np.float32), np.maximum(e, 1) - 15 - mbits)
    val = np.where(e == 31, np.where(m == 0, np.inf, np.nan), val)
    return val.astype(np.float32)


def decode_r11g11b10f(words: np.ndarray) -> np.ndarray:
    """GL_R11F_G11F_B10F words (uint32, any shape) -> (..., 3) float32 linear RGB.

    Bits 0-10 red, 11-21 green (5-bit exponent, 6-bit mantissa), 22-31 blue
    (5-bit exponent, 5-bit mantissa); denormals and inf/NaN per the GL spec.
    """
    w = np.asarray(words, dtype=np.uint32)
    return np.stack([_unsigned_small_float(w & 0x7FF, 6), _unsigned_small_float((w >> 11) & 0x7FF, 6),
                     _unsigned_small_float(w >> 22, 5)], axis=-1)


def decode_rgb9e5(words: np.ndarray) -> np.ndarray:
    """GL_RGB9_E5 words (uint32) -> (..., 3) float32: 9-bit mantissas, shared 5-bit exponent."""
    w = np.asarray(words, dtype=np.uint32)
    e = (w >> 27).astype(np.int32) - 15 - 9
    return np.stack([np.ldexp(((w >> s) & 0x1FF).astype(np.float32), e) for s in (0, 9, 18)], axis=-1)


def read_ktx(path: str | Path, name: str | None = None) -> Environment:
    """Read a KTX1 cube map (level 0 of 6 square faces) -> Environment(kind="cube").

    Accepts glInternalFormat R11F_G11F_B10F, RGB9_E5, RGB16F, RGBA16F, RGB32F,
    RGBA32F (alpha dropped), either byte order.  See the module docstring for
    the orientation (stored layout = bake.cubemap layout).
    """
    raw = _read_bytes(path)
    if raw[:12] == _KTX2_MAGIC:
        raise EnvMapError(f"{path}: KTX2 is not supported (only KTX1 cube maps)")
    if len(raw) < 12 or raw[:12] != _KTX1_MAGIC:
        raise EnvMapError(f"{path}: not a KTX1 file (bad magic)")
    if len(raw) < 68:
        raise EnvMapError(f"{path}: truncated KTX header ({len(raw)} bytes)")
    bo = {0x04030201: "<", 0x01020304: ">"}.get(struct.unpack_from("<I", raw, 12)[0])
    if bo is None:
        raise EnvMapError(f"{path}: bad KTX endianness field")
    (_, _, _, ifmt, _, w, h, depth, arrays, faces, _, kv) = struct.unpack_from(bo + "12I", raw, 16)
    if faces != 6 or depth > 1 or arrays > 0:
        raise EnvMapError(f"{path}: not a cube map (faces={faces}, depth={depth}, array={arrays})")
    if w != h or w == 0:
        raise EnvMapError(f"{path}: cube faces must be square and non-empty, got {w}x{h}")
    if ifmt not in _KTX_FORMATS:
        names = ", ".join(n for n, _ in _KTX_FORMATS.values())
        raise EnvMapError(f"{path}: unsupported glInternalFormat 0x{ifmt:04X} (supported: {names})")
    fmt, bpp = _KTX_FORMATS[ifmt]
    row = (w * bpp + 3) // 4 * 4
    face_bytes = row * h
    off = 64 + kv
    if len(raw) < off + 4:
        raise EnvMapError(f"{path}: truncated KTX file (no image data)")
    image_size = struct.unpack_from(bo + "I", raw, off)[0]
    if image_size not in (face_bytes, 6 * face_bytes):
        raise EnvMapError(f"{path}: KTX imageSize {image_size} does not match {w}x{h} {fmt}")
    off += 4
    if len(raw) < off + 6 * face_bytes:
        raise EnvMapError(f"{path}: truncated KTX file ({len(raw)} of {off + 6 * face_bytes} bytes)")
    px = np.frombuffer(raw, np.uint8, 6 * face_bytes, off).reshape(6, h, row)[:, :, : w * bpp]
    px = np.ascontiguousarray(px)
    if fmt in ("R11F_G11F_B10F", "RGB9_E5"):
        words = px.view(bo + "u4").reshape(6, h, w)
        img = decode_r11g11b10f(words) if fmt == "R11F_G11F_B10F" else decode_rgb9e5(words)
    else:
        size = 2 if "16" in fmt else 4
        img = px.view(f"{bo}f{size}").reshape(6, h, w, bpp // size)[..., :3].astype(np.float32)
    return _finish("cube", img, name or Path(path).stem, str(path), [])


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

def read_exr(path: str | Path, name: str | None = None) -> Environment:
    """Read an OpenEXR lat-long map (R, G, B half/float; alpha ignored; Y alone = grey)."""
    raw = _read_bytes(path)[:4]
    if raw != b"\x76\x2f\x31\x01":
        raise EnvMapError(f"{path}: not an OpenEXR file (bad magic)")
    try:
        import OpenEXR
    except ImportError:
        raise EnvMapError("reading .exr needs the OpenEXR package (pip install OpenEXR)") from None
    try:
        f = OpenEXR.File(str(path), separate_channels=True)
        header, chans = f.header(), {k: v.pixels for k, v in f.channels().items()}
    except Exception as e:  # OpenEXR raises RuntimeError/ValueError for damaged files
        raise EnvMapError(f"{path}: damaged or unreadable OpenEXR ({str(e).splitlines()[0]})") from None
    if header.get("envmap") == OpenEXR.ENVMAP_CUBE:
        raise EnvMapError(f"{path}: OpenEXR cube-map layout is not supported; use a lat-long map")
    pick = [next((k for k in chans if k == c or k.endswith("." + c)), None) for c in "RGB"]
    if None in pick:
        grey = next((k for k in chans if k == "Y" or k.endswith(".Y")), None)
        if grey is None:
            raise EnvMapError(f"{path}: no R, G, B (or Y) channels; found {sorted(chans)}")
        pick = [grey] * 3
    planes = [chans[k] for k in pick]
    if any(p.dtype.kind != "f" for p in planes):
        raise EnvMapError(f"{path}: unsupported EXR pixel type {planes[0].dtype} (need half or float)")
    return _finish("equirect", np.stack(planes, axis=-1), name or Path(path).stem, str(path), [])


def write_exr(path: str | Path, image: np.ndarray, *, half: bool = False) -> None:
    """Write linear RGB (H, W, 3) as a ZIP-compressed scanline OpenEXR (float or half)."""
    import OpenEXR

    img, _ = _sanitize(image, str(path))
    if img.ndim != 3 or img.shape[2] != 3:
        raise EnvMapError(f"{path}: write_exr needs (H, W, 3), got {img.shape}")
    arr = img.astype(np.float16 if half else np.float32)
    chans = {c: np.ascontiguousarray(arr[..., k]) for k, c in enumerate("RGB")}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, chans).write(str(path))


# ------------------------------------------------------------- Radiance RGBE

_RES_RE = re.compile(rb"^([+-])([XY]) (\d+) ([+-])([XY]) (\d+)$")


def read_hdr(path: str | Path, name: str | None = None) -> Environment:
    """Read a Radiance RGBE (.hdr/.pic) lat-long map, flat or new-style RLE scanlines.

    Any of the eight resolution-line orientations; radiance is divided by the
    cumulative EXPOSURE and COLORCORR of the header (the format's definition).
    RGBE decodes as (m + 0.5) 2^(e - 136) like Radiance itself.
    """
    raw = _read_bytes(path)
    if not raw.startswith(b"#?"):
        raise EnvMapError(f"{path}: not a Radiance HDR file (bad magic)")
    end = raw.find(b"\n\n")
    eol = raw.find(b"\n", end + 2) if end >= 0 else -1
    if eol < 0:
        raise EnvMapError(f"{path}: truncated Radiance header")
    scale = np.ones(3)
    for line in raw[:end].split(b"\n")[1:]:
        if line.startswith(b"FORMAT=") and line.strip() != b"FORMAT=32-bit_rle_rgbe":
            raise EnvMapError(f"{path}: unsupported {line.decode(errors='replace')} (need 32-bit_rle_rgbe)")
        try:
            if line.startswith(b"EXPOSURE="):
                scale *= float(line[9:])
            elif line.startswith(b"COLORCORR="):
                scale *= np.array([float(x) for x in line[10:].split()[:3]])
        except ValueError:
            raise EnvMapError(f"{path}: bad header line {line[:40]!r}") from None
    m = _RES_RE.match(raw[end + 2:eol].strip())
    if not m or m.group(2) == m.group(5):
        raise EnvMapError(f"{path}: bad resolution line {raw[end + 2:eol][:40]!r}")
    n_slow, n_fast = int(m.group(3)), int(m.group(6))
    if n_slow == 0 or n_fast == 0:
        raise EnvMapError(f"{path}: empty image (zero size)")
    rgbe = _decode_scanlines(raw, eol + 1, n_slow, n_fast, str(path))
    if m.group(1) == (b"+" if m.group(2) == b"Y" else b"-"):
        rgbe = rgbe[::-1]  # slow axis runs bottom-to-top (Y) or right-to-left (X)
    if m.group(4) == (b"+" if m.group(5) == b"Y" else b"-"):
        rgbe = rgbe[:, ::-1]
    if m.group(2) == b"X":
        rgbe = rgbe.transpose(1, 0, 2)
    img = rgbe_to_float(rgbe) / scale.astype(np.float32)
    return _finish("equirect", img, name or Path(path).stem, str(path), [])


def _decode_scanlines(buf: bytes, pos: int, n: int, width: int, src: str) -> np.ndarray:
    """Decode ``n`` scanlines of ``width`` RGBE pixels starting at ``pos`` -> (n, width, 4) uint8."""
    out = np.empty((n, width, 4), np.uint8)
    rle_ok = 8 <= width < 0x8000
    try:
        for y in range(n):
            if rle_ok and buf[pos] == 2 and buf[pos + 1] == 2 and buf[pos + 2] < 128:
                if (buf[pos + 2] << 8 | buf[pos + 3]) != width:
                    raise EnvMapError(f"{src}: RLE scanline {y} has the wrong length")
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
                        raise EnvMapError(f"{src}: corrupt RLE data in scanline {y}")
                    out[y, :, c] = np.frombuffer(bytes(line), np.uint8)
            else:
                if pos + 4 * width > len(buf):
                    raise IndexError
                out[y] = np.frombuffer(buf, np.uint8, 4 * width, pos).reshape(width, 4)
                pos += 4 * width
    except IndexError:
        raise EnvMapError(f"{src}: truncated Radiance pixel data") from None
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
        raise EnvMapError("value too large for RGBE (> 1.7e38)")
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


def write_hdr(path: str | Path, image: np.ndarray, *, rle: bool = True) -> None:
    """Write linear RGB (H, W, 3) as Radiance RGBE, ``-Y H +X W``; new-style RLE if ``rle``."""
    img, _ = _sanitize(image, str(path))
    if img.ndim != 3 or img.shape[2] != 3:
        raise EnvMapError(f"{path}: write_hdr needs (H, W, 3), got {img.shape}")
    h, w = img.shape[:2]
    rgbe = float_to_rgbe(img)
    parts = [b"#?RADIANCE\n# written by translume\nFORMAT=32-bit_rle_rgbe\n\n", f"-Y {h} +X {w}\n".encode()]
    if rle and 8 <= w < 0x8000:
        for y in range(h):
            parts.append(bytes((2, 2, w >> 8, w & 0xFF)))
            parts.extend(_rle_channel(rgbe[y, :, c]) for c in range(4))
    else:
        parts.append(rgbe.tobytes())
    Path(path).write_bytes(b"".join(parts))


# ----------------------------------------------------------- synthetic maps

def equirect_directions(height: int, width: int) -> np.ndarray:
    """Unit centre direction of every lat-long pixel (DESIGN.md mapping): (H, W, 3) float64."""
    theta = np.pi * (np.arange(height) + 0.5) / height
    phi = 2.0 * np.pi * (np.arange(width) + 0.5) / width
    st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
    return np.stack(np.broadcast_arrays(np.sin(phi) * st, ct, -np.cos(phi) * st), axis=-1)


def _discs(height: int, items: list[tuple[tuple[float, ...], tuple[float, ...], float]]) -> np.ndarray:
    """Black lat-long image (H, 2H, 3) with discs (direction, rgb, radius_deg) painted in."""
    d = equirect_directions(height, 2 * height)
    img = np.zeros(d.shape, np.float32)
    for direction, rgb, radius in items:
        c = np.asarray(direction, float) / np.linalg.norm(direction)
        img[d @ c >= np.cos(np.radians(radius))] = rgb
    return img


def make_white(height: int = 32) -> Environment:
    """Uniform radiance 1 lat-long map (height, 2 height, 3)."""
    return Environment("equirect", np.ones((height, 2 * height, 3), np.float32), "white", "synthetic:white")


def make_sun(height: int = 512, direction: tuple[float, float, float] = SUN_DIRECTION,
             radius_deg: float = SUN_RADIUS_DEG, radiance: float = SUN_RADIANCE,
             sky: float = SUN_SKY, ground: float = SUN_GROUND) -> Environment:
    """Lat-long sun: disc of ``radiance`` over a grey sky (``sky`` above, ``ground`` below the horizon)."""
    d = equirect_directions(height, 2 * height)
    c = np.asarray(direction, float) / np.linalg.norm(direction)
    lum = np.where(d @ c >= np.cos(np.radians(radius_deg)), radiance, np.where(d[..., 1] > 0, sky, ground))
    return Environment("equirect", np.repeat(lum[..., None], 3, axis=-1), "sun", "synthetic:sun")


def make_markers(height: int = 512) -> Environment:
    """Lat-long black map with the coloured MARKERS discs (radiance = their RGB)."""
    img = _discs(height, [(d, rgb, MARKER_RADIUS_DEG) for _, rgb, d in MARKERS])
    return Environment("equirect", img, "markers", "synthetic:markers")


# ------------------------------------------------------------------ registry

@lru_cache(maxsize=1)
def open3d_resources() -> Path | None:
    """Open3D's resources folder (found without importing open3d), or None."""
    spec = importlib.util.find_spec("open3d")
    if spec is None or not spec.submodule_search_locations:
        return None
    p = Path(list(spec.submodule_search_locations)[0]) / "resources"
    return p if p.is_dir() else None


def bundled_environments() -> dict[str, Path]:
    """Open3D skyboxes by name (the part before ``_skybox.ktx``)."""
    res = open3d_resources()
    if res is None:
        return {}
    return {p.name[: -len("_skybox.ktx")]: p for p in sorted(res.glob("*_skybox.ktx"))}


def list_environments() -> tuple[str, ...]:
    """All registry names: Open3D's bundled skyboxes, then the synthetic maps."""
    return tuple(bundled_environments()) + SYNTHETIC_NAMES


@lru_cache(maxsize=16)
def _load_named(name: str) -> Environment:
    if name == "white":
        return make_white()
    if name == "sun":
        return make_sun()
    if name == "markers":
        return make_markers()
    return read_ktx(bundled_environments()[name], name)


def load_environment(spec: str | Path) -> Environment:
    """A registry name (see :func:`list_environments`) or a .ktx/.exr/.hdr/.pic path."""
    s = str(spec)
    if s in SYNTHETIC_NAMES or s in bundled_environments():
        return _load_named(s)
    ext = Path(s).suffix.lower()
    if ext == ".ktx":
        return read_ktx(s)
    if ext == ".exr":
        return read_exr(s)
    if ext in (".hdr", ".pic"):
        return read_hdr(s)
    if Path(s).exists():
        raise EnvMapError(f"{s}: unsupported environment file type (use {', '.join(FILE_EXTENSIONS)})")
    raise EnvMapError(f"unknown environment {s!r}; known: {', '.join(list_environments())}, "
                      f"or a path ending in {', '.join(FILE_EXTENSIONS)}")
