"""Environment-map readers, writers, orientation and registry (assets/envmaps.py)."""

from __future__ import annotations

import struct
import warnings

import numpy as np
import pytest

from translume.app.lighting import cube_seam_error
from translume.assets import envmaps as em
from translume.assets import imageio
from translume.errors import EnvMapError

KTX1 = b"\xabKTX 11\xbb\r\n\x1a\n"
GL_R11F_G11F_B10F, GL_RGB16F, GL_RGBA32F = 0x8C3A, 0x881B, 0x8814

needs_open3d = pytest.mark.skipif(not em.bundled_environments(), reason="Open3D skyboxes not installed")


def ktx_bytes(faces: np.ndarray, ifmt: int, *, order: str = "<", extra_levels: int = 0,
              kv: bytes = b"") -> bytes:
    """A KTX1 cube file written by hand: faces (6, n, n) uint32 words or (6, n, n, C) floats."""
    n = faces.shape[1]
    hdr = struct.pack(order + "13I", 0x04030201, ifmt, 1, ifmt, ifmt, ifmt, n, n, 0, 0, 6,
                      1 + extra_levels, len(kv))
    dt = {GL_R11F_G11F_B10F: "u4", GL_RGB16F: "f2", GL_RGBA32F: "f4"}[ifmt]
    face_bytes = [np.ascontiguousarray(f, dtype=order + dt).tobytes() for f in faces]
    body = struct.pack(order + "I", len(face_bytes[0])) + b"".join(face_bytes)
    for lvl in range(extra_levels):  # smaller mip levels, filled with garbage
        size = max(n >> (lvl + 1), 1)
        body += struct.pack(order + "I", size * size * 4) + b"\x55" * (6 * size * size * 4)
    return KTX1 + hdr + kv + body


# Hand-packed R11F_G11F_B10F words: (word, expected RGB).  Red bits 0-10 and green
# 11-21 are 5-bit exponent (bias 15) + 6-bit mantissa, blue 22-31 5e + 5m.
def _w(r: int, g: int, b: int) -> int:
    return r | (g << 11) | (b << 22)


HAND_WORDS = [
    (_w(15 << 6, 16 << 6, 14 << 5), (1.0, 2.0, 0.5)),
    (_w(0, 0, 0), (0.0, 0.0, 0.0)),
    (_w(15 << 6 | 32, 14 << 6 | 32, 16 << 5 | 16), (1.5, 0.75, 3.0)),
    (_w(30 << 6 | 63, 30 << 6 | 63, 30 << 5 | 31), (65024.0, 65024.0, 64512.0)),  # largest finite
    (_w(1, 63, 1), (2.0 ** -20, 63 * 2.0 ** -20, 2.0 ** -19)),  # denormals
    (_w(1 << 6, 20 << 6 | 1, 0), (2.0 ** -14, 32.0 * (1 + 1 / 64), 0.0)),
]


def test_decode_r11g11b10f_hand_packed_words():
    words = np.array([w for w, _ in HAND_WORDS], dtype=np.uint32)
    got = em.decode_r11g11b10f(words)
    assert got.dtype == np.float32 and got.shape == (len(HAND_WORDS), 3)
    np.testing.assert_array_equal(got, np.array([v for _, v in HAND_WORDS], dtype=np.float32))
    special = em.decode_r11g11b10f(np.array([_w(31 << 6, 31 << 6 | 5, 0)], dtype=np.uint32))
    assert np.isinf(special[0, 0]) and np.isnan(special[0, 1])


@pytest.mark.parametrize("order", ["<", ">"])
def test_read_ktx_hand_written_file(tmp_path, order):
    rng = np.random.default_rng(1)
    words = np.array([w for w, _ in HAND_WORDS], dtype=np.uint32)
    table = np.array([v for _, v in HAND_WORDS], dtype=np.float32)
    idx = rng.integers(0, len(words), size=(6, 4, 4))
    p = tmp_path / "cube.ktx"
    kv = struct.pack(order + "I", 8) + b"key\0val\0"
    p.write_bytes(ktx_bytes(words[idx], GL_R11F_G11F_B10F, order=order, extra_levels=2, kv=kv))
    env = em.read_ktx(p)
    assert env.kind == "cube" and env.data.shape == (6, 4, 4, 3) and not env.data.flags.writeable
    np.testing.assert_array_equal(env.data, table[idx])


@pytest.mark.parametrize("ifmt", [GL_RGB16F, GL_RGBA32F])
def test_read_ktx_float_formats(tmp_path, ifmt):
    rng = np.random.default_rng(2)
    chans = 3 if ifmt == GL_RGB16F else 4
    data = rng.random((6, 8, 8, chans)).astype(np.float16 if ifmt == GL_RGB16F else np.float32) * 10
    p = tmp_path / "f.ktx"
    p.write_bytes(ktx_bytes(data, ifmt))
    np.testing.assert_array_equal(em.read_ktx(p).data, data[..., :3].astype(np.float32))


def test_ktx_non_finite_is_an_error(tmp_path):
    faces = np.zeros((6, 2, 2), np.uint32)
    faces[3, 1, 0] = _w(31 << 6, 0, 0)  # +inf red
    p = tmp_path / "inf.ktx"
    p.write_bytes(ktx_bytes(faces, GL_R11F_G11F_B10F))
    with pytest.raises(EnvMapError, match="non-finite"):
        em.read_ktx(p)


# ------------------------------------------------------------ orientation

D4 = {
    "flipH": lambda a: a[:, ::-1], "flipV": lambda a: a[::-1], "rot180": lambda a: a[::-1, ::-1],
    "T": lambda a: a.transpose(1, 0, 2), "antiT": lambda a: a[::-1, ::-1].transpose(1, 0, 2),
    "rot90": lambda a: a.transpose(1, 0, 2)[:, ::-1], "rot270": lambda a: a.transpose(1, 0, 2)[::-1],
}


def _reoriented(faces, perm=(0, 1, 2, 3, 4, 5), per_face=None):
    out = faces[list(perm)].copy()
    for f, t in (per_face or {}).items():
        out[f] = D4[t](out[f])
    return out


@needs_open3d
@pytest.mark.parametrize("name", ["park", "pillars"])
def test_ktx_orientation_has_continuous_seams(name):
    """The stored layout (OpenGL table, no flips) is seam-continuous; every single-face
    flip/transpose and every bare face swap is clearly worse; the cube's mirror
    symmetries are invisible to seams (why the handedness check used Open3D's renderer)."""
    faces = em.load_environment(name).data
    base = cube_seam_error(faces)
    assert base < 1.2, base
    worse = []
    for f in range(6):
        for t in D4:
            worse.append(cube_seam_error(_reoriented(faces, per_face={f: t})))
    for perm in [(1, 0, 2, 3, 4, 5), (0, 1, 2, 3, 5, 4), (1, 0, 2, 3, 5, 4), (0, 1, 3, 2, 4, 5),
                 (4, 5, 2, 3, 0, 1)]:
        worse.append(cube_seam_error(_reoriented(faces, perm)))
    print(f"{name}: seam error {base:.3f}, best alternative {min(worse):.3f}")
    assert min(worse) > 1.5 * base
    mirror_x = _reoriented(faces, (1, 0, 2, 3, 4, 5), {f: "flipH" for f in range(6)})
    assert cube_seam_error(mirror_x) == pytest.approx(base, rel=1e-9)


@needs_open3d
def test_ktx_up_is_sky_and_park_sun_is_above_horizon():
    from translume.bake import cubemap

    for name in ("park", "brightday", "pillars"):
        data = em.load_environment(name).data.astype(np.float64)
        y = cubemap.texel_directions(data.shape[1])[..., 1]
        power = data.mean(-1) * cubemap.texel_solid_angles(data.shape[1])
        assert power[y > 0].sum() > power[y < 0].sum(), name
    park = em.load_environment("park").data.mean(-1)
    f, r, c = np.unravel_index(np.argmax(park), park.shape)
    sun = cubemap.texel_directions(256)[f, r, c]
    assert sun[1] > 0.15  # ~13 degrees above the horizon, on the +Z face
    assert (f, r, c) == (4, 93, 40)


# ---------------------------------------------------------------- EXR / HDR

def _test_image(h=12, w=24, seed=3):
    rng = np.random.default_rng(seed)
    img = (rng.random((h, w, 3)) * np.exp(rng.normal(0, 3, (h, w, 1)))).astype(np.float32)
    img[1:3, 1:w - 2] = [0.25, 7.0, 1000.0]  # long runs for RLE
    img[h // 2, :] = 0.0
    return img


@pytest.mark.parametrize("half", [False, True])
def test_exr_round_trip(tmp_path, half):
    img = _test_image()
    p = tmp_path / "a.exr"
    em.write_exr(p, img, half=half)
    env = em.load_environment(str(p))
    assert env.kind == "equirect" and env.notes == ()
    want = img.astype(np.float16).astype(np.float32) if half else img
    np.testing.assert_array_equal(env.data, want)


def test_exr_rgba_and_negative_values(tmp_path):
    import OpenEXR

    img = _test_image()
    img[0, 0, 1] = -2.0
    rgba = np.concatenate([img, np.ones(img.shape[:2] + (1,), np.float32)], axis=-1)
    p = tmp_path / "rgba.exr"
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 {"RGBA": rgba}).write(str(p))
    with pytest.warns(em.EnvMapWarning, match="negative"):
        env = em.read_exr(p)
    assert env.data[0, 0, 1] == 0.0 and any("negative" in n for n in env.notes)
    np.testing.assert_array_equal(env.data[1:], img[1:])


def test_exr_nan_is_an_error(tmp_path):
    img = _test_image()
    img[3, 3, 0] = np.nan
    p = tmp_path / "nan.exr"
    with pytest.raises(EnvMapError, match="non-finite"):
        em.write_exr(p, img)  # the writer refuses NaN itself ...
    import OpenEXR

    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 {"RGB": img}).write(str(p))  # ... so write the bad file directly
    with pytest.raises(EnvMapError, match="non-finite"):
        em.read_exr(p)


@pytest.mark.parametrize("rle", [True, False])
def test_hdr_round_trip_within_rgbe_precision(tmp_path, rle):
    img = _test_image(h=16, w=32)
    p = tmp_path / "a.hdr"
    em.write_hdr(p, img, rle=rle)
    raw = p.read_bytes()
    body = raw[raw.index(b"-Y 16 +X 32\n") + 12:]
    assert (body[:2] == b"\x02\x02") == rle
    assert len(body) < 16 * 32 * 4 if rle else len(body) == 16 * 32 * 4  # the runs compressed
    got = em.load_environment(p).data
    tol = img.max(axis=-1, keepdims=True) / 256.0 + 1e-30  # RGBE: 8-bit mantissa of the max channel
    assert np.all(np.abs(got - img) <= tol)
    np.testing.assert_array_equal(got[8], 0.0)


def test_hdr_other_orientation_exposure_and_flat_small_width(tmp_path):
    img = _test_image(h=3, w=6)  # width < 8: always flat scanlines
    rgbe = imageio.float_to_rgbe(img)
    p = tmp_path / "b.hdr"
    p.write_bytes(b"#?RGBE\nFORMAT=32-bit_rle_rgbe\nEXPOSURE=2.0\n\n+Y 3 -X 6\n" + rgbe[::-1, ::-1].tobytes())
    got = em.read_hdr(p).data
    assert np.all(np.abs(got * 2.0 - img) <= img.max(axis=-1, keepdims=True) / 256.0)


# ---------------------------------------------------------------- damage

def _damaged_files(tmp_path):
    good_ktx = ktx_bytes(np.zeros((6, 4, 4), np.uint32), GL_R11F_G11F_B10F)
    em.write_hdr(tmp_path / "g.hdr", _test_image(h=6, w=16), rle=True)
    em.write_hdr(tmp_path / "f.hdr", _test_image(h=6, w=16), rle=False)
    em.write_exr(tmp_path / "g.exr", _test_image())
    hdr, flat, exr = ((tmp_path / n).read_bytes() for n in ("g.hdr", "f.hdr", "g.exr"))
    one_face = bytearray(good_ktx)
    struct.pack_into("<I", one_face, 12 + 40, 1)
    bad_fmt = bytearray(good_ktx)
    struct.pack_into("<I", bad_fmt, 12 + 16, 0x8058)  # GL_RGBA8
    return {
        "ktx_truncated.ktx": (good_ktx[: len(good_ktx) // 2], "truncated"),
        "ktx_header.ktx": (good_ktx[:40], "truncated"),
        "ktx_magic.ktx": (b"\xabKTX 12" + good_ktx[7:], "bad magic"),
        "ktx_faces.ktx": (bytes(one_face), "not a cube map"),
        "ktx_format.ktx": (bytes(bad_fmt), "unsupported glInternalFormat"),
        "hdr_truncated.hdr": (hdr[:-30], "truncated"),
        "hdr_flat_truncated.hdr": (flat[:-5], "truncated"),
        "hdr_magic.hdr": (b"P6" + hdr[2:], "bad magic"),
        "hdr_format.hdr": (hdr.replace(b"32-bit_rle_rgbe", b"32-bit_rle_xyze"), "unsupported"),
        "hdr_header.hdr": (hdr[:20], "truncated"),
        "exr_truncated.exr": (exr[: len(exr) * 2 // 3], "damaged"),
        "exr_magic.exr": (b"\0\0\0\0" + exr[4:], "bad magic"),
        "empty.exr": (b"", "bad magic"),
    }


def test_damaged_files_raise_one_line_envmap_error(tmp_path):
    for name, (data, why) in _damaged_files(tmp_path).items():
        p = tmp_path / name
        p.write_bytes(data)
        with pytest.raises(EnvMapError) as info:
            em.load_environment(str(p))
        msg = str(info.value)
        assert why in msg and "\n" not in msg and str(p) in msg, (name, msg)


def test_missing_unknown_and_bad_shapes(tmp_path):
    with pytest.raises(EnvMapError, match="file not found"):
        em.load_environment(str(tmp_path / "nope.hdr"))
    with pytest.raises(EnvMapError, match="unknown environment 'nope'.*white"):
        em.load_environment("nope")
    (tmp_path / "x.png").write_bytes(b"\x89PNG")
    with pytest.raises(EnvMapError, match="unsupported environment file type"):
        em.load_environment(str(tmp_path / "x.png"))
    em.write_exr(tmp_path / "tall.exr", np.ones((8, 4, 3), np.float32))
    with pytest.raises(EnvMapError, match="not a lat-long"):
        em.load_environment(str(tmp_path / "tall.exr"))
    em.write_exr(tmp_path / "wide.exr", np.ones((4, 12, 3), np.float32))
    with pytest.warns(em.EnvMapWarning, match="not 2:1"):
        assert em.load_environment(str(tmp_path / "wide.exr")).notes
    with pytest.raises(EnvMapError, match="shape"):
        em.Environment("cube", np.ones((5, 4, 4, 3)), "x", "test")
    with pytest.raises(EnvMapError, match="zero size"):
        em.write_hdr(tmp_path / "z.hdr", np.ones((0, 0, 3)))


# -------------------------------------------------------------- registry

def test_registry_names_and_synthetic_maps():
    names = em.list_environments()
    assert names[-3:] == ("white", "sun", "markers")
    if em.bundled_environments():
        for n in ("park", "hall", "pillars", "crossroads", "konzerthaus", "nightlights", "streetlamp",
                  "brightday", "default"):
            assert n in names
    white = em.load_environment("white")
    assert white.kind == "equirect" and np.all(white.data == 1.0)
    assert em.load_environment("white") is white  # cached, read-only
    sun = em.load_environment("sun")
    d = em.equirect_directions(*sun.data.shape[:2])
    lit = sun.data[..., 0] == em.SUN_RADIANCE
    assert 3 <= lit.sum() <= 20
    assert np.degrees(np.arccos(np.clip(d[lit] @ np.array(em.SUN_DIRECTION), -1, 1))).max() <= em.SUN_RADIUS_DEG
    np.testing.assert_array_equal(np.unique(sun.data), np.float32([em.SUN_GROUND, em.SUN_SKY, em.SUN_RADIANCE]))


def test_latlong_mapping():
    np.testing.assert_allclose(em.latlong_to_direction(np.array([0.0, np.pi / 2, np.pi / 2]),
                                                       np.array([0.0, 0.0, np.pi / 2])),
                               [[0, 1, 0], [0, 0, -1], [1, 0, 0]], atol=1e-15)  # +Y up, phi = 0 at -Z
    rng = np.random.default_rng(7)
    theta, phi = rng.uniform(0.01, np.pi - 0.01, 100), rng.uniform(0, 2 * np.pi, 100)
    d = em.latlong_to_direction(theta, phi)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-15)
    t2, p2 = em.direction_to_latlong(d)
    np.testing.assert_allclose(t2, theta, atol=1e-12)
    np.testing.assert_allclose(p2, phi, atol=1e-12)


def test_equirect_directions_follow_the_mitsuba_formula():
    d = em.equirect_directions(4, 8)
    row, col = 1, 3
    theta, phi = np.pi * 1.5 / 4, 2 * np.pi * 3.5 / 8
    want = [np.sin(phi) * np.sin(theta), np.cos(theta), -np.cos(phi) * np.sin(theta)]
    np.testing.assert_allclose(d[row, col], want, atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0)


RENDER_SCRIPT = r"""
import sys, numpy as np, open3d as o3d
r = o3d.visualization.rendering.OffscreenRenderer(128, 128)
r.scene.scene.set_indirect_light(sys.argv[1])
r.scene.show_skybox(True)
out = {}
for name, fwd, up in [("px", [1, 0, 0], [0, 1, 0]), ("nx", [-1, 0, 0], [0, 1, 0]),
                      ("nz", [0, 0, -1], [0, 1, 0]), ("py", [0, 1, 0], [0, 0, 1])]:
    r.setup_camera(90.0, np.array(fwd, float), np.zeros(3), np.array(up, float))
    out[name] = np.asarray(r.render_to_image())
np.savez(sys.argv[2], **out)
"""


@needs_open3d
@pytest.mark.gui
@pytest.mark.slow
def test_ktx_handedness_matches_open3d_renderer(tmp_path):
    """Open3D's own skybox render looking along +X, -X, -Z, +Y matches our reading of
    park_skybox.ktx, and not its X or Z mirror (which seams cannot tell apart)."""
    import subprocess
    import sys

    from translume.bake import cubemap

    out = tmp_path / "views.npz"
    prefix = str(em.bundled_environments()["park"])[: -len("_skybox.ktx")]
    try:
        subprocess.run([sys.executable, "-c", RENDER_SCRIPT, prefix, str(out)], timeout=120,
                       capture_output=True, check=True)
    except (subprocess.SubprocessError, OSError) as e:
        pytest.skip(f"Open3D offscreen rendering unavailable: {type(e).__name__}")
    views = np.load(out)
    lum = np.log1p(em.load_environment("park").data.mean(-1))
    n = 128
    x = (np.arange(n) + 0.5) / n * 2 - 1
    X, Y = np.meshgrid(x, -x)  # image row 0 at the top, right = forward x up
    for name, fwd, up in [("px", [1, 0, 0], [0, 1, 0]), ("nx", [-1, 0, 0], [0, 1, 0]),
                          ("nz", [0, 0, -1], [0, 1, 0]), ("py", [0, 1, 0], [0, 0, 1])]:
        fwd, up = np.array(fwd, float), np.array(up, float)
        d = fwd + X[..., None] * np.cross(fwd, up) + Y[..., None] * up
        img = views[name].astype(float).mean(-1).ravel()
        corr = {}
        for label, m in (("ours", [1, 1, 1]), ("mirror_x", [-1, 1, 1]), ("mirror_z", [1, 1, -1])):
            f, r, c = cubemap.direction_to_texel(d * m, 256)
            corr[label] = np.corrcoef(lum[f, r, c].ravel(), img)[0, 1]
        assert corr["ours"] > 0.8 and corr["ours"] > max(corr["mirror_x"], corr["mirror_z"]) + 0.4, (name, corr)
