"""``translume bake-many LIST.toml|DIR``: bake many assets and materials on one cluster.

The list is a directory of scene files (``*.toml``, ``app.scene_file``) or a TOML file::

    scenes = ["teapot-skin.toml", "bunny-marble.toml"]   # relative to the list's folder

Each scene is read exactly as ``translume bake SCENE`` reads it (same keys, same cache
entries).  What is cached is skipped (a bake of a cached scene is a hit and costs a
header read).  With ``--dask`` every bake runs its chunk tasks on one client, and up to
``--jobs`` bakes are in flight at once, so the tasks of several assets share the
cluster's workers; without it the bakes run one after another in this process.
Reports one line (or one JSON object) per scene, then a summary.
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from translume.bake.mesh import output_lock
from translume.errors import TranslumeError


class ListError(TranslumeError):
    """A bake list that cannot be read."""


def scene_paths(target: str) -> list[Path]:
    """The scene files a list names (a directory: its ``*.toml``, sorted)."""
    import tomllib

    p = Path(target)
    if p.is_dir():
        found = sorted(x for x in p.iterdir() if x.suffix.lower() == ".toml" and x.is_file())
        if not found:
            raise ListError(f"{target}: no scene files (*.toml) in this folder")
        return found
    if not p.is_file():
        raise ListError(f"{target}: no such bake list or folder")
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ListError(f"{target}: not a readable TOML file ({str(exc).splitlines()[0]})") from None
    scenes = data.get("scenes")
    if not isinstance(scenes, list) or not scenes or not all(isinstance(s, str) for s in scenes):
        raise ListError(f'{target}: needs scenes = ["a.toml", ...] (a non-empty list of scene files)')
    extra = sorted(set(data) - {"scenes"})
    if extra:
        raise ListError(f"{target}: unknown key {extra[0]!r} (only scenes)")
    out = []
    for s in scenes:
        q = Path(s) if os.path.isabs(s) else p.parent / s
        if not q.is_file():
            raise ListError(f"{target}: scene file {s} does not exist")
        out.append(q)
    return out


def _inputs(parser, scene: Path, argv_tail: list[str]):
    """(mesh, material, params, unit_mm) of ``translume bake SCENE`` with the shared flags."""
    from translume.app.cli.common import material_from, params_from
    from translume.app.scene_file import apply_scene

    argv = ["bake", str(scene), *argv_tail]
    ns = parser.parse_args(argv)
    apply_scene(parser, ns, argv)
    return ns.mesh, material_from(ns), params_from(ns), ns.unit_mm


def bake_many(target: str, store, *, dask: str | None = None, memory_limit: int | None = None,
              jobs: int = 2, force: bool = False, argv_tail: list[str] | None = None, report=print) -> list[dict]:
    """Bake every scene of ``target``; ``report(row)`` is called as each one ends. Returns the rows."""
    from translume.app.cli import build_parser
    from translume.bake.pipeline import bake

    scenes = scene_paths(target)
    parser = build_parser()
    inputs = [(s, *_inputs(parser, s, argv_tail or [])) for s in scenes]  # every scene checked before any work
    runner = None
    if dask:
        from translume.bake.distributed import connect

        runner = connect(dask, memory_limit)
    rows: list[dict] = []

    def one(item):
        scene, mesh, material, params, unit_mm = item
        t0 = time.perf_counter()
        try:
            res = bake(mesh, material, params, unit_mm=unit_mm, store=store, force=force,
                       memory_limit=memory_limit, runner=runner)
        except TranslumeError as exc:
            row = {"scene": str(scene), "mesh": mesh, "material": material.name, "ok": False,
                   "error": str(exc).splitlines()[0], "seconds": round(time.perf_counter() - t0, 3)}
        else:
            row = {"scene": str(scene), "mesh": mesh, "material": material.name, "ok": True,
                   "cache_hit": res.cache_hit, "seconds": round(res.seconds, 3), "vertices": res.vertices,
                   "bytes": res.bytes, "cache_path": res.cache_path}
        with output_lock():  # not into another job's capture of a mesh reader's output
            report(row)
        return row

    try:
        if runner is None or jobs <= 1:
            rows = [one(i) for i in inputs]
        else:
            with ThreadPoolExecutor(max_workers=jobs) as pool:
                rows = list(pool.map(one, inputs))
    finally:
        if runner is not None:
            runner.close()
    return rows
