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


# ----------------------------------------------------------------------------- layout (no subprocess)

APP = Path(__file__).resolve().parents[1] / "app"


def _imports_from(path: Path):
    import ast

    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            yield node.module, [a.name for a in node.names]


def test_nothing_imports_private_names_of_the_cli():
    for path in APP.parent.glob("*/**/*.py"):
        if ".venv" in path.parts or "build" in path.parts:
            continue
        for module, names in _imports_from(path):
            if module.startswith("translume.app.cli"):
                assert not [n for n in names if n.startswith("_")], (path, module, names)


def test_one_cli_module_per_command_and_every_leaf_has_its_func():
    import argparse

    from translume.app.cli import COMMAND_MODULES, build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    assert {name.replace("-", "_") for name in sub.choices} == set(COMMAND_MODULES)  # bake-many: bake_many.py
    for name in COMMAND_MODULES:
        assert (APP / "cli" / f"{name}.py").is_file(), name

    def leaves(p):
        subs = [a for a in p._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs:
            yield p
        for a in subs:
            for child in a.choices.values():
                yield from leaves(child)

    for leaf in leaves(build_parser()):
        assert callable(leaf._defaults.get("func")), leaf.prog


def test_bake_defaults_are_the_bake_params_fields():
    import dataclasses
    import inspect

    from translume.app.cli import build_parser, params_from
    from translume.bake.pipeline import BakeParams
    from translume.bake.sampling import poisson_samples
    from translume.bake.transport import compress_transport

    for argv in (["bake", "teapot-small"], ["render", "teapot-small", "--out", "x.png"], ["view"],
                 ["bench", "quality"]):
        ns = build_parser().parse_args(argv)
        assert params_from(ns) == BakeParams(), argv
    defaults = {f.name: f.default for f in dataclasses.fields(BakeParams)}
    assert inspect.signature(poisson_samples).parameters["max_samples"].default == defaults["max_samples"]
    assert inspect.signature(compress_transport).parameters["wavelet"].default == defaults["wavelet"]


def test_one_error_formatter():
    from translume.errors import TranslumeError, one_line

    assert one_line(RuntimeError("first\nsecond")) == "first"
    assert one_line(KeyError()) == "KeyError"
    assert one_line(KeyError("k"), kind=True) == "KeyError: 'k'"
    assert one_line(TranslumeError("mine"), kind=True) == "mine"
    assert one_line("  text \n more") == "text" and one_line("") == ""
    for path in APP.glob("*.py"):
        text = path.read_text()
        assert "def _one_line" not in text and "def _error_line" not in text or path.name.startswith("gui"), path


def test_demo_runs_the_library_not_main(monkeypatch, tmp_path):
    import argparse

    from translume.app import cli, demo

    monkeypatch.setattr(cli, "main", lambda *a, **k: pytest.fail("demo called cli.main"))
    seen = {}

    def fake_bake(mesh, material, params, **kw):
        seen["bake"] = (mesh, material.name, params)
        raise SystemExit(0)

    monkeypatch.setattr("translume.bake.pipeline.bake", fake_bake)
    ns = argparse.Namespace(mesh="teapot-small", material="skin1", env="sun", out=None, headless=True,
                            cache_dir=str(tmp_path), progress="none", quiet=True, verbose=0)
    with pytest.raises(SystemExit):
        demo.run(ns)
    from translume.bake.pipeline import BakeParams

    assert seen["bake"] == ("teapot-small", "skin1", BakeParams())
