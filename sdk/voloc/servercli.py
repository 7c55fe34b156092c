"""``voloc serve MAP.vlmap [MORE.vlmap] [--host H] [--port P] [--api-key-file F]``: the map server;
``voloc fetch URL``: download a map into the cache (with a byte progress bar); ``voloc bench load``: server
throughput on loopback (``voloc.loadbench``)."""

from __future__ import annotations

import json
import os
import sys

from .verify import DEFAULT_DESCRIPTOR_WEIGHT, DEFAULT_SCREEN_K, DEFAULT_TOP_K as DEFAULT_VERIFY_K


def register(subparsers) -> None:
    serve = subparsers.add_parser(
        "serve", help="serve .vlmap maps over HTTP (localize, manifests, downloads)",
        description="Start the voloc map server (FastAPI + uvicorn, pip install 'voloc[server]'). Endpoints: "
                    "POST /v1/localize, POST /v1/localize/qpc, GET /v1/maps, GET /v1/maps/ID, "
                    "GET /v1/maps/ID/file, GET /healthz, GET /docs.")
    serve.add_argument("maps", nargs="+", metavar="MAP.vlmap", help="map files to serve (ids from their headers)")
    serve.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    serve.add_argument("--port", type=int, default=8000, help="port (default 8000)")
    serve.add_argument("--api-key-file", metavar="F", help="require one of these API keys (one per line)")
    serve.add_argument("--max-body-bytes", type=int, default=None, metavar="N",
                       help="largest request body accepted (default 1 MiB); larger ones get 413")
    serve.add_argument("--aggregator", metavar="ONNX", help="aggregator model for QPC queries (default: the "
                                                            "shipped one when present; 'none' to disable)")
    serve.add_argument("--workers", type=int, default=1, help="server processes (default 1)")
    serve.add_argument("--batch-window-ms", type=float, default=1.0, metavar="MS",
                       help="how long a descriptor query may wait for others to share one matrix product "
                            "(default 1 ms; 0: only queries that arrive together)")
    serve.add_argument("--verify-k", type=int, default=DEFAULT_VERIFY_K, metavar="K",
                       help=f"re-rank a query cloud's top K by geometric verification (default {DEFAULT_VERIFY_K}; "
                            "0: off)")
    serve.add_argument("--screen-k", type=int, default=DEFAULT_SCREEN_K, metavar="K",
                       help="verify the best --verify-k of the descriptor's top K by a coarse verification first "
                            f"(default {DEFAULT_SCREEN_K}; 0 or <= --verify-k: no screen)")
    serve.add_argument("--descriptor-weight", type=float, default=DEFAULT_DESCRIPTOR_WEIGHT, metavar="W",
                       help="rank a query cloud's verified candidates by fit score + W x descriptor cosine (a "
                            f"tie-breaker; default {DEFAULT_DESCRIPTOR_WEIGHT:g}; 0: the fit alone)")
    serve.add_argument("--log-level", default="warning", choices=["critical", "error", "warning", "info", "debug"])
    serve.set_defaults(func=_serve)

    fetch = subparsers.add_parser("fetch", help="download a map from a map server into the cache",
                                  description="Download (or reuse) a map into $VOLOC_CACHE or ~/.cache/voloc and "
                                              "print its path. URL: http://HOST:PORT/v1/maps/ID (or the server "
                                              "root when it holds one map).")
    fetch.add_argument("url", metavar="URL")
    fetch.add_argument("--cache", metavar="DIR", help="cache folder (default $VOLOC_CACHE or ~/.cache/voloc)")
    fetch.add_argument("--api-key-file", metavar="F", help="API key (first line of the file)")
    fetch.add_argument("--no-progress", action="store_true", help="no progress bar")
    fetch.set_defaults(func=_fetch)

    from .benchcli import bench_subparsers
    from .loadbench import register as register_load

    register_load(bench_subparsers(subparsers))


def _serve(args) -> int:
    from .errors import require
    from .server import DEFAULT_MAX_BODY_BYTES, aggregator_from_arg, create_app, read_api_keys

    uvicorn = require("uvicorn", "server")
    require("fastapi", "server")
    for path in args.maps:
        if not os.path.isfile(path):
            print(f"voloc: error: map file not found: {path}", file=sys.stderr)
            return 1
    if args.max_body_bytes is not None and args.max_body_bytes < 1:
        print(f"voloc: error: --max-body-bytes must be >= 1, got {args.max_body_bytes}", file=sys.stderr)
        return 2
    max_body = args.max_body_bytes or DEFAULT_MAX_BODY_BYTES
    try:
        keys = read_api_keys(args.api_key_file) if args.api_key_file else None
    except (OSError, ValueError) as exc:
        print(f"voloc: error: API key file: {exc}", file=sys.stderr)
        return 1
    for flag, value in (("--verify-k", args.verify_k), ("--screen-k", args.screen_k),
                        ("--descriptor-weight", args.descriptor_weight), ("--batch-window-ms", args.batch_window_ms)):
        if not 0 <= value < float("inf"):   # NaN too
            print(f"voloc: error: {flag} must be >= 0, got {value}", file=sys.stderr)
            return 2
    agg_arg = None if (args.aggregator or "").lower() == "none" else (args.aggregator or "default")
    options = dict(host=args.host, port=args.port, log_level=args.log_level, access_log=False)
    aggregator = aggregator_from_arg(agg_arg)
    app = create_app(args.maps, api_keys=keys, max_body_bytes=max_body, aggregator=aggregator,
                     batch_window=args.batch_window_ms / 1000, verify_k=args.verify_k,
                     screen_k=args.screen_k, descriptor_weight=args.descriptor_weight)
    if args.workers > 1:
        # The app above only checked the maps and the model here, where a bad one ends the command (in the
        # workers it would fail, and uvicorn restart them, for ever).
        for served in app.state.maps.values():
            served.close()
        # Several processes need the app by import path; they read their configuration from the environment.
        config = {"maps": [os.path.abspath(p) for p in args.maps], "api_key_file": args.api_key_file and
                  os.path.abspath(args.api_key_file), "max_body_bytes": max_body,
                  "aggregator": agg_arg if agg_arg in (None, "default") else os.path.abspath(agg_arg),
                  "batch_window": args.batch_window_ms / 1000, "verify_k": args.verify_k,
                  "screen_k": args.screen_k, "descriptor_weight": args.descriptor_weight}
        os.environ["VOLOC_SERVE_CONFIG"] = json.dumps(config)
        uvicorn.run("voloc.server:app_from_env", factory=True, workers=args.workers, **options)
        return 0
    maps = app.state.maps
    qpc = "on" if aggregator is not None else "off (no aggregator)"
    print(f"voloc serve: {len(maps)} map(s) ({', '.join(sorted(maps))}) on http://{args.host}:{args.port}"
          f"{' with API keys' if keys else ''}; QPC queries {qpc}", file=sys.stderr)
    uvicorn.run(app, **options)
    return 0


def _fetch(args) -> int:
    from .mapcache import MapCache, TqdmProgress
    from .server import read_api_keys

    try:
        key = read_api_keys(args.api_key_file)[0] if args.api_key_file else None
    except (OSError, ValueError) as exc:
        print(f"voloc: error: API key file: {exc}", file=sys.stderr)
        return 1
    progress = None if args.no_progress else TqdmProgress("map")
    try:
        path = MapCache(args.cache, api_key=key).fetch(args.url, progress=progress)
    finally:
        if progress is not None:
            progress.close()
    print(path)
    return 0
