"""The shared ``voloc bench ...`` parent command: each stage adds its benchmark (``bench qpc``,
``bench storage``, ...) through :func:`bench_subparsers`, which creates the parent once."""

from __future__ import annotations


def bench_subparsers(subparsers):
    """The sub-parser set of ``voloc bench``, created on first use."""
    parser = subparsers.choices.get("bench")
    if parser is None:
        parser = subparsers.add_parser("bench", help="benchmarks that write JSON (and plots)")
        parser.set_defaults(func=lambda args: parser.print_help() or 2)
        parser.voloc_bench_subparsers = parser.add_subparsers(dest="bench_command", metavar="BENCH")
    return parser.voloc_bench_subparsers

