"""The oriented (two-plane) diffusion profiles: ``thin-dipole`` and ``thin-better-dipole``.

The base profile's constants (``bake.profiles.ProfileParams``: sigma_tr, z_r, z_v and
the weights w_E, w_phi) with both surface normals: the receiver reads the flux along
its own normal, and both sources are mirrored once more in the receiver's extrapolated
boundary, so that the two faces of a slab give the first pole pairs of the Donner-Jensen
multipole (docs/design.md, "thin parts").  ``evaluate_oriented`` is the numpy form
(``app.exact``'s reference and the tests); ``oriented_scalar`` its numba twin, which the
hierarchy's kernel inlines, and ``slab_disk_scalar`` / ``far_face_*`` the closed-form
disk integrals of the near-field rule (``bake.hierarchy``).  The closed forms of the
plane and disk integrals are in ``bake.profiles``' module docstring.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import ArrayLike

from .profiles import _SIG, _WE, _WPHI, _ZR, _ZV, KIND_BETTER_DIPOLE, ProfileParams

#: A real source beyond the receiver's plane (light crossing air) fades out over this
#: fraction of the deepest channel's z_r (``evaluate_oriented``).  Measured on the paper
#: teapot's rim: 0.25 brought the cyan back (a near-step in each channel), 1 does not.
FADE_DEPTH = 1.0


#: Exponent of ``image_weight`` (its docstring gives the measurement behind it).
IMAGE_POWER = 2.0


def image_weight(cos_io: ArrayLike) -> np.ndarray:
    """Weight of the receiver-plane images, ((1 - n_i . n_o) / 2)^IMAGE_POWER in [0, 1].

    0 when the two tangent planes coincide (a flat half-space: the classical dipole),
    1 when they face apart (the two faces of a slab: the multipole's first two pairs).
    The exponent 2 is the measured choice: in a white furnace (sigma_a = 0, eta = 1, a
    sphere of radius 22 mean free paths, brute force over the samples) the median
    total is 1.026 with exponent 1, 1.004 with 2 and 0.998 with 3 (1 is exact).
    """
    return np.clip(0.5 * (1.0 - np.asarray(cos_io, dtype=np.float64)), 0.0, 1.0) ** IMAGE_POWER


def evaluate_oriented(params: ProfileParams, x_o: ArrayLike, n_o: ArrayLike, x_i: ArrayLike,
                      n_i: ArrayLike) -> np.ndarray:
    """Two-plane diffusion response (mm^-2) of receivers (x_o, n_o) to sources (x_i, n_i).

    Broadcasting (..., 3) positions in mm and unit normals (a sample cluster may pass
    its area-weighted mean normal, of length <= 1) -> (..., 3) RGB.

    The classical dipole puts a real source at depth z_r below x_i and a negative
    image at height z_v above it, mirrored in the *source's* extrapolated boundary,
    and reads the exitant flux along that plane's normal at the Euclidean distance.
    In thin parts (the receiver on the far face) that flux is taken across the line
    joining the two points and the light that crosses the object is lost.  Here:

    * the flux is read along the receiver's normal: E = sum_k s_k ((x_o - p_k) . n_o)
      (1 + s d_k) e^{-s d_k} / d_k^3 (and the fluence term sum_k s_k e^{-s d_k} / d_k
      for the better dipole), s = sigma_tr, with the base profile's weights w_e, w_phi;
    * both sources are mirrored once more in the *receiver's* extrapolated boundary
      (the plane at z_b = (z_v - z_r) / 2 above x_o), with weight
      ``image_weight(n_i . n_o)``, so that the exit face also holds zero fluence.

    For coplanar points this is exactly the base profile; for the two faces of a flat
    slab of thickness T (n_o = -n_i) it is the pole pairs i = 0 and i = 1 of the
    Donner-Jensen 2005 multipole, i.e. the slab's transmission profile up to poles
    three thicknesses away.

    At a_r = (x_o - p_r) . n_o -> 0 the real source's flux is a spike of width a_r
    holding the slab's whole transmission 2 pi e^{-s a_r} (one sample carried 99% of a
    rim vertex's light on the paper teapot: docs/BENCHMARKS.md, bake version 13).  So
    where a_r < z_r (parts thinner than 2 z_r, folds) it is read at axial distance z_r
    (lateral distance kept) with strength e^{s (z_r - max(a_r, 0))}, which keeps its
    plane integral; coplanar points are unchanged.  A receiver that sees the real
    source from outside (light crossing air) fades out by one factor for all channels,
    1 + a_f / z_f with z_f = max z_r and a_f = (x_o - (x_i - z_f n_i)) . n_o, to nothing
    at a_f = -z_f (a per-channel switch at a_r = 0 made the rim's cyan).  No pole is read
    nearer than z_r (a virtual source can sit on a receiver across a gap).  The total is
    clamped at zero.  Only dipole constants are used ("burley" has none).
    """
    if params.kind == "burley":
        raise ValueError("the burley profile has no source geometry; use evaluate_profile")
    xo = np.asarray(x_o, dtype=np.float64)[..., None, :]
    no = np.asarray(n_o, dtype=np.float64)[..., None, :]
    xi = np.asarray(x_i, dtype=np.float64)[..., None, :]
    ni = np.asarray(n_i, dtype=np.float64)[..., None, :]
    s = params.sigma_tr[:, None]            # (3, 1): channel axis before the xyz axis
    z_r, z_v = params.z_r[:, None], params.z_v[:, None]
    z_b = 0.5 * (z_v - z_r)
    p_r = xi - z_r * ni                      # (..., 3 channels, 3 xyz)
    p_v = xi + z_v * ni
    w = image_weight(np.sum(ni * no, axis=-1))  # (..., 1) broadcast over channels
    flux = np.zeros(np.broadcast_shapes(p_r.shape, xo.shape, no.shape)[:-1])
    fluence = np.zeros_like(flux)
    z_f = float(params.z_r.max())            # one fade for all channels: the deepest source's
    a_f = np.sum((xo - (xi - z_f * ni)) * no, axis=-1)
    fade = np.clip(1.0 + a_f / (FADE_DEPTH * z_f), 0.0, 1.0)
    for p, strength in ((p_r, 1.0), (p_v, -1.0)):
        for mirrored in (False, True):
            if mirrored:  # image in the plane through x_o + z_b n_o with normal n_o
                h = np.sum((xo - p) * no, axis=-1) + z_b[:, 0]
                p = p + 2.0 * h[..., None] * no
                k = -strength * w
            else:
                k = strength
            d_vec = xo - p
            d2 = np.sum(d_vec * d_vec, axis=-1)
            a = np.sum(d_vec * no, axis=-1)
            if strength > 0 and not mirrored:  # the real source, widened within z_r of the plane
                near = a < z_r[:, 0]
                k = np.where(near, np.exp(s[..., 0] * (z_r[:, 0] - np.maximum(a, 0.0))), 1.0)
                d2 = np.where(near, np.maximum(d2 - a * a, 0.0) + z_r[:, 0] ** 2, d2)
                a = np.where(near, z_r[:, 0], a)
            d = np.sqrt(np.maximum(d2, z_r[:, 0] ** 2))   # no pole nearer than z_r
            e = np.exp(-s[..., 0] * d)
            flux = flux + k * a * (1.0 + s[..., 0] * d) * e / d**3
            fluence = fluence + k * e / d
    out = params.w_e * flux + params.w_phi * fluence
    return fade * np.maximum(out, 0.0)



@numba.njit(cache=True, inline="always")
def _pole(k, dist2, a, s, floor2):
    """One source of strength k: its flux along n_o and its fluence at distance sqrt(dist2),
    the distance floored at sqrt(floor2) (``evaluate_oriented``)."""
    d = math.sqrt(max(dist2, floor2))
    e = math.exp(-s * d)
    return k * a * (1.0 + s * d) * e / (d * d * d), k * e / d


@numba.njit(cache=True)
def oriented_scalar(packed: np.ndarray, channel: int, d2: float, dn_o: float, dn_i: float,
                    c_io: float, nn_i: float, kind_code: int) -> float:
    """Scalar ``evaluate_oriented`` (mm^-2) of one channel, from the pair's invariants.

    With D = x_o - x_i: d2 = |D|^2, dn_o = D . n_o, dn_i = D . n_i, c_io = n_i . n_o and
    nn_i = |n_i|^2 (1 for a sample, <= 1 for a cluster's mean normal); n_o is a unit
    vector.  Dipole kinds only (KIND_DIPOLE, KIND_BETTER_DIPOLE).  Cost: 4 sqrt + 4 exp.
    """
    s = packed[channel, _SIG]
    z_r = packed[channel, _ZR]
    z_v = packed[channel, _ZV]
    z_b = 0.5 * (z_v - z_r)
    w = min(max(0.5 * (1.0 - c_io), 0.0), 1.0) ** IMAGE_POWER
    # real source p_r = x_i - z_r n_i and negative image p_v = x_i + z_v n_i
    z_f = max(packed[0, _ZR], packed[1, _ZR], packed[2, _ZR])
    a_f = dn_o + z_f * c_io
    if a_f <= -FADE_DEPTH * z_f:
        return 0.0
    fade = min(1.0 + a_f / (FADE_DEPTH * z_f), 1.0)
    a_r = dn_o + z_r * c_io
    zr2 = z_r * z_r
    q_r = d2 + 2.0 * z_r * dn_i + z_r * z_r * nn_i
    a_v = dn_o - z_v * c_io
    q_v = d2 - 2.0 * z_v * dn_i + z_v * z_v * nn_i
    if a_r < z_r:  # widened to depth z_r, its plane integral kept (evaluate_oriented)
        f1, p1 = _pole(math.exp(s * (z_r - max(a_r, 0.0))), max(q_r - a_r * a_r, 0.0) + z_r * z_r, z_r, s, zr2)
    else:
        f1, p1 = _pole(1.0, q_r, a_r, s, zr2)
    f2, p2 = _pole(-1.0, q_v, a_v, s, zr2)
    flux = f1 + f2
    flu = p1 + p2
    if w > 0.0:
        # mirror images in the receiver's extrapolated plane (height z_b above x_o)
        h = a_r + z_b
        f3, p3 = _pole(-w, q_r - 4.0 * h * a_r + 4.0 * h * h, -a_r - 2.0 * z_b, s, zr2)
        h = a_v + z_b
        f4, p4 = _pole(w, q_v - 4.0 * h * a_v + 4.0 * h * h, -a_v - 2.0 * z_b, s, zr2)
        flux += f3 + f4
        flu += p3 + p4
    val = packed[channel, _WE] * flux
    if kind_code == KIND_BETTER_DIPOLE:
        val += packed[channel, _WPHI] * flu
    return fade * max(val, 0.0)


@numba.njit(cache=True)
def far_face_axis(packed: np.ndarray, channel: int, depth: float, floor: float) -> float:
    """Axial distance (mm) of the near rule's far-face coverage weight (``bake.hierarchy``):
    where ``oriented_scalar`` reads a slab's real source, max(depth - z_r, z_r), floored
    at ``floor`` (a sample spacing, so that the weight is well sampled)."""
    z_r = packed[channel, _ZR]
    return max(depth - z_r, z_r, floor)


@numba.njit(cache=True)
def far_face_weight(packed: np.ndarray, channel: int, b: float, lat2: float) -> float:
    """The far-face coverage weight at squared lateral distance ``lat2``: the flux of one
    pole at axial distance ``b`` (:func:`far_face_axis`)."""
    s = packed[channel, _SIG]
    d = math.sqrt(lat2 + b * b)
    return b * (1.0 + s * d) * math.exp(-s * d) / (d * d * d)


@numba.njit(cache=True)
def far_face_disk(packed: np.ndarray, channel: int, b: float, rho2: float) -> float:
    """The integral of :func:`far_face_weight` over the disk of squared radius ``rho2``."""
    s = packed[channel, _SIG]
    d_rho = math.sqrt(rho2 + b * b)
    return 2.0 * math.pi * (math.exp(-s * b) - b * math.exp(-s * d_rho) / d_rho)


@numba.njit(cache=True, inline="always")
def _disk_pole(k, a, s, rho):
    """Plane integrals over the disk r < rho of one pole of strength k at axial distance a:
    the flux term int a (1 + s d) e^{-s d} / d^3 2 pi r dr and the fluence term
    int e^{-s d} / d 2 pi r dr, d = sqrt(r^2 + a^2) (module docstring's closed forms)."""
    d_rho = math.sqrt(rho * rho + a * a)
    aa = abs(a)
    sign = 1.0 if a > 0.0 else (-1.0 if a < 0.0 else 0.0)
    flux = 2.0 * math.pi * (sign * math.exp(-s * aa) - a * math.exp(-s * d_rho) / d_rho)
    if s > 0.0:
        flu = 2.0 * math.pi * (math.exp(-s * aa) - math.exp(-s * d_rho)) / s
    else:
        flu = 2.0 * math.pi * (d_rho - aa)
    return k * flux, k * flu


@numba.njit(cache=True)
def slab_disk_scalar(packed: np.ndarray, channel: int, thickness: float, rho: float, kind_code: int) -> float:
    """Transmission of a flat slab through a disk: the plane integral of ``oriented_scalar``
    over sources on the far face (n_i = -n_o, depth ``thickness`` mm) within lateral
    radius ``rho`` mm of the point below the receiver.  The four poles of
    ``evaluate_oriented`` (image weight 1), in closed form, with its widened real
    source (thickness < 2 z_r) and its fade (times min(1, thickness / z_f), z_f the
    deepest channel's z_r).  Dipole kinds only.
    """
    s = packed[channel, _SIG]
    z_r = packed[channel, _ZR]
    z_v = packed[channel, _ZV]
    z_b = 0.5 * (z_v - z_r)
    if thickness <= 0.0:
        return 0.0
    z_f = max(packed[0, _ZR], packed[1, _ZR], packed[2, _ZR])
    fade = min(max(1.0 + (thickness - z_f) / (FADE_DEPTH * z_f), 0.0), 1.0)
    a_r = thickness - z_r
    a_v = thickness + z_v
    if a_r < z_r:  # the widened real source (evaluate_oriented)
        f1, p1 = _disk_pole(math.exp(s * (z_r - max(a_r, 0.0))), z_r, s, rho)
    else:
        f1, p1 = _disk_pole(1.0, a_r, s, rho)
    f2, p2 = _disk_pole(-1.0, a_v, s, rho)
    f3, p3 = _disk_pole(-1.0, -a_r - 2.0 * z_b, s, rho)
    f4, p4 = _disk_pole(1.0, -a_v - 2.0 * z_b, s, rho)
    val = packed[channel, _WE] * (f1 + f2 + f3 + f4)
    if kind_code == KIND_BETTER_DIPOLE:
        val += packed[channel, _WPHI] * (p1 + p2 + p3 + p4)
    return fade * max(val, 0.0)
