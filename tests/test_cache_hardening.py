"""Crafted and fuzzed cache entries (issue 12): a clean rebuild or a clear error, never a crash.

Entries are forged with *valid* checksums (``scripts/fuzz_cache.forge``), as anyone who
can write to the cache folder could. ``translume render`` must treat an entry that breaks
its stage's schema (``cache.validate``) like a damaged one: one warning line, a
``.damaged`` copy, a rebuild, finite pixels; ``translume cache verify`` must flag it.
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from translume.app.cli import main
from tests.conftest import require_gl

REPO = Path(__file__).resolve().parents[1]
#: A cheap teapot-small bake; render must use the same options to hit its entries.
BAKE = ["--max-samples", "600", "--terms", "32", "--single-terms", "8"]


def _load_fuzz():
    spec = importlib.util.spec_from_file_location("fuzz_cache", REPO / "scripts" / "fuzz_cache.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("fuzz_cache", module)
    spec.loader.exec_module(module)
    return module


fuzz = _load_fuzz()


def forge_array(path: Path, name: str, edit) -> bytes:
    """Rewrite the entry at ``path`` with ``edit(array)`` in place of array ``name``, keeping
    its stage, key, meta and encodings and giving it valid checksums; returns the new bytes."""
    header, arrays = fuzz.read_entry(path)
    arrays[name] = arrays[name].copy()
    edit(arrays[name])
    fuzz.forge(path, header.stage, header.key, arrays, header.meta,
               {a.name for a in header.arrays if a.encoding == "zlib"})
    return path.read_bytes()


def _only_entry(root: Path, stage: str) -> Path:
    (path,) = (root / "v1" / stage).glob("*/*.tlc")
    return path


def _verify(root: Path, capsys) -> tuple[int, str]:
    capsys.readouterr()
    rc = main(["cache", "verify", "--cache-dir", str(root)])
    return rc, capsys.readouterr().out


# ----------------------------------------------------------------------- the crafted entries

@pytest.fixture(scope="module")
def teapot_cache(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("teapot") / "cache"
    assert main(["bake", "teapot-small", *BAKE, "--cache-dir", str(root)]) == 0
    return root


def _index_65535(a):
    a[len(a) // 2] = 65535


def _offset_1e12(a):
    a[len(a) // 2] = 10 ** 12


def _scale_nan_100(a):
    a[np.random.default_rng(0).choice(len(a), 100, replace=False)] = np.nan


CRAFTED = {"td_index": _index_65535, "td_offsets": _offset_1e12, "td_scale": _scale_nan_100}


@pytest.mark.parametrize("name", sorted(CRAFTED))
def test_crafted_transport_entry_is_flagged_then_rebuilt_by_render(name, teapot_cache, tmp_path, capsys):
    """td_index 65535, one td_offsets of 1e12, NaN td_scale on 100 vertices: verify flags the
    entry; render reports it in one line, keeps a .damaged copy, rebuilds, writes finite pixels."""
    require_gl()
    root = tmp_path / "cache"
    shutil.copytree(teapot_cache, root)
    path = _only_entry(root, "transport")
    forged = forge_array(path, name, CRAFTED[name])

    rc, out = _verify(root, capsys)
    assert rc == 1 and f"BAD  {path}: invalid content: {name}" in out, out
    assert out.count("BAD ") == 1

    image = tmp_path / "out.exr"
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "translume.app.cli", "render", "teapot-small", "--env", "park", *BAKE,
                           "--size", "32", "32", "--samples", "1", "--cache-dir", str(root), "--out", str(image)],
                          capture_output=True, text=True, cwd=REPO, env=dict(os.environ), timeout=600)
    print(f"\n{name}: render with a rebuild took {time.perf_counter() - t0:.1f} s")
    assert proc.returncode == 0, proc.stderr  # a crash would be 139 / -11
    assert "Traceback" not in proc.stderr
    reports = [ln for ln in proc.stderr.splitlines() if "is unusable" in ln]
    assert len(reports) == 1 and f"invalid content: {name}" in reports[0], proc.stderr
    assert reports[0].startswith("translume: warning: cache entry transport/")
    from translume.assets.imageio import read_exr

    pixels = read_exr(image)
    assert pixels.shape == (32, 32, 3) and np.isfinite(pixels).all() and pixels.max() > 0
    assert path.with_name(path.name + ".damaged").read_bytes() == forged
    rc, out = _verify(root, capsys)
    assert rc == 0 and "BAD" not in out, out


# ----------------------------------------------------------------------- every stage, in process

@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """The fuzz script's tiny bake (icosphere, 42 vertices, 2 phase terms)."""
    return fuzz.make_small_bake(tmp_path_factory.mktemp("small"))


def _copy(small, dst: Path) -> dict[str, Path]:
    shutil.copytree(small.root, dst)
    return {st: dst / p.relative_to(small.root) for st, p in small.paths.items()}


def _set(index, value):
    def edit(a):
        a.reshape(-1)[index] = value
    return edit


STAGE_CASES = {
    "transport-triangle": ("transport", "triangles", _set(5, -1), "triangles[5] = -1"),
    "transport-normal-inf": ("transport", "normals", _set(7, np.inf), "normals[7] = inf"),
    "single-index": ("single", "ss_index", _set(3, 65535), "ss_index[3] = 65535"),
    "single-scale-nan": ("single", "bl_scale", _set(0, np.nan), "bl_scale[0] = nan"),
    "single-offsets": ("single", "ss_offsets", _set(9, 10 ** 12), "ss_offsets decreases"),
    "single-code": ("single", "ss_q", _set(2, -128), "ss_q[2] = -128"),
    "single-thickness": ("single", "thickness", _set(1, -1.0), "thickness[1] = -1"),
    "visibility-thickness": ("vertex-visibility", "thickness", _set(4, np.nan), "thickness[4] = nan"),
    "irradiance-offsets": ("irradiance", "e_offsets", _set(-1, 10 ** 12), "e_offsets ends at"),
    "irradiance-area": ("irradiance", "areas", _set(0, -np.inf), "areas[0] = -inf"),
}


@pytest.mark.parametrize("case", sorted(STAGE_CASES))
def test_crafted_entry_of_each_stage_is_flagged_and_read_as_a_miss(case, small, tmp_path, capsys):
    from translume.cache.store import CacheStore

    stage, name, edit, reason = STAGE_CASES[case]
    paths = _copy(small, tmp_path / "cache")
    forge_array(paths[stage], name, edit)
    messages = []
    store = CacheStore(tmp_path / "cache", on_warning=messages.append)
    (bad,) = [(p, why) for p, ok, why in store.verify() if not ok]
    assert bad[0] == paths[stage] and reason in bad[1], bad
    assert store.load(stage, small.keys[stage]) is None
    assert len(messages) == 1 and "invalid content" in messages[0] and "\n" not in messages[0]
    rc, out = _verify(tmp_path / "cache", capsys)
    assert rc == 1 and out.count("BAD ") == 1 and reason in out


def test_shape_dtype_and_meta_forgeries_are_caught_from_the_header(small, tmp_path):
    from translume.cache.store import CacheStore

    paths = _copy(small, tmp_path / "cache")
    header, arrays = fuzz.read_entry(paths["transport"])
    forgeries = {
        "'td_index' has dtype <i8": (dict(arrays, td_index=arrays["td_index"].astype(np.int64)), header.meta),
        "'td_q' has shape": (dict(arrays, td_q=arrays["td_q"][:-1]), header.meta),
        "'td_scale' has 1 dimensions": (dict(arrays, td_scale=arrays["td_scale"].reshape(-1)), header.meta),
        "no array 'td_q'": ({k: v for k, v in arrays.items() if k != "td_q"}, header.meta),
        "'vertices' = 41": (arrays, dict(header.meta, vertices=41)),
        "'size' = 99999": (arrays, dict(header.meta, size=99999)),
        "'stages'": (arrays, dict(header.meta, stages={"mesh": 1})),
        "'material'": (arrays, dict(header.meta, material={"eta": 40})),
    }
    for reason, (arrs, meta) in forgeries.items():
        fuzz.forge(paths["transport"], "transport", small.keys["transport"], arrs, meta)
        messages = []
        store = CacheStore(tmp_path / "cache", on_warning=messages.append)
        assert "transport" not in {i.stage for i in store.list()}  # the header alone shows it
        assert store.load("transport", small.keys["transport"]) is None
        assert len(messages) == 2 and reason in messages[-1], (reason, messages)


def test_rebuilt_transport_and_single_entries_keep_a_damaged_copy(small, tmp_path):
    """Item 7: the bake loads, then saves; the store moves what it found unusable aside first."""
    from translume.bake.pipeline import bake
    from translume.cache.store import CacheStore

    paths = _copy(small, tmp_path / "cache")
    forged = forge_array(paths["single"], "ss_scale", _set(0, np.nan))
    data = bytearray(paths["transport"].read_bytes())
    data[-5] ^= 0xFF  # plain damage: a checksum mismatch
    paths["transport"].write_bytes(bytes(data))
    messages = []
    store = CacheStore(tmp_path / "cache", on_warning=messages.append)
    res = bake(small.mesh, small.material, small.params, store=store)
    assert not res.cache_hit and len(messages) == 2
    assert paths["single"].with_name(paths["single"].name + ".damaged").read_bytes() == forged
    assert paths["transport"].with_name(paths["transport"].name + ".damaged").read_bytes() == bytes(data)
    assert all(ok for _, ok, _ in store.verify())
    again = bake(small.mesh, small.material, small.params, store=CacheStore(tmp_path / "cache"))
    assert again.cache_hit


def test_save_moves_aside_only_the_file_it_found_damaged(tmp_path):
    from translume.cache.store import CacheStore, make_key

    key = make_key("hardening", 1)
    a, b = CacheStore(tmp_path / "c", on_warning=lambda m: None), CacheStore(tmp_path / "c")
    path = a.save("misc", key, {"x": np.arange(4.0)}, {}).path
    path.write_bytes(path.read_bytes()[:-3])  # damaged
    assert a.load("misc", key) is None
    b.save("misc", key, {"x": np.ones(4)}, {})  # someone else repaired it meanwhile
    a.save("misc", key, {"x": np.zeros(4)}, {})
    assert not path.with_name(path.name + ".damaged").exists()
    damaged = path.read_bytes()[:-3]
    path.write_bytes(damaged)
    assert a.load("misc", key) is None
    a.save("misc", key, {"x": np.zeros(4)}, {})
    assert path.with_name(path.name + ".damaged").read_bytes() == damaged
    assert a.load("misc", key) is not None


def test_load_transport_refuses_unsound_arrays_given_in_memory(small):
    """Entries that did not come through the store are checked too, before the kernels."""
    from translume.app.relight import TransportError, load_transport

    arrays = dict(small.arrays["transport"])
    good = SimpleNamespace(entry=SimpleNamespace(arrays=arrays, meta=small.meta["transport"]), single=None)
    assert len(load_transport(good).vertices) == 42
    for name, value in (("td_index", 6144), ("td_offsets", -3), ("td_scale", np.nan), ("triangles", 42)):
        bad = {**arrays, name: arrays[name].copy()}
        bad[name].reshape(-1)[1] = value
        with pytest.raises(TransportError, match="unusable bake: invalid content"):
            load_transport(SimpleNamespace(entry=SimpleNamespace(arrays=bad, meta=small.meta["transport"]),
                                           single=None))


# ----------------------------------------------------------------------- fuzz

def test_fuzz_1000_random_mutations(small):
    """1,000 cases of scripts/fuzz_cache.py (bytes, and arrays or meta re-checksummed): each
    ends in a rebuild, a clear error or finite shading; a crash or hang would end the run."""
    rep = fuzz.fuzz(small, 1000, seed=20260412, case_timeout=60)
    print("\n" + rep.summary())
    assert rep.failures == [] and rep.cases == 1000
    assert rep.outcomes["rebuild"] > 300 and rep.outcomes["ok"] > 100  # both paths exercised
    assert all(p.read_bytes() == small.pristine[st] for st, p in small.paths.items())  # restored


def test_fuzz_script_command_line(small, capsys):
    assert fuzz.main(["--count", "25", "--seed", "7", "--workdir", str(small.root.parent)]) == 0
    out = capsys.readouterr().out
    assert "25 cases in" in out and "failure 0" in out
