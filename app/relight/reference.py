"""Reference paths of the relight engine: what it approximates, without its approximations.

* :func:`exact_radiance`: the engine's radiance in float64 numpy from the stored (or
  dense, :meth:`~translume.app.relight.layout.TransportData.from_dense`) transport,
  with all 6144 lighting coefficients and no run-time layout: the difference to
  :meth:`~translume.app.relight.engine.RelightEngine.shade` is the layout, the
  float32 kernels and the lighting truncation.
* :func:`reference_untruncated`: re-runs the bake's octree evaluation keeping every
  coefficient in float: the difference to the engine's products is the run-time
  compression (per-vertex wavelet truncation, quantisation, lighting truncation).
* :func:`bake_inputs`: the transport meta, cached irradiance stage, material and
  bake parameters of a bake (what a re-run of the bake needs).
"""

from __future__ import annotations

import numpy as np

from translume.app.lighting import lighting_vector, prefiltered_cube
from translume.app.relight.layout import TransportData, TransportError, _check_components
from translume.app.relight.view import SPECULAR_EXPONENT, SPECULAR_RESOLUTION
from translume.bake.cubemap import cube_table_lookup
from translume.bake.spherical import refract_directions
from translume.bake.profiles import fresnel_reflectance


# ----------------------------------------------------------------------------- exact path

def _exact_products(data: TransportData, name: str, cube: np.ndarray) -> np.ndarray:
    """<T[v, :, j], L[:, j % 3]> in float64 for every vertex and column (all coefficients),
    L the full lighting vector of ``cube`` in the group's basis; the open-sky products of
    the vertices that store T - A (app.opensky) summed at each vertex's own normal."""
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
    out = np.stack([np.bincount(rows, vals[:, j] * L[g.index, j % 3], minlength=nv)
                    for j in range(vals.shape[1])], 1)
    sky = data.open_sky
    if sky is not None and name in ("single", "baseline") and sky.active(name):
        from translume.app.opensky import open_sky_exact

        flagged = sky.rows[name]
        out[flagged] += open_sky_exact(sky, name, data.normals, cube, flagged)
    return out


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
        k = np.ones((len(p), 3))
        if data.multiple_view is not None:  # thin profiles: the diffusion term without its first order,
            tab = np.asarray(data.multiple_view, np.float64)  # linear in c at c = m / M as in the kernel
            at = np.linspace(0.0, 1.0, len(tab))
            k = np.stack([np.interp(np.clip(c, 0.0, 1.0), at, tab[:, ch]) for ch in range(3)], 1)
        out += ft[:, None] / np.pi * k * _exact_products(data, "multiple", cube64)
    if "single" in comps:
        prod = _exact_products(data, "single", cube64).reshape(len(p), data.K, 3)
        h = data.phase_view.view_weights(refract_directions(w, n, data.eta)[0], n)  # (V, K)
        out += ft[:, None] * np.einsum("vk,vkc->vc", h, prod)
    if "baseline" in comps:
        albedo = data.albedo if data.albedo is not None else np.ones(3)
        out += albedo[None, :] / np.pi * _exact_products(data, "baseline", cube64)
    if "specular" in comps:
        pre = prefiltered_cube(np.asarray(cube, np.float64), SPECULAR_EXPONENT, resolution=SPECULAR_RESOLUTION)
        r = 2.0 * c[:, None] * n - w
        out += fr[:, None] * cube_table_lookup(np.moveaxis(pre, -1, 0), r)
    return out


# ----------------------------------------------------------------------------- brute-force reference

def bake_inputs(result, store=None):
    """(transport meta, cached irradiance entry, Material, bake params dict) of a bake result."""
    from translume.material import Material
    from translume.bake.pipeline import IRRADIANCE_STAGE
    from translume.cache.store import CacheStore

    m = getattr(result, "entry", result).meta
    irr = (store or CacheStore()).load(IRRADIANCE_STAGE, m["irradiance_key"])
    if irr is None:
        raise TransportError("the bake's irradiance stage is not in the cache")
    return m, irr, Material.from_dict(m["material"]), m["params"]


def bake_mesh(result):
    """The Mesh a bake was made from, rebuilt from its transport entry's positions and triangles
    (the loaded, repaired geometry, mesh units). The meta's ``mesh`` is only the mesh's name: for
    a file its stem, which need not load, or may load a bundled mesh of that name."""
    from translume.bake.mesh import mesh_from_arrays

    e = getattr(result, "entry", result)
    a, m = e.arrays, e.meta
    return mesh_from_arrays(np.asarray(a["vertices"], np.float64), np.asarray(a["triangles"], np.int64),
                            name=str(m.get("mesh", "")), unit_mm=float(m.get("unit_mm") or 1.0), warn=False)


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
    from translume.bake.pipeline import integrator

    m, irr, material, params = bake_inputs(result, store)
    wavelet = str(irr.meta.get("wavelet", "haar"))
    integ = integrator(bake_mesh(result), material, params.get("profile", "dipole"),
                       params["node_terms"], params["epsilon"], irr)
    rows = np.arange(len(integ.vertices)) if subset is None else np.asarray(subset)
    L = lighting_vector(np.asarray(cube, np.float64), wavelet)
    out = np.zeros((len(rows), 3))
    for s in range(0, len(rows), chunk):
        count, idx, val, _ = integ.evaluate(rows[s:s + chunk], integ.size)
        keep = np.arange(idx.shape[1])[None, :] < count[:, None]
        out[s:s + chunk] = np.einsum("vkc,vkc->vc", np.where(keep[..., None], val, 0.0), L[idx])
    return out
