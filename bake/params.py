"""What determines a bake (:class:`BakeParams`, the one home of the bake's defaults: the command
line and the viewer derive theirs from its fields) and what a bake returns (:class:`BakeResult`)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

#: BakeParams fields that only affect the single-scattering stage (not the transport key).
SINGLE_FIELDS = ("single", "phase_terms", "single_samples", "single_terms")


@dataclass(frozen=True)
class BakeParams:
    """Everything besides mesh and material that determines a bake.

    resolution : cube face size R of the lighting basis (6 R^2 texels)
    wavelet    : basis of the multiple-scattering transport (bake.wavelet): "cdf53"
                 (default, LeGall 5/3: about half the truncation error of Haar on
                 smooth irradiance lobes, docs/BENCHMARKS.md) or "haar" (the paper's)
    terms      : wavelet coefficients kept per sample and per vertex
    bits       : quantisation bits (6, 7 or 8) of the square-root code (bake.transport.quantise)
    epsilon    : hierarchy solid-angle criterion (sr); 0 = exact sum over samples
    node_terms : wavelet coefficients kept per octree node
    profile    : diffusion profile name (bake.profiles.PROFILE_NAMES)
    spacing_mm : Poisson-disk spacing (mm); None = smallest reduced mean free path
    max_samples: cap on the sample count (coarsens the spacing, with a warning)
    shadows    : False bakes unshadowed transport (V = 1)
    dither     : dither the rounding (the paper's choice; off by default: with the
                 square-root code it only adds noise, docs/BENCHMARKS.md)
    seed       : dither seed (used only with ``dither``)
    visibility : backend name (auto|gl|embree); not part of the cache key
    single     : also bake single scattering and the no-scattering baseline
    phase_terms: K, at most this many terms of single scattering's angular kernel (bake.phase; fewer
                 once the kernel is within PHASE_TOLERANCE: one for g = 0 at eta 1.3)
    single_samples: N, the paper's deterministic depth samples per vertex; 0 (default):
                 the depth integral in closed form (exact for the model's straight path)
    single_terms: Haar coefficients kept per vertex for single scattering (the
                 baseline keeps ``terms``, at most 1536 = 6x16x16); with the adaptive
                 allocation the scale of the count (bake.single.single_allocation)
    allocation : per-vertex truncation: "fixed" keeps the ``terms`` largest
                 coefficients of every vertex (the paper); "adaptive" (default) keeps
                 ``terms`` per vertex on average, the largest over the whole mesh, at
                 least ``terms // 4`` and at most ``2 * terms`` per vertex (same cache
                 size and relight cost, lower error; see bake.transport.allocate_terms);
                 for single scattering (bake version 17) the fewest within
                 bake.single.SINGLE_TERM_TOLERANCE of each vertex's energy, between
                 ``single_terms // 4`` and ``8 * single_terms``, and within
                 bake.single.SINGLE_STORED_TOLERANCE of what a vertex storing ``T - A``
                 stores (bake version 19)
    """

    resolution: int = 32
    wavelet: str = "cdf53"
    terms: int = 128
    bits: int = 8
    epsilon: float = 0.1
    node_terms: int = 128
    profile: str = "thin-dipole"
    spacing_mm: float | None = None
    max_samples: int = 40000
    shadows: bool = True
    dither: bool = False
    seed: int = 0
    visibility: str = "auto"
    single: bool = True
    phase_terms: int = 9
    single_samples: int = 0
    single_terms: int = 32
    allocation: str = "adaptive"

    def __post_init__(self) -> None:
        r = self.resolution
        if r < 2 or r & (r - 1) or r > 256:
            raise ValueError(f"--resolution must be a power of two in [2, 256], got {r}")
        if not 1 <= self.terms <= 6 * r * r:
            raise ValueError(f"--terms must be in [1, {6 * r * r}], got {self.terms}")
        from .wavelet import MAX_CDF53_RESOLUTION, WAVELETS

        if self.wavelet not in WAVELETS:
            raise ValueError(f"--wavelet must be one of {', '.join(WAVELETS)}, got {self.wavelet!r}")
        if self.wavelet == "cdf53" and r > MAX_CDF53_RESOLUTION:
            raise ValueError(f"--wavelet cdf53 supports --resolution up to {MAX_CDF53_RESOLUTION}, got {r}; "
                             "use --wavelet haar")
        if self.bits not in (6, 7, 8):
            raise ValueError(f"--bits must be 6, 7 or 8, got {self.bits}")
        if not (self.epsilon >= 0 and np.isfinite(self.epsilon)):
            raise ValueError(f"--epsilon must be >= 0, got {self.epsilon}")
        if self.allocation not in ("adaptive", "fixed"):
            raise ValueError(f"--allocation must be adaptive or fixed, got {self.allocation!r}")
        if self.node_terms < 1:
            raise ValueError("node terms must be >= 1")
        if self.spacing_mm is not None and not (self.spacing_mm > 0 and np.isfinite(self.spacing_mm)):
            raise ValueError(f"--spacing must be a positive number of mm, got {self.spacing_mm}")
        if self.max_samples < 16:
            raise ValueError("--max-samples must be at least 16")
        from .profiles import PROFILE_NAMES

        if self.profile not in PROFILE_NAMES:
            raise ValueError(f"unknown --profile {self.profile!r}; choose one of {', '.join(PROFILE_NAMES)}")
        if not 1 <= self.phase_terms <= 64:
            raise ValueError(f"--phase-terms must be in [1, 64], got {self.phase_terms}")
        if not 0 <= self.single_samples <= 1024:
            raise ValueError(f"--single-samples must be in [0, 1024] (0: the exact integral), got {self.single_samples}")
        if not 1 <= self.single_terms <= 1536:
            raise ValueError(f"--single-terms must be in [1, 1536] (6x16x16), got {self.single_terms}")
        if self.single and self.resolution < 16:
            raise ValueError(f"single scattering is tabulated at 16x16 and needs --resolution >= 16 "
                             f"(got {self.resolution}); use --no-single")

    @property
    def dither_seed(self) -> int | None:
        """The dither seed, or None when the bake rounds without dither."""
        return self.seed if self.dither else None

    def key_dict(self) -> dict:
        """Fields that determine the multiple-scattering transport (its cache key)."""
        d = asdict(self)
        d.pop("visibility")
        if not self.dither:
            d.pop("seed")  # unused without dither: every seed gives the same bake
        for name in SINGLE_FIELDS:
            d.pop(name)
        return d

    def single_key_dict(self) -> dict:
        """Fields that determine the single-scattering stage."""
        return {"bits": self.bits, "seed": self.dither_seed, "shadows": self.shadows, "terms": self.terms,
                "resolution": self.resolution,
                "profile": self.profile, "phase_terms": self.phase_terms,
                "single_samples": self.single_samples, "single_terms": self.single_terms,
                "allocation": self.allocation}


@dataclass
class BakeResult:
    """What a bake produced (arrays come from the cache entry)."""

    cache_path: str
    cache_hit: bool
    seconds: float
    stages: dict[str, dict] = field(default_factory=dict)
    vertices: int = 0
    triangles: int = 0
    samples: int = 0
    bytes: int = 0  # both entries (transport + single)
    entry: object = None  # cache.store.Entry of the transport stage
    extra: dict = field(default_factory=dict)
    single: object = None  # cache.store.Entry of the single stage (None with single=False)
    size_mm: tuple = ()  # bounding-box size of the object (x, y, z) in mm
    mesh_notes: tuple = ()  # the loader's remarks (open mesh, glTF units, ...)

    def report(self) -> dict:
        """The JSON-able summary printed by ``translume bake --json``."""
        out = {"cache_path": self.cache_path, "cache_hit": self.cache_hit,
               "seconds": round(self.seconds, 4), "stages": self.stages,
               "vertices": self.vertices, "triangles": self.triangles,
               "samples": self.samples, "bytes": self.bytes}
        if self.single is not None:
            m = self.single.meta
            out.update({"single_path": str(self.single.path), "single_bytes": int(self.single.nbytes),
                        "phase_terms": m["phase_terms"], "phase_error": m["phase_error"]})
        else:
            out.update({"single_path": None, "single_bytes": 0, "phase_terms": 0, "phase_error": None})
        out["size_mm"] = [round(float(x), 6) for x in self.size_mm]
        out["mesh_notes"] = list(self.mesh_notes)
        out.update(self.extra)
        return out
