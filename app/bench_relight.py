"""``translume bench relight MESH``: relighting speed, bytes touched, memory bandwidth, baselines, error.

Reported (all wall clock on this machine, medians over ``--repeats``):

* ``relight_ms``: one lighting change through ``RelightEngine.set_environment``
  (rotate + bin the environment, Haar, pick the L terms, all transport products);
  ``products_ms`` the transport products alone (``set_lighting`` of a ready cube);
  ``fps`` = 1000 / (relight_ms + view_ms).
* ``view_ms``: one camera change (``shade``: F_t, h_k(w_o'), specular per vertex).
* ``coefficients`` / ``bytes``: stored entries and bytes read per lighting change;
  ``achieved_gb_s`` = bytes / products time.
* memory bandwidth measured in the same run: numpy ``sum`` over a 256 MB float32
  array (one thread) and a numba ``prange`` read of it (all threads); ``ratio`` =
  achieved / the threaded figure.
* ``scipy_ms``: the same products as plain ``scipy.sparse`` CSR mat-vecs (one per
  output column, float32 values, the truncated lighting vector dense) on the same
  data; ``speedup`` = scipy_ms / products_ms.
* ``error_vs_exact``: relative L2 over vertices of the engine radiance (defaults)
  against :func:`app.relight.exact_radiance` (stored transport, all 6144 lighting
  terms, float64): the run-time's own error.  ``--reference N`` adds the multiple-
  scattering error against :func:`app.relight.reference_untruncated` on N random
  vertices (bake's hierarchy, no per-vertex truncation or quantisation).
"""

from __future__ import annotations

import json
import time

import numpy as np
from numba import njit, prange

from bake.errors import TranslumeError


def add_parser(bsub) -> None:
    """Register ``bench relight`` on the ``bench`` subparsers."""
    from app.cli import _add_bake_args, _add_material_args

    p = bsub.add_parser("relight", help="time lighting and view changes of the relight engine")
    p.add_argument("mesh")
    _add_material_args(p)
    _add_bake_args(p)
    p.add_argument("--env", default="park", help="environment (default park)")
    p.add_argument("--light-terms", type=int, default=256)
    p.add_argument("--weighted", action="store_true")
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--reference", type=int, default=0, metavar="N",
                   help="also measure the error against the untruncated transport on N vertices")
    p.add_argument("--json", action="store_true")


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


def _median_ms(fn, repeats: int) -> float:
    ts = []
    for k in range(repeats):
        t = time.perf_counter()
        fn(k)
        ts.append(time.perf_counter() - t)
    return float(np.median(ts) * 1e3)


def scipy_baseline(data, keep: np.ndarray, lvals: np.ndarray, repeats: int, groups=None) -> float:
    """Median ms of the products as scipy.sparse CSR mat-vecs, one per output column."""
    import scipy.sparse as sp

    L = np.zeros((6144, 3), np.float32)
    L[keep] = lvals
    mats = []
    nv = len(data.vertices)
    for name, g in data.groups.items():
        if groups is not None and name not in groups:
            continue
        vals = g.values().astype(np.float32)
        for j in range(vals.shape[1]):
            m = sp.csr_matrix((vals[:, j], g.index.astype(np.int32), g.offsets), shape=(nv, 6144))
            chans = range(3) if vals.shape[1] == 1 else (j % 3,)
            mats += [(m, c) for c in chans]

    def run(_):
        for m, c in mats:
            m @ L[:, c]

    run(0)
    return _median_ms(run, max(3, repeats // 4))


def cmd_bench_relight(ns) -> int:
    from app.bench import machine_info
    from app.cli import material_from, params_from
    from app.lighting import LightingSource, lighting_cube
    from app.progress import TerminalProgress
    from app.relight import RelightEngine, exact_radiance, load_transport, reference_untruncated
    from assets.envmaps import load_environment
    from bake.pipeline import bake
    from cache.store import CacheStore

    if ns.repeats < 1 or ns.light_terms < 1:
        raise TranslumeError("--repeats and --light-terms must be >= 1")
    env = load_environment(ns.env)
    material = material_from(ns)
    store = CacheStore(ns.cache_dir)
    res = bake(ns.mesh, material, params_from(ns), unit_mm=ns.unit_mm, store=store, force=ns.force,
               progress=TerminalProgress())
    t0 = time.perf_counter()
    data = load_transport(res)
    load_s = time.perf_counter() - t0
    src = LightingSource.from_environment(env, 32)
    # the paper's frame: multiple + single scattering (+ specular); the baseline is a separate mode
    engine = RelightEngine(data, ns.light_terms, ns.weighted, groups=("multiple", "single"))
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

    view_ms = _median_ms(view, ns.repeats)
    bw = memory_bandwidth()
    keep, lvals = engine._select(cube)
    scipy_ms = scipy_baseline(data, keep, lvals, ns.repeats, engine.active)

    eye = centre + [0.0, radius, 3 * radius]
    got = engine.shade(eye, view_comps).astype(np.float64)
    ref = exact_radiance(data, cube, eye, view_comps)
    err = float(np.linalg.norm(got - ref) / np.linalg.norm(ref))
    achieved = stats["bytes"] / (products_ms * 1e-3) / 1e9
    out = {"mesh": ns.mesh, "material": material.name, "env": ns.env, "vertices": len(data.vertices),
           "components": list(comps), "K": data.K, "light_terms": ns.light_terms, "weighted": ns.weighted,
           "load_s": round(load_s, 3), "relight_ms": round(relight_ms, 3), "products_ms": round(products_ms, 3),
           "view_ms": round(view_ms, 3), "fps": round(1000.0 / (relight_ms + view_ms), 1),
           "coefficients": stats["coefficients"], "bytes": stats["bytes"],
           "stored_entries": int(sum(data.groups[n].nnz for n in engine.active)),
           "achieved_gb_s": round(achieved, 3), **{k: round(v, 3) for k, v in bw.items()},
           "ratio": round(achieved / bw["numba_threads_gb_s"], 3), "scipy_ms": round(scipy_ms, 3),
           "speedup_vs_scipy": round(scipy_ms / products_ms, 2), "error_vs_exact": err,
           "machine": machine_info()}
    if ns.reference:
        rng = np.random.default_rng(0)
        sub = np.sort(rng.choice(len(data.vertices), min(ns.reference, len(data.vertices)), replace=False))
        ref_ms = reference_untruncated(res, cube, store, subset=sub)
        p = engine.products["multiple"][sub].astype(np.float64)
        out["error_vs_untruncated_multiple"] = float(np.linalg.norm(p - ref_ms) / np.linalg.norm(ref_ms))
        out["reference_vertices"] = int(len(sub))
    if ns.json:
        print(json.dumps(out))
        return 0
    print(f"bench relight {ns.mesh} ({material.name}, {ns.env}) on {out['machine']['cpu']}, "
          f"{out['machine']['cores']} cores")
    print(f"  vertices {out['vertices']}, components {','.join(comps)}, K {data.K}, L {ns.light_terms}")
    print(f"  lighting change {relight_ms:.2f} ms (products {products_ms:.2f} ms), view change {view_ms:.2f} ms,"
          f" {out['fps']:.1f} fps")
    print(f"  touched {stats['coefficients']} of {out['stored_entries']} entries, {stats['bytes'] / 1e6:.1f} MB"
          f" -> {achieved:.2f} GB/s; bandwidth numpy {bw['numpy_sum_gb_s']:.2f}, threads "
          f"{bw['numba_threads_gb_s']:.2f} GB/s (ratio {out['ratio']:.2f})")
    print(f"  scipy.sparse CSR {scipy_ms:.2f} ms ({out['speedup_vs_scipy']:.1f}x slower)")
    print(f"  error vs exact path {100 * err:.3f}%")
    if ns.reference:
        print(f"  multiple scattering vs untruncated transport ({out['reference_vertices']} vertices): "
              f"{100 * out['error_vs_untruncated_multiple']:.2f}%")
    return 0
