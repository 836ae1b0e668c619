"""The sparse vector set of the bake: quantised transport vectors in CSR form, and their code.

Layout (see ``docs/cache-format.md``):

    offsets : (n + 1,) int64     row i owns entries offsets[i]:offsets[i+1]
    index   : (nnz,) uint16      flat wavelet coefficient index (face * R^2 + row * R + col)
    q       : (nnz,) or (nnz, C) int8   quantised values (square-root code)
    scale   : (n,) or (n, C) float32    per-row (per-channel) scale; value = q * |q| * scale
              or (n, 3C) for *colour-factored* vectors: column 3c + ch of an entry is
              q[:, c] * |q[:, c]| * scale[row, 3c + ch] (one colourless code per column
              c, the colour in the per-row scales; ``bake.transport.pack_colour_factored``)

Indices within a row are sorted ascending.  The code is ``bake.transport.quantise``'s
square-root compander, decoded as ``q |q| scale`` (:func:`decode`).

The lowest layer of the transport modules: ``bake.transport_kernels`` builds these
and ``bake.transport`` re-exports them, so neither imports the other's callers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SparseVectors:
    """Quantised sparse vectors in the CSR layout of the module docstring; ``bits`` of the code,
    ``size`` the length of the dense vectors (6 R^2)."""

    offsets: np.ndarray
    index: np.ndarray
    q: np.ndarray
    scale: np.ndarray
    bits: int
    size: int  # length of the dense vectors (6 R^2)

    def __sizeof__(self) -> int:  # what a Dask worker counts against its memory limit
        return object.__sizeof__(self) + sum(a.nbytes for a in (self.offsets, self.index, self.q, self.scale))

    @property
    def rows(self) -> int:
        return len(self.offsets) - 1

    @property
    def nnz(self) -> int:
        return int(self.offsets[-1])

    @property
    def factored(self) -> bool:
        """Colour-factored: three scale columns per code column (module docstring)."""
        return self.q.ndim == 2 and self.scale.ndim == 2 and self.scale.shape[1] == 3 * self.q.shape[1]

    def values(self) -> np.ndarray:
        """Dequantised values, (nnz,) or (nnz, C) float32 (C = scale columns)."""
        row = np.repeat(np.arange(self.rows), np.diff(self.offsets))
        code = decode(self.q)
        if self.factored:
            code = np.repeat(code, 3, axis=1)
        return code * self.scale[row]

    def dense(self, rows: slice | None = None) -> np.ndarray:
        """Dense float64 copy, (n, size) or (n, size, C)."""
        rows = rows or slice(0, self.rows)
        lo, hi, _ = rows.indices(self.rows)
        a, b = self.offsets[lo], self.offsets[hi]
        vals = self.values()[a:b].astype(np.float64)
        row = np.repeat(np.arange(hi - lo), np.diff(self.offsets[lo:hi + 1]))
        out = np.zeros((hi - lo, self.size) + self.scale.shape[1:])
        out[row, self.index[a:b].astype(np.int64)] = vals
        return out

    def arrays(self, prefix: str) -> dict[str, np.ndarray]:
        return {f"{prefix}_offsets": self.offsets, f"{prefix}_index": self.index,
                f"{prefix}_q": self.q, f"{prefix}_scale": self.scale}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], prefix: str, bits: int, size: int) -> "SparseVectors":
        return cls(arrays[f"{prefix}_offsets"], arrays[f"{prefix}_index"], arrays[f"{prefix}_q"],
                   arrays[f"{prefix}_scale"], bits, size)


def qmax(bits: int) -> int:
    """Largest quantised magnitude for signed ``bits``-bit values (6 -> 31, 7 -> 63, 8 -> 127)."""
    if bits not in (6, 7, 8):
        raise ValueError(f"--bits must be 6, 7 or 8, got {bits}")
    return (1 << (bits - 1)) - 1


def decode(q: np.ndarray) -> np.ndarray:
    """Square-root code -> value in units of the row scale: ``q |q|`` as float32."""
    x = np.asarray(q, dtype=np.float32)
    return x * np.abs(x)
