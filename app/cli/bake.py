"""``translume bake``: bake (or fetch from the cache) the transport of a mesh."""

from __future__ import annotations

import argparse
import json

from translume.app.cli.common import (MESH_OR_SCENE_HELP, add_command, bake_parent, json_flag, material_from,
                                      material_parent, params_from, progress_from, progress_parent, say,
                                      scene_parent, store_from)


def register(sub) -> None:
    p = add_command(sub, "bake", cmd_bake, help="bake (or fetch from the cache) the transport of a mesh",
                    parents=[material_parent(), bake_parent(), progress_parent(), scene_parent()])
    p.add_argument("mesh", help=MESH_OR_SCENE_HELP)
    json_flag(p, "print one JSON object on stdout (keys: README)")


def summary(mesh: str, material, res) -> str:
    """The two-line summary of a bake result (``bake`` and ``demo``)."""
    state = "cache hit" if res.cache_hit else "baked"
    size = " x ".join(f"{x:.4g}" for x in res.size_mm)
    return (f"{state}: {mesh} in {material.name}, {size} mm, {res.vertices} vertices, {res.samples} samples, "
            f"{res.bytes / 1e6:.1f} MB, {res.seconds:.2f} s\n{res.cache_path}")


def cmd_bake(ns: argparse.Namespace) -> int:
    from translume.bake.pipeline import bake

    material = material_from(ns)
    params = params_from(ns)
    store = store_from(ns)
    res = bake(ns.mesh, material, params, unit_mm=ns.unit_mm, store=store, force=ns.force,
               progress=progress_from(ns))
    if ns.json:
        print(json.dumps(res.report()))
    else:
        say(ns, summary(ns.mesh, material, res))
    return 0
