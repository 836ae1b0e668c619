"""Homogeneous translucent material (per RGB channel coefficients in mm^-1): the vocabulary
type that assets (presets), bake (physics), the cache (keys) and the app (settings) share."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Rec. 709 luminance weights, used for the scalar "|sigma_t|" of the paper.
LUMINANCE = np.array([0.2126, 0.7152, 0.0722])


@dataclass(frozen=True)
class Material:
    """A homogeneous scattering medium.

    sigma_s_prime : (3,) reduced scattering coefficient per RGB channel, mm^-1
    sigma_a       : (3,) absorption coefficient per RGB channel, mm^-1
    eta           : relative index of refraction (inside / outside)
    g             : Henyey-Greenstein mean cosine (single scattering)
    name          : preset name or "custom"
    """

    sigma_s_prime: tuple[float, float, float]
    sigma_a: tuple[float, float, float]
    eta: float = 1.3
    g: float = 0.0
    name: str = "custom"

    def __post_init__(self) -> None:
        ss = tuple(float(x) for x in self.sigma_s_prime)
        sa = tuple(float(x) for x in self.sigma_a)
        if len(ss) != 3 or len(sa) != 3:
            raise ValueError("sigma_s' and sigma_a need three values (R G B)")
        if not all(np.isfinite(ss + sa)) or min(ss) <= 0 or min(sa) < 0:
            raise ValueError("sigma_s' must be > 0 and sigma_a >= 0 (mm^-1), all finite")
        if not (np.isfinite(self.eta) and 0.5 <= self.eta <= 3.0):
            raise ValueError(f"eta must be in [0.5, 3], got {self.eta}")
        if not (np.isfinite(self.g) and -1.0 < self.g < 1.0):
            raise ValueError(f"g must be in (-1, 1), got {self.g}")
        object.__setattr__(self, "sigma_s_prime", ss)
        object.__setattr__(self, "sigma_a", sa)
        object.__setattr__(self, "eta", float(self.eta))
        object.__setattr__(self, "g", float(self.g))

    # --- derived quantities (all (3,) float64 arrays) ---------------------------------
    @property
    def sigma_sp(self) -> np.ndarray:
        """Reduced scattering coefficient sigma_s' (mm^-1)."""
        return np.array(self.sigma_s_prime)

    @property
    def sigma_a_arr(self) -> np.ndarray:
        return np.array(self.sigma_a)

    @property
    def sigma_t_prime(self) -> np.ndarray:
        """Reduced extinction sigma_t' = sigma_a + sigma_s' (mm^-1)."""
        return self.sigma_a_arr + self.sigma_sp

    @property
    def alpha_prime(self) -> np.ndarray:
        """Reduced albedo alpha' = sigma_s' / sigma_t'."""
        return self.sigma_sp / self.sigma_t_prime

    @property
    def sigma_tr(self) -> np.ndarray:
        """Effective transport coefficient sqrt(3 sigma_a sigma_t') (mm^-1)."""
        return np.sqrt(3.0 * self.sigma_a_arr * self.sigma_t_prime)

    @property
    def sigma_s(self) -> np.ndarray:
        """Scattering coefficient sigma_s = sigma_s' / (1 - g) (mm^-1), for single scattering."""
        return self.sigma_sp / (1.0 - self.g)

    @property
    def sigma_t(self) -> np.ndarray:
        """Extinction sigma_t = sigma_a + sigma_s (mm^-1), for single scattering."""
        return self.sigma_a_arr + self.sigma_s

    @property
    def mean_free_path(self) -> np.ndarray:
        """Reduced mean free path 1 / sigma_t' per channel (mm)."""
        return 1.0 / self.sigma_t_prime

    def with_overrides(self, *, eta: float | None = None, g: float | None = None) -> "Material":
        return Material(self.sigma_s_prime, self.sigma_a,
                        self.eta if eta is None else eta,
                        self.g if g is None else g,
                        self.name)

    def to_dict(self) -> dict:
        return {"name": self.name, "sigma_s_prime": list(self.sigma_s_prime),
                "sigma_a": list(self.sigma_a), "eta": self.eta, "g": self.g}

    @classmethod
    def from_dict(cls, d: dict) -> "Material":
        """Inverse of :meth:`to_dict` (the record a bake stores); KeyError/TypeError/ValueError
        for a record that lacks or mangles a field."""
        return cls(tuple(d["sigma_s_prime"]), tuple(d["sigma_a"]), float(d["eta"]), float(d.get("g", 0.0)),
                   str(d.get("name") or "custom"))
