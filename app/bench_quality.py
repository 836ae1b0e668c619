"""``translume bench quality``: the engine's per-vertex radiance against exact references.

For every scene of a matrix (mesh x material x lighting) and every component
(``multiple``, ``single``, ``baseline``) the engine at the given bake and run-time
settings is compared with the brute-force references of :mod:`app.exact` (all
samples, no octree, untruncated, unquantised, exact phase function, every lighting
texel).  Reported per scene and component:

* ``mean``, ``p99``, ``max``: relative error ``|e - x| / |x|`` (RGB vectors) over the
  *lit* vertices, those whose exact luminance is at least :data:`LIT_FRACTION` of the
  mean exact luminance (multiple: over every vertex, the products are view
  independent; single and baseline: over vertices facing the eye);
* ``negative``: the fraction of those vertices with a negative channel, and ``min``,
  the most negative channel value over the mean exact luminance;
* ``blotch`` (smooth meshes: sphere, torus, rounded box): the relative RMS of the
  high-pass of the luminance error ``d = lum(e - x)``: ``d - G(d)`` with ``G`` a
  Gaussian of sigma :data:`BLOTCH_SCALE` sample spacings over the surface (3D distance),
  RMS over the lit vertices divided by their mean exact luminance.  A smooth
  bias does not count; spatial structure at the scale of a few sample spacings does.

The engine's multiple scattering is compared as the products ``<T_d, L>`` (the
radiance is ``F_t / pi`` times them, the same factor on both sides).  The engine's key
lights take their shadows from a ray per vertex (``--key-visibility traced``, as
``translume render`` does; the key lights' multiple scattering is then integrated
exactly from a ray per sample, ``app.keylight.KeyMultiple``) or from the bake's 16x16
table (``table``, as the viewer's drags do; multiple scattering then reads the sun
through the wavelets); each row says which (``key_visibility``; None for multiple
scattering on the wavelet path).
"""

from __future__ import annotations

import json
import math
import time

import numpy as np

from translume.errors import TranslumeError

LIT_FRACTION = 0.1
BLOTCH_SCALE = 3.0
SMOOTH_MESHES = ("sphere", "torus", "rounded-box")
DEFAULT_MESHES = ("sphere", "torus", "rounded-box", "teapot-small")
DEFAULT_MATERIALS = ("paper-teapot", "skin1", "marble", "ketchup")
DEFAULT_LIGHTS = ("park@0", "park@90", "park@150", "park@270", "sun", "white")
COMPONENTS = ("multiple", "single", "baseline")
LUM = np.array([0.2126, 0.7152, 0.0722])


def _lights(spec: str) -> list[tuple[str, str, float]]:
    out = []
    for item in [s for s in spec.split(",") if s]:
        name, _, deg = item.partition("@")
        try:
            out.append((item, name, float(deg) if deg else 0.0))
        except ValueError:
            raise TranslumeError(f"--lights: bad rotation in {item!r} (expected ENV or ENV@DEGREES)") from None
    return out


def highpass_rms(points: np.ndarray, d: np.ndarray, sigma: float, mask: np.ndarray) -> float:
    """RMS over ``mask`` of ``d - G_sigma(d)`` (Gaussian over 3D distance within 3 sigma)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(points)
    pairs = tree.query_pairs(3.0 * sigma, output_type="ndarray")
    i, j = pairs[:, 0], pairs[:, 1]
    w = np.exp(-0.5 * (np.linalg.norm(points[i] - points[j], axis=1) / sigma) ** 2)
    num = d.copy()
    den = np.ones_like(d)
    np.add.at(num, i, w * d[j])
    np.add.at(num, j, w * d[i])
    np.add.at(den, i, w)
    np.add.at(den, j, w)
    h = d - num / den
    return float(np.sqrt(np.mean(h[mask] ** 2))) if mask.any() else 0.0


def compare(engine: np.ndarray, exact: np.ndarray, considered: np.ndarray, points=None, sigma=None) -> dict:
    """Error figures of (V, 3) engine vs exact values over the ``considered`` vertices (module docstring)."""
    lum_x = exact @ LUM
    mean_lum = float(lum_x[considered].mean()) if considered.any() else 0.0
    if mean_lum <= 0:
        return {"lit": 0}
    lit = considered & (lum_x >= LIT_FRACTION * mean_lum)
    rel = np.linalg.norm(engine - exact, axis=1) / np.maximum(np.linalg.norm(exact, axis=1), 1e-300)
    r = rel[lit]
    neg = (engine < 0).any(axis=1) & considered
    out = {"lit": int(lit.sum()), "mean": float(r.mean()), "p99": float(np.percentile(r, 99)),
           "max": float(r.max()), "negative": float(neg.sum() / max(1, considered.sum())),
           "min": float(min(0.0, engine[considered].min()) / mean_lum)}
    if points is not None:
        d = (engine - exact) @ LUM
        out["blotch"] = highpass_rms(points, d, sigma, lit) / float(lum_x[lit].mean())
    return out


def blotch_sigma(mesh, spacing_mm: float) -> float:
    """The blotch measure's scale (mm): :data:`BLOTCH_SCALE` times the sample spacing or the
    mesh's mean edge, whichever is longer."""
    t = mesh.triangles
    v = mesh.vertices_mm
    edge = float(np.linalg.norm(v[t[:, 0]] - v[t[:, 1]], axis=1).mean())
    return BLOTCH_SCALE * max(float(spacing_mm), edge)


def quality_scenes(mesh_name: str, material, params, lights, components, light_terms: int, store,
                   log=None, plain: bool = False, key_visibility: str = "traced") -> list[dict]:
    """All lightings of one (mesh, material): a list of row dicts (one per lighting and component)."""
    from translume.app.render.camera import frame_object
    from translume.app.exact import exact_baseline, exact_multiple, exact_single
    from translume.app.lighting import LightingSource, lighting_cube, rotation_y
    from translume.app.relight import RelightEngine, bake_inputs, load_transport
    from translume.app.relight.reference import bake_mesh
    from translume.assets.envmaps import load_environment
    from translume.bake.pipeline import bake
    from translume.bake.single import vertex_thickness

    t0 = time.perf_counter()
    res = bake(mesh_name, material, params, store=store)
    bake_s = time.perf_counter() - t0
    data = load_transport(res)
    m, irr, mat, bp = bake_inputs(res, store)
    mesh = bake_mesh(res)
    cubes, names = [], []
    sources = {}
    for label, env, deg in lights:
        if env not in sources:
            sources[env] = LightingSource.from_environment(load_environment(env), 32)
        cubes.append(lighting_cube(sources[env], 32, rotation_y(deg)).astype(np.float32))
        names.append(label)
    cubes = np.stack(cubes)
    v = mesh.vertices_mm
    nrm = mesh.vertex_normals
    diag = float(np.linalg.norm(v.max(0) - v.min(0)))
    offset = 2e-4 * diag
    shadows = bool(bp.get("shadows", True))
    eye = np.asarray(frame_object(data.vertices, 640, 480).eye, np.float64)
    spacing = float(irr.meta["spacing_mm"])
    sigma = blotch_sigma(mesh, spacing)
    smooth = mesh_name in SMOOTH_MESHES
    t1 = time.perf_counter()
    exact = {}
    a = irr.arrays
    if "multiple" in components and data.has_multiple:
        exact["multiple"] = exact_multiple(mesh, a["points"], a["normals"], a["areas"], mat,
                                           bp.get("profile", "dipole"), cubes, float(irr.meta["offset_mm"]), shadows,
                                           spacing_mm=spacing)
    if "single" in components and data.has_single:
        thick = vertex_thickness(v, mesh.triangles, v, nrm, offset, diag)
        exact["single"] = exact_single(mesh, nrm, thick, mat, cubes, eye, offset, shadows)
    if "baseline" in components and data.has_baseline:
        exact["baseline"] = exact_baseline(mesh, nrm, data.albedo, cubes, offset, shadows)
    exact_s = time.perf_counter() - t1
    if log:
        log(f"{mesh_name} / {material.name}: {len(v)} vertices, {int(irr.meta.get('samples', len(a['points'])))} "
            f"samples, bake {bake_s:.1f} s, exact references {exact_s:.1f} s")
    from translume.app.keylight import KeyMultiple

    km = KeyMultiple.for_engine(res, store, log) if key_visibility != "table" and not plain else None
    engine = RelightEngine(data, light_terms, key_lights=not plain, nonnegative=not plain,
                           key_visibility=key_visibility, key_multiple=km)
    w = eye[None, :] - v
    facing = np.sum(w * nrm, axis=1) > 0
    rows = []
    for s, label in enumerate(names):
        engine.set_lighting(cubes[s])
        for comp in components:
            if comp not in exact:
                continue
            if comp == "multiple":
                got = engine.products["multiple"].astype(np.float64)
                considered = np.ones(len(v), bool)
            else:
                got = engine.shade(eye, (comp,)).astype(np.float64)
                considered = facing
            row = {"mesh": mesh_name, "material": material.name, "light": label, "component": comp,
                   "vertices": int(len(v)), "spacing_mm": round(spacing, 4),
                   "key_visibility": (None if plain or (comp == "multiple" and not engine.stats["key_multiple"])
                                      else key_visibility)}
            row.update(compare(got, exact[comp][s], considered, v if smooth else None, sigma))
            rows.append(row)
    return rows


def format_row(r: dict) -> str:
    if not r.get("lit"):
        return f"| {r['mesh']} | {r['material']} | {r['light']} | {r['component']} | (unlit) | | | | | |"
    blotch = f"{100 * r['blotch']:.2f}" if "blotch" in r else "-"
    return (f"| {r['mesh']} | {r['material']} | {r['light']} | {r['component']} | {100 * r['mean']:.2f} | "
            f"{100 * r['p99']:.2f} | {100 * r['max']:.1f} | {100 * r['negative']:.2f} | {100 * r['min']:.2f} | "
            f"{blotch} |")


HEADER = ("| mesh | material | light | component | mean % | p99 % | max % | negative % | min % of mean "
          "| blotch % |\n|---|---|---|---|---|---|---|---|---|---|")


def cmd_bench_quality(ns) -> int:
    import sys

    from translume.app.bench import machine_info
    from translume.app.cli.common import params_from
    from translume.assets.materials import material_from_args
    from translume.cache.store import CacheStore

    meshes = [s for s in ns.meshes.split(",") if s]
    mats = [s for s in ns.materials.split(",") if s]
    lights = _lights(ns.lights)
    comps = tuple(c for c in ns.components.split(",") if c)
    bad = [c for c in comps if c not in COMPONENTS]
    if bad:
        raise TranslumeError(f"--components: unknown {', '.join(bad)} (choose from {', '.join(COMPONENTS)})")
    if not (meshes and mats and lights and comps):
        raise TranslumeError("bench quality needs at least one mesh, material, light and component")
    params = params_from(ns)
    store = CacheStore(ns.cache_dir)
    log = (lambda s: print(s, file=sys.stderr, flush=True))
    rows = []
    if not ns.json:
        print(HEADER, flush=True)
    for mesh in meshes:
        for name in mats:
            material = material_from_args(name, None, None, None, None)
            for r in quality_scenes(mesh, material, params, lights, comps, ns.light_terms, store, log, ns.plain,
                                    getattr(ns, "key_visibility", "traced")):
                rows.append(r)
                if not ns.json:
                    print(format_row(r), flush=True)
    summary = summarise(rows)
    if ns.json:
        print(json.dumps({"rows": rows, "summary": summary, "machine": machine_info()}))
    else:
        print()
        for comp, s in summary.items():
            print(f"{comp}: worst mean {100 * s['mean']:.2f}%, worst p99 {100 * s['p99']:.2f}%, "
                  f"worst max {100 * s['max']:.1f}%, negative vertices in {s['scenes_with_negative']} scenes, "
                  f"lowest {100 * s['min']:.2f}% of the mean"
                  + (f", worst blotch {100 * s['blotch']:.2f}%" if s.get("blotch") is not None else ""))
    return 0


def summarise(rows: list[dict]) -> dict:
    out = {}
    for comp in COMPONENTS:
        rs = [r for r in rows if r["component"] == comp and r.get("lit")]
        if not rs:
            continue
        bl = [r["blotch"] for r in rs if "blotch" in r]
        out[comp] = {"scenes": len(rs), "mean": max(r["mean"] for r in rs), "p99": max(r["p99"] for r in rs),
                     "max": max(r["max"] for r in rs), "min": min(r["min"] for r in rs),
                     "scenes_with_negative": sum(r["negative"] > 0 for r in rs),
                     "blotch": max(bl) if bl else None}
    return out
