"""The ``translume`` command as a user runs it: a real subprocess, JSON reports, exit codes.

Bakes use teapot-small with a low sample cap so each takes a few seconds.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

SMALL = ["--max-samples", "1200"]


def translume(*args: str, cache: Path | None = None, check: bool = True) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    if cache is not None:
        env["TRANSLUME_CACHE_DIR"] = str(cache)
    proc = subprocess.run([sys.executable, "-m", "translume.app.cli", *args], capture_output=True, text=True,
                          env=env, timeout=600)
    if check and proc.returncode != 0:
        raise AssertionError(f"translume {' '.join(args)} failed ({proc.returncode}): {proc.stderr}")
    return proc


def bake_json(cache: Path, *args: str) -> dict:
    proc = translume("bake", "teapot-small", *SMALL, *args, "--json", cache=cache)
    lines = [ln for ln in proc.stdout.splitlines() if ln.strip()]
    assert len(lines) == 1, f"--json must print exactly one line, got {proc.stdout!r}"
    return json.loads(lines[0])


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("cli-cache")


@pytest.fixture(scope="module")
def first(cache) -> dict:
    return bake_json(cache, "--material", "marble")


def test_bake_json_report_fields(first, cache):
    for key in ("cache_path", "cache_hit", "seconds", "stages", "vertices", "triangles", "samples", "bytes"):
        assert key in first, key
    assert first["cache_hit"] is False
    assert first["vertices"] == 3241 and first["triangles"] > 6000
    assert 0 < first["samples"] <= 1200
    assert Path(first["cache_path"]).exists()
    assert Path(first["cache_path"]).resolve().is_relative_to(cache.resolve())
    assert first["bytes"] > 0
    for name in ("sampling", "visibility", "irradiance", "octree", "integration"):
        assert first["stages"][name]["reused"] is False
        assert first["stages"][name]["seconds"] >= 0


def test_second_bake_is_a_cache_hit(first, cache):
    again = bake_json(cache, "--material", "marble")
    assert again["cache_hit"] is True
    assert again["cache_path"] == first["cache_path"]
    assert all(st["reused"] for st in again["stages"].values())
    assert (again["vertices"], again["samples"], again["bytes"]) == (first["vertices"], first["samples"],
                                                                     first["bytes"])


def test_material_change_reuses_visibility(first, cache):
    skin = bake_json(cache, "--material", "skin1")
    assert skin["cache_hit"] is False
    assert skin["cache_path"] != first["cache_path"]
    assert skin["stages"]["visibility"]["reused"] is True
    assert skin["stages"]["sampling"]["reused"] is True
    assert skin["stages"]["integration"]["reused"] is False


def test_damaged_cache_entry_is_detected_and_rebuilt(tmp_path):
    cache = tmp_path / "c"
    rep = bake_json(cache, "--material", "skin2")
    path = Path(rep["cache_path"])
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid:mid + 64] = bytes(64)  # zero a block inside the arrays
    path.write_bytes(bytes(data))
    verify = translume("cache", "verify", cache=cache, check=False)
    assert verify.returncode != 0 and "damaged" in (verify.stdout + verify.stderr).lower()
    proc = translume("bake", "teapot-small", *SMALL, "--material", "skin2", "--json", cache=cache)
    again = json.loads(proc.stdout)
    assert again["cache_hit"] is False  # not silently used
    assert "translume: warning" in proc.stderr
    assert Path(again["cache_path"]).read_bytes() != bytes(data)
    third = bake_json(cache, "--material", "skin2")
    assert third["cache_hit"] is True
    assert translume("cache", "verify", cache=cache).returncode == 0


@pytest.mark.parametrize("args, needle", [
    (["bake", "no-such-mesh.obj"], "no-such-mesh.obj"),
    (["bake", "teapot-small", "--material", "unobtainium"], "unobtainium"),
    (["bake", "teapot-small", "--bits", "5"], "--bits"),
    (["bake", "teapot-small", "--wavelet", "daub4"], "--wavelet"),
    (["bake", "teapot-small", "--resolution", "128"], "--wavelet haar"),
    (["bake", "teapot-small", "--unit-mm", "-1"], "unit"),
    (["bake", "teapot-small", "--sigma-s", "1", "1"], "--sigma-s"),
    (["bake", "teapot-small", "--frobnicate"], "frobnicate"),
    (["bake", "BROKEN"], "could not be read"),
    (["nonsense"], "nonsense"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, args, needle):
    if "BROKEN" in args:
        broken = tmp_path / "broken.obj"
        broken.write_text("v 0 0 0\nv 1 0 0\nf 1 2 7\nthis is not obj\n")
        args = [str(broken) if a == "BROKEN" else a for a in args]
    proc = translume(*args, cache=tmp_path / "c", check=False)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("translume") and "error" in lines[0]
    assert needle.lower() in lines[0].lower()
    assert "Traceback" not in proc.stderr


def test_listings(tmp_path):
    mats = translume("materials").stdout
    for name in ("marble", "skin1", "wholemilk", "paper-teapot"):
        assert name in mats
    assert "teapot-small" in translume("meshes").stdout
    envs = translume("envs").stdout
    assert "park" in envs
    listing = translume("cache", "list", "--json", cache=tmp_path / "empty")
    assert json.loads(listing.stdout) in ([], {"entries": []}) or "entries" in listing.stdout
