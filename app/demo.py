"""``translume demo``: the README's main job (the options: ``app.cli.demo``).

Bakes the default scene through the cache (teapot in marble unless told otherwise),
then opens the desktop viewer when a display is available, or renders an image
headless (``out/<mesh>.png`` by default) and says where it went. It runs the library
(``bake.pipeline.bake``) and the implementations of ``render`` and ``view`` on their
default options, not the command line.
"""

from __future__ import annotations

import argparse
import os


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def run(ns: argparse.Namespace) -> int:
    from translume.app.cli import bake as bake_cmd, render, view
    from translume.app.cli.common import command_defaults, material_from, params_from, progress_from, say, store_from
    from translume.bake.pipeline import bake

    output = dict(quiet=bool(ns.quiet), verbose=int(ns.verbose or 0))
    common = dict(material=ns.material, env=ns.env, cache_dir=ns.cache_dir, **output)
    # bake first, in its own step, so the progress shows before any window opens
    bake_ns = command_defaults(bake_cmd.register, "bake", mesh=ns.mesh, material=ns.material,
                               progress=ns.progress, cache_dir=ns.cache_dir, **output)
    material = material_from(bake_ns)
    res = bake(ns.mesh, material, params_from(bake_ns), unit_mm=bake_ns.unit_mm, store=store_from(bake_ns),
               progress=progress_from(bake_ns))
    say(bake_ns, bake_cmd.summary(ns.mesh, material, res))
    if has_display() and not ns.headless:
        return view.run(command_defaults(view.register, "view", mesh=ns.mesh, **common))
    from translume.app.render_cmd import cmd_render

    stem = os.path.splitext(os.path.basename(ns.mesh))[0] or "translume"
    out = ns.out or os.path.join("out", f"{stem}.png")
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    rc = cmd_render(command_defaults(render.register, "render", mesh=ns.mesh, out=out, progress=ns.progress,
                                     **common))
    if rc == 0 and not ns.quiet:
        print(f"no display: rendered {out} (open it with any image viewer; `translume view` needs a desktop)")
    return rc
