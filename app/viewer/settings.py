"""The viewer's settings: one dataclass, and the rule that says what a change costs.

Every control of ``translume view`` edits a :class:`Settings` value (immutable;
``dataclasses.replace`` makes the edited copy) and hands it to the window's single
``apply`` path.  :func:`plan` compares the new settings with the last applied ones
and names the work needed, cheapest last:

* ``"bake"``     : geometry, material, shadows or bake parameters changed -> a
  (cached) bake on the bake worker, then a new relight engine;
* ``"environment"``: another environment map -> new lighting samples and a new
  background sphere;
* ``"relight"``  : rotation, light terms or the shading components changed;
* ``"display"``  : exposure or texture changed (new colours from the same radiance);
* ``"scene"``    : only the visibility of scene parts (ground plane, help, overlay).

Units: sigma values mm^-1, ``unit_mm`` mm per mesh unit, ``env_rotation_deg``
degrees about +Y (right-handed, as ``--env-rotate``), ``exposure_ev`` stops.

The bake parameters start at the defaults of ``bake.pipeline.BakeParams`` (read from
its dataclass fields, so ``view`` and ``bake`` cannot drift apart).  :func:`check_env`
validates an environment choice before any work is posted.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from pathlib import Path

from translume.bake.pipeline import BakeParams
from translume.errors import TranslumeError

Vec3 = tuple[float, float, float]

#: Fields whose change needs a bake (the cache makes a repeated bake a lookup).
BAKE_FIELDS = ("mesh", "unit_mm", "sigma_s", "sigma_a", "eta", "g", "shadows", "max_samples",
               "terms", "resolution", "profile", "spacing_mm", "bits", "epsilon", "bake_single",
               "phase_terms", "single_samples", "single_terms", "allocation", "wavelet")
#: The bake fields that only bake.pipeline.BakeParams validates (not the mesh, material or shadows).
PARAM_FIELDS = ("mesh", "max_samples", "terms", "resolution", "profile", "spacing_mm", "bits", "epsilon",
                "bake_single", "phase_terms", "single_samples", "single_terms", "allocation", "wavelet")
ENV_FIELDS = ("env",)
RELIGHT_FIELDS = ("env_rotation_deg", "light_terms", "multiple", "single", "specular", "baseline")
DISPLAY_FIELDS = ("exposure_ev", "texture")
SCENE_FIELDS = ("ground", "show_help", "show_overlay", "preset")

#: Light-terms slider range (lighting coefficients kept per frame, in each transport basis).
LIGHT_TERMS_RANGE = (8, 1024)
#: Exposure slider range (stops).
EXPOSURE_RANGE = (-8.0, 8.0)


#: Field name -> default of bake.pipeline.BakeParams (the defaults of the Settings bake fields).
BAKE_DEFAULTS = {f.name: f.default for f in fields(BakeParams)}


class SettingsError(TranslumeError):
    """A setting has an invalid value (reported as one line)."""


def _vec3(value, what: str) -> Vec3:
    try:
        vals = tuple(float(x) for x in value)
    except (TypeError, ValueError):
        raise SettingsError(f"{what} must be three numbers (R G B, mm^-1), got {value!r}") from None
    if len(vals) != 3:
        raise SettingsError(f"{what} must be three numbers (R G B, mm^-1), got {len(vals)}")
    return vals  # type: ignore[return-value]


@dataclass(frozen=True)
class Settings:
    """Everything the viewer shows, in one value.

    mesh          : bundled mesh name or mesh file path
    unit_mm       : one mesh unit is this many mm (None = 1)
    preset        : name of the material preset the coefficients came from ("custom" after an edit)
    sigma_s, sigma_a : reduced scattering sigma_s' and absorption (R, G, B), mm^-1
    eta, g        : relative index of refraction; Henyey-Greenstein mean cosine
    shadows       : shadowed (True) or unshadowed (V = 1) transport
    max_samples, terms, resolution, profile, spacing_mm, bits, epsilon : bake parameters
                    (see bake.pipeline.BakeParams, whose defaults they take; max_samples and
                    epsilon None = its default)
    bake_single   : bake single scattering and the baseline (BakeParams.single; ``--no-single``
                    clears it; the ``single`` toggle below only shows/hides what was baked)
    phase_terms, single_samples, single_terms, allocation, wavelet : BakeParams fields of the same names
    env           : environment name (assets.envmaps registry) or .ktx/.exr/.hdr path
    env_rotation_deg : environment rotation about +Y in degrees
    exposure_ev   : display exposure in stops (PNG/screen only; EXR stays linear)
    light_terms   : lighting coefficients kept per frame (per basis)
    multiple, single, specular, baseline : shading components (baseline = shadowed
                    diffuse PRT without scattering, the paper's Table 1 baseline)
    texture       : multiply by the procedural marble factor
    ground        : show the ground plane
    show_help, show_overlay : panels
    """

    mesh: str = "teapot"
    unit_mm: float | None = None
    preset: str = "marble"
    sigma_s: Vec3 = (2.19, 2.62, 3.00)
    sigma_a: Vec3 = (0.0021, 0.0041, 0.0071)
    eta: float = 1.3
    g: float = 0.0
    shadows: bool = BAKE_DEFAULTS["shadows"]
    max_samples: int | None = None
    terms: int = BAKE_DEFAULTS["terms"]
    resolution: int = BAKE_DEFAULTS["resolution"]
    profile: str = BAKE_DEFAULTS["profile"]
    spacing_mm: float | None = BAKE_DEFAULTS["spacing_mm"]
    bits: int = BAKE_DEFAULTS["bits"]
    epsilon: float | None = None
    bake_single: bool = BAKE_DEFAULTS["single"]
    phase_terms: int = BAKE_DEFAULTS["phase_terms"]
    single_samples: int = BAKE_DEFAULTS["single_samples"]
    single_terms: int = BAKE_DEFAULTS["single_terms"]
    allocation: str = BAKE_DEFAULTS["allocation"]
    wavelet: str = BAKE_DEFAULTS["wavelet"]
    env: str = "park"
    env_rotation_deg: float = 0.0
    exposure_ev: float = 0.0
    light_terms: int = 256
    multiple: bool = True
    single: bool = True
    specular: bool = True
    baseline: bool = False
    texture: bool = False
    ground: bool = True
    show_help: bool = False
    show_overlay: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "sigma_s", _vec3(self.sigma_s, "sigma_s'"))
        object.__setattr__(self, "sigma_a", _vec3(self.sigma_a, "sigma_a"))
        object.__setattr__(self, "env_rotation_deg", float(self.env_rotation_deg) % 360.0)
        lo, hi = LIGHT_TERMS_RANGE
        if not lo <= int(self.light_terms) <= hi:
            raise SettingsError(f"light terms must be in [{lo}, {hi}], got {self.light_terms}")
        object.__setattr__(self, "light_terms", int(self.light_terms))
        lo_e, hi_e = EXPOSURE_RANGE
        object.__setattr__(self, "exposure_ev", min(max(float(self.exposure_ev), lo_e), hi_e))
        if self.unit_mm is not None and not (float(self.unit_mm) > 0):
            raise SettingsError(f"object size / unit must be > 0 mm, got {self.unit_mm}")
        self.material()  # validates the coefficients

    # ------------------------------------------------------------------ derived

    def material(self):
        """The bake.material.Material of these settings (SettingsError if invalid)."""
        from translume.material import Material

        try:
            return Material(self.sigma_s, self.sigma_a, self.eta, self.g,
                            self.preset if self.preset else "custom")
        except ValueError as exc:
            raise SettingsError(f"invalid material: {exc}") from None

    def bake_params(self):
        """translume.bake.pipeline.BakeParams of these settings (SettingsError if invalid)."""
        kw = dict(resolution=self.resolution, terms=self.terms, bits=self.bits, profile=self.profile,
                  spacing_mm=self.spacing_mm, shadows=self.shadows, single=self.bake_single,
                  phase_terms=self.phase_terms, single_samples=self.single_samples,
                  single_terms=self.single_terms, allocation=self.allocation, wavelet=self.wavelet)
        if self.max_samples is not None:
            kw["max_samples"] = int(self.max_samples)
        if self.epsilon is not None:
            kw["epsilon"] = float(self.epsilon)
        try:
            return BakeParams(**kw)
        except ValueError as exc:
            raise SettingsError(str(exc)) from None

    def components(self) -> frozenset[str]:
        """Shading components for RelightEngine.shade."""
        names = ("multiple", "single", "specular", "baseline")
        return frozenset(n for n in names if getattr(self, n))

    def key(self, names: tuple[str, ...]) -> tuple:
        return tuple(getattr(self, n) for n in names)

    def with_preset(self, name: str) -> "Settings":
        """These settings with the coefficients, eta and g of preset ``name``."""
        from translume.assets.materials import get_material

        m = get_material(name)
        return replace(self, preset=m.name, sigma_s=m.sigma_s_prime, sigma_a=m.sigma_a, eta=m.eta, g=m.g)

    def edited(self, **changes) -> "Settings":
        """A copy with ``changes``; editing a material coefficient makes the preset "custom"."""
        if any(k in changes for k in ("sigma_s", "sigma_a", "eta", "g")) and "preset" not in changes:
            changes["preset"] = "custom"
        return replace(self, **changes)


def plan(old: Settings | None, new: Settings) -> set[str]:
    """The work needed to go from ``old`` (None: nothing shown yet) to ``new`` (see module doc)."""
    if old is None:
        return {"bake", "environment", "relight", "display", "scene"}
    out = set()
    for name, group in (("bake", BAKE_FIELDS), ("environment", ENV_FIELDS), ("relight", RELIGHT_FIELDS),
                        ("display", DISPLAY_FIELDS), ("scene", SCENE_FIELDS)):
        if old.key(group) != new.key(group):
            out.add(name)
    # A bake or a new environment makes new radiance, which needs a relight and new colours.
    if out & {"bake", "environment"}:
        out |= {"relight", "display"}
    if "relight" in out:
        out.add("display")
    return out


def from_args(ns) -> Settings:
    """Settings from the ``translume view`` argparse namespace (material options as in ``bake``)."""
    from translume.assets.materials import material_from_args

    name = ns.material
    if name is None and ns.sigma_s is None and ns.sigma_a is None:
        name = "marble"
    m = material_from_args(name, ns.sigma_s, ns.sigma_a, ns.eta, ns.g)
    kw = dict(mesh=ns.mesh, unit_mm=ns.unit_mm, preset=m.name, sigma_s=m.sigma_s_prime, sigma_a=m.sigma_a,
              eta=m.eta, g=m.g, env=ns.env, env_rotation_deg=ns.env_rotate,
              exposure_ev=0.0 if ns.exposure is None else ns.exposure,
              light_terms=ns.light_terms, shadows=not ns.no_shadows, terms=ns.terms,
              resolution=ns.resolution, profile=ns.profile, spacing_mm=ns.spacing, bits=ns.bits,
              max_samples=ns.max_samples, epsilon=ns.epsilon, texture=ns.texture, bake_single=not ns.no_single,
              phase_terms=ns.phase_terms, single_samples=ns.single_samples, single_terms=ns.single_terms,
              allocation=ns.allocation, wavelet=getattr(ns, "wavelet", BAKE_DEFAULTS["wavelet"]))
    s = Settings(**kw)
    s.bake_params()
    return s


def check_env(spec: str) -> None:
    """TranslumeError (one line) unless ``spec`` is a bundled environment name or an existing file."""
    from translume.assets.envmaps import list_environments

    if spec in list_environments():
        return
    p = Path(spec)
    if not p.is_file():
        raise TranslumeError(f"environment {spec!r} is neither a bundled name nor an existing file")


__all__ = ["BAKE_DEFAULTS", "BAKE_FIELDS", "DISPLAY_FIELDS", "ENV_FIELDS", "PARAM_FIELDS", "RELIGHT_FIELDS",
           "SCENE_FIELDS", "Settings", "SettingsError", "check_env", "from_args", "plan"]
