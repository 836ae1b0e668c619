"""``translume demo``: the README's main job.

Bakes the default scene through the cache (teapot in marble unless told otherwise),
then opens the desktop viewer when a display is available, or renders an image
headless (``out/<mesh>.png`` by default) and says where it went.
"""

from __future__ import annotations

import argparse
import os


def add_parser(sub) -> None:
    from translume.app.cli import add_progress_arg

    d = sub.add_parser("demo", help="bake the default scene and show it (headless: render an image)")
    d.add_argument("--mesh", default="teapot", help="bundled mesh name or mesh file")
    d.add_argument("--material", default="marble", help="material preset")
    d.add_argument("--env", default="park", help="environment map")
    d.add_argument("--out", default=None, help="image written when headless (default: out/<mesh>.png)")
    d.add_argument("--headless", action="store_true", help="render an image even if a display is available")
    d.add_argument("--cache-dir", default=None,
                   help="cache location (default: $TRANSLUME_CACHE_DIR, else the user cache directory)")
    add_progress_arg(d)


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def run(ns: argparse.Namespace) -> int:
    from translume.app.cli import main

    common = ["--material", ns.material, "--env", ns.env]
    if ns.cache_dir:
        common += ["--cache-dir", ns.cache_dir]
    output = (["-q"] if ns.quiet else []) + ["-v"] * int(ns.verbose or 0)
    # bake first, in its own step, so the progress shows before any window opens
    bake_args = ["bake", ns.mesh, "--material", ns.material, "--progress", ns.progress, *output] \
        + (["--cache-dir", ns.cache_dir] if ns.cache_dir else [])
    rc = main(bake_args)
    if rc != 0:
        return rc
    if has_display() and not ns.headless:
        return main(["view", ns.mesh, *common, *output])
    stem = os.path.splitext(os.path.basename(ns.mesh))[0] or "translume"
    out = ns.out or os.path.join("out", f"{stem}.png")
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    rc = main(["render", ns.mesh, *common, "--components", "multiple,single,specular,plane", "--out", out,
               "--progress", ns.progress, *output])
    if rc == 0 and not ns.quiet:
        print(f"no display: rendered {out} (open it with any image viewer; `translume view` needs a desktop)")
    return rc
