"""Key lights: the few texels of a lighting cube that hold a sun, evaluated exactly.

Why.  A transport vector truncated to a few wavelet terms is accurate in the L2
sense, which is what a smooth sky averages over; a sun reads the vector at *one*
direction, where a 32-term Haar cut of a 16x16 table rings (bands with staircase
edges, negative speckle) and the K-term phase products have negative lobes.  The
single-scattering and baseline transports have closed forms in the vertex's own
visibility ``V``, its normal and thickness, so the bright compact part of the
lighting need not go through the wavelets at all.

Split (:func:`split_key_lights`, per lighting change).  The key texels are the up to
:data:`MAX_KEYS` texels of largest power ``lum(L_j) dw_j`` that carry at least
:data:`KEY_FRACTION` of the cube's power and are at least :data:`KEY_CONTRAST`
times brighter than the median of their in-face 3x3 neighbourhood.  Each is
replaced in the cube by that median (the smooth *remainder*, which goes through the
wavelet path as before), and its excess ``dL_j = L_j - median >= 0`` becomes a key
light of direction ``w_j`` (texel centre) and solid angle ``dw_j``.  Nothing is
lost or counted twice: remainder + keys is the cube, texel by texel.

Exact per-vertex terms (:func:`key_light_terms`, view independent; same model and
notation as :mod:`bake.single` and :mod:`app.exact`):

* baseline products ``sum_j V(x, w_j) max(0, n . w_j) dw_j dL_j`` (added to the
  engine's ``<B, L>``);
* single scattering, light side: ``a_j,c = V F_t(eta, cos_i) dw_j sigma_s,c
  (1 + 1/cos_t) (1 - exp(-a d_m)) / a`` with ``a = sigma_t,c (1 + 1/cos_t)`` (the depth
  integral in closed form, read from a table of ``(1 - exp(-x)) / x``: :data:`DEPTH_TABLE`)
  and ``w_j'`` the refracted light direction; at a view change
  ``L_1 += F_t(eta, n . w_o) sum_j p(-w_j' . w_o') cos_t / (cos_t + cos_o) a_j`` with the
  exact Henyey-Greenstein phase function and the view ray's depth weight
  (:func:`bake.phase.angular_kernel`, ``cos_o`` the refracted view cosine), evaluated
  inside the engine's shade kernel
  (``app.relight.kernels._shade_kernel``, float32); :func:`key_single_shade` is the
  same sum as a separate float64 pass, the reference the tests hold the kernel to.

``V(x, w_j)`` comes from one of two sources:

* ``"table"`` (the viewer's default: nothing to trace per lighting change): the bilinear
  interpolation of the stored 6x16x16 visibility bits (``vis16``) at ``w_j`` within its
  face. The four texels' directions are up to one 16x16 texel (5.6 degrees) from
  ``w_j``, so a shadow edge becomes four shifted copies of the occluder's shadow,
  a staircase of a few millimetres on the teapot's body.
* ``"traced"`` (:func:`traced_key_visibility`; ``translume render`` and ``bench
  quality``): one Embree ray per vertex and key light along ``w_j`` itself, from the
  bake's ray origin (the vertex moved ``2e-4`` of the mesh diagonal along its normal,
  ``bake.builders``). This is the visibility the exact references of :mod:`app.exact`
  give the key texel, so the shadow edge is the sharp edge of a directional light.
* ``"edges"`` (:func:`edge_key_visibility`): the table where its four bits agree and a
  ray where they do not (the shadow edges), so the edge is traced for a fraction of
  the rays; an occluder thin enough to pass between four bits that all see the sky
  is missed, as the table misses it.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from translume.bake.profiles import fresnel_reflectance_cos, fresnel_reflectance_scalar
from translume.bake.spherical import refract, refracted_cos

#: Most key texels taken out of one lighting cube.
MAX_KEYS = 8
#: A key texel carries at least this fraction of the cube's power (luminance x solid angle).
KEY_FRACTION = 0.01
#: ... and is at least this many times brighter than the median of its 3x3 neighbourhood.
KEY_CONTRAST = 4.0
_LUM = np.array([0.2126, 0.7152, 0.0722])


def split_key_lights(cube: np.ndarray):
    """(remainder (6, R, R, 3) float32, directions (M, 3), solid angles (M,), excess (M, 3)).

    M = 0 (no key light) for a cube without a compact bright source.
    """
    from translume.bake.cubemap import texel_directions, texel_solid_angles

    c = np.asarray(cube, np.float64)
    r = c.shape[1]
    dw = texel_solid_angles(r)
    lum = c @ _LUM
    power = lum * dw
    total = float(power.sum())
    rem = c.copy()
    empty = (np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3)))
    if not total > 0:
        return rem.astype(np.float32), *empty
    order = np.argsort(power.ravel())[::-1][:MAX_KEYS]
    dirs = texel_directions(r)
    keys = []
    for flat in order:
        f, i, j = np.unravel_index(flat, power.shape)
        if power[f, i, j] < KEY_FRACTION * total:
            break
        keys.append((f, i, j))
    chosen = set(keys)
    out_d, out_w, out_l = [], [], []
    for f, i, j in keys:
        nb = [(f, a, b) for a in range(max(0, i - 1), min(r, i + 2)) for b in range(max(0, j - 1), min(r, j + 2))
              if (f, a, b) not in chosen]
        if not nb:
            continue
        vals = np.array([c[t] for t in nb])
        bg = np.median(vals, axis=0)
        if lum[f, i, j] < KEY_CONTRAST * max(float(bg @ _LUM), 1e-30):
            continue
        excess = np.maximum(c[f, i, j] - bg, 0.0)
        rem[f, i, j] = c[f, i, j] - excess
        out_d.append(dirs[f, i, j])
        out_w.append(dw[f, i, j])
        out_l.append(excess)
    if not out_d:
        return rem.astype(np.float32), *empty
    return rem.astype(np.float32), np.array(out_d), np.array(out_w), np.array(out_l)


def visibility_taps(directions: np.ndarray, resolution: int = 16):
    """Bilinear taps (:func:`translume.bake.cubemap.bilinear_taps`) of directions ``(M, 3)`` in
    the packed 6 x R x R visibility: (M, 4) int64 flat bit indices ``face R^2 + row R + col``
    of the corners (r0, c0), (r0, c1), (r1, c0), (r1, c1) and (M, 4) float64 weights."""
    from translume.bake.cubemap import bilinear_taps

    r = int(resolution)
    face, r0, c0, r1, c1, fx, fy = bilinear_taps(np.asarray(directions, np.float64).reshape(-1, 3), r)
    base = face * r * r
    idx = np.stack([base + r0 * r + c0, base + r0 * r + c1, base + r1 * r + c0, base + r1 * r + c1], 1)
    w = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], 1)
    return idx, w


#: Step and range of the depth-integral table (:data:`DEPTH_TABLE`).
DEPTH_STEP = 1.0 / 128.0
DEPTH_MAX = 64.0


def _depth_table() -> np.ndarray:
    """f(x) = (1 - exp(-x)) / x at x = m DEPTH_STEP, m = 0..DEPTH_MAX / DEPTH_STEP (f(0) = 1)."""
    x = np.arange(int(DEPTH_MAX / DEPTH_STEP) + 1) * DEPTH_STEP
    f = np.ones_like(x)
    f[1:] = -np.expm1(-x[1:]) / x[1:]
    return f


#: The single-scattering depth integral of :func:`key_light_terms`, d f(a d): linear
#: interpolation of f, |f''| <= 1/3, so the relative error is below DEPTH_STEP^2 / 24 = 2.5e-6;
#: past DEPTH_MAX, f(x) = 1 / x to float64 rounding (exp(-64) = 1.6e-28).  It replaces three
#: expm1 per vertex and key light, about 40% of the kernel's time.
DEPTH_TABLE = _depth_table()


@njit(cache=True, inline="always")
def _depth(table, x):
    """(1 - exp(-x)) / x for x >= 0 from ``table`` (:data:`DEPTH_TABLE`)."""
    if x >= DEPTH_MAX:
        return 1.0 / x
    y = x * (1.0 / DEPTH_STEP)
    m = int(y)
    t = y - m
    return table[m] + t * (table[m + 1] - table[m])


@njit(cache=True, inline="always")
def _fresnel_t(eta, c):
    """Fresnel transmittance from outside at cosine c: 1 - bake.profiles' reflectance."""
    return 1.0 - fresnel_reflectance_scalar(eta, c)


#: Key-light visibility sources (module docstring).
KEY_VISIBILITY = ("table", "edges", "traced")
#: The key lights' single scattering at a view change: the slab model (the bake's) or
#: traced through the mesh (:func:`traced_key_single`).
KEY_SINGLE = ("slab", "traced")
#: Ray origins of the traced visibility: the vertex moved this fraction of the mesh's
#: bounding-box diagonal along its normal (the bake's vertex-visibility offset).
RAY_OFFSET = 2e-4


def ray_offset(vertices: np.ndarray) -> float:
    """The bake's ray-origin offset for ``vertices`` (in their units)."""
    v = np.asarray(vertices, np.float64)
    return RAY_OFFSET * float(np.linalg.norm(v.max(0) - v.min(0))) if len(v) else 0.0


def traced_key_visibility(scene, vertices: np.ndarray, normals: np.ndarray, dirs: np.ndarray,
                          offset: float) -> tuple[np.ndarray, int]:
    """(V, M) float64 0/1 visibility of each key direction ``dirs (M, 3)`` from each vertex,
    and the number of rays: an occlusion ray of ``scene`` (``bake.vis_embree.EmbreeScene``
    of the mesh, in the units of ``vertices``) from ``vertex + offset * normal`` along the
    direction; 0 without a ray where the direction is below the vertex's horizon
    (``n . w <= 0``)."""
    n = np.asarray(normals, np.float64)
    d = np.asarray(dirs, np.float64).reshape(-1, 3)
    out = np.zeros((len(n), len(d)))
    if not (len(n) and len(d)):
        return out, 0
    rows, keys = np.nonzero(n @ d.T > 0.0)               # above the horizon
    out[rows, keys] = trace_key_rays(scene, vertices, normals, d, offset, rows, keys)
    return out, len(rows)


def trace_key_rays(scene, vertices, normals, dirs, offset: float, rows: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """(len(rows),) bool: whether key direction ``dirs[keys[t]]`` is visible from vertex
    ``rows[t]`` (a ray from ``vertex + offset * normal``, :func:`traced_key_visibility`)."""
    if not len(rows):
        return np.zeros(0, bool)
    rays = np.empty((len(rows), 6), np.float32)
    rays[:, :3] = np.asarray(vertices, np.float64)[rows] + offset * np.asarray(normals, np.float64)[rows]
    rays[:, 3:] = np.asarray(dirs, np.float64)[keys]
    return ~scene.occluded(rays)


@njit(cache=True, inline="always")
def _table_visibility(vis, i, taps, tapw, k):
    """Vertex i's table visibility of key k: the bilinear weights of its set bits."""
    v = 0.0
    for t in range(4):
        b = taps[k, t]
        if (vis[i, b >> 3] >> (7 - (b & 7))) & 1:
            v += tapw[k, t]
    return v


@njit(cache=True, parallel=True, error_model="numpy")
def table_key_visibility(nrm, vis, dirs, taps, tapw, out):
    """``out (V, M)``: the table's visibility of each key direction (the bilinear
    weights of its four 16x16 bits, as :func:`key_light_terms` reads them), 0 below
    the horizon."""
    for i in prange(nrm.shape[0]):
        for k in range(dirs.shape[0]):
            up = nrm[i, 0] * dirs[k, 0] + nrm[i, 1] * dirs[k, 1] + nrm[i, 2] * dirs[k, 2] > 0.0
            out[i, k] = _table_visibility(vis, i, taps, tapw, k) if up else 0.0


def edge_key_visibility(scene, vertices, normals, vis, dirs, taps, tapw, offset: float) -> tuple[np.ndarray, int]:
    """(V, M) key visibility from the table where its four bits agree (all visible or all
    occluded: inside a lit or a shadowed region) and from a ray (:func:`trace_key_rays`)
    where they do not, the shadow edges; and the number of rays. The ``"edges"`` source:
    the traced edge for a few percent of the rays."""
    out = np.empty((len(normals), len(dirs)))
    table_key_visibility(normals, vis, np.asarray(dirs, np.float64), taps, tapw, out)
    rows, keys = np.nonzero((out > 0.0) & (out < 1.0 - 1e-9))
    out[rows, keys] = trace_key_rays(scene, vertices, normals, dirs, offset, rows, keys)
    return out, len(rows)


@njit(cache=True, parallel=True, error_model="numpy")
def key_light_terms(nrm, vis, thickness, dirs, dw, excess, taps, tapw, kvis, eta, sigma_s, sigma_t,
                    base_out, key_a):
    """Per-vertex exact key-light terms (module docstring).

    nrm (V, 3); vis (V, 192) uint8 packed 6x16x16 bits (np.packbits, big-endian);
    thickness (V,) mm; dirs (M, 3), dw (M,), excess (M, 3); taps/tapw (M, 4) bit
    indices and bilinear weights; kvis (V, M) traced visibility, used instead of the
    bits and taps when it has V rows ((0, M): the table); sigma_s, sigma_t (3,) mm^-1.  Adds the baseline
    products into ``base_out`` (V, 3) when it has V rows; writes every entry of ``key_a``
    (V, M, 3) (zero where a light does not reach the vertex) when it has V rows.  The
    refracted light directions are not stored: the shade recomputes them from ``dirs`` and
    the normal (12 bytes per vertex and light fewer to write here and to read per view).
    """
    nv = nrm.shape[0]
    m = dirs.shape[0]
    do_base = base_out.shape[0] == nv
    do_single = key_a.shape[0] == nv
    traced = kvis.shape[0] == nv
    inv_eta = 1.0 / eta
    for i in prange(nv):
        nx, ny, nz = nrm[i, 0], nrm[i, 1], nrm[i, 2]
        for k in range(m):
            wx, wy, wz = dirs[k, 0], dirs[k, 1], dirs[k, 2]
            c = nx * wx + ny * wy + nz * wz
            if do_single:  # every entry is written (the caller's arrays may be uninitialised)
                for ch in range(3):
                    key_a[i, k, ch] = 0.0
            if c <= 0.0:
                continue
            v = kvis[i, k] if traced else _table_visibility(vis, i, taps, tapw, k)
            if v <= 0.0:
                continue
            if do_base:
                s = v * c * dw[k]
                for ch in range(3):
                    base_out[i, ch] += s * excess[k, ch]
            if do_single:
                cc = min(c, 1.0)
                ct = refracted_cos(cc, inv_eta, 1.0)
                d = thickness[i]
                path = d * (1.0 + 1.0 / max(ct, 1e-6))
                s = v * (1.0 - fresnel_reflectance_cos(eta, cc, ct)) * dw[k] * path  # F_t from the same cos_t
                for ch in range(3):
                    # (1 + 1/cos_t) (1 - exp(-a d)) / a = path f(a d), a = sigma_t (1 + 1 / cos_t)
                    key_a[i, k, ch] = s * sigma_s[ch] * _depth(DEPTH_TABLE, sigma_t[ch] * path) * excess[k, ch]


@njit(cache=True, parallel=True, error_model="numpy", fastmath=True)
def key_single_shade(pos, nrm, eye, eta, g, key_a, dirs, out):
    """Add the key lights' single scattering toward ``eye`` to ``out`` (V, 3) float32;
    ``key_a`` of :func:`key_light_terms`, ``dirs`` (M, 3) the key lights' directions.

    The float64 reference of the key-light sum that the engine's shade kernel evaluates
    in float32 (module docstring); the engine does not call it."""
    nv = pos.shape[0]
    m = key_a.shape[1]
    inv_eta = 1.0 / eta
    g2 = g * g
    norm = (1.0 - g2) / (4.0 * math.pi)
    for i in prange(nv):
        wx = eye[0] - pos[i, 0]
        wy = eye[1] - pos[i, 1]
        wz = eye[2] - pos[i, 2]
        l = math.sqrt(wx * wx + wy * wy + wz * wz)
        if l <= 0.0:
            continue
        wx /= l
        wy /= l
        wz /= l
        nx, ny, nz = nrm[i, 0], nrm[i, 1], nrm[i, 2]
        c = nx * wx + ny * wy + nz * wz
        if c <= 0.0:
            continue
        c = min(c, 1.0)
        ft = _fresnel_t(eta, c)
        ct = refracted_cos(c, inv_eta, 1.0)
        ox, oy, oz = refract(wx, wy, wz, nx, ny, nz, c, ct, inv_eta)
        ln = math.sqrt(ox * ox + oy * oy + oz * oz)
        s0 = 0.0
        s1 = 0.0
        s2 = 0.0
        for k in range(m):
            if key_a[i, k, 0] == 0.0 and key_a[i, k, 1] == 0.0 and key_a[i, k, 2] == 0.0:
                continue
            dx, dy, dz = dirs[k, 0], dirs[k, 1], dirs[k, 2]
            ci = min(nx * dx + ny * dy + nz * dz, 1.0)  # > 0 where key_a is not zero
            cti = refracted_cos(ci, inv_eta, 1.0)
            tx, ty, tz = refract(dx, dy, dz, nx, ny, nz, ci, cti, inv_eta)
            mu = -(tx * ox + ty * oy + tz * oz) / ln
            x = 1.0 + g2 - 2.0 * g * mu
            p = norm / (x * math.sqrt(x)) * cti / max(cti + ct, 1e-12)  # x^1.5: pow was most of the time
            s0 += p * key_a[i, k, 0]
            s1 += p * key_a[i, k, 1]
            s2 += p * key_a[i, k, 2]
        out[i, 0] += ft * s0
        out[i, 1] += ft * s1
        out[i, 2] += ft * s2


#: Depth nodes of :func:`traced_key_single` along the refracted view ray (Gauss-Legendre
#: in the attenuation's cumulative distribution, for the luminance's sigma_t).
TRACED_SINGLE_SAMPLES = 8
#: Vertices per batch of :func:`traced_key_single` (about 2 x 8 x keys rays each).
TRACED_SINGLE_CHUNK = 16384


def traced_key_single(scene, vertices, normals, eye, eta: float, g: float, sigma_s, sigma_t, dirs, dw, excess,
                      offset: float, unit_mm: float = 1.0, samples: int = TRACED_SINGLE_SAMPLES) -> tuple[np.ndarray, int]:
    """The key lights' single scattering toward ``eye``, traced through the mesh: (V, 3) float32
    radiance and the number of rays cast.

    The slab model of :mod:`bake.single` lets light reach the path below a vertex only
    through the vertex's own tangent plane, so a light below the vertex's horizon gives
    nothing and one at grazing incidence little; at a thin backlit rim the light comes in
    through the far side of the part instead.  Here, per vertex facing the eye: the
    refracted view ray ``x(s) = x_o - s w_o'`` inside, cut where it leaves the mesh (a ray
    cast); ``samples`` depths s_q on it (Gauss-Legendre in the luminance attenuation's
    cumulative distribution); from each x(s_q), toward each key light, the path inside to
    the surface (a ray cast: length l, exit normal n_e) and the light's visibility from
    there (a second ray).  Then

        L_1 = F_t(eta, n . w_o) sum_j sum_q w_q sigma_s p(-w_j' . w_o') F_t(eta, n_e . w_j)
              V_j exp(-sigma_t (s_q + l)) dw_j dL_j

    with w_j' the key direction refracted at the vertex's normal where the light is above
    its horizon, unrefracted below it (the entry point's own refraction is not traced;
    exact at eta = 1).  A light path that leaves through a hole of an open mesh (no exit
    hit) takes the slab model's instead: depth ``s cos_to`` below the vertex's plane, reached
    after ``depth / cos_t`` through that plane, with the vertex's own visibility and
    Fresnel.  On a flat slab lit from above it is the slab model's formula along
    the view ray (``tests/test_keylight.py``).  Distances: ``vertices``, ``eye`` and
    ``offset`` in mesh units, ``unit_mm`` mm per unit, ``sigma_*`` (3,) mm^-1.
    """
    from translume.bake.phase import henyey_greenstein
    from translume.bake.profiles import fresnel_transmittance
    from translume.bake.spherical import refract_directions
    from translume.material import LUMINANCE

    x = np.asarray(vertices, np.float64)
    n = np.asarray(normals, np.float64)
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    d = np.asarray(dirs, np.float64).reshape(-1, 3)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    ss, st = np.asarray(sigma_s, np.float64).reshape(3), np.asarray(sigma_t, np.float64).reshape(3)
    lum = float(LUMINANCE @ st)
    power = np.asarray(dw, np.float64).reshape(-1)[:, None] * np.asarray(excess, np.float64).reshape(-1, 3)  # (M, 3)
    out = np.zeros((len(x), 3), np.float32)
    m = len(d)
    if m == 0 or len(x) == 0:
        return out, 0
    wo = np.asarray(eye, np.float64).reshape(1, 3) - x
    wo /= np.maximum(np.linalg.norm(wo, axis=1, keepdims=True), 1e-30)
    c = np.sum(wo * n, axis=1)
    idx = np.nonzero(c > 0.0)[0]
    ug, wg = np.polynomial.legendre.leggauss(int(samples))
    ug, wg = 0.5 * (ug + 1.0), 0.5 * wg
    span = float(np.linalg.norm(x.max(0) - x.min(0))) * 2.0 + offset
    rays = 0
    for lo in range(0, len(idx), TRACED_SINGLE_CHUNK):
        v = idx[lo:lo + TRACED_SINGLE_CHUNK]
        nv, xv, cv = n[v], x[v], np.minimum(c[v], 1.0)
        w_in, cos_to = refract_directions(wo[v], nv, eta)         # toward the viewer, inside
        chord = np.concatenate([xv - offset * nv, -w_in], axis=1).astype(np.float32)
        t = scene.hit_distance(chord).astype(np.float64)
        rays += len(v)
        s_max = np.where(np.isfinite(t), t + offset, span) * unit_mm  # mm
        lam = -np.expm1(-lum * s_max)
        cos_i = nv @ d.T                                            # (n, M)
        lit = cos_i > 0.0
        lights, _ = refract_directions(np.broadcast_to(d[None], (len(v), m, 3)),
                                       np.broadcast_to(nv[:, None], (len(v), m, 3)), eta)
        lights = np.where(lit[..., None], lights, d[None])         # (n, M, 3)
        phase = henyey_greenstein(np.clip(-np.einsum("nmk,nk->nm", lights, w_in), -1.0, 1.0), g)  # (n, M)
        # where a light path leaves through a hole of an open mesh (no exit hit), the slab model:
        # the depth s cos_to below the vertex's plane, reached after depth / cos_t from its plane
        cos_t = np.maximum(np.einsum("nmk,nk->nm", lights, nv), 1e-6)
        out_dir = np.tile(d, (len(v), 1))                           # (n M, 3) toward each key light
        own = np.concatenate([np.repeat(xv + offset * nv, m, axis=0), out_dir], axis=1)
        own_vis = (lit.reshape(-1) & ~scene.occluded(own.astype(np.float32))).reshape(len(v), m)
        rays += len(own)
        ft_own = np.where(own_vis, fresnel_transmittance(eta, np.clip(cos_i, 0.0, 1.0)), 0.0)
        acc = np.zeros((len(v), 3))
        for q in range(len(ug)):
            s = -np.log1p(-lam * ug[q]) / lum                     # mm
            wq = wg[q] * lam / (lum * (1.0 - lam * ug[q]))
            pts = xv - (s / unit_mm)[:, None] * w_in                # (n, 3) mesh units
            r1 = np.concatenate([np.repeat(pts, m, axis=0), lights.reshape(-1, 3)], axis=1).astype(np.float32)
            hit = scene.first_hits(r1)
            ell = hit["t_hit"].astype(np.float64)
            ok = np.isfinite(ell)
            ne = hit["primitive_normals"].astype(np.float64)
            exit_pt = r1[:, :3] + np.where(ok, ell, 0.0)[:, None] * r1[:, 3:] + offset * out_dir
            r2 = np.concatenate([exit_pt, out_dir], axis=1).astype(np.float32)
            vis = ok & ~scene.occluded(r2)
            rays += 2 * len(r1)
            cos_e = np.abs(np.sum(ne * out_dir, axis=1))
            ft_e = np.where(vis, fresnel_transmittance(eta, np.clip(cos_e, 0.0, 1.0)), 0.0).reshape(len(v), m)
            miss = ~ok.reshape(len(v), m)
            ft_e = np.where(miss, ft_own, ft_e)
            inside = np.where(miss, (s * cos_to)[:, None] / cos_t, ell.reshape(len(v), m) * unit_mm)
            path = s[:, None] + np.where(np.isfinite(inside), inside, 0.0)                 # (n, M) mm
            att = np.exp(-path[..., None] * st)                                          # (n, M, 3)
            acc += wq[:, None] * np.einsum("nm,nmc,mc->nc", ft_e * phase, att, power)
        out[v] = (fresnel_transmittance(eta, cv)[:, None] * ss * acc).astype(np.float32)
    return out, rays


class KeyMultiple:
    """The key lights' multiple scattering, exactly: ``sum_i R_d(x_v, x_i) A_i E_i,j``.

    Why.  A directional light reads the multiple-scattering transport at one direction,
    and the 128-term per-vertex cut (and the per-sample and per-node cuts under it) ring
    there: 22-77% p99 under any sun in ``bench quality``, with nothing in shadow.  Unlike
    single scattering there is no closed form per vertex, since every sample within the
    diffusion radius contributes; but the bake's own hierarchy integrates a *scalar*
    per sample and key light as cheaply as it integrates a wavelet vector, without any
    truncation.

    Per lighting change (:meth:`products`): the colourless irradiance of every sample
    from each key direction, ``E_i,j = F_t(eta, n_i . w_j) V(x_i, w_j) max(0, n_i . w_j)
    dw_j`` (the bake's irradiance transport at that one direction; ``V`` an Embree ray
    from the bake's ray origin ``x_i + offset n_i``, as ``app.exact`` traces it), then
    the bake's octree integration (``bake.hierarchy.Integrator.with_values``: same tree,
    epsilon, profile and near-field rule) of those M values per sample, weighted by each
    key's excess radiance ``dL_j``.  The result is added to the products of the
    remainder cube, which go through the wavelets as before.
    """

    #: vertices per chunk of the integration (between two calls of ``interrupt``)
    CHUNK = 16384

    def __init__(self, integ, triangles: np.ndarray, offset_mm: float, eta: float, shadows: bool = True):
        self.integ = integ
        self.triangles = np.asarray(triangles, np.int32)
        self.offset = float(offset_mm)
        self.eta = float(eta)
        self.shadows = bool(shadows)
        self._scene = None
        #: rays cast by the last :meth:`products`
        self.rays = 0

    @classmethod
    def from_bake(cls, result, store=None) -> "KeyMultiple":
        """From a bake (``bake.pipeline.BakeResult`` or transport ``Entry``) and its cached
        irradiance stage (the samples); the vertices are the transport entry's."""
        from translume.app.relight.reference import bake_inputs
        from translume.bake.hierarchy import Integrator

        m, irr, material, params = bake_inputs(result, store)
        entry = getattr(result, "entry", result)
        a, ia = entry.arrays, irr.arrays
        unit = float(m.get("unit_mm") or 1.0)
        nrm = np.asarray(a["normals"], np.float64)
        nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-30)
        integ = Integrator(ia["points"], ia["normals"], ia["areas"], None, None, None, 0, 0,
                           np.asarray(a["vertices"], np.float64) * unit, nrm, material,
                           str(params.get("profile", "dipole")), float(irr.meta["spacing_mm"]),
                           float(params["epsilon"]))
        return cls(integ, a["triangles"], float(irr.meta["offset_mm"]), material.eta,
                   bool(params.get("shadows", True)))

    @classmethod
    def for_engine(cls, result, store=None, warn=None):
        """A factory for ``RelightEngine(key_multiple=...)``: the engine calls it on its first
        traced lighting change (a render without multiple scattering, or a viewer that never
        sharpens, never reads the samples).  It returns :meth:`from_bake`, or None when the
        bake's samples are not at hand (its irradiance stage is gone from the cache, an
        unreadable record): ``warn`` gets one line, and the sun's multiple scattering then
        goes through the wavelets as the viewer's drags do."""
        from translume.errors import TranslumeError

        def build():
            try:
                return cls.from_bake(result, store)
            except (TranslumeError, KeyError, ValueError) as exc:
                if warn is not None:
                    warn(f"note: the sun's multiple scattering goes through the wavelets ({exc})")
                return None

        return build

    def sample_irradiance(self, dirs: np.ndarray, dw: np.ndarray) -> np.ndarray:
        """(S, M) colourless irradiance ``E_i,j`` of every sample from key directions ``dirs``
        (M, 3) of solid angles ``dw`` (M,) (class docstring); counts its rays in ``rays``."""
        from translume.bake.profiles import fresnel_transmittance

        g = self.integ
        d = np.asarray(dirs, np.float64).reshape(-1, 3)
        cos = g.normals @ d.T
        rows, keys = np.nonzero(cos > 0.0)
        c = cos[rows, keys]
        e = np.zeros(cos.shape)
        lit = np.ones(len(rows), bool)
        if self.shadows and len(rows):
            if self._scene is None:
                from translume.bake.vis_embree import EmbreeScene

                self._scene = EmbreeScene(g.vertices, self.triangles, "traced key-light multiple scattering "
                                          "(--key-visibility table does without)")
            lit = trace_key_rays(self._scene, g.points, g.normals, d, self.offset, rows, keys)
        self.rays = len(rows) if self.shadows else 0
        e[rows, keys] = np.where(lit, fresnel_transmittance(self.eta, np.clip(c, 0.0, 1.0)) * c, 0.0) \
            * np.asarray(dw, np.float64).reshape(-1)[keys]
        return e

    def products(self, dirs: np.ndarray, dw: np.ndarray, excess: np.ndarray, interrupt=None):
        """(V, 3) float32 multiple-scattering products of key lights (M, 3) directions, (M,)
        solid angles and (M, 3) excess radiances, to add to the remainder's; None when
        ``interrupt()`` turned True between two chunks of vertices."""
        e = self.sample_irradiance(dirs, dw)
        s, m = e.shape
        nv = len(self.integ.vertices)
        out = np.zeros((nv, 3), np.float32)
        if m == 0 or not e.any():
            return out
        g = self.integ.with_values(np.arange(s + 1, dtype=np.int64) * m, np.tile(np.arange(m, dtype=np.int32), s),
                                   e.ravel(), m, m)
        kl = np.asarray(excess, np.float64).reshape(m, 3)
        for lo in range(0, nv, self.CHUNK):
            if interrupt is not None and interrupt():
                return None
            hi = min(nv, lo + self.CHUNK)
            _, idx, val, _ = g.evaluate(slice(lo, hi), m)
            out[lo:hi] = np.einsum("vec,vec->vc", val, kl[idx])
        return out
