"""The bake's work in chunks: the functions one task runs, the exact global steps between
them, and the chunk sizes a memory limit allows (docs/design.md section 7, scale).

Every stage that scales with the vertices runs over vertex chunks, every stage that
scales with the samples over sample chunks, and each chunk's output goes straight into
the entry's spill files (``cache.stream.StreamWriter``).  Chunking never changes a
number: every per-vertex (per-sample) result depends on that vertex (sample) alone, the
dither counters are shifted by the chunk's first row, and the two steps that need the
whole mesh are made exact over chunks:

* the adaptive allocation's global threshold (``bake.transport.allocate_terms``): the
  energies are non-negative float32, whose bit patterns order like the numbers, so the
  threshold is found exactly by two histogram passes (the high 16 bits, then the low 16
  bits inside the selected bin), and its ties are taken in row-major order by counting
  the ties of the earlier chunks;
* the single stage's colour decision (``bake.single.single_transport``): the per-part
  fit residuals are summed in the part order of the whole-mesh pass (parts of
  :data:`SINGLE_PART` vertices, so vertex chunks are multiples of it).

Tasks take a *job* (the shared inputs: mesh, integrator, material, parameters; sent to
workers once) and a chunk ``(lo, hi)``; ``bake.distributed`` runs them in this process or
on a Dask cluster.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

#: Vertices per part of bake.single.single_transport (its ``chunk`` default): a single
#: vertex chunk is a whole number of parts, so the per-part dither seeds and the order of
#: the colour-fit sums are those of the whole-mesh pass.  1024 since bake version 20 (8192
#: before): a 10k-vertex mesh had two parts of 8192 and 1890 vertices, and one of two
#: workers did four fifths of the stage; a part's kernel output (single_part_bytes) is 64
#: MB at the defaults, not 512.
SINGLE_PART = 1024
#: Samples per visibility/irradiance chunk (the whole-mesh pass used the same).
SAMPLE_CHUNK = 2048
#: Bytes per vertex of one integration/compression chunk, per candidate coefficient:
#: index int32 + RGB float32 values, the zeroed copy, energies, masks, the codes.
BYTES_PER_CANDIDATE = 44
#: Bytes per vertex of a vertex-visibility / single chunk (the packed results; the kernels
#: work on parts of SINGLE_PART vertices, the rays in batches of bake.vis_embree.RAY_BATCH).
BYTES_PER_VERTEX_SINGLE = 4 * 1024


def single_part_bytes(single_terms: int = 32, baseline_terms: int = 128, phase_terms: int = 9,
                      allocation: str = "adaptive") -> int:
    """Bytes of one single-scattering part's kernel output (``bake.single_kernels.single_kernel``
    sizes it for the allocation's largest counts, bake.single.single_allocation: at the
    defaults 256 single terms (8 x 32, bake version 19) of 3K float64 values at K = 9 and 512
    baseline terms per vertex,
    with their indices): a fixed cost of the single stage, not of its chunk size.  K is the
    bake's ``--phase-terms``, the most the phase stage keeps."""
    from .single import single_allocation

    most = single_allocation(single_terms, allocation)[0]  # clamped to the 6 x 16 x 16 texels there
    bmost = single_allocation(baseline_terms, allocation, baseline=True)[0]
    return SINGLE_PART * (most * (4 + 8 * 3 * int(phase_terms)) + bmost * (4 + 8))


#: Largest chunks: beyond them a chunk is no faster (the kernels are parallel inside far
#: smaller blocks), only bigger.
MAX_VERTEX_CHUNK = 65536
#: A vertex stage runs in at least this many chunks (of at least 1024 vertices): progress steps.
PROGRESS_STEPS = 8
MAX_SINGLE_CHUNK = 16 * 8192
#: Bytes the process needs besides the chunks (interpreter, numba, Open3D, the samples).
BASE_BYTES = 700 << 20
#: Bytes per mesh vertex that stay whole (positions, normals, triangles, Embree's BVH).
BYTES_PER_MESH_VERTEX = 400
#: Fraction of the physical memory the bake uses by default.
DEFAULT_MEMORY_FRACTION = 0.5
_HI = 1 << 16


def physical_memory() -> int:
    """Bytes of RAM of this machine."""
    return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))


def default_memory_limit() -> int:
    return int(DEFAULT_MEMORY_FRACTION * physical_memory())


def parse_memory(text: str) -> int:
    """``"4G"``, ``"512M"``, ``"2.5GB"``, ``"30%"`` (of RAM) or a byte count -> bytes."""
    s = str(text).strip().upper().removesuffix("B").removesuffix("I")
    mult = {"K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}
    try:
        if s.endswith("%"):
            value = float(s[:-1]) / 100 * physical_memory()
        elif s and s[-1] in mult:
            value = float(s[:-1]) * mult[s[-1]]
        else:
            value = float(s)
    except ValueError:
        raise ValueError(f"--memory-limit must be a size such as 4G, 512M or 50%, got {text!r}") from None
    if not np.isfinite(value) or value < (256 << 20):
        raise ValueError(f"--memory-limit must be at least 256M, got {text!r}")
    return int(value)


@dataclass(frozen=True)
class ChunkPlan:
    """Chunk sizes chosen for a memory limit (reported by ``bake --json`` as ``chunks``)."""

    memory_limit: int
    vertex_chunk: int       # integration and compression
    single_chunk: int       # single scattering and baseline (whole parts); thickness and vertex visibility too in one process
    sample_chunk: int       # visibility and irradiance
    workers: int = 1
    #: thickness and vertex visibility (0: ``single_chunk``); per-vertex results, so not
    #: whole single parts: a cluster splits them evenly over its workers
    visibility_chunk: int = 0

    def __post_init__(self) -> None:
        for name in ("vertex_chunk", "single_chunk", "sample_chunk"):
            if getattr(self, name) < 1:
                raise ValueError(f"a chunk plan's {name} must be at least 1, got {getattr(self, name)}")
        if self.single_chunk % SINGLE_PART:
            # single scattering's dither seeds and colour sums are per part: a chunk that
            # splits a part would change the entry
            raise ValueError(f"a chunk plan's single_chunk must be a multiple of {SINGLE_PART} vertices, "
                             f"got {self.single_chunk}")
        if self.visibility_chunk < 0 or self.workers < 1:
            raise ValueError(f"a chunk plan needs visibility_chunk >= 0 and workers >= 1, got "
                             f"{self.visibility_chunk} and {self.workers}")

    @property
    def vertex_visibility_chunk(self) -> int:
        return self.visibility_chunk or self.single_chunk

    def report(self) -> dict:
        return {"memory_limit": self.memory_limit, "vertex_chunk": self.vertex_chunk,
                "single_chunk": self.single_chunk, "visibility_chunk": self.vertex_visibility_chunk,
                "sample_chunk": self.sample_chunk, "workers": self.workers}


def plan_chunks(memory_limit: int, vertices: int, candidates: int, workers: int = 1,
                single_bytes: int | None = None) -> ChunkPlan:
    """Largest chunks whose working set fits ``memory_limit`` bytes per process, after the
    mesh and a fixed base; at least 1024 vertices (and one single part).  single_bytes: one
    single part's kernel output (:func:`single_part_bytes` of the bake's settings; None: of the
    defaults)."""
    free = memory_limit - BASE_BYTES - BYTES_PER_MESH_VERTEX * vertices
    free = max(free, 64 << 20)
    per = BYTES_PER_CANDIDATE * max(1, candidates)
    vchunk = int(max(1024, min(free // per, MAX_VERTEX_CHUNK)))
    # several tasks per worker keep a cluster busy (and bound the work a lost worker costs);
    # in one process, at least PROGRESS_STEPS chunks let the progress move within the stage
    vchunk = min(vchunk, max(1024, -(-vertices // PROGRESS_STEPS)))
    if workers > 1:
        vchunk = min(vchunk, max(1024, -(-vertices // (4 * workers))))
    sfree = max(free - int(single_part_bytes() if single_bytes is None else single_bytes), 64 << 20)
    schunk = int(max(SINGLE_PART, min(sfree // BYTES_PER_VERTEX_SINGLE, MAX_SINGLE_CHUNK) // SINGLE_PART * SINGLE_PART))
    vis = schunk
    if workers > 1:
        # whole parts, rounded down: at least 4 chunks per worker, so that the last round
        # leaves a worker idle for at most a small part of the stage
        schunk = min(schunk, max(SINGLE_PART, vertices // (4 * workers * SINGLE_PART) * SINGLE_PART))
        # vertex visibility has no parts: a multiple of the workers, at least 4 each, none
        # larger than a single chunk
        k = max(4 * workers, -(-vertices // schunk))
        k = -(-k // workers) * workers
        vis = min(schunk, max(256, -(-vertices // k)))
    return ChunkPlan(int(memory_limit), vchunk, schunk, SAMPLE_CHUNK, workers, vis)


def spans(n: int, chunk: int) -> list[tuple[int, int]]:
    return [(lo, min(n, lo + chunk)) for lo in range(0, max(n, 1), chunk)] if n else []


# --- irradiance (sample chunks) ------------------------------------------------------------------

@dataclass(frozen=True)
class IrradianceJob:
    vertices_mm: np.ndarray
    triangles: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    resolution: int
    offset: float
    backend: str
    shadows: bool
    eta: float
    terms: int
    bits: int
    wavelet: str
    seed: int | None  # dither seed (None: no dither)


def irradiance_chunk(job: IrradianceJob, span: tuple[int, int]):
    """(visibility seconds, irradiance seconds, SparseVectors) of samples ``lo:hi``; the
    dither stream is the whole-mesh pass's, advanced to this chunk's first draw."""
    import time

    from .transport_kernels import compress_visibility
    from .visibility import compute_visibility

    lo, hi = span
    r = job.resolution
    t0 = time.perf_counter()
    if job.shadows and job.backend == "embree":  # embree_visibility's rays, on this process's one scene
        o, n = job.points[lo:hi], job.normals[lo:hi]
        vis = embree_scene(job.vertices_mm, job.triangles).hemisphere_visibility(
            o + job.offset * n, n, r)[0].reshape(hi - lo, 6, r, r)
    elif job.shadows:
        vis = compute_visibility(job.vertices_mm, job.triangles, job.points[lo:hi], job.normals[lo:hi],
                                 r, job.offset, job.backend)
    else:
        vis = np.ones((hi - lo, 6, r, r), dtype=bool)
    t1 = time.perf_counter()
    rng = None
    if job.seed is not None:
        bitgen = np.random.default_rng(job.seed).bit_generator
        bitgen.advance(lo * min(job.terms, 6 * r * r))  # one 64-bit draw per dither value
        rng = np.random.Generator(bitgen)
    sv = compress_visibility(vis, job.normals[lo:hi], job.eta, job.terms, job.bits, rng, job.wavelet)
    return t1 - t0, time.perf_counter() - t1, sv


# --- transport (vertex chunks) -------------------------------------------------------------------

@dataclass(frozen=True)
class TransportJob:
    integrator: object  # bake.hierarchy.Integrator
    candidates: int
    adaptive: bool
    terms: int
    bits: int
    seed: int | None  # dither seed of the packing (None: no dither)


@dataclass(frozen=True)
class Candidates:
    """One vertex chunk's integration: count (n,), idx (n, k) int32, val (n, k, C) float32."""

    lo: int
    count: np.ndarray
    idx: np.ndarray
    val: np.ndarray
    visited: float  # sum of visited nodes
    seconds: float

    def __sizeof__(self) -> int:  # a Dask worker's memory manager counts (and spills) kept results by this
        return object.__sizeof__(self) + self.count.nbytes + self.idx.nbytes + self.val.nbytes


def integrate_chunk(job: TransportJob, span: tuple[int, int]) -> Candidates:
    import time

    lo, hi = span
    t0 = time.perf_counter()
    count, idx, val, visited = job.integrator.evaluate(slice(lo, hi), job.candidates)
    return Candidates(lo, count, idx, val, float(np.sum(visited, dtype=np.float64)), time.perf_counter() - t0)


def _energies(job: TransportJob, c: Candidates):
    """(valid, forced, rest) of ``allocate_terms`` for one chunk: the same expressions, row by row."""
    v = c.val
    e = (v * v if v.ndim == 2 else np.einsum("nkc,nkc->nk", v, v)).astype(np.float32)
    _, k = e.shape
    valid = np.arange(k)[None, :] < np.asarray(c.count)[:, None]
    e = np.where(valid, e, np.float32(-1.0))
    min_terms = job.terms // 4
    if min_terms <= 0:
        forced = np.zeros_like(valid)
    elif min_terms >= k:
        forced = valid
    else:
        row_thr = -np.partition(-e, min_terms - 1, axis=1)[:, min_terms - 1]
        forced = valid & (e >= np.maximum(row_thr, 0.0)[:, None])
    rest = np.where(valid & ~forced, e, np.float32(-1.0))
    return valid, forced, rest


def candidate_stats(job: TransportJob, c: Candidates) -> dict:
    """Pass 1 of the exact threshold: forced and available counts, histogram of the high
    16 bits of the available energies."""
    _, forced, rest = _energies(job, c)
    avail = rest[rest >= 0]
    hist = np.bincount(avail.view(np.uint32) >> 16, minlength=_HI).astype(np.int64)
    return {"rows": len(c.count), "forced": int(forced.sum()), "avail": int(avail.size), "hist": hist,
            "visited": c.visited, "seconds": c.seconds}


def candidate_low_hist(job: TransportJob, c: Candidates, high: int) -> np.ndarray:
    """Pass 2: histogram of the low 16 bits of the available energies in bin ``high``."""
    _, _, rest = _energies(job, c)
    bits = rest[rest >= 0].view(np.uint32)
    return np.bincount(bits[(bits >> 16) == high] & 0xFFFF, minlength=_HI).astype(np.int64)


@dataclass(frozen=True)
class Selection:
    """The global outcome of the allocation: ``mode`` "valid", "forced" or "threshold"
    (keep forced, energies above ``thr``, and the first ``short`` ties in row-major order,
    of which ``ties_before`` lie in earlier chunks)."""

    mode: str
    thr: float = 0.0
    ties_before: int = 0
    short: int = 0


def select_threshold(stats: list[dict], low_hist, terms: int):
    """From the pass-1 stats of every chunk (in order): either a final Selection, or the
    high bin whose low histograms are needed (``low_hist(high) -> list per chunk``)."""
    n = sum(s["rows"] for s in stats)
    forced = sum(s["forced"] for s in stats)
    avail = sum(s["avail"] for s in stats)
    budget = max(0, n * terms - forced)
    if budget >= avail:
        return [Selection("valid")] * len(stats)
    if budget == 0:
        return [Selection("forced")] * len(stats)
    hist = np.sum([s["hist"] for s in stats], axis=0)
    above = np.cumsum(hist[::-1])[::-1]  # above[b] = available energies in bins >= b
    high = int(np.flatnonzero(above >= budget)[-1])
    need = budget - (int(above[high + 1]) if high + 1 < _HI else 0)  # rank inside the bin, from the top
    lows = low_hist(high)
    low = np.sum(lows, axis=0)
    above_low = np.cumsum(low[::-1])[::-1]
    lo_bin = int(np.flatnonzero(above_low >= need)[-1])
    thr_bits = np.uint32((high << 16) | lo_bin)
    thr = float(thr_bits.view(np.float32))
    greater = budget - need + (int(above_low[lo_bin + 1]) if lo_bin + 1 < _HI else 0)
    short = budget - greater
    out, before = [], 0
    for h in lows:
        out.append(Selection("threshold", thr, before, short))
        before += int(h[lo_bin])
    return out


def pack_chunk(job: TransportJob, c: Candidates, sel: Selection | None):
    """Pass 3: the chunk's kept coefficients, quantised (``pack_sparse_parallel`` with the
    dither counters of the chunk's rows in the whole-mesh pass)."""
    from .transport_kernels import pack_sparse_parallel

    idx, val = c.idx, c.val
    keep = keep_mask(job, c, sel)
    vals = np.where(keep[:, :, None], val, np.float32(0.0)) if val.ndim == 3 else np.where(keep, val, 0)
    return pack_sparse_parallel(idx, vals, job.bits, job.integrator.size, shifted_seed(job.seed, c.lo, val))


def keep_mask(job: TransportJob, c: Candidates, sel: Selection | None) -> np.ndarray:
    """The chunk's rows of the keep mask of ``allocate_terms`` over the whole mesh (or of
    the fixed allocation: the first ``count`` candidates)."""
    if not job.adaptive:
        keep = np.arange(c.idx.shape[1])[None, :] < c.count[:, None]
    else:
        valid, forced, rest = _energies(job, c)
        if sel.mode == "valid":
            keep = valid
        elif sel.mode == "forced":
            keep = forced
        else:
            thr = np.float32(sel.thr)
            keep = forced | (rest > thr)
            take = sel.short - sel.ties_before
            if take > 0:
                ties = np.flatnonzero((rest == thr).ravel())[:take]
                keep.ravel()[ties] = True
    return keep


def shifted_seed(seed: int | None, lo: int, val: np.ndarray) -> int | None:
    """The seed under which ``_pack_rows``'s counter of local row r equals the whole pass's
    counter of row lo + r (its hash adds (counter + 1) times a constant, mod 2^64)."""
    if seed is None:
        return None
    k = val.shape[1]
    c = val.shape[2] if val.ndim == 3 else 1
    return (int(seed) + lo * k * c * 0x9E3779B97F4A7C15) % (1 << 64)


# --- vertex visibility, thickness and single scattering (vertex chunks) -----------------------------

@dataclass(frozen=True)
class VertexJob:
    vertices_mm: np.ndarray
    triangles: np.ndarray
    normals: np.ndarray
    offset: float
    cap: float
    backend: str
    shadows: bool


def vertex_chunk(job: VertexJob, span: tuple[int, int]):
    """(thickness seconds, visibility seconds, thickness (n,) float32, vis16 (n, 192), the edge
    refinement (offsets (n + 1,) int64 from 0, texels uint16, bits uint8:
    ``bake.vis_embree.EmbreeScene.refine_edges``), rays)."""
    import time

    from .single import SINGLE_RESOLUTION, empty_refinement, vertex_thickness, vertex_visibility

    lo, hi = span
    p = np.asarray(job.vertices_mm[lo:hi], dtype=np.float64)
    n = np.asarray(job.normals[lo:hi], dtype=np.float64)
    t0 = time.perf_counter()
    if len(p) == 0:
        return 0.0, 0.0, np.zeros(0, np.float32), np.zeros((0, 192), np.uint8), empty_refinement(0), 0
    # vertex_thickness and vertex_visibility's Embree path, on this process's one scene
    scene = embree_scene(job.vertices_mm, job.triangles)
    thick = vertex_thickness(job.vertices_mm, job.triangles, p, n, job.offset, job.cap, scene=scene)
    t1 = time.perf_counter()
    if job.shadows and job.backend == "embree":
        vis16, nr = scene.hemisphere_visibility(p + job.offset * n, n, SINGLE_RESOLUTION, packed=True)
    else:
        vis16, nr = vertex_visibility(job.vertices_mm, job.triangles, p, n, job.offset, job.backend, job.shadows)
    if job.shadows:  # the sub-rays are Embree's whichever backend traced the centres (the scene is here)
        *sub, nr2 = scene.refine_edges(p + job.offset * n, n, vis16, SINGLE_RESOLUTION)
        nr += nr2
    else:
        sub = empty_refinement(len(p))
    return t1 - t0, time.perf_counter() - t1, thick, vis16, tuple(sub), int(nr)


_SCENE: list = []  # [(vertices, triangles, EmbreeScene)]: the last mesh's scene in this process


def embree_scene(vertices, triangles):
    """The Embree scene of this mesh, built once per process (a 1.2M-vertex torus takes
    seconds to build, and every chunk of every ray-casting stage needs it)."""
    from .vis_embree import EmbreeScene

    if _SCENE and _SCENE[0][0] is vertices and _SCENE[0][1] is triangles:
        return _SCENE[0][2]
    _SCENE.clear()
    scene = EmbreeScene(vertices, triangles, "single scattering")
    _SCENE.append((vertices, triangles, scene))
    return scene


@dataclass(frozen=True)
class SingleJob:
    normals: np.ndarray
    material: object
    factors: object
    samples: int
    terms: int
    bl_terms: int
    bits: int
    seed: int | None
    basis_resolution: int
    allocation: str = "fixed"  # of the single-scattering terms: bake.single.single_allocation


#: The open-sky split of the bake's single scattering and baseline (bake.single_kernels.single_kernel's
#: ``split``: 1 per vertex where it loses less in the cut, the default; 0 off, for tests of
#: what it fixes).
OPEN_SKY_SPLIT = 1


def _single_parts(job: SingleJob, vis, thickness: np.ndarray, lo: int, hi: int):
    """single_kernel over the SINGLE_PART parts of vertices lo:hi (lo a multiple of the part);
    ``vis``: (vis16 (n, 192), refinement offsets (n + 1,), texels, bits) of those vertices."""
    from .single import kernel_inputs, refinement_rows, single_allocation, stored_rule
    from .single_kernels import DEPTH_TABLE_NODES, single_kernel

    vis16, sub_off, sub_tex, sub_bits = vis
    nrm, args = kernel_inputs(job.material, job.factors, job.samples, job.normals[lo:hi])
    dmm = np.ascontiguousarray(thickness, dtype=np.float64)
    most, fewest, tol = single_allocation(job.terms, job.allocation)
    bmost, bfewest, btol = single_allocation(job.bl_terms, job.allocation, baseline=True)
    for a in range(0, hi - lo, SINGLE_PART):
        b = min(hi - lo, a + SINGLE_PART)
        part = (lo + a) // SINGLE_PART
        so, st, sb = refinement_rows(sub_off, sub_tex, sub_bits, a, b)
        out = single_kernel(np.ascontiguousarray(vis16[a:b]), so, st, sb, nrm[a:b], dmm[a:b], *args,
                            most, bmost, int(job.basis_resolution), DEPTH_TABLE_NODES,
                            OPEN_SKY_SPLIT, fewest, tol, bfewest, btol, *stored_rule(job.allocation))
        yield (None if job.seed is None else int(job.seed) * 7919 + 2 * part), out


def single_chunk(job: SingleJob, vis, thickness: np.ndarray, span: tuple[int, int]):
    """The colour-factored single vectors, the baseline and the per-part fit residuals of
    vertices lo:hi (``vis`` as for :func:`_single_parts`): (seconds, [(res, tot) per part], ss,
    bl, open_sky (hi - lo, 2) uint8: the open-sky split's flags of single scattering and the
    baseline)."""
    import time

    from .transport import concat_sparse
    from .transport import factor_colour, pack_factored
    from .transport_kernels import pack_sparse_parallel

    lo, hi = span
    size = 6 * job.basis_resolution ** 2
    t0 = time.perf_counter()
    fits, ss, bl, sky = [], [], [], []
    for sd, (_, idx, val, _, bidx, bval, so, bo, tk) in _single_parts(job, vis, thickness, lo, hi):
        a, colour, r2, _ = factor_colour(val, val.shape[2] // 3, with_error=True)
        fits.append((r2, tk.sum(axis=0)))  # the fit's error against the transport T's energy
        ss.append(pack_factored(idx, a, colour, job.bits, size, sd))
        bl.append(pack_sparse_parallel(bidx, bval, job.bits, size, None if sd is None else sd + 1))
        sky.append(np.stack([so, bo], axis=1))
    return time.perf_counter() - t0, fits, concat_sparse(ss), concat_sparse(bl), np.concatenate(sky)


def single_rgb_chunk(job: SingleJob, vis, thickness: np.ndarray, span: tuple[int, int]):
    """The second pass of a chromatic medium: RGB codes of vertices lo:hi."""
    from .transport import concat_sparse
    from .transport_kernels import pack_sparse_parallel

    lo, hi = span
    size = 6 * job.basis_resolution ** 2
    return concat_sparse([pack_sparse_parallel(idx, val, job.bits, size, sd)
                          for sd, (_, idx, val, *_) in _single_parts(job, vis, thickness, lo, hi)])


def colour_decision(fits: list[tuple[np.ndarray, np.ndarray]]):
    """(factored, per-channel error) from the per-part residuals, summed in part order."""
    from .single import COLOUR_FIT_TOLERANCE

    res, tot = np.zeros(3), np.zeros(3)
    for r2, t2 in fits:
        res += r2
        tot += t2
    err = np.sqrt(res / np.maximum(tot, 1e-300))
    return bool(err.max() <= COLOUR_FIT_TOLERANCE), err


class SparseSink:
    """Appends row blocks of SparseVectors to a StreamWriter as ``<prefix>_offsets``,
    ``_index``, ``_q``, ``_scale`` (declared at the first block; offsets rebased)."""

    def __init__(self, writer, prefix: str) -> None:
        self.w, self.p = writer, prefix
        self.base = 0
        self.rows = 0
        self.bits = self.size = None
        self.q_shape = None

    def add(self, sv) -> None:
        p = self.p
        if self.bits is None:
            self.bits, self.size, self.q_shape = sv.bits, sv.size, sv.q.shape[1:]
            self.w.declare(f"{p}_offsets", sv.offsets.dtype)
            self.w.declare(f"{p}_index", sv.index.dtype)
            self.w.declare(f"{p}_q", sv.q.dtype, sv.q.shape[1:])
            self.w.declare(f"{p}_scale", sv.scale.dtype, sv.scale.shape[1:])
            self.w.append(f"{p}_offsets", sv.offsets[:1])
        self.w.append(f"{p}_offsets", sv.offsets[1:] + self.base)
        self.w.append(f"{p}_index", sv.index)
        self.w.append(f"{p}_q", sv.q)
        self.w.append(f"{p}_scale", sv.scale)
        self.base += int(sv.offsets[-1])
        self.rows += sv.rows

    @property
    def nnz(self) -> int:
        return self.base


def clear_scenes() -> None:
    """Drop this process's cached Embree scene (the end of a bake in this process)."""
    _SCENE.clear()
