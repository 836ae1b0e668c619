"""Fresnel terms and radial diffusion profiles R_d(r) behind one interface.

Units: distances in mm, coefficients in mm^-1, R_d(r) in mm^-2 (exitant flux per
unit incident power per unit area, normal incidence, semi-infinite flat medium).

Profiles (``PROFILE_NAMES``):

* ``"dipole"``: classical dipole, Jensen, Marschner, Levoy, Hanrahan 2001, "A
  Practical Model for Subsurface Light Transport" (SIGGRAPH), eq. 3 of our paper;
  exactly the form of docs/design.md section 3.
* ``"better-dipole"``: E. d'Eon 2012, "A Better Dipole" (technical report,
  eugenedeon.com/pdfs/betterdipole.pdf): Grosjean's diffusion coefficient
  D = (2 sigma_a + sigma_s') / (3 sigma_t'^2), boundary from the Fresnel moments
  C1, C2 (polynomial fits of d'Eon & Irving 2011, "A Quantized-Diffusion Model for
  Rendering Translucent Materials", ACM TOG 30(4)), and exitance = fluence and flux
  terms.  Cross-checked against pbrt-v3 ``BeamDiffusionMS``/``FresnelMoment1,2`` and
  appleseed's ``BetterDipoleBSSRDF``.
* ``"burley"``: P. Christensen & B. Burley 2015, "Approximate Reflectance Profiles for
  Efficient Subsurface Scattering" (Pixar technical memo 15-04), normalized diffusion
  with the searchlight fit s = 1.85 - A + 7 |A - 0.8|^3 and d = l / s, l = 1/sigma_t'.
  The surface albedo A is set to the classical dipole's total diffuse reflectance of
  the same material and eta, so "burley" redistributes the dipole's energy with a
  different radial shape (Burley's paper gives no albedo-from-coefficients fit).

Closed forms used for plane (``2 pi r dr``) and disk integrals, with
d(r) = sqrt(r^2 + z^2), s >= 0, d_rho = d(rho):

    int_0^rho e^{-s d}/d 2 pi r dr            = 2 pi (e^{-s z} - e^{-s d_rho}) / s
    int_0^rho z (1 + s d) e^{-s d}/d^3 2 pi r dr = 2 pi (e^{-s z} - z e^{-s d_rho} / d_rho)

(substitute r dr = d dd; the second integrand is -z d/dd[e^{-s d}/d]).  Letting
rho -> inf gives 2 pi e^{-s z}/s and 2 pi e^{-s z}.  For the Burley profile
int_0^rho 2 pi r R dr = A (1 - e^{-rho/d}/4 - 3 e^{-rho/(3d)}/4).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import ArrayLike

from translume.material import Material

PROFILE_NAMES: tuple[str, ...] = ("dipole", "better-dipole", "burley", "thin-dipole", "thin-better-dipole")

#: Profiles that use both surface normals (``ProfileParams.oriented``): the base
#: profile's constants with the two-plane geometry of ``bake.oriented.evaluate_oriented``.
ORIENTED_PROFILES: dict[str, str] = {"thin-dipole": "dipole", "thin-better-dipole": "better-dipole"}

#: Profiles whose diffusion term leaves out the first order of scattering when single
#: scattering is added (``app.relight.multiple_view_table``); the others add both, as
#: Jensen et al. 2001 and the paper do.
SUBTRACTS_SINGLE: frozenset[str] = frozenset(ORIENTED_PROFILES)

#: The profile a bake uses unless told otherwise (chosen by docs/ACCURACY.md).
DEFAULT_PROFILE = "thin-dipole"

#: ``kind_code`` values for the numba kernels (index into ``PROFILE_NAMES``).
KIND_DIPOLE = 0
KIND_BETTER_DIPOLE = 1
KIND_BURLEY = 2

#: Columns of ``ProfileParams.as_array()`` (one row per RGB channel).
PACKED_COLUMNS: tuple[str, ...] = ("sigma_tr", "z_r", "z_v", "w_phi", "w_e",
                                   "burley_inv_d", "burley_w")
_SIG, _ZR, _ZV, _WPHI, _WE, _BINV, _BW = range(7)  # (also read by bake.oriented)

_INV_4PI = 1.0 / (4.0 * math.pi)


# --------------------------------------------------------------------------- Fresnel
def fresnel_reflectance(eta: ArrayLike, cos_i: ArrayLike) -> np.ndarray:
    """Unpolarised dielectric Fresnel reflectance, light arriving from index 1.

    eta   : relative index (medium / outside), scalar or array broadcastable with cos_i;
            eta < 1 models light leaving a denser medium (total internal reflection -> 1).
    cos_i : cosine of the incident angle to the normal, any shape, clipped to [0, 1].
    Returns F_r in [0, 1] with the broadcast shape; exactly 0 where eta == 1.
    """
    c = np.clip(np.asarray(cos_i, dtype=np.float64), 0.0, 1.0)
    e = np.asarray(eta, dtype=np.float64)
    e, c = np.broadcast_arrays(e, c)
    sin2_t = (1.0 - c * c) / (e * e)
    tir = sin2_t >= 1.0
    cos_t = np.sqrt(np.maximum(1.0 - sin2_t, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        r_s = (c - e * cos_t) / (c + e * cos_t)
        r_p = (e * c - cos_t) / (e * c + cos_t)
        f = 0.5 * (r_s * r_s + r_p * r_p)
    f = np.where(tir, 1.0, f)
    return np.where(e == 1.0, 0.0, f)


def fresnel_transmittance(eta: ArrayLike, cos_i: ArrayLike) -> np.ndarray:
    """Fresnel transmittance F_t = 1 - F_r (same arguments and shape as ``fresnel_reflectance``)."""
    return 1.0 - fresnel_reflectance(eta, cos_i)


@numba.njit(cache=True)
def fresnel_reflectance_scalar(eta: float, cos_i: float) -> float:
    """Scalar, numba-jitted ``fresnel_reflectance`` (for use inside kernels)."""
    if eta == 1.0:
        return 0.0
    c = min(max(cos_i, 0.0), 1.0)
    sin2_t = (1.0 - c * c) / (eta * eta)
    if sin2_t >= 1.0:
        return 1.0
    return fresnel_reflectance_cos(eta, c, math.sqrt(1.0 - sin2_t))


@numba.njit(cache=True, inline="always")
def fresnel_reflectance_cos(eta: float, c: float, cos_t: float) -> float:
    """F_r from the incidence cosine ``c`` in (0, 1] and the refracted cosine ``cos_t``
    (:func:`fresnel_reflectance_scalar`'s formula, for a kernel that has cos_t already;
    cos_t = 0 past the critical angle gives 1, eta = 1 with cos_t = c gives 0)."""
    r_s = (c - eta * cos_t) / (c + eta * cos_t)
    r_p = (eta * c - cos_t) / (eta * c + cos_t)
    return 0.5 * (r_s * r_s + r_p * r_p)


@numba.njit(cache=True)
def fresnel_transmittance_scalar(eta: float, cos_i: float) -> float:
    """Scalar, numba-jitted F_t = 1 - F_r."""
    return 1.0 - fresnel_reflectance_scalar(eta, cos_i)


def diffuse_fresnel_reflectance(eta: ArrayLike) -> np.ndarray | float:
    """Jensen 2001's fit F_dr = -1.440/eta^2 + 0.710/eta + 0.668 + 0.0636 eta.

    This is the hemispherical (cosine-weighted) reflectance seen from *inside* a medium
    of relative index eta > 1, i.e. 2 int_0^1 F_r(1/eta, mu) mu dmu (fit of Egan and
    Hilgeman; meaningless for eta < 1).  Returns a float for scalar input.
    """
    e = np.asarray(eta, dtype=np.float64)
    f = -1.440 / (e * e) + 0.710 / e + 0.668 + 0.0636 * e
    return float(f) if f.ndim == 0 else f


def fresnel_moments(eta: ArrayLike) -> tuple[np.ndarray | float, np.ndarray | float]:
    """(2 C1, 3 C2): fits of d'Eon & Irving 2011 (eq. in sec. 5) for the Fresnel moments.

    C_i(eta) = int_0^1 F_r(1/eta, mu) mu^i dmu, the moments of the reflectance of the
    boundary for light inside a medium of relative index eta.  2 C1 is close to
    ``diffuse_fresnel_reflectance``.  Returns floats for scalar input.
    """
    e = np.asarray(eta, dtype=np.float64)
    lo = e < 1.0
    two_c1 = np.where(
        lo,
        0.919317 - 3.4793 * e + 6.75335 * e**2 - 7.80989 * e**3 + 4.98554 * e**4
        - 1.36881 * e**5,
        -9.23372 + 22.2272 * e - 20.9292 * e**2 + 10.2291 * e**3 - 2.54396 * e**4
        + 0.254913 * e**5)
    three_c2 = np.where(
        lo,
        0.828421 - 2.62051 * e + 3.36231 * e**2 - 1.95284 * e**3 + 0.236494 * e**4
        + 0.145787 * e**5,
        -1641.1 + 135.926 / e**3 - 656.175 / e**2 + 1376.53 / e + 1213.67 * e
        - 568.556 * e**2 + 164.798 * e**3 - 27.0181 * e**4 + 1.91826 * e**5)
    if two_c1.ndim == 0:
        return float(two_c1), float(three_c2)
    return two_c1, three_c2


def burley_scaling(albedo: ArrayLike) -> np.ndarray:
    """Christensen-Burley searchlight fit s(A) = 1.85 - A + 7 |A - 0.8|^3 (dimensionless)."""
    a = np.asarray(albedo, dtype=np.float64)
    return 1.85 - a + 7.0 * np.abs(a - 0.8) ** 3


# -------------------------------------------------------------------------- params
def _ro(a: ArrayLike) -> np.ndarray:
    out = np.array(a, dtype=np.float64).reshape(3)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class ProfileParams:
    """Per-channel precomputed profile constants (every array is (3,), read-only float64).

    Dipole family:  R_d(r) = w_phi (e^{-s d_r}/d_r - e^{-s d_v}/d_v)
                           + w_e [z_r (1 + s d_r) e^{-s d_r}/d_r^3 + z_v (1 + s d_v) e^{-s d_v}/d_v^3]
    with s = sigma_tr, d_{r,v} = sqrt(r^2 + z_{r,v}^2); z_v is the *height* of the virtual
    source above the surface (positive).  Burley: R_d(r) = A (e^{-r/d} + e^{-r/(3d)}) / (8 pi d r).
    Unused weights are zero (w_phi for "dipole", w_phi and w_e for "burley", A for dipoles).

    kind           : one of PROFILE_NAMES
    eta            : relative index of refraction
    sigma_tr       : effective transport coefficient (mm^-1)
    z_r, z_v       : real source depth and virtual source height (mm)
    alpha_prime    : reduced albedo sigma_s'/sigma_t'
    diffusion      : diffusion coefficient D (mm): 1/(3 sigma_t') or Grosjean's for better-dipole
    a_boundary     : boundary factor A (z_v = z_r + 4 A D)
    c_phi, c_e     : exitance weights of fluence and flux (0, 1 for the classical dipole)
    w_phi          : fluence-term weight (mm^-1)
    w_e            : flux-term weight (dimensionless)
    burley_albedo  : Burley surface albedo A (total diffuse reflectance)
    burley_d       : Burley shape length d = l / s (mm); inf for dipoles
    oriented       : True for the "thin-*" profiles: evaluate with both normals
                     (``bake.oriented.evaluate_oriented``); ``evaluate_profile`` is then the coplanar case
    """

    kind: str
    eta: float
    sigma_tr: np.ndarray
    z_r: np.ndarray
    z_v: np.ndarray
    alpha_prime: np.ndarray
    diffusion: np.ndarray
    a_boundary: float
    c_phi: float
    c_e: float
    w_phi: np.ndarray
    w_e: np.ndarray
    burley_albedo: np.ndarray
    burley_d: np.ndarray
    oriented: bool = False

    def __post_init__(self) -> None:
        if self.kind not in PROFILE_NAMES:
            raise ValueError(f"unknown profile {self.kind!r}; expected one of {PROFILE_NAMES}")
        for name in ("sigma_tr", "z_r", "z_v", "alpha_prime", "diffusion", "w_phi", "w_e",
                     "burley_albedo", "burley_d"):
            object.__setattr__(self, name, _ro(getattr(self, name)))
        for name in ("eta", "a_boundary", "c_phi", "c_e"):
            object.__setattr__(self, name, float(getattr(self, name)))

    @property
    def name(self) -> str:
        """The profile's name in PROFILE_NAMES ("thin-" + kind when oriented)."""
        return f"thin-{self.kind}" if self.oriented else self.kind

    @property
    def kind_code(self) -> int:
        """Integer code of ``kind`` for ``profile_scalar`` (KIND_DIPOLE, ...)."""
        return PROFILE_NAMES.index(self.kind)

    def as_array(self) -> np.ndarray:
        """(3, 7) C-contiguous float64 array, columns ``PACKED_COLUMNS``, for numba kernels.

        burley_inv_d = 1/d (mm^-1, 0 for dipoles), burley_w = A / (8 pi d) (mm^-1).
        """
        inv_d = np.where(np.isfinite(self.burley_d), 1.0 / self.burley_d, 0.0)
        b_w = self.burley_albedo * inv_d / (8.0 * math.pi)
        return np.ascontiguousarray(np.stack(
            [self.sigma_tr, self.z_r, self.z_v, self.w_phi, self.w_e, inv_d, b_w], axis=1))


def _jensen_dipole_constants(material: Material) -> dict[str, np.ndarray | float]:
    """Classical dipole constants of docs/design.md section 3 (all (3,) arrays, mm / mm^-1)."""
    f_dr = diffuse_fresnel_reflectance(material.eta)
    a = (1.0 + f_dr) / (1.0 - f_dr)
    if not (np.isfinite(a) and a > 0.0):
        raise ValueError(f"Jensen's F_dr fit gives A = {a} <= 0 for eta = {material.eta}; "
                         "use the 'better-dipole' profile for eta < 1")
    z_r = 1.0 / material.sigma_t_prime
    return dict(sigma_tr=material.sigma_tr, z_r=z_r, z_v=z_r * (1.0 + 4.0 * a / 3.0),
                alpha_prime=material.alpha_prime, diffusion=z_r / 3.0, a_boundary=a)


def profile_params(material: Material, kind: str = "dipole") -> ProfileParams:
    """Precompute the per-channel constants of profile ``kind`` for ``material``.

    "better-dipole" (d'Eon 2012): D = (2 sigma_a + sigma_s')/(3 sigma_t'^2),
    sigma_tr = sqrt(sigma_a / D), z_r = 1/sigma_t', A = (1 + 3 C2)/(1 - 2 C1),
    z_v = z_r + 4 A D (the virtual source sits at -z_v), C_phi = (1 - 2 C1)/4,
    C_E = (1 - 3 C2)/2 and R_d = alpha'^2 [C_phi phi(r) + C_E E_n(r)] with
    phi = (e^{-s d_r}/d_r - e^{-s d_v}/d_v)/(4 pi D) and
    E_n = [z_r (1 + s d_r) e^{-s d_r}/d_r^3 + z_v (1 + s d_v) e^{-s d_v}/d_v^3]/(4 pi).
    Notes: C_E uses (1 - 3 C2), the transmitted part of the flux moment (from
    int (1 - F_r) (phi/4pi + 3 E mu/4pi) mu dmu); this is what d'Eon, pbrt-v3 and
    appleseed use, and it conserves energy (total = 1 when sigma_a = 0).  The source
    strength is alpha'^2: alpha' for the point source of once-scattered light times
    alpha' from Grosjean's diffusive Green's function (pbrt: rho'^2, appleseed: alpha'^2).
    """
    if kind not in PROFILE_NAMES:
        raise ValueError(f"unknown profile {kind!r}; expected one of {PROFILE_NAMES}")
    if kind in ORIENTED_PROFILES:
        return dataclasses.replace(profile_params(material, ORIENTED_PROFILES[kind]), oriented=True)
    zeros = np.zeros(3)
    if kind in ("dipole", "burley"):
        c = _jensen_dipole_constants(material)
        dip = ProfileParams(kind="dipole", eta=material.eta, c_phi=0.0, c_e=1.0, w_phi=zeros,
                            w_e=c["alpha_prime"] * _INV_4PI, burley_albedo=zeros,
                            burley_d=np.full(3, np.inf), **c)
        if kind == "dipole":
            return dip
        albedo = total_reflectance(dip)
        d = material.mean_free_path / burley_scaling(albedo)
        return ProfileParams(kind=kind, eta=material.eta, c_phi=0.0, c_e=0.0, w_phi=zeros,
                             w_e=zeros, burley_albedo=albedo, burley_d=d, **c)
    # better dipole
    sa, ssp, stp = material.sigma_a_arr, material.sigma_sp, material.sigma_t_prime
    two_c1, three_c2 = fresnel_moments(material.eta)
    if not (two_c1 < 1.0 and 1.0 + three_c2 > 0.0):
        raise ValueError(f"Fresnel moment fits out of range for eta = {material.eta}")
    a = (1.0 + three_c2) / (1.0 - two_c1)
    c_phi = 0.25 * (1.0 - two_c1)
    c_e = 0.5 * (1.0 - three_c2)
    diff = (2.0 * sa + ssp) / (3.0 * stp * stp)
    z_r = 1.0 / stp
    alpha = material.alpha_prime
    return ProfileParams(kind=kind, eta=material.eta, sigma_tr=np.sqrt(sa / diff), z_r=z_r,
                         z_v=z_r + 4.0 * a * diff, alpha_prime=alpha, diffusion=diff,
                         a_boundary=a, c_phi=c_phi, c_e=c_e,
                         w_phi=alpha * alpha * c_phi * _INV_4PI / diff,
                         w_e=alpha * alpha * c_e * _INV_4PI, burley_albedo=zeros,
                         burley_d=np.full(3, np.inf))


# ---------------------------------------------------------------------- evaluation
def evaluate_profile(params: ProfileParams, r: ArrayLike) -> np.ndarray:
    """R_d(r) in mm^-2 for distances r in mm (any shape) -> shape r.shape + (3,).

    Dipoles are finite at r = 0; "burley" has an integrable 1/r pole and returns +inf at
    r = 0 (use ``disk_reflectance`` for self terms).
    """
    rr = np.abs(np.asarray(r, dtype=np.float64))[..., None]
    if params.kind == "burley":
        d = params.burley_d
        with np.errstate(divide="ignore", invalid="ignore"):
            out = params.burley_albedo * (np.exp(-rr / d) + np.exp(-rr / (3.0 * d))) / (
                8.0 * math.pi * d * rr)
        return np.where(rr == 0.0, np.inf, out)
    s, z_r, z_v = params.sigma_tr, params.z_r, params.z_v
    r2 = rr * rr
    d_r = np.sqrt(r2 + z_r * z_r)
    d_v = np.sqrt(r2 + z_v * z_v)
    e_r = np.exp(-s * d_r)
    e_v = np.exp(-s * d_v)
    out = params.w_e * (z_r * (1.0 + s * d_r) * e_r / d_r**3 + z_v * (1.0 + s * d_v) * e_v / d_v**3)
    if params.kind == "better-dipole":
        out = out + params.w_phi * (e_r / d_r - e_v / d_v)
    return out


def _one_minus_exp_over(s: np.ndarray, length: np.ndarray) -> np.ndarray:
    """(1 - e^{-s L}) / s, equal to L at s = 0 (mm); s, L >= 0 arrays."""
    with np.errstate(divide="ignore", invalid="ignore"):
        q = -np.expm1(-s * length) / s
    return np.where(s > 0.0, q, length)


def total_reflectance(params: ProfileParams) -> np.ndarray:
    """Closed-form int_0^inf R_d(r) 2 pi r dr per channel -> (3,) (dimensionless).

    dipole:        (alpha'/2) (e^{-s z_r} + e^{-s z_v})
                   = (alpha'/2)(1 + e^{-(4/3) A sqrt(3(1-alpha'))}) e^{-sqrt(3(1-alpha'))}
    better-dipole: (alpha'^2/2) e^{-s z_r} [C_phi (1 - e^{-4 A D s})/(s D) + C_E (1 + e^{-4 A D s})]
                   with s z_r = sqrt(3 (1-alpha')/(2-alpha')), s D = sqrt((1-alpha')(2-alpha')/3)
    burley:        A
    """
    if params.kind == "burley":
        return np.array(params.burley_albedo)
    s, z_r, z_v = params.sigma_tr, params.z_r, params.z_v
    e_r = np.exp(-s * z_r)
    flux = 2.0 * math.pi * params.w_e * (e_r + np.exp(-s * z_v))
    fluence = 2.0 * math.pi * params.w_phi * e_r * _one_minus_exp_over(s, z_v - z_r)
    return flux + fluence


def disk_reflectance(params: ProfileParams, radius: ArrayLike) -> np.ndarray:
    """int_0^rho R_d(r) 2 pi r dr for disk radii rho (mm, any shape, inf allowed) -> shape + (3,).

    Closed forms from the module docstring; useful for the self term of a sample of area a
    (rho = sqrt(a / pi)) and for truncation radii.
    """
    rho = np.abs(np.asarray(radius, dtype=np.float64))[..., None]
    total = total_reflectance(params)
    finite = np.isfinite(rho)
    rho_f = np.where(finite, rho, 0.0)
    if params.kind == "burley":
        d = params.burley_d
        part = params.burley_albedo * (1.0 - 0.25 * np.exp(-rho_f / d)
                                       - 0.75 * np.exp(-rho_f / (3.0 * d)))
    else:
        s, z_r, z_v = params.sigma_tr, params.z_r, params.z_v
        r2 = rho_f * rho_f
        d_r = np.sqrt(r2 + z_r * z_r)
        d_v = np.sqrt(r2 + z_v * z_v)
        flux = (np.exp(-s * z_r) - z_r * np.exp(-s * d_r) / d_r
                + np.exp(-s * z_v) - z_v * np.exp(-s * d_v) / d_v)
        # (e^{-s z} - e^{-s d}) / s with d - z = rho^2 / (d + z), stable at s -> 0
        fluence = (np.exp(-s * z_r) * _one_minus_exp_over(s, r2 / (d_r + z_r))
                   - np.exp(-s * z_v) * _one_minus_exp_over(s, r2 / (d_v + z_v)))
        part = 2.0 * math.pi * (params.w_e * flux + params.w_phi * fluence)
    return np.where(finite, part, total)


def energy_radius(params: ProfileParams, fraction: float = 0.99) -> np.ndarray:
    """Per-channel radius (mm) of the disk holding ``fraction`` of the total reflectance -> (3,)."""
    if not 0.0 < fraction < 1.0:
        raise ValueError("fraction must be in (0, 1)")
    target = fraction * total_reflectance(params)
    lo = np.zeros(3)
    hi = np.array(params.z_v if params.kind != "burley" else params.burley_d, dtype=np.float64)
    for _ in range(200):  # grow the bracket (R_d >= 0, so the disk integral is increasing)
        below = disk_reflectance(params, hi)[np.arange(3), np.arange(3)] < target
        if not below.any():
            break
        hi = np.where(below, 2.0 * hi, hi)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        below = disk_reflectance(params, mid)[np.arange(3), np.arange(3)] < target
        lo, hi = np.where(below, mid, lo), np.where(below, hi, mid)
    return hi


# -------------------------------------------------------------------- numba kernels
@numba.njit(cache=True)
def profile_scalar(packed: np.ndarray, channel: int, r: float, kind_code: int) -> float:
    """R_d(r) (mm^-2) of one channel from ``ProfileParams.as_array()``; r in mm.

    kind_code: KIND_DIPOLE, KIND_BETTER_DIPOLE or KIND_BURLEY (``params.kind_code``).
    Cost: 2 sqrt + 2 exp (dipoles), 2 exp (burley).  Burley returns +inf at r = 0.
    """
    if kind_code == KIND_BURLEY:
        ar = abs(r)
        if ar == 0.0:
            return np.inf
        inv_d = packed[channel, _BINV]
        return packed[channel, _BW] * (math.exp(-ar * inv_d) + math.exp(-ar * inv_d / 3.0)) / ar
    s = packed[channel, _SIG]
    z_r = packed[channel, _ZR]
    z_v = packed[channel, _ZV]
    r2 = r * r
    d_r = math.sqrt(r2 + z_r * z_r)
    d_v = math.sqrt(r2 + z_v * z_v)
    e_r = math.exp(-s * d_r)
    e_v = math.exp(-s * d_v)
    val = packed[channel, _WE] * (z_r * (1.0 + s * d_r) * e_r / (d_r * d_r * d_r)
                                  + z_v * (1.0 + s * d_v) * e_v / (d_v * d_v * d_v))
    if kind_code == KIND_BETTER_DIPOLE:
        val += packed[channel, _WPHI] * (e_r / d_r - e_v / d_v)
    return val


@numba.njit(cache=True)
def _one_minus_exp_over_scalar(s: float, length: float) -> float:
    if s > 0.0:
        return -math.expm1(-s * length) / s
    return length


@numba.njit(cache=True)
def disk_reflectance_scalar(packed: np.ndarray, channel: int, radius: float,
                            kind_code: int) -> float:
    """Scalar ``disk_reflectance`` (finite radius in mm) for numba kernels (self terms)."""
    rho = abs(radius)
    if kind_code == KIND_BURLEY:
        inv_d = packed[channel, _BINV]
        albedo = packed[channel, _BW] * 8.0 * math.pi / inv_d
        return albedo * (1.0 - 0.25 * math.exp(-rho * inv_d) - 0.75 * math.exp(-rho * inv_d / 3.0))
    s = packed[channel, _SIG]
    z_r = packed[channel, _ZR]
    z_v = packed[channel, _ZV]
    r2 = rho * rho
    d_r = math.sqrt(r2 + z_r * z_r)
    d_v = math.sqrt(r2 + z_v * z_v)
    ez_r = math.exp(-s * z_r)
    ez_v = math.exp(-s * z_v)
    val = packed[channel, _WE] * (ez_r - z_r * math.exp(-s * d_r) / d_r
                                  + ez_v - z_v * math.exp(-s * d_v) / d_v)
    if kind_code == KIND_BETTER_DIPOLE:
        val += packed[channel, _WPHI] * (ez_r * _one_minus_exp_over_scalar(s, r2 / (d_r + z_r))
                                         - ez_v * _one_minus_exp_over_scalar(s, r2 / (d_v + z_v)))
    return 2.0 * math.pi * val
