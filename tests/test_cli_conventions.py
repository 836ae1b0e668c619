"""Command-line conventions (issue 12, items 8-12): progress lines, -q/-v, exit codes,
SIGPIPE, --json everywhere, cache list/clear, defaults in --help, image outputs."""

import argparse
import json
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from translume.app.cli import build_parser, main
from translume.app.cli.cache import describe_entry
from tests.conftest import require_gl

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--max-samples", "300", "--no-single"]


def run(*args, cache, stdout=subprocess.PIPE, stderr=subprocess.PIPE):
    env = dict(os.environ, TRANSLUME_CACHE_DIR=str(cache))
    return subprocess.run([sys.executable, "-m", "translume.app.cli", *args], cwd=ROOT, env=env, stdout=stdout,
                          stderr=stderr, text=True, timeout=300)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("conventions-cache")


@pytest.fixture(scope="module")
def baked(cache):
    """One small bake, its stderr going to a file as in a log or CI."""
    log = cache.parent / "bake.log"
    with open(log, "w") as f:
        proc = run("bake", "teapot-small", *TINY, cache=cache, stderr=f)
    assert proc.returncode == 0, log.read_text()
    return log.read_text(), proc.stdout


# ----------------------------------------------------------------------------- 8: progress


def test_piped_bake_shows_one_line_per_stage_with_its_time(baked):
    err, out = baked
    lines = [ln for ln in err.splitlines() if re.match(r"translume: \S+ +[0-9.]+ s", ln)]
    stages = [ln.split()[1] for ln in lines]
    for stage in ("mesh", "sampling", "visibility", "octree", "integration", "compress"):
        assert stages.count(stage) == 1, err
    assert "\r" not in err  # no bar redraws in a log
    assert out.startswith("baked: teapot-small")


@pytest.mark.parametrize("flags", [["--progress", "none"], ["-q"]])
def test_progress_none_and_quiet_print_no_stage_lines(tmp_path, flags):
    proc = run("bake", "teapot-small", *TINY, "--force", *flags, cache=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert not re.search(r"translume: \S+ +[0-9.]+ s", proc.stderr)
    if "-q" in flags:
        assert proc.stderr == "" and proc.stdout == ""


def test_progress_bar_and_lines_modes(capsys):
    from translume.app.console import LineProgress, SilentProgress, TerminalProgress, make_progress, resolve_mode

    class Tty:
        def isatty(self):
            return True

    assert resolve_mode("auto", Tty()) == "bar"
    assert resolve_mode("auto", open(os.devnull, "w")) == "lines"
    assert isinstance(make_progress("bar"), TerminalProgress)
    assert isinstance(make_progress("lines"), LineProgress)
    assert isinstance(make_progress("bar", quiet=True), SilentProgress)
    p = make_progress("lines", verbose=1)
    p.start("visibility", 10)
    p.advance(10)
    p.finish("visibility", 1.5, False)
    p.finish("octree", 0.0, True)
    err = capsys.readouterr().err.splitlines()
    assert err[0].startswith("translume: visibility") and "started" in err[0]
    assert re.match(r"translume: visibility +1\.50 s +\(10 items\)", err[1])
    assert "reused" in err[2]
    with pytest.raises(SystemExit):
        build_parser().parse_args(["bake", "x", "--progress", "fancy"])


def test_waiting_for_another_process_lock_is_said_once(tmp_path, capsys):
    from translume.app.cli import store_from
    from translume.cache.store import CacheStore, make_key

    ns = argparse.Namespace(cache_dir=str(tmp_path), quiet=False)
    mine, other = store_from(ns), CacheStore(tmp_path)
    key = make_key("lock-wait")
    held = threading.Event()

    def hold():
        with other.lock("transport", key):
            held.set()
            time.sleep(0.3)

    for _ in range(2):
        t = threading.Thread(target=hold)
        t.start()
        held.wait()
        with mine.lock("transport", key):
            pass
        t.join()
        held.clear()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "waiting for another translume process" in err[0] and "transport" in err[0]


# ----------------------------------------------------------------------------- 9: -q/-v, exit codes, SIGPIPE


def _leaf_parsers(parser, name="translume"):
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield name, parser
    for action in subs:
        for sub_name, sub in action.choices.items():
            yield from _leaf_parsers(sub, f"{name} {sub_name}")


def test_every_command_takes_quiet_and_verbose():
    leaves = dict(_leaf_parsers(build_parser()))
    assert {"translume bake", "translume render", "translume cache", "translume materials",
            "translume bench bake", "translume doctor", "translume view"} <= set(leaves)
    for name, p in leaves.items():
        opts = {s for a in p._actions for s in a.option_strings}
        assert {"-q", "--quiet", "-v", "--verbose"} <= opts, name


def test_stdout_closed_early_is_a_silent_exit(tmp_path):
    env = dict(os.environ, TRANSLUME_CACHE_DIR=str(tmp_path))
    proc = subprocess.Popen([sys.executable, "-m", "translume.app.cli", "materials"], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # as `| head` does, before the command writes
    err = proc.stderr.read().decode()
    rc = proc.wait(timeout=120)
    assert "Broken pipe" not in err and "Errno 32" not in err and "Traceback" not in err, err
    assert rc == 141


def test_readme_documents_the_exit_codes_and_the_bake_json_keys():
    text = (ROOT / "README.md").read_text()
    section = text[text.index("Exit codes"):]
    for code in ("`0`", "`1`", "`2`", "`3`", "`141`"):
        assert code in section, code
    for key in ("cache_hit", "stages", "vertices", "samples", "bytes", "single_path", "phase_error"):
        assert f"`{key}`" in text, key


# ----------------------------------------------------------------------------- 10: scripting


@pytest.mark.parametrize("command", ["materials", "envs", "meshes"])
def test_listings_have_json(command, capsys):
    assert main([command, "--json"]) == 0
    items = json.loads(capsys.readouterr().out)
    assert isinstance(items, list) and items and all("name" in i for i in items)


def test_cache_list_describes_each_entry(baked, cache):
    proc = run("cache", "list", cache=cache)
    assert proc.returncode == 0, proc.stderr
    header, *rows = proc.stdout.splitlines()
    assert header.split()[:7] == ["stage", "key", "mesh", "material", "profile", "vertices", "date"]
    transport = next(r for r in rows if r.startswith("transport"))
    assert "teapot-small" in transport and "marble" in transport and "thin-dipole" in transport
    assert "3241" in transport and re.search(r"\d{4}-\d\d-\d\d \d\d:\d\d", transport)
    entries = json.loads(run("cache", "list", "--json", cache=cache).stdout)
    t = next(e for e in entries if e["stage"] == "transport")
    assert (t["mesh"], t["material"], t["profile"], t["vertices"]) == ("teapot-small", "marble", "thin-dipole", 3241)
    assert t["created"] and Path(t["path"]).exists()


def test_old_entries_without_a_description_still_list():
    old = {"mesh": "bunny", "vertices": 10, "material": {"name": "skin1"}, "params": {"profile": "burley"}}
    assert describe_entry(old) == {"mesh": "bunny", "unit_mm": None, "material": "skin1", "profile": "burley",
                                   "vertices": 10}
    assert describe_entry({}) == dict.fromkeys(("mesh", "unit_mm", "material", "profile", "vertices"))


def test_cache_verify_and_clear_json_and_dry_run(baked, cache, tmp_path):
    v = run("cache", "verify", "--json", cache=cache)
    rep = json.loads(v.stdout)
    assert v.returncode == 0 and rep["ok"] is True and rep["damaged"] == 0 and rep["entries"] >= 3
    dry = run("cache", "clear", "--dry-run", "--stage", "transport", "--json", cache=cache)
    d = json.loads(dry.stdout)
    assert dry.returncode == 0 and d["dry_run"] is True and d["would_remove"] == 1 and d["removed"] == 0
    assert Path(d["entries"][0]["path"]).exists()  # nothing removed
    text = run("cache", "clear", "--dry-run", cache=cache)
    assert "would remove" in text.stdout and "nothing removed" in text.stdout
    # a real clear, in a copy of its own so the module's cache stays
    other = tmp_path / "c"
    assert run("bake", "teapot-small", *TINY, "-q", cache=other).returncode == 0
    cleared = json.loads(run("cache", "clear", "--stage", "transport", "--json", cache=other).stdout)
    assert cleared["removed"] == 1 and cleared["dry_run"] is False
    assert not any(e["stage"] == "transport" for e in json.loads(run("cache", "list", "--json", cache=other).stdout))


@pytest.mark.parametrize("args, needle", [
    (["cache", "clear", "--stage", "bogus"], "bogus"),
    (["cache", "list", "--dry-run"], "--dry-run"),
    (["cache", "verify", "--stage", "transport"], "--stage"),
    (["bake", "teapot-small", "--progress", "fancy"], "--progress"),
])
def test_cache_and_progress_misuse_is_one_line_exit_2(tmp_path, capsys, args, needle):
    try:
        rc = main([*args, "--cache-dir", str(tmp_path)])
    except SystemExit as exc:  # argparse's usage errors
        rc = exc.code
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0]


# ----------------------------------------------------------------------------- 12: --help and images


def test_every_help_shows_its_defaults_once():
    leaves = dict(_leaf_parsers(build_parser()))
    render = leaves["translume render"].format_help()
    for opt, shown in (("--epsilon", "0.1"), ("--max-samples", "40000"), ("--visibility", "auto"),
                       ("--size", "640 480"), ("--samples", "4"), ("--terms", "128"), ("--progress", "auto"),
                       ("--light-terms", "6144")):
        block = render[render.index("\n  " + opt) + 1:]  # the option's entry, not the usage line
        block = block[:block.index("\n  -")] if "\n  -" in block else block
        assert f"default: {shown}" in " ".join(block.split()), (opt, block)
    for name, p in leaves.items():
        text = " ".join(p.format_help().split())
        assert "(default " not in text, name  # the old hand-written form is gone
        assert not re.search(r"default: [^)]*\(default: ", text), name


def test_render_json_alpha_and_formats(tmp_path, capsys):
    require_gl()
    from translume.assets.imageio import read_exr, read_image

    base = ["render", "teapot-small", *TINY, "--env", "sun", "--size", "64", "48", "--samples", "4",
            "--components", "multiple,specular", "--cache-dir", str(tmp_path / "c"), "-q"]
    assert main([*base, "--out", str(tmp_path / "a.png"), "--alpha", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    for key in ("out", "format", "mesh", "material", "env", "components", "size", "exposure", "alpha", "camera",
                "bake"):
        assert key in rep, key
    assert rep["alpha"] is True and rep["format"] == "png" and rep["bake"]["vertices"] == 3241
    rgb, a = read_image(tmp_path / "a.png", alpha=True)
    assert a[0, 0] == 0 and a[24, 32] == 255 and 0 < np.mean(a) < 255
    assert 0 < np.count_nonzero((a > 0) & (a < 255))  # soft silhouette from the coverage
    assert main([*base, "--out", str(tmp_path / "a.exr"), "--alpha"]) == 0
    lin, cov = read_exr(tmp_path / "a.exr", alpha=True)
    np.testing.assert_allclose(cov, a / 255.0, atol=0.5 / 255 + 1e-6)
    assert np.all(lin[cov == 0] == 0)  # premultiplied: nothing where nothing is covered
    for name in ("a.jpg", "a.tif"):
        assert main([*base, "--out", str(tmp_path / name)]) == 0
        assert read_image(tmp_path / name).shape == (48, 64, 3)
    assert main([*base, "--out", str(tmp_path / "b.jpg"), "--alpha"]) == 2
    assert "alpha" in capsys.readouterr().err
