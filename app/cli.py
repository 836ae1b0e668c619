"""The ``translume`` command line: argument parsing only; the work is in library functions.

Every user-facing failure is one line on stderr and a non-zero exit code. Exit codes
(also in the README):

* 0  success;
* 1  a check did not pass (``cache verify`` found damaged entries, ``doctor`` found
  something ``render`` or ``view`` needs missing), or an unexpected internal error;
* 2  bad arguments or input (usage errors, unreadable meshes or maps, bad scene files);
* 3  a missing backend (no EGL context, no ray caster);
* 130  interrupted (Ctrl-C); 141  stdout closed early (``translume cache list | head``),
  silently, as a program killed by SIGPIPE.

Every command takes ``-q/--quiet`` (only errors and the data asked for) and
``-v/--verbose``; commands that bake take ``--progress auto|bar|lines|none``
(``app.progress``); ``bake``, ``render`` and ``view`` take a scene file in place of the
mesh and ``--save-scene`` (``app.scene_file``). ``--help`` shows every default.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import warnings

from translume import __version__

#: Exit status when stdout is closed early (as a process killed by SIGPIPE: 128 + 13).
EXIT_BROKEN_PIPE = 141


def cache_stages() -> tuple[str, ...]:
    """The stages ``cache clear --stage`` accepts: the bake's (every ``*_STAGE`` of bake.pipeline)."""
    from translume.bake import pipeline

    return tuple(sorted({v for k, v in vars(pipeline).items() if k.endswith("_STAGE") and isinstance(v, str)}))


def _add_material_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("material")
    g.add_argument("--material", default=None, help="preset name (see `translume materials`; default: marble, "
                   "or custom with --sigma-s/--sigma-a)")
    g.add_argument("--sigma-s", nargs=3, type=float, metavar=("R", "G", "B"),
                   help="reduced scattering coefficient sigma_s' per channel (mm^-1)")
    g.add_argument("--sigma-a", nargs=3, type=float, metavar=("R", "G", "B"),
                   help="absorption coefficient per channel (mm^-1)")
    g.add_argument("--eta", type=float, default=None, help="relative index of refraction (default: the preset's)")
    g.add_argument("--g", type=float, default=None, help="Henyey-Greenstein mean cosine (default: the preset's)")
    g.add_argument("--unit-mm", type=float, default=None,
                   help="one mesh unit is this many mm (default: 1; bundled meshes are in mm)")


def _add_bake_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("bake")
    from translume.bake.pipeline import BakeParams

    g.add_argument("--terms", type=int, default=128, help="wavelet coefficients kept per vector")
    g.add_argument("--wavelet", default="cdf53", choices=("cdf53", "haar"),
                   help="multiple-scattering transport basis: cdf53 (LeGall 5/3) or haar (the paper's)")
    g.add_argument("--bits", type=int, default=8, choices=(6, 7, 8), help="quantisation bits")
    g.add_argument("--epsilon", type=float, default=None,
                   help=f"hierarchy solid-angle criterion (sr; default: {BakeParams.epsilon})")
    g.add_argument("--profile", default="dipole",
                   help="diffusion profile: dipole (the paper's), better-dipole, burley, thin-dipole, "
                        "thin-better-dipole (two-plane transport through thin parts, first order counted once; "
                        "docs/ACCURACY.md compares them with path tracing)")
    g.add_argument("--resolution", type=int, default=32, help="cube face resolution")
    g.add_argument("--spacing", type=float, default=None, help="sample spacing in mm (default: smallest mean free path)")
    g.add_argument("--max-samples", type=int, default=None,
                   help=f"cap on the number of surface samples (default: {BakeParams.max_samples})")
    g.add_argument("--visibility", default="auto", choices=("auto", "gl", "embree"),
                   help="visibility backend (auto: Embree when available, else GL)")
    g.add_argument("--no-shadows", action="store_true", help="bake unshadowed transport (V = 1)")
    g.add_argument("--allocation", default="adaptive", choices=("adaptive", "fixed"),
                   help="per-vertex truncation: adaptive (--terms on average) or fixed (--terms each)")
    g.add_argument("--no-single", action="store_true", help="skip single scattering and the no-scattering baseline")
    g.add_argument("--phase-terms", type=int, default=9,
                   help="K, separable phase-function terms (9: complete degrees 0-2; 6 splits a group)")
    g.add_argument("--single-samples", type=int, default=8, help="N, depth samples per vertex for single scattering")
    g.add_argument("--single-terms", type=int, default=32, help="Haar coefficients kept per vertex for single scattering")
    g.add_argument("--dither", action="store_true",
                   help="dither the quantiser's rounding (the paper's choice; off by default, adds noise)")
    g.add_argument("--seed", type=int, default=0, help="dither seed (with --dither)")
    g.add_argument("--cache-dir", default=None,
                   help="cache location (default: $TRANSLUME_CACHE_DIR, else the user cache directory)")
    g.add_argument("--force", action="store_true", help="rebuild every stage even if cached")


def add_progress_arg(p: argparse.ArgumentParser) -> None:
    """``--progress`` on a command that bakes on the terminal."""
    from translume.app.console import PROGRESS_MODES

    p.add_argument("--progress", default="auto", choices=PROGRESS_MODES,
                   help="bake progress on stderr: a bar, one line per stage with its time, or none "
                        "(auto: a bar on a terminal, lines otherwise)")


def _format_default(value) -> str:
    if isinstance(value, (list, tuple)):
        return " ".join(str(v) for v in value)
    return str(value)


class _DefaultsFormatter(argparse.HelpFormatter):
    """Appends ``(default: X)`` to every option whose default says something: not None,
    not a switch's False, and not already in the help text."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if (default is None or default is False or default is argparse.SUPPRESS or "%(default)" in text
                or action.nargs == 0 or not action.option_strings or text == argparse.SUPPRESS):
            return text
        shown = _format_default(default).replace("%", "%%")
        return f"{text} (default: {shown})" if text else f"default: {shown}"


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line on stderr (exit 2), pointing at --help;
    every ``--help`` shows the defaults (``_DefaultsFormatter``)."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", _DefaultsFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _add_common_args(parser: argparse.ArgumentParser) -> None:
    """``-q/--quiet`` and ``-v/--verbose`` on every (sub)command that has no subcommands."""
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    for action in subs:
        for sub in action.choices.values():
            _add_common_args(sub)
    if subs:
        return
    dests = {a.dest for a in parser._actions}
    g = parser.add_argument_group("output")
    if "quiet" not in dests:
        g.add_argument("-q", "--quiet", action="store_true",
                       help="print only errors and the data asked for (no progress, warnings or summaries)")
    if "verbose" not in dests:
        g.add_argument("-v", "--verbose", action="count", default=0,
                       help="more detail (stage starts and reuse; cache list: the arrays of every entry)")


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="translume", description="Interactive relighting of translucent objects (PRT + dipole BSSRDF)")
    ap.add_argument("--version", action="version", version=f"translume {__version__}")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    b = sub.add_parser("bake", help="bake (or fetch from the cache) the transport of a mesh")
    from translume.app.scene_file import add_scene_args

    b.add_argument("mesh", help="bundled name (teapot, teapot-small, bunny), a mesh file, or a scene file "
                                "(.toml; flags override it)")
    _add_material_args(b)
    _add_bake_args(b)
    add_progress_arg(b)
    add_scene_args(b)
    b.add_argument("--json", action="store_true", help="print one JSON object on stdout (keys: README)")

    for name, what in (("materials", "material presets"), ("envs", "bundled environment maps"),
                       ("meshes", "bundled meshes")):
        lp = sub.add_parser(name, help=f"list {what}")
        lp.add_argument("--json", action="store_true", help="print one JSON array on stdout")

    c = sub.add_parser("cache", help="inspect or clear the transport cache")
    c.add_argument("action", choices=("list", "verify", "clear"))
    c.add_argument("--cache-dir", default=None,
                   help="cache location (default: $TRANSLUME_CACHE_DIR, else the user cache directory)")
    c.add_argument("--stage", default=None, help="clear only this stage (one of the bake's: "
                                                 f"{', '.join(cache_stages())})")
    c.add_argument("--dry-run", action="store_true", help="clear: list what would be removed, remove nothing")
    c.add_argument("--json", action="store_true", help="print one JSON value on stdout")

    from translume.app import demo

    demo.add_parser(sub)

    from translume.app import gui as _gui

    _gui.add_parser(sub, _add_material_args, _add_bake_args)

    be = sub.add_parser("bench", help="benchmarks (figures for docs/BENCHMARKS.md)")
    bsub = be.add_subparsers(dest="bench", metavar="WHAT")
    bsub.required = True
    bb = bsub.add_parser("bake", help="time a bake from an empty cache, stage by stage")
    bb.add_argument("mesh")
    _add_material_args(bb)
    _add_bake_args(bb)
    add_progress_arg(bb)
    bb.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    from translume.app import bench_relight, render_cmd

    render_cmd.add_parser(sub)
    from translume.app import doctor

    doctor.add_parser(sub)
    COMMANDS.setdefault("doctor", doctor.cmd_doctor)
    bench_relight.add_parser(bsub)
    from translume.app import bench_quality

    bench_quality.add_parser(bsub)
    from translume.app import bench_accuracy

    bench_accuracy.add_parser(bsub)
    from translume.app import compare, reference

    reference.add_parser(sub)
    compare.add_parser(sub)
    _add_common_args(ap)
    return ap


def material_from(ns: argparse.Namespace):
    from translume.assets.materials import material_from_args

    name = ns.material
    if name is None and ns.sigma_s is None and ns.sigma_a is None:
        name = "marble"
    return material_from_args(name, ns.sigma_s, ns.sigma_a, ns.eta, ns.g)


def params_from(ns: argparse.Namespace):
    from translume.bake.pipeline import BakeParams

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


def progress_from(ns: argparse.Namespace):
    """The bake progress reporter for ``--progress``, ``--quiet`` and ``--verbose``."""
    from translume.app.console import make_progress

    return make_progress(getattr(ns, "progress", "auto"), quiet=bool(getattr(ns, "quiet", False)),
                         verbose=int(getattr(ns, "verbose", 0) or 0))


def store_from(ns: argparse.Namespace, root: str | None = None):
    """The cache of ``--cache-dir``, with its warnings and lock-wait notice on stderr
    (silenced by ``--quiet``)."""
    from translume.app.console import LockWaitNotice
    from translume.cache.store import CacheStore

    quiet = bool(getattr(ns, "quiet", False))

    def warn(msg: str) -> None:
        if not quiet:
            print(f"translume: warning: {msg}", file=sys.stderr, flush=True)

    return CacheStore(getattr(ns, "cache_dir", None) if root is None else root, on_warning=warn,
                      on_lock_wait=LockWaitNotice(quiet=quiet))


def say(ns: argparse.Namespace, text: str) -> None:
    """An informational line on stdout (a summary), unless ``--quiet``."""
    if not getattr(ns, "quiet", False):
        print(text)


def cmd_bake(ns: argparse.Namespace) -> int:
    from translume.bake.pipeline import bake

    material = material_from(ns)
    params = params_from(ns)
    store = store_from(ns)
    res = bake(ns.mesh, material, params, unit_mm=ns.unit_mm, store=store, force=ns.force,
               progress=progress_from(ns))
    if ns.json:
        print(json.dumps(res.report()))
    else:
        state = "cache hit" if res.cache_hit else "baked"
        size = " x ".join(f"{x:.4g}" for x in res.size_mm)
        say(ns, f"{state}: {ns.mesh} in {material.name}, {size} mm, {res.vertices} vertices, {res.samples} samples, "
                f"{res.bytes / 1e6:.1f} MB, {res.seconds:.2f} s\n{res.cache_path}")
    return 0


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


def cmd_meshes(ns: argparse.Namespace) -> int:
    from translume.assets.meshes import BUNDLED_MESHES

    if ns.json:
        print(json.dumps([{"name": name, "description": a.description, "size": a.size, "unit_mm": a.unit_mm}
                          for name, a in BUNDLED_MESHES.items()]))
        return 0
    for name, asset in BUNDLED_MESHES.items():
        print(f"{name:<14} {asset.description}")
    return 0


def describe_entry(meta: dict) -> dict:
    """Mesh, material, profile and vertex count of a cache entry: its header's
    ``description`` (bake version 7 and later), else what older meta fields say."""
    d = meta.get("description")
    out = dict(d) if isinstance(d, dict) else {}
    mat = meta.get("material")
    params = meta.get("params") if isinstance(meta.get("params"), dict) else {}
    out.setdefault("mesh", meta.get("mesh"))
    out.setdefault("unit_mm", meta.get("unit_mm"))
    out.setdefault("material", mat.get("name") if isinstance(mat, dict) else None)
    out.setdefault("profile", params.get("profile"))
    out.setdefault("vertices", meta.get("vertices"))
    return {k: out.get(k) for k in ("mesh", "unit_mm", "material", "profile", "vertices")}


def _date(created: float) -> str:
    import time

    return time.strftime("%Y-%m-%d %H:%M", time.localtime(created)) if created else "-"


def _cache_list(ns, store) -> int:
    import time

    infos = store.list()
    rows = []
    for i in infos:
        d = describe_entry(i.meta)
        rows.append({"stage": i.stage, "key": i.key, "path": str(i.path), "bytes": i.nbytes,
                     "created": time.strftime("%Y-%m-%dT%H:%M:%S%z", time.localtime(i.created)) if i.created else None,
                     **d})
    if ns.json:
        print(json.dumps(rows))
        return 0

    def cell(v) -> str:
        return "-" if v is None else str(v)

    cols = ("stage", "key", "mesh", "material", "profile", "vertices", "date", "size")
    table = [(r["stage"], r["key"][:12], cell(r["mesh"]), cell(r["material"]), cell(r["profile"]),
              cell(r["vertices"]), _date(i.created), f"{r['bytes'] / 1e6:.2f} MB") for r, i in zip(rows, infos)]
    widths = [max([len(c)] + [len(t[k]) for t in table]) for k, c in enumerate(cols)]
    print("  ".join(c.ljust(w) for c, w in zip(cols, widths)).rstrip())
    for t, i in zip(table, infos):
        print("  ".join(v.rjust(w) if k in (5, 7) else v.ljust(w) for k, (v, w) in enumerate(zip(t, widths))).rstrip())
        if ns.verbose:
            print(f"    {i.path}")
            for a in i.arrays:
                print(f"    {a.name:<16} {a.dtype:<8} {str(tuple(a.shape)):<16} {a.encoding:<5} "
                      f"{a.stored_nbytes / 1e6:8.2f} MB")
    say(ns, f"{len(infos)} entries, {sum(i.nbytes for i in infos) / 1e6:.2f} MB in {store.root}")
    return 0


def _cache_clear(ns, store) -> int:
    if ns.dry_run:
        found = store.entry_paths(ns.stage)
        if ns.json:
            print(json.dumps({"dry_run": True, "removed": 0, "would_remove": len(found), "root": str(store.root),
                              "stage": ns.stage,
                              "entries": [{"stage": st, "key": k, "path": str(p)} for st, k, p in found]}))
            return 0
        for st, key, path in found:
            print(f"would remove {st:<17} {key[:12]}  {path}")
        say(ns, f"{len(found)} cache entries would be removed from {store.root} (dry run: nothing removed)")
        return 0
    n = store.clear(ns.stage)
    if ns.json:
        print(json.dumps({"dry_run": False, "removed": n, "root": str(store.root), "stage": ns.stage}))
    else:
        say(ns, f"removed {n} cache entries from {store.root}")
    return 0


def _cache_verify(ns, store) -> int:
    results = store.verify()
    bad = sum(1 for _, ok, _ in results if not ok)
    if ns.json:
        entries = []
        for info, ok, reason in results:
            path = getattr(info, "path", info)
            entries.append({"path": str(path), "stage": getattr(info, "stage", None), "key": getattr(info, "key", None),
                            "ok": ok, "reason": None if ok else reason})
        print(json.dumps({"ok": bad == 0, "entries": len(results), "damaged": bad, "root": str(store.root),
                          "results": entries}))
        return 1 if bad else 0
    for info, ok, reason in results:
        if ok and ns.quiet:
            continue
        print(f"{'ok  ' if ok else 'BAD '} {getattr(info, 'path', info)}{'' if ok else ': ' + reason}")
    if bad:
        print(f"{bad} damaged entries")
    else:
        say(ns, "all entries verified")
    return 1 if bad else 0


def cmd_cache(ns: argparse.Namespace) -> int:
    if ns.dry_run and ns.action != "clear":
        raise ValueError("--dry-run only goes with `cache clear`")
    if ns.stage is not None and ns.action != "clear":
        raise ValueError("--stage only goes with `cache clear`")
    if ns.stage is not None and ns.stage not in cache_stages():
        raise ValueError(f"unknown cache stage {ns.stage!r} for --stage; choose from {', '.join(cache_stages())}")
    store = store_from(ns)
    if ns.action == "clear":
        return _cache_clear(ns, store)
    if ns.action == "list":
        return _cache_list(ns, store)
    return _cache_verify(ns, store)


def cmd_bench(ns: argparse.Namespace) -> int:
    from translume.app.bench import bench_bake

    if ns.bench == "bake":
        return bench_bake(ns, material_from(ns), params_from(ns))
    if ns.bench == "relight":
        from translume.app.bench_relight import cmd_bench_relight

        return cmd_bench_relight(ns)
    if ns.bench == "quality":
        from translume.app.bench_quality import cmd_bench_quality

        return cmd_bench_quality(ns)
    if ns.bench == "accuracy":
        from translume.app.bench_accuracy import cmd_bench_accuracy

        return cmd_bench_accuracy(ns)
    return 2


def cmd_demo(ns: argparse.Namespace) -> int:
    from translume.app.demo import run

    return run(ns)


COMMANDS = {"demo": cmd_demo, "bake": cmd_bake, "materials": cmd_materials, "envs": cmd_envs, "meshes": cmd_meshes,
            "cache": cmd_cache, "bench": cmd_bench}
COMMANDS["render"] = lambda ns: __import__("translume.app.render_cmd", fromlist=["cmd_render"]).cmd_render(ns)
COMMANDS["view"] = lambda ns: __import__("translume.app.gui", fromlist=["run"]).run(ns)
COMMANDS["reference"] = lambda ns: __import__("translume.app.reference", fromlist=["cmd_reference"]).cmd_reference(ns)
COMMANDS["compare"] = lambda ns: __import__("translume.app.compare", fromlist=["cmd_compare"]).cmd_compare(ns)


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else exc.__class__.__name__


def _stdout_closed() -> int:
    """stdout went away (``| head``): point it at /dev/null so the exit flush is silent."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError, AttributeError):
        pass
    return EXIT_BROKEN_PIPE


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    ns = parser.parse_args(argv)
    quiet = bool(getattr(ns, "quiet", False))

    def show_warning(message, category, filename, lineno, file=None, line=None):
        if quiet:
            return
        print(f"translume: warning: {_one_line(message) if isinstance(message, Warning) else message}",
              file=sys.stderr)

    warnings.showwarning = show_warning
    from translume.errors import BackendError, TranslumeError

    try:
        from translume.app import scene_file

        scene_file.apply_scene(parser, ns, argv)
        target = getattr(ns, "save_scene", None)
        if target:
            scene_file.check_scene_target(target)
        rc = COMMANDS[ns.command](ns)
        if target and rc == 0:
            written = scene_file.save_scene(target, ns)
            if not quiet:
                print(f"translume: scene saved to {written}", file=sys.stderr)
        sys.stdout.flush()
        return rc
    except BrokenPipeError:
        return _stdout_closed()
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
        if os.environ.get("TRANSLUME_DEBUG"):
            raise
        return 1


if __name__ == "__main__":
    sys.exit(main())
