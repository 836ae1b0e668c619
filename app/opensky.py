"""The open-sky part of single scattering and the baseline (bake version 16).

A vertex's single-scattering transport is ``T = A V`` below its horizon-limited kernel:
``A(n, w)`` the open-sky transport of its normal (no occluder, an infinitely thick part:
``F_t(cos_i) g_k(w') dw sigma_s,c / sigma_t,c``), ``V`` its visibility and finite
thickness.  Cut to 32 Haar terms, ``T`` is not zero below the horizon, and a bright part
of the sky just below it (the sun's halo when the sun is behind the vertex) leaks in: on
the dark side of a sphere under ``park`` at 270 degrees single scattering was 90% too
bright at the 99th percentile.  Where it loses less in the cut, the bake stores ``T - A``
instead (``bake.single_kernels.single_kernel``: on a convex thick part that is almost
nothing), and the run time adds ``<A, L>``, which depends on the normal alone, exactly:

* per lighting change, :meth:`OpenSky.node_sums` integrates ``A`` against the lighting
  (binned to the bake's 6 x 16 x 16 texels, all of them, no lighting cut) at the normals
  of a latitude-longitude grid (:data:`GRID_THETA` x :data:`GRID_PHI` nodes), in each
  node's spherical frame ``(e_theta, e_phi)``;
* per vertex, :meth:`OpenSky.add_products` interpolates the four nodes around its normal
  (bilinear in theta and phi) and turns each azimuthal pair ``(cos m phi, sin m phi)``
  from the spherical frame into the vertex's own tangent frame
  (``bake.spherical.tangent_frame``), by ``m beta``, beta the angle between the two.

The same for the baseline with ``A = max(0, n . w) dw``.  :func:`open_sky_exact` is the
per-vertex sum without the grid (the engine's exact path, ``app.relight.reference``).
docs/design.md section 3.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from translume.bake.profiles import fresnel_transmittance, fresnel_transmittance_scalar
from translume.bake.spherical import cone_radial, cone_taps, cone_trig, refracted_cos, tangent_frames

#: Latitude rows of the node grid (poles included: 180 / (GRID_THETA - 1) degrees apart).
GRID_THETA = 33
#: Longitude columns of the node grid (360 / GRID_PHI degrees apart).
GRID_PHI = 64
#: Face size of the bake's single-scattering texels (bake.single.SINGLE_RESOLUTION).
TEXELS = 16


def spherical_frame(theta: np.ndarray, phi: np.ndarray):
    """(n, e_theta, e_phi), each (..., 3) float64: the unit normal at polar angle theta from
    +z and azimuth phi from +x, and its spherical frame (right-handed: e_theta x e_phi = n)."""
    st, ct, sp, cp = np.sin(theta), np.cos(theta), np.sin(phi), np.cos(phi)
    return (np.stack([st * cp, st * sp, ct], -1), np.stack([ct * cp, ct * sp, -st], -1),
            np.stack([-sp, cp, np.zeros_like(sp)], -1))


def grid_normals(ntheta: int = GRID_THETA, nphi: int = GRID_PHI):
    """(normals, e_theta, e_phi), each (ntheta * nphi, 3) float64, node (i, j) at row
    ``i * nphi + j``: theta = pi i / (ntheta - 1) from +z, phi = 2 pi j / nphi from +x.
    At the poles the frame is the limit along the node's meridian."""
    th = np.pi * np.arange(ntheta) / (ntheta - 1)
    ph = 2.0 * np.pi * np.arange(nphi) / nphi
    t, p = np.meshgrid(th, ph, indexing="ij")
    return tuple(x.reshape(-1, 3) for x in spherical_frame(t, p))


def vertex_taps(normals: np.ndarray, ntheta: int = GRID_THETA, nphi: int = GRID_PHI):
    """Per unit normal (V, 3): the four grid nodes (V, 4) int64, their bilinear weights
    (V, 4) float64 and (cos beta, sin beta) (V, 2) of the vertex's tangent in its spherical
    frame (the frame the node sums are in)."""
    n = np.asarray(normals, np.float64)
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    theta = np.arccos(np.clip(n[:, 2], -1.0, 1.0))
    phi = np.mod(np.arctan2(n[:, 1], n[:, 0]), 2.0 * np.pi)
    u = theta * ((ntheta - 1) / np.pi)
    i0 = np.clip(np.floor(u).astype(np.int64), 0, ntheta - 2)
    a = np.clip(u - i0, 0.0, 1.0)
    w = phi * (nphi / (2.0 * np.pi))
    j = np.floor(w).astype(np.int64)
    b = np.clip(w - j, 0.0, 1.0)
    j0 = np.mod(j, nphi)
    j1 = np.mod(j0 + 1, nphi)
    nodes = np.stack([i0 * nphi + j0, i0 * nphi + j1, (i0 + 1) * nphi + j0, (i0 + 1) * nphi + j1], 1)
    weights = np.stack([(1 - a) * (1 - b), (1 - a) * b, a * (1 - b), a * b], 1)
    _, et, ep = spherical_frame(theta, phi)
    t, _ = tangent_frames(n)
    rot = np.stack([np.sum(t * et, 1), np.sum(t * ep, 1)], 1)
    rot /= np.maximum(np.linalg.norm(rot, axis=1, keepdims=True), 1e-300)
    return nodes, weights, rot


@nb.njit(cache=True, inline="always")
def _cos(nrm, i, dirs, t):
    return nrm[i, 0] * dirs[t, 0] + nrm[i, 1] * dirs[t, 1] + nrm[i, 2] * dirs[t, 2]


@nb.njit(parallel=True, cache=True)
def _node_counts(nrm, dirs, counts):
    """counts[i + 1] = the texels above node i's horizon (the test of :func:`_node_kernel`)."""
    for i in nb.prange(nrm.shape[0]):
        m = 0
        for t in range(dirs.shape[0]):
            if _cos(nrm, i, dirs, t) > 0.0:
                m += 1
        counts[i + 1] = m


@nb.njit(parallel=True, cache=True, error_model="numpy")
def _node_kernel(nrm, et, ep, dirs, dw, light, tidx, mmax, inv_step, eta, counts):
    """The open-sky kernel of each node over the texels above its horizon: (texel (nnz,)
    int32, values (nnz, K + 1) float32: K single-scattering terms without the albedo, then
    the baseline's cos_i dw), rows of node i at counts-prefix offsets (counts (N + 1,), the
    prefix sums of :func:`_node_counts`, the same test in the same arithmetic)."""
    nn = nrm.shape[0]
    nt = dirs.shape[0]
    nk = light.shape[1]
    nodes = light.shape[0]
    tex = np.empty(counts[nn], dtype=np.int32)
    val = np.zeros((counts[nn], nk + 1), dtype=np.float32)
    inv_eta = 1.0 / eta
    for i in nb.prange(nn):
        trig = np.empty(2 * mmax + 1)
        e = counts[i]
        for t in range(nt):
            dx, dy, dz = dirs[t, 0], dirs[t, 1], dirs[t, 2]
            cos_i = _cos(nrm, i, dirs, t)
            if not cos_i > 0.0 or e >= counts[i + 1]:
                continue
            tex[e] = t
            val[e, nk] = cos_i * dw[t]
            cos_t = refracted_cos(cos_i, inv_eta, 1.0)
            if cos_t > 0.0:
                w0 = fresnel_transmittance_scalar(eta, cos_i) * dw[t]
                j0, fr0, c1, s1 = cone_taps((et[i, 0] * dx + et[i, 1] * dy + et[i, 2] * dz) * inv_eta,
                                            (ep[i, 0] * dx + ep[i, 1] * dy + ep[i, 2] * dz) * inv_eta,
                                            inv_step, nodes, 1.0)
                cone_trig(c1, s1, mmax, trig, 1.0)
                for k in range(nk):
                    val[e, k] = cone_radial(light, k, j0, fr0) * trig[tidx[k]] * w0
            e += 1
    return tex, val


@nb.njit(parallel=True, cache=True)
def _node_sums(offsets, tex, val, lights, nphi, out):
    """out[i nphi + j + q nphi / 4, k, c] = sum over quarter node (i, j)'s texels of
    val[e, k] * lights[tex[e], 3 q + c] (lights[:, 3 q + c]: channel c of the lighting at the
    texels a quarter turn about +z away, q times; the quarter kernel read once for the four).
    The twelve (q, c) columns are contiguous, so the innermost loop is one vector row."""
    nn = offsets.shape[0] - 1
    nk = val.shape[1]
    nl = lights.shape[1]
    qw = nphi // 4
    for i in nb.prange(nn):
        row = (i // qw) * nphi + i % qw
        acc = np.zeros((nk, nl))
        for e in range(offsets[i], offsets[i + 1]):
            lt = lights[tex[e]]
            for k in range(nk):
                v = np.float64(val[e, k])
                a = acc[k]
                for j in range(nl):
                    a[j] += v * lt[j]
        for q in range(4):
            o = row + q * qw
            for k in range(nk):
                for c in range(3):
                    out[o, k, c] = acc[k, 3 * q + c]


#: Vertices per parallel task of the per-vertex pass (scratch allocated once per task).
ADD_CHUNK = 2048


@nb.njit(parallel=True, cache=True)
def _add_single(rows, nodes, weights, rot, sums, albedo, pair, mode, mmax, out):
    """out[v, k*3 + c] += albedo_c * (the interpolated node sums of term k, in the vertex's
    frame) for v in rows; pair[k]: the sin partner of a cos term (-1: none), mode[k] >= 0 its m.
    sums (N, S) with the K terms' three channels first in each row (k * 3 + c), so that the
    four taps and the output are contiguous rows."""
    ncol = out.shape[1]
    nk = ncol // 3
    nr = rows.shape[0]
    alb = np.empty(ncol)
    for j in range(ncol):
        alb[j] = albedo[j % 3]
    for ch in nb.prange((nr + ADD_CHUNK - 1) // ADD_CHUNK):
        acc = np.empty(ncol)
        cm = np.empty(mmax + 1)
        sm = np.empty(mmax + 1)
        for r in range(ch * ADD_CHUNK, min(nr, (ch + 1) * ADD_CHUNK)):
            v = rows[r]
            s0, s1, s2, s3 = sums[nodes[v, 0]], sums[nodes[v, 1]], sums[nodes[v, 2]], sums[nodes[v, 3]]
            w0, w1, w2, w3 = weights[v, 0], weights[v, 1], weights[v, 2], weights[v, 3]
            for j in range(ncol):
                acc[j] = ((w0 * s0[j] + w1 * s1[j]) + w2 * s2[j]) + w3 * s3[j]
            cb, sb = rot[v, 0], rot[v, 1]
            cm[0] = 1.0
            sm[0] = 0.0
            for m in range(1, mmax + 1):
                cm[m] = cm[m - 1] * cb - sm[m - 1] * sb
                sm[m] = sm[m - 1] * cb + cm[m - 1] * sb
            for k in range(nk):
                p = pair[k]
                if p < 0:
                    continue
                m = mode[k]
                for c in range(3):
                    ck, sk = acc[3 * k + c], acc[3 * p + c]
                    acc[3 * k + c] = ck * cm[m] + sk * sm[m]
                    acc[3 * p + c] = sk * cm[m] - ck * sm[m]
            o = out[v]
            for j in range(ncol):
                o[j] += alb[j] * acc[j]


@nb.njit(parallel=True, cache=True)
def _add_baseline(rows, nodes, weights, sums, col, out):
    for r in nb.prange(rows.shape[0]):
        v = rows[r]
        for c in range(3):
            acc = 0.0
            for q in range(4):
                acc += weights[v, q] * sums[nodes[v, q], col, c]
            out[v, c] += acc


def bin16(cube: np.ndarray) -> np.ndarray:
    """(6, 32, 32, 3) radiance -> (1536, 3) float64: the mean of each 2 x 2 block, the
    lighting the bake's 6 x 16 x 16 transport sees through the 32 x 32 Haar basis."""
    c = np.asarray(cube, np.float64)
    r = c.shape[1] // TEXELS
    return c.reshape(6, TEXELS, r, TEXELS, r, 3).mean(axis=(2, 4)).reshape(-1, 3)


def azimuth_pairs(modes: np.ndarray, light: np.ndarray) -> np.ndarray:
    """(K,) int64: for each cos term of order m > 0 its sin partner (the same radial table,
    the j-th sin term of that order for the j-th cos term), else -1."""
    modes = np.asarray(modes, np.int64)
    pair = np.full(len(modes), -1, np.int64)
    for m in sorted({int(x) for x in modes if x > 0}):
        cos_k = np.flatnonzero(modes == m)
        sin_k = np.flatnonzero(modes == -m)
        if len(cos_k) != len(sin_k):
            raise ValueError(f"azimuthal order {m} has {len(cos_k)} cos and {len(sin_k)} sin terms")
        for a, b in zip(cos_k, sin_k):
            if not np.allclose(light[a], light[b], rtol=1e-5, atol=1e-7 * float(np.abs(light).max())):
                raise ValueError(f"terms {a} and {b} of order {m} do not share a radial table")
            pair[a] = b
    return pair


class OpenSky:
    """The open-sky split of one bake at run time (module docstring).

    flags : (V, 2) uint8 (the single entry's ``open_sky``: column 0 single scattering,
    1 the baseline); light : (K, nodes) radial tables of ``g_k`` (``phase_light``);
    modes : (K,) ``phase_modes``; rho_max, eta; albedo : (3,) sigma_s / sigma_t.
    """

    def __init__(self, flags: np.ndarray, light: np.ndarray, modes: np.ndarray, rho_max: float, eta: float,
                 albedo: np.ndarray, ntheta: int = GRID_THETA, nphi: int = GRID_PHI) -> None:
        self.flags = np.ascontiguousarray(flags, np.uint8)
        self.light = np.ascontiguousarray(np.asarray(light, np.float64).T)  # (nodes, K) channel-last
        self.modes = np.asarray(modes, np.int64)
        self.rho_max = float(rho_max)
        self.eta = float(eta)
        self.albedo = np.asarray(albedo, np.float64).reshape(3)
        self.ntheta, self.nphi = int(ntheta), int(nphi)
        self.pair = azimuth_pairs(self.modes, np.asarray(light, np.float64))
        self.rows = {"single": np.flatnonzero(self.flags[:, 0]).astype(np.int64),
                     "baseline": np.flatnonzero(self.flags[:, 1]).astype(np.int64)}
        self._kernel = None
        self._taps = None

    def subset(self, rows: np.ndarray) -> "OpenSky":
        """The same split for the vertices ``rows`` only (the grid's kernel, which depends on
        the material alone, shared)."""
        sub = OpenSky(self.flags[np.asarray(rows, np.int64)], self.light.T, self.modes, self.rho_max, self.eta,
                      self.albedo, self.ntheta, self.nphi)
        sub._kernel = self.kernel()
        return sub

    def active(self, group: str) -> bool:
        return len(self.rows.get(group, ())) > 0

    @property
    def terms(self) -> int:
        return self.light.shape[1]

    def kernel(self):
        """(offsets, texels, values, turns) of the grid's open-sky kernel (built once): the
        nodes of the first quarter of the longitudes only (``j < nphi / 4``), and ``turns``
        (4, 1536) the texel each texel goes to under a quarter turn about +z, q times.  The
        cube is symmetric under those turns, and so is the grid with its spherical frames:
        node (i, j + q nphi / 4) has node (i, j)'s kernel against the lighting turned back."""
        if self._kernel is None:
            from translume.bake.cubemap import texel_directions, texel_solid_angles

            if self.nphi % 4:
                raise ValueError(f"the grid's longitudes must be a multiple of 4, got {self.nphi}")
            n, et, ep = grid_normals(self.ntheta, self.nphi)
            quarter = (np.arange(len(n)) % self.nphi) < self.nphi // 4
            n, et, ep = n[quarter], et[quarter], ep[quarter]
            dirs = texel_directions(TEXELS).reshape(-1, 3).astype(np.float64)
            dw = texel_solid_angles(TEXELS).reshape(-1).astype(np.float64)
            turns = np.empty((4, len(dirs)), np.int64)
            d = dirs
            for q in range(4):
                hit = np.argmax(d @ dirs.T, axis=1)
                if np.abs(dirs[hit] - d).max() > 1e-9:
                    raise ValueError("the cube's texels are not symmetric under a quarter turn about +z")
                turns[q] = hit
                d = np.stack([-d[:, 1], d[:, 0], d[:, 2]], 1)  # a further quarter turn about +z
            counts = np.zeros(len(n) + 1, np.int64)
            _node_counts(n, dirs, counts)
            counts = np.cumsum(counts)
            mmax = int(np.abs(self.modes).max(initial=0))
            tidx = np.where(self.modes >= 0, self.modes, mmax - self.modes)
            inv_step = (self.light.shape[0] - 1) / self.rho_max
            tex, val = _node_kernel(n, et, ep, dirs, dw, self.light, tidx, mmax, inv_step, self.eta, counts)
            self._kernel = (counts, tex, val, turns)
        return self._kernel

    def node_sums(self, cube: np.ndarray) -> np.ndarray:
        """(N, K + 1, 3) float64: the open-sky kernel of every node against ``cube``
        (6, 32, 32, 3) in the node's spherical frame (the last term: the baseline)."""
        offsets, tex, val, turns = self.kernel()
        light = bin16(cube)
        out = np.empty((self.ntheta * self.nphi, val.shape[1], 3))
        lights = np.ascontiguousarray(light[turns].transpose(1, 0, 2).reshape(len(light), 12))  # (T, 3 q + c)
        _node_sums(offsets, tex, val, lights, self.nphi, out)
        return out

    def kernel_bytes(self) -> int:
        """Bytes :meth:`node_sums` reads (the grid's kernel)."""
        offsets, tex, val, _ = self.kernel()
        return int(offsets.nbytes + tex.nbytes + val.nbytes)

    def pass_bytes(self, group: str, cols: int) -> int:
        """Bytes :meth:`add_products` reads and writes for ``group`` (taps, products)."""
        rows = len(self.rows[group])
        return int(rows * (4 * 4 + 4 * 4 + 2 * 4 + 8 + 2 * 4 * cols))

    def taps(self, normals: np.ndarray):
        """vertex_taps of the vertices' normals (int32 nodes, float32 weights and rotations:
        the per-vertex pass reads them at every lighting change), computed once."""
        if self._taps is None:
            nodes, weights, rot = vertex_taps(normals, self.ntheta, self.nphi)
            self._taps = (nodes.astype(np.int32), weights.astype(np.float32), rot.astype(np.float32))
        return self._taps

    def add_products(self, group: str, normals: np.ndarray, sums: np.ndarray, out: np.ndarray) -> None:
        """Add the open-sky products of the flagged vertices of ``group`` ("single": (V, 3K),
        "baseline": (V, 3)) to ``out`` in place, from :meth:`node_sums`."""
        rows = self.rows[group]
        if not len(rows):
            return
        nodes, weights, rot = self.taps(normals)
        if group == "single":
            mmax = int(np.abs(self.modes).max(initial=0))
            _add_single(rows, nodes, weights, rot, sums.reshape(len(sums), -1), self.albedo, self.pair,
                        np.abs(self.modes), mmax, out)
        else:
            _add_baseline(rows, nodes, weights, sums, self.terms, out)


def open_sky_exact(sky: OpenSky, group: str, normals: np.ndarray, cube: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """The open-sky products of vertices ``rows`` without the grid: (len(rows), 3K) or
    (len(rows), 3) float64, the sum over every texel at each vertex's own normal and frame
    (numpy; a reference, meant for up to a few thousand vertices)."""
    from translume.bake.cubemap import texel_directions, texel_solid_angles
    from translume.bake.phase import cone_lookup
    from translume.bake.spherical import refract_directions

    dirs = texel_directions(TEXELS).reshape(-1, 3).astype(np.float64)
    dw = texel_solid_angles(TEXELS).reshape(-1).astype(np.float64)
    L = bin16(cube)
    n = np.asarray(normals, np.float64)[np.asarray(rows, np.int64)]
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    k = sky.terms
    out = np.zeros((len(n), 3 * k if group == "single" else 3))
    for s in range(0, len(n), 256):
        nn = n[s:s + 256]
        cos_i = nn @ dirs.T                                   # (v, T)
        up = cos_i > 0.0
        if group == "baseline":
            out[s:s + 256] = (np.where(up, cos_i, 0.0) * dw) @ L
            continue
        c = np.clip(cos_i, 0.0, 1.0)
        wr, cos_t = refract_directions(np.broadcast_to(dirs, (len(nn),) + dirs.shape),
                                       np.broadcast_to(nn[:, None, :], (len(nn),) + dirs.shape), sky.eta)
        g = cone_lookup(sky.light.T, sky.modes, sky.rho_max, wr, nn[:, None, :])  # (v, T, K)
        w0 = np.where(up & (np.asarray(cos_t) > 0.0), fresnel_transmittance(sky.eta, c), 0.0) * dw
        prod = np.einsum("vtk,vt,tc->vkc", g, w0, L) * sky.albedo[None, None, :]
        out[s:s + 256] = prod.reshape(len(nn), 3 * k)
    return out
