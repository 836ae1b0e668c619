"""Exact per-vertex references for the three scattering components, by brute force.

What the relight engine approximates, computed without any of its approximations
(the judge of ``translume bench quality``; the physics of the model itself is judged
against path tracing elsewhere).  Units: mm, mm^-1, sr; radiance in the lighting's
units.  ``cubes`` is (S, 6, R, R, 3): S lighting cubes of texel-average radiance
(``app.lighting.lighting_cube``) evaluated together, so the visibility, the most
expensive part, is traced once for all of them.

* :func:`exact_multiple`: ``<T_d[v], L> = sum_i R_d(|x_v - x_i|) A_i E_i(L)`` over
  *every* surface sample of the bake (no octree; the oriented "thin-*" profiles use
  ``bake.oriented.evaluate_oriented`` with the vertex and sample normals), with the sample irradiance
  ``E_i(L) = sum_j F_t(eta, n_i . w_j) V(x_i, w_j) max(0, n_i . w_j) dw_j L_j`` from
  visibility traced again at the full lighting resolution (no wavelet truncation, no
  quantisation, all lighting texels).  (S, V, 3), the engine's ``products["multiple"]``.
* :func:`exact_single`: the single-scattering radiance seen from an eye, with the
  vertex's own visibility traced at the lighting resolution (the bake tabulates
  6x16x16), the exact Henyey-Greenstein phase function at the refracted light and
  view directions (the bake keeps K separable terms), the depth integral of the bake's
  model (``bake.single``) in closed form per channel, ``(1 - exp(-a d_m)) / sigma_t
  cos_t / (cos_t + cos_o)`` with ``a = sigma_t (1 + 1/cos_t)``: along the refracted view
  ray for thick parts, with the path along ``-n``'s thickness term (a slab's own term,
  ``1/cos_o`` in place of 1 in the exponent, is not separable; it is a modelling choice,
  which the path tracer judges, not this bench), and every lighting texel.  (S, V, 3); zero where the vertex
  faces away from the eye.
* :func:`exact_baseline`: ``albedo / pi sum_j V max(0, n . w_j) dw_j L_j`` with the
  visibility at the lighting resolution.  (S, V, 3).
"""

from __future__ import annotations

import math

import numpy as np

#: Vertices (or samples) per chunk of the brute-force sums.
CHUNK = 256


def _cubes(cubes) -> np.ndarray:
    c = np.asarray(cubes, np.float64)
    if c.ndim == 4:
        c = c[None]
    if c.ndim != 5 or c.shape[1] != 6 or c.shape[2] != c.shape[3] or c.shape[4] != 3:
        raise ValueError(f"cubes must be (S, 6, R, R, 3), got {c.shape}")
    return c


def _texels(cubes):
    """(cubes (S, 6, R, R, 3), flat (S, 6R^2, 3), texel directions (6R^2, 3), solid angles (6R^2,))."""
    from translume.bake.cubemap import texel_directions, texel_solid_angles

    c = _cubes(cubes)
    r = c.shape[2]
    return c, c.reshape(len(c), -1, 3), texel_directions(r).reshape(-1, 3), texel_solid_angles(r).reshape(-1)


def _visibility(mesh, points, normals, resolution, offset, shadows) -> np.ndarray:
    from translume.bake.cubemap import hemisphere_mask
    from translume.bake.visibility import compute_visibility

    if not shadows:
        return hemisphere_mask(normals, resolution)
    return compute_visibility(mesh.vertices_mm, mesh.triangles, points, normals, resolution, offset, "embree")


def sample_irradiance(mesh, points, normals, eta: float, cubes, offset: float, shadows: bool = True,
                      progress=None) -> np.ndarray:
    """(N, S, 3) exact irradiance E_i(L) of every sample under every cube."""
    from translume.bake.transport import irradiance_transport

    c = _cubes(cubes)
    r = c.shape[2]
    flat = c.reshape(len(c), -1, 3)
    out = np.zeros((len(points), len(c), 3))
    for lo in range(0, len(points), 2048):
        hi = min(len(points), lo + 2048)
        vis = _visibility(mesh, points[lo:hi], normals[lo:hi], r, offset, shadows)
        e = irradiance_transport(vis, normals[lo:hi], eta).reshape(hi - lo, -1)
        out[lo:hi] = np.einsum("nt,stc->nsc", e, flat)
        if progress is not None:
            progress(hi - lo)
    return out


def exact_multiple(mesh, points, normals, areas, material, profile: str, cubes, offset: float,
                   shadows: bool = True, progress=None, spacing_mm: float | None = None) -> np.ndarray:
    """(S, V, 3) brute-force multiple-scattering products of every mesh vertex (module docstring).

    ``spacing_mm``: the bake's sample spacing, for the same near-field disk rule as the
    hierarchy (``bake.hierarchy.near_field``); None: a point rule everywhere.
    """
    from translume.bake.hierarchy import apply_near_field, near_field
    from translume.bake.oriented import evaluate_oriented
    from translume.bake.profiles import evaluate_profile, profile_params

    c = _cubes(cubes)
    src = sample_irradiance(mesh, points, normals, material.eta, c, offset, shadows) * areas[:, None, None]
    pp = profile_params(material, profile)
    v = mesh.vertices_mm
    out = np.zeros((len(c), len(v), 3))
    pts = np.asarray(points, np.float64)
    vn = np.asarray(mesh.vertex_normals, np.float64)
    sn = np.asarray(normals, np.float64)
    step = max(1, CHUNK // 16) if pp.oriented else CHUNK  # (n, N, 3, 3) temporaries
    for lo in range(0, len(v), step):
        hi = min(len(v), lo + step)
        if pp.oriented:
            rd = evaluate_oriented(pp, v[lo:hi, None, :], vn[lo:hi, None, :], pts[None, :, :], sn[None, :, :])
        else:
            d = np.sqrt(np.maximum(0.0, ((v[lo:hi, None, :] - pts[None, :, :]) ** 2).sum(-1)))
            rd = evaluate_profile(pp, d)  # (n, N, 3)
        if spacing_mm is not None:
            rd = apply_near_field(rd, near_field(pp, spacing_mm), v[lo:hi], vn[lo:hi], pts, sn, areas, pp)
        out[:, lo:hi] = np.einsum("vnc,nsc->svc", rd, src)
        if progress is not None:
            progress(hi - lo)
    return out


def _fresnel_t(eta: float, cos: np.ndarray) -> np.ndarray:
    from translume.bake.profiles import fresnel_transmittance

    return fresnel_transmittance(eta, np.clip(cos, 0.0, 1.0))


def _hg(cos_theta, g):
    return (1.0 - g * g) / (4.0 * math.pi * (1.0 + g * g - 2.0 * g * cos_theta) ** 1.5)


def exact_single(mesh, normals, thickness, material, cubes, eye, offset: float, shadows: bool = True,
                 progress=None) -> np.ndarray:
    """(S, V, 3) exact single-scattering radiance toward ``eye`` (module docstring)."""
    from translume.bake.phase import depth_weight
    from translume.bake.spherical import refract_directions

    c, flat, dirs, dw = _texels(cubes)
    r = c.shape[2]
    v = mesh.vertices_mm
    nrm = np.asarray(normals, np.float64)
    eta, g = float(material.eta), float(material.g)
    s_s = np.asarray(material.sigma_s, np.float64)
    s_t = np.asarray(material.sigma_t, np.float64)
    out = np.zeros((len(c), len(v), 3))
    e = np.asarray(eye, np.float64).reshape(3)
    for lo in range(0, len(v), CHUNK):
        hi = min(len(v), lo + CHUNK)
        n = nrm[lo:hi]
        wo = e - v[lo:hi]
        wo /= np.linalg.norm(wo, axis=1, keepdims=True)
        cos_o = np.sum(wo * n, axis=1)
        front = cos_o > 0
        if not front.any():
            continue
        vis = _visibility(mesh, v[lo:hi], n, r, offset, shadows).reshape(hi - lo, -1)
        cos_i = n @ dirs.T                                           # (n, T)
        wi_in, cos_t = refract_directions(dirs[None, :, :], n[:, None, :], eta)   # (n, T, 3), (n, T)
        wo_in, cos_to = refract_directions(wo, n, eta)
        phase = _hg(-np.einsum("ntk,nk->nt", wi_in, wo_in), g)      # scattering cosine -w_i . w_o
        weight = np.where(vis & (cos_i > 0), _fresnel_t(eta, cos_i) * dw * phase, 0.0)
        ct = np.maximum(cos_t, 1e-9)[..., None]                     # (n, T, 1)
        a = s_t[None, None, :] * (1.0 + 1.0 / ct)                   # (n, T, 3)
        # the bake's model: the thickness term of the path along -n, the view ray's depth weight
        weight_o = depth_weight(ct, cos_to[:, None, None])
        depth = s_s * -np.expm1(-a * np.asarray(thickness[lo:hi], np.float64)[:, None, None]) / s_t * weight_o
        rad = np.einsum("nt,ntc,stc->snc", weight, depth, flat)
        out[:, lo:hi] = np.where(front[None, :, None], _fresnel_t(eta, cos_o)[None, :, None] * rad, 0.0)
        if progress is not None:
            progress(hi - lo)
    return out


def exact_baseline(mesh, normals, albedo, cubes, offset: float, shadows: bool = True, progress=None) -> np.ndarray:
    """(S, V, 3) exact no-scattering baseline (module docstring)."""
    c, flat, dirs, dw = _texels(cubes)
    r = c.shape[2]
    v = mesh.vertices_mm
    nrm = np.asarray(normals, np.float64)
    out = np.zeros((len(c), len(v), 3))
    for lo in range(0, len(v), 2048):
        hi = min(len(v), lo + 2048)
        vis = _visibility(mesh, v[lo:hi], nrm[lo:hi], r, offset, shadows).reshape(hi - lo, -1)
        w = np.where(vis, np.maximum(nrm[lo:hi] @ dirs.T, 0.0) * dw, 0.0)
        out[:, lo:hi] = np.einsum("nt,stc->snc", w, flat)
        if progress is not None:
            progress(hi - lo)
    return out * (np.asarray(albedo, np.float64) / math.pi)[None, None, :]
