"""GLSL programs for moderngl.

Every program lives in one file ``shaders/<name>.glsl`` holding all of its
stages, each in its own preprocessor section (the moderngl-window layout)::

    #if defined VERTEX_SHADER
    ...
    #elif defined FRAGMENT_SHADER
    ...
    #endif

``load_program_source(name, stage)`` returns the source for one stage: a
``#version`` line first, then ``#define <STAGE>_SHADER`` and any caller
defines, then the file body.  The version is ``330`` for the graphics stages
and ``430`` for compute, unless the file itself starts with a ``#version``
directive, which then wins (it is moved to the first line, where GLSL
requires it).
"""

from __future__ import annotations

import re
from functools import lru_cache
from importlib import resources

#: Stage name -> the macro that selects its section in a program file.
STAGE_MACROS: dict[str, str] = {
    "vertex": "VERTEX_SHADER",
    "fragment": "FRAGMENT_SHADER",
    "geometry": "GEOMETRY_SHADER",
    "tess_control": "TESS_CONTROL_SHADER",
    "tess_evaluation": "TESS_EVALUATION_SHADER",
    "compute": "COMPUTE_SHADER",
}

_DEFAULT_VERSION = {"compute": 430}
_VERSION_RE = re.compile(r"^\s*#\s*version\s+(\d+)(\s+\w+)?\s*$")
_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def list_programs() -> list[str]:
    """Names (file stems) of every ``*.glsl`` program in this package, sorted."""
    root = resources.files(__name__)
    return sorted(p.name[: -len(".glsl")] for p in root.iterdir() if p.name.endswith(".glsl"))


@lru_cache(maxsize=64)
def _read_program(name: str) -> str:
    if not _NAME_RE.match(name):
        raise ValueError(f"invalid shader program name {name!r}")
    path = resources.files(__name__).joinpath(f"{name}.glsl")
    if not path.is_file():
        raise FileNotFoundError(f"no shader program {name!r} (known: {', '.join(list_programs())})")
    return path.read_text(encoding="utf-8")


def program_stages(name: str) -> list[str]:
    """Stages (keys of ``STAGE_MACROS``) that program ``name`` has a section for, in table order."""
    body = _read_program(name)
    return [stage for stage, macro in STAGE_MACROS.items()
            if re.search(rf"^\s*#\s*(el)?if\s+defined\s*\(?\s*{macro}\b", body, re.MULTILINE)]


@lru_cache(maxsize=256)
def _assemble(name: str, stage: str, defines: tuple[tuple[str, str], ...]) -> str:
    body = _read_program(name)
    lines = body.splitlines()
    version = f"#version {_DEFAULT_VERSION.get(stage, 330)}"
    # A leading "#version" directive in the file (after blank lines / line comments) overrides.
    for i, line in enumerate(lines):
        stripped = line.strip()
        if not stripped or stripped.startswith("//"):
            continue
        m = _VERSION_RE.match(line)
        if m:
            version = f"#version {m.group(1)}{m.group(2) or ''}"
            lines[i] = ""  # keep line numbers in compiler messages stable
        break
    header = [version, f"#define {STAGE_MACROS[stage]}"]
    header += [f"#define {key} {value}" for key, value in defines]
    # "#line 1" makes compiler messages quote the line numbers of the .glsl file.
    return "\n".join(header + ["#line 1"] + lines) + "\n"


def load_program_source(name: str, stage: str, defines: dict[str, str | int] | None = None) -> str:
    """GLSL source of one ``stage`` of program ``shaders/<name>.glsl``.

    Args:
        name: program file stem, e.g. ``"visibility"``.
        stage: one of ``STAGE_MACROS`` (``"vertex"``, ``"fragment"``, ``"compute"``, ...).
        defines: extra ``#define KEY VALUE`` lines (inserted after the stage macro, in
            sorted key order so equal dicts give identical, cached sources).

    Returns:
        The complete source string, ``#version`` on its first line.

    Raises:
        ValueError: unknown stage, a program without that stage, or a bad define name.
        FileNotFoundError: no such program.
    """
    if stage not in STAGE_MACROS:
        raise ValueError(f"unknown shader stage {stage!r}; expected one of {', '.join(STAGE_MACROS)}")
    items: list[tuple[str, str]] = []
    for key, value in sorted((defines or {}).items()):
        if not _NAME_RE.match(str(key)):
            raise ValueError(f"invalid preprocessor name {key!r}")
        text = str(value)
        if "\n" in text:
            raise ValueError(f"define {key!r} must be a single line")
        items.append((str(key), text))
    if stage not in program_stages(name):
        raise ValueError(f"shader program {name!r} has no {stage} stage (has: {', '.join(program_stages(name))})")
    return _assemble(name, stage, tuple(items))


__all__ = ["STAGE_MACROS", "list_programs", "load_program_source", "program_stages"]
