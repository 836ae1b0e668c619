"""Scene files: one TOML file holds what a bake, render or view needs, instead of ten flags.

``translume render scene.toml --out a.png`` (and ``view``, ``bake``) reads the mesh, its
units, the material, the bake options, the environment and its rotation, the camera and
the components from the file; a flag given on the command line wins over the file.
``--save-scene FILE`` writes the settings a command ran with, so the next run repeats
them exactly (same cache entries, no silent re-bake).

Layout (every key optional except ``mesh``; a command ignores sections it has no use
for, e.g. ``bake`` ignores ``[camera]``)::

    mesh = "bunny"            # bundled name or a mesh file (relative to this file)
    unit_mm = 1.0

    [material]                # preset, and/or coefficients in mm^-1
    preset = "skin1"
    sigma_s = [0.74, 0.88, 1.01]
    sigma_a = [0.032, 0.17, 0.48]
    eta = 1.3
    g = 0.0

    [bake]                    # the flags of `translume bake`, dashes as underscores
    terms = 128               # wavelet, bits, epsilon, profile, resolution, spacing,
    shadows = true            # max_samples, visibility, allocation, single, phase_terms,
    single = true             # single_samples, single_terms, dither, seed

    [environment]
    map = "park"              # bundled name or a file (relative to this file)
    rotate = 90.0             # degrees about +Y

    [camera]
    eye = [0.0, 50.0, 300.0]
    target = [0.0, 40.0, 0.0]
    up = [0.0, 1.0, 0.0]
    fov = 35.0
    size = [640, 480]

    [render]
    components = ["multiple", "single", "specular", "plane"]
    light_terms = 6144
    exposure = 0.5
    samples = 4
    texture = "marble"
    weighted = false
    paper_path = false
    key_visibility = "traced"
    alpha = false

Unknown keys and wrong types are errors (one line naming the file and the key), so a
typo cannot silently change the bake. ``shadows`` and ``single`` are the positive forms
of ``--no-shadows`` and ``--no-single``. Relative mesh and environment paths are taken
from the scene file's folder when such a file exists there; ``--save-scene`` writes them
relative to the new file's folder.

For other commands (e.g. ``reference``): register the command's arguments with the same
``dest`` names, give it a positional ``mesh`` and a ``--save-scene`` option, and call
:func:`apply_scene` after parsing and :func:`save_scene` when the command succeeded
(``app.cli.main`` does both for every command whose ``mesh`` names a ``.toml`` file).
"""

from __future__ import annotations

import argparse
import math
import os
from dataclasses import dataclass
from pathlib import Path

from translume.errors import TranslumeError

SCENE_SUFFIX = ".toml"


@dataclass(frozen=True)
class Field:
    """One scene key: where it lives in the file and which argparse ``dest`` it sets."""

    section: str  #: "" for the top level
    key: str
    dest: str
    kind: str  #: str, path, float, int, bool, notbool (stored negated), vec3, size, components, texture


FIELDS: tuple[Field, ...] = (
    Field("", "mesh", "mesh", "path"),
    Field("", "unit_mm", "unit_mm", "float"),
    Field("material", "preset", "material", "str"),
    Field("material", "sigma_s", "sigma_s", "vec3"),
    Field("material", "sigma_a", "sigma_a", "vec3"),
    Field("material", "eta", "eta", "float"),
    Field("material", "g", "g", "float"),
    Field("bake", "terms", "terms", "int"),
    Field("bake", "wavelet", "wavelet", "str"),
    Field("bake", "bits", "bits", "int"),
    Field("bake", "epsilon", "epsilon", "float"),
    Field("bake", "profile", "profile", "str"),
    Field("bake", "resolution", "resolution", "int"),
    Field("bake", "spacing", "spacing", "float"),
    Field("bake", "max_samples", "max_samples", "int"),
    Field("bake", "visibility", "visibility", "str"),
    Field("bake", "shadows", "no_shadows", "notbool"),
    Field("bake", "allocation", "allocation", "str"),
    Field("bake", "single", "no_single", "notbool"),
    Field("bake", "phase_terms", "phase_terms", "int"),
    Field("bake", "single_samples", "single_samples", "int"),
    Field("bake", "single_terms", "single_terms", "int"),
    Field("bake", "dither", "dither", "bool"),
    Field("bake", "seed", "seed", "int"),
    Field("environment", "map", "env", "path"),
    Field("environment", "rotate", "env_rotate", "float"),
    Field("camera", "eye", "eye", "vec3"),
    Field("camera", "target", "target", "vec3"),
    Field("camera", "up", "up", "vec3"),
    Field("camera", "fov", "fov", "float"),
    Field("camera", "size", "size", "size"),
    Field("render", "components", "components", "components"),
    Field("render", "light_terms", "light_terms", "int"),
    Field("render", "exposure", "exposure", "float"),
    Field("render", "samples", "samples", "int"),
    Field("render", "texture", "texture", "texture"),
    Field("render", "weighted", "weighted", "bool"),
    Field("render", "paper_path", "paper_path", "bool"),
    Field("render", "key_visibility", "key_visibility", "str"),
    Field("render", "alpha", "alpha", "bool"),
)
SECTIONS = ("material", "bake", "environment", "camera", "render")


def is_scene_path(value) -> bool:
    """Whether a ``mesh`` argument names a scene file (``*.toml``)."""
    return isinstance(value, str) and value.lower().endswith(SCENE_SUFFIX)


# ----------------------------------------------------------------------------- reading


def read_scene(path: str | os.PathLike) -> dict:
    """The parsed TOML of a scene file (TranslumeError for a missing or malformed file)."""
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        raise TranslumeError("scene files need Python 3.11 or newer (tomllib)") from None
    p = Path(path)
    try:
        with open(p, "rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError:
        raise TranslumeError(f"scene file not found: {p}") from None
    except IsADirectoryError:
        raise TranslumeError(f"scene file {p} is a directory") from None
    except OSError as exc:
        raise TranslumeError(f"cannot read scene file {p}: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise TranslumeError(f"scene file {p} is not valid TOML: {exc}") from None
    except UnicodeDecodeError:
        raise TranslumeError(f"scene file {p} is not UTF-8 text") from None
    return data


def _flatten(data: dict, name: str) -> dict[tuple[str, str], object]:
    """(section, key) -> value, rejecting unknown sections and keys."""
    known = {(f.section, f.key) for f in FIELDS}
    out: dict[tuple[str, str], object] = {}
    for key, value in data.items():
        if isinstance(value, dict):
            if key not in SECTIONS:
                raise TranslumeError(f"scene file {name}: unknown section [{key}] "
                                     f"(known: {', '.join(SECTIONS)})")
            for sub, v in value.items():
                if (key, sub) not in known:
                    choices = ", ".join(f.key for f in FIELDS if f.section == key)
                    raise TranslumeError(f"scene file {name}: unknown key {sub!r} in [{key}] (known: {choices})")
                out[(key, sub)] = v
        else:
            if ("", key) not in known:
                raise TranslumeError(f"scene file {name}: unknown key {key!r} (top-level keys: mesh, unit_mm; "
                                     f"sections: {', '.join(SECTIONS)})")
            out[("", key)] = value
    return out


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _convert(field: Field, value, name: str, base: Path):
    """The argparse value for a scene value (TranslumeError naming the key when it is wrong)."""
    where = f"{field.section}.{field.key}" if field.section else field.key
    bad = f"scene file {name}: {where} must be "
    kind = field.kind
    if kind in ("str", "path"):
        if not isinstance(value, str) or not value:
            raise TranslumeError(bad + f"a non-empty string, got {value!r}")
        if kind == "path" and not os.path.isabs(value) and (base / value).exists():
            return str(base / value)
        return value
    if kind == "float":
        if not _number(value) or not math.isfinite(value):
            raise TranslumeError(bad + f"a finite number, got {value!r}")
        return float(value)
    if kind == "int":
        if not isinstance(value, int) or isinstance(value, bool):
            raise TranslumeError(bad + f"an integer, got {value!r}")
        return value
    if kind in ("bool", "notbool"):
        if not isinstance(value, bool):
            raise TranslumeError(bad + f"true or false, got {value!r}")
        return (not value) if kind == "notbool" else value
    if kind == "vec3":
        if not (isinstance(value, list) and len(value) == 3 and all(_number(x) and math.isfinite(x) for x in value)):
            raise TranslumeError(bad + f"a list of three numbers, got {value!r}")
        return [float(x) for x in value]
    if kind == "size":
        if not (isinstance(value, list) and len(value) == 2
                and all(isinstance(x, int) and not isinstance(x, bool) for x in value)):
            raise TranslumeError(bad + f"a list of two integers [width, height], got {value!r}")
        return list(value)
    if kind == "components":
        if isinstance(value, str):
            return value
        if isinstance(value, list) and value and all(isinstance(x, str) for x in value):
            return ",".join(value)
        raise TranslumeError(bad + f"a list of component names, got {value!r}")
    if kind == "texture":
        if value is False or value in ("", "none"):
            return None
        if value is True or isinstance(value, str):
            return "marble" if value is True else value
        raise TranslumeError(bad + f"a texture name (\"marble\") or false, got {value!r}")
    raise AssertionError(kind)  # pragma: no cover - a FIELDS typo


# ----------------------------------------------------------------------------- argparse side


def _subparser(parser: argparse.ArgumentParser, command: str | None) -> argparse.ArgumentParser:
    """The subparser of ``command`` (the parser itself when it has none)."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction) and command in action.choices:
            return action.choices[command]
    return parser


def _all_parsers(parser: argparse.ArgumentParser):
    yield parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                yield from _all_parsers(sub)


def explicit_dests(parser: argparse.ArgumentParser, argv: list[str]) -> set[str]:
    """The ``dest`` of every option given on the command line ``argv`` (abbreviations and
    ``--opt=value`` included): ``argv`` parsed once more with every default suppressed."""
    saved = []
    for p in _all_parsers(parser):
        saved.append((p, None, dict(p._defaults)))
        p._defaults.clear()
        for action in p._actions:
            if not isinstance(action, argparse._SubParsersAction):
                saved.append((p, action, action.default))
                action.default = argparse.SUPPRESS
    try:
        ns, _ = parser.parse_known_args(argv)
    finally:
        for p, action, value in saved:
            if action is None:
                p._defaults.update(value)
            else:
                action.default = value
    return set(vars(ns))


def apply_scene(parser: argparse.ArgumentParser, ns: argparse.Namespace, argv: list[str] | None) -> bool:
    """Fill ``ns`` from the scene file its ``mesh`` names (if it names one).

    ``parser`` is the top-level parser that produced ``ns`` from ``argv`` (None:
    ``sys.argv[1:]``); options given explicitly in ``argv`` keep their values. Keys whose
    ``dest`` the command does not have are ignored. Values are checked against the
    option's ``choices``. Returns True when a scene file was applied; ``ns.scene`` is
    then its path.
    """
    import sys

    mesh = getattr(ns, "mesh", None)
    if not is_scene_path(mesh):
        return False
    argv = list(sys.argv[1:] if argv is None else argv)
    path = Path(mesh)
    name = str(path)
    values = _flatten(read_scene(path), name)
    if ("", "mesh") not in values:
        raise TranslumeError(f"scene file {name} has no mesh = \"...\" line")
    if is_scene_path(values[("", "mesh")]):
        raise TranslumeError(f"scene file {name}: mesh must be a mesh, not another scene file")
    sub = _subparser(parser, getattr(ns, "command", None))
    actions = {a.dest: a for a in sub._actions}
    given = explicit_dests(parser, argv) - {"mesh"}
    base = path.parent
    for field in FIELDS:
        if (field.section, field.key) not in values or field.dest not in actions:
            continue
        value = _convert(field, values[(field.section, field.key)], name, base)
        action = actions[field.dest]
        if field.kind == "texture" and action.nargs == 0:  # view: --texture is a switch
            value = value is not None
        if field.dest in given:
            continue
        choices = action.choices
        if choices is not None and value is not None and value not in choices:
            where = f"{field.section}.{field.key}" if field.section else field.key
            raise TranslumeError(f"scene file {name}: {where} = {value!r} is not one of "
                                 f"{', '.join(map(str, choices))}")
        setattr(ns, field.dest, value)
    ns.scene = name
    return True


# ----------------------------------------------------------------------------- writing


def _toml_value(value) -> str:
    import json

    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise TranslumeError(f"cannot write a non-finite number ({value}) to a scene file")
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # a JSON string is a valid TOML basic string
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"no TOML form for {value!r}")  # pragma: no cover


def _file_value(field: Field, value, base: Path):
    """The scene value of an argparse value (inverse of :func:`_convert`); None: not written."""
    if value is None:
        return None
    kind = field.kind
    if kind == "path":
        if os.path.exists(value):
            return os.path.relpath(os.path.abspath(value), os.path.abspath(base))
        return value
    if kind == "notbool":
        return not value
    if kind == "components":
        return [c.strip() for c in str(value).split(",") if c.strip()]
    if kind == "texture":
        if value is False:
            return None
        return "marble" if value is True else value
    if kind in ("vec3", "size"):
        return list(value)
    if kind == "float":
        return float(value)
    return value


def scene_text(ns: argparse.Namespace, base: str | os.PathLike = ".") -> str:
    """The TOML text of the scene in ``ns`` (the settings its command uses); paths relative to ``base``."""
    from translume import __version__

    base = Path(base)
    lines = [f"# translume {__version__} scene (`translume render|view|bake FILE.toml`; flags override it)"]
    by_section: dict[str, list[str]] = {}
    for field in FIELDS:
        if not hasattr(ns, field.dest):
            continue
        value = _file_value(field, getattr(ns, field.dest), base)
        if field.dest == "material" and value is None and getattr(ns, "sigma_s", None) is None \
                and getattr(ns, "sigma_a", None) is None:
            value = "marble"  # what the commands bake without a material (app.cli.material_from)
        if value is None:
            continue
        by_section.setdefault(field.section, []).append(f"{field.key} = {_toml_value(value)}")
    lines += by_section.pop("", [])
    for section in SECTIONS:
        if section in by_section:
            lines += ["", f"[{section}]", *by_section[section]]
    return "\n".join(lines) + "\n"


def check_scene_target(path: str | os.PathLike) -> Path:
    """Where ``--save-scene`` will write, checked before the command runs (TranslumeError)."""
    p = Path(path)
    if p.suffix.lower() != SCENE_SUFFIX:
        raise TranslumeError(f"--save-scene must name a .toml file, got {str(path)!r}")
    if not p.parent.is_dir():
        raise TranslumeError(f"--save-scene: folder {str(p.parent)!r} does not exist")
    if p.is_dir():
        raise TranslumeError(f"--save-scene: {str(path)!r} is a directory")
    return p


def save_scene(path: str | os.PathLike, ns: argparse.Namespace) -> Path:
    """Write the scene of ``ns`` to ``path`` (``.toml``), atomically; returns the path."""
    p = check_scene_target(path)
    text = scene_text(ns, p.parent)
    tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, p)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise TranslumeError(f"cannot write scene file {p}: {exc.strerror or exc}") from None
    return p


def add_scene_args(p: argparse.ArgumentParser) -> None:
    """``--save-scene FILE`` on a command that takes a scene file as its ``mesh``."""
    p.add_argument("--save-scene", default=None, metavar="FILE.toml",
                   help="write the settings of this run to a scene file (`translume render FILE.toml` repeats it)")


__all__ = ["FIELDS", "add_scene_args", "apply_scene", "check_scene_target", "explicit_dests", "is_scene_path", "read_scene",
           "save_scene", "scene_text"]
