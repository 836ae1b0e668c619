"""``translume meshes``: the bundled meshes."""

from __future__ import annotations

import argparse
import json

from translume.app.cli.common import add_command, json_flag


def register(sub) -> None:
    json_flag(add_command(sub, "meshes", cmd_meshes, help="list bundled meshes"), "print one JSON array on stdout")


def cmd_meshes(ns: argparse.Namespace) -> int:
    from translume.assets.meshes import BUNDLED_MESHES

    if ns.json:
        print(json.dumps([{"name": name, "description": a.description, "size": a.size, "unit_mm": a.unit_mm}
                          for name, a in BUNDLED_MESHES.items()]))
        return 0
    for name, asset in BUNDLED_MESHES.items():
        print(f"{name:<14} {asset.description}")
    return 0
