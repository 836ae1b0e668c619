"""Hierarchical integration against independent brute-force sums."""

import numpy as np
import pytest

from translume.bake.hierarchy import build_octree, evaluate_hierarchy, profile_table
from translume.material import Material
from translume.bake.profiles import evaluate_profile, profile_params


def _dense(count, idx, val, size):
    out = np.zeros((len(count), size, val.shape[2]))
    for v in range(len(count)):
        out[v, idx[v, :count[v]]] = val[v, :count[v]]
    return out


def _brute(x, points, areas, dense_e, profile):
    r = np.linalg.norm(x[:, None, :] - points[None, :, :], axis=2)
    w = profile(r) * areas[None, :, None]  # (V, S, 3)
    return np.einsum("vsc,sj->vjc", w, dense_e)


@pytest.fixture(scope="module")
def smooth_samples():
    """Samples on a curved sheet with smooth, correlated sparse vectors."""
    rng = np.random.default_rng(0)
    s = 3000
    uv = rng.uniform(0, 30, size=(s, 2))
    pts = np.column_stack([uv[:, 0], 3 * np.sin(uv[:, 0] / 5) * np.cos(uv[:, 1] / 7), uv[:, 1]])
    size = 384
    base = np.exp(-np.arange(size) / 40.0)
    vecs = base[None, :] * (1 + 0.3 * np.sin(pts[:, :1] / 4 + np.arange(size)[None, :] / 9))
    k = 64
    idx = np.sort(np.argsort(-np.abs(vecs), axis=1)[:, :k], axis=1)
    val = np.take_along_axis(vecs, idx, axis=1)
    off = np.arange(s + 1) * k
    dense = np.zeros((s, size))
    np.put_along_axis(dense, idx, val, axis=1)
    areas = np.full(s, 900.0 / s)
    return pts, areas, off, idx.reshape(-1), val.reshape(-1), dense, size


def test_epsilon_zero_is_the_exact_sum(smooth_samples):
    pts, areas, off, idx, val, dense, size = smooth_samples
    mat = Material((1.0, 0.8, 0.5), (0.05, 0.1, 0.3))
    pp = profile_params(mat, "dipole")
    prof = lambda r: evaluate_profile(pp, r)
    x = pts[::37] + np.array([0.0, 0.01, 0.0])
    rmax = 60.0
    tree = build_octree(pts, areas, off, idx, val, size, node_terms=size, leaf_size=8)
    count, i, v, _ = evaluate_hierarchy(tree, x, pts, areas, off, idx, val, size,
                                        profile_table(prof, rmax), rmax, 0.0, size)
    ref = _brute(x, pts, areas, dense, prof)
    got = _dense(count, i, v, size)
    assert np.linalg.norm(got - ref) / np.linalg.norm(ref) < 1e-5


def test_hierarchy_error_falls_with_epsilon(smooth_samples):
    pts, areas, off, idx, val, dense, size = smooth_samples
    mat = Material((1.0, 0.8, 0.5), (0.01, 0.02, 0.05))
    pp = profile_params(mat, "dipole")
    prof = lambda r: evaluate_profile(pp, r)
    x = pts[::29]
    rmax = 60.0
    tab = profile_table(prof, rmax)
    tree = build_octree(pts, areas, off, idx, val, size, node_terms=size, leaf_size=8)
    ref = _brute(x, pts, areas, dense, prof)
    errs, visits = [], []
    for eps in (1.0, 0.3, 0.1, 0.03):
        c, i, v, vis = evaluate_hierarchy(tree, x, pts, areas, off, idx, val, size, tab, rmax, eps, size,
                                          margin=0.5)
        errs.append(np.linalg.norm(_dense(c, i, v, size) - ref) / np.linalg.norm(ref))
        visits.append(vis.mean())
    assert all(a > b for a, b in zip(errs, errs[1:])), errs
    assert all(a < b for a, b in zip(visits, visits[1:])), visits
    assert errs[2] < 0.01  # the default epsilon (0.1) is within 1% here
    assert visits[0] < 0.2 * len(pts)  # the hierarchy really prunes
