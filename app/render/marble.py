"""The procedural marble texture's parameters (``shaders/display.glsl``, ``texture="marble"``).

The display shader multiplies the vertex radiance per fragment by a marble factor
of the object-space position normalised by the bounding sphere,
``p = (position - centre) * MARBLE_CELLS_PER_RADIUS / radius``: stripes
``sin(MARBLE_STRIPES p.x + MARBLE_TURBULENCE turbulence(p))`` (a five-octave
gradient-noise turbulence), narrow dark veins ``(1 - light)^4`` mixing the factor
from 1 (light stone) to :data:`MARBLE_VEIN_COLOUR`.  The headless renderer
(:mod:`translume.app.render.gl`) sets these uniforms; the viewer's per-vertex copy of
the pattern reads the same constants.
"""

from __future__ import annotations

#: Lattice cells of the noise per bounding-sphere radius (the scale of the pattern).
MARBLE_CELLS_PER_RADIUS = 2.0
#: Stripe frequency along x (radians per noise cell).
MARBLE_STRIPES = 4.0
#: Phase amplitude of the turbulence in the stripes (radians).
MARBLE_TURBULENCE = 3.0
#: Colour factor in the darkest veins (linear RGB).
MARBLE_VEIN_COLOUR = (0.32, 0.30, 0.29)
#: Procedural textures the renderer knows.
TEXTURES: tuple[str, ...] = ("marble",)

__all__ = ["MARBLE_CELLS_PER_RADIUS", "MARBLE_STRIPES", "MARBLE_TURBULENCE", "MARBLE_VEIN_COLOUR", "TEXTURES"]
