"""Screenshots of the viewer: the PNG of exactly the pixels shown, and an EXR of the linear radiance.

The window grabs its 3D view (``render_to_image``) and hands the pixels to
:func:`write_screenshot` on a background thread; the EXR is the same view rendered
again by the headless renderer (``translume.app.render.gl``) from the radiance of the
last relight result (object, rotated environment and ground), so it stays linear while
the PNG carries the display exposure.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from translume.app.viewer.workers import error_line


def next_screenshot_path(folder: Path) -> Path:
    """``folder/translume-<date>-<time>[-n].png``, the first name not taken (creates ``folder``)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    n = 0
    while True:
        path = folder / f"translume-{stamp}{'-%d' % n if n else ''}.png"
        if not path.exists():
            return path
        n += 1


def camera_spec(scene_widget, rendering):
    """translume.app.render.camera.Camera of the view of an Open3D ``gui.SceneWidget``.

    Eye, target one unit ahead, up, vertical field of view (degrees), the widget's size in
    pixels, near and far (far capped at 1e6).
    """
    from translume.app.render.camera import Camera

    cam = scene_widget.scene.camera
    m = np.asarray(cam.get_model_matrix(), dtype=np.float64)
    eye, up, back = m[:3, 3], m[:3, 1], m[:3, 2]
    fr = scene_widget.frame
    fov = cam.get_field_of_view()
    if cam.get_field_of_view_type() == rendering.Camera.FovType.Horizontal:
        fov = np.degrees(2 * np.arctan(np.tan(np.radians(fov) / 2) * fr.height / max(fr.width, 1)))
    return Camera(tuple(eye), tuple(eye - back), tuple(up), float(fov), max(fr.width, 1), max(fr.height, 1),
                  float(cam.get_near()), float(min(cam.get_far(), 1e6)))


def write_screenshot(png: Path, rgb: np.ndarray, res, camera, settings) -> tuple[Path | None, Path | None, list]:
    """Write the shown pixels ``rgb`` (H, W, 3) uint8 to ``png`` and, given the last relight
    result ``res`` (workers.RelightResult) and ``camera``, the linear view next to it as EXR.

    Returns (png or None, exr or None, errors): a file is None where writing it failed, and
    every failure is one line in ``errors`` (never a traceback).
    """
    from translume.assets.imageio import write_png

    errors = []
    written = png
    try:
        write_png(png, rgb)
    except Exception as exc:
        errors.append(error_line(exc))
        written = None
    exr = None
    if res is not None and camera is not None:
        try:
            exr = png.with_suffix(".exr")
            write_linear_exr(exr, res, camera, settings)
        except Exception as exc:
            errors.append(error_line(exc))
            exr = None
    return written, exr, errors


def write_linear_exr(path: Path, res, camera, settings) -> None:
    """The linear radiance of a view (object, rotated environment, ground) as EXR, via the headless renderer.

    ``res``: workers.RelightResult (object radiance (V, 3), ground radiance at GroundPlane.mesh()'s vertices or None);
    ``settings``: the viewer's Settings (environment, rotation, ground on/off).
    """
    from translume.assets.imageio import write_exr
    from translume.app.lighting import LightingSource, rotation_y
    from translume.app.render.gl import HeadlessRenderer, PlaneSpec
    from translume.app.render.ground import PLANE_SHADOW_GRID
    from translume.assets.envmaps import load_environment

    src = LightingSource.from_environment(load_environment(settings.env), 64)
    env_cube = src.cube(64, rotation_y(settings.env_rotation_deg)).astype(np.float32)
    ld = res.loaded
    plane = None
    if settings.ground and ld.ground is not None and res.ground_radiance is not None:
        # the viewer's ground as drawn: render's GroundPlane, its diffuse base at the cell centres
        # (the inner vertices of GroundPlane.mesh(); no ray casting on this thread)
        g = PLANE_SHADOW_GRID
        base = res.ground_radiance.reshape(g + 2, g + 2, 3)[1:-1, 1:-1]
        gp = ld.ground
        plane = PlaneSpec(np.ascontiguousarray(base), gp.height, gp.size, gp.center)
    with HeadlessRenderer() as r:
        img = r.render(ld.data.vertices, ld.data.triangles, res.radiance, camera, environment_cube=env_cube,
                       plane=plane)
    write_exr(path, img)


__all__ = ["camera_spec", "next_screenshot_path", "write_linear_exr", "write_screenshot"]
