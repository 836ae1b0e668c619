"""Structural checks of the bake's cache entries, run before any kernel reads their arrays.

Checksums only catch accidents: anyone who can write to the cache folder can forge an
entry with valid checksums. The relight and bake kernels run without bounds checks, so
an out-of-range index or offset would crash the process and a NaN scale would render
NaNs. This module describes, as plain data, what each stage of the bake stores
(``SCHEMAS``) and checks an entry against it:

* every required array is present, with its exact dtype and number of dimensions;
* the extents agree, through named dimensions (``V`` vertices, ``F`` triangles, ``K``
  phase terms, one ``nnz`` per sparse set); ``"V+1"`` is one more than ``V``, ``"3K"``
  three times ``K``, ``"K|3K"`` either; meta fields such as ``vertices`` must equal
  their dimension;
* meta fields that readers use have the right type and range;
* every sparse set (``<p>_offsets``, ``<p>_index``, ``<p>_q``, ``<p>_scale``, the CSR of
  ``bake.transport``): offsets start at 0, never decrease and end at ``len(index)``;
  ``0 <= index < size`` (meta ``size``); ``|q| <= 2^(bits-1) - 1`` (meta ``bits``);
  scales finite with ``|scale| <= MAX_SCALE``;
* other CSR rows (``rows``: ``<p>_offsets`` over a named array, the vertex visibility's
  edge refinement ``sub_*``): the same offset rules;
* other arrays: floats finite and inside their range, integers inside theirs.

``check_header`` needs only the header (dtypes, shapes, meta), so it runs before any
array is read; ``check_arrays`` adds the value checks. Both raise ``EntryInvalid``, an
``EntryDamaged``, with a one-line reason. A stage without a schema is not checked. The
store serves other callers too, so by default a schema applies to an entry that *claims*
it: one that holds any of the schema's arrays or required meta fields. Data of another
kind under a bake stage's name (none of them) is left alone; the bake cannot use it and
its readers stop at the first missing field. ``claimed_only=False`` checks regardless
(the relight loader does, before its kernels run). Every check is a bounded,
vectorised numpy pass: nothing here can loop forever.

This package must not import ``bake`` or ``app`` (beyond ``bake.errors``), so the
limits below restate the bake's own rules (``translume.material``, ``bake.transport``).
``docs/cache-format.md`` section 8 lists the same schemas; keep the two in step.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from typing import Any

import numpy as np

from .format import EntryDamaged

#: Largest coordinate magnitude (mesh units or mm): squares and sums of squares of
#: coordinate differences stay far inside float32.
MAX_COORD = 1e12
#: Largest scale magnitude of a sparse set. Stored transport scales are about 1e-5
#: (peak coefficient / m^2 of dimensionless transport); this leaves a factor of 1e8
#: and keeps every float32 product of the relight kernels finite.
MAX_SCALE = 1e3
#: Largest magnitude of a tabulated function (phase factors h_k, g_k).
MAX_TABLE = 1e6
#: Nodes of the phase factors' radial tables and their largest azimuthal order
#: (``bake.phase.TABLE_NODES`` and ``bake.phase.MAX_MODE``; a test checks they agree). An
#: integer range's upper bound is exclusive, hence ``MAX_PHASE_MODE + 1`` below.
PHASE_NODES = 1025
MAX_PHASE_MODE = 24
#: Relative index of refraction, as ``translume.material.Material`` accepts it.
ETA_RANGE = (0.5, 3.0)
#: Per-channel total diffuse reflectance (physically at most 1).
ALBEDO_RANGE = (0.0, 10.0)
#: Largest scattering coefficient (mm^-1) in a meta field.
MAX_COEFFICIENT = 1e6
#: Largest basis size (indices are uint16).
MAX_BASIS = 1 << 16
BITS = (6, 7, 8)


class EntryInvalid(EntryDamaged):
    """An entry whose bytes are intact but whose content breaks its stage's schema."""

    def __init__(self, reason: str) -> None:
        super().__init__(f"invalid content: {reason}")


def _sparse(prefix: str, rows: str, q_cols: tuple[Any, ...] = (), scale_cols: tuple[Any, ...] = ()
            ) -> list[tuple[str, str, tuple[Any, ...]]]:
    nnz = f"nnz_{prefix}"
    return [(f"{prefix}_offsets", "<i8", (f"{rows}+1",)),
            (f"{prefix}_index", "<u2", (nnz,)),
            (f"{prefix}_q", "|i1", (nnz, *q_cols)),
            (f"{prefix}_scale", "<f4", (rows, *scale_cols))]


#: Per stage: ``arrays`` (name, dtype, dims) in binding order (a name ending in ``?`` is
#: optional: checked when present); ``sparse`` the prefixes of
#: its sparse sets; ``rows`` prefix -> arrays: other CSR offsets ``<prefix>_offsets`` over those
#: arrays (all present or none; the first is the row data); ``values`` name -> (lo, hi): floats finite with lo <= x <= hi (None:
#: unbounded), integers lo <= x < hi (hi may name a dimension); ``meta`` key -> kind
#: (``"kind=DIM"``: also equal to that dimension; a key ending in ``?`` is optional);
#: ``minimum`` dimension -> smallest value.
SCHEMAS: dict[str, dict[str, Any]] = {
    "transport": {
        "arrays": [("vertices", "<f4", ("V", 3)), ("normals", "<f4", ("V", 3)),
                   ("triangles", "<i4", ("F", 3)), *_sparse("td", "V", (3,), (3,))],
        "sparse": ("td",),
        "values": {"vertices": (-MAX_COORD, MAX_COORD), "normals": (None, None),
                   "triangles": (0, "V")},
        "meta": {"size": "size", "bits": "bits", "vertices": "count=V", "triangles": "count=F",
                 "samples": "count", "stages": "stages", "wavelet?": "str", "material?": "material",
                 "mesh?": "str", "unit_mm?": "positive", "irradiance_key?": "str"},
        "minimum": {"V": 1, "F": 1},
    },
    "single": {
        "arrays": [("phase_light", "<f4", ("K", PHASE_NODES)), ("phase_view", "<f4", ("K", PHASE_NODES)),
                   ("phase_modes", "<i4", ("K",)), *_sparse("ss", "V", ("K|3K",), ("3K",)), *_sparse("bl", "V"),
                   ("vis16?", "|u1", ("V", 192)), ("thickness?", "<f4", ("V",)), ("open_sky?", "|u1", ("V", 2))],
        "sparse": ("ss", "bl"),
        "values": {"phase_light": (-MAX_TABLE, MAX_TABLE), "phase_view": (-MAX_TABLE, MAX_TABLE),
                   "phase_modes": (-MAX_PHASE_MODE, MAX_PHASE_MODE + 1), "thickness?": (0.0, MAX_COORD),
                   "open_sky?": (0, 2)},
        "meta": {"phase_terms": "count=K", "size": "size", "bits": "bits", "vertices": "count=V",
                 "stages": "stages", "phase_error": "number", "phase_rho_max": "radius", "eta?": "eta", "albedo?": "albedo",
                 "g?": "g", "sigma_s?": "coefficients", "sigma_t?": "coefficients",
                 "colour_factored?": "bool", "vertex_visibility_key?": "str"},
        "minimum": {"V": 1, "K": 1},
    },
    "vertex-visibility": {
        "arrays": [("vis16", "|u1", ("V", 192)), ("thickness", "<f4", ("V",)),
                   ("sub_offsets?", "<i8", ("V+1",)), ("sub_texel?", "<u2", ("nnz_sub",)),
                   ("sub_bits?", "|u1", ("nnz_sub",))],
        "rows": {"sub": ("sub_texel", "sub_bits")},
        "values": {"thickness": (0.0, MAX_COORD), "sub_texel?": (0, 1536), "sub_bits?": (0, 16)},
        "meta": {"vertices": "count=V", "resolution?": "count", "shadows?": "bool"},
    },
    "irradiance": {
        "arrays": [("points", "<f8", ("S", 3)), ("normals", "<f8", ("S", 3)), ("areas", "<f8", ("S",)),
                   *_sparse("e", "S")],
        "sparse": ("e",),
        "values": {"points": (-MAX_COORD, MAX_COORD), "normals": (None, None), "areas": (0.0, None)},
        "meta": {"samples": "count=S", "spacing_mm": "positive", "size": "size", "bits": "bits",
                 "group?": "str", "wavelet?": "str", "offset_mm?": "number"},
    },
}

_DIM = re.compile(r"(\d*)([A-Za-z]\w*)(\+1)?")


def _is_int(v: Any) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def _is_number(v: Any) -> bool:
    return (_is_int(v) or isinstance(v, (float, np.floating))) and math.isfinite(float(v))


def _meta_ok(kind: str, v: Any) -> bool:
    """Whether meta value ``v`` is of ``kind`` (see SCHEMAS)."""
    if kind == "count":
        return _is_int(v) and v >= 0
    if kind == "size":
        return _is_int(v) and 1 <= v <= MAX_BASIS
    if kind == "bits":
        return _is_int(v) and v in BITS
    if kind == "number":
        return _is_number(v)
    if kind == "positive":
        return _is_number(v) and v > 0
    if kind == "radius":  # sin of the refraction cone's half-angle, 1 / eta with eta in ETA_RANGE (or 1)
        return _is_number(v) and 1.0 / ETA_RANGE[1] - 1e-9 <= v <= 1
    if kind == "eta":
        return _is_number(v) and ETA_RANGE[0] <= v <= ETA_RANGE[1]
    if kind == "albedo":
        return (isinstance(v, (list, tuple)) and len(v) == 3
                and all(_is_number(x) and ALBEDO_RANGE[0] <= x <= ALBEDO_RANGE[1] for x in v))
    if kind == "coefficients":
        return (isinstance(v, (list, tuple)) and len(v) == 3
                and all(_is_number(x) and 0 <= x <= MAX_COEFFICIENT for x in v))
    if kind == "g":
        return _is_number(v) and -1 < v < 1
    if kind == "str":
        return isinstance(v, str)
    if kind == "bool":
        return isinstance(v, (bool, np.bool_))
    if kind == "stages":
        return isinstance(v, Mapping) and all(isinstance(s, Mapping) for s in v.values())
    if kind == "material":
        return isinstance(v, Mapping) and ("eta" not in v or _meta_ok("eta", v["eta"]))
    raise ValueError(f"unknown meta kind {kind!r}")  # pragma: no cover - a schema bug


def _dim_ok(spec: Any, got: int, env: dict[str, int]) -> bool:
    """Whether extent ``got`` matches ``spec``; binds an unbound named dimension."""
    if _is_int(spec):
        return got == spec
    for alt in str(spec).split("|"):
        m = _DIM.fullmatch(alt)
        if m is None:  # pragma: no cover - a schema bug
            raise ValueError(f"bad dimension {spec!r}")
        mult, name, plus = int(m[1] or 1), m[2], 1 if m[3] else 0
        if name in env:
            if got == mult * env[name] + plus:
                return True
        elif got >= plus and (got - plus) % mult == 0:
            env[name] = (got - plus) // mult
            return True
    return False


def _schema(stage: str, meta: Mapping[str, Any], names: set[str], claimed_only: bool
            ) -> dict[str, Any] | None:
    """The schema that applies to an entry of ``stage`` with these meta keys and arrays."""
    schema = SCHEMAS.get(stage)
    if schema is None or not claimed_only:
        return schema
    required = {k for k in schema["meta"] if not k.endswith("?")}
    if names & {a[0] for a in schema["arrays"] if not a[0].endswith("?")} or required & set(meta):
        return schema
    return None


def check_header(stage: str, meta: Mapping[str, Any], layout: Mapping[str, tuple[str, tuple[int, ...]]],
                 *, require: bool = True, claimed_only: bool = True) -> dict[str, int]:
    """Check dtypes, shapes and meta of an entry of ``stage`` from ``layout`` (array name ->
    (dtype string, shape)). Returns the bound dimensions plus ``size`` and ``bits`` when
    the meta gives them. ``require=False`` tolerates missing meta fields (for entries
    assembled in memory); present ones are still checked. Raises ``EntryInvalid``.
    """
    if not isinstance(meta, Mapping):
        raise EntryInvalid("meta is not an object")
    schema = _schema(stage, meta, set(layout), claimed_only)
    env: dict[str, int] = {}
    if schema is None:
        return env
    for name, dtype, dims in schema["arrays"]:
        optional = name.endswith("?")
        name = name.rstrip("?")
        if name not in layout:
            if optional:
                continue
            raise EntryInvalid(f"{stage} entry has no array {name!r}")
        got_dtype, shape = layout[name]
        if got_dtype != dtype:
            raise EntryInvalid(f"array {name!r} has dtype {got_dtype}, expected {dtype}")
        if len(shape) != len(dims):
            raise EntryInvalid(f"array {name!r} has {len(shape)} dimensions, expected {len(dims)}")
        for axis, (spec, got) in enumerate(zip(dims, shape)):
            if not _dim_ok(spec, int(got), env):
                raise EntryInvalid(f"array {name!r} has shape {tuple(shape)}: axis {axis} should be "
                                   f"{spec} ({', '.join(f'{k}={v}' for k, v in env.items()) or 'unbound'})")
    for dim, low in schema.get("minimum", {}).items():
        if env.get(dim, low) < low:
            raise EntryInvalid(f"{stage} entry has {dim} = {env[dim]}, at least {low} needed")
    for key, spec in schema["meta"].items():
        optional = key.endswith("?")
        key = key.rstrip("?")
        kind, _, dim = spec.partition("=")
        if key not in meta:
            if require and not optional:
                raise EntryInvalid(f"meta field {key!r} is missing")
            continue
        value = meta[key]
        if not _meta_ok(kind, value):
            raise EntryInvalid(f"meta field {key!r} = {_short(value)} is not a valid {kind}")
        if dim and value != env.get(dim):
            raise EntryInvalid(f"meta field {key!r} = {value}, but the arrays have {dim} = {env.get(dim)}")
    for key in ("size", "bits"):
        if key in meta and _meta_ok(key, meta[key]):
            env[key] = int(meta[key])
    return env


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _first(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask.reshape(-1))[0])


def _check_range(name: str, a: np.ndarray, lo: Any, hi: Any, env: Mapping[str, int]) -> None:
    if a.size == 0:
        return
    flat = a.reshape(-1)
    if a.dtype.kind == "f":
        bad = ~np.isfinite(flat)
        if bad.any():
            i = _first(bad)
            raise EntryInvalid(f"{name}[{i}] = {flat[i]} is not finite")
        if lo is not None and flat.min() < lo or hi is not None and flat.max() > hi:
            i = _first((flat < lo if lo is not None else False) | (flat > hi if hi is not None else False))
            raise EntryInvalid(f"{name}[{i}] = {flat[i]:.6g} is outside [{lo}, {hi}]")
        return
    top = env[hi] if isinstance(hi, str) else hi
    if flat.min() < lo or flat.max() >= top:
        i = _first((flat < lo) | (flat >= top))
        raise EntryInvalid(f"{name}[{i}] = {flat[i]} is outside [{lo}, {top})")


def _check_sparse(prefix: str, arrays: Mapping[str, np.ndarray], env: Mapping[str, int]) -> None:
    index = arrays[f"{prefix}_index"]
    _check_offsets(prefix, arrays[f"{prefix}_offsets"], index, f"{prefix}_index")
    if "size" in env:
        _check_range(f"{prefix}_index", index, 0, env["size"], env)
    if "bits" in env:
        m = (1 << (env["bits"] - 1)) - 1
        _check_range(f"{prefix}_q", arrays[f"{prefix}_q"], -m, m + 1, env)
    _check_range(f"{prefix}_scale", arrays[f"{prefix}_scale"], -MAX_SCALE, MAX_SCALE, env)


def _check_offsets(prefix: str, offsets: np.ndarray, index: np.ndarray, index_name: str) -> None:
    """CSR row offsets: from 0, never decreasing, ending at the row data's length."""
    name = f"{prefix}_offsets"
    if offsets[0] != 0:
        raise EntryInvalid(f"{name}[0] = {offsets[0]}, expected 0")
    step = np.diff(offsets)
    if (step < 0).any():
        i = _first(step < 0)
        raise EntryInvalid(f"{name} decreases at row {i} ({offsets[i]} then {offsets[i + 1]})")
    if offsets[-1] != len(index):
        raise EntryInvalid(f"{name} ends at {offsets[-1]}, but {index_name} holds {len(index)} entries")


def check_arrays(stage: str, arrays: Mapping[str, Any], meta: Mapping[str, Any], *,
                 require: bool = True, claimed_only: bool = True) -> None:
    """Full check of an entry of ``stage``: ``check_header`` on the arrays' dtypes and
    shapes, then their values (sparse sets, ranges, finiteness). Raises ``EntryInvalid``."""
    arrs = {name: np.asarray(a) for name, a in arrays.items()}
    layout = {name: (a.dtype.str, a.shape) for name, a in arrs.items()}
    env = check_header(stage, meta, layout, require=require, claimed_only=claimed_only)
    schema = _schema(stage, meta, set(arrs), claimed_only)
    if schema is None:
        return
    for prefix in schema.get("sparse", ()):
        _check_sparse(prefix, arrs, env)
    for prefix, names in schema.get("rows", {}).items():
        present = [n for n in (f"{prefix}_offsets", *names) if n in arrs]
        if not present:
            continue  # an entry of an older bake version (the readers rebuild it)
        if len(present) < 1 + len(names):
            missing = sorted({f"{prefix}_offsets", *names} - set(present))
            raise EntryInvalid(f"has {', '.join(present)} but no {', '.join(missing)}")
        _check_offsets(prefix, arrs[f"{prefix}_offsets"], arrs[names[0]], names[0])
    for name, (lo, hi) in schema.get("values", {}).items():
        if name.rstrip("?") in arrs:
            _check_range(name.rstrip("?"), arrs[name.rstrip("?")], lo, hi, env)


__all__ = ["EntryInvalid", "SCHEMAS", "check_arrays", "check_header"]
