"""Tests of the on-disk cache: format round trip, keys, damage, locking, atomicity, clear."""

from __future__ import annotations

import hashlib
import multiprocessing
import os
import re
import signal
import struct
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import platformdirs
import pytest

from translume import cache
import translume.cache.format as fmt
import translume.cache.store as store_mod
from translume.cache import FORMAT_VERSION, CacheError, CacheStore, EntryInfo, make_key

STAGE = "irradiance"


class Recorder:
    """Collects on_warning messages."""

    def __init__(self) -> None:
        self.messages: list[str] = []

    def __call__(self, msg: str) -> None:
        self.messages.append(msg)


@pytest.fixture()
def warnings_() -> Recorder:
    return Recorder()


@pytest.fixture()
def store(tmp_path: Path, warnings_: Recorder) -> CacheStore:
    return CacheStore(tmp_path / "cache", on_warning=warnings_)


def sample_arrays(seed: int = 0) -> dict[str, np.ndarray]:
    """Arrays of many dtypes and shapes, including empty, 0-d and non-native layouts."""
    rng = np.random.default_rng(seed)
    return {
        "f64": rng.standard_normal((5, 7)),
        "f32_fortran": np.asfortranarray(rng.standard_normal((4, 3)).astype(np.float32)),
        "f16": rng.standard_normal(9).astype(np.float16),
        "f64_big_endian": rng.standard_normal(6).astype(">f8"),
        "c64": (rng.standard_normal(4) + 1j * rng.standard_normal(4)).astype(np.complex64),
        "c128": rng.standard_normal(3) * 1j,
        "i8": rng.integers(-128, 127, 11, dtype=np.int8),
        "u8": rng.integers(0, 255, (2, 3, 4), dtype=np.uint8),
        "i16": rng.integers(-3000, 3000, 5, dtype=np.int16),
        "u16": rng.integers(0, 60000, 5, dtype=np.uint16),
        "i32": rng.integers(-2**31, 2**31 - 1, 8, dtype=np.int32),
        "u32": rng.integers(0, 2**32 - 1, 8, dtype=np.uint32),
        "i64": rng.integers(-2**62, 2**62, 8, dtype=np.int64),
        "u64": np.array([0, 2**64 - 1], dtype=np.uint64),
        "bool": rng.random(13) > 0.5,
        "strided": rng.standard_normal((6, 6))[::2, 1::2],
        "empty": np.empty((0,), np.float32),
        "empty_3d": np.empty((3, 0, 2), np.int32),
        "scalar": np.array(2.5),
        "scalar_int": np.array(7, dtype=np.uint16),
        "zeros_zlib": np.zeros((64, 64), np.float32),
        "ramp_zlib": np.repeat(np.arange(50, dtype=np.int64), 40),
        "noise_zlib": rng.integers(0, 256, 4096, dtype=np.uint8),  # incompressible: kept raw
        "empty_zlib": np.empty(0, np.float64),
    }


COMPRESS = frozenset({"zeros_zlib", "ramp_zlib", "noise_zlib", "empty_zlib"})
META = {"mesh": "teapot", "n": 150510, "eta": 1.3, "sigma": [2.19, 2.62, 3.0],
        "nested": {"a": None, "b": True, "c": [1, "x"]}, "unicode": "µm ñ"}


def assert_same_arrays(got: dict[str, np.ndarray], want: dict[str, np.ndarray]) -> None:
    assert list(got) == list(want)
    for name, arr in want.items():
        assert got[name].shape == arr.shape, name
        assert got[name].dtype == arr.dtype.newbyteorder("<"), name
        assert got[name].dtype.byteorder in "<|=", name
        np.testing.assert_array_equal(got[name], arr, err_msg=name)


def key_of(*parts: object) -> str:
    return make_key("test", *parts)


# --- round trip ------------------------------------------------------------------------

def test_round_trip_many_dtypes_and_shapes(store: CacheStore, warnings_: Recorder) -> None:
    arrays = sample_arrays()
    key = key_of("round-trip")
    saved = store.save(STAGE, key, arrays, META, compress=COMPRESS)
    assert saved.path == store.base / STAGE / key[:2] / f"{key}.tlc"
    assert saved.path.is_file() and saved.nbytes == saved.path.stat().st_size
    assert_same_arrays(saved.arrays, arrays)
    loaded = store.load(STAGE, key)
    assert loaded is not None
    assert (loaded.stage, loaded.key, loaded.path, loaded.nbytes) == (STAGE, key, saved.path, saved.nbytes)
    assert loaded.meta == META == saved.meta
    assert loaded.created == pytest.approx(saved.created)
    assert_same_arrays(loaded.arrays, arrays)
    assert all(a.flags.writeable and a.flags.c_contiguous for a in loaded.arrays.values())
    assert loaded.arrays["scalar"].ndim == 0
    # encodings chosen per array, offsets aligned, table matches the data
    (info,) = store.list()
    enc = {a.name: a.encoding for a in info.arrays}
    assert enc["zeros_zlib"] == enc["ramp_zlib"] == "zlib"
    assert enc["noise_zlib"] == "raw" and enc["f64"] == "raw"
    assert all(a.offset % 64 == 0 for a in info.arrays)
    with open(saved.path, "rb") as f:
        assert f.read(8) == fmt.MAGIC
    assert warnings_.messages == []


def test_meta_round_trips_as_json(store: CacheStore) -> None:
    meta = {"t": (1, 2), "np_float": np.float32(0.5), "np_int": np.int64(3), "arr": np.arange(3)}
    entry = store.save(STAGE, key_of("meta"), {}, meta)
    want = {"t": [1, 2], "np_float": 0.5, "np_int": 3, "arr": [0, 1, 2]}
    assert entry.meta == want
    loaded = store.load(STAGE, key_of("meta"))
    assert loaded is not None and loaded.meta == want and loaded.arrays == {}


def test_loaded_arrays_survive_replacement_and_clear(store: CacheStore) -> None:
    key = key_of("replace")
    store.save(STAGE, key, {"x": np.arange(1000.0)}, {})
    first = store.load(STAGE, key)
    assert first is not None
    store.save(STAGE, key, {"x": np.full(1000, -1.0)}, {})
    store.clear()
    np.testing.assert_array_equal(first.arrays["x"], np.arange(1000.0))


def test_bad_inputs_are_rejected(store: CacheStore) -> None:
    key = key_of("bad")
    with pytest.raises(TypeError):
        store.save(STAGE, key, {"o": np.array([object()])}, {})
    with pytest.raises(TypeError):
        store.save(STAGE, key, {"s": np.array(["text"])}, {})
    with pytest.raises(TypeError):
        store.save(STAGE, key, {"x": np.zeros(2)}, {"bad": object()})
    with pytest.raises(ValueError):
        store.save(STAGE, key, {"x": np.zeros(2)}, {"nan": float("nan")})
    with pytest.raises(ValueError):
        store.save(STAGE, key, {"x": np.zeros(2)}, {}, compress={"y"})
    for stage, k in [("../etc", key), ("Irradiance", key), (STAGE, "../x"), (STAGE, "ABCDEF12")]:
        with pytest.raises(ValueError):
            store.load(stage, k)
    assert store.list() == [] and not store.root.exists()


# --- keys ----------------------------------------------------------------------------

@dataclass(frozen=True)
class _Params:
    n: int
    eta: float


def test_key_is_stable_and_well_formed() -> None:
    parts = ("irradiance", 1, 0.1, None, True, b"\x00", np.arange(4, dtype=np.int32),
             {"b": 2, "a": [1.5, "x"]})
    key = make_key(*parts)
    # Pinned: a change to the key recipe must bump FORMAT_VERSION and this value.
    assert key == "6c2e4fe288dbe71c088745976dbbca911af485e8"
    assert re.fullmatch(r"[0-9a-f]{40}", key)
    assert make_key(*parts) == key
    assert make_key() == "bdee697c2233e4d465252dcb0c204ff2c0454544"


def test_key_sensitivity_and_canonical_forms() -> None:
    a = np.arange(12, dtype=np.float64).reshape(3, 4)
    distinct = [
        make_key(0.1), make_key(0.1000000001), make_key(0.30000000000000004), make_key(0.3),
        make_key(1), make_key(1.0), make_key(True), make_key("1"), make_key(b"1"), make_key(None),
        make_key(0.0), make_key(-0.0),
        make_key(a), make_key(a.astype(np.float32)), make_key(a.astype(np.int64)),
        make_key(a.reshape(4, 3)), make_key(a.ravel()),
        make_key("ab", "c"), make_key("a", "bc"), make_key(("ab", "c")),
        make_key({"a": 1}), make_key({"a": 2}), make_key({"b": 1}), make_key([["a", 1]]),
        make_key(_Params(3, 1.3)), make_key(_Params(3, 1.5)), make_key({"n": 3, "eta": 1.3}),
    ]
    assert len(set(distinct)) == len(distinct)
    # dict order, list vs tuple, numpy scalars and byte order/memory layout do not matter
    assert make_key({"a": 1, "b": [2, 3]}) == make_key({"b": (2, 3), "a": 1})
    assert make_key(np.int64(3), np.float64(0.5), np.bool_(True)) == make_key(3, 0.5, True)
    assert make_key(a) == make_key(a.astype(">f8")) == make_key(np.asfortranarray(a))
    assert make_key({1, 2, 3}) == make_key(frozenset({3, 2, 1}))
    assert make_key(np.float32(0.1)) == make_key(float(np.float32(0.1))) != make_key(0.1)
    for bad in (object(), Path("/x"), np.array([object()])):
        with pytest.raises(TypeError):
            make_key(bad)


# --- damage ----------------------------------------------------------------------------

def _header(path: Path) -> fmt.Header:
    with open(path, "rb") as f:
        return fmt.read_header(f, path.stat().st_size)


def _rewrite_body(path: Path, edit) -> None:
    """Replace the JSON header bytes with edit(body), with a *valid* header digest."""
    data = path.read_bytes()
    magic, version, flags, n, _ = fmt.PREAMBLE.unpack_from(data)
    body = edit(data[fmt.PREAMBLE.size:fmt.PREAMBLE.size + n])
    prefix = struct.pack("<8sIIQ", magic, version, flags, len(body))
    digest = hashlib.blake2b(prefix + body, digest_size=16).digest()
    path.write_bytes(prefix + digest + body + data[fmt.PREAMBLE.size + n:])


def _flip(path: Path, pos: int) -> None:
    data = bytearray(path.read_bytes())
    data[pos] ^= 0xFF
    path.write_bytes(bytes(data))


def _array_info(path: Path, name: str) -> fmt.ArrayInfo:
    return next(a for a in _header(path).arrays if a.name == name)


def _truncate(path: Path, size: int) -> None:
    with open(path, "r+b") as f:
        f.truncate(size)


DAMAGE = {
    "flip_raw_array_byte": (lambda p: _flip(p, _array_info(p, "f64").offset
                                            + _array_info(p, "f64").nbytes // 2),
                            "array 'f64': checksum mismatch"),
    "flip_zlib_array_byte": (lambda p: _flip(p, _array_info(p, "zeros_zlib").offset
                                             + _array_info(p, "zeros_zlib").stored_nbytes // 2),
                             "array 'zeros_zlib': checksum mismatch"),
    "truncate": (lambda p: _truncate(p, p.stat().st_size * 2 // 3), "truncated"),
    "truncate_preamble": (lambda p: _truncate(p, 30), "truncated"),
    "empty_file": (lambda p: _truncate(p, 0), "truncated"),
    "wrong_magic": (lambda p: _flip(p, 1), "bad magic"),
    "version_bump": (lambda p: p.write_bytes(p.read_bytes()[:8] + struct.pack("<I", FORMAT_VERSION + 1)
                                             + p.read_bytes()[12:]),
                     f"foreign format version {FORMAT_VERSION + 1}"),
    "flip_header_byte": (lambda p: _flip(p, 80), "header checksum mismatch"),
    "bad_json": (lambda p: _rewrite_body(p, lambda b: b[:-7]), "bad header JSON"),
    "object_dtype": (lambda p: _rewrite_body(p, lambda b: b.replace(b'"<f8"', b'"|O8"', 1)),
                     "not allowed"),
    "trailing_bytes": (lambda p: p.write_bytes(p.read_bytes() + b"junk"), "unexpected bytes"),
    "wrong_stage_in_header": (lambda p: _rewrite_body(
        p, lambda b: b.replace(b'"stage":"irradiance"', b'"stage":"irradiancf"', 1)), "header names"),
}


@pytest.mark.parametrize("damage", sorted(DAMAGE))
def test_damage_is_reported_treated_as_miss_and_rebuilt(store: CacheStore, warnings_: Recorder,
                                                       damage: str) -> None:
    mutate, reason = DAMAGE[damage]
    key = key_of("damage", damage)
    original = sample_arrays(1)
    path = store.save(STAGE, key, original, META, compress=COMPRESS).path
    mutate(path)

    assert store.load(STAGE, key) is None
    assert len(warnings_.messages) == 1
    msg = warnings_.messages[0]
    assert reason in msg and key in msg and "\n" not in msg
    assert path.exists()  # load alone never moves or deletes anything

    (result,) = store.verify()
    assert result[0] == path and result[1] is False and reason in result[2]
    header_intact = damage in ("flip_raw_array_byte", "flip_zlib_array_byte")
    assert [i.key for i in store.list()] == ([key] if header_intact else [])

    builds: list[int] = []

    def build() -> tuple[dict, dict]:
        builds.append(1)
        return sample_arrays(2), {"rebuilt": True}

    warnings_.messages.clear()
    entry, hit = store.get_or_build(STAGE, key, build, compress=COMPRESS)
    assert (hit, len(builds)) == (False, 1)
    assert warnings_.messages == []  # the load above reported this file: one line per damage
    assert path.with_name(f"{key}.tlc.damaged").exists()
    assert [ok for _, ok, _ in store.verify()] == [True]
    loaded = store.load(STAGE, key)
    assert loaded is not None and loaded.meta == {"rebuilt": True}
    assert_same_arrays(loaded.arrays, sample_arrays(2))
    entry2, hit2 = store.get_or_build(STAGE, key, build)
    assert hit2 and len(builds) == 1 and entry2.meta == entry.meta


def test_find_and_list_read_headers_only(store: CacheStore, warnings_: Recorder) -> None:
    for n in (16, 32, 64):
        store.save("vertex-visibility", key_of("vis", n), {"v": np.ones((n, 4))}, {"n": n})
        time.sleep(0.01)
    store.save("transport", key_of("t"), {"t": np.zeros(3)}, {"material": "marble"})
    # damage array data of one entry: a header scan does not notice, verify does
    p = store.entry_path("vertex-visibility", key_of("vis", 32))
    _flip(p, _array_info(p, "v").offset + 5)
    finer = store.find("vertex-visibility", lambda m: m["n"] >= 32)
    assert [i.meta["n"] for i in finer] == [64, 32]  # newest first
    assert all(isinstance(i, EntryInfo) and i.stage == "vertex-visibility" for i in finer)
    assert finer[0].arrays[0].shape == (64, 4) and finer[0].nbytes == finer[0].path.stat().st_size
    assert store.find("single", lambda m: True) == []
    listed = store.list()
    assert [(i.stage, i.key) for i in listed] == sorted((i.stage, i.key) for i in listed)
    assert {i.stage for i in listed} == {"transport", "vertex-visibility"} and len(listed) == 4
    assert "material=marble" in next(i for i in listed if i.stage == "transport").summary
    assert warnings_.messages == []
    bad = [r for r in store.verify() if not r[1]]
    assert len(bad) == 1 and bad[0][0] == p and "checksum" in bad[0][2]
    assert store.total_bytes() == sum(i.nbytes for i in listed) + sum(
        f.stat().st_size for f in store.base.rglob("*.lock"))


# --- concurrency and atomicity ---------------------------------------------------------

def _bake_worker(root: str, key: str, marker: str, barrier, queue) -> None:
    """Child process: get_or_build with a slow build that records that it ran."""
    store = CacheStore(root, on_warning=lambda m: queue.put(("warning", m)))

    def build() -> tuple[dict, dict]:
        with open(marker, "a") as f:
            f.write(f"{os.getpid()}\n")
        time.sleep(1.0)
        rng = np.random.default_rng(os.getpid())
        return ({"t": rng.standard_normal((300, 64)).astype(np.float32),
                 "who": np.array(os.getpid()), "z": np.zeros(4096)}, {"builder": os.getpid()})

    barrier.wait()
    entry, hit = store.get_or_build("transport", key, build, compress={"z"})
    queue.put(("done", hit, entry.meta, {n: a.tobytes() for n, a in entry.arrays.items()}))


def test_two_processes_build_once(tmp_path: Path) -> None:
    ctx = multiprocessing.get_context("spawn")
    root, marker, key = str(tmp_path / "cache"), str(tmp_path / "builds.txt"), key_of("race")
    barrier, queue = ctx.Barrier(2), ctx.Queue()
    procs = [ctx.Process(target=_bake_worker, args=(root, key, marker, barrier, queue))
             for _ in range(2)]
    for p in procs:
        p.start()
    results = [queue.get(timeout=60) for _ in range(2)]
    for p in procs:
        p.join(timeout=30)
        assert p.exitcode == 0
    assert all(r[0] == "done" for r in results), results
    assert len(Path(marker).read_text().splitlines()) == 1
    assert sorted(r[1] for r in results) == [False, True]
    assert results[0][2] == results[1][2] and results[0][3] == results[1][3]
    store = CacheStore(root)
    assert [(ok, reason) for _, ok, reason in store.verify()] == [(True, "ok")]
    entry = store.load("transport", key)
    assert entry is not None and int(entry.arrays["who"]) == entry.meta["builder"]


def test_failed_write_keeps_old_entry(store: CacheStore, monkeypatch: pytest.MonkeyPatch) -> None:
    key = key_of("atomic")
    store.save(STAGE, key, {"x": np.arange(100.0)}, {"v": 1})
    calls = {"n": 0}
    real = fmt.write_all

    def partial(f, data) -> None:
        calls["n"] += 1
        if calls["n"] > 1 and memoryview(data).nbytes > 1000:  # half of the array, then fail
            view = memoryview(data).cast("B")
            real(f, view[: len(view) // 2])
            raise OSError(28, "No space left on device")
        real(f, data)

    monkeypatch.setattr(fmt, "write_all", partial)
    with pytest.raises(CacheError, match="No space left"):
        store.save(STAGE, key, {"x": np.full(5000, 9.0)}, {"v": 2})
    monkeypatch.undo()
    entry = store.load(STAGE, key)
    assert entry is not None and entry.meta == {"v": 1}
    np.testing.assert_array_equal(entry.arrays["x"], np.arange(100.0))
    assert sorted(p.name for p in entry.path.parent.iterdir()) == [f"{key}.lock", f"{key}.tlc"]


def _killed_writer(root: str, key: str) -> None:
    """Child process: dies by SIGKILL after writing its temp file, before the rename."""
    store = CacheStore(root)
    os.replace = lambda *a, **k: os.kill(os.getpid(), signal.SIGKILL)  # type: ignore[assignment]
    store.save(STAGE, key, {"x": np.full(1000, 2.0)}, {"v": 2})


def test_writer_killed_mid_write_leaves_old_entry(store: CacheStore, warnings_: Recorder) -> None:
    key = key_of("killed")
    store.save(STAGE, key, {"x": np.ones(10)}, {"v": 1})
    proc = multiprocessing.get_context("spawn").Process(target=_killed_writer,
                                                        args=(str(store.root), key))
    proc.start()
    proc.join(timeout=60)
    assert proc.exitcode == -signal.SIGKILL
    folder = store.entry_path(STAGE, key).parent
    temps = [p for p in folder.iterdir() if p.name.endswith(".tmp")]
    assert len(temps) == 1 and temps[0].name.startswith(f".{key}.")
    entry = store.load(STAGE, key)
    assert entry is not None and entry.meta == {"v": 1}
    assert [i.key for i in store.list()] == [key]
    assert [ok for _, ok, _ in store.verify()] == [True]
    # the dead writer's lock was released by the kernel; the next save cleans its temp
    _, hit = store.get_or_build(STAGE, key, lambda: ({}, {}))
    assert hit
    store.save(STAGE, key, {"x": np.zeros(3)}, {"v": 3})
    assert not [p for p in folder.iterdir() if p.name.endswith(".tmp")]
    assert warnings_.messages == []


def test_crashed_temp_file_ignored_then_cleared(store: CacheStore) -> None:
    key = key_of("temp")
    good = store.save(STAGE, key, {"x": np.arange(50)}, {"v": 1})
    partial = good.path.read_bytes()[: good.nbytes // 2]
    other = key_of("temp-only")
    for k in (key, other):
        d = store.entry_path(STAGE, k).parent
        d.mkdir(parents=True, exist_ok=True)
        (d / f".{k}.12345-deadbeef.tmp").write_bytes(partial)
    assert [i.key for i in store.list()] == [key]
    assert store.load(STAGE, other) is None
    assert len(store.verify()) == 1
    assert store.clear() == 1
    assert not store.base.exists()


def test_lock_reentrant_timeout_and_threads(store: CacheStore) -> None:
    key = key_of("lock")
    with store.lock(STAGE, key):
        with store.lock(STAGE, key):
            entry, hit = store.get_or_build(STAGE, key, lambda: ({"a": np.ones(2)}, {}))
    assert not hit and entry.path.exists()
    held, release = threading.Event(), threading.Event()

    def holder() -> None:
        with store.lock(STAGE, key):
            held.set()
            release.wait(10)

    t = threading.Thread(target=holder)
    t.start()
    assert held.wait(10)
    try:
        with pytest.raises(CacheError, match="timed out"):
            with store.lock(STAGE, key, timeout=0.1):
                pass
        # clear while another thread holds the lock: entries go, the lock and a live temp stay
        live_tmp = entry.path.parent / f".{key}.1-abc.tmp"
        live_tmp.write_bytes(b"in progress")
        assert store.clear() == 1
        assert live_tmp.exists() and entry.path.with_suffix(".lock").exists()
    finally:
        release.set()
        t.join()
    assert store.clear() == 0
    assert not store.base.exists()


# --- clear, root, hygiene -------------------------------------------------------------

def test_clear_by_stage_and_all(store: CacheStore) -> None:
    for stage in ("irradiance", "transport", "single"):
        for i in range(3):
            store.save(stage, key_of(stage, i), {"x": np.full(i + 1, i)}, {"i": i})
    assert len(store.list()) == 9 and store.total_bytes() > 0
    assert store.clear("transport") == 3
    assert {i.stage for i in store.list()} == {"irradiance", "single"}
    assert not (store.base / "transport").exists()
    assert store.clear() == 6
    assert store.list() == [] and store.total_bytes() == 0 and not store.base.exists()
    assert store.clear() == 0


def test_clear_tolerates_files_vanishing(store: CacheStore, monkeypatch: pytest.MonkeyPatch) -> None:
    for i in range(4):
        store.save(STAGE, key_of("vanish", i), {"x": np.zeros(2)}, {})
    real = store_mod._listdir

    def listdir_then_vanish(path: Path) -> list[str]:
        names = real(path)
        if path.parent.parent == store.base:  # a shard: another process empties it meanwhile
            for n in names:
                (path / n).unlink(missing_ok=True)
        return names

    monkeypatch.setattr(store_mod, "_listdir", listdir_then_vanish)
    assert store.clear() == 0
    monkeypatch.undo()
    assert store.list() == [] and store.clear() == 0


def test_default_root_and_overrides(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TRANSLUME_CACHE_DIR", str(tmp_path / "env-cache"))
    assert CacheStore().root == tmp_path / "env-cache"
    assert cache.default_root() == tmp_path / "env-cache"
    assert CacheStore(tmp_path / "arg").root == tmp_path / "arg"
    assert CacheStore(str(tmp_path / "arg")).base == tmp_path / "arg" / f"v{FORMAT_VERSION}"
    entry = CacheStore().save(STAGE, key_of("env"), {"x": np.zeros(1)}, {})
    assert entry.path.is_relative_to(tmp_path / "env-cache")
    monkeypatch.setenv("TRANSLUME_CACHE_DIR", "")
    assert CacheStore().root == Path(platformdirs.user_cache_dir("translume"))
    monkeypatch.delenv("TRANSLUME_CACHE_DIR")
    assert CacheStore().root == Path(platformdirs.user_cache_dir("translume"))


def test_default_warning_is_one_stderr_line(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    s = CacheStore(tmp_path)
    path = s.save(STAGE, key_of("stderr"), {"x": np.zeros(4)}, {}).path
    _flip(path, 2)
    assert s.load(STAGE, key_of("stderr")) is None
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "bad magic" in err


def test_force_and_failing_build(store: CacheStore) -> None:
    key = key_of("force")
    e1, hit1 = store.get_or_build(STAGE, key, lambda: ({"x": np.zeros(2)}, {"v": 1}))
    e2, hit2 = store.get_or_build(STAGE, key, lambda: ({"x": np.ones(2)}, {"v": 2}), force=True)
    assert (hit1, hit2, e2.meta) == (False, False, {"v": 2})

    def boom() -> tuple[dict, dict]:
        raise RuntimeError("bake failed")

    with pytest.raises(RuntimeError):
        store.get_or_build(STAGE, key_of("never"), boom)
    assert store.load(STAGE, key_of("never")) is None
    with store.lock(STAGE, key_of("never"), timeout=1):
        pass  # the failed build released its lock


def test_no_pickle_anywhere() -> None:
    src = "\n".join(p.read_text() for p in Path(cache.__file__).parent.glob("*.py"))
    assert not re.search(r"import\s+pickle|pickle\.|allow_pickle\s*=\s*True|np\.load\(|"
                         r"numpy\.load\(|marshal|shelve", src)


def test_public_api_is_importable_from_store_too() -> None:
    assert store_mod.make_key is make_key and store_mod.FORMAT_VERSION == FORMAT_VERSION
    assert set(cache.__all__) >= {"CacheStore", "Entry", "EntryInfo", "make_key", "FORMAT_VERSION"}
