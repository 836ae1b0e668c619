"""numba's kernel cache follows the sources: a change to any kernel module compiles afresh."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

from translume.bake import kernel_cache_dir, source_digest

ROOT = Path(__file__).resolve().parent.parent


def _copy_sources(dst: Path) -> None:
    for pkg in ("bake", "app"):
        for f in (ROOT / pkg).rglob("*.py"):
            to = dst / pkg / f.relative_to(ROOT / pkg)
            to.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(f, to)


def test_a_change_to_an_inlined_module_moves_the_cache(tmp_path):
    _copy_sources(tmp_path)
    before = kernel_cache_dir(tmp_path, base=str(tmp_path / "nb"))
    assert before.parent == tmp_path / "nb" and before.name == source_digest(tmp_path)
    # bake.hierarchy's kernel inlines bake.oriented.oriented_scalar: editing oriented.py only
    prof = tmp_path / "bake" / "oriented.py"
    prof.write_bytes(prof.read_bytes() + b"\n# a change\n")
    after = kernel_cache_dir(tmp_path, base=str(tmp_path / "nb"))
    assert after.parent == before.parent and after != before
    # a base that already carries this digest (set by a parent process) is kept as it is
    assert kernel_cache_dir(tmp_path, base=str(after)) == after
    # the kernels of a subpackage count too (app/relight/)
    kern = tmp_path / "app" / "relight" / "kernels.py"
    kern.write_bytes(kern.read_bytes() + b"\n# a change\n")
    assert kernel_cache_dir(tmp_path, base=str(tmp_path / "nb")) not in (before, after)


def test_numba_uses_it_in_a_fresh_process(tmp_path):
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "nb"))
    code = ("import numba, bake.hierarchy as h; import bake; "
            "print(numba.config.CACHE_DIR); print(bake.kernel_cache_dir())")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
                         check=True).stdout.split()
    assert out[0] == out[1] == str(tmp_path / "nb" / source_digest())


def test_the_shared_sphere_maths_is_in_the_digest(tmp_path):
    """Kernels all over bake/ and app/ inline bake.spherical's helpers: an edit there alone recompiles."""
    _copy_sources(tmp_path)
    before = source_digest(tmp_path)
    path = tmp_path / "bake" / "spherical.py"
    path.write_bytes(path.read_bytes() + b"\n# a change\n")
    assert source_digest(tmp_path) != before
