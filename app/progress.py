"""Terminal progress bars (tqdm on stderr) for bake stages."""

from __future__ import annotations

import sys


class TerminalProgress:
    """One tqdm bar per stage on an interactive stderr; silent otherwise (``--json`` stays clean)."""

    def __init__(self, enabled: bool | None = None, stream=None):
        self.stream = stream or sys.stderr
        self.enabled = self.stream.isatty() if enabled is None else enabled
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
        print(f"translume: {text}", file=self.stream)

    def _close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
