"""Loopback servers for the server, transport and cache tests (nothing leaves 127.0.0.1).

- :func:`uvicorn_server`: the real voloc server (``voloc.server.create_app``) under uvicorn in a thread.
- :class:`FaultyMapServer`: a small ``http.server`` speaking the map endpoints of the protocol (manifest, file
  with Range/If-Range) that misbehaves on request: cuts a transfer after N bytes, flips a byte, answers a queue
  of canned statuses (429 with Retry-After, 5xx), streams slowly; it counts what it was asked.
"""

from __future__ import annotations

import hashlib
import json
import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

from voloc.loadbench import free_port, write_random_map
from voloc.mapfile import MapFile
from voloc.server import serve_in_thread


def make_map(path: Path, n_segments: int = 60, *, seed: int = 0, map_id: str = "test"):
    """A small valid map with random unit descriptors: ``(path, descriptors (S, 256), centers (S, 3))``."""
    _, desc, centers = write_random_map(path, n_segments, seed=seed, map_id=map_id)
    return path, desc, centers


def uvicorn_server(app):
    """Run an ASGI app on a free loopback port in a background thread; yields its base URL."""
    return serve_in_thread(app)


class FaultyMapServer:
    """Serves one map file like ``voloc serve`` does (``/v1/maps``, ``/v1/maps/ID``, ``/v1/maps/ID/file``,
    ``/v1/localize``), with faults switched on by attributes:

    - ``cut_after``: list of byte counts; each full or ranged file answer pops one and drops the connection
      after sending that many bytes of the body;
    - ``corrupt``: number of file answers in which one byte is flipped;
    - ``canned``: list of ``(status, headers, body)`` answered, in order, before any normal answer (a
      ``Content-Length`` in the headers longer than the body sends the body and drops the connection: an answer
      cut off mid-body);
    - ``file_canned``: the same for the file's requests only (the manifest answers normally);
    - ``chunk_delay``: seconds to sleep between 64 KiB chunks of a file answer.

    Counters: ``requests`` (list of (method, path, headers dict)), ``bodies`` (each request's body),
    ``file_requests``, ``full_downloads``.
    """

    def __init__(self, map_path: Path):
        self.set_map(map_path)
        self.cut_after: list[int] = []
        self.corrupt = 0
        self.canned: list[tuple[int, dict, bytes]] = []
        self.file_canned: list[tuple[int, dict, bytes]] = []
        self.chunk_delay = 0.0
        self.requests: list[tuple[str, str, dict]] = []
        self.bodies: list[bytes] = []
        self.file_requests = 0
        self.full_downloads = 0
        self._lock = threading.Lock()
        outer = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args):  # quiet
                pass

            def do_GET(self):
                outer._handle(self, "GET")

            def do_HEAD(self):
                outer._handle(self, "HEAD")

            def do_POST(self):
                outer._handle(self, "POST")

        self.port = free_port()
        self.httpd = ThreadingHTTPServer(("127.0.0.1", self.port), Handler)
        self.httpd.daemon_threads = True
        self.thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
        self.thread.start()

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def set_map(self, map_path: Path) -> None:
        """Serve another file (a new version of the map)."""
        self.data = Path(map_path).read_bytes()
        self.sha256 = hashlib.sha256(self.data).hexdigest()
        with MapFile.open(map_path) as m:
            self.map_id = m.map_id
            self.segments = len(m)

    def manifest(self) -> dict:
        return {"id": self.map_id, "version": self.sha256[:16], "size": len(self.data), "sha256": self.sha256,
                "segments": self.segments, "descriptor_dim": 256, "created": None, "format_version": 1,
                "models": {}, "file": f"/v1/maps/{self.map_id}/file"}

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
        self.thread.join(timeout=10)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ---- request handling

    def _handle(self, h: BaseHTTPRequestHandler, method: str) -> None:
        path = h.path.split("?", 1)[0]
        headers = {k.lower(): v for k, v in h.headers.items()}
        length = int(headers.get("content-length") or 0)
        body = h.rfile.read(length) if length else b""
        with self._lock:
            self.requests.append((method, path, headers))
            self.bodies.append(body)
            canned = self.canned.pop(0) if self.canned else None
            if canned is None and self.file_canned and path.endswith("/file"):
                canned = self.file_canned.pop(0)
        if canned is not None:
            status, extra, body = canned
            return self._send(h, status, body, {"Content-Type": "application/json", **extra})
        base = f"/v1/maps/{self.map_id}"
        if path == "/v1/maps":
            return self._json(h, {"maps": [self.manifest()]})
        if path == base:
            return self._json(h, self.manifest())
        if path == base + "/file":
            return self._file(h, headers, method)
        if path == "/v1/localize":
            return self._json(h, {"map_id": self.map_id, "map_version": self.sha256[:16], "top_k": [],
                                  "searched": self.segments, "dtype": "int8"})
        if path.startswith("/v1/maps/"):
            return self._json(h, {"detail": "no such map", "error": "map_not_found"}, 404)
        return self._json(h, {"detail": "Not Found"}, 404)

    def _json(self, h, obj, status: int = 200) -> None:
        self._send(h, status, json.dumps(obj).encode(), {"Content-Type": "application/json"})

    def _send(self, h, status: int, body: bytes, headers: dict) -> None:
        h.send_response(status)
        for k, v in headers.items():
            h.send_header(k, v)
        if "Content-Length" not in headers:
            h.send_header("Content-Length", str(len(body)))
        h.end_headers()
        h.wfile.write(body)
        if int(headers.get("Content-Length", len(body))) > len(body):
            h.close_connection = True

    def _file(self, h, headers: dict, method: str) -> None:
        data, etag = self.data, f'"{self.sha256}"'
        start, status = 0, 200
        rng, if_range = headers.get("range"), headers.get("if-range")
        if rng and (if_range is None or if_range == etag):
            start = int(rng.split("=")[1].split("-")[0])
            if start >= len(data):
                return self._send(h, 416, b"", {"Content-Range": f"bytes */{len(data)}", "ETag": etag})
            status = 206
        with self._lock:
            self.file_requests += 1
            if start == 0:
                self.full_downloads += 1
            cut = self.cut_after.pop(0) if self.cut_after else None
            corrupt = self.corrupt > 0
            self.corrupt -= corrupt
        body = data[start:]
        if corrupt:
            flip = len(body) // 2
            body = body[:flip] + bytes([body[flip] ^ 0xFF]) + body[flip + 1:]
        h.send_response(status)
        h.send_header("ETag", etag)
        h.send_header("Accept-Ranges", "bytes")
        h.send_header("Content-Type", "application/octet-stream")
        h.send_header("Content-Length", str(len(body)))
        if status == 206:
            h.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
        h.end_headers()
        if method == "HEAD":
            return
        if cut is not None:
            h.wfile.write(body[:cut])
            h.wfile.flush()
            h.close_connection = True
            h.connection.shutdown(socket.SHUT_RDWR)
            return
        for i in range(0, len(body), 1 << 16):
            h.wfile.write(body[i:i + (1 << 16)])
            if self.chunk_delay:
                time.sleep(self.chunk_delay)


def dead_url() -> str:
    """A loopback URL where nothing listens (connection refused)."""
    return f"http://127.0.0.1:{free_port()}"


def fetch_in_child(root: str, url: str, barrier, results) -> None:
    """Child-process body for the concurrent-download test: wait for the sibling, fetch, report the path."""
    from voloc.mapcache import MapCache

    barrier.wait(timeout=60)
    try:
        results.put(("ok", str(MapCache(root).fetch(url))))
    except Exception as exc:  # reported to the parent, which fails the test with it
        results.put(("error", repr(exc)))
