"""Drag frames on a vertex subset (app.relight.subset) and the viewer job that uses them.

* cluster_vertices: about the asked number of kept vertices, every vertex's parent is a
  kept vertex of the same normal octant and near it, a kept vertex is its own parent.
* subset_data: the subset engine's products at the kept vertices equal the full engine's
  products there (without the projection, which couples vertices), to float32 rounding.
* RelightJob: a rotation right after a lighting change's frame of a big mesh is a drag
  frame on the subset (constant per cell); its refinement, and a view change after it,
  are the full engine's exact result.
"""

import numpy as np
import pytest

from translume.app.relight import RelightEngine, load_transport
from translume.app.relight.subset import SubsetRelight, cluster_vertices, subset_data


@pytest.fixture(scope="module")
def baked(tmp_path_factory):
    from translume.assets.materials import get_material
    from translume.bake.pipeline import BakeParams, bake
    from translume.cache.store import CacheStore

    store = CacheStore(tmp_path_factory.mktemp("cache"))
    return bake("teapot-small", get_material("marble"), BakeParams(max_samples=2000), store=store), store


@pytest.fixture(scope="module")
def data(baked):
    return load_transport(baked[0])


@pytest.fixture(scope="module")
def source():
    from translume.app.lighting import LightingSource
    from translume.assets.envmaps import load_environment

    return LightingSource.from_environment(load_environment("park"), 32)


def _sphere(n):
    """Points on a unit sphere (Fibonacci) and their normals."""
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    phi = k * np.pi * (3 - np.sqrt(5))
    r = np.sqrt(1 - z * z)
    v = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
    return v, v.copy()


@pytest.mark.parametrize("target", [64, 500, 3000])
def test_clusters_keep_about_the_target_and_stay_local(data, target):
    v, n = data.vertices.astype(np.float64), data.normals
    rows, parent = cluster_vertices(v, n, data.triangles, target)
    assert np.all(np.diff(rows) > 0) and rows[0] >= 0 and rows[-1] < len(v)
    assert 0.6 * target < len(rows) < 1.4 * target
    assert parent.shape == (len(v),) and parent.min() == 0 and parent.max() == len(rows) - 1
    np.testing.assert_array_equal(parent[rows], np.arange(len(rows)))  # a kept vertex is its own parent
    kept = rows[parent]
    np.testing.assert_array_equal(n[kept] >= 0, n >= 0)  # the same normal octant: thin walls stay apart
    # the cell size is about sqrt(area / target); a vertex lies within a cell diagonal of its parent
    t = data.triangles.astype(np.int64)
    area = 0.5 * np.linalg.norm(np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]]), axis=1).sum()
    dist = np.linalg.norm(v - v[kept], axis=1)
    assert dist.max() < 2.5 * np.sqrt(3) * np.sqrt(area / target)


def test_small_meshes_keep_every_vertex(data):
    rows, parent = cluster_vertices(data.vertices, data.normals, data.triangles, len(data.vertices))
    np.testing.assert_array_equal(rows, np.arange(len(data.vertices)))
    np.testing.assert_array_equal(parent, rows)


def test_without_triangles_the_cells_come_from_the_extent():
    v, n = _sphere(4000)
    rows, parent = cluster_vertices(v, n, np.zeros((0, 3), np.int64), 300)
    assert 100 < len(rows) < 900
    np.testing.assert_array_equal(parent[rows], np.arange(len(rows)))


def test_subset_products_equal_the_full_products_at_the_kept_vertices(data, source):
    full = RelightEngine(data, 256, nonnegative=False)
    rows, _ = cluster_vertices(data.vertices, data.normals, data.triangles, 400)
    sub = RelightEngine(subset_data(data, rows), 256, nonnegative=False)
    full.set_environment(source, 35.0)
    sub.set_environment(source, 35.0)
    assert set(sub.products) == set(full.products) == set(data.groups)
    for name in data.groups:
        a, b = full.products[name][rows], sub.products[name]
        np.testing.assert_allclose(b, a, rtol=0, atol=2e-6 * float(np.abs(a).max()), err_msg=name)
    eye = data.vertices.mean(0) + np.array([0.0, 40.0, 150.0])
    a = full.shade(eye)[rows]
    np.testing.assert_allclose(sub.shade(eye), a, rtol=0, atol=2e-6 * float(np.abs(a).max()))


def test_subset_area_weights_sum_to_the_surface(data):
    from translume.app.positivity import vertex_areas

    s = SubsetRelight(RelightEngine(data, 64), target=300)
    total = vertex_areas(data.vertices, data.triangles).sum()
    assert s.engine._areas.shape == (s.vertices,)
    assert s.engine._areas.sum() == pytest.approx(total, rel=1e-9)
    x = np.arange(s.vertices, dtype=np.float32)[:, None]
    np.testing.assert_array_equal(s.fill(x)[s.rows], x)


def test_viewer_drag_frames_relight_a_subset_and_refine_to_the_full_result(data, source):
    from translume.app.viewer.settings import Settings
    from translume.app.viewer.workers import Loaded, RelightJob, RelightRequest

    settings = Settings(env="park", light_terms=128, texture=False)
    eng = RelightEngine(data, 128)
    loaded = Loaded(settings, data, eng, np.ones((len(data.vertices), 3), np.float32), None, None, True, 0.0)
    eye = data.vertices.mean(0).astype(np.float64) + np.array([0.0, 40.0, 150.0])
    comps = sorted(settings.components() & set(data.available()))
    job = RelightJob()
    job.PROGRESSIVE_VERTICES = 0  # teapot-small stands in for a big mesh
    job.DRAG_VERTICES = 300
    job.DRAG_GAP_S = 600.0  # every rotation after a lighting change's frame is a drag, however slow the machine

    def req(seq, rot, at=eye):
        return RelightRequest(seq, settings.edited(env_rotation_deg=rot), np.asarray(at, np.float64), loaded)

    def exact(rot, at=eye, key_visibility="table"):
        ref = RelightEngine(data, 128, key_visibility=key_visibility)
        ref.set_environment(job.source, rot)
        return ref.shade(np.asarray(at, np.float64), comps)

    first = job(req(0, 0.0))
    assert not first.coarse
    drag = job(req(1, 10.0))  # within DRAG_GAP_S of the first frame's end: a drag
    assert drag.coarse and job.refinement_due()
    sub = job.subset
    assert 150 < sub.vertices < 600
    np.testing.assert_array_equal(drag.radiance, drag.radiance[sub.rows][sub.parent])  # constant per cell
    np.testing.assert_array_equal(drag.colours, drag.colours[sub.rows][sub.parent])
    assert not np.array_equal(drag.radiance, first.radiance)
    refined = job(job.refinement())
    assert not refined.coarse and job.sharpening_due()  # the sun's shadows are still the table's
    assert job.refine_after_s == job.SHARPEN_AFTER_S
    np.testing.assert_allclose(refined.radiance, exact(10.0), rtol=0, atol=1e-6 * float(refined.radiance.max()))
    sharp = job(job.refinement())  # the same frame with traced shadow edges
    assert not sharp.coarse and not job.refinement_due()
    want = exact(10.0, key_visibility="edges")
    np.testing.assert_allclose(sharp.radiance, want, rtol=0, atol=1e-6 * float(want.max()))
    assert not np.allclose(sharp.radiance, refined.radiance, rtol=0, atol=1e-3 * float(want.max()))
    assert eng.key_visibility == "table"  # the next lighting change reads the table again
    more = settings.edited(env_rotation_deg=10.0, baseline=True)  # a group that is not current:
    job(RelightRequest(20, more, eye, loaded))  # shade relights it, with the table's shadows ...
    assert eng.last_key_visibility == "table" and job.sharpening_due()  # ... so they are sharpened again
    job(req(2, 10.0))
    assert job(req(3, 14.0)).coarse  # a drag again ...
    other = eye + np.array([30.0, 0.0, 0.0])
    view = job(req(4, 14.0, other))  # ... then a view change: the full products first
    assert not view.coarse
    np.testing.assert_allclose(view.radiance, exact(14.0, other), rtol=0, atol=1e-6 * float(view.radiance.max()))
    job.DRAG_GAP_S = 0.0
    assert not job(req(5, 20.0)).coarse  # a rotation long after the previous frame is not a drag


def test_a_subset_built_at_load_serves_the_drag_frames_of_its_engine(data):
    from translume.app.viewer.settings import Settings
    from translume.app.viewer.workers import Loaded, RelightJob, RelightRequest

    settings = Settings(env="park", light_terms=64, texture=False)
    eng = RelightEngine(data, 64)
    eye = data.vertices.mean(0).astype(np.float64) + np.array([0.0, 40.0, 150.0])
    for owner, expect_same in ((eng, True), (RelightEngine(data, 64), False)):
        prebuilt = SubsetRelight(owner, target=250)
        loaded = Loaded(settings, data, eng, np.ones((len(data.vertices), 3), np.float32), None, None, True, 0.0,
                        subset=prebuilt)
        job = RelightJob()
        job.PROGRESSIVE_VERTICES, job.DRAG_VERTICES, job.DRAG_GAP_S = 0, 400, 600.0
        job(RelightRequest(0, settings, eye, loaded))
        assert job(RelightRequest(1, settings.edited(env_rotation_deg=12.0), eye, loaded)).coarse
        assert (job.subset is prebuilt) == expect_same  # another engine's subset is never used
        assert job.subset.full is eng


def test_the_viewer_computes_only_the_groups_it_shows(data, source):
    """A frame without the baseline computes no baseline products (nothing it shows needs
    them); switching the baseline on at the same lighting gives the fresh engine's image."""
    from translume.app.viewer.settings import Settings
    from translume.app.viewer.workers import Loaded, RelightJob, RelightRequest

    settings = Settings(env="park", light_terms=128, texture=False)
    assert not settings.baseline and "baseline" in data.groups
    eng = RelightEngine(data, 128)
    loaded = Loaded(settings, data, eng, np.ones((len(data.vertices), 3), np.float32), None, None, True, 0.0)
    eye = data.vertices.mean(0).astype(np.float64) + np.array([0.0, 40.0, 150.0])
    job = RelightJob()
    job(RelightRequest(0, settings.edited(env_rotation_deg=30.0), eye, loaded))
    assert "baseline" not in eng.active
    assert not eng.products["baseline"].any()  # never computed
    on = settings.edited(env_rotation_deg=30.0, baseline=True, multiple=False, single=False, specular=False)
    got = job(RelightRequest(1, on, eye, loaded)).radiance
    ref = RelightEngine(data, 128)
    ref.set_environment(job.source, 30.0)
    want = ref.shade(eye, ("baseline",))
    assert want.max() > 0
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6 * float(want.max()))
    # and back: the groups it no longer shows are dropped from the next lighting change
    job(RelightRequest(2, settings.edited(env_rotation_deg=40.0), eye, loaded))
    assert eng.active == {"multiple", "single"}


def test_sharpening_without_a_ray_caster_keeps_the_table_shadows(data, monkeypatch):
    """No open3d to cast rays: the idle frame's sharpening relights with the table's
    shadows instead of failing the frame, and stops asking for sharpening."""
    import translume.bake.vis_embree as vis_embree
    from translume.app.viewer.settings import Settings
    from translume.app.viewer.workers import Loaded, RelightJob, RelightRequest
    from translume.errors import BackendError

    def no_embree(*args, **kwargs):
        raise BackendError("traced key-light visibility needs open3d")

    monkeypatch.setattr(vis_embree, "EmbreeScene", no_embree)
    settings = Settings(env="park", light_terms=64, texture=False)
    eng = RelightEngine(data, 64)
    loaded = Loaded(settings, data, eng, np.ones((len(data.vertices), 3), np.float32), None, None, True, 0.0)
    eye = data.vertices.mean(0).astype(np.float64) + np.array([0.0, 40.0, 150.0])
    job = RelightJob()
    first = job(RelightRequest(0, settings.edited(env_rotation_deg=150.0), eye, loaded))
    assert job.sharpening_due()
    again = job(job.refinement())
    assert job.SHARP_KEYS is None and not job.refinement_due() and eng.key_visibility == "table"
    np.testing.assert_allclose(again.radiance, first.radiance, rtol=0, atol=1e-6 * float(first.radiance.max()))


def test_a_sharpening_integrates_the_suns_multiple_scattering_and_gives_up_for_a_newer_request(baked, data):
    """With the bake's samples attached, the idle frame's sharpening also integrates the
    sun's multiple scattering (app.keylight.KeyMultiple, about a second on 150k vertices);
    a request that arrives meanwhile makes it give up between chunks (Superseded: nothing
    shown, nothing reported), and the next frame relights in full."""
    import threading

    from translume.app.keylight import KeyMultiple
    from translume.app.viewer.settings import Settings
    from translume.app.viewer.workers import LatestWorker, Loaded, RelightJob, RelightRequest, Superseded

    res, store = baked
    km = KeyMultiple.from_bake(res, store)
    settings = Settings(env="park", light_terms=64, texture=False, single=False, specular=False)
    eng = RelightEngine(data, 64, key_multiple=km)
    loaded = Loaded(settings, data, eng, np.ones((len(data.vertices), 3), np.float32), None, None, True, 0.0)
    eye = data.vertices.mean(0).astype(np.float64) + np.array([0.0, 40.0, 150.0])
    comps = sorted(settings.components() & set(data.available()))
    assert comps == ["multiple"]
    job = RelightJob()
    first = job(RelightRequest(0, settings.edited(env_rotation_deg=150.0), eye, loaded))
    assert job.sharpening_due()  # multiple scattering alone is sharpened too
    job.superseded = lambda: True
    before = {k: v.copy() for k, v in eng.products.items()}
    with pytest.raises(Superseded):
        job(job.refinement())
    assert eng.key_visibility == "table" and eng.interrupt is None
    for k, v in before.items():  # given up before anything changed: the table products stand ...
        np.testing.assert_array_equal(eng.products[k], v)
    job.superseded = lambda: False
    again = job(RelightRequest(1, settings.edited(env_rotation_deg=150.0), eye, loaded))
    assert again.relight_ms == 0.0  # ... so the same lighting is only shaded
    np.testing.assert_allclose(again.radiance, first.radiance, rtol=0, atol=1e-6 * float(first.radiance.max()))
    assert job.sharpening_due()  # and still to be sharpened
    sharp = job(job.refinement())
    want = RelightEngine(data, 64, key_visibility="edges", key_multiple=km)
    want.set_environment(job.source, 150.0)
    want = want.shade(eye, comps)
    np.testing.assert_allclose(sharp.radiance, want, rtol=0, atol=1e-6 * float(want.max()))
    assert not np.allclose(sharp.radiance, first.radiance, rtol=0, atol=1e-3 * float(want.max()))
    # the worker hands the job its has_pending, and a Superseded request is neither an error nor a result
    errors, results = [], []
    gate, started = threading.Event(), threading.Event()

    class Slow:
        superseded = None

        def __call__(self, r):
            started.set()
            gate.wait(5)
            if self.superseded():
                raise Superseded()
            return r

    fn = Slow()
    w = LatestWorker(fn, lambda r, x: results.append(x), lambda r, e: errors.append(e))
    try:
        assert fn.superseded == w.has_pending
        w.submit(1)
        assert started.wait(5)
        w.submit(2)  # waits while 1 runs: 1 gives up
        gate.set()
        assert w.wait_idle(10)
    finally:
        w.stop()
    assert results == [2] and not errors and w.superseded == 1 and w.failed == 0
