"""The compact run-time layout of a transport group (``layout="compact"``) and its kernels.

Built at load from the stored CSR (the cache entry keeps its format, docs/cache-format.md).
Vertices are cut into blocks of :data:`CBLOCK` = 256 consecutive vertices, so a local
vertex index is one byte.  The 6144 lighting coefficients get a *slot* each, in order
of decreasing popularity (stored entries over the mesh: the coarse terms first), so
the terms a lighting change keeps are mostly neighbouring slots.  One byte stream
holds, block after block and slot after slot, one *run* per (block, slot):

* a **sparse run**: records of ``Cq + 1`` bytes, the ``Cq`` int8 codes of an entry then
  its local vertex index (uint8), vertices ascending;
* a **dense run** (the slot has an entry on at least :data:`CDENSE` of the block's
  vertices, a fraction at which the index byte costs more than the zeros): ``Cq``
  planes of :data:`CBLOCK` int8 codes, plane ``k`` code of local vertex ``r`` at
  ``k * CBLOCK + r`` (zeros where a vertex has none).

Headers: ``off`` (nb, 6145) int64 byte offset of each run in the stream (run (b, s)
is ``stream[off[b, s]:off[b, s + 1]]``) and ``kind`` (nb, 6144) uint8 (1 dense).
A lighting change reads, per block, the runs of the kept slots in increasing slot
order (a forward stream with skips) and accumulates into two block accumulators that
stay in L1: the sparse one vertex-major with rows padded to 4 or 8 lanes (the record is
read as a whole 4-, 8- or 16-byte vector, the lanes past the codes land in padding), the
dense one column-major, the dense runs of a block gathered and applied eight (four,
one) at a time with the blocked layout's dense updates (one accumulator pass per eight
runs).  Values and scales as in
:class:`translume.app.relight.layout.Group`: value ``dec(q) * scale[v, j]``,
``dec(q) = q |q|``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit, prange

import translume.bake  # noqa: F401  (numba's cache folder, bake.kernel_cache_dir)
from translume.app.relight.kernels import _dense_update, _dense_update4, _dense_update8, channel_major

#: Vertices per block of the compact layout (a local index fits one byte).
CBLOCK = 256
#: A (block, slot) cell is stored dense from this fill on (0 < fraction <= 1): at fill
#: f a sparse entry costs Cq + 1 bytes, a dense one Cq / f.
CDENSE = 0.75
#: Bytes after the stream's end (a record is read as a whole 8-byte vector).
PAD = 16
#: Per-chunk work units of the parallel loop (blocks per chunk vary by one at most).
CHUNKS = 64


@dataclass
class Compact:
    """One group in the compact layout (module docstring).

    rank (6144,) int64 slot of each coefficient; off (nb, 6145) int64 byte offsets;
    kind (nb, 6144) uint8 (1: dense run); stream (nbytes + PAD,) int8;
    cq codes per entry; factored: out_cols == 3 cq (colour in the scales);
    slot_bytes (6144,) int64 stream bytes of each coefficient summed over blocks.
    """

    rank: np.ndarray
    off: np.ndarray
    kind: np.ndarray
    stream: np.ndarray
    cq: int
    factored: bool
    slot_bytes: np.ndarray

    @property
    def nblocks(self) -> int:
        return self.off.shape[0]

    def header_bytes(self, keep: np.ndarray) -> int:
        """Header bytes a lighting change keeping coefficients ``keep`` reads: per block and
        kept slot its 8-byte start offset and kind byte, plus the end offset of every
        slot whose successor is not kept (adjacent slots share it)."""
        s = np.sort(self.rank[keep])
        ends = int(np.count_nonzero(np.diff(s) != 1)) + (1 if len(s) else 0)
        return self.nblocks * (len(s) * 9 + ends * 8)

    def slots(self, keep: np.ndarray, lvals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Kept coefficients (L,) -> their slots ascending (L,) int64 and the (L, 3) float32
        lighting values in that order."""
        s = self.rank[keep]
        o = np.argsort(s, kind="stable")
        return np.ascontiguousarray(s[o]), np.ascontiguousarray(lvals[o], np.float32)


def build_compact(offsets, index, q, col_count, out_cols: int, counts_fn, dense_fraction: float = CDENSE) -> Compact:
    """The compact layout of a stored CSR group.

    offsets (V+1,) int64, index (nnz,) coefficient in 0..6143, q (nnz, Cq) int8 codes,
    col_count (6144,) entries per coefficient (the slot order), out_cols the group's
    output columns; counts_fn the layout kernel ``_block_counts`` (counts, dups per cell);
    dense_fraction the fill from which a cell is stored dense (:data:`CDENSE`).
    """
    size = 6144
    nv = len(offsets) - 1
    cq = q.shape[1]
    nb = max(1, -(-nv // CBLOCK))
    order = np.argsort(-np.asarray(col_count, np.int64), kind="stable")
    rank = np.empty(size, np.int64)
    rank[order] = np.arange(size)
    counts = np.zeros((nb, size), np.int64)
    dups = np.zeros((nb, size), np.int64)
    counts_fn(offsets, index, CBLOCK, size, counts, dups)
    blen = np.minimum(CBLOCK, nv - np.arange(nb) * CBLOCK)
    dense = (counts > 0) & (dups == 0) & (counts >= dense_fraction * blen[:, None])
    nbytes = np.where(dense, cq * CBLOCK, (counts + dups) * (cq + 1))
    # into slot order
    nbytes_s = nbytes[:, order]
    kind = np.ascontiguousarray(dense[:, order].astype(np.uint8))
    off = np.zeros((nb, size + 1), np.int64)
    np.cumsum(nbytes_s, axis=1, out=off[:, 1:])
    starts = np.zeros(nb, np.int64)
    np.cumsum(off[:-1, -1], out=starts[1:])
    off += starts[:, None]
    stream = np.zeros(int(off[-1, -1]) + PAD, np.int8)
    _fill_compact(offsets, index, np.ascontiguousarray(q), rank, off, kind, CBLOCK, stream)
    return Compact(rank, off, kind, stream, cq, out_cols == 3 * cq and out_cols != cq,
                   nbytes_s.sum(axis=0)[rank])


@njit(cache=True, parallel=True)
def _fill_compact(offsets, index, q, rank, off, kind, block, stream):
    """Scatter the CSR entries into the runs (module docstring); runs keep vertex order."""
    nv = offsets.shape[0] - 1
    nb = off.shape[0]
    cq = q.shape[1]
    for b in prange(nb):
        v0 = b * block
        fill = off[b, :-1].copy()
        for v in range(v0, min(nv, v0 + block)):
            r = v - v0
            for e in range(offsets[v], offsets[v + 1]):
                s = rank[index[e]]
                if kind[b, s]:
                    p = off[b, s]
                    for j in range(cq):
                        stream[p + j * block + r] = q[e, j]
                else:
                    p = fill[s]
                    for j in range(cq):
                        stream[p + j] = q[e, j]
                    stream[p + cq] = np.int8(r - 256) if r > 127 else np.int8(r)
                    fill[s] = p + cq + 1


@njit(cache=True, inline="always", fastmath=True)
def _d(x):
    f = np.float32(x)
    return f * abs(f)


@njit(cache=True, inline="always", fastmath=True, boundscheck=False)
def _rec4(accs, stream, a, e, step, w0, w1, w2):
    # non-factored, 3 codes: lanes 0..2 codes (channel = lane), lane 3 the index byte (padding)
    for p in range(a, e, step):
        base = (np.int64(stream[p + 3]) & 255) * 4
        accs[base] += _d(stream[p]) * w0
        accs[base + 1] += _d(stream[p + 1]) * w1
        accs[base + 2] += _d(stream[p + 2]) * w2


@njit(cache=True, inline="always", fastmath=True, boundscheck=False)
def _rec8(accs, stream, a, e, step, cq, w0, w1, w2):
    # colour-factored, 2 <= cq <= 8: row (3, 8); an 8-byte read of codes (lanes past cq: padding)
    for t in range((e - a) // step):
        p = a + t * step
        base = (np.int64(stream[p + cq]) & 255) * 24
        a0 = accs[base:base + 8]
        a1 = accs[base + 8:base + 16]
        a2 = accs[base + 16:base + 24]
        x8 = stream[p:p + 8]
        for k in range(8):
            x = _d(x8[k])
            a0[k] += x * w0
            a1[k] += x * w1
            a2[k] += x * w2


@njit(cache=True, inline="always", fastmath=True, boundscheck=False)
def _rec16(accs, stream, a, e, step, cq, w0, w1, w2):
    # colour-factored, 9 <= cq <= 16: row (3, 16); a 16-byte read of codes (lanes past cq: padding)
    for t in range((e - a) // step):
        p = a + t * step
        base = (np.int64(stream[p + cq]) & 255) * 48
        a0 = accs[base:base + 16]
        a1 = accs[base + 16:base + 32]
        a2 = accs[base + 32:base + 48]
        x16 = stream[p:p + 16]
        for k in range(16):
            x = _d(x16[k])
            a0[k] += x * w0
            a1[k] += x * w1
            a2[k] += x * w2


@njit(cache=True, inline="always", fastmath=True, boundscheck=False)
def _rec1(accs, stream, a, e, w0, w1, w2):
    # colour-factored, one code (baseline, K = 1): row of 4 (3 channels + padding)
    for p in range(a, e, 2):
        base = (np.int64(stream[p + 1]) & 255) * 4
        x = _d(stream[p])
        accs[base] += x * w0
        accs[base + 1] += x * w1
        accs[base + 2] += x * w2


@njit(cache=True, parallel=True, fastmath=True, boundscheck=False)
def _compact_kernel(off, kind, stream, scale, slots, w, cq, mode, block, out):
    """out[v, j] = scale[v, j] * sum over kept slots of dec(code[v, s, src(j)]) * w[t, j % 3].

    off (nb, 6145) int64, kind (nb, 6144) uint8, stream int8 (module docstring);
    scale, out (V, Co) float32; slots (L,) int64 ascending, w (L, 3) float32 lighting
    values in slot order; mode 0: non-factored cq == Co == 3 (rows of 4), 1: factored
    cq == 1 (rows of 4), 2: factored 2 <= cq <= 8 (rows 3 x 8), 4: factored 9 <= cq <= 16
    (rows 3 x 16), 3: any other (rows Co, scalar); src(j) = j (non-factored) or j // 3
    (factored).
    """
    nv = out.shape[0]
    co = out.shape[1]
    nb = off.shape[0]
    nk = slots.shape[0]
    fac = mode == 1 or mode == 2 or mode == 4 or (mode == 3 and co == 3 * cq and co != cq)
    lanes = 8 if mode == 2 else 16
    rw = 4 if mode <= 1 else (3 * lanes if mode != 3 else co)
    step = cq + 1
    div = 3 if fac else 1
    sidx = np.empty(co, np.int64)  # output column j -> its lane in a sparse accumulator row
    for j in range(co):
        sidx[j] = channel_major(j, lanes) if (mode == 2 or mode == 4) else j
    nch = min(nb, CHUNKS)
    for c in prange(nch):
        accs = np.empty(block * rw, np.float32)
        accd = np.empty(block * co, np.float32)
        ids = np.empty(nk, np.int64)       # this block's dense runs among the kept slots (stream offsets)
        wx = np.empty((nk, co), np.float32)  # and their lighting values per output column
        for b in range(c * nb // nch, (c + 1) * nb // nch):
            accs[:] = 0.0
            accd[:] = 0.0
            nd = 0
            for t in range(nk):
                s = slots[t]
                a = off[b, s]
                e = off[b, s + 1]
                if e == a:
                    continue
                w0, w1, w2 = w[t, 0], w[t, 1], w[t, 2]
                if kind[b, s]:
                    ids[nd] = a
                    for j in range(co):
                        wx[nd, j] = w[t, j % 3]
                    nd += 1
                elif mode == 0:
                    _rec4(accs, stream, a, e, step, w0, w1, w2)
                elif mode == 2:
                    _rec8(accs, stream, a, e, step, cq, w0, w1, w2)
                elif mode == 4:
                    _rec16(accs, stream, a, e, step, cq, w0, w1, w2)
                elif mode == 1:
                    _rec1(accs, stream, a, e, w0, w1, w2)
                else:
                    for p in range(a, e, step):
                        base = (np.int64(stream[p + cq]) & 255) * co
                        for j in range(co):
                            src = j // 3 if fac else j
                            accs[base + j] += _d(stream[p + src]) * w[t, j % 3]
            t = 0
            while t + 8 <= nd:
                _dense_update8(accd, stream[ids[t]:], stream[ids[t + 1]:], stream[ids[t + 2]:], stream[ids[t + 3]:],
                               stream[ids[t + 4]:], stream[ids[t + 5]:], stream[ids[t + 6]:], stream[ids[t + 7]:],
                               wx, t, block, co, div)
                t += 8
            while t + 4 <= nd:
                _dense_update4(accd, stream[ids[t]:], stream[ids[t + 1]:], stream[ids[t + 2]:], stream[ids[t + 3]:],
                               wx, t, block, co, div)
                t += 4
            while t < nd:
                _dense_update(accd, stream[ids[t]:], wx[t], block, co, div)
                t += 1
            v0 = b * block
            for i in range(min(block, nv - v0)):
                for j in range(co):
                    out[v0 + i, j] = (accd[j * block + i] + accs[i * rw + sidx[j]]) * scale[v0 + i, j]


def kernel_mode(cq: int, out_cols: int) -> int:
    """The :func:`_compact_kernel` mode of a group with ``cq`` codes and ``out_cols`` outputs."""
    if cq == 3 and out_cols == 3:
        return 0
    if out_cols == 3 * cq and cq == 1:
        return 1
    if out_cols == 3 * cq and 2 <= cq <= 8:
        return 2
    if out_cols == 3 * cq and 9 <= cq <= 16:
        return 4
    return 3


def relight_compact(c: Compact, scale, keep, lvals, out) -> None:
    """One group's products into ``out`` (V, Co) float32 from kept coefficients ``keep`` (L,)
    and their lighting values (L, 3) float32."""
    slots, w = c.slots(np.asarray(keep, np.int64), np.asarray(lvals, np.float32))
    _compact_kernel(c.off, c.kind, c.stream, scale, slots, w, c.cq, kernel_mode(c.cq, out.shape[1]), CBLOCK, out)
