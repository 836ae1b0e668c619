"""``translume bench relight`` modes beyond the default figures: ``--compare-layout`` and ``--viewer-loop``.

* :func:`layout_figures`: per run-time layout (``translume.app.relight.layout.LAYOUTS``)
  the bytes of one lighting change: stored entries read, transport bytes (codes,
  indices, per-block headers) per entry, all bytes per change (transport, per-vertex
  scales, products written).
* :func:`compare_layouts`: two engines on the same data, one per layout, timed
  alternately in one process (lighting change through ``set_environment``, products
  through ``set_lighting``, transport kernels alone), so the speed-up is a ratio of
  medians measured on the same machine state; and the largest relative difference of
  their products (float32 rounding).
* :func:`viewer_loop`: the viewer's relight worker (``app.viewer.workers.LatestWorker``
  running a ``RelightJob``) driven without a window: a settle frame, ``steps``
  environment rotations of ``step_deg`` submitted one per finished frame (a drag at
  the worker's own pace), then a release (``LatestWorker.refine_now``, the window's
  mouse-up); then a second drag that ends with the mouse held still (the refinement
  waits ``RelightJob.REFINE_AFTER_S``); reports the first drag's frame rate, its coarse
  frames, and for each drag the time from its last frame to the refined (full) frame.
"""

from __future__ import annotations

import threading
import time

import numpy as np


def _median_ms(fn, repeats: int) -> list[float]:
    ts = []
    for k in range(repeats):
        t = time.perf_counter()
        fn(k)
        ts.append((time.perf_counter() - t) * 1e3)
    return ts


def layout_figures(data, engine, cube) -> dict:
    """Bytes of one lighting change of ``cube`` for ``engine``'s active groups in each layout."""
    from translume.app.relight.layout import LAYOUTS

    sel = engine.select_lighting(cube)
    out = {}
    for lay in LAYOUTS:
        entries = nbytes = transport = 0
        for name in sorted(engine.active):
            g = data.groups[name]
            keep = sel[g.basis][0]
            n, b = g.touched(keep, lay)
            entries += n
            transport += b - g.scale.nbytes
            nbytes += b + engine.products[name].nbytes
        out[lay] = {"entries": entries, "transport_bytes": transport, "bytes_per_entry": round(transport / max(entries, 1), 3),
                    "bytes": nbytes, "stored_bytes": int(sum(data.groups[n].stored_bytes(lay) for n in engine.active))}
    return out


def compare_layouts(data, src, cube, light_terms: int, weighted: bool, repeats: int, bandwidth: float) -> dict:
    """Both layouts in one process, alternating (module docstring); ``bandwidth`` the run's
    2-thread probe (GB/s) for the ratios."""
    from translume.app.relight import RelightEngine
    from translume.app.relight.compact import relight_compact
    from translume.app.relight.kernels import _relight_kernel
    from translume.app.relight.layout import BLOCK, LAYOUTS

    eng = {lay: RelightEngine(data, light_terms, weighted, groups=("multiple", "single"), layout=lay)
           for lay in LAYOUTS}
    for e in eng.values():
        e.set_environment(src, 0.5)
        e.set_lighting(cube)
    diff = {}
    for name in eng[LAYOUTS[0]].products:
        a, b = eng["blocks"].products[name], eng["compact"].products[name]
        diff[name] = float(np.abs(a - b).max() / max(float(np.abs(a).max()), 1e-30))
    sel = eng["blocks"].select_lighting(cube)
    outs = {n: np.empty_like(p) for n, p in eng["blocks"].products.items()}

    def kernels(lay):
        for name in eng[lay].active:
            g = data.groups[name]
            keep, lvals = sel[g.basis]
            if eng[lay].layouts[name] == "compact":
                relight_compact(g.compact, g.scale, keep, lvals, outs[name])
            else:
                _relight_kernel(g.cell, g.col_ptr, g.local, g.bq, g.dq, g.scale, keep, lvals, g.chan, BLOCK, outs[name])

    t = {lay: {"relight": [], "products": [], "kernels": []} for lay in LAYOUTS}
    for k in range(repeats):  # alternate: layout A, layout B, A, B ...
        for lay in (LAYOUTS if k % 2 == 0 else LAYOUTS[::-1]):
            t[lay]["relight"] += _median_ms(lambda _: eng[lay].set_environment(src, 7.3 * k + 1.0), 1)
            t[lay]["products"] += _median_ms(lambda _: eng[lay].set_lighting(cube), 1)
            t[lay]["kernels"] += _median_ms(lambda _: kernels(lay), 1)
    figs = layout_figures(data, eng["blocks"], cube)
    out = {"max_rel_product_difference": diff}
    for lay in LAYOUTS:
        med = {k: float(np.median(v)) for k, v in t[lay].items()}
        rate = figs[lay]["bytes"] / (med["kernels"] * 1e-3) / 1e9
        out[lay] = {**figs[lay], "relight_ms": round(med["relight"], 3), "products_ms": round(med["products"], 3),
                    "kernel_ms": round(med["kernels"], 3), "achieved_gb_s": round(rate, 3),
                    "ratio": round(rate / bandwidth, 3)}
    for k in ("relight_ms", "products_ms", "kernel_ms"):
        out[f"speedup_{k[:-3]}"] = round(out["blocks"][k] / out["compact"][k], 3)
    return out


def viewer_loop(data, env: str, light_terms: int, layout: str, steps: int = 40, step_deg: float = 2.0,
                mesh: str = "") -> dict:
    """The viewer's relight worker driven without a window (module docstring)."""
    from translume.app.relight import RelightEngine
    from translume.app.render.camera import bounding_sphere
    from translume.app.render.ground import GroundPlane
    from translume.app.viewer.settings import Settings
    from translume.app.viewer.workers import LatestWorker, Loaded, RelightJob, RelightRequest, drag_subset

    settings = Settings(env=env, light_terms=light_terms)
    engine = RelightEngine(data, light_terms=light_terms, layout=layout)
    ground = GroundPlane.for_mesh(data.vertices, data.triangles, True)
    loaded = Loaded(settings, data, engine, np.ones((len(data.vertices), 3), np.float32), ground, ground.mesh(),
                    True, 0.0, subset=drag_subset(engine))  # as the viewer's load_for_view builds it
    centre, radius = bounding_sphere(data.vertices)
    eye = np.asarray(centre, np.float64) + np.array([0.0, 0.8, 3.0]) * radius
    got = []
    cv = threading.Condition()

    def on_result(req, res):
        with cv:
            got.append((time.perf_counter(), res))
            cv.notify_all()

    def on_error(req, exc):
        with cv:
            got.append((time.perf_counter(), exc))
            cv.notify_all()

    job = RelightJob()
    worker = LatestWorker(job, on_result, on_error, "bench-relight")

    def frame(seq: int, rot: float) -> tuple[float, object]:
        n = len(got)
        t0 = time.perf_counter()
        worker.submit(RelightRequest(seq, settings.edited(env_rotation_deg=rot), eye, loaded))
        with cv:
            while len(got) == n:
                cv.wait()
        t, res = got[n]
        if isinstance(res, BaseException):
            raise res
        return t - t0, res

    try:
        frame(0, 0.0)            # settle: environment load, first (full) relight
        worker.wait_idle(10.0)
        time.sleep(1.5 * RelightJob.DRAG_GAP_S)
        frame(1, 180.0)          # a full frame on its own (no drag yet), for the record
        full_ms = got[-1][1].total_ms
        worker.wait_idle(10.0)

        def run_drag(seq: int, rot: float, release: bool) -> tuple[list, int, float | None, object]:
            """``steps`` rotations, one per finished frame, then the end of the drag: the
            button released (``refine_now``, as the window does on a mouse-up) or the
            mouse held still (the refinement waits ``refine_after_s`` for a request)."""
            times, coarse = [], 0
            for k in range(steps):
                dt, res = frame(seq + k, rot + step_deg * (k + 1))
                times.append(dt)
                coarse += bool(res.coarse)
            t_end = got[-1][0]
            last_coarse = bool(got[-1][1].coarse)
            n = len(got)
            if release:
                worker.refine_now()
            worker.wait_idle(10.0)
            # the first full frame (a sharpening of the sun's shadows may follow it later)
            full = [(t, r) for t, r in got[n:] if not isinstance(r, BaseException) and not r.coarse]
            if not last_coarse:  # the drag's frames were full already (a small mesh): nothing to refine
                ms = 0.0
            else:
                ms = (full[0][0] - t_end) * 1e3 if full else None
            return times, coarse, ms, full[0][1] if full else got[n - 1][1]

        times, coarse, refine_ms, final = run_drag(2, 180.0, release=True)
        time.sleep(1.5 * RelightJob.DRAG_GAP_S)
        _, _, pause_ms, pause_final = run_drag(2 + steps, 180.0 + step_deg * steps, release=False)
    finally:
        worker.stop(2.0)
    drag = np.array(times[2:] if len(times) > 4 else times)  # the first drag frames are full ones
    return {"mesh": mesh, "vertices": len(data.vertices), "layout": layout, "light_terms": light_terms,
            "drag_vertices": job.subset.vertices if job.subset is not None else len(data.vertices),
            "progressive": len(data.vertices) >= RelightJob.PROGRESSIVE_VERTICES, "steps": steps,
            "coarse_frames": coarse, "drag_frame_ms": round(float(np.median(drag)) * 1e3, 2),
            "drag_fps": round(1.0 / float(np.median(drag)), 1), "drag_fps_mean": round(len(drag) / float(drag.sum()), 1),
            "full_frame_ms": round(float(full_ms), 2),
            "refine_ms_after_release": None if refine_ms is None else round(refine_ms, 1),
            "refine_ms_after_pause": None if pause_ms is None else round(pause_ms, 1),
            "refine_after_s": RelightJob.REFINE_AFTER_S,
            "refined_full": bool(final is not None and not final.coarse
                                 and pause_final is not None and not pause_final.coarse),
            "refinements": worker.refined}
