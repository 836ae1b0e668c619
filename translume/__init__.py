"""translume: interactive relighting of translucent objects with precomputed radiance transfer.

One package, laid out by the data flow (docs/design.md):

* ``translume.bake``: mesh -> samples -> visibility -> irradiance -> wavelets -> hierarchy ->
  per-vertex transport;
* ``translume.cache``: the content-addressed transport cache on disk;
* ``translume.app``: relight engine, renderers, viewer and the ``translume`` command;
* ``translume.assets``, ``translume.shaders``: bundled meshes, materials, environments, GLSL.

``translume.errors`` and ``translume.progress`` sit at the top: every layer raises the
former and reports through the latter.  Dependencies point one way: app -> bake -> cache
(tests/test_architecture.py).
"""

__version__ = "0.1.0"
