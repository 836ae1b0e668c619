"""Error types that the CLI reports as one line and a non-zero exit code, and
:func:`one_line`, the one formatter of such a line."""


class TranslumeError(Exception):
    """Base class: a user-facing problem (bad input, missing dependency, damaged file)."""


class MeshError(TranslumeError):
    """A mesh could not be loaded or failed validation."""


class ImageError(TranslumeError):
    """An image file (EXR, PNG, JPEG, TIFF, Radiance HDR) could not be read or written
    (``translume.assets.imageio``)."""


class EnvMapError(ImageError):
    """An environment map could not be read or is unusable."""


class CacheError(TranslumeError):
    """A cache entry is damaged, foreign or could not be written."""


class BackendError(TranslumeError):
    """A compute or display backend (EGL, Embree, Vulkan, X) is unavailable."""


def one_line(error: BaseException | str, *, kind: bool = False) -> str:
    """The one-line form of an error (or of a message text) for the terminal and status bars.

    The first line of its stripped text; an exception with no text gives its class name,
    an empty message text gives ``""``. With ``kind`` an exception that is not a
    :class:`TranslumeError` (a bug, or a library's own error) is prefixed with its class
    name, ``"KeyError: 'x'"``. Every one-line error of the command line, the image
    readers, ``reference`` and ``doctor`` goes through here.
    """
    text = str(error).strip()
    if isinstance(error, BaseException):
        if not text:
            return error.__class__.__name__
        if kind and not isinstance(error, TranslumeError):
            text = f"{error.__class__.__name__}: {text}"
    return text.splitlines()[0].strip() if text else ""
