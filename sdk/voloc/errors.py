"""Every exception voloc raises on purpose, in one place.

Each names the offending file, field or value in its message. They subclass the built-in exception a caller
would otherwise expect (``ValueError`` for bad data, ``ImportError`` for a missing extra) so that generic
handlers keep working.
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
