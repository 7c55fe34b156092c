"""Every exception voloc raises on purpose, in one place.

Each names the offending file, field or value in its message. They subclass the built-in exception a caller
would otherwise expect (``ValueError`` for bad data or a setting out of range, ``ImportError`` for a missing
extra) so that generic handlers keep working.
"""

from __future__ import annotations


class VolocError(Exception):
    """Base class of all voloc errors."""


class DatasetError(VolocError, ValueError):
    """A dataset on disk is missing or malformed. The message names the file (and line, where one applies)."""

    def __init__(self, message: str, path: object | None = None, line: int | None = None):
        where = ""
        if path is not None:
            where = f"{path}"
            if line is not None:
                where += f":{line}"
            where += ": "
        super().__init__(where + message)
        self.path = path
        self.line = line


class SettingError(VolocError, ValueError):
    """A setting, option or argument is out of its range or of the wrong kind (a config field, a keyword, a
    command-line option); the message names it and the value. No file is involved: the command line reports it as
    a usage error (exit status 2)."""


class OutputExistsError(VolocError, FileExistsError):
    """An output folder or file exists and overwriting was not asked for."""


class MapFormatError(VolocError, ValueError):
    """A map file is truncated, corrupted, of another format or of a future version."""


class MissingDependencyError(VolocError, ImportError):
    """An optional dependency is not installed; the message gives the pip command that installs it."""


def require(module: str, extra: str, package: str | None = None):
    """Import an optional dependency, or raise MissingDependencyError with the install hint."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise MissingDependencyError(
            f"{package or module} is needed for this feature: pip install 'voloc[{extra}]'"
        ) from exc


class FrameError(VolocError, ValueError):
    """A frame fed to the visual odometry is unusable (size, dtype or layout); ``index`` names the frame."""

    def __init__(self, message: str, index: int | None = None):
        super().__init__(f"frame {index}: {message}" if index is not None else message)
        self.index = index


class CalibrationError(VolocError, ValueError):
    """Camera intrinsics are missing or malformed."""


class ModelError(VolocError, ValueError):
    """An ONNX model file is missing, unreadable or does not have the inputs the stage expects."""


# ---- talking to a map server and caching its maps (voloc.transport, voloc.mapcache, voloc.server)


class MapServiceError(VolocError):
    """Base of the errors of a map-server exchange. ``url``, ``status`` (HTTP status or None when no answer came)
    and ``detail`` (the server's message) say what happened."""

    def __init__(self, message: str, *, url: str | None = None, status: int | None = None,
                 detail: str | None = None):
        super().__init__(message)
        self.url = url
        self.status = status
        self.detail = detail


class AuthenticationError(MapServiceError, PermissionError):
    """The server refused the API key (HTTP 401/403): missing, wrong or revoked."""


class MapNotFoundError(MapServiceError, LookupError):
    """The server (or the local path) has no such map (HTTP 404)."""


class RequestRejectedError(MapServiceError, ValueError):
    """The server rejected the request as malformed or too large (HTTP 400, 413, 422); ``detail`` says why."""


class ServerError(MapServiceError, ConnectionError):
    """The server failed (HTTP 5xx) or kept answering 429 after the retries; ``retry_after`` is the server's
    last Retry-After in seconds, where it gave one."""

    def __init__(self, message: str, *, retry_after: float | None = None, **kwargs):
        super().__init__(message, **kwargs)
        self.retry_after = retry_after


class OfflineError(MapServiceError, ConnectionError):
    """The server could not be reached (connection refused, timeout, DNS) after the retries and nothing usable is
    in the cache."""


class DownloadError(MapServiceError, OSError):
    """A map download could not be completed into a verified file (SHA-256 mismatch on every try, size beyond the
    manifest, or a file that is not a valid map); nothing was put into the cache."""


class MapChangedError(DownloadError):
    """The map file changed on the server during its download (its ETag is not the manifest's digest): fetch the
    manifest again."""


class WireFormatError(VolocError, ValueError):
    """A request or response body of the voloc wire format is malformed: wrong magic, version, length, or values
    that are not finite. The message names the field."""
