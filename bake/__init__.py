"""Bake: mesh -> samples -> visibility -> irradiance transport -> wavelets -> octree -> per-vertex transport.

Pure numeric code on arrays; only ``vis_gl`` and ``vis_embree`` touch devices.
"""

import hashlib as _hashlib
import os as _os
from pathlib import Path as _Path

# numba's default probes TBB first; the TBB shipped beside open3d is too old and warns.
_os.environ.setdefault("NUMBA_THREADING_LAYER_PRIORITY", "omp workqueue tbb")

#: The folders whose modules (subfolders included) hold numba kernels (``cache=True``).
_KERNEL_PACKAGES = ("bake", "app")


def source_digest(root: _Path | None = None) -> str:
    """16 hex digits of every ``.py`` file of the kernel packages (and their subpackages,
    e.g. ``app/relight/``) under ``root`` (this checkout)."""
    root = _Path(__file__).resolve().parent.parent if root is None else _Path(root)
    digest = _hashlib.sha1()
    for pkg in _KERNEL_PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            name = path.relative_to(root / pkg).as_posix()
            digest.update(name.encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()[:16]


def kernel_cache_dir(root: _Path | None = None, base: str | None = None) -> _Path:
    """Where numba caches this checkout's compiled kernels: ``base/<source_digest()>``.

    numba keys a cached kernel on its own module's file stamp only, and kernels inline
    numba functions from other modules (``bake.hierarchy`` inlines
    ``bake.oriented.oriented_scalar``): after a change to such a module alone the old
    machine code would be reused and give the old numbers.  A folder per digest of
    every ``.py`` file of the kernel packages makes any source change compile afresh.
    base: ``$NUMBA_CACHE_DIR`` when set (without a digest already appended by this
    function in a parent process), else ``bake/__pycache__/numba`` (numba's own default
    is also beside the sources).
    """
    root = _Path(__file__).resolve().parent.parent if root is None else _Path(root)
    tag = source_digest(root)
    if base is None:
        base = _os.environ.get("NUMBA_CACHE_DIR", "").strip() or str(root / "bake" / "__pycache__" / "numba")
    path = _Path(base).expanduser()
    return path if path.name == tag else path / tag


def _use_kernel_cache() -> None:
    """Point numba's cache at :func:`kernel_cache_dir` before any kernel is decorated.

    Through the environment when numba is not imported yet (so importing ``bake`` stays
    light and child processes inherit it), else through ``numba.config``.
    """
    import sys

    try:
        where = str(kernel_cache_dir())
    except OSError:  # unreadable sources: leave numba's own choice
        return
    numba = sys.modules.get("numba")
    if numba is not None:
        numba.config.CACHE_DIR = where
    _os.environ["NUMBA_CACHE_DIR"] = where


_use_kernel_cache()
