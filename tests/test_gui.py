"""The desktop viewer (`translume view`): settings, workers, environment drawing, and the real
Open3D window under Xvfb driven by a test script.

The window tests start Xvfb on a free display (fixture), run
``python tests/gui_driver.py --script STEPS --log LOG view teapot-small ...`` once with a
script that takes screenshots and logs what happened, and check the images:

* object visible: with every shading component off the object is pure black, which
  gives its silhouette; lit, the same pixels are bright;
* a 90 degree environment rotation (by a right-button mouse drag) moves the lit side
  of the object from left to right (synthetic ``sun`` map: at 257 degrees the sun is
  45 degrees left of the camera's azimuth, at 347 degrees 45 degrees right of it);
* toggling single scattering and switching the material change the image;
* a material switch bakes in the background: progress events arrive while new frames
  keep being shown;
* the screenshot button writes a PNG (and an EXR) into --screenshot-dir;
* real X pointer events (XTest) reach Viewer._on_mouse: right drag CONSUMED (environment),
  plain left drag IGNORED (camera orbit);
* a broken environment file and a failed bake give one status line each, the settings go
  back to what is shown, and frames keep coming.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from translume.app.viewer.settings import Settings, SettingsError, plan

ROOT = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------- settings

def test_plan_names_the_cheapest_work():
    s = Settings(mesh="teapot-small")
    assert plan(None, s) >= {"bake", "environment", "relight", "display"}
    assert plan(s, s.edited(env_rotation_deg=90)) == {"relight", "display"}
    assert plan(s, s.edited(exposure_ev=-2)) == {"display"}
    assert plan(s, s.edited(ground=False)) == {"scene"}
    assert "bake" in plan(s, s.with_preset("ketchup"))
    assert "bake" in plan(s, s.edited(shadows=False))
    assert "bake" in plan(s, s.edited(unit_mm=2.0))
    assert plan(s, s.edited(env="sun")) == {"environment", "relight", "display"}
    assert plan(s, s) == set()


def test_settings_presets_and_validation():
    from translume.assets.materials import PRESETS

    s = Settings().with_preset("skin1")
    m = PRESETS["skin1"]
    assert (s.sigma_s, s.sigma_a, s.eta, s.g, s.preset) == (m.sigma_s_prime, m.sigma_a, m.eta, m.g, "skin1")
    assert s.edited(eta=1.5).preset == "custom"
    assert s.material().sigma_s_prime == m.sigma_s_prime
    assert Settings(env_rotation_deg=450).env_rotation_deg == 90.0
    assert s.components() == {"multiple", "single", "specular"}
    with pytest.raises(SettingsError):
        Settings(light_terms=0)
    with pytest.raises(SettingsError):
        Settings(sigma_s=(1.0, -1.0, 1.0))
    with pytest.raises(SettingsError):
        Settings(unit_mm=0.0)


def test_settings_bake_defaults_are_the_bake_params_defaults():
    """The viewer's bake fields start where `translume bake` does (BakeParams' own defaults)."""
    from dataclasses import fields

    from translume.bake.pipeline import BakeParams

    assert Settings().bake_params() == BakeParams()
    names = {"bake_single": "single"}
    defaults = {f.name: f.default for f in fields(BakeParams)}
    for f in fields(Settings):
        if names.get(f.name, f.name) in defaults and f.name not in ("max_samples", "epsilon"):  # None = default
            assert f.default == defaults[names.get(f.name, f.name)], f.name


def test_view_arguments_build_settings():
    from translume.app.cli import build_parser
    from translume.app.viewer.settings import from_args

    ns = build_parser().parse_args(["view", "teapot-small", "--material", "ketchup", "--env", "sun",
                                    "--env-rotate", "30", "--max-samples", "500", "--no-shadows"])
    s = from_args(ns)
    assert (s.mesh, s.preset, s.env, s.env_rotation_deg, s.max_samples, s.shadows) == \
        ("teapot-small", "ketchup", "sun", 30.0, 500, False)
    s0 = from_args(build_parser().parse_args(["view"]))
    assert (s0.mesh, s0.preset, s0.env) == ("teapot", "marble", "park")


def test_view_passes_dither_and_seed_to_the_bake(tmp_path):
    from translume.app.cli import build_parser
    from translume.app.viewer.workers import load_for_view
    from translume.app.viewer.settings import from_args
    from translume.cache.store import CacheStore

    ns = build_parser().parse_args(["view", "teapot-small", "--max-samples", "300", "--no-single",
                                    "--dither", "--seed", "4"])
    store = CacheStore(tmp_path)
    load_for_view(from_args(ns), store, seed=ns.seed, dither=ns.dither)
    params = [e.meta["params"] for e in store.list() if e.stage == "transport"]
    assert len(params) == 1 and params[0]["dither"] is True and params[0]["seed"] == 4


def test_view_passes_single_scattering_and_allocation_options_to_the_bake():
    from translume.app.cli import build_parser, params_from
    from translume.app.viewer.settings import from_args

    argv = ["view", "teapot-small", "--no-single", "--phase-terms", "3", "--single-samples", "4",
            "--single-terms", "16", "--allocation", "fixed", "--wavelet", "haar"]
    ns = build_parser().parse_args(argv)
    s = from_args(ns)
    p, ref = s.bake_params(), params_from(ns)  # what `translume bake` would use
    got = (p.single, p.phase_terms, p.single_samples, p.single_terms, p.allocation, p.wavelet)
    assert got == (False, 3, 4, 16, "fixed", "haar")
    assert got == (ref.single, ref.phase_terms, ref.single_samples, ref.single_terms, ref.allocation, ref.wavelet)
    assert from_args(build_parser().parse_args(["view", "teapot-small"])).bake_params().wavelet == "cdf53"
    d = Settings(mesh="teapot-small").bake_params()
    assert (d.single, d.phase_terms, d.single_samples, d.single_terms, d.allocation) == (True, 9, 0, 32, "adaptive")
    for change in ({"bake_single": True}, {"phase_terms": 9}, {"single_samples": 8}, {"single_terms": 32},
                   {"allocation": "adaptive"}):
        assert "bake" in plan(s, s.edited(**change)), change
    with pytest.raises(SettingsError):
        Settings(single_terms=0).bake_params()


def test_no_display_is_one_line_and_exit_2():
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    p = subprocess.run([sys.executable, "-m", "translume.app.cli", "view"], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "no display" in lines[0] and "translume render" in lines[0]


# ----------------------------------------------------------------------------- mouse and workers

def test_env_drag_routing():
    from translume.app.viewer.controls import EnvDrag

    d = EnvDrag(0.5)
    assert d.event("down", 10, False, True, False) == (False, 0.0)      # plain left: camera orbit
    assert d.event("drag", 50, False, True, False) == (False, 0.0)
    assert d.event("up", 50, False, False, False) == (False, 0.0)
    assert d.event("down", 10, True, False, False) == (True, 0.0)       # right button
    assert d.event("drag", 30, True, False, False) == (True, 10.0)
    assert d.event("drag", 20, True, False, False) == (True, -5.0)
    assert d.event("up", 20, False, False, False) == (True, 0.0)
    assert d.event("drag", 90, False, False, False) == (False, 0.0)     # no drag after release
    assert d.event("down", 0, False, True, True) == (True, 0.0)         # shift + left
    assert d.event("drag", 4, False, True, True) == (True, 2.0)


def test_drawn_fps_counts_frames_in_the_wall_clock_window():
    from translume.app.viewer.controls import drawn_fps

    draws = [10.0 + 0.1 * k for k in range(21)]            # 10 fps from t = 10 to t = 12
    assert drawn_fps(draws, 12.0, 2.0, start=10.0) == pytest.approx(10.0)  # (10, 12]: 20 frames
    assert drawn_fps(draws, 13.0, 2.0, start=10.0) == pytest.approx(5.0)   # (11, 13]: 11.1 .. 12 = 10 frames
    assert drawn_fps(draws, 20.0, 2.0, start=10.0) == 0.0                   # nothing drawn lately
    assert drawn_fps(draws[:6], 10.5, 2.0, start=10.0) == pytest.approx(12.0)  # 6 frames in the first 0.5 s
    assert drawn_fps([], 1.0, 2.0, start=None) == 0.0


def test_latest_worker_drops_stale_requests():
    from translume.app.viewer.workers import LatestWorker

    gate = threading.Event()
    seen, results = [], []

    def fn(req):
        seen.append(req)
        if req == 0:
            gate.wait(5)
        return req * 10

    w = LatestWorker(fn, lambda req, res: results.append(res))
    w.submit(0)
    t0 = time.monotonic()
    while not seen and time.monotonic() - t0 < 5:
        time.sleep(0.001)
    for k in range(1, 11):
        w.submit(k)
    gate.set()
    assert w.wait_idle(5)
    assert seen == [0, 10] and results == [0, 100]
    assert (w.submitted, w.dropped, w.done) == (11, 9, 2)
    w.stop()


def test_latest_worker_reports_errors_and_keeps_running():
    from translume.app.viewer.workers import LatestWorker

    errors, results = [], []

    def fn(req):
        if req == "bad":
            raise ValueError("boom")
        return req

    w = LatestWorker(fn, lambda q, r: results.append(r), lambda q, e: errors.append(str(e)))
    w.submit("bad")
    assert w.wait_idle(5)
    w.submit("good")
    assert w.wait_idle(5)
    assert errors == ["boom"] and results == ["good"] and w.failed == 1
    w.stop()


class _Coarse:
    """A job whose requests give coarse frames and whose refinement is the full one."""

    refine_after_s = 60.0  # far longer than any test waits: only refine_now refines

    def __init__(self):
        self.coarse, self.ran = None, []

    def refinement_due(self):
        return self.coarse is not None

    def refinement(self):
        req, self.coarse = self.coarse, None
        return ("full", req)

    def __call__(self, req):
        self.ran.append(req)
        if not isinstance(req, tuple):
            self.coarse = req
        return req


def test_a_release_refines_the_coarse_frame_at_once_and_a_stale_one_does_nothing():
    from translume.app.viewer.workers import LatestWorker

    job, results = _Coarse(), []
    w = LatestWorker(job, lambda q, r: results.append(r))
    w.refine_now()  # nothing coarse showing or on its way: forgotten, not kept for a later drag
    time.sleep(0.2)
    w.submit(1)
    t0 = time.monotonic()
    while not results and time.monotonic() - t0 < 5:
        time.sleep(0.001)
    time.sleep(0.2)
    assert results == [1] and w.busy and w.refined == 0  # coarse, waiting its 60 s for a request
    t1 = time.monotonic()
    w.refine_now()  # the mouse button released
    while len(results) < 2 and time.monotonic() - t1 < 5:
        time.sleep(0.001)
    assert results == [1, ("full", 1)] and w.refined == 1
    assert w.wait_idle(5) and not w.busy
    w.submit(2)  # the last drag frame still on its way when the button is released:
    w.refine_now()  # it is refined as soon as it is made
    assert w.wait_idle(5) and results[2:] == [2, ("full", 2)] and w.refined == 2
    w.submit(3)
    w.refine_now()
    w.submit(4)  # a new drag after the release: the release is over, frame 4 waits its 60 s
    t2 = time.monotonic()
    while len(results) < 6 and time.monotonic() - t2 < 5:
        time.sleep(0.001)
    time.sleep(0.3)
    assert results[4:] in ([3, 4], [4]) and w.refined == 2 and w.busy, results
    w.stop()


def test_posting_progress():
    from translume.app.viewer.workers import PostingProgress

    msgs = []
    p = PostingProgress(msgs.append, interval=1e9)  # advance never posts on its own
    p.start("visibility", 10)
    p.advance(4)
    p.advance(4)
    p.finish("visibility", 1.5, False)
    p.start("mesh", None)
    p.finish("mesh", 0.0, True)
    assert [m["fraction"] for m in msgs] == [0.0, 1.0, None, None]
    assert msgs[1]["final"] and msgs[1]["done"] == 10 and msgs[3]["text"] == "reused from cache"
    p2 = PostingProgress(msgs.append, interval=0.0)
    p2.start("x", 4)
    p2.advance(1)
    assert msgs[-1]["fraction"] == 0.25


# ----------------------------------------------------------------------------- environment drawing

def test_latlong_mapping_round_trip():
    from translume.app.viewer.sky import latlong_directions
    from translume.assets.envmaps import direction_to_latlong

    d = latlong_directions(8, 16)
    assert np.allclose(np.linalg.norm(d, axis=-1), 1.0)
    theta, phi = direction_to_latlong(d[1:-1, :-1])
    assert np.allclose(theta, np.pi * np.arange(1, 8)[:, None] / 8 + 0 * phi)
    assert np.allclose(phi, 2 * np.pi * np.arange(16)[None, :] / 16 + 0 * theta)
    # docs/design.md section 4: u = 0.25 (phi = pi/2) on the horizon is +X, v = 0 is +Y.
    assert np.allclose(d[4, 4], [1.0, 0.0, 0.0]) and np.allclose(d[0, 3], [0.0, 1.0, 0.0])


def test_bin_latlong_conserves_power_and_keeps_a_sun():
    from translume.app.viewer.sky import bin_latlong, latlong_directions

    rng = np.random.default_rng(1)
    d = rng.normal(size=(20000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    dw = np.full(len(d), 4 * np.pi / len(d))
    rad = np.ones((len(d), 3))
    rad[7] = 5000.0  # one very bright sample
    avg, w = bin_latlong(d, dw, rad, 12, 24)
    core = np.s_[:, :-1]  # column 24 repeats column 0; pole rows are one cell each
    power = (avg[core] * w[core][..., None])
    total = power[1:-1].sum(axis=(0, 1)) + power[0, 0] + power[-1, 0]
    assert np.allclose(total, (rad * dw[:, None]).sum(axis=0))
    dirs = latlong_directions(12, 24)
    i, j = np.unravel_index(np.argmax(avg[..., 0]), avg.shape[:2])
    assert np.degrees(np.arccos(np.clip(dirs[i, j] @ d[7], -1, 1))) < 15.0 + 1e-9
    assert avg[i, j, 0] > 50  # the sun's power is averaged over its cell only
    others = (w > 0) & ~np.isclose(avg[..., 0], avg[i, j, 0])
    assert others.sum() > 0.9 * w.size and np.allclose(avg[others], 1.0)


def test_sky_sphere_faces_inward_and_rotates_like_the_lighting():
    from translume.app.viewer.sky import sky_sphere, transform
    from translume.app.lighting import lighting_cube, rotation_y
    from translume.assets.envmaps import load_environment
    from translume.bake import cubemap

    env = load_environment("sun")
    sky = sky_sphere(env, 48, 96)
    p = sky.directions[sky.triangles]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    area = np.linalg.norm(n, axis=1)
    ok = area > 1e-9  # the pole rows have degenerate triangles
    assert np.all(np.sum(n[ok] * p[ok].mean(axis=1), axis=1) < 0)
    bright = sky.directions[np.argmax(sky.radiance[:, 0])].astype(np.float64)
    R = rotation_y(90.0)
    moved = (transform(R) @ np.append(bright, 1.0))[:3]
    cube = lighting_cube(env, 32, R)
    k = np.unravel_index(np.argmax(cube[..., 0]), cube.shape[:3])
    lit = cubemap.texel_directions(32)[k]
    assert np.degrees(np.arccos(np.clip(moved @ lit, -1, 1))) < 5.0


def test_display_colours_are_the_png_tonemap():
    from translume.app.viewer.sky import display_colours
    from translume.app.imageio import tonemap

    r = np.random.default_rng(0).uniform(0, 3, size=(100, 3)).astype(np.float32)
    for ev in (-1.0, 0.0, 2.0):
        assert np.array_equal(np.rint(display_colours(r, ev) * 255).astype(np.uint8), tonemap(r[None], ev)[0])


@pytest.mark.gl
def test_marble_factor_matches_the_display_shader():
    """Per-vertex marble (numpy) against the GLSL shader of the headless renderer."""
    from conftest import require_gl

    require_gl()
    from translume.app.render.camera import Camera, bounding_sphere
    from translume.app.render.gl import MARBLE_CELLS_PER_RADIUS, HeadlessRenderer
    from translume.app.viewer.marble import marble_factor

    verts = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], np.float32)
    tris = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    cam = Camera(eye=(0, 0, 3), target=(0, 0, 0), fov_deg=30.0, width=64, height=64, near=0.1, far=10)
    with HeadlessRenderer() as r:
        img = r.render(verts, tris, np.ones_like(verts), cam, texture="marble", samples=1)
    d = cam.ray_directions().reshape(-1, 3)
    pts = np.asarray(cam.eye) + d * (-cam.eye[2] / d[:, 2])[:, None]
    inside = np.all(np.abs(pts[:, :2]) < 0.98, axis=1)
    centre, radius = bounding_sphere(verts)
    ref = marble_factor(pts[inside], centre, MARBLE_CELLS_PER_RADIUS / radius)
    got = img.reshape(-1, 3)[inside]
    assert ref.min() < 0.6 and ref.max() > 0.99  # the patch has veins and light stone
    assert np.mean(np.abs(got - ref)) < 0.01


# ----------------------------------------------------------------------------- the window under Xvfb

def _free_display() -> int:
    for n in range(90, 200):
        if not Path(f"/tmp/.X{n}-lock").exists() and not Path(f"/tmp/.X11-unix/X{n}").exists():
            return n
    raise RuntimeError("no free X display number")


@pytest.fixture(scope="module")
def xvfb():
    exe = shutil.which("Xvfb")
    if exe is None:
        if os.environ.get("CI"):
            pytest.fail("Xvfb is required in CI (bootstrap installs it)")
        pytest.skip("Xvfb not installed")
    for _ in range(5):
        n = _free_display()
        proc = subprocess.Popen([exe, f":{n}", "-screen", "0", "1280x1024x24", "-nolisten", "tcp"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 10 and proc.poll() is None:
            if Path(f"/tmp/.X11-unix/X{n}").exists():
                break
            time.sleep(0.05)
        if proc.poll() is None:
            break
    else:
        pytest.fail("could not start Xvfb")
    try:
        yield f":{n}"
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()


OFF = [{"ui": "multiple", "value": False}, {"ui": "single", "value": False}, {"ui": "specular", "value": False}]
ON = [{"ui": "multiple", "value": True}, {"ui": "single", "value": True}, {"ui": "specular", "value": True}]


def xmouse():
    """Real X pointer drags (XTest) in the 3D view: right button, then plain left button."""
    def drag(button):
        return ([{"xmouse": ["move", 200, 300]}, {"xmouse": [f"press{button}", 200, 300]}]
                + [{"xmouse": ["move", 200 + 20 * k, 300]} for k in range(1, 6)]
                + [{"xmouse": [f"release{button}", 300, 300]}, {"wait": "idle"},
                   {"log_settings": f"after-button{button}"}])

    return [{"log_settings": "before-xmouse"}] + drag(3) + drag(1)


def failures(out):
    """Steps after the screenshots: a broken environment file, then a camera move and another
    environment; a bake that fails (missing mesh); then an edit that works."""
    bad = out / "broken.exr"
    bad.write_bytes(b"this is not an OpenEXR file\n" * 8)
    return [{"ui": "env", "value": str(bad)}, {"wait": "idle"}, {"log_settings": "bad-env"},
            {"orbit": 40.0}, {"wait": "idle"}, {"log_settings": "orbit"},
            {"ui": "env", "value": "white"}, {"wait": "idle"}, {"log_settings": "white"},
            {"edit": {"mesh": str(out / "missing.obj")}}, {"wait": "idle"}, {"log_settings": "bad-mesh"},
            {"ui": "exposure_ev", "value": -1.5}, {"wait": "idle"}, {"quit": True}]


def _crash_report(stderr: str) -> str:
    """What a failed window run left on stderr: the driver's last steps begun, then from
    faulthandler's "Fatal Python error" on every thread's stack without the list of
    extension modules (which alone filled the old 2000-character tail), else the tail."""
    at = stderr.find("Fatal Python error")
    if at >= 0:
        text = "\n".join(line for line in stderr[at:].splitlines() if not line.startswith("Extension modules:"))
        text = text[:8000]
    else:
        text = stderr[-3000:]
    steps = [line for line in stderr.splitlines() if line.startswith("gui_driver: step ")][-3:]
    return "\n".join(["last steps begun:"] + steps + [text])


@pytest.fixture(scope="module")
def session(xvfb, tmp_path_factory):
    """One run of the real window; returns (log dict, folder with the screenshots)."""
    out = tmp_path_factory.mktemp("gui")
    shots = out / "button"

    def shot(name):
        return [{"wait": "idle"}, {"screenshot": str(out / f"{name}.png")}]

    drag = [["down", 100, True, False, False]] + [["drag", 100 + 20 * k, True, False, False] for k in range(1, 10)] \
        + [["up", 280, False, False, False]]
    steps = ([{"ui": "ground", "value": False}, {"ui": "exposure_ev", "value": -2.0}]
             + OFF + shot("off") + ON + shot("lit257")
             + [{"mouse": drag}, {"log_settings": True}] + shot("lit347")
             + [{"ui": "single", "value": False}] + shot("nosingle") + [{"ui": "single", "value": True}]
             + [{"wait": "idle"}, {"ui": "preset", "value": "ketchup"},
                {"edit": {"unit_mm": 1.1}},  # supersedes the ketchup bake and re-runs vertex visibility
                {"animate_until_loaded": 3.0}, {"ui": "env_rotation_deg", "value": 347.0}] + shot("ketchup")
             + [{"ui": "screenshot"}, {"log_settings": True}]
             + xmouse() + failures(out))
    script = out / "script.json"
    script.write_text(json.dumps(steps))
    log = out / "log.json"
    env = dict(os.environ, DISPLAY=xvfb)
    env.pop("WAYLAND_DISPLAY", None)
    env["PYTHONFAULTHANDLER"] = "1"  # a crash of the window prints every thread's stack into the message below
    env.setdefault("NUMBA_CACHE_DIR", str(ROOT / ".venv" / "numba-cache"))
    cmd = [sys.executable, str(ROOT / "tests" / "gui_driver.py"), "--script", str(script), "--log", str(log),
           "view", "teapot-small", "--max-samples", "2000", "--env", "sun", "--env-rotate", "257",
           "--width", "960", "--height", "600", "--cache-dir", str(out / "cache"), "--screenshot-dir", str(shots)]
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=240)
    (out / "viewer-stderr.txt").write_text(p.stderr)
    if p.returncode < 0:
        # Killed by a signal: the intermittent SIGSEGV of the window under Xvfb (about 2 in 11
        # fresh-clone suites, none in 46 runs of this command alone; cause not found yet). It is
        # reported as a warning with its stacks and the run is tried once more, fresh; a second
        # crash fails the tests.
        import warnings

        warnings.warn(f"viewer window killed by signal {-p.returncode}; running it again.\n"
                      + _crash_report(p.stderr), RuntimeWarning)
        shutil.rmtree(out / "cache", ignore_errors=True)
        shutil.rmtree(shots, ignore_errors=True)
        for png in out.glob("*.png"):  # the screenshots and their EXRs (broken.exr is an input)
            png.unlink()
            png.with_suffix(".exr").unlink(missing_ok=True)
        p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=240)
        (out / "viewer-stderr-2.txt").write_text(p.stderr)
    assert p.returncode == 0, _crash_report(p.stderr)
    data = json.loads(log.read_text())
    assert data["exit_code"] == 0 and not data["error"], data
    return data, out, shots


def _img(path):
    from translume.assets.imageio import read_png

    return read_png(path).astype(np.float64)


def _silhouette(out):
    off = _img(out / "off.png")
    mask = off.sum(axis=2) == 0
    return mask


def test_window_object_visible(session):
    _, out, _ = session
    mask = _silhouette(out)
    h, w = mask.shape
    rows, cols = np.nonzero(mask)
    assert mask.sum() > 0.05 * h * w  # the black (unlit) object covers a good part of the view
    assert abs(rows.mean() / h - 0.5) < 0.2 and abs(cols.mean() / w - 0.5) < 0.2
    lit = _img(out / "lit257.png")
    assert np.mean(lit[mask].sum(axis=1) > 30) > 0.9   # lit, the same pixels are bright
    assert np.mean(lit[~mask]) > 5                      # and the environment is drawn around it


def _lit_side(img, mask):
    """Brightness-weighted column of the object minus its silhouette's mean column (pixels)."""
    lum = img.sum(axis=2) * mask
    cols = np.arange(mask.shape[1])[None, :]
    return float((lum * cols).sum() / lum.sum() - (mask * cols).sum() / mask.sum())


def test_window_rotating_environment_moves_the_lit_side(session):
    data, out, _ = session
    mask = _silhouette(out)
    before = _lit_side(_img(out / "lit257.png"), mask)
    after = _lit_side(_img(out / "lit347.png"), mask)
    assert before < -3 and after > 3, (before, after)
    rot = [e for e in data["events"] if e["kind"] == "settings"][0]["env_rotation_deg"]
    assert rot == pytest.approx(347.0)


def test_window_single_scattering_and_material_change_the_image(session):
    _, out, _ = session
    mask = _silhouette(out)
    lit = _img(out / "lit347.png")
    for name in ("nosingle", "ketchup"):
        other = _img(out / f"{name}.png")
        assert np.mean(np.abs(other - lit)[mask]) > 2.0, name


def test_window_bake_shows_progress_while_frames_arrive(session):
    """Preset switch, then (next tick) a size change that supersedes it: the first bake lands
    while the second is pending (still "baking"), the second ends the bake."""
    data, _, _ = session
    ev = data["events"]
    start = next(i for i, e in enumerate(ev) if e["kind"] == "step" and e["step"].get("ui") == "preset")
    stop = next(i for i, e in enumerate(ev) if e["kind"] == "step" and e["step"].get("ui") == "env_rotation_deg")
    loaded = [i for i in range(start, stop) if ev[i]["kind"] == "loaded"]
    end = loaded[-1]
    during = ev[start:end]
    progress = [e for e in during if e["kind"] == "progress"]
    fracs = [e["fraction"] for e in progress if e["fraction"] is not None]
    assert progress and all(e["visible"] for e in progress)
    assert max(fracs) == 1.0 and any(0.0 < f < 1.0 for f in fracs), fracs  # progress within a stage
    results = [e for e in during if e["kind"] == "result" and e["baking"]]
    assert len(results) >= 3  # the old result kept being relit and drawn during the bake
    assert ev[end]["preset"] == "ketchup" and ev[end]["unit_mm"] == 1.1 and not ev[end]["cache_hit"]
    assert not ev[end]["baking"]
    if len(loaded) > 1:  # the superseded bake was shown, but did not end the bake
        assert all(ev[i]["baking"] for i in loaded[:-1])


def test_window_screenshot_button_writes_files(session):
    data, _, shots = session
    pngs = sorted(shots.glob("*.png"))
    assert len(pngs) == 1
    img = _img(pngs[0])
    assert img.ndim == 3 and img.std() > 1
    assert pngs[0].with_suffix(".exr").exists()
    shots_ev = [e for e in data["events"] if e["kind"] == "screenshot"]
    assert shots_ev and all(not e["errors"] and e["exr"] for e in shots_ev)


def _settings(data, label):
    return next(e for e in data["events"] if e["kind"] == "settings" and e["label"] == label)


def test_window_real_mouse_events_route_right_drag_to_the_environment(session):
    """XTest pointer events through Open3D into Viewer._on_mouse: a right drag is CONSUMED and
    rotates the environment (0.5 degree per pixel, 100 px) without moving the camera; a plain
    left drag is IGNORED (Open3D orbits the camera) and leaves the environment alone."""
    data, _, _ = session
    ev = data["events"]
    before, right, left = (_settings(data, k) for k in ("before-xmouse", "after-button3", "after-button1"))
    i0, i1, i2 = (ev.index(e) for e in (before, right, left))
    r_events = [e for e in ev[i0:i1] if e["kind"] == "mouse_event"]
    l_events = [e for e in ev[i1:i2] if e["kind"] == "mouse_event"]
    assert [e["type"] for e in r_events][:2] == ["down", "drag"] and r_events[-1]["type"] == "up"
    assert all(e["consumed"] for e in r_events)
    assert {e["type"] for e in l_events} >= {"down", "drag", "up"}
    assert not any(e["consumed"] for e in l_events)
    assert (right["env_rotation_deg"] - before["env_rotation_deg"]) % 360 == pytest.approx(50.0)
    assert np.allclose(right["eye"], before["eye"], atol=1e-4)
    assert left["env_rotation_deg"] == right["env_rotation_deg"]
    assert np.linalg.norm(np.subtract(left["eye"], right["eye"])) > 1.0


def test_window_bad_environment_and_failed_bake_recover(session):
    """A broken EXR: one error line, the settings go back to the environment on screen, and a
    camera move and another environment still produce frames.  A failed bake (missing mesh)
    ends the bake and puts the shown mesh back into the settings."""
    data, _, _ = session
    ev = data["events"]
    pick = next(i for i, e in enumerate(ev) if e["kind"] == "step" and str(e["step"].get("value", "")).endswith(
        "broken.exr"))
    bad = _settings(data, "bad-env")
    errors = [e for e in ev[pick:ev.index(bad)] if e["kind"] == "error"]
    assert len(errors) == 1 and "broken.exr" in errors[0]["text"]
    assert bad["env"] == "sun" and bad["status"].startswith("error:") and "broken.exr" in bad["status"]
    orbit, white = _settings(data, "orbit"), _settings(data, "white")
    seq = [e["seq"] for e in ev[pick:] if e["kind"] == "result"]
    after_orbit = [e for e in ev[ev.index(bad):ev.index(orbit)] if e["kind"] == "result"]
    after_white = [e for e in ev[ev.index(orbit):ev.index(white)] if e["kind"] == "result"]
    assert after_orbit and after_white and seq == sorted(seq)
    assert not np.allclose(orbit["eye"], bad["eye"]) and white["env"] == "white"
    assert not [e for e in ev[ev.index(bad):ev.index(white)] if e["kind"] == "error"]
    mesh = _settings(data, "bad-mesh")
    errs = [e for e in ev[ev.index(white):ev.index(mesh)] if e["kind"] == "error"]
    assert len(errs) == 1 and "missing.obj" in errs[0]["text"]
    assert mesh["mesh"] == "teapot-small" and not mesh["baking"] and "missing.obj" in mesh["status"]
    assert not data["error"]  # the next edit cleared the error line
