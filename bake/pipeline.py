"""The bake: mesh -> samples -> visibility -> irradiance transport -> octree -> per-vertex T_d.

Two cache stages (DESIGN.md section 6):

* ``irradiance``: Poisson samples and their compressed irradiance transport
  vectors; depends on geometry, spacing, cube resolution, eta, terms, bits,
  shadows and seed - not on the scattering coefficients, so a material change
  reuses it.  A cached entry of the same geometry with a finer spacing (at
  most 2x finer) is also accepted.
* ``transport``: the per-vertex multiple-scattering vectors for one material.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import asdict, dataclass, field

import numpy as np

from .material import Material
from .progress import NullProgress, Progress

#: Bumped whenever the numbers a bake produces change meaning.
BAKE_VERSION = 1
IRRADIANCE_STAGE = "irradiance"
TRANSPORT_STAGE = "transport"


@dataclass(frozen=True)
class BakeParams:
    """Everything besides mesh and material that determines a bake.

    resolution : cube face size R of the lighting basis (6 R^2 texels)
    terms      : Haar coefficients kept per sample and per vertex
    bits       : quantisation bits (6, 7 or 8)
    epsilon    : hierarchy solid-angle criterion (sr); 0 = exact sum over samples
    node_terms : Haar coefficients kept per octree node
    profile    : diffusion profile name (bake.profiles.PROFILE_NAMES)
    spacing_mm : Poisson-disk spacing (mm); None = smallest reduced mean free path
    max_samples: cap on the sample count (coarsens the spacing, with a warning)
    shadows    : False bakes unshadowed transport (V = 1)
    seed       : dither seed
    visibility : backend name (auto|gl|embree); not part of the cache key
    """

    resolution: int = 32
    terms: int = 128
    bits: int = 8
    epsilon: float = 0.2
    node_terms: int = 128
    profile: str = "dipole"
    spacing_mm: float | None = None
    max_samples: int = 40000
    shadows: bool = True
    seed: int = 0
    visibility: str = "auto"

    def __post_init__(self) -> None:
        r = self.resolution
        if r < 2 or r & (r - 1) or r > 256:
            raise ValueError(f"--resolution must be a power of two in [2, 256], got {r}")
        if not 1 <= self.terms <= 6 * r * r:
            raise ValueError(f"--terms must be in [1, {6 * r * r}], got {self.terms}")
        if self.bits not in (6, 7, 8):
            raise ValueError(f"--bits must be 6, 7 or 8, got {self.bits}")
        if not (self.epsilon >= 0 and np.isfinite(self.epsilon)):
            raise ValueError(f"--epsilon must be >= 0, got {self.epsilon}")
        if self.node_terms < 1:
            raise ValueError("node terms must be >= 1")
        if self.spacing_mm is not None and not (self.spacing_mm > 0 and np.isfinite(self.spacing_mm)):
            raise ValueError(f"--spacing must be a positive number of mm, got {self.spacing_mm}")
        if self.max_samples < 16:
            raise ValueError("--max-samples must be at least 16")
        from .profiles import PROFILE_NAMES

        if self.profile not in PROFILE_NAMES:
            raise ValueError(f"unknown --profile {self.profile!r}; choose one of {', '.join(PROFILE_NAMES)}")

    def key_dict(self) -> dict:
        d = asdict(self)
        d.pop("visibility")
        return d


@dataclass
class BakeResult:
    """What a bake produced (arrays come from the cache entry)."""

    cache_path: str
    cache_hit: bool
    seconds: float
    stages: dict[str, dict] = field(default_factory=dict)
    vertices: int = 0
    triangles: int = 0
    samples: int = 0
    bytes: int = 0
    entry: object = None  # cache.store.Entry of the transport stage
    extra: dict = field(default_factory=dict)

    def report(self) -> dict:
        """The JSON-able summary printed by ``translume bake --json``."""
        out = {"cache_path": self.cache_path, "cache_hit": self.cache_hit,
               "seconds": round(self.seconds, 4), "stages": self.stages,
               "vertices": self.vertices, "triangles": self.triangles,
               "samples": self.samples, "bytes": self.bytes}
        out.update(self.extra)
        return out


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


def default_spacing(material: Material) -> float:
    """Smallest reduced mean free path over the channels (mm)."""
    return float(np.min(material.mean_free_path))


def _geometry_group(mesh_id: bytes, unit_mm: float, material: Material, params: BakeParams) -> str:
    from cache.store import make_key

    return make_key("irradiance-group", BAKE_VERSION, mesh_id, unit_mm, params.resolution,
                    material.eta, params.terms, params.bits, params.shadows, params.seed)


def transport_key(mesh_id: bytes, unit_mm: float, material: Material, params: BakeParams) -> str:
    """Content address of the per-vertex transport (computable without loading the mesh)."""
    from cache.store import make_key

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
        warnings.simplefilter("ignore")  # the cap warning was already issued by the caller
        samples = clock.run("sampling", None, poisson_samples, v_mm, mesh.triangles, spacing_mm,
                            params.max_samples)
    n = len(samples)
    r = params.resolution
    backend = choose_backend(params.visibility)
    diag = float(np.linalg.norm(v_mm.max(0) - v_mm.min(0)))
    offset = 2e-4 * diag
    rng = np.random.default_rng(params.seed)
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
                                         params.bits, rng))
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
            "backend": backend, "offset_mm": offset}
    return arrays, meta


def bake(mesh_spec: str, material: Material, params: BakeParams = BakeParams(), *,
         unit_mm: float | None = None, store=None, force: bool = False,
         progress: Progress | None = None) -> BakeResult:
    """Bake (or fetch from the cache) the multiple-scattering transport of ``mesh_spec``.

    mesh_spec : bundled mesh name or file path; unit_mm : mm per mesh unit
    store     : cache.store.CacheStore (default location when None)
    """
    from cache.store import CacheStore, make_key

    from .mesh import load_mesh, mesh_identity

    t_start = time.perf_counter()
    progress = progress or NullProgress()
    store = store or CacheStore()
    unit = 1.0 if unit_mm is None else float(unit_mm)
    mesh_id = mesh_identity(mesh_spec, unit_mm)
    tkey = transport_key(mesh_id, unit, material, params)
    if not force:
        entry = store.load(TRANSPORT_STAGE, tkey)
        if entry is not None:
            m = entry.meta
            return BakeResult(str(entry.path), True, time.perf_counter() - t_start,
                              {k: dict(v, reused=True) for k, v in m["stages"].items()},
                              m["vertices"], m["triangles"], m["samples"], entry.nbytes, entry)

    clock = _Clock(progress)
    mesh = clock.run("mesh", None, load_mesh, mesh_spec, unit_mm)
    from .sampling import effective_spacing, surface_area

    requested = params.spacing_mm or default_spacing(material)
    area = surface_area(mesh.vertices_mm, mesh.triangles)
    spacing, coarsened = effective_spacing(area, requested, params.max_samples)
    if coarsened:
        progress.message(f"sample spacing coarsened from {requested:.4g} mm to {spacing:.4g} mm "
                         f"to stay within {params.max_samples} samples (raise --max-samples)")
    group = _geometry_group(mesh_id, unit, material, params)
    ikey = make_key(IRRADIANCE_STAGE, group, spacing)
    irr = None
    if not force:
        # A cached finer sampling of the same geometry (at most 2x finer) is also good enough.
        cands = store.find(IRRADIANCE_STAGE, lambda m: m.get("group") == group
                           and 0.5 * spacing <= m.get("spacing_mm", -1) <= spacing)
        if not any(c.key == ikey for c in cands):
            for cand in sorted(cands, key=lambda c: -c.meta["spacing_mm"]):
                irr = store.load(IRRADIANCE_STAGE, cand.key)
                if irr is not None:
                    break

    def build_irr():
        arrays, meta = build_irradiance(mesh, material, params, spacing, clock)
        meta["group"] = group
        return arrays, meta

    hit = irr is not None
    if irr is None:
        irr, hit = store.get_or_build(IRRADIANCE_STAGE, ikey, build_irr, compress={"e_index"}, force=force)
    if hit:
        for name in ("sampling", "visibility", "irradiance"):
            clock.reused(name)

    arrays, meta = _integrate(mesh, material, params, irr, clock)
    meta.update({"stages": clock.stages, "vertices": int(len(mesh.vertices)),
                 "triangles": int(len(mesh.triangles)), "samples": int(irr.meta["samples"]),
                 "irradiance_key": irr.key, "spacing_mm": irr.meta["spacing_mm"],
                 "material": material.to_dict(), "params": params.key_dict(),
                 "mesh": mesh.name, "unit_mm": unit})
    entry = store.save(TRANSPORT_STAGE, tkey, arrays, meta, compress={"td_index"})
    return BakeResult(str(entry.path), False, time.perf_counter() - t_start, clock.stages,
                      meta["vertices"], meta["triangles"], meta["samples"], entry.nbytes, entry)


def _integrate(mesh, material: Material, params: BakeParams, irr, clock: _Clock) -> tuple[dict, dict]:
    from .hierarchy import build_octree, evaluate_hierarchy, profile_table
    from .profiles import evaluate_profile, profile_params, total_reflectance
    from .transport import SparseVectors, pack_sparse

    a = irr.arrays
    sv = SparseVectors.from_arrays(a, "e", irr.meta["bits"], irr.meta["size"])
    values = sv.values().astype(np.float64)
    tree = clock.run("octree", None, build_octree, a["points"], a["areas"], sv.offsets, sv.index,
                     values, sv.size, params.node_terms)
    v_mm = mesh.vertices_mm
    lo = np.minimum(v_mm.min(0), a["points"].min(0))
    hi = np.maximum(v_mm.max(0), a["points"].max(0))
    r_max = 1.01 * float(np.linalg.norm(hi - lo)) + 1e-9
    pp = profile_params(material, params.profile)
    table = profile_table(lambda r: evaluate_profile(pp, r), r_max)

    def integrate():
        return evaluate_hierarchy(tree, v_mm, a["points"], a["areas"], sv.offsets, sv.index, values,
                                  sv.size, table, r_max, params.epsilon, params.terms,
                                  margin=float(irr.meta["spacing_mm"]))

    count, idx, val, visited = clock.run("integration", len(v_mm), integrate)
    clock.stages["integration"]["nodes_per_vertex"] = round(float(visited.mean()), 2)
    rng = np.random.default_rng(params.seed + 1)

    def compress():
        keep = np.arange(idx.shape[1])[None, :] < count[:, None]
        vals = np.where(keep[:, :, None], val, 0.0)
        # entries beyond count are zero and quantise to zero, so pack_sparse drops them
        return pack_sparse(idx, vals, params.bits, sv.size, rng)

    td = clock.run("compress", None, compress)
    arrays = {"vertices": mesh.vertices.astype(np.float32), "normals": mesh.vertex_normals.astype(np.float32),
              "triangles": mesh.triangles.astype(np.int32)}
    arrays.update(td.arrays("td"))
    meta = {"size": sv.size, "bits": params.bits, "octree_nodes": tree.nodes,
            "total_reflectance": [float(x) for x in total_reflectance(pp)]}
    return arrays, meta
