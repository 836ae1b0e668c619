#!/usr/bin/env python3
"""Fuzz the cache loader with random mutations of a small bake (issue 12, hardening).

Each case damages or forges one entry of a tiny bake (an icosphere of 42 vertices, two
phase terms): raw byte flips, truncations and overwrites, which the checksums catch, or
a changed array or meta field written back with *valid* checksums (out-of-range
integers, NaN and infinities, huge or decreasing offsets, other shapes and dtypes,
missing or renamed arrays, bit flips inside an array, in-range noise). Then it loads
the bake the way ``translume render`` does: the transport and single entries through
a ``CacheStore``, ``load_transport`` (whose numba layout kernels have no bounds checks),
a ``RelightEngine``, a shade. Mutations of the irradiance and vertex-visibility entries,
which a render reads only when it rebuilds, go through the store alone, or with
``--full`` through ``bake()`` with the dependent entry removed, so that it is rebuilt
from them. Allowed outcomes:

  rebuild  the store reports the entry unusable in one warning line and returns a miss
           (the bake then rebuilds it);
  error    a TranslumeError with a one-line message;
  ok       the entry is used and every shaded value is finite.

Anything else is a failure: another exception, a NaN or an infinity, a crash (the
process dies), or a case that runs longer than ``--case-timeout`` seconds (faulthandler
prints the stacks and ends the process). Case i draws from ``default_rng([seed, i])``,
so ``--case i`` replays it. The test suite runs 1,000 cases
(tests/test_cache_hardening.py); the default here is 10,000.

Usage: .venv/bin/python scripts/fuzz_cache.py [--count 10000] [--seed 0] [--full]
       [--workdir DIR] [--case I] [--case-timeout S]
"""

from __future__ import annotations

import argparse
import faulthandler
import shutil
import sys
import tempfile
import time
import traceback
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Callable

import numpy as np

STAGES = ("transport", "single", "irradiance", "vertex-visibility")
#: How often each stage is the target (the render reads the first two).
STAGE_WEIGHTS = (0.45, 0.35, 0.1, 0.1)
EYE = np.array([0.0, 5.0, 40.0])
#: Components shaded per case: specular reads only the normals and eta (checked like the
#: rest) but costs a prefiltered cube per engine, so it is left out.
COMPONENTS = ("multiple", "single", "baseline")


def icosphere(subdivisions: int = 1, radius: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """A closed icosphere (12, 42, 162 ... vertices), outward-facing triangles."""
    t = (1 + 5 ** 0.5) / 2
    verts = [np.array(p, float) for p in
             [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t), (0, -1, -t), (0, 1, -t),
              (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]]
    faces = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2),
             (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5),
             (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    for _ in range(subdivisions):
        mid: dict[tuple[int, int], int] = {}

        def middle(a: int, b: int) -> int:
            k = (min(a, b), max(a, b))
            if k not in mid:
                mid[k] = len(verts)
                verts.append((verts[a] + verts[b]) / 2)
            return mid[k]

        new = []
        for a, b, c in faces:
            ab, bc, ca = middle(a, b), middle(b, c), middle(c, a)
            new += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        faces = new
    v = np.array(verts)
    return radius * v / np.linalg.norm(v, axis=1, keepdims=True), np.array(faces)


@dataclass
class SmallBake:
    """A tiny bake in ``root`` and everything a case needs to mutate and reload it."""

    root: Path
    mesh: str
    material: Any
    params: Any
    keys: dict[str, str]
    paths: dict[str, Path]
    pristine: dict[str, bytes]              # file bytes per stage
    arrays: dict[str, dict[str, np.ndarray]]  # stored arrays per stage
    meta: dict[str, dict[str, Any]]
    zlib: dict[str, set[str]]               # arrays stored zlib, per stage
    cube: np.ndarray = field(repr=False, default=None)


def make_small_bake(root: Path) -> SmallBake:
    """Bake the icosphere into ``root / 'cache'`` (a few seconds) and read its entries back."""
    from translume.app.lighting import lighting_cube
    from translume.assets.envmaps import load_environment
    from translume.assets.materials import get_material
    from translume.bake.pipeline import BakeParams, bake
    from translume.cache.store import CacheStore

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    v, f = icosphere(1)
    mesh = root / "icosphere.obj"
    mesh.write_text("".join(f"v {x:.9g} {y:.9g} {z:.9g}\n" for x, y, z in v)
                    + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in f))
    material = get_material("marble").with_overrides(g=0.5)
    params = BakeParams(max_samples=64, terms=16, node_terms=16, phase_terms=2, single_samples=2,
                        single_terms=8)
    store = CacheStore(root / "cache")
    res = bake(str(mesh), material, params, store=store)
    keys = {"transport": res.entry.key, "single": res.single.key,
            "irradiance": res.entry.meta["irradiance_key"],
            "vertex-visibility": res.single.meta["vertex_visibility_key"]}
    paths = {st: store.entry_path(st, k) for st, k in keys.items()}
    pristine, arrays, meta, zlib = {}, {}, {}, {}
    for st, p in paths.items():
        pristine[st] = p.read_bytes()
        header, arrays[st] = read_entry(p)
        meta[st] = header.meta
        zlib[st] = {a.name for a in header.arrays if a.encoding == "zlib"}
    return SmallBake(root / "cache", str(mesh), material, params, keys, paths, pristine, arrays, meta, zlib,
                     lighting_cube(load_environment("park")))


# --- reading and forging entries ----------------------------------------------------------

def read_entry(path: Path):
    """(header, arrays) of an entry file, read with the format's checks only (no schema)."""
    import translume.cache.format as fmt

    with open(path, "rb") as f:
        header = fmt.read_header(f, path.stat().st_size)
        return header, fmt.read_arrays(f, header)


def forge(path: Path, stage: str, key: str, arrays: dict[str, np.ndarray], meta: dict[str, Any],
          compress: set[str] = frozenset()) -> None:
    """Write an entry holding ``arrays`` and ``meta`` with valid header and array checksums,
    as someone with write access to the cache folder could."""
    import translume.cache.format as fmt

    normalised, blobs = fmt.prepare_arrays(arrays, compress & set(arrays))
    start, _, _ = fmt.encode_header(stage, key, time.time(), meta, blobs)
    with open(path, "wb") as f:
        fmt.write_entry(f, start, blobs)


# --- mutations --------------------------------------------------------------------------

class NotApplicable(Exception):
    """The mutation has nothing to work on in this entry (another one is drawn)."""


def _ints(a: dict[str, np.ndarray]) -> list[str]:
    return [n for n, x in a.items() if x.dtype.kind in "iu" and x.size]


def _floats(a: dict[str, np.ndarray]) -> list[str]:
    return [n for n, x in a.items() if x.dtype.kind == "f" and x.size]


def _pick(rng: np.random.Generator, items: list[Any]) -> Any:
    if not items:
        raise NotApplicable
    return items[int(rng.integers(len(items)))]



def _positions(rng: np.random.Generator, a: np.ndarray) -> np.ndarray:
    k = int(rng.integers(1, 5)) if rng.random() < 0.8 else int(rng.integers(1, a.size + 1))
    return rng.integers(0, a.size, size=k)


def m_int_extreme(rng, arrays, meta):
    name = _pick(rng, _ints(arrays))
    a = arrays[name].copy()
    info = np.iinfo(a.dtype)
    size = meta.get("size") if isinstance(meta.get("size"), int) else 6144
    n0 = a.shape[0] if a.ndim else 1
    choices = [info.min, info.max, -1, 0, size, size - 1, n0, n0 + 1, 65535, 2 ** 31 - 1, 10 ** 12,
               int(rng.integers(-2 ** 40, 2 ** 40))]
    value = max(int(info.min), min(int(info.max), int(_pick(rng, choices))))
    a.reshape(-1)[_positions(rng, a)] = a.dtype.type(value)
    arrays[name] = a
    return f"{name} extreme int {value}"


FLOAT_SPECIALS = (np.nan, np.inf, -np.inf, 1e38, -1e38, 3.4e38, 1e30, 1e13, 1e-45, -0.0, 0.0, 1e6, -1e3)


def m_float_special(rng, arrays, meta):
    name = _pick(rng, _floats(arrays))
    a = arrays[name].copy()
    if rng.random() < 0.2:
        a *= a.dtype.type(_pick(rng, [1e20, -1e20, 1e9, 0.0, np.inf]))
    else:
        with np.errstate(over="ignore"):
            a.reshape(-1)[_positions(rng, a)] = a.dtype.type(_pick(rng, list(FLOAT_SPECIALS)))
    arrays[name] = a
    return f"{name} special float"


def m_offsets(rng, arrays, meta):
    name = _pick(rng, [n for n in arrays if n.endswith("_offsets")])
    dtype = arrays[name].dtype
    a = arrays[name].reshape(-1).astype(np.int64)  # (an earlier mutation may have changed the dtype)
    if not a.size:
        raise NotApplicable
    how = int(rng.integers(8))
    i = int(rng.integers(len(a)))
    if how == 0:
        a[i] = 10 ** 12
    elif how == 1:
        a[i] = _pick(rng, [-1, -10 ** 12, np.iinfo(np.int64).min, np.iinfo(np.int64).max])
    elif how == 2 and len(a) > 2:
        j = int(rng.integers(len(a)))
        a[i], a[j] = a[j], a[i]
    elif how == 3:
        a[-1] += _pick(rng, [1, -1, 1000])
    elif how == 4:
        a[:] = 0
    elif how == 5:
        a = a[::-1].copy()
    elif how == 6:
        a[1:] += 1
    else:
        a[i] += int(rng.integers(-50, 51))
    arrays[name] = a.astype(dtype)
    return f"{name} offsets#{how}"


def m_index(rng, arrays, meta):
    name = _pick(rng, [n for n in arrays if n.endswith("_index")])
    a = arrays[name].copy()
    if a.size:
        a.reshape(-1)[_positions(rng, a)] = np.array(rng.integers(1536, 65536)).astype(a.dtype)
    arrays[name] = a
    return f"{name} index beyond the basis"


def m_shape(rng, arrays, meta):
    name = _pick(rng, list(arrays))
    a = arrays[name]
    how = int(rng.integers(7))
    k = int(rng.integers(1, 4))
    if how == 0 and a.ndim:
        a = a[:max(0, len(a) - k)]
    elif how == 1 and a.ndim and len(a):
        a = np.concatenate([a, a[:k]])
    elif how == 2 and a.ndim >= 2:
        a = a[:, :-1]
    elif how == 3:
        a = a.reshape(-1)
    elif how == 4:
        a = a[None]
    elif how == 5 and a.ndim:
        a = a[:0]
    else:
        a = a.T.copy()
    arrays[name] = np.ascontiguousarray(a)
    return f"{name} shape#{how}"


DTYPES = ("|b1", "|i1", "|u1", "<i2", "<u2", "<i4", "<u4", "<i8", "<u8", "<f2", "<f4", "<f8", "<c8")


def m_dtype(rng, arrays, meta):
    name = _pick(rng, list(arrays))
    dt = np.dtype(_pick(rng, [d for d in DTYPES if d != arrays[name].dtype.str]))
    with np.errstate(all="ignore"):
        arrays[name] = arrays[name].astype(dt) if arrays[name].dtype.kind != "c" else arrays[name].real.astype(dt)
    return f"{name} as {dt.str}"


def m_drop(rng, arrays, meta):
    name = _pick(rng, list(arrays))
    del arrays[name]
    return f"{name} dropped"


def m_rename(rng, arrays, meta):
    name = _pick(rng, list(arrays))
    arrays[name + "_"] = arrays.pop(name)
    return f"{name} renamed"


def m_extra(rng, arrays, meta):
    arrays[_pick(rng, ["extra", "td_extra", "vis16", "thickness"])] = rng.normal(size=int(rng.integers(0, 50)))
    return "extra array"


def m_bitflip(rng, arrays, meta):
    name = _pick(rng, [n for n, x in arrays.items() if x.size and x.dtype.itemsize])
    a = arrays[name].copy()
    raw = a.reshape(-1).view(np.uint8)
    pos = rng.integers(0, raw.size, size=int(rng.integers(1, 9)))
    raw[pos] ^= (np.uint8(1) << rng.integers(0, 8, size=len(pos)).astype(np.uint8))
    arrays[name] = a
    return f"{name} bit flips"


def m_noise(rng, arrays, meta):
    """In-range changes the schema accepts: the result must still shade finite values."""
    name = _pick(rng, [n for n, x in arrays.items() if x.size])
    a = arrays[name].copy()
    flat = a.reshape(-1)
    pos = _positions(rng, a)
    if name.endswith("_q"):
        flat[pos] = rng.integers(-127, 128, size=len(pos))
    elif name.endswith("_index"):
        flat[pos] = rng.integers(0, 1536, size=len(pos))
    elif name.endswith("_scale"):
        flat[pos] = rng.uniform(-1e3, 1e3, size=len(pos))
    elif name == "triangles":
        flat[pos] = rng.integers(0, len(arrays.get("vertices", a)), size=len(pos))
    elif a.dtype.kind == "f":
        flat[pos] = rng.uniform(-1, 1, size=len(pos)) * _pick(rng, [1.0, 1e3, 1e12])
    elif a.dtype.kind in "iu" and not name.endswith("_offsets"):
        info = np.iinfo(a.dtype)
        flat[pos] = rng.integers(max(info.min, 0), min(info.max, 255) + 1, size=len(pos))
    else:  # offsets: move entries between neighbouring rows, keeping them sorted
        i = int(rng.integers(1, flat.size)) if flat.size > 1 else 0
        lo = int(flat[i - 1]) if i else 0
        hi = max(lo, int(flat[min(i + 1, flat.size - 1)]))
        flat[i] = rng.integers(lo, hi + 1)
    arrays[name] = a
    return f"{name} in-range noise"


META_VALUES = (None, "x", -1, 0, 1, 2, 5, 9, 1536, 65537, 1e308, -1e308, 10 ** 30, [], {}, True, [1, 2],
               [1e308, 0, 0], {"a": 1}, {"eta": 0.0}, {"eta": 100})


def m_meta(rng, arrays, meta):
    key = _pick(rng, sorted(meta))
    how = int(rng.integers(4))
    if how == 0:
        del meta[key]
        return f"meta {key} dropped"
    if how == 1 and isinstance(meta[key], (int, float)) and not isinstance(meta[key], bool):
        if isinstance(meta[key], int):
            meta[key] += _pick(rng, [1, -1])
        else:
            meta[key] = meta[key] * 1e6 if abs(meta[key]) < 1e300 else -meta[key]
    elif how == 2 and isinstance(meta[key], dict) and meta[key]:
        sub = _pick(rng, sorted(meta[key]))
        meta[key] = dict(meta[key], **{sub: _pick(rng, list(META_VALUES))})
    else:
        meta[key] = _pick(rng, list(META_VALUES))
    return f"meta {key} changed"


ARRAY_MUTATIONS: dict[str, Callable] = {
    "int-extreme": m_int_extreme, "float-special": m_float_special, "offsets": m_offsets, "index": m_index,
    "shape": m_shape, "dtype": m_dtype, "drop": m_drop, "rename": m_rename, "extra": m_extra,
    "bitflip": m_bitflip, "noise": m_noise, "meta": m_meta,
}
ARRAY_WEIGHTS = {"int-extreme": 2, "float-special": 2, "offsets": 2, "index": 1, "shape": 2, "dtype": 1,
                 "drop": 0.5, "rename": 0.3, "extra": 0.3, "bitflip": 2, "noise": 3, "meta": 2}


def byte_mutation(rng: np.random.Generator, data: bytes, header) -> tuple[bytes, str]:
    """Raw damage, not re-checksummed: the format's checks must catch all but harmless padding."""
    b = bytearray(data)
    how = int(rng.integers(5))
    if how == 0:  # random bytes anywhere (header, padding or data)
        for p in rng.integers(0, len(b), size=int(rng.integers(1, 9))):
            b[p] ^= int(rng.integers(1, 256))
        return bytes(b), "byte flips"
    if how == 1 and header.arrays:  # inside one array's stored bytes
        a = _pick(rng, [x for x in header.arrays if x.stored_nbytes] or list(header.arrays))
        if a.stored_nbytes:
            p = a.offset + int(rng.integers(a.stored_nbytes))
            b[p] ^= int(rng.integers(1, 256))
        return bytes(b), f"byte flip in {a.name}"
    if how == 2:
        return bytes(b[:int(rng.integers(len(b)))]), "truncated"
    if how == 3:
        return bytes(b) + rng.bytes(int(rng.integers(1, 65))), "extended"
    n = int(rng.integers(1, 257))
    p = int(rng.integers(0, max(1, len(b) - n)))
    b[p:p + n] = rng.bytes(len(b[p:p + n]))
    return bytes(b), "overwritten range"


def mutate(rng: np.random.Generator, bake: SmallBake) -> tuple[str, str, str]:
    """Damage or forge one entry on disk; returns (stage, mutation kind, description)."""
    import translume.cache.format as fmt

    stage = STAGES[int(rng.choice(len(STAGES), p=STAGE_WEIGHTS))]
    path = bake.paths[stage]
    if rng.random() < 0.2:
        with open(path, "rb") as f:
            header = fmt.read_header(f, len(bake.pristine[stage]))
        data, what = byte_mutation(rng, bake.pristine[stage], header)
        path.write_bytes(data)
        return stage, "bytes", what
    arrays = {n: a.copy() for n, a in bake.arrays[stage].items()}
    meta = {k: (dict(v) if isinstance(v, dict) else v) for k, v in bake.meta[stage].items()}
    names = list(ARRAY_MUTATIONS)
    p = np.array([ARRAY_WEIGHTS[n] for n in names], float)
    picks = [names[int(i)] for i in rng.choice(len(names), size=1 if rng.random() < 0.75 else 2, p=p / p.sum())]
    done = []
    with np.errstate(all="ignore"):
        for kind in picks:
            try:
                done.append(ARRAY_MUTATIONS[kind](rng, arrays, meta))
            except NotApplicable:
                done.append(m_meta(rng, arrays, meta) if not arrays else m_bitflip(rng, arrays, meta))
    forge(path, stage, bake.keys[stage], arrays, meta, bake.zlib[stage])
    return stage, "+".join(picks), "; ".join(done)


def restore(bake: SmallBake) -> None:
    """Put every entry back as baked and drop quarantined copies."""
    for st, p in bake.paths.items():
        if not p.exists() or p.read_bytes() != bake.pristine[st]:
            p.write_bytes(bake.pristine[st])
        p.with_name(p.name + ".damaged").unlink(missing_ok=True)


# --- one case -----------------------------------------------------------------------------

class Failure(Exception):
    """A case ended in something other than a rebuild, a clear error or finite values."""


def _shade(data, cube: np.ndarray) -> None:
    from translume.app.relight import RelightEngine

    eng = RelightEngine(data)
    eng.set_lighting(cube)
    out = eng.shade(EYE, tuple(c for c in COMPONENTS if c in data.groups))
    if not np.isfinite(out).all():
        bad = int(np.count_nonzero(~np.isfinite(out)))
        raise Failure(f"{bad} non-finite shaded values")


def run_case(bake: SmallBake, stage: str, full: bool = False, log: list[str] | None = None) -> str:
    """Load the (mutated) bake like the renderer; returns 'rebuild', 'error' or 'ok'.
    The warning or error message, if any, is appended to ``log``."""
    from translume.app.relight import load_transport
    from translume.errors import TranslumeError
    from translume.cache.store import CacheStore

    warnings: list[str] = []
    store = CacheStore(bake.root, on_warning=warnings.append)

    def reported(n: int) -> str:
        if len(warnings) != n or not all("is unusable" in w and "\n" not in w for w in warnings):
            raise Failure(f"expected {n} one-line warning(s), got {warnings!r}")
        if log is not None and warnings:
            log.append(warnings[0])
        return "rebuild"

    try:
        if stage in ("irradiance", "vertex-visibility"):
            entry = store.load(stage, bake.keys[stage])
            if entry is None:
                return reported(1)
            if not full:
                return "ok"
            from translume.bake.pipeline import bake as run_bake

            dependent = "transport" if stage == "irradiance" else "single"
            bake.paths[dependent].unlink()
            res = run_bake(bake.mesh, bake.material, bake.params, store=store)
            reported(0)
            data = load_transport(res)
        else:
            t = store.load("transport", bake.keys["transport"])
            s = store.load("single", bake.keys["single"])
            if t is None or s is None:
                return reported(1)
            reported(0)
            data = load_transport(SimpleNamespace(entry=t, single=s))
        _shade(data, bake.cube)
        return "ok"
    except TranslumeError as exc:
        text = str(exc)
        if not text or "\n" in text.strip():
            raise Failure(f"error message is not one line: {text!r}") from None
        if log is not None:
            log.append(text)
        return "error"


@dataclass
class Report:
    """Counts of a fuzz run."""

    cases: int = 0
    outcomes: Counter = field(default_factory=Counter)
    kinds: Counter = field(default_factory=Counter)
    by_stage: Counter = field(default_factory=Counter)
    failures: list[tuple[int, str, str]] = field(default_factory=list)
    #: (case, mutation, outcome, message) of every case
    log: list[tuple[int, str, str, str]] = field(default_factory=list)
    seconds: float = 0.0

    def summary(self) -> str:
        lines = [f"{self.cases} cases in {self.seconds:.1f} s: "
                 + ", ".join(f"{k} {self.outcomes[k]}" for k in ("rebuild", "error", "ok", "failure"))]
        lines.append("by stage: " + ", ".join(f"{k} {v}" for k, v in sorted(self.by_stage.items())))
        lines.append("by mutation: " + ", ".join(f"{k} {v}" for k, v in sorted(self.kinds.items())))
        errors = Counter(msg for _, _, outcome, msg in self.log if outcome == "error")
        for msg, n in errors.most_common(10):
            lines.append(f"error x{n}: {msg}")
        for i, what, err in self.failures[:20]:
            lines.append(f"FAILED case {i}: {what}: {err}")
        return "\n".join(lines)


def fuzz(bake: SmallBake, count: int, seed: int, *, full: bool = False, case_timeout: float = 60.0,
         cases: list[int] | None = None, progress: Callable[[int, Report], None] | None = None) -> Report:
    """Run ``count`` cases (or the listed ``cases``) against ``bake``; never raises for a
    failing case (it is recorded), but a crash or a hang ends the process."""
    import numba

    threads = numba.get_num_threads()
    numba.set_num_threads(1)  # on arrays this small, waking the kernels' threads costs 10x the work
    try:
        return _fuzz(bake, count, seed, full, case_timeout, cases, progress)
    finally:
        numba.set_num_threads(threads)


def _fuzz(bake: SmallBake, count: int, seed: int, full: bool, case_timeout: float, cases: list[int] | None,
          progress: Callable[[int, Report], None] | None) -> Report:
    rep = Report()
    t0 = time.perf_counter()
    for i in (cases if cases is not None else range(count)):
        rng = np.random.default_rng([seed, i])
        what = "?"
        messages: list[str] = []
        faulthandler.dump_traceback_later(case_timeout, exit=True, file=sys.__stderr__)
        try:
            stage, kind, what = mutate(rng, bake)
            what = f"{stage}: {what}"
            for k in kind.split("+"):
                rep.kinds[k] += 1
            rep.by_stage[stage] += 1
            outcome = run_case(bake, stage, full, messages)
        except Failure as exc:
            outcome = "failure"
            rep.failures.append((i, what, str(exc)))
        except Exception as exc:  # anything but the project's error type is a failure
            outcome = "failure"
            tb = traceback.extract_tb(exc.__traceback__)[-1]
            rep.failures.append((i, what, f"{type(exc).__name__}: {exc} ({Path(tb.filename).name}:{tb.lineno})"))
        finally:
            faulthandler.cancel_dump_traceback_later()
            restore(bake)
        rep.outcomes[outcome] += 1
        rep.cases += 1
        rep.log.append((i, what, outcome, messages[0] if messages else ""))
        if progress is not None:
            progress(i, rep)
    rep.seconds = time.perf_counter() - t0
    return rep


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--count", type=int, default=10000, help="number of cases (default 10000)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the mutations (default 0)")
    ap.add_argument("--case", type=int, action="append", help="run only this case (repeatable)")
    ap.add_argument("--full", action="store_true",
                    help="rebuild from accepted irradiance/vertex-visibility mutations through bake()")
    ap.add_argument("--case-timeout", type=float, default=60.0, help="seconds before a case counts as a hang")
    ap.add_argument("--workdir", default=None, help="folder for the bake (default: a temporary one)")
    ap.add_argument("--verbose", "-v", action="store_true",
                    help="print every case as it runs: mutation, outcome, message")
    ns = ap.parse_args(argv)
    if ns.count < 0:
        ap.error("--count must be >= 0")
    faulthandler.enable(file=sys.__stderr__)  # a crash prints the Python stacks before the process dies
    work = Path(ns.workdir) if ns.workdir else Path(tempfile.mkdtemp(prefix="translume-fuzz-"))
    try:
        t0 = time.perf_counter()
        bake = make_small_bake(work)
        print(f"baked {bake.mesh} in {time.perf_counter() - t0:.1f} s; fuzzing with seed {ns.seed}", flush=True)
        step = max(1, ns.count // 20)

        def progress(i: int, rep: Report) -> None:
            if ns.verbose:  # as it goes, so that a crash shows its case last
                _, what, outcome, msg = rep.log[-1]
                print(f"case {i}: {what} -> {outcome}{': ' + msg if msg else ''}", flush=True)
            elif rep.cases % step == 0:
                print(f"  {rep.cases} cases: {dict(rep.outcomes)}", flush=True)

        rep = fuzz(bake, ns.count, ns.seed, full=ns.full, case_timeout=ns.case_timeout, cases=ns.case,
                   progress=progress)
        print(rep.summary())
        return 1 if rep.failures else 0
    finally:
        if not ns.workdir:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
