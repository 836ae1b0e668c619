"""View-side tables and directions of the relight engine (numpy, float64).

* :func:`fresnel_table`: ``F_r(eta, c)`` sampled on the view cosine, interpolated
  linearly by the shade kernel;
* :func:`multiple_view_table`: the per-channel factor of the multiple-scattering
  term that takes its first order out (the "thin-*" profiles add single scattering
  without counting it twice);
* the glossy specular's prefilter constants (:data:`SPECULAR_EXPONENT`,
  :data:`SPECULAR_RESOLUTION`).
"""

from __future__ import annotations

import math

import numpy as np

from translume.bake.profiles import fresnel_reflectance

#: Phong exponent of the glossy specular prefilter (about a 10 degree lobe).
SPECULAR_EXPONENT = 32.0
#: Face resolution of the prefiltered specular cube.
SPECULAR_RESOLUTION = 16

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
