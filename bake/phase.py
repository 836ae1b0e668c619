"""Henyey-Greenstein phase function and the separable factorisation of single scattering's
angular kernel in the local frame.

Single scattering (docs/design.md section 3, paper section 3.2-3.3) needs its angular
kernel as ``sum_k g_k(w_i) h_k(w_o)`` so that the bake can fold the light side ``g_k``
into K transport vectors and the renderer multiplies by the view side ``h_k`` of the
refracted view direction.  The kernel (:func:`angular_kernel`) is

    K(w_i, w_o) = p(-w_i . w_o) cos_i / (cos_i + cos_o)

with ``cos_i = n . w_i`` and ``cos_o = n . w_o`` the refracted cosines.  The second factor
is the view-dependent part of the depth integral *along the refracted view ray* (Jensen et
al. 2001): in a half-space, light reaching depth z after z / cos_i and leaving after
z / cos_o gives ``int_0^inf exp(-sigma_t z (1/cos_i + 1/cos_o)) dz / cos_o =
cos_i / (sigma_t (cos_i + cos_o))``.  The paper (after Wang et al. 2005) integrates along
``-n`` instead, ``cos_i / (sigma_t (cos_i + 1))``, the same at normal view and up to 1 +
1/cos_i times too dark at grazing view: single scattering of a backlit thin torus came out
2.9 times darker than the path tracer's.  Since bake version 15 the bake keeps the light
side of the ``-n`` integral times ``1 + 1/cos_i`` (:mod:`bake.single`) and this factor
carries the rest, so the product is the half-space formula along the view ray for thick
parts and the paper's formula at normal view for any thickness.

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

Where the factorisation must hold.  Both arguments are refracted directions at the
same vertex, so both lie in the cone ``theta <= theta_c = asin(1 / eta)`` about the
vertex normal (the whole upper hemisphere for ``eta <= 1``).  The factorisation is
therefore made on that cone in the vertex's own frame (:func:`bake.spherical.tangent_frame`),
not on the whole sphere.  On the sphere the optimal K terms are the spherical harmonics of
degree <= l (K = 9: l <= 2), and with g = 0.5 their truncation puts the back-scattering
that single scattering reads (scattering cosines in ``[-1, -cos 2 theta_c]``) 2-3x too
bright: single scattering of a half-space under a white sky came out 53% too bright at
normal view and 12% too dark at grazing view.  On the cone, K = 9 held HG alone within 0.7%
at every pair of directions (g = 0.5, eta = 1.3; 1.6% at g = 0.9).

Factorisation.  With ``rho = sin theta`` and azimuth phi in the frame, the phase function is
``p = sum_m a_m(rho_i, rho_o) cos(m (phi_i - phi_o))`` (``a_m``: the azimuthal Fourier
coefficients, by the trapezoid rule over :data:`AZIMUTH_NODES`), and
``cos(m (phi_i - phi_o)) = cos m phi_i cos m phi_o + sin m phi_i sin m phi_o``.  The depth
weight depends on rho_i and rho_o alone, so the kernel's modes are
``k_m = a_m(rho_i, rho_o) cos_i / (cos_i + cos_o)``, no longer symmetric; the singular
triplets ``(s, f_i, f_o)`` of each ``k_m`` under the cone's solid angle (Gauss-Legendre in
``cos theta``, where ``rho d rho / sqrt(1 - rho^2) = -d cos theta`` is uniform, times the
azimuth's ``2 pi`` for m = 0 and ``pi`` otherwise: the operator's singular values in
L2(cone)) give the terms.  Terms are
taken by ``s`` descending until the relative L2 error (at the quadrature nodes) is within
:data:`PHASE_TOLERANCE` or K are kept; m > 0 gives two terms (cos and sin) with the same ``s``, always kept together,
so the truncated kernel still depends on ``phi_i - phi_o`` alone and does not depend on the
choice of tangent.  With ``az`` the azimuth factor:

    g_k(w) = sqrt(s / az) f_i(rho) trig_k(m phi),   h_k(w) = sqrt(s / az) f_o(rho) trig_k(m phi),

``trig`` cos (``modes[k] = m >= 0``) or sin (``modes[k] = -m``).  The radial functions
are extended from the quadrature nodes by the Nystrom formula onto
:data:`TABLE_NODES` nodes uniform in ``rho`` from 0 to ``rho_max`` (``1 / eta``, or 1),
interpolated linearly (:func:`bake.spherical.cone_taps`, :func:`bake.spherical.cone_trig`,
:func:`bake.spherical.cone_radial`).
Sign rule (deterministic): the first node at which ``|f_i|`` reaches half its maximum has
``f_i > 0`` (``f_o`` takes the same sign).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
import numpy as np

from translume.bake.spherical import tangent_frames

_INV_4PI = 1.0 / (4.0 * math.pi)

#: Singular values below ``COLLAPSE_RTOL * s_0`` are treated as zero: the
#: factorisation keeps fewer terms than requested.
COLLAPSE_RTOL = 1e-9
#: No more terms are kept once the relative L2 error of the kernel is at most this
#: (g = 0 keeps one term at eta = 1.3 (0.41%), four at eta = 1 (0.21%); g = 0.5 keeps
#: eight of nine at eta = 1.3 (0.13%)).
PHASE_TOLERANCE = 0.005

#: Nodes of the radial tables, uniform in rho = sin(theta) from 0 to the cone's edge (1025
#: since bake version 15: at 129 the depth weight's steep grazing edge for eta <= 1, where
#: 1% of rho holds 14% of the solid angle, came out 1-3% dark in the hemispherical integral;
#: 0.1-0.5% at 1025, whose last interval still spans cos 0-0.044).
TABLE_NODES = 1025
#: Gauss-Legendre nodes in cos(theta) of the factorisation.
RADIAL_NODES = 64
#: Trapezoid nodes in azimuth of the factorisation (spectrally accurate: periodic).
AZIMUTH_NODES = 256
#: Highest azimuthal order considered.
MAX_MODE = 24
#: Smallest cone edge a stored factorisation may have: ``1 / eta`` at the largest relative
#: index a material accepts (3).
MIN_RHO_MAX = 1.0 / 3.0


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


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


def cone_radius(eta: float) -> float:
    """``rho_max = sin(theta_c)``: ``1 / eta`` for eta > 1, else 1 (the whole hemisphere)."""
    eta = float(eta)
    if not eta > 0.0:
        raise ValueError(f"eta must be > 0, got {eta}")
    return 1.0 / eta if eta > 1.0 else 1.0


def _max_mode(modes) -> int:
    return int(np.abs(np.asarray(modes)).max(initial=0))


def _trig_index(modes) -> np.ndarray:
    m = np.asarray(modes, np.int64)
    return np.where(m >= 0, m, _max_mode(m) - m)


def cone_lookup(table: np.ndarray, modes: np.ndarray, rho_max: float, directions: np.ndarray,
                normals: np.ndarray) -> np.ndarray:
    """The terms of a cone factorisation at refracted unit ``directions (..., 3)`` about unit
    ``normals (..., 3)`` (broadcast) -> (..., K) float64.

    table : (K, TABLE_NODES) radial values on rho uniform in ``[0, rho_max]``;
    modes : (K,) int, m (cos m phi) or -m (sin m phi).  The numpy twin of the kernels'
    :func:`bake.spherical.cone_taps`, :func:`bake.spherical.cone_trig` and
    :func:`bake.spherical.cone_radial`.
    """
    d, n = np.broadcast_arrays(np.asarray(directions, np.float64), np.asarray(normals, np.float64))
    if d.shape[-1:] != (3,):
        raise ValueError(f"directions must have shape (..., 3), got {d.shape}")
    t, b = tangent_frames(n)
    x = np.sum(d * t, axis=-1)
    y = np.sum(d * b, axis=-1)
    table = np.asarray(table, np.float64)
    nodes = table.shape[1]
    f = np.hypot(x, y) * ((nodes - 1) / rho_max)
    j = np.minimum(f.astype(np.int64), nodes - 2)
    fr = np.minimum(f - j, 1.0)
    radial = table[:, j] + fr * (table[:, j + 1] - table[:, j])          # (K, ...)
    phi = np.arctan2(y, x)
    m = np.abs(np.asarray(modes)).reshape((-1,) + (1,) * phi.ndim)
    trig = np.where((np.asarray(modes) >= 0).reshape(m.shape), np.cos(m * phi), np.sin(m * phi))
    return np.moveaxis(radial * trig, 0, -1)


@dataclass(frozen=True, eq=False)
class PhaseView:
    """The view side of a factorisation as a bake stores it (``phase_view``, ``phase_modes``,
    meta ``phase_rho_max``): what a renderer needs for ``h_k``.

    table : (K, TABLE_NODES) float32 radial part of ``h_k``; modes : (K,) int32;
    rho_max : the cone's edge.
    """

    table: np.ndarray
    modes: np.ndarray
    rho_max: float

    def __post_init__(self) -> None:
        t = np.asarray(self.table)
        if t.ndim != 2 or t.shape[1] < 2 or np.shape(self.modes) != (t.shape[0],):
            raise ValueError(f"a phase view needs (K, nodes >= 2) tables and K modes, got {t.shape} "
                             f"and {np.shape(self.modes)}")
        if not MIN_RHO_MAX <= float(self.rho_max) <= 1.0:
            raise ValueError(f"the cone's edge rho_max must lie in [{MIN_RHO_MAX:.4f}, 1], got {self.rho_max}")

    @property
    def terms(self) -> int:
        return int(np.shape(self.table)[0])

    @property
    def max_mode(self) -> int:
        return _max_mode(self.modes)

    @property
    def trig_index(self) -> np.ndarray:
        return _trig_index(self.modes)

    @property
    def inv_step(self) -> float:
        return (np.shape(self.table)[1] - 1) / float(self.rho_max)

    def view_weights(self, directions: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """``h_k`` at refracted view directions ``(..., 3)`` about ``normals`` -> (..., K)."""
        return cone_lookup(self.table, self.modes, float(self.rho_max), directions, normals)


@dataclass(frozen=True, eq=False)
class PhaseFactors:
    """K-term separable factorisation of the angular kernel (HG times the depth weight) on the
    refraction cone (module docstring).

    g : HG mean cosine; eta : relative index of the medium (sets the cone).
    rho_max : the cone's edge, ``sin(theta_c)`` (:func:`cone_radius`).
    light : (K, TABLE_NODES) float64 radial part of ``g_k`` (sr^-1/2: the product
        ``g_k h_k`` is in sr^-1); multiply by ``dw`` for transport vectors.
    view : (K, TABLE_NODES) float64 radial part of ``h_k``.
    modes : (K,) int32 azimuthal order of each term: m for ``cos(m phi)``, -m for ``sin(m phi)``.
    singular_values : (K,) the kept singular values (descending; a pair for each m > 0).
    all_singular_values : every singular value computed, with the multiplicity of the terms.
    relative_error : relative L2(cone x cone) error of the K-term kernel at the quadrature
        nodes (the linear interpolation of the radial tables adds to it near grazing for
        eta <= 1, where 1% of rho holds 14% of the solid angle: up to about 3% there).
    terms : K actually kept (fewer than requested where the error is within
        PHASE_TOLERANCE first, where the spectrum collapses, or where one slot is left and
        the next term is a (cos, sin) pair).
    """

    g: float
    eta: float
    rho_max: float
    light: np.ndarray
    view: np.ndarray
    modes: np.ndarray
    singular_values: np.ndarray
    all_singular_values: np.ndarray
    relative_error: float
    terms: int

    def __post_init__(self) -> None:
        shape = (self.terms, TABLE_NODES)
        if self.light.shape != shape or self.view.shape != shape:
            raise ValueError(f"light/view must be {shape}, got {self.light.shape}, {self.view.shape}")
        if self.modes.shape != (self.terms,) or self.singular_values.shape != (self.terms,):
            raise ValueError("modes and singular_values must have one entry per term")

    @property
    def inv_step(self) -> float:
        """``1 /`` the spacing of the radial tables' nodes in rho."""
        return (TABLE_NODES - 1) / self.rho_max

    @property
    def max_mode(self) -> int:
        """The largest azimuthal order ``M`` of the terms."""
        return _max_mode(self.modes)

    @property
    def trig_index(self) -> np.ndarray:
        """(K,) int64: each term's entry of :func:`bake.spherical.cone_trig`'s array, ``m``
        for ``cos(m phi)`` and ``M + m`` for ``sin(m phi)``."""
        return _trig_index(self.modes)

    def view_weights(self, directions: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """``h_k`` at refracted view directions ``(..., 3)`` (unit, toward the viewer) about
        unit ``normals`` -> (..., K)."""
        return cone_lookup(self.view, self.modes, self.rho_max, directions, normals)

    def view_side(self) -> PhaseView:
        """The view side as a bake stores it (float32 tables)."""
        return PhaseView(self.view.astype(np.float32), self.modes, self.rho_max)

    def light_weights(self, directions: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """``g_k`` at refracted light directions ``(..., 3)`` (unit, toward the light) -> (..., K)."""
        return cone_lookup(self.light, self.modes, self.rho_max, directions, normals)

    def evaluate(self, w_i: np.ndarray, w_o: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """Separable approximation of :func:`angular_kernel` (sr^-1) for refracted directions
        ``(..., 3)`` at ``normals`` (broadcast)."""
        return np.sum(self.light_weights(w_i, normals) * self.view_weights(w_o, normals), axis=-1)


def _azimuthal_modes(g: float, rho_a: np.ndarray, rho_b: np.ndarray, mmax: int) -> np.ndarray:
    """``a_m(rho_a, rho_b)`` for m = 0..mmax: (mmax + 1, len(rho_a), len(rho_b)) float64.

    The trapezoid rule in azimuth is a real FFT (p is even in the azimuth difference); rows
    of ``rho_a`` go in blocks so that the (rows, len(rho_b), AZIMUTH_NODES) temporaries stay
    near 16 MB whatever the table size."""
    dphi = 2.0 * math.pi * np.arange(AZIMUTH_NODES) / AZIMUTH_NODES
    ua, ub = np.sqrt(1.0 - rho_a * rho_a), np.sqrt(1.0 - rho_b * rho_b)
    out = np.empty((mmax + 1, len(rho_a), len(rho_b)))
    rows = max(1, (1 << 21) // max(1, len(rho_b) * AZIMUTH_NODES))
    for lo in range(0, len(rho_a), rows):
        hi = min(len(rho_a), lo + rows)
        dot = ua[lo:hi, None, None] * ub[None, :, None] + rho_a[lo:hi, None, None] * rho_b[None, :, None] * np.cos(dphi)
        p = henyey_greenstein(np.clip(-dot, -1.0, 1.0), g)
        out[:, lo:hi] = np.moveaxis(np.fft.rfft(p, axis=2).real[:, :, :mmax + 1], 2, 0)
    out /= AZIMUTH_NODES
    out[1:] *= 2.0
    return out


def depth_weight(cos_i: np.ndarray | float, cos_o: np.ndarray | float) -> np.ndarray:
    """``cos_i / (cos_i + cos_o)``: the view-dependent part of the depth integral along the
    refracted view ray (module docstring), for refracted cosines in [0, 1]; 0 where both are 0."""
    ci = np.asarray(cos_i, dtype=np.float64)
    co = np.asarray(cos_o, dtype=np.float64)
    s = ci + co
    return np.where(s > 0.0, ci / np.where(s > 0.0, s, 1.0), 0.0)


def angular_kernel(w_i: np.ndarray, w_o: np.ndarray, normals: np.ndarray, g: float) -> np.ndarray:
    """What :func:`factor_phase` factorises, exactly: ``p(-w_i . w_o) cos_i / (cos_i + cos_o)``
    (sr^-1) for refracted unit directions ``(..., 3)`` (``w_i`` toward the light, ``w_o``
    toward the viewer) about unit ``normals`` (broadcast)."""
    n = np.asarray(normals, dtype=np.float64)
    ci = np.sum(np.asarray(w_i, dtype=np.float64) * n, axis=-1)
    co = np.sum(np.asarray(w_o, dtype=np.float64) * n, axis=-1)
    return henyey_greenstein(np.clip(phase_cosine(w_i, w_o), -1.0, 1.0), g) * depth_weight(ci, co)


def _sign_rule(f: np.ndarray) -> float:
    """+1 or -1: the first node at which ``|f|`` reaches half its maximum becomes positive."""
    big = np.abs(f)
    return -1.0 if f[np.argmax(big >= 0.5 * big.max())] < 0.0 else 1.0


@lru_cache(maxsize=32)
def _factor_cached(g: float, terms: int, eta: float) -> PhaseFactors:
    rho_max = cone_radius(eta)
    # Gauss-Legendre in cos(theta), where the cone's solid angle is uniform (d rho rho /
    # sqrt(1 - rho^2) = -d cos): no end-point singularity at rho = 1 (eta <= 1)
    x, w = np.polynomial.legendre.leggauss(RADIAL_NODES)
    c_min = math.sqrt(1.0 - rho_max * rho_max)
    cos_n = c_min + 0.5 * (1.0 - c_min) * (x + 1.0)
    rho = np.sqrt(1.0 - cos_n * cos_n)
    wt = 0.5 * (1.0 - c_min) * w                                # solid angle per unit azimuth
    sw = np.sqrt(wt)
    # the kernel's azimuthal modes, a_m(rho_i, rho_o) cos_i / (cos_i + cos_o)
    k_nodes = _azimuthal_modes(g, rho, rho, MAX_MODE) * depth_weight(cos_n[:, None], cos_n[None, :])[None]
    cands = []  # (singular value, m, rank, light side f_i, view side f_o at the nodes)
    for m in range(MAX_MODE + 1):
        az = 2.0 * math.pi if m == 0 else math.pi
        u, s, vt = np.linalg.svd(sw[:, None] * k_nodes[m] * sw[None, :] * az)
        for r in range(len(s)):
            cands.append((float(s[r]), m, len(cands), u[:, r] / sw, vt[r] / sw))
    cands.sort(key=lambda c: (-c[0], c[1], c[2]))
    s0 = cands[0][0]
    every = np.array([c[0] for c in cands for _ in range(1 if c[1] == 0 else 2)])
    total = float(np.sum(every ** 2))
    chosen, used, kept = [], 0, 0.0
    for c in cands:
        need = 1 if c[1] == 0 else 2
        if math.sqrt(max(0.0, 1.0 - kept / total)) <= PHASE_TOLERANCE:
            break  # the terms so far are within the tolerance
        if c[0] <= COLLAPSE_RTOL * s0 or used == terms:
            break
        if used + need > terms:
            continue  # a (cos, sin) pair in the last slot: a later m = 0 term may fill it
        chosen.append(c)
        used += need
        kept += need * c[0] ** 2
    grid = np.linspace(0.0, rho_max, TABLE_NODES)
    top = max(c[1] for c in chosen)
    a_grid = _azimuthal_modes(g, grid, rho, top)   # (m, grid, node); a_m is symmetric
    c_grid = np.sqrt(1.0 - grid * grid)
    k_light = a_grid * depth_weight(c_grid[:, None], cos_n[None, :])[None]                # (m, grid rho_i, node rho_o)
    k_view = np.swapaxes(a_grid, 1, 2) * depth_weight(cos_n[:, None], c_grid[None, :])[None]  # (m, node, grid)
    light, view, modes, svals = [], [], [], []
    for sv, m, _, fi, fo in chosen:
        az = 2.0 * math.pi if m == 0 else math.pi
        # Nystrom extension onto the grid: f_i = (az/s) K f_o, f_o = (az/s) K^T f_i (cone measure)
        ext_i = k_light[m] @ (wt * fo) * (az / sv)
        ext_o = (wt * fi) @ k_view[m] * (az / sv)
        sign = _sign_rule(ext_i)
        scale = math.sqrt(sv / az) * sign
        for mode in ((0,) if m == 0 else (m, -m)):
            light.append(scale * ext_i)
            view.append(scale * ext_o)
            modes.append(mode)
            svals.append(sv)
    return PhaseFactors(g=g, eta=eta, rho_max=rho_max, light=_readonly(np.array(light)),
                        view=_readonly(np.array(view)), modes=_readonly(np.array(modes, dtype=np.int32)),
                        singular_values=_readonly(np.array(svals)), all_singular_values=_readonly(every),
                        relative_error=float(math.sqrt(max(0.0, 1.0 - kept / total))), terms=len(modes))


def factor_phase(g: float, terms: int = 9, eta: float = 1.3) -> PhaseFactors:
    """K-term separable factorisation of :func:`angular_kernel` (HG times the depth weight) on
    the refraction cone of ``eta`` (cached, read-only).

    g : HG mean cosine in (-1, 1); eta : relative index (> 0; the cone is the hemisphere
    for eta <= 1).  terms : requested K >= 1 (at most); the result keeps fewer
    (``PhaseFactors.terms``) where the relative L2 error is within
    :data:`PHASE_TOLERANCE` with fewer, where singular values beyond them vanish (below
    ``COLLAPSE_RTOL`` relative) or where the one slot left would split a (cos, sin) pair.  The cache key is
    ``(round(g, 9), terms, round(eta, 9))``.
    """
    if int(terms) < 1:
        raise ValueError(f"terms must be >= 1, got {terms}")
    g = round(_check_g(g), 9) + 0.0  # + 0.0 folds -0.0 into 0.0
    cone_radius(eta)
    return _factor_cached(g, int(terms), round(float(eta), 9))
