"""Progress reporting interface used by long-running stages (no terminal code here)."""

from __future__ import annotations

from typing import Protocol


class Progress(Protocol):
    """Receives stage progress.  ``start`` opens a stage of ``total`` units, ``advance`` adds
    finished units, ``finish`` closes it with its wall time and whether it was reused."""

    def start(self, stage: str, total: int | None) -> None: ...

    def advance(self, n: int) -> None: ...

    def finish(self, stage: str, seconds: float, reused: bool) -> None: ...

    def message(self, text: str) -> None: ...


class NullProgress:
    """Ignores everything (library default)."""

    def start(self, stage: str, total: int | None) -> None:
        pass

    def advance(self, n: int) -> None:
        pass

    def finish(self, stage: str, seconds: float, reused: bool) -> None:
        pass

    def message(self, text: str) -> None:
        pass
