"""Bake: mesh -> samples -> visibility -> irradiance transport -> Haar -> octree -> per-vertex transport.

Pure numeric code on arrays; only ``vis_gl`` and ``vis_embree`` touch devices.
"""
