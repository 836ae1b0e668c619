"""translume.app: relight engine, renderers, viewer and the command line."""
