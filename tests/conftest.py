"""Shared fixtures: a temporary cache per test and an EGL probe that fails in CI instead of skipping."""

import os

import pytest


@pytest.fixture
def store(tmp_path):
    from translume.cache.store import CacheStore

    return CacheStore(tmp_path / "cache")


def require_gl():
    """Skip (locally) or fail (CI=true) when no EGL context can be created."""
    from translume.bake.vis_gl import gl_available

    ok, reason = gl_available()
    if not ok:
        if os.environ.get("CI"):
            pytest.fail(f"EGL is required in CI: {reason}")
        pytest.skip(f"EGL unavailable: {reason}")
    return reason
