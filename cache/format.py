"""Byte layout of one cache entry (a ``.tlc`` file) and the content-address key recipe.

An entry is one file::

    offset 0   preamble, 40 bytes, little-endian (struct "<8sIIQ16s"):
                 magic          8 bytes  b"\\x89TLC\\r\\n\\x1a\\n"
                 version        u32      FORMAT_VERSION
                 flags          u32      0 (reserved)
                 header_len     u64      length N of the JSON header in bytes
                 header_digest  16 bytes blake2b-128 of preamble[0:24] + header
    offset 40  header: N bytes of ASCII JSON (meta + array table)
    ...        zero padding, then each array's stored bytes at a 64-byte aligned
               absolute offset (zero padding between arrays); the file ends right
               after the last array (or after the header when there are none)

Every array carries a blake2b-128 checksum of its stored bytes. Nothing here ever
unpickles: dtypes come from a fixed whitelist of numeric and bool types.
``docs/cache-format.md`` is the full specification; keep the two in step.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import struct
import zlib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any, BinaryIO

import numpy as np

from translume.errors import CacheError

#: Version of the byte layout *and* of the key recipe. Bump it on any change to either;
#: entries of another version are never read (they live under another ``v<N>`` folder
#: and a stray one is reported as foreign).
FORMAT_VERSION = 1

MAGIC = b"\x89TLC\r\n\x1a\n"
PREAMBLE = struct.Struct("<8sIIQ16s")
#: Bytes of the preamble that the header digest covers (magic, version, flags, length).
DIGEST_PREFIX = 24
ALIGN = 64
CHECKSUM_BYTES = 16
KEY_BYTES = 20
ZLIB_LEVEL = 6
ENCODINGS = ("raw", "zlib")
#: A header longer than this is treated as damage rather than allocated.
MAX_HEADER_BYTES = 64 * 1024 * 1024
#: The only dtypes an entry (or a key) may hold, as little-endian ``numpy.dtype.str``.
DTYPES = frozenset(
    {"|b1", "|i1", "|u1", "<i2", "<u2", "<i4", "<u4", "<i8", "<u8",
     "<f2", "<f4", "<f8", "<c8", "<c16"}
)
_ARRAY_FIELDS = ("name", "dtype", "shape", "encoding", "offset", "nbytes",
                 "stored_nbytes", "checksum")
_KEY_DOMAIN = b"translume-key\x00"


class EntryDamaged(CacheError):
    """An entry file cannot be trusted; ``reason`` is a one-line explanation."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class ForeignVersion(EntryDamaged):
    """The entry was written with another ``FORMAT_VERSION``."""


@dataclass(frozen=True)
class ArrayInfo:
    """One row of an entry's array table (offsets are absolute file offsets)."""

    name: str
    dtype: str
    shape: tuple[int, ...]
    encoding: str
    offset: int
    nbytes: int
    stored_nbytes: int
    checksum: str


@dataclass(frozen=True)
class Header:
    """The decoded, validated header of an entry file."""

    version: int
    stage: str
    key: str
    created: float
    file_size: int
    meta: dict[str, Any]
    arrays: tuple[ArrayInfo, ...]


@dataclass(frozen=True)
class Blob:
    """An array prepared for writing: its table row (offset not yet known) and bytes."""

    name: str
    dtype: str
    shape: tuple[int, ...]
    encoding: str
    nbytes: int
    checksum: str
    data: Any  # bytes-like (memoryview of the array, or zlib output)

    @property
    def stored_nbytes(self) -> int:
        """Bytes this array occupies in the file."""
        return memoryview(self.data).nbytes


def checksum(data: Any) -> str:
    """Hex blake2b-128 digest of a bytes-like object."""
    return hashlib.blake2b(data, digest_size=CHECKSUM_BYTES).hexdigest()


def storable_dtype(dtype: Any) -> np.dtype:
    """The little-endian form of ``dtype``; TypeError unless it is numeric or bool."""
    dt = np.dtype(dtype)
    le = dt.newbyteorder("<") if dt.fields is None and dt.subdtype is None else dt
    if le.str not in DTYPES:
        raise TypeError(f"dtype {dt} cannot be cached (only bool, integer, float and "
                        f"complex up to 64/128 bits)")
    return le


def _align(pos: int) -> int:
    return -(-pos // ALIGN) * ALIGN


def _byte_view(arr: np.ndarray) -> memoryview:
    """Flat uint8 view of a C-contiguous array (works for 0-d and empty arrays)."""
    return memoryview(arr.reshape(-1).view(np.uint8))


# --- writing -------------------------------------------------------------------------

def prepare_arrays(arrays: Mapping[str, Any], compress: Iterable[str] = ()
                   ) -> tuple[dict[str, np.ndarray], list[Blob]]:
    """Normalise arrays (little-endian, C order) and encode them for writing.

    Arrays named in ``compress`` are stored zlib (level 6) unless that does not make
    them smaller, in which case they are stored raw. Returns the normalised arrays
    (which may share memory with the inputs) and the blobs to write.
    """
    if not isinstance(arrays, Mapping):
        raise TypeError(f"arrays must be a mapping of name -> ndarray, not {type(arrays).__name__}")
    wanted = set(compress)
    unknown = wanted - set(arrays)
    if unknown:
        raise ValueError(f"compress names arrays that are not saved: {sorted(unknown)}")
    normalised: dict[str, np.ndarray] = {}
    blobs: list[Blob] = []
    for name, value in arrays.items():
        if not isinstance(name, str) or not name:
            raise TypeError(f"array names must be non-empty strings, got {name!r}")
        src = np.asarray(value)
        arr = src.astype(storable_dtype(src.dtype), order="C", copy=False)
        raw = _byte_view(arr)
        data: Any = raw
        encoding = "raw"
        if name in wanted:
            packed = zlib.compress(raw, ZLIB_LEVEL)
            if len(packed) < raw.nbytes:
                data, encoding = packed, "zlib"
        normalised[name] = arr
        blobs.append(Blob(name=name, dtype=arr.dtype.str, shape=tuple(arr.shape),
                          encoding=encoding, nbytes=raw.nbytes, checksum=checksum(data),
                          data=data))
    return normalised, blobs


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"{type(obj).__name__} is not JSON-serialisable")


def _layout(blobs: list[Blob], header_len: int) -> tuple[list[int], int]:
    pos = PREAMBLE.size + header_len
    offsets = []
    for blob in blobs:
        pos = _align(pos)
        offsets.append(pos)
        pos += blob.stored_nbytes
    return offsets, pos


def encode_header(stage: str, key: str, created: float, meta: Mapping[str, Any],
                  blobs: list[Blob]) -> tuple[bytes, int, dict[str, Any]]:
    """Build preamble + JSON header for ``blobs``.

    Returns (the bytes that start the file, the final file size, the meta dict as it
    will read back, i.e. after a JSON round trip). Raises TypeError/ValueError when
    ``meta`` is not a JSON object of finite values.
    """
    if not isinstance(meta, Mapping):
        raise TypeError(f"meta must be a dict, not {type(meta).__name__}")
    try:
        meta_rt = json.loads(json.dumps(dict(meta), allow_nan=False, default=_json_default))
    except (TypeError, ValueError) as exc:
        raise type(exc)(f"meta cannot be stored as JSON: {exc}") from exc
    header_len = 0
    for _ in range(32):  # offsets depend on the header length: iterate to a fixed point
        offsets, file_size = _layout(blobs, header_len)
        table = [{"name": b.name, "dtype": b.dtype, "shape": list(b.shape),
                  "encoding": b.encoding, "offset": off, "nbytes": b.nbytes,
                  "stored_nbytes": b.stored_nbytes, "checksum": b.checksum}
                 for b, off in zip(blobs, offsets)]
        head = {"format_version": FORMAT_VERSION, "stage": stage, "key": key,
                "created": float(created), "file_size": file_size, "meta": meta_rt,
                "arrays": table}
        body = json.dumps(head, ensure_ascii=True, allow_nan=False,
                          separators=(",", ":")).encode("ascii")
        if _layout(blobs, len(body)) == (offsets, file_size):
            break
        header_len = len(body)
    else:  # pragma: no cover - the layout is monotone and converges in a few steps
        raise CacheError("cache header layout did not converge")
    prefix = struct.pack("<8sIIQ", MAGIC, FORMAT_VERSION, 0, len(body))
    digest = hashlib.blake2b(prefix + body, digest_size=CHECKSUM_BYTES).digest()
    return prefix + digest + body, file_size, meta_rt


def write_all(f: BinaryIO, data: Any) -> None:
    """Write a bytes-like object completely (single place for tests to interrupt)."""
    f.write(data)


def write_entry(f: BinaryIO, start: bytes, blobs: list, put=None) -> None:
    """Write a complete entry: the bytes from ``encode_header`` then every blob at its offset.

    ``put(f, blob)`` writes one blob's stored bytes (default: ``blob.data``, the bytes in
    memory; the streaming writer copies them from its spill files)."""
    write_all(f, start)
    offsets, _ = _layout(blobs, len(start) - PREAMBLE.size)
    pos = len(start)
    for blob, off in zip(blobs, offsets):
        if off > pos:
            write_all(f, bytes(off - pos))
        if put is None:
            write_all(f, blob.data)
        else:
            put(f, blob)
        pos = off + blob.stored_nbytes


# --- reading -------------------------------------------------------------------------

def _reject_constant(name: str) -> Any:
    raise ValueError(f"non-finite number {name}")


def _need(cond: bool, what: str) -> None:
    if not cond:
        raise EntryDamaged(f"bad header: {what}")


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _parse_array(row: Any, data_start: int, file_size: int) -> ArrayInfo:
    _need(isinstance(row, dict) and set(row) == set(_ARRAY_FIELDS), "malformed array row")
    name, dtype, shape = row["name"], row["dtype"], row["shape"]
    _need(isinstance(name, str) and name != "", "array name")
    _need(dtype in DTYPES, f"array {name!r}: dtype {dtype!r} not allowed")
    _need(isinstance(shape, list) and all(_is_int(n) and n >= 0 for n in shape),
          f"array {name!r}: shape")
    _need(row["encoding"] in ENCODINGS, f"array {name!r}: unknown encoding {row['encoding']!r}")
    off, nbytes, stored = row["offset"], row["nbytes"], row["stored_nbytes"]
    _need(all(_is_int(v) and v >= 0 for v in (off, nbytes, stored)),
          f"array {name!r}: offsets and sizes")
    _need(nbytes == math.prod(shape) * np.dtype(dtype).itemsize,
          f"array {name!r}: nbytes does not match dtype and shape")
    _need(row["encoding"] != "raw" or stored == nbytes, f"array {name!r}: raw size")
    _need(off % ALIGN == 0 and off >= data_start and off + stored <= file_size,
          f"array {name!r}: offset outside the data section")
    digest = row["checksum"]
    _need(isinstance(digest, str) and len(digest) == 2 * CHECKSUM_BYTES
          and all(c in "0123456789abcdef" for c in digest), f"array {name!r}: checksum")
    return ArrayInfo(name=name, dtype=dtype, shape=tuple(shape), encoding=row["encoding"],
                     offset=off, nbytes=nbytes, stored_nbytes=stored, checksum=digest)


def read_header(f: BinaryIO, size: int) -> Header:
    """Read and validate the preamble and header of an open entry file of ``size`` bytes.

    Raises ``ForeignVersion`` or ``EntryDamaged`` (with a one-line reason).
    """
    pre = f.read(PREAMBLE.size)
    if len(pre) < PREAMBLE.size:
        raise EntryDamaged(f"truncated: {size} bytes, shorter than the preamble")
    magic, version, flags, header_len, digest = PREAMBLE.unpack(pre)
    if magic != MAGIC:
        raise EntryDamaged("bad magic bytes (not a translume cache entry)")
    if version != FORMAT_VERSION:
        raise ForeignVersion(f"foreign format version {version} (this build reads {FORMAT_VERSION})")
    if header_len > MAX_HEADER_BYTES:
        raise EntryDamaged(f"implausible header length {header_len}")
    if PREAMBLE.size + header_len > size:
        raise EntryDamaged(f"truncated: {size} bytes, the header alone needs "
                           f"{PREAMBLE.size + header_len}")
    body = f.read(header_len)
    if len(body) != header_len:
        raise EntryDamaged("truncated while reading the header")
    expect = hashlib.blake2b(pre[:DIGEST_PREFIX] + body, digest_size=CHECKSUM_BYTES).digest()
    if expect != digest:
        raise EntryDamaged("header checksum mismatch")
    if flags != 0:
        raise EntryDamaged(f"unknown flags {flags:#x}")
    try:
        head = json.loads(body.decode("ascii"), parse_constant=_reject_constant)
    except (UnicodeDecodeError, ValueError) as exc:
        raise EntryDamaged(f"bad header JSON: {exc}") from None
    _need(isinstance(head, dict), "not a JSON object")
    _need(head.get("format_version") == FORMAT_VERSION, "format_version field")
    stage, key, created = head.get("stage"), head.get("key"), head.get("created")
    file_size, meta, rows = head.get("file_size"), head.get("meta"), head.get("arrays")
    _need(isinstance(stage, str) and isinstance(key, str), "stage/key")
    _need(isinstance(created, (int, float)) and not isinstance(created, bool), "created")
    _need(isinstance(meta, dict), "meta is not an object")
    _need(_is_int(file_size), "file_size")
    _need(isinstance(rows, list), "array table")
    if size < file_size:
        raise EntryDamaged(f"truncated: {size} of {file_size} bytes")
    if size > file_size:
        raise EntryDamaged(f"{size - file_size} unexpected bytes after the last array")
    infos = tuple(_parse_array(r, PREAMBLE.size + header_len, file_size) for r in rows)
    _need(len({i.name for i in infos}) == len(infos), "duplicate array names")
    spans = sorted((i.offset, i.offset + i.stored_nbytes) for i in infos)
    _need(all(a[1] <= b[0] for a, b in zip(spans, spans[1:])), "overlapping arrays")
    return Header(version=version, stage=stage, key=key, created=float(created),
                  file_size=file_size, meta=meta, arrays=infos)


def _read_exact(f: BinaryIO, info: ArrayInfo) -> np.ndarray:
    f.seek(info.offset)
    buf = np.empty(info.stored_nbytes, dtype=np.uint8)
    view = memoryview(buf)
    got = 0
    while got < info.stored_nbytes:
        n = f.readinto(view[got:])  # type: ignore[attr-defined]
        if not n:
            raise EntryDamaged(f"array {info.name!r}: truncated")
        got += n
    return buf


def read_arrays(f: BinaryIO, header: Header, *, verify: bool = True) -> dict[str, np.ndarray]:
    """Read every array of an entry into fresh, writable memory (no file mapping kept).

    With ``verify`` each array's checksum is checked; zlib arrays are always checked
    for a clean, exactly sized stream. Raises ``EntryDamaged``.
    """
    out: dict[str, np.ndarray] = {}
    for info in header.arrays:
        stored = _read_exact(f, info)
        if verify and checksum(stored) != info.checksum:
            raise EntryDamaged(f"array {info.name!r}: checksum mismatch")
        if info.encoding == "zlib":
            inflater = zlib.decompressobj()
            try:
                data = inflater.decompress(stored, info.nbytes + 1)
            except zlib.error as exc:
                raise EntryDamaged(f"array {info.name!r}: zlib stream damaged ({exc})") from None
            if len(data) != info.nbytes or not inflater.eof or inflater.unconsumed_tail:
                raise EntryDamaged(f"array {info.name!r}: zlib stream has the wrong size")
            stored = np.frombuffer(data, dtype=np.uint8).copy()
        out[info.name] = stored.view(np.dtype(info.dtype)).reshape(info.shape)
    return out


# --- content-address keys --------------------------------------------------------------

def _u64(n: int) -> bytes:
    return struct.pack("<Q", n)


def _tagged(tag: bytes, payload: bytes) -> bytes:
    return tag + _u64(len(payload)) + payload


def _encode(obj: Any, out: list[Any]) -> None:
    """Append the canonical encoding of ``obj`` to ``out`` (a list of bytes-like chunks)."""
    if obj is None:
        out.append(b"N")
    elif isinstance(obj, (bool, np.bool_)):
        out.append(b"T" if obj else b"F")
    elif isinstance(obj, (int, np.integer)):
        out.append(_tagged(b"I", str(int(obj)).encode("ascii")))
    elif isinstance(obj, (float, np.floating)):
        out.append(_tagged(b"D", repr(float(obj)).encode("ascii")))
    elif isinstance(obj, (complex, np.complexfloating)):
        z = complex(obj)
        out.append(_tagged(b"X", f"{z.real!r},{z.imag!r}".encode("ascii")))
    elif isinstance(obj, str):
        out.append(_tagged(b"S", obj.encode("utf-8", "surrogatepass")))
    elif isinstance(obj, (bytes, bytearray, memoryview)):
        data = bytes(obj) if isinstance(obj, memoryview) else obj
        out.append(_tagged(b"B", data))
    elif isinstance(obj, np.ndarray):
        arr = obj.astype(storable_dtype(obj.dtype), order="C", copy=False)
        raw = _byte_view(arr)
        out.append(_tagged(b"A", arr.dtype.str.encode("ascii")))
        out.append(_u64(arr.ndim) + b"".join(_u64(n) for n in arr.shape))
        out.append(_u64(raw.nbytes))
        out.append(raw)
    elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        out.append(_tagged(b"C", type(obj).__qualname__.encode("utf-8")))
        _encode({f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}, out)
    elif isinstance(obj, Mapping):
        pairs = sorted((_encoded(k), _encoded(v)) for k, v in obj.items())
        out.append(b"M" + _u64(len(pairs)))
        out.extend(kb + vb for kb, vb in pairs)
    elif isinstance(obj, (list, tuple)):
        out.append(b"L" + _u64(len(obj)))
        for item in obj:
            _encode(item, out)
    elif isinstance(obj, (set, frozenset)):
        items = sorted(_encoded(x) for x in obj)
        out.append(b"E" + _u64(len(items)))
        out.extend(items)
    else:
        raise TypeError(f"make_key cannot encode a {type(obj).__name__}")


def _encoded(obj: Any) -> bytes:
    chunks: list[Any] = []
    _encode(obj, chunks)
    return b"".join(bytes(c) if isinstance(c, memoryview) else c for c in chunks)


def make_key(*parts: Any) -> str:
    """Content address of ``parts``: 40 lowercase hex digits (blake2b, 20 bytes).

    Parts may be None, bool, int, float (by ``repr`` of the float64 value), complex,
    str, bytes, numpy scalars, numpy arrays (dtype, shape and little-endian bytes),
    lists/tuples (the same encoding), dicts (order-independent), sets and dataclass
    instances (class name + fields). The format version is hashed in too.
    """
    h = hashlib.blake2b(digest_size=KEY_BYTES)
    h.update(_KEY_DOMAIN + struct.pack("<I", FORMAT_VERSION))
    chunks: list[Any] = []
    _encode(list(parts), chunks)
    for chunk in chunks:
        h.update(chunk)
    return h.hexdigest()
