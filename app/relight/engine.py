"""The relight engine: a lighting change -> per-vertex products, a view change -> radiance.

:class:`RelightEngine` holds one :class:`~translume.app.relight.layout.TransportData`:

* a **lighting change** (:meth:`RelightEngine.set_environment`,
  :meth:`RelightEngine.set_lighting`) selects the largest lighting coefficients per
  basis (:meth:`RelightEngine.select_lighting`), computes every active group's
  products ``<T[v, :, j], L>`` with the blocked kernel, takes key lights (a sun) out
  of the wavelet path and evaluates them exactly (``app.keylight``), and projects
  the multiple-scattering and baseline products to non-negative values
  (``app.positivity``);
* a **view change** (:meth:`RelightEngine.shade`) reads only the ``K + 2``
  per-vertex products and combines them for an eye point (the formulas of the
  package docstring, :mod:`translume.app.relight`).
"""

from __future__ import annotations

import time

import numpy as np

from translume.app.keylight import (KEY_SINGLE, KEY_VISIBILITY, edge_key_visibility, key_light_terms, ray_offset,
                                    split_key_lights, traced_key_single, traced_key_visibility, visibility_taps)
from translume.app.lighting import lighting_cube, lighting_vector, prefiltered_cube, top_terms_by_index
from translume.app.positivity import project_nonnegative, vertex_areas
from translume.app.relight.compact import relight_compact
from translume.app.relight.kernels import SHADE_CHUNKS, _add_scaled, _relight_kernel, _shade_kernel
from translume.app.relight.layout import BLOCK, DEFAULT_LAYOUT, SIZE, TransportData, _check_components
from translume.app.relight.view import SPECULAR_EXPONENT, SPECULAR_RESOLUTION, fresnel_table
from translume.errors import TranslumeError

#: Groups whose key lights (a sun) the engine evaluates exactly (app.keylight).
KEYED_GROUPS = ("single", "baseline")
#: ... and with the bake's samples attached (``key_multiple``), in the traced key
#: visibilities, multiple scattering too (app.keylight.KeyMultiple).
SHARP_GROUPS = ("multiple", "single", "baseline")
#: Groups whose products are projected to non-negative values, mean kept (app.positivity).
NONNEGATIVE_GROUPS = ("multiple", "baseline")


class RelightInterrupted(Exception):
    """A lighting change given up between two chunks of the key lights' multiple
    scattering because ``RelightEngine.interrupt()`` turned True.  It is computed before
    anything else of the change, so the engine is left as it was."""


class RelightEngine:
    """Interactive relighting of one :class:`TransportData`.

    light_terms : lighting coefficients kept per lighting change (largest by
        sum over RGB of coeff^2, times the transport energy when ``weighted``,
        Ng et al. 2003); >= 6144 keeps them all.
    layout : run-time layout of the transport ("compact", the default, or "blocks", the
        previous one; layout.LAYOUTS), built on first use; groups without int8 codes run in blocks.
    """

    def __init__(self, data: TransportData, light_terms: int = 256, weighted: bool = False,
                 groups: tuple[str, ...] | None = None, key_lights: bool = True, nonnegative: bool = True,
                 layout: str = DEFAULT_LAYOUT, key_visibility: str = "table", key_multiple=None,
                 key_single: str = "slab", open_sky: bool = True):
        self.data = data
        #: add the open-sky products <A, L> of the vertices that store T - A (app.opensky); off
        #: only to test the stored vectors' own products
        self.open_sky = bool(open_sky)
        #: the key lights' exact multiple scattering (app.keylight.KeyMultiple, from the
        #: bake's samples, or a callable that builds one on first use), used when
        #: ``key_visibility`` is not "table"; None (also after a factory found no samples):
        #: the sun's multiple scattering goes through the wavelets with the rest of the cube
        self.key_multiple = key_multiple
        #: None, or a callable polled between chunks of that integration: True gives the
        #: lighting change up (RelightInterrupted), for a viewer whose user moved on
        self.interrupt = None
        if key_visibility not in KEY_VISIBILITY:
            raise TranslumeError(f"key_visibility must be one of {', '.join(KEY_VISIBILITY)}, got {key_visibility!r}")
        #: where the key lights' visibility comes from (app.keylight): the stored 16x16
        #: table, an Embree ray per vertex and key light ("traced": sharp sun shadows, a
        #: ray cast per lighting change), or rays only where the table's bits disagree
        #: ("edges": the traced edge for a few percent of the rays)
        self.key_visibility = key_visibility
        if key_single not in KEY_SINGLE:
            raise TranslumeError(f"key_single must be one of {', '.join(KEY_SINGLE)}, got {key_single!r}")
        #: the key lights' single scattering at a view change: "slab" (the bake's model, the
        #: light side per lighting change, the phase function in the shade kernel) or
        #: "traced" (app.keylight.traced_key_single: rays through the mesh per view change,
        #: the light that enters a thin part's far side; for single frames: translume render)
        self.key_single = key_single
        self._key_lights = None                      # (dirs, dw, excess) of the last change's key lights
        #: the key visibility the products of the last lighting change used (None: no key lights)
        self.last_key_visibility: str | None = None
        self._scene = None
        #: per group, the layout its products run in
        self.layouts = {name: g.ensure(layout) for name, g in data.groups.items()}
        self.layout = layout
        #: take a sun out of the wavelet path of single scattering and the baseline and
        #: evaluate it exactly (app.keylight); needs data.has_key_lights
        self.key_lights = bool(key_lights)
        self._keys = None
        self._key_buf = None                         # the key_a buffer, reused (_key_terms)
        #: project the multiple-scattering and baseline products to non-negative values,
        #: keeping each channel's surface mean (app.positivity), and the shaded single
        #: scattering the same way at each view change (it is view dependent)
        self.nonnegative = bool(nonnegative)
        self._areas = None
        #: groups whose products a lighting change computes (default all); a shade that
        #: needs another one computes it then and adds it here.
        self.active = set(data.groups if groups is None else groups) & set(data.groups)
        self._fresh: set[str] = set()                # groups whose products the last lighting change computed
        self._light_terms = int(light_terms)
        if self._light_terms < 1:
            raise TranslumeError(f"--light-terms must be >= 1, got {light_terms}")
        self.weighted = bool(weighted)
        self._weights = {b: data.weights(b) for b in data.bases} if self.weighted else {}
        nv = len(data.vertices)
        self.products = {name: np.zeros((nv, g.out_cols), np.float32) for name, g in data.groups.items()}
        self.cube: np.ndarray | None = None
        self._spec: np.ndarray | None = None        # (3, 6, R, R) float64 prefiltered
        self._spec_rot = np.eye(3)
        self._spec_source = None                     # (source id, ...) the prefilter belongs to
        self._env = None
        self._rotation = np.eye(3)
        self.stats: dict = {"relight_ms": 0.0, "view_ms": 0.0, "coefficients": 0, "bytes": 0}
        self._fresnel = fresnel_table(data.eta).astype(np.float32)
        self._msview = (np.ones((1, 3), np.float32) if data.multiple_view is None
                        else np.ascontiguousarray(data.multiple_view, np.float32))
        self._empty = np.zeros((1, 3), np.float32)
        self._no_spec = np.zeros((6, 1, 1, 3), np.float32)
        self._no_keys = np.zeros((0, 1, 3), np.float32)
        self._no_dirs = np.zeros((1, 3), np.float32)
        self._no_single = np.zeros((0, 3), np.float32)
        self._shade_sums = np.zeros((SHADE_CHUNKS, 7))  # per-chunk single-scattering sums of the shade kernel
        self._no_area = np.zeros(0)
        self._single_buf = None                      # (V, 3) the clamped single term of a shade
        self._view_last = None                       # phase_view's tables for the shade kernel
        self._spec_last = None                       # (spec table, its (6, R, R, 3) copy)

    def compute_only(self, components) -> None:
        """Compute, from the next lighting change on, only the groups that ``components``
        (shade's names) need (:meth:`shade` computes one whose products are not current).
        The viewer calls it per frame, so a group it does not show (the baseline, by
        default) costs no lighting change."""
        self.active = set(components) & set(self.data.groups)

    # -- lighting
    @property
    def light_terms(self) -> int:
        """Lighting coefficients kept per basis; setting it relights the current cube (if any),
        as :meth:`set_light_terms` does by default."""
        return self._light_terms

    @light_terms.setter
    def light_terms(self, value: int) -> None:
        self.set_light_terms(value)

    def set_light_terms(self, value: int, relight: bool = True) -> float:
        """Keep ``value`` (>= 1) lighting coefficients per basis from the next lighting change on.

        relight : recompute the products of the current cube now (if one is set); False
            when a lighting change follows anyway (e.g. :meth:`set_environment` with a new
            rotation), so the products are computed once.
        Returns the relight's ms, or 0.0 when nothing was recomputed.
        """
        value = int(value)
        if value < 1:
            raise TranslumeError(f"--light-terms must be >= 1, got {value}")
        self._light_terms = value
        if relight and self.cube is not None:
            return self._relight(self.cube)
        return 0.0

    def set_lighting(self, cube: np.ndarray) -> float:
        """New lighting: (6, 32, 32, 3) radiance cube (already rotated).  Returns ms.

        The specular prefilter of this cube is computed on the next specular shade.
        """
        cube = np.asarray(cube, np.float32)
        if cube.shape != (6, 32, 32, 3):
            raise TranslumeError(f"lighting cube must be (6, 32, 32, 3), got {cube.shape}")
        self._spec_source = ("cube", id(cube))
        self._spec = None
        self._spec_rot = np.eye(3)
        return self._relight(cube)

    def set_environment(self, source, rotation_deg: float = 0.0) -> float:
        """Bin ``source`` (app.lighting.LightingSource) rotated by ``rotation_deg`` about +Y and relight.

        The specular prefilter is computed once per source in the source frame and
        looked up along the back-rotated mirror direction.  Returns ms (binning included).
        """
        from translume.app.lighting import rotation_y

        t0 = time.perf_counter()
        rot = rotation_y(rotation_deg)
        cube = lighting_cube(source, 32, rot).astype(np.float32)
        if self._spec_source != ("env", id(source)):
            self._spec = None
            self._spec_source = ("env", id(source))
            self._env = source
        self._rotation = rot
        self._spec_rot = rot.T
        self._relight(cube)
        ms = (time.perf_counter() - t0) * 1e3
        self.stats["relight_ms"] = ms
        return ms

    def select_lighting(self, cube: np.ndarray, bases=None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """The lighting truncation of a lighting change, without computing any product.

        cube : (6, 32, 32, 3) radiance cube (already rotated).  Per lighting basis of the
        active groups (or of ``bases``): (kept coefficient indices ascending (L,) int64,
        their (L, 3) float32 values), L = min(light_terms, 6144), the largest by sum over
        RGB of coeff^2 (times the transport energy when ``weighted``).  Key lights are not
        split off here: for the groups whose sun a lighting change evaluates exactly
        (:data:`KEYED_GROUPS`, with ``key_lights``) it selects on the remaining cube instead.
        """
        out = {}
        if bases is None:
            bases = {self.data.groups[n].basis for n in self.active}
        for basis in sorted(bases):
            coeffs = lighting_vector(cube, basis)
            idx = top_terms_by_index(coeffs, min(self._light_terms, SIZE), self._weights.get(basis))
            out[basis] = (idx, coeffs[idx].astype(np.float32))
        return out

    def _relight(self, cube: np.ndarray) -> float:
        t0 = time.perf_counter()
        d = self.data
        keyed = {n for n in KEYED_GROUPS if n in self.active} if self.key_lights and d.has_key_lights else set()
        # with the samples attached, a sun is looked for even when only multiple scattering is
        # shown, so that a table-mode change says so (last_key_visibility: a viewer sharpens it)
        sharp_multiple = self.key_multiple is not None and self.key_lights and "multiple" in self.active
        if sharp_multiple and self.key_visibility != "table":
            keyed.add("multiple")
        split = None
        if keyed or sharp_multiple:
            rem, kd, kw, kl = split_key_lights(cube)
            split = (rem, kd, kw, kl) if len(kd) else None
        key_multiple = None
        self.stats["key_sample_rays"] = 0
        self.stats["key_multiple_ms"] = 0.0
        if split and "multiple" in keyed:  # first, so that giving it up leaves nothing changed
            key_multiple = self._key_multiple_products(split[1:])
            if key_multiple is None:
                keyed.discard("multiple")  # no samples at hand: the wavelets, as in a table change
        self.cube = cube
        sel = self.select_lighting(cube)
        sel_rem = self.select_lighting(split[0], {d.groups[n].basis for n in keyed}) if split else sel
        touched = 0
        nbytes = 0
        todo = [(name, g, self.products[name]) for name, g in d.groups.items() if name in self.active]
        for name, g, out in todo:
            n, b = g.touched((sel_rem if name in keyed else sel)[g.basis][0], self.layouts[name])
            touched += n
            nbytes += b + out.nbytes
        for name, g, out in todo:
            keep, lvals = (sel_rem if name in keyed else sel)[g.basis]
            if self.layouts[name] == "compact":
                relight_compact(g.compact, g.scale, keep, lvals, out)
            else:
                _relight_kernel(g.cell, g.col_ptr, g.local, g.bq, g.dq, g.scale, keep, lvals, g.chan, BLOCK, out)
        nbytes += self._add_open_sky(todo, cube, split[0] if split else None, keyed)
        self._keys = None
        self.stats["key_lights"] = self.stats["key_rays"] = 0
        #: whether this change integrated the key lights' multiple scattering exactly
        self.stats["key_multiple"] = key_multiple is not None
        self.last_key_visibility = None
        if split:
            if keyed - {"multiple"}:
                self._key_terms(split[1:], keyed)
            if key_multiple is not None:
                self.products["multiple"] += key_multiple
                self.stats["key_lights"] = len(split[1])
            self.last_key_visibility = self.key_visibility
        if self.nonnegative:
            self.stats["projected"] = sum(project_nonnegative(self.products[n], self._vertex_areas())
                                          for n in NONNEGATIVE_GROUPS if n in self.active)
        ms = (time.perf_counter() - t0) * 1e3
        self.stats.update(relight_ms=ms, coefficients=touched, bytes=nbytes,
                          light_terms=max((len(k) for k, _ in sel.values()), default=0))
        #: kept lighting coefficients per basis of the last lighting change
        self.kept = {b: k for b, (k, _) in sel.items()}
        self._fresh = set(self.active)
        return ms

    def _add_open_sky(self, todo, cube, rem, keyed) -> int:
        """The open-sky products <A, L> of the vertices that store T - A (app.opensky), with
        the lighting each group's wavelets saw: the remainder for the keyed groups.  Returns
        the bytes it read (the grid's kernel per lighting, the taps and products per group)."""
        sky = self.data.open_sky if self.open_sky else None
        t0 = time.perf_counter()
        sums = {}
        nbytes = 0
        for name, _, out in todo:
            if sky is None or name not in ("single", "baseline") or not sky.active(name):
                continue
            src = rem if (rem is not None and name in keyed) else cube
            if id(src) not in sums:
                sums[id(src)] = sky.node_sums(src)
                nbytes += sky.kernel_bytes()
            sky.add_products(name, self.data.normals, sums[id(src)], out)
            nbytes += sky.pass_bytes(name, out.shape[1])
        self.stats["open_sky_ms"] = (time.perf_counter() - t0) * 1e3
        return nbytes

    def sharp_groups(self) -> tuple[str, ...]:
        """The groups whose key lights a non-table ``key_visibility`` evaluates more exactly
        than the table does (what a viewer's sharpening changes)."""
        return SHARP_GROUPS if self.key_multiple is not None else KEYED_GROUPS

    def _key_multiple_source(self):
        """The KeyMultiple, built on first use when ``key_multiple`` was given as a factory
        (a callable returning one or None); its vertices must be the data's."""
        km = self.key_multiple
        if km is not None and not hasattr(km, "products"):
            km = km()
            if km is not None and len(km.integ.vertices) != len(self.data.vertices):
                raise TranslumeError(f"the key lights' samples belong to a mesh of {len(km.integ.vertices)} "
                                     f"vertices, the transport to one of {len(self.data.vertices)}")
            self.key_multiple = km  # None: tried, no samples (not tried again)
        return km

    def _key_multiple_products(self, keys):
        """(V, 3) key lights' multiple scattering (app.keylight.KeyMultiple) to add to the
        remainder's products, or None without samples; RelightInterrupted (nothing changed)
        when ``interrupt`` turns True."""
        km = self._key_multiple_source()
        if km is None:
            return None
        t0 = time.perf_counter()
        got = km.products(*keys, interrupt=self.interrupt)
        if got is None:
            raise RelightInterrupted("lighting change superseded")
        self.stats["key_sample_rays"] = km.rays
        self.stats["key_multiple_ms"] = (time.perf_counter() - t0) * 1e3
        return got

    def _key_terms(self, keys, keyed) -> None:
        """Exact key-light terms (app.keylight): baseline products added in place, the
        single-scattering light side kept for :meth:`shade`."""
        d = self.data
        kd, kw, kl = keys
        taps, tapw = visibility_taps(kd)
        nv, m = len(d.vertices), len(kd)
        base = self.products["baseline"] if "baseline" in keyed else np.zeros((0, 3), np.float32)
        rows = nv if "single" in keyed else 0
        # key_light_terms writes every entry; the buffers (V, M, 3) are kept from one lighting
        # change to the next instead of allocated per change
        if self._key_buf is None or self._key_buf.shape != (rows, m, 3):
            self._key_buf = np.empty((rows, m, 3), np.float32)
        ka = self._key_buf
        rays = 0
        if self.key_visibility != "table":
            if self._scene is None:
                from translume.bake.vis_embree import EmbreeScene

                self._scene = EmbreeScene(d.vertices, d.triangles,
                                          "traced key-light visibility (--key-visibility table does without)")
            if self.key_visibility == "traced":
                kvis, rays = traced_key_visibility(self._scene, d.vertices, d.normals, kd, ray_offset(d.vertices))
            else:
                kvis, rays = edge_key_visibility(self._scene, d.vertices, d.normals, d.vis16, kd, taps, tapw,
                                                 ray_offset(d.vertices))
        else:
            kvis = np.zeros((0, m))
        self.stats["key_rays"] = rays
        key_light_terms(d.normals, d.vis16, d.thickness, kd, kw, kl, taps, tapw, kvis, float(d.eta), d.sigma_s,
                        d.sigma_t, base, ka)
        if rows:
            self._keys = (ka, np.ascontiguousarray(kd, np.float32))
            self._key_lights = (np.asarray(kd, np.float64), np.asarray(kw, np.float64), np.asarray(kl, np.float64))
        self.stats["key_lights"] = m

    def _traced_key_single(self, eye) -> np.ndarray:
        """(V, 3) float32: the key lights' single scattering toward ``eye`` traced through the
        mesh (app.keylight.traced_key_single)."""
        d = self.data
        if self._scene is None:
            from translume.bake.vis_embree import EmbreeScene

            self._scene = EmbreeScene(d.vertices, d.triangles, "traced key-light single scattering")
        kd, kw, kl = self._key_lights
        got, rays = traced_key_single(self._scene, d.vertices, d.normals, np.asarray(eye, np.float64), float(d.eta),
                                      float(d.g), d.sigma_s, d.sigma_t, kd, kw, kl, ray_offset(d.vertices),
                                      float(d.unit_mm))
        self.stats["key_single_rays"] = rays
        return got

    def _vertex_areas(self) -> np.ndarray:
        """The vertex areas of the mean-preserving projections (computed once)."""
        if self._areas is None:
            self._areas = vertex_areas(self.data.vertices, self.data.triangles)
        return self._areas

    def _specular_table(self) -> np.ndarray:
        if self._spec is None:
            if self._spec_source is not None and self._spec_source[0] == "env":
                base = lighting_cube(self._env, 32, None)
            elif self.cube is not None:
                base = self.cube
            else:
                raise TranslumeError("set the lighting before shading")
            pre = prefiltered_cube(base, SPECULAR_EXPONENT, resolution=SPECULAR_RESOLUTION)
            self._spec = np.ascontiguousarray(np.moveaxis(pre, -1, 0))
        return self._spec

    # -- view
    def shade(self, eye, components=("multiple", "single", "specular")) -> np.ndarray:
        """Per-vertex linear radiance (V, 3) float32 for an eye point (3,) in mesh units."""
        if self.cube is None:
            raise TranslumeError("set the lighting before shading")
        comps = _check_components(components, self.data)
        missing = [c for c in comps if c in self.data.groups and c not in self._fresh]
        if missing:
            self.active.update(missing)
            self._relight(self.cube)
        t0 = time.perf_counter()
        d = self.data
        flags = np.array([c in comps for c in ("multiple", "single", "specular", "baseline")], np.int64)
        ms = self.products.get("multiple", self._empty)
        ss = self.products.get("single", self._empty)
        bl = self.products.get("baseline", self._empty)
        if self._view_last is None:  # (M, K) channel-last radial tables, modes, inverse spacing
            pv = d.phase_view
            self._view_last = ((np.zeros((2, 0), np.float32), np.zeros(0, np.int64), 0, np.float32(1.0)) if pv is None
                               else (np.ascontiguousarray(np.asarray(pv.table, np.float32).T), pv.trig_index,
                                     pv.max_mode, np.float32(pv.inv_step)))
        view, tidx, mmax, vstep = self._view_last
        if not flags[1]:
            view, tidx = view[:, :0], tidx[:0]
        albedo = d.albedo if d.albedo is not None else np.ones(3)
        if flags[2]:
            table = self._specular_table()
            if self._spec_last is None or self._spec_last[0] is not table:
                self._spec_last = (table, np.ascontiguousarray(np.moveaxis(table, 0, -1), np.float32))
            spec = self._spec_last[1]
        else:
            spec = self._no_spec
        out = np.empty((len(d.vertices), 3), np.float32)
        ka, kw = self._keys if (flags[1] and self._keys is not None) else (self._no_keys, self._no_dirs)
        traced_single = self.key_single == "traced" and ka.shape[0] == len(d.vertices)
        if traced_single:  # the shade kernel leaves the key lights out; traced below
            ka, kw = self._no_keys, self._no_dirs
        split = bool(flags[1]) and self.nonnegative and "single" in self.products
        if split:  # the kernel adds the clamped single term and sums it (signed and clamped) per chunk
            if self._single_buf is None or len(self._single_buf) != len(d.vertices):
                self._single_buf = np.empty((len(d.vertices), 3), np.float32)
        sout, area = (self._single_buf, self._vertex_areas()) if split else (self._no_single, self._no_area)
        _shade_kernel(d.vertices, d.normals, np.asarray(eye, np.float32).reshape(3), np.float32(d.eta), ms, ss,
                      view, tidx, mmax, vstep, bl, np.asarray(albedo, np.float32), spec, np.ascontiguousarray(self._spec_rot, np.float32),
                      flags, self._fresnel, self._msview, np.float32(d.g), ka, kw, out, sout, area, self._shade_sums)
        self.stats["single_projected"] = 0
        if split:  # the clamped single term, scaled to keep its signed surface integral (app.positivity)
            sums = self._shade_sums
            neg = int(sums[:, 6].sum())
            if neg:
                pos, tot = sums[:, 0:3].sum(0), sums[:, 3:6].sum(0)
                factor = np.where((tot > 0) & (pos > 0), tot / np.where(pos > 0, pos, 1.0), 0.0)
                _add_scaled(out, sout, (factor - 1.0).astype(np.float32))
                self.stats["single_projected"] = neg
        self.stats["key_single_rays"] = 0
        if traced_single:  # non-negative: added after the projection
            out += self._traced_key_single(eye)
        self.stats["view_ms"] = (time.perf_counter() - t0) * 1e3
        return out
