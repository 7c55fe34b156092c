"""The shared ``voloc bench ...`` parent command: each stage adds its benchmark (``bench qpc``,
``bench storage``, ...) through :func:`bench_subparsers`, which creates the parent once."""

from __future__ import annotations

import argparse
import math


def bench_subparsers(subparsers):
    """The sub-parser set of ``voloc bench``, created on first use."""
    parser = subparsers.choices.get("bench")
    if parser is None:
        parser = subparsers.add_parser("bench", help="benchmarks that write JSON (and plots)")
        parser.set_defaults(func=lambda args: parser.print_help() or 2)
        parser.voloc_bench_subparsers = parser.add_subparsers(dest="bench_command", metavar="BENCH")
    return parser.voloc_bench_subparsers


def positive_int(text: str) -> int:
    """An argparse type: a whole number >= 1 (a count or a limit; 0 would be no work or divide by it)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def positive_float(text: str) -> float:
    """An argparse type: a finite number > 0 (a duration)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return value
