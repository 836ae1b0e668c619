"""``translume view``: the Open3D desktop viewer (open3d.visualization.gui).

Architecture (issue 5):

* one :class:`app.gui_settings.Settings` value holds everything shown; every
  control, key and mouse drag builds an edited copy and calls :meth:`Viewer.apply`,
  the one place that decides (``gui_settings.plan``) what to redo;
* the UI thread only posts work: a *bake worker* (``bake.pipeline.bake`` through the
  cache, progress into the window, the old result stays interactive) and a *relight
  worker* (environment binning, ``RelightEngine.set_environment`` / ``shade``,
  tone mapping) that always takes the latest request - stale requests are dropped,
  never queued; results come back through ``post_to_main_thread``;
* the object is a ``t.geometry.TriangleMesh`` (positions, vertex normals, float32
  colours) whose colours are replaced in place each frame with
  ``scene.update_geometry(name, PointCloud, UPDATE_COLORS_FLAG)`` (DESIGN.md
  section 5), never re-added;
* Open3D's post-processing is off and every material is unlit, so the colours on
  screen are exactly ``app.imageio.tonemap(radiance, exposure)`` (sRGB bytes);
* the environment is a large inward-facing sphere (``gui_env.sky_sphere``)
  centred on the eye and rotated with the lighting (Open3D's skybox cannot rotate).

Mouse: right-drag or shift+left-drag rotates the environment about +Y (0.5 degree
per pixel); the plain left button orbits the camera (Open3D's own control).
Keys: see :data:`SHORTCUTS` (also in the help panel).

Timing overlay: ``relight`` = lighting binning + wavelet selection + transport
products (RelightEngine.set_environment), ``shade`` = the view-dependent pass,
``render`` = the window's frame time (interval between drawn frames) minus the
time spent in the tick handler, ``fps`` = frames actually drawn during the last
:data:`FPS_WINDOW_S` seconds of wall-clock time divided by that window (it falls to 0
when nothing changes and nothing is redrawn).

Test mode: ``--test-script FILE`` runs a JSON list of steps (see
:class:`ScriptRunner`) inside the real window and writes a JSON log
(``--test-log``); used by tests/test_gui.py under Xvfb.
"""

from __future__ import annotations

import json
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from translume.errors import TranslumeError

#: (key, action) pairs shown in the help panel.
SHORTCUTS: tuple[tuple[str, str], ...] = (
    ("left drag", "orbit the camera"),
    ("right drag / shift+left drag", "rotate the environment"),
    ("Left / Right", "rotate the environment by 15 degrees"),
    ("M", "multiple scattering on/off"),
    ("S", "single scattering on/off"),
    ("P", "specular on/off"),
    ("B", "no-scattering baseline on/off"),
    ("O", "shadows on/off (re-bakes)"),
    ("T", "marble texture on/off"),
    ("G", "ground plane on/off"),
    ("[ / ]", "exposure -/+ 0.5 stop"),
    ("- / =", "light terms halve / double"),
    ("C", "screenshot (PNG + EXR)"),
    ("R", "reset the camera"),
    ("F1 or /", "this help"),
)
#: Degrees of environment rotation per pixel of horizontal drag.
DRAG_DEG_PER_PIXEL = 0.5
#: Wall-clock window (s) over which the overlay counts drawn frames for its fps.
FPS_WINDOW_S = 2.0


def drawn_fps(draw_times, now: float, window: float = FPS_WINDOW_S, start: float | None = None) -> float:
    """Frames drawn per second: draw times (s, monotonic) within ``(now - window, now]`` over the window.

    Before ``window`` seconds have passed since ``start`` (the first frame) the window is
    the time elapsed since then (none yet elapsed: 0).
    """
    w = window if start is None else min(window, now - start)
    if w <= 0:
        return 0.0
    n = sum(1 for t in draw_times if now - window < t <= now)
    return n / w


class NoDisplayError(TranslumeError):
    """No X11 or Wayland display to open a window on."""


def check_display() -> None:
    """Raise NoDisplayError (one line) when no window can be opened."""
    hint = "use `translume render` for images without a window"
    if os.environ.get("WAYLAND_DISPLAY"):
        return
    disp = os.environ.get("DISPLAY")
    if not disp:
        raise NoDisplayError(f"no display: $DISPLAY is not set and there is no Wayland session; {hint}")
    try:
        import ctypes
        import ctypes.util

        lib = ctypes.CDLL(ctypes.util.find_library("X11") or "libX11.so.6")
    except OSError:
        return  # cannot probe; let Open3D try
    lib.XOpenDisplay.restype = ctypes.c_void_p
    lib.XOpenDisplay.argtypes = [ctypes.c_char_p]
    lib.XCloseDisplay.argtypes = [ctypes.c_void_p]
    handle = lib.XOpenDisplay(disp.encode())
    if not handle:
        raise NoDisplayError(f"no display: cannot open X display {disp!r}; {hint}")
    lib.XCloseDisplay(handle)


# ----------------------------------------------------------------------------- CLI

def add_parser(sub, add_material_args, add_bake_args) -> None:
    """Register ``translume view`` on the CLI's subparsers (material/bake options shared with bake)."""
    from translume.app.scene_file import add_scene_args

    v = sub.add_parser("view", help="open the interactive relighting window (Open3D)")
    v.add_argument("mesh", nargs="?", default="teapot",
                   help="bundled name (teapot, teapot-small, bunny), a mesh file, or a scene file (.toml; flags "
                        "override it) (default: teapot)")
    add_material_args(v)
    add_bake_args(v)
    add_scene_args(v)
    g = v.add_argument_group("view")
    g.add_argument("--env", default="park", help="environment name (see `translume envs`) or .ktx/.exr/.hdr file")
    g.add_argument("--env-rotate", type=float, default=0.0, help="environment rotation about +Y (degrees)")
    g.add_argument("--exposure", type=float, default=None,
                   help="display exposure in stops (default: automatic from the first lit frame, as `render`)")
    g.add_argument("--light-terms", type=int, default=256, help="lighting coefficients kept per frame")
    g.add_argument("--texture", action="store_true", help="start with the marble texture on")
    g.add_argument("--width", type=int, default=1280, help="window width (pixels)")
    g.add_argument("--height", type=int, default=800, help="window height (pixels)")
    g.add_argument("--screenshot-dir", default=".", help="where the screenshot button writes")
    g.add_argument("--test-script", default=None, help=argparse_suppress())
    g.add_argument("--test-log", default=None, help=argparse_suppress())


def argparse_suppress():
    import argparse

    return argparse.SUPPRESS


def run(ns) -> int:
    """Entry point of ``translume view`` (after argument parsing)."""
    check_display()
    from translume.app.gui_settings import from_args

    settings = from_args(ns)
    _check_env(settings.env)
    script = None
    if ns.test_script:
        try:
            script = json.loads(Path(ns.test_script).read_text())
        except (OSError, ValueError) as exc:
            raise TranslumeError(f"cannot read test script {ns.test_script}: {exc}") from None
    if ns.width < 320 or ns.height < 240:
        raise TranslumeError("--width/--height must be at least 320 x 240")
    _threadsafe_numba()
    from translume.cache.store import CacheStore

    viewer = Viewer(settings, CacheStore(ns.cache_dir), ns.width, ns.height, screenshot_dir=ns.screenshot_dir,
                    script=script, log_path=ns.test_log, visibility=ns.visibility, seed=ns.seed,
                    force=ns.force, dither=ns.dither)
    viewer.auto_exposure_pending = ns.exposure is None
    return viewer.run()


def _threadsafe_numba() -> None:
    """Bakes and relights run numba parallel kernels on two threads at once: use a thread-safe layer."""
    if not os.environ.get("NUMBA_THREADING_LAYER"):
        import numba

        try:  # GNU OpenMP is thread-safe; numba's "threadsafe" would first try (and warn about) old TBB
            import numba.np.ufunc.omppool  # noqa: F401

            numba.config.THREADING_LAYER = "omp"
        except ImportError:
            numba.config.THREADING_LAYER = "threadsafe"


# ----------------------------------------------------------------------------- mouse

class EnvDrag:
    """Which mouse gestures rotate the environment (pure logic, testable without a window).

    ``event(kind, x, right, left, shift)`` with kind in {"down", "drag", "up", "other"}
    returns (consumed, degrees): consumed says the event belongs to an environment
    drag (the camera must not see it); degrees is the rotation to add (or 0).
    """

    def __init__(self, deg_per_pixel: float = DRAG_DEG_PER_PIXEL):
        self.deg_per_pixel = float(deg_per_pixel)
        self.active = False
        self.x = 0.0

    def event(self, kind: str, x: float, right: bool, left: bool, shift: bool) -> tuple[bool, float]:
        if kind == "down":
            if right or (left and shift):
                self.active, self.x = True, float(x)
                return True, 0.0
            return False, 0.0
        if kind == "drag" and self.active:
            dx = float(x) - self.x
            self.x = float(x)
            return True, dx * self.deg_per_pixel
        if kind == "up" and self.active:
            self.active = False
            return True, 0.0
        return False, 0.0


# ----------------------------------------------------------------------------- worker messages

@dataclass
class Loaded:
    """What the bake worker hands to the UI thread."""

    settings: Any
    data: Any            # app.relight.TransportData
    engine: Any          # app.relight.RelightEngine (used only on the relight worker)
    marble: np.ndarray   # (V, 3) float32 marble factor
    ground: Any          # gui_env.GroundShading
    ground_mesh: tuple   # (positions, triangles, height, side)
    cache_hit: bool
    seconds: float
    bake_report: dict = field(default_factory=dict)


@dataclass
class BakeRequest:
    """One submitted bake: ``seq`` increases with every submission (the newest decides ``baking``)."""

    seq: int
    settings: Any


@dataclass
class RelightRequest:
    seq: int
    settings: Any
    eye: np.ndarray
    loaded: Loaded
    env_choice: int = 0   # counts the user's environment choices: a new choice of a failed file retries it
    auto_exposure: bool = False  # pick the exposure from this frame as `render` does (no --exposure given)


@dataclass
class RelightResult:
    seq: int
    loaded: Loaded
    colours: np.ndarray          # (V, 3) float32 display colours of the object
    radiance: np.ndarray         # (V, 3) float32 linear (texture applied)
    sky: Any | None              # gui_env.SkySphere when the environment changed
    sky_colours: np.ndarray | None
    ground_colours: np.ndarray | None
    ground_radiance: np.ndarray | None
    relight_ms: float
    shade_ms: float
    total_ms: float
    settings: Any = None
    eye: np.ndarray | None = None
    env: str | None = None         # the environment actually used (the old one if the new one failed)
    env_error: str | None = None   # why settings.env could not be loaded (one line), else None
    auto_ev: float | None = None   # the automatic exposure this frame was coloured with (auto_exposure requests)


class RelightJob:
    """The relight worker's function and its caches (touched only on the worker thread).

    An environment that fails to load does not replace the current one: the frame is
    relit with the previous environment and the result carries ``env_error`` (the
    window shows it and puts its settings back); a failed (spec, env_choice) is
    remembered, so requests already queued with it fail at once instead of re-reading
    the file, while choosing the file again (a new env_choice) retries it.
    Without any previous environment the error is raised.
    """

    def __init__(self):
        self.env_spec = None
        self.source = None
        self.sky = None
        self.sky_ev = None
        self.engine = None
        self.light_key = None
        self.cube_id = None
        self.ground_key = None
        self.failed_env: tuple[str, int, str] | None = None  # (spec, env_choice, error line) of the last failure

    def __call__(self, req: RelightRequest) -> RelightResult:
        from translume.app.gui_env import display_colours, sky_sphere
        from translume.app.lighting import LightingSource
        from translume.assets.envmaps import load_environment

        t0 = time.perf_counter()
        s, ld = req.settings, req.loaded
        sky = sky_colours = None
        env_error = None
        if s.env != self.env_spec:
            try:
                if self.failed_env is not None and self.failed_env[:2] == (s.env, req.env_choice):
                    raise TranslumeError(self.failed_env[2])
                env = load_environment(s.env)
                source = LightingSource.from_environment(env, 32)
                new_sky = sky_sphere(env)
            except Exception as exc:
                env_error = _error_line(exc)
                if not env_error.startswith("environment") and s.env not in env_error:
                    env_error = f"environment {s.env}: {env_error}"
                self.failed_env = (s.env, req.env_choice, env_error)
                if self.source is None:
                    raise TranslumeError(env_error) from None
            else:
                self.source, self.sky = source, new_sky
                sky = new_sky
                self.env_spec, self.sky_ev = s.env, None
                self.light_key = None
                self.failed_env = None
        eng = ld.engine
        if eng is not self.engine:
            self.engine, self.light_key = eng, None
        relight_ms = 0.0
        key = (self.env_spec, s.env_rotation_deg, s.light_terms)
        if key != self.light_key:
            ta = time.perf_counter()
            if eng.light_terms != s.light_terms:
                cube = eng.cube
                eng.cube = None  # the setter relights when a cube is set; set_environment does it below
                eng.light_terms = s.light_terms
                eng.cube = cube
            eng.set_environment(self.source, s.env_rotation_deg)
            relight_ms = (time.perf_counter() - ta) * 1e3
            self.light_key = key
        comps = sorted(s.components() & set(ld.data.available()))
        ta = time.perf_counter()
        if comps:
            radiance = eng.shade(req.eye, comps)
        else:
            radiance = np.zeros((len(ld.data.vertices), 3), np.float32)
        shade_ms = (time.perf_counter() - ta) * 1e3
        auto_ev = None
        if req.auto_exposure and np.any(radiance > 0):  # the first lit frame is already well exposed
            from translume.app.imageio import auto_exposure  # what `render` applies to the same shaded vertices

            s = s.edited(exposure_ev=auto_exposure(radiance))
            auto_ev = s.exposure_ev
        if self.sky_ev != s.exposure_ev or sky is not None:
            sky_colours = display_colours(self.sky.radiance, s.exposure_ev)
            self.sky_ev = s.exposure_ev
        if s.texture:
            radiance = radiance * ld.marble
        colours = display_colours(radiance, s.exposure_ev)
        ground_colours = ground_radiance = None
        gkey = (id(ld), self.light_key, s.exposure_ev)
        if gkey != self.ground_key and ld.ground is not None:
            ground_radiance = ld.ground.radiance(eng.cube)
            ground_colours = display_colours(ground_radiance, s.exposure_ev)
            self.ground_key = gkey
        return RelightResult(req.seq, ld, colours, radiance, sky, sky_colours, ground_colours, ground_radiance,
                             relight_ms, shade_ms, (time.perf_counter() - t0) * 1e3, s, req.eye,
                             self.env_spec, env_error, auto_ev)


def load_for_view(settings, store, progress=None, visibility: str = "auto", seed: int = 0,
                  force: bool = False, dither: bool = False) -> Loaded:
    """Bake (through the cache) and build everything the window needs for ``settings``."""
    from dataclasses import replace

    from translume.app.camera import bounding_sphere
    from translume.app.gui_env import GROUND_N, GroundShading, ground_grid, marble_factor
    from translume.app.relight import RelightEngine, load_transport
    from translume.app.render_gl import MARBLE_CELLS_PER_RADIUS
    from translume.bake.pipeline import bake

    params = replace(settings.bake_params(), visibility=visibility, seed=seed, dither=dither)
    t0 = time.perf_counter()
    res = bake(settings.mesh, settings.material(), params, unit_mm=settings.unit_mm, store=store,
               force=force, progress=progress)
    data = load_transport(res)
    engine = RelightEngine(data, light_terms=settings.light_terms)
    centre, radius = bounding_sphere(data.vertices)
    marble = marble_factor(data.vertices, centre, MARBLE_CELLS_PER_RADIUS / max(radius, 1e-9))
    gpos, gtri, gh, gside = ground_grid(data.vertices)
    ground = GroundShading(gpos, data.vertices, data.triangles, shadows=settings.shadows,
                           spacing=gside / (GROUND_N - 1))
    return Loaded(settings, data, engine, marble, ground, (gpos, gtri, gh, gside), bool(res.cache_hit),
                  time.perf_counter() - t0, res.report())


# ----------------------------------------------------------------------------- window

class Viewer:
    """The window: widgets, the apply path, worker plumbing and drawing."""

    OBJECT, SKY, GROUND = "object", "sky", "ground"

    def __init__(self, settings, store, width: int = 1280, height: int = 800, *, screenshot_dir: str = ".",
                 script: list | None = None, log_path: str | None = None, visibility: str = "auto",
                 seed: int = 0, force: bool = False, dither: bool = False):
        import open3d.visualization.gui as gui
        import open3d.visualization.rendering as rendering

        from translume.app.gui_workers import LatestWorker

        self.gui, self.rendering = gui, rendering
        self.store, self.visibility, self.seed, self.force = store, visibility, seed, force
        self.dither = dither
        self.screenshot_dir = Path(screenshot_dir)
        self.app = gui.Application.instance
        self.app.initialize()
        self.window = self.app.create_window("translume", int(width), int(height))
        self.settings = settings
        self.applied = None
        self.loaded: Loaded | None = None       # the result on screen / being relit
        self.shown: Loaded | None = None        # whose geometry is in the scene
        self._seq = 0
        self._shown_seq = -1
        self._bake_seq = 0                      # newest submitted bake (BakeRequest.seq)
        self._env_choice = 0                    # RelightRequest.env_choice
        self._keep: list = []                   # arrays Open3D may still read this frame
        self._last_result: RelightResult | None = None
        self._eye = None
        self._sky_dirs = None
        self._radius = 1.0
        self._fov = 35.0
        self._drag = EnvDrag()
        self.status_text = ""
        self.error_text = ""
        self.exit_code = 0
        self.stats = {"frames": 0, "results": 0, "stale": 0, "relight_ms": 0.0, "shade_ms": 0.0,
                      "render_ms": 0.0, "fps": 0.0, "worker_ms": 0.0}
        self._tick_prev = None
        self._frame_times: list[float] = []   # intervals between drawn frames (render ms)
        self._draw_times: list[float] = []    # wall-clock times of drawn frames (fps)
        self._first_draw: float | None = None
        self._handler_ms = 0.0
        self._redraw_pending = False
        self.baking = False
        self.progress_state: dict | None = None
        self._closing = False
        self._close_ticks = -1
        self._post_lock = threading.Lock()
        self._build_ui()
        self.relight_worker = LatestWorker(RelightJob(), self._post_relight, self._post_error, "relight")
        self.bake_worker = LatestWorker(self._bake_job, self._post_bake, self._post_bake_error, "bake")
        self.script = ScriptRunner(self, script, log_path) if script is not None else None
        self.apply(settings)

    # ------------------------------------------------------------------ UI construction

    def _build_ui(self) -> None:
        gui, rendering = self.gui, self.rendering
        w = self.window
        em = w.theme.font_size
        self.em = em
        self.scene = gui.SceneWidget()
        self.scene.scene = rendering.Open3DScene(w.renderer)
        self.scene.scene.set_background([0.0, 0.0, 0.0, 1.0])
        self.scene.scene.show_skybox(False)
        self.scene.scene.show_axes(False)
        self.scene.scene.view.set_post_processing(False)  # colours reach the screen unchanged
        self.scene.set_on_mouse(self._on_mouse)
        self.scene.set_on_key(self._on_key)
        w.add_child(self.scene)

        self.handlers: dict[str, Any] = {}
        self.widgets: dict[str, Any] = {}
        panel = gui.ScrollableVert(0.25 * em, gui.Margins(0.5 * em, 0.5 * em, 0.5 * em, 0.5 * em))
        self.panel = panel

        def section(title):
            c = gui.CollapsableVert(title, 0.25 * em, gui.Margins(0.5 * em, 0, 0, 0))
            panel.add_child(c)
            return c

        def row(parent, label, widget):
            h = gui.Horiz(0.25 * em)
            h.add_child(gui.Label(label))
            h.add_child(widget)
            parent.add_child(h)

        # environment
        env_box = section("Environment")
        from translume.assets.envmaps import list_environments

        self._env_names = list(list_environments())
        combo = gui.Combobox()
        for n in self._env_names:
            combo.add_item(n)
        self._reg("env", combo, lambda text, idx: self.edit(env=text), combo.set_on_selection_changed)
        env_box.add_child(combo)
        btn = gui.Button("Open EXR / HDR / KTX...")
        btn.set_on_clicked(self._open_env_dialog)
        env_box.add_child(btn)
        rot = gui.Slider(gui.Slider.DOUBLE)
        rot.set_limits(0.0, 360.0)
        self._reg("env_rotation_deg", rot, lambda v: self.edit(env_rotation_deg=v), rot.set_on_value_changed)
        row(env_box, "rotation", rot)

        # material
        from translume.assets.materials import PRESETS

        mat_box = section("Material")
        presets = gui.Combobox()
        self._preset_names = list(PRESETS) + ["custom"]
        for n in self._preset_names:
            presets.add_item(n)
        self._reg("preset", presets, lambda text, idx: self._on_preset(text), presets.set_on_selection_changed)
        mat_box.add_child(presets)
        ss = gui.VectorEdit()
        self._reg("sigma_s", ss, lambda v: self.edit(sigma_s=tuple(float(x) for x in v)), ss.set_on_value_changed)
        row(mat_box, "sigma_s' (1/mm)", ss)
        sa = gui.VectorEdit()
        self._reg("sigma_a", sa, lambda v: self.edit(sigma_a=tuple(float(x) for x in v)), sa.set_on_value_changed)
        row(mat_box, "sigma_a (1/mm)", sa)
        for name, label in (("eta", "eta"), ("g", "g (HG)")):
            ne = gui.NumberEdit(gui.NumberEdit.DOUBLE)
            ne.decimal_precision = 3
            self._reg(name, ne, (lambda n: lambda v: self.edit(**{n: float(v)}))(name), ne.set_on_value_changed)
            row(mat_box, label, ne)
        size = gui.NumberEdit(gui.NumberEdit.DOUBLE)
        size.decimal_precision = 2
        self._reg("size_mm", size, lambda v: self._on_size(float(v)), size.set_on_value_changed)
        row(mat_box, "object size (mm)", size)
        self.progress = gui.ProgressBar()
        self.progress.visible = False
        mat_box.add_child(self.progress)
        self.bake_label = gui.Label("")
        mat_box.add_child(self.bake_label)

        # shading
        sh_box = section("Shading")
        for name, label in (("multiple", "multiple scattering"), ("single", "single scattering"),
                            ("specular", "specular"), ("baseline", "no-scattering baseline"),
                            ("shadows", "shadows (re-bakes)"), ("texture", "marble texture"),
                            ("ground", "ground plane")):
            cb = gui.Checkbox(label)
            self._reg(name, cb, (lambda n: lambda v: self.edit(**{n: bool(v)}))(name), cb.set_on_checked)
            sh_box.add_child(cb)
        ev = gui.Slider(gui.Slider.DOUBLE)
        from translume.app.gui_settings import EXPOSURE_RANGE, LIGHT_TERMS_RANGE

        ev.set_limits(*EXPOSURE_RANGE)
        self._reg("exposure_ev", ev, lambda v: self.edit(exposure_ev=v), ev.set_on_value_changed)
        row(sh_box, "exposure (EV)", ev)
        lt = gui.Slider(gui.Slider.INT)
        lt.set_limits(*LIGHT_TERMS_RANGE)
        self._reg("light_terms", lt, lambda v: self.edit(light_terms=int(v)), lt.set_on_value_changed)
        row(sh_box, "light terms", lt)

        # actions
        act = gui.Horiz(0.25 * em)
        shot = gui.Button("Screenshot")
        self.handlers["screenshot"] = lambda *_: self.screenshot()
        shot.set_on_clicked(self.handlers["screenshot"])
        act.add_child(shot)
        hb = gui.Button("Help")
        self.handlers["help"] = lambda *_: self.edit(show_help=not self.settings.show_help)
        hb.set_on_clicked(self.handlers["help"])
        act.add_child(hb)
        panel.add_child(act)
        self.status = gui.Label("")
        panel.add_child(self.status)
        w.add_child(panel)

        self.overlay = gui.Label("")
        self.overlay.text_color = gui.Color(1.0, 1.0, 0.3)
        self.overlay.background_color = gui.Color(0.0, 0.0, 0.0, 0.6)
        w.add_child(self.overlay)
        self.help = gui.Vert(0.2 * em, gui.Margins(em, em, em, em))
        self.help.background_color = gui.Color(0.1, 0.1, 0.1, 0.85)
        self.help.add_child(gui.Label("Keyboard and mouse"))
        for key, what in SHORTCUTS:
            self.help.add_child(gui.Label(f"{key:<30} {what}"))
        self.help.visible = False
        w.add_child(self.help)
        w.set_on_layout(self._on_layout)
        w.set_on_tick_event(self._on_tick)
        w.set_on_close(self._on_close)

    def _reg(self, name: str, widget, handler, connect) -> None:
        self.widgets[name] = widget
        self.handlers[name] = handler
        connect(handler)

    def _on_layout(self, ctx) -> None:
        r = self.window.content_rect
        pw = int(22 * self.em)
        self.panel.frame = self.gui.Rect(r.get_right() - pw, r.y, pw, r.height)
        self.scene.frame = self.gui.Rect(r.x, r.y, r.width - pw, r.height)
        pref = self.overlay.calc_preferred_size(ctx, self.gui.Widget.Constraints())
        self.overlay.frame = self.gui.Rect(r.x + 4, r.y + 4, pref.width, pref.height)
        hp = self.help.calc_preferred_size(ctx, self.gui.Widget.Constraints())
        sw = r.width - pw
        self.help.frame = self.gui.Rect(r.x + max(0, (sw - hp.width) // 2), r.y + max(0, (r.height - hp.height) // 2),
                                        min(hp.width, sw), min(hp.height, r.height))

    # ------------------------------------------------------------------ the apply path

    def edit(self, **changes) -> None:
        """Apply the current settings with ``changes`` (invalid values: one status line)."""
        from translume.app.gui_settings import SettingsError

        try:
            new = self.settings.edited(**changes)
        except (SettingsError, TranslumeError, ValueError) as exc:
            self._set_error(str(exc))
            self._sync_widgets(self.settings)
            return
        self.apply(new)

    def apply(self, new) -> None:
        """The one place where settings take effect."""
        from translume.app.gui_settings import PARAM_FIELDS, SettingsError, plan

        try:
            if new.key(PARAM_FIELDS) != (self.applied.key(PARAM_FIELDS) if self.applied else None):
                new.bake_params()
            if new.env != (self.applied.env if self.applied else None):
                _check_env(new.env)
        except (SettingsError, TranslumeError, ValueError) as exc:
            self._set_error(str(exc))
            self._sync_widgets(self.settings)
            return
        work = plan(self.applied, new)
        if "environment" in work:
            self._env_choice += 1
        self.settings = new
        self.applied = new
        self.error_text = ""
        self._update_status()
        self._sync_widgets(new)
        if "bake" in work:
            self._start_bake(new)
        if "scene" in work:
            self._apply_scene(new)
        if work & {"environment", "relight", "display"}:
            self._request_relight()

    def _sync_widgets(self, s) -> None:
        """Show ``s`` in every control (setting a widget's value does not fire its callback)."""
        wd = self.widgets
        if s.env in self._env_names:
            wd["env"].selected_index = self._env_names.index(s.env)
        wd["env_rotation_deg"].double_value = s.env_rotation_deg
        wd["preset"].selected_index = self._preset_names.index(s.preset) if s.preset in self._preset_names \
            else len(self._preset_names) - 1
        wd["sigma_s"].vector_value = list(s.sigma_s)
        wd["sigma_a"].vector_value = list(s.sigma_a)
        wd["eta"].double_value = s.eta
        wd["g"].double_value = s.g
        extent = self._mesh_extent()
        if extent:
            wd["size_mm"].double_value = extent * (s.unit_mm or 1.0)
        for name in ("multiple", "single", "specular", "baseline", "shadows", "texture", "ground"):
            wd[name].checked = bool(getattr(s, name))
        wd["exposure_ev"].double_value = s.exposure_ev
        wd["light_terms"].int_value = s.light_terms
        if self.loaded is not None:
            avail = set(self.loaded.data.available())
            for name in ("multiple", "single", "baseline"):
                wd[name].enabled = name in avail

    def _mesh_extent(self) -> float | None:
        """Largest bounding-box side of the shown mesh, in mesh units."""
        if self.loaded is None:
            return None
        v = self.loaded.data.vertices
        return float(np.max(v.max(axis=0) - v.min(axis=0)))

    def _on_preset(self, name: str) -> None:
        if name == "custom":
            return
        from dataclasses import replace

        try:
            new = self.settings.with_preset(name)
        except TranslumeError as exc:
            self._set_error(str(exc))
            return
        self.apply(replace(new, preset=name))

    def _on_size(self, size_mm: float) -> None:
        extent = self._mesh_extent()
        if not extent or not size_mm > 0:
            self._set_error("object size must be > 0 mm")
            self._sync_widgets(self.settings)
            return
        self.edit(unit_mm=size_mm / extent)

    def _open_env_dialog(self) -> None:
        gui = self.gui
        dlg = gui.FileDialog(gui.FileDialog.OPEN, "Open environment map", self.window.theme)
        dlg.add_filter(".exr .hdr .pic .ktx", "HDR environment maps (.exr, .hdr, .ktx)")
        dlg.add_filter("", "All files")

        def done(path):
            self.window.close_dialog()
            self.edit(env=str(path))

        dlg.set_on_cancel(self.window.close_dialog)
        dlg.set_on_done(done)
        self.window.show_dialog(dlg)

    def _apply_scene(self, s) -> None:
        sc = self.scene.scene
        if sc.has_geometry(self.GROUND):
            sc.show_geometry(self.GROUND, bool(s.ground))
        self.help.visible = bool(s.show_help)
        self.overlay.visible = bool(s.show_overlay)
        self.window.set_needs_layout()

    def _set_error(self, text: str) -> None:
        self.error_text = text.strip().splitlines()[0] if text.strip() else ""
        self._update_status()

    def _update_status(self) -> None:
        self.status.text = ("error: " + self.error_text) if self.error_text else self.status_text

    # ------------------------------------------------------------------ bake worker

    def _start_bake(self, s) -> None:
        self.baking = True
        self.progress.visible = True
        self.progress.value = 0.0
        self.bake_label.text = f"baking {s.mesh} in {s.preset}..."
        self._bake_seq += 1
        self.bake_worker.submit(BakeRequest(self._bake_seq, s))

    def _bake_job(self, req: BakeRequest) -> Loaded:
        """Runs on the bake worker; ``--force`` applies to the first bake only (later ones use the cache)."""
        from translume.app.gui_workers import PostingProgress

        prog = PostingProgress(lambda msg: self._post(lambda: self._on_progress(msg)))
        force, self.force = self.force, False
        return load_for_view(req.settings, self.store, prog, self.visibility, self.seed, force, self.dither)

    def _post(self, fn) -> None:
        """Run ``fn`` on the UI thread (called from worker threads); nothing once closing starts."""
        with self._post_lock:
            if not self._closing:
                self.app.post_to_main_thread(self.window, fn)

    def _post_bake(self, req: BakeRequest, loaded: Loaded) -> None:
        self._post(lambda: self._on_loaded(req.seq, loaded))

    def _post_relight(self, req, res: RelightResult) -> None:
        self._post(lambda: self._on_relit(res))

    def _post_error(self, req, exc: BaseException) -> None:
        text = _error_line(exc)
        self._post(lambda: self._on_error(req, text))

    def _post_bake_error(self, req: BakeRequest, exc: BaseException) -> None:
        text = _error_line(exc)
        self._post(lambda: self._on_bake_error(req, text))

    def _on_error(self, req, text: str) -> None:
        self._set_error(text)
        if self.script is not None:
            self.script.log("error", text=text)

    def _on_bake_error(self, req: BakeRequest, text: str) -> None:
        """A bake failed: if it was the newest, the bake is over and the settings go back to the
        material on screen (so the widgets show it and entering the failed values again retries)."""
        if req.seq == self._bake_seq:
            self.baking = False
            self.progress.visible = False
            self.bake_label.text = ""
            if self.loaded is not None:
                from dataclasses import replace

                from translume.app.gui_settings import BAKE_FIELDS

                good = self.loaded.settings
                back = {n: getattr(good, n) for n in BAKE_FIELDS + ("preset",)}
                self.settings = replace(self.settings, **back)
                self.applied = replace(self.applied, **back) if self.applied is not None else self.settings
                self._sync_widgets(self.settings)
        self._on_error(req, text)

    def _on_progress(self, msg: dict) -> None:
        self.progress_state = msg
        frac = msg.get("fraction")
        if frac is not None:
            self.progress.value = float(frac)
        self.bake_label.text = f"{msg['stage']}: {msg.get('text') or ''}".strip()
        if self.script is not None:
            self.script.log("progress", stage=msg["stage"], fraction=frac, visible=bool(self.progress.visible))

    def _on_loaded(self, seq: int, loaded: Loaded) -> None:
        if seq == self._bake_seq:  # else a newer bake is on its way; still show this one meanwhile
            self.baking = False
            self.progress.visible = False
        state = "cache hit" if loaded.cache_hit else "baked"
        self.bake_label.text = (f"{state}: {len(loaded.data.vertices)} vertices, {loaded.seconds:.1f} s"
                                if not self.baking else self.bake_label.text)
        self.loaded = loaded
        self._sync_widgets(self.settings)
        if self.script is not None:
            self.script.log("loaded", cache_hit=loaded.cache_hit, vertices=len(loaded.data.vertices),
                            preset=loaded.settings.preset, unit_mm=loaded.settings.unit_mm, baking=self.baking)
        self._request_relight()

    # ------------------------------------------------------------------ relight worker

    def _request_relight(self) -> None:
        if self.loaded is None:
            return
        self._seq += 1
        eye = self._eye if self._eye is not None else self._default_eye(self.loaded)
        self.relight_worker.submit(RelightRequest(self._seq, self.settings, np.array(eye, np.float64), self.loaded,
                                                  self._env_choice, getattr(self, "auto_exposure_pending", False)))

    def _default_eye(self, loaded: Loaded) -> np.ndarray:
        from translume.app.camera import frame_object

        cam = frame_object(loaded.data.vertices, 640, 480)
        return np.array(cam.eye)

    def _on_relit(self, res: RelightResult) -> None:
        if res.seq < self._shown_seq:
            self.stats["stale"] += 1
            return
        self._shown_seq = res.seq
        if res.env_error is not None:
            self._env_failed(res.settings.env, res.env, res.env_error)
        sc = self.scene.scene
        rendering = self.rendering
        keep = []
        if res.sky is not None:
            if sc.has_geometry(self.SKY):
                sc.remove_geometry(self.SKY)
            mesh = _tmesh(res.sky.directions, -res.sky.directions, res.sky.triangles, res.sky_colours)
            sc.add_geometry(self.SKY, mesh, _unlit(rendering))
            keep.append(mesh)
        elif res.sky_colours is not None and sc.has_geometry(self.SKY):
            keep.append(_update_colours(sc, self.SKY, self._sky_dirs, res.sky_colours, rendering))
        if res.sky is not None:
            self._sky_dirs = res.sky.directions
        if self.shown is not res.loaded:
            self._install_object(res, keep)
        else:
            keep.append(_update_colours(sc, self.OBJECT, res.loaded.data.vertices, res.colours, rendering))
            if res.ground_colours is not None and sc.has_geometry(self.GROUND):
                keep.append(_update_colours(sc, self.GROUND, res.loaded.ground_mesh[0], res.ground_colours,
                                            rendering))
        self._place_sky()
        self._keep = keep + [res]  # alive until the next result replaces them
        if res.ground_radiance is None and self._last_result is not None and self._last_result.loaded is res.loaded:
            res.ground_radiance = self._last_result.ground_radiance
        self._last_result = res
        if getattr(self, "auto_exposure_pending", False) and res.auto_ev is not None:
            self.auto_exposure_pending = False  # once, on the first lit frame (shown with it); then the user's
            self.edit(exposure_ev=res.auto_ev)
        self.stats["results"] += 1
        self.stats["relight_ms"] = res.relight_ms if res.relight_ms else self.stats["relight_ms"]
        self.stats["shade_ms"] = res.shade_ms
        self.stats["worker_ms"] = res.total_ms
        self._redraw_pending = True
        self.window.post_redraw()
        if self.script is not None:
            self.script.log("result", seq=res.seq, baking=self.baking, relight_ms=round(res.relight_ms, 3),
                            shade_ms=round(res.shade_ms, 3), worker_ms=round(res.total_ms, 3),
                            render_ms=round(self.stats["render_ms"], 3), fps=round(self.stats["fps"], 3))

    def _env_failed(self, bad: str, good: str, text: str) -> None:
        """An environment could not be loaded: one status line, and settings and widgets go back
        to the environment still shown (choosing the bad one again tries again)."""
        if self.settings.env == bad and good is not None:
            from dataclasses import replace

            self.settings = replace(self.settings, env=good)
            self.applied = replace(self.applied, env=good) if self.applied is not None else self.settings
            self._sync_widgets(self.settings)
        self._on_error(None, text)

    def _install_object(self, res: RelightResult, keep: list) -> None:
        """New geometry (first result of a bake): add object and ground, frame the camera if needed."""
        sc = self.scene.scene
        rendering = self.rendering
        ld = res.loaded
        same_mesh = self.shown is not None and self.shown.data.vertices.shape == ld.data.vertices.shape and \
            np.array_equal(self.shown.data.vertices, ld.data.vertices)
        for name in (self.OBJECT, self.GROUND):
            if sc.has_geometry(name):
                sc.remove_geometry(name)
        mesh = _tmesh(ld.data.vertices, ld.data.normals, ld.data.triangles, res.colours)
        sc.add_geometry(self.OBJECT, mesh, _unlit(rendering))
        keep.append(mesh)
        gpos, gtri, _, _ = ld.ground_mesh
        gcol = res.ground_colours if res.ground_colours is not None else np.zeros_like(gpos)
        gmesh = _tmesh(gpos, np.tile(np.float32([[0, 1, 0]]), (len(gpos), 1)), gtri, gcol)
        sc.add_geometry(self.GROUND, gmesh, _unlit(rendering))
        sc.show_geometry(self.GROUND, bool(self.settings.ground))
        keep.append(gmesh)
        self.shown = ld
        if not same_mesh:
            self.reset_camera()

    def reset_camera(self) -> None:
        """Frame the object from app.camera's default direction."""
        if self.shown is None:
            return
        o3d = _o3d()
        from translume.app.camera import bounding_sphere, frame_object

        v = self.shown.data.vertices
        fr = self.scene.frame
        cam = frame_object(v, max(fr.width, 1), max(fr.height, 1))
        centre, radius = bounding_sphere(v)
        gpos = self.shown.ground_mesh[0]
        pts = np.concatenate([v, gpos])
        bb = o3d.geometry.AxisAlignedBoundingBox(pts.min(0).astype(np.float64), pts.max(0).astype(np.float64))
        self.scene.setup_camera(cam.fov_deg, bb, centre.astype(np.float32))
        self.scene.look_at(np.float32(cam.target), np.float32(cam.eye), np.float32(cam.up))
        self._radius = float(max(radius, 1e-6))
        self._fov = cam.fov_deg
        self._ensure_far(force=True)
        self._eye = None
        self._check_eye()

    def _ensure_far(self, force: bool = False) -> None:
        """Keep the far plane beyond the sky sphere (Open3D's controls may shrink it)."""
        if self.shown is None:
            return
        cam = self.scene.scene.camera
        want_far = 200.0 * self._radius
        if force or cam.get_far() < 0.99 * want_far:
            fr = self.scene.frame
            aspect = max(fr.width, 1) / max(fr.height, 1)
            fov = cam.get_field_of_view() if not force else self._fov
            near = min(cam.get_near(), 0.05 * self._radius) if not force else 0.05 * self._radius
            cam.set_projection(fov, aspect, near, want_far, self.rendering.Camera.FovType.Vertical)

    def _place_sky(self) -> None:
        """Sky sphere: centred on the eye, radius 100 bounding radii, rotated with the lighting."""
        sc = self.scene.scene
        if not sc.has_geometry(self.SKY) or self.shown is None:
            return
        from translume.app.gui_env import transform
        from translume.app.lighting import rotation_y

        eye = self._camera_eye()
        sc.set_geometry_transform(self.SKY, transform(rotation_y(self.settings.env_rotation_deg), eye,
                                                      100.0 * self._radius))

    def _camera_eye(self) -> np.ndarray:
        m = np.asarray(self.scene.scene.camera.get_model_matrix(), dtype=np.float64)
        return m[:3, 3].copy()

    def _check_eye(self) -> None:
        """A camera move changes view-dependent shading: request a relight when the eye moved."""
        if self.shown is None:
            return
        eye = self._camera_eye()
        if self._eye is None or np.linalg.norm(eye - self._eye) > 1e-4 * self._radius:
            self._eye = eye
            self._place_sky()
            self._request_relight()

    # ------------------------------------------------------------------ events

    def _on_tick(self) -> bool:
        if self._closing:
            self._close_ticks -= 1
            if self._close_ticks == 0:
                self._exit_process()
            return False
        t0 = time.perf_counter()
        now = time.monotonic()
        if self._tick_prev is not None and self._redraw_was_pending:
            self._frame_times.append(t0 - self._tick_prev)
            self._frame_times = self._frame_times[-30:]
            self.stats["frames"] += 1
            ft = float(np.mean(self._frame_times)) * 1e3
            self.stats["render_ms"] = max(ft - self._handler_ms, 0.0)
            self._draw_times.append(now)
            if self._first_draw is None:
                self._first_draw = now
        self._draw_times = [t for t in self._draw_times if t > now - FPS_WINDOW_S]
        self.stats["fps"] = drawn_fps(self._draw_times, now, FPS_WINDOW_S, self._first_draw)
        self._tick_prev = t0
        self._ensure_far()
        self._check_eye()
        if self.script is not None:
            self.script.step()
        self._update_overlay()
        redraw = self._redraw_pending
        self._redraw_was_pending = redraw
        self._redraw_pending = False
        self._handler_ms = (time.perf_counter() - t0) * 1e3
        return redraw

    _redraw_was_pending = False

    def _update_overlay(self) -> None:
        st = self.stats
        lt = self.settings.light_terms
        nv = len(self.loaded.data.vertices) if self.loaded is not None else 0
        text = (f"{st['fps']:5.1f} fps | relight {st['relight_ms']:6.1f} ms | shade {st['shade_ms']:5.1f} ms | "
                f"render {st['render_ms']:6.1f} ms | L={lt} | {nv} vertices")
        if self.baking:
            text += " | baking..."
        if text != self.overlay.text:
            self.overlay.text = text

    def _on_mouse(self, event):
        gui = self.gui
        t = event.type
        ME = gui.MouseEvent.Type
        kind = {ME.BUTTON_DOWN: "down", ME.DRAG: "drag", ME.BUTTON_UP: "up"}.get(t, "other")
        right = event.is_button_down(gui.MouseButton.RIGHT)
        left = event.is_button_down(gui.MouseButton.LEFT)
        shift = event.is_modifier_down(gui.KeyModifier.SHIFT)
        consumed, deg = self.mouse(kind, event.x, right, left, shift)
        if self.script is not None and kind != "other":
            self.script.log("mouse_event", type=kind, right=right, left=left, consumed=consumed)
        R = gui.Widget.EventCallbackResult
        return R.CONSUMED if consumed else R.IGNORED

    def mouse(self, kind: str, x: float, right: bool, left: bool, shift: bool) -> tuple[bool, float]:
        """Route a mouse event (also used by the test script); returns EnvDrag's answer."""
        consumed, deg = self._drag.event(kind, x, right, left, shift)
        if deg:
            self.edit(env_rotation_deg=self.settings.env_rotation_deg + deg)
        return consumed, deg

    def _on_key(self, event):
        gui = self.gui
        R = gui.Widget.EventCallbackResult
        if event.type != gui.KeyEvent.Type.DOWN:
            return R.IGNORED
        return R.CONSUMED if self.key(int(event.key)) else R.IGNORED

    def key(self, code: int) -> bool:
        """Apply the shortcut of key ``code`` (gui.KeyName value); False if it has none."""
        K = self.gui.KeyName
        s = self.settings
        toggles = {K.M: "multiple", K.S: "single", K.P: "specular", K.B: "baseline", K.O: "shadows",
                   K.T: "texture", K.G: "ground"}
        toggles = {int(k): v for k, v in toggles.items()}
        if code in toggles:
            name = toggles[code]
            self.edit(**{name: not getattr(s, name)})
        elif code == int(K.LEFT):
            self.edit(env_rotation_deg=s.env_rotation_deg - 15.0)
        elif code == int(K.RIGHT):
            self.edit(env_rotation_deg=s.env_rotation_deg + 15.0)
        elif code == int(K.LEFT_BRACKET):
            self.edit(exposure_ev=s.exposure_ev - 0.5)
        elif code == int(K.RIGHT_BRACKET):
            self.edit(exposure_ev=s.exposure_ev + 0.5)
        elif code == int(K.MINUS):
            self.edit(light_terms=max(8, s.light_terms // 2))
        elif code == int(K.EQUALS):
            self.edit(light_terms=min(1024, s.light_terms * 2))
        elif code == int(K.C):
            self.screenshot()
        elif code == int(K.R):
            self.reset_camera()
        elif code in (int(K.F1), int(K.SLASH)):
            self.edit(show_help=not s.show_help)
        else:
            return False
        return True

    def request_close(self) -> None:
        """Stop posting, stop the workers, and close the window a few ticks later (after Open3D
        has run every event already posted to it)."""
        if self._closing:
            return
        with self._post_lock:
            self._closing = True
        self.relight_worker.stop(2.0)
        self.bake_worker.stop(0.1)
        self._close_ticks = 3
        self._redraw_pending = True

    def _exit_process(self) -> None:
        """End the process without Open3D's teardown.

        Open3D 0.20 segfaults in Application::ProcessQueuedEvents after the last window
        closes (also with app.quit()) once this window has been used; everything of ours is
        finished here (workers stopped, screenshots written, test log saved), so the
        process leaves with os._exit and the right exit code.
        """
        import sys

        for t in threading.enumerate():
            if t.name == "screenshot":
                t.join(10.0)
        code = self.exit_code
        if self.script is not None:
            self.script.close()
            code = self.script.exit_code
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)

    def _on_close(self) -> bool:
        if self._close_ticks == 0:
            return True
        self.request_close()
        return False

    # ------------------------------------------------------------------ screenshots

    def screenshot(self, path: str | os.PathLike | None = None, on_done=None) -> Path:
        """Write the window's 3D view as PNG (exactly the pixels shown) and the linear radiance
        of the same view as EXR (headless renderer, when EGL is available).  Returns the PNG path."""
        if path is None:
            self.screenshot_dir.mkdir(parents=True, exist_ok=True)
            stamp = time.strftime("%Y%m%d-%H%M%S")
            n = 0
            while True:
                path = self.screenshot_dir / f"translume-{stamp}{'-%d' % n if n else ''}.png"
                if not path.exists():
                    break
                n += 1
        png = Path(path)
        res = self._last_result
        cam = self._camera_spec()
        settings = self.settings

        def got(image):
            rgb = np.asarray(image)[..., :3].copy()

            def write():
                from translume.app.imageio import write_png

                errors = []  # one line per failed file; any exception ends up here, never in a traceback
                written = png
                try:
                    write_png(png, rgb)
                except Exception as exc:
                    errors.append(_error_line(exc))
                    written = None
                exr = None
                if res is not None and cam is not None:
                    try:
                        exr = png.with_suffix(".exr")
                        write_linear_exr(exr, res, cam, settings)
                    except Exception as exc:
                        errors.append(_error_line(exc))
                        exr = None
                self._post(lambda: self._on_screenshot(written, exr, errors, on_done))

            threading.Thread(target=write, name="screenshot", daemon=True).start()

        self.scene.scene.scene.render_to_image(got)
        self._redraw_pending = True
        self.window.post_redraw()
        return png

    def _on_screenshot(self, png: Path | None, exr: Path | None, errors: list, on_done) -> None:
        """Screenshot written (png / exr None where writing failed; errors: one line each)."""
        saved = [p.name for p in (png, exr) if p is not None]
        self.status_text = ("saved " + " and ".join(saved)) if saved else ""
        self._set_error("screenshot: " + "; ".join(errors)) if errors else self._update_status()
        if self.script is not None:
            self.script.log("screenshot", png=str(png) if png else None, exr=str(exr) if exr else None,
                            errors=errors)
        if on_done is not None:
            on_done(png)

    def _camera_spec(self):
        """translume.app.camera.Camera of the current view (None before the first frame)."""
        from translume.app.camera import Camera

        if self.shown is None:
            return None
        cam = self.scene.scene.camera
        m = np.asarray(cam.get_model_matrix(), dtype=np.float64)
        eye, up, back = m[:3, 3], m[:3, 1], m[:3, 2]
        fr = self.scene.frame
        fov = cam.get_field_of_view()
        if cam.get_field_of_view_type() == self.rendering.Camera.FovType.Horizontal:
            fov = np.degrees(2 * np.arctan(np.tan(np.radians(fov) / 2) * fr.height / max(fr.width, 1)))
        return Camera(tuple(eye), tuple(eye - back), tuple(up), float(fov), max(fr.width, 1), max(fr.height, 1),
                      float(cam.get_near()), float(min(cam.get_far(), 1e6)))

    # ------------------------------------------------------------------ run

    def run(self) -> int:
        self.app.run()
        self.relight_worker.stop(1.0)
        self.bake_worker.stop(0.1)
        if self.script is not None:
            self.script.close()
            return self.script.exit_code
        return self.exit_code


def write_linear_exr(path: Path, res: RelightResult, camera, settings) -> None:
    """The linear radiance of a view (object, rotated environment, ground) as EXR, via app.render_gl."""
    from translume.app.imageio import write_exr
    from translume.app.lighting import LightingSource, rotation_y
    from translume.app.render_gl import HeadlessRenderer, PlaneSpec
    from translume.assets.envmaps import load_environment

    src = LightingSource.from_environment(load_environment(settings.env), 64)
    env_cube = src.cube(64, rotation_y(settings.env_rotation_deg)).astype(np.float32)
    ld = res.loaded
    plane = None
    if settings.ground and res.ground_radiance is not None:
        gpos, _, h, side = ld.ground_mesh
        n = int(round(np.sqrt(len(gpos))))
        centre = (float(gpos[:, 0].mean()), float(gpos[:, 2].mean()))
        plane = PlaneSpec(res.ground_radiance.reshape(n, n, 3), h, side, centre)
    with HeadlessRenderer() as r:
        img = r.render(ld.data.vertices, ld.data.triangles, res.radiance, camera, environment_cube=env_cube,
                       plane=plane)
    write_exr(path, img)


def _error_line(exc: BaseException) -> str:
    """One status line for a worker exception (traceback on stderr with TRANSLUME_DEBUG set)."""
    if os.environ.get("TRANSLUME_DEBUG"):
        import traceback

        traceback.print_exception(exc)
    text = str(exc) if isinstance(exc, TranslumeError) else f"{exc.__class__.__name__}: {exc}"
    return text.strip().splitlines()[0] if text.strip() else exc.__class__.__name__


def _check_env(spec: str) -> None:
    from translume.assets.envmaps import list_environments

    if spec in list_environments():
        return
    p = Path(spec)
    if not p.is_file():
        raise TranslumeError(f"environment {spec!r} is neither a bundled name nor an existing file")


# ----------------------------------------------------------------------------- Open3D helpers

def _o3d():
    import open3d as o3d

    return o3d


def _unlit(rendering):
    mat = rendering.MaterialRecord()
    mat.shader = "defaultUnlit"
    return mat


def _tmesh(positions, normals, triangles, colours):
    """t.geometry.TriangleMesh with positions, vertex normals and float32 colours only (DESIGN.md 5)."""
    o3d = _o3d()
    m = o3d.t.geometry.TriangleMesh()
    m.vertex.positions = o3d.core.Tensor(np.ascontiguousarray(positions, dtype=np.float32))
    m.vertex.normals = o3d.core.Tensor(np.ascontiguousarray(normals, dtype=np.float32))
    m.vertex.colors = o3d.core.Tensor(np.ascontiguousarray(colours, dtype=np.float32))
    m.triangle.indices = o3d.core.Tensor(np.ascontiguousarray(triangles, dtype=np.int32))
    return m


def _update_colours(scene, name: str, positions, colours, rendering):
    """Replace the vertex colours of ``name`` in place; returns the PointCloud to keep alive."""
    o3d = _o3d()
    pc = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.ascontiguousarray(positions, dtype=np.float32)))
    pc.point.colors = o3d.core.Tensor(np.ascontiguousarray(colours, dtype=np.float32))
    scene.scene.update_geometry(name, pc, rendering.Scene.UPDATE_COLORS_FLAG)
    return pc


# ----------------------------------------------------------------------------- test driver

class ScriptRunner:
    """Runs test steps inside the real window, one step per tick, and logs what happened.

    Steps (JSON objects, executed in order):
      {"wait": "idle"}              until no bake/relight is busy and a frame has been drawn
      {"wait": "loaded"}            until a bake result is shown
      {"wait": "frames", "n": N}    until N more frames were drawn
      {"ui": NAME, "value": V}      call the handler of control NAME (as the widget would)
      {"key": "M"}                  a keyboard shortcut (gui.KeyName name)
      {"edit": {FIELD: VALUE}}      Viewer.edit(**changes) (settings without a widget, e.g. mesh)
      {"mouse": [[kind, x, right, left, shift], ...]}  mouse events through Viewer.mouse
      {"xmouse": [ACTION, X, Y]}    a real X11 pointer event (XTest) at pixel (X, Y) of the 3D view,
                                    ACTION "move", "press1"/"release1" (left), "press3"/"release3"
                                    (right); it reaches the window's own _on_mouse callback
      {"orbit": DEG}                move the camera DEG about the vertical axis through the object
      {"screenshot": PATH}          PNG (+ EXR) of the view; waits until written
      {"animate_until_loaded": DEG} rotate the environment DEG per tick until a bake lands
      {"animate_frames": [DEG, N]}  rotate the environment DEG per tick for N drawn frames
      {"log_settings": true|LABEL}  record the current settings (and camera eye, baking, status line)
      {"quit": true}
    The log (JSON) has "events" (each with "t", seconds since start) and "stats".
    """

    TIMEOUT = 120.0

    def __init__(self, viewer: Viewer, steps: list, log_path: str | None):
        self.v = viewer
        self.steps = list(steps)
        self.i = 0
        self.log_path = log_path
        self.events: list[dict] = []
        self.t0 = time.monotonic()
        self.exit_code = 0
        self._wait: dict | None = None
        self._step_t0 = time.monotonic()

    def log(self, kind: str, **kw) -> None:
        self.events.append({"t": round(time.monotonic() - self.t0, 4), "kind": kind, **_jsonable(kw)})

    def _idle(self) -> bool:
        v = self.v
        return (not v.bake_worker.busy and not v.relight_worker.busy and not v.baking and v.shown is not None
                and v._shown_seq == v._seq and not v._redraw_pending and v.stats["frames"] > 0)

    def step(self) -> None:
        v = self.v
        if self._wait is not None:
            if time.monotonic() - self._step_t0 > self.TIMEOUT:
                self.log("timeout", step=self.steps[self.i - 1])
                self.exit_code = 4
                self._finish()
                return
            if not self._waiting_done():
                return
            self._wait = None
        if self.i >= len(self.steps):
            self._finish()
            return
        st = self.steps[self.i]
        self.i += 1
        self._step_t0 = time.monotonic()
        self.log("step", step=st)
        if "wait" in st:
            self._wait = dict(st, frames0=v.stats["frames"], idle_ticks=0)
        elif "ui" in st:
            h = v.handlers[st["ui"]]
            val = st.get("value")
            if st["ui"] in ("env", "preset"):
                h(val, 0)
            elif val is None:
                h()
            else:
                h(val)
            if st["ui"] == "screenshot":
                self._wait = {"wait": "screenshot", "n": self._count("screenshot") + 1}
        elif "key" in st:
            v.key(int(getattr(v.gui.KeyName, st["key"])))
        elif "edit" in st:
            v.edit(**st["edit"])
        elif "mouse" in st:
            for ev in st["mouse"]:
                v.mouse(ev[0], ev[1], bool(ev[2]), bool(ev[3]), bool(ev[4]))
        elif "xmouse" in st:
            self._xmouse(*st["xmouse"])
        elif "orbit" in st:
            self._orbit(float(st["orbit"]))
        elif "screenshot" in st:
            n = self._count("screenshot") + 1
            v.screenshot(st["screenshot"])
            self._wait = {"wait": "screenshot", "n": n}
        elif "animate_frames" in st:
            deg, n = st["animate_frames"]
            self._wait = {"wait": "animate_frames", "deg": float(deg), "until": v.stats["frames"] + int(n)}
        elif "animate_until_loaded" in st:
            self._wait = {"wait": "animate", "deg": float(st["animate_until_loaded"]),
                          "loaded": self._count("loaded") + 1}
        elif "log_settings" in st:
            from dataclasses import asdict

            eye = [float(c) for c in v._camera_eye()] if v.shown is not None else None
            label = st["log_settings"] if isinstance(st["log_settings"], str) else None
            self.log("settings", label=label, eye=eye, baking=v.baking, status=v.status.text, **asdict(v.settings))
        elif "quit" in st:
            self._finish()

    def _xmouse(self, action: str, x: float, y: float) -> None:
        import ctypes
        import ctypes.util

        if not hasattr(self, "_xtest"):
            x11 = ctypes.CDLL(ctypes.util.find_library("X11") or "libX11.so.6")
            xt = ctypes.CDLL(ctypes.util.find_library("Xtst") or "libXtst.so.6")
            x11.XOpenDisplay.restype = ctypes.c_void_p
            x11.XOpenDisplay.argtypes = [ctypes.c_char_p]
            x11.XFlush.argtypes = [ctypes.c_void_p]
            xt.XTestFakeMotionEvent.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_int, ctypes.c_int,
                                                ctypes.c_ulong]
            xt.XTestFakeButtonEvent.argtypes = [ctypes.c_void_p, ctypes.c_uint, ctypes.c_int, ctypes.c_ulong]
            dpy = x11.XOpenDisplay(os.environ.get("DISPLAY", "").encode())
            if not dpy:
                raise TranslumeError("xmouse: cannot open the X display")
            self._xtest = (x11, xt, dpy)
        x11, xt, dpy = self._xtest
        osf, fr = self.v.window.os_frame, self.v.scene.frame
        sx, sy = int(osf.x + fr.x + x), int(osf.y + fr.y + y)
        if action == "move":
            xt.XTestFakeMotionEvent(dpy, -1, sx, sy, 0)
        else:
            xt.XTestFakeMotionEvent(dpy, -1, sx, sy, 0)
            xt.XTestFakeButtonEvent(dpy, int(action[-1]), int(action.startswith("press")), 0)
        x11.XFlush(dpy)

    def _orbit(self, deg: float) -> None:
        from translume.app.camera import bounding_sphere
        from translume.app.lighting import rotation_y

        v = self.v
        if v.shown is None:
            return
        centre, _ = bounding_sphere(v.shown.data.vertices)
        centre = np.asarray(centre, np.float64)
        eye = centre + rotation_y(deg) @ (v._camera_eye() - centre)
        up = np.asarray(v.scene.scene.camera.get_model_matrix(), np.float64)[:3, 1]
        v.scene.look_at(np.float32(centre), np.float32(eye), np.float32(up))
        self.log("orbit", eye=[float(x) for x in eye])

    def _count(self, kind: str) -> int:
        return sum(1 for e in self.events if e["kind"] == kind)

    def _waiting_done(self) -> bool:
        w, v = self._wait, self.v
        kind = w["wait"]
        if kind == "idle":
            # idle for a few consecutive ticks, so the drawn frame shows the last result
            w["idle_ticks"] = w["idle_ticks"] + 1 if self._idle() else 0
            return w["idle_ticks"] >= 3
        if kind == "loaded":
            return v.loaded is not None and not v.baking
        if kind == "frames":
            return v.stats["frames"] - w["frames0"] >= int(w.get("n", 1))
        if kind == "screenshot":
            return self._count("screenshot") >= w["n"]
        if kind == "animate_frames":
            if v.stats["frames"] >= w["until"]:
                return True
            v.edit(env_rotation_deg=v.settings.env_rotation_deg + w["deg"])
            return False
        if kind == "animate":
            if self._count("loaded") >= w["loaded"] and not v.baking:
                return True
            v.edit(env_rotation_deg=v.settings.env_rotation_deg + w["deg"])
            return False
        return True

    def _finish(self) -> None:
        self.close()
        self.v.request_close()

    def close(self) -> None:
        if self.log_path is None:
            return
        out = {"events": self.events, "stats": _jsonable(self.v.stats), "exit_code": self.exit_code,
               "error": self.v.error_text,
               "relight_worker": {"submitted": self.v.relight_worker.submitted,
                                  "dropped": self.v.relight_worker.dropped, "done": self.v.relight_worker.done}}
        Path(self.log_path).write_text(json.dumps(out, indent=1))


def _jsonable(d: dict) -> dict:
    out = {}
    for k, val in d.items():
        if isinstance(val, (np.floating, np.integer)):
            val = val.item()
        elif isinstance(val, tuple):
            val = list(val)
        out[k] = val
    return out


__all__ = ["EnvDrag", "NoDisplayError", "SHORTCUTS", "ScriptRunner", "Viewer", "add_parser", "check_display",
           "load_for_view", "run"]
