"""Client side of the map-server protocol: one HTTP session, timeouts, bounded retries, typed errors.

``Transport(base_url, api_key)`` is the building block that ``VOLocClient`` and ``MapCache`` call; it knows
the endpoints of ``voloc.server`` and the request bodies of ``voloc.wire``, and nothing of frames or models.

Retry policy (the same for every call; all voloc requests are idempotent, a search changes nothing):

- connection errors and timeouts, answers cut off mid-body, and HTTP 500/502/503/504, are retried up to
  ``retries`` times with exponential backoff ``backoff * 2**attempt`` (capped at ``max_backoff``, times a
  random factor in [0.5, 1] so that many clients do not retry in step);
- HTTP 429 (and a 503 that carries one) waits the server's ``Retry-After`` (seconds or an HTTP date) instead;
  one longer than ``max_retry_after`` is not waited for: ``ServerError`` is raised at once with ``retry_after``;
- a 503 with error code ``aggregator_unavailable`` (the server cannot describe query clouds) is permanent and
  not retried.

When the retries run out: ``OfflineError`` (nothing answered, or never a whole answer) or ``ServerError`` (5xx or
429). A success whose body is not the protocol's JSON (a proxy's page) is a ``ServerError`` too. Other answers map
to ``AuthenticationError`` (401, 403), ``MapNotFoundError`` (404), ``RequestRejectedError`` (other 4xx); each
carries the URL, the status and the server's ``detail``. Redirects are not followed (the API key would travel
with them to wherever they point): a 3xx is a ``ServerError`` naming its ``Location``. Map files are asked for as
stored (``Accept-Encoding: identity``), and one whose ETag is not the manifest's digest raises
``MapChangedError`` before a byte is written. One ``Transport`` per thread (a requests session is not meant to be
shared); ``close()`` or a ``with`` block releases its connections.
"""

from __future__ import annotations

import email.utils
import logging
import math
import random
import time
from typing import BinaryIO, Callable

import requests

from . import __version__
from . import wire
from .errors import (AuthenticationError, DownloadError, MapChangedError, MapNotFoundError, OfflineError,
                     RequestRejectedError, ServerError, SettingError)

log = logging.getLogger("voloc.transport")

DEFAULT_TIMEOUT = (3.05, 30.0)  # (connect, read) seconds
RETRY_STATUSES = frozenset({429, 500, 502, 503, 504})
PERMANENT_ERRORS = frozenset({"aggregator_unavailable"})
# retried, then OfflineError: nothing answered, or the answer was cut off mid-body (headers sent, then the
# connection dropped) or its content encoding broken
TRANSIENT_ERRORS = (requests.ConnectionError, requests.Timeout, requests.exceptions.ChunkedEncodingError,
                    requests.exceptions.ContentDecodingError)
Progress = Callable[[int, int | None], None]


class Transport:
    """HTTP client of one map server (``base_url`` like ``http://127.0.0.1:8000``)."""

    def __init__(self, base_url: str, api_key: str | None = None, *, timeout=DEFAULT_TIMEOUT, retries: int = 3,
                 backoff: float = 0.25, max_backoff: float = 4.0, max_retry_after: float = 30.0,
                 session: requests.Session | None = None, sleep: Callable[[float], None] = time.sleep):
        if not base_url.startswith(("http://", "https://")):
            raise SettingError(f"base_url must be an http(s) URL, got {base_url!r}")
        if retries < 0:
            raise SettingError(f"retries must be >= 0, got {retries}")
        self.base_url = base_url.rstrip("/")
        self.timeout = timeout
        self.retries = int(retries)
        self.backoff = float(backoff)
        self.max_backoff = float(max_backoff)
        self.max_retry_after = float(max_retry_after)
        self._sleep = sleep
        self._own_session = session is None
        self.session = session or requests.Session()
        self._qpc_hints = 2   # 2: QPCs carry heading, path and free space; 1: heading and path; 0: neither (what
        #                       an older server refused, wire flag bits 3 and 2)
        self.session.headers.setdefault("User-Agent", f"voloc/{__version__}")
        if api_key:
            self.session.headers["X-API-Key"] = api_key

    def close(self) -> None:
        if self._own_session:
            self.session.close()

    def __enter__(self) -> "Transport":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- the endpoints

    def localize_descriptor(self, map_id: str | None, descriptor, top_k: int = 5, prior=None, *,
                            dtype: str = "int8") -> dict:
        """``POST /v1/localize`` with the binary descriptor body (``voloc.wire``; int8 by default, 268 bytes
        for 256-d). ``map_id`` None: the server's only map. ``prior``: ``(center [x, y, z], radius m)``.

        Returns the server's answer (``map_id``, ``map_version``, ``top_k`` [{segment_id, position, score}],
        ``searched``, ``dtype``) plus ``bytes_sent`` (the request body) and ``bytes_received`` (the answer body).
        """
        body = wire.encode_descriptor_request(descriptor, top_k, prior, dtype)
        return self._localize("/v1/localize", map_id, body, wire.DESCRIPTOR_MEDIA_TYPE)

    def localize_qpc(self, map_id: str | None, points, top_k: int = 5, prior=None, *,
                     xyz_step: float = wire.DEFAULT_QPC_XYZ_STEP, heading: float | None = None, path=None,
                     free=None) -> dict:
        """``POST /v1/localize/qpc`` with the compressed query cloud ``points`` (M, 3 + F): the GPC encoder's
        xyz (metres, relative to the query box centre) and features, and the camera's ``heading`` (radians) and
        ``path`` ((K, 2) metres) in the box frame and the query's free space (``QPC.free``) when known. Answer as
        ``localize_descriptor``. A server older than these fields (a 422 "unknown flags") is asked again
        without the free space, then without the heading and path, and so from then on."""
        while True:
            hint = {}
            if heading is not None and self._qpc_hints >= 1:
                hint.update(heading=heading, path=path)
            if free is not None and self._qpc_hints >= 2:
                hint["free"] = free
            body = wire.encode_qpc_request(points, top_k, prior, xyz_step=xyz_step, **hint)
            try:
                return self._localize("/v1/localize/qpc", map_id, body, wire.QPC_MEDIA_TYPE)
            except RequestRejectedError as exc:
                if not hint or exc.status != 422 or "unknown flags" not in (exc.detail or ""):
                    raise
            # the server's verifier then gates by the route's distance alone, or not at all
            self._qpc_hints = 1 if "free" in hint else 0
            log.info("%s: the server does not take the query's %s; sending QPCs without", self.base_url,
                     "free space" if self._qpc_hints else "camera heading and path")

    def maps(self) -> list[dict]:
        """Manifests of every map on the server."""
        return _answer(self._request("GET", "/v1/maps"), "maps")

    def manifest(self, map_id: str) -> dict:
        """``{"id", "version", "size", "sha256", "segments", "descriptor_dim", "created", "models", ...}``."""
        return _answer(self._request("GET", f"/v1/maps/{_quote(map_id)}"))

    def health(self) -> dict:
        return _answer(self._request("GET", "/healthz"))

    def download(self, map_id: str, out: BinaryIO, *, offset: int = 0, etag: str | None = None,
                 progress: Progress | None = None, chunk_size: int = 1 << 16) -> int:
        """Stream the map file into ``out`` from byte ``offset`` (``out`` holds the first ``offset`` bytes and is
        positioned at its end) and return the number of bytes ``out`` then holds.

        With ``offset > 0`` this sends ``Range: bytes=offset-`` and, given the expected ``etag``, ``If-Range``:
        if the server answers with the whole file instead (the file changed), ``out`` is truncated and rewritten
        from byte 0. ``progress(done, total)`` is called as bytes arrive, first with the resumed size. A transfer
        cut in the middle raises ``OfflineError`` after flushing what arrived, so the caller can resume.
        """
        headers = {"Accept-Encoding": "identity"}   # bytes as stored: offsets, lengths and the digest agree
        if offset > 0:
            headers["Range"] = f"bytes={offset}-"
            if etag:
                headers["If-Range"] = etag
        url_path = f"/v1/maps/{_quote(map_id)}/file"
        r = self._request("GET", url_path, headers=headers, stream=True, allow={416})
        try:
            if r.status_code == 416:
                total = _total_from_content_range(r.headers.get("Content-Range"))
                if total is not None and total == offset:
                    return offset  # already complete
                raise DownloadError(f"{r.url}: range from byte {offset} not satisfiable (file is {total} bytes)",
                                    url=r.url, status=416)
            sent_etag = r.headers.get("ETag")
            if etag and sent_etag and sent_etag != etag:   # another version than the manifest's
                raise MapChangedError(f"{r.url}: the map changed on the server since its manifest (ETag {sent_etag}, "
                                      f"expected {etag})", url=r.url, status=r.status_code)
            if r.status_code == 206:
                start = _start_from_content_range(r.headers.get("Content-Range"))
                if start != offset:
                    raise DownloadError(f"{r.url}: asked for bytes from {offset}, server sent from {start}",
                                        url=r.url, status=206)
                total = _total_from_content_range(r.headers.get("Content-Range"))
                done = offset
            else:  # 200: the whole file (no range asked, or the file changed since the partial download)
                if offset:
                    log.info("%s: server sent the whole file instead of a range; restarting the download", r.url)
                    out.seek(0)
                    out.truncate()
                length = r.headers.get("Content-Length")
                total = int(length) if length and length.isdigit() else None
                done = 0
            if progress:
                progress(done, total)
            try:
                for block in r.iter_content(chunk_size=chunk_size):
                    out.write(block)
                    done += len(block)
                    if progress:
                        progress(done, total)
            except TRANSIENT_ERRORS as exc:   # cut off, or a body that does not decode
                out.flush()
                raise OfflineError(f"{r.url}: transfer cut after {done} bytes ({_reason(exc)})", url=r.url) from exc
            out.flush()
            if total is not None and done != total:
                raise OfflineError(f"{r.url}: transfer ended after {done} of {total} bytes", url=r.url)
            return done
        finally:
            r.close()

    # ---- plumbing

    def _localize(self, path: str, map_id: str | None, body: bytes, media_type: str) -> dict:
        params = {"map_id": map_id} if map_id is not None else None
        r = self._request("POST", path, params=params, data=body, headers={"Content-Type": media_type})
        answer = _answer(r)
        answer["bytes_sent"] = len(body)
        answer["bytes_received"] = len(r.content)
        return answer

    def _request(self, method: str, path: str, *, params=None, data=None, headers=None, stream: bool = False,
                 allow: set[int] = frozenset()) -> requests.Response:
        url = self.base_url + path
        for attempt in range(self.retries + 1):
            last = attempt == self.retries
            try:
                r = self.session.request(method, url, params=params, data=data, headers=headers,
                                         timeout=self.timeout, stream=stream, allow_redirects=False)
            except TRANSIENT_ERRORS as exc:   # no answer, or one cut off mid-body
                if last:
                    raise OfflineError(f"{url}: the map server could not be reached after {attempt + 1} attempt(s) "
                                       f"({_reason(exc)})", url=url) from exc
                delay = self._backoff(attempt)
                log.info("%s: %s; retry %d/%d in %.2f s", url, _reason(exc), attempt + 1, self.retries, delay)
                self._sleep(delay)
                continue
            status = r.status_code
            if 300 <= status < 400 and status not in allow:   # followed, it would carry the API key elsewhere
                r.close()
                raise ServerError(f"{url}: the server redirects ({status}) to {r.headers.get('Location')!r}; voloc "
                                  "does not follow redirects (the API key would go with it): use that URL",
                                  url=url, status=status)
            if status < 400 or status in allow:
                return r
            detail, code = _error_detail(r)
            r.close()
            if status in RETRY_STATUSES and code not in PERMANENT_ERRORS:
                retry_after = _retry_after(r.headers.get("Retry-After"))
                if last or (retry_after is not None and retry_after > self.max_retry_after):
                    what = "rate-limited (429)" if status == 429 else f"failed ({status})"
                    raise ServerError(f"{url}: server {what} after {attempt + 1} attempt(s): {detail}", url=url,
                                      status=status, detail=detail, retry_after=retry_after)
                delay = retry_after if retry_after is not None else self._backoff(attempt)
                log.info("%s: HTTP %d; retry %d/%d in %.2f s", url, status, attempt + 1, self.retries, delay)
                self._sleep(delay)
                continue
            raise _status_error(url, status, detail)
        raise AssertionError("unreachable")  # pragma: no cover

    def _backoff(self, attempt: int) -> float:
        return min(self.max_backoff, self.backoff * 2 ** attempt) * (0.5 + random.random() / 2)


def _answer(r: requests.Response, key: str | None = None):
    """The JSON object of a successful answer (or its ``key``); ``ServerError`` naming the URL when the body is
    not a JSON object (a proxy's HTML page, a truncated body) or lacks ``key``."""
    try:
        body = r.json()
    except ValueError as exc:
        raise ServerError(f"{r.url}: the server's answer ({r.status_code}) is not JSON: {r.text[:120].strip()!r}",
                          url=r.url, status=r.status_code, detail=r.text[:300]) from exc
    if not isinstance(body, dict) or (key is not None and key not in body):
        what = f"has no {key!r} field" if isinstance(body, dict) else "is not a JSON object"
        raise ServerError(f"{r.url}: the server's answer ({r.status_code}) {what}", url=r.url, status=r.status_code,
                          detail=str(body)[:300])
    return body if key is None else body[key]


def _status_error(url: str, status: int, detail: str) -> Exception:
    kwargs = {"url": url, "status": status, "detail": detail}
    if status in (401, 403):
        return AuthenticationError(f"{url}: API key refused ({status}): {detail}", **kwargs)
    if status == 404:
        return MapNotFoundError(f"{url}: not found: {detail}", **kwargs)
    if status >= 500:
        return ServerError(f"{url}: server failed ({status}): {detail}", **kwargs)
    return RequestRejectedError(f"{url}: request rejected ({status}): {detail}", **kwargs)


def _error_detail(r: requests.Response) -> tuple[str, str | None]:
    try:
        body = r.json()
    except ValueError:
        return (r.text[:300].strip() or r.reason or f"HTTP {r.status_code}"), None
    if isinstance(body, dict):
        detail = body.get("detail")
        return (detail if isinstance(detail, str) else str(detail)), body.get("error")
    return str(body)[:300], None


def _retry_after(value: str | None) -> float | None:
    """Seconds to wait from a Retry-After header (delta-seconds or an HTTP date), None when absent or junk."""
    if not value:
        return None
    value = value.strip()
    try:
        seconds = float(value)
    except ValueError:
        try:
            when = email.utils.parsedate_to_datetime(value)
        except (TypeError, ValueError):
            return None
        seconds = when.timestamp() - time.time()
    if not math.isfinite(seconds):
        return None
    return max(0.0, seconds)


def _start_from_content_range(value: str | None) -> int | None:
    try:
        return int(value.split()[1].split("-")[0])
    except (AttributeError, IndexError, ValueError):
        return None


def _total_from_content_range(value: str | None) -> int | None:
    try:
        total = value.rsplit("/", 1)[1]
        return None if total == "*" else int(total)
    except (AttributeError, IndexError, ValueError):
        return None


def _reason(exc: Exception) -> str:
    text = str(exc)
    return f"{type(exc).__name__}: {text[:200]}" if text else type(exc).__name__


def _quote(map_id: str) -> str:
    from urllib.parse import quote

    return quote(str(map_id), safe="")
