"""translume.app.relight: the relight engine, for now one module (:mod:`.engine`); the next
commit splits it by layer (kernels, layout, load, view, engine, reference)."""

from translume.app.relight.engine import *  # noqa: F401,F403
from translume.app.relight.engine import (BLOCK, FRESNEL_TABLE_SIZE, SIZE, __all__, _bake_inputs,  # noqa: F401
                                          _face_uv32, _group, _relight_kernel, fresnel_table, multiple_view_table,
                                          reference_untruncated)
