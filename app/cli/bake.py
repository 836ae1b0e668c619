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
    add_scale_args(p)
    json_flag(p, "print one JSON object on stdout (keys: README)")


def add_scale_args(p) -> None:
    """``--memory-limit`` and ``--dask`` (``bake`` and ``bake-many``); neither is part of any
    cache key: the entries are the same bytes whatever they are."""
    g = p.add_argument_group("scale")
    g.add_argument("--memory-limit", metavar="SIZE", default=None,
                   help="memory per process the bake's chunks may use, e.g. 4G, 512M or 30%% "
                        "(default: half the RAM); the chunk sizes it picks are in --json's chunks")
    g.add_argument("--dask", metavar="ADDRESS|local[:N]", default=None,
                   help="run the chunk tasks on a Dask cluster: local[:N] starts N worker processes here, "
                        "an address (tcp://host:8786) connects to a running scheduler (needs translume[dask])")


def scale_from(ns) -> dict:
    """``memory_limit`` (bytes or None) and ``dask`` of the scale options; a bad size is a usage error."""
    from translume.bake.chunks import parse_memory

    from translume.bake.distributed import parse_dask

    limit = None if ns.memory_limit is None else parse_memory(ns.memory_limit)  # ValueError: exit 2
    if ns.dask is not None:
        parse_dask(ns.dask)  # before any work
    return {"memory_limit": limit, "dask": ns.dask}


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
               progress=progress_from(ns), **scale_from(ns))
    if ns.json:
        print(json.dumps(res.report()))
    else:
        say(ns, summary(ns.mesh, material, res))
    return 0
