"""Camera maths (numpy only) and the headless GL renderer (EGL, Mesa llvmpipe here).

GL tests use the ``renderer`` fixture, which skips with the EGL probe's reason
when no context can be created, and fails instead when ``CI`` is set
(``conftest.require_gl``).  Expected images come from numpy, independently of
the GL path: ``Camera.ray_directions`` (built from the camera frame, not the
matrices), analytic ray/box intersection and ``bake.cubemap`` lookups.
"""

import dataclasses

import numpy as np
import pytest

from translume.app.render.camera import Camera, bounding_sphere, frame_object
from translume.bake.cubemap import direction_to_face_uv, direction_to_texel, texel_directions

# ----------------------------------------------------------------------------- helpers


def unit_cube(centre=(0.0, 0.0, 0.0), side=1.0):
    """Closed axis-aligned cube: (8, 3) float32 vertices, (12, 3) triangles."""
    c = np.asarray(centre, np.float32)
    h = 0.5 * side
    v = np.array([[x, y, z] for x in (-h, h) for y in (-h, h) for z in (-h, h)], np.float32) + c
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return v, f


def uv_sphere(n_lat, n_lon, radius=1.0):
    """Latitude-longitude sphere: ((n_lat + 1) n_lon, 3) float32 vertices, 2 n_lat n_lon triangles."""
    th = np.linspace(0.0, np.pi, n_lat + 1)
    ph = np.linspace(0.0, 2.0 * np.pi, n_lon, endpoint=False)
    t, p = np.meshgrid(th, ph, indexing="ij")
    v = radius * np.stack([np.sin(t) * np.cos(p), np.cos(t), np.sin(t) * np.sin(p)], -1).reshape(-1, 3)
    i, j = np.arange(n_lat)[:, None], np.arange(n_lon)[None, :]
    a, b = i * n_lon + j, i * n_lon + (j + 1) % n_lon
    f = np.concatenate([np.stack([a, a + n_lon, b], -1).reshape(-1, 3),
                        np.stack([b, a + n_lon, b + n_lon], -1).reshape(-1, 3)])
    return v.astype(np.float32), f


def no_mesh():
    """A mesh with no triangles, for background-only renders."""
    return np.zeros((1, 3), np.float32), np.zeros((0, 3), np.int64), np.zeros((1, 3), np.float32)


def ray_box_hit(camera, lo, hi):
    """(H, W) bool: does the ray through each pixel centre hit the box [lo, hi]?"""
    d = camera.ray_directions()
    o = np.asarray(camera.eye)
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = (np.asarray(lo) - o) / d
        t1 = (np.asarray(hi) - o) / d
    near = np.nanmax(np.minimum(t0, t1), axis=-1)
    far = np.nanmin(np.maximum(t0, t1), axis=-1)
    return (far >= near) & (far > 0)


def neighbours_all(mask):
    """(H, W) bool: the pixel and its 8 neighbours are all set (erosion; the border counts as unset)."""
    p = np.pad(mask, 1, constant_values=False)
    h, w = mask.shape
    return np.all([p[1 + dy:1 + dy + h, 1 + dx:1 + dx + w] for dy in (-1, 0, 1) for dx in (-1, 0, 1)], axis=0)


# ----------------------------------------------------------------------------- camera (numpy)


def test_projecting_a_point_on_a_pixel_ray_lands_on_that_pixel():
    cam = Camera(eye=(0.3, -1.2, 4.0), target=(0.5, 0.2, -0.4), up=(0.1, 1.0, 0.2), fov_deg=50.0,
                 width=13, height=7, near=0.05, far=50.0)
    rays = cam.ray_directions()
    assert rays.shape == (7, 13, 3)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=-1), 1.0, atol=1e-12)
    dist = np.random.default_rng(3).uniform(0.5, 20.0, (7, 13, 1))
    pixel, depth = cam.project(np.asarray(cam.eye) + dist * rays)
    rows, cols = np.mgrid[0:7, 0:13]
    np.testing.assert_allclose(pixel[..., 0], cols + 0.5, atol=1e-9)
    np.testing.assert_allclose(pixel[..., 1], rows + 0.5, atol=1e-9)
    assert np.all(depth > 0)


def test_view_and_projection_follow_opengl():
    cam = Camera(eye=(1.0, 2.0, 3.0), target=(1.0, 2.0, -7.0), fov_deg=60.0, width=40, height=20,
                 near=0.5, far=30.0)
    v = cam.view_matrix()
    np.testing.assert_allclose(v @ [1.0, 2.0, 3.0, 1.0], [0, 0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(v @ [1.0, 2.0, -2.0, 1.0], [0, 0, -5, 1], atol=1e-12)  # looks down -Z
    p = cam.projection_matrix()
    for z, ndc in ((-0.5, -1.0), (-30.0, 1.0)):
        clip = p @ [0.0, 0.0, z, 1.0]
        assert clip[2] / clip[3] == pytest.approx(ndc)
    top = p @ [0.0, np.tan(np.radians(30.0)), -1.0, 1.0]
    assert top[1] / top[3] == pytest.approx(1.0)  # vertical fov
    right = p @ [2.0 * np.tan(np.radians(30.0)), 0.0, -1.0, 1.0]
    assert right[0] / right[3] == pytest.approx(1.0)  # aspect 2
    np.testing.assert_allclose(cam.view_projection(), p @ v)


def test_image_row_zero_is_the_top_and_plus_x_is_right():
    cam = Camera(eye=(0.0, 0.0, 5.0), target=(0.0, 0.0, 0.0), width=64, height=48)
    (col, row), _ = cam.project(np.array([0.0, 1.0, 0.0]))
    assert row < 24 and col == pytest.approx(32.0)
    (col, row), _ = cam.project(np.array([1.0, 0.0, 0.0]))
    assert col > 32 and row == pytest.approx(24.0)
    assert cam.ray_directions()[0, 32, 1] > 0 and cam.ray_directions()[24, -1, 0] > 0


def test_frame_object_fits_the_bounding_sphere():
    v = np.random.default_rng(4).normal(size=(500, 3)) * [3.0, 1.0, 0.5] + [10.0, -2.0, 4.0]
    for width, height in ((200, 100), (90, 160)):
        cam = frame_object(v, width, height, fov_deg=35.0)
        centre, radius = bounding_sphere(v)
        np.testing.assert_allclose(cam.target, centre)
        pixel, depth = cam.project(v)
        assert np.all((pixel >= 0) & (pixel <= [width, height]))
        assert np.all((depth > cam.near) & (depth < cam.far))
        d = np.subtract(cam.eye, cam.target)
        np.testing.assert_allclose(d / np.linalg.norm(d), np.array([0.35, 0.45, 1.0]) / np.linalg.norm([0.35, 0.45, 1.0]))
        # The sphere is tangent (with margin 1.05) to the tighter side of the view cone.
        half = min(np.radians(17.5), np.arctan(np.tan(np.radians(17.5)) * width / height))
        assert np.linalg.norm(d) == pytest.approx(1.05 * radius / np.sin(half))


def test_camera_rejects_bad_parameters():
    with pytest.raises(ValueError, match="coincide"):
        Camera(eye=(1, 1, 1), target=(1, 1, 1))
    with pytest.raises(ValueError, match="parallel"):
        Camera(eye=(0, 5, 0), target=(0, 0, 0), up=(0, 1, 0))
    with pytest.raises(ValueError, match="fov"):
        Camera(eye=(0, 0, 1), target=(0, 0, 0), fov_deg=180.0)
    with pytest.raises(ValueError, match="near"):
        Camera(eye=(0, 0, 1), target=(0, 0, 0), near=2.0, far=1.0)
    cam = Camera(eye=[0, 0, 1], target=np.zeros(3))
    assert cam.eye == (0.0, 0.0, 1.0) and dataclasses.replace(cam, width=8).width == 8


# ----------------------------------------------------------------------------- GL renderer


@pytest.fixture(scope="module")
def renderer():
    from conftest import require_gl

    require_gl()
    from translume.app.render.gl import HeadlessRenderer

    with HeadlessRenderer() as r:
        yield r


def test_each_shader_program_compiles(renderer):
    from translume.app.render.gl import PROGRAMS
    from translume.shaders import list_programs

    for name in PROGRAMS:
        assert name in list_programs()
        assert renderer.program(name) is renderer.program(name)  # built once, cached


@pytest.mark.parametrize("colour", [(1.0, 0.5, 0.25), (12.5, 3.0, 0.001)])
def test_constant_radiance_cube_renders_exactly(renderer, colour):
    v, f = unit_cube()
    cam = Camera(eye=(1.7, 1.3, 2.6), target=(0.0, 0.0, 0.0), fov_deg=40.0, width=64, height=48,
                 near=0.1, far=20.0)
    background = (0.1, 0.2, 0.3)
    rad = np.tile(np.float32(colour), (len(v), 1))
    img = renderer.render(v, f, rad, cam, background_color=background)
    assert img.shape == (48, 64, 3) and img.dtype == np.float32
    hit = ray_box_hit(cam, (-0.5,) * 3, (0.5,) * 3)
    inside, outside = neighbours_all(hit), neighbours_all(~hit)
    assert inside.sum() > 300 and outside.sum() > 1000
    # Float32 target, so unclipped; perspective-correct interpolation of three equal vertex
    # values costs a few ulps on llvmpipe (rel. 4e-7 seen), far below anything visible.
    np.testing.assert_allclose(img[inside], np.broadcast_to(np.float32(colour), img[inside].shape), rtol=1e-6)
    np.testing.assert_array_equal(img[outside], np.broadcast_to(np.float32(background), img[outside].shape))


def test_orientation_up_is_top_and_plus_x_is_right(renderer):
    up_v, up_f = unit_cube(centre=(0.0, 1.0, 0.0), side=0.4)
    right_v, right_f = unit_cube(centre=(1.2, 0.0, 0.0), side=0.4)
    v = np.concatenate([up_v, right_v])
    f = np.concatenate([up_f, right_f + len(up_v)])
    rad = np.concatenate([np.tile(np.float32([1, 0, 0]), (8, 1)), np.tile(np.float32([0, 1, 0]), (8, 1))])
    cam = Camera(eye=(0.0, 0.0, 5.0), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), fov_deg=45.0,
                 width=64, height=64)
    img = renderer.render(v, f, rad, cam, samples=1)
    for channel, centre in ((0, (0.0, 1.0, 0.0)), (1, (1.2, 0.0, 0.0))):
        rows, cols = np.nonzero(img[..., channel] > 0.5)
        (pc, pr), _ = cam.project(np.array(centre))
        assert abs(rows.mean() + 0.5 - pr) < 1.0 and abs(cols.mean() + 0.5 - pc) < 1.0
    red_rows = np.nonzero(img[..., 0] > 0.5)[0]
    green_cols = np.nonzero(img[..., 1] > 0.5)[1]
    assert red_rows.max() < 32, "an object above the target must appear in the top rows"
    assert green_cols.min() > 32, "+X must appear on the right when looking down -Z"


def _face_colours():
    return np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [0, 1, 1], [1, 0, 1]], np.float32) * 2.0


@pytest.mark.parametrize("environment_filter", ["linear", "nearest"])
def test_background_shows_the_face_each_ray_points_into(renderer, environment_filter):
    n = 16
    cube = np.broadcast_to(_face_colours()[:, None, None, :], (6, n, n, 3)).copy()
    seen = set()
    for look in ((1.0, 1.0, 1.0), (-1.0, -1.0, -1.0), (0.2, -1.0, 0.6)):
        cam = Camera(eye=(0.0, 0.0, 0.0), target=look, up=(0.0, 1.0, 0.3), fov_deg=110.0,
                     width=64, height=64)
        img = renderer.render(*no_mesh(), cam, environment_cube=cube, environment_filter=environment_filter)
        face, u, v = direction_to_face_uv(cam.ray_directions())
        safe = np.maximum(np.abs(u), np.abs(v)) < 0.85  # more than a texel away from face edges
        np.testing.assert_allclose(img[safe], _face_colours()[face[safe]], atol=1e-6)
        seen |= set(np.unique(face[safe]).tolist())
    assert seen == set(range(6))


def test_background_reads_the_bake_cubemap_texel_of_every_ray(renderer):
    """Texel-exact convention check: a cube whose texels hold their own flat index."""
    n = 16
    index = np.arange(6 * n * n, dtype=np.float32).reshape(6, n, n)
    cube = np.stack([index, np.zeros_like(index), np.ones_like(index)], axis=-1)
    checked = 0
    for look, up in (((0.3, 0.2, -1.0), (0, 1, 0)), ((1.0, -0.4, 0.2), (0, 1, 0)),
                     ((-0.5, 1.0, 0.1), (0, 0, -1)), ((0.1, -1.0, 0.3), (0, 0, 1))):
        cam = Camera(eye=(0.0, 0.0, 0.0), target=look, up=up, fov_deg=100.0, width=48, height=40)
        img = renderer.render(*no_mesh(), cam, environment_cube=cube, environment_filter="nearest")
        rays = cam.ray_directions()
        face, row, col = direction_to_texel(rays, n)
        _, u, v = direction_to_face_uv(rays)
        # Leave out pixels within 2% of a texel of a texel edge (ties decided by round-off).
        fu, fv = ((u + 1) * 0.5 * n) % 1.0, ((v + 1) * 0.5 * n) % 1.0
        clear = (np.minimum(fu, 1 - fu) > 0.02) & (np.minimum(fv, 1 - fv) > 0.02)
        expected = ((face * n + row) * n + col).astype(np.float32)
        np.testing.assert_array_equal(img[..., 0][clear], expected[clear])
        checked += clear.sum()
    assert checked > 0.85 * 4 * 48 * 40


@pytest.mark.parametrize("texel", [(4, 10, 21), (1, 25, 6), (2, 3, 28)])
def test_marker_texel_appears_where_its_direction_projects(renderer, texel):
    n = 32
    cube = np.zeros((6, n, n, 3), np.float32)
    cube[texel] = 1000.0
    d = texel_directions(n)[texel]
    side = np.cross(d, [0.3, 0.9, 0.2])
    look = d + 0.25 * side / np.linalg.norm(side)  # marker away from the image centre
    cam = Camera(eye=(0.0, 0.0, 0.0), target=tuple(look), up=(0.2, 0.7, 0.6), fov_deg=60.0,
                 width=64, height=64)
    img = renderer.render(*no_mesh(), cam, environment_cube=cube)
    weight = img[..., 0]
    assert weight.max() > 100.0
    rows, cols = np.mgrid[0:64, 0:64]
    centroid = np.array([(weight * (cols + 0.5)).sum(), (weight * (rows + 0.5)).sum()]) / weight.sum()
    (expected_pixel, depth) = cam.project(d)
    assert depth > 0
    assert np.linalg.norm(centroid - expected_pixel) < 1.5
    peak_row, peak_col = np.unravel_index(np.argmax(weight), weight.shape)
    assert np.hypot(peak_col + 0.5 - expected_pixel[0], peak_row + 0.5 - expected_pixel[1]) < 2.0


def test_marble_changes_the_image_but_keeps_it_sensible(renderer):
    v, f = uv_sphere(32, 64)
    rad = np.tile(np.float32([0.8, 0.7, 0.6]), (len(v), 1))
    cam = frame_object(v, 96, 96)
    plain = renderer.render(v, f, rad, cam, background_color=(0.0, 0.0, 0.5))
    marble = renderer.render(v, f, rad, cam, background_color=(0.0, 0.0, 0.5), texture="marble")
    obj = neighbours_all(plain[..., 0] > 0.79)
    assert obj.sum() > 2000
    ratio = marble[obj] / plain[obj]
    assert np.all(ratio <= 1.0 + 1e-6) and np.all(ratio > 0.2)
    assert 0.6 < ratio.mean() < 0.97, ratio.mean()
    assert np.mean(ratio[:, 0] < 0.9) > 0.05  # visible veins
    np.testing.assert_array_equal(marble[~obj & (plain[..., 0] == 0)], plain[~obj & (plain[..., 0] == 0)])


def test_ground_plane_radiance_image_and_depth(renderer):
    from translume.app.render.gl import PlaneSpec

    grid = np.array([[[1, 0, 0], [0, 1, 0]], [[0, 0, 1], [1, 1, 1]]], np.float32)  # rows along +z
    plane = PlaneSpec(grid, height=-0.5, size=4.0, center=(0.0, 0.0))
    v, f = unit_cube(centre=(0.0, 0.0, 0.0), side=1.0)
    rad = np.full((8, 3), 7.0, np.float32)
    cam = Camera(eye=(0.0, 5.0, 0.01), target=(0.0, 0.0, 0.0), up=(0.0, 0.0, -1.0), fov_deg=60.0,
                 width=64, height=64, near=0.1, far=20.0)
    img = renderer.render(v, f, rad, cam, plane=plane, samples=1)
    for (x, z), texel in (((-1.0, -1.0), (0, 0)), ((1.0, -1.0), (0, 1)), ((-1.0, 1.0), (1, 0)), ((1.0, 1.0), (1, 1))):
        (c, r), _ = cam.project(np.array([x, -0.5, z]))
        np.testing.assert_allclose(img[int(r), int(c)], grid[texel], atol=0.05)
    centre = img[30:34, 30:34]
    np.testing.assert_allclose(centre, 7.0, rtol=1e-6)  # the cube top occludes the plane under it
    as_dict = renderer.render(v, f, rad, cam, samples=1,
                              plane={"radiance": grid, "height": -0.5, "size": 4.0})
    np.testing.assert_array_equal(as_dict, img)


def test_depth_test_keeps_the_nearest_surface(renderer):
    near_v, near_f = unit_cube(centre=(0.0, 0.0, 1.0), side=0.5)
    far_v, far_f = unit_cube(centre=(0.0, 0.0, -1.0), side=1.5)
    cam = Camera(eye=(0.0, 0.0, 5.0), target=(0.0, 0.0, 0.0), fov_deg=40.0, width=32, height=32)
    for order in (0, 1):
        parts = [(near_v, near_f, 1.0), (far_v, far_f, 2.0)][::1 if order == 0 else -1]
        v = np.concatenate([p[0] for p in parts])
        f = np.concatenate([parts[0][1], parts[1][1] + 8])
        rad = np.concatenate([np.full((8, 3), p[2], np.float32) for p in parts])
        img = renderer.render(v, f, rad, cam, samples=1)
        assert img[16, 16, 0] == pytest.approx(1.0) and img[16, 21, 0] == pytest.approx(2.0)


def test_msaa_smooths_edges_and_samples_one_does_not(renderer):
    v, f = unit_cube()
    cam = Camera(eye=(1.7, 1.3, 2.6), target=(0.0, 0.0, 0.0), fov_deg=40.0, width=48, height=48)
    rad = np.ones((8, 3), np.float32)
    hard = renderer.render(v, f, rad, cam, samples=1)
    soft = renderer.render(v, f, rad, cam, samples=4)
    assert set(np.unique(hard[..., 0]).round(5).tolist()) == {0.0, 1.0}
    assert np.sum((soft[..., 0] > 0.01) & (soft[..., 0] < 0.99)) > 20
    assert abs(soft.mean() - hard.mean()) < 0.01


def test_msaa_silhouettes_never_extrapolate_vertex_radiance(renderer):
    """Edge pixels that a triangle covers only in part must still interpolate *inside* it.

    A sphere of many small triangles whose vertex radiance alternates between 0 and
    1 (steep gradients everywhere, silhouettes all round) is drawn over a black
    background with 4x MSAA.  Every pixel is a convex combination of vertex values and
    the background, so it must lie in [0, 1]; evaluating at the pixel centre outside a
    triangle (no centroid sampling) extrapolates and gives negative pixels and overshoot.
    """
    v, f = uv_sphere(24, 48)
    rng = np.random.default_rng(7)
    rad = rng.integers(0, 2, (len(v), 1)).astype(np.float32) * np.array([[1.0, 0.5, 0.25]], np.float32)
    cam = Camera(eye=(0.4, 0.9, 3.2), target=(0.0, 0.0, 0.0), fov_deg=40.0, width=96, height=96)
    img = renderer.render(v, f, rad, cam, samples=4)
    coverage = (img.max(axis=-1) > 0).mean()
    assert coverage > 0.2  # the sphere is in view
    assert int((img < 0).sum()) == 0, f"{int((img < 0).sum())} negative values, min {img.min()}"
    # float32 rounding of the hand-made perspective division (2e-4 seen on llvmpipe);
    # without centroid sampling the overshoot is several hundred percent
    assert float(img[..., 0].max()) <= 1.001


def test_mesh_buffers_are_cached_and_radiance_updates(renderer):
    v, f = unit_cube()
    cam = frame_object(v, 32, 32)
    a = renderer.render(v, f, np.full((8, 3), 0.25, np.float32), cam, samples=1)
    buffers = renderer._mesh.positions
    b = renderer.render(v, f, np.full((8, 3), 0.75, np.float32), cam, samples=1)
    assert renderer._mesh.positions is buffers  # same arrays: no re-upload
    assert a.max() == pytest.approx(0.25) and b.max() == pytest.approx(0.75)  # radiance written every frame
    renderer.render(v + np.float32(0.1), f, np.ones((8, 3), np.float32), cam, samples=1)
    assert renderer._mesh.positions is not buffers  # a new vertex array is uploaded


def test_render_rejects_bad_inputs(renderer):
    v, f = unit_cube()
    cam = frame_object(v, 16, 16)
    rad = np.ones((8, 3), np.float32)
    with pytest.raises(ValueError, match="vertex_radiance"):
        renderer.render(v, f, rad[:4], cam)
    with pytest.raises(ValueError, match="texture"):
        renderer.render(v, f, rad, cam, texture="wood")
    with pytest.raises(ValueError, match="environment_cube"):
        renderer.render(v, f, rad, cam, environment_cube=np.zeros((6, 4, 5, 3), np.float32))
    with pytest.raises(ValueError, match="out of range"):
        renderer.render(v, f + 8, rad, cam)


def test_closed_renderer_refuses_work():
    from conftest import require_gl

    require_gl()
    from translume.app.render.gl import HeadlessRenderer

    r = HeadlessRenderer()
    r.close()
    r.close()
    with pytest.raises(RuntimeError, match="closed"):
        r.render(*unit_cube(), np.ones((8, 3), np.float32), frame_object(unit_cube()[0], 8, 8))


def test_ground_mesh_is_the_plane_square_with_its_diffuse_base():
    """The viewer's ground (app.render.ground.ground_mesh): the plane's square as a vertex grid
    facing +Y, and per vertex the plane's own PLANE_ALBEDO / pi * E at the shadow grid's cells."""
    from translume.app.lighting import lighting_cube
    from translume.app.render.ground import PLANE_ALBEDO, PLANE_SHADOW_GRID, GroundPlane, ground_mesh
    from translume.assets.envmaps import make_sun
    from translume.bake.mesh import load_mesh

    m = load_mesh("teapot-small")
    cube = lighting_cube(make_sun(256), 32)
    gm = ground_mesh(m.vertices, m.triangles, cube)
    plane = gm.plane
    g = PLANE_SHADOW_GRID
    n = g + 2
    assert gm.positions.shape == (n * n, 3) and gm.positions.dtype == np.float32
    assert gm.triangles.dtype == np.int32 and gm.triangles.shape == (2 * (n - 1) ** 2, 3)
    assert gm.triangles.min() == 0 and gm.triangles.max() == n * n - 1
    np.testing.assert_allclose(gm.positions[:, 1], plane.height, rtol=1e-6)
    lo = np.array(plane.center) - 0.5 * plane.size
    np.testing.assert_allclose(gm.positions[:, [0, 2]].min(0), lo, atol=1e-5 * plane.size)
    np.testing.assert_allclose(gm.positions[:, [0, 2]].max(0), lo + plane.size, atol=1e-5 * plane.size)
    p = gm.positions[gm.triangles].astype(np.float64)
    normal = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    assert np.all(normal[:, 1] > 0) and np.allclose(normal[:, [0, 2]], 0.0)
    # the inner vertices are the grid's cell centres; their radiance the plane's diffuse base
    inner = gm.positions.reshape(n, n, 3)[1:-1, 1:-1]
    np.testing.assert_allclose(inner, plane.grid(g), rtol=1e-6, atol=1e-6 * plane.size)
    base = PLANE_ALBEDO / np.pi * plane.irradiance(cube)
    rad = gm.radiance.reshape(n, n, 3)
    assert gm.radiance.dtype == np.float32
    np.testing.assert_allclose(rad[1:-1, 1:-1], base, rtol=1e-6)
    np.testing.assert_array_equal(rad[0, 1:-1], rad[1, 1:-1])  # the border ring repeats its cell
    np.testing.assert_array_equal(rad[:, -1], rad[:, -2])
    assert rad.sum(-1).min() < 0.5 * rad.sum(-1).max()  # the teapot's shadow is on it
    # a plane from an earlier call is reused as it is (no new ray casting)
    again = ground_mesh(m.vertices, m.triangles, cube, plane=plane)
    assert again.plane is plane
    np.testing.assert_array_equal(again.radiance, gm.radiance)
    free = GroundPlane.for_mesh(m.vertices, m.triangles, shadows=False).vertex_radiance(cube)
    np.testing.assert_allclose(free, np.broadcast_to(free[0], free.shape), rtol=1e-6)


def test_ground_under_a_uniform_sky_is_its_albedo_and_the_shadow_darkens_it():
    """Unoccluded, a plane under a sky of radiance 1 has radiance PLANE_ALBEDO (the cosine
    integral over the hemisphere is pi); a large object over it darkens it, a speck does not."""
    from translume.app.render.ground import PLANE_ALBEDO, GroundPlane

    cube = np.ones((6, 32, 32, 3))
    low = [[50.0, 0.0, 50.0], [50.1, 0.0, 50.0], [50.0, 0.0, 50.1]]  # sets the plane's height, far away
    speck = np.array([[0, 1, 0], [1e-3, 1, 0], [0, 1, 1e-3], *low], np.float32)
    tri = np.array([[0, 1, 2], [3, 4, 5]], np.int32)
    free = GroundPlane.for_mesh(speck, tri, shadows=False).vertex_radiance(cube)
    np.testing.assert_allclose(free, PLANE_ALBEDO, rtol=2e-3)
    shadowed = GroundPlane.for_mesh(speck, tri).vertex_radiance(cube)
    np.testing.assert_allclose(shadowed, PLANE_ALBEDO, rtol=2e-3)  # a speck casts no shadow
    big = np.array([[-30, 1, -30], [30, 1, -30], [30, 1, 30], [-30, 1, 30], *low], np.float32)
    plane = GroundPlane.for_mesh(big, np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6]], np.int32))
    under = plane.irradiance(cube)
    # the square covers the middle of the plane: there most of the sky is hidden
    g = under.shape[0]
    assert under[g // 2, g // 2].mean() < 0.2 * np.pi and under.max() <= np.pi * (1 + 2e-3)


def test_ground_shadow_visibility_is_fractional_at_the_edge():
    """Four rays per cell and texel (bake.vis_embree.box_filtered_visibility): a straight
    occluder edge gives a ramp of partial visibility, and the zenith column matches a dense
    boolean sampling of the cells and the texel."""
    import open3d as o3d

    from translume.app.render.ground import PLANE_SHADOW_GRID, PLANE_VIS_RES, GroundPlane

    # a horizontal square at height 0.4 over x < 0.1 (its edge casts a straight shadow line),
    # and a small triangle at y = 0 far away that puts the plane at y ~ 0
    sq = np.array([[-9, 0.4, -9], [0.1, 0.4, -9], [0.1, 0.4, 9], [-9, 0.4, 9],
                   [20, 0, 20], [20.1, 0, 20], [20, 0, 20.1]], np.float32)
    tri = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6]], np.int32)
    plane = GroundPlane.for_mesh(sq, tri)
    dirs = texel_directions(PLANE_VIS_RES).reshape(-1, 3)
    zen = int(np.argmax(dirs[:, 1]))
    up = plane.visibility[:, zen]
    assert ((up > 0) & (up < 1)).sum() >= 8  # a partial column along the edge
    g = PLANE_SHADOW_GRID
    cell = plane.size / g
    centres = plane.grid(g).reshape(-1, 3).astype(np.float64)
    radius = bounding_sphere(sq)[1]
    centres[:, 1] += 1e-3 * radius
    sub = texel_directions(2 * PLANE_VIS_RES).reshape(6, PLANE_VIS_RES, 2, PLANE_VIS_RES, 2, 3)
    sub = sub.transpose(0, 1, 3, 2, 4, 5).reshape(-1, 4, 3)[zen]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(sq), o3d.core.Tensor(tri.astype(np.uint32)))
    offs = (np.arange(8) + 0.5) / 8 - 0.5
    acc = np.zeros(len(centres))
    for dx in offs:
        for dz in offs:
            o = np.repeat((centres + np.array([dx, 0.0, dz]) * cell).astype(np.float32), 4, axis=0)
            d = np.tile(sub.astype(np.float32), (len(centres), 1))
            hit = scene.test_occlusions(o3d.core.Tensor(np.concatenate([o, d], axis=1))).numpy()
            acc += (~hit.reshape(len(centres), 4)).mean(axis=1)
    ref = acc / 64
    assert np.abs(up - ref).max() < 0.3 and abs(up.mean() - ref.mean()) < 0.02
