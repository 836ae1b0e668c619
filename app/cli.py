"""The ``translume`` command line: argument parsing only; the work is in library functions.

Every user-facing failure is one line on stderr and a non-zero exit code:
2 for bad arguments or input, 3 for a missing backend, 1 for anything unexpected.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings


def _add_material_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("material")
    g.add_argument("--material", default=None, help="preset name (see `translume materials`); default marble")
    g.add_argument("--sigma-s", nargs=3, type=float, metavar=("R", "G", "B"),
                   help="reduced scattering coefficient sigma_s' per channel (mm^-1)")
    g.add_argument("--sigma-a", nargs=3, type=float, metavar=("R", "G", "B"),
                   help="absorption coefficient per channel (mm^-1)")
    g.add_argument("--eta", type=float, default=None, help="relative index of refraction")
    g.add_argument("--g", type=float, default=None, help="Henyey-Greenstein mean cosine")
    g.add_argument("--unit-mm", type=float, default=None, help="one mesh unit is this many mm (default 1)")


def _add_bake_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("bake")
    g.add_argument("--terms", type=int, default=128, help="wavelet coefficients kept per vector (default 128)")
    g.add_argument("--wavelet", default="cdf53", choices=("cdf53", "haar"),
                   help="multiple-scattering transport basis: cdf53 (LeGall 5/3, default) or haar (the paper's)")
    g.add_argument("--bits", type=int, default=8, choices=(6, 7, 8), help="quantisation bits (default 8)")
    g.add_argument("--epsilon", type=float, default=None, help="hierarchy solid-angle criterion (sr)")
    g.add_argument("--profile", default="dipole", help="diffusion profile: dipole, better-dipole, burley")
    g.add_argument("--resolution", type=int, default=32, help="cube face resolution (default 32)")
    g.add_argument("--spacing", type=float, default=None, help="sample spacing in mm (default: smallest mean free path)")
    g.add_argument("--max-samples", type=int, default=None, help="cap on the number of surface samples")
    g.add_argument("--visibility", default="auto", choices=("auto", "gl", "embree"), help="visibility backend")
    g.add_argument("--no-shadows", action="store_true", help="bake unshadowed transport (V = 1)")
    g.add_argument("--allocation", default="adaptive", choices=("adaptive", "fixed"),
                   help="per-vertex truncation: adaptive (--terms on average, default) or fixed (--terms each)")
    g.add_argument("--no-single", action="store_true", help="skip single scattering and the no-scattering baseline")
    g.add_argument("--phase-terms", type=int, default=9,
                   help="K, separable phase-function terms (default 9: complete degrees 0-2; 6 splits a group)")
    g.add_argument("--single-samples", type=int, default=8, help="N, depth samples per vertex for single scattering (default 8)")
    g.add_argument("--single-terms", type=int, default=32, help="Haar coefficients kept per vertex for single scattering (default 32)")
    g.add_argument("--dither", action="store_true",
                   help="dither the quantiser's rounding (the paper's choice; off by default, adds noise)")
    g.add_argument("--seed", type=int, default=0, help="dither seed (with --dither)")
    g.add_argument("--cache-dir", default=None, help="cache location (default: the user cache directory)")
    g.add_argument("--force", action="store_true", help="rebuild every stage even if cached")


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line on stderr (exit 2), pointing at --help."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="translume", description="Interactive relighting of translucent objects (PRT + dipole BSSRDF)")
    ap.add_argument("--version", action="version", version=f"translume {__import__('app').__version__}")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    b = sub.add_parser("bake", help="bake (or fetch from the cache) the transport of a mesh")
    b.add_argument("mesh", help="bundled name (teapot, teapot-small, bunny) or a mesh file")
    _add_material_args(b)
    _add_bake_args(b)
    b.add_argument("--json", action="store_true", help="print one JSON object on stdout")

    sub.add_parser("materials", help="list material presets")
    sub.add_parser("envs", help="list bundled environment maps")
    sub.add_parser("meshes", help="list bundled meshes")

    c = sub.add_parser("cache", help="inspect or clear the transport cache")
    c.add_argument("action", choices=("list", "verify", "clear"))
    c.add_argument("--cache-dir", default=None)
    c.add_argument("--stage", default=None, help="only this stage (clear)")
    c.add_argument("--verbose", action="store_true", help="list the arrays of every entry")
    c.add_argument("--json", action="store_true")

    from app import demo

    demo.add_parser(sub)

    from app import gui as _gui

    _gui.add_parser(sub, _add_material_args, _add_bake_args)

    be = sub.add_parser("bench", help="benchmarks (figures for docs/BENCHMARKS.md)")
    bsub = be.add_subparsers(dest="bench", metavar="WHAT")
    bsub.required = True
    bb = bsub.add_parser("bake", help="time a bake from an empty cache, stage by stage")
    bb.add_argument("mesh")
    _add_material_args(bb)
    _add_bake_args(bb)
    bb.add_argument("--json", action="store_true")
    from app import bench_relight, render_cmd

    render_cmd.add_parser(sub)
    from app import doctor

    doctor.add_parser(sub)
    COMMANDS.setdefault("doctor", doctor.cmd_doctor)
    bench_relight.add_parser(bsub)
    from app import bench_quality

    bench_quality.add_parser(bsub)
    return ap


def material_from(ns: argparse.Namespace):
    from assets.materials import material_from_args

    name = ns.material
    if name is None and ns.sigma_s is None and ns.sigma_a is None:
        name = "marble"
    return material_from_args(name, ns.sigma_s, ns.sigma_a, ns.eta, ns.g)


def params_from(ns: argparse.Namespace):
    from bake.pipeline import BakeParams

    kw = dict(resolution=ns.resolution, wavelet=getattr(ns, "wavelet", "cdf53"), terms=ns.terms, bits=ns.bits, profile=ns.profile,
              spacing_mm=ns.spacing, shadows=not ns.no_shadows, dither=ns.dither, seed=ns.seed,
              visibility=ns.visibility,
              single=not ns.no_single, phase_terms=ns.phase_terms, single_samples=ns.single_samples,
              single_terms=ns.single_terms, allocation=getattr(ns, "allocation", "adaptive"))
    if ns.epsilon is not None:
        kw["epsilon"] = ns.epsilon
    if ns.max_samples is not None:
        kw["max_samples"] = ns.max_samples
    return BakeParams(**kw)


def cmd_bake(ns: argparse.Namespace) -> int:
    from app.progress import TerminalProgress
    from bake.pipeline import bake
    from cache.store import CacheStore

    material = material_from(ns)
    params = params_from(ns)
    store = CacheStore(ns.cache_dir)
    progress = TerminalProgress()
    res = bake(ns.mesh, material, params, unit_mm=ns.unit_mm, store=store, force=ns.force, progress=progress)
    if ns.json:
        print(json.dumps(res.report()))
    else:
        state = "cache hit" if res.cache_hit else "baked"
        print(f"{state}: {ns.mesh} in {material.name}, {res.vertices} vertices, {res.samples} samples, "
              f"{res.bytes / 1e6:.1f} MB, {res.seconds:.2f} s\n{res.cache_path}")
    return 0


def cmd_materials(ns: argparse.Namespace) -> int:
    from assets.materials import PRESETS

    print(f"{'name':<13} {'sigma_s_prime (mm^-1)':<24} {'sigma_a (mm^-1)':<26} eta   g")
    for name, m in PRESETS.items():
        ss = " ".join(f"{x:.4g}" for x in m.sigma_s_prime)
        sa = " ".join(f"{x:.4g}" for x in m.sigma_a)
        print(f"{name:<13} {ss:<24} {sa:<26} {m.eta:<5.3g} {m.g:.3g}")
    return 0


def cmd_envs(ns: argparse.Namespace) -> int:
    from assets.envmaps import list_environments

    for item in list_environments():
        print(item if isinstance(item, str) else f"{item[0]:<14} {item[1]}")
    return 0


def cmd_meshes(ns: argparse.Namespace) -> int:
    from assets.meshes import BUNDLED_MESHES

    for name, asset in BUNDLED_MESHES.items():
        print(f"{name:<14} {asset.description}")
    return 0


def cmd_cache(ns: argparse.Namespace) -> int:
    from cache.store import CacheStore

    store = CacheStore(ns.cache_dir)
    if ns.action == "clear":
        n = store.clear(ns.stage)
        print(f"removed {n} cache entries from {store.root}")
        return 0
    if ns.action == "list":
        infos = store.list()
        if ns.json:
            print(json.dumps([{"stage": i.stage, "key": i.key, "path": str(i.path), "bytes": i.nbytes}
                              for i in infos]))
            return 0
        total = 0
        width = max([12] + [len(i.stage) for i in infos])
        for i in infos:
            total += i.nbytes
            print(f"{i.stage:<{width}} {i.key[:16]}  {i.nbytes / 1e6:9.2f} MB  {i.path}")
            if ns.verbose:
                for a in i.arrays:
                    print(f"    {a.name:<16} {a.dtype:<8} {str(tuple(a.shape)):<16} {a.encoding:<5} "
                          f"{a.stored_nbytes / 1e6:8.2f} MB")
        print(f"{len(infos)} entries, {total / 1e6:.2f} MB in {store.root}")
        return 0
    bad = 0
    for info, ok, reason in store.verify():
        if not ok:
            bad += 1
        print(f"{'ok  ' if ok else 'BAD '} {getattr(info, 'path', info)}{'' if ok else ': ' + reason}")
    print(f"{bad} damaged entries" if bad else "all entries verified")
    return 1 if bad else 0


def cmd_bench(ns: argparse.Namespace) -> int:
    from app.bench import bench_bake

    if ns.bench == "bake":
        return bench_bake(ns, material_from(ns), params_from(ns))
    if ns.bench == "relight":
        from app.bench_relight import cmd_bench_relight

        return cmd_bench_relight(ns)
    if ns.bench == "quality":
        from app.bench_quality import cmd_bench_quality

        return cmd_bench_quality(ns)
    return 2


def cmd_demo(ns: argparse.Namespace) -> int:
    from app.demo import run

    return run(ns)


COMMANDS = {"demo": cmd_demo, "bake": cmd_bake, "materials": cmd_materials, "envs": cmd_envs, "meshes": cmd_meshes,
            "cache": cmd_cache, "bench": cmd_bench}
COMMANDS["render"] = lambda ns: __import__("app.render_cmd", fromlist=["cmd_render"]).cmd_render(ns)
COMMANDS["view"] = lambda ns: __import__("app.gui", fromlist=["run"]).run(ns)


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else exc.__class__.__name__


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    ns = parser.parse_args(argv)

    def show_warning(message, category, filename, lineno, file=None, line=None):
        print(f"translume: warning: {_one_line(message) if isinstance(message, Warning) else message}",
              file=sys.stderr)

    warnings.showwarning = show_warning
    from bake.errors import BackendError, TranslumeError

    try:
        return COMMANDS[ns.command](ns)
    except BackendError as exc:
        print(f"translume: error: {_one_line(exc)}", file=sys.stderr)
        return 3
    except (TranslumeError, ValueError, OSError) as exc:
        print(f"translume: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("translume: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # a bug: still one line, but say so
        print(f"translume: internal error: {exc.__class__.__name__}: {_one_line(exc)} "
              "(set TRANSLUME_DEBUG=1 for a traceback)", file=sys.stderr)
        import os

        if os.environ.get("TRANSLUME_DEBUG"):
            raise
        return 1


if __name__ == "__main__":
    sys.exit(main())
