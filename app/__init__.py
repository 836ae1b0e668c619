"""translume application: relight engine, renderers, GUI and the command line."""

__version__ = "0.1.0"
