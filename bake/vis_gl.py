"""OpenGL visibility backend: per-sample cube maps by instanced atlas rasterisation.

For every sample point ``i`` and cube texel ``(f, row, col)`` (layout of
``bake.cubemap``) we answer: does the ray from ``origins[i] + offset * normals[i]``
along the texel's centre direction hit the mesh?  Instead of casting rays we
rasterise the mesh once per (sample, face) pair into an ``R x R`` tile of a
large single-channel atlas framebuffer (one instance per tile, thousands of
tiles per draw; see ``shaders/visibility.glsl``).  A pixel centre of a tile lies
inside a projected triangle exactly when the texel's centre ray hits that
triangle, so "anything drawn" is "occluded".

Only texels in the open upper hemisphere (``dot(n, d) > 0``) can be visible;
the others are always returned False, and faces holding none of them are not
rendered.  Geometry below the sample's tangent plane and outside the face's
frustum is clipped away on the GPU (user clip distances).

Culling: the mesh is split into spatially coherent clusters (Morton order) with
bounding spheres; on the host each (cluster, tile) pair whose sphere misses the
tile's frustum or hemisphere is dropped, and one ``glMultiDrawElementsIndirect``
call draws every cluster instanced over the tiles that can see it (GL >= 4.3;
otherwise one plain instanced draw of the whole mesh).  Culling is conservative,
so the result is the same with or without it; it only saves vertex work, which
is what limits llvmpipe (its geometry stage is single-threaded).

This module and ``bake.vis_embree`` are the only bake modules touching a device.
No GL state outlives a call: pass ``ctx`` to reuse a context (the caller keeps
ownership), otherwise one is created and released per call.
"""

from __future__ import annotations

import contextlib
import subprocess
import sys
from typing import Callable

import numpy as np

from translume.bake.cubemap import _hemisphere_mask, face_basis, hemisphere_mask, texel_directions
from translume.bake.spherical import morton_cells
from translume.errors import BackendError
from translume.shaders import load_program_source

#: Largest atlas side in pixels we ask for (llvmpipe allows 16384; 4096 keeps clears cheap).
MAX_ATLAS_SIDE = 4096
#: Drawn (post-culling) triangle-instances per atlas batch: bounds the time between
#: ``progress`` calls (a few seconds on llvmpipe).
WORK_PER_DRAW = 1 << 27
#: Triangles per culling cluster (the cost per (cluster, tile) draw is a few microseconds).
CLUSTER_TRIANGLES = 256
#: Tiles culled at once (bounds the (clusters, tiles, 3) temporaries).
CULL_CHUNK = 2048
#: Lowest GL version (x100) used for multi-draw indirect with base instance.
INDIRECT_GL_VERSION = 430
#: Geometry this far below a sample's horizon (in texel widths, as an angle) is still drawn,
#: so texels on the horizon up to round-off stay covered despite sub-pixel snapping.
HORIZON_TEXELS = 0.025
#: GL_CLIP_DISTANCE0 (GL enum); the shader writes clip distances 0..4.
_GL_CLIP_DISTANCE0 = 0x3000
_N_CLIP = 5
#: Per-instance record: eye (3 f32), normal (3 f32), face (i32), atlas tile (i32).
_INSTANCE_DTYPE = np.dtype([("eye", "<f4", 3), ("normal", "<f4", 3), ("face", "<i4"), ("tile", "<i4")])
_INSTANCE_FORMAT = ("3f 3f 1i 1i/i", "in_eye", "in_normal", "in_face", "in_tile")
_FACE_BASES = np.stack([face_basis(f) for f in range(6)])  # (6, 3, 3) rows u, v, ma; read-only use
_FACE_BASES.setflags(write=False)

_PROBE = (
    "import moderngl\n"
    "ctx = moderngl.create_context(standalone=True, backend='egl')\n"
    "print(ctx.info['GL_RENDERER'], '|', ctx.version_code)\n"
    "ctx.release()\n"
)


def gl_available(timeout: float = 30.0) -> tuple[bool, str]:
    """Check, in a subprocess, that an EGL OpenGL >= 3.3 context can be created.

    A subprocess keeps a crashing or hanging driver away from the caller.

    Returns:
        ``(True, renderer description)`` or ``(False, one-line reason)``.
    """
    try:
        proc = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True,
                              text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return False, f"creating an EGL context timed out after {timeout:g} s"
    except OSError as exc:
        return False, f"could not start the EGL probe: {exc}"
    if proc.returncode != 0:
        lines = [ln.strip() for ln in (proc.stderr or proc.stdout).splitlines() if ln.strip()]
        return False, "EGL context unavailable: " + (lines[-1] if lines else f"exit code {proc.returncode}")
    out = proc.stdout.strip().splitlines()[-1] if proc.stdout.strip() else ""
    renderer, _, version = out.rpartition("|")
    try:
        if int(version) < 330:
            return False, f"OpenGL {version} < 3.3 on {renderer.strip()}"
    except ValueError:
        return False, f"unexpected EGL probe output: {out!r}"
    return True, f"{renderer.strip()} (GL {version.strip()})"


def create_gl_context():
    """Create a standalone EGL moderngl context (caller releases it).

    Raises:
        BackendError: EGL/OpenGL 3.3 unavailable (one-line message).
    """
    try:
        import moderngl
    except ImportError as exc:  # pragma: no cover - moderngl is a hard dependency
        raise BackendError(f"moderngl is not installed: {exc}") from None
    try:
        ctx = moderngl.create_context(standalone=True, backend="egl", require=330)
    except Exception as exc:  # moderngl raises plain Exception for EGL failures
        msg = " ".join(str(exc).split()) or type(exc).__name__
        raise BackendError(f"OpenGL (EGL) context unavailable: {msg}") from None
    return ctx


def _check_inputs(vertices, triangles, origins, normals, resolution):
    v = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(triangles)
    o = np.asarray(origins, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must be (V, 3), got {v.shape}")
    if t.ndim != 2 or t.shape[1] != 3 or not np.issubdtype(t.dtype, np.integer):
        raise ValueError(f"triangles must be integer (F, 3), got {t.dtype} {t.shape}")
    if t.size and (t.min() < 0 or t.max() >= len(v)):
        raise ValueError("triangle indices out of range")
    if o.ndim != 2 or o.shape[1] != 3 or n.shape != o.shape:
        raise ValueError(f"origins and normals must both be (N, 3), got {o.shape} and {n.shape}")
    if int(resolution) != resolution or resolution < 1:
        raise ValueError(f"resolution must be a positive integer, got {resolution}")
    if not (np.isfinite(v).all() and np.isfinite(o).all() and np.isfinite(n).all()):
        raise ValueError("vertices, origins and normals must be finite")
    return v, t.astype(np.uint32), o, n, int(resolution)


def _atlas_layout(n_tiles: int, resolution: int, max_side: int) -> tuple[int, int]:
    """Choose ``(tiles_per_row, tile_rows)`` for batches of at most ``n_tiles`` tiles."""
    per_side = max(1, max_side // resolution)
    cap = max(1, min(n_tiles, per_side * per_side))
    cols = min(per_side, int(np.ceil(np.sqrt(cap))))
    rows = min(per_side, -(-cap // cols))
    return cols, rows


def _cluster_triangles(v: np.ndarray, t: np.ndarray, size: int):
    """Sort triangles in Morton order of their centroids and cut runs of ``size``.

    Args:
        v: ``(V, 3)`` float64 vertices; t: ``(F, 3)`` uint32 triangles.

    Returns:
        ``(t_sorted (F, 3) uint32, starts (C + 1,) int64 triangle offsets,
        centres (C, 3) float64, radii (C,) float64)``: cluster ``c`` is
        ``t_sorted[starts[c]:starts[c + 1]]``, inside the sphere ``(centres[c], radii[c])``.
    """
    p = v[t]  # (F, 3, 3)
    cen = p.mean(axis=1)
    lo, hi = v.min(axis=0), v.max(axis=0)
    q = ((cen - lo) / np.maximum(hi - lo, 1e-300) * 1023.0).astype(np.int64)  # 10-bit cells
    code = morton_cells(np.ascontiguousarray(q[:, ::-1]), 10)  # z the most significant of each triple
    order = np.argsort(code, kind="stable")
    t_sorted, p = t[order], p[order]
    starts = np.arange(0, len(t) + size, size).clip(max=len(t))
    starts = np.unique(starts)
    box_lo = np.minimum.reduceat(p.min(axis=1), starts[:-1], axis=0)
    box_hi = np.maximum.reduceat(p.max(axis=1), starts[:-1], axis=0)
    centres = 0.5 * (box_lo + box_hi)
    owner = np.repeat(np.arange(len(starts) - 1), np.diff(starts))
    far = np.linalg.norm(p - centres[owner][:, None, :], axis=2).max(axis=1)
    radii = np.maximum.reduceat(far, starts[:-1])
    return np.ascontiguousarray(t_sorted), starts, centres, radii


def _cull(eyes: np.ndarray, normals: np.ndarray, faces: np.ndarray, centres: np.ndarray,
          radii: np.ndarray, horizon_eps: float, tol: float) -> np.ndarray:
    """Conservative (cluster, tile) visibility: ``(C, k)`` bool, False = sphere can draw nothing.

    A cluster is dropped when its bounding sphere lies entirely outside one of the
    tile's four face-frustum planes ``w +- x >= 0``, ``w +- y >= 0`` or below the
    (tolerant) hemisphere plane.  Inputs: eyes/normals ``(k, 3)``, faces ``(k,)``.
    """
    d = centres[:, None, :] - eyes[None, :, :]  # (C, k, 3)
    loc = np.einsum("ckj,kij->cki", d, _FACE_BASES[faces])  # x, y, w per (cluster, tile)
    x, y, w = loc[..., 0], loc[..., 1], loc[..., 2]
    m = (np.sqrt(2.0) * radii + tol)[:, None]
    keep = (w - x >= -m) & (w + x >= -m) & (w - y >= -m) & (w + y >= -m)
    up = np.einsum("ckj,kj->ck", d, normals)
    slack = radii[:, None] + horizon_eps * (np.linalg.norm(d, axis=2) + radii[:, None]) + tol
    return keep & (up >= -slack)


def _render_visibility(vertices, triangles, origins, normals, resolution, offset,
                       progress, ctx) -> tuple[np.ndarray, dict]:
    """Implementation of ``gl_visibility``; also returns statistics for benchmarks."""
    v, t, o, n, res = _check_inputs(vertices, triangles, origins, normals, resolution)
    n_pts = len(o)
    dirs = texel_directions(res)
    out = np.zeros((n_pts, 6, res, res), dtype=bool)
    stats = {"tiles": 0, "batches": 0, "triangles": len(t), "drawn_triangle_instances": 0,
             "clusters": 0, "indirect": False, "atlas": (0, 0)}

    # Faces holding at least one upper-hemisphere texel centre; chunked to bound memory.
    active = np.zeros((n_pts, 6), dtype=bool)
    chunk = max(1, (1 << 22) // (6 * res * res))
    for s in range(0, n_pts, chunk):
        active[s:s + chunk] = _hemisphere_mask(n[s:s + chunk], dirs).any(axis=(2, 3))
    pairs = np.argwhere(active)  # (K, 2) rows (point, face), point-major
    if len(t) == 0 or len(pairs) == 0:
        # Nothing can occlude: every upper-hemisphere texel is visible.
        for s in range(0, n_pts, chunk):
            out[s:s + chunk] = _hemisphere_mask(n[s:s + chunk], dirs)
        if progress is not None and n_pts:
            progress(n_pts)
        return out, stats

    # Recentre the mesh so float32 differences in the shader keep their precision.
    lo, hi = v.min(axis=0), v.max(axis=0)
    centre = 0.5 * (lo + hi)
    diag = float(np.linalg.norm(hi - lo)) or 1.0
    near = 1e-6 * diag
    horizon_eps = HORIZON_TEXELS * 2.0 / res
    v = v - centre
    eyes = o + float(offset) * n - centre  # float64 for culling; float32 for the GPU

    own_ctx = ctx is None
    with contextlib.ExitStack() as stack:
        if own_ctx:
            ctx = create_gl_context()
            stack.callback(ctx.release)
        indirect = ctx.version_code >= INDIRECT_GL_VERSION and len(t) > CLUSTER_TRIANGLES
        if indirect:
            t, starts, centres, radii = _cluster_triangles(v, t, CLUSTER_TRIANGLES)
        else:
            starts = np.array([0, len(t)])
        sizes = np.diff(starts)
        n_clusters = len(sizes)
        stats.update(clusters=n_clusters, indirect=indirect)

        max_side = min(MAX_ATLAS_SIDE, int(ctx.info.get("GL_MAX_TEXTURE_SIZE", MAX_ATLAS_SIDE)))
        cols, rows = _atlas_layout(len(pairs), res, max_side)
        cap = cols * rows
        if not indirect:  # no culling: bound the work per batch up front
            cap = max(1, min(cap, WORK_PER_DRAW // len(t)))
            cols = min(cols, cap)
            rows = -(-cap // cols)
        width, height = cols * res, rows * res
        stats["atlas"] = (width, height)

        def keep(obj):
            stack.callback(obj.release)
            return obj

        prog = keep(ctx.program(vertex_shader=load_program_source("visibility", "vertex"),
                                fragment_shader=load_program_source("visibility", "fragment")))
        bases = _FACE_BASES.astype(np.float32)
        prog["u_face_u"].write(np.ascontiguousarray(bases[:, 0]).tobytes())
        prog["u_face_v"].write(np.ascontiguousarray(bases[:, 1]).tobytes())
        prog["u_face_m"].write(np.ascontiguousarray(bases[:, 2]).tobytes())
        prog["u_tiles_per_row"].value = cols
        prog["u_tile_scale"].value = (res / width, res / height)
        prog["u_near"].value = near
        prog["u_horizon_eps"].value = horizon_eps
        prog["u_resolution"].value = res

        vbo = keep(ctx.buffer(v.astype(np.float32).tobytes()))
        ibo = keep(ctx.buffer(t.astype(np.uint32).tobytes()))
        inst = keep(ctx.buffer(reserve=cap * _INSTANCE_DTYPE.itemsize, dynamic=True))
        cmd_buf = keep(ctx.buffer(reserve=n_clusters * 20, dynamic=True)) if indirect else None
        vao = keep(ctx.vertex_array(prog, [(vbo, "3f", "in_pos"), (inst, *_INSTANCE_FORMAT)],
                                    index_buffer=ibo, index_element_size=4))
        tex = keep(ctx.texture((width, height), 1, dtype="f1"))
        fbo = keep(ctx.framebuffer(color_attachments=[tex]))

        fbo.use()
        ctx.viewport = (0, 0, width, height)
        ctx.disable(ctx.DEPTH_TEST | ctx.CULL_FACE | ctx.BLEND)
        for i in range(_N_CLIP):
            ctx.enable_direct(_GL_CLIP_DISTANCE0 + i)
        try:
            tile_rec = np.zeros(cap, dtype=_INSTANCE_DTYPE)
            tile_rec["tile"] = np.arange(cap)
            pos = reported = 0
            while pos < len(pairs):
                # Gather one atlas batch: up to `cap` tiles and about WORK_PER_DRAW drawn triangles.
                first, k, work, keeps = pos, 0, 0, []
                while pos < len(pairs) and k < cap and (work < WORK_PER_DRAW or k == 0):
                    m = min(CULL_CHUNK, cap - k, len(pairs) - pos)
                    sel = pairs[pos:pos + m]
                    if indirect:
                        kc = _cull(eyes[sel[:, 0]], n[sel[:, 0]], sel[:, 1], centres, radii,
                                   horizon_eps, 1e-6 * diag)
                        work += int(sizes @ kc.sum(axis=1))
                        keeps.append(kc)
                    else:
                        work += m * len(t)
                    k += m
                    pos += m
                batch = pairs[first:pos]
                rec = tile_rec[:k]
                rec["eye"] = eyes[batch[:, 0]]
                rec["normal"] = n[batch[:, 0]]
                rec["face"] = batch[:, 1]
                fbo.clear(0.0, 0.0, 0.0, 0.0)
                if indirect:
                    cl, tl = np.nonzero(np.hstack(keeps))  # cluster-major order
                    counts = np.bincount(cl, minlength=n_clusters)
                    data = rec[tl].tobytes()
                    if len(data) > inst.size:
                        inst.orphan(len(data))
                    if data:
                        inst.write(data)
                    used = np.flatnonzero(counts)
                    base = np.concatenate([[0], np.cumsum(counts)[:-1]])
                    cmds = np.zeros((len(used), 5), dtype=np.uint32)
                    cmds[:, 0] = 3 * sizes[used]
                    cmds[:, 1] = counts[used]
                    cmds[:, 2] = 3 * starts[used]
                    cmds[:, 4] = base[used]
                    if len(used):
                        cmd_buf.write(cmds.tobytes())
                        vao.render_indirect(cmd_buf, ctx.TRIANGLES, count=len(used))
                else:
                    inst.write(rec.tobytes())
                    vao.render(ctx.TRIANGLES, instances=k)
                raw = np.frombuffer(fbo.read(components=1, dtype="f1", alignment=1), dtype=np.uint8)
                # (rows*R, cols*R) bottom-up -> (tile, R, R): tile = tile_row * cols + tile_col.
                tiles = raw.reshape(rows, res, cols, res).transpose(0, 2, 1, 3).reshape(-1, res, res)
                out[batch[:, 0], batch[:, 1]] = tiles[:k] == 0
                stats["tiles"] += k
                stats["batches"] += 1
                stats["drawn_triangle_instances"] += work
                if progress is not None:
                    done = int(pairs[pos, 0]) if pos < len(pairs) else n_pts
                    if done > reported:
                        progress(done - reported)
                        reported = done
        finally:
            for i in range(_N_CLIP):
                ctx.disable_direct(_GL_CLIP_DISTANCE0 + i)
        ctx.finish()

    for s in range(0, n_pts, chunk):
        out[s:s + chunk] &= _hemisphere_mask(n[s:s + chunk], dirs)
    return out, stats


def gl_visibility(vertices: np.ndarray, triangles: np.ndarray, origins: np.ndarray,
                  normals: np.ndarray, resolution: int = 32, offset: float = 1e-3, *,
                  progress: Callable[[int], None] | None = None, ctx=None) -> np.ndarray:
    """Binary visibility cube maps of a triangle mesh, rendered with OpenGL (EGL).

    Args:
        vertices: ``(V, 3)`` float mesh positions (mesh units).
        triangles: ``(F, 3)`` integer vertex indices. Both windings occlude.
        origins: ``(N, 3)`` sample positions (mesh units).
        normals: ``(N, 3)`` unit surface normals at the samples.
        resolution: cube face size ``R`` in texels.
        offset: rays start at ``origins + offset * normals`` (mesh units), to leave
            the sample's own surface.  Occluders closer than ``1e-6`` of the mesh
            bounding-box diagonal (along the face axis) to that start are missed.
        progress: optional ``callable(n_done)``, called after each batch with the
            number of sample points it completed (an increment, as in
            ``bake.vis_embree``; the calls sum to ``N``).
        ctx: optional moderngl context to reuse (not released); by default an EGL
            context is created for this call and released before returning.  The
            call binds (and then releases) its own framebuffer on ``ctx``, so bind
            yours again before drawing.

    Returns:
        ``(N, 6, R, R)`` bool, True where the ray along the centre direction of texel
        ``(face, row, col)`` (``bake.cubemap.texel_directions(R)``) hits nothing.
        Texels with ``dot(n, d) <= 0`` are always False.

    Raises:
        ValueError: malformed inputs.
        BackendError: no EGL/OpenGL context could be created.
    """
    out, _ = _render_visibility(vertices, triangles, origins, normals, resolution, offset,
                                progress, ctx)
    return out


__all__ = ["gl_available", "create_gl_context", "gl_visibility", "hemisphere_mask"]
