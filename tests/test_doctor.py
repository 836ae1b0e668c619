"""`translume doctor`: the report, the one-line fixes and the exit status.

The subprocess probes (EGL, Vulkan, Embree, numba) are replaced by canned results in most
tests (fast, no GPU or display needed); two tests run the real command: once as it is
(headless: the missing display is a warning, the exit status stays 0), once with EGL made
unavailable (no EGL vendor library for glvnd) and a cache folder under a regular file.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from translume.app import doctor

ROOT = Path(__file__).resolve().parents[1]

GOOD_VULKAN = ({"loader": True, "devices": [{"name": "llvmpipe (LLVM 15.0.6, 256 bits)", "type": 4,
                                             "vendor": 0x10005, "api": "1.3.230"}]}, "")
GOOD_EMBREE = ({"open3d": "0.20.0", "triangles": 1520, "rays": 100000, "seconds": 0.01, "hit_fraction": 1.0}, "")
GOOD_NUMBA = ({"numba": "0.68.1", "import_s": 0.3, "compile_s": 0.2, "value": 45.0, "cache_dir": "", "omp": True}, "")


@pytest.fixture
def canned(monkeypatch, tmp_path):
    """Every probe succeeds (llvmpipe everywhere); no display; a fresh cache folder."""
    monkeypatch.setattr(doctor, "probe_egl", lambda timeout: (True, "llvmpipe (LLVM 15.0.6, 256 bits) (GL 450)"))
    monkeypatch.setattr(doctor, "probe_vulkan", lambda timeout: GOOD_VULKAN)
    monkeypatch.setattr(doctor, "probe_embree", lambda timeout: GOOD_EMBREE)
    monkeypatch.setattr(doctor, "probe_numba", lambda timeout: GOOD_NUMBA)
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "numba"))
    monkeypatch.setenv("TRANSLUME_CACHE_DIR", str(tmp_path / "cache"))
    return monkeypatch


def _run(capsys, *argv) -> tuple[int, str]:
    from translume.app.cli import build_parser

    ns = build_parser().parse_args(["doctor", *argv])
    code = doctor.cmd_doctor(ns)
    return code, capsys.readouterr().out


def _line(out: str, name: str) -> tuple[str, str]:
    """The check's line and the line after it (its fix, if any)."""
    lines = out.splitlines()
    for i, ln in enumerate(lines):
        parts = ln.split()
        if len(parts) > 1 and parts[1] == name:
            return ln, lines[i + 1] if i + 1 < len(lines) else ""
    raise AssertionError(f"no {name!r} line in:\n{out}")


def test_doctor_is_registered_on_the_cli():
    from translume.app.cli import build_parser

    ns = build_parser().parse_args(["doctor", "--json", "--cache-dir", "x", "--timeout", "5"])
    assert (ns.command, ns.json, ns.cache_dir, ns.timeout) == ("doctor", True, "x", 5.0)
    assert ns.func is doctor.cmd_doctor


def test_all_good_headless_is_ready_with_a_display_warning(canned, capsys):
    code, out = _run(capsys)
    assert code == 0
    for name in ("python", "packages", "egl", "vulkan", "embree", "numba", "cache", "extra:test"):
        assert _line(out, name)[0].split()[0] in ("ok", "warn", "note"), name
    assert _line(out, "egl")[0].split()[0] == "ok" and "software rasteriser, no GPU" in out
    assert "via" in _line(out, "vulkan")[0] or "ICD files" in _line(out, "vulkan")[0]
    line, fix = _line(out, "display")
    assert line.split()[0] == "warn" and "render works without one" in line
    assert "-> for `view` set DISPLAY" in fix and "xvfb-run" in fix
    assert "10.0 Mrays/s" in _line(out, "embree")[0]
    assert "render: ready; view: ready, once a display is available" in out


def test_missing_egl_fails_with_what_to_install(canned, capsys):
    canned.setattr(doctor, "probe_egl", lambda timeout: (
        False, "EGL context unavailable: Exception: requested device index 0, but found 0 devices"))
    code, out = _run(capsys)
    assert code == 1
    line, fix = _line(out, "egl")
    assert line.split()[0] == "FAIL" and "found 0 devices" in line
    assert fix.strip().startswith("-> install Mesa's EGL") and "libegl1 libgl1-mesa-dri" in fix
    assert "render: NOT ready (needs egl); view: NOT ready (needs egl)" in out


def test_unwritable_cache_fails(canned, capsys, tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    code, out = _run(capsys, "--cache-dir", str(blocker / "sub"))
    assert code == 1
    line, fix = _line(out, "cache")
    assert line.split()[0] == "FAIL" and f"{blocker} is not a folder" in line and "(--cache-dir)" in line
    assert "-> pass --cache-dir DIR or set TRANSLUME_CACHE_DIR to a writable folder" in fix
    assert "render: NOT ready (needs cache)" in out


def test_cache_from_the_environment_variable_is_checked(canned, capsys):
    canned.setenv("TRANSLUME_CACHE_DIR", "/proc/translume-cache")  # cannot be created, even as root
    code, out = _run(capsys, "--json")
    report = json.loads(out)
    cache = next(c for c in report["checks"] if c["name"] == "cache")
    assert code == 1 == report["exit_code"] and cache["status"] == "fail"
    assert cache["data"]["source"] == "$TRANSLUME_CACHE_DIR" and cache["data"]["writable"] is False
    assert report["render_ready"] is False


def test_cache_entries_and_free_space_are_reported(canned, capsys, tmp_path):
    import numpy as np

    from translume.cache.store import CacheStore

    CacheStore(tmp_path / "cache").save("demo", "ab" * 16, {"x": np.zeros(4)}, {"n": 1})
    code, out = _run(capsys, "--json")
    cache = next(c for c in json.loads(out)["checks"] if c["name"] == "cache")
    assert code == 0 and cache["status"] == "ok"
    assert cache["data"]["entries"] == 1 and cache["data"]["free_bytes"] > 0
    assert cache["data"]["path"] == str(tmp_path / "cache")


def test_missing_vulkan_fails_view_only(canned, capsys):
    canned.setattr(doctor, "probe_vulkan", lambda timeout: ({"loader": False, "error": "libvulkan.so.1: cannot "
                                                             "open shared object file"}, ""))
    code, out = _run(capsys)
    assert code == 1
    line, fix = _line(out, "vulkan")
    assert line.split()[0] == "FAIL" and "libvulkan1 mesa-vulkan-drivers" in fix
    assert "render: ready; view: NOT ready (needs vulkan)" in out


def test_no_vulkan_device_names_the_icd_variable(canned, capsys, tmp_path):
    canned.setenv("VK_ICD_FILENAMES", str(tmp_path / "none.json"))
    canned.setattr(doctor, "probe_vulkan", lambda timeout: ({"loader": True, "error": "vkCreateInstance returned -9"},
                                                            ""))
    code, out = _run(capsys)
    line, fix = _line(out, "vulkan")
    assert code == 1 and "$VK_ICD_FILENAMES" in line and "unset VK_ICD_FILENAMES" in fix


def test_numba_and_embree_failures(canned, capsys):
    canned.setattr(doctor, "probe_numba", lambda timeout: (None, "ModuleNotFoundError: No module named 'numba'"))
    canned.setattr(doctor, "probe_embree", lambda timeout: (
        None, "ImportError: libusb-1.0.so.0: cannot open shared object file: No such file or directory"))
    code, out = _run(capsys)
    assert code == 1
    assert "pip install --require-hashes -r requirements.lock" in _line(out, "numba")[1]
    assert "sudo apt-get install -y libusb-1.0-0" in _line(out, "embree")[1]
    assert "render: NOT ready (needs embree, numba)" in out


def test_optional_extras_are_notes(canned, capsys):
    real = doctor._version
    canned.setattr(doctor, "_version", lambda dist: None if dist in ("mitsuba", "dask", "distributed")
                   else real(dist))
    code, out = _run(capsys)
    assert code == 0
    line, _ = _line(out, "extra:reference")
    assert line.split()[0] == "note" and "mitsuba" in line
    assert _line(out, "extra:dask")[0].split()[0] == "note"


def test_package_versions_against_a_lock(tmp_path, monkeypatch):
    lock = tmp_path / "requirements.lock"
    lock.write_text("numpy==0.0.1 \\\n    --hash=sha256:" + "0" * 64 + "\n"
                    "not-a-real-package-xyz==1.0 \\\n    --hash=sha256:" + "1" * 64 + "\n")
    c = doctor.check_packages(lock)
    assert c.status == "warn" and "numpy" in c.detail and "not-a-real-package-xyz" in c.detail
    assert "scripts/bootstrap.sh" in c.fix and doctor.readiness([c]) == {"render": [], "view": []}
    monkeypatch.setattr(doctor, "core_requirements", lambda: ["not-a-real-package-xyz"])
    c = doctor.check_packages(lock)
    assert c.status == "fail" and "render" in c.needed_by


def test_python_version_against_the_lock(monkeypatch):
    c = doctor.check_python()
    assert c.status == ("ok" if sys.version_info[:2] == (3, 11) else "warn")
    monkeypatch.setattr(doctor, "LOCK_PYTHON", (3, 99))
    c = doctor.check_python()
    assert c.status == "warn" and "3.99" in c.detail


def test_probe_crashes_and_hangs_are_contained():
    info, err = doctor.run_probe("import os; os.abort()", 20)
    assert info is None and "crashed (SIGABRT)" in err
    info, err = doctor.run_probe("import time; time.sleep(30)", 0.5)
    assert info is None and "did not finish within 0.5 s" in err
    info, err = doctor.run_probe("print('{\"a\": 1}')", 20)
    assert info == {"a": 1} and err == ""


def _real(tmp_path, extra_env=None, *argv):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env.setdefault("NUMBA_CACHE_DIR", str(ROOT / ".venv" / "numba-cache"))
    env.update(extra_env or {})
    return subprocess.run([sys.executable, "-m", "translume.app.cli", "doctor", *argv], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=120)


def test_real_doctor_headless(tmp_path):
    """The whole command on this machine: every check runs; no display is only a warning."""
    p = _real(tmp_path, None, "--json", "--cache-dir", str(tmp_path / "cache"))
    report = json.loads(p.stdout)
    by = {c["name"]: c for c in report["checks"]}
    assert set(by) >= {"python", "packages", "egl", "vulkan", "display", "embree", "numba", "cache",
                       "extra:test", "extra:reference", "extra:dask"}
    assert by["display"]["status"] == "warn"
    failed = [c["name"] for c in report["checks"] if c["status"] == "fail"]
    assert p.returncode == report["exit_code"] == (1 if failed else 0), failed
    assert not failed or os.environ.get("CI") is None, f"doctor fails in CI: {failed}"
    if by["egl"]["status"] == "ok":
        assert by["embree"]["status"] == "ok" and by["numba"]["status"] == "ok" and by["cache"]["status"] == "ok"
        assert report["render_ready"] is True
    assert report["seconds"] < 60


def test_real_doctor_without_egl_and_with_an_unwritable_cache(tmp_path):
    """EGL made unavailable the way a broken install would (glvnd finds no vendor library)."""
    blocker = tmp_path / "file"
    blocker.write_text("")
    p = _real(tmp_path, {"__EGL_VENDOR_LIBRARY_FILENAMES": str(tmp_path / "no-vendor.json")},
              "--cache-dir", str(blocker / "sub"))
    assert p.returncode == 1, p.stdout + p.stderr
    egl, fix = _line(p.stdout, "egl")
    assert egl.split()[0] == "FAIL" and "EGL context unavailable" in egl and "install Mesa's EGL" in fix
    cache, fix = _line(p.stdout, "cache")
    assert cache.split()[0] == "FAIL" and "is not a folder" in cache and "TRANSLUME_CACHE_DIR" in fix
    assert "render: NOT ready (needs egl, cache)" in p.stdout
