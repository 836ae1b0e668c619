"""``translume view``: the interactive relighting window (the work: ``run(ns)`` of
``translume.app.viewer``, imported only when the command runs: Open3D is slow to load)."""

from __future__ import annotations

from translume.app.cli.common import (MESH_OR_SCENE_HELP, add_command, bake_parent, material_parent,
                                      scene_parent)


def register(sub) -> None:
    p = add_command(sub, "view", run, help="open the interactive relighting window (Open3D)",
                    parents=[material_parent(), bake_parent(), scene_parent()])
    p.add_argument("mesh", nargs="?", default="teapot", help=f"{MESH_OR_SCENE_HELP} (default: teapot)")
    g = p.add_argument_group("view")
    g.add_argument("--env", default="park", help="environment name (see `translume envs`) or .ktx/.exr/.hdr file")
    g.add_argument("--env-rotate", type=float, default=0.0, help="environment rotation about +Y (degrees)")
    g.add_argument("--exposure", type=float, default=None,
                   help="display exposure in stops (default: automatic from the first lit frame, as `render`)")
    g.add_argument("--light-terms", type=int, default=256, help="lighting coefficients kept per frame")
    g.add_argument("--texture", action="store_true", help="start with the marble texture on")
    g.add_argument("--width", type=int, default=1280, help="window width (pixels)")
    g.add_argument("--height", type=int, default=800, help="window height (pixels)")
    g.add_argument("--screenshot-dir", default=".", help="where the screenshot button writes")


def run(ns) -> int:
    """Open the viewer for the namespace of ``translume view``."""
    from translume.app.viewer import run as run_viewer

    return run_viewer(ns)
