"""``translume view``: the Open3D desktop viewer (open3d.visualization.gui).

Architecture (issue 5):

* one :class:`~translume.app.viewer.settings.Settings` value holds everything shown;
  every control, key and mouse drag builds an edited copy and calls
  :meth:`Viewer.apply <translume.app.viewer.window.Viewer.apply>`, the one place that
  decides (:func:`~translume.app.viewer.settings.plan`) what to redo;
* the UI thread only posts work: a *bake worker* (``bake.pipeline.bake`` through the
  cache, progress into the window, the old result stays interactive) and a *relight
  worker* (environment binning, ``RelightEngine.set_environment`` / ``shade``, tone
  mapping) that always takes the latest request - stale requests are dropped, never
  queued; results come back through ``post_to_main_thread``;
* the object is a ``t.geometry.TriangleMesh`` (positions, vertex normals, float32
  colours) whose colours are replaced in place each frame with
  ``scene.update_geometry(name, PointCloud, UPDATE_COLORS_FLAG)`` (docs/design.md section 5),
  never re-added;
* Open3D's post-processing is off and every material is unlit, so the colours on screen
  are exactly ``app.imageio.tonemap(radiance, exposure)`` (sRGB bytes);
* the environment is a large inward-facing sphere (:func:`~translume.app.viewer.sky.sky_sphere`)
  centred on the eye and rotated with the lighting (Open3D's skybox cannot rotate).

Modules, by layer (only :mod:`.launch` is imported with the package; it is cheap):

``launch``      :func:`run` (the entry point of the CLI's ``view``), :func:`check_display`
``settings``    :class:`Settings`, :func:`plan` (what a change costs), ``from_args``
``window``      ``Viewer``: the window, the apply path, worker plumbing, camera, events
``panel``       the side panel, timing overlay and help box (construction, layout, sync)
``controls``    shortcut table, environment-drag routing, drawn frame rate (no window)
``workers``     ``LatestWorker``, ``PostingProgress``, the bake job and the relight job
``sky``         the environment sphere: lat-long grid and binning, display colours
``marble``      the procedural marble pattern per vertex (as shaders/display.glsl)
``scene3d``     Open3D tensor meshes and in-place colour updates
``screenshot``  PNG (shown pixels) + EXR (linear radiance) screenshots

Tests drive the real window with tests/gui_driver.py through the ``driver`` hook of
:func:`run` (see :class:`translume.app.viewer.window.Driver`).
"""

from translume.app.viewer.launch import NoDisplayError, check_display, run

__all__ = ["NoDisplayError", "check_display", "run"]
