"""Bake: mesh -> samples -> visibility -> irradiance transport -> wavelets -> octree -> per-vertex transport.

Pure numeric code on arrays; only ``vis_gl`` and ``vis_embree`` touch devices.
"""

import os as _os

# numba's default probes TBB first; the TBB shipped beside open3d is too old and warns.
_os.environ.setdefault("NUMBA_THREADING_LAYER_PRIORITY", "omp workqueue tbb")
