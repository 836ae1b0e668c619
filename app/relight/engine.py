"""Run-time relighting: lighting vector x cached transport -> per-vertex radiance.

Radiance model (DESIGN.md section 3; directions: ``w_o`` unit, from the vertex
toward the eye, ``n`` the unit vertex normal, ``c = max(n . w_o, 0)``):

* multiple  ``L_d = (1/pi) F_t(eta, c) <T_d[v, :, ch], L_ch>``
* single    ``L_1 = F_t(eta, c) sum_k h_k(w_o') <T_k[v, :, ch], L_ch>`` with
  ``w_o'`` the refracted view direction (:func:`refract_view`)
* baseline  ``L_0 = albedo_ch / pi <B[v, :], L_ch>`` (shadowed diffuse PRT, no
  scattering; the paper's Table 1 baseline)
* specular  ``F_r(eta, c) S(r)``, ``r = 2 c n - w_o`` the mirror direction and
  ``S`` the Phong-prefiltered environment (:data:`SPECULAR_EXPONENT`).

``L`` is the lighting vector (6x32x32 = 6144 coefficients, bake.haar layout) of
the cube of texel-average *radiance* in the basis of the group (``Group.basis``:
the orthonormal Haar for single scattering and the baseline, the multiple
scattering's bake basis, Haar or the LeGall 5/3 basis of bake.wavelet, whose lighting
vector is l_i = <B_i, L>); transport
vectors carry the solid angles, so ``<T, L>`` equals the texel-basis sum.  Each
basis keeps its own ``light_terms`` largest lighting coefficients.

Run-time layout (built once by :func:`load_transport`, DESIGN.md section 7).
Every transport *group* (multiple: 3 columns, single: 3K columns ``k*3 + ch``,
baseline: 1 column) keeps one index set per vertex shared by all its columns.
Vertices are cut into blocks of :data:`BLOCK` consecutive vertices; inside a
block the entries are sorted by basis coefficient (a CSC per block), so a
lighting change touches, per block, only the entries of the ``L`` kept
lighting coefficients, reading a 2-byte local vertex index and the int8 values
(square-root code, decoded ``q |q|`` in the kernel); the per-vertex scales are
applied once at the end.  Blocks are processed in
parallel (numba ``prange``), each writing only its own vertices, so nothing
races.  The view-dependent part (:meth:`RelightEngine.shade`) reads only the
``K + 2`` per-vertex products.

:func:`exact_radiance` is the reference: float64, all 6144 lighting
coefficients, the stored (or dense, :meth:`TransportData.from_dense`)
transport without the run-time layout, numpy only.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from numba import njit, prange

from translume.app.keylight import key_light_terms, key_single_shade, split_key_lights, visibility_taps
from translume.app.positivity import project_nonnegative, vertex_areas
from translume.app.lighting import lighting_cube, lighting_vector, prefiltered_cube, top_terms_by_index
from translume.errors import TranslumeError
from translume.bake.haar import coarse_to_fine_index
from translume.bake.wavelet import WAVELETS
from translume.bake.profiles import fresnel_reflectance, fresnel_reflectance_scalar

#: Vertices per block of the run-time layout (local index fits uint16; a multiple of 16).
BLOCK = 2048
#: A (block, coefficient) cell with entries for at least this fraction of the block's
#: vertices is stored dense (all BLOCK vertices, zeros included).
DENSE_FRACTION = 0.25
#: Lighting basis size (6 x 32 x 32).
SIZE = 6144
#: Phong exponent of the glossy specular prefilter (about a 10 degree lobe).
SPECULAR_EXPONENT = 32.0
#: Face resolution of the prefiltered specular cube.
SPECULAR_RESOLUTION = 16
COMPONENTS: tuple[str, ...] = ("multiple", "single", "specular", "baseline")
#: Groups whose key lights (a sun) the engine evaluates exactly (app.keylight).
KEYED_GROUPS = ("single", "baseline")
#: Groups whose products are projected to non-negative values, mean kept (app.positivity).
NONNEGATIVE_GROUPS = ("multiple", "baseline")


class TransportError(TranslumeError):
    """The cached transport is missing something a request needs."""


# ----------------------------------------------------------------------------- layout

@njit(cache=True, parallel=True)
def _block_counts(offsets, index, block, size, counts, dups):
    """counts[b, h] = vertices of block b with an entry on coefficient h; dups[b, h] the
    further entries of a vertex repeating a coefficient (the stored CSR may hold some)."""
    nv = offsets.shape[0] - 1
    for b in prange(counts.shape[0]):
        last = np.full(size, -1, np.int64)
        for v in range(b * block, min(nv, (b + 1) * block)):
            for e in range(offsets[v], offsets[v + 1]):
                h = index[e]
                if last[h] == v:
                    dups[b, h] += 1
                else:
                    last[h] = v
                    counts[b, h] += 1


@njit(cache=True, parallel=True)
def _fill_blocks(offsets, index, q, block, cell, col_ptr, local, sq, dq):
    """Scatter the CSR entries into the dense cells and the per-block sparse columns.

    cell (nb, size) int32 dense cell id or -1; col_ptr (nb, size + 1) global sparse
    offsets; local (ns,) uint16; sq (ns, C); dq (nd, block * C) zero-initialised,
    column-major in a cell (dq[d, j * block + r]).
    Sparse entries of a column keep increasing vertex order; a repeated coefficient
    of a vertex goes to the sparse part (so the products add every stored entry).
    """
    nv = offsets.shape[0] - 1
    nb, size = cell.shape
    C = q.shape[1]
    for b in prange(nb):
        v0 = b * block
        v1 = min(nv, v0 + block)
        fill = col_ptr[b, :size].copy()
        last = np.full(size, -1, np.int64)
        for v in range(v0, v1):
            r = v - v0
            for e in range(offsets[v], offsets[v + 1]):
                h = index[e]
                d = cell[b, h]
                first = last[h] != v
                last[h] = v
                if d >= 0 and first:
                    for j in range(C):
                        dq[d, j * block + r] = q[e, j]
                else:
                    p = fill[h]
                    fill[h] = p + 1
                    local[p] = r
                    for j in range(C):
                        sq[p, j] = q[e, j]


@njit(cache=True, inline="always", fastmath=True)
def _dec(x):
    """Stored code -> value in units of the row scale: q |q| (bake.transport's square-root code)."""
    f = np.float32(x)
    return f * abs(f)


@njit(cache=True, parallel=True, fastmath=True)
def _energy_kernel(offsets, index, q, scale, size, nparts):
    """Per-coefficient sum over vertices and value columns of (q |q| scale)^2 (size,) float64.

    Summed per output column, so a colourless group (the baseline) counts once per
    channel, like the RGB groups.
    """
    nv = offsets.shape[0] - 1
    fac = scale.shape[1] == 3 * q.shape[1]  # colour-factored: code column j // 3 (see Group)
    parts = np.zeros((nparts, size), np.float64)
    for p in prange(nparts):
        for v in range(p * nv // nparts, (p + 1) * nv // nparts):
            for e in range(offsets[v], offsets[v + 1]):
                s = 0.0
                for j in range(scale.shape[1]):
                    x = np.float64(_dec(q[e, j // 3 if fac else j])) * np.float64(scale[v, j])
                    s += x * x
                parts[p, index[e]] += s
    return parts.sum(axis=0)


@njit(cache=True, inline="always", fastmath=True, boundscheck=False)
def _dense_update(accd, x, w, block, co, div):
    # column-major cell x: accd[j * block + i] += x[(j // div) * block + i] * w[j]; div = 1 for a
    # full group (Cq = co), 3 for a colour-factored one (code column j // 3 feeds the three
    # channels of output columns 3k..3k+2).  One output column per pass keeps the stores one
    # contiguous, vectorised stream.
    for j in range(co):
        o = j * block
        xs = (j // div) * block
        wj = w[j]
        for i in range(block):
            accd[o + i] += _dec(x[xs + i]) * wj


@njit(cache=True, inline="always", fastmath=True, boundscheck=False)
def _dense_update4(accd, x0, x1, x2, x3, w, t, block, co, div):
    # four cells at once (one accumulator pass for four cells):
    # accd[j * block + i] += sum_m x_m[(j // div) * block + i] * w[t + m, j]
    for j in range(co):
        o = j * block
        xs = (j // div) * block
        w0, w1, w2, w3 = w[t, j], w[t + 1, j], w[t + 2, j], w[t + 3, j]
        for i in range(block):
            accd[o + i] += ((_dec(x0[xs + i]) * w0 + _dec(x1[xs + i]) * w1)
                            + (_dec(x2[xs + i]) * w2 + _dec(x3[xs + i]) * w3))


@njit(cache=True, inline="always", fastmath=True, boundscheck=False)
def _dense_update8(accd, x0, x1, x2, x3, x4, x5, x6, x7, w, t, block, co, div):
    # eight cells at once: accd[j * block + i] += sum_m x_m[(j // div) * block + i] * w[t + m, j]
    for j in range(co):
        o = j * block
        xs = (j // div) * block
        w0, w1, w2, w3 = w[t, j], w[t + 1, j], w[t + 2, j], w[t + 3, j]
        w4, w5, w6, w7 = w[t + 4, j], w[t + 5, j], w[t + 6, j], w[t + 7, j]
        for i in range(block):
            accd[o + i] += (((_dec(x0[xs + i]) * w0 + _dec(x1[xs + i]) * w1)
                             + (_dec(x2[xs + i]) * w2 + _dec(x3[xs + i]) * w3))
                            + ((_dec(x4[xs + i]) * w4 + _dec(x5[xs + i]) * w5)
                               + (_dec(x6[xs + i]) * w6 + _dec(x7[xs + i]) * w7)))


@njit(cache=True, inline="always", fastmath=True, boundscheck=False)
def _sparse_update(accs, local, sq, e0, e1, w, C):
    for e in range(e0, e1):
        base = np.int64(local[e]) * C
        for j in range(C):
            accs[base + j] += _dec(sq[e, j]) * w[j]


@njit(cache=True, inline="always", fastmath=True, boundscheck=False)
def _sparse_factored(accs, local, sq, e0, e1, w, nsrc):
    # colour-factored group: code column k feeds output columns 3k, 3k + 1, 3k + 2
    co = 3 * nsrc
    for e in range(e0, e1):
        base = np.int64(local[e]) * co
        for k in range(nsrc):
            x = _dec(sq[e, k])
            b = base + 3 * k
            accs[b] += x * w[3 * k]
            accs[b + 1] += x * w[3 * k + 1]
            accs[b + 2] += x * w[3 * k + 2]


@njit(cache=True, parallel=True, fastmath=True, boundscheck=False)
def _relight_kernel(cell, col_ptr, local, sq, dq, scale, keep, lvals, chan, block, out):
    """out[v, j] = scale[v, j] * sum over kept h of dec(q[v, h, src(j)]) * lvals[t, chan[j]], dec(q) = q |q|.

    Per block (in parallel): the dense cells of the kept coefficients are gathered
    first and applied eight (then four, then one) at a time, each a contiguous,
    vectorised multiply-add per column into a column-major accumulator (one
    accumulator pass per eight cells: the block's accumulator, up to 147 KB for
    18 columns, lives in L2); a sparse column a scatter into a
    vertex-major one (accs[local * C + j]); both float32.  sq / dq int8 or float32;
    out (V, Co) float32 and scale (V, Co) with Co == Cq (src(j) = j), or Co == 3 Cq
    (colour-factored group: code column k times each lighting channel, src(j) = j // 3,
    the colour in the scales; a colourless group is the case Cq = 1).
    """
    nv = out.shape[0]
    co = out.shape[1]
    nsrc = sq.shape[1]
    fac = 3 * nsrc == co
    nb = cell.shape[0]
    nk = keep.shape[0]
    for b in prange(nb):
        v0 = b * block
        v1 = min(nv, v0 + block)
        accd = np.zeros(block * co, np.float32)
        accs = np.zeros(block * co, np.float32)
        ids = np.empty(nk, np.int64)      # this block's dense cells among the kept coefficients
        wd = np.empty((nk, co), np.float32)
        nd = 0
        w = np.empty(co, np.float32)
        for t in range(nk):
            h = keep[t]
            for j in range(co):
                w[j] = lvals[t, chan[j]]
            d = cell[b, h]
            if d >= 0:
                ids[nd] = d
                wd[nd, :] = w
                nd += 1
            e0 = col_ptr[b, h]
            e1 = col_ptr[b, h + 1]
            if e1 > e0:
                if fac:
                    _sparse_factored(accs, local, sq, e0, e1, w, nsrc)
                elif co == 18:
                    _sparse_update(accs, local, sq, e0, e1, w, 18)
                elif co == 3:
                    _sparse_update(accs, local, sq, e0, e1, w, 3)
                else:
                    _sparse_update(accs, local, sq, e0, e1, w, co)
        t = 0
        div = 3 if fac else 1
        while t + 8 <= nd:
            _dense_update8(accd, dq[ids[t]], dq[ids[t + 1]], dq[ids[t + 2]], dq[ids[t + 3]], dq[ids[t + 4]],
                           dq[ids[t + 5]], dq[ids[t + 6]], dq[ids[t + 7]], wd, t, block, co, div)
            t += 8
        while t + 4 <= nd:
            _dense_update4(accd, dq[ids[t]], dq[ids[t + 1]], dq[ids[t + 2]], dq[ids[t + 3]], wd, t, block, co, div)
            t += 4
        while t < nd:
            _dense_update(accd, dq[ids[t]], wd[t], block, co, div)
            t += 1
        for i in range(v1 - v0):
            for j in range(co):
                out[v0 + i, j] = (accd[j * block + i] + accs[i * co + j]) * scale[v0 + i, j]


@dataclass
class Group:
    """One transport group in both layouts.

    name : "multiple" | "single" | "baseline"
    offsets (V+1) int64, index (nnz,) uint16/int64 (6144 basis), q (nnz, Cq) int8 or
    float32, scale (V, out_cols) float32: the CSR as stored, value of column j =
    dec(q[:, src(j)]) * scale[v, j] with dec(q) = q |q| (the square-root code) and
    src(j) = j when Cq == out_cols (multiple), j // 3 when out_cols == 3 Cq
    (colour-factored: single, and the colourless baseline with Cq = 1).
    out_cols : 3 (multiple, baseline) or 3K (single).
    basis : "haar" or "cdf53" (bake.wavelet): which lighting vector the products use.
    Run-time layout (per block of :data:`BLOCK` vertices and coefficient h, a *cell*):
    cell (nb, 6144) int32 dense cell id or -1; dq (nd, BLOCK * Cq) the dense cells
    (column-major: dq[d, j * BLOCK + r], zeros where a vertex has no entry); col_ptr (nb, 6145) int64,
    local (ns,) uint16, bq (ns, Cq): the sparse cells as a blocked CSC.
    col_count (6144,) int64 stored entries per coefficient; energy (6144,) float64
    sum over vertices and columns of value^2 (transport-weighted light selection).
    """

    name: str
    offsets: np.ndarray
    index: np.ndarray
    q: np.ndarray
    scale: np.ndarray
    out_cols: int
    basis: str = "haar"
    col_ptr: np.ndarray = field(repr=False, default=None)
    local: np.ndarray = field(repr=False, default=None)
    bq: np.ndarray = field(repr=False, default=None)
    cell: np.ndarray = field(repr=False, default=None)
    dq: np.ndarray = field(repr=False, default=None)
    col_count: np.ndarray = field(repr=False, default=None)
    _energy: np.ndarray = field(repr=False, default=None)
    _dense_per: np.ndarray = field(repr=False, default=None)   # (6144,) dense cells per coefficient
    _sparse_per: np.ndarray = field(repr=False, default=None)  # (6144,) sparse entries per coefficient
    _chan: np.ndarray = field(repr=False, default=None)

    @property
    def nnz(self) -> int:
        return int(self.offsets[-1])

    @property
    def chan(self) -> np.ndarray:
        if self._chan is None:
            self._chan = (np.arange(self.out_cols) % 3).astype(np.int64)
        return self._chan

    @property
    def energy(self) -> np.ndarray:
        if self._energy is None:
            self._energy = _energy_kernel(self.offsets, self.index, self.q, self.scale, SIZE, 8)
        return self._energy

    def build(self) -> "Group":
        nv = len(self.offsets) - 1
        nb = max(1, -(-nv // BLOCK))
        C = self.q.shape[1]
        counts = np.zeros((nb, SIZE), np.int64)
        dups = np.zeros((nb, SIZE), np.int64)
        _block_counts(self.offsets, self.index, BLOCK, SIZE, counts, dups)
        blen = np.minimum(BLOCK, nv - np.arange(nb) * BLOCK)
        dense = (counts > 0) & (counts >= DENSE_FRACTION * blen[:, None])
        cell = np.full((nb, SIZE), -1, np.int32)
        nd = int(dense.sum())
        cell[dense] = np.arange(nd, dtype=np.int32)
        sparse = np.where(dense, 0, counts) + dups
        col_ptr = np.zeros((nb, SIZE + 1), np.int64)
        np.cumsum(sparse, axis=1, out=col_ptr[:, 1:])
        starts = np.zeros(nb, np.int64)
        np.cumsum(col_ptr[:-1, -1], out=starts[1:])
        col_ptr += starts[:, None]
        ns = int(col_ptr[-1, -1])
        self.local = np.empty(ns, np.uint16)
        self.bq = np.empty((ns, C), self.q.dtype)
        self.dq = np.zeros((nd, BLOCK * C), self.q.dtype)
        _fill_blocks(self.offsets, self.index, self.q, BLOCK, cell, col_ptr, self.local, self.bq, self.dq)
        self.cell, self.col_ptr = cell, col_ptr
        self.col_count = (counts + dups).sum(axis=0)
        self._dense_per = dense.sum(axis=0).astype(np.int64)
        self._sparse_per = (col_ptr[:, 1:] - col_ptr[:, :-1]).sum(axis=0)
        return self

    def rows(self) -> np.ndarray:
        return np.repeat(np.arange(len(self.offsets) - 1), np.diff(self.offsets))

    def values(self) -> np.ndarray:
        """Dequantised values (nnz, out_cols) float64."""
        q = self.q.astype(np.float64)
        code = q * np.abs(q)
        if self.factored:
            code = np.repeat(code, 3, axis=1)
        return code * self.scale[self.rows()].astype(np.float64)

    @property
    def factored(self) -> bool:
        return self.scale.shape[1] == 3 * self.q.shape[1]

    def touched(self, keep: np.ndarray) -> tuple[int, int]:
        """(stored entries, bytes read) of a lighting change keeping coefficients ``keep``."""
        n = int(self.col_count[keep].sum())
        nd = int(self._dense_per[keep].sum())
        ns = int(self._sparse_per[keep].sum())
        item = self.bq.dtype.itemsize * self.bq.shape[1]
        nbytes = ns * (2 + item) + nd * BLOCK * item + self.cell.shape[0] * len(keep) * 20 + self.scale.nbytes
        return n, nbytes


def _group(name: str, offsets, index, q, scale, size: int, out_cols: int, basis: str = "haar") -> Group:
    offsets = np.ascontiguousarray(offsets, dtype=np.int64)
    index = np.asarray(index)
    if index.dtype not in (np.uint16, np.int32, np.int64):
        index = index.astype(np.int64)
    q = np.asarray(q)
    if q.ndim == 1:
        q = q[:, None]
    scale = np.asarray(scale, dtype=np.float32)
    if scale.ndim == 1:
        scale = scale[:, None]
    if q.shape[1] == 1 and scale.shape[1] == 1 and out_cols == 3:  # colourless: the factored case Cq = 1
        scale = np.repeat(scale, 3, axis=1)
    if scale.shape[1] != out_cols or q.shape[1] not in (out_cols, out_cols // 3):
        raise TransportError(f"{name} transport has {q.shape[1]} code and {scale.shape[1]} scale columns; "
                             f"expected {out_cols} values per entry")
    if basis not in WAVELETS:
        raise TransportError(f"{name} transport is in an unknown basis {basis!r}; rebake with --force")
    if size == SIZE // 4 and basis == "haar":  # a 6x16x16 basis: coarse levels of the 32 basis, values x 1/2
        index = coarse_to_fine_index(16, 32)[index]
        scale = scale * np.float32(0.5)
    elif size != SIZE:
        hint = " (a 5/3 bake maps onto no other resolution; bake at --resolution 32 or with --wavelet haar)" \
            if basis != "haar" else ""
        raise TransportError(f"{name} transport has basis size {size}; expected {SIZE} (6x32x32){hint}")
    if len(offsets) - 1 != len(scale) or offsets[-1] != len(index) or len(q) != len(index):
        raise TransportError(f"{name} transport arrays are inconsistent")
    return Group(name, offsets, index, np.ascontiguousarray(q), np.ascontiguousarray(scale), out_cols,
                 basis).build()


def _dense_group(name: str, dense: np.ndarray, out_cols: int, basis: str = "haar") -> Group:
    """A group holding every non-zero of dense (V, 6144, C) as float32 with scale 1 (code sign(x) sqrt|x|)."""
    d = np.asarray(dense, dtype=np.float64)
    if d.ndim == 2:
        d = d[:, :, None]
    if not (d.shape[2] == out_cols or (d.shape[2] == 1 and out_cols == 3)):  # full, or colourless
        raise TransportError(f"{name}: dense transport with {d.shape[2]} columns for {out_cols} outputs")
    nz = np.any(d != 0, axis=2)
    counts = nz.sum(axis=1)
    offsets = np.zeros(len(d) + 1, np.int64)
    np.cumsum(counts, out=offsets[1:])
    v, h = np.nonzero(nz)
    x = d[v, h]
    q = (np.sign(x) * np.sqrt(np.abs(x))).astype(np.float32)
    scale = np.ones((len(d), out_cols), np.float32)  # colourless (C = 1): the factored case
    return Group(name, offsets, h.astype(np.int64), q, scale, out_cols, basis).build()


# ----------------------------------------------------------------------------- data

@dataclass
class TransportData:
    """Everything the engine needs from a bake, with the run-time layout built.

    vertices (V, 3) float32 mesh units, normals (V, 3) float32 unit,
    triangles (F, 3) int32; eta relative index; material dict (or None);
    K single-scattering terms (0 without single); albedo (3,) (baseline);
    phase_view (K, 6, R, R) float32 h_k table; groups by name.
    dense: for :meth:`from_dense` data the float64 dense arrays (exact path).
    """

    vertices: np.ndarray
    normals: np.ndarray
    triangles: np.ndarray
    eta: float
    material: dict | None
    groups: dict[str, Group]
    K: int = 0
    phase_view: np.ndarray | None = None
    albedo: np.ndarray | None = None
    dense: dict[str, np.ndarray] | None = None
    name: str = ""
    #: (V, 192) uint8 packed 6x16x16 vertex visibility and (V,) thickness (mm), for the
    #: exact key-light terms (app.keylight); None for data without them
    vis16: np.ndarray | None = None
    thickness: np.ndarray | None = None
    #: single-scattering coefficients (3,) mm^-1 and HG g, with vis16
    sigma_s: np.ndarray | None = None
    sigma_t: np.ndarray | None = None
    g: float = 0.0
    #: (M + 1, 3) factor of the multiple term against the view cosine, c = m / M
    #: (:func:`multiple_view_table`: the first order taken out of the diffusion term
    #: for the profiles that add single scattering without counting it twice); None: 1
    multiple_view: np.ndarray | None = None

    @property
    def has_key_lights(self) -> bool:
        """Whether the engine can take key lights out of the wavelet path (needs vis16)."""
        return self.vis16 is not None and self.thickness is not None and self.sigma_s is not None

    @property
    def has_single(self) -> bool:
        return "single" in self.groups

    @property
    def has_baseline(self) -> bool:
        return "baseline" in self.groups

    @property
    def has_multiple(self) -> bool:
        return "multiple" in self.groups

    def available(self) -> tuple[str, ...]:
        """Components this data can shade."""
        return tuple(c for c in COMPONENTS if c == "specular" or c in self.groups)

    def weights(self, basis: str = "haar") -> np.ndarray:
        """Per-coefficient transport energy summed over the groups in ``basis`` (6144,) float64."""
        return np.sum([g.energy for g in self.groups.values() if g.basis == basis] or [np.zeros(SIZE)], axis=0)

    @property
    def bases(self) -> tuple[str, ...]:
        """The lighting bases the groups use."""
        return tuple(sorted({g.basis for g in self.groups.values()}))

    @classmethod
    def from_dense(cls, vertices, normals, triangles, eta: float, *, multiple=None, single=None,
                   baseline=None, phase_view=None, albedo=None, material: dict | None = None,
                   multiple_basis: str = "haar") -> "TransportData":
        """Unquantised, untruncated data: multiple (V, 6144, 3) in ``multiple_basis``,
        single (V, 6144, 3K) (column k*3 + ch) and baseline (V, 6144) in the Haar basis, float64."""
        groups, dense = {}, {}
        if multiple is not None:
            dense["multiple"] = np.asarray(multiple, np.float64)
            groups["multiple"] = _dense_group("multiple", dense["multiple"], 3, multiple_basis)
        K = 0
        if single is not None:
            dense["single"] = np.asarray(single, np.float64)
            K = dense["single"].shape[2] // 3
            if phase_view is None or len(phase_view) != K:
                raise TransportError("single scattering needs phase_view with K tables")
            groups["single"] = _dense_group("single", dense["single"], 3 * K)
        if baseline is not None:
            dense["baseline"] = np.asarray(baseline, np.float64)
            groups["baseline"] = _dense_group("baseline", dense["baseline"], 3)
        return cls(np.asarray(vertices, np.float32), _unit(normals), np.asarray(triangles, np.int32),
                   float(eta), material, groups, K,
                   None if phase_view is None else np.asarray(phase_view, np.float32),
                   None if albedo is None else np.asarray(albedo, np.float64).reshape(3), dense)


def _unit(n) -> np.ndarray:
    n = np.asarray(n, np.float64)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return (n / np.where(norm > 0, norm, 1.0)).astype(np.float32)


def load_transport(result) -> TransportData:
    """Run-time data from a bake: a ``bake.pipeline.BakeResult`` (``entry`` + optional
    ``single``) or a transport cache ``Entry``.  Builds the blocked layout (numba)."""
    entry = getattr(result, "entry", result)
    single = getattr(result, "single", None)
    if entry is None or not hasattr(entry, "arrays"):
        raise TransportError("no transport entry to load")
    a, m = entry.arrays, entry.meta
    from translume.cache.validate import EntryInvalid, check_arrays

    try:  # the layout kernels run without bounds checks: bounds, offsets, finiteness first
        check_arrays("transport", a, {"size": SIZE, **m}, require=False, claimed_only=False)
        if single is not None:
            check_arrays("single", single.arrays, {"size": m.get("size", SIZE), **single.meta},
                         require=False, claimed_only=False)
    except EntryInvalid as exc:
        raise TransportError(f"unusable bake: {exc.reason}; rebake with --force") from None
    mat = m.get("material") or {}
    eta = float(mat.get("eta", m.get("eta", 1.3)))
    groups = {"multiple": _group("multiple", a["td_offsets"], a["td_index"], a["td_q"], a["td_scale"],
                                 int(m.get("size", SIZE)), 3, str(m.get("wavelet", "haar")))}
    K, view, albedo = 0, None, None
    extra = {}
    if single is not None:
        s, sm = single.arrays, single.meta
        if "vis16" in s and "thickness" in s and "sigma_s" in sm and "sigma_t" in sm:
            extra = {"vis16": np.ascontiguousarray(s["vis16"], np.uint8),
                     "thickness": np.ascontiguousarray(s["thickness"], np.float64),
                     "sigma_s": np.asarray(sm["sigma_s"], np.float64).reshape(3),
                     "sigma_t": np.asarray(sm["sigma_t"], np.float64).reshape(3), "g": float(sm.get("g", 0.0))}
        size = int(sm.get("size", m.get("size", SIZE)))
        if "ss_offsets" in s:
            K = int(sm.get("phase_terms", s["ss_scale"].shape[1] // 3))
            view = np.asarray(s["phase_view"], np.float32)
            groups["single"] = _group("single", s["ss_offsets"], s["ss_index"], s["ss_q"], s["ss_scale"],
                                      size, 3 * K)
        if "bl_offsets" in s:
            albedo = np.asarray(sm.get("albedo", (1.0, 1.0, 1.0)), np.float64).reshape(3)
            groups["baseline"] = _group("baseline", s["bl_offsets"], s["bl_index"], s["bl_q"], s["bl_scale"],
                                        size, 3)
        eta = float(sm.get("eta", eta))
    nv = len(a["vertices"])
    if len(a["normals"]) != nv or np.asarray(a["triangles"]).max(initial=-1) >= nv:
        raise TransportError("the transport entry's vertices, normals and triangles do not match")
    for name, g in groups.items():  # the kernels run without bounds checks: check once here
        if len(g.offsets) != nv + 1:
            raise TransportError(f"the {name} transport has {len(g.offsets) - 1} vertices, the mesh {nv} "
                                 "(entries from different bakes); rebake with --force")
    if view is not None and view.shape[0] != K:
        raise TransportError(f"phase_view has {view.shape[0]} terms, the single transport {K}")
    if extra and (extra["vis16"].shape != (nv, 192) or extra["thickness"].shape != (nv,)
                  or not np.all(np.isfinite(extra["thickness"]))):
        raise TransportError("the single entry's vis16/thickness do not match the mesh; rebake with --force")
    profile = str((m.get("params") or {}).get("profile", "dipole"))
    if "single" in groups and mat and "total_reflectance" in m:
        from translume.bake.profiles import SUBTRACTS_SINGLE

        if profile in SUBTRACTS_SINGLE:
            from translume.bake.material import Material

            try:
                material = Material.from_dict({**mat, "eta": eta})
                extra["multiple_view"] = multiple_view_table(material, m["total_reflectance"])
            except (KeyError, TypeError, ValueError) as exc:
                raise TransportError(f"unusable bake: material record {exc}; rebake with --force") from None
    return TransportData(np.asarray(a["vertices"], np.float32), _unit(a["normals"]),
                         np.asarray(a["triangles"], np.int32), eta, mat, groups, K, view, albedo,
                         name=str(m.get("mesh", "")), **extra)


# ----------------------------------------------------------------------------- view kernels

_F1 = np.float32(1.0)
_F0 = np.float32(0.0)
_FH = np.float32(0.5)
_F2 = np.float32(2.0)


@njit(cache=True, inline="always", error_model="numpy", fastmath=True)
def _face_uv32(x, y, z):
    """float32 major-axis face and (u, v) of a direction (bake.cubemap face table and
    tie rule, lower axis wins); the face table is written out as branches."""
    ax, ay, az = abs(x), abs(y), abs(z)
    if ax >= ay and ax >= az:
        if x >= _F0:
            inv = _F1 / ax
            return 0, -z * inv, -y * inv
        inv = _F1 / ax
        return 1, z * inv, -y * inv
    if ay >= az:
        inv = _F1 / ay
        if y >= _F0:
            return 2, x * inv, z * inv
        return 3, x * inv, -z * inv
    inv = _F1 / az
    if z >= _F0:
        return 4, x * inv, -y * inv
    return 5, -x * inv, -y * inv


@njit(cache=True, inline="always", error_model="numpy", fastmath=True)
def _bilinear32(r, u, v):
    """float32 bilinear taps of a within-face lookup at (u, v) on an R x R face, clamped
    to edge centres: (r0, c0, r1, c1, fx, fy), shared by every table entry looked up there."""
    rf = np.float32(r)
    top = rf - _F1
    x = min(max((u + _F1) * _FH * rf - _FH, _F0), top)
    y = min(max((v + _F1) * _FH * rf - _FH, _F0), top)
    c0 = min(int(x), r - 1)  # x, y >= 0: truncation is floor
    r0 = min(int(y), r - 1)
    return r0, c0, min(r0 + 1, r - 1), min(c0 + 1, r - 1), x - np.float32(c0), y - np.float32(r0)


@njit(cache=True, inline="always", error_model="numpy", fastmath=True)
def _tap_last(table, face, r0, c0, r1, c1, fx, fy, k):
    """Bilinear tap of a channel-last table (6, R, R, C) (the C values of a texel are
    contiguous); float32 in, float32 out for float32 tables and weights."""
    gx = _F1 - fx
    return ((_F1 - fy) * (gx * table[face, r0, c0, k] + fx * table[face, r0, c1, k])
            + fy * (gx * table[face, r1, c0, k] + fx * table[face, r1, c1, k]))


@njit(cache=True, parallel=True, error_model="numpy", boundscheck=False, fastmath=True)
def _shade_kernel(pos, nrm, eye, eta, ms, ss, view, bl, albedo, spec, spec_rot, flags, fresnel, msview, out):
    """Per-vertex view-dependent combination (see the module docstring), all float32.

    pos, nrm (V, 3), eye (3,), albedo (3,), spec_rot (3, 3), fresnel: float32 arrays;
    eta float32.  flags: [multiple, single, specular, baseline] as 0/1; view
    (6, R, R, K) and spec (6, R, R, 3) float32 channel-last (one texel's values share
    a cache line); spec_rot maps a world direction into the frame spec was filtered
    in; fresnel (N + 1,) F_r(eta, c) at c = m / N (linear interpolation, see
    :func:`fresnel_table`); empty: the exact formula per vertex (float64, cast).
    msview (M + 1, 3) per-channel factor of the multiple term at c = m / M (linear
    interpolation; :func:`multiple_view_table`), one row of ones for none.
    """
    nv = pos.shape[0]
    nm = msview.shape[0] - 1
    nmf = np.float32(nm)
    K = view.shape[3]
    rv = view.shape[1]
    rs = spec.shape[1]
    inv_pi = np.float32(1.0 / math.pi)
    inv_eta = _F1 / eta
    inv_eta2 = inv_eta * inv_eta
    nf = fresnel.shape[0] - 1
    nff = np.float32(nf)
    f_mul, f_sin, f_spec, f_base = flags[0] != 0, flags[1] != 0, flags[2] != 0, flags[3] != 0
    a0, a1, a2 = albedo[0] * inv_pi, albedo[1] * inv_pi, albedo[2] * inv_pi
    ex, ey, ez = eye[0], eye[1], eye[2]
    for i in prange(nv):
        wx = ex - pos[i, 0]
        wy = ey - pos[i, 1]
        wz = ez - pos[i, 2]
        l2 = wx * wx + wy * wy + wz * wz
        if l2 > _F0:
            il = _F1 / np.sqrt(l2)
            wx *= il
            wy *= il
            wz *= il
        nx, ny, nz = nrm[i, 0], nrm[i, 1], nrm[i, 2]
        c = min(max(nx * wx + ny * wy + nz * wz, _F0), _F1)
        if nf > 0:
            xf = c * nff
            m = min(int(xf), nf - 1)
            tf = xf - np.float32(m)
            fr = fresnel[m] + tf * (fresnel[m + 1] - fresnel[m])
        else:
            fr = np.float32(fresnel_reflectance_scalar(np.float64(eta), np.float64(c)))
        ft = _F1 - fr
        r0 = _F0
        r1 = _F0
        r2 = _F0
        if f_mul:
            s = ft * inv_pi
            if nm > 0:
                xm = c * nmf
                mm = min(int(xm), nm - 1)
                tm = xm - np.float32(mm)
                r0 += s * ms[i, 0] * (msview[mm, 0] + tm * (msview[mm + 1, 0] - msview[mm, 0]))
                r1 += s * ms[i, 1] * (msview[mm, 1] + tm * (msview[mm + 1, 1] - msview[mm, 1]))
                r2 += s * ms[i, 2] * (msview[mm, 2] + tm * (msview[mm + 1, 2] - msview[mm, 2]))
            else:
                r0 += s * ms[i, 0] * msview[0, 0]
                r1 += s * ms[i, 1] * msview[0, 1]
                r2 += s * ms[i, 2] * msview[0, 2]
        if f_sin and ft > _F0:
            # refracted view direction (toward the viewer, inside): t / eta + n sqrt(1 - |t|^2 / eta^2)
            tx, ty, tz = wx - c * nx, wy - c * ny, wz - c * nz
            st2 = (tx * tx + ty * ty + tz * tz) * inv_eta2
            cn = np.sqrt(max(_F1 - st2, _F0))
            face, u, v = _face_uv32(tx * inv_eta + cn * nx, ty * inv_eta + cn * ny, tz * inv_eta + cn * nz)
            p0, q0, p1, q1, fx, fy = _bilinear32(rv, u, v)
            s0 = _F0
            s1 = _F0
            s2 = _F0
            for k in range(K):
                h = _tap_last(view, face, p0, q0, p1, q1, fx, fy, k)
                s0 += h * ss[i, 3 * k]
                s1 += h * ss[i, 3 * k + 1]
                s2 += h * ss[i, 3 * k + 2]
            r0 += ft * s0
            r1 += ft * s1
            r2 += ft * s2
        if f_base:
            r0 += a0 * bl[i, 0]
            r1 += a1 * bl[i, 1]
            r2 += a2 * bl[i, 2]
        if f_spec:
            c2 = _F2 * c
            mx = c2 * nx - wx
            my = c2 * ny - wy
            mz = c2 * nz - wz
            qx = spec_rot[0, 0] * mx + spec_rot[0, 1] * my + spec_rot[0, 2] * mz
            qy = spec_rot[1, 0] * mx + spec_rot[1, 1] * my + spec_rot[1, 2] * mz
            qz = spec_rot[2, 0] * mx + spec_rot[2, 1] * my + spec_rot[2, 2] * mz
            face, u, v = _face_uv32(qx, qy, qz)
            p0, q0, p1, q1, fx, fy = _bilinear32(rs, u, v)
            r0 += fr * _tap_last(spec, face, p0, q0, p1, q1, fx, fy, 0)
            r1 += fr * _tap_last(spec, face, p0, q0, p1, q1, fx, fy, 1)
            r2 += fr * _tap_last(spec, face, p0, q0, p1, q1, fx, fy, 2)
        out[i, 0] = r0
        out[i, 1] = r1
        out[i, 2] = r2


#: Intervals of the per-engine Fresnel table on cos in [0, 1] (linear interpolation error < 1e-6).
FRESNEL_TABLE_SIZE = 4096

#: Intervals of :func:`multiple_view_table` on cos in [0, 1].
MULTIPLE_VIEW_SIZE = 64


def multiple_view_table(material, total_reflectance, size: int = MULTIPLE_VIEW_SIZE) -> np.ndarray:
    """Per-channel factor (size + 1, 3) of the diffusion term that removes its first order.

    A dipole's total diffuse reflectance ``R_d`` approximates the sum over *all* orders
    of scattering (it is exactly 1 for a non-absorbing half-space at eta = 1), so adding
    the separate single-scattering term counts the first order twice.  Under uniform
    unit radiance on a flat half-space the diffusion term gives ``F_t(c) R_d E_t / pi``
    (E_t = ``bake.single.transmitted_irradiance``) and the single term
    ``F_t(c) S(c)`` (``bake.single.halfspace_single``); the factor

        k(c) = max(0, 1 - pi S(c) / (R_d E_t))

    scales the diffusion term so that diffusion + single equals the dipole's total there
    (in a white furnace: exactly 1 at every view angle).  c is the view cosine n . w_o.
    """
    from translume.bake.single import halfspace_single, transmitted_irradiance

    c = np.arange(size + 1) / size
    single = halfspace_single(material, np.maximum(c, 0.5 / size))
    rd = np.asarray(total_reflectance, np.float64).reshape(1, 3)
    e_t = transmitted_irradiance(float(material.eta))
    with np.errstate(divide="ignore", invalid="ignore"):
        k = np.where(rd > 0.0, 1.0 - math.pi * single / (rd * e_t), 0.0)
    return np.ascontiguousarray(np.clip(k, 0.0, 1.0), np.float32)


def fresnel_table(eta: float, size: int = FRESNEL_TABLE_SIZE) -> np.ndarray:
    """F_r(eta, c) (size + 1,) float64 at c = m / size, m = 0..size (bake.profiles.fresnel_reflectance).

    Smooth for eta >= 1 (interpolation error < 1e-6); for eta < 1 (total internal
    reflection, a kink) it is empty and the shade kernel evaluates F_r exactly.
    """
    if eta < 1.0:
        return np.zeros(0, np.float64)
    return np.ascontiguousarray(fresnel_reflectance(float(eta), np.arange(size + 1) / size), np.float64)


def refract_view(normals: np.ndarray, w_o: np.ndarray, eta: float) -> np.ndarray:
    """Refracted view direction inside the medium, pointing toward the viewer (phase.py convention).

    normals, w_o : (..., 3) unit (w_o from the surface toward the eye).  With
    ``c = max(n . w_o, 0)`` and tangential part ``t = w_o - c n``:
    ``w_o' = t / eta + n sqrt(1 - |t|^2 / eta^2)`` (Snell; unit length).
    """
    n = np.asarray(normals, np.float64)
    w = np.asarray(w_o, np.float64)
    c = np.maximum(np.sum(n * w, axis=-1, keepdims=True), 0.0)
    t = w - c * n
    st2 = np.sum(t * t, axis=-1, keepdims=True) / (eta * eta)
    return t / eta + n * np.sqrt(np.maximum(1.0 - st2, 0.0))


def _check_components(components, data: TransportData) -> tuple[str, ...]:
    comps = tuple(components)
    for c in comps:
        if c not in COMPONENTS:
            raise TranslumeError(f"unknown component {c!r}; choose from {', '.join(COMPONENTS)}")
        if c != "specular" and c not in data.groups:
            raise TransportError(f"this bake has no {c!r} transport (available: {', '.join(data.available())})")
    return comps


# ----------------------------------------------------------------------------- engine

class RelightEngine:
    """Interactive relighting of one :class:`TransportData`.

    light_terms : lighting coefficients kept per lighting change (largest by
        sum over RGB of coeff^2, times the transport energy when ``weighted``,
        Ng et al. 2003); >= 6144 keeps them all.
    """

    def __init__(self, data: TransportData, light_terms: int = 256, weighted: bool = False,
                 groups: tuple[str, ...] | None = None, key_lights: bool = True, nonnegative: bool = True):
        self.data = data
        #: take a sun out of the wavelet path of single scattering and the baseline and
        #: evaluate it exactly (app.keylight); needs data.has_key_lights
        self.key_lights = bool(key_lights)
        self._keys = None
        #: project the multiple-scattering and baseline products to non-negative values,
        #: keeping each channel's surface mean (app.positivity)
        self.nonnegative = bool(nonnegative)
        self._areas = None
        #: groups whose products a lighting change computes (default all); a shade that
        #: needs another one computes it then and adds it here.
        self.active = set(data.groups if groups is None else groups) & set(data.groups)
        self._light_terms = int(light_terms)
        if self._light_terms < 1:
            raise TranslumeError(f"--light-terms must be >= 1, got {light_terms}")
        self.weighted = bool(weighted)
        self._weights = {b: data.weights(b) for b in data.bases} if self.weighted else {}
        nv = len(data.vertices)
        self.products = {name: np.zeros((nv, g.out_cols), np.float32) for name, g in data.groups.items()}
        self.cube: np.ndarray | None = None
        self._spec: np.ndarray | None = None        # (3, 6, R, R) float64 prefiltered
        self._spec_rot = np.eye(3)
        self._spec_source = None                     # (source id, ...) the prefilter belongs to
        self._env = None
        self._rotation = np.eye(3)
        self.stats: dict = {"relight_ms": 0.0, "view_ms": 0.0, "coefficients": 0, "bytes": 0}
        self._fresnel = fresnel_table(data.eta).astype(np.float32)
        self._msview = (np.ones((1, 3), np.float32) if data.multiple_view is None
                        else np.ascontiguousarray(data.multiple_view, np.float32))
        self._empty = np.zeros((1, 3), np.float32)
        self._no_spec = np.zeros((6, 1, 1, 3), np.float32)
        self._view_last = None                       # (6, R, R, K) channel-last phase_view
        self._spec_last = None                       # (spec table, its (6, R, R, 3) copy)

    # -- lighting
    @property
    def light_terms(self) -> int:
        return self._light_terms

    @light_terms.setter
    def light_terms(self, value: int) -> None:
        value = int(value)
        if value < 1:
            raise TranslumeError(f"--light-terms must be >= 1, got {value}")
        self._light_terms = value
        if self.cube is not None:
            self._relight(self.cube)

    def set_lighting(self, cube: np.ndarray) -> float:
        """New lighting: (6, 32, 32, 3) radiance cube (already rotated).  Returns ms.

        The specular prefilter of this cube is computed on the next specular shade.
        """
        cube = np.asarray(cube, np.float32)
        if cube.shape != (6, 32, 32, 3):
            raise TranslumeError(f"lighting cube must be (6, 32, 32, 3), got {cube.shape}")
        self._spec_source = ("cube", id(cube))
        self._spec = None
        self._spec_rot = np.eye(3)
        return self._relight(cube)

    def set_environment(self, source, rotation_deg: float = 0.0) -> float:
        """Bin ``source`` (app.lighting.LightingSource) rotated by ``rotation_deg`` about +Y and relight.

        The specular prefilter is computed once per source in the source frame and
        looked up along the back-rotated mirror direction.  Returns ms (binning included).
        """
        from translume.app.lighting import rotation_y

        t0 = time.perf_counter()
        rot = rotation_y(rotation_deg)
        cube = lighting_cube(source, 32, rot).astype(np.float32)
        if self._spec_source != ("env", id(source)):
            self._spec = None
            self._spec_source = ("env", id(source))
            self._env = source
        self._rotation = rot
        self._spec_rot = rot.T
        self._relight(cube)
        ms = (time.perf_counter() - t0) * 1e3
        self.stats["relight_ms"] = ms
        return ms

    def _select(self, cube: np.ndarray, bases=None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Per lighting basis of the active groups (or of ``bases``): (kept indices ascending,
        their (L, 3) values)."""
        out = {}
        if bases is None:
            bases = {self.data.groups[n].basis for n in self.active}
        for basis in sorted(bases):
            coeffs = lighting_vector(cube, basis)
            idx = top_terms_by_index(coeffs, min(self._light_terms, SIZE), self._weights.get(basis))
            out[basis] = (idx, coeffs[idx].astype(np.float32))
        return out

    def _relight(self, cube: np.ndarray) -> float:
        t0 = time.perf_counter()
        self.cube = cube
        d = self.data
        keyed = {n for n in KEYED_GROUPS if n in self.active} if self.key_lights and d.has_key_lights else set()
        split = None
        if keyed:
            rem, kd, kw, kl = split_key_lights(cube)
            split = (rem, kd, kw, kl) if len(kd) else None
        sel = self._select(cube)
        sel_rem = self._select(split[0], {d.groups[n].basis for n in keyed}) if split else sel
        touched = 0
        nbytes = 0
        todo = [(name, g, self.products[name]) for name, g in d.groups.items() if name in self.active]
        for name, g, out in todo:
            n, b = g.touched((sel_rem if name in keyed else sel)[g.basis][0])
            touched += n
            nbytes += b + out.nbytes
        for name, g, out in todo:
            keep, lvals = (sel_rem if name in keyed else sel)[g.basis]
            _relight_kernel(g.cell, g.col_ptr, g.local, g.bq, g.dq, g.scale, keep, lvals, g.chan, BLOCK, out)
        self._keys = None
        if split:
            self._key_terms(split[1:], keyed)
        if self.nonnegative:
            if self._areas is None:
                self._areas = vertex_areas(d.vertices, d.triangles)
            self.stats["projected"] = sum(project_nonnegative(self.products[n], self._areas)
                                          for n in NONNEGATIVE_GROUPS if n in self.active)
        ms = (time.perf_counter() - t0) * 1e3
        self.stats.update(relight_ms=ms, coefficients=touched, bytes=nbytes,
                          light_terms=max((len(k) for k, _ in sel.values()), default=0))
        #: kept lighting coefficients per basis of the last lighting change
        self.kept = {b: k for b, (k, _) in sel.items()}
        return ms

    def _key_terms(self, keys, keyed) -> None:
        """Exact key-light terms (app.keylight): baseline products added in place, the
        single-scattering light side kept for :meth:`shade`."""
        d = self.data
        kd, kw, kl = keys
        taps, tapw = visibility_taps(kd)
        nv, m = len(d.vertices), len(kd)
        base = self.products["baseline"] if "baseline" in keyed else np.zeros((0, 3), np.float32)
        rows = nv if "single" in keyed else 0
        ka = np.zeros((rows, m, 3), np.float32)
        kwo = np.zeros((rows, m, 3), np.float32)
        key_light_terms(d.normals, d.vis16, d.thickness, kd, kw, kl, taps, tapw, float(d.eta), d.sigma_s,
                        d.sigma_t, base, ka, kwo)
        if rows:
            self._keys = (ka, kwo)
        self.stats["key_lights"] = m

    def _specular_table(self) -> np.ndarray:
        if self._spec is None:
            if self._spec_source is not None and self._spec_source[0] == "env":
                base = lighting_cube(self._env, 32, None)
            elif self.cube is not None:
                base = self.cube
            else:
                raise TranslumeError("set the lighting before shading")
            pre = prefiltered_cube(base, SPECULAR_EXPONENT, resolution=SPECULAR_RESOLUTION)
            self._spec = np.ascontiguousarray(np.moveaxis(pre, -1, 0))
        return self._spec

    # -- view
    def shade(self, eye, components=("multiple", "single", "specular")) -> np.ndarray:
        """Per-vertex linear radiance (V, 3) float32 for an eye point (3,) in mesh units."""
        if self.cube is None:
            raise TranslumeError("set the lighting before shading")
        comps = _check_components(components, self.data)
        missing = [c for c in comps if c in self.data.groups and c not in self.active]
        if missing:
            self.active.update(missing)
            self._relight(self.cube)
        t0 = time.perf_counter()
        d = self.data
        flags = np.array([c in comps for c in ("multiple", "single", "specular", "baseline")], np.int64)
        ms = self.products.get("multiple", self._empty)
        ss = self.products.get("single", self._empty)
        bl = self.products.get("baseline", self._empty)
        if self._view_last is None:
            pv = d.phase_view if d.phase_view is not None else np.zeros((0, 6, 1, 1), np.float32)
            self._view_last = np.ascontiguousarray(np.moveaxis(pv, 0, -1), np.float32)
        view = self._view_last if flags[1] else self._view_last[..., :0]
        albedo = d.albedo if d.albedo is not None else np.ones(3)
        if flags[2]:
            table = self._specular_table()
            if self._spec_last is None or self._spec_last[0] is not table:
                self._spec_last = (table, np.ascontiguousarray(np.moveaxis(table, 0, -1), np.float32))
            spec = self._spec_last[1]
        else:
            spec = self._no_spec
        out = np.empty((len(d.vertices), 3), np.float32)
        _shade_kernel(d.vertices, d.normals, np.asarray(eye, np.float32).reshape(3), np.float32(d.eta), ms, ss,
                      view, bl, np.asarray(albedo, np.float32), spec, np.ascontiguousarray(self._spec_rot, np.float32), flags, self._fresnel,
                      self._msview, out)
        if flags[1] and self._keys is not None:
            key_single_shade(d.vertices, d.normals, np.asarray(eye, np.float64).reshape(3), float(d.eta), float(d.g),
                             self._keys[0], self._keys[1], out)
        self.stats["view_ms"] = (time.perf_counter() - t0) * 1e3
        return out


# ----------------------------------------------------------------------------- exact path

def _exact_products(data: TransportData, name: str, cube: np.ndarray) -> np.ndarray:
    """<T[v, :, j], L[:, j % 3]> in float64 for every vertex and column (all coefficients),
    L the full lighting vector of ``cube`` in the group's basis."""
    L = lighting_vector(cube, data.groups[name].basis)
    if data.dense is not None and name in data.dense:
        t = data.dense[name]
        if t.ndim == 2:
            return t @ L
        chan = np.arange(t.shape[2]) % 3
        return np.einsum("vhj,hj->vj", t, L[:, chan])
    g = data.groups[name]
    vals = g.values()
    rows = g.rows()
    nv = len(g.offsets) - 1
    return np.stack([np.bincount(rows, vals[:, j] * L[g.index, j % 3], minlength=nv)
                     for j in range(vals.shape[1])], 1)


def _lookup(table: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    from translume.bake.phase import cube_table_lookup

    return cube_table_lookup(np.asarray(table, np.float64), dirs)


def exact_radiance(data: TransportData, cube: np.ndarray, eye, components=("multiple", "single", "specular")
                   ) -> np.ndarray:
    """Reference per-vertex radiance (V, 3) float64: all 6144 lighting coefficients,
    no run-time layout, float64 numpy; the specular uses prefiltered_cube(cube)."""
    comps = _check_components(components, data)
    cube64 = np.asarray(cube, np.float64)
    p = data.vertices.astype(np.float64)
    n = data.normals.astype(np.float64)
    w = np.asarray(eye, np.float64).reshape(1, 3) - p
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    c = np.maximum(np.sum(n * w, axis=1), 0.0)
    fr = fresnel_reflectance(data.eta, c)
    ft = 1.0 - fr
    out = np.zeros((len(p), 3))
    if "multiple" in comps:
        out += ft[:, None] / np.pi * _exact_products(data, "multiple", cube64)
    if "single" in comps:
        prod = _exact_products(data, "single", cube64).reshape(len(p), data.K, 3)
        h = _lookup(data.phase_view, refract_view(n, w, data.eta))  # (V, K)
        out += ft[:, None] * np.einsum("vk,vkc->vc", h, prod)
    if "baseline" in comps:
        albedo = data.albedo if data.albedo is not None else np.ones(3)
        out += albedo[None, :] / np.pi * _exact_products(data, "baseline", cube64)
    if "specular" in comps:
        pre = prefiltered_cube(np.asarray(cube, np.float64), SPECULAR_EXPONENT, resolution=SPECULAR_RESOLUTION)
        r = 2.0 * c[:, None] * n - w
        out += fr[:, None] * _lookup(np.moveaxis(pre, -1, 0), r)
    return out


__all__ = ["BLOCK", "COMPONENTS", "RelightEngine", "TransportData", "TransportError", "exact_radiance",
           "load_transport", "refract_view"]


# ----------------------------------------------------------------------------- brute-force reference

def _bake_inputs(result, store=None):
    """(transport meta, cached irradiance entry, Material, bake params dict) of a bake result."""
    from translume.bake.material import Material
    from translume.bake.pipeline import IRRADIANCE_STAGE
    from translume.cache.store import CacheStore

    m = getattr(result, "entry", result).meta
    irr = (store or CacheStore()).load(IRRADIANCE_STAGE, m["irradiance_key"])
    if irr is None:
        raise TransportError("the bake's irradiance stage is not in the cache")
    return m, irr, Material.from_dict(m["material"]), m["params"]


def reference_multiple(result, cube: np.ndarray, store=None, chunk: int = 512) -> np.ndarray:
    """Brute-force <T_d[v, :, ch], L_ch> (V, 3) float64 for a bake, without any compression.

    Recomputes the visibility of the bake's own surface samples (stored in its
    irradiance stage) at full resolution, the exact irradiance
    ``sum_j F_t V max(0, n . w_j) dw_j L(w_j)`` of every sample, and the plain
    dipole sum ``sum_i R_d(|x_i - x_o|) A_i E_i`` over *all* samples (no octree,
    no wavelet truncation, no quantisation, all lighting texels).  Cost: one
    visibility pass over the samples (seconds for a few thousand samples).
    """
    from translume.bake.mesh import load_mesh
    from translume.bake.profiles import evaluate_profile, profile_params
    from translume.bake.transport import irradiance_transport
    from translume.bake.visibility import choose_backend, compute_visibility

    m, irr, material, params = _bake_inputs(result, store)
    mesh = load_mesh(m["mesh"], m.get("unit_mm"))
    pts, nrm, area = irr.arrays["points"], irr.arrays["normals"], irr.arrays["areas"]
    cube = np.asarray(cube, np.float64)
    r = cube.shape[1]
    backend = choose_backend("auto")
    irrad = np.zeros((len(pts), 3))
    for lo in range(0, len(pts), 2048):
        hi = min(len(pts), lo + 2048)
        if params.get("shadows", True):
            vis = compute_visibility(mesh.vertices_mm, mesh.triangles, pts[lo:hi], nrm[lo:hi], r,
                                     float(irr.meta["offset_mm"]), backend)
        else:
            vis = np.ones((hi - lo, 6, r, r), bool)
        e = irradiance_transport(vis, nrm[lo:hi], material.eta)
        irrad[lo:hi] = np.einsum("nfij,fijc->nc", e, cube)
    pp = profile_params(material, params.get("profile", "dipole"))
    src = irrad * area[:, None]
    v_mm = mesh.vertices_mm
    out = np.zeros((len(v_mm), 3))
    for lo in range(0, len(v_mm), chunk):
        d = np.linalg.norm(v_mm[lo:lo + chunk, None, :] - pts[None, :, :], axis=2)
        out[lo:lo + chunk] = np.einsum("vnc,nc->vc", evaluate_profile(pp, d), src)
    return out


def reference_untruncated(result, cube: np.ndarray, store=None, chunk: int = 256,
                          subset: np.ndarray | None = None) -> np.ndarray:
    """<T_d[v, :, ch], L_ch> (V, 3) float64 with the bake's own hierarchy but no per-vertex compression.

    Re-runs the bake's octree evaluation (same cached irradiance stage, profile,
    epsilon and octree) keeping *every* coefficient (``terms = 6144``) in float
    (no top-k, no quantisation) and dots it with all 6144 lighting coefficients.
    The difference to the engine is then exactly the run-time compression: the
    per-vertex wavelet truncation, the quantisation and the lighting truncation.
    ``subset`` (indices) evaluates only those vertices: (len(subset), 3).
    """
    from translume.bake.mesh import load_mesh
    from translume.bake.pipeline import integrator

    m, irr, material, params = _bake_inputs(result, store)
    wavelet = str(irr.meta.get("wavelet", "haar"))
    integ = integrator(load_mesh(m["mesh"], m.get("unit_mm")), material, params.get("profile", "dipole"),
                       params["node_terms"], params["epsilon"], irr)
    rows = np.arange(len(integ.vertices)) if subset is None else np.asarray(subset)
    L = lighting_vector(np.asarray(cube, np.float64), wavelet)
    out = np.zeros((len(rows), 3))
    for s in range(0, len(rows), chunk):
        count, idx, val, _ = integ.evaluate(rows[s:s + chunk], integ.size)
        keep = np.arange(idx.shape[1])[None, :] < count[:, None]
        out[s:s + chunk] = np.einsum("vkc,vkc->vc", np.where(keep[..., None], val, 0.0), L[idx])
    return out
