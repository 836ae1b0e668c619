"""``translume bake-many LIST.toml|DIR``: bake many scenes on one (Dask) cluster, skipping
what is cached, one report line per scene (the work: ``app.bake_many``)."""

from __future__ import annotations

import argparse
import json

from translume.app.cli.bake import add_scale_args, scale_from
from translume.app.cli.common import CACHE_DIR_HELP, add_command, json_flag, say, store_from


def register(sub) -> None:
    p = add_command(sub, "bake-many", cmd_bake_many,
                    help="bake every scene of a list (or a folder of scene files), skipping what is cached")
    p.add_argument("list", metavar="LIST.toml|DIR",
                   help='a folder of scene files, or a TOML file with scenes = ["a.toml", ...]')
    p.add_argument("--jobs", type=int, default=2, help="bakes in flight at once on the --dask cluster")
    p.add_argument("--force", action="store_true", help="rebuild even when cached")
    p.add_argument("--cache-dir", default=None, help=CACHE_DIR_HELP)
    add_scale_args(p)
    json_flag(p, "print one JSON object per scene, then a summary object")


def cmd_bake_many(ns: argparse.Namespace) -> int:
    from translume.app.bake_many import bake_many

    if ns.jobs < 1:
        raise ValueError(f"--jobs must be at least 1, got {ns.jobs}")
    scale = scale_from(ns)

    def report(row: dict) -> None:
        if ns.json:
            print(json.dumps(row), flush=True)
        elif row["ok"]:
            state = "cached" if row["cache_hit"] else "baked"
            say(ns, f"{state}: {row['scene']} ({row['mesh']} in {row['material']}, {row['vertices']} vertices, "
                    f"{row['bytes'] / 1e6:.1f} MB, {row['seconds']:.2f} s)")
        else:
            say(ns, f"FAILED: {row['scene']}: {row['error']}")

    rows = bake_many(ns.list, store_from(ns), dask=scale["dask"], memory_limit=scale["memory_limit"],
                     jobs=ns.jobs, force=ns.force, report=report)
    failed = [r for r in rows if not r["ok"]]
    summary = {"scenes": len(rows), "baked": sum(1 for r in rows if r["ok"] and not r["cache_hit"]),
               "cached": sum(1 for r in rows if r["ok"] and r["cache_hit"]), "failed": len(failed)}
    if ns.json:
        print(json.dumps({"summary": summary}))
    else:
        say(ns, f"{summary['scenes']} scenes: {summary['baked']} baked, {summary['cached']} cached, "
                f"{summary['failed']} failed")
    return 1 if failed else 0
