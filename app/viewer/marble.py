"""The procedural marble texture, evaluated per vertex (numpy only, testable headless).

:func:`marble_factor` is the marble pattern of ``shaders/display.glsl`` (the same pcg3d
hash, gradient noise, turbulence and stripes), so the viewer (which multiplies vertex
radiance by it when the texture is on) and the headless renderer show the same stone;
tests/test_gui.py compares the two.
"""

from __future__ import annotations

import numpy as np

#: Constants of shaders/display.glsl (also in translume.app.render.gl).
_MARBLE_OCTAVES = 5
_OCTAVE_OFFSET = np.array([17.13, 3.71, 29.97])


def _pcg3d(v: np.ndarray) -> np.ndarray:
    """The pcg3d hash on uint32 (..., 3) (wrap-around arithmetic, as in GLSL)."""
    v = v.astype(np.uint32) * np.uint32(1664525) + np.uint32(1013904223)
    x, y, z = v[..., 0].copy(), v[..., 1].copy(), v[..., 2].copy()
    x += y * z
    y += z * x
    z += x * y
    x ^= x >> np.uint32(16)
    y ^= y >> np.uint32(16)
    z ^= z >> np.uint32(16)
    x += y * z
    y += z * x
    z += x * y
    return np.stack([x, y, z], axis=-1)


def _gradient(c: np.ndarray) -> np.ndarray:
    h = _pcg3d((c.astype(np.int64) & 0xFFFFFFFF).astype(np.uint32))
    g = (h & np.uint32(0xFFFF)).astype(np.float64) / 32767.5 - 1.0 + 1e-4
    return g / np.linalg.norm(g, axis=-1, keepdims=True)


def _noise(p: np.ndarray) -> np.ndarray:
    fl = np.floor(p)
    i = fl.astype(np.int64)
    f = p - fl
    w = f * f * f * (f * (f * 6.0 - 15.0) + 10.0)
    n = {}
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                o = np.array([dx, dy, dz])
                n[dx, dy, dz] = np.sum(_gradient(i + o) * (f - o), axis=-1)

    def mix(a, b, t):
        return a + (b - a) * t

    wx, wy, wz = w[..., 0], w[..., 1], w[..., 2]
    x00, x10 = mix(n[0, 0, 0], n[1, 0, 0], wx), mix(n[0, 1, 0], n[1, 1, 0], wx)
    x01, x11 = mix(n[0, 0, 1], n[1, 0, 1], wx), mix(n[0, 1, 1], n[1, 1, 1], wx)
    return 1.6 * mix(mix(x00, x10, wy), mix(x01, x11, wy), wz)


def marble_factor(points: np.ndarray, centre, scale: float, stripes: float | None = None,
                  turbulence: float | None = None, vein=None) -> np.ndarray:
    """Marble colour factor (N, 3) float32 at object-space points (N, 3) (mesh units).

    ``p = (points - centre) * scale``; defaults are translume.app.render.gl's constants
    (scale should be MARBLE_CELLS_PER_RADIUS / bounding radius).  1 on the light
    stone, ``vein`` in the darkest veins.
    """
    from translume.app.render import gl as rg

    stripes = rg.MARBLE_STRIPES if stripes is None else stripes
    turbulence = rg.MARBLE_TURBULENCE if turbulence is None else turbulence
    vein = np.asarray(rg.MARBLE_VEIN_COLOUR if vein is None else vein, dtype=np.float64)
    p = (np.asarray(points, dtype=np.float64) - np.asarray(centre, dtype=np.float64)) * float(scale)
    turb = np.zeros(len(p))
    q = p.copy()
    amp = 1.0
    for _ in range(_MARBLE_OCTAVES):
        turb += amp * np.abs(_noise(q))
        q = q * 2.0 + _OCTAVE_OFFSET
        amp *= 0.5
    light = 0.5 + 0.5 * np.sin(stripes * p[:, 0] + turbulence * turb)
    v = (1.0 - light) ** 4
    return (1.0 + (vein[None, :] - 1.0) * v[:, None]).astype(np.float32)


__all__ = ["marble_factor"]
