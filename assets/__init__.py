"""Bundled meshes, material presets and the environment-map registry."""
