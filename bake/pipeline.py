"""The bake: mesh -> samples -> visibility -> irradiance transport -> octree -> per-vertex T_d.

Cache stages (DESIGN.md section 6); every stage is built under its key's lock, so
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
* ``vertex-visibility``: per-vertex 6x16x16 visibility (``vis16``, packed bits) and
  thickness along -n (``thickness``, mm); geometry only (mesh, unit, shadows), so
  material changes reuse it.
* ``single``: single-scattering vectors (K phase terms x RGB, one index set per
  vertex), the phase factor maps and the no-scattering baseline
  (``bake.single``; array and meta names in :func:`build_single`).

``bake()`` is a cache hit only when every requested entry exists (transport, and
single unless ``BakeParams.single`` is False); a missing single entry is built
without rebuilding the transport, and vice versa.
"""

from __future__ import annotations

import time
import warnings

import numpy as np

from translume.material import Material
from translume.progress import NullProgress, Progress

from .params import BakeParams, BakeResult

#: Bumped whenever the numbers a bake produces change meaning.
#: 8: keys on the loaded geometry (bake.mesh.geometry_id, float32 positions, loader 2),
#: no reuse of finer samplings.  9: the near-field disk rule of the integration
#: (bake.hierarchy.near_field), for every profile.  10: its far-face part for the
#: oriented profiles (the transmission through thin parts, bake.profiles.slab_disk_scalar).
BAKE_VERSION = 10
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


def build_irradiance(mesh, material: Material, params: BakeParams, spacing_mm: float,
                     clock: _Clock) -> tuple[dict, dict]:
    """Samples + compressed irradiance transport (arrays, meta) for the cache."""
    from .sampling import poisson_samples
    from .transport import concat_sparse
    from .transport_kernels import compress_visibility
    from .visibility import choose_backend, compute_visibility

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
    rng = np.random.default_rng(params.seed) if params.dither else None
    parts = []
    chunk = 2048
    vis_t = 0.0
    irr_t = 0.0
    clock.progress.start("visibility", n)
    for lo in range(0, n, chunk):
        hi = min(n, lo + chunk)
        t0 = time.perf_counter()
        if params.shadows:
            vis = compute_visibility(v_mm, mesh.triangles, samples.points[lo:hi], samples.normals[lo:hi],
                                     r, offset, backend)
        else:
            vis = np.ones((hi - lo, 6, r, r), dtype=bool)
        t1 = time.perf_counter()
        parts.append(compress_visibility(vis, samples.normals[lo:hi], material.eta, params.terms,
                                         params.bits, rng, params.wavelet))
        t2 = time.perf_counter()
        vis_t += t1 - t0
        irr_t += t2 - t1
        clock.progress.advance(hi - lo)
    clock.stages["visibility"] = {"seconds": round(vis_t, 4), "reused": False, "backend": backend,
                                  "rays": int(n * 3 * r * r) if params.shadows else 0}
    clock.progress.finish("visibility", vis_t, False)
    clock.stages["irradiance"] = {"seconds": round(irr_t, 4), "reused": False}
    sv = concat_sparse(parts)
    arrays = {"points": samples.points, "normals": samples.normals, "areas": samples.areas}
    arrays.update(sv.arrays("e"))
    meta = {"samples": n, "spacing_mm": samples.spacing_mm, "size": sv.size, "bits": sv.bits,
            "backend": backend, "offset_mm": offset, "wavelet": params.wavelet,
            "description": describe(mesh, None, None)}
    return arrays, meta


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


def build_vertex_visibility(mesh, params: BakeParams, clock: _Clock) -> tuple[dict, dict]:
    """``vis16`` (V, 192) uint8 packed 6x16x16 visibility and ``thickness`` (V,) float32 mm."""
    from .single import vertex_thickness, vertex_visibility
    from .visibility import choose_backend

    v_mm = mesh.vertices_mm
    normals = mesh.vertex_normals
    diag = float(np.linalg.norm(v_mm.max(0) - v_mm.min(0)))
    offset = 2e-4 * diag
    thick = clock.run("thickness", len(v_mm), vertex_thickness, v_mm, mesh.triangles, v_mm, normals,
                      offset, diag)
    backend = choose_backend(params.visibility)
    vis16, rays = clock.run("vertex-visibility", len(v_mm), vertex_visibility, v_mm, mesh.triangles,
                            v_mm, normals, offset, backend, params.shadows, advance=clock.progress.advance)
    st = clock.stages["vertex-visibility"]
    st.update({"backend": backend if params.shadows else "none", "rays": int(rays),
               "rays_per_s": round(rays / st["seconds"]) if rays and st["seconds"] > 0 else None})
    arrays = {"vis16": vis16, "thickness": thick}
    meta = {"vertices": int(len(v_mm)), "resolution": 16, "shadows": params.shadows,
            "offset_mm": offset, "backend": backend if params.shadows else "none", "rays": int(rays),
            "thickness_cap_mm": diag, "description": describe(mesh, None, None)}
    return arrays, meta


def build_single(mesh, material: Material, params: BakeParams, vis, clock: _Clock) -> tuple[dict, dict]:
    """Arrays and meta of the ``single`` stage from the ``vertex-visibility`` entry ``vis``.

    Arrays: ``ss_offsets`` (V+1,) int64, ``ss_index`` (nnz,) uint16 (32x32-basis Haar
    index), ``ss_q`` (nnz, K) int8 (one colourless code per k), ``ss_scale`` (V, 3K) float32
    (column k*3 + c: value = q|q| scale, colour-factored, bake.transport);
    ``phase_light``/``phase_view`` (K, 6, 16, 16) float32; ``vis16`` (V, 192) uint8 and
    ``thickness`` (V,) float32 mm, copied from the vertex-visibility stage (the engine's
    exact key-light terms, app.keylight); baseline ``bl_offsets``,
    ``bl_index``, ``bl_q`` (nnz,) int8, ``bl_scale`` (V,) float32.
    """
    from .phase import factor_phase
    from .profiles import profile_params, total_reflectance
    from .single import SINGLE_RESOLUTION, single_transport

    factors = clock.run("phase", None, factor_phase, material.g, params.phase_terms, SINGLE_RESOLUTION)
    clock.stages["phase"].update({"terms": factors.terms, "error": round(factors.relative_error, 6)})
    a = vis.arrays
    bl_terms = min(params.terms, 6 * SINGLE_RESOLUTION ** 2)
    ss, bl = clock.run("single", len(mesh.vertices), single_transport, a["vis16"], mesh.vertex_normals,
                       a["thickness"], material, factors, params.single_samples, params.single_terms,
                       bl_terms, params.bits, _offset_seed(params, 2),
                       basis_resolution=params.resolution,
                       advance=clock.progress.advance, report=(colour := {}))
    clock.stages["single"].update({"terms": params.single_terms, "samples": params.single_samples,
                                   "nnz": int(ss.nnz), **colour})
    # the baseline comes out of the same per-vertex kernel pass (its time is in "single")
    clock.stages["baseline"] = {"seconds": 0.0, "reused": False, "computed_in": "single",
                                "terms": bl_terms, "nnz": int(bl.nnz)}
    albedo = [float(x) for x in total_reflectance(profile_params(material, params.profile))]
    arrays = {"phase_light": factors.light.astype(np.float32), "phase_view": factors.view.astype(np.float32),
              # the relight engine evaluates key lights (a sun) exactly from these (app.keylight)
              "vis16": np.ascontiguousarray(a["vis16"], np.uint8),
              "thickness": np.ascontiguousarray(a["thickness"], np.float32)}
    arrays.update(ss.arrays("ss"))
    arrays.update(bl.arrays("bl"))
    meta = {"phase_terms": int(factors.terms), "phase_error": float(factors.relative_error),
            "phase_singular_values": [float(x) for x in factors.singular_values],
            "phase_splits_group": bool(factors.splits_degenerate_group),
            "g": material.g, "eta": material.eta, "single_samples": params.single_samples,
            "single_terms": params.single_terms, "baseline_terms": bl_terms, "bits": params.bits,
            "size": 6 * params.resolution ** 2, "albedo": albedo,
            "sigma_s": [float(x) for x in material.sigma_s], "sigma_t": [float(x) for x in material.sigma_t],
            "vertices": int(len(mesh.vertices)), "vertex_visibility_key": vis.key,
            "colour_factored": bool(colour.get("colour_factored", False)),
            "colour_fit_error": colour.get("colour_fit_error"),
            "material": material.to_dict(), "params": params.single_key_dict(),
            "description": describe(mesh, material, params)}
    return arrays, meta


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
         progress: Progress | None = None) -> BakeResult:
    """Bake (or fetch from the cache) the transport of ``mesh_spec``.

    Multiple scattering always; single scattering and the baseline unless
    ``params.single`` is False.
    mesh_spec : bundled mesh name or file path; unit_mm : mm per mesh unit
    store     : cache.store.CacheStore (default location when None)
    The loader's remarks (open mesh, glTF units) go to ``progress.message`` as
    ``note: ...`` lines.  A cache folder that is not a folder, or (when anything is to be
    built) not writable, is a CacheError before any work.
    """
    from translume.cache.store import CacheStore

    from .mesh import load_mesh

    t_start = time.perf_counter()
    progress = progress or NullProgress()
    store = store or CacheStore()
    store.check_folder()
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
    if entry is None:
        entry = _bake_multiple(mesh, gid, unit, material, params, store, force, clock, tkey, mesh_spec)
    else:
        for name, st in entry.meta["stages"].items():
            if name != "mesh":
                clock.stages[name] = dict(st, reused=True)
    if skey is not None and sentry is None:
        sentry = _bake_single(mesh, gid, unit, material, params, store, force, clock, skey)
    elif sentry is not None:
        for name, st in sentry.meta["stages"].items():
            clock.stages[name] = dict(st, reused=True)
    m = entry.meta
    return BakeResult(str(entry.path), False, time.perf_counter() - t_start, clock.stages,
                      m["vertices"], m["triangles"], m["samples"],
                      entry.nbytes + (sentry.nbytes if sentry is not None else 0), entry, single=sentry,
                      size_mm=size, mesh_notes=remarks)


def _reuse_stages(clock: _Clock, entry, skip: tuple[str, ...] = ()) -> None:
    """Record the stages of an entry another process built while this one waited."""
    for name, st in entry.meta.get("stages", {}).items():
        if name not in skip:
            clock.stages[name] = dict(st, reused=True)


def _bake_single(mesh, mesh_id: bytes, unit: float, material: Material, params: BakeParams, store,
                 force: bool, clock: _Clock, skey: str):
    """Build (reusing the vertex-visibility entry when cached) and save the single stage,
    under the single key's lock (a concurrent identical bake waits and gets a hit)."""
    vkey = vertex_visibility_key(mesh_id, unit, params)
    mark = set(clock.stages)

    def build_vis():
        return build_vertex_visibility(mesh, params, clock)

    def build():
        vis, hit = store.get_or_build(VERTEX_VIS_STAGE, vkey, build_vis, force=force)
        if hit:
            for name in ("thickness", "vertex-visibility"):
                clock.reused(name)
        if len(vis.arrays["thickness"]) != len(mesh.vertices) or \
                vis.arrays["vis16"].shape != (len(mesh.vertices), 192):
            # a foreign or inconsistent entry under this key: report it and rebuild, never use it
            clock.progress.message(f"cache entry {VERTEX_VIS_STAGE}/{vkey[:16]} does not match the mesh "
                                   f"({len(vis.arrays['thickness'])} vertices, the mesh {len(mesh.vertices)}); "
                                   "rebuilding it")
            vis, _ = store.get_or_build(VERTEX_VIS_STAGE, vkey, build_vis, force=True)
        arrays, meta = build_single(mesh, material, params, vis, clock)
        meta["stages"] = {k: v for k, v in clock.stages.items() if k not in mark}
        return arrays, meta

    sentry, hit = store.get_or_build(SINGLE_STAGE, skey, build, compress={"ss_index", "bl_index"}, force=force)
    if hit:
        _reuse_stages(clock, sentry)
    return sentry


def _bake_multiple(mesh, mesh_id: bytes, unit: float, material: Material, params: BakeParams, store,
                   force: bool, clock: _Clock, tkey: str, where: str | None = None):
    """The multiple-scattering stages (irradiance, transport) under their keys' locks;
    returns the transport entry.  The irradiance key names its spacing exactly: an entry
    is a pure function of its key, whatever else the cache holds."""
    from translume.cache.store import make_key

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
        arrays, meta = build_irradiance(mesh, material, params, spacing, clock)
        meta["group"] = group
        return arrays, meta

    def build():
        if coarsened:
            radius = float(1.0 / np.max(material.sigma_tr))  # narrowest channel's diffusion radius
            progress.message(f"sample spacing coarsened from {requested:.4g} mm to {spacing:.4g} mm "
                             f"to stay within {params.max_samples} samples (raise --max-samples); quality drops: "
                             f"the narrowest diffusion radius 1/sigma_tr = {radius:.3g} mm now spans "
                             f"{radius / spacing:.2g} sample spacings instead of {radius / requested:.2g}, and the "
                             "multiple scattering turns blotchy (see 'Coarse sampling' in docs/BENCHMARKS.md)")
        irr, hit = store.get_or_build(IRRADIANCE_STAGE, ikey, build_irr, compress={"e_index"}, force=force)
        if hit:
            for name in ("sampling", "visibility", "irradiance"):
                clock.reused(name)
        arrays, meta = _integrate(mesh, material, params, irr, clock)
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


def _integrate(mesh, material: Material, params: BakeParams, irr, clock: _Clock) -> tuple[dict, dict]:
    from .profiles import total_reflectance

    integ = clock.run("octree", None, integrator, mesh, material, params.profile, params.node_terms,
                      params.epsilon, irr)
    tree, pp, v_mm, size = integ.tree, integ.params, integ.vertices, integ.size

    adaptive = params.allocation == "adaptive"
    candidates = min(size, 2 * params.terms) if adaptive else params.terms

    def integrate(chunk: int = 16384):
        parts = []
        for lo in range(0, len(v_mm), chunk):  # chunks only for progress; the kernel is parallel inside
            hi = min(len(v_mm), lo + chunk)
            parts.append(integ.evaluate(slice(lo, hi), candidates))
            clock.progress.advance(hi - lo)
        return tuple(np.concatenate([p[i] for p in parts]) for i in range(4))

    count, idx, val, visited = clock.run("integration", len(v_mm), integrate)
    clock.stages["integration"]["nodes_per_vertex"] = round(float(visited.mean()), 2)

    def compress():
        from .transport import allocate_terms

        if adaptive:
            keep = allocate_terms(count, val, params.terms, params.terms // 4)
        else:
            keep = np.arange(idx.shape[1])[None, :] < count[:, None]
        vals = np.where(keep[:, :, None], val, np.float32(0.0))
        # entries beyond count are zero and quantise to zero, so the packer drops them
        from .transport_kernels import pack_sparse_parallel

        return pack_sparse_parallel(idx, vals, params.bits, size, _offset_seed(params, 1))

    td = clock.run("compress", None, compress)
    arrays = {"vertices": mesh.vertices.astype(np.float32), "normals": mesh.vertex_normals.astype(np.float32),
              "triangles": mesh.triangles.astype(np.int32)}
    arrays.update(td.arrays("td"))
    meta = {"size": size, "bits": params.bits, "wavelet": params.wavelet, "octree_nodes": tree.nodes,
            "total_reflectance": [float(x) for x in total_reflectance(pp)]}
    return arrays, meta
