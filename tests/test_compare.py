"""`translume compare`: the metrics on synthetic images with known answers, the masked blur,
the false-colour image and the command line."""

import json

import numpy as np
import pytest

from translume.app.compare import compare_images, difference_image, luminance
from translume.errors import TranslumeError


def _disc(n=48, r=16):
    yy, xx = np.mgrid[:n, :n]
    return (yy - n / 2 + 0.5) ** 2 + (xx - n / 2 + 0.5) ** 2 < r * r


def _image(n=48, rgb=(0.5, 0.3, 0.2)):
    yy, xx = np.mgrid[:n, :n]
    shade = 0.5 + 0.5 * xx / n  # a gradient, so that nothing is constant
    return shade[..., None] * np.asarray(rgb)[None, None, :]


def test_identical_images_have_no_error():
    b = _image()
    r = compare_images(b.copy(), b, _disc())
    assert r["mean_error"] == 0 and r["mae"] == 0 and r["mae_unblurred"] == 0 and r["colour_error"] == 0
    assert r["channel_ratios"] == [1.0, 1.0, 1.0] and r["pixels"] > 600


def test_uniform_scale_is_the_mean_error_and_the_mae():
    b = _image()
    r = compare_images(1.1 * b, b, _disc())
    assert r["mean_error"] == pytest.approx(0.1, abs=1e-12)
    assert r["mae"] == pytest.approx(0.1, abs=1e-12) and r["mae_unblurred"] == pytest.approx(0.1, abs=1e-12)
    np.testing.assert_allclose(r["channel_ratios"], [1.1] * 3, rtol=1e-12)
    assert r["colour_error"] == pytest.approx(0.0, abs=1e-12)
    r = compare_images(0.8 * b, b)  # no mask: the whole image
    assert r["mean_error"] == pytest.approx(-0.2) and r["pixels"] == 48 * 48


def test_one_channel_off_is_a_colour_error():
    b = _image(rgb=(0.4, 0.4, 0.4))
    a = b * [1.2, 1.0, 1.0]
    r = compare_images(a, b, _disc())
    lum_ratio = 1.0 + 0.2 * 0.2126  # grey: the red channel's share of the luminance
    assert r["mean_error"] == pytest.approx(lum_ratio - 1.0, rel=1e-9)
    np.testing.assert_allclose(r["channel_ratios"], [1.2, 1.0, 1.0], rtol=1e-12)
    assert r["colour_error"] == pytest.approx(1.2 / lum_ratio - 1.0, rel=1e-9)


def test_a_pattern_with_the_same_mean_has_no_mean_error_but_an_mae():
    b = _image(rgb=(0.3, 0.3, 0.3))
    m = np.ones(b.shape[:2], bool)
    stripes = np.where((np.arange(48) // 8) % 2 == 0, 1.2, 0.8)[None, :, None]  # +-20%, wide: blur keeps it
    a = b * stripes
    r = compare_images(a, b, m, erode=0, blur=0.0)
    assert abs(r["mean_error"]) < 0.02 and r["mae"] == pytest.approx(0.2, rel=0.02)


def test_blur_takes_down_monte_carlo_noise():
    """White noise of sigma s per pixel: E|n| = s sqrt(2/pi); a Gaussian blur of 1 px leaves
    s / (2 sqrt(pi)) of it, so the blurred MAE is ~0.28 of the raw one (no mean error)."""
    rng = np.random.default_rng(1)
    n = 256
    b = np.full((n, n, 3), 0.5)
    a = b + rng.normal(0.0, 0.05, (n, n, 1)) * [1, 1, 1]
    r = compare_images(a, b, np.ones((n, n), bool), erode=3)
    assert r["mae_unblurred"] == pytest.approx(0.1 * np.sqrt(2 / np.pi), rel=0.03)
    assert r["mae"] == pytest.approx(r["mae_unblurred"] / (2 * np.sqrt(np.pi)), rel=0.08)
    assert abs(r["mean_error"]) < 0.002


def test_outside_the_mask_nothing_counts_and_nothing_leaks_in():
    b = _image()
    m = _disc()
    a = b.copy()
    a[~m] = 100.0  # a different background: neither the region nor the blur may see it
    r = compare_images(a, b, m, blur=2.0)
    assert r["mean_error"] == 0 and r["mae"] == pytest.approx(0.0, abs=1e-12)
    # erosion: a one-pixel ring along the silhouette, wrong in A, counts only with --erode 0
    ring = m & ~__import__("scipy.ndimage", fromlist=["binary_erosion"]).binary_erosion(m)
    a = b.copy()
    a[ring] *= 3.0
    assert compare_images(a, b, m, erode=1, blur=0.0)["mae"] == 0
    assert compare_images(a, b, m, erode=0, blur=0.0)["mae"] > 0.1


def test_bad_inputs_are_one_line_errors():
    b = _image()
    cases = [((b[:10], b, None), "differ in size"),
             ((b, b, np.zeros((48, 48), bool)), "no pixels"),
             ((b, b, np.ones((10, 10), bool)), "mask is"),
             ((b, 0 * b, None), "black"),
             ((b * np.nan, b, None), "NaN"),
             ((b[..., 0], b, None), "(H, W, 3)")]
    for args, msg in cases:
        with pytest.raises(TranslumeError, match=msg.replace("(", r"\(").replace(")", r"\)")) as info:
            compare_images(*args)
        assert "\n" not in str(info.value)


def test_difference_image_colours():
    b = _image(rgb=(0.3, 0.3, 0.3))
    m = _disc()
    a = b.copy()
    a[:, :24] *= 1.5   # left half brighter: red
    a[:, 24:] *= 0.5   # right half darker: blue
    img = difference_image(a, b, m, blur=0.0, scale=0.25)
    assert img.shape == (48, 48, 3) and img.dtype == np.uint8
    left, right = img[24, 14], img[24, 34]
    assert left[0] > 200 and left[2] < 60 and right[2] > 200 and right[0] < 60
    same = difference_image(b, b, m, blur=0.0, erode=0)
    assert np.all(same[m] == 255)  # agreement is white
    outside = same[~m]
    assert np.all(outside[:, 0] == outside[:, 1]) and outside.max() <= 128  # dim grey


def test_cli_json_png_and_mask(tmp_path, capsys):
    from translume.app.cli import main
    from translume.assets.imageio import read_png, write_exr
    from translume.app.reference import write_mask

    b = _image().astype(np.float32)
    m = _disc()
    write_exr(tmp_path / "b.exr", b)
    write_exr(tmp_path / "a.exr", (1.05 * b).astype(np.float32))
    write_mask(tmp_path / "m.png", m)
    rc = main(["compare", str(tmp_path / "a.exr"), str(tmp_path / "b.exr"), "--mask", str(tmp_path / "m.png"),
               "--json", "--png", str(tmp_path / "d.png")])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    r = json.loads(cap.out)
    assert r["mean_error"] == pytest.approx(0.05, abs=1e-6) and r["mae"] == pytest.approx(0.05, abs=1e-6)
    assert r["pixels"] == compare_images(b, b, m)["pixels"]
    assert read_png(tmp_path / "d.png").shape == (48, 48, 3)
    # an EXR mask reads the same
    write_mask(tmp_path / "m.exr", m)
    rc = main(["compare", str(tmp_path / "a.exr"), str(tmp_path / "b.exr"), "--mask", str(tmp_path / "m.exr")])
    out = capsys.readouterr().out
    assert rc == 0 and "+5.00%" in out and "channel ratios" in out


@pytest.mark.parametrize("args,msg", [
    (["a.png", "b.exr"], "linear .exr"),
    (["a.exr", "missing.exr"], "not found"),
    (["a.exr", "b.exr", "--mask", "nope.png"], "mask file not found"),
    (["a.exr", "b.exr", "--png", "d.jpg"], "--png"),
    (["a.exr", "small.exr"], "differ in size"),
    (["a.exr", "b.exr", "--blur", "-1"], "--blur"),
])
def test_cli_bad_input_one_line_exit_2(tmp_path, capsys, monkeypatch, args, msg):
    from translume.app.cli import main
    from translume.assets.imageio import write_exr

    monkeypatch.chdir(tmp_path)
    write_exr("a.exr", _image().astype(np.float32))
    write_exr("b.exr", _image().astype(np.float32))
    write_exr("small.exr", _image(16).astype(np.float32))
    rc = main(["compare", *args])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and msg in err, err


def test_luminance_weights():
    assert luminance([1.0, 1.0, 1.0]) == pytest.approx(1.0)
    assert luminance([0.0, 1.0, 0.0]) == pytest.approx(0.7152)
