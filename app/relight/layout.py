"""The relight engine's data: transport groups in their run-time layout, and the bake's mesh.

Run-time layout (built once at load, :meth:`Group.build`; docs/design.md section 7).
Every transport *group* (multiple: 3 columns, single: 3K columns ``k*3 + ch``,
baseline: 1 column) keeps one index set per vertex shared by all its columns.
Vertices are cut into blocks of :data:`BLOCK` consecutive vertices; inside a
block the entries are sorted by basis coefficient (a CSC per block), so a
lighting change touches, per block, only the entries of the ``L`` kept
lighting coefficients, reading a 2-byte local vertex index and the int8 values
(square-root code, decoded ``q |q|`` in the kernel); the per-vertex scales are
applied once at the end.  Blocks are processed in
parallel (numba ``prange``, :func:`translume.app.relight.kernels._relight_kernel`),
each writing only its own vertices, so nothing races.  This is ``layout="blocks"``; the
compact layout (``layout="compact"``, :mod:`translume.app.relight.compact`: 256-vertex blocks,
one-byte local indices interleaved with the codes, runs in popularity order) is built
from the same CSR on first use (:meth:`Group.ensure`); :data:`DEFAULT_LAYOUT` says which
one engines use.

:class:`TransportData` holds the groups with the mesh and the view-side data of a
bake (phase tables, albedo, key-light inputs); :meth:`TransportData.from_dense`
builds it from dense float64 arrays (the exact path of
:func:`translume.app.relight.reference.exact_radiance`).  Loading a bake's cache
entries is :func:`translume.app.relight.load.load_transport`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from translume.app.relight.compact import Compact, build_compact
from translume.app.relight.kernels import _block_counts, _energy_kernel, _fill_blocks
from translume.bake.haar import coarse_to_fine_index
from translume.bake.phase import PhaseView
from translume.bake.wavelet import WAVELETS
from translume.errors import TranslumeError

#: Vertices per block of the run-time layout (local index fits uint16; a multiple of 16).
BLOCK = 2048
#: A (block, coefficient) cell with entries for at least this fraction of the block's
#: vertices is stored dense (all BLOCK vertices, zeros included).
DENSE_FRACTION = 0.25
#: Lighting basis size (6 x 32 x 32).
SIZE = 6144
#: What the engine can shade (the three transport groups and the glossy specular).
COMPONENTS: tuple[str, ...] = ("multiple", "single", "specular", "baseline")
#: Run-time layouts: "blocks" (BLOCK vertices, CSC cells with 2-byte local indices and
#: dense cells from DENSE_FRACTION, the layout of bake versions <= 10) and "compact"
#: (:mod:`translume.app.relight.compact`: 256-vertex blocks, 1-byte indices interleaved with
#: the codes, runs in popularity order); a group with float32 codes (dense data) has only blocks.
LAYOUTS: tuple[str, ...] = ("compact", "blocks")
#: The layout engines use unless told otherwise.
DEFAULT_LAYOUT = "blocks"


class TransportError(TranslumeError):
    """The cached transport is missing something a request needs."""


# ----------------------------------------------------------------------------- groups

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
    #: the compact layout (:meth:`ensure`), built on first use
    compact: Compact | None = field(repr=False, default=None)

    def supports(self, layout: str) -> bool:
        """Whether this group can run in ``layout`` (compact needs int8 codes)."""
        return layout == "blocks" or (layout == "compact" and self.q.dtype == np.int8 and self.q.shape[1] <= 16)

    def layout_for(self, layout: str) -> str:
        """``layout`` if supported, else "blocks"."""
        if layout not in LAYOUTS:
            raise TranslumeError(f"unknown relight layout {layout!r}; choose from {', '.join(LAYOUTS)}")
        return layout if self.supports(layout) else "blocks"

    def ensure(self, layout: str) -> str:
        """Build ``layout`` (if this group supports it and it is not built yet); returns the
        layout the group runs in."""
        lay = self.layout_for(layout)
        if lay == "compact" and self.compact is None:
            self.compact = build_compact(self.offsets, self.index, self.q, self.col_count, self.out_cols,
                                         _block_counts)
        return lay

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

    def touched(self, keep: np.ndarray, layout: str = "blocks") -> tuple[int, int]:
        """(stored entries, bytes read) of a lighting change keeping coefficients ``keep``:
        transport (codes, indices, headers) and the per-vertex scales; the products written
        are the caller's (engine)."""
        n = int(self.col_count[keep].sum())
        if self.layout_for(layout) == "compact":
            self.ensure("compact")
            c = self.compact
            return n, int(c.slot_bytes[keep].sum()) + c.header_bytes(keep) + self.scale.nbytes
        nd = int(self._dense_per[keep].sum())
        ns = int(self._sparse_per[keep].sum())
        item = self.bq.dtype.itemsize * self.bq.shape[1]
        nbytes = ns * (2 + item) + nd * BLOCK * item + self.cell.shape[0] * len(keep) * 20 + self.scale.nbytes
        return n, nbytes

    def stored_bytes(self, layout: str = "blocks") -> int:
        """Transport bytes of the run-time layout (codes, indices, headers; no scales)."""
        if self.layout_for(layout) == "compact":
            self.ensure("compact")
            c = self.compact
            return int(c.stream.nbytes + c.off.nbytes + c.kind.nbytes)
        return int(self.local.nbytes + self.bq.nbytes + self.dq.nbytes + self.col_ptr.nbytes + self.cell.nbytes)


def _group(name: str, offsets, index, q, scale, size: int, out_cols: int, basis: str = "haar") -> Group:
    """A built :class:`Group` from stored CSR arrays, checked: column counts, basis name and
    size (a Haar 6x16x16 basis is mapped onto the coarse levels of 6x32x32), consistency."""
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
    phase_view the bake's :class:`bake.phase.PhaseView` (h_k); groups by name.
    dense: for :meth:`from_dense` data the float64 dense arrays (exact path).
    """

    vertices: np.ndarray
    normals: np.ndarray
    triangles: np.ndarray
    eta: float
    material: dict | None
    groups: dict[str, Group]
    K: int = 0
    phase_view: PhaseView | None = None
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
    #: millimetres per mesh unit (the traced key-light single scattering's ray lengths)
    unit_mm: float = 1.0
    #: the open-sky split of single scattering and the baseline (app.opensky.OpenSky: the
    #: vertices that store T - A, whose products the engine adds <A, L> to); None: no split
    open_sky: object | None = None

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
            if phase_view is None or phase_view.terms != K:
                raise TransportError("single scattering needs a phase_view of K terms")
            groups["single"] = _dense_group("single", dense["single"], 3 * K)
        if baseline is not None:
            dense["baseline"] = np.asarray(baseline, np.float64)
            groups["baseline"] = _dense_group("baseline", dense["baseline"], 3)
        return cls(np.asarray(vertices, np.float32), _unit(normals), np.asarray(triangles, np.int32),
                   float(eta), material, groups, K,
                   phase_view,
                   None if albedo is None else np.asarray(albedo, np.float64).reshape(3), dense)


def _unit(n) -> np.ndarray:
    n = np.asarray(n, np.float64)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return (n / np.where(norm > 0, norm, 1.0)).astype(np.float32)


def _check_components(components, data: TransportData) -> tuple[str, ...]:
    """``components`` as a tuple, each a known component that ``data`` can shade."""
    comps = tuple(components)
    for c in comps:
        if c not in COMPONENTS:
            raise TranslumeError(f"unknown component {c!r}; choose from {', '.join(COMPONENTS)}")
        if c != "specular" and c not in data.groups:
            raise TransportError(f"this bake has no {c!r} transport (available: {', '.join(data.available())})")
    return comps

