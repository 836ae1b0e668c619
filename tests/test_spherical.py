"""bake.spherical against analytic identities and brute force (no second implementation)."""

from __future__ import annotations

import numpy as np
import pytest

from translume.bake import spherical as sp
from translume.bake.cubemap import face_basis, texel_directions


def random_unit(rng, n):
    x = rng.normal(size=(n, 3))
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def test_face_coords_are_the_face_table():
    rng = np.random.default_rng(0)
    for x in rng.normal(size=(50, 3)):
        for face, (am, sm, asx, ss, at, st) in enumerate(sp.FACE_TABLE):
            assert sp.face_coords(face, *x) == (ss * x[asx], st * x[at], sm * x[am])


@pytest.mark.parametrize("d, face", [((1, 1, 0), 0), ((1, 1, 1), 0), ((0, 1, 1), 2), ((-1, -1, 0), 1),
                                     ((0, 0, -1), 5), ((0, -2, 1), 3), ((-0.0, 0, 1), 4)])
def test_major_axis_ties_go_to_the_lower_axis(d, face):
    assert sp.major_face(*map(float, d)) == face


def test_face_uv_and_face_point_invert_each_other():
    rng = np.random.default_rng(1)
    for d in random_unit(rng, 500):
        face, u, v, m = sp.face_uv(*d)
        assert abs(u) <= 1.0 and abs(v) <= 1.0 and m == pytest.approx(np.abs(d).max(), rel=0, abs=0)
        p = np.array(sp.face_point(face, u, v))
        np.testing.assert_allclose(p / np.linalg.norm(p), d, rtol=0, atol=1e-15)
        np.testing.assert_array_equal(p, u * face_basis(face)[0] + v * face_basis(face)[1] + face_basis(face)[2])
    for face in range(6):
        for u, v in rng.uniform(-0.999, 0.999, size=(50, 2)):
            f2, u2, v2, _ = sp.face_uv(*sp.face_point(face, u, v))
            assert f2 == face and u2 == pytest.approx(u, abs=1e-15) and v2 == pytest.approx(v, abs=1e-15)


def test_face_uv_keeps_float32():
    x, y, z = np.float32(0.3), np.float32(-0.7), np.float32(0.2)
    face, u, v, m = sp.face_uv(x, y, z)
    inv = np.float32(1.0) / np.float32(0.7)
    assert face == 3 and m == np.float32(0.7)
    assert u == x * inv and v == -z * inv  # float32 products, not float64 ones
    assert u != float(x) / 0.7


def test_texel_index_of_texel_centres():
    for r in (1, 4, 16):
        d = texel_directions(r).reshape(-1, 3)
        out = np.empty(len(d), np.int64)
        sp.directions_index(d, r, out)
        np.testing.assert_array_equal(out, np.arange(6 * r * r))


def test_bilinear_lookup_of_a_linear_function_is_exact():
    r, k = 8, 3
    col, row = np.meshgrid(np.arange(r), np.arange(r))
    coef = np.array([[0.5, 2.0, -1.0], [1.0, -0.25, 0.75], [-3.0, 0.5, 0.5]])  # a + b col + c row per channel
    table = np.empty((6, r, r, k))
    for f in range(6):
        for c in range(k):
            table[f, :, :, c] = coef[c, 0] + coef[c, 1] * col + coef[c, 2] * row + 10.0 * f
    rng = np.random.default_rng(2)

    def lookup(d):  # the taps' weights (1 - fy)(1 - fx), (1 - fy) fx, fy (1 - fx), fy fx
        face, u, v, _ = sp.face_uv(*d)
        r0, c0, r1, c1, fx, fy = sp.bilinear_taps(float(r), u, v, 1.0, 0.5)
        return ((1 - fy) * ((1 - fx) * table[face, r0, c0] + fx * table[face, r0, c1])
                + fy * ((1 - fx) * table[face, r1, c0] + fx * table[face, r1, c1]))

    for d in random_unit(rng, 400):
        face, u, v, _ = sp.face_uv(*d)
        x = np.clip((u + 1) * 0.5 * r - 0.5, 0, r - 1)  # continuous column, clamped to the border centres
        y = np.clip((v + 1) * 0.5 * r - 0.5, 0, r - 1)
        np.testing.assert_allclose(lookup(d), coef[:, 0] + coef[:, 1] * x + coef[:, 2] * y + 10.0 * face,
                                   atol=1e-12)
    for f, i, j in [(0, 0, 0), (3, 7, 2), (5, 4, 7)]:  # texel centres give the texel
        np.testing.assert_allclose(lookup(texel_directions(r)[f, i, j]), table[f, i, j], atol=1e-12)


def test_bilinear_taps_stay_inside_the_face():
    for size in (1.0, 4.0, np.float32(16.0)):
        one, half = (1.0, 0.5) if isinstance(size, float) else (np.float32(1), np.float32(0.5))
        for u, v in [(-1.0, -1.0), (1.0, 1.0), (0.0, 0.999), (-0.3, 1.0)]:
            r0, c0, r1, c1, fx, fy = sp.bilinear_taps(size, u, v, one, half)
            assert 0 <= r0 <= r1 < size and 0 <= c0 <= c1 < size and 0 <= fx <= 1 and 0 <= fy <= 1


@pytest.mark.parametrize("r", [1, 2, 8])
def test_haar_is_orthonormal_and_inverts(r):
    eye = np.eye(r * r).reshape(r * r, r, r, 1)
    basis = eye.copy()
    tmp = np.empty((r, r, 1))
    for i in range(r * r):
        sp.haar2d_inplace(basis[i], tmp)
    b = basis.reshape(r * r, r * r)
    np.testing.assert_allclose(b @ b.T, np.eye(r * r), atol=1e-14)
    rng = np.random.default_rng(3)
    x = rng.normal(size=(4, r, r, 3))
    c = x.copy()
    sp.haar_faces(c, False)
    assert np.allclose((c ** 2).sum((1, 2, 3)), (x ** 2).sum((1, 2, 3)))
    sp.haar_faces(c, True)
    np.testing.assert_allclose(c, x, atol=1e-13)


def test_haar_of_one_block():
    face = np.array([[1.0, 2.0], [3.0, 5.0]])[:, :, None]
    sp.haar2d_inplace(face, np.empty((2, 2, 1)))
    a, b, c, d = 1.0, 2.0, 3.0, 5.0
    np.testing.assert_array_equal(face[:, :, 0], [[(a + b + c + d) / 2, (a - b + c - d) / 2],
                                                  [(a + b - c - d) / 2, (a - b - c + d) / 2]])


@pytest.mark.parametrize("positive_only", [True, False])
def test_top_k_against_argsort(positive_only):
    rng = np.random.default_rng(4)
    for k in (0, 1, 5, 32, 299, 300, 400):
        mag = np.round(rng.random(300) * 20) / 20  # many ties
        mag[rng.random(300) < 0.2] = 0.0
        sel = np.empty(max(k, 1), np.int64)
        m = sp.top_k_select(mag, k, sel, positive_only)
        cand = np.argsort(-mag, kind="stable")
        if positive_only:
            cand = cand[mag[cand] > 0]
        want = np.sort(cand[:k])
        assert m == len(want) and np.array_equal(sel[:m], want)
    rows = np.round(rng.normal(size=(7, 50)) * 3)
    np.testing.assert_array_equal(sp.top_k_indices(rows, 11),
                                  np.sort(np.argsort(-rows, axis=1, kind="stable")[:, :11], axis=1))


def test_morton_code_interleaves_bits():
    rng = np.random.default_rng(5)
    for ix, iy, iz in rng.integers(0, 1 << 10, size=(200, 3)):
        want = sum(((int(ix) >> b) & 1) << (3 * b + 2) | ((int(iy) >> b) & 1) << (3 * b + 1)
                   | ((int(iz) >> b) & 1) << (3 * b) for b in range(10))
        assert sp.morton3(int(ix), int(iy), int(iz), 10) == want
    p = rng.random((100, 3))
    codes = sp.morton_codes(p, np.zeros(3), 8.0, 3)  # cells of 1/8
    cells = np.minimum((p * 8).astype(int), 7)
    np.testing.assert_array_equal(codes, [sp.morton3(*c, 3) for c in cells])


def test_refraction_obeys_snell():
    rng = np.random.default_rng(6)
    eta = 1.3
    for _ in range(200):
        n, d = random_unit(rng, 2)
        cos_i = float(n @ d)
        if cos_i <= 0:
            d, cos_i = -d, -cos_i
        cos_t = sp.refracted_cos(cos_i, 1 / eta, 1.0)
        t = np.array(sp.refract(*d, *n, cos_i, cos_t, 1 / eta))
        assert np.linalg.norm(t) == pytest.approx(1.0, abs=1e-12)
        assert t @ n == pytest.approx(cos_t, abs=1e-12)
        sin_i = np.linalg.norm(np.cross(d, n))
        assert np.linalg.norm(np.cross(t, n)) == pytest.approx(sin_i / eta, abs=1e-12)  # Snell
        assert np.dot(np.cross(n, d), t) == pytest.approx(0.0, abs=1e-12)  # in the plane of incidence
    assert sp.refracted_cos(0.0, 1.0 / 0.8, 1.0) == 0.0  # past the critical angle (eta < 1)


def test_refract_directions_is_the_kernel_refraction():
    rng = np.random.default_rng(8)
    n, w = random_unit(rng, 300).reshape(2, 150, 3)
    w = np.where((np.sum(w * n, 1) < 0)[:, None], -w, w)
    for eta in (1.0, 1.3, 0.8):
        t, cos_t = sp.refract_directions(w, n, eta)
        for i in range(0, 150, 7):
            c = float(w[i] @ n[i])
            ct = sp.refracted_cos(c, 1 / eta, 1.0)
            want = np.array(sp.refract(*w[i], *n[i], c, ct, 1 / eta))
            np.testing.assert_allclose(t[i], want / np.linalg.norm(want), atol=1e-15)
            assert cos_t[i] == pytest.approx(ct, abs=1e-15)
        np.testing.assert_allclose(np.linalg.norm(t, axis=-1), 1.0, atol=1e-15)
    t, cos_t = sp.refract_directions(w[:3], n[0], 1.3)  # broadcast: one normal
    assert t.shape == (3, 3) and cos_t.shape == (3,)
    np.testing.assert_allclose(sp.refract_directions(w, n, 1.0)[0], w, atol=1e-12)
