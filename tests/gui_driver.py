"""Test driver of the desktop viewer: runs a JSON script of steps inside the real window.

Used by tests/test_gui.py under Xvfb (and for the frame budget in docs/BENCHMARKS.md)::

    python tests/gui_driver.py --script STEPS.json --log LOG.json view teapot-small --env sun ...

Everything after the driver's own options is a ``translume`` command line (the ``view``
subcommand and its options, parsed by ``translume.app.cli.build_parser``).  The window is
the one ``translume view`` opens (``translume.app.viewer.run``); the driver is attached
through its ``driver`` hook (``translume.app.viewer.window.Driver``): the window calls
:meth:`ScriptRunner.step` every tick and :meth:`ScriptRunner.log` for what happens, and
the process exits with :attr:`ScriptRunner.exit_code` (0, or 4 when a step timed out)
after the log is written.  Bad arguments or a script that cannot be read: one line on
stderr, exit 2.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from translume.errors import TranslumeError


class ScriptRunner:
    """Runs test steps inside the real window, one step per tick, and logs what happened.

    Steps (JSON objects, executed in order):
      {"wait": "idle"}              until no bake/relight is busy and a frame has been drawn
      {"wait": "loaded"}            until a bake result is shown
      {"wait": "frames", "n": N}    until N more frames were drawn
      {"ui": NAME, "value": V}      call the handler of control NAME (as the widget would)
      {"key": "M"}                  a keyboard shortcut (gui.KeyName name)
      {"edit": {FIELD: VALUE}}      Viewer.edit(**changes) (settings without a widget, e.g. mesh)
      {"mouse": [[kind, x, right, left, shift], ...]}  mouse events through Viewer.mouse
      {"xmouse": [ACTION, X, Y]}    a real X11 pointer event (XTest) at pixel (X, Y) of the 3D view,
                                    ACTION "move", "press1"/"release1" (left), "press3"/"release3"
                                    (right); it reaches the window's own _on_mouse callback
      {"orbit": DEG}                move the camera DEG about the vertical axis through the object
      {"screenshot": PATH}          PNG (+ EXR) of the view; waits until written
      {"animate_until_loaded": DEG} rotate the environment DEG per tick until a bake lands
      {"animate_frames": [DEG, N]}  rotate the environment DEG per tick for N drawn frames
      {"log_settings": true|LABEL}  record the current settings (and camera eye, baking, status line)
      {"quit": true}
    The log (JSON) has "events" (each with "t", seconds since start) and "stats".
    """

    TIMEOUT = 120.0

    def __init__(self, viewer, steps: list, log_path: str | None):
        self.v = viewer
        self.steps = list(steps)
        self.i = 0
        self.log_path = log_path
        self.events: list[dict] = []
        self.t0 = time.monotonic()
        self.exit_code = 0
        self._wait: dict | None = None
        self._step_t0 = time.monotonic()

    def log(self, kind: str, **kw) -> None:
        self.events.append({"t": round(time.monotonic() - self.t0, 4), "kind": kind, **_jsonable(kw)})

    def step(self) -> None:
        v = self.v
        if self._wait is not None:
            if time.monotonic() - self._step_t0 > self.TIMEOUT:
                self.log("timeout", step=self.steps[self.i - 1])
                self.exit_code = 4
                self._finish()
                return
            if not self._waiting_done():
                return
            self._wait = None
        if self.i >= len(self.steps):
            self._finish()
            return
        st = self.steps[self.i]
        self.i += 1
        self._step_t0 = time.monotonic()
        self.log("step", step=st)
        # one stderr line per step: a crash (no log is written then) shows where it happened
        print(f"gui_driver: step {self.i}: {json.dumps(st)[:160]}", file=sys.stderr, flush=True)
        if "wait" in st:
            self._wait = dict(st, frames0=v.stats["frames"], idle_ticks=0)
        elif "ui" in st:
            h = v.ui.handlers[st["ui"]]
            val = st.get("value")
            if st["ui"] in ("env", "preset"):
                h(val, 0)
            elif val is None:
                h()
            else:
                h(val)
            if st["ui"] == "screenshot":
                self._wait = {"wait": "screenshot", "n": self._count("screenshot") + 1}
        elif "key" in st:
            v.key(int(getattr(v.gui.KeyName, st["key"])))
        elif "edit" in st:
            v.edit(**st["edit"])
        elif "mouse" in st:
            for ev in st["mouse"]:
                v.mouse(ev[0], ev[1], bool(ev[2]), bool(ev[3]), bool(ev[4]))
        elif "xmouse" in st:
            self._xmouse(*st["xmouse"])
        elif "orbit" in st:
            self._orbit(float(st["orbit"]))
        elif "screenshot" in st:
            n = self._count("screenshot") + 1
            v.screenshot(st["screenshot"])
            self._wait = {"wait": "screenshot", "n": n}
        elif "animate_frames" in st:
            deg, n = st["animate_frames"]
            self._wait = {"wait": "animate_frames", "deg": float(deg), "until": v.stats["frames"] + int(n)}
        elif "animate_until_loaded" in st:
            self._wait = {"wait": "animate", "deg": float(st["animate_until_loaded"]),
                          "loaded": self._count("loaded") + 1}
        elif "log_settings" in st:
            from dataclasses import asdict

            eye = [float(c) for c in v.camera_eye()] if v.shown is not None else None
            label = st["log_settings"] if isinstance(st["log_settings"], str) else None
            self.log("settings", label=label, eye=eye, baking=v.baking, status=v.ui.status.text, **asdict(v.settings))
        elif "quit" in st:
            self._finish()

    def _xmouse(self, action: str, x: float, y: float) -> None:
        import ctypes
        import ctypes.util

        if not hasattr(self, "_xtest"):
            x11 = ctypes.CDLL(ctypes.util.find_library("X11") or "libX11.so.6")
            xt = ctypes.CDLL(ctypes.util.find_library("Xtst") or "libXtst.so.6")
            x11.XOpenDisplay.restype = ctypes.c_void_p
            x11.XOpenDisplay.argtypes = [ctypes.c_char_p]
            x11.XFlush.argtypes = [ctypes.c_void_p]
            xt.XTestFakeMotionEvent.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_int, ctypes.c_int,
                                                ctypes.c_ulong]
            xt.XTestFakeButtonEvent.argtypes = [ctypes.c_void_p, ctypes.c_uint, ctypes.c_int, ctypes.c_ulong]
            dpy = x11.XOpenDisplay(os.environ.get("DISPLAY", "").encode())
            if not dpy:
                raise TranslumeError("xmouse: cannot open the X display")
            self._xtest = (x11, xt, dpy)
        x11, xt, dpy = self._xtest
        osf, fr = self.v.window.os_frame, self.v.scene.frame
        sx, sy = int(osf.x + fr.x + x), int(osf.y + fr.y + y)
        if action == "move":
            xt.XTestFakeMotionEvent(dpy, -1, sx, sy, 0)
        else:
            xt.XTestFakeMotionEvent(dpy, -1, sx, sy, 0)
            xt.XTestFakeButtonEvent(dpy, int(action[-1]), int(action.startswith("press")), 0)
        x11.XFlush(dpy)

    def _orbit(self, deg: float) -> None:
        from translume.app.render.camera import bounding_sphere
        from translume.app.lighting import rotation_y

        v = self.v
        if v.shown is None:
            return
        centre, _ = bounding_sphere(v.shown.data.vertices)
        centre = np.asarray(centre, np.float64)
        eye = centre + rotation_y(deg) @ (v.camera_eye() - centre)
        up = np.asarray(v.scene.scene.camera.get_model_matrix(), np.float64)[:3, 1]
        v.scene.look_at(np.float32(centre), np.float32(eye), np.float32(up))
        self.log("orbit", eye=[float(x) for x in eye])

    def _count(self, kind: str) -> int:
        return sum(1 for e in self.events if e["kind"] == kind)

    def _waiting_done(self) -> bool:
        w, v = self._wait, self.v
        kind = w["wait"]
        if kind == "idle":
            # idle for a few consecutive ticks, so the drawn frame shows the last result
            w["idle_ticks"] = w["idle_ticks"] + 1 if v.settled() else 0
            return w["idle_ticks"] >= 3
        if kind == "loaded":
            return v.loaded is not None and not v.baking
        if kind == "frames":
            return v.stats["frames"] - w["frames0"] >= int(w.get("n", 1))
        if kind == "screenshot":
            return self._count("screenshot") >= w["n"]
        if kind == "animate_frames":
            if v.stats["frames"] >= w["until"]:
                return True
            v.edit(env_rotation_deg=v.settings.env_rotation_deg + w["deg"])
            return False
        if kind == "animate":
            if self._count("loaded") >= w["loaded"] and not v.baking:
                return True
            v.edit(env_rotation_deg=v.settings.env_rotation_deg + w["deg"])
            return False
        return True

    def _finish(self) -> None:
        self.close()
        self.v.request_close()

    def close(self) -> None:
        if self.log_path is None:
            return
        out = {"events": self.events, "stats": _jsonable(self.v.stats), "exit_code": self.exit_code,
               "error": self.v.error_text,
               "relight_worker": {"submitted": self.v.relight_worker.submitted,
                                  "dropped": self.v.relight_worker.dropped, "done": self.v.relight_worker.done}}
        Path(self.log_path).write_text(json.dumps(out, indent=1))


def _jsonable(d: dict) -> dict:
    out = {}
    for k, val in d.items():
        if isinstance(val, (np.floating, np.integer)):
            val = val.item()
        elif isinstance(val, tuple):
            val = list(val)
        out[k] = val
    return out


def main(argv: list[str] | None = None) -> int:
    """Run ``translume view`` (arguments after the driver's own) with a ScriptRunner attached."""
    ap = argparse.ArgumentParser(prog="gui_driver.py", description=__doc__.splitlines()[0])
    ap.add_argument("--script", required=True, help="JSON list of steps (see ScriptRunner)")
    ap.add_argument("--log", default=None, help="where the JSON log goes")
    ap.add_argument("args", nargs=argparse.REMAINDER, help="the translume command line: view MESH [options]")
    own = ap.parse_args(argv)
    from translume.app import viewer
    from translume.app.cli import build_parser
    from translume.app.scene_file import apply_scene

    try:
        steps = json.loads(Path(own.script).read_text())
    except (OSError, ValueError) as exc:
        print(f"gui_driver: cannot read test script {own.script}: {exc}", file=sys.stderr)
        return 2
    parser = build_parser()
    ns = parser.parse_args(own.args)
    if ns.command != "view":
        print(f"gui_driver: the command must be `view`, got {ns.command!r}", file=sys.stderr)
        return 2
    try:
        apply_scene(parser, ns, own.args)  # a scene file as MESH, as `translume view` reads it
        return viewer.run(ns, driver=lambda v: ScriptRunner(v, steps, own.log))
    except (TranslumeError, ValueError, OSError) as exc:
        print(f"translume: error: {str(exc).strip().splitlines()[0]}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
