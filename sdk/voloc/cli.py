"""The ``voloc`` command line.

Each stage module contributes its own sub-commands through a ``register(subparsers)`` function listed in
``COMMAND_MODULES``; this file only assembles them, so adding a command never touches another stage's code.
Library code raises typed exceptions (``voloc.errors``); only this module prints and sets the exit status.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

from . import __version__
from .errors import SettingError, VolocError

# Modules that define ``register(subparsers)``. One line per stage.
COMMAND_MODULES = [
    "voloc.demo",
    "voloc.sim.cli",
    "voloc.mapcli",
    "voloc.vo.cli",
    "voloc.gpccli",
    "voloc.servercli",
    "voloc.recallcli",
    "voloc.bandwidthbench",
    "voloc.mapbuildbench",
]


def versions() -> str:
    """voloc and the versions of the runtime libraries it leans on, one per line."""
    import cv2
    import numpy
    import onnxruntime

    return "\n".join(
        [
            f"voloc {__version__}",
            f"numpy {numpy.__version__}",
            f"cv2 {cv2.__version__}",
            f"onnxruntime {onnxruntime.__version__}",
        ]
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="voloc", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="store_true", help="print voloc and library versions and exit")
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    """The ``voloc`` command: 0 done, 1 a library error (printed, naming its file or value), 2 a usage error or a
    setting out of range (argparse's, or a ``SettingError`` naming the option and its value), 130 interrupted
    (Ctrl-C, while the commands load too); a closed output pipe (``voloc map info M | head``) ends it quietly."""
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                            format="%(levelname)s %(name)s: %(message)s")
        if args.version:
            print(versions())
            return 0
        if not getattr(args, "func", None):
            parser.print_help()
            return 2
        return int(args.func(args) or 0)
    except SettingError as exc:   # an option out of range that argparse's types let through: a usage error
        print(f"voloc: error: {exc}", file=sys.stderr)
        return 2
    except VolocError as exc:
        print(f"voloc: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("voloc: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:   # the reader went away: no traceback, and none from the interpreter's final flush
        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except (OSError, ValueError):
            pass
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
