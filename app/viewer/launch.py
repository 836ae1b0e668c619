"""Starting ``translume view``: the display check and :func:`run`, the entry point the CLI calls.

The ``view`` options themselves are registered by the CLI (``translume.app.cli.view``).
Importing this module is cheap (numpy, Open3D and the bake load only in :func:`run`):
``translume doctor`` uses :func:`check_display` without opening anything.
"""

from __future__ import annotations

import os

from translume.errors import TranslumeError


class NoDisplayError(TranslumeError):
    """No X11 or Wayland display to open a window on."""


def check_display() -> None:
    """Raise NoDisplayError (one line) when no window can be opened."""
    hint = "use `translume render` for images without a window"
    if os.environ.get("WAYLAND_DISPLAY"):
        return
    disp = os.environ.get("DISPLAY")
    if not disp:
        raise NoDisplayError(f"no display: $DISPLAY is not set and there is no Wayland session; {hint}")
    try:
        import ctypes
        import ctypes.util

        lib = ctypes.CDLL(ctypes.util.find_library("X11") or "libX11.so.6")
    except OSError:
        return  # cannot probe; let Open3D try
    lib.XOpenDisplay.restype = ctypes.c_void_p
    lib.XOpenDisplay.argtypes = [ctypes.c_char_p]
    lib.XCloseDisplay.argtypes = [ctypes.c_void_p]
    handle = lib.XOpenDisplay(disp.encode())
    if not handle:
        raise NoDisplayError(f"no display: cannot open X display {disp!r}; {hint}")
    lib.XCloseDisplay(handle)


def run(ns, driver=None) -> int:
    """Entry point of ``translume view`` (after argument parsing); returns the exit code.

    ``driver``: None, or a callable ``viewer -> driver`` attached before the first
    settings are applied (the test driver of tests/gui_driver.py; see
    :class:`translume.app.viewer.window.Driver`).
    """
    check_display()
    from translume.app.viewer.settings import check_env, from_args

    settings = from_args(ns)
    check_env(settings.env)
    if ns.width < 320 or ns.height < 240:
        raise TranslumeError("--width/--height must be at least 320 x 240")
    _threadsafe_numba()
    from translume.app.viewer.window import Viewer
    from translume.cache.store import CacheStore

    viewer = Viewer(settings, CacheStore(ns.cache_dir), ns.width, ns.height, screenshot_dir=ns.screenshot_dir,
                    visibility=ns.visibility, seed=ns.seed, force=ns.force, dither=ns.dither,
                    auto_exposure=ns.exposure is None, driver=driver)
    return viewer.run()


def _threadsafe_numba() -> None:
    """Bakes and relights run numba parallel kernels on two threads at once: use a thread-safe layer."""
    if not os.environ.get("NUMBA_THREADING_LAYER"):
        import numba

        try:  # GNU OpenMP is thread-safe; numba's "threadsafe" would first try (and warn about) old TBB
            import numba.np.ufunc.omppool  # noqa: F401

            numba.config.THREADING_LAYER = "omp"
        except ImportError:
            numba.config.THREADING_LAYER = "threadsafe"


__all__ = ["NoDisplayError", "check_display", "run"]
