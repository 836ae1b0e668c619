"""Material presets and the command-line material constructor.

Measured presets from Jensen, Marschner, Levoy and Hanrahan 2001, "A Practical Model
for Subsurface Light Transport", Figure 5: reduced scattering sigma_s' and absorption
sigma_a in mm^-1 (R, G, B) (values as in docs/design.md section 5).  That table was
fitted with eta = 1.3, so every preset keeps eta = 1.3 (marble included; pass
``eta=1.5`` for the value often used in renderings).  The table has no phase-function
mean cosine: single scattering needs one, and the presets use g = 0 (isotropic), which
also makes the K-term single-scattering expansion collapse to one vector.

``paper-teapot`` is the material of the paper's Table 1 teapot: sigma_s' = (0.71, 0.79,
1.00), sigma_a = (0.03, 0.38, 0.06) mm^-1, eta = 1.3, g = 0.5.
"""

from __future__ import annotations

import re
from typing import Sequence

import numpy as np

from translume.errors import TranslumeError
from translume.material import Material

_TABLE = {  # name: (sigma_s' RGB, sigma_a RGB), mm^-1
    "apple": ((2.29, 2.39, 1.97), (0.0030, 0.0034, 0.046)),
    "cream": ((7.38, 5.47, 3.15), (0.0002, 0.0028, 0.0163)),
    "ketchup": ((0.18, 0.07, 0.03), (0.061, 0.97, 1.45)),
    "marble": ((2.19, 2.62, 3.00), (0.0021, 0.0041, 0.0071)),
    "potato": ((0.68, 0.70, 0.55), (0.0024, 0.0090, 0.12)),
    "skimmilk": ((0.70, 1.22, 1.90), (0.0014, 0.0025, 0.0142)),
    "skin1": ((0.74, 0.88, 1.01), (0.032, 0.17, 0.48)),
    "skin2": ((1.09, 1.59, 1.79), (0.013, 0.070, 0.145)),
    "wholemilk": ((2.55, 3.21, 3.77), (0.0011, 0.0024, 0.014)),
}

#: Preset materials by name (Jensen et al. 2001 plus the paper's teapot).
PRESETS: dict[str, Material] = {
    **{name: Material(ss, sa, eta=1.3, g=0.0, name=name) for name, (ss, sa) in _TABLE.items()},
    "paper-teapot": Material((0.71, 0.79, 1.00), (0.03, 0.38, 0.06), eta=1.3, g=0.5, name="paper-teapot"),
}


def _canonical(name: str) -> str:
    return name.strip().lower().replace("_", "-")


def get_material(name: str) -> Material:
    """The preset ``name`` (case-insensitive, '_' = '-'); TranslumeError lists the names."""
    key = _canonical(str(name))
    if key not in PRESETS:
        raise TranslumeError(f"unknown material {name!r}; choose one of: {', '.join(PRESETS)}")
    return PRESETS[key]


def _rgb(value: float | str | Sequence[float], what: str) -> tuple[float, float, float]:
    """One value (grey) or three (R G B), as numbers or a string "0.7,1.2,1.9"."""
    if isinstance(value, str):
        parts = [p for p in re.split(r"[,\s]+", value.strip()) if p]
    elif np.ndim(value) == 0:
        parts = [value]
    else:
        parts = list(value)
    try:
        vals = [float(p) for p in parts]
    except (TypeError, ValueError):
        raise TranslumeError(f"{what} must be 1 or 3 numbers (mm^-1), got {value!r}") from None
    if len(vals) == 1:
        vals *= 3
    if len(vals) != 3:
        raise TranslumeError(f"{what} needs 1 or 3 values (R G B, mm^-1), got {len(vals)}")
    return vals[0], vals[1], vals[2]


def material_from_args(name: str | None = None, sigma_s: float | str | Sequence[float] | None = None,
                       sigma_a: float | str | Sequence[float] | None = None, eta: float | None = None,
                       g: float | None = None) -> Material:
    """A preset or an explicit material, with optional eta / g overrides.

    name    : preset name (see PRESETS); or None with both coefficients given
    sigma_s : reduced scattering sigma_s' (mm^-1), 1 or 3 values, as in the presets
    sigma_a : absorption sigma_a (mm^-1), 1 or 3 values
    eta     : relative index of refraction; overrides the preset's (default 1.3)
    g       : Henyey-Greenstein mean cosine; overrides the preset's (default 0)
    Raises TranslumeError with one line on conflicting, missing or invalid values.
    """
    explicit = sigma_s is not None or sigma_a is not None
    if name is not None and explicit:
        raise TranslumeError("give either a material preset name or --sigma-s and --sigma-a, not both")
    try:
        if name is not None:
            return get_material(name).with_overrides(eta=eta, g=g)
        if sigma_s is None or sigma_a is None:
            if explicit:
                raise TranslumeError("an explicit material needs both --sigma-s (reduced scattering) "
                                     "and --sigma-a (absorption), in mm^-1")
            raise TranslumeError(f"no material given: name a preset ({', '.join(PRESETS)}) "
                                 "or give --sigma-s and --sigma-a")
        return Material(_rgb(sigma_s, "--sigma-s"), _rgb(sigma_a, "--sigma-a"),
                        1.3 if eta is None else eta, 0.0 if g is None else g, "custom")
    except (ValueError, TypeError) as e:
        raise TranslumeError(f"invalid material: {e}") from None
