"""``translume bench accuracy``: each diffusion profile against the path-traced reference.

For every scene (mesh, material, eta, lighting) the bench renders the Mitsuba 3
reference (``app.reference``, two seeds: their difference is the reference's own
noise) and translume's image (``render``'s framing, multiple + single scattering, plus
the specular reflection where eta != 1; no ground plane on either side) once per
profile, and compares them over the object (``app.compare.compare_images``: signed
mean luminance error and relative MAE after a 1-pixel blur).  The table is
docs/ACCURACY.md.  Lighting: ``park`` rotated so that its sun lights the object from
the camera's side (front, 50 degrees: the sun 11 degrees from the view direction), from
the side (150: 91 degrees) or from behind (240: 145 degrees, as far behind as the sun's
12-degree elevation and the camera's 23 allow; :func:`sun_angle`), and ``hall`` (no sun: the only lighting under which eta = 1.3 references converge in
minutes; a smooth dielectric hides a point-like sun from the path tracer).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass

import numpy as np

#: label -> (environment, rotation in degrees); the angles between the sun and the
#: direction toward render's default camera are checked by tests/test_reference.py.
#: (Until 2026-12-23 the labels were front 330, side 240, back 150: 80, 145 and 91 degrees
#: from the view direction, so "front" and "back" were both side light and "side" was
#: backlit.)
LIGHTS = {"front": ("park", 50.0), "side": ("park", 150.0), "back": ("park", 240.0), "hall": ("hall", 0.0)}
PROFILES = ("dipole", "better-dipole", "thin-dipole", "thin-better-dipole")


@dataclass(frozen=True)
class Scene:
    mesh: str
    material: str
    eta: float
    light: str  # a LIGHTS key

    @property
    def label(self) -> str:
        return f"{self.mesh} / {self.material} / eta {self.eta:g} / {self.light}"


#: The table of docs/ACCURACY.md: thin and thick, front- and backlit, five materials.
SCENES = (
    Scene("torus", "paper-teapot", 1.0, "back"),
    Scene("torus", "paper-teapot", 1.0, "front"),
    Scene("torus", "skin1", 1.0, "side"),
    Scene("slab", "skin1", 1.0, "back"),
    Scene("slab", "wholemilk", 1.0, "front"),
    Scene("sphere", "skin1", 1.0, "front"),
    Scene("sphere", "marble", 1.0, "back"),
    Scene("teapot-small", "ketchup", 1.0, "side"),
    Scene("teapot-small", "marble", 1.0, "back"),
    Scene("bunny", "wholemilk", 1.0, "front"),
    Scene("torus", "paper-teapot", 1.3, "hall"),
    Scene("sphere", "skin1", 1.3, "hall"),
    Scene("bunny", "ketchup", 1.3, "hall"),
)


def _translume_image(scene: Scene, profile: str, camera, store):
    from translume.app.lighting import LightingSource, lighting_cube, rotation_y
    from translume.app.relight import RelightEngine, load_transport
    from translume.app.render.gl import HeadlessRenderer
    from translume.app.render.frame import render_frame
    from translume.assets.envmaps import load_environment
    from translume.assets.materials import get_material
    from translume.bake.pipeline import BakeParams, bake

    env_name, deg = LIGHTS[scene.light]
    mat = get_material(scene.material).with_overrides(eta=scene.eta)
    res = bake(scene.mesh, mat, BakeParams(profile=profile), store=store)
    from translume.app.keylight import KeyMultiple

    engine = RelightEngine(load_transport(res), key_visibility="traced", key_single="traced",
                           key_multiple=KeyMultiple.for_engine(res, store))  # what translume render does
    env = load_environment(env_name)
    engine.set_environment(LightingSource.from_environment(env, 32), deg)
    comps = ("multiple", "single") + (("specular",) if scene.eta != 1.0 else ())
    background = lighting_cube(env, 64, rotation_y(deg)).astype(np.float32)
    with HeadlessRenderer() as renderer:
        return render_frame(renderer, engine, camera, comps, env_cube=background, samples=4)


def run_scene(scene: Scene, profiles, size, spp: int, store, log=None) -> dict:
    from translume.app.render.camera import frame_object
    from translume.app.compare import compare_images
    from translume.app.reference import render_reference
    from translume.assets.materials import get_material
    from translume.bake.mesh import load_mesh

    env_name, deg = LIGHTS[scene.light]
    mat = get_material(scene.material).with_overrides(eta=scene.eta)
    mesh = load_mesh(scene.mesh)
    camera = frame_object(mesh.vertices.astype(np.float32), int(size[0]), int(size[1]))
    t0 = time.perf_counter()
    refs = [render_reference(scene.mesh, mat, env_name, deg, camera, None, spp, seed) for seed in (0, 1)]
    ref_s = time.perf_counter() - t0
    mask = refs[0][1]
    ref = 0.5 * (refs[0][0] + refs[1][0])
    noise = compare_images(refs[0][0], refs[1][0], mask)
    row = {"scene": scene.label, "mesh": scene.mesh, "material": scene.material, "eta": scene.eta,
           "light": scene.light, "env": env_name, "env_rotate": deg, "spp": 2 * spp, "reference_s": round(ref_s, 1),
           # two independent halves: the mean of both has half their difference's variance
           "noise_mean_pct": round(100 * abs(noise["mean_error"]) / 2, 2),
           "noise_mae_pct": round(100 * noise["mae"] / 2, 2), "profiles": {}}
    for prof in profiles:
        t1 = time.perf_counter()
        img = _translume_image(scene, prof, camera, store)
        c = compare_images(img, ref, mask)
        row["profiles"][prof] = {"mean_pct": round(100 * c["mean_error"], 2), "mae_pct": round(100 * c["mae"], 2),
                                 "ratios": [round(float(x), 3) for x in c["channel_ratios"]],
                                 "seconds": round(time.perf_counter() - t1, 1)}
        if log:
            log(f"  {prof}: mean {row['profiles'][prof]['mean_pct']:+.1f}%  MAE {row['profiles'][prof]['mae_pct']:.1f}%")
    return row


def markdown(rows: list[dict], profiles) -> str:
    head = "| # | scene | ref spp | ref noise mean / MAE % | " + " | ".join(
        f"{p} mean / MAE %" for p in profiles) + " |"
    lines = [head, "|" + "---|" * (4 + len(profiles))]
    for i, r in enumerate(rows, 1):
        cells = [f"{r['profiles'][p]['mean_pct']:+.1f} / {r['profiles'][p]['mae_pct']:.1f}" for p in profiles]
        lines.append(f"| {r.get('index', i)} | {r['scene']} | {r['spp']} | {r['noise_mean_pct']:.1f} / "
                     f"{r['noise_mae_pct']:.1f} | " + " | ".join(cells) + " |")
    means = [np.mean([abs(r["profiles"][p]["mean_pct"]) for r in rows]) for p in profiles]
    maes = [np.mean([r["profiles"][p]["mae_pct"] for r in rows]) for p in profiles]
    lines.append("| | **mean of abs** | | | " + " | ".join(f"**{a:.1f} / {b:.1f}**" for a, b in zip(means, maes)) + " |")
    return "\n".join(lines)


def cmd_bench_accuracy(ns: argparse.Namespace) -> int:
    from translume.app.cli.common import store_from
    from translume.errors import TranslumeError
    from translume.bake.profiles import PROFILE_NAMES

    profiles = tuple(p.strip() for p in ns.profiles.split(",") if p.strip())
    bad = [p for p in profiles if p not in PROFILE_NAMES]
    if bad or not profiles:
        raise TranslumeError(f"unknown profile {bad[0] if bad else ''!r} in --profiles; choose from {', '.join(PROFILE_NAMES)}")
    try:
        picks = (range(1, len(SCENES) + 1) if ns.scenes is None
                 else [int(x) for x in ns.scenes.split(",") if x.strip()])
    except ValueError:
        raise TranslumeError(f"--scenes takes scene numbers, got {ns.scenes!r}") from None
    if any(not 1 <= k <= len(SCENES) for k in picks):
        raise TranslumeError(f"--scenes: numbers from 1 to {len(SCENES)}")
    store = store_from(ns)
    rows = []

    def log(msg):
        print(msg, file=sys.stderr, flush=True)

    for k in picks:
        sc = SCENES[k - 1]
        log(f"[{k}] {sc.label}")
        row = run_scene(sc, profiles, ns.size, ns.spp if sc.eta == 1.0 else ns.spp_dielectric, store, log)
        row["index"] = k
        rows.append(row)
        if ns.json:
            print(json.dumps(row), flush=True)
    if not ns.json:
        print(markdown(rows, profiles))
    return 0


def sun_angle(env_name: str, rotation_deg: float) -> float:
    """Degrees between the brightest key light of ``env_name`` rotated by ``rotation_deg``
    and the direction from the object toward render's default camera (0: lit from the
    camera, 180: from straight behind); NaN without a key light."""
    from translume.app.keylight import _LUM, split_key_lights
    from translume.app.lighting import LightingSource, lighting_cube, rotation_y
    from translume.app.render.camera import DEFAULT_DIRECTION
    from translume.assets.envmaps import load_environment

    cube = lighting_cube(LightingSource.from_environment(load_environment(env_name), 32), 32,
                         rotation_y(rotation_deg))
    _, dirs, dw, excess = split_key_lights(cube)
    if not len(dirs):
        return float("nan")
    sun = dirs[int(np.argmax((excess @ _LUM) * dw))]
    view = np.asarray(DEFAULT_DIRECTION, np.float64)
    view /= np.linalg.norm(view)
    return float(np.degrees(np.arccos(np.clip(sun @ view, -1.0, 1.0))))


__all__ = ["LIGHTS", "PROFILES", "SCENES", "Scene", "cmd_bench_accuracy", "markdown", "run_scene", "sun_angle"]
