"""Run-time relighting: lighting vector x cached transport -> per-vertex radiance.

Radiance model (docs/design.md section 3; directions: ``w_o`` unit, from the vertex
toward the eye, ``n`` the unit vertex normal, ``c = max(n . w_o, 0)``):

* multiple  ``L_d = (1/pi) F_t(eta, c) <T_d[v, :, ch], L_ch>``
* single    ``L_1 = F_t(eta, c) sum_k h_k(w_o') <T_k[v, :, ch], L_ch>`` with
  ``w_o'`` the refracted view direction (:func:`translume.bake.spherical.refract`)
* baseline  ``L_0 = albedo_ch / pi <B[v, :], L_ch>`` (shadowed diffuse PRT, no
  scattering; the paper's Table 1 baseline)
* specular  ``F_r(eta, c) S(r)``, ``r = 2 c n - w_o`` the mirror direction and
  ``S`` the Phong-prefiltered environment (:data:`SPECULAR_EXPONENT`).

``L`` is the lighting vector (6x32x32 = 6144 coefficients, bake.haar layout) of
the cube of texel-average *radiance* in the basis of the group (``Group.basis``:
the orthonormal Haar for single scattering and the baseline, the multiple
scattering's bake basis, Haar or the LeGall 5/3 basis of bake.wavelet, whose lighting
vector is l_i = <B_i, L>); transport
vectors carry the solid angles, so ``<T, L>`` equals the texel-basis sum.  Each
basis keeps its own ``light_terms`` largest lighting coefficients.

The run-time layout (one index set per group and vertex, blocks of :data:`BLOCK` vertices
whose entries are sorted by basis coefficient, so a lighting change reads only the kept
coefficients' entries) is described in :mod:`.layout`; the view-dependent part
(:meth:`RelightEngine.shade`) reads only the ``K + 2`` per-vertex products.

:func:`exact_radiance` is the reference: float64, all 6144 lighting
coefficients, the stored (or dense, :meth:`TransportData.from_dense`)
transport without the run-time layout, numpy only.

Modules, by layer:

* :mod:`.kernels`: the numba kernels (layout, lighting change, view change);
* :mod:`.layout`: :class:`Group` and :class:`TransportData`, the blocked layout;
* :mod:`.load`: :func:`load_transport`, a bake's cache entries -> TransportData;
* :mod:`.view`: the Fresnel and multiple-scattering view tables;
* :mod:`.engine`: :class:`RelightEngine`;
* :mod:`.reference`: :func:`exact_radiance` and the bake re-runs
  (:func:`reference_untruncated`, :func:`bake_inputs`).
"""

from translume.app.relight.layout import (BLOCK, COMPONENTS, DENSE_FRACTION, SIZE, Group, TransportData,
                                          TransportError)
from translume.app.relight.view import (FRESNEL_TABLE_SIZE, MULTIPLE_VIEW_SIZE, SPECULAR_EXPONENT,
                                        SPECULAR_RESOLUTION, fresnel_table, multiple_view_table)
from translume.app.relight.load import load_transport
from translume.app.relight.engine import KEYED_GROUPS, NONNEGATIVE_GROUPS, RelightEngine
from translume.app.relight.reference import bake_inputs, exact_radiance, reference_untruncated

__all__ = ["BLOCK", "COMPONENTS", "DENSE_FRACTION", "FRESNEL_TABLE_SIZE", "Group", "KEYED_GROUPS",
           "MULTIPLE_VIEW_SIZE", "NONNEGATIVE_GROUPS", "RelightEngine", "SIZE", "SPECULAR_EXPONENT",
           "SPECULAR_RESOLUTION", "TransportData", "TransportError", "bake_inputs", "exact_radiance",
           "fresnel_table", "load_transport", "multiple_view_table", "reference_untruncated"]
