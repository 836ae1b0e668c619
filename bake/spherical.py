"""Sphere and cube-map maths, one implementation each, for every numba kernel (and numpy wrappers).

The kernels of the bake (``bake.single_kernels``, ``bake.transport_kernels``,
``bake.hierarchy``) and of the run time (``app.lighting``, ``app.relight``) inline
these small ``@njit`` helpers; ``bake.cubemap`` and ``bake.haar`` wrap them for numpy
callers.  Conventions (documented in ``bake.cubemap`` and ``bake.haar``):

* cube faces in OpenGL order ``+X, -X, +Y, -Y, +Z, -Z`` with the OpenGL
  ``(sc, tc, ma)`` face table (:data:`FACE_TABLE`); the major axis wins ties in the
  order x, y, z; ``u = sc / |ma|``, ``v = tc / |ma|`` in ``[-1, 1]``; texel
  ``(face, row, col)`` with ``col = floor((u + 1) R / 2)``, flat index
  ``face R^2 + row R + col``; bilinear lookups between texel centres, clamped to
  the centres of the border texels (no filtering across faces);
* the orthonormal non-standard Haar pyramid of one face (``bake.haar``);
* top-k: the k largest magnitudes, ties to the lower position, in ascending order;
* Morton codes: 3 bits per level, x the most significant of each triple;
* refraction into a medium of relative index ``eta`` (Snell, unpolarised).

The lat-long mapping of the environments is not here: it lives in
``translume.assets.envmaps`` (:func:`~translume.assets.envmaps.latlong_to_direction`),
which ``assets`` itself needs and cannot import from ``bake``.

The helpers keep the floating-point type of their arguments (float32 in, float32
arithmetic), so the float32 relight kernels and the float64 bake share them.  A kernel
that inlines a helper is compiled with its own ``fastmath`` / ``error_model`` flags.
This module is one of the kernel sources whose digest names numba's cache folder
(``bake.kernel_cache_dir``): an edit here recompiles every kernel that inlines it.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

#: For each face: (axis of ma, sign of ma, axis of sc, sign of sc, axis of tc, sign of tc),
#: i.e. the OpenGL table  sc = sign_s * d[axis_s], tc = sign_t * d[axis_t], ma = d[axis_m].
#: :func:`face_coords` and :func:`face_point` are this table written as branches.
FACE_TABLE: tuple[tuple[int, int, int, int, int, int], ...] = (
    (0, +1, 2, -1, 1, -1),  # +X: sc = -z, tc = -y
    (0, -1, 2, +1, 1, -1),  # -X: sc = +z, tc = -y
    (1, +1, 0, +1, 2, +1),  # +Y: sc = +x, tc = +z
    (1, -1, 0, +1, 2, -1),  # -Y: sc = +x, tc = -z
    (2, +1, 0, +1, 1, -1),  # +Z: sc = +x, tc = -y
    (2, -1, 0, -1, 1, -1),  # -Z: sc = -x, tc = -y
)


# ----------------------------------------------------------------------------- cube faces

@nb.njit(cache=True, inline="always")
def major_face(x, y, z):
    """Cube face (0..5) of direction (x, y, z): the major axis, ties to the lower axis."""
    return face_uv(x, y, z)[0]


@nb.njit(cache=True, inline="always")
def face_coords(face, x, y, z):
    """(sc, tc, ma) of the vector (x, y, z) on ``face`` (:data:`FACE_TABLE`), same type as x."""
    if face == 0:
        return -z, -y, x
    if face == 1:
        return z, -y, -x
    if face == 2:
        return x, z, y
    if face == 3:
        return x, -z, -y
    if face == 4:
        return x, -y, z
    return -x, -y, -z


@nb.njit(cache=True, inline="always")
def face_uv(x, y, z):
    """(face, u, v, |ma|) of direction (x, y, z): the major axis (ties to the lower axis),
    u = sc / |ma|, v = tc / |ma| as one reciprocal times sc and tc (:func:`face_coords`'s
    table, written out per face so that fastmath kernels compile it as before); float32
    in, float32 out."""
    ax, ay, az = abs(x), abs(y), abs(z)
    if ax >= ay and ax >= az:
        inv = np.reciprocal(ax)
        if x < 0:
            return 1, z * inv, -y * inv, ax
        return 0, -z * inv, -y * inv, ax
    if ay >= az:
        inv = np.reciprocal(ay)
        if y < 0:
            return 3, x * inv, -z * inv, ay
        return 2, x * inv, z * inv, ay
    inv = np.reciprocal(az)
    if z < 0:
        return 5, -x * inv, -y * inv, az
    return 4, x * inv, -y * inv, az


@nb.njit(cache=True, inline="always")
def face_point(face, u, v):
    """The point (x, y, z) of face-plane coordinates (u, v) on the unit-distance plane of
    ``face`` (not normalised): the inverse of :func:`face_uv` up to length."""
    if face == 0:
        return 1.0, -v, -u
    if face == 1:
        return -1.0, -v, u
    if face == 2:
        return u, 1.0, v
    if face == 3:
        return u, -1.0, -v
    if face == 4:
        return u, -v, 1.0
    return -u, -v, -1.0


@nb.njit(cache=True, inline="always")
def texel_index(face, u, v, r):
    """Flat index ``(face R + row) R + col`` of the texel holding (u, v) on an R x R face."""
    col = min(max(int((u + 1.0) * 0.5 * r), 0), r - 1)
    row = min(max(int((v + 1.0) * 0.5 * r), 0), r - 1)
    return (face * r + row) * r + col


@nb.njit(cache=True, inline="always")
def bilinear_taps(size, u, v, one, half):
    """Bilinear taps of (u, v) on a face of ``size`` texels: ``(r0, c0, r1, c1, fx, fy)``.

    Texel centres sit at integer coordinates, which are clamped to ``[0, R - 1]`` (the
    border centres); ``fx``, ``fy`` in [0, 1] are the weights of column c1 and row r1.
    size (R), one (1) and half (1/2) in the working float type, the last two as literal
    constants (1.0 and 0.5, or float32 globals), so that fastmath kernels fold them.
    """
    zero = one - one
    top = size - one
    x = min(max((u + one) * half * size - half, zero), top)
    y = min(max((v + one) * half * size - half, zero), top)
    r = int(size)
    c0 = min(int(x), r - 1)  # x, y >= 0: truncation is floor
    r0 = min(int(y), r - 1)
    return r0, c0, min(r0 + 1, r - 1), min(c0 + 1, r - 1), x - np.floor(x), y - np.floor(y)


@nb.njit(cache=True, inline="always")
def fine_index(j, r, fine):
    """Flat index on a ``fine`` x ``fine`` cube of the texel (or Haar coefficient) with flat
    index j on an R x R cube at the same (face, row, col): the coarse levels of the fine
    Haar basis (``bake.haar.coarse_to_fine_index``)."""
    f = j // (r * r)
    rem = j - f * r * r
    return (f * fine + rem // r) * fine + rem % r


@nb.njit(cache=True, error_model="numpy")
def directions_face_uv(d, face, u, v):
    """:func:`face_uv` of directions ``d (M, 3)`` float64 into face (M,) int64, u, v (M,) float64."""
    for i in range(d.shape[0]):
        face[i], u[i], v[i], _ = face_uv(d[i, 0], d[i, 1], d[i, 2])


@nb.njit(cache=True, error_model="numpy")
def directions_taps(d, r, face, rows, cols, frac):
    """:func:`face_uv` and :func:`bilinear_taps` of directions ``d (M, 3)`` float64 on R x R
    faces: face (M,) int64, rows (M, 2) and cols (M, 2) int64 (r0, r1 and c0, c1),
    frac (M, 2) float64 (fx, fy: the weights of column c1 and row r1)."""
    size = float(r)
    for i in range(d.shape[0]):
        f, u, v, _ = face_uv(d[i, 0], d[i, 1], d[i, 2])
        r0, c0, r1, c1, fx, fy = bilinear_taps(size, u, v, 1.0, 0.5)
        face[i] = f
        rows[i, 0], rows[i, 1] = r0, r1
        cols[i, 0], cols[i, 1] = c0, c1
        frac[i, 0], frac[i, 1] = fx, fy


@nb.njit(cache=True, error_model="numpy")
def directions_index(d, r, out):
    """:func:`texel_index` of directions ``d (M, 3)`` float64 on R x R faces into out (M,) int64."""
    for i in range(d.shape[0]):
        face, u, v, _ = face_uv(d[i, 0], d[i, 1], d[i, 2])
        out[i] = texel_index(face, u, v, r)


# ----------------------------------------------------------------------------- Haar

@nb.njit(cache=True)
def haar2d_inplace(face, tmp):
    """Forward orthonormal non-standard Haar pyramid (``bake.haar`` layout) of one face
    ``(R, R, C)`` float64 in place: axes 0 and 1 are the face, the C channels independent.
    Every 2x2 block ``[[a, b], [c, d]]`` goes to ``(a + b + c + d) / 2`` (scaling),
    ``(a - b + c - d) / 2``, ``(a + b - c - d) / 2``, ``(a - b - c + d) / 2``.
    tmp: (R, R, C) scratch."""
    nc = face.shape[2]
    s = face.shape[0]
    while s > 1:
        h = s // 2
        for i in range(h):
            for j in range(h):
                for ch in range(nc):
                    a = face[2 * i, 2 * j, ch]
                    b = face[2 * i, 2 * j + 1, ch]
                    c = face[2 * i + 1, 2 * j, ch]
                    d = face[2 * i + 1, 2 * j + 1, ch]
                    tmp[i, j, ch] = (a + b + c + d) * 0.5
                    tmp[i, h + j, ch] = (a - b + c - d) * 0.5
                    tmp[h + i, j, ch] = (a + b - c - d) * 0.5
                    tmp[h + i, h + j, ch] = (a - b - c + d) * 0.5
        face[:s, :s, :] = tmp[:s, :s, :]
        s = h


@nb.njit(cache=True)
def ihaar2d_inplace(face, tmp):
    """Inverse of :func:`haar2d_inplace` on one face ``(R, R, C)`` in place; tmp (R, R, C) scratch."""
    nc = face.shape[2]
    r = face.shape[0]
    s = 2
    while s <= r:
        h = s // 2
        for i in range(h):
            for j in range(h):
                for ch in range(nc):
                    lo = face[i, j, ch]
                    hz = face[i, h + j, ch]
                    vt = face[h + i, j, ch]
                    dg = face[h + i, h + j, ch]
                    tmp[2 * i, 2 * j, ch] = (lo + hz + vt + dg) * 0.5
                    tmp[2 * i, 2 * j + 1, ch] = (lo - hz + vt - dg) * 0.5
                    tmp[2 * i + 1, 2 * j, ch] = (lo + hz - vt - dg) * 0.5
                    tmp[2 * i + 1, 2 * j + 1, ch] = (lo - hz - vt + dg) * 0.5
        face[:s, :s, :] = tmp[:s, :s, :]
        s *= 2


@nb.njit(cache=True, parallel=True)
def _haar_faces_parallel(faces, inverse):
    for f in nb.prange(faces.shape[0]):
        tmp = np.empty(faces.shape[1:])
        if inverse:
            ihaar2d_inplace(faces[f], tmp)
        else:
            haar2d_inplace(faces[f], tmp)


@nb.njit(cache=True)
def _haar_faces_serial(faces, inverse):
    tmp = np.empty(faces.shape[1:])
    for f in range(faces.shape[0]):
        if inverse:
            ihaar2d_inplace(faces[f], tmp)
        else:
            haar2d_inplace(faces[f], tmp)


#: Values below which :func:`haar_faces` runs on one thread: one lighting cube (6 x 32 x 32
#: x 3, 18k values) takes 0.04 ms, less than waking the thread pool after an idle gap
#: (up to several ms on the development VM, docs/design.md section 5).
SERIAL_VALUES = 1 << 17


def haar_faces(faces, inverse):
    """:func:`haar2d_inplace` (or, with ``inverse``, :func:`ihaar2d_inplace`) of every face
    of ``faces (m, R, R, C)`` float64 in place (in parallel over faces from
    :data:`SERIAL_VALUES` values on; the same numbers either way)."""
    if faces.size < SERIAL_VALUES:
        _haar_faces_serial(faces, inverse)
    else:
        _haar_faces_parallel(faces, inverse)


# ----------------------------------------------------------------------------- top-k

@nb.njit(cache=True, inline="always")
def _worse(mag, a, b):
    """Ranking of the top-k selection: larger magnitude first, then lower position."""
    return mag[a] < mag[b] or (mag[a] == mag[b] and a > b)


@nb.njit(cache=True)
def top_k_select(mag, k, sel, positive_only=True):
    """Positions of the ``k`` largest ``mag`` (1-D), ties to the lower position, into
    ``sel[:m]`` in ascending order; returns m (= min(k, candidates)).

    positive_only (default): entries with ``mag <= 0`` are never selected.  A binary min-heap on
    the ranking (root: the worst kept entry): O(n log k), no copy of ``mag``.  The set
    equals "every entry above the k-th largest value, then those equal to it in
    position order".  sel: (>= min(k, n),) int64.
    """
    size = mag.shape[0]
    k = min(k, size)
    m = 0
    for j in range(size):
        if positive_only and mag[j] <= 0.0:
            continue
        if m < k:  # push j and sift up
            pos = m
            sel[pos] = j
            m += 1
            while pos > 0:
                par = (pos - 1) >> 1
                if not _worse(mag, sel[pos], sel[par]):
                    break
                sel[pos], sel[par] = sel[par], sel[pos]
                pos = par
        elif mag[j] > mag[sel[0]]:  # j is after every kept position: an equal value never wins
            sel[0] = j
            pos = 0
            while True:
                w = 2 * pos + 1
                if w >= m:
                    break
                if w + 1 < m and _worse(mag, sel[w + 1], sel[w]):
                    w += 1
                if not _worse(mag, sel[w], sel[pos]):
                    break
                sel[pos], sel[w] = sel[w], sel[pos]
                pos = w
    sel[:m].sort()
    return m


@nb.njit(cache=True, parallel=True)
def top_k_rows(mag, k, sel):
    """:func:`top_k_select` of every row of ``mag (n, D)`` (all entries candidates) into
    ``sel (n, min(k, D))`` int64."""
    for i in nb.prange(mag.shape[0]):
        top_k_select(mag[i], k, sel[i], False)


def top_k_indices(mag: np.ndarray, k: int) -> np.ndarray:
    """numpy front of :func:`top_k_select` (every entry a candidate): (n, D) -> (n, min(k, D))
    int64 positions per row, ascending; ties to the lower position."""
    m = np.ascontiguousarray(mag, dtype=np.float64)
    flat = m.reshape(-1, m.shape[-1])
    out = np.empty((flat.shape[0], max(min(int(k), flat.shape[1]), 0)), np.int64)
    if out.size:
        top_k_rows(flat, int(k), out)
    return out.reshape(m.shape[:-1] + out.shape[-1:])


# ----------------------------------------------------------------------------- Morton codes

@nb.njit(cache=True, inline="always")
def morton3(ix, iy, iz, bits):
    """Morton code of integer cell coordinates (each < 2^bits): bit b of x, y, z at
    3b + 2, 3b + 1, 3b (x the most significant of each triple)."""
    code = 0
    for b in range(bits - 1, -1, -1):
        code = (code << 3) | (((ix >> b) & 1) << 2) | (((iy >> b) & 1) << 1) | ((iz >> b) & 1)
    return code


@nb.njit(cache=True)
def morton_cells(q, bits):
    """:func:`morton3` of integer cells ``q (N, 3)`` (columns x, y, z, each < 2^bits; only
    their low ``bits`` bits count) -> (N,) int64."""
    out = np.empty(q.shape[0], dtype=np.int64)
    for i in range(q.shape[0]):
        out[i] = morton3(q[i, 0], q[i, 1], q[i, 2], bits)
    return out


@nb.njit(cache=True)
def morton_codes(p, lo, inv, bits):
    """Morton codes (N,) int64 of points ``p (N, 3)``: cell ``int((p - lo) inv)`` per axis,
    clamped to ``[0, 2^bits - 1]``; lo (3,), inv cells per unit length."""
    n = p.shape[0]
    out = np.empty(n, dtype=np.int64)
    cells = (1 << bits) - 1
    for i in range(n):
        qx = min(max(int((p[i, 0] - lo[0]) * inv), 0), cells)
        qy = min(max(int((p[i, 1] - lo[1]) * inv), 0), cells)
        qz = min(max(int((p[i, 2] - lo[2]) * inv), 0), cells)
        out[i] = morton3(qx, qy, qz, bits)
    return out


# ----------------------------------------------------------------------------- refraction

@nb.njit(cache=True, inline="always")
def refracted_cos(cos_i, inv_eta, one):
    """cos of the refracted angle for incidence cosine ``cos_i`` into relative index
    1 / ``inv_eta``: ``sqrt(max(0, 1 - (1 - cos_i^2) / eta^2))`` (0 past the critical angle).
    ``one`` (1) in the working float type, a literal constant (1.0, or a float32 global) so
    that float32 kernels stay in float32 (as :func:`bilinear_taps`' constants)."""
    return math.sqrt(max(one - one, one - (one - cos_i * cos_i) * inv_eta * inv_eta))


@nb.njit(cache=True, inline="always")
def refract(dx, dy, dz, nx, ny, nz, cos_i, cos_t, inv_eta):
    """Refracted direction of the outside direction d (unit, away from the surface, cosine
    ``cos_i`` with the unit normal n): ``cos_t n + (d - cos_i n) / eta``, inside the medium
    and continuing toward where d points (unit up to rounding; cos_t from :func:`refracted_cos`)."""
    return (cos_t * nx + (dx - cos_i * nx) * inv_eta,
            cos_t * ny + (dy - cos_i * ny) * inv_eta,
            cos_t * nz + (dz - cos_i * nz) * inv_eta)


@nb.njit(cache=True, error_model="numpy")
def _refract_rows(w, n, inv_eta, out, cos_t):
    """:func:`refract` of rows ``w (M, 3)`` at normals ``n (M, 3)`` (float64), the incidence
    cosine clamped to [0, 1], into out (M, 3) normalised and cos_t (M,)."""
    for i in range(w.shape[0]):
        c = min(max(w[i, 0] * n[i, 0] + w[i, 1] * n[i, 1] + w[i, 2] * n[i, 2], 0.0), 1.0)
        ct = refracted_cos(c, inv_eta, 1.0)
        x, y, z = refract(w[i, 0], w[i, 1], w[i, 2], n[i, 0], n[i, 1], n[i, 2], c, ct, inv_eta)
        s = 1.0 / math.sqrt(x * x + y * y + z * z)
        out[i, 0], out[i, 1], out[i, 2] = x * s, y * s, z * s
        cos_t[i] = ct


def refract_directions(w: np.ndarray, n: np.ndarray, eta: float) -> tuple[np.ndarray, np.ndarray]:
    """numpy front of :func:`refract`: outside directions ``w (..., 3)`` at unit normals
    ``n (..., 3)`` (broadcast together; both away from the surface, ``n . w <= 0`` is clamped
    to the horizon) into a medium of relative index ``eta``.

    Returns (unit refracted directions (..., 3) float64, inside the medium and continuing
    toward where ``w`` points; cos_t (...) = :func:`refracted_cos`, dimensionless).  Used
    for the light side (``w`` toward the light) and the view side (``w`` toward the viewer).
    """
    w, n = np.broadcast_arrays(np.asarray(w, np.float64), np.asarray(n, np.float64))
    if w.shape[-1:] != (3,):
        raise ValueError(f"directions must have shape (..., 3), got {w.shape}")
    lead = w.shape[:-1]
    wf = np.ascontiguousarray(w.reshape(-1, 3))
    nf = np.ascontiguousarray(n.reshape(-1, 3))
    out = np.empty_like(wf)
    cos_t = np.empty(len(wf))
    _refract_rows(wf, nf, 1.0 / float(eta), out, cos_t)
    return out.reshape(lead + (3,)), cos_t.reshape(lead)


# ----------------------------------------------------------------------------- local frames

@nb.njit(cache=True, inline="always")
def tangent_frame(nx, ny, nz, one):
    """A tangent and bitangent ``(tx, ty, tz, bx, by, bz)`` completing the unit normal n to
    an orthonormal frame (Duff et al. 2017, "Building an orthonormal basis, revisited"),
    a fixed function of n: the bake and the run time rebuild the same frame from the same
    stored (float32) normal.  ``one``: 1 in the working float type (see :func:`refracted_cos`)."""
    sign = one if nz >= one - one else -one
    a = -one / (sign + nz)
    b = nx * ny * a
    return (one + sign * nx * nx * a, sign * b, -sign * nx,
            b, sign + ny * ny * a, -ny)


@nb.njit(cache=True, inline="always")
def cone_taps(x, y, inv_step, nodes, one):
    """Linear taps of a radial table for a direction whose tangential coordinates in the
    frame of :func:`tangent_frame` are ``(x, y)``: returns (node j, fraction t, cos phi,
    sin phi) with ``rho = |(x, y)|`` between nodes ``j`` and ``j + 1`` of a table of
    ``nodes`` entries spaced ``1 / inv_step`` from rho = 0 (clamped to the last interval),
    and phi the azimuth (cos 1, sin 0 at rho = 0)."""
    rho = math.sqrt(x * x + y * y)
    f = rho * inv_step
    if not f >= one - one:  # NaN (a non-finite direction or spacing): the first interval
        f = one - one
    j = max(min(int(f), nodes - 2), 0)
    t = min(f - j, one)
    if rho > one - one:
        return j, t, x / rho, y / rho
    return j, t, one, one - one


@nb.njit(cache=True, inline="always")
def cone_trig(c1, s1, mmax, trig, one):
    """Fill ``trig (2 mmax + 1,)`` with ``cos(m phi)`` at ``m`` and ``sin(m phi)`` at
    ``mmax + m`` (m = 0..mmax; the angle-addition recurrence from cos phi, sin phi), the
    azimuthal factors of a cone factorisation's terms (:mod:`bake.phase`,
    ``PhaseFactors.trig_index`` says which entry each term takes)."""
    c = one
    s = one - one
    trig[0] = one
    for m in range(1, mmax + 1):
        c, s = c * c1 - s * s1, s * c1 + c * s1
        trig[m] = c
        trig[mmax + m] = s


@nb.njit(cache=True, inline="always")
def cone_radial(table, k, j, t):
    """The radial table ``table (nodes, K)`` (channel-last) of term ``k`` at the taps
    ``j, t`` of :func:`cone_taps`."""
    return table[j, k] + t * (table[j + 1, k] - table[j, k])


def tangent_frames(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """numpy twin of :func:`tangent_frame`: unit normals ``(..., 3)`` -> (tangents, bitangents),
    each ``(..., 3)`` float64."""
    n = np.asarray(n, dtype=np.float64)
    nx, ny, nz = n[..., 0], n[..., 1], n[..., 2]
    sign = np.where(nz >= 0.0, 1.0, -1.0)
    a = -1.0 / (sign + nz)
    b = nx * ny * a
    t = np.stack([1.0 + sign * nx * nx * a, sign * b, -sign * nx], axis=-1)
    bt = np.stack([b, sign + ny * ny * a, -ny], axis=-1)
    return t, bt
