"""`translume reference` (Mitsuba 3 volumetric path tracing): analytic results, the conventions it
shares with `translume render` (camera, environment mapping and rotation, the `markers` map),
variant fallback, the command line, and the one-line message without the extra."""

import json
import os
import sys

import numpy as np
import pytest

from translume.app.render.camera import Camera
from translume.material import Material


def require_mitsuba():
    """The mitsuba module; skip locally without it, fail in CI (which installs the extra)."""
    try:
        import mitsuba
    except ImportError as exc:
        if os.environ.get("CI"):
            pytest.fail(f"mitsuba is required in CI (the reference extra): {exc}")
        pytest.skip(f"mitsuba not installed: {exc}")
    return mitsuba


@pytest.fixture(scope="module")
def mi():
    m = require_mitsuba()
    m.set_variant("scalar_rgb")
    return m


SIGMA_A = np.array([0.4, 0.7, 1.0])


def absorber(eta: float) -> Material:
    """Pure absorber (sigma_s' must be > 0: 1e-6 mm^-1 scatters 2e-6 of the light in 2 mm)."""
    return Material((1e-6,) * 3, tuple(SIGMA_A), eta=eta, g=0.0, name="absorber")


def slab_camera(size: int = 64) -> Camera:
    """Straight at the bundled slab (30 x 30 x 2 mm, faces +-Z, centre y = 15), only its flat part in view."""
    return Camera((0.0, 15.0, 200.0), (0.0, 15.0, 0.0), (0.0, 1.0, 0.0), 7.0, size, size, near=1.0, far=1000.0)


def slab_expected(camera: Camera, eta: float, thickness_mm: float) -> np.ndarray:
    """Radiance through the absorbing slab under a uniform white sky (1 everywhere), per pixel.

    eta = 1: exp(-sigma_a L), L = thickness / |cos|.  eta != 1: the smooth parallel slab's
    reflectance plus transmittance with the Fresnel reflectance R at the pixel's angle and all
    internal reflections, R + (1-R)^2 R e^{-2 tau} / (1 - R^2 e^{-2 tau}) + (1-R)^2 e^{-tau} / (...),
    tau = sigma_a thickness / cos(theta_t); the reflected ray sees the white sky as well.
    """
    d = camera.ray_directions()
    ci = np.abs(d[..., 2])
    if eta == 1.0:
        return np.exp(-SIGMA_A * (thickness_mm / ci)[..., None])
    st = np.sqrt(1.0 - ci ** 2) / eta
    ct = np.sqrt(1.0 - st ** 2)
    rs = ((ci - eta * ct) / (ci + eta * ct)) ** 2
    rp = ((eta * ci - ct) / (eta * ci + ct)) ** 2
    r = (0.5 * (rs + rp))[..., None]
    e1 = np.exp(-SIGMA_A * (thickness_mm / ct)[..., None])
    e2 = e1 * e1
    return r + (1 - r) ** 2 * r * e2 / (1 - r * r * e2) + (1 - r) ** 2 * e1 / (1 - r * r * e2)


@pytest.mark.parametrize("eta,unit_mm", [(1.0, 1.0), (1.0, 0.5), (1.5, 1.0)])
def test_absorbing_slab_matches_the_analytic_transmission(mi, eta, unit_mm):
    """A pure absorber against a white sky: sigma_t in mm^-1 times unit_mm (the slab is 2 units thick,
    so 2 mm or 1 mm), the dielectric boundary with int_ior = eta (or none at eta = 1)."""
    from translume.app.reference import reference_render

    cam = slab_camera()
    res = reference_render("slab", absorber(eta), "white", 0.0, cam, spp=128, seed=3, unit_mm=unit_mm,
                           variant="scalar_rgb")
    assert res.rgb.shape == (64, 64, 3) and res.rgb.dtype == np.float32 and res.mask.all()
    want = slab_expected(cam, eta, 2.0 * unit_mm)
    got = res.rgb.mean(axis=(0, 1))
    np.testing.assert_allclose(got, want.mean(axis=(0, 1)), rtol=0.012)
    # no structure beyond the noise: each quadrant of the image agrees within 4.5 standard errors
    err = res.rgb - want
    quads = err.reshape(2, 32, 2, 32, 3).transpose(0, 2, 1, 3, 4).reshape(4, -1, 3)
    stderr = err.reshape(-1, 3).std(axis=0) / np.sqrt(quads.shape[1])
    assert np.all(np.abs(quads.mean(axis=1)) < 4.5 * stderr), (quads.mean(axis=1), stderr)


def test_scattering_medium_dims_and_colours_a_backlit_slab(mi):
    """The same slab with scattering: less gets straight through than for the absorber alone
    (scattering removes it from the straight path, sigma_s = sigma_s'/(1-g)) but more than
    exp(-sigma_t L): forward scattering (g = 0.8) brings some back."""
    from translume.app.reference import reference_render

    cam = slab_camera(32)
    m = Material((0.2, 0.2, 0.2), tuple(SIGMA_A), eta=1.0, g=0.8)
    res = reference_render("slab", m, "white", 0.0, cam, spp=64, seed=1, variant="scalar_rgb")
    mean = res.rgb.mean(axis=(0, 1))
    straight = np.exp(-(SIGMA_A + 0.2 / 0.2) * 2.0)
    assert np.all(mean > 1.3 * straight) and np.all(mean < np.exp(-SIGMA_A * 2.0))
    assert mean[0] > mean[1] > mean[2]


def test_camera_rays_are_translume_cameras(mi):
    """Mitsuba's sensor built from a Camera shoots, through every pixel centre, Camera.ray_directions."""
    from translume.app.reference import scene_dict

    cam = Camera((10.0, 20.0, 30.0), (1.0, 2.0, -3.0), (0.1, 1.0, 0.0), 40.0, 16, 10, near=0.1, far=1000.0)
    d = scene_dict(mi, "unused.ply", absorber(1.0), 1.0, np.ones((5, 8, 3), np.float32), 0.0, cam, 4)
    sensor = mi.load_dict(d["sensor"])
    want = cam.ray_directions()
    for r in range(cam.height):
        for c in range(cam.width):
            ray, _ = sensor.sample_ray(0.0, 0.5, mi.ScalarPoint2f((c + 0.5) / 16, (r + 0.5) / 10),
                                       mi.ScalarPoint2f(0.5, 0.5))
            np.testing.assert_allclose(np.array(ray.d), want[r, c], atol=2e-6)


def _emitter_radiance(mi, emitter, dirs):
    out = []
    for d in dirs:
        si = mi.SurfaceInteraction3f()
        si.wi = mi.Vector3f(*(-np.asarray(d, float)))
        out.append(np.array(emitter.eval(si)))
    return np.array(out)


@pytest.mark.parametrize("deg", [0.0, 90.0, 150.0])
def test_envmap_reads_translume_mapping_and_rotation(mi, deg):
    """Mitsuba's envmap, fed environment_bitmap and the to_world of scene_dict, shows at R d what
    translume's mapping puts at d (R = app.lighting.rotation_y(deg)): one bright source row and one
    bright source column of a 64 x 128 lat-long map are centred, along a meridian and along a
    parallel, where their pixel centres are (within 1/20 of a pixel; Mitsuba's own reading of a
    bitmap, rows on the poles, is half a row off); each marker of `markers` is at its direction."""
    from translume.app.lighting import rotation_y
    from translume.app.reference import environment_bitmap, scene_dict
    from translume.assets.envmaps import MARKERS, Environment, make_markers

    rot = rotation_y(deg)
    cam = slab_camera(8)

    def emitter(env):
        d = scene_dict(mi, "unused.ply", absorber(1.0), 1.0, environment_bitmap(env), deg, cam, 1)
        return mi.load_dict(d["environment"])

    h, w, r0, c0 = 64, 128, 5, 37  # near a pole, where a pixel-centre reading of the rows is furthest off
    img = np.zeros((h, w, 3), np.float32)
    img[r0, :, 0] = 1.0      # a parallel at theta0 = pi (r0 + 0.5) / h, in red
    img[:, c0, 1] = 1.0      # a meridian at phi0 = 2 pi (c0 + 0.5) / w, in green
    em = emitter(Environment("equirect", img, "bands", "test"))
    theta0, phi0 = np.pi * (r0 + 0.5) / h, 2 * np.pi * (c0 + 0.5) / w

    def direction(theta, phi):
        theta, phi = np.broadcast_arrays(theta, phi)
        return np.stack([np.sin(phi) * np.sin(theta), np.cos(theta), -np.cos(phi) * np.sin(theta)], -1)

    t = theta0 + np.linspace(-3, 3, 241) * np.pi / h
    f = _emitter_radiance(mi, em, [rot @ x for x in direction(t, phi0 + 0.5)])[:, 0]
    assert f.max() > 0.9
    assert abs((f * t).sum() / f.sum() - theta0) < 0.05 * np.pi / h
    p = phi0 + np.linspace(-3, 3, 241) * 2 * np.pi / w
    f = _emitter_radiance(mi, em, [rot @ x for x in direction(1.0, p)])[:, 1]
    assert f.max() > 0.9
    assert abs((f * p).sum() / f.sum() - phi0) < 0.05 * 2 * np.pi / w

    em = emitter(make_markers(512))
    dirs = [np.asarray(x) / np.linalg.norm(x) for _, _, x in MARKERS]
    got = _emitter_radiance(mi, em, [rot @ x for x in dirs])
    np.testing.assert_allclose(got, [c for _, c, _ in MARKERS], atol=1e-3)


def test_environment_bitmap_keeps_the_power():
    """The resampled maps carry the source's power (park's sun: 80% of it in ten texels)."""
    require_mitsuba()
    from translume.app.lighting import source_samples
    from translume.app.reference import bitmap_power, environment_bitmap
    from translume.assets.envmaps import bundled_environments, load_environment

    names = ["white", "sun", "markers"] + (["park"] if "park" in bundled_environments() else [])
    for name in names:
        env = load_environment(name)
        _, dw, radiance = source_samples(env, 32)
        src = (radiance * dw[:, None]).sum(axis=0)
        bm = environment_bitmap(env)
        assert bm.shape[1] == 2 * (bm.shape[0] - 1)
        np.testing.assert_allclose(bitmap_power(bm), src, rtol=1e-3, err_msg=name)


def _centroids(img, channel_weights):
    """Centroid (row, col) of the image's response to each colour in channel_weights."""
    out = []
    for w in channel_weights:
        s = np.clip(img @ np.asarray(w, float), 0.0, None)
        tot = s.sum()
        rr, cc = np.mgrid[: img.shape[0], : img.shape[1]]
        out.append(((s * rr).sum() / tot, (s * cc).sum() / tot) if tot > 0 else (np.nan, np.nan))
    return np.array(out)


@pytest.mark.gl
@pytest.mark.parametrize("deg", [0.0, 90.0, 150.0])
def test_markers_in_the_background_land_where_render_draws_them(mi, deg):
    """The background of `reference` and of `render` (app.render.frame.render_frame with the rotated
    256 cube that render_cmd passes), looking at each marker from beside the object: the same
    marker, at the same pixel (centroids within a third of a pixel)."""
    from tests.conftest import require_gl

    require_gl()
    from translume.app.lighting import lighting_cube, rotation_y
    from translume.app.reference import reference_render
    from translume.app.relight import RelightEngine, TransportData
    from translume.app.render.gl import HeadlessRenderer
    from translume.app.render.frame import render_frame
    from translume.assets.envmaps import MARKERS, make_markers
    from translume.bake.mesh import load_mesh

    env = make_markers(512)
    rot = rotation_y(deg)
    mesh = load_mesh("sphere")
    centre = np.array([0.0, 15.0, 0.0])
    cube = lighting_cube(env, 256, rot).astype(np.float32)
    tiny = TransportData.from_dense(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float64) * 1e-3 + [0, -500, 0],
                                    np.tile([[0, 0, 1.0]], (3, 1)), [[0, 1, 2]], 1.0,
                                    multiple=np.zeros((3, 6144, 3)))
    eng = RelightEngine(tiny)
    eng.set_lighting(lighting_cube(env, 32, rot))
    with HeadlessRenderer() as renderer:
        for name, rgb, d in MARKERS:
            dd = rot @ (np.asarray(d) / np.linalg.norm(d))
            # off the marker's axis by a few degrees, so that the marker is not on the centre pixel
            side = np.cross(dd, [0.0, 1.0, 0.0] if abs(dd[1]) < 0.9 else [1.0, 0.0, 0.0])
            target = dd + 0.07 * side / np.linalg.norm(side)
            up = (0, 1, 0) if abs(dd[1]) < 0.9 else (0, 0, 1)
            eye = centre + 40.0 * dd  # beside the sphere (radius 15), looking away from it
            cam = Camera(tuple(eye), tuple(eye + target), up, fov_deg=20.0, width=48, height=48, near=0.5, far=1e4)
            ref = reference_render(mesh, absorber(1.0), env, deg, cam, spp=16, seed=0, variant="scalar_rgb").rgb
            ours = render_frame(renderer, eng, cam, ("multiple",), env_cube=cube, samples=4)
            a, b = _centroids(ours, [rgb]), _centroids(ref, [rgb])
            assert np.all(np.isfinite(b)) and np.all(np.isfinite(a)), (name, deg)
            assert np.abs(a - b).max() < 0.35, (name, deg, a, b)
            # and it is this marker: its colour, not another one's
            peak = ref.reshape(-1, 3)[np.argmax(ref.reshape(-1, 3) @ np.asarray(rgb))]
            assert np.allclose(peak / peak.max(), rgb, atol=0.05), (name, deg, peak)


@pytest.mark.gl
@pytest.mark.slow
def test_markers_light_the_object_from_the_same_side_in_render_and_reference(tmp_path, mi):
    """A grey scattering sphere (eta = 1) lit only by the markers, rotated 0 and 90 degrees: the
    centroid of each colour channel's light on the sphere lies at the same place in `translume
    render` (multiple scattering, a coarse bake) and in `reference` (within 2.5 px of 64), while
    the rotation moves them by far more."""
    from tests.conftest import require_gl

    require_gl()
    from translume.app.cli import main
    from translume.assets.imageio import read_exr
    from translume.app.reference import read_mask

    common = ["sphere", "--sigma-s", "1", "1", "1", "--sigma-a", "0.05", "0.05", "0.05", "--eta", "1.0", "--env", "markers",
              "--size", "64", "64", "--eye", "0", "15", "70", "--target", "0", "15", "0", "--fov", "32"]
    cents = {}
    for deg in ("0", "90"):
        ours, ref, mask = tmp_path / f"r{deg}.exr", tmp_path / f"m{deg}.exr", tmp_path / "mask.png"
        assert main(["render", *common, "--env-rotate", deg, "--components", "multiple", "--no-single",
                     "--max-samples", "800", "--cache-dir", str(tmp_path / "cache"), "--out", str(ours)]) == 0
        assert main(["reference", *common, "--env-rotate", deg, "--spp", "32", "--variant", "scalar_rgb",
                     "--out", str(ref), "--mask", str(mask)]) == 0
        m = read_mask(mask)
        imgs = [np.where(m[..., None], read_exr(p), 0.0) for p in (ours, ref)]
        cents[deg] = [_centroids(i, np.eye(3)) for i in imgs]
    for deg in cents:
        a, b = cents[deg]
        assert np.abs(a - b).max() < 2.5, (deg, a, b)  # measured: 1.6 px at most
    moved = np.abs(cents["0"][1] - cents["90"][1]).max()
    assert moved > 6.0, moved  # measured: 8.7 px


def test_object_mask_is_the_silhouette(mi):
    from translume.app.reference import object_mask
    from translume.bake.mesh import load_mesh

    m = load_mesh("sphere")  # radius 15 around (0, 15, 0)
    cam = Camera((0.0, 15.0, 100.0), (0.0, 15.0, 0.0), (0, 1, 0), 30.0, 64, 64, near=1.0, far=1000.0)
    mask = object_mask(m.vertices, m.triangles, cam)
    d = cam.ray_directions()
    # the ray's closest approach to the centre is below the radius: inside the silhouette
    o = np.asarray(cam.eye) - [0.0, 15.0, 0.0]
    tca = -(d @ o)
    miss = np.linalg.norm(o + tca[..., None] * d, axis=-1)
    sure = (miss < 14.7) | (miss > 15.1)
    assert np.array_equal(mask[sure], (miss < 15.0)[sure]) and mask.sum() > 500


def test_same_seed_same_image_other_seed_other_noise(mi):
    from translume.app.reference import reference_render

    m = Material((1.0, 1.0, 1.0), (0.1, 0.1, 0.1), eta=1.3, g=0.3)
    kw = dict(size=(24, 24), spp=4, variant="scalar_rgb")
    a = reference_render("sphere", m, "sun", 30.0, seed=5, **kw)
    b = reference_render("sphere", m, "sun", 30.0, seed=5, **kw)
    c = reference_render("sphere", m, "sun", 30.0, seed=6, **kw)
    assert np.array_equal(a.rgb, b.rgb) and not np.array_equal(a.rgb, c.rgb)
    assert a.variant == "scalar_rgb" and a.report()["spp"] == 4


def test_variant_probe_reports_a_crash_and_falls_back(mi, monkeypatch):
    """A variant whose probe aborts (as the LLVM variants do with Debian 12's LLVM 15) is reported
    as crashed and skipped; scalar_rgb is used."""
    import translume.app.reference as ref

    monkeypatch.setattr(ref, "_PROBE", "import os\nos.abort()\n")
    ok, why = ref.probe_variant.__wrapped__("scalar_rgb", 60.0)
    assert not ok and "SIGABRT" in why
    monkeypatch.setattr(ref, "_PROBE", "raise SystemExit('no device here')\n")
    ok, why = ref.probe_variant.__wrapped__("scalar_rgb", 60.0)
    assert not ok and "no device here" in why

    calls = []

    def fake_probe(variant, timeout=ref.PROBE_TIMEOUT_S):
        calls.append(variant)
        return False, "crashed (SIGABRT)"

    monkeypatch.setattr(ref, "probe_variant", fake_probe)
    monkeypatch.delenv("TRANSLUME_MITSUBA_VARIANT", raising=False)
    variant, notes = ref.choose_variant.__wrapped__(None)
    assert variant == "scalar_rgb"
    tried = [v for v in ref.PROBED_VARIANTS if v in mi.variants()]
    assert calls == tried and len(notes) == len(tried) and all("SIGABRT" in n for n in notes)
    from translume.errors import BackendError

    with pytest.raises(BackendError, match="does not work here"):
        ref.choose_variant.__wrapped__("llvm_ad_rgb" if "llvm_ad_rgb" in mi.variants() else "cuda_ad_rgb")
    with pytest.raises(BackendError, match="not in this build"):
        ref.choose_variant.__wrapped__("scalar_nonsense")


def test_the_real_probe_of_scalar_rgb_works(mi):
    from translume.app.reference import probe_variant

    assert probe_variant.__wrapped__("scalar_rgb", 120.0) == (True, "works")


def test_cli_writes_image_mask_and_json(tmp_path, capsys, mi):
    from translume.app.cli import main
    from translume.assets.imageio import read_exr, read_png
    from translume.app.reference import read_mask

    out, mask = tmp_path / "ref.exr", tmp_path / "mask.png"
    rc = main(["reference", "slab", "--material", "skin1", "--eta", "1.0", "--env", "white", "--size", "32", "24",
               "--spp", "4", "--seed", "2", "--variant", "scalar_rgb", "--out", str(out), "--mask", str(mask),
               "--json"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    rep = json.loads(cap.out)
    assert rep["variant"] == "scalar_rgb" and rep["spp"] == 4 and rep["seed"] == 2 and rep["size"] == [32, 24]
    img = read_exr(out)
    assert img.shape == (24, 32, 3) and np.isfinite(img).all()
    m = read_mask(mask)
    assert m.shape == (24, 32) and rep["mask_pixels"] == int(m.sum()) > 50
    assert set(np.unique(read_png(mask))) <= {0, 255}
    # white sky, eta = 1: the background is exactly 1; the object (absorbing, scattering) darker
    assert np.allclose(img[0, 0], 1.0, atol=1e-5) and img[m].mean() < 0.9
    # the default camera is render's framing
    from translume.app.render_cmd import make_camera
    from argparse import Namespace
    from translume.bake.mesh import load_mesh

    cam = make_camera(Namespace(size=(32, 24), fov=None, eye=None, target=None, up=None),
                      load_mesh("slab").vertices)
    assert np.allclose(rep["eye"], cam.eye) and rep["fov"] == cam.fov_deg
    # PNG output (tone-mapped) and the plain summary line name the variant
    rc = main(["reference", "slab", "--env", "white", "--size", "16", "16", "--spp", "1", "--variant", "scalar_rgb",
               "--out", str(tmp_path / "ref.png")])
    cap = capsys.readouterr()
    assert rc == 0 and "scalar_rgb" in cap.out and read_png(tmp_path / "ref.png").shape == (16, 16, 3)


@pytest.mark.parametrize("args,msg", [
    (["--spp", "0"], "--spp"),
    (["--max-depth", "0"], "--max-depth"),
    (["--out", "x.gif"], ".gif"),
    (["--mask", "m.jpg"], "--mask"),
    (["--env", "no-such-env"], "unknown environment"),
    (["--size", "0", "8"], "--size"),
    (["--sigma-s", "1", "1", "1"], "both"),
    (["--variant", "scalar_nonsense"], "not in this build"),
])
def test_bad_input_is_one_line(tmp_path, capsys, mi, args, msg):
    from translume.app.cli import main

    base = ["reference", "slab", "--env", "white", "--spp", "1", "--size", "8", "8", "--out", str(tmp_path / "x.exr")]
    rc = main(base + args)
    err = capsys.readouterr().err.strip()
    assert rc in (2, 3) and len(err.splitlines()) == 1 and msg in err, err


def test_without_mitsuba_one_line_says_how_to_install(tmp_path, capsys, monkeypatch):
    """Runs with or without the extra: mitsuba is hidden from the import system."""
    from translume.app.cli import main

    monkeypatch.setitem(sys.modules, "mitsuba", None)  # import mitsuba -> ImportError
    rc = main(["reference", "slab", "--env", "white", "--spp", "1", "--out", str(tmp_path / "x.exr")])
    err = capsys.readouterr().err.strip()
    assert rc == 3
    assert len(err.splitlines()) == 1 and "translume[reference]" in err and "pip install" in err
    assert not (tmp_path / "x.exr").exists()


def test_the_accuracy_tables_lightings_light_from_where_their_labels_say():
    """front: the sun near the view direction; side: about 90 degrees from it; back: as far
    behind as the sun's elevation allows (the labels were once off by 70-90 degrees)."""
    from translume.app.bench_accuracy import LIGHTS, SCENES, sun_angle

    angle = {label: sun_angle(env, deg) for label, (env, deg) in LIGHTS.items() if env == "park"}
    assert angle["front"] < 20.0, angle
    assert 75.0 < angle["side"] < 105.0, angle
    assert angle["back"] > 135.0, angle
    assert {s.light for s in SCENES} <= set(LIGHTS)
