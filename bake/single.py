"""Single scattering with a K-term separable phase function, and the no-scattering baseline.

Physics (paper section 3.2 after Wang, Tran and Luebke 2005; docs/design.md section 3).
Units: lengths in mm, coefficients in mm^-1, solid angles in sr, radiance in the
lighting's units.  Directions are unit vectors; ``n`` is the outward vertex normal.

Per vertex ``x_o`` the single-scattering integral runs along the refracted view ray
(Jensen et al. 2001), through a locally flat slab of thickness ``d_m``, the thickness
of the object along ``-n`` (ray cast, :func:`vertex_thickness`).  The paper (after
Wang, Tran and Luebke 2005) integrates along ``-n`` instead, which is the same at
normal view and up to ``1 + 1/cos_t`` times too dark at grazing view (bake version 15
changed this; :mod:`bake.phase`).  Light
from the cube texel direction ``w_j`` (toward the light, outside, ``cos_i = n . w_j >
0``) enters with Fresnel transmittance ``F_t(eta, cos_i)``, refracts to

    w_j' = cos_t n + (w_j - cos_i n) / eta,   cos_t = sqrt(1 - (1 - cos_i^2) / eta^2)

(inside the medium, pointing back toward the light: the ``w_i`` of
:mod:`bake.phase`) and reaches depth ``s`` after ``s / cos_t`` mm (paper eq. 5 under
the locally flat approximation); the scattered light leaves it after ``s / cos_o``,
``cos_o`` the refracted view cosine.  For a thick part the depth integral is then
``cos_t / (sigma_t (cos_t + cos_o))``; the view-dependent part ``cos_t / (cos_t +
cos_o)`` goes into the phase factors (``g_k h_k ~ p cos_t / (cos_t + cos_o)``,
:func:`bake.phase.angular_kernel`), and the bake keeps the rest with the paper's finite
thickness: with ``sigma_s = sigma_s' / (1 - g)`` and ``sigma_t = sigma_a + sigma_s``
per channel ``c``,

    T_k[x_o, w_j, c] = V(x_o, w_j) F_t(eta, cos_i) g_k(w_j') dw_j sigma_s,c
                       * (1 + 1 / cos_t) int_0^{d_m} exp(-sigma_t,c s (1 + 1 / cos_t)) ds

which is ``(1 - exp(-sigma_t,c d_m (1 + 1/cos_t))) / sigma_t,c`` times the rest: at
normal view (``cos_o = 1``) exactly the paper's formula, for ``d_m`` large exactly the
half-space integral along the view ray (paper eq. 9-10 with the view ray's path; like the paper and Jensen et al. 2001 there is no ``cos_i/cos_t``
solid-angle compression factor; it is 1 at eta = 1).  ``V`` is the vertex's own
visibility at 6 x 16 x 16.  The depth integral is taken in closed form,
``(1 - exp(-a d_m)) / a`` with ``a = sigma_t,c (1 + 1 / cos_t)`` (``--single-samples 0``, the
default since bake version 12), or with N > 0 by the paper's deterministic importance samples ``s_i = -ln(1 - lambda xi_i) / |sigma_t|``, ``xi_i = (i - 0.5) / N``,
``lambda = 1 - exp(-|sigma_t| d_m)``, ``|sigma_t|`` the Rec. 709 luminance of
``sigma_t``, i.e. ``int f ds ~ sum_i w_i f(s_i)`` with
``w_i = lambda / (N |sigma_t| (1 - lambda xi_i)) = 1 / (N pdf(s_i))`` (:func:`depth_samples`).
``T_k`` is tabulated at 6 x 16 x 16, Haar transformed per face and placed on the
coarse levels of the 32 x 32 basis (``bake.haar``: index ``f*1024 + row*32 + col``,
value x 0.5), so ``<T_k, L>`` is a dot product with the one 6144-entry Haar lighting
vector ``L`` (radiance per texel, no solid-angle weight) used by multiple scattering.

Run-time formula (what a renderer evaluates), for a vertex ``v`` with normal ``n``
and unit view direction ``w_o`` pointing from the surface **toward the viewer**:

    L_1(v, w_o, c) = F_t(eta, n . w_o) * sum_k h_k(w_o') * <T_k[v, :, c], L_c>     (n . w_o > 0)
    w_o' = refract(w_o) = cos_to n + (w_o - (n . w_o) n) / eta,
           cos_to = sqrt(1 - (1 - (n . w_o)^2) / eta^2)

and ``L_1 = 0`` for ``n . w_o <= 0``.  ``w_o'`` is the refracted view direction inside
the medium, pointing toward the viewer (the direction the scattered light travels):
exactly the ``w_o`` of :mod:`bake.phase`, so ``h_k(w_o')`` is
``PhaseFactors.view_weights(w_o', n)``: the stored ``phase_view`` radial tables in the
vertex's tangent frame (:func:`bake.spherical.tangent_frame` of the stored float32 normal,
which the run time renormalises: an ulp apart, and the sign of n_z that picks the frame's
branch cannot change), like ``g_k(w_j')`` in the bake.
:func:`bake.spherical.refract` computes both ``w_j'`` and ``w_o'`` (in the kernels; its numpy
front is :func:`bake.spherical.refract_directions`); :func:`evaluate_single` is the
reference implementation.  For ``g = 0`` the kernel is still view dependent through the
depth weight: one term within 0.5% at eta = 1.3, four at eta = 1 (:mod:`bake.phase`).

Baseline (the paper's Table 1 "without scattering"): shadowed diffuse PRT with the
same visibility, ``B[x_o, w_j] = V(x_o, w_j) max(0, n . w_j) dw_j`` (no Fresnel),
radiance ``albedo_c / pi * <B, L_c>`` with ``albedo`` the material's total diffuse
reflectance.
"""

from __future__ import annotations

import math

import numpy as np

from .cubemap import hemisphere_mask, texel_directions, texel_solid_angles
from .vis_embree import RAY_BATCH, EmbreeScene
from translume.material import LUMINANCE, Material

#: Face resolution of the single-scattering and visibility tables.
SINGLE_RESOLUTION = 16
#: Face resolution of the lighting basis the stored indices refer to.
BASIS_RESOLUTION = 32


# ----------------------------------------------------------------------------- geometry
def depth_samples(thickness_mm: np.ndarray, sigma_lum: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The paper's deterministic importance samples of the depth integral.

    thickness_mm : (V,) d_m (mm); sigma_lum : |sigma_t| (mm^-1); n : samples N.
    Returns s (V, N) depths in mm and w (V, N) weights in mm with
    ``int_0^{d_m} f(s) ds ~ sum_i w_i f(s_i)``; exact for ``f = exp(-|sigma_t| s)``.
    """
    d = np.asarray(thickness_mm, dtype=np.float64)[..., None]
    xi = (np.arange(1, n + 1) - 0.5) / n
    lam = -np.expm1(-sigma_lum * d)
    s = -np.log1p(-lam * xi) / sigma_lum
    w = lam / (n * sigma_lum * (1.0 - lam * xi))
    return s, w


def vertex_thickness(vertices_mm: np.ndarray, triangles: np.ndarray, points: np.ndarray,
                     normals: np.ndarray, offset: float, cap: float,
                     scene: EmbreeScene | None = None) -> np.ndarray:
    """Thickness d_m (mm) along ``-n``: distance from each point to the first surface hit.

    points, normals : (N, 3) mm and unit; offset, cap : mm.  Rays start at
    ``points - offset * normals`` (inside) and run along ``-normals``; the result is
    ``offset + t_hit``, capped at ``cap`` (also used where nothing is hit, e.g. open
    meshes).  Returns (N,) float32.  ``scene`` (optional): an EmbreeScene of this mesh
    already built (one per process in ``bake.chunks``), else one is built here.
    """
    p = np.asarray(points, dtype=np.float64)
    nrm = np.asarray(normals, dtype=np.float64)
    if len(p) == 0:
        return np.zeros(0, dtype=np.float32)
    if scene is None:
        scene = EmbreeScene(vertices_mm, triangles, "single scattering")
    rays = np.empty((len(p), 6), dtype=np.float32)
    rays[:, :3] = p - offset * nrm
    rays[:, 3:] = -nrm
    t = scene.hit_distance(rays).astype(np.float64)
    d = np.where(np.isfinite(t), t + offset, cap)
    return np.minimum(d, cap).astype(np.float32)


def vertex_visibility(vertices_mm: np.ndarray, triangles: np.ndarray, points: np.ndarray,
                      normals: np.ndarray, offset: float, backend: str = "embree",
                      shadows: bool = True, advance=None) -> tuple[np.ndarray, int]:
    """Packed 6 x 16 x 16 visibility of texel centres from each point (``vis16`` of the cache).

    Returns (packed (N, 192) uint8 = ``np.packbits`` of the row-major (N, 6, 16, 16) bool
    cube, number of rays traced).  Texels with ``n . w <= 0`` are False; with
    ``shadows=False`` every upper-hemisphere texel is True (V = 1).  Embree traces through
    :meth:`bake.vis_embree.EmbreeScene.hemisphere_visibility` (the path of
    :func:`bake.vis_embree.embree_visibility`, rays from ``points + offset * normals``); other backends go
    through :func:`bake.visibility.compute_visibility`.  ``advance(k)`` (optional) is
    called after every batch of k points (progress reporting).
    """
    r = SINGLE_RESOLUTION
    t = 6 * r * r
    p = np.asarray(points, dtype=np.float64)
    nrm = np.asarray(normals, dtype=np.float64)
    n = len(p)
    packed = np.zeros((n, t // 8), dtype=np.uint8)
    if n == 0:
        return packed, 0
    per = max(1, RAY_BATCH // (t // 2))
    if not shadows:
        for lo in range(0, n, per):
            hi = min(n, lo + per)
            packed[lo:hi] = np.packbits(hemisphere_mask(nrm[lo:hi], r).reshape(hi - lo, t), axis=1)
            if advance is not None:
                advance(hi - lo)
        return packed, 0
    if backend != "embree":
        from .visibility import compute_visibility

        for lo in range(0, n, per):
            hi = min(n, lo + per)
            vis = compute_visibility(vertices_mm, triangles, p[lo:hi], nrm[lo:hi], r, offset, backend)
            packed[lo:hi] = np.packbits(vis.reshape(hi - lo, t), axis=1)
            if advance is not None:
                advance(hi - lo)
        return packed, int(hemisphere_mask(nrm, r).sum())
    scene = EmbreeScene(vertices_mm, triangles, "single scattering")
    return scene.hemisphere_visibility(p + offset * nrm, nrm, r, packed=True, progress=advance)


def unpack_visibility(packed: np.ndarray) -> np.ndarray:
    """Inverse of the ``vis16`` packing: (N, 192) uint8 -> (N, 6, 16, 16) bool."""
    r = SINGLE_RESOLUTION
    return np.unpackbits(packed, axis=1, count=6 * r * r).astype(bool).reshape(len(packed), 6, r, r)


# --------------------------------------------------------------------------- transport
def single_coefficients(material: Material) -> tuple[np.ndarray, np.ndarray, float]:
    """(sigma_s (3,), sigma_t (3,), |sigma_t|) in mm^-1 for single scattering."""
    sigma_s = material.sigma_s
    sigma_t = material.sigma_t
    return sigma_s, sigma_t, float(LUMINANCE @ sigma_t)


def kernel_inputs(material: Material, factors, samples: int, normals: np.ndarray) -> tuple[np.ndarray, tuple]:
    """What :func:`bake.single_kernels.single_kernel` takes that no vertex chunk changes.

    Returns (the normals as the cache stores them, float32 rounded, in float64: the run time
    rebuilds each vertex's tangent frame from those; the arguments from the texel directions
    through the depth positions ``xi``, empty for the closed-form integral, ``samples = 0``).
    """
    r = SINGLE_RESOLUTION
    sigma_s, sigma_t, sigma_lum = single_coefficients(material)
    xi = (np.arange(1, samples + 1) - 0.5) / samples if samples else np.zeros(0)
    light = np.ascontiguousarray(np.asarray(factors.light, dtype=np.float64).T)
    nrm = np.ascontiguousarray(np.asarray(normals, dtype=np.float32), dtype=np.float64)
    return nrm, (texel_directions(r), texel_solid_angles(r), light, factors.trig_index, factors.max_mode,
                 float(factors.inv_step), float(material.eta), sigma_s, sigma_t, sigma_lum, xi)


#: The adaptive allocation of single-scattering terms (bake version 17): a vertex keeps the
#: fewest Haar coefficients whose dropped energy is within this fraction (L2, relative to its
#: transport T's) of T ...
SINGLE_TERM_TOLERANCE = 0.1
#: ... at least ``terms // SINGLE_MIN_DIVISOR`` and at most ``terms * SINGLE_MAX_FACTOR``
#: (``--single-terms``), so a convex part whose open-sky split leaves almost nothing keeps few
#: and a part that hides some of its sky keeps more.
SINGLE_MIN_DIVISOR = 4
SINGLE_MAX_FACTOR = 8
#: A vertex that stores ``T - A`` (the open-sky split) also keeps enough to drop at most this
#: fraction of that vector's own energy (L2) ... (bake version 19)
SINGLE_STORED_TOLERANCE = 0.12
#: ... or this fraction of T's, whichever is more: a vertex whose ``T - A`` is almost nothing
#: (a convex thick part) keeps few.  Tuned on `teapot-small` under `park` (docs/BENCHMARKS.md,
#: "Bake version 19"); bake version 17 had the first rule alone and a cap of 4 x.
SINGLE_STORED_FLOOR = 0.03


#: The baseline's tolerance under the same rule (of ``--terms``): its transport is smooth and
#: its products follow the dropped energy closely, so it needs a tighter one; and its cap.
BASELINE_TERM_TOLERANCE = 0.01
BASELINE_MAX_FACTOR = 4


def single_allocation(terms: int, allocation: str = "adaptive", baseline: bool = False) -> tuple[int, int, float]:
    """(most, fewest, tolerance) coefficients per vertex of single scattering (``--single-terms``)
    or the baseline (``baseline``: ``--terms``) under ``--allocation``: "fixed" keeps ``terms``
    everywhere (the paper), "adaptive" the rule of :data:`SINGLE_TERM_TOLERANCE` (the baseline's
    :data:`BASELINE_TERM_TOLERANCE`)."""
    size = 6 * SINGLE_RESOLUTION ** 2
    t = int(terms)
    if allocation == "fixed":
        return min(t, size), min(t, size), 0.0
    return (min(t * (BASELINE_MAX_FACTOR if baseline else SINGLE_MAX_FACTOR), size), max(1, t // SINGLE_MIN_DIVISOR),
            BASELINE_TERM_TOLERANCE if baseline else SINGLE_TERM_TOLERANCE)


def stored_rule(allocation: str = "adaptive") -> tuple[float, float]:
    """(stored_tol, floor_tol) of :func:`bake.single_kernels.single_kernel` under ``--allocation``:
    :data:`SINGLE_STORED_TOLERANCE` and :data:`SINGLE_STORED_FLOOR` when adaptive, none when fixed."""
    return (SINGLE_STORED_TOLERANCE, SINGLE_STORED_FLOOR) if allocation == "adaptive" else (0.0, 0.0)


def empty_refinement(n: int):
    """No refined texel for n vertices: (offsets (n + 1,) zeros, texels, bits) of
    :meth:`bake.vis_embree.EmbreeScene.refine_edges`' form."""
    return np.zeros(n + 1, np.int64), np.zeros(0, np.uint16), np.zeros(0, np.uint8)


def refinement_rows(offsets, texels, bits, lo: int, hi: int):
    """Rows lo:hi of an edge refinement (offsets (V + 1,), texels, bits), offsets from 0."""
    off = np.asarray(offsets[lo:hi + 1], np.int64)
    a, b = int(off[0]), int(off[-1])
    return off - a, np.ascontiguousarray(texels[a:b], np.uint16), np.ascontiguousarray(bits[a:b], np.uint8)


#: Largest per-channel error of the rank-1 colour fit (its L2 residual relative to the
#: energy of the transport T, whether a vertex stores T or the open-sky split's T - A)
#: at which the bake stores colour-factored codes.
COLOUR_FIT_TOLERANCE = 0.01


def single_transport(vis16: np.ndarray, normals: np.ndarray, thickness: np.ndarray, material: Material,
                     factors, samples: int, terms: int, bl_terms: int, bits: int,
                     seed: int | None = 0, chunk: int | None = None,
                     table_nodes: int | None = None, basis_resolution: int = 32, advance=None,
                     report: dict | None = None, split: bool = True, refinement=None,
                     allocation: str = "fixed"):
    """Compressed single-scattering and baseline transport of every vertex.

    vis16 : (V, 192) packed visibility; refinement : its edge refinement (offsets (V + 1,),
    texels, bits: :meth:`bake.vis_embree.EmbreeScene.refine_edges`, the ``sub_*`` arrays of the
    vertex-visibility entry), None for the centre bits alone; allocation : of the ``terms``
    (:func:`single_allocation`; "fixed" here, the bake's default is "adaptive"); normals : (V, 3) unit; thickness : (V,) mm;
    factors : bake.phase.PhaseFactors of the material's g and eta (K = factors.terms).
    Returns (ss, bl, open_sky): SparseVectors in the ``basis_resolution`` Haar basis (default 32 x 32,
    size 6144; any power of two >= 16); ``ss`` has
    3K value columns (column k*3 + c) sharing one index set per vertex, chosen by the energy
    summed over all columns, stored colour-factored (one code per entry and k, the
    colour of each vertex and k in its scales: ``bake.transport.pack_colour_factored``)
    when the rank-1 colour fit is within :data:`COLOUR_FIT_TOLERANCE` in every channel,
    else with RGB codes (3K code columns); ``open_sky`` (V, 2) uint8 the open-sky split's
    flags (:func:`bake.single_kernels.single_kernel`: 1 where the vector stored is ``T - A``,
    column 0 single scattering, 1 the baseline); ``report`` (a dict, optional) receives
    ``colour_fit_error`` (per channel) and ``colour_factored``.  ``bl`` is colourless.
    Values use the square-root code per row and column
    (``bake.transport_kernels.pack_sparse_parallel``, the semantics of
    ``bake.transport.pack_sparse``; ``seed=None``: no dither).  table_nodes : nodes of the
    per-vertex depth-integral table over cos_t (default
    ``bake.single_kernels.DEPTH_TABLE_NODES``; 0 evaluates the integral, closed form or
    N-sample sum, at every texel).
    ``advance(k)`` (optional) is called after every chunk of k vertices (``chunk``: default
    ``bake.chunks.SINGLE_PART``, the bake's parts).  ``split`` False
    stores T at every vertex (the flags all 0; what tests of T itself use).
    """
    from .chunks import SINGLE_PART
    from .single_kernels import DEPTH_TABLE_NODES, single_kernel
    from .transport import concat_sparse, factor_colour, pack_factored
    from .transport_kernels import pack_sparse_parallel

    r = SINGLE_RESOLUTION
    if abs(factors.eta - float(material.eta)) > 1e-9:
        raise ValueError(f"phase factors were made for eta {factors.eta}, the material has {material.eta}")
    fine = int(basis_resolution)
    if fine < r or fine & (fine - 1):
        raise ValueError(f"basis resolution must be a power of two >= {r}, got {fine}")
    size = 6 * fine ** 2
    nrm, args = kernel_inputs(material, factors, samples, normals)
    dmm = np.ascontiguousarray(thickness, dtype=np.float64)
    n = len(nrm)
    sub = empty_refinement(n) if refinement is None else refinement
    if len(sub[0]) != n + 1 or int(sub[0][0]) != 0 or int(sub[0][-1]) != len(sub[1]) or len(sub[1]) != len(sub[2]):
        raise ValueError(f"refinement offsets must be {n + 1} CSR rows over its texels and bits")
    most, fewest, tol = single_allocation(terms, allocation)
    bmost, bfewest, btol = single_allocation(bl_terms, allocation, baseline=True)

    chunk = int(chunk or SINGLE_PART)

    def chunks():
        for part, lo in enumerate(range(0, max(n, 1), chunk)):
            hi = min(n, lo + chunk)
            so, st, sb = refinement_rows(*sub, lo, hi)
            out = single_kernel(np.ascontiguousarray(vis16[lo:hi]), so, st, sb, nrm[lo:hi], dmm[lo:hi], *args,
                                most, bmost, fine,
                                DEPTH_TABLE_NODES if table_nodes is None else int(table_nodes),
                                int(bool(split)), fewest, tol, bfewest, btol, *stored_rule(allocation))
            yield hi - lo, (None if seed is None else int(seed) * 7919 + 2 * part), out

    ss_parts, bl_parts, sky = [], [], []
    res, tot = np.zeros(3), np.zeros(3)
    for count, sd, (cnt, idx, val, bcnt, bidx, bval, so, bo, tk) in chunks():
        sky.append(np.stack([so, bo], axis=1))
        a, colour, r2, _ = factor_colour(val, val.shape[2] // 3, with_error=True)
        res += r2
        tot += tk.sum(axis=0)  # relative to the transport T, whichever vector a vertex stores
        ss_parts.append(pack_factored(idx, a, colour, bits, size, sd))
        bl_parts.append(pack_sparse_parallel(bidx, bval, bits, size, None if sd is None else sd + 1))
        if advance is not None:
            advance(count)
    err = np.sqrt(res / np.maximum(tot, 1e-300))
    factored = bool(err.max() <= COLOUR_FIT_TOLERANCE)
    if not factored:  # a second pass with RGB codes (chromatic media only)
        ss_parts = [pack_sparse_parallel(idx, val, bits, size, sd) for _, sd, (_, idx, val, *_) in chunks()]
    if report is not None:
        report.update(colour_fit_error=[round(float(e), 6) for e in err], colour_factored=factored)
    open_sky = np.concatenate(sky) if sky else np.zeros((0, 2), np.uint8)
    return concat_sparse(ss_parts), concat_sparse(bl_parts), open_sky


def evaluate_single(ss, factors, normals: np.ndarray, w_o: np.ndarray, eta: float,
                    lighting: np.ndarray) -> np.ndarray:
    """Reference run-time evaluation of L_1 (module docstring) for every vertex.

    ss : SparseVectors with 3K columns (or dense (V, 6144, 3K) float array);
    factors : the bake's PhaseFactors (or any object with ``view_weights(w, n)``: the
    stored ``phase_view`` tables); normals : (V, 3) unit;
    w_o : (V, 3) or (3,) unit directions toward the viewer; lighting : (6144,) or
    (6144, 3) Haar lighting vector(s) (radiance).  Returns (V, 3) radiance.
    Dense reference (V x 6144 x 3K floats): meant for tests and a few vertices.
    """
    from .profiles import fresnel_transmittance
    from .spherical import refract_directions

    dense = ss if isinstance(ss, np.ndarray) else ss.dense()
    nv, size, kc = dense.shape
    k = kc // 3
    light = np.asarray(lighting, dtype=np.float64)
    if light.ndim == 1:
        light = np.repeat(light[:, None], 3, axis=1)
    prod = np.einsum("vjkc,jc->vkc", dense.reshape(nv, size, k, 3), light)  # <T_k, L_c>
    nrm = np.asarray(normals, dtype=np.float64)
    wo = np.broadcast_to(np.asarray(w_o, dtype=np.float64), nrm.shape)
    cos_o = np.sum(wo * nrm, axis=-1)
    h = factors.view_weights(refract_directions(wo, nrm, eta)[0], nrm)  # (V, K)
    ft = np.where(cos_o > 0.0, fresnel_transmittance(eta, cos_o), 0.0)
    return ft[:, None] * np.einsum("vk,vkc->vc", h, prod)


def evaluate_baseline(bl, albedo: np.ndarray, lighting: np.ndarray) -> np.ndarray:
    """Baseline radiance ``albedo / pi * <B, L>`` (V, 3); bl SparseVectors or dense (V, 6144)."""
    dense = bl if isinstance(bl, np.ndarray) else bl.dense()
    light = np.asarray(lighting, dtype=np.float64)
    if light.ndim == 1:
        light = np.repeat(light[:, None], 3, axis=1)
    return (dense @ light) * np.asarray(albedo, dtype=np.float64) / math.pi


def halfspace_single(material: Material, cos_o: np.ndarray, nodes: int = 96) -> np.ndarray:
    """Single scattering of a flat half-space under uniform unit radiance, per channel.

    The model of this module with ``d_m`` infinite and ``V = 1``:

        L_1(w_o) / F_t(eta, n . w_o) = int_{n . w > 0} F_t(eta, cos_i) p(-w' . w_o')
                                      sigma_s / (sigma_t (1 + cos_to / cos_t)) dw

    (the depth integral along the refracted view ray, ``cos_to`` its cosine).
    with p the Henyey-Greenstein phase function of ``material.g`` at the refracted
    directions.  cos_o (n,) view cosines in (0, 1] -> (n, 3), dimensionless.  The
    "thin-*" profiles subtract it from the diffusion term (app.relight): a dipole's
    total reflectance already holds every order of scattering, the first included.
    Gauss-Legendre in cos_i and the trapezoid rule in azimuth (``nodes`` each; the
    integrand is smooth, relative error < 1e-6 for |g| <= 0.9 at 96).
    """
    from .phase import depth_weight
    from .profiles import fresnel_transmittance

    c_o = np.clip(np.asarray(cos_o, dtype=np.float64).reshape(-1), 1e-6, 1.0)
    eta, g = float(material.eta), float(material.g)
    x, wq = np.polynomial.legendre.leggauss(nodes)
    mu = 0.5 * (x + 1.0)                       # cos_i in (0, 1)
    w_mu = 0.5 * wq
    phi = (np.arange(2 * nodes) + 0.5) * (math.pi / nodes)
    w_phi = math.pi / nodes
    sin_i = np.sqrt(1.0 - mu * mu)
    cos_t = np.sqrt(np.maximum(0.0, 1.0 - (1.0 - mu * mu) / (eta * eta)))
    sin_t = np.minimum(sin_i / eta, 1.0)       # eta < 1: past the critical angle F_t = 0
    sin_o = np.sqrt(1.0 - c_o * c_o)
    cos_to = np.sqrt(np.maximum(0.0, 1.0 - (1.0 - c_o * c_o) / (eta * eta)))
    sin_to = np.minimum(sin_o / eta, 1.0)
    # refracted light direction w' (toward the light) at azimuth phi; view w_o' at azimuth 0
    dot = (cos_t[None, :, None] * cos_to[:, None, None]
           + sin_t[None, :, None] * sin_to[:, None, None] * np.cos(phi)[None, None, :])  # (n, mu, phi)
    cos_s = -dot                                 # scattering angle cosine, light travelling -w'
    p = (1.0 - g * g) / (4.0 * math.pi * (1.0 + g * g - 2.0 * g * cos_s) ** 1.5)
    ang = (p.sum(axis=2) * w_phi) * (fresnel_transmittance(eta, mu) * w_mu)[None, :]    # (n, mu)
    s_s = np.asarray(material.sigma_s, np.float64)
    s_t = np.asarray(material.sigma_t, np.float64)
    view = depth_weight(cos_t[None, :], cos_to[:, None])                                # (n, mu)
    return np.einsum("nm,c->nc", ang * view, s_s / s_t)


def transmitted_irradiance(eta: float, nodes: int = 96) -> float:
    """int_{n . w > 0} F_t(eta, cos_i) cos_i dw (sr): irradiance inside under uniform unit radiance."""
    from .profiles import fresnel_transmittance

    x, wq = np.polynomial.legendre.leggauss(nodes)
    mu = 0.5 * (x + 1.0)
    return float(2.0 * math.pi * np.sum(0.5 * wq * fresnel_transmittance(eta, mu) * mu))
