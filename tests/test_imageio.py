"""Image files and tone mapping (no GL needed): EXR float round trip, PNG/JPEG/TIFF through Pillow, alpha, tonemap."""

import struct
import zlib

import numpy as np
import pytest

from translume.app.imageio import save_image, srgb_oetf, tonemap
from translume.assets.imageio import (PNG_SIGNATURE, decode_png, encode_png, read_exr, read_png, write_exr,
                                      write_png)
from translume.errors import TranslumeError


def _hard_floats(rng, shape):
    """float32 values that stress a codec: signs, tiny, huge, denormals, +-inf."""
    a = (rng.standard_normal(shape) * 10.0 ** rng.uniform(-30, 30, shape)).astype(np.float32)
    flat = a.reshape(-1)
    flat[:6] = [0.0, -0.0, np.inf, -np.inf, np.float32(1e-42), np.finfo(np.float32).max]
    return a


def test_exr_round_trip_is_bit_exact(tmp_path):
    rng = np.random.default_rng(1)
    img = _hard_floats(rng, (7, 11, 3))
    img[3, 4, 1] = np.nan
    path = tmp_path / "a.exr"
    write_exr(path, img)
    back = read_exr(path)
    assert back.dtype == np.float32 and back.shape == img.shape
    np.testing.assert_array_equal(back.view(np.uint32)[~np.isnan(img)], img.view(np.uint32)[~np.isnan(img)])
    assert np.isnan(back[3, 4, 1])


def test_exr_channels_are_float_rgb_with_row0_first(tmp_path):
    import OpenEXR

    img = np.zeros((4, 5, 3), np.float32)
    img[0] = (1.0, 2.0, 3.0)  # top row
    path = tmp_path / "top.exr"
    write_exr(path, img)
    with OpenEXR.File(str(path), separate_channels=True) as exr:
        channels = exr.channels()
        assert sorted(channels) == ["B", "G", "R"]
        assert all(ch.type() == OpenEXR.FLOAT for ch in channels.values())
        assert exr.header()["lineOrder"] == OpenEXR.INCREASING_Y
        np.testing.assert_array_equal(channels["G"].pixels[0], 2.0)  # first scan line = row 0
        np.testing.assert_array_equal(channels["G"].pixels[1:], 0.0)


def test_read_exr_half_channels_as_float32(tmp_path):
    import OpenEXR

    planes = {c: np.full((3, 2), v, np.float16) for c, v in zip("RGB", (0.5, 1.5, 1024.0))}
    path = tmp_path / "half.exr"
    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, planes) as f:
        f.write(str(path))
    back = read_exr(path)
    assert back.dtype == np.float32
    np.testing.assert_array_equal(back[1, 1], [0.5, 1.5, 1024.0])


def test_read_exr_missing_file_is_one_line(tmp_path):
    with pytest.raises(TranslumeError) as info:
        read_exr(tmp_path / "nope.exr")
    assert "\n" not in str(info.value) and "nope.exr" in str(info.value)


def test_tonemap_reference_values():
    x = np.array([0.0, 0.0031308, 0.5, 1.0, 2.0, -1.0, np.nan, np.inf], np.float32)
    out = tonemap(x.reshape(1, -1, 1).repeat(3, axis=2))[0, :, 0]
    expected = [0, round(255 * 0.0031308 * 12.92), round(255 * (1.055 * 0.5 ** (1 / 2.4) - 0.055)),
                255, 255, 0, 0, 255]
    assert out.dtype == np.uint8
    assert out.tolist() == expected
    assert tonemap(np.full((1, 1, 3), 0.25, np.float32), exposure_ev=1.0)[0, 0, 0] == out[2]


def test_tonemap_equals_its_formula_everywhere():
    """The threshold-counting kernel against the float64 formula: wide random values in both
    dtypes, every byte threshold and its neighbouring floats, non-finite values, exposures."""
    from translume.app.imageio import byte_thresholds, tonemap_formula

    t = byte_thresholds()
    assert t.shape == (255,) and np.all(np.diff(t) > 0) and 0 < t[0] and t[-1] <= 1.0
    rng = np.random.default_rng(5)
    edges = np.concatenate([t, np.nextafter(t, 0), np.nextafter(t, 2), [0.0, 1.0, np.nextafter(1.0, 2)]])
    wide = np.concatenate([rng.uniform(-0.1, 1.2, 40000), 10 ** rng.uniform(-8, 3, 40000),
                           [np.nan, np.inf, -np.inf, -0.0, 5e-324, 1e308]])
    for values, evs in ((edges, (0.0,)), (wide, (0.0, -3.25, 1.0, 7.5, -40.0, 40.0, 1000.0))):
        img = values.reshape(1, -1, 1).repeat(3, axis=2)
        for dtype in (np.float64, np.float32):
            with np.errstate(over="ignore", invalid="ignore"):
                x = img.astype(dtype)
                for ev in evs:
                    np.testing.assert_array_equal(tonemap(x, ev), tonemap_formula(x, ev), err_msg=f"{dtype} {ev}")
    ints = rng.integers(0, 3, (4, 5, 3))  # integer images go through float64
    np.testing.assert_array_equal(tonemap(ints), tonemap_formula(ints))
    strided = rng.uniform(0, 1, (6, 8, 3))[::2, ::3]
    np.testing.assert_array_equal(tonemap(strided, 0.5), tonemap_formula(strided, 0.5))


def test_srgb_oetf_is_continuous_at_the_knee():
    knee = 0.0031308
    lo, hi = srgb_oetf(np.array([knee * (1 - 1e-9), knee * (1 + 1e-9)]))
    assert abs(hi - lo) < 1e-6


def test_tonemap_monotone_in_input_and_exposure():
    ramp = np.concatenate([[-1.0, 0.0], np.geomspace(1e-6, 1e3, 4000)]).astype(np.float32)
    img = ramp.reshape(1, -1, 1).repeat(3, axis=2)
    out = tonemap(img)[0, :, 0].astype(int)
    assert np.all(np.diff(out) >= 0) and out[0] == 0 and out[-1] == 255
    assert len(np.unique(out)) == 256  # every code is reached
    values = np.array([[[0.001, 0.05, 0.4]]], np.float32)
    by_ev = np.stack([tonemap(values, ev)[0, 0].astype(int) for ev in np.linspace(-6, 6, 49)])
    assert np.all(np.diff(by_ev, axis=0) >= 0)
    assert np.all(by_ev[0] < by_ev[-1])


def test_png_round_trip(tmp_path):
    rng = np.random.default_rng(2)
    img = rng.integers(0, 256, (13, 17, 3), dtype=np.uint8)
    path = tmp_path / "a.png"
    write_png(path, img)
    back = read_png(path)
    assert back.dtype == np.uint8
    np.testing.assert_array_equal(back, img)


def _chunks(data: bytes) -> list[tuple[bytes, bytes]]:
    """(type, body) of every chunk of a PNG, checking each CRC."""
    out, pos = [], len(PNG_SIGNATURE)
    while pos < len(data):
        (length, kind) = struct.unpack(">I4s", data[pos:pos + 8])
        body = data[pos + 8:pos + 8 + length]
        (crc,) = struct.unpack(">I", data[pos + 8 + length:pos + 12 + length])
        assert zlib.crc32(kind + body) & 0xFFFFFFFF == crc, kind
        out.append((kind, body))
        pos += 12 + length
    return out


def test_png_is_8bit_rgb_tagged_srgb():
    img = np.zeros((2, 3, 3), np.uint8)
    img[0, 0] = (255, 0, 0)  # top-left red
    data = encode_png(img)
    assert data.startswith(PNG_SIGNATURE)
    chunks = _chunks(data)
    kinds = [k for k, _ in chunks]
    assert kinds[0] == b"IHDR" and kinds[-1] == b"IEND"
    assert struct.unpack(">IIBBBBB", chunks[0][1]) == (3, 2, 8, 2, 0, 0, 0)  # 8-bit RGB, no interlace
    assert b"sRGB" in kinds and kinds.index(b"sRGB") < kinds.index(b"IDAT")
    assert dict(chunks)[b"sRGB"] == b"\x00"  # perceptual intent
    assert struct.unpack(">I", dict(chunks)[b"gAMA"]) == (45455,)
    np.testing.assert_array_equal(decode_png(data), img)  # top-left stays top-left


def test_png_alpha_channel_round_trips(tmp_path):
    rng = np.random.default_rng(5)
    img = rng.integers(0, 256, (9, 11, 3), dtype=np.uint8)
    a = rng.integers(0, 256, (9, 11), dtype=np.uint8)
    write_png(tmp_path / "a.png", img, a)
    data = (tmp_path / "a.png").read_bytes()
    assert struct.unpack(">IIBBBBB", _chunks(data)[0][1])[3] == 6  # colour type RGBA
    rgb, alpha = read_png(tmp_path / "a.png", alpha=True)
    np.testing.assert_array_equal(rgb, img)
    np.testing.assert_array_equal(alpha, a)
    _, opaque = decode_png(encode_png(img), alpha=True)
    assert (opaque == 255).all()


def test_png_damage_is_reported():
    data = bytearray(encode_png(np.full((4, 4, 3), 7, np.uint8)))
    data[40] ^= 0xFF
    with pytest.raises(TranslumeError, match="CRC|corrupt|truncated"):
        decode_png(bytes(data))
    with pytest.raises(TranslumeError, match="not a PNG"):
        decode_png(b"GIF89a....")
    with pytest.raises(ValueError, match="uint8"):
        encode_png(np.zeros((2, 2, 3), np.float32))


def test_save_image_dispatch(tmp_path):
    img = np.array([[[0.0, 0.5, 4.0]]], np.float32)
    save_image(tmp_path / "a.exr", img, exposure_ev=3.0)
    np.testing.assert_array_equal(read_exr(tmp_path / "a.exr"), img)  # EXR stays linear
    save_image(tmp_path / "b.PNG", img, exposure_ev=-2.0)
    np.testing.assert_array_equal(read_png(tmp_path / "b.PNG"), tonemap(img, -2.0))
    with pytest.raises(TranslumeError) as info:
        save_image(tmp_path / "c.gif", img)
    assert "\n" not in str(info.value) and ".gif" in str(info.value)
    with pytest.raises(TranslumeError):
        save_image(tmp_path / "missing-dir" / "d.png", img)


def test_auto_exposure_maps_the_percentile_to_the_target():
    from translume.app.imageio import auto_exposure

    rng = np.random.default_rng(0)
    img = rng.uniform(0.0, 1.0, size=(64, 64, 3)) * 37.0
    ev = auto_exposure(img, percentile=98.0, target=0.85)
    lum = img.reshape(-1, 3) @ np.array([0.2126, 0.7152, 0.0722])
    assert np.isclose(np.percentile(lum, 98.0) * 2.0 ** ev, 0.85)
    assert auto_exposure(img * 4.0) == pytest.approx(ev - 2.0)  # 4x brighter -> 2 stops less
    assert auto_exposure(np.zeros((4, 4, 3))) == 0.0
    assert auto_exposure(np.full((4, 3), np.nan)) == 0.0


def test_jpeg_and_tiff_outputs(tmp_path):
    from translume.assets.imageio import read_image

    y, x = np.mgrid[0:16, 0:20] / 20.0
    img = np.stack([x, y, 0.5 * (x + y)], axis=-1).astype(np.float32) ** 2  # smooth, as JPEG likes
    want = tonemap(img, 0.5)
    save_image(tmp_path / "a.tif", img, 0.5)
    np.testing.assert_array_equal(read_image(tmp_path / "a.tif"), want)  # lossless
    save_image(tmp_path / "a.jpg", img, 0.5)
    back = read_image(tmp_path / "a.jpg")
    assert back.shape == want.shape and np.abs(back.astype(int) - want.astype(int)).mean() < 4
    assert (tmp_path / "a.jpg").read_bytes()[:2] == b"\xff\xd8"


def test_alpha_in_every_format_that_has_one(tmp_path):
    from translume.assets.imageio import read_image

    cov = np.array([[0.0, 0.5, 1.0, 1.0]], np.float32)
    colour = np.array([[[0.3, 0.3, 0.3]]], np.float32) * cov[..., None]  # premultiplied, as rendered
    save_image(tmp_path / "a.exr", colour, 0.0, alpha=cov)
    rgb, a = read_exr(tmp_path / "a.exr", alpha=True)
    np.testing.assert_array_equal(a, cov)
    np.testing.assert_array_equal(rgb, colour)  # EXR keeps the premultiplied colour
    for name in ("a.png", "a.tif"):
        save_image(tmp_path / name, colour, 0.0, alpha=cov)
        rgb8, a8 = read_image(tmp_path / name, alpha=True)
        assert a8.tolist() == [[0, 128, 255, 255]]
        # straight alpha: the half-covered pixel has the object's full colour
        assert rgb8[0, 1].tolist() == rgb8[0, 2].tolist() == tonemap(np.full((1, 1, 3), 0.3, np.float32))[0, 0].tolist()
    with pytest.raises(TranslumeError, match="alpha"):
        save_image(tmp_path / "a.jpg", colour, 0.0, alpha=cov)


def test_one_image_module_one_error_type(tmp_path):
    """EXR/HDR files go through assets.imageio for renders and environment maps alike; its
    errors are ImageErrors, and an environment map's are EnvMapErrors (an ImageError too)."""
    from translume.assets import envmaps, imageio
    from translume.errors import EnvMapError, ImageError

    assert issubclass(EnvMapError, ImageError) and issubclass(ImageError, TranslumeError)
    img = (np.random.default_rng(2).random((4, 8, 3)) * 100.0).astype(np.float32)
    envmaps.write_exr(tmp_path / "e.exr", img)
    np.testing.assert_array_equal(read_exr(tmp_path / "e.exr"), envmaps.read_exr(tmp_path / "e.exr").data)
    imageio.write_hdr(tmp_path / "e.hdr", img, rle=True)
    np.testing.assert_array_equal(imageio.read_hdr(tmp_path / "e.hdr"), envmaps.read_hdr(tmp_path / "e.hdr").data)
    bad = tmp_path / "bad.exr"
    bad.write_bytes(b"\x76\x2f\x31\x01" + b"\0" * 40)
    with pytest.raises(ImageError) as direct:
        read_exr(bad)
    with pytest.raises(EnvMapError) as as_map:
        envmaps.load_environment(str(bad))
    assert str(direct.value) == str(as_map.value) and "\n" not in str(direct.value)
