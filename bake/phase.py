"""Henyey-Greenstein phase function and its separable (Kautz-McCool) factorisation.

Single scattering (docs/design.md section 3, paper section 3.2-3.3) needs
``p(w_i, w_o) ~ sum_k g_k(w_i) h_k(w_o)`` so that the bake can fold the light
side ``g_k`` into K transport vectors and the renderer multiplies by the view
side ``h_k`` of the refracted view direction.

Direction convention (used by every function here):

* ``w_i`` points **toward the light**, i.e. it is the direction *from which*
  light arrives, exactly like the lighting cube-map directions.  Light therefore
  travels along ``-w_i``.
* ``w_o`` points **toward the viewer**, the direction in which scattered light
  travels.
* Inside the medium both are the *refracted* directions.
* The scattering-angle cosine is ``phase_cosine(w_i, w_o) = -dot(w_i, w_o)``; a
  forward-scattering medium (``g > 0``) is brightest for ``w_o = -w_i``, i.e. it
  sends light that enters from behind the object on toward the viewer.

Factorisation.  Both arguments are tabulated at the texel centres of one
``6 x R x R`` cube (``bake.cubemap`` layout, flat index ``face R^2 + row R + col``),
giving ``P[i, o] = p(-w_i . w_o)`` (sr^-1).  With texel solid angles ``dw`` (sr)
the symmetrically weighted ``M = diag(sqrt dw) P diag(sqrt dw)`` is the Nystrom
discretisation of the integral operator ``(K f)(w_i) = int p f(w_o) dw_o``, so its
SVD is the SVD in the L2(sphere) sense and its singular values approximate the
operator's: for HG, ``|g|^l`` with multiplicity ``2 l + 1`` (see
:func:`legendre_spectrum`; with our sign convention the eigenvalue of degree ``l``
is ``(-g)^l`` because ``Y_l(-w) = (-1)^l Y_l(w)``).

``M`` is exactly symmetric (``p`` depends only on the dot product and both sides
use the same cube and weights), so its SVD is computed from the symmetric
eigendecomposition ``M = Q diag(lam) Q^T`` (about 8x faster than a general SVD at
1536 x 1536): ``U = Q``, ``s = |lam|``, ``V = Q sign(lam)``, sorted by ``s``
descending.  The singular value is split evenly:

    g_k(w_i) = sqrt(s_k) U[i, k] / sqrt(dw_i),   h_k(w_o) = sqrt(s_k) V[o, k] / sqrt(dw_o),

so ``P[i, o] ~ sum_k g_k(w_i) h_k(w_o)`` pointwise at texel centres, and
``h_k = sign(lam_k) g_k``.  Sign rule (deterministic): the first flat texel at
which the weighted vector ``|U[:, k]|`` reaches half its maximum has ``g_k > 0``.

Degenerate groups.  Within a group of equal singular values the individual
``g_k`` are not unique (any rotation of the group is equally optimal); only full
groups give a rotation-invariant truncation.  The cube splits degree 2 into a
3-fold (T2g) and a 2-fold (Eg) group whose order depends on g (T2g first at
g = 0.5, Eg first at g = 0.9).  At g = 0.5 the paper's K = 6 (= 1 + 3 + 2) thus keeps
two of three exactly equal values: the kept pair depends on LAPACK rounding and
the reconstruction is anisotropic (tied to the cube axes).  A renderer must use
the view maps stored with the bake, never re-derived ones, and
:attr:`PhaseFactors.splits_degenerate_group` flags such truncations.  K = 1, 4,
9, 16, 25 keep complete degrees and split no group while the degrees' values stay
apart (true for the g we test, |g| <= 0.9).

Lookups (:meth:`PhaseFactors.view_weights`, :meth:`PhaseFactors.light_weights`)
are bilinear between texel centres *within a face*, clamped to the outermost
centres at the face border (like ``GL_CLAMP_TO_EDGE`` without seamless cube
filtering); at texel centres they return the table exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import NamedTuple

import numpy as np

from translume.bake.cubemap import bilinear_taps, texel_directions, texel_solid_angles

_INV_4PI = 1.0 / (4.0 * math.pi)

#: Singular values below ``COLLAPSE_RTOL * s_0`` are treated as zero: the
#: factorisation keeps fewer terms than requested (g = 0 keeps exactly one).
COLLAPSE_RTOL = 1e-9

#: Relative gap below which two singular values count as one degenerate group.
DEGENERACY_RTOL = 1e-6


def _check_g(g: float) -> float:
    g = float(g)
    if not -1.0 < g < 1.0:
        raise ValueError(f"Henyey-Greenstein g must lie in (-1, 1), got {g}")
    return g


def henyey_greenstein(cos_theta: np.ndarray | float, g: float) -> np.ndarray:
    """HG phase function (sr^-1), normalised to 1 over the sphere.

    ``p = (1 - g^2) / (4 pi (1 + g^2 - 2 g cos_theta)^{3/2})``.

    cos_theta : (...) float, cosine of the scattering angle (see :func:`phase_cosine`).
    g : mean cosine in (-1, 1); > 0 is forward scattering.
    Returns (...) float64.
    """
    g = _check_g(g)
    c = np.asarray(cos_theta, dtype=np.float64)
    return (1.0 - g * g) * _INV_4PI / (1.0 + g * g - 2.0 * g * c) ** 1.5


def phase_cosine(w_i: np.ndarray, w_o: np.ndarray) -> np.ndarray:
    """Scattering-angle cosine ``-dot(w_i, w_o)`` for unit directions ``(..., 3)``.

    ``w_i`` points toward the light, ``w_o`` toward the viewer (module docstring).
    Returns (...) float64 (broadcast shape).
    """
    return -np.sum(np.asarray(w_i, dtype=np.float64) * np.asarray(w_o, dtype=np.float64), axis=-1)


def tabulate_phase(g: float, resolution: int = 16) -> np.ndarray:
    """Pointwise HG table ``P[i, o] = p(-w_i . w_o)`` (sr^-1) at texel centres.

    Rows are light-side texels ``w_i``, columns view-side texels ``w_o``, both in
    flat cube order.  Returns (6 R^2, 6 R^2) float64.
    """
    d = texel_directions(resolution).reshape(-1, 3)
    cos = np.clip(-(d @ d.T), -1.0, 1.0)
    return henyey_greenstein(cos, g)


class LegendreSpectrum(NamedTuple):
    """Analytic spectrum of the HG kernel up to degree ``lmax``.

    coefficients : (lmax+1,) ``g^l`` = 2 pi int p(t) P_l(t) dt (HG Legendre moments).
    eigenvalues : ((lmax+1)^2,) signed operator eigenvalues ``(-g)^l`` under the
        ``-dot(w_i, w_o)`` convention, each repeated ``2 l + 1`` times.
    singular_values : ((lmax+1)^2,) ``|g|^l`` repeated ``2 l + 1`` times (descending).
    degrees : ((lmax+1)^2,) int, the degree ``l`` of each entry.
    """

    coefficients: np.ndarray
    eigenvalues: np.ndarray
    singular_values: np.ndarray
    degrees: np.ndarray


def legendre_spectrum(g: float, lmax: int) -> LegendreSpectrum:
    """Legendre moments of HG and the expected singular values of its factorisation.

    ``p(t) = sum_l (2l+1)/(4 pi) g^l P_l(t)``, so by Funk-Hecke the operator with
    kernel ``p(w . w')`` has eigenvalue ``g^l`` on every degree-``l`` spherical
    harmonic (multiplicity ``2 l + 1``); with the antipodal argument
    ``p(-w_i . w_o)`` it is ``(-g)^l``.
    """
    g = _check_g(g)
    if lmax < 0:
        raise ValueError(f"lmax must be >= 0, got {lmax}")
    ell = np.arange(lmax + 1)
    coeff = g ** ell.astype(np.float64)
    degrees = np.repeat(ell, 2 * ell + 1)
    return LegendreSpectrum(coefficients=coeff, eigenvalues=(-g) ** degrees.astype(np.float64),
                            singular_values=np.abs(g) ** degrees.astype(np.float64),
                            degrees=degrees)


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


def cube_table_lookup(table: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Bilinear within-face lookup of ``table (K, 6, R, R)`` at ``directions (..., 3)`` -> (..., K)
    (the taps of :func:`bake.cubemap.bilinear_taps`; float64)."""
    d = np.asarray(directions, dtype=np.float64)
    if d.shape[-1] != 3:
        raise ValueError(f"directions must have shape (..., 3), got {d.shape}")
    lead = d.shape[:-1]
    face, r0, c0, r1, c1, fx, fy = bilinear_taps(d.reshape(-1, 3), table.shape[-1])
    fx, fy = fx[:, None], fy[:, None]
    t = np.moveaxis(table, 0, -1)  # (6, R, R, K)
    out = ((1.0 - fy) * ((1.0 - fx) * t[face, r0, c0] + fx * t[face, r0, c1])
           + fy * ((1.0 - fx) * t[face, r1, c0] + fx * t[face, r1, c1]))
    return out.reshape(*lead, table.shape[0])


@dataclass(frozen=True, eq=False)
class PhaseFactors:
    """K-term separable HG factorisation ``p(w_i, w_o) ~ sum_k g_k(w_i) h_k(w_o)``.

    g : HG mean cosine.
    resolution : cube face resolution R of both tables.
    light : (K, 6, R, R) float64, ``g_k`` at texel centres (sr^-1/2 units: the
        product ``g_k h_k`` is in sr^-1); multiply by ``dw`` for transport vectors.
    view : (K, 6, R, R) float64, ``h_k`` at texel centres; ``h_k = +-g_k``.
    singular_values : (K,) kept singular values of the weighted kernel (descending).
    all_singular_values : (6 R^2,) every singular value of the weighted kernel.
    relative_error : relative Frobenius error of the K-term reconstruction of the
        *weighted* kernel ``M`` (= L2(sphere x sphere) relative error).
    terms : K actually kept (fewer than requested where the spectrum collapses).
    """

    g: float
    resolution: int
    light: np.ndarray
    view: np.ndarray
    singular_values: np.ndarray
    all_singular_values: np.ndarray
    relative_error: float
    terms: int

    def __post_init__(self) -> None:
        shape = (self.terms, 6, self.resolution, self.resolution)
        if self.light.shape != shape or self.view.shape != shape:
            raise ValueError(f"light/view must be {shape}, got {self.light.shape}, {self.view.shape}")
        if self.singular_values.shape != (self.terms,):
            raise ValueError("singular_values must have one entry per term")

    @property
    def splits_degenerate_group(self) -> bool:
        """True when the K-th and (K+1)-th singular values are equal (non-unique truncation)."""
        s = self.all_singular_values
        if self.terms >= s.size or s[self.terms - 1] <= COLLAPSE_RTOL * s[0]:
            return False
        gap = (s[self.terms - 1] - s[self.terms]) / s[self.terms - 1]
        return bool(gap < DEGENERACY_RTOL)

    def view_weights(self, directions: np.ndarray) -> np.ndarray:
        """``h_k`` at view directions ``(..., 3)`` (toward the viewer, refracted) -> (..., K).

        Bilinear between texel centres within a face, clamped at face borders;
        exact at texel centres.  Directions need not be normalised (non-zero).
        """
        return cube_table_lookup(self.view, directions)

    def light_weights(self, directions: np.ndarray) -> np.ndarray:
        """``g_k`` at light directions ``(..., 3)`` (toward the light) -> (..., K); same filter."""
        return cube_table_lookup(self.light, directions)

    def evaluate(self, w_i: np.ndarray, w_o: np.ndarray) -> np.ndarray:
        """Separable approximation of ``p`` (sr^-1) for directions ``(..., 3)`` (broadcast)."""
        return np.sum(self.light_weights(w_i) * self.view_weights(w_o), axis=-1)

    def reconstruct(self) -> np.ndarray:
        """Pointwise (unweighted) K-term table ``sum_k g_k(w_i) h_k(w_o)``: (6 R^2, 6 R^2).

        Rows are ``w_i`` texels, columns ``w_o`` texels, flat cube order; compare
        with :func:`tabulate_phase`.
        """
        n = 6 * self.resolution * self.resolution
        return self.light.reshape(self.terms, n).T @ self.view.reshape(self.terms, n)


@lru_cache(maxsize=4)
def _weighted_spectrum(g: float, resolution: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eigenpairs of the weighted kernel sorted by ``|lam|`` descending, sign-fixed.

    Returns (lam (N,), Q (N, N), sqrt_dw (N,)), read-only.
    """
    sqrt_dw = np.sqrt(texel_solid_angles(resolution).reshape(-1))
    m = sqrt_dw[:, None] * tabulate_phase(g, resolution) * sqrt_dw[None, :]
    m = 0.5 * (m + m.T)
    lam, q = np.linalg.eigh(m)
    order = np.argsort(-np.abs(lam), kind="stable")
    lam, q = lam[order], q[:, order]
    mag = np.abs(q)
    first = np.argmax(mag >= 0.5 * mag.max(axis=0, keepdims=True), axis=0)
    q = q * np.where(q[first, np.arange(q.shape[1])] < 0.0, -1.0, 1.0)
    return _readonly(lam), _readonly(q), _readonly(sqrt_dw)


def _tail_errors(s: np.ndarray) -> np.ndarray:
    """Relative Frobenius error after keeping K = 0..N terms of singular values ``s``: (N+1,)."""
    sq = s * s
    tail = np.concatenate([np.cumsum(sq[::-1])[::-1], [0.0]])
    return np.sqrt(tail / tail[0])


@lru_cache(maxsize=32)
def _factor_cached(g: float, terms: int, resolution: int) -> PhaseFactors:
    lam, q, sqrt_dw = _weighted_spectrum(g, resolution)
    s = np.abs(lam)
    kept = int(min(terms, np.count_nonzero(s > COLLAPSE_RTOL * s[0])))
    kept = max(kept, 1)
    root = np.sqrt(s[:kept])
    light = (q[:, :kept] * root / sqrt_dw[:, None]).T
    view = light * np.sign(lam[:kept])[:, None]
    shape = (kept, 6, resolution, resolution)
    return PhaseFactors(
        g=g,
        resolution=resolution,
        light=_readonly(light.reshape(shape)),
        view=_readonly(view.reshape(shape)),
        singular_values=_readonly(s[:kept].copy()),
        all_singular_values=_readonly(s.copy()),
        relative_error=float(_tail_errors(s)[kept]),
        terms=kept,
    )


def factor_phase(g: float, terms: int = 6, resolution: int = 16) -> PhaseFactors:
    """K-term separable factorisation of HG on a ``6 x R x R`` cube (cached, read-only).

    g : HG mean cosine in (-1, 1).
    terms : requested K >= 1; the result keeps fewer (``PhaseFactors.terms``) when
        singular values beyond them vanish (below ``COLLAPSE_RTOL`` relative), so
        ``g = 0`` (constant kernel ``1/(4 pi)``) always gives exactly one term.
    resolution : face resolution R (16 -> 1536 x 1536 kernel, ~0.5 s).
    The cache key is ``(round(g, 9), terms, resolution)``.
    """
    if int(terms) < 1:
        raise ValueError(f"terms must be >= 1, got {terms}")
    if int(resolution) < 1:
        raise ValueError(f"resolution must be >= 1, got {resolution}")
    g = round(_check_g(g), 9) + 0.0  # + 0.0 folds -0.0 into 0.0
    return _factor_cached(g, int(terms), int(resolution))


def reconstruction_errors(g: float, max_terms: int, resolution: int = 16) -> np.ndarray:
    """Relative Frobenius error of the weighted kernel for K = 1..max_terms: (max_terms,).

    Entry ``K - 1`` equals ``factor_phase(g, K, resolution).relative_error`` (K not
    collapsed); values past the rank are 0.
    """
    if int(max_terms) < 1:
        raise ValueError(f"max_terms must be >= 1, got {max_terms}")
    g = round(_check_g(g), 9) + 0.0
    lam, _, _ = _weighted_spectrum(g, int(resolution))
    err = _tail_errors(np.abs(lam))[1:]
    out = np.zeros(int(max_terms))
    n = min(out.size, err.size)
    out[:n] = err[:n]
    return out
