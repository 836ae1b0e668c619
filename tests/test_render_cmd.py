"""`translume render` end to end, and the scene composition (background markers, plane)."""

import numpy as np
import pytest

from translume.app.cli import main
from translume.assets.imageio import read_exr, read_png
from tests.conftest import require_gl

FAST = ["--max-samples", "1500", "--size", "96", "72", "--samples", "1"]


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return str(tmp_path_factory.mktemp("render-cache"))


def _render(tmp_path, cache_dir, name, *extra):
    out = tmp_path / name
    rc = main(["render", "bunny", "--material", "skin1", "--env", "park", "--out", str(out),
               "--cache-dir", cache_dir, *FAST, *extra])
    return rc, out


def test_render_png_and_exr(tmp_path, cache_dir, capsys):
    require_gl()
    rc, png = _render(tmp_path, cache_dir, "bunny.png")
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    import re

    found = re.search(r"exposure ([+-][0-9.]+) EV", captured.out)
    assert found, captured.out  # automatic exposure is reported
    ev = float(found.group(1))
    img = read_png(png)
    assert img.shape == (72, 96, 3) and img.std() > 5
    rc, exr = _render(tmp_path, cache_dir, "bunny.exr")
    assert rc == 0, capsys.readouterr().err
    lin = read_exr(exr)
    assert lin.shape == (72, 96, 3) and lin.dtype == np.float32 and np.isfinite(lin).all()
    # linear: the PNG is the tone map of the EXR (same render), so they agree after tonemapping
    from translume.app.imageio import tonemap

    assert np.abs(tonemap(lin, ev).astype(int) - img.astype(int)).max() <= 1
    # the object (centre) is lit: something other than the background there
    assert lin[30:42, 40:56].max() > 0


def test_baseline_component_differs_from_scattering(tmp_path, cache_dir, capsys):
    require_gl()
    rc, a = _render(tmp_path, cache_dir, "ms.exr", "--components", "multiple")
    assert rc == 0, capsys.readouterr().err
    rc, b = _render(tmp_path, cache_dir, "bl.exr", "--components", "baseline")
    err = capsys.readouterr().err
    assert rc == 0, err
    x, y = read_exr(a), read_exr(b)
    assert np.abs(x - y).mean() > 1e-3 * np.abs(x).mean()


@pytest.mark.parametrize("args,msg", [
    (["--components", "glitter"], "unknown component"),
    (["--out", "x.gif"], ".gif"),
    (["--env", "no-such-env"], "unknown environment"),
    (["--size", "0", "10"], "--size"),
    (["--light-terms", "0"], "--light-terms"),
    (["--fov", "200"], "--fov"),
])
def test_bad_flags_are_one_line_exit_2(tmp_path, cache_dir, capsys, args, msg):
    base = ["render", "teapot-small", "--env", "white", "--out", str(tmp_path / "x.png"), "--cache-dir", cache_dir,
            "--max-samples", "500"]
    rc = main(base + args)
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1 and msg in err


def test_marker_appears_where_design_puts_it_in_the_background():
    require_gl()
    from translume.app.render.camera import Camera
    from translume.app.lighting import lighting_cube, rotation_y
    from translume.app.relight import RelightEngine, TransportData
    from translume.app.render.gl import HeadlessRenderer
    from translume.app.render.frame import render_frame
    from translume.assets.envmaps import MARKERS, make_markers

    env = make_markers(512)
    # a tiny object far behind the camera: only the background is visible
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float64) * 0.01 + [0, 0, 50]
    data = TransportData.from_dense(v, np.tile([[0, 0, 1.0]], (3, 1)), [[0, 1, 2]], 1.3,
                                    multiple=np.zeros((3, 6144, 3)))
    eng = RelightEngine(data)
    with HeadlessRenderer() as r:
        for deg in (0.0, 90.0):
            rot = rotation_y(deg)
            cube = lighting_cube(env, 128, rot)
            eng.set_lighting(lighting_cube(env, 32, rot))
            for name, rgb, d in MARKERS[:4]:
                dd = rot @ (np.asarray(d) / np.linalg.norm(d))
                up = (0, 1, 0) if abs(dd[1]) < 0.9 else (0, 0, 1)
                cam = Camera((0, 0, 0), tuple(dd), up, fov_deg=20.0, width=33, height=33, near=0.001, far=10)
                img = render_frame(r, eng, cam, ("multiple",), env_cube=cube.astype(np.float32), samples=1)
                centre = img[16, 16]
                assert np.argmax(img.reshape(-1, 3) @ np.asarray(rgb)) // 33 in range(13, 20), (name, deg)
                assert centre @ np.asarray(rgb) > 0.3 * np.dot(rgb, rgb), (name, deg, centre)


def test_plane_shows_the_shadow_of_the_object():
    from translume.app.lighting import lighting_cube
    from translume.app.render.ground import GroundPlane
    from translume.assets.envmaps import make_sun, SUN_DIRECTION

    # a box floating above the plane, the sun high up: the shadow lies along -sun from the box
    from translume.bake.mesh import load_mesh

    m = load_mesh("teapot-small")
    plane = GroundPlane.for_mesh(m.vertices, m.triangles, shadows=True)
    cube = lighting_cube(make_sun(256), 32)
    e = plane.irradiance(cube)
    g = e.shape[0]
    pts = plane.grid(g)
    lum = e.sum(axis=2)
    # where the sun ray from the point hits the teapot's bounding box, it is darker than far away
    sun = np.asarray(SUN_DIRECTION)
    far = lum[np.linalg.norm(pts[..., [0, 2]] - plane.center, axis=-1) > 0.45 * plane.size]
    below = lum[np.linalg.norm(pts[..., [0, 2]] - plane.center, axis=-1) < 0.03 * plane.size]
    assert below.mean() < 0.5 * far.mean()
    free = GroundPlane.for_mesh(m.vertices, m.triangles, shadows=False).irradiance(cube)
    np.testing.assert_allclose(free[0, 0], free[-1, -1])
    assert np.all(free.sum(axis=2) >= lum - 1e-6)
    del sun


def test_plane_visibility_is_a_box_filter_over_cell_and_texel():
    """Fractional visibility (4 rays per cell and texel) agrees with a 16x denser boolean sampling."""
    from translume.app.render.ground import PLANE_SHADOW_GRID, PLANE_SIZE, PLANE_VIS_RES, GroundPlane
    from translume.assets.envmaps import SUN_DIRECTION
    from translume.bake.cubemap import direction_to_index, texel_directions
    from translume.bake.mesh import load_mesh

    m = load_mesh("teapot-small")
    plane = GroundPlane.for_mesh(m.vertices, m.triangles, shadows=True)
    t = int(direction_to_index(np.asarray(SUN_DIRECTION, float)[None], PLANE_VIS_RES)[0])
    v = plane.visibility[:, t]
    assert v.dtype == np.float32 and v.min() >= 0.0 and v.max() <= 1.0
    edge = (v > 0) & (v < 1)
    assert 10 < edge.sum() < 0.2 * len(v)  # a penumbra ramp, not a staircase of 0/1 cells
    # dense reference: 4x4 points per cell, each with the texel's four sub-directions
    g = PLANE_SHADOW_GRID
    fine = plane.grid(4 * g).reshape(-1, 3)
    radius = plane.size / PLANE_SIZE  # the bounding-sphere radius the plane was built with
    sub = texel_directions(2 * PLANE_VIS_RES).reshape(6, 16, 2, 16, 2, 3).transpose(0, 1, 3, 2, 4, 5).reshape(-1, 4, 3)[t]
    occ = []
    for d in sub:
        rays = np.concatenate([fine + [0.0, 1e-3 * radius, 0.0], np.broadcast_to(d, fine.shape)], 1).astype(np.float32)
        occ.append(plane.scene.occluded(rays))
    ref = 1.0 - np.mean(occ, axis=0).reshape(4 * g, 4 * g)
    ref_cells = ref.reshape(g, 4, g, 4).mean(axis=(1, 3)).reshape(-1)
    assert abs(v.mean() - ref_cells.mean()) < 0.01
    assert np.abs(v - ref_cells).mean() < 0.05
