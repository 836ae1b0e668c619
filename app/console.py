"""Progress and messages of the command line on stderr: bars, log lines, or nothing.

``--progress`` picks the style (:data:`PROGRESS_MODES`):

* ``bar``: one tqdm bar per bake stage (for an interactive terminal);
* ``lines``: one line per stage when it ends, with its wall time (for logs and CI),
  e.g. ``translume: visibility         3.21 s  (1187 items)``;
* ``none``: no progress at all;
* ``auto`` (default): ``bar`` when stderr is a terminal, ``lines`` otherwise.

``-q/--quiet`` drops progress and warnings (errors are still printed); ``-v/--verbose``
adds a line when a stage starts and when it is reused from the cache. Everything goes
to stderr, so ``--json`` output on stdout stays one clean object.
"""

from __future__ import annotations

import sys
import time

from translume.errors import one_line
from translume.progress import NullProgress

PROGRESS_MODES = ("auto", "bar", "lines", "none")


def resolve_mode(mode: str, stream=None) -> str:
    """``auto`` -> ``bar`` on a terminal, ``lines`` otherwise; other modes unchanged."""
    if mode not in PROGRESS_MODES:
        raise ValueError(f"--progress must be one of {', '.join(PROGRESS_MODES)}, got {mode!r}")
    if mode != "auto":
        return mode
    stream = stream or sys.stderr
    try:
        tty = stream.isatty()
    except (AttributeError, ValueError):
        tty = False
    return "bar" if tty else "lines"


def _say(stream, text: str) -> None:
    print(f"translume: {text}", file=stream, flush=True)


def warn(message, *, quiet: bool = False, stream=None) -> None:
    """``translume: warning: ...`` on stderr (one line: :func:`translume.errors.one_line`
    of a Warning), unless ``quiet``."""
    if not quiet:
        _say(stream or sys.stderr, f"warning: {one_line(message) if isinstance(message, Warning) else message}")


def error(exc: BaseException, stream=None) -> None:
    """The command line's report of a failure: ``translume: error: <one line>`` on stderr."""
    _say(stream or sys.stderr, f"error: {one_line(exc)}")


class TerminalProgress:
    """One tqdm bar per stage on an interactive stderr; silent otherwise (``--json`` stays clean)."""

    def __init__(self, enabled: bool | None = None, stream=None, *, quiet: bool = False):
        self.stream = stream or sys.stderr
        self.enabled = self.stream.isatty() if enabled is None else enabled
        self.quiet = quiet
        self._bar = None

    def start(self, stage: str, total: int | None) -> None:
        if not self.enabled:
            return
        from tqdm import tqdm

        self._close()
        self._bar = tqdm(total=total, desc=f"{stage:<12}", file=self.stream, leave=True,
                         unit="" if total is None else "it", dynamic_ncols=True,
                         bar_format=None if total else "{desc}: {elapsed}")

    def advance(self, n: int) -> None:
        if self._bar is not None:
            self._bar.update(n)

    def finish(self, stage: str, seconds: float, reused: bool) -> None:
        if not self.enabled:
            return
        if reused:
            self._close()
            print(f"{stage:<12}: reused from cache", file=self.stream)
            return
        if self._bar is not None:
            if self._bar.total:
                self._bar.n = self._bar.total
            self._bar.set_postfix_str(f"{seconds:.2f} s")
        self._close()

    def message(self, text: str) -> None:
        if self.quiet:
            return
        self._close()
        _say(self.stream, text)

    def _close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


class LineProgress:
    """One line per finished stage with its time (``--progress lines``).

    Reused stages get a line only with ``verbose``; so does the start of a stage.
    """

    def __init__(self, stream=None, *, verbose: int = 0, quiet: bool = False):
        self.stream = stream or sys.stderr
        self.verbose = verbose
        self.quiet = quiet
        self._done = 0
        self._t0 = None

    def start(self, stage: str, total: int | None) -> None:
        self._done = 0
        self._t0 = time.perf_counter()
        if self.verbose:
            _say(self.stream, f"{stage:<18} started" + (f" ({total} items)" if total else ""))

    def advance(self, n: int) -> None:
        self._done += int(n)

    def finish(self, stage: str, seconds: float, reused: bool) -> None:
        if reused:
            if self.verbose:
                _say(self.stream, f"{stage:<18} reused from cache")
            return
        items = f"  ({self._done} items)" if self._done else ""
        _say(self.stream, f"{stage:<18} {seconds:8.2f} s{items}")
        self._done = 0

    def message(self, text: str) -> None:
        if not self.quiet:
            _say(self.stream, text)


class SilentProgress(NullProgress):
    """No progress (``--progress none`` or ``--quiet``); messages unless quiet."""

    def __init__(self, stream=None, *, quiet: bool = False):
        self.stream = stream or sys.stderr
        self.quiet = quiet

    def message(self, text: str) -> None:
        if not self.quiet:
            _say(self.stream, text)


def make_progress(mode: str = "auto", *, quiet: bool = False, verbose: int = 0, stream=None):
    """The progress reporter for ``--progress mode`` (``quiet`` silences it)."""
    stream = stream or sys.stderr
    mode = resolve_mode(mode, stream)
    if quiet or mode == "none":
        return SilentProgress(stream, quiet=quiet)
    if mode == "bar":
        return TerminalProgress(True, stream, quiet=quiet)
    return LineProgress(stream, verbose=verbose, quiet=quiet)


class LockWaitNotice:
    """``CacheStore.on_lock_wait`` callback: one line, the first time only, when another
    process holds a cache key this one needs (so the wait is not taken for a hang)."""

    def __init__(self, stream=None, *, quiet: bool = False):
        self.stream = stream or sys.stderr
        self.quiet = quiet
        self.calls = 0

    def __call__(self, path) -> None:
        self.calls += 1
        if self.calls > 1 or self.quiet:
            return
        stage = getattr(getattr(getattr(path, "parent", None), "parent", None), "name", "?")
        _say(self.stream, f"waiting for another translume process that is building the same "
                          f"{stage} cache entry (lock {path}); this one continues when it is done")


__all__ = ["LineProgress", "LockWaitNotice", "PROGRESS_MODES", "SilentProgress", "TerminalProgress", "error",
           "make_progress", "resolve_mode", "warn"]
