"""Poisson-disk surface samples: spacing, areas, normals, the cap, and reproducibility."""

import warnings

import numpy as np
import pytest
from scipy.spatial import cKDTree

from translume.errors import MeshError
from translume.bake.sampling import AREA_PER_SAMPLE, poisson_samples, surface_area
from tests.meshgen import box_mesh


def _box():
    v, t = box_mesh(20.0, 10.0, 14.0, 24, 12, (20, 10))
    return v, t


def test_samples_lie_on_the_surface_with_outward_unit_normals_and_spacing():
    v, t = _box()  # x in [-10, 10], y in [-10, 0], z in [-7, 7]
    s = poisson_samples(v, t, 0.8)
    p, n = s.points, s.normals
    lo, hi = np.array([-10.0, -10.0, -7.0]), np.array([10.0, 0.0, 7.0])
    # on the boundary of the box: inside it, and on at least one of its planes
    assert np.all(p >= lo - 1e-6) and np.all(p <= hi + 1e-6)
    on = np.minimum(np.abs(p - lo), np.abs(p - hi)).min(axis=1)
    assert on.max() < 1e-6
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-9)
    # the normal is the outward axis of the face the sample is on (away from the corners)
    centre = (lo + hi) / 2
    away = np.sum(np.abs(p - lo) < 1e-6, axis=1) + np.sum(np.abs(p - hi) < 1e-6, axis=1) == 1
    axis = np.argmin(np.minimum(np.abs(p - lo), np.abs(p - hi)), axis=1)
    sign = np.sign(p[np.arange(len(p)), axis] - centre[axis])
    want = np.zeros_like(n)
    want[np.arange(len(p)), axis] = sign
    assert np.mean(np.sum(n[away] * want[away], axis=1) > 0.99) > 0.99
    # Poisson disk: no two samples closer than the radius (a little slack for the surface metric)
    d, _ = cKDTree(p).query(p, k=2)
    assert d[:, 1].min() > 0.8 * 0.95
    area = surface_area(v, t)
    np.testing.assert_allclose(s.areas.sum(), area, rtol=1e-12)
    assert abs(len(s) - area / (AREA_PER_SAMPLE * 0.8 ** 2)) < 0.1 * len(s)
    assert s.spacing_mm == 0.8


def test_two_calls_in_one_process_give_the_same_samples():
    """MeshLab's sampler has one random generator per process; the bake samples in a fresh one."""
    v, t = _box()
    a = poisson_samples(v, t, 1.0)
    b = poisson_samples(v, t, 1.0)
    c = poisson_samples(v, t, 1.3)
    d = poisson_samples(v, t, 1.0)
    for other in (b, d):
        np.testing.assert_array_equal(a.points, other.points)
        np.testing.assert_array_equal(a.normals, other.normals)
    assert len(c) < len(a)


def test_cap_coarsens_the_spacing_with_a_warning():
    v, t = _box()
    with pytest.warns(UserWarning, match="coarsened"):
        s = poisson_samples(v, t, 0.2, max_samples=500)
    assert s.spacing_mm > 0.2 and len(s) <= 1.15 * 500
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        poisson_samples(v, t, 2.0, max_samples=500)  # within the cap: no warning


def test_zero_area_mesh_is_a_mesh_error():
    v = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])
    with pytest.raises(MeshError, match="zero surface area"):
        poisson_samples(v, np.array([[0, 1, 2]]), 0.5)


def test_sampler_failures_are_one_mesh_error(monkeypatch, tmp_path):
    import translume.bake.sampling as sampling

    v, t = _box()
    # the child dies before writing its result (a crash, an out-of-memory kill)
    monkeypatch.setattr(sampling, "_CHILD", "import sys; sys.stderr.write('boom\\n'); sys.exit(3)")
    with pytest.raises(MeshError, match=r"exit code 3\): boom"):
        poisson_samples(v, t, 1.0)
    # stderr that is not UTF-8, and a result file that is not an npz: still one MeshError
    monkeypatch.setattr(sampling, "_CHILD", "import sys; sys.stderr.buffer.write(b'\\xff\\xfe'); sys.exit(1)")
    with pytest.raises(MeshError, match="exit code 1"):
        poisson_samples(v, t, 1.0)
    monkeypatch.setattr(sampling, "_CHILD", "import sys; open(sys.argv[2], 'wb').write(b'PK')")
    with pytest.raises(MeshError, match="no readable result"):
        poisson_samples(v, t, 1.0)
    monkeypatch.undo()
    # an exception inside the sampler comes back as its message
    src, dst = tmp_path / "in.npz", tmp_path / "out.npz"
    np.savez(src, v=v, t=np.array([[0, 1, 10 ** 7]]), r=np.float64(1.0))
    monkeypatch.setattr(sampling, "_meshlab_poisson", lambda *a: (_ for _ in ()).throw(RuntimeError("bad mesh")))
    sampling._child_main(str(src), str(dst))
    with np.load(dst) as z:
        assert str(z["error"]) == "RuntimeError: bad mesh"


def _count_in_pool_worker(args):
    v, t = args
    return len(poisson_samples(v, t, 1.0))


def test_sampling_from_a_daemonic_worker_and_an_unguarded_script(tmp_path):
    """No multiprocessing children (daemonic pool workers may not have any) and no re-import
    of the caller's main program (a script without a __main__ guard)."""
    import multiprocessing
    import subprocess
    import sys
    from pathlib import Path

    v, t = _box()
    want = len(poisson_samples(v, t, 1.0))
    with multiprocessing.get_context("spawn").Pool(1) as pool:
        assert pool.map(_count_in_pool_worker, [(v, t)]) == [want]
    root = Path(__file__).resolve().parents[1]
    script = tmp_path / "unguarded.py"
    script.write_text(f"import sys\nsys.path.insert(0, {str(root)!r})\n"
                      "from tests.meshgen import box_mesh\nfrom bake.sampling import poisson_samples\n"
                      "v, t = box_mesh(20.0, 10.0, 14.0, 24, 12, (20, 10))\n"
                      "poisson_samples(v, t, 0.7)\nprint(len(poisson_samples(v, t, 1.0)))\n")
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert int(out.stdout.strip().splitlines()[-1]) == want
    assert "Poisson-disk sampling in this process" not in out.stderr
