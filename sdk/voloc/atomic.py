"""Files that are either wholly written or not there: write to a temporary file beside, fsync, rename.

Every writer in voloc that replaces a file a user may already have (pose files, calibration, map files) goes
through :func:`write_atomic`, so a crash or a full disk never leaves a half-written file or loses the old one.
"""

from __future__ import annotations

import os
import secrets
from collections.abc import Iterable
from pathlib import Path


def write_atomic(path: str | Path, parts: Iterable[bytes]) -> int:
    """Write ``parts`` to a temporary file beside ``path``, fsync it, then rename it over ``path``.

    The temporary file is created with mode 0666 minus the umask (as ``open`` would), not mkstemp's 0600, so
    that a map written by one user stays readable by a server running as another.
    """
    path = Path(path)
    directory = path.parent if str(path.parent) else Path(".")
    tmp = directory / f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)
    try:
        with os.fdopen(fd, "wb") as f:
            for part in parts:
                f.write(part)
            f.flush()
            os.fsync(f.fileno())
            size = f.tell()
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    _fsync_directory(directory)
    return size


def _fsync_directory(directory: Path) -> None:
    """Make the rename durable where the platform allows it (POSIX); best effort."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_json(path: str | Path, value, **dumps) -> int:
    """``value`` as indented JSON (``json.dumps`` keywords in ``dumps``) through :func:`write_atomic`, creating
    its folder: a failed write keeps the old file whole (a report, so a missing folder is made, not an error)."""
    import json

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    return write_atomic(path, [(json.dumps(value, indent=2, **dumps) + "\n").encode("utf-8")])
