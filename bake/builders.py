"""The bake's four array stages, built chunk by chunk into streamed cache entries.

Each ``build_*`` returns ``(writer, meta)`` for ``CacheStore.get_or_build``: the arrays are
already in the writer's spill files (``cache.stream``), written chunk by chunk in row
order, so neither the mesh-sized outputs nor the per-vertex candidates are ever whole in
memory.  The tasks are those of ``bake.chunks``; ``runner`` (``bake.distributed``) runs them
here or on a Dask cluster, and the entry is the same either way: the tasks' results depend
on their inputs alone and the client writes them in chunk order.  The arrays, their
order and the meta are those of the whole-mesh builders they replaced (bake version 10).
"""

from __future__ import annotations

import time

import numpy as np

from . import chunks as ck


def _wall_split(wall: float, *task_seconds: float) -> tuple[float, ...]:
    """The wall time of a loop of tasks shared out over its parts in proportion to their task
    seconds (a cluster runs tasks side by side, so the task seconds add up to more than the
    wall time; in one process they add up to the wall time less the client's writes)."""
    total = sum(task_seconds)
    if total <= 0:
        return tuple(wall / len(task_seconds) for _ in task_seconds)
    return tuple(wall * t / total for t in task_seconds)


def _writer(store, stage: str, key: str, compress):
    from translume.cache.stream import StreamWriter

    return StreamWriter(store, stage, key, compress=compress)


def build_irradiance(mesh, material, params, spacing_mm: float, clock, store, key: str, runner, plan):
    """Samples and their compressed irradiance vectors (the ``irradiance`` entry)."""
    from .sampling import poisson_samples
    from .visibility import choose_backend
    import warnings

    from .pipeline import describe

    v_mm = mesh.vertices_mm
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="sample spacing coarsened")  # issued by the caller already
        samples = clock.run("sampling", None, poisson_samples, v_mm, mesh.triangles, spacing_mm,
                            params.max_samples)
    n = len(samples)
    r = params.resolution
    backend = choose_backend(params.visibility)
    diag = float(np.linalg.norm(v_mm.max(0) - v_mm.min(0)))
    offset = 2e-4 * diag
    job = ck.IrradianceJob(v_mm, mesh.triangles, samples.points, samples.normals, r, offset, backend,
                           params.shadows, float(material.eta), params.terms, params.bits, params.wavelet,
                           params.seed if params.dither else None)
    w = _writer(store, "irradiance", key, {"e_index"})
    try:
        for name in ("points", "normals", "areas"):
            w.put(name, getattr(samples, name))
        sink = ck.SparseSink(w, "e")
        vis_t = irr_t = 0.0
        shared = runner.share(job)  # waits for a cluster still starting: not the stage's time
        clock.progress.start("visibility", n)
        t_wall = time.perf_counter()
        for (lo, hi), (tv, ti, sv) in zip(ck.spans(n, plan.sample_chunk),
                                           runner.each(ck.irradiance_chunk, shared, ck.spans(n, plan.sample_chunk))):
            sink.add(sv)
            vis_t += tv
            irr_t += ti
            clock.progress.advance(hi - lo)
        vis_w, irr_w = _wall_split(time.perf_counter() - t_wall, vis_t, irr_t)
    except BaseException:
        w.abort()
        raise
    clock.stages["visibility"] = {"seconds": round(vis_w, 4), "task_seconds": round(vis_t, 4), "reused": False,
                                  "backend": backend, "rays": int(n * 3 * r * r) if params.shadows else 0}
    clock.progress.finish("visibility", vis_w, False)
    clock.stages["irradiance"] = {"seconds": round(irr_w, 4), "task_seconds": round(irr_t, 4), "reused": False}
    meta = {"samples": n, "spacing_mm": samples.spacing_mm, "size": sink.size, "bits": sink.bits,
            "backend": backend, "offset_mm": offset, "wavelet": params.wavelet,
            "description": describe(mesh, None, None)}
    return w, meta


def build_transport(mesh, material, params, irr, clock, store, key: str, runner, plan):
    """The per-vertex multiple-scattering vectors (the ``transport`` entry's arrays) and the
    stage's meta (without the keys the caller adds)."""

    from .pipeline import _offset_seed, integrator
    from .profiles import total_reflectance

    integ = clock.run("octree", None, integrator, mesh, material, params.profile, params.node_terms,
                      params.epsilon, irr)
    tree, pp, size = integ.tree, integ.params, integ.size
    nv = len(mesh.vertices)
    adaptive = params.allocation == "adaptive"
    candidates = min(size, 2 * params.terms) if adaptive else params.terms
    job = ck.TransportJob(integ, candidates, adaptive, params.terms, params.bits, _offset_seed(params, 1))
    parts = ck.spans(nv, plan.vertex_chunk)
    w = _writer(store, "transport", key, {"td_index"})
    try:
        w.put("vertices", mesh.vertices.astype(np.float32))
        w.put("normals", mesh.vertex_normals.astype(np.float32))
        w.put("triangles", mesh.triangles.astype(np.int32))
        shared = runner.share(job)
        clock.progress.start("integration", nv)
        t0 = time.perf_counter()
        kept = runner.keep(ck.integrate_chunk, shared, parts)
        stats = []
        for (lo, hi), st in zip(parts, runner.each(ck.candidate_stats, shared, kept)):
            stats.append(st)
            clock.progress.advance(hi - lo)
        t_int = time.perf_counter() - t0
        clock.stages["integration"] = {"seconds": round(t_int, 4), "reused": False,
                                       "nodes_per_vertex": round(sum(s["visited"] for s in stats) / max(nv, 1), 2),
                                       "chunks": len(parts),
                                       "chunk_seconds": round(sum(s["seconds"] for s in stats), 4)}
        clock.progress.finish("integration", t_int, False)
        clock.progress.start("compress", None)
        t1 = time.perf_counter()
        if adaptive:
            sels = ck.select_threshold(stats, lambda high: list(runner.each(ck.candidate_low_hist, shared, kept,
                                                                              high)), params.terms)
        else:
            sels = [None] * len(parts)
        sink = ck.SparseSink(w, "td")
        for sv in runner.each_with(ck.pack_chunk, shared, kept, sels):
            sink.add(sv)
        runner.release(kept)
        t_c = time.perf_counter() - t1
        clock.stages["compress"] = {"seconds": round(t_c, 4), "reused": False}
        clock.progress.finish("compress", t_c, False)
    except BaseException:
        w.abort()
        raise
    meta = {"size": size, "bits": params.bits, "wavelet": params.wavelet, "octree_nodes": tree.nodes,
            "total_reflectance": [float(x) for x in total_reflectance(pp)]}
    return w, meta


def build_vertex_visibility(mesh, params, clock, store, key: str, runner, plan):
    """``vis16`` (V, 192) uint8 packed 6x16x16 visibility, its edge refinement ``sub_offsets``
    (V + 1) int64, ``sub_texel`` (nnz) uint16, ``sub_bits`` (nnz) uint8 (the 2 x 2 sub-rays of
    the texels at the visibility's edges, ``bake.vis_embree.EmbreeScene.refine_edges``; bake
    version 17) and ``thickness`` (V,) float32 mm."""
    from .pipeline import describe
    from .visibility import choose_backend

    v_mm = mesh.vertices_mm
    normals = mesh.vertex_normals
    nv = len(v_mm)
    diag = float(np.linalg.norm(v_mm.max(0) - v_mm.min(0)))
    offset = 2e-4 * diag
    backend = choose_backend(params.visibility)
    job = ck.VertexJob(v_mm, mesh.triangles, normals, offset, diag, backend, params.shadows)
    parts = ck.spans(nv, plan.vertex_visibility_chunk)
    w = _writer(store, "vertex-visibility", key, ())
    t_th = t_vis = 0.0
    rays = 0
    try:
        w.declare("vis16", np.uint8, (192,))
        w.declare("thickness", np.float32)
        w.declare("sub_offsets", np.int64)
        w.declare("sub_texel", np.uint16)
        w.declare("sub_bits", np.uint8)
        w.append("sub_offsets", np.zeros(1, np.int64))
        base = 0
        shared = runner.share(job)  # waits for a cluster still starting: not the stage's time
        clock.progress.start("vertex-visibility", nv)
        t_wall = time.perf_counter()
        for (lo, hi), (tt, tv, thick, vis16, sub, nr) in zip(parts, runner.each(ck.vertex_chunk, shared, parts)):
            w.append("vis16", vis16)
            w.append("thickness", thick)
            w.append("sub_offsets", sub[0][1:] + base)
            w.append("sub_texel", sub[1])
            w.append("sub_bits", sub[2])
            base += int(sub[0][-1])
            t_th += tt
            t_vis += tv
            rays += nr
            clock.progress.advance(hi - lo)
        th_w, vis_w = _wall_split(time.perf_counter() - t_wall, t_th, t_vis)
    except BaseException:
        w.abort()
        raise
    clock.stages["thickness"] = {"seconds": round(th_w, 4), "task_seconds": round(t_th, 4), "reused": False}
    clock.stages["vertex-visibility"] = {"seconds": round(vis_w, 4), "task_seconds": round(t_vis, 4),
                                         "reused": False, "backend": backend if params.shadows else "none",
                                         "rays": int(rays),
                                         "rays_per_s": round(rays / t_vis) if rays and t_vis > 0 else None}
    clock.progress.finish("vertex-visibility", vis_w, False)
    meta = {"vertices": int(nv), "resolution": 16, "shadows": params.shadows,
            "offset_mm": offset, "backend": backend if params.shadows else "none", "rays": int(rays),
            "thickness_cap_mm": diag, "description": describe(mesh, None, None)}
    return w, meta


def build_single(mesh, material, params, vis, clock, store, key: str, runner, plan):
    """Arrays and meta of the ``single`` stage (see ``bake.pipeline.build_single``) from the
    ``vertex-visibility`` entry ``vis``, chunk by chunk."""
    from .phase import factor_phase
    from .pipeline import _offset_seed, describe
    from .profiles import profile_params, total_reflectance
    from .single import SINGLE_RESOLUTION

    factors = clock.run("phase", None, factor_phase, material.g, params.phase_terms, material.eta)
    clock.stages["phase"].update({"terms": factors.terms, "error": round(factors.relative_error, 6)})
    nv = len(mesh.vertices)
    a = vis.arrays
    bl_terms = min(params.terms, 6 * SINGLE_RESOLUTION ** 2)
    job = ck.SingleJob(np.ascontiguousarray(mesh.vertex_normals, np.float64), material, factors,
                       params.single_samples, params.single_terms, bl_terms, params.bits,
                       _offset_seed(params, 2), params.resolution, params.allocation)
    parts = ck.spans(nv, plan.single_chunk)
    w = _writer(store, "single", key, {"ss_index", "bl_index"})

    try:
        w.put("phase_light", factors.light.astype(np.float32))
        w.put("phase_view", factors.view.astype(np.float32))
        w.put("phase_modes", factors.modes.astype(np.int32))
        vis16 = np.ascontiguousarray(a["vis16"], np.uint8)
        thick = np.ascontiguousarray(a["thickness"], np.float32)
        w.put("vis16", vis16)
        w.put("thickness", thick)
        from .single import refinement_rows

        sub_off, sub_tex, sub_bits = a["sub_offsets"], a["sub_texel"], a["sub_bits"]
        clock.progress.start("single", nv)
        t0 = time.perf_counter()
        shared = runner.share(job)
        items = [((vis16[lo:hi], *refinement_rows(sub_off, sub_tex, sub_bits, lo, hi)), thick[lo:hi], (lo, hi))
                 for lo, hi in parts]
        kept = runner.keep(_single_task, shared, items)
        fits, sky = [], []
        for (lo, hi), (_, f, o) in zip(parts, runner.each(_single_fits, shared, kept)):
            fits.extend(f)
            sky.append(o)
            clock.progress.advance(hi - lo)
        open_sky = np.ascontiguousarray(np.concatenate(sky), np.uint8)
        w.put("open_sky", open_sky)
        factored, err = ck.colour_decision(fits)
        ss_sink, bl_sink = ck.SparseSink(w, "ss"), ck.SparseSink(w, "bl")
        if factored:
            for ss, bl in runner.each(_single_packed, shared, kept):
                ss_sink.add(ss)
                bl_sink.add(bl)
        else:  # a second pass with RGB codes (chromatic media only)
            for ss, bl in zip(runner.each(_single_rgb, shared, items), runner.each(_single_bl, shared, kept)):
                ss_sink.add(ss)
                bl_sink.add(bl)
        runner.release(kept)
        t = time.perf_counter() - t0
    except BaseException:
        w.abort()
        raise
    colour = {"colour_fit_error": [round(float(e), 6) for e in err], "colour_factored": factored}
    clock.stages["single"] = {"seconds": round(t, 4), "reused": False, "terms": params.single_terms,
                              "allocation": params.allocation,
                              "terms_mean": round(ss_sink.nnz / nv, 3) if nv else 0.0,
                              "samples": params.single_samples, "nnz": int(ss_sink.nnz), **colour,
                              "open_sky": round(float(open_sky[:, 0].mean()), 4) if nv else 0.0}
    clock.progress.finish("single", t, False)
    clock.stages["baseline"] = {"seconds": 0.0, "reused": False, "computed_in": "single",
                                "terms": bl_terms, "nnz": int(bl_sink.nnz),
                                "open_sky": round(float(open_sky[:, 1].mean()), 4) if nv else 0.0}
    albedo = [float(x) for x in total_reflectance(profile_params(material, params.profile))]
    meta = {"phase_terms": int(factors.terms), "phase_error": float(factors.relative_error),
            "phase_singular_values": [float(x) for x in factors.singular_values],
            "phase_rho_max": float(factors.rho_max),
            "g": material.g, "eta": material.eta, "single_samples": params.single_samples,
            "single_terms": params.single_terms, "single_allocation": params.allocation,
            "baseline_terms": bl_terms, "bits": params.bits,
            "size": 6 * params.resolution ** 2, "albedo": albedo,
            "sigma_s": [float(x) for x in material.sigma_s], "sigma_t": [float(x) for x in material.sigma_t],
            "vertices": int(nv), "vertex_visibility_key": vis.key,
            "colour_factored": factored, "colour_fit_error": colour["colour_fit_error"],
            "material": material.to_dict(), "params": params.single_key_dict(),
            "description": describe(mesh, material, params)}
    return w, meta


def _single_task(job, item):
    vis, thick, span = item
    return ck.single_chunk(job, vis, thick, span)


def _single_fits(job, res):
    return res[0], res[1], res[4]


def _single_packed(job, res):
    return res[2], res[3]


def _single_bl(job, res):
    return res[3]


def _single_rgb(job, item):
    vis, thick, span = item
    return ck.single_rgb_chunk(job, vis, thick, span)
