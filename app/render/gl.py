"""Headless OpenGL renderer (moderngl on EGL): relit mesh, environment background, ground plane.

``HeadlessRenderer.render`` draws, into a float32 (RGBA32F) multisampled target:

1. the background: a constant colour, or the environment cube map looked up per
   pixel along the world view direction (``shaders/background.glsl``);
2. an optional ground plane whose radiance image the caller supplies (``PlaneSpec``,
   ``shaders/plane.glsl``; :mod:`translume.app.render.ground` computes ``render``'s);
3. the mesh with per-vertex linear radiance, optionally times a procedural
   marble factor (``shaders/display.glsl``, :mod:`translume.app.render.marble`), with
   the depth test on and no culling.

It returns linear radiance ``(H, W, 3)`` float32 with row 0 at the top, unclipped
and un-tone-mapped, ready for ``app.imageio.save_image``.

Environment convention: the cube ``(6, N, N, 3)`` is a ``bake.cubemap`` array
(faces ``+X, -X, +Y, -Y, +Z, -Z``, texel ``(f, row, col)`` at
``u = 2 (col + 0.5)/N - 1``, ``v = 2 (row + 0.5)/N - 1``).  It is uploaded as an
OpenGL cube texture face by face, row 0 first, and read with a ``samplerCube``:
OpenGL's lookup uses the same sc/tc/ma table and ``t = (row + 0.5)/N`` for the
row uploaded row-th, so a direction reads the texel that
``bake.cubemap.direction_to_texel`` names (tested texel by texel in
``tests/test_render.py``).

The renderer owns its EGL context (no global state); use it as a context
manager or call ``close()``.  GPU resources are cached per instance: the mesh
buffers are re-uploaded only when a different vertex or triangle array object
(or shape) is passed, while radiance, environment and plane data are written
every frame.  Arrays passed in are not copied into the cache key, so mutating a
vertex array in place between calls is not detected: pass a new array.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from translume.app.render.camera import Camera, bounding_sphere
from translume.app.render.marble import (MARBLE_CELLS_PER_RADIUS, MARBLE_STRIPES, MARBLE_TURBULENCE,
                                         MARBLE_VEIN_COLOUR, TEXTURES)
from translume.bake.vis_gl import create_gl_context
from translume.errors import BackendError
from translume.shaders import load_program_source

#: Programs used here (``shaders/<name>.glsl``).
PROGRAMS: tuple[str, ...] = ("display", "background", "plane")
#: GL_TEXTURE_CUBE_MAP_SEAMLESS: filter across cube-face edges.
_GL_TEXTURE_CUBE_MAP_SEAMLESS = 0x884F


@dataclass(frozen=True, eq=False)
class PlaneSpec:
    """A horizontal ground square ``y = height`` with caller-supplied linear radiance.

    Attributes:
        radiance: ``(Hp, Wp, 3)`` linear radiance image over the square; columns run
            along ``+x`` and rows along ``+z`` (row 0 at the smallest ``z``), texel
            centres at ``x0 + (j + 0.5) size / Wp``; bilinear between centres,
            clamped at the border.  A ``(1, 1, 3)`` image is a constant plane.
        height: ``y`` of the plane (mesh units).
        size: side length of the square (mesh units).
        center: ``(x, z)`` of the square's centre (mesh units).
    """

    radiance: np.ndarray
    height: float = 0.0
    size: float = 1.0
    center: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        r = np.asarray(self.radiance, dtype=np.float32)
        if r.ndim != 3 or r.shape[2] != 3 or r.shape[0] < 1 or r.shape[1] < 1:
            raise ValueError(f"plane radiance must be (Hp, Wp, 3), got shape {r.shape}")
        if not np.isfinite(r).all():
            raise ValueError("plane radiance must be finite")
        if not (np.isfinite(self.size) and self.size > 0 and np.isfinite(self.height)):
            raise ValueError(f"plane needs a finite height and size > 0, got {self.height}, {self.size}")
        r = np.ascontiguousarray(r)
        r.setflags(write=False)
        object.__setattr__(self, "radiance", r)
        object.__setattr__(self, "center", (float(self.center[0]), float(self.center[1])))

    @classmethod
    def constant(cls, rgb: tuple[float, float, float], height: float, size: float,
                 center: tuple[float, float] = (0.0, 0.0)) -> "PlaneSpec":
        """A plane of uniform linear radiance ``rgb``."""
        return cls(np.asarray(rgb, dtype=np.float32).reshape(1, 1, 3), height, size, center)


@dataclass
class _MeshBuffers:
    """GPU copies of one mesh; ``vertices``/``triangles`` are the caller's arrays (the cache key)."""

    vertices: np.ndarray
    triangles: np.ndarray
    positions: Any
    indices: Any
    radiance: Any
    vao: Any
    marble_centre: tuple[float, float, float]
    marble_scale: float
    n_indices: int


@dataclass
class _Targets:
    size: tuple[int, int]
    samples: int
    draw: Any        # framebuffer rendered into (multisampled when samples > 1)
    resolve: Any     # single-sample framebuffer read back
    owned: list = field(default_factory=list)


def _check_mesh(vertices: np.ndarray, triangles: np.ndarray, radiance: np.ndarray) -> None:
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) == 0:
        raise ValueError(f"vertices must be a non-empty (V, 3) array, got shape {vertices.shape}")
    if triangles.ndim != 2 or triangles.shape[1] != 3 or not np.issubdtype(triangles.dtype, np.integer):
        raise ValueError(f"triangles must be an integer (F, 3) array, got {triangles.dtype} {triangles.shape}")
    if radiance.shape != vertices.shape:
        raise ValueError(f"vertex_radiance must be (V, 3) = {vertices.shape}, got {radiance.shape}")


class HeadlessRenderer:
    """Off-screen renderer on its own EGL context.

    Example::

        with HeadlessRenderer() as r:
            image = r.render(vertices, triangles, radiance, camera, environment_cube=cube)

    Raises:
        BackendError: no EGL / OpenGL 3.3 context (one line), or a shader failed to build.
    """

    def __init__(self) -> None:
        self._ctx = create_gl_context()
        self._programs: dict[str, Any] = {}
        self._mesh: _MeshBuffers | None = None
        self._targets: _Targets | None = None
        self._env_texture: Any = None
        self._plane_texture: Any = None
        self._plane_vao: Any = None
        self._background_vao: Any = None
        self._ctx.enable_direct(_GL_TEXTURE_CUBE_MAP_SEAMLESS)

    # ------------------------------------------------------------------ lifetime

    def __enter__(self) -> "HeadlessRenderer":
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        """Release the context and every GPU resource (idempotent)."""
        if self._ctx is not None:
            self._ctx.release()
            self._ctx = None
            self._programs.clear()
            self._mesh = self._targets = None
            self._env_texture = self._plane_texture = self._plane_vao = self._background_vao = None

    @property
    def ctx(self):
        """The moderngl context (owned by this renderer)."""
        if self._ctx is None:
            raise RuntimeError("HeadlessRenderer is closed")
        return self._ctx

    @property
    def max_samples(self) -> int:
        """Largest MSAA sample count the driver offers for colour targets."""
        return int(self.ctx.max_samples)

    def program(self, name: str):
        """The compiled program ``shaders/<name>.glsl`` (built once per renderer)."""
        if name not in self._programs:
            try:
                self._programs[name] = self.ctx.program(
                    vertex_shader=load_program_source(name, "vertex"),
                    fragment_shader=load_program_source(name, "fragment"))
            except Exception as exc:  # moderngl.Error carries the multi-line compiler log
                msg = " ".join(str(exc).split())
                raise BackendError(f"shader program {name!r} failed to build: {msg}") from None
        return self._programs[name]

    # ------------------------------------------------------------------ cached resources

    def _mesh_buffers(self, vertices: np.ndarray, triangles: np.ndarray) -> _MeshBuffers:
        m = self._mesh
        if (m is not None and m.vertices is vertices and m.triangles is triangles
                and m.vertices.shape == vertices.shape and m.triangles.shape == triangles.shape):
            return m
        if m is not None:
            for obj in (m.vao, m.positions, m.indices, m.radiance):
                obj.release()
            self._mesh = None
        v = np.ascontiguousarray(vertices, dtype=np.float32)
        t = np.ascontiguousarray(triangles, dtype=np.uint32)
        if triangles.size and (int(triangles.min()) < 0 or int(triangles.max()) >= len(v)):
            raise ValueError("triangle indices out of range")
        ctx = self.ctx
        positions = ctx.buffer(v.tobytes())
        indices = ctx.buffer(t.tobytes() if t.size else b"\0\0\0\0")
        radiance = ctx.buffer(reserve=v.nbytes)
        vao = ctx.vertex_array(self.program("display"),
                               [(positions, "3f", "in_pos"), (radiance, "3f", "in_radiance")],
                               index_buffer=indices, index_element_size=4)
        centre, radius = bounding_sphere(v)
        radius = radius if radius > 0 else 1.0
        self._mesh = _MeshBuffers(vertices, triangles, positions, indices, radiance, vao,
                                  tuple(float(c) for c in centre), MARBLE_CELLS_PER_RADIUS / radius,
                                  int(t.size))
        return self._mesh

    def _render_targets(self, width: int, height: int, samples: int) -> _Targets:
        tg = self._targets
        if tg is not None and tg.size == (width, height) and tg.samples == samples:
            return tg
        if tg is not None:
            for obj in tg.owned:
                obj.release()
        ctx, size = self.ctx, (width, height)
        resolve_colour = ctx.renderbuffer(size, 4, dtype="f4")
        owned = [resolve_colour]
        if samples > 1:
            colour = ctx.renderbuffer(size, 4, samples=samples, dtype="f4")
            depth = ctx.depth_renderbuffer(size, samples=samples)
            draw = ctx.framebuffer(color_attachments=[colour], depth_attachment=depth)
            resolve = ctx.framebuffer(color_attachments=[resolve_colour])
            owned += [colour, depth, draw, resolve]
        else:
            depth = ctx.depth_renderbuffer(size)
            draw = resolve = ctx.framebuffer(color_attachments=[resolve_colour], depth_attachment=depth)
            owned += [depth, draw]
        self._targets = _Targets(size, samples, draw, resolve, owned)
        return self._targets

    def _environment_texture(self, cube: np.ndarray, filtering: str):
        import moderngl

        n = cube.shape[1]
        tex = self._env_texture
        if tex is None or tex.size != (n, n):
            if tex is not None:
                tex.release()
            tex = self._env_texture = self.ctx.texture_cube((n, n), 3, dtype="f4")
        # Face f is GL_TEXTURE_CUBE_MAP_POSITIVE_X + f (+X, -X, +Y, -Y, +Z, -Z), uploaded
        # row 0 first, so OpenGL's t = (row + 0.5) / N and s = (col + 0.5) / N.
        data = np.ascontiguousarray(cube, dtype=np.float32)
        for face in range(6):
            tex.write(face, data[face].tobytes())
        if filtering == "nearest":
            tex.filter = (moderngl.NEAREST, moderngl.NEAREST)
        else:
            tex.build_mipmaps()
            tex.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
        return tex

    def _plane_resources(self, plane: PlaneSpec):
        import moderngl

        hp, wp, _ = plane.radiance.shape
        tex = self._plane_texture
        if tex is None or tex.size != (wp, hp):
            if tex is not None:
                tex.release()
            tex = self._plane_texture = self.ctx.texture((wp, hp), 3, dtype="f4")
            tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
            tex.repeat_x = tex.repeat_y = False
        tex.write(plane.radiance.tobytes())  # row 0 first: t = 0 at the smallest z
        if self._plane_vao is None:
            corners = np.array([[0, 0], [1, 0], [0, 1], [1, 1]], dtype=np.float32)
            vbo = self.ctx.buffer(corners.tobytes())
            self._plane_vao = self.ctx.vertex_array(self.program("plane"), [(vbo, "2f", "in_st")])
        return tex, self._plane_vao

    # ------------------------------------------------------------------ drawing

    def render(self, vertices: np.ndarray, triangles: np.ndarray, vertex_radiance: np.ndarray,
               camera: Camera, *, environment_cube: np.ndarray | None = None,
               background_color: tuple[float, float, float] = (0.0, 0.0, 0.0),
               plane: PlaneSpec | dict | None = None, texture: str | None = None,
               samples: int = 4, environment_filter: str = "linear", alpha: bool = False) -> np.ndarray:
        """Render one frame.

        Args:
            vertices: ``(V, 3)`` float positions (mesh units; world = object space).
            triangles: ``(F, 3)`` integer vertex indices.
            vertex_radiance: ``(V, 3)`` linear outgoing radiance per vertex (env-map units).
            camera: view; its ``width``/``height`` are the image size.
            environment_cube: ``(6, N, N, 3)`` linear radiance cube (``bake.cubemap``
                layout, already rotated) drawn as the background, or None.
            background_color: linear radiance of the background when there is no cube.
            plane: optional ground plane (``PlaneSpec`` or a dict of its fields).
            texture: ``"marble"`` multiplies the radiance by a procedural marble factor
                (object-space, per fragment); None draws the vertex radiance as is.
            samples: MSAA samples per pixel (1 = none); clamped to ``max_samples``.
            environment_filter: ``"linear"`` (seamless, mip-mapped) or ``"nearest"``.
            alpha: also return the coverage: the mesh and the plane write alpha 1, the
                clear colour and the environment background 0, so after the MSAA resolve
                alpha is the fraction of each pixel they cover.

        Returns:
            ``(H, W, 3)`` float32 linear radiance, row 0 at the top; with ``alpha`` an
            ``(H, W, 4)`` array whose last channel is the coverage.
        """
        import moderngl

        v = np.asarray(vertices)
        t = np.asarray(triangles)
        rad = np.asarray(vertex_radiance)
        _check_mesh(v, t, rad)
        if texture is not None and texture not in TEXTURES:
            raise ValueError(f"unknown texture {texture!r}; expected None or one of {TEXTURES}")
        if environment_filter not in ("linear", "nearest"):
            raise ValueError(f"environment_filter must be 'linear' or 'nearest', got {environment_filter!r}")
        if environment_cube is not None:
            cube = np.asarray(environment_cube)
            if cube.ndim != 4 or cube.shape[0] != 6 or cube.shape[1] != cube.shape[2] or cube.shape[3] != 3:
                raise ValueError(f"environment_cube must be (6, N, N, 3), got {cube.shape}")
        if isinstance(plane, dict):
            plane = PlaneSpec(**plane)
        samples = max(1, min(int(samples), self.max_samples))
        ctx = self.ctx
        width, height = camera.width, camera.height

        targets = self._render_targets(width, height, samples)
        targets.draw.use()
        ctx.viewport = (0, 0, width, height)
        bg = [float(c) for c in background_color]
        ctx.clear(bg[0], bg[1], bg[2], 0.0, depth=1.0)
        ctx.disable(moderngl.CULL_FACE | moderngl.BLEND)
        view_proj = camera.view_projection()

        if environment_cube is not None:
            ctx.disable(moderngl.DEPTH_TEST)
            self._draw_background(np.asarray(environment_cube), camera, environment_filter)

        ctx.enable(moderngl.DEPTH_TEST)
        ctx.depth_func = "<"
        if plane is not None:
            self._draw_plane(plane, view_proj)
        self._draw_mesh(v, t, rad, view_proj, texture)

        if targets.draw is not targets.resolve:
            ctx.copy_framebuffer(targets.resolve, targets.draw)  # MSAA resolve (sample average)
        data = targets.resolve.read(components=4, dtype="f4")
        image = np.frombuffer(data, dtype=np.float32).reshape(height, width, 4)
        return np.ascontiguousarray(image[::-1, :, :4 if alpha else 3])  # GL rows start at the bottom

    def _draw_background(self, cube: np.ndarray, camera: Camera, filtering: str) -> None:
        import moderngl

        prog = self.program("background")
        tex = self._environment_texture(cube, filtering)
        rotation = camera.view_matrix()
        rotation[:3, 3] = 0.0
        inv = np.linalg.inv(camera.projection_matrix() @ rotation)
        prog["u_inv_view_proj"].write(inv.T.astype(np.float32).tobytes())
        prog["u_viewport"].value = (float(camera.width), float(camera.height))
        prog["u_environment"].value = 0
        tex.use(location=0)
        if self._background_vao is None:
            self._background_vao = self.ctx.vertex_array(prog, [])
        self._background_vao.render(mode=moderngl.TRIANGLES, vertices=3)

    def _draw_plane(self, plane: PlaneSpec, view_proj: np.ndarray) -> None:
        import moderngl

        prog = self.program("plane")
        tex, vao = self._plane_resources(plane)
        half = 0.5 * plane.size
        prog["u_view_proj"].write(view_proj.T.astype(np.float32).tobytes())
        prog["u_origin"].value = (plane.center[0] - half, plane.center[1] - half)
        prog["u_size"].value = float(plane.size)
        prog["u_height"].value = float(plane.height)
        prog["u_radiance"].value = 1
        tex.use(location=1)
        vao.render(mode=moderngl.TRIANGLE_STRIP, vertices=4)

    def _draw_mesh(self, vertices: np.ndarray, triangles: np.ndarray, radiance: np.ndarray,
                   view_proj: np.ndarray, texture: str | None) -> None:
        import moderngl

        mesh = self._mesh_buffers(vertices, triangles)
        if mesh.n_indices == 0:
            return
        mesh.radiance.write(np.ascontiguousarray(radiance, dtype=np.float32).tobytes())
        prog = self.program("display")
        prog["u_view_proj"].write(view_proj.T.astype(np.float32).tobytes())
        _set_if_used(prog, "u_texture", 1 if texture == "marble" else 0)
        _set_if_used(prog, "u_marble_centre", mesh.marble_centre)
        _set_if_used(prog, "u_marble_scale", mesh.marble_scale)
        _set_if_used(prog, "u_stripes", MARBLE_STRIPES)
        _set_if_used(prog, "u_turbulence", MARBLE_TURBULENCE)
        _set_if_used(prog, "u_vein_colour", MARBLE_VEIN_COLOUR)
        mesh.vao.render(mode=moderngl.TRIANGLES, vertices=mesh.n_indices)


def _set_if_used(prog, name: str, value) -> None:
    """Set a uniform the compiler kept (unused ones are optimised away)."""
    if name in prog:
        prog[name].value = value


__all__ = ["HeadlessRenderer", "PlaneSpec", "PROGRAMS", "TEXTURES"]
