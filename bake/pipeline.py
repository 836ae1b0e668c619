"""The bake: mesh -> samples -> visibility -> irradiance transport -> octree -> per-vertex T_d.

Cache stages (docs/design.md section 6); every stage is built under its key's lock, so
concurrent identical bakes compute each stage once, and every entry is a pure function
of its key:

* ``geometry``: the mesh source (file bytes or generator, loader version, unit) ->
  :func:`bake.mesh.geometry_id` of the loaded, repaired arrays, the object's size and
  the loader's remarks (no arrays); lets a cache hit skip loading the mesh.  Every other
  key is built from the geometry id, so one geometry saved as OBJ, PLY, STL or glTF
  shares one bake.
* ``irradiance``: Poisson samples and their compressed irradiance transport
  vectors; depends on geometry, spacing, cube resolution, eta, terms, bits,
  shadows and dither (with its seed) - not on the scattering coefficients, so a material
  change with the same sample spacing reuses it.  (Until bake version 7 a cached entry
  with a finer spacing was also accepted, which made the content depend on the cache's
  history; it no longer is.)
* ``transport``: the per-vertex multiple-scattering vectors for one material.
* ``vertex-visibility``: per-vertex 6x16x16 visibility (``vis16``, packed bits), the 2 x 2
  sub-rays of the texels at its edges (``sub_offsets``, ``sub_texel``, ``sub_bits``) and
  thickness along -n (``thickness``, mm); geometry only (mesh, unit, shadows), so
  material changes reuse it.
* ``single``: single-scattering vectors (K phase terms x RGB, one index set per
  vertex), the phase factor maps and the no-scattering baseline
  (``bake.single``; array and meta names in :func:`bake.builders.build_single`).

``bake()`` is a cache hit only when every requested entry exists (transport, and
single unless ``BakeParams.single`` is False); a missing single entry is built
without rebuilding the transport, and vice versa.
"""

from __future__ import annotations

import math
import time
import warnings

import numpy as np

from translume.errors import one_line
from translume.material import Material
from translume.progress import NullProgress, Progress

from .params import BakeParams, BakeResult

#: Bumped whenever the numbers a bake produces change meaning.
#: 8: keys on the loaded geometry (bake.mesh.geometry_id, float32 positions, loader 2),
#: no reuse of finer samplings.  9: the near-field disk rule of the integration
#: (bake.hierarchy.near_field), for every profile.  10: its far-face part for the
#: oriented profiles (the transmission through thin parts, bake.oriented.slab_disk_scalar).
#: 11: the phase function factorised on the refraction cone in each vertex's tangent frame
#: (bake.phase), not on the whole sphere.  12: single scattering's depth integral in closed
#: form by default (--single-samples 0; the paper's 8 samples were 5-7% off for chromatic media).
#: 13: the oriented profiles widen a real source that lies within z_r of the receiver's plane
#: (its plane integral kept) and fade it out over z_r beyond the plane, instead of a spike and
#: a switch (bake.oriented.evaluate_oriented); the far-face near rule weighs the face's
#: coverage by the transmission kernel (bake.oriented.far_face_weight).  The rim blotches.
#: 14: the octree opens a node whose samples straddle the oriented profiles' fade and skips
#: one wholly beyond it (bake.hierarchy._fade_range), instead of reading its centroid.
#: 15: single scattering along the refracted view ray (the phase factors carry the depth
#: weight cos_t / (cos_t + cos_o), bake.phase.angular_kernel; the light side keeps
#: 1 + 1/cos_t more), not along -n; the factorisation stops at 0.5% kernel error.
#: 16: the open-sky split of single scattering and the baseline: a vertex stores T - A (A
#: the open-sky transport of its normal, added exactly at run time, app.opensky) where
#: that loses less in the top-k cut than T (bake.single_kernels.single_kernel).
#: 17: the vertex visibility refines the texels at its edges with 2 x 2 sub-rays, and single
#: scattering and the baseline weigh a refined texel by its open fraction
#: (bake.vis_embree.EmbreeScene.refine_edges; the torus's inner ring, baseline p99 17 -> 3%).
#: 18: the oriented profiles' octree counts a node's normal lever, pi (z_v sin theta_max)^2,
#: with its area (bake.hierarchy.NORMAL_LEVER), and epsilon is 0.1 (was 0.2): multiple
#: scattering of teapot-small in ketchup at park@0, p99 11.7 -> 3.8% against exact.
#: 19: single scattering's per-vertex cut also bounds what a vertex storing T - A drops by
#: 12% of that vector's own energy (or 3% of T's) and keeps at most 8 x --single-terms (was
#: 4 x; bake.single.SINGLE_STORED_TOLERANCE): teapot-small in skin1 at park@270, p99 18.3 -> 9.2%.
#: 20: single scattering's parts (the dither seeds' unit, bake.chunks.SINGLE_PART) are 1024
#: vertices, not 8192, so a cluster's workers share the stage evenly at 10k vertices.
BAKE_VERSION = 20
GEOMETRY_STAGE = "geometry"
IRRADIANCE_STAGE = "irradiance"
TRANSPORT_STAGE = "transport"
VERTEX_VIS_STAGE = "vertex-visibility"
SINGLE_STAGE = "single"
#: An object smaller than this many sample spacings is refused (no useful sampling).
MIN_SPACINGS_ACROSS = 3.0
#: An object larger than this many mean free paths gets a warning (it looks opaque).
MAX_FREE_PATHS_ACROSS = 1e4
class _Clock:
    """Times named stages and forwards them to a Progress."""

    def __init__(self, progress: Progress):
        self.progress = progress
        self.stages: dict[str, dict] = {}

    def run(self, name: str, total: int | None, fn, *args, **kw):
        self.progress.start(name, total)
        t0 = time.perf_counter()
        out = fn(*args, **kw)
        dt = time.perf_counter() - t0
        self.stages[name] = {"seconds": round(dt, 4), "reused": False}
        self.progress.finish(name, dt, False)
        return out

    def reused(self, name: str) -> None:
        self.stages[name] = {"seconds": 0.0, "reused": True}
        self.progress.finish(name, 0.0, True)


def describe(mesh, material: Material | None, params: BakeParams | None) -> dict:
    """The readable ``description`` every bake entry carries in its header meta (what
    ``translume cache list`` shows): mesh name, mm per unit, vertices, and the material
    and profile where the stage depends on them (None where it does not)."""
    return {"mesh": mesh.name, "unit_mm": float(mesh.unit_mm), "vertices": int(len(mesh.vertices)),
            "material": None if material is None else material.name,
            "profile": None if params is None else params.profile}


def _offset_seed(params: BakeParams, offset: int) -> int | None:
    """The dither seed of one quantisation pass (None without dither)."""
    return None if params.dither_seed is None else params.dither_seed + offset


#: What a coarsened spacing costs (``translume bench quality``'s blotch measure: the RMS of
#: the high-pass of the multiple scattering's error, over its mean), measured against the
#: exact multiple scattering of the default spacing's samples on the sphere and the torus
#: of the quality matrix, in paper-teapot and skin1, under the synthetic sun and park at 150
#: degrees (docs/BENCHMARKS.md, "Coarse sampling"): rows (span, lowest %, highest %), the
#: span being the narrowest diffusion radius 1/sigma_tr in sample spacings.
COARSE_BLOTCH = ((1.0, 0.07, 0.22), (0.72, 0.8, 6.4), (0.51, 1.2, 13.6), (0.36, 2.2, 22.8), (0.25, 4.1, 31.2))


def coarse_blotch(span: float) -> tuple[float, float]:
    """(lowest, highest) blotch % measured at ``span`` (:data:`COARSE_BLOTCH`, interpolated in
    log span, held at its ends)."""
    spans = np.log([r[0] for r in COARSE_BLOTCH][::-1])
    x = math.log(min(max(span, COARSE_BLOTCH[-1][0]), COARSE_BLOTCH[0][0]))
    lo = float(np.interp(x, spans, [r[1] for r in COARSE_BLOTCH][::-1]))
    hi = float(np.interp(x, spans, [r[2] for r in COARSE_BLOTCH][::-1]))
    return lo, hi


def default_spacing(material: Material) -> float:
    """Smallest reduced mean free path over the channels (mm)."""
    return float(np.min(material.mean_free_path))


def _geometry_group(mesh_id: bytes, unit_mm: float, material: Material, params: BakeParams) -> str:
    """Everything of an irradiance key but the spacing (``mesh_id``: the geometry id)."""
    from translume.cache.store import make_key

    return make_key("irradiance-group", BAKE_VERSION, mesh_id, unit_mm, params.resolution,
                    material.eta, params.terms, params.bits, params.shadows, params.dither_seed,
                    params.wavelet)


def transport_key(mesh_id: bytes, unit_mm: float, material: Material, params: BakeParams) -> str:
    """Content address of the per-vertex transport; ``mesh_id`` is the geometry id
    (:func:`bake.mesh.geometry_id`, cached in the ``geometry`` stage)."""
    from translume.cache.store import make_key

    return make_key("transport", BAKE_VERSION, mesh_id, unit_mm, material.to_dict() | {"name": ""},
                    params.key_dict())


def vertex_visibility_key(mesh_id: bytes, unit_mm: float, params: BakeParams) -> str:
    """Content address of the per-vertex visibility/thickness stage (geometry only)."""
    from translume.cache.store import make_key

    from .single import SINGLE_RESOLUTION

    return make_key(VERTEX_VIS_STAGE, BAKE_VERSION, mesh_id, unit_mm, params.shadows, SINGLE_RESOLUTION)


def single_key(mesh_id: bytes, unit_mm: float, material: Material, params: BakeParams) -> str:
    """Content address of the single-scattering stage (``mesh_id``: the geometry id)."""
    from translume.cache.store import make_key

    return make_key(SINGLE_STAGE, BAKE_VERSION, vertex_visibility_key(mesh_id, unit_mm, params),
                    material.to_dict() | {"name": ""}, params.single_key_dict())


def geometry_key(mesh_spec: str, unit_mm: float | None) -> str:
    """Key of the ``geometry`` stage: the source identity (file bytes or generator,
    loader version, unit; :func:`bake.mesh.mesh_identity`) and whether a unit was given."""
    from translume.cache.store import make_key

    from .mesh import mesh_identity

    # whether the unit was given: a glTF without --unit-mm carries a note about metres
    return make_key(GEOMETRY_STAGE, BAKE_VERSION, mesh_identity(mesh_spec, unit_mm), unit_mm is None)


def _geometry_meta_ok(meta: dict) -> bool:
    """A ``geometry`` entry as this bake writes it (anything else is rebuilt)."""
    gid, size = meta.get("geometry_id"), meta.get("size_mm")
    return (isinstance(gid, str) and len(gid) == 64 and all(c in "0123456789abcdef" for c in gid)
            and isinstance(size, list) and len(size) == 3
            and all(isinstance(x, (int, float)) and np.isfinite(x) and x >= 0 for x in size)
            and all(isinstance(meta.get(k), list) and all(isinstance(n, str) for n in meta[k])
                    for k in ("remarks", "repairs")))


def _geometry(mesh_spec: str, unit_mm: float | None, store, force: bool, clock: "_Clock"):
    """(geometry id, geometry meta, the loaded Mesh or None when the cached id was used)."""
    from translume.errors import CacheError

    from .mesh import geometry_id, load_mesh

    key = geometry_key(mesh_spec, unit_mm)
    if not force:
        e = store.load(GEOMETRY_STAGE, key)
        if e is not None and _geometry_meta_ok(e.meta):
            return bytes.fromhex(e.meta["geometry_id"]), e.meta, None
    mesh = clock.run("mesh", None, load_mesh, mesh_spec, unit_mm)
    gid = geometry_id(mesh)
    meta = {"geometry_id": gid.hex(), "mesh": mesh.name, "vertices": mesh.n_vertices,
            "triangles": mesh.n_triangles, "unit_mm": mesh.unit_mm,
            "size_mm": [float(x) for x in mesh.extent_mm],
            "remarks": list(mesh.remarks), "repairs": list(mesh.repairs),
            "description": describe(mesh, None, None)}
    try:
        meta = dict(store.save(GEOMETRY_STAGE, key, {}, meta).meta)
    except CacheError:
        pass  # a read-only cache: computed again next time (a bake checks writability itself)
    return gid, meta, mesh


def suggest_unit_mm(unit_mm: float, size_mm: float, target_mm: float = 100.0) -> float:
    """A --unit-mm (a power of ten times the current one) that makes an object of
    ``size_mm`` about ``target_mm`` across (metres: 1000, cm: 10, ...)."""
    return float(unit_mm) * 10.0 ** round(np.log10(target_mm / size_mm))


def check_scale(where: str, size_mm: float, unit_mm: float, material: Material,
                requested_spacing_mm: float, explicit_spacing: bool) -> None:
    """Refuse an object too small to sample, warn about one so large that it looks opaque;
    both name a --unit-mm that would make the object about 10 cm across."""
    from translume.errors import MeshError

    if not size_mm > 0:
        return
    sug = suggest_unit_mm(unit_mm, size_mm)
    hint = f"--unit-mm {sug:g} makes it {size_mm * sug / unit_mm:.3g} mm"
    if size_mm < MIN_SPACINGS_ACROSS * requested_spacing_mm:
        what = "--spacing" if explicit_spacing else "the material's mean free path"
        raise MeshError(f"{where}: the object is only {size_mm:.3g} mm across, less than "
                        f"{MIN_SPACINGS_ACROSS:g} sample spacings ({requested_spacing_mm:.3g} mm, {what}); "
                        f"if one mesh unit is not {unit_mm:g} mm, {hint} (or pass a finer --spacing)")
    mfp = default_spacing(material)
    if size_mm > MAX_FREE_PATHS_ACROSS * mfp:
        warnings.warn(f"{where}: the object is {size_mm:.3g} mm across, over {MAX_FREE_PATHS_ACROSS:.0e} "
                      f"mean free paths ({mfp:.3g} mm): the light diffuses through a negligible part of it and "
                      f"it looks opaque; if one mesh unit is not {unit_mm:g} mm, {hint}", stacklevel=3)


def bake(mesh_spec: str, material: Material, params: BakeParams = BakeParams(), *,
         unit_mm: float | None = None, store=None, force: bool = False,
         progress: Progress | None = None, memory_limit: int | None = None,
         dask: str | None = None, runner=None, chunk_plan=None) -> BakeResult:
    """Bake (or fetch from the cache) the transport of ``mesh_spec``.

    Multiple scattering always; single scattering and the baseline unless
    ``params.single`` is False.
    mesh_spec : bundled mesh name or file path; unit_mm : mm per mesh unit
    store     : cache.store.CacheStore (default location when None)
    The loader's remarks (open mesh, glTF units) go to ``progress.message`` as
    ``note: ...`` lines.  A cache folder that is not a folder, or (when anything is to be
    built) not writable, is a CacheError before any work.
    memory_limit : bytes per process the chunks may use (default
    ``bake.chunks.default_memory_limit()``, half the RAM); dask : run the chunk tasks on
    a Dask cluster (``local[:N]`` or a scheduler address, ``bake.distributed``); runner :
    an open ``bake.distributed`` runner instead (the caller closes it).  None of the
    three is part of any key: the entries are the same bytes whatever they are
    (``chunk_plan``, a ``bake.chunks.ChunkPlan``, sets the chunk sizes outright: tests).
    """
    from translume.cache.store import CacheStore

    from .mesh import load_mesh

    t_start = time.perf_counter()
    progress = progress or NullProgress()
    store = store or CacheStore()
    store.check_folder()
    if dask and runner is None:  # an unusable --dask is an error before any work, cached or not
        from .distributed import check_dask

        check_dask(dask)
    unit = 1.0 if unit_mm is None else float(unit_mm)
    clock = _Clock(progress)
    gid, geom, mesh = _geometry(mesh_spec, unit_mm, store, force, clock)
    remarks = tuple(geom["remarks"])
    for note in remarks:
        progress.message(f"note: {mesh_spec}: {note}")
    size = tuple(float(x) for x in geom["size_mm"])
    tkey = transport_key(gid, unit, material, params)
    skey = single_key(gid, unit, material, params) if params.single else None
    entry = sentry = None
    if not force:
        entry = store.load(TRANSPORT_STAGE, tkey)
        if skey is not None:
            sentry = store.load(SINGLE_STAGE, skey)
    if entry is not None and (skey is None or sentry is not None):
        m = entry.meta
        stages = {k: dict(v, reused=True) for k, v in m["stages"].items()}
        if sentry is not None:
            stages.update({k: dict(v, reused=True) for k, v in sentry.meta["stages"].items()})
        return BakeResult(str(entry.path), True, time.perf_counter() - t_start, stages,
                          m["vertices"], m["triangles"], m["samples"],
                          entry.nbytes + (sentry.nbytes if sentry is not None else 0), entry,
                          single=sentry, size_mm=size, mesh_notes=remarks)

    store.check_writable()  # before any work, not after it
    if mesh is None:
        mesh = clock.run("mesh", None, load_mesh, mesh_spec, unit_mm)
    run = _Run.open(store, mesh, params, memory_limit, dask, runner, chunk_plan)
    try:
        if entry is None:
            entry = _bake_multiple(mesh, gid, unit, material, params, store, force, clock, tkey, mesh_spec, run)
        else:
            for name, st in entry.meta["stages"].items():
                if name != "mesh":
                    clock.stages[name] = dict(st, reused=True)
        if skey is not None and sentry is None:
            sentry = _bake_single(mesh, gid, unit, material, params, store, force, clock, skey, run)
        elif sentry is not None:
            for name, st in sentry.meta["stages"].items():
                clock.stages[name] = dict(st, reused=True)
    finally:
        run.close()
    m = entry.meta
    return BakeResult(str(entry.path), False, time.perf_counter() - t_start, clock.stages,
                      m["vertices"], m["triangles"], m["samples"],
                      entry.nbytes + (sentry.nbytes if sentry is not None else 0), entry, single=sentry,
                      size_mm=size, mesh_notes=remarks, extra={"chunks": run.report()})


class _Run:
    """Where a bake's chunk tasks run (bake.distributed) and the chunk sizes (bake.chunks)."""

    def __init__(self, runner, plan, owned: bool) -> None:
        self.runner, self.plan, self.owned = runner, plan, owned

    @classmethod
    def open(cls, store, mesh, params: BakeParams, memory_limit, dask, runner, plan=None) -> "_Run":
        from .chunks import default_memory_limit, plan_chunks, single_part_bytes
        from .distributed import LocalRunner, connect

        limit = int(memory_limit or default_memory_limit())
        owned = runner is None
        if runner is None:
            runner = connect(dask, limit, background=True) if dask else LocalRunner(store.base)
        per = limit // runner.workers if dask and dask.startswith("local") else limit
        cand = min(6 * params.resolution ** 2, 2 * params.terms) if params.allocation == "adaptive" \
            else params.terms
        single = single_part_bytes(params.single_terms, params.terms, params.phase_terms, params.allocation)
        return cls(runner, plan or plan_chunks(per, len(mesh.vertices), cand, runner.workers, single), owned)

    def report(self) -> dict:
        return {**self.plan.report(), "runner": self.runner.name}

    #: Runs of one stage when a cluster loses data it cannot recompute.
    STAGE_ATTEMPTS = 3

    def retrying(self, build, clock):
        """``build`` (a stage's builder), run again from its start when the cluster loses
        what a task needs and cannot recompute it (``runner.lost(exc)``: a worker killed
        with the only copy of a broadcast or of a kept result, whose tasks Dask cancels as
        "lost dependencies" or "already forgotten"). The builder's staged arrays are
        discarded by the store; the entry is the same, since no number depends on where
        a chunk ran.  A local runner loses nothing: its errors pass through."""
        def run(*args, **kw):
            for attempt in range(self.STAGE_ATTEMPTS):
                try:
                    return build(*args, **kw)
                except Exception as exc:
                    lost = getattr(self.runner, "lost", None)
                    if lost is None or not lost(exc) or attempt == self.STAGE_ATTEMPTS - 1:
                        raise
                    clock.progress.message(f"a Dask worker was lost with data its tasks needed ({one_line(exc)}); "
                                           "running the stage again")
        return run

    def close(self) -> None:
        if self.owned:
            self.runner.close()
        elif hasattr(self.runner, "close_spill"):
            self.runner.close_spill()


def _reuse_stages(clock: _Clock, entry, skip: tuple[str, ...] = ()) -> None:
    """Record the stages of an entry another process built while this one waited."""
    for name, st in entry.meta.get("stages", {}).items():
        if name not in skip:
            clock.stages[name] = dict(st, reused=True)


def _bake_single(mesh, mesh_id: bytes, unit: float, material: Material, params: BakeParams, store,
                 force: bool, clock: _Clock, skey: str, run: _Run):
    """Build (reusing the vertex-visibility entry when cached) and save the single stage,
    under the single key's lock (a concurrent identical bake waits and gets a hit)."""
    vkey = vertex_visibility_key(mesh_id, unit, params)
    mark = set(clock.stages)

    from . import builders

    def build_vis():
        build_stage = run.retrying(builders.build_vertex_visibility, clock)
        return build_stage(mesh, params, clock, store, vkey, run.runner, run.plan)

    def build():
        vis, hit = store.get_or_build(VERTEX_VIS_STAGE, vkey, build_vis, force=force)
        if hit:
            for name in ("thickness", "vertex-visibility"):
                clock.reused(name)
        nv = len(mesh.vertices)
        foreign = len(vis.arrays["thickness"]) != nv or vis.arrays["vis16"].shape != (nv, 192)
        if foreign or "sub_offsets" not in vis.arrays:
            # a foreign, inconsistent or older entry under this key: report it and rebuild, never use it
            why = (f"does not match the mesh ({len(vis.arrays['thickness'])} vertices, the mesh {nv})" if foreign
                   else "has no edge refinement (sub_offsets)")
            clock.progress.message(f"cache entry {VERTEX_VIS_STAGE}/{vkey[:16]} {why}; rebuilding it")
            vis, _ = store.get_or_build(VERTEX_VIS_STAGE, vkey, build_vis, force=True)
        build_stage = run.retrying(builders.build_single, clock)
        arrays, meta = build_stage(mesh, material, params, vis, clock, store, skey, run.runner, run.plan)
        meta["stages"] = {k: v for k, v in clock.stages.items() if k not in mark}
        return arrays, meta

    sentry, hit = store.get_or_build(SINGLE_STAGE, skey, build, compress={"ss_index", "bl_index"}, force=force)
    if hit:
        _reuse_stages(clock, sentry)
    return sentry


def _bake_multiple(mesh, mesh_id: bytes, unit: float, material: Material, params: BakeParams, store,
                   force: bool, clock: _Clock, tkey: str, where: str | None, run: _Run):
    """The multiple-scattering stages (irradiance, transport) under their keys' locks;
    returns the transport entry.  The irradiance key names its spacing exactly: an entry
    is a pure function of its key, whatever else the cache holds."""
    from translume.cache.store import make_key

    from . import builders
    from .sampling import effective_spacing, surface_area

    progress = clock.progress
    requested = params.spacing_mm or default_spacing(material)
    check_scale(where or mesh.name, float(np.max(mesh.extent_mm)), unit, material, requested,
                params.spacing_mm is not None)
    area = surface_area(mesh.vertices_mm, mesh.triangles)
    spacing, coarsened = effective_spacing(area, requested, params.max_samples)
    group = _geometry_group(mesh_id, unit, material, params)
    ikey = make_key(IRRADIANCE_STAGE, group, spacing)

    def build_irr():
        build_stage = run.retrying(builders.build_irradiance, clock)
        arrays, meta = build_stage(mesh, material, params, spacing, clock, store, ikey, run.runner, run.plan)
        meta["group"] = group
        return arrays, meta

    def build():
        if coarsened:
            radius = float(1.0 / np.max(material.sigma_tr))  # narrowest channel's diffusion radius
            lo, hi = coarse_blotch(radius / spacing)
            more = "at least " if radius / spacing < COARSE_BLOTCH[-1][0] else ""
            progress.message(f"sample spacing coarsened from {requested:.4g} mm to {spacing:.4g} mm "
                             f"to stay within {params.max_samples} samples (raise --max-samples); quality drops: "
                             f"the narrowest diffusion radius 1/sigma_tr = {radius:.3g} mm now spans "
                             f"{radius / spacing:.2g} sample spacings instead of {radius / requested:.2g}, and the "
                             f"multiple scattering turns blotchy: a blotch of {more}{lo:.1g}-{hi:.2g}% at that "
                             "span on a sphere and a torus, against 0.1-0.2% at one span (bench quality's measure; "
                             "'Coarse sampling' in docs/BENCHMARKS.md)")
        irr, hit = store.get_or_build(IRRADIANCE_STAGE, ikey, build_irr, compress={"e_index"}, force=force)
        if hit:
            for name in ("sampling", "visibility", "irradiance"):
                clock.reused(name)
        build_stage = run.retrying(builders.build_transport, clock)
        arrays, meta = build_stage(mesh, material, params, irr, clock, store, tkey, run.runner, run.plan)
        meta.update({"stages": dict(clock.stages), "vertices": int(len(mesh.vertices)),
                     "triangles": int(len(mesh.triangles)), "samples": int(irr.meta["samples"]),
                     "irradiance_key": irr.key, "spacing_mm": irr.meta["spacing_mm"],
                     "material": material.to_dict(), "params": params.key_dict(),
                     "mesh": mesh.name, "unit_mm": unit,
                     "size_mm": [float(x) for x in mesh.extent_mm],
                     "description": describe(mesh, material, params)})
        return arrays, meta

    entry, hit = store.get_or_build(TRANSPORT_STAGE, tkey, build, compress={"td_index"}, force=force)
    if hit:
        _reuse_stages(clock, entry, skip=("mesh",))
    return entry


def profile_lookup(vertices_mm: np.ndarray, points: np.ndarray, material: Material, profile: str):
    """(table, r_max) of the tabulated R_d the hierarchy evaluates for these vertices and samples."""
    from . import hierarchy
    from .profiles import profile_params

    return hierarchy.profile_lookup(vertices_mm, points, profile_params(material, profile))


def integrator(mesh, material: Material, profile: str, node_terms: int, epsilon: float, irr):
    """The ``bake.hierarchy.Integrator`` of a bake, from its mesh and cached irradiance stage."""
    from .hierarchy import Integrator
    from .transport import SparseVectors

    a = irr.arrays
    sv = SparseVectors.from_arrays(a, "e", irr.meta["bits"], irr.meta["size"])
    return Integrator(a["points"], a["normals"], a["areas"], sv.offsets, sv.index, sv.values().astype(np.float64),
                      sv.size, node_terms, mesh.vertices_mm, mesh.vertex_normals, material, profile,
                      float(irr.meta["spacing_mm"]), epsilon)
