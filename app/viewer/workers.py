"""Background work of the viewer: the UI thread only posts requests.

:class:`LatestWorker` runs one function on one thread, always on the *latest*
request: a request submitted while another waits replaces it (the older one is
dropped and counted, never queued); the request being worked on finishes.
Results and errors go to callbacks, which in the window post them back to the
UI thread (``gui.Application.instance.post_to_main_thread``).

:class:`PostingProgress` is a ``translume.progress.Progress`` that forwards stage
progress (throttled) to a callback, for the progress bar in the window.

What the window's two workers run, and the messages they exchange with it:

* the bake worker: :func:`load_for_view` (``bake.pipeline.bake`` through the cache,
  then the relight engine, marble factor and ground) -> :class:`Loaded`, for a
  :class:`BakeRequest`;
* the relight worker: :class:`RelightJob` (environment, ``RelightEngine.set_environment``
  / ``shade``, tone mapping) -> :class:`RelightResult`, for a :class:`RelightRequest`.

:func:`error_line` turns a worker's exception into the window's one status line.
"""

from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from translume.errors import TranslumeError, one_line


class Superseded(Exception):
    """Raised by a worker's ``fn`` that gave its request up because a newer one waits
    (``fn.superseded()``): not an error, nothing is reported, the newer request runs."""


class LatestWorker:
    """One daemon thread applying ``fn`` to the newest submitted request.

    fn(request) -> result; on_result(request, result) and on_error(request, exc)
    are called on the worker thread.  ``submitted``, ``done`` and ``dropped``
    count requests; ``busy`` is True while fn runs or a request waits.

    Progressive refinement: when ``fn`` has ``refinement()`` (a request or None) and
    ``refine_after_s``, and a result was coarse, the thread waits that long for a newer
    request and, when none comes, runs ``fn(fn.refinement())`` like a submitted request
    (counted in ``refined``); ``busy`` stays True while such a refinement is due.
    :meth:`refine_now` (the mouse button released: the drag is over) skips that wait.

    Giving up: when ``fn`` has a ``superseded`` attribute, the worker sets it to
    :meth:`has_pending`, so that long work can poll it and raise :class:`Superseded`.
    """

    def __init__(self, fn: Callable[[Any], Any], on_result: Callable[[Any, Any], None],
                 on_error: Callable[[Any, BaseException], None] | None = None, name: str = "worker"):
        self._fn = fn
        self._on_result = on_result
        self._on_error = on_error
        self._cv = threading.Condition()
        self._pending: Any = None
        self._has_pending = False
        self._running = False
        self._stop = False
        self._refine_now = False
        self.submitted = self.done = self.dropped = self.failed = self.refined = self.superseded = 0
        if hasattr(fn, "superseded"):
            fn.superseded = self.has_pending
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    def submit(self, request: Any) -> None:
        """Make ``request`` the next one to run (replacing a waiting one)."""
        with self._cv:
            if self._has_pending:
                self.dropped += 1
            self._pending, self._has_pending = request, True
            self._refine_now = False  # a new request: whatever was released is over
            self.submitted += 1
            self._cv.notify_all()  # wait_idle callers wait on the same condition

    def has_pending(self) -> bool:
        """Whether a request waits (the one running is then out of date)."""
        with self._cv:
            return self._has_pending or self._stop

    def refine_now(self) -> None:
        """The drag is over: run the refinement due for the frame showing (or the one
        being made) at once, without waiting ``refine_after_s`` for a request that will
        not come (a coarse frame's, else a sharpening's). A request submitted before it
        (the drag's last frame) still runs first and is then refined at once; a request
        submitted after it cancels it; with nothing to refine it is forgotten."""
        with self._cv:
            self._refine_now = True
            self._cv.notify_all()

    def _refine_due(self) -> bool:
        due = getattr(self._fn, "refinement_due", None)
        return bool(due()) if due is not None and not self._stop else False

    @property
    def busy(self) -> bool:
        with self._cv:
            return self._running or self._has_pending or self._refine_due()

    def wait_idle(self, timeout: float | None = None) -> bool:
        """Block until nothing runs or waits (for tests and shutdown); False on timeout."""
        end = None if timeout is None else time.monotonic() + timeout
        with self._cv:
            while self._running or self._has_pending or self._refine_due():
                left = None if end is None else end - time.monotonic()
                if left is not None and left <= 0:
                    return False
                self._cv.wait(left)
        return True

    def stop(self, timeout: float = 5.0) -> None:
        """Ask the thread to end after its current request (pending ones are dropped)."""
        with self._cv:
            self._stop = True
            self._has_pending = False
            self._pending = None
            self._cv.notify_all()
        self._thread.join(timeout)

    def _loop(self) -> None:
        while True:
            with self._cv:
                request = None
                while not self._has_pending and not self._stop:
                    if self._refine_due():  # a coarse frame is showing: refine unless a request comes
                        if not self._refine_now:
                            self._cv.wait(float(getattr(self._fn, "refine_after_s", 0.05)))
                        if not self._has_pending and not self._stop and self._refine_due():
                            self._refine_now = False
                            request = self._fn.refinement()
                            if request is not None:
                                self.refined += 1
                                break
                    else:
                        self._refine_now = False  # nothing coarse to refine
                        self._cv.wait()
                if self._stop:
                    return
                if request is None:
                    request, self._pending, self._has_pending = self._pending, None, False
                self._running = True
            try:
                result = self._fn(request)
            except Superseded:  # given up for the newer request: nothing to show or report
                with self._cv:
                    self.superseded += 1
            except BaseException as exc:  # reported to the window, never kills the thread
                with self._cv:
                    self.failed += 1
                if self._on_error is not None:
                    self._on_error(request, exc)
            else:
                if self._on_result is not None:
                    self._on_result(request, result)
            finally:
                with self._cv:
                    self._running = False
                    self.done += 1
                    self._cv.notify_all()


class PostingProgress:
    """translume.progress.Progress -> post(dict) with keys stage, done, total, fraction, text, final.

    ``advance`` posts at most every ``interval`` seconds; start / finish / message always post.
    ``fraction`` is done / total in [0, 1], or None for a stage of unknown length.
    """

    def __init__(self, post: Callable[[dict], None], interval: float = 0.05):
        self._post = post
        self.interval = float(interval)
        self.stage = ""
        self.total: int | None = None
        self.count = 0
        self._last = 0.0

    def _emit(self, text: str = "", final: bool = False) -> None:
        frac = None if not self.total else min(self.count / self.total, 1.0)
        self._last = time.monotonic()
        self._post({"stage": self.stage, "done": self.count, "total": self.total, "fraction": frac,
                    "text": text, "final": final})

    def start(self, stage: str, total: int | None) -> None:
        self.stage, self.total, self.count = stage, total, 0
        self._emit()

    def advance(self, n: int) -> None:
        self.count += int(n)
        if time.monotonic() - self._last >= self.interval:
            self._emit()

    def finish(self, stage: str, seconds: float, reused: bool) -> None:
        self.stage = stage
        if self.total:
            self.count = self.total
        self._emit("reused from cache" if reused else f"{seconds:.2f} s", final=True)

    def message(self, text: str) -> None:
        self._emit(text)


# ----------------------------------------------------------------------------- worker messages

@dataclass
class Loaded:
    """What the bake worker hands to the UI thread."""

    settings: Any
    data: Any            # translume.app.relight.TransportData
    engine: Any          # translume.app.relight.RelightEngine (used only on the relight worker)
    marble: np.ndarray   # (V, 3) float32 marble factor
    ground: Any          # app.render.ground.GroundPlane (the ground of ``render``)
    ground_mesh: tuple   # (positions (N, 3) float32, triangles (T, 3) int32) of GroundPlane.mesh()
    cache_hit: bool
    seconds: float
    bake_report: dict = field(default_factory=dict)
    subset: Any = None   # app.relight.subset.SubsetRelight of ``engine`` for drag frames (big meshes), or None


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
    sky: Any | None              # viewer.sky.SkySphere when the environment changed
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
    coarse: bool = False           # relit on a vertex subset while dragging (app.relight.subset)


# ----------------------------------------------------------------------------- the two jobs

class RelightJob:
    """The relight worker's function and its caches (touched only on the worker thread).

    An environment that fails to load does not replace the current one: the frame is
    relit with the previous environment and the result carries ``env_error`` (the
    window shows it and puts its settings back); a failed (spec, env_choice) is
    remembered, so requests already queued with it fail at once instead of re-reading
    the file, while choosing the file again (a new env_choice) retries it.
    Without any previous environment the error is raised.

    Progressive refinement (meshes of at least :attr:`PROGRESSIVE_VERTICES` vertices):
    a rotation of the environment that comes within :attr:`DRAG_GAP_S` of the end of the
    previous lighting change's frame is taken as a drag and relit on a vertex subset of
    about ``app.relight.subset.DRAG_VERTICES`` vertices, every other vertex taking its cell's value
    (``app.relight.subset``; the result says ``coarse``); when no request follows for
    :attr:`REFINE_AFTER_S`, the worker (``LatestWorker``) runs :meth:`refinement`, the
    same request on every vertex.  Any other request after a drag frame (a view change,
    an exposure) relights every vertex first, so the full engine's products are never
    older than the frame showing.

    Sharp sun shadows (every mesh): a lighting change reads the key lights' visibility
    from the bake's 16x16 table, which is free but makes a staircase of every sun shadow
    edge (``app.keylight``).  A full frame that shows single scattering or the baseline
    under a key light is sharpened when no request follows for :attr:`SHARPEN_AFTER_S`:
    :meth:`refinement` relights it with ``key_visibility`` :attr:`SHARP_KEYS` (a ray per
    shadow-edge vertex); a view change after it keeps the sharp products.
    """

    #: vertex count from which drags are relit on a vertex subset
    PROGRESSIVE_VERTICES = 200_000
    #: a rotation this soon (s) after the previous lighting change's frame is a drag
    DRAG_GAP_S = 0.25
    #: vertices a drag frame relights (None: app.relight.subset.DRAG_VERTICES)
    DRAG_VERTICES: int | None = None
    #: numba threads of a drag frame (None: all): its dozen parallel regions each do little
    #: work on the subset, and waking the second thread cost more than it gave (on the
    #: 2-core machine a 524k-vertex torus drag frame took 44 ms on two threads, 28 on one)
    DRAG_THREADS: int | None = 1
    #: idle time (s) after a coarse frame before it is refined
    REFINE_AFTER_S = 0.03
    #: idle time (s) after a full frame whose sun shadows came from the 16x16 table before
    #: they are sharpened (relit with ``key_visibility="edges"``: a ray per shadow-edge vertex)
    SHARPEN_AFTER_S = 0.25
    #: the key-light visibility of the sharpened frames (app.keylight); None: no sharpening
    SHARP_KEYS: str | None = "edges"
    #: set by LatestWorker: whether a newer request waits (a sharpening then gives up)
    superseded = None

    def __init__(self):
        self.env_spec = None
        self._last_change = -1e9       # perf_counter at the end of the previous lighting change's frame
        self._coarse_req: RelightRequest | None = None  # the request of the coarse frame showing, if any
        self._sharp_req: RelightRequest | None = None   # the request of a frame whose sun shadows are the table's
        self._sharpen = False                           # the frame being made is a sharpening
        self.source = None
        self.sky = None
        self.sky_ev = None
        self.engine = None
        self.light_key = None
        self.full_key = None             # the lighting key of the full engine's products
        self.subset = None               # app.relight.subset.SubsetRelight of self.engine (drag frames)
        self.cube_id = None
        self.ground_key = None
        self.failed_env: tuple[str, int, str] | None = None  # (spec, env_choice, error line) of the last failure

    def refinement_due(self) -> bool:
        """Whether the frame showing is to be refined: a coarse (drag) frame, or a full
        frame whose sun shadows are the table's staircase (to be sharpened)."""
        return self._coarse_req is not None or self._sharp_req is not None

    def sharpening_due(self) -> bool:
        """Whether the frame showing is full but its sun shadows are still the table's."""
        return self._coarse_req is None and self._sharp_req is not None

    @property
    def refine_after_s(self) -> float:
        """Idle time before the refinement due (LatestWorker waits this long for a request)."""
        return self.REFINE_AFTER_S if self._coarse_req is not None else self.SHARPEN_AFTER_S

    def refinement(self) -> RelightRequest | None:
        """The request of the frame showing, to be relit in full: a coarse frame with all
        its vertices and terms first, else a full frame with traced shadow edges (or None)."""
        req, self._coarse_req = self._coarse_req, None
        if req is None:
            req, self._sharp_req = self._sharp_req, None
            if req is None:
                return None
            self._sharpen = True
        self.light_key = None  # relight: the key is the same, the terms or the shadows are not
        self._last_change = -1e9
        return req

    def _relight_full(self, eng, s) -> None:
        if eng.light_terms != s.light_terms:
            eng.set_light_terms(s.light_terms, relight=False)  # set_environment below relights once
        key = (self.env_spec, s.env_rotation_deg, s.light_terms)
        if self._sharpen and self.SHARP_KEYS:
            from translume.errors import BackendError

            from translume.app.relight.engine import RelightInterrupted

            table, eng.key_visibility = eng.key_visibility, self.SHARP_KEYS
            eng.interrupt = self.superseded  # the sun's multiple scattering takes ~1 s on 150k vertices
            try:
                eng.set_environment(self.source, s.env_rotation_deg)
            except BackendError:  # no ray caster here (open3d): the table's shadows stay
                self.SHARP_KEYS = None
                eng.key_visibility = table
                eng.interrupt = None
                eng.set_environment(self.source, s.env_rotation_deg)
            except RelightInterrupted:  # the user moved on; the engine still holds this lighting's
                self.light_key = self.full_key = key  # table products, so a view change just shades
                raise Superseded() from None
            finally:
                eng.key_visibility = table
                eng.interrupt = None
        else:
            eng.set_environment(self.source, s.env_rotation_deg)
        self.full_key = key

    def __call__(self, req: RelightRequest) -> RelightResult:
        import numba

        threads = numba.get_num_threads()  # this thread's (numba's thread count is per calling thread)
        try:
            return self._frame(req)
        finally:
            self._sharpen = False
            if numba.get_num_threads() != threads:
                numba.set_num_threads(threads)

    def _frame(self, req: RelightRequest) -> RelightResult:
        from translume.app.lighting import LightingSource
        from translume.app.viewer.sky import display_colours, sky_sphere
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
                env_error = error_line(exc)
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
            self.engine, self.light_key, self.full_key = eng, None, None
            self.subset = ld.subset if ld.subset is not None and ld.subset.full is eng else None
        relight_ms = shade_ms = 0.0
        coarse = False
        key = (self.env_spec, s.env_rotation_deg, s.light_terms)
        comps = sorted(s.components() & set(ld.data.available()))
        eng.compute_only(comps)  # a group the frame does not show costs no lighting change
        self._coarse_req = None
        self._sharp_req = None
        sharpen = self._sharpen  # reset by __call__ when the frame is done
        sub_radiance = None
        cube_eng = eng
        if key != self.light_key:
            ta = time.perf_counter()
            drag = (self.light_key is not None and key[0] == self.light_key[0] and key[2] == self.light_key[2]
                    and self._last_change is not None and ta - self._last_change < self.DRAG_GAP_S
                    and len(ld.data.vertices) >= self.PROGRESSIVE_VERTICES)
            if drag:
                if self.DRAG_THREADS:
                    import numba

                    numba.set_num_threads(min(self.DRAG_THREADS, numba.get_num_threads()))
                if self.subset is None:
                    from translume.app.relight.subset import SubsetRelight

                    self.subset = SubsetRelight(eng, self.DRAG_VERTICES)
                sub_radiance = self.subset.relight(self.source, s.env_rotation_deg, s.light_terms, req.eye, comps)
                cube_eng = self.subset.engine
                relight_ms = cube_eng.stats["relight_ms"]
                shade_ms = cube_eng.stats["view_ms"] if comps else 0.0
                coarse = True
            else:
                self._relight_full(eng, s)
                relight_ms = (time.perf_counter() - ta) * 1e3
            self.light_key = key
            self._last_change = None  # set when this frame is done
        elif self.full_key != key:  # the frame showing is a drag frame: the full products are older
            ta = time.perf_counter()
            self._relight_full(eng, s)
            relight_ms = (time.perf_counter() - ta) * 1e3
        if sub_radiance is None:
            ta = time.perf_counter()
            if comps:
                radiance = eng.shade(req.eye, comps)
            else:
                radiance = np.zeros((len(ld.data.vertices), 3), np.float32)
            shade_ms = (time.perf_counter() - ta) * 1e3
        else:
            radiance = self.subset.fill(sub_radiance)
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
        elif sub_radiance is not None:  # tone-map the subset, then spread it (the same numbers, fewer of them)
            colours = self.subset.fill(display_colours(sub_radiance, s.exposure_ev))
        else:
            colours = display_colours(radiance, s.exposure_ev)
        ground_colours = ground_radiance = None
        gkey = (id(ld), self.light_key, s.exposure_ev)
        if gkey != self.ground_key and ld.ground is not None:
            ground_radiance = ld.ground.vertex_radiance(cube_eng.cube)
            ground_colours = display_colours(ground_radiance, s.exposure_ev)
            self.ground_key = gkey
        if coarse:
            self._coarse_req = req
        elif (self.SHARP_KEYS and not sharpen and eng.last_key_visibility == "table"
              and any(c in eng.sharp_groups() for c in comps)):
            self._sharp_req = req  # the sun's shadows are the table's: sharpen them when idle
        if self._last_change is None:
            self._last_change = time.perf_counter()
        return RelightResult(req.seq, ld, colours, radiance, sky, sky_colours, ground_colours, ground_radiance,
                             relight_ms, shade_ms, (time.perf_counter() - t0) * 1e3, s, req.eye,
                             self.env_spec, env_error, auto_ev, coarse)


def load_for_view(settings, store, progress=None, visibility: str = "auto", seed: int = 0,
                  force: bool = False, dither: bool = False) -> Loaded:
    """Bake (through the cache) and build everything the window needs for ``settings``.

    ``store``: the cache (translume.cache.store.CacheStore); ``progress``: a
    translume.progress.Progress (PostingProgress in the window) or None; ``visibility``,
    ``seed``, ``dither`` and ``force`` as the bake's options of the same names.
    """
    from dataclasses import replace

    from translume.app.relight import RelightEngine, load_transport
    from translume.app.render.camera import bounding_sphere
    from translume.app.render.gl import MARBLE_CELLS_PER_RADIUS
    from translume.app.render.ground import GroundPlane
    from translume.app.viewer.marble import marble_factor
    from translume.bake.pipeline import bake

    params = replace(settings.bake_params(), visibility=visibility, seed=seed, dither=dither)
    t0 = time.perf_counter()
    res = bake(settings.mesh, settings.material(), params, unit_mm=settings.unit_mm, store=store,
               force=force, progress=progress)
    data = load_transport(res)
    from translume.app.keylight import KeyMultiple

    # the sharpened frames integrate the sun's multiple scattering from the bake's samples
    engine = RelightEngine(data, light_terms=settings.light_terms, key_multiple=KeyMultiple.for_engine(res, store))
    centre, radius = bounding_sphere(data.vertices)
    marble = marble_factor(data.vertices, centre, MARBLE_CELLS_PER_RADIUS / max(radius, 1e-9))
    ground = GroundPlane.for_mesh(data.vertices, data.triangles, settings.shadows)
    return Loaded(settings, data, engine, marble, ground, ground.mesh(), bool(res.cache_hit),
                  time.perf_counter() - t0, res.report(), drag_subset(engine))


def drag_subset(engine):
    """The vertex subset of ``engine`` for :class:`RelightJob`'s drag frames when its mesh is
    big enough to need one (else None); built at load, not inside the first drag frame."""
    if len(engine.data.vertices) < RelightJob.PROGRESSIVE_VERTICES:
        return None
    from translume.app.relight.subset import SubsetRelight

    return SubsetRelight(engine, RelightJob.DRAG_VERTICES)


def error_line(exc: BaseException) -> str:
    """One status line for a worker exception (traceback on stderr with TRANSLUME_DEBUG set)."""
    if os.environ.get("TRANSLUME_DEBUG"):
        import traceback

        traceback.print_exception(exc)
    return one_line(exc, kind=True)


__all__ = ["BakeRequest", "LatestWorker", "Loaded", "PostingProgress", "RelightJob", "RelightRequest",
           "RelightResult", "error_line", "load_for_view"]
