"""Loading a bake into the relight engine's :class:`~translume.app.relight.layout.TransportData`.

:func:`load_transport` takes a ``bake.pipeline.BakeResult`` (or a transport cache
``Entry``), checks every array the unchecked kernels will read
(``cache.validate.check_arrays``, then the cross-entry shapes), and builds the
blocked run-time layout of each group (numba, once).
"""

from __future__ import annotations

import numpy as np

from translume.app.relight.layout import SIZE, TransportData, TransportError, _group, _unit
from translume.app.relight.view import multiple_view_table
from translume.bake.phase import PhaseView


def load_transport(result) -> TransportData:
    """Run-time data from a bake: a ``bake.pipeline.BakeResult`` (``entry`` + optional
    ``single``) or a transport cache ``Entry``.  Builds the blocked layout (numba)."""
    entry = getattr(result, "entry", result)
    single = getattr(result, "single", None)
    if entry is None or not hasattr(entry, "arrays"):
        raise TransportError("no transport entry to load")
    a, m = entry.arrays, entry.meta
    from translume.cache.validate import EntryInvalid, check_arrays

    try:  # the layout kernels run without bounds checks: bounds, offsets, finiteness first
        check_arrays("transport", a, {"size": SIZE, **m}, require=False, claimed_only=False)
        if single is not None:
            check_arrays("single", single.arrays, {"size": m.get("size", SIZE), **single.meta},
                         require=False, claimed_only=False)
    except EntryInvalid as exc:
        raise TransportError(f"unusable bake: {exc.reason}; rebake with --force") from None
    mat = m.get("material") or {}
    eta = float(mat.get("eta", m.get("eta", 1.3)))
    groups = {"multiple": _group("multiple", a["td_offsets"], a["td_index"], a["td_q"], a["td_scale"],
                                 int(m.get("size", SIZE)), 3, str(m.get("wavelet", "haar")))}
    K, view, albedo = 0, None, None
    extra = {}
    if single is not None:
        s, sm = single.arrays, single.meta
        if "vis16" in s and "thickness" in s and "sigma_s" in sm and "sigma_t" in sm:
            extra = {"vis16": np.ascontiguousarray(s["vis16"], np.uint8),
                     "thickness": np.ascontiguousarray(s["thickness"], np.float64),
                     "sigma_s": np.asarray(sm["sigma_s"], np.float64).reshape(3),
                     "sigma_t": np.asarray(sm["sigma_t"], np.float64).reshape(3), "g": float(sm.get("g", 0.0))}
        size = int(sm.get("size", m.get("size", SIZE)))
        if "ss_offsets" in s:
            K = int(sm.get("phase_terms", s["ss_scale"].shape[1] // 3))
            view = PhaseView(np.asarray(s["phase_view"], np.float32), np.asarray(s["phase_modes"], np.int32),
                             float(sm["phase_rho_max"]))
            groups["single"] = _group("single", s["ss_offsets"], s["ss_index"], s["ss_q"], s["ss_scale"],
                                      size, 3 * K)
        if "bl_offsets" in s:
            albedo = np.asarray(sm.get("albedo", (1.0, 1.0, 1.0)), np.float64).reshape(3)
            groups["baseline"] = _group("baseline", s["bl_offsets"], s["bl_index"], s["bl_q"], s["bl_scale"],
                                        size, 3)
        eta = float(sm.get("eta", eta))
        if "open_sky" in s and "ss_offsets" in s and "sigma_s" in sm and "sigma_t" in sm:
            flags = np.asarray(s["open_sky"], np.uint8)
            if flags.any():
                from translume.app.opensky import OpenSky

                sig_s = np.asarray(sm["sigma_s"], np.float64).reshape(3)
                sig_t = np.asarray(sm["sigma_t"], np.float64).reshape(3)
                try:
                    extra["open_sky"] = OpenSky(flags, np.asarray(s["phase_light"], np.float64),
                                                np.asarray(s["phase_modes"], np.int32), float(sm["phase_rho_max"]),
                                                eta, np.where(sig_t > 0, sig_s / np.where(sig_t > 0, sig_t, 1.0), 0.0))
                except ValueError as exc:
                    raise TransportError(f"unusable bake: {exc}; rebake with --force") from None
    nv = len(a["vertices"])
    if len(a["normals"]) != nv or np.asarray(a["triangles"]).max(initial=-1) >= nv:
        raise TransportError("the transport entry's vertices, normals and triangles do not match")
    for name, g in groups.items():  # the kernels run without bounds checks: check once here
        if len(g.offsets) != nv + 1:
            raise TransportError(f"the {name} transport has {len(g.offsets) - 1} vertices, the mesh {nv} "
                                 "(entries from different bakes); rebake with --force")
    if view is not None and view.terms != K:
        raise TransportError(f"phase_view has {view.terms} terms, the single transport {K}")
    sky = extra.get("open_sky")
    if sky is not None and sky.flags.shape != (nv, 2):
        raise TransportError("the single entry's open_sky flags do not match the mesh; rebake with --force")
    if "vis16" in extra and (extra["vis16"].shape != (nv, 192) or extra["thickness"].shape != (nv,)
                  or not np.all(np.isfinite(extra["thickness"]))):
        raise TransportError("the single entry's vis16/thickness do not match the mesh; rebake with --force")
    profile = str((m.get("params") or {}).get("profile", "dipole"))
    if "single" in groups and mat and "total_reflectance" in m:
        from translume.bake.profiles import SUBTRACTS_SINGLE

        if profile in SUBTRACTS_SINGLE:
            from translume.material import Material

            try:
                material = Material.from_dict({**mat, "eta": eta})
                extra["multiple_view"] = multiple_view_table(material, m["total_reflectance"])
            except (KeyError, TypeError, ValueError) as exc:
                raise TransportError(f"unusable bake: material record {exc}; rebake with --force") from None
    return TransportData(np.asarray(a["vertices"], np.float32), _unit(a["normals"]),
                         np.asarray(a["triangles"], np.int32), eta, mat, groups, K, view, albedo,
                         name=str(m.get("mesh", "")), unit_mm=float(m.get("unit_mm") or 1.0), **extra)
