"""Cube-map conventions: OpenGL face table, exact solid angles, texel lookup."""

import numpy as np
import pytest

from translume.bake.cubemap import (FACE_NAMES, box_downsample, direction_to_index, direction_to_texel,
                          texel_directions, texel_solid_angles)


@pytest.mark.parametrize("r", [1, 2, 16, 32, 64])
def test_solid_angles_sum_to_4pi(r):
    assert texel_solid_angles(r).sum() == pytest.approx(4 * np.pi, rel=1e-12)


def test_solid_angle_matches_monte_carlo():
    # Independent check: fraction of uniform random directions falling in each texel.
    rng = np.random.default_rng(1)
    d = rng.normal(size=(2_000_000, 3))
    idx = direction_to_index(d, 4)
    frac = np.bincount(idx, minlength=96) / len(d) * 4 * np.pi
    np.testing.assert_allclose(frac, texel_solid_angles(4).reshape(-1), rtol=0.03)


def test_face_table_against_opengl_spec():
    # Written out from the OpenGL spec table (sc, tc, ma) independently of the module.
    d = texel_directions(2)
    # face centre-ish texel directions point along the major axis
    axes = {"+X": (0, 1), "-X": (0, -1), "+Y": (1, 1), "-Y": (1, -1), "+Z": (2, 1), "-Z": (2, -1)}
    for f, name in enumerate(FACE_NAMES):
        a, s = axes[name]
        assert np.all(np.sign(d[f, :, :, a]) == s)
    # +X: sc = -z, tc = -y ; texel (row 0, col 0) has u<0, v<0 -> z>0, y>0
    assert d[0, 0, 0, 2] > 0 and d[0, 0, 0, 1] > 0
    # -X: sc = +z, tc = -y
    assert d[1, 0, 0, 2] < 0 and d[1, 0, 0, 1] > 0
    # +Y: sc = +x, tc = +z
    assert d[2, 0, 0, 0] < 0 and d[2, 0, 0, 2] < 0
    # -Y: sc = +x, tc = -z
    assert d[3, 0, 0, 0] < 0 and d[3, 0, 0, 2] > 0
    # +Z: sc = +x, tc = -y
    assert d[4, 0, 0, 0] < 0 and d[4, 0, 0, 1] > 0
    # -Z: sc = -x, tc = -y
    assert d[5, 0, 0, 0] > 0 and d[5, 0, 0, 1] > 0


def test_texel_lookup_inverts_directions():
    r = 32
    d = texel_directions(r)
    f, row, col = direction_to_texel(d.reshape(-1, 3), r)
    ff, rr, cc = np.meshgrid(np.arange(6), np.arange(r), np.arange(r), indexing="ij")
    assert np.array_equal(f, ff.reshape(-1))
    assert np.array_equal(row, rr.reshape(-1))
    assert np.array_equal(col, cc.reshape(-1))
    assert np.allclose(np.linalg.norm(d, axis=-1), 1.0)


def test_box_downsample_preserves_mean():
    rng = np.random.default_rng(0)
    c = rng.uniform(size=(3, 6, 8, 8))
    b = box_downsample(c)
    assert b.shape == (3, 6, 4, 4)
    assert np.allclose(b.mean(axis=(-1, -2)), c.mean(axis=(-1, -2)))
    assert b[0, 2, 1, 3] == pytest.approx(c[0, 2, 2:4, 6:8].mean())


def test_subtexel_directions_lie_in_their_parent_texel():
    from translume.bake.cubemap import direction_to_index, subtexel_directions, texel_directions

    for r in (8, 16):
        sub = subtexel_directions(r)
        assert sub.shape == (6 * r * r, 4, 3)
        parent = direction_to_index(sub.reshape(-1, 3), r).reshape(-1, 4)
        np.testing.assert_array_equal(parent, np.arange(6 * r * r)[:, None].repeat(4, axis=1))
        # the four are distinct and centred on the parent's centre direction
        c = sub.mean(axis=1)
        c /= np.linalg.norm(c, axis=1, keepdims=True)
        assert np.abs(c - texel_directions(r).reshape(-1, 3)).max() < 5e-3  # gnomonic distortion only
        assert len(np.unique(sub.reshape(-1, 3).round(12), axis=0)) == 4 * 6 * r * r


def test_bilinear_taps_at_centres_between_them_and_at_the_border():
    from translume.bake.cubemap import bilinear_taps

    r = 8
    d = texel_directions(r)
    face, r0, c0, r1, c1, fx, fy = bilinear_taps(d, r)
    assert face.shape == (6, r, r)
    rows, cols = np.meshgrid(np.arange(r), np.arange(r), indexing="ij")
    np.testing.assert_array_equal(face, np.arange(6)[:, None, None] + 0 * rows)
    np.testing.assert_array_equal(r0, np.broadcast_to(rows, (6, r, r)))
    np.testing.assert_array_equal(c0, np.broadcast_to(cols, (6, r, r)))
    np.testing.assert_array_equal(r1, np.minimum(r0 + 1, r - 1))
    np.testing.assert_array_equal(c1, np.minimum(c0 + 1, r - 1))
    np.testing.assert_allclose(fx, 0.0, atol=1e-12)  # exact centres (up to the rounding of u)
    np.testing.assert_allclose(fy, 0.0, atol=1e-12)
    # on +Z (sc = x, tc = -y) half-way between the centres of (row 2, col 3) and (row 3, col 4)
    u, v = (4.0 / r) * 2 - 1, (3.0 / r) * 2 - 1
    face, r0, c0, r1, c1, fx, fy = bilinear_taps(np.array([u, -v, 1.0]), r)
    assert (int(face), int(r0), int(c0), int(r1), int(c1)) == (4, 2, 3, 3, 4)
    assert float(fx) == pytest.approx(0.5) and float(fy) == pytest.approx(0.5)
    face, r0, c0, r1, c1, fx, fy = bilinear_taps(np.array([[1.0, -0.999, 0.999]]), r)  # +X corner: clamped
    assert (face[0], r0[0], c0[0], r1[0], c1[0]) == (0, r - 1, 0, r - 1, 1) and fy[0] == 0.0
