"""``translume bench``: the benchmarks whose figures go into docs/BENCHMARKS.md and
docs/ACCURACY.md (``bench bake|relight|quality|accuracy|scale``; the work: ``app.bench``,
``app.bench_relight``, ``app.bench_quality``, ``app.bench_accuracy``, ``app.bench_scale``)."""

from __future__ import annotations

from translume.app.cli.common import (add_command, bake_parent, json_flag, material_from, material_parent,
                                      params_from, progress_parent)


def register(sub) -> None:
    be = sub.add_parser("bench", help="benchmarks (figures for docs/BENCHMARKS.md)")
    bsub = be.add_subparsers(dest="bench", metavar="WHAT")
    bsub.required = True
    _bake(bsub)
    _relight(bsub)
    _quality(bsub)
    _accuracy(bsub)
    _scale(bsub)


def _bake(bsub) -> None:
    p = add_command(bsub, "bake", _run_bake, help="time a bake from an empty cache, stage by stage",
                    parents=[material_parent(), bake_parent(), progress_parent()])
    p.add_argument("mesh")
    json_flag(p)


def _run_bake(ns) -> int:
    from translume.app.bench import bench_bake

    return bench_bake(ns, material_from(ns), params_from(ns))


def _relight(bsub) -> None:
    p = add_command(bsub, "relight", _run_relight, help="time lighting and view changes of the relight engine",
                    parents=[material_parent(), bake_parent()])
    p.add_argument("mesh")
    p.add_argument("--env", default="park", help="environment")
    p.add_argument("--light-terms", type=int, default=256)
    p.add_argument("--weighted", action="store_true")
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--reference", type=int, default=1000, metavar="N",
                   help="vertices for the compression error against the untruncated transport (0 skips it)")
    p.add_argument("--layout", choices=("compact", "blocks"), default=None,
                   help="run-time layout of the transport (default: the engine's)")
    p.add_argument("--compare-layout", action="store_true",
                   help="time the compact and the previous (blocks) layout alternately in this run")
    p.add_argument("--viewer-loop", action="store_true",
                   help="drive the viewer's relight worker through a drag and a release (no window)")
    p.add_argument("--viewer-steps", type=int, default=40, metavar="N", help="drag steps of --viewer-loop")
    p.add_argument("--json", action="store_true")


def _run_relight(ns) -> int:
    from translume.app.bench_relight import cmd_bench_relight

    return cmd_bench_relight(ns)


def _quality(bsub) -> None:
    from translume.app.bench_quality import COMPONENTS, DEFAULT_LIGHTS, DEFAULT_MATERIALS, DEFAULT_MESHES
    from translume.app.render_cmd import RENDER_LIGHT_TERMS

    p = add_command(bsub, "quality", _run_quality,
                    help="per-vertex error of every component against exact references", parents=[bake_parent()])
    p.add_argument("--meshes", default=",".join(DEFAULT_MESHES), help="comma-separated meshes")
    p.add_argument("--materials", default=",".join(DEFAULT_MATERIALS), help="comma-separated material presets")
    p.add_argument("--lights", default=",".join(DEFAULT_LIGHTS),
                   help="comma-separated environments, ENV or ENV@DEGREES (rotation about +Y)")
    p.add_argument("--components", default=",".join(COMPONENTS))
    p.add_argument("--light-terms", type=int, default=RENDER_LIGHT_TERMS,
                   help="lighting coefficients kept, as translume render keeps them (256 is the viewer's)")
    p.add_argument("--plain", action="store_true",
                   help="engine without key lights and without the non-negative projection (the paper's path)")
    p.add_argument("--key-visibility", choices=("traced", "table"), default="traced",
                   help="the key lights: traced (a ray per vertex and sample, the sun's multiple scattering "
                        "exact, as translume render) or table (the bake's 16x16 table and the wavelets, as the "
                        "viewer's drags)")
    p.add_argument("--json", action="store_true")


def _run_quality(ns) -> int:
    from translume.app.bench_quality import cmd_bench_quality

    return cmd_bench_quality(ns)


def _accuracy(bsub) -> None:
    from translume.app.bench_accuracy import PROFILES

    p = add_command(bsub, "accuracy", _run_accuracy,
                    help="profiles against the Mitsuba path-traced reference (docs/ACCURACY.md)")
    p.add_argument("--scenes", default=None,
                   help="comma list of scene numbers (1-based, see docs/ACCURACY.md); default all")
    p.add_argument("--profiles", default=",".join(PROFILES), help="comma list of profiles")
    p.add_argument("--size", nargs=2, type=int, default=(128, 96), metavar=("W", "H"), help="image size")
    p.add_argument("--spp", type=int, default=128, help="reference samples per pixel per seed (eta = 1)")
    p.add_argument("--spp-dielectric", type=int, default=192, help="reference spp per seed where eta != 1")
    p.add_argument("--cache-dir", default=None, help="transport cache")
    p.add_argument("--json", action="store_true", help="one JSON object per scene on stdout")


def _run_accuracy(ns) -> int:
    from translume.app.bench_accuracy import cmd_bench_accuracy

    return cmd_bench_accuracy(ns)


def _scale(bsub) -> None:
    from translume.app.bench_scale import DEFAULT_SIZES

    p = add_command(bsub, "scale", _run_scale,
                    help="bake time and peak memory against the vertex count (generated tori), single process "
                         "and on a local Dask cluster; growth exponents and a cost model for N machines")
    p.add_argument("--sizes", default=",".join(str(n) for n in DEFAULT_SIZES), help="comma list of vertex counts")
    p.add_argument("--material", default="skin1", help="material preset")
    p.add_argument("--dask", default="local:2", help="the cluster to compare with ('none': single process only)")
    p.add_argument("--memory-limit", default=None, metavar="SIZE", help="passed to every bake")
    p.add_argument("--max-samples", type=int, default=40000, help="passed to every bake")
    p.add_argument("--pairs", type=int, default=1, metavar="N",
                   help="bakes per size and mode, alternated (single, cluster, cluster, single, ...); the "
                        "cluster's ratio is the median of the pairs' ratios")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")


def _run_scale(ns) -> int:
    import json

    from translume.app.bench_scale import bench_scale

    try:
        sizes = [int(x) for x in ns.sizes.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"--sizes must be a comma list of vertex counts, got {ns.sizes!r}") from None
    if not sizes or min(sizes) < 100:
        raise ValueError("--sizes needs vertex counts of at least 100")
    dask = None if ns.dask in ("", "none") else ns.dask
    import sys

    def log(line: str) -> None:  # progress lines: stdout, or stderr under --json
        if not getattr(ns, "quiet", False):
            print(line, file=sys.stderr if ns.json else sys.stdout, flush=True)

    out = bench_scale(sizes, ns.material, dask, ns.memory_limit, ns.max_samples, log=log, pairs=ns.pairs)
    if ns.json:
        print(json.dumps(out))
    else:
        for k in ("time_exponent", "memory_exponent", "dask_over_single"):
            if k in out:
                print(f"{k}: {out[k]}")
        for row in out.get("cost_model", {}).get("machines", []):
            print(f"cost model: {row['machines']:>3} machines {row['seconds']:8.1f} s "
                  f"(parallel {row['parallel_s']} s, serial {row['serial_s']} s, transfer {row['transfer_s']} s)")
    return 0
