"""``translume bench relight MESH``: relighting speed, bytes touched, memory bandwidth, baselines, error.

Reported (all wall clock on this machine, medians over ``--repeats``):

* ``relight_ms``: one lighting change through ``RelightEngine.set_environment``
  (rotate + bin the environment, wavelet transforms, pick the L terms per basis, all transport products);
  ``products_ms`` the transport products alone (``set_lighting`` of a ready cube);
  ``fps`` = 1000 / (relight_ms + view_ms).
* ``view_ms``: one camera change (``shade``: F_t, h_k(w_o'), specular per vertex), median
  over a camera orbit of at least 30 moves (after five warm-up moves); ``view_p90_ms`` its
  90th percentile.  On the 2-core VM the first 5-15 view changes after a burst of
  lighting changes ran up to 2x slower than the rest (old and new kernels alike), so the
  orbit is long enough for its median to be the steady state.
* ``coefficients`` / ``bytes``: stored entries and bytes read per lighting change;
  ``achieved_gb_s`` = bytes / products time.
* memory bandwidth measured in the same run: numpy ``sum`` over a 256 MB float32
  array (one thread) and a numba ``prange`` read of it (all threads); ``ratio`` =
  achieved / the threaded figure.
* ``kernel_ms``: the products without the lighting transforms and term selection
  (``products_ms`` minus the median selection time); ``achieved_gb_s`` uses it.
* ``scipy_ms``: the same products as one plain ``scipy.sparse`` CSR mat-vec per
  transport group on the same data (float32; the group's C columns are the rows
  ``v * C + j`` of one matrix whose columns are (coefficient, channel) pairs, so one
  mat-vec with the truncated RGB lighting vector gives every product of the group);
  ``speedup`` = scipy_ms / products_ms.
* ``error_vs_exact``: relative L2 over vertices of the engine's scattering radiance
  (multiple + single, no specular) against :func:`translume.app.relight.exact_radiance` on the
  stored transport with all 6144 lighting terms in float64: the run-time's own error
  (measured with the key lights off, since they replace the stored single scattering of
  a sun by exact terms; ``bench quality`` judges the whole against exact references).
* ``layout`` (``--layout``, default the engine's) and ``layouts``: per run-time layout the
  entries read, transport bytes per entry (codes, indices, per-block headers) and all
  bytes per change (``app.bench_relight_modes.layout_figures``);
  ``--compare-layout``: both layouts timed alternately in this process, their
  speed-ups and product difference (``compare_layouts``); ``--viewer-loop``: the
  viewer's relight worker driven through a drag and a release (``viewer_loop``).
* ``compression_error``: the multiple-scattering products against
  :func:`translume.app.relight.reference_untruncated` on ``--reference N`` random vertices
  (default 1000; the bake's own hierarchy with no per-vertex truncation or
  quantisation, all lighting terms): the whole compression at these settings.
"""

from __future__ import annotations

import json
import time

import numpy as np
from numba import njit, prange

from translume.errors import TranslumeError


@njit(parallel=True, cache=True, fastmath=True)
def _parallel_sum(a):
    n = a.shape[0]
    nb = 64
    parts = np.zeros(nb, np.float32)
    for b in prange(nb):
        s = np.float32(0.0)
        for i in range(b * n // nb, (b + 1) * n // nb):
            s += a[i]
        parts[b] = s
    return parts.sum()


def memory_bandwidth(mbytes: int = 256, repeats: int = 5) -> dict:
    """Read bandwidth (GB/s): numpy sum (one thread) and numba prange sum (all threads)."""
    a = np.ones(mbytes * (1 << 20) // 4, np.float32)
    _parallel_sum(a[:1024])
    out = {}
    for name, fn in (("numpy_sum_gb_s", np.sum), ("numba_threads_gb_s", _parallel_sum)):
        ts = []
        for _ in range(repeats):
            t = time.perf_counter()
            fn(a)
            ts.append(time.perf_counter() - t)
        out[name] = a.nbytes / min(ts) / 1e9
    return out


def _times_ms(fn, repeats: int) -> np.ndarray:
    """Wall ms of ``fn(k)`` for k = 0..repeats - 1."""
    ts = []
    for k in range(repeats):
        t = time.perf_counter()
        fn(k)
        ts.append(time.perf_counter() - t)
    return np.array(ts) * 1e3


def _median_ms(fn, repeats: int) -> float:
    return float(np.median(_times_ms(fn, repeats)))


def scipy_matrices(data, groups=None) -> dict:
    """Per transport group one float32 CSR matrix (V*C, 6144*3): row v*C + j, column h*3 + channel."""
    import scipy.sparse as sp

    nv = len(data.vertices)
    out = {}
    for name, g in data.groups.items():
        if groups is not None and name not in groups:
            continue
        vals = g.values().astype(np.float32)  # (nnz, C): decoded (colour-factored groups expanded)
        co = g.out_cols
        rows = g.rows()
        idx = g.index.astype(np.int64)
        r = (rows[:, None] * co + np.arange(co)[None, :]).ravel()
        c = (idx[:, None] * 3 + (np.arange(co) % 3)[None, :]).ravel()
        v = vals.ravel()
        out[name] = (sp.csr_matrix((v, (r, c)), shape=(nv * co, 6144 * 3), dtype=np.float32), co, g.basis)
    return out


def scipy_products(mats: dict, selection: dict) -> dict:
    """The products <T, L> of every group, (V, C) float32, with scipy.sparse mat-vecs;
    ``selection`` maps each lighting basis to (kept indices, (L, 3) values), as
    ``RelightEngine.select_lighting`` returns it."""
    flat = {}
    for basis, (keep, lvals) in selection.items():
        L = np.zeros((6144, 3), np.float32)
        L[keep] = lvals
        flat[basis] = L.reshape(-1)
    return {name: (m @ flat[basis]).reshape(-1, co) for name, (m, co, basis) in mats.items()}


def scipy_baseline(data, selection: dict, repeats: int, groups=None) -> float:
    """Median ms of the products as one scipy.sparse CSR mat-vec per transport group."""
    mats = scipy_matrices(data, groups)
    scipy_products(mats, selection)
    return _median_ms(lambda _: scipy_products(mats, selection), max(3, repeats // 4))


def cmd_bench_relight(ns) -> int:
    from translume.app.bench import machine_info
    from translume.app.cli.common import material_from, params_from
    from translume.app.lighting import LightingSource, lighting_cube
    from translume.app.console import TerminalProgress
    from translume.app.bench_relight_modes import compare_layouts, layout_figures, viewer_loop
    from translume.app.relight import RelightEngine, exact_radiance, load_transport, reference_untruncated
    from translume.app.relight.layout import DEFAULT_LAYOUT
    from translume.assets.envmaps import load_environment
    from translume.bake.pipeline import bake
    from translume.cache.store import CacheStore

    if ns.repeats < 1 or ns.light_terms < 1:
        raise TranslumeError("--repeats and --light-terms must be >= 1")
    if ns.reference < 0:
        raise TranslumeError(f"--reference must be >= 0, got {ns.reference}")
    env = load_environment(ns.env)
    if ns.resolution != 32:
        raise TranslumeError(f"the relight engine works in the 6x32x32 lighting basis: --resolution must be 32 "
                             f"here, got {ns.resolution} (other resolutions are for `translume bake` only)")
    material = material_from(ns)
    store = CacheStore(ns.cache_dir)
    res = bake(ns.mesh, material, params_from(ns), unit_mm=ns.unit_mm, store=store, force=ns.force,
               progress=TerminalProgress())
    t0 = time.perf_counter()
    data = load_transport(res)
    load_s = time.perf_counter() - t0
    src = LightingSource.from_environment(env, 32)
    # the paper's frame: multiple + single scattering (+ specular); the baseline is a separate mode
    layout = getattr(ns, "layout", None) or DEFAULT_LAYOUT
    engine = RelightEngine(data, ns.light_terms, ns.weighted, groups=("multiple", "single"), layout=layout)
    engine.set_environment(src, 0.5)  # compile / warm up
    comps = tuple(c for c in ("multiple", "single") if c in data.groups) + ("specular",)
    view_comps = tuple(c for c in comps if c != "baseline")
    centre = data.vertices.mean(0).astype(np.float64)
    radius = float(np.linalg.norm(data.vertices - centre, axis=1).max())
    engine.shade(centre + [0, 0, 3 * radius], view_comps)

    relight_ms = _median_ms(lambda k: engine.set_environment(src, 7.3 * k + 1.0), ns.repeats)
    cube = lighting_cube(src, 32, None).astype(np.float32)
    products_ms = _median_ms(lambda k: engine.set_lighting(cube), ns.repeats)
    stats = dict(engine.stats)

    def view(k):
        a = 0.3 * k
        engine.shade(centre + 3 * radius * np.array([np.sin(a), 0.4, np.cos(a)]), view_comps)

    for k in range(5):  # a camera orbit in steady state: the first calls after relights pay cache refills
        view(k)
    view_ms, view_p90 = (float(x) for x in np.percentile(_times_ms(view, max(ns.repeats, 30)), [50, 90]))
    bw = memory_bandwidth()
    selection = engine.select_lighting(cube)
    select_ms = _median_ms(lambda k: engine.select_lighting(cube), ns.repeats)
    kernel_ms = max(products_ms - select_ms, 1e-3)
    scipy_ms = scipy_baseline(data, selection, ns.repeats, engine.active)

    eye = centre + [0.0, radius, 3 * radius]
    scatter = tuple(c for c in view_comps if c != "specular")
    # the layout and the lighting truncation against the stored transport: key lights off
    # (they replace part of the stored single scattering by exact terms, app.keylight)
    plain = RelightEngine(data, ns.light_terms, ns.weighted, groups=("multiple", "single"), key_lights=False,
                           nonnegative=False, layout=layout)
    plain.set_lighting(cube)
    got = plain.shade(eye, scatter).astype(np.float64)
    ref = exact_radiance(data, cube, eye, scatter)
    err = float(np.linalg.norm(got - ref) / np.linalg.norm(ref))
    achieved = stats["bytes"] / (kernel_ms * 1e-3) / 1e9
    out = {"mesh": ns.mesh, "material": material.name, "env": ns.env, "vertices": len(data.vertices),
           "components": list(comps), "K": data.K, "light_terms": ns.light_terms, "weighted": ns.weighted,
           "load_s": round(load_s, 3), "relight_ms": round(relight_ms, 3), "products_ms": round(products_ms, 3),
           "kernel_ms": round(kernel_ms, 3),
           "view_ms": round(view_ms, 3), "view_p90_ms": round(view_p90, 3), "fps": round(1000.0 / (relight_ms + view_ms), 1),
           "coefficients": stats["coefficients"], "bytes": stats["bytes"],
           "stored_entries": int(sum(data.groups[n].nnz for n in engine.active)),
           "achieved_gb_s": round(achieved, 3), **{k: round(v, 3) for k, v in bw.items()},
           "ratio": round(achieved / bw["numba_threads_gb_s"], 3), "scipy_ms": round(scipy_ms, 3),
           "speedup_vs_scipy": round(scipy_ms / products_ms, 2), "error_vs_exact": err,
           "layout": layout, "layouts": layout_figures(data, engine, cube), "machine": machine_info()}
    out["bytes_per_entry"] = out["layouts"][engine.layouts.get("multiple", layout)]["bytes_per_entry"]
    if getattr(ns, "compare_layout", False):
        out["compare_layout"] = compare_layouts(data, src, cube, ns.light_terms, ns.weighted, ns.repeats,
                                                bw["numba_threads_gb_s"])
    if getattr(ns, "viewer_loop", False):
        out["viewer_loop"] = viewer_loop(data, ns.env, ns.light_terms, layout, ns.viewer_steps, mesh=ns.mesh)
    if ns.reference and "multiple" in data.groups:
        engine.set_lighting(cube)
        rng = np.random.default_rng(0)
        sub = np.sort(rng.choice(len(data.vertices), min(ns.reference, len(data.vertices)), replace=False))
        ref_ms = reference_untruncated(res, cube, store, subset=sub)
        p = engine.products["multiple"][sub].astype(np.float64)
        out["compression_error"] = float(np.linalg.norm(p - ref_ms) / np.linalg.norm(ref_ms))
        out["reference_vertices"] = int(len(sub))
    if ns.json:
        print(json.dumps(out))
        return 0
    print(f"bench relight {ns.mesh} ({material.name}, {ns.env}) on {out['machine']['cpu']}, "
          f"{out['machine']['cores']} cores")
    print(f"  vertices {out['vertices']}, components {','.join(comps)}, K {data.K}, L {ns.light_terms}")
    print(f"  lighting change {relight_ms:.2f} ms (products {products_ms:.2f} ms, kernels {kernel_ms:.2f} ms),"
          f" view change {view_ms:.2f} ms,"
          f" {out['fps']:.1f} fps")
    print(f"  touched {stats['coefficients']} of {out['stored_entries']} entries, {stats['bytes'] / 1e6:.1f} MB"
          f" -> {achieved:.2f} GB/s; bandwidth numpy {bw['numpy_sum_gb_s']:.2f}, threads "
          f"{bw['numba_threads_gb_s']:.2f} GB/s (ratio {out['ratio']:.2f})")
    print(f"  scipy.sparse CSR {scipy_ms:.2f} ms ({out['speedup_vs_scipy']:.1f}x slower)")
    for lay, f in out["layouts"].items():
        print(f"  layout {lay}{' (used)' if lay == layout else ''}: {f['entries']} entries, {f['bytes_per_entry']:.2f}"
              f" bytes/entry (codes, indices, headers), {f['bytes'] / 1e6:.1f} MB per change "
              f"(+ scales, products), stored {f['stored_bytes'] / 1e6:.1f} MB")
    if "compare_layout" in out:
        c = out["compare_layout"]
        for lay in ("blocks", "compact"):
            f = c[lay]
            print(f"  {lay:8s} alternating: lighting change {f['relight_ms']:.2f} ms, products {f['products_ms']:.2f} ms,"
                  f" kernels {f['kernel_ms']:.2f} ms, {f['achieved_gb_s']:.2f} GB/s (ratio {f['ratio']:.2f})")
        print(f"  compact over blocks: lighting change {c['speedup_relight']:.2f}x, products {c['speedup_products']:.2f}x,"
              f" kernels {c['speedup_kernel']:.2f}x; products differ by <= "
              f"{max(c['max_rel_product_difference'].values()):.1e} (relative to the largest)")
    if "viewer_loop" in out:
        v = out["viewer_loop"]
        print(f"  viewer loop: drag {v['drag_fps']:.1f} fps ({v['drag_frame_ms']:.1f} ms a frame, {v['coarse_frames']} of "
              f"{v['steps']} relit on a subset of {v['drag_vertices']} vertices), full frame {v['full_frame_ms']:.1f} ms, "
              f"refined {v['refine_ms_after_release']} ms after release, {v['refine_ms_after_pause']} ms after the "
              f"mouse stops ({1e3 * v['refine_after_s']:.0f} ms idle wait)")
    print(f"  run-time error vs exact path {100 * err:.3f}% (multiple + single, all lighting terms)")
    if "compression_error" in out:
        print(f"  compression error, multiple scattering vs untruncated transport "
              f"({out['reference_vertices']} vertices): {100 * out['compression_error']:.2f}%")
    return 0
