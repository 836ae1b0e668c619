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
(``app.console``); ``bake``, ``render`` and ``view`` take a scene file in place of the
mesh and ``--save-scene`` (``app.scene_file``). ``--help`` shows every default.

Layout: one module per command (``bake``, ``bake_many``, ``render``, ``view``, ``demo``, ``reference``,
``compare``, ``materials``, ``envs``, ``meshes``, ``cache``, ``doctor``, ``bench``), each
with ``register(sub)`` that adds its parser, built from the shared parent parsers of
:mod:`.common`, and sets ``func`` (the command's implementation, ``func(ns) -> exit
code``). This module assembles them and runs one (:func:`main`).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import warnings

from translume import __version__
from translume.app.cli.common import Parser, material_from, params_from, progress_from, say, store_from

#: Exit status when stdout is closed early (as a process killed by SIGPIPE: 128 + 13).
EXIT_BROKEN_PIPE = 141
#: The command modules of this package, in the order ``--help`` lists them.
COMMAND_MODULES = ("bake", "bake_many", "render", "view", "demo", "reference", "compare", "materials", "envs",
                   "meshes", "cache", "doctor", "bench")


def build_parser() -> argparse.ArgumentParser:
    """The ``translume`` parser with every command registered."""
    ap = Parser(prog="translume", description="Interactive relighting of translucent objects (PRT + dipole BSSRDF)")
    ap.add_argument("--version", action="version", version=f"translume {__version__}")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMAND_MODULES:
        importlib.import_module(f"{__name__}.{name}").register(sub)
    return ap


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
    """Parse ``argv`` (None: ``sys.argv[1:]``), run the command, return its exit code;
    every failure is one line on stderr (the exit codes of the module docstring)."""
    from translume.app.console import error, warn
    from translume.errors import BackendError, TranslumeError, one_line

    parser = build_parser()
    ns = parser.parse_args(argv)
    quiet = bool(getattr(ns, "quiet", False))

    def show_warning(message, category, filename, lineno, file=None, line=None):
        warn(message, quiet=quiet)

    warnings.showwarning = show_warning
    try:
        from translume.app import scene_file

        scene_file.apply_scene(parser, ns, argv)
        target = getattr(ns, "save_scene", None)
        if target:
            scene_file.check_scene_target(target)
        rc = ns.func(ns)
        if target and rc == 0:
            written = scene_file.save_scene(target, ns)
            if not quiet:
                print(f"translume: scene saved to {written}", file=sys.stderr)
        sys.stdout.flush()
        return rc
    except BrokenPipeError:
        return _stdout_closed()
    except BackendError as exc:
        error(exc)
        return 3
    except (TranslumeError, ValueError, OSError) as exc:
        error(exc)
        return 2
    except KeyboardInterrupt:
        print("translume: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # a bug: still one line, but say so
        print(f"translume: internal error: {one_line(exc, kind=True)} "
              "(set TRANSLUME_DEBUG=1 for a traceback)", file=sys.stderr)
        if os.environ.get("TRANSLUME_DEBUG"):
            raise
        return 1


__all__ = ["COMMAND_MODULES", "EXIT_BROKEN_PIPE", "build_parser", "main", "material_from", "params_from",
           "progress_from", "say", "store_from"]
