"""``CacheStore``: content-addressed, staged, checksummed entries under one root folder.

Layout (see ``docs/cache-format.md``)::

    <root>/v<FORMAT_VERSION>/<stage>/<key[:2]>/<key>.tlc          the entry
                                              <key>.lock          flock sidecar
                                              .<key>.<pid>-<rand>.tmp   a write in progress
                                              <key>.tlc.damaged   last damaged copy, moved aside

Rules: every change to a key's files (save, moving a damaged entry aside, removing
temp or lock files) happens while holding that key's lock; readers need no lock,
because entries only ever appear by atomic ``os.replace`` and a reader keeps the inode
it opened. Damaged or foreign entries, and entries of a bake stage that fail its schema
(``cache.validate``: bounds, offsets, finiteness, shapes, dtypes), are reported through
``on_warning`` and read as a miss; the next ``save`` of such a key through the same store
(or ``get_or_build``) first moves the bad file aside to ``<key>.tlc.damaged``.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import re
import secrets
import stat
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import platformdirs

from translume.errors import CacheError

from .format import (FORMAT_VERSION, ArrayInfo, EntryDamaged, Header, encode_header, make_key,
                     prepare_arrays, read_arrays, read_header, write_entry)
from .validate import check_arrays, check_header

__all__ = ["ENV_VAR", "FORMAT_VERSION", "CacheStore", "Entry", "EntryInfo", "default_root",
           "make_key"]

#: Environment variable that overrides the default cache root.
ENV_VAR = "TRANSLUME_CACHE_DIR"
ENTRY_SUFFIX = ".tlc"
LOCK_SUFFIX = ".lock"
DAMAGED_SUFFIX = ".tlc.damaged"
TEMP_SUFFIX = ".tmp"
_STAGE_RE = re.compile(r"[a-z0-9][a-z0-9_-]{0,63}")
_KEY_RE = re.compile(r"[0-9a-f]{8,128}")
_OWNED_RE = re.compile(r"(?P<key>[0-9a-f]{8,128})(?:\.tlc|\.tlc\.damaged|\.lock)")
_TEMP_RE = re.compile(r"\.(?P<key>[0-9a-f]{8,128})\.[0-9a-z-]+\.tmp")
_LOCK_POLL_S = 0.02


def default_root() -> Path:
    """``$TRANSLUME_CACHE_DIR`` if set and non-empty, else the platform user cache dir."""
    env = os.environ.get(ENV_VAR, "").strip()
    if env:
        return Path(env).expanduser()
    return Path(platformdirs.user_cache_dir("translume"))


def _stderr_warning(msg: str) -> None:
    """Default ``on_warning``: one line on stderr."""
    print(f"translume: warning: {msg}", file=sys.stderr, flush=True)


@dataclass(frozen=True)
class EntryInfo:
    """What an entry's header says, without its arrays (cheap to obtain)."""

    stage: str
    key: str
    path: Path
    nbytes: int  #: size of the entry file in bytes
    created: float  #: Unix time the entry was written
    meta: dict[str, Any]
    arrays: tuple[ArrayInfo, ...]

    @property
    def summary(self) -> str:
        """One short line: the scalar meta items, then the array names."""
        items = [f"{k}={v}" for k, v in self.meta.items()
                 if isinstance(v, (str, int, float, bool)) or v is None]
        text = ", ".join(items) or "-"
        if len(text) > 96:
            text = text[:93] + "..."
        return f"{text} [{', '.join(a.name for a in self.arrays)}]"


@dataclass(frozen=True, eq=False)
class Entry:
    """A loaded (or just saved) entry. ``nbytes`` is the file size on disk."""

    stage: str
    key: str
    path: Path
    meta: dict[str, Any]
    arrays: dict[str, np.ndarray]
    nbytes: int
    created: float = 0.0


def _info(path: Path, header: Header) -> EntryInfo:
    return EntryInfo(stage=header.stage, key=header.key, path=path, nbytes=header.file_size,
                     created=header.created, meta=header.meta, arrays=header.arrays)


def _unlink(path: Path) -> bool:
    """Remove a file; False when it was already gone."""
    try:
        os.unlink(path)
        return True
    except FileNotFoundError:
        return False


def _listdir(path: Path) -> list[str]:
    try:
        return sorted(os.listdir(path))
    except (FileNotFoundError, NotADirectoryError):
        return []


def _file_id(st: os.stat_result) -> tuple[int, int, int, int]:
    """What identifies one version of a file at a path (a replaced entry is a new inode)."""
    return st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns


def _rmdir(path: Path) -> None:
    with contextlib.suppress(OSError):
        os.rmdir(path)


def _probe_write(folder: Path) -> None:
    """Create ``folder`` (and parents), then write and remove a small file in it."""
    folder.mkdir(parents=True, exist_ok=True)
    probe = folder / f".probe.{os.getpid()}-{secrets.token_hex(4)}{TEMP_SUFFIX}"
    fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o644)
    try:
        os.write(fd, b"translume")
    finally:
        os.close(fd)
        _unlink(probe)


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


class CacheStore:
    """The on-disk cache.

    ``root`` (a path, e.g. from ``--cache-dir``) wins over ``$TRANSLUME_CACHE_DIR``,
    which wins over ``platformdirs.user_cache_dir("translume")``. ``on_warning`` is
    called with a one-line message whenever an entry is found damaged or foreign;
    the default prints it on stderr. It is a plain attribute and may be reassigned.
    ``on_lock_wait``, when set, is called with the lock file's path each time ``lock``
    finds a key locked by another process or thread and is about to wait for it (the CLI
    prints one line, once, so a wait is not mistaken for a hang).
    """

    def __init__(self, root: str | os.PathLike[str] | None = None, *,
                 on_warning: Callable[[str], None] | None = None,
                 on_lock_wait: Callable[[Path], None] | None = None) -> None:
        self.root: Path = Path(root).expanduser() if root is not None else default_root()
        self.base: Path = self.root / f"v{FORMAT_VERSION}"
        self.on_warning: Callable[[str], None] = on_warning or _stderr_warning
        self.on_lock_wait: Callable[[Path], None] | None = on_lock_wait
        self._local = threading.local()
        #: entry path -> _file_id of the file found unusable there (moved aside by the next save)
        self._damaged: dict[Path, tuple[int, int, int, int]] = {}

    def __repr__(self) -> str:
        return f"CacheStore({str(self.root)!r})"

    # --- paths ---------------------------------------------------------------------
    @staticmethod
    def _check_stage(stage: str) -> None:
        if not isinstance(stage, str) or not _STAGE_RE.fullmatch(stage):
            raise ValueError(f"bad cache stage name {stage!r} (lowercase letters, digits, '-', '_')")

    @classmethod
    def _check(cls, stage: str, key: str) -> None:
        cls._check_stage(stage)
        if not isinstance(key, str) or not _KEY_RE.fullmatch(key):
            raise ValueError(f"bad cache key {key!r} (lowercase hex from make_key)")

    def check_folder(self) -> None:
        """Raise ``CacheError`` ("not a directory") when the root, or the nearest of its
        parents that exists, is not a folder (a regular file, ``/dev/null``); a root
        that does not exist yet is fine (it is created on the first save)."""
        for p in (self.base, self.root, *self.root.parents):
            try:
                st = os.stat(p)
            except FileNotFoundError:
                continue
            except NotADirectoryError:
                continue  # a parent is a file: found further up
            except OSError as exc:
                raise CacheError(f"cache folder {self.root}: cannot be read ({exc.strerror or exc})") from None
            if not stat.S_ISDIR(st.st_mode):
                what = "" if p == self.root else f" ({p} is not a folder)"
                raise CacheError(f"cache folder {self.root}: not a directory{what}; pass --cache-dir DIR "
                                 f"or set {ENV_VAR} to a folder")
            return

    def check_writable(self) -> None:
        """Raise ``CacheError`` unless entries can be written here: the folder is created
        if needed and a probe file written and removed (call it before a long bake)."""
        self.check_folder()
        try:
            _probe_write(self.base)
        except OSError as exc:
            raise CacheError(f"cache folder {self.root} is not writable ({exc.strerror or exc}); "
                             f"pass --cache-dir DIR or set {ENV_VAR} to a writable folder") from None

    def entry_path(self, stage: str, key: str) -> Path:
        """Where the entry for (stage, key) lives (whether or not it exists)."""
        self._check(stage, key)
        return self.base / stage / key[:2] / f"{key}{ENTRY_SUFFIX}"

    def _lock_path(self, stage: str, key: str) -> Path:
        return self.entry_path(stage, key).with_suffix(LOCK_SUFFIX)

    # --- locking -------------------------------------------------------------------
    def _held(self) -> dict[Path, list[int]]:
        held = getattr(self._local, "held", None)
        if held is None:
            held = self._local.held = {}
        return held

    @staticmethod
    def _acquire(path: Path, timeout: float | None, *, create_dirs: bool = True,
                 on_wait: Callable[[Path], None] | None = None) -> int | None:
        """flock ``path`` exclusively; the fd, or None if not obtained within ``timeout``.

        ``on_wait(path)`` is called once, before waiting, when the lock is held elsewhere.

        After locking it checks that ``path`` still names the locked inode (``clear``
        may unlink a lock file while holding it) and retries on the new file if not.
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            try:
                fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
            except FileNotFoundError:
                if not create_dirs:
                    return None
                path.parent.mkdir(parents=True, exist_ok=True)
                continue
            try:
                if deadline is None:
                    try:
                        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    except BlockingIOError:
                        if on_wait is not None:
                            on_wait(path)
                            on_wait = None
                        fcntl.flock(fd, fcntl.LOCK_EX)
                else:
                    while True:
                        try:
                            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                            break
                        except BlockingIOError:
                            if on_wait is not None and timeout:
                                on_wait(path)
                                on_wait = None
                            if time.monotonic() >= deadline:
                                os.close(fd)
                                return None
                            time.sleep(_LOCK_POLL_S)
                mine = os.fstat(fd)
                try:
                    now = os.stat(path)
                except FileNotFoundError:
                    now = None
            except BaseException:
                os.close(fd)
                raise
            if now is not None and (now.st_dev, now.st_ino) == (mine.st_dev, mine.st_ino):
                return fd
            os.close(fd)

    @contextlib.contextmanager
    def lock(self, stage: str, key: str, *, timeout: float | None = None) -> Iterator[None]:
        """Hold the exclusive lock of (stage, key) for the ``with`` block.

        Serialises processes (``fcntl.flock`` on ``<key>.lock``) and threads; it is
        re-entrant within one thread of one store, so ``get_or_build`` and ``save``
        may be called inside it. Raises ``CacheError`` if ``timeout`` seconds pass.
        """
        path = self._lock_path(stage, key)
        held = self._held()
        if path in held:
            held[path][1] += 1
            try:
                yield
            finally:
                held[path][1] -= 1
            return
        fd = self._acquire(path, timeout, on_wait=self.on_lock_wait)
        if fd is None:
            raise CacheError(f"timed out after {timeout} s waiting for cache lock {path}")
        held[path] = [fd, 1]
        try:
            yield
        finally:
            del held[path]
            os.close(fd)

    # --- reading -------------------------------------------------------------------
    def _read(self, stage: str, key: str, path: Path, *, arrays: bool, verify: bool = True
              ) -> tuple[Header, dict[str, np.ndarray]]:
        """Read an entry file; raises FileNotFoundError (miss) or EntryDamaged.

        Besides the format's checks, an entry of a bake stage must pass its schema
        (``cache.validate``): dtypes, shapes and meta before any array is read, the
        values (bounds, offsets, finiteness) after. A damaged entry's exception carries
        ``file_id``, the identity of the file that was read.
        """
        try:
            with open(path, "rb") as f:
                st = os.fstat(f.fileno())
                try:
                    header = read_header(f, st.st_size)
                    if (header.stage, header.key) != (stage, key):
                        raise EntryDamaged(f"header names {header.stage}/{header.key}, "
                                           f"not the entry at this path")
                    check_header(stage, header.meta, {a.name: (a.dtype, a.shape) for a in header.arrays})
                    data = read_arrays(f, header, verify=verify) if arrays else {}
                    if arrays:
                        check_arrays(stage, data, header.meta)
                except EntryDamaged as exc:
                    exc.file_id = _file_id(st)
                    raise
        except (FileNotFoundError, EntryDamaged):
            raise
        except OSError as exc:
            raise EntryDamaged(f"unreadable: {exc}") from None
        return header, data

    def _report(self, stage: str, key: str, path: Path, reason: str) -> None:
        self.on_warning(f"cache entry {stage}/{key} is unusable ({reason}); treated as a "
                        f"miss: {path}")

    def _load(self, stage: str, key: str, verify: bool) -> tuple[Entry | None, str | None]:
        """(entry, None) on a hit, (None, None) on a miss, (None, reason) when damaged."""
        path = self.entry_path(stage, key)
        try:
            header, arrays = self._read(stage, key, path, arrays=True, verify=verify)
        except FileNotFoundError:
            return None, None
        except EntryDamaged as exc:
            self._report(stage, key, path, exc.reason)
            if getattr(exc, "file_id", None) is not None:
                self._damaged[path] = exc.file_id
            return None, exc.reason
        return Entry(stage=stage, key=key, path=path, meta=header.meta, arrays=arrays,
                     nbytes=header.file_size, created=header.created), None

    def load(self, stage: str, key: str, *, verify: bool = True) -> Entry | None:
        """The entry, or None on a miss. A damaged, foreign or invalid entry is reported via
        ``on_warning`` and returned as None; the file is left in place, and the next
        ``save`` of the key through this store moves it to ``<key>.tlc.damaged`` first.
        With ``verify=False`` array checksums are skipped (every other check stays)."""
        return self._load(stage, key, verify)[0]

    # --- writing -------------------------------------------------------------------
    def save(self, stage: str, key: str, arrays: Mapping[str, np.ndarray],
             meta: Mapping[str, Any], *, compress: set[str] | frozenset[str] = frozenset()
             ) -> Entry:
        """Write an entry atomically (temp file, fsync, ``os.replace``) under the key's lock.

        ``meta`` must be JSON-serialisable (numpy scalars/arrays become numbers/lists);
        arrays named in ``compress`` are stored zlib when that makes them smaller. The
        returned entry holds the arrays as stored (little-endian, C order; they may
        share memory with the inputs) and the meta as it reads back. Raises
        ``CacheError`` when the file cannot be written; the old entry then remains.
        If this store found the entry at that path unusable and it is still the same
        file, it is moved to ``<key>.tlc.damaged`` just before the new one replaces it.
        """
        path = self.entry_path(stage, key)
        normalised, blobs = prepare_arrays(arrays, compress)
        created = time.time()
        start, file_size, meta_rt = encode_header(stage, key, created, meta, blobs)
        with self.lock(stage, key):
            folder = path.parent
            for name in _listdir(folder):
                m = _TEMP_RE.fullmatch(name)
                if m and m["key"] == key:  # left by a writer that died holding this lock
                    _unlink(folder / name)
            tmp = folder / f".{key}.{os.getpid()}-{secrets.token_hex(4)}{TEMP_SUFFIX}"
            self._replace(path, tmp, lambda f: write_entry(f, start, blobs))
        return Entry(stage=stage, key=key, path=path, meta=meta_rt, arrays=normalised,
                     nbytes=file_size, created=created)

    def _replace(self, path: Path, tmp: Path, write: Callable[[BinaryIO], None]) -> None:
        """The atomic step of every writer (caller holds the key's lock): ``write(f)`` into
        the new file ``tmp``, fsync, move a known-damaged ``path`` aside, ``os.replace`` and
        fsync the folder.  ``tmp`` is removed on any failure; an OSError is a CacheError and
        the old entry remains."""
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o644)
            with os.fdopen(fd, "wb") as f:
                write(f)
                f.flush()
                os.fsync(f.fileno())
            self._quarantine_known(path)
            os.replace(tmp, path)
        except BaseException as exc:
            _unlink(tmp)
            if isinstance(exc, OSError):
                raise CacheError(f"could not write cache entry {path}: {exc}") from exc
            raise
        _fsync_dir(path.parent)

    def _quarantine(self, path: Path) -> None:
        """Move a damaged entry aside (caller holds its lock); keeps the latest one."""
        self._damaged.pop(path, None)
        with contextlib.suppress(FileNotFoundError):
            os.replace(path, path.with_name(path.stem + DAMAGED_SUFFIX))

    def _still_damaged(self, path: Path) -> bool:
        """Whether this store found the file now at ``path`` unusable (not replaced since)."""
        bad = self._damaged.get(path)
        if bad is None:
            return False
        try:
            return _file_id(os.stat(path)) == bad
        except OSError:
            return False

    def _quarantine_known(self, path: Path) -> None:
        """Move aside the file at ``path`` if this store found it unusable and it has not
        been replaced since (caller holds the key's lock)."""
        bad = self._damaged.pop(path, None)
        if bad is None:
            return
        try:
            same = _file_id(os.stat(path)) == bad
        except FileNotFoundError:
            return
        if same:
            self._quarantine(path)

    def get_or_build(self, stage: str, key: str,
                     build: Callable[[], tuple[Mapping[str, np.ndarray], Mapping[str, Any]]],
                     *, compress: set[str] | frozenset[str] = frozenset(), force: bool = False
                     ) -> tuple[Entry, bool]:
        """Load (stage, key) or build and save it, all under the key's lock.

        ``build()`` returns ``(arrays, meta)``; ``arrays`` may be a
        ``cache.stream.StreamWriter`` of this key, which is then committed. Returns ``(entry, hit)``; ``hit`` is True
        when the entry came from disk. A damaged entry is reported, moved aside to
        ``<key>.tlc.damaged`` and rebuilt. ``force`` rebuilds regardless. Concurrent
        callers of the same key wait for the first one and then get a hit.
        """
        with self.lock(stage, key):
            if not force:
                path = self.entry_path(stage, key)
                if self._still_damaged(path):
                    self._quarantine(path)  # found (and reported) by an earlier load: not twice
                else:
                    entry, damage = self._load(stage, key, verify=True)
                    if entry is not None:
                        return entry, True
                    if damage is not None:
                        self._quarantine(path)
            result = build()
            if not (isinstance(result, tuple) and len(result) == 2):
                raise TypeError("build() must return a tuple (arrays, meta)")
            arrays, meta = result
            if hasattr(arrays, "commit"):  # a cache.stream.StreamWriter: the arrays are on disk already
                return arrays.commit(meta), False
            return self.save(stage, key, arrays, meta, compress=compress), False

    # --- scanning ------------------------------------------------------------------
    def stages(self) -> list[str]:
        """Names of the stages that have a folder in this store."""
        return [n for n in _listdir(self.base)
                if _STAGE_RE.fullmatch(n) and (self.base / n).is_dir()]

    def _entry_files(self, stage: str | None = None) -> Iterator[tuple[str, str, Path]]:
        for st in ([stage] if stage is not None else self.stages()):
            for shard in _listdir(self.base / st):
                for name in _listdir(self.base / st / shard):
                    key = name[: -len(ENTRY_SUFFIX)]
                    if name.endswith(ENTRY_SUFFIX) and _KEY_RE.fullmatch(key) \
                            and key.startswith(shard):
                        yield st, key, self.base / st / shard / name

    def _infos(self, stage: str | None) -> Iterator[EntryInfo]:
        for st, key, path in self._entry_files(stage):
            try:
                header, _ = self._read(st, key, path, arrays=False)
            except FileNotFoundError:
                continue
            except EntryDamaged as exc:
                self._report(st, key, path, exc.reason)
                continue
            yield _info(path, header)

    def find(self, stage: str, predicate: Callable[[dict[str, Any]], bool]) -> list[EntryInfo]:
        """Entries of ``stage`` whose meta satisfies ``predicate``, newest first.

        Reads headers only; damaged headers are reported and skipped; an exception
        raised by ``predicate`` propagates. Use ``load`` on a result to get its arrays.
        """
        self._check_stage(stage)
        self.check_folder()
        found = [info for info in self._infos(stage) if predicate(info.meta)]
        return sorted(found, key=lambda i: i.created, reverse=True)

    def list(self) -> list[EntryInfo]:
        """Every readable entry of every stage, sorted by (stage, key); headers only."""
        self.check_folder()
        return sorted(self._infos(None), key=lambda i: (i.stage, i.key))

    def entry_paths(self, stage: str | None = None) -> list[tuple[str, str, Path]]:
        """``(stage, key, path)`` of every entry file, readable or not, sorted: what
        ``clear(stage)`` would remove (``cache clear --dry-run``)."""
        if stage is not None:
            self._check_stage(stage)
        self.check_folder()
        return sorted(self._entry_files(stage))

    def verify(self) -> list[tuple[EntryInfo | Path, bool, str]]:
        """Fully check every entry file (header, sizes, every array checksum and stream,
        and the stage's schema: bounds, offsets, finiteness, shapes, dtypes).

        Returns ``(info, True, "ok")`` for good entries and ``(path, False, reason)``
        for damaged ones; changes nothing and does not call ``on_warning``.
        """
        self.check_folder()
        results: list[tuple[EntryInfo | Path, bool, str]] = []
        for st, key, path in self._entry_files():
            try:
                header, _ = self._read(st, key, path, arrays=True, verify=True)
            except FileNotFoundError:
                continue
            except EntryDamaged as exc:
                results.append((path, False, exc.reason))
                continue
            results.append((_info(path, header), True, "ok"))
        return results

    def total_bytes(self) -> int:
        """Bytes on disk of every file under this store's version folder."""
        total = 0
        for folder, _, names in os.walk(self.base):
            for name in names:
                with contextlib.suppress(FileNotFoundError):
                    total += os.lstat(os.path.join(folder, name)).st_size
        return total

    # --- removal -------------------------------------------------------------------
    def clear(self, stage: str | None = None) -> int:
        """Remove the entries of ``stage`` (all stages if None); returns how many.

        Also removes quarantined copies, temp files of crashed writers and lock files.
        Entry files are unlinked directly (safe: readers keep the inode they opened);
        temp and lock files only under a non-blocking lock, so a write in progress
        is left alone. Files vanishing concurrently are fine. Other ``v<N>`` folders
        are not touched.
        """
        if stage is not None:
            self._check_stage(stage)
        self.check_folder()
        removed = 0
        for st in ([stage] if stage is not None else self.stages()):
            stage_dir = self.base / st
            for shard in _listdir(stage_dir):
                folder = stage_dir / shard
                names = _listdir(folder)
                keys: dict[str, list[str]] = {}
                for name in names:
                    m = _OWNED_RE.fullmatch(name) or _TEMP_RE.fullmatch(name)
                    if m:
                        keys.setdefault(m["key"], []).append(name)
                for key, owned in keys.items():
                    removed += _unlink(folder / f"{key}{ENTRY_SUFFIX}")
                    _unlink(folder / f"{key}{DAMAGED_SUFFIX}")
                    self._clear_locked_files(folder, key, owned)
                _rmdir(folder)
            _rmdir(stage_dir)
        _rmdir(self.base)
        return removed

    def _clear_locked_files(self, folder: Path, key: str, owned: list[str]) -> None:
        lock_path = folder / f"{key}{LOCK_SUFFIX}"
        if lock_path in self._held():
            return  # this thread is inside lock(): leave its files alone
        fd = self._acquire(lock_path, 0.0, create_dirs=False)
        if fd is None:
            return  # a writer holds the lock: its temp file is live
        try:
            for name in owned:
                if name.endswith(TEMP_SUFFIX):
                    _unlink(folder / name)
            _unlink(lock_path)  # while holding it; _acquire detects the unlink
        finally:
            os.close(fd)
