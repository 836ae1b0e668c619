"""Error types that the CLI reports as one line and a non-zero exit code."""


class TranslumeError(Exception):
    """Base class: a user-facing problem (bad input, missing dependency, damaged file)."""


class MeshError(TranslumeError):
    """A mesh could not be loaded or failed validation."""


class EnvMapError(TranslumeError):
    """An environment map could not be read or is unusable."""


class CacheError(TranslumeError):
    """A cache entry is damaged, foreign or could not be written."""


class BackendError(TranslumeError):
    """A compute or display backend (EGL, Embree, Vulkan, X) is unavailable."""
