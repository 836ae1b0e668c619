"""The viewer window: the :class:`Viewer` (open3d.visualization.gui) and its test-driver hook.

The window owns one Open3D ``SceneWidget`` with three geometries (object, ground, sky
sphere) and the :class:`~translume.app.viewer.panel.Panel` around it.  Every control, key
and mouse drag ends in :meth:`Viewer.edit` / :meth:`Viewer.apply`, which asks
:func:`~translume.app.viewer.settings.plan` what to redo and posts a bake and/or a relight
to the two workers (:mod:`translume.app.viewer.workers`); their results come back through
``post_to_main_thread`` and are drawn by replacing vertex colours in place.

Mouse: right-drag or shift+left-drag rotates the environment about +Y (0.5 degree per
pixel, :class:`~translume.app.viewer.controls.EnvDrag`); the plain left button orbits the
camera (Open3D's own control).  Keys: :data:`~translume.app.viewer.controls.SHORTCUTS`
(also in the help panel).

Test hook: ``Viewer(..., driver=...)`` (see :class:`Driver`) gets a step call every tick
and a log call for each event (bake progress, loaded, result, error, mouse event,
screenshot); :meth:`Viewer.settled` tells it when nothing is pending.  tests/gui_driver.py
runs a JSON script of steps through it under Xvfb.
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path
from typing import Any, Callable, Protocol

import numpy as np

from translume.app.viewer.controls import FPS_WINDOW_S, EnvDrag, drawn_fps
from translume.app.viewer.panel import Panel
from translume.app.viewer.scene3d import o3d, tmesh, unlit, update_colours
from translume.app.viewer.screenshot import camera_spec, next_screenshot_path, write_screenshot
from translume.app.viewer.settings import BAKE_FIELDS, PARAM_FIELDS, SettingsError, check_env, plan
from translume.app.viewer.workers import (BakeRequest, LatestWorker, Loaded, PostingProgress, RelightJob,
                                          RelightRequest, RelightResult, error_line, load_for_view)
from translume.errors import TranslumeError, one_line


class Driver(Protocol):
    """What the window expects of a test driver (the ``driver`` argument of :class:`Viewer`).

    ``step()`` runs on the UI thread at every tick; ``log(kind, **fields)`` records an
    event of the window; ``close()`` (called once the window is done, maybe more than
    once) saves what the driver recorded; ``exit_code`` becomes the process's exit code.
    """

    exit_code: int

    def step(self) -> None: ...

    def log(self, kind: str, **fields: Any) -> None: ...

    def close(self) -> None: ...


class Viewer:
    """The window: the 3D view, the apply path, worker plumbing, camera, events and drawing.

    ``settings`` (Settings) is applied at once (a bake through ``store``, a CacheStore);
    ``visibility``, ``seed``, ``dither`` and ``force`` go to the bake (``force`` to the first
    only); ``auto_exposure`` picks the exposure from the first lit frame, as ``render`` does.
    ``driver``: None, or ``driver(viewer) -> Driver`` (tests/gui_driver.py), attached before
    the first settings are applied.  The widgets around the view are ``self.ui`` (a Panel).
    """

    OBJECT, SKY, GROUND = "object", "sky", "ground"

    def __init__(self, settings, store, width: int = 1280, height: int = 800, *, screenshot_dir: str = ".",
                 visibility: str = "auto", seed: int = 0, force: bool = False, dither: bool = False,
                 auto_exposure: bool = False, driver: Callable[[Viewer], Driver] | None = None):
        import open3d.visualization.gui as gui
        import open3d.visualization.rendering as rendering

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
        self.auto_exposure_pending = bool(auto_exposure)  # until the first lit frame sets the exposure
        self._build_ui()
        self.relight_worker = LatestWorker(RelightJob(), self._post_relight, self._post_error, "relight")
        self.bake_worker = LatestWorker(self._bake_job, self._post_bake, self._post_bake_error, "bake")
        self.driver: Driver | None = driver(self) if driver is not None else None
        self.apply(settings)

    # ------------------------------------------------------------------ UI construction

    def _build_ui(self) -> None:
        """The 3D view (mouse and keys routed here), the panel, and the window callbacks."""
        gui, rendering = self.gui, self.rendering
        w = self.window
        self.scene = gui.SceneWidget()
        self.scene.scene = rendering.Open3DScene(w.renderer)
        self.scene.scene.set_background([0.0, 0.0, 0.0, 1.0])
        self.scene.scene.show_skybox(False)
        self.scene.scene.show_axes(False)
        self.scene.scene.view.set_post_processing(False)  # colours reach the screen unchanged
        self.scene.set_on_mouse(self._on_mouse)
        self.scene.set_on_key(self._on_key)
        w.add_child(self.scene)
        self.ui = Panel(self)
        w.set_on_layout(lambda ctx: self.ui.layout(ctx, self.window.content_rect, self.scene))
        w.set_on_tick_event(self._on_tick)
        w.set_on_close(self._on_close)

    # ------------------------------------------------------------------ the apply path

    def edit(self, **changes) -> None:
        """Apply the current settings with ``changes`` (invalid values: one status line)."""
        try:
            new = self.settings.edited(**changes)
        except (SettingsError, TranslumeError, ValueError) as exc:
            self._set_error(str(exc))
            self._sync_widgets(self.settings)
            return
        self.apply(new)

    def apply(self, new) -> None:
        """The one place where settings take effect."""
        try:
            if new.key(PARAM_FIELDS) != (self.applied.key(PARAM_FIELDS) if self.applied else None):
                new.bake_params()
            if new.env != (self.applied.env if self.applied else None):
                check_env(new.env)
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
        avail = set(self.loaded.data.available()) if self.loaded is not None else None
        self.ui.sync(s, self._mesh_extent(), avail)

    def _mesh_extent(self) -> float | None:
        """Largest bounding-box side of the shown mesh, in mesh units."""
        if self.loaded is None:
            return None
        v = self.loaded.data.vertices
        return float(np.max(v.max(axis=0) - v.min(axis=0)))

    def edit_preset(self, name: str) -> None:
        """Apply material preset ``name`` (the preset list; "custom" changes nothing)."""
        if name == "custom":
            return
        from dataclasses import replace

        try:
            new = self.settings.with_preset(name)
        except TranslumeError as exc:
            self._set_error(str(exc))
            return
        self.apply(replace(new, preset=name))

    def edit_size_mm(self, size_mm: float) -> None:
        """Scale the object so that its largest bounding-box side is ``size_mm`` mm (sets unit_mm)."""
        extent = self._mesh_extent()
        if not extent or not size_mm > 0:
            self._set_error("object size must be > 0 mm")
            self._sync_widgets(self.settings)
            return
        self.edit(unit_mm=size_mm / extent)

    def open_env_dialog(self) -> None:
        """The file dialog of the "Open EXR / HDR / KTX..." button; the chosen file becomes the environment."""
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
        self.ui.help.visible = bool(s.show_help)
        self.ui.overlay.visible = bool(s.show_overlay)
        self.window.set_needs_layout()

    def _set_error(self, text: str) -> None:
        self.error_text = one_line(text)
        self._update_status()

    def _update_status(self) -> None:
        self.ui.status.text = ("error: " + self.error_text) if self.error_text else self.status_text

    # ------------------------------------------------------------------ bake worker

    def _start_bake(self, s) -> None:
        self.baking = True
        self.ui.progress.visible = True
        self.ui.progress.value = 0.0
        self.ui.bake_label.text = f"baking {s.mesh} in {s.preset}..."
        self._bake_seq += 1
        self.bake_worker.submit(BakeRequest(self._bake_seq, s))

    def _bake_job(self, req: BakeRequest) -> Loaded:
        """Runs on the bake worker; ``--force`` applies to the first bake only (later ones use the cache)."""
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
        text = error_line(exc)
        self._post(lambda: self._on_error(req, text))

    def _post_bake_error(self, req: BakeRequest, exc: BaseException) -> None:
        text = error_line(exc)
        self._post(lambda: self._on_bake_error(req, text))

    def _on_error(self, req, text: str) -> None:
        self._set_error(text)
        self._log("error", text=text)

    def _on_bake_error(self, req: BakeRequest, text: str) -> None:
        """A bake failed: if it was the newest, the bake is over and the settings go back to the
        material on screen (so the widgets show it and entering the failed values again retries)."""
        if req.seq == self._bake_seq:
            self.baking = False
            self.ui.progress.visible = False
            self.ui.bake_label.text = ""
            if self.loaded is not None:
                from dataclasses import replace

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
            self.ui.progress.value = float(frac)
        self.ui.bake_label.text = f"{msg['stage']}: {msg.get('text') or ''}".strip()
        self._log("progress", stage=msg["stage"], fraction=frac, visible=bool(self.ui.progress.visible))

    def _on_loaded(self, seq: int, loaded: Loaded) -> None:
        if seq == self._bake_seq:  # else a newer bake is on its way; still show this one meanwhile
            self.baking = False
            self.ui.progress.visible = False
        state = "cache hit" if loaded.cache_hit else "baked"
        self.ui.bake_label.text = (f"{state}: {len(loaded.data.vertices)} vertices, {loaded.seconds:.1f} s"
                                   if not self.baking else self.ui.bake_label.text)
        self.loaded = loaded
        self._sync_widgets(self.settings)
        self._log("loaded", cache_hit=loaded.cache_hit, vertices=len(loaded.data.vertices),
                  preset=loaded.settings.preset, unit_mm=loaded.settings.unit_mm, baking=self.baking)
        self._request_relight()

    # ------------------------------------------------------------------ relight worker

    def _request_relight(self) -> None:
        if self.loaded is None:
            return
        self._seq += 1
        eye = self._eye if self._eye is not None else self._default_eye(self.loaded)
        self.relight_worker.submit(RelightRequest(self._seq, self.settings, np.array(eye, np.float64), self.loaded,
                                                  self._env_choice, self.auto_exposure_pending))

    def _default_eye(self, loaded: Loaded) -> np.ndarray:
        from translume.app.render.camera import frame_object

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
            mesh = tmesh(res.sky.directions, -res.sky.directions, res.sky.triangles, res.sky_colours)
            sc.add_geometry(self.SKY, mesh, unlit(rendering))
            keep.append(mesh)
        elif res.sky_colours is not None and sc.has_geometry(self.SKY):
            keep.append(update_colours(sc, self.SKY, self._sky_dirs, res.sky_colours, rendering))
        if res.sky is not None:
            self._sky_dirs = res.sky.directions
        if self.shown is not res.loaded:
            self._install_object(res, keep)
        else:
            keep.append(update_colours(sc, self.OBJECT, res.loaded.data.vertices, res.colours, rendering))
            if res.ground_colours is not None and sc.has_geometry(self.GROUND):
                keep.append(update_colours(sc, self.GROUND, res.loaded.ground_mesh[0], res.ground_colours,
                                           rendering))
        self._place_sky()
        self._keep = keep + [res]  # alive until the next result replaces them
        if res.ground_radiance is None and self._last_result is not None and self._last_result.loaded is res.loaded:
            res.ground_radiance = self._last_result.ground_radiance
        self._last_result = res
        if self.auto_exposure_pending and res.auto_ev is not None:
            self.auto_exposure_pending = False  # once, on the first lit frame (shown with it); then the user's
            self.edit(exposure_ev=res.auto_ev)
        self.stats["results"] += 1
        self.stats["relight_ms"] = res.relight_ms if res.relight_ms else self.stats["relight_ms"]
        self.stats["shade_ms"] = res.shade_ms
        self.stats["worker_ms"] = res.total_ms
        self._redraw_pending = True
        self.window.post_redraw()
        self._log("result", seq=res.seq, baking=self.baking, relight_ms=round(res.relight_ms, 3),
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
        mesh = tmesh(ld.data.vertices, ld.data.normals, ld.data.triangles, res.colours)
        sc.add_geometry(self.OBJECT, mesh, unlit(rendering))
        keep.append(mesh)
        gpos, gtri = ld.ground_mesh
        gcol = res.ground_colours if res.ground_colours is not None else np.zeros_like(gpos)
        gmesh = tmesh(gpos, np.tile(np.float32([[0, 1, 0]]), (len(gpos), 1)), gtri, gcol)
        sc.add_geometry(self.GROUND, gmesh, unlit(rendering))
        sc.show_geometry(self.GROUND, bool(self.settings.ground))
        keep.append(gmesh)
        self.shown = ld
        if not same_mesh:
            self.reset_camera()

    def reset_camera(self) -> None:
        """Frame the object from render.camera's default direction (frame_object)."""
        if self.shown is None:
            return
        from translume.app.render.camera import bounding_sphere, frame_object

        v = self.shown.data.vertices
        fr = self.scene.frame
        cam = frame_object(v, max(fr.width, 1), max(fr.height, 1))
        centre, radius = bounding_sphere(v)
        gpos = self.shown.ground_mesh[0]
        pts = np.concatenate([v, gpos])
        bb = o3d().geometry.AxisAlignedBoundingBox(pts.min(0).astype(np.float64), pts.max(0).astype(np.float64))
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
        from translume.app.lighting import rotation_y
        from translume.app.viewer.sky import transform

        eye = self.camera_eye()
        sc.set_geometry_transform(self.SKY, transform(rotation_y(self.settings.env_rotation_deg), eye,
                                                      100.0 * self._radius))

    def camera_eye(self) -> np.ndarray:
        """Position (3,) float64 of the camera of the 3D view (mesh units)."""
        m = np.asarray(self.scene.scene.camera.get_model_matrix(), dtype=np.float64)
        return m[:3, 3].copy()

    def _check_eye(self) -> None:
        """A camera move changes view-dependent shading: request a relight when the eye moved."""
        if self.shown is None:
            return
        eye = self.camera_eye()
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
        if self.driver is not None:
            self.driver.step()
        self._update_overlay()
        redraw = self._redraw_pending
        self._redraw_was_pending = redraw
        self._redraw_pending = False
        self._handler_ms = (time.perf_counter() - t0) * 1e3
        return redraw

    _redraw_was_pending = False

    def _update_overlay(self) -> None:
        nv = len(self.loaded.data.vertices) if self.loaded is not None else 0
        self.ui.show_timing(self.stats, self.settings.light_terms, nv, self.baking)

    def _on_mouse(self, event):
        gui = self.gui
        t = event.type
        ME = gui.MouseEvent.Type
        kind = {ME.BUTTON_DOWN: "down", ME.DRAG: "drag", ME.BUTTON_UP: "up"}.get(t, "other")
        right = event.is_button_down(gui.MouseButton.RIGHT)
        left = event.is_button_down(gui.MouseButton.LEFT)
        shift = event.is_modifier_down(gui.KeyModifier.SHIFT)
        consumed, deg = self.mouse(kind, event.x, right, left, shift)
        if kind != "other":
            self._log("mouse_event", type=kind, right=right, left=left, consumed=consumed)
        R = gui.Widget.EventCallbackResult
        return R.CONSUMED if consumed else R.IGNORED

    def mouse(self, kind: str, x: float, right: bool, left: bool, shift: bool) -> tuple[bool, float]:
        """Route a mouse event (also used by the test driver); returns EnvDrag's answer."""
        consumed, deg = self._drag.event(kind, x, right, left, shift)
        if deg:
            self.edit(env_rotation_deg=self.settings.env_rotation_deg + deg)
        elif consumed and kind == "up":  # the drag is over: its coarse frame is refined at once
            self.relight_worker.refine_now()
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
        if self.driver is not None:
            self.driver.close()
            code = self.driver.exit_code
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
        of the same view as EXR (headless renderer, when EGL is available).  Returns the PNG path
        (default: a new ``translume-<date>-<time>.png`` in the screenshot folder); the files are
        written on a thread, then ``on_done(png or None)`` runs on the UI thread."""
        png = next_screenshot_path(self.screenshot_dir) if path is None else Path(path)
        res = self._last_result
        cam = camera_spec(self.scene, self.rendering) if self.shown is not None else None
        settings = self.settings

        def got(image):
            rgb = np.asarray(image)[..., :3].copy()

            def write():
                written, exr, errors = write_screenshot(png, rgb, res, cam, settings)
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
        self._log("screenshot", png=str(png) if png else None, exr=str(exr) if exr else None, errors=errors)
        if on_done is not None:
            on_done(png)

    # ------------------------------------------------------------------ test driver hook

    def _log(self, kind: str, **fields) -> None:
        """Tell the driver (if any) what happened: ``kind`` and JSON-able fields."""
        if self.driver is not None:
            self.driver.log(kind, **fields)

    def settled(self) -> bool:
        """Nothing to wait for: no bake or relight running or queued, the newest relight
        result shown and drawn (at least one frame drawn)."""
        return (not self.bake_worker.busy and not self.relight_worker.busy and not self.baking
                and self.shown is not None and self._shown_seq == self._seq and not self._redraw_pending
                and self.stats["frames"] > 0)

    # ------------------------------------------------------------------ run

    def run(self) -> int:
        self.app.run()
        self.relight_worker.stop(1.0)
        self.bake_worker.stop(0.1)
        if self.driver is not None:
            self.driver.close()
            return self.driver.exit_code
        return self.exit_code


__all__ = ["Driver", "Viewer"]
