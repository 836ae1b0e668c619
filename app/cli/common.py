"""What the ``translume`` commands share: the parser class, the parent parsers, and the
namespace -> library-object helpers.

Parent parsers (argparse ``parents=``) hold the argument groups several commands take:

* :func:`material_parent`: ``--material``, ``--sigma-s``, ``--sigma-a``, ``--eta``, ``--g``, ``--unit-mm``;
* :func:`bake_parent`: the bake parameters; every default is the field of
  :class:`translume.bake.pipeline.BakeParams` it sets (:func:`bake_default`), so the
  command line, the library and the viewer cannot disagree;
* :func:`progress_parent`: ``--progress``; :func:`scene_parent`: ``--save-scene``;
  :func:`camera_parent`: ``--eye/--target/--up/--fov/--size``; :func:`output_parent`:
  ``-q/--quiet`` and ``-v/--verbose`` (every command).

Each call returns a fresh parser: argparse shares the parent's Action objects with the
child, and ``app.scene_file.explicit_dests`` changes action defaults for a moment, so
two commands must never share one.

Every ``--help`` shows the defaults (:class:`DefaultsFormatter`); a usage error is one
line on stderr with exit code 2 (:class:`Parser`).
"""

from __future__ import annotations

import argparse

#: ``--cache-dir`` help, the same on every command that has it.
CACHE_DIR_HELP = "cache location (default: $TRANSLUME_CACHE_DIR, else the user cache directory)"
#: ``mesh`` help of the commands that take a scene file in its place.
MESH_OR_SCENE_HELP = ("bundled name (teapot, teapot-small, bunny), a mesh file, or a scene file "
                      "(.toml; flags override it)")


def _format_default(value) -> str:
    if isinstance(value, (list, tuple)):
        return " ".join(str(v) for v in value)
    return str(value)


class DefaultsFormatter(argparse.HelpFormatter):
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


class Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line on stderr (exit 2), pointing at --help;
    every ``--help`` shows the defaults (:class:`DefaultsFormatter`)."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", DefaultsFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _parent() -> argparse.ArgumentParser:
    return argparse.ArgumentParser(add_help=False)


def bake_default(name: str):
    """The default of the :class:`~translume.bake.pipeline.BakeParams` field ``name``."""
    import dataclasses

    from translume.bake.pipeline import BakeParams

    for f in dataclasses.fields(BakeParams):
        if f.name == name:
            return f.default
    raise KeyError(name)


# ----------------------------------------------------------------------------- parent parsers


def output_parent() -> argparse.ArgumentParser:
    """``-q/--quiet`` and ``-v/--verbose`` (group "output"), on every command."""
    p = _parent()
    g = p.add_argument_group("output")
    g.add_argument("-q", "--quiet", action="store_true",
                   help="print only errors and the data asked for (no progress, warnings or summaries)")
    g.add_argument("-v", "--verbose", action="count", default=0,
                   help="more detail (stage starts and reuse; cache list: the arrays of every entry)")
    return p


def material_parent() -> argparse.ArgumentParser:
    """The material options (read by :func:`material_from`)."""
    p = _parent()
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
    return p


def bake_parent() -> argparse.ArgumentParser:
    """The bake options (read by :func:`params_from`); defaults from ``BakeParams``."""
    d = bake_default
    p = _parent()
    g = p.add_argument_group("bake")
    g.add_argument("--terms", type=int, default=d("terms"), help="wavelet coefficients kept per vector")
    g.add_argument("--wavelet", default=d("wavelet"), choices=("cdf53", "haar"),
                   help="multiple-scattering transport basis: cdf53 (LeGall 5/3) or haar (the paper's)")
    g.add_argument("--bits", type=int, default=d("bits"), choices=(6, 7, 8), help="quantisation bits")
    g.add_argument("--epsilon", type=float, default=d("epsilon"), help="hierarchy solid-angle criterion (sr)")
    g.add_argument("--profile", default=d("profile"),
                   help="diffusion profile: thin-dipole (the default: two-plane transport through thin parts, "
                        "first order counted once), dipole (the paper's), better-dipole, burley, thin-better-dipole; "
                        "docs/ACCURACY.md compares them with path tracing")
    g.add_argument("--resolution", type=int, default=d("resolution"), help="cube face resolution")
    g.add_argument("--spacing", type=float, default=d("spacing_mm"),
                   help="sample spacing in mm (default: smallest mean free path)")
    g.add_argument("--max-samples", type=int, default=d("max_samples"), help="cap on the number of surface samples")
    g.add_argument("--visibility", default=d("visibility"), choices=("auto", "gl", "embree"),
                   help="visibility backend (auto: Embree when available, else GL)")
    g.add_argument("--no-shadows", action="store_true", default=not d("shadows"),
                   help="bake unshadowed transport (V = 1)")
    g.add_argument("--allocation", default=d("allocation"), choices=("adaptive", "fixed"),
                   help="per-vertex truncation: adaptive (multiple scattering: --terms on average; single "
                   "scattering: the fewest within 10%% of each vertex's energy, and within 12%% of what a "
                   "vertex storing its occluders' shadow stores, --single-terms/4 to 8 x --single-terms) or fixed (--terms, --single-terms each)")
    g.add_argument("--no-single", action="store_true", default=not d("single"),
                   help="skip single scattering and the no-scattering baseline")
    g.add_argument("--phase-terms", type=int, default=d("phase_terms"),
                   help="K, at most this many separable terms of single scattering's angular kernel (the "
                   "phase function times the view ray's depth weight, on the cone of refracted directions); "
                   "fewer where the kernel is within 0.5%% sooner (g = 0 at eta 1.3: one), and a (cos, sin) "
                   "pair is never split")
    g.add_argument("--single-samples", type=int, default=d("single_samples"),
                   help="N, the paper's deterministic depth samples per vertex for single scattering "
                   "(0: the depth integral in closed form, exact for the model's path)")
    g.add_argument("--single-terms", type=int, default=d("single_terms"),
                   help="Haar coefficients kept per vertex for single scattering (with --allocation adaptive, "
                   "the default, the scale of a count that varies per vertex)")
    g.add_argument("--dither", action="store_true", default=d("dither"),
                   help="dither the quantiser's rounding (the paper's choice; off by default, adds noise)")
    g.add_argument("--seed", type=int, default=d("seed"), help="dither seed (with --dither)")
    g.add_argument("--cache-dir", default=None, help=CACHE_DIR_HELP)
    g.add_argument("--force", action="store_true", help="rebuild every stage even if cached")
    return p


def progress_parent() -> argparse.ArgumentParser:
    """``--progress`` on a command that bakes (or path traces) on the terminal."""
    from translume.app.console import PROGRESS_MODES

    p = _parent()
    p.add_argument("--progress", default="auto", choices=PROGRESS_MODES,
                   help="bake progress on stderr: a bar, one line per stage with its time, or none "
                        "(auto: a bar on a terminal, lines otherwise)")
    return p


def scene_parent() -> argparse.ArgumentParser:
    """``--save-scene`` on a command whose ``mesh`` may be a scene file (``app.scene_file``)."""
    from translume.app.scene_file import add_scene_args

    p = _parent()
    add_scene_args(p)
    return p


def camera_parent() -> argparse.ArgumentParser:
    """The look-at camera options of ``render`` and ``reference`` (read by
    ``app.render_cmd.make_camera``)."""
    p = _parent()
    g = p.add_argument_group("camera")
    g.add_argument("--eye", nargs=3, type=float, metavar=("X", "Y", "Z"), help="camera position (mesh units)")
    g.add_argument("--target", nargs=3, type=float, metavar=("X", "Y", "Z"), help="point looked at")
    g.add_argument("--up", nargs=3, type=float, metavar=("X", "Y", "Z"), help="up direction (default: +Y)")
    g.add_argument("--fov", type=float, default=None, metavar="DEG", help="vertical field of view (default: 35)")
    g.add_argument("--size", nargs=2, type=int, default=(640, 480), metavar=("W", "H"), help="image size")
    return p


def add_command(sub, name: str, func, *, parents=(), **kwargs) -> argparse.ArgumentParser:
    """Register command ``name`` on ``sub`` with ``func(ns) -> exit code`` as its
    ``func`` default; ``-q/-v`` are always among its parents (last)."""
    p = sub.add_parser(name, parents=[*parents, output_parent()], **kwargs)
    p.set_defaults(func=func)
    return p


def command_defaults(register, name: str, **overrides) -> argparse.Namespace:
    """The namespace command ``name`` gets with no arguments given (every default), with
    ``overrides``; ``register(sub)`` is the command module's registration function. For
    callers that run a command's implementation without parsing a command line (demo)."""
    parser = Parser(prog="translume")
    register(parser.add_subparsers(dest="command"))
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices[name]
    ns = argparse.Namespace(command=name, **sub._defaults)
    for action in sub._actions:
        if action.dest != "help" and action.default is not argparse.SUPPRESS:
            setattr(ns, action.dest, action.default)
    for key, value in overrides.items():
        if not hasattr(ns, key):
            raise AttributeError(f"`translume {name}` has no option {key!r}")
        setattr(ns, key, value)
    return ns


# ----------------------------------------------------------------------------- namespace -> objects


def material_from(ns: argparse.Namespace):
    """The material of the material options (marble when none is given)."""
    from translume.assets.materials import material_from_args

    name = ns.material
    if name is None and ns.sigma_s is None and ns.sigma_a is None:
        name = "marble"
    return material_from_args(name, ns.sigma_s, ns.sigma_a, ns.eta, ns.g)


def params_from(ns: argparse.Namespace):
    """The ``BakeParams`` of the bake options (a field whose option the namespace lacks
    keeps its ``BakeParams`` default)."""
    from translume.bake.pipeline import BakeParams

    kw = dict(resolution=ns.resolution, wavelet=getattr(ns, "wavelet", bake_default("wavelet")), terms=ns.terms,
              bits=ns.bits, profile=ns.profile, spacing_mm=ns.spacing, shadows=not ns.no_shadows,
              dither=ns.dither, seed=ns.seed, visibility=ns.visibility, single=not ns.no_single,
              phase_terms=ns.phase_terms, single_samples=ns.single_samples, single_terms=ns.single_terms,
              allocation=getattr(ns, "allocation", bake_default("allocation")))
    if getattr(ns, "epsilon", None) is not None:
        kw["epsilon"] = ns.epsilon
    if getattr(ns, "max_samples", None) is not None:
        kw["max_samples"] = ns.max_samples
    return BakeParams(**kw)


def progress_from(ns: argparse.Namespace):
    """The bake progress reporter for ``--progress``, ``--quiet`` and ``--verbose``."""
    from translume.app.console import make_progress

    return make_progress(getattr(ns, "progress", None) or "auto", quiet=bool(getattr(ns, "quiet", False)),
                         verbose=int(getattr(ns, "verbose", 0) or 0))


def store_from(ns: argparse.Namespace, root: str | None = None):
    """The cache of ``--cache-dir``, with its warnings and lock-wait notice on stderr
    (silenced by ``--quiet``)."""
    from translume.app.console import LockWaitNotice, warn
    from translume.cache.store import CacheStore

    quiet = bool(getattr(ns, "quiet", False))

    def on_warning(msg: str) -> None:
        warn(msg, quiet=quiet)

    return CacheStore(getattr(ns, "cache_dir", None) if root is None else root, on_warning=on_warning,
                      on_lock_wait=LockWaitNotice(quiet=quiet))


def say(ns: argparse.Namespace, text: str) -> None:
    """An informational line on stdout (a summary), unless ``--quiet``."""
    if not getattr(ns, "quiet", False):
        print(text)


def json_flag(p: argparse.ArgumentParser, what: str = "print one JSON object on stdout") -> None:
    """``--json`` (one machine-readable value on stdout instead of the text)."""
    p.add_argument("--json", action="store_true", help=what)


__all__ = ["CACHE_DIR_HELP", "DefaultsFormatter", "MESH_OR_SCENE_HELP", "Parser", "add_command", "bake_default",
           "bake_parent", "camera_parent", "command_defaults", "json_flag", "material_from", "material_parent",
           "output_parent", "params_from", "progress_from", "progress_parent", "say", "scene_parent",
           "store_from"]
