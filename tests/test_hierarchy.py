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


def test_fade_range_bounds_every_sample_of_every_node():
    """``_fade_range``'s (lo, hi) holds a_f = (x_o - x_i) . n_o + z_f n_i . n_o of every
    sample under the node, for random receivers: brute force over the tree's nodes."""
    from translume.bake.hierarchy import _fade_range
    from translume.bake.octree import build_tree

    rng = np.random.default_rng(5)
    s = 800
    pts = rng.normal(size=(s, 3)) * np.array([6.0, 4.0, 1.5])
    nrm = rng.normal(size=(s, 3)) * 0.4 + np.array([0.0, 0.0, 1.0])  # roughly coherent, some not
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    tree = build_tree(pts, np.ones(s), leaf_size=8, normals=nrm)
    x = rng.normal(size=(40, 3)) * 5.0
    xn = rng.normal(size=(40, 3))
    xn /= np.linalg.norm(xn, axis=1, keepdims=True)
    z_f = 1.3
    worst = 0.0
    for node in range(tree.nodes):
        members = tree.order[tree.lo[node]:tree.hi[node]]
        for v in range(len(x)):
            lo, hi = _fade_range(x, xn, v, tree.centroid, tree.normal, tree.spread, node, z_f)
            a_f = (x[v] - pts[members]) @ xn[v] + z_f * nrm[members] @ xn[v]
            worst = max(worst, lo - a_f.min(), a_f.max() - hi)
    assert worst <= 1e-9, worst


def test_octree_opens_the_clusters_that_cross_the_oriented_fade():
    """Samples on a wall beside the receivers, across their tangent plane (as the teapot
    body's rim beside the lid): the thin-dipole fades them out over z_f above that plane.
    A cluster read at its centroid got its light all or nothing (77% off at a teapot-small
    lid vertex); with the fade test the octree stays within 3% of the exact sum.  A flat
    floor below the receivers' plane keeps its clusters (the test costs nothing there)."""
    from translume.assets.materials import get_material

    pp = profile_params(get_material("paper-teapot"), "thin-dipole")
    g = np.arange(-12, 12) * 0.25 + 0.125
    wy, wz = np.meshgrid(g, g)
    wall = np.stack([np.full(wy.size, 4.0), wy.ravel(), wz.ravel()], axis=1)  # x = 4 mm, z in (-3, 3)
    wn = np.tile([-1.0, 0.0, 0.0], (len(wall), 1))
    x = np.array([[0.0, y, 0.0] for y in np.linspace(-1.5, 1.5, 7)])
    xn = np.tile([0.0, 0.0, 1.0], (len(x), 1))
    tab = np.zeros((3, 16))

    def run(pts, nrm, area, eps):
        n = len(pts)
        off, idx, val, areas = np.arange(n + 1), np.zeros(n, np.int32), np.ones(n), np.full(n, area)
        tree = build_octree(pts, areas, off, idx, val, 1, node_terms=1, normals=nrm)
        c, i, v, vis = evaluate_hierarchy(tree, x, pts, areas, off, idx, val, 1, tab, 100.0, eps, 1,
                                          oriented=(pp, xn, nrm))
        return _dense(c, i, v, 1)[:, 0], vis

    exact, _ = run(wall, wn, 0.0625, 0.0)
    got, _ = run(wall, wn, 0.0625, 0.2)
    assert np.all(exact > 1e-3) and pp.z_r.max() < 3.0  # the wall's light crosses the fade
    np.testing.assert_allclose(got, exact, rtol=0.03)
    fx, fy = np.meshgrid(np.arange(-40, 40) * 0.5 + 0.25, np.arange(-40, 40) * 0.5 + 0.25)
    floor = np.stack([fx.ravel() - 24.0, fy.ravel(), np.full(fx.size, -0.5)], axis=1)
    _, vis = run(floor, np.tile([0.0, 0.0, 1.0], (len(floor), 1)), 0.25, 0.2)
    assert vis.mean() < 0.1 * len(floor)


@pytest.mark.parametrize("material, before", [("paper-teapot", 0.039), ("skin1", 0.062)])
def test_octree_counts_the_lever_of_a_clusters_normals(material, before):
    """A tube of radius 4.5 mm (the matrix's torus) lit from below, receivers along its upper
    half: a cluster read at its mean normal puts its image source z_v (6 mm in
    paper-teapot's red) along that normal, its samples up to z_v sin(theta) away.  With
    the bare area against epsilon the octree was `before` off the exact sum (largest
    channel error over the receivers; bake version 17); with the normal lever
    (``NORMAL_LEVER``) it is within a third of that."""
    from translume.assets.materials import get_material

    pp = profile_params(get_material(material), "thin-dipole")
    rad = 4.5
    phi, z = np.meshgrid((np.arange(96) + 0.5) * 2 * np.pi / 96, (np.arange(-40, 40) + 0.5) * 0.3)
    nrm = np.stack([np.cos(phi.ravel()), np.sin(phi.ravel()), np.zeros(phi.size)], axis=1)
    pts = rad * nrm + np.outer(z.ravel(), [0.0, 0.0, 1.0])
    n = len(pts)
    off, idx, areas = np.arange(n + 1), np.zeros(n, np.int32), np.full(n, rad * 2 * np.pi / 96 * 0.3)
    val = np.maximum(0.0, nrm @ [np.cos(4.0), np.sin(4.0), 0.0]) ** 2 + 1e-3  # lit from below, at 229 degrees
    up = np.linspace(0.0, np.pi, 9)
    xn = np.stack([np.cos(up), np.sin(up), np.zeros(9)], axis=1)
    tree = build_octree(pts, areas, off, idx, val, 1, node_terms=1, normals=nrm)
    got = {}
    for eps in (0.0, 0.2):
        c, i, v, _ = evaluate_hierarchy(tree, rad * xn, pts, areas, off, idx, val, 1, np.zeros((3, 16)), 100.0,
                                        eps, 1, oriented=(pp, xn, nrm))
        got[eps] = _dense(c, i, v, 1)[:, 0]
    assert np.all(got[0.0] > 0)
    err = np.abs(got[0.2] / got[0.0] - 1.0).max()
    assert err < before / 3, err
