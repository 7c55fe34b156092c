"""The client transport against a misbehaving loopback server: retries, backoff, Retry-After, typed errors.

Sleeps are recorded instead of slept, so the tests check the waits the client chose without taking them.
"""

from __future__ import annotations

import email.utils
import json
import time

import numpy as np
import pytest

from loopback import FaultyMapServer, dead_url, make_map
from voloc.errors import AuthenticationError, MapNotFoundError, OfflineError, RequestRejectedError, ServerError
from voloc import wire
from voloc.transport import Transport


@pytest.fixture()
def server(tmp_path):
    path, _, _ = make_map(tmp_path / "m.vlmap", 10, map_id="t")
    with FaultyMapServer(path) as s:
        yield s


def _error(status, detail="boom", code=None, headers=None):
    return (status, headers or {}, json.dumps({"detail": detail, "error": code}).encode())


def test_429_waits_what_retry_after_says(server):
    server.canned = [_error(429, "slow down", headers={"Retry-After": "2"}),
                     _error(429, "slow down", headers={"Retry-After": "0.5"})]
    sleeps = []
    with Transport(server.url, sleep=sleeps.append) as t:
        answer = t.localize_descriptor("t", np.ones(256))
    assert answer["map_id"] == "t" and sleeps == [2.0, 0.5]
    assert len([r for r in server.requests if r[1] == "/v1/localize"]) == 3


def test_retry_after_as_an_http_date(server):
    when = email.utils.formatdate(time.time() + 3, usegmt=True)
    server.canned = [_error(429, headers={"Retry-After": when})]
    sleeps = []
    with Transport(server.url, sleep=sleeps.append) as t:
        t.manifest("t")
    assert len(sleeps) == 1 and 0.5 < sleeps[0] <= 3.0


def test_retry_after_beyond_the_limit_raises_at_once(server):
    server.canned = [_error(429, "quota", headers={"Retry-After": "3600"})]
    sleeps = []
    with Transport(server.url, sleep=sleeps.append, max_retry_after=30) as t, pytest.raises(ServerError) as info:
        t.manifest("t")
    assert info.value.status == 429 and info.value.retry_after == 3600 and sleeps == []
    assert isinstance(info.value, ConnectionError)


def test_5xx_is_retried_with_growing_backoff_then_succeeds(server):
    server.canned = [_error(500), _error(502), _error(503)]
    sleeps = []
    with Transport(server.url, retries=3, backoff=0.1, sleep=sleeps.append) as t:
        assert t.manifest("t")["id"] == "t"
    assert len(sleeps) == 3
    assert 0.05 <= sleeps[0] <= 0.1 and 0.1 <= sleeps[1] <= 0.2 and 0.2 <= sleeps[2] <= 0.4


def test_5xx_beyond_the_retries_is_a_server_error(server):
    server.canned = [_error(503, "down for maintenance")] * 3
    sleeps = []
    with Transport(server.url, retries=2, sleep=sleeps.append) as t, pytest.raises(ServerError) as info:
        t.maps()
    assert info.value.status == 503 and "down for maintenance" in str(info.value) and len(sleeps) == 2


def test_client_errors_are_typed_and_not_retried(server):
    sleeps = []
    with Transport(server.url, sleep=sleeps.append) as t:
        server.canned = [_error(401, "bad key", "unauthorized")]
        with pytest.raises(AuthenticationError, match="bad key"):
            t.maps()
        with pytest.raises(MapNotFoundError):
            t.manifest("elsewhere")
        server.canned = [_error(422, "descriptor has 3 values", "invalid_request")]
        with pytest.raises(RequestRejectedError, match="3 values") as info:
            t.localize_descriptor("t", np.ones(3))
        assert info.value.status == 422 and info.value.detail == "descriptor has 3 values"
    assert sleeps == []


def test_unreachable_server_is_offline_after_the_retries():
    sleeps = []
    with Transport(dead_url(), retries=2, timeout=(0.5, 0.5), sleep=sleeps.append) as t:
        with pytest.raises(OfflineError, match="could not be reached after 3 attempt") as info:
            t.health()
    assert isinstance(info.value, ConnectionError) and len(sleeps) == 2


def test_an_answer_cut_off_mid_body_is_retried_then_offline(server):
    """Headers sent, then the connection dropped: retried like a refused connection, then OfflineError."""
    cut = (200, {"Content-Length": "100"}, b'{"maps": [')
    sleeps = []
    server.canned = [cut]
    with Transport(server.url, retries=2, sleep=sleeps.append) as t:
        assert t.maps()[0]["id"] == "t"   # the retry got the whole answer
        assert len(sleeps) == 1
        server.canned = [cut] * 3
        with pytest.raises(OfflineError, match="after 3 attempt") as info:
            t.maps()
    assert isinstance(info.value, ConnectionError) and len(sleeps) == 3


@pytest.mark.parametrize("body, reason", [(b"<html>proxy login</html>", "not JSON"), (b"[1, 2]", "not a JSON object"),
                                          (b'{"servers": []}', "no 'maps' field")])
def test_a_200_that_is_not_the_protocol_is_a_server_error(server, body, reason):
    server.canned = [(200, {"Content-Type": "text/html"}, body)]
    with Transport(server.url, retries=0) as t, pytest.raises(ServerError, match=reason) as info:
        t.maps()
    assert info.value.status == 200 and "/v1/maps" in str(info.value)


def test_api_key_and_body_are_sent(server):
    with Transport(server.url, api_key="abc") as t:
        answer = t.localize_descriptor("t", np.ones(256), top_k=3, prior=((1, 2, 3), 10))
    method, path, headers = server.requests[-1]
    assert headers["x-api-key"] == "abc" and headers["content-type"] == "application/vnd.voloc.descriptor"
    assert int(headers["content-length"]) == answer["bytes_sent"] == 284
    assert answer["bytes_received"] > 0


def test_qpc_heading_and_path_are_dropped_for_a_server_that_refuses_them(server):
    """An older server answers 422 "unknown flags" to the heading and path (wire flag bit 2): the transport asks
    again without them, and keeps to that for the next requests; other 422s are raised as they are."""
    ok = (200, {}, json.dumps({"map_id": "t", "map_version": "1", "top_k": []}).encode())
    refused = _error(422, "QPC request: unknown flags 0x04", "invalid_request")
    points = np.column_stack([np.random.default_rng(1).uniform(-10, 10, (50, 3)), np.zeros((50, 3))])
    path = np.column_stack([np.linspace(-20, 20, 5), np.zeros(5)])
    server.canned = [refused, ok, ok]
    with Transport(server.url) as t:
        first = t.localize_qpc("t", points, heading=0.5, path=path)
        again = t.localize_qpc("t", points, heading=0.5, path=path)
    sizes = [int(h["content-length"]) for _, p, h in server.requests if p == "/v1/localize/qpc"]
    assert len(sizes) == 3 and sizes[0] - sizes[1] == 4 + 1 + 8 * 5 and sizes[1] == sizes[2]
    assert first["bytes_sent"] == again["bytes_sent"] == sizes[1]
    server.canned = [_error(422, "QPC request: 3 points is outside 1..", "invalid_request")]
    with Transport(server.url) as t, pytest.raises(RequestRejectedError, match="outside"):
        t.localize_qpc("t", points, heading=0.5, path=path)


def test_qpc_free_space_is_dropped_first_for_a_server_that_refuses_it(server):
    """A server that takes the heading and path but not the free space (wire flag bit 3) is asked again with the
    heading and path only; one older still, then without them too."""
    ok = (200, {}, json.dumps({"map_id": "t", "map_version": "1", "top_k": []}).encode())
    points = np.column_stack([np.random.default_rng(1).uniform(-10, 10, (50, 3)), np.zeros((50, 3))])
    path = np.column_stack([np.linspace(-20, 20, 5), np.zeros(5)])
    free = np.zeros((80, 80), bool)
    free[:, 38:42] = True
    server.canned = [_error(422, "QPC request: unknown flags 0x0c", "invalid_request"), ok, ok]
    with Transport(server.url) as t:
        t.localize_qpc("t", points, heading=0.5, path=path, free=free)
        t.localize_qpc("t", points, heading=0.5, path=path, free=free)
    sent = [wire.decode_qpc_request(b) for b in server.bodies[-3:]]
    assert sent[0].free is not None and sent[1].free is None and sent[2].free is None
    assert sent[1].heading == pytest.approx(0.5) and sent[2].path is not None
    refused = _error(422, "QPC request: unknown flags 0x0c", "invalid_request")
    server.canned = [refused, _error(422, "QPC request: unknown flags 0x04", "invalid_request"), ok]
    with Transport(server.url) as t:
        t.localize_qpc("t", points, heading=0.5, path=path, free=free)
    last = wire.decode_qpc_request(server.bodies[-1])
    assert last.heading is None and last.free is None


def test_redirects_are_refused_so_the_api_key_stays_with_its_server():
    """A 302 to another host was followed with X-API-Key on it (requests strips only Authorization)."""
    import threading
    from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

    seen = []

    class Redirect(BaseHTTPRequestHandler):
        def do_GET(self):
            seen.append(self.headers.get("X-API-Key"))
            self.send_response(302)
            self.send_header("Location", "http://127.0.0.2:9/elsewhere")
            self.send_header("Content-Length", "0")
            self.end_headers()

        def log_message(self, *args):
            pass

    httpd = ThreadingHTTPServer(("127.0.0.1", 0), Redirect)
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    try:
        with Transport(f"http://127.0.0.1:{httpd.server_address[1]}", api_key="TOPSECRET", retries=0) as t:
            with pytest.raises(ServerError, match="redirects \\(302\\) to 'http://127.0.0.2:9/elsewhere'"):
                t.health()
        assert seen == ["TOPSECRET"]   # only the server it was meant for saw it
    finally:
        httpd.shutdown()
        httpd.server_close()


def test_downloads_ask_for_the_bytes_as_stored_and_a_changed_file_is_named(server, tmp_path):
    """Accept-Encoding: identity (a compressed body's length and offsets are not the file's); a file whose ETag
    is not the expected one raises MapChangedError before any byte is written."""
    from voloc.errors import MapChangedError

    with Transport(server.url, retries=0) as t, open(tmp_path / "part", "wb") as out:
        assert t.download(server.map_id, out) == len(server.data)
        assert server.requests[-1][2].get("accept-encoding") == "identity"
    with Transport(server.url, retries=0) as t, open(tmp_path / "other", "wb") as out:
        with pytest.raises(MapChangedError, match="changed on the server"):
            t.download(server.map_id, out, etag='"' + "0" * 64 + '"')
    assert (tmp_path / "other").stat().st_size == 0
