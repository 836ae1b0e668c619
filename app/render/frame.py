"""One frame of ``render``: shade the relit mesh for a camera, build the ground, draw.

:func:`render_frame` ties the layers together: the relight engine's view-dependent
shade (:meth:`translume.app.relight.RelightEngine.shade`), the glazed ground's
radiance image for this view (:meth:`translume.app.render.ground.GroundPlane.radiance`)
and the headless renderer (:class:`translume.app.render.gl.HeadlessRenderer`).
"""

from __future__ import annotations

import numpy as np

from translume.app.render.camera import Camera
from translume.app.render.ground import GroundPlane


def render_frame(renderer, engine, camera: Camera, components, *, env_cube: np.ndarray | None = None,
                 plane: GroundPlane | None = None, texture: str | None = None, samples: int = 4,
                 alpha: bool = False):
    """Shade the engine's mesh for ``camera`` and draw it (H, W, 3) float32 linear.

    components : subset of translume.app.relight.COMPONENTS (``"plane"`` is handled by ``plane``);
    env_cube : rotated environment (6, N, N, 3) for the background (None: black).
    alpha : return ``(rgb, coverage)`` instead: the background is not drawn (the plane
        still reflects ``env_cube``), so ``rgb`` is premultiplied by the (H, W) coverage
        of the object and the plane.
    """
    d = engine.data
    comps = [c for c in components if c != "plane"]
    rad = engine.shade(camera.eye, comps) if comps else np.zeros_like(d.vertices)
    spec = None
    if plane is not None:
        bg = env_cube if env_cube is not None else engine.cube
        spec = plane.radiance(engine.cube, camera, d.vertices, d.triangles, rad, bg)
    if alpha:
        img = renderer.render(d.vertices, d.triangles, rad, camera, environment_cube=None, plane=spec,
                              texture=texture, samples=samples, alpha=True)
        return np.ascontiguousarray(img[:, :, :3]), np.ascontiguousarray(img[:, :, 3])
    return renderer.render(d.vertices, d.triangles, rad, camera, environment_cube=env_cube, plane=spec,
                           texture=texture, samples=samples)


__all__ = ["render_frame"]
