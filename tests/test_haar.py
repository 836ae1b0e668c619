"""Orthonormal non-standard 2D Haar: exact reconstruction, orthonormality, coarse-level mapping."""

import numpy as np
import pytest

from translume.bake.cubemap import box_downsample
from translume.bake.haar import coarse_to_fine_index, haar2d, haar_cube, ihaar2d, ihaar_cube


@pytest.mark.parametrize("r", [1, 2, 8, 32])
def test_reconstructs_exactly(r):
    x = np.random.default_rng(r).normal(size=(3, 6, r, r))
    assert np.allclose(ihaar2d(haar2d(x)), x, atol=1e-12)


def test_orthonormal_basis():
    r = 8
    eye = np.eye(r * r).reshape(r * r, r, r)
    basis = haar2d(eye).reshape(r * r, r * r)  # rows: transforms of unit impulses
    assert np.allclose(basis @ basis.T, np.eye(r * r), atol=1e-12)


def test_dot_products_preserved():
    rng = np.random.default_rng(2)
    a, b = rng.normal(size=(2, 6, 32, 32))
    assert float(np.sum(haar_cube(a) * haar_cube(b))) == pytest.approx(float(np.sum(a * b)), rel=1e-12)


def test_scaling_coefficient_and_layout():
    x = np.arange(16.0).reshape(4, 4)
    c = haar2d(x)
    assert c[0, 0] == pytest.approx(x.sum() / 4)  # orthonormal scaling of a 4x4 block
    # first-level horizontal detail of the top-left 2x2 block sits at [0, 2]
    a, b, cc, d = x[0, 0], x[0, 1], x[1, 0], x[1, 1]
    assert c[0, 2] == pytest.approx((a - b + cc - d) / 2)
    assert c[2, 0] == pytest.approx((a + b - cc - d) / 2)
    assert c[2, 2] == pytest.approx((a - b - cc + d) / 2)


def test_coarse_transport_maps_onto_fine_basis():
    # A 16x16 transport (carrying dw, so 2x2-summed) against 32x32 lighting:
    rng = np.random.default_rng(3)
    light32 = rng.uniform(size=(6, 32, 32))
    t16 = rng.uniform(size=(6, 16, 16))
    exact = float(np.sum(t16 * box_downsample(light32)))
    fine = np.zeros(6 * 32 * 32)
    fine[coarse_to_fine_index(16, 32)] = haar_cube(t16) * (16 / 32)
    assert float(fine @ haar_cube(light32)) == pytest.approx(exact, rel=1e-12)
    # and the fine transform of a box-replicated map has no fine details
    rep = np.repeat(np.repeat(t16 / 4, 2, axis=1), 2, axis=2)
    assert np.allclose(haar_cube(rep), fine, atol=1e-12)
    assert np.allclose(ihaar_cube(haar_cube(rep), 32), rep)
