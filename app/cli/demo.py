"""``translume demo``: the README's main job (the work: ``app.demo.run``)."""

from __future__ import annotations

from translume.app.cli.common import CACHE_DIR_HELP, add_command, progress_parent


def register(sub) -> None:
    d = add_command(sub, "demo", _run, help="bake the default scene and show it (headless: render an image)",
                    parents=[progress_parent()])
    d.add_argument("--mesh", default="teapot", help="bundled mesh name or mesh file")
    d.add_argument("--material", default="marble", help="material preset")
    d.add_argument("--env", default="park", help="environment map")
    d.add_argument("--out", default=None, help="image written when headless (default: out/<mesh>.png)")
    d.add_argument("--headless", action="store_true", help="render an image even if a display is available")
    d.add_argument("--cache-dir", default=None, help=CACHE_DIR_HELP)


def _run(ns) -> int:
    from translume.app.demo import run

    return run(ns)
