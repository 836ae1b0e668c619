"""Headless rendering of a relit object: camera, OpenGL renderer, ground, one frame.

Modules, by layer:

* :mod:`.camera`: :class:`Camera` (look-at pinhole, OpenGL matrices, per-pixel rays),
  :func:`bounding_sphere`, :func:`frame_object`;
* :mod:`.marble`: the procedural marble texture's parameters;
* :mod:`.gl`: :class:`HeadlessRenderer` (moderngl on EGL) and :class:`PlaneSpec`;
* :mod:`.ground`: :class:`GroundPlane`, the glazed plane under the object (its soft
  shadow and glaze reflection), and :func:`ground_mesh`, the same ground as a mesh
  with per-vertex radiance for a viewer;
* :mod:`.frame`: :func:`render_frame`, shade the engine's mesh and draw it with the ground.

Nothing here creates a GL context on import (only ``HeadlessRenderer()`` does).
"""

from translume.app.render.camera import DEFAULT_DIRECTION, Camera, bounding_sphere, frame_object
from translume.app.render.marble import (MARBLE_CELLS_PER_RADIUS, MARBLE_STRIPES, MARBLE_TURBULENCE,
                                         MARBLE_VEIN_COLOUR, TEXTURES)
from translume.app.render.gl import PROGRAMS, HeadlessRenderer, PlaneSpec
from translume.app.render.ground import (PLANE_ALBEDO, PLANE_F0, PLANE_IMAGE, PLANE_SHADOW_GRID, PLANE_SIZE,
                                         PLANE_VIS_RES, GroundMesh, GroundPlane, ground_mesh)
from translume.app.render.frame import render_frame

__all__ = ["Camera", "DEFAULT_DIRECTION", "GroundMesh", "GroundPlane", "HeadlessRenderer", "MARBLE_CELLS_PER_RADIUS",
           "MARBLE_STRIPES", "MARBLE_TURBULENCE", "MARBLE_VEIN_COLOUR", "PLANE_ALBEDO", "PLANE_F0", "PLANE_IMAGE",
           "PLANE_SHADOW_GRID", "PLANE_SIZE", "PLANE_VIS_RES", "PROGRAMS", "PlaneSpec", "TEXTURES",
           "bounding_sphere", "frame_object", "ground_mesh", "render_frame"]
