"""``translume envs``: the environment maps (Open3D's bundled skyboxes and the synthetic maps)."""

from __future__ import annotations

import argparse
import json

from translume.app.cli.common import add_command, json_flag


def register(sub) -> None:
    json_flag(add_command(sub, "envs", cmd_envs, help="list bundled environment maps"),
              "print one JSON array on stdout")


def cmd_envs(ns: argparse.Namespace) -> int:
    from translume.assets.envmaps import SYNTHETIC_NAMES, bundled_environments, list_environments

    items = [(item, None) if isinstance(item, str) else (item[0], item[1]) for item in list_environments()]
    if ns.json:
        files = bundled_environments()
        print(json.dumps([{"name": name, "description": desc,
                           "kind": "synthetic" if name in SYNTHETIC_NAMES else "bundled",
                           "path": str(files[name]) if name in files else None} for name, desc in items]))
        return 0
    for name, desc in items:
        print(name if desc is None else f"{name:<14} {desc}")
    return 0
