"""Streaming entry writer: an entry whose arrays arrive in row chunks, so no array need be
whole in memory (``docs/cache-format.md`` section 6, streamed entries).

Each array is appended chunk by chunk to a spill file of its own next to the entry
(``.<key>.<pid>-<rand>-<i>.tmp``, the temp-file pattern every reader ignores and the next
writer of the key removes).  Its raw checksum is updated as the bytes arrive, and an
array named in ``compress`` is also fed to a zlib stream (level 6; deflate's output does
not depend on how its input is split, so the bytes equal ``zlib.compress(whole, 6)``)
spilled beside it.  :meth:`StreamWriter.commit` then knows every size and checksum, so it
encodes the header exactly as :meth:`cache.store.CacheStore.save` does, copies the spills
into the staged entry file block by block and renames it into place under the key's lock.
The result is the same file ``save`` writes for the concatenated arrays (the same bytes
but ``created``): streamed and whole-array writers cannot disagree.

The entry it returns holds :class:`LazyArrays`: each array is read (and checked) from the
file on first use, so a streamed bake never has to hold its own output.
"""

from __future__ import annotations

import hashlib
import os
import secrets
import shutil
import time
import zlib
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from translume.errors import CacheError

from .format import CHECKSUM_BYTES, ZLIB_LEVEL, Blob, encode_header, read_arrays, storable_dtype

#: Bytes copied per block when the spills are assembled into the entry.
COPY_BLOCK = 8 << 20


class _Spill:
    """One array being streamed: dtype, trailing shape, rows so far, spills and digests."""

    def __init__(self, folder: Path, stem: str, name: str, dtype: np.dtype, tail: tuple[int, ...],
                 compress: bool) -> None:
        self.name, self.dtype, self.tail, self.rows = name, dtype, tail, 0
        self.raw_path = folder / f"{stem}-r{secrets.token_hex(3)}.tmp"
        self.raw = open(self.raw_path, "xb")
        self.raw_sum = hashlib.blake2b(digest_size=CHECKSUM_BYTES)
        self.nbytes = 0
        self.zobj = zlib.compressobj(ZLIB_LEVEL) if compress else None
        self.z_path = folder / f"{stem}-z{secrets.token_hex(3)}.tmp" if compress else None
        self.z = open(self.z_path, "xb") if compress else None
        self.z_sum = hashlib.blake2b(digest_size=CHECKSUM_BYTES) if compress else None
        self.z_nbytes = 0

    def _zwrite(self, data: bytes) -> None:
        if data:
            self.z.write(data)
            self.z_sum.update(data)
            self.z_nbytes += len(data)

    def append(self, arr: np.ndarray) -> None:
        raw = memoryview(np.ascontiguousarray(arr).reshape(-1).view(np.uint8))
        self.raw.write(raw)
        self.raw_sum.update(raw)
        self.nbytes += raw.nbytes
        self.rows += arr.shape[0] if arr.ndim else 1
        if self.zobj is not None:
            self._zwrite(self.zobj.compress(raw))

    def finish(self) -> Blob:
        """Close the spills; the blob row (its ``data`` is the spill path to copy)."""
        self.raw.close()
        shape = (self.rows, *self.tail)
        if self.zobj is not None:
            self._zwrite(self.zobj.flush())
            self.z.close()
            if self.z_nbytes < self.nbytes:  # the rule of save(): zlib only when it is smaller
                return _SpillBlob(self.name, self.dtype.str, shape, "zlib", self.nbytes,
                                  self.z_sum.hexdigest(), self.z_path, self.z_nbytes)
        return _SpillBlob(self.name, self.dtype.str, shape, "raw", self.nbytes, self.raw_sum.hexdigest(),
                          self.raw_path, self.nbytes)

    def paths(self) -> list[Path]:
        return [p for p in (self.raw_path, self.z_path) if p is not None]

    def close(self) -> None:
        for f in (self.raw, self.z):
            if f is not None and not f.closed:
                f.close()


class _SpillBlob(Blob):
    """A Blob whose bytes are in a spill file (``data`` is the path, ``size`` its length)."""

    def __init__(self, name, dtype, shape, encoding, nbytes, digest, path: Path, size: int) -> None:
        super().__init__(name=name, dtype=dtype, shape=tuple(shape), encoding=encoding, nbytes=nbytes,
                         checksum=digest, data=path)
        object.__setattr__(self, "size", size)

    @property
    def stored_nbytes(self) -> int:
        return self.size


class StreamWriter:
    """Write one entry of ``store`` array by array and chunk by chunk.

    ``declare(name, dtype, tail)`` fixes an array's place in the table, its dtype and its
    trailing shape (arrays are stored in declaration order); ``append(name, rows)`` adds
    rows; ``put(name, array)`` declares and writes a whole array.  ``commit(meta)`` writes
    the entry atomically and returns it; ``abort()`` (or leaving the ``with`` block by an
    exception) removes the spills.
    """

    def __init__(self, store, stage: str, key: str, *, compress=frozenset()) -> None:
        store._check(stage, key)
        self.store, self.stage, self.key = store, stage, key
        self.compress = frozenset(compress)
        self.path = store.entry_path(stage, key)
        self.folder = self.path.parent
        self.folder.mkdir(parents=True, exist_ok=True)
        self.stem = f".{key}.{os.getpid()}-{secrets.token_hex(4)}"
        self._arrays: dict[str, _Spill] = {}
        self._done = False

    def __enter__(self) -> "StreamWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None or not self._done:
            self.abort()

    def declare(self, name: str, dtype: Any, tail: tuple[int, ...] = ()) -> None:
        if not isinstance(name, str) or not name:
            raise TypeError(f"array names must be non-empty strings, got {name!r}")
        if name in self._arrays:
            raise ValueError(f"array {name!r} declared twice")
        dt = storable_dtype(dtype)
        try:
            self._arrays[name] = _Spill(self.folder, self.stem, name, dt, tuple(int(n) for n in tail),
                                        name in self.compress)
        except OSError as exc:
            raise CacheError(f"could not write cache entry {self.path}: {exc}") from exc

    def append(self, name: str, rows: Any) -> None:
        sp = self._arrays.get(name)
        if sp is None:
            raise KeyError(f"array {name!r} was not declared")
        arr = np.asarray(rows)
        if arr.shape[1:] != sp.tail or arr.ndim == 0:
            raise ValueError(f"array {name!r}: rows of shape {arr.shape[1:]}, declared {sp.tail}")
        arr = arr.astype(sp.dtype, copy=False)
        try:
            sp.append(arr)
        except OSError as exc:
            raise CacheError(f"could not write cache entry {self.path}: {exc}") from exc

    def put(self, name: str, array: Any) -> None:
        arr = np.asarray(array)
        self.declare(name, arr.dtype, arr.shape[1:])
        if arr.ndim == 0:
            raise ValueError(f"array {name!r}: streamed arrays have at least one dimension")
        self.append(name, arr)

    def _spill_paths(self) -> list[Path]:
        return [p for sp in self._arrays.values() for p in sp.paths()]

    def abort(self) -> None:
        for sp in self._arrays.values():
            sp.close()
            for p in sp.paths():
                with _suppress():
                    os.unlink(p)
        self._done = True

    def commit(self, meta: Mapping[str, Any]):
        """Assemble the staged entry from the spills and rename it into place (under the
        key's lock, moving a known damaged entry aside first, as ``save`` does)."""
        from .store import _TEMP_RE, Entry, _listdir, _unlink

        unknown = self.compress - set(self._arrays)
        if unknown:
            raise ValueError(f"compress names arrays that are not saved: {sorted(unknown)}")
        blobs = [sp.finish() for sp in self._arrays.values()]
        created = time.time()
        start, file_size, meta_rt = encode_header(self.stage, self.key, created, meta, blobs)
        mine = {p.name for p in self._spill_paths()}
        try:
            with self.store.lock(self.stage, self.key):
                for name in _listdir(self.folder):
                    m = _TEMP_RE.fullmatch(name)
                    if m and m["key"] == self.key and name not in mine:  # left by a dead writer
                        _unlink(self.folder / name)
                tmp = self.folder / f"{self.stem}.tmp"
                self.store._replace(self.path, tmp, lambda f: _write_streamed(f, start, blobs))
        finally:
            self.abort()
        entry = Entry(stage=self.stage, key=self.key, path=self.path, meta=meta_rt,
                      arrays=LazyArrays(self.store, self.stage, self.key, self.path),
                      nbytes=file_size, created=created)
        return entry


def _write_streamed(f, start: bytes, blobs: list[_SpillBlob]) -> None:
    """``format.write_entry`` for blobs whose bytes are in spill files."""
    from .format import write_entry

    def copy(out, blob: _SpillBlob) -> None:
        with open(blob.data, "rb") as src:
            shutil.copyfileobj(src, out, COPY_BLOCK)

    write_entry(f, start, blobs, copy)


class _suppress:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return exc[0] is not None and issubclass(exc[0], OSError)


class LazyArrays(Mapping):
    """The arrays of an entry on disk, each read, checksummed and kept on first access.

    The entry was written (and its schema's header part checked) by this process; the
    value part of the schema is checked by whoever loads the entry through the store.
    """

    def __init__(self, store, stage: str, key: str, path: Path) -> None:
        from .format import read_header

        self._path = Path(path)
        with open(self._path, "rb") as f:
            self._header = read_header(f, os.fstat(f.fileno()).st_size)
        self._infos = {a.name: a for a in self._header.arrays}
        self._cache: dict[str, np.ndarray] = {}

    def __getitem__(self, name: str) -> np.ndarray:
        if name not in self._cache:
            info = self._infos[name]
            from .format import Header

            one = Header(**{**self._header.__dict__, "arrays": (info,)})
            with open(self._path, "rb") as f:
                self._cache[name] = read_arrays(f, one)[name]
        return self._cache[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._infos)

    def __len__(self) -> int:
        return len(self._infos)

    def release(self, name: str) -> None:
        """Forget a loaded array (the next access reads it again)."""
        self._cache.pop(name, None)
