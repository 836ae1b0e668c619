"""``translume materials``: the material presets and their coefficients."""

from __future__ import annotations

import argparse
import json

from translume.app.cli.common import add_command, json_flag


def register(sub) -> None:
    json_flag(add_command(sub, "materials", cmd_materials, help="list material presets"),
              "print one JSON array on stdout")


def cmd_materials(ns: argparse.Namespace) -> int:
    from translume.assets.materials import PRESETS

    if ns.json:
        print(json.dumps([{"name": name, "sigma_s_prime": list(m.sigma_s_prime), "sigma_a": list(m.sigma_a),
                           "eta": m.eta, "g": m.g} for name, m in PRESETS.items()]))
        return 0
    print(f"{'name':<13} {'sigma_s_prime (mm^-1)':<24} {'sigma_a (mm^-1)':<26} eta   g")
    for name, m in PRESETS.items():
        ss = " ".join(f"{x:.4g}" for x in m.sigma_s_prime)
        sa = " ".join(f"{x:.4g}" for x in m.sigma_a)
        print(f"{name:<13} {ss:<24} {sa:<26} {m.eta:<5.3g} {m.g:.3g}")
    return 0
