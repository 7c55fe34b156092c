"""The map server: localize a descriptor (or a compressed query cloud) against one or more ``.vlmap`` maps over
HTTP, and hand out the map files for offline use. FastAPI + uvicorn (extra ``server``), imported lazily so the
rest of the SDK works without them.

Endpoints (JSON answers; errors are ``{"detail": message, "error": code}``):

- ``POST /v1/localize?map_id=ID``: body a descriptor request of ``voloc.wire`` (binary,
  ``application/vnd.voloc.descriptor``, 268 bytes for int8) or its JSON form (``application/json``,
  ``{"descriptor": [...], "top_k": 5, "prior": {"center": [x, y, z], "radius": r}}``). ``map_id`` may be left
  out when the server holds one map. Answer: ``{"map_id", "map_version", "top_k": [{"segment_id", "position",
  "score"}], "searched", "dtype"}``; ``position`` is the segment's box centre in the map frame and ``score`` the
  cosine similarity; ``searched`` counts the segments inside the prior (all without one).
- ``POST /v1/localize/qpc?map_id=ID``: body a compressed query cloud (``voloc.wire``); the server runs its
  aggregator (``describe(xyz, features) -> (D,)``) and searches as above, then re-ranks the top ``verify_k``
  (50) by geometric verification against the map's points (``voloc.verify``; with the map's route, gated by the
  camera's heading and path when the request carries them): those entries come in that order
  and also carry ``verify_score`` (0..1), ``aligned_position`` (the query box centre so aligned, map frame),
  ``aligned_yaw`` (the query box frame's yaw in the map frame, radians) and ``aligned_peaks`` (the candidate's
  best distinct fits, ``[[score, x, y, yaw], ...]``, best first: what a client session's sequence filter weighs;
  a client asks for ``top_k`` >= ``verify_k`` to receive them all). A fit with nothing to align (no structure in
  the query or on the candidate) has ``verify_score`` 0, ``aligned_position`` and ``aligned_yaw`` null and
  ``aligned_peaks`` ``[]``: a client reads it as unverified. 503 when no aggregator is loaded.
- ``GET /v1/maps``: ``{"maps": [manifest, ...]}``; ``GET /v1/maps/{id}``: the manifest ``{"id", "version",
  "size", "sha256", "segments", "descriptor_dim", "created", "format_version", "models", "file"}``.
- ``GET|HEAD /v1/maps/{id}/file``: the map file; ``ETag`` is its quoted SHA-256, a single ``Range: bytes=``
  gives 206 (416 with ``Content-Range: bytes */size`` when unsatisfiable), ``If-Range`` with another ETag gives
  the whole file, ``If-None-Match`` with this one gives 304.
- ``GET /healthz`` and the OpenAPI schema (``/openapi.json``, ``/docs``) need no key.

Errors: 401 missing or wrong API key (``X-API-Key: KEY`` or ``Authorization: Bearer KEY``) when keys are
configured; 404 unknown map; 409 a map without descriptors; 413 a body over ``max_body_bytes`` (by its
Content-Length, or while it streams in); 422 a malformed body, wrong descriptor length, NaN, zero vector,
unknown ``map_id`` choice.

Design: each map file is opened once, hashed, indexed (``voloc.index``) and kept open; downloads are served
from that open file with ``os.pread``, so a map replaced on disk while the server runs never mixes bytes of two
versions under one ETag. The key check and the body limit run in a small pure-ASGI wrapper (``_Guard``) in front
of FastAPI, which also answers ``POST /v1/localize`` itself (the "fast path": the same ``_Localizer`` the
FastAPI route calls, minus the routing and parameter machinery, which cost as much as the search). Queries that
arrive within ``batch_window`` (1 ms) of each other are searched with one matrix product (``_Batcher``), since
a 10,000 x 256 search is bound by reading the matrix. BLAS is limited to one thread per process (threadpoolctl); scale with ``--workers``.
Measured by ``voloc bench load`` (``voloc.loadbench``).
"""

import asyncio
import contextlib
import hashlib
import hmac
import json
import logging
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from . import __version__
from .checks import finite
from .errors import MapFormatError, SettingError, VolocError, WireFormatError, require
from .freespace import FREE_CELL_M
from .index import DescriptorIndex
from . import wire
from .mapfile import MapFile
from .verify import DEFAULT_DESCRIPTOR_WEIGHT, DEFAULT_SCREEN_K, DEFAULT_TOP_K as DEFAULT_VERIFY_K, verified_answers

log = logging.getLogger("voloc.server")

DEFAULT_MAX_BODY_BYTES = 1 << 20
DEFAULT_BATCH_WINDOW_S = 0.001
PUBLIC_PATHS = frozenset({"/healthz", "/openapi.json", "/docs", "/docs/oauth2-redirect", "/redoc"})
_CHUNK = 1 << 20
_RANGE = re.compile(r"^\s*bytes\s*=\s*(\d*)\s*-\s*(\d*)\s*$")


@dataclass
class ServedMap:
    """One map as the server holds it: the open file, its digest and manifest, and its search index."""

    path: Path
    file: Any
    size: int
    sha256: str
    mapfile: MapFile
    index: DescriptorIndex
    manifest: dict = field(default_factory=dict)

    @property
    def map_id(self) -> str:
        return self.manifest["id"]

    @property
    def version(self) -> str:
        return self.manifest["version"]

    @property
    def etag(self) -> str:
        return f'"{self.sha256}"'

    def read(self, offset: int, n: int) -> bytes:
        return os.pread(self.file.fileno(), n, offset)

    def close(self) -> None:
        self.mapfile.close()


def load_map(path: str | os.PathLike, *, index_backend: str = "auto") -> ServedMap:
    """Open, hash and index one map file (``MapFormatError`` when it is not a valid map)."""
    path = Path(path)
    f = open(path, "rb")
    try:
        h = hashlib.sha256()
        size = 0
        for block in iter(lambda: f.read(_CHUNK), b""):
            h.update(block)
            size += len(block)
        mf = MapFile(f, name=os.fspath(path), owns=True)
    except BaseException:
        f.close()
        raise
    try:   # nothing stays open when the header or the index refuse the file
        return _served(path, f, size, h.hexdigest(), mf, index_backend)
    except BaseException:
        mf.close()
        raise


def _served(path: Path, f, size: int, sha: str, mf: MapFile, index_backend: str) -> ServedMap:
    header = mf.header
    manifest = {
        "id": mf.map_id,
        "version": sha[:16],
        "size": size,
        "sha256": sha,
        "segments": len(mf),
        "descriptor_dim": int(header["counts"]["descriptor_dim"]),
        "created": header.get("created"),
        "format_version": mf.format_version,
        "models": header.get("models", {}),
        "file": f"/v1/maps/{mf.map_id}/file",
    }
    return ServedMap(path=path, file=f, size=size, sha256=sha, mapfile=mf,
                     index=DescriptorIndex.from_map(mf, backend=index_backend), manifest=manifest)


def read_api_keys(path: str | os.PathLike) -> list[str]:
    """API keys from a file, one per line; blank lines and lines starting with ``#`` are skipped."""
    keys = [line.strip() for line in Path(path).read_text(encoding="utf-8").splitlines()]
    keys = [k for k in keys if k and not k.startswith("#")]
    if not keys:
        raise ValueError(f"{path}: no API keys in the file (one per line)")
    return keys


def create_app(map_paths: Sequence[str | os.PathLike] | str | os.PathLike, api_keys: Iterable[str] | None = None,
               max_body_bytes: int = DEFAULT_MAX_BODY_BYTES, aggregator=None, *, index_backend: str = "auto",
               blas_threads: int | None = 1, fast_path: bool = True,
               batch_window: float = DEFAULT_BATCH_WINDOW_S, verify_k: int = DEFAULT_VERIFY_K,
               screen_k: int = DEFAULT_SCREEN_K, descriptor_weight: float = DEFAULT_DESCRIPTOR_WEIGHT):
    """The ASGI application serving ``map_paths``.

    ``api_keys``: accepted keys (None or empty: no authentication). ``max_body_bytes``: largest request body.
    ``aggregator``: an object with ``describe(xyz (M, 3), features (M, F)) -> (D,) float32`` for the QPC
    endpoint (xyz in metres relative to the query box centre, as the GPC encoder outputs them), or None (the
    endpoint answers 503). ``blas_threads``: limit the BLAS thread pool of this process (needs threadpoolctl;
    None leaves it): the server runs many small products concurrently, and a multi-threaded BLAS would spin
    its threads on every one of them. ``fast_path``: answer ``POST /v1/localize`` in the ASGI wrapper, before
    FastAPI's routing (same code, a third less CPU per query). ``batch_window``: seconds a descriptor query may
    wait for others to share its matrix product (see ``_Batcher``). ``verify_k``: a compressed query cloud's
    top ``verify_k`` candidates are re-ranked by geometric verification against the map's points
    (``voloc.verify``; 0 = descriptor order only); with ``screen_k`` > ``verify_k`` those are the best of its top
    ``screen_k`` by a coarse verification first (``VerifyConfig.screen_k``); ``descriptor_weight`` ranks the
    verified by fit score + that x descriptor cosine (``VerifyConfig.descriptor_weight``; 0: the fit alone).
    Descriptor queries carry no geometry and are never verified. The returned app has ``.state.maps`` ({id: ServedMap}).
    """
    fastapi = require("fastapi", "server")
    from starlette.responses import Response, StreamingResponse

    if isinstance(map_paths, (str, os.PathLike)):
        map_paths = [map_paths]
    for name, value in (("verify_k", verify_k), ("screen_k", screen_k)):   # before any map is opened
        if int(value) != value or value < 0:
            raise SettingError(f"{name} must be an integer >= 0, got {value!r}")
    for name, value, low in (("max_body_bytes", max_body_bytes, 1), ("batch_window", batch_window, 0)):
        if not finite(value) or value < low or (name == "max_body_bytes" and int(value) != value):
            raise SettingError(f"{name} must be a finite number >= {low}, got {value!r}")
    if isinstance(api_keys, (str, bytes)):   # one key, not a key per character
        api_keys = [api_keys.decode() if isinstance(api_keys, bytes) else api_keys]
    from .verify import VerifyConfig

    VerifyConfig(descriptor_weight=descriptor_weight)   # its own check (SettingError naming the field)
    maps: dict[str, ServedMap] = {}
    try:   # a bad map closes the ones opened before it
        for p in map_paths:
            served = load_map(p, index_backend=index_backend)
            if served.map_id in maps:
                served.close()
                raise MapFormatError(f"{p}: map id {served.map_id!r} is also the id of {maps[served.map_id].path}")
            maps[served.map_id] = served
            log.info("serving map %s (%d segments, %d bytes) from %s", served.map_id, len(served.index),
                     served.size, p)
    except BaseException:
        for served in maps.values():
            served.close()
        raise
    if not maps:
        raise ValueError("create_app needs at least one map file")
    keys = [k for k in (api_keys or []) if k]
    blas_limit = _limit_blas_threads(blas_threads)
    localizer = _Localizer(maps, aggregator, batch_window, int(verify_k), int(screen_k), float(descriptor_weight))

    models = _schema_models()
    app = fastapi.FastAPI(title="voloc map server", version=__version__,
                          description="Localize a 256-d place descriptor against compressed LiDAR maps "
                                      "(binary request format: voloc.wire).")
    app.state.maps = maps
    app.state.localizer = localizer
    app.state.blas_limit = blas_limit

    def json_response(obj, status: int = 200, headers: dict | None = None) -> Response:
        return Response(json.dumps(obj, separators=(",", ":")), status_code=status, headers=headers,
                        media_type="application/json")

    def error(exc: "_HTTPError") -> Response:
        return Response(exc.body(), status_code=exc.status, media_type="application/json")

    map_id_param = {"name": "map_id", "in": "query", "required": False, "schema": {"type": "string"},
                    "description": "the map to search; may be left out when the server holds one map"}
    descriptor_body = {"required": True, "content": {
        wire.DESCRIPTOR_MEDIA_TYPE: {"schema": {"type": "string", "format": "binary"}},
        "application/json": {"schema": models["DescriptorJSON"].model_json_schema()}}}

    # The two localize routes read map_id from the query string themselves rather than declaring it as a
    # parameter: FastAPI's parameter validation costs more than the search. (POST /v1/localize is normally
    # answered by the fast path in _Guard, with the same _Localizer; this route documents it and backs it.)
    @app.post("/v1/localize", summary="Top-k segments for a place descriptor",
              responses={200: {"model": models["LocalizeResponse"]}, 404: {"model": models["ErrorBody"]},
                         422: {"model": models["ErrorBody"]}},
              openapi_extra={"requestBody": descriptor_body, "parameters": [map_id_param]})
    async def localize(request: fastapi.Request):
        try:
            payload = await localizer.descriptor(request.query_params.get("map_id"),
                                                 request.headers.get("content-type", ""), await request.body())
        except _HTTPError as exc:
            return error(exc)
        return Response(payload, media_type="application/json")

    @app.post("/v1/localize/qpc", summary="Top-k segments for a compressed query cloud (the server aggregates)",
              responses={200: {"model": models["LocalizeResponse"]}, 503: {"model": models["ErrorBody"]}},
              openapi_extra={"parameters": [map_id_param], "requestBody": {"required": True, "content": {
                  wire.QPC_MEDIA_TYPE: {"schema": {"type": "string", "format": "binary"}}}}})
    async def localize_qpc(request: fastapi.Request):
        try:
            payload = await localizer.qpc(request.query_params.get("map_id"), await request.body())
        except _HTTPError as exc:
            return error(exc)
        return Response(payload, media_type="application/json")

    def pick_map(map_id: str):
        try:
            return localizer.pick(map_id)
        except _HTTPError as exc:
            return error(exc)

    @app.get("/v1/maps", summary="Manifests of the maps served", responses={200: {"model": models["MapList"]}})
    async def list_maps():
        return json_response({"maps": [m.manifest for m in maps.values()]})

    @app.get("/v1/maps/{map_id}", summary="Manifest of one map", responses={200: {"model": models["Manifest"]},
                                                                              404: {"model": models["ErrorBody"]}})
    async def manifest(map_id: str):
        served = pick_map(map_id)
        return served if isinstance(served, Response) else json_response(served.manifest)

    @app.head("/v1/maps/{map_id}/file", include_in_schema=False)
    @app.get("/v1/maps/{map_id}/file", summary="The map file (Range, If-Range, If-None-Match; ETag = SHA-256)",
                   responses={200: {"content": {"application/octet-stream": {}}}, 206: {"description": "a range"},
                              304: {"description": "not modified"}, 416: {"description": "range not satisfiable"}})
    async def map_file(request: fastapi.Request, map_id: str):
        served = pick_map(map_id)
        if isinstance(served, Response):
            return served
        size, etag = served.size, served.etag
        base = {"ETag": etag, "Accept-Ranges": "bytes", "X-Voloc-Sha256": served.sha256}
        if _etag_matches(request.headers.get("if-none-match"), etag):
            return Response(status_code=304, headers=base)
        start, end, status = 0, size, 200
        rng = request.headers.get("range")
        if_range = request.headers.get("if-range")
        if rng and (if_range is None or if_range.strip() == etag):
            parsed = _parse_range(rng, size)
            if parsed == "unsatisfiable":
                return Response(status_code=416, headers={**base, "Content-Range": f"bytes */{size}"})
            if parsed is not None:
                start, end = parsed
                status = 206
                base["Content-Range"] = f"bytes {start}-{end - 1}/{size}"
        headers = {**base, "Content-Length": str(end - start)}
        if request.method == "HEAD":
            return Response(status_code=status, headers=headers, media_type="application/octet-stream")
        return StreamingResponse(_chunks(served, start, end), status_code=status, headers=headers,
                                 media_type="application/octet-stream")

    @app.get("/healthz", summary="Liveness: the maps held and whether QPC queries can be answered")
    async def healthz():
        queries = sum(b.queries for b in localizer.batchers.values())
        batches = sum(b.batches for b in localizer.batchers.values())
        return json_response({"status": "ok", "version": __version__, "maps": sorted(maps),
                              "aggregator": localizer.aggregator is not None, "pid": os.getpid(),
                              "queries": queries, "mean_batch": round(queries / batches, 2) if batches else None})

    return _Guard(app, keys, int(max_body_bytes), localizer if fast_path else None)


class _HTTPError(Exception):
    """An error answer: HTTP status, machine-readable code, message."""

    def __init__(self, status: int, code: str, message: str):
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message

    def body(self) -> bytes:
        return json.dumps({"detail": self.message, "error": self.code}, separators=(",", ":")).encode()


class _Localizer:
    """The localize logic, free of any web framework: pick the map, parse the body (``voloc.wire``), search
    (batched, see ``_Batcher``), and answer JSON bytes; errors are ``_HTTPError``."""

    def __init__(self, maps: dict[str, ServedMap], aggregator, batch_window: float = 0.0, verify_k: int = 0,
                 screen_k: int = 0, descriptor_weight: float = DEFAULT_DESCRIPTOR_WEIGHT):
        self.maps = maps
        self.aggregator = aggregator
        self.verify_k = verify_k
        self.verifier = None
        if verify_k:
            from .route import Route
            from .verify import BevVerifier, CandidateSpectra, VerifyConfig

            self.verifier = BevVerifier(VerifyConfig(top_k=verify_k, screen_k=screen_k,
                                                     descriptor_weight=descriptor_weight))
            # every query of a map draws its candidates from it: their spectra are kept (~52 KB each with the
            # free-space term's raw grid, ~26 KB without)
            self.spectra = {map_id: CandidateSpectra(self.verifier, served.mapfile.segment_points)
                            for map_id, served in maps.items()}
            self.routes = {map_id: Route.from_segments(served.mapfile.segments) for map_id, served in maps.items()}
        self.batchers = {map_id: _Batcher(served.index, batch_window) for map_id, served in maps.items()}

    def pick(self, map_id: str | None) -> ServedMap:
        if not map_id:   # None, or ``?map_id=`` left empty (which the fast path's parse_qs drops)
            if len(self.maps) == 1:
                return next(iter(self.maps.values()))
            raise _HTTPError(422, "map_id_required", f"map_id is required: this server holds {len(self.maps)} "
                                                     f"maps ({', '.join(sorted(self.maps))})")
        served = self.maps.get(map_id)
        if served is None:
            raise _HTTPError(404, "map_not_found", f"no map {map_id!r} on this server (maps: "
                                                   f"{', '.join(sorted(self.maps))})")
        return served

    async def descriptor(self, map_id: str | None, content_type: str, body: bytes) -> bytes:
        """``POST /v1/localize``: binary (``voloc.wire``) or JSON body."""
        map_id = map_id or None
        try:
            if content_type.startswith("application/json") or (not content_type and body[:1] == b"{"):
                try:
                    obj = json.loads(body)
                except (ValueError, RecursionError) as exc:   # nested too deep: 422 too, not a 500 retried
                    raise WireFormatError(f"JSON request is not valid JSON ({type(exc).__name__}: "
                                          f"{str(exc)[:80]})") from None
                named = obj.get("map_id") if isinstance(obj, dict) else None   # the body may name the map
                if named is not None and not isinstance(named, str):
                    raise WireFormatError(f"map_id in the body must be a string, got {type(named).__name__}")
                if None not in (map_id, named) and named != map_id:
                    raise _HTTPError(422, "invalid_request", "map_id in the query and in the body differ")
                served = self.pick(map_id if map_id is not None else named)
                req = wire.descriptor_request_from_json(obj)
            else:
                served = self.pick(map_id)
                req = wire.decode_descriptor_request(body)
        except WireFormatError as exc:
            raise _HTTPError(422, "invalid_request", str(exc)) from None
        return await self.search(served, req.descriptor, req.top_k, req.prior, req.dtype)

    async def qpc(self, map_id: str | None, body: bytes) -> bytes:
        """``POST /v1/localize/qpc``: decode the compressed cloud, aggregate it (in a worker thread), search."""
        from starlette.concurrency import run_in_threadpool

        served = self.pick(map_id)
        if self.aggregator is None:
            raise _HTTPError(503, "aggregator_unavailable",
                             "this server has no aggregator model loaded, so it cannot describe query clouds; send "
                             "a descriptor to /v1/localize instead (or start the server with an aggregator)")
        try:
            req = wire.decode_qpc_request(body)
        except WireFormatError as exc:
            raise _HTTPError(422, "invalid_request", str(exc)) from None
        try:
            descriptor = await run_in_threadpool(self.aggregator.describe, req.xyz, req.features)
        except (VolocError, ValueError) as exc:
            raise _HTTPError(422, "invalid_request", f"the aggregator rejected the query cloud: {exc}") from None
        descriptor = np.asarray(descriptor, dtype=np.float32).reshape(-1)
        points = req.xyz if self.verifier is not None else None   # verification needs the geometry only
        return await self.search(served, descriptor, req.top_k, req.prior, "qpc", points, req.heading, req.path,
                                 req.free, req.free_cell_m)

    async def search(self, served: ServedMap, descriptor: np.ndarray, top_k: int, prior, dtype: str,
                     points: np.ndarray | None = None, heading: float | None = None, path=None, free=None,
                     free_cell_m: float | None = None) -> bytes:
        """Search (batched where there is no prior); with the query's compressed ``points``, re-rank the top
        ``verify_k`` by geometric verification in a worker thread (with the map's route, and the camera's
        ``heading``, ``path`` and free space when the request carried them) and answer them in that order."""
        index = served.index
        if index.dim == 0:
            raise _HTTPError(409, "no_descriptors", f"map {served.map_id!r} has no descriptors (built before the "
                                                    "aggregator stage); it can be downloaded but not searched")
        depth = top_k if points is None else max(top_k, self.verifier.config.depth)
        try:
            index.check_query(descriptor)
            if prior is None:
                hits = await self.batchers[served.map_id].search(descriptor, depth)
                searched = len(index)
            else:
                hits = index.search(descriptor, depth, prior=prior)
                searched = len(index.rows_within(prior))
        except ValueError as exc:
            raise _HTTPError(422, "invalid_descriptor", str(exc)) from None
        top = [h.to_dict() for h in hits]
        if points is not None and hits:
            from starlette.concurrency import run_in_threadpool

            try:
                ranked, rest = await run_in_threadpool(self.verifier.verify, points, hits,
                                                       served.mapfile.segment_points, self.spectra[served.map_id],
                                                       self.routes[served.map_id], heading, path, free,
                                                       free_cell_m or FREE_CELL_M)
            except MapFormatError as exc:   # a candidate's points chunk is damaged on disk
                raise _HTTPError(500, "map_unreadable", f"map {served.map_id!r}: {exc}") from None
            except ValueError as exc:
                raise _HTTPError(422, "invalid_request", f"the query cloud cannot be verified: {exc}") from None
            top = verified_answers(ranked, rest)
        return json.dumps({"map_id": served.map_id, "map_version": served.version,
                           "top_k": top[:top_k], "searched": searched, "dtype": dtype},
                          separators=(",", ":")).encode()


class _Guard:
    """Pure-ASGI wrapper: API-key check and request-body limit in front of the app (cheaper than a Starlette
    middleware class, which the localize routes would pay for on every request)."""

    def __init__(self, app, keys: list[str], max_body_bytes: int, localizer: "_Localizer | None" = None):
        self.app = app
        self.keys = [k.encode() for k in keys]
        self.max_body_bytes = max_body_bytes
        self.localizer = localizer

    @property
    def state(self):
        """The FastAPI app's state (``.maps``, ``.localizer``)."""
        return self.app.state

    def openapi(self) -> dict:
        return self.app.openapi()

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = dict(scope["headers"])
        if self.keys and scope["path"] not in PUBLIC_PATHS and not self._authorised(headers):
            return await _send_error(send, 401, "unauthorized",
                                     "missing or wrong API key (send it as 'X-API-Key: KEY' or 'Authorization: "
                                     "Bearer KEY')", [(b"www-authenticate", b"Bearer")])
        length = headers.get(b"content-length")
        if length is not None:
            try:
                declared = int(length)
            except ValueError:
                return await _send_error(send, 400, "invalid_request", "Content-Length is not a number")
            if declared > self.max_body_bytes:
                return await _send_error(send, 413, "body_too_large",
                                         f"request body of {declared} bytes exceeds this server's limit of "
                                         f"{self.max_body_bytes} bytes")
        fast = self.localizer is not None and scope["path"] == "/v1/localize" and scope["method"] == "POST"
        if length is not None and not fast:
            return await self.app(scope, receive, send)

        # Read the body here (the fast path; or a chunked body, which has no Content-Length to check), up to
        # the limit, then answer it or hand it on in one piece.
        chunks, seen = [], 0
        while True:
            message = await receive()
            if message["type"] != "http.request":  # the client went away
                return
            chunk = message.get("body", b"")
            seen += len(chunk)
            if seen > self.max_body_bytes:
                return await _send_error(send, 413, "body_too_large",
                                         f"request body exceeds this server's limit of {self.max_body_bytes} bytes")
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        body = chunks[0] if len(chunks) == 1 else b"".join(chunks)
        if fast:
            return await self._localize(scope, headers, body, send)
        replayed = False

        async def replay():
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    async def _localize(self, scope, headers: dict, body: bytes, send) -> None:
        """``POST /v1/localize`` without FastAPI: the same ``_Localizer`` as the documented route."""
        map_id = None
        if scope["query_string"]:
            from urllib.parse import parse_qs

            values = parse_qs(scope["query_string"].decode("latin-1")).get("map_id")
            map_id = values[-1] if values else None
        try:
            payload = await self.localizer.descriptor(map_id, headers.get(b"content-type", b"").decode("latin-1"),
                                                      body)
            status = 200
        except _HTTPError as exc:
            payload, status = exc.body(), exc.status
        await send({"type": "http.response.start", "status": status,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(payload)).encode())]})
        await send({"type": "http.response.body", "body": payload})

    def _authorised(self, headers: dict) -> bool:
        given = headers.get(b"x-api-key")
        if given is None:
            auth = headers.get(b"authorization", b"")
            if auth[:7].lower() == b"bearer ":
                given = auth[7:].strip()
        if not given:
            return False
        ok = False
        for key in self.keys:  # no early exit: the time taken does not depend on which key matched
            ok |= hmac.compare_digest(given, key)
        return ok


class _Batcher:
    """Micro-batching of one map's queries: the queries that arrive within ``window`` seconds of the first one
    (or until ``max_batch`` of them) are answered by one ``search_many``, which reads the map's descriptor
    matrix once for all of them. On a 10,000-segment map a batch of 8 costs ~0.3 ms of CPU per query against
    ~0.6 ms one by one; the price is at most ``window`` of extra latency. ``window=0``: only the queries that
    arrived in the same event-loop iteration share a batch."""

    def __init__(self, index: DescriptorIndex, window: float = 0.0, max_batch: int = 32):
        self.index = index
        self.window = float(window)
        self.max_batch = int(max_batch)
        self.pending: list = []
        self._timer = None
        self.queries = 0
        self.batches = 0

    def search(self, query: np.ndarray, top_k: int) -> "asyncio.Future":
        loop = asyncio.get_running_loop()
        future = loop.create_future()
        if not self.pending:
            self._timer = (loop.call_later(self.window, self._flush) if self.window > 0
                           else loop.call_soon(self._flush))
        self.pending.append((query, top_k, future))
        if len(self.pending) >= self.max_batch:
            self._timer.cancel()
            self._flush()
        return future

    def _flush(self) -> None:
        batch, self.pending = self.pending, []
        if not batch:
            return
        self.queries += len(batch)
        self.batches += 1
        try:
            results = self.index.search_many(np.stack([b[0] for b in batch]), [b[1] for b in batch])
        except Exception as exc:  # hand the failure to every waiting request, never lose a future
            for _, _, future in batch:
                if not future.done():
                    future.set_exception(exc)
            return
        for (_, _, future), hits in zip(batch, results):
            if not future.done():  # the client may have gone away
                future.set_result(hits)


def _limit_blas_threads(n: int | None):
    if n is None:
        return None
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        log.info("threadpoolctl is not installed; BLAS keeps its default thread count (set OPENBLAS_NUM_THREADS=1 "
                 "before starting the server to avoid threads spinning on small products)")
        return None
    return threadpool_limits(limits=n, user_api="blas")


async def _send_error(send, status: int, code: str, message: str, extra: list | None = None) -> None:
    body = json.dumps({"detail": message, "error": code}, separators=(",", ":")).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    await send({"type": "http.response.start", "status": status, "headers": headers + (extra or [])})
    await send({"type": "http.response.body", "body": body})


def _etag_matches(header: str | None, etag: str) -> bool:
    if not header:
        return False
    tags = [t.strip().removeprefix("W/") for t in header.split(",")]
    return "*" in tags or etag in tags


def _parse_range(header: str, size: int):
    """(start, end) for a single ``bytes=`` range, "unsatisfiable", or None to ignore it (multi-range, junk)."""
    m = _RANGE.match(header)
    if m is None:
        return None
    first, last = m.groups()
    if not first and not last:
        return None
    if not first:  # suffix: the last N bytes
        n = int(last)
        if n == 0:
            return "unsatisfiable"
        return max(size - n, 0), size
    start = int(first)
    end = size if not last else min(int(last) + 1, size)
    if last and int(last) < start:
        return None
    if start >= size:
        return "unsatisfiable"
    return start, end


def _chunks(served: ServedMap, start: int, end: int):
    pos = start
    while pos < end:
        data = served.read(pos, min(_CHUNK, end - pos))
        if not data:
            raise OSError(f"{served.path}: file shrank while being served")
        pos += len(data)
        yield data


def _schema_models() -> dict:
    """Pydantic models for the OpenAPI schema only (requests are parsed by ``voloc.wire``)."""
    from pydantic import BaseModel, Field

    class PriorJSON(BaseModel):
        center: list[float] = Field(min_length=3, max_length=3, description="map frame, metres")
        radius: float = Field(gt=0, description="metres (3-D distance to the segment's box centre)")

    class DescriptorJSON(BaseModel):
        descriptor: list[float] = Field(description="D values (256), finite, not all zero")
        top_k: int = Field(5, ge=1, le=wire.MAX_TOP_K)
        prior: PriorJSON | None = None
        map_id: str | None = None

    class Hit(BaseModel):
        segment_id: int
        position: list[float] = Field(description="the segment's box centre in the map frame")
        score: float = Field(description="cosine similarity, 1 = identical")

    class LocalizeResponse(BaseModel):
        map_id: str
        map_version: str
        top_k: list[Hit]
        searched: int
        dtype: str

    class Manifest(BaseModel):
        id: str
        version: str
        size: int
        sha256: str
        segments: int
        descriptor_dim: int
        created: str | None
        format_version: int
        models: dict
        file: str

    class MapList(BaseModel):
        maps: list[Manifest]

    class ErrorBody(BaseModel):
        detail: str
        error: str

    return {m.__name__: m for m in (DescriptorJSON, LocalizeResponse, Manifest, MapList, ErrorBody)}


def default_aggregator():
    """The shipped aggregator (``voloc.aggregate``), or None when it or its model is not available."""
    try:
        from .aggregate import Aggregator, default_aggregator_path
    except ImportError:
        log.info("voloc.aggregate is not available; the QPC endpoint will answer 503")
        return None
    path = default_aggregator_path()
    if not Path(path).is_file():
        log.warning("no aggregator model at %s; the QPC endpoint will answer 503", path)
        return None
    return Aggregator(path)


def app_from_env():
    """App factory for ``uvicorn voloc.server:app_from_env --factory`` and multi-worker ``voloc serve``: the
    configuration is the JSON in ``$VOLOC_SERVE_CONFIG`` (``maps``, ``api_key_file``, ``max_body_bytes``,
    ``aggregator``: a model path, "default" or null, ``batch_window`` in seconds, ``verify_k``, ``screen_k``,
    ``descriptor_weight``)."""
    config = json.loads(os.environ["VOLOC_SERVE_CONFIG"])
    aggregator = aggregator_from_arg(config.get("aggregator"))
    keys = read_api_keys(config["api_key_file"]) if config.get("api_key_file") else None
    return create_app(config["maps"], api_keys=keys,
                      max_body_bytes=config.get("max_body_bytes", DEFAULT_MAX_BODY_BYTES), aggregator=aggregator,
                      batch_window=config.get("batch_window", DEFAULT_BATCH_WINDOW_S),
                      verify_k=config.get("verify_k", DEFAULT_VERIFY_K),
                      screen_k=config.get("screen_k", DEFAULT_SCREEN_K),
                      descriptor_weight=config.get("descriptor_weight", DEFAULT_DESCRIPTOR_WEIGHT))


def aggregator_from_arg(arg: str | None):
    """The server's aggregator from its CLI/config value: ``"default"`` the shipped one, a path that file,
    empty or None no aggregator (``/v1/localize/qpc`` then answers 503)."""
    if arg == "default":
        return default_aggregator()
    if arg:
        from .aggregate import Aggregator

        return Aggregator(arg)
    return None


def free_port() -> int:
    """A TCP port that is free on 127.0.0.1 right now."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@contextlib.contextmanager
def serve_in_thread(app, timeout_s: float = 30.0, name: str = "voloc-server"):
    """Run an ASGI ``app`` under uvicorn on a free 127.0.0.1 port in a daemon thread; yields its base URL and
    stops the server on exit (the demo and the tests use it)."""
    import threading
    import time

    uvicorn = require("uvicorn", "server")
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning",
                                           access_log=False, lifespan="off"))
    thread = threading.Thread(target=server.run, name=name, daemon=True)
    thread.start()
    deadline = time.monotonic() + timeout_s
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            server.should_exit = True
            raise RuntimeError(f"the map server did not start on 127.0.0.1:{port}")
        time.sleep(0.02)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=10)
