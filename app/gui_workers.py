"""Background workers for the viewer: the UI thread only posts requests.

:class:`LatestWorker` runs one function on one thread, always on the *latest*
request: a request submitted while another waits replaces it (the older one is
dropped and counted, never queued); the request being worked on finishes.
Results and errors go to callbacks, which in the window post them back to the
UI thread (``gui.Application.instance.post_to_main_thread``).

:class:`PostingProgress` is a ``bake.progress.Progress`` that forwards stage
progress (throttled) to a callback, for the progress bar in the window.
"""

from __future__ import annotations

import threading
import time
from typing import Any, Callable


class LatestWorker:
    """One daemon thread applying ``fn`` to the newest submitted request.

    fn(request) -> result; on_result(request, result) and on_error(request, exc)
    are called on the worker thread.  ``submitted``, ``done`` and ``dropped``
    count requests; ``busy`` is True while fn runs or a request waits.
    """

    def __init__(self, fn: Callable[[Any], Any], on_result: Callable[[Any, Any], None],
                 on_error: Callable[[Any, BaseException], None] | None = None, name: str = "worker"):
        self._fn = fn
        self._on_result = on_result
        self._on_error = on_error
        self._cv = threading.Condition()
        self._pending: Any = None
        self._has_pending = False
        self._running = False
        self._stop = False
        self.submitted = self.done = self.dropped = self.failed = 0
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    def submit(self, request: Any) -> None:
        """Make ``request`` the next one to run (replacing a waiting one)."""
        with self._cv:
            if self._has_pending:
                self.dropped += 1
            self._pending, self._has_pending = request, True
            self.submitted += 1
            self._cv.notify()

    @property
    def busy(self) -> bool:
        with self._cv:
            return self._running or self._has_pending

    def wait_idle(self, timeout: float | None = None) -> bool:
        """Block until nothing runs or waits (for tests and shutdown); False on timeout."""
        end = None if timeout is None else time.monotonic() + timeout
        with self._cv:
            while self._running or self._has_pending:
                left = None if end is None else end - time.monotonic()
                if left is not None and left <= 0:
                    return False
                self._cv.wait(left)
        return True

    def stop(self, timeout: float = 5.0) -> None:
        """Ask the thread to end after its current request (pending ones are dropped)."""
        with self._cv:
            self._stop = True
            self._has_pending = False
            self._pending = None
            self._cv.notify_all()
        self._thread.join(timeout)

    def _loop(self) -> None:
        while True:
            with self._cv:
                while not self._has_pending and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                request, self._pending, self._has_pending = self._pending, None, False
                self._running = True
            try:
                result = self._fn(request)
            except BaseException as exc:  # reported to the window, never kills the thread
                with self._cv:
                    self.failed += 1
                if self._on_error is not None:
                    self._on_error(request, exc)
            else:
                if self._on_result is not None:
                    self._on_result(request, result)
            finally:
                with self._cv:
                    self._running = False
                    self.done += 1
                    self._cv.notify_all()


class PostingProgress:
    """translume.progress.Progress -> post(dict) with keys stage, done, total, fraction, text, final.

    ``advance`` posts at most every ``interval`` seconds; start / finish / message always post.
    ``fraction`` is done / total in [0, 1], or None for a stage of unknown length.
    """

    def __init__(self, post: Callable[[dict], None], interval: float = 0.05):
        self._post = post
        self.interval = float(interval)
        self.stage = ""
        self.total: int | None = None
        self.count = 0
        self._last = 0.0

    def _emit(self, text: str = "", final: bool = False) -> None:
        frac = None if not self.total else min(self.count / self.total, 1.0)
        self._last = time.monotonic()
        self._post({"stage": self.stage, "done": self.count, "total": self.total, "fraction": frac,
                    "text": text, "final": final})

    def start(self, stage: str, total: int | None) -> None:
        self.stage, self.total, self.count = stage, total, 0
        self._emit()

    def advance(self, n: int) -> None:
        self.count += int(n)
        if time.monotonic() - self._last >= self.interval:
            self._emit()

    def finish(self, stage: str, seconds: float, reused: bool) -> None:
        self.stage = stage
        if self.total:
            self.count = self.total
        self._emit("reused from cache" if reused else f"{seconds:.2f} s", final=True)

    def message(self, text: str) -> None:
        self._emit(text)


__all__ = ["LatestWorker", "PostingProgress"]
