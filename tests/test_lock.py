"""requirements.lock: it satisfies pyproject.toml, is closed under dependencies, carries hashes,
and is what the environment running the tests has installed (./test.sh installs from it)."""

from __future__ import annotations

import re
import sys
import tomllib
from importlib import metadata
from pathlib import Path

import pytest
from packaging.markers import default_environment
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]
LOCK = ROOT / "requirements.lock"
PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==(\S+)")


def _lock() -> dict[str, tuple[str, list[str]]]:
    """{canonical name: (version, [sha256 hashes])} from requirements.lock."""
    pins: dict[str, tuple[str, list[str]]] = {}
    current = None
    for line in LOCK.read_text().splitlines():
        m = PIN.match(line)
        if m:
            current = canonicalize_name(m.group(1))
            assert current not in pins, f"{current} pinned twice"
            pins[current] = (m.group(2).rstrip("\\").strip(), [])
        elif current and "--hash=" in line:
            pins[current][1].append(line.split("--hash=", 1)[1].strip(" \\"))
        elif line.strip() and not line.lstrip().startswith("#"):
            pytest.fail(f"unexpected line in requirements.lock: {line!r}")
    return pins


def _pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def _locked_extras() -> list[str]:
    """The extras scripts/lock.sh locks (its EXTRAS default)."""
    m = re.search(r'EXTRAS="\$\{EXTRAS:-([^}]*)\}"', (ROOT / "scripts" / "lock.sh").read_text())
    assert m, "scripts/lock.sh names its extras in EXTRAS"
    return m.group(1).split()


def _check(req: Requirement, pins, env) -> None:
    name = canonicalize_name(req.name)
    if req.marker is not None and not req.marker.evaluate(env):
        return
    assert name in pins, f"{req} is not in requirements.lock (run scripts/lock.sh)"
    version = pins[name][0]
    assert req.specifier.contains(Version(version), prereleases=True), \
        f"requirements.lock pins {name}=={version}, outside pyproject.toml's {req}"


def test_lock_satisfies_pyproject():
    pins, project = _lock(), _pyproject()
    env = dict(default_environment(), python_version="3.11", python_full_version="3.11.0", extra="")
    for spec in project["project"]["dependencies"]:
        _check(Requirement(spec), pins, env)
    extras = _locked_extras()
    assert "test" in extras
    for extra in extras:
        for spec in project["project"]["optional-dependencies"][extra]:
            _check(Requirement(spec), pins, dict(env, extra=extra))
    for spec in project["build-system"]["requires"]:  # the editable install builds with the locked setuptools
        _check(Requirement(spec), pins, env)


def test_pyproject_keeps_compatible_ranges():
    """Users installing into their own environment get ranges, not pins (pymeshlab is calendar-versioned)."""
    for spec in _pyproject()["project"]["dependencies"]:
        req = Requirement(spec)
        ops = {s.operator for s in req.specifier}
        assert "==" not in ops and ">=" in ops, spec
        if canonicalize_name(req.name) != "pymeshlab":
            assert "<" in ops, f"{spec}: give an upper bound (the next major version)"


def test_every_pin_has_sha256_hashes():
    pins = _lock()
    assert len(pins) > 20
    for name, (version, hashes) in pins.items():
        assert hashes, f"{name}=={version} has no --hash (pip --require-hashes would refuse it)"
        assert all(re.fullmatch(r"sha256:[0-9a-f]{64}", h) for h in hashes), name


def test_lock_is_closed_under_dependencies():
    """Every requirement of every locked package is locked too, so --require-hashes installs."""
    pins = _lock()
    env = dict(default_environment(), extra="")
    for name in pins:
        try:
            reqs = metadata.requires(name) or []
        except metadata.PackageNotFoundError:
            pytest.fail(f"{name} is locked but not installed (run scripts/bootstrap.sh)")
        for spec in reqs:
            req = Requirement(spec)
            if req.marker is None or req.marker.evaluate(env):
                assert canonicalize_name(req.name) in pins, f"{name} needs {spec}, which is not locked"


@pytest.mark.skipif(sys.version_info[:2] != (3, 11), reason="the lock is for Python 3.11")
def test_installed_versions_are_the_locked_ones():
    pins = _lock()
    wrong = []
    for name, (version, _) in sorted(pins.items()):
        try:
            have = metadata.version(name)
        except metadata.PackageNotFoundError:
            have = None
        if have is None or Version(have) != Version(version):
            wrong.append(f"{name}: installed {have}, locked {version}")
    assert not wrong, "run scripts/bootstrap.sh; " + "; ".join(wrong)


def test_scripts_use_the_lock():
    boot = (ROOT / "scripts" / "bootstrap.sh").read_text()
    assert "--require-hashes -r requirements.lock" in boot
    assert "--no-deps" in boot
    stamp = next(line for line in boot.splitlines() if line.startswith("want="))
    assert "pyproject.toml" in stamp and "requirements.lock" in stamp  # a lock change reinstalls
    lock_sh = (ROOT / "scripts" / "lock.sh").read_text()
    assert "--generate-hashes" in lock_sh and "--python-version 3.11" in lock_sh
    from translume.app.doctor import LOCK_PYTHON

    assert LOCK_PYTHON == (3, 11)
    assert "scripts/lock.sh" in LOCK.read_text().splitlines()[1]  # the header names the refresh command
