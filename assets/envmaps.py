"""Environment maps: readers, writers, synthetic maps and the registry.

Every map becomes an :class:`Environment` holding linear radiance (float32):

* ``kind="equirect"``: ``(H, W, 3)``, the Mitsuba 3 ``envmap`` mapping of
  docs/design.md section 4: pixel ``(row, col)`` has centre ``u = (col+0.5)/W``,
  ``v = (row+0.5)/H``, ``phi = 2 pi u``, ``theta = pi v`` and direction
  ``d = (sin phi sin theta, cos theta, -cos phi sin theta)``; +Y is up, row 0
  the zenith.
* ``kind="cube"``: ``(6, N, N, 3)`` in :mod:`bake.cubemap`'s layout (faces
  ``+X..-Z``, row index = ``t``, column = ``s``, OpenGL face table).

KTX orientation (Open3D / Filament ``*_skybox.ktx``).  The file's faces and
rows are used exactly as stored: file face ``k`` is cube face ``k`` and file
row ``r`` (first row first) is ``t``-row ``r``; no flip, transpose or swap.
Evidence (``tests/test_envmaps.py`` keeps the first two as tests):

1. Seams: :func:`translume.app.lighting.cube_seam_error` is ~0.6-1.0 for park, pillars and hall read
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
import struct
import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from translume.assets import imageio
from translume.errors import EnvMapError, ImageError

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


@contextmanager
def _as_envmap_error():
    """Image file errors (``assets.imageio``) re-raised as EnvMapError, their one-line text kept."""
    try:
        yield
    except EnvMapError:
        raise
    except ImageError as exc:
        raise EnvMapError(str(exc)) from None


def _read_bytes(path: str | Path) -> bytes:
    with _as_envmap_error():
        return imageio.read_bytes(path)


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


# ------------------------------------------------------- OpenEXR and Radiance HDR
# (the files are read and written by assets.imageio; here they become validated maps)

def read_exr(path: str | Path, name: str | None = None) -> Environment:
    """Read an OpenEXR lat-long map (R, G, B half/float; alpha ignored; Y alone = grey)."""
    with _as_envmap_error():
        header, chans = imageio.open_exr(path)
        import OpenEXR  # imported by open_exr already

        if header.get("envmap") == OpenEXR.ENVMAP_CUBE:
            raise EnvMapError(f"{path}: OpenEXR cube-map layout is not supported; use a lat-long map")
        planes = imageio.exr_rgb_planes(chans, path)
    return _finish("equirect", np.stack(planes, axis=-1), name or Path(path).stem, str(path), [])


def _writable(image: np.ndarray, path: str | Path, what: str) -> np.ndarray:
    """The lat-long map ``image`` as :func:`_sanitize` leaves it, float32 (H, W, 3) radiance;
    EnvMapError (naming ``what``, the writer) for any other shape."""
    img, _ = _sanitize(image, str(path))
    if img.ndim != 3 or img.shape[2] != 3:
        raise EnvMapError(f"{path}: {what} needs (H, W, 3), got {img.shape}")
    return img


def write_exr(path: str | Path, image: np.ndarray, *, half: bool = False) -> None:
    """Write a lat-long map (H, W, 3) as an OpenEXR file (float or half), through
    :func:`translume.assets.imageio.write_exr`, after the checks every loaded map gets
    (NaN/inf refused, negative values clamped)."""
    img = _writable(image, path, "write_exr")
    with _as_envmap_error():
        imageio.write_exr(path, img, half=half)


def read_hdr(path: str | Path, name: str | None = None) -> Environment:
    """Read a Radiance RGBE (.hdr/.pic) lat-long map (:func:`translume.assets.imageio.read_hdr`)."""
    with _as_envmap_error():
        img = imageio.read_hdr(path)
    return _finish("equirect", img, name or Path(path).stem, str(path), [])


def write_hdr(path: str | Path, image: np.ndarray, *, rle: bool = True) -> None:
    """Write a lat-long map (H, W, 3) as Radiance RGBE (:func:`translume.assets.imageio.write_hdr`),
    after the checks every loaded map gets."""
    img = _writable(image, path, "write_hdr")
    with _as_envmap_error():
        imageio.write_hdr(path, img, rle=rle)


# ----------------------------------------------------------- lat-long mapping
# The one home of the mapping (docs/design.md section 4): bake.spherical's users, the
# lighting, the reference renderer and the viewer's sky import it from here.

def latlong_to_direction(theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Unit directions ``(..., 3)`` float64 of polar angles ``theta`` (from +Y, rad) and
    azimuths ``phi`` (rad; broadcast together): ``(sin phi sin theta, cos theta,
    -cos phi sin theta)``, Mitsuba 3's ``envmap`` with ``phi = 2 pi u``, ``theta = pi v``."""
    st, ct = np.sin(theta), np.cos(theta)
    sp, cp = np.sin(phi), np.cos(phi)
    return np.stack(np.broadcast_arrays(sp * st, ct, -cp * st), axis=-1)


def direction_to_latlong(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(theta in [0, pi], phi in [0, 2 pi)) in rad, each ``(...)`` float64, of unit directions
    ``d (..., 3)``: the inverse of :func:`latlong_to_direction`."""
    d = np.asarray(d, dtype=np.float64)
    theta = np.arccos(np.clip(d[..., 1], -1.0, 1.0))
    phi = np.mod(np.arctan2(d[..., 0], -d[..., 2]), 2.0 * np.pi)
    return theta, phi


def equirect_directions(height: int, width: int) -> np.ndarray:
    """Unit centre direction of every lat-long pixel, ``u = (col + 0.5) / W``,
    ``v = (row + 0.5) / H`` (:func:`latlong_to_direction`): (H, W, 3) float64."""
    theta = np.pi * (np.arange(height) + 0.5) / height
    phi = 2.0 * np.pi * (np.arange(width) + 0.5) / width
    return latlong_to_direction(theta[:, None], phi[None, :])


# ----------------------------------------------------------- synthetic maps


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
