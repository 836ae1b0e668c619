"""``translume render``: bake on demand (through the cache), relight, draw headless, write an image
(the options: ``app.cli.render``).

Outputs: ``.exr`` linear float (RGBA with ``--alpha``, colour premultiplied), ``.png`` and
``.tif`` tone-mapped 8-bit sRGB (RGBA with ``--alpha``, straight alpha), ``.jpg``
tone-mapped (no alpha). ``--alpha`` drops the environment background: alpha is the
coverage of the object and, when drawn, of the ground plane. ``--json`` prints one
object: ``out``, ``format``, ``mesh``, ``material``, ``env``, ``env_rotate``,
``components``, ``size``, ``exposure``, ``alpha``, ``camera`` (eye, target, up, fov) and
``bake`` (the ``bake --json`` report).

Camera and environment conventions: docs/design.md section 4 (look-at camera in mesh
units, vertical fov in degrees, image row 0 at the top; ``--env-rotate`` turns
the environment about +Y, right-handed).  Without camera options the object is
framed (app.render.camera.frame_object).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from translume.errors import TranslumeError

RENDER_COMPONENTS = ("multiple", "single", "specular", "plane", "baseline")
DEFAULT_COMPONENTS = ("multiple", "single", "specular", "plane")
#: ``--light-terms`` of a still image: every coefficient of the 6 x 32 x 32 lighting (the
#: viewer keeps 256 while it is interactive).  The lighting cut is the one approximation of
#: the run time that a still frame need not make.  On the paper teapot it reads 42.3 M
#: entries instead of 10.0 M and adds about 65 ms to a lighting change (220 against 155 ms,
#: medians of six alternated), where the sun's exact multiple scattering of a render takes
#: about 30 s; at 256 terms the cut was most of the baseline's error on the torus under
#: ``park`` at 270 degrees (p99 5.8% -> 3.1%; docs/BENCHMARKS.md, "The lighting cut of a
#: still image").
RENDER_LIGHT_TERMS = 6144


def parse_components(text: str) -> tuple[str, ...]:
    """Comma list -> tuple of RENDER_COMPONENTS names (TranslumeError on anything else)."""
    comps = tuple(c.strip() for c in text.split(",") if c.strip())
    if not comps:
        raise TranslumeError("--components is empty")
    bad = [c for c in comps if c not in RENDER_COMPONENTS]
    if bad:
        raise TranslumeError(f"unknown component {bad[0]!r} in --components; choose from {','.join(RENDER_COMPONENTS)}")
    return comps


def check_view_args(ns) -> None:
    """--size and --fov sanity (before any baking)."""
    w, h = ns.size
    if w < 1 or h < 1 or w > 8192 or h > 8192:
        raise TranslumeError(f"--size must be two integers in [1, 8192], got {w} {h}")
    fov = 35.0 if ns.fov is None else ns.fov
    if not 0.0 < fov < 180.0:
        raise TranslumeError(f"--fov must lie in (0, 180) degrees, got {fov}")


def make_camera(ns, vertices):
    """Camera from --eye/--target/--up/--fov/--size; frames the object when none is given."""
    from translume.app.render.camera import Camera, frame_object

    check_view_args(ns)
    w, h = ns.size
    fov = 35.0 if ns.fov is None else ns.fov
    framed = frame_object(vertices, w, h, fov)
    if ns.eye is None and ns.target is None and ns.up is None:
        return framed
    eye = ns.eye if ns.eye is not None else framed.eye
    target = ns.target if ns.target is not None else framed.target
    up = ns.up if ns.up is not None else (0.0, 1.0, 0.0)
    import numpy as np

    dist = float(np.linalg.norm(np.subtract(eye, target)))
    try:
        return Camera(eye, target, up, fov, w, h, near=max(1e-3 * dist, 1e-6), far=max(10.0 * dist, 1.0) + 10 * framed.far)
    except ValueError as exc:
        raise TranslumeError(f"bad camera: {exc}") from None


def check_out_path(text: str) -> None:
    """--out must name a file in a writable folder (checked before baking): a trailing '/'
    or an existing folder is an error, not a file written beside it."""
    import os

    if text.endswith(("/", os.sep)):
        raise TranslumeError(f"--out {text!r} ends in '/': name an image file, not a folder")
    if Path(text).is_dir():
        raise TranslumeError(f"--out {text!r} is a folder: name an image file")
    folder = Path(text).parent
    if folder.is_dir() and not os.access(folder, os.W_OK | os.X_OK):
        raise TranslumeError(f"--out {text!r}: the folder {str(folder)!r} is not writable")


def cmd_render(ns: argparse.Namespace) -> int:
    """Bake (cached), relight and write ``ns.out``."""
    import numpy as np

    from translume.app.cli.common import material_from, params_from, progress_from, say, store_from
    from translume.app.imageio import auto_exposure, check_image_path, save_image
    from translume.app.lighting import LightingSource, lighting_cube, rotation_y
    from translume.app.relight import RelightEngine, load_transport
    from translume.app.render.gl import HeadlessRenderer
    from translume.app.render import GroundPlane, render_frame
    from translume.assets.envmaps import load_environment
    from translume.bake.pipeline import bake

    check_out_path(ns.out)
    out = Path(ns.out)
    try:
        suffix = check_image_path(out, ns.alpha)
    except TranslumeError as exc:
        raise TranslumeError(f"--out: {exc}") from None
    if ns.env is None:
        raise TranslumeError("render needs an environment: --env NAME (or map = \"...\" under [environment] "
                             "in the scene file)")
    if not out.parent.exists():
        raise TranslumeError(f"output folder {str(out.parent)!r} does not exist")
    explicit = ns.components != ",".join(DEFAULT_COMPONENTS)
    comps = parse_components(ns.components)
    if ns.light_terms < 1:
        raise TranslumeError(f"--light-terms must be >= 1, got {ns.light_terms}")
    if not np.isfinite(ns.env_rotate) or (ns.exposure is not None and not np.isfinite(ns.exposure)):
        raise TranslumeError("--env-rotate and --exposure must be finite numbers")
    check_view_args(ns)
    env = load_environment(ns.env)  # fail early on a bad --env, before baking
    material = material_from(ns)
    params = params_from(ns)
    if ns.resolution != 32:
        raise TranslumeError(f"the relight engine works in the 6x32x32 lighting basis: --resolution must be 32 "
                             f"here, got {ns.resolution} (other resolutions are for `translume bake` only)")
    result = bake(ns.mesh, material, params, unit_mm=ns.unit_mm, store=store_from(ns),
                  force=ns.force, progress=progress_from(ns))
    data = load_transport(result)
    if not explicit:
        comps = tuple(c for c in comps if c in ("plane", "specular") or c in data.groups)
    key_vis = getattr(ns, "key_visibility", "traced")
    key_multiple = None
    if key_vis != "table" and not ns.paper_path:
        import sys

        from translume.app.keylight import KeyMultiple

        key_multiple = KeyMultiple.for_engine(result, store_from(ns), lambda s: print(s, file=sys.stderr))
    engine = RelightEngine(data, ns.light_terms, ns.weighted, key_lights=not ns.paper_path,
                           nonnegative=not ns.paper_path, key_visibility=key_vis, key_multiple=key_multiple,
                           key_single="traced" if key_vis == "traced" else "slab")
    engine.compute_only(comps)  # a group the image does not show costs no lighting change
    src = LightingSource.from_environment(env, 32)
    engine.set_environment(src, ns.env_rotate)
    camera = make_camera(ns, data.vertices)
    background = lighting_cube(env, 256, rotation_y(ns.env_rotate)).astype(np.float32)
    plane = GroundPlane.for_mesh(data.vertices, data.triangles, not ns.no_shadows) if "plane" in comps else None
    coverage = None
    with HeadlessRenderer() as renderer:
        img = render_frame(renderer, engine, camera, comps, env_cube=background, plane=plane,
                           texture=ns.texture, samples=ns.samples, alpha=ns.alpha)
    if ns.alpha:
        img, coverage = img
    ev = ns.exposure
    if ev is None:
        shown = [c for c in comps if c != "plane"]
        ev = auto_exposure(engine.shade(camera.eye, shown)) if shown else auto_exposure(img)
    save_image(out, img, ev, alpha=coverage)
    if ns.json:
        import json

        print(json.dumps({"out": str(out), "format": suffix.lstrip("."), "mesh": ns.mesh, "material": material.name,
                          "env": ns.env, "env_rotate": ns.env_rotate, "components": list(comps),
                          "size": [camera.width, camera.height],
                          "exposure": None if suffix == ".exr" else round(float(ev), 4), "alpha": bool(ns.alpha),
                          "camera": {"eye": [float(x) for x in camera.eye], "target": [float(x) for x in camera.target],
                                     "up": [float(x) for x in camera.up], "fov": float(camera.fov_deg)},
                          "key_visibility": engine.last_key_visibility,
                          "sun_multiple_exact": bool(engine.stats.get("key_multiple", False)),
                          "bake": result.report()}))
        return 0
    note = f", exposure {ev:+.2f} EV" if suffix != ".exr" else ""
    say(ns, f"rendered {ns.mesh} ({material.name}) under {ns.env} [{','.join(comps)}]{note} -> {out}")
    return 0


__all__ = ["DEFAULT_COMPONENTS", "RENDER_COMPONENTS", "check_out_path", "check_view_args", "cmd_render",
           "make_camera", "parse_components"]
