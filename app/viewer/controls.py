"""The viewer's input conventions and frame counting, as pure logic (testable without a window).

* :data:`SHORTCUTS` - the keyboard and mouse table shown in the help panel (the keys
  themselves are dispatched by :meth:`translume.app.viewer.window.Viewer.key`);
* :class:`EnvDrag` - which mouse gestures rotate the environment instead of orbiting
  the camera (right drag or shift+left drag, :data:`DRAG_DEG_PER_PIXEL` per pixel);
* :func:`drawn_fps` - the overlay's frame rate: frames actually drawn during the last
  :data:`FPS_WINDOW_S` seconds of wall-clock time.
"""

from __future__ import annotations

#: (key, action) pairs shown in the help panel.
SHORTCUTS: tuple[tuple[str, str], ...] = (
    ("left drag", "orbit the camera"),
    ("right drag / shift+left drag", "rotate the environment"),
    ("Left / Right", "rotate the environment by 15 degrees"),
    ("M", "multiple scattering on/off"),
    ("S", "single scattering on/off"),
    ("P", "specular on/off"),
    ("B", "no-scattering baseline on/off"),
    ("O", "shadows on/off (re-bakes)"),
    ("T", "marble texture on/off"),
    ("G", "ground plane on/off"),
    ("[ / ]", "exposure -/+ 0.5 stop"),
    ("- / =", "light terms halve / double"),
    ("C", "screenshot (PNG + EXR)"),
    ("R", "reset the camera"),
    ("F1 or /", "this help"),
)
#: Degrees of environment rotation per pixel of horizontal drag.
DRAG_DEG_PER_PIXEL = 0.5
#: Wall-clock window (s) over which the overlay counts drawn frames for its fps.
FPS_WINDOW_S = 2.0


def drawn_fps(draw_times, now: float, window: float = FPS_WINDOW_S, start: float | None = None) -> float:
    """Frames drawn per second: draw times (s, monotonic) within ``(now - window, now]`` over the window.

    Before ``window`` seconds have passed since ``start`` (the first frame) the window is
    the time elapsed since then (none yet elapsed: 0).
    """
    w = window if start is None else min(window, now - start)
    if w <= 0:
        return 0.0
    n = sum(1 for t in draw_times if now - window < t <= now)
    return n / w


class EnvDrag:
    """Which mouse gestures rotate the environment (pure logic, testable without a window).

    ``event(kind, x, right, left, shift)`` with kind in {"down", "drag", "up", "other"}
    returns (consumed, degrees): consumed says the event belongs to an environment
    drag (the camera must not see it); degrees is the rotation to add (or 0).
    """

    def __init__(self, deg_per_pixel: float = DRAG_DEG_PER_PIXEL):
        self.deg_per_pixel = float(deg_per_pixel)
        self.active = False
        self.x = 0.0

    def event(self, kind: str, x: float, right: bool, left: bool, shift: bool) -> tuple[bool, float]:
        if kind == "down":
            if right or (left and shift):
                self.active, self.x = True, float(x)
                return True, 0.0
            return False, 0.0
        if kind == "drag" and self.active:
            dx = float(x) - self.x
            self.x = float(x)
            return True, dx * self.deg_per_pixel
        if kind == "up" and self.active:
            self.active = False
            return True, 0.0
        return False, 0.0


__all__ = ["DRAG_DEG_PER_PIXEL", "EnvDrag", "FPS_WINDOW_S", "SHORTCUTS", "drawn_fps"]
