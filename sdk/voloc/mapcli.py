"""``voloc map ...`` sub-commands: ``map info FILE [--json]`` and ``map verify FILE``."""

from __future__ import annotations

import json
import sys


def register(subparsers) -> None:
    parser = subparsers.add_parser("map", help="inspect and check .vlmap map files")
    sub = parser.add_subparsers(dest="map_command", metavar="ACTION")
    parser.set_defaults(func=lambda args: parser.print_help() or 2)

    info = sub.add_parser("info", help="summary of a map file: id, version, segments, bytes per section, models")
    info.add_argument("file", metavar="FILE")
    info.add_argument("--json", action="store_true", help="print the summary as JSON")
    info.set_defaults(func=_info)

    verify = sub.add_parser("verify", help="check every checksum and length; exit 1 when anything is wrong")
    verify.add_argument("file", metavar="FILE")
    verify.set_defaults(func=_verify)


def _info(args) -> int:
    from .mapfile import MapFile

    try:
        with MapFile.open(args.file) as m:
            info = m.info()
    except OSError as exc:
        print(f"voloc: error: cannot read {args.file}: {exc.strerror or exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(info, indent=2, sort_keys=True))
        return 0
    print(_format_info(info))
    return 0


def _format_info(info: dict) -> str:
    counts = info["counts"]
    desc = info["descriptors"]
    q = info["quantization"]
    sequences = ", ".join(f"{seq} ({n})" for seq, n in sorted(info["sequences"].items())) or "-"
    lines = [
        f"map {info['map_id']}  ({info['file']})",
        f"  format version   {info['format_version']}, written by {info.get('writer') or '?'}"
        f", created {info.get('created') or '?'}",
        f"  frame            {info.get('frame')}",
        f"  box size         {' x '.join(f'{v:g}' for v in info['box_size'])} m"
        f", grids {', '.join(f'{g:g}' for g in info.get('grid_sizes') or [])} m",
        f"  segments         {counts['segments']}  sequences: {sequences}",
        f"  points           {counts['points']} compressed points, xyz + {counts['features']} features"
        f" ({counts['points'] / max(counts['segments'], 1):.0f} per segment)",
        f"  descriptors      dim {counts['descriptor_dim']}, {desc['dtype']}"
        + (", L2-normalised" if desc.get("l2_normalised") else ""),
        f"  xyz step         {', '.join(f'{s * 1000:.3f}' for s in q['xyz']['step'])} mm"
        f" ({q['xyz']['dtype']}, {q['xyz'].get('coding')})",
        f"  file size        {info['file_bytes']} bytes (header {info['header_bytes']})",
        "  sections         name          stored bytes     raw bytes  codec",
    ]
    for s in info["sections"]:
        lines.append(f"                   {s['name']:<12}{s['length']:>14}{s['raw_length']:>14}  {s['codec']}")
    models = info.get("models") or {}
    if models:
        lines.append("  models")
        for name, entry in sorted(models.items()):
            sha = entry.get("sha256", "")
            digest = f"{sha[:16]}..." if sha else "-"
            lines.append(f"                   {name}: {entry.get('file', '?')}  sha256 {digest}")
    else:
        lines.append("  models           none recorded")
    return "\n".join(lines)


def _verify(args) -> int:
    from .mapfile import verify_map

    try:
        problems = verify_map(args.file)
    except OSError as exc:
        problems = [f"cannot read {args.file}: {exc.strerror or exc}"]
    if not problems:
        print(f"OK {args.file}")
        return 0
    for problem in problems:
        print(problem)
    print(f"voloc map verify: {len(problems)} problem(s) in {args.file}", file=sys.stderr)
    return 1
