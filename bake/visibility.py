"""One interface over the visibility backends (``gl``: moderngl/EGL raster, ``embree``: ray casting).

``auto`` picks Embree on a software GL renderer (llvmpipe/softpipe, where Embree is
~15x faster, docs/design.md section 5) and the GL raster on a hardware GPU.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Callable

import numpy as np

from translume.errors import BackendError

BACKENDS = ("auto", "gl", "embree")


@lru_cache(maxsize=1)
def _gl_renderer() -> str | None:
    try:
        from .vis_gl import gl_available
    except Exception:
        return None
    ok, info = gl_available()
    return info if ok else None


def choose_backend(name: str) -> str:
    """Resolve ``auto`` to a concrete backend name; validate the others."""
    if name not in BACKENDS:
        raise BackendError(f"unknown visibility backend {name!r}; choose one of {', '.join(BACKENDS)}")
    if name != "auto":
        return name
    renderer = _gl_renderer()
    if renderer is not None and not any(s in renderer.lower() for s in ("llvmpipe", "softpipe", "lavapipe", "swrast")):
        return "gl"
    return "embree"


def compute_visibility(vertices: np.ndarray, triangles: np.ndarray, origins: np.ndarray,
                       normals: np.ndarray, resolution: int, offset: float, backend: str = "auto",
                       progress: Callable[[int], None] | None = None) -> np.ndarray:
    """(N, 6, R, R) bool visibility of texel centre directions (see the backends' docs)."""
    backend = choose_backend(backend)
    if backend == "gl":
        from .vis_gl import gl_visibility

        return gl_visibility(vertices, triangles, origins, normals, resolution, offset, progress=progress)
    from .vis_embree import embree_visibility

    return embree_visibility(vertices, triangles, origins, normals, resolution, offset, progress=progress)
