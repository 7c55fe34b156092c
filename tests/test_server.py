"""The map server over real HTTP on loopback (uvicorn in a thread): answers, the error statuses, downloads."""

from __future__ import annotations

import hashlib
import struct

import numpy as np
import pytest

pytest.importorskip("fastapi")
pytest.importorskip("uvicorn")

import requests  # noqa: E402

from loopback import make_map, uvicorn_server  # noqa: E402
from voloc import wire  # noqa: E402
from voloc.errors import (AuthenticationError, MapNotFoundError, RequestRejectedError,  # noqa: E402
                          ServerError)
from voloc.index import DescriptorIndex  # noqa: E402
from voloc.mapfile import MapFile, Segment, write_map  # noqa: E402
from voloc.server import create_app  # noqa: E402
from voloc.verify import DEFAULT_SCREEN_K  # noqa: E402
from voloc.transport import Transport  # noqa: E402

KEY = "s3cret-key"


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """A 60-segment map behind a server that wants an API key and takes bodies up to 8 KiB."""
    path, desc, centers = make_map(tmp_path_factory.mktemp("srv") / "m.vlmap", 60, map_id="city")
    with uvicorn_server(create_app([path], api_keys=[KEY, "other"], max_body_bytes=8192)) as url:
        yield url, path, desc, centers


def _noisy(desc, row, seed=0, sigma=0.02):
    return desc[row] + np.random.default_rng(seed).normal(0, sigma, desc.shape[1])


def test_localize_answers_what_the_offline_index_answers(served):
    url, path, desc, centers = served
    with Transport(url, KEY) as t:
        query = _noisy(desc, 17)
        answer = t.localize_descriptor("city", query, top_k=5)
        assert answer["map_id"] == "city" and answer["bytes_sent"] == 268 and answer["searched"] == 60
        with MapFile.open(path) as m:
            offline = DescriptorIndex.from_map(m).search(wire.as_sent(query, "int8"), 5)
            assert answer["map_version"] == t.manifest("city")["version"]
        assert [h.to_dict() for h in offline] == answer["top_k"]
        top = answer["top_k"][0]
        assert top["segment_id"] == 17 and top["position"] == pytest.approx(centers[17].tolist())
        for dtype, size in (("float16", 520), ("float32", 1032)):
            other = t.localize_descriptor(None, query, top_k=5, dtype=dtype)  # one map: map_id may be left out
            assert other["bytes_sent"] == size and other["dtype"] == dtype
            assert [h["segment_id"] for h in other["top_k"]] == [h["segment_id"] for h in answer["top_k"]]


def test_json_body_and_prior(served):
    url, _, desc, centers = served
    query = _noisy(desc, 30)
    r = requests.post(f"{url}/v1/localize?map_id=city", headers={"X-API-Key": KEY},
                      json={"descriptor": query.tolist(), "top_k": 60,
                            "prior": {"center": centers[30].tolist(), "radius": 45.0}})
    assert r.status_code == 200, r.text
    hits = r.json()["top_k"]
    assert hits[0]["segment_id"] == 30
    inside = np.flatnonzero(np.linalg.norm(centers - centers[30], axis=1) <= 45.0)
    assert sorted(h["segment_id"] for h in hits) == inside.tolist() == list(range(inside[0], inside[-1] + 1))
    assert r.json()["searched"] == len(inside)


def test_api_key_is_required_when_configured(served):
    url = served[0]
    assert requests.get(f"{url}/v1/maps").status_code == 401
    r = requests.get(f"{url}/v1/maps", headers={"X-API-Key": "wrong"})
    assert r.status_code == 401 and r.json()["error"] == "unauthorized"
    assert requests.get(f"{url}/v1/maps", headers={"Authorization": f"Bearer {KEY}"}).status_code == 200
    assert requests.get(f"{url}/v1/maps", headers={"X-API-Key": "other"}).status_code == 200
    assert requests.get(f"{url}/healthz").json()["status"] == "ok"  # public
    assert "/v1/localize" in requests.get(f"{url}/openapi.json").json()["paths"]  # public
    sleeps = []
    with Transport(url, "wrong", sleep=sleeps.append) as t, pytest.raises(AuthenticationError) as info:
        t.localize_descriptor("city", np.ones(256))
    assert info.value.status == 401 and isinstance(info.value, PermissionError) and sleeps == []


def test_unknown_map_is_404(served):
    url = served[0]
    with Transport(url, KEY) as t:
        with pytest.raises(MapNotFoundError, match="no map 'nowhere'"):
            t.localize_descriptor("nowhere", np.ones(256))
        with pytest.raises(MapNotFoundError):
            t.manifest("nowhere")
    assert requests.get(f"{url}/v1/maps/nowhere/file", headers={"X-API-Key": KEY}).status_code == 404


def test_malformed_descriptors_are_422_with_a_message(served):
    url = served[0]
    headers = {"X-API-Key": KEY, "Content-Type": wire.DESCRIPTOR_MEDIA_TYPE}
    nan_body = wire.encode_descriptor_request(np.ones(256), dtype="float32")[:-4] + struct.pack("<f", float("nan"))
    cases = [
        (wire.encode_descriptor_request(np.ones(100)), "100 values"),
        (nan_body, "NaN"),
        (wire.encode_descriptor_request(np.zeros(256)), "zeros"),
        (b"not a descriptor at all", "magic"),
    ]
    for body, message in cases:
        r = requests.post(f"{url}/v1/localize", data=body, headers=headers)
        assert r.status_code == 422 and message in r.json()["detail"], r.text
    r = requests.post(f"{url}/v1/localize", headers={"X-API-Key": KEY}, data=b'{"descriptor": [NaN, 1]}',
                      params={"map_id": "city"})  # no content type: sniffed as JSON
    assert r.status_code == 422 and "NaN" in r.json()["detail"]
    with Transport(url, KEY) as t, pytest.raises(RequestRejectedError, match="256") as info:
        t.localize_descriptor("city", np.ones(12))
    assert info.value.status == 422 and isinstance(info.value, ValueError)


def test_body_over_the_limit_is_413(served):
    url = served[0]
    r = requests.post(f"{url}/v1/localize", data=b"x" * 9000, headers={"X-API-Key": KEY})
    assert r.status_code == 413 and "8192" in r.json()["detail"]
    r = requests.post(f"{url}/v1/localize/qpc", data=iter([b"x" * 5000, b"y" * 5000]), headers={"X-API-Key": KEY})
    assert r.status_code == 413  # chunked: no Content-Length, counted as it arrives


def test_qpc_without_an_aggregator_is_503_and_not_retried(served):
    url, _, desc, _ = served
    sleeps = []
    pts = np.hstack([np.random.default_rng(0).uniform(-20, 20, (50, 3)), np.zeros((50, 3))])
    with Transport(url, KEY, sleep=sleeps.append) as t, pytest.raises(ServerError, match="aggregator") as info:
        t.localize_qpc("city", pts)
    assert info.value.status == 503 and sleeps == []


def test_map_file_download_with_etag_and_ranges(served):
    url, path, _, _ = served
    data = path.read_bytes()
    sha = hashlib.sha256(data).hexdigest()
    h = {"X-API-Key": KEY}
    manifest = requests.get(f"{url}/v1/maps/city", headers=h).json()
    assert manifest["sha256"] == sha and manifest["size"] == len(data) and manifest["segments"] == 60
    assert manifest["id"] == "city" and manifest["version"] == sha[:16]
    file_url = f"{url}/v1/maps/city/file"
    r = requests.get(file_url, headers=h)
    assert r.status_code == 200 and r.content == data and r.headers["ETag"] == f'"{sha}"'
    r = requests.get(file_url, headers={**h, "Range": "bytes=100-199"})
    assert r.status_code == 206 and r.content == data[100:200]
    assert r.headers["Content-Range"] == f"bytes 100-199/{len(data)}"
    assert requests.get(file_url, headers={**h, "Range": "bytes=-10"}).content == data[-10:]
    assert requests.get(file_url, headers={**h, "Range": "bytes=1000-"}).content == data[1000:]
    r = requests.get(file_url, headers={**h, "Range": f"bytes={len(data)}-"})
    assert r.status_code == 416 and r.headers["Content-Range"] == f"bytes */{len(data)}"
    r = requests.get(file_url, headers={**h, "Range": "bytes=10-", "If-Range": '"another-version"'})
    assert r.status_code == 200 and r.content == data  # the file changed: the whole of it
    assert requests.get(file_url, headers={**h, "If-None-Match": f'"{sha}"'}).status_code == 304
    head = requests.head(file_url, headers=h)
    assert head.status_code == 200 and int(head.headers["Content-Length"]) == len(data)


def test_qpc_with_an_aggregator_and_several_maps(tmp_path):
    a, desc_a, _ = make_map(tmp_path / "a.vlmap", 40, seed=1, map_id="a")
    b, desc_b, _ = make_map(tmp_path / "b.vlmap", 30, seed=2, map_id="b")

    class FakeAggregator:
        """Answers segment 12's descriptor of map b whatever the cloud, and records what it was given."""

        def __init__(self):
            self.seen = []

        def describe(self, xyz, features):
            self.seen.append((xyz, features))
            return desc_b[12].astype(np.float32)

    agg = FakeAggregator()
    rng = np.random.default_rng(5)
    pts = np.hstack([rng.uniform(-20, 20, (400, 3)), rng.uniform(-1, 1, (400, 3))])
    with uvicorn_server(create_app([a, b], aggregator=agg, verify_k=0)) as url, Transport(url) as t:
        assert sorted(m["id"] for m in t.maps()) == ["a", "b"]
        answer = t.localize_qpc("b", pts, top_k=3)
        assert answer["map_id"] == "b" and answer["top_k"][0]["segment_id"] == 12 and answer["dtype"] == "qpc"
        assert answer["bytes_sent"] < 6000
        xyz, features = agg.seen[0]
        assert xyz.shape == (400, 3) and features.shape == (400, 3) and xyz.dtype == np.float32
        assert np.allclose(np.sort(xyz[:, 0]), np.sort(pts[:, 0]), atol=wire.DEFAULT_QPC_XYZ_STEP / 2 + 1e-4)
        with pytest.raises(RequestRejectedError, match="map_id is required"):
            t.localize_descriptor(None, desc_a[0])
        # a JSON body may name the map itself, which a server of several maps needs
        r = requests.post(f"{url}/v1/localize", json={"descriptor": desc_b[5].tolist(), "map_id": "b"})
        assert r.status_code == 200, r.text
        assert r.json()["map_id"] == "b" and r.json()["top_k"][0]["segment_id"] == 5
        for body_id, query, status, message in ((["b"], "", 422, "must be a string"), ("b", "?map_id=a", 422, "differ"),
                                                ("c", "", 404, "no map 'c'")):
            r = requests.post(f"{url}/v1/localize{query}", json={"descriptor": desc_b[5].tolist(), "map_id": body_id})
            assert r.status_code == status and message in r.json()["detail"], r.text
        assert t.localize_descriptor("a", desc_a[7])["top_k"][0]["segment_id"] == 7
        assert t.health()["aggregator"] is True


def test_a_server_that_fails_to_start_leaves_no_map_open(tmp_path, monkeypatch):
    import voloc.server as server
    from voloc.errors import MapFormatError

    good, _, _ = make_map(tmp_path / "a.vlmap", 10, map_id="a")
    bad = tmp_path / "b.vlmap"
    bad.write_bytes(b"not a map at all" * 10)
    opened = []
    real = server.load_map
    monkeypatch.setattr(server, "load_map", lambda p, **kw: opened.append(real(p, **kw)) or opened[-1])
    with pytest.raises(MapFormatError, match="b.vlmap"):
        create_app([good, bad])
    assert len(opened) == 1 and opened[0].file.closed   # the good map opened first is closed again
    with pytest.raises(ValueError, match="verify_k"):
        create_app([good], verify_k=-1)
    assert len(opened) == 1   # settings are checked before any map is opened


def test_map_without_descriptors_is_409(tmp_path):
    seg = [Segment(id=0, sequence="s", frame=0, center=(0, 0, 0))]
    write_map(tmp_path / "n.vlmap", seg, [np.zeros((3, 6))], None, map_id="bare")
    with uvicorn_server(create_app([tmp_path / "n.vlmap"])) as url:
        r = requests.post(f"{url}/v1/localize", data=wire.encode_descriptor_request(np.ones(256)))
        assert r.status_code == 409 and "no descriptors" in r.json()["detail"]
        assert requests.get(f"{url}/v1/maps/bare/file").status_code == 200  # still downloadable


def test_voloc_serve_command_with_an_api_key_file(tmp_path):
    from voloc.loadbench import free_port, start_server, stop_server

    path, desc, _ = make_map(tmp_path / "m.vlmap", 20, map_id="cli")
    keys = tmp_path / "keys.txt"
    keys.write_text("# keys, one per line\n\nk-one\nk-two\n")
    port = free_port()
    proc = start_server([path], port=port, extra_args=["--api-key-file", str(keys), "--aggregator", "none"])
    try:
        url = f"http://127.0.0.1:{port}"
        with Transport(url, "k-two") as t:
            assert t.localize_descriptor("cli", desc[4])["top_k"][0]["segment_id"] == 4
        with Transport(url, "k-three", retries=0) as t, pytest.raises(AuthenticationError):
            t.maps()
    finally:
        stop_server(proc)


def test_fastapi_route_answers_like_the_fast_path(served):
    url, path, desc, _ = served
    query = _noisy(desc, 9)
    with Transport(url, KEY) as t:
        fast = t.localize_descriptor("city", query)
    with uvicorn_server(create_app([path], fast_path=False)) as slow_url, Transport(slow_url) as t:
        slow = t.localize_descriptor("city", query)
        for base in (url, slow_url):   # an empty ?map_id= is no map id on both paths
            r = requests.post(f"{base}/v1/localize?map_id=", headers={"X-API-Key": KEY},
                              json={"descriptor": query.tolist()})
            assert r.status_code == 200, (base, r.text)
            assert [h["segment_id"] for h in r.json()["top_k"]] == [h["segment_id"] for h in fast["top_k"]]
        with pytest.raises(RequestRejectedError, match="100 values"):
            t.localize_descriptor("city", np.ones(100))
        with pytest.raises(MapNotFoundError):
            t.localize_descriptor("elsewhere", query)
    assert slow["top_k"] == fast["top_k"] and slow["map_version"] == fast["map_version"]


def test_concurrent_queries_share_one_batch_and_get_their_own_answers():
    import asyncio

    from voloc.server import _Batcher

    rng = np.random.default_rng(7)
    index = DescriptorIndex(rng.normal(size=(300, 256)), rng.normal(size=(300, 3)), np.arange(300))
    queries = rng.normal(size=(10, 256)).astype(np.float32)

    async def run(batcher):
        return await asyncio.gather(*[batcher.search(q, k) for q, k in zip(queries, range(1, 11))])

    windowed = _Batcher(index, window=0.01)
    answers = asyncio.run(run(windowed))
    assert windowed.batches == 1 and windowed.queries == 10
    assert answers == [index.search(q, k) for q, k in zip(queries, range(1, 11))]
    capped = _Batcher(index, window=0.01, max_batch=4)  # 4 and 4 go at once, the last 2 after the window
    assert asyncio.run(run(capped)) == answers and capped.batches == 3


def test_qpc_answers_are_reranked_by_geometric_verification(tmp_path):
    """A map of town crops whose descriptors put the true place third: the QPC endpoint verifies the top 5 and
    answers the true place first, aligned; a descriptor query (no geometry) keeps the descriptor's order."""
    from towns import crop, town

    from voloc.mapfile import Segment, write_map

    world = town(seed=7)
    centres = [(40.0 * i - 100.0, 10.0) for i in range(6)]
    segments = [Segment(id=100 + i, sequence="t", frame=i, center=(*c, 4.0)) for i, c in enumerate(centres)]
    points = [np.column_stack([p := crop(world, c), np.zeros((len(p), 3), np.float32)]) for c in centres]
    q = np.eye(8, dtype=np.float32)[0]
    desc = np.stack([np.eye(8)[k] * 0.2 + q * w for k, w in zip(range(1, 7), (0.9, 0.8, 0.7, 0.3, 0.2, 0.1))])
    write_map(tmp_path / "t.vlmap", segments, points, (desc / np.linalg.norm(desc, axis=1)[:, None]).astype(
        np.float32), map_id="t")

    class Fixed:
        def describe(self, xyz, features):
            return q

    truth = (centres[2][0] - 3.0, 14.0)
    cloud = crop(world, truth, np.deg2rad(40.0))
    cloud = np.column_stack([cloud, np.zeros((len(cloud), 3), np.float32)])
    with uvicorn_server(create_app([tmp_path / "t.vlmap"], aggregator=Fixed(), verify_k=5)) as url, \
            Transport(url) as t:
        answer = t.localize_qpc("t", cloud, top_k=3)
        best = answer["top_k"][0]
        assert [m["segment_id"] for m in answer["top_k"]][0] == 102 and len(answer["top_k"]) == 3
        assert best["verify_score"] >= max(m["verify_score"] for m in answer["top_k"])
        assert np.hypot(best["aligned_position"][0] - truth[0], best["aligned_position"][1] - truth[1]) <= 1.5
        plain = t.localize_descriptor("t", q, top_k=3)["top_k"]
        assert [m["segment_id"] for m in plain] == [100, 101, 102] and "verify_score" not in plain[0]
    with pytest.raises(ValueError, match="verify_k"):
        create_app([tmp_path / "t.vlmap"], verify_k=-2)
    # verifying 2: the descriptor's first two are wrong; the default screen (all 6 here) hands the true one over
    for screen_k in (0, DEFAULT_SCREEN_K):
        with uvicorn_server(create_app([tmp_path / "t.vlmap"], aggregator=Fixed(), verify_k=2,
                                       screen_k=screen_k)) as url, Transport(url) as t:
            answer = t.localize_qpc("t", cloud, top_k=6)["top_k"]
            assert (answer[0]["segment_id"] == 102) == bool(screen_k)
            assert sorted(m["segment_id"] for m in answer) == list(range(100, 106))
            assert sum("verify_score" in m for m in answer) == 2
    with pytest.raises(ValueError, match="screen_k"):
        create_app([tmp_path / "t.vlmap"], screen_k=-1)
    with pytest.raises(ValueError, match="descriptor_weight"):
        create_app([tmp_path / "t.vlmap"], descriptor_weight=float("nan"))


def test_qpc_free_space_reaches_the_servers_verifier(tmp_path):
    """Two sub-maps: a look-alike street (all its houses, and trees down the road) that the descriptor ranks
    first, and the true one (its map misses 10 m of houses). With the query's free space the server answers the
    true one; without it, the look-alike (as the overlap alone would: tests/test_freespace.py)."""
    from test_freespace import street

    from voloc.mapfile import Segment, write_map

    walls, free, trees = street()
    clouds = [np.vstack([walls, trees]), walls[walls[:, 0] < 10]]
    segments = [Segment(id=i, sequence=f"s{i}", frame=0, center=(500.0 * i, 0.0, 4.0)) for i in range(2)]
    points = [np.column_stack([c, np.zeros((len(c), 3), np.float32)]) for c in clouds]
    desc = np.array([[1.0, 0.0], [0.8, 0.6]], np.float32)
    write_map(tmp_path / "s.vlmap", segments, points, desc, map_id="s")

    class Fixed:
        def describe(self, xyz, features):
            return np.array([1.0, 0.0], np.float32)

    query = np.column_stack([walls, np.zeros((len(walls), 3), np.float32)])
    with uvicorn_server(create_app([tmp_path / "s.vlmap"], aggregator=Fixed(), verify_k=2)) as url, \
            Transport(url) as t:
        assert t.localize_qpc("s", query, top_k=2, free=free)["top_k"][0]["segment_id"] == 1
        assert t.localize_qpc("s", query, top_k=2)["top_k"][0]["segment_id"] == 0


def test_multi_worker_config_carries_verify_k(tmp_path, monkeypatch):
    import json

    from voloc.server import app_from_env
    from voloc.verify import DEFAULT_TOP_K

    a, _, _ = make_map(tmp_path / "a.vlmap", 5, seed=1, map_id="a")
    monkeypatch.setenv("VOLOC_SERVE_CONFIG", json.dumps({"maps": [str(a)], "aggregator": None, "verify_k": 3,
                                                         "screen_k": 7, "descriptor_weight": 0.5}))
    localizer = app_from_env().state.localizer
    assert localizer.verify_k == 3 and localizer.verifier.config.screen_k == 7
    assert localizer.verifier.config.descriptor_weight == 0.5
    monkeypatch.setenv("VOLOC_SERVE_CONFIG", json.dumps({"maps": [str(a)], "aggregator": None}))
    assert app_from_env().state.localizer.verify_k == DEFAULT_TOP_K   # the verifier's default (50)
    assert app_from_env().state.localizer.verifier.config.descriptor_weight == 0.2   # and its tie-breaker


def test_a_single_api_key_string_is_one_key_and_bad_settings_open_no_map(tmp_path):
    """api_keys="s3cret" accepted each of its characters as a key (and refused the key); a bad max_body_bytes or
    batch_window failed after the maps were opened, naming neither; a JSON body nested too deep was a plain-text
    500 that clients retried."""
    import os

    path, _, _ = make_map(tmp_path / "k.vlmap", 10, map_id="k")
    with uvicorn_server(create_app(path, api_keys="s3cret", verify_k=0)) as url:
        assert [requests.get(url + "/v1/maps", headers={"X-API-Key": k}).status_code for k in ("s3cret", "s", "3")] \
            == [200, 401, 401]
        r = requests.post(url + "/v1/localize", data=b"[" * 100000,
                          headers={"Content-Type": "application/json", "X-API-Key": "s3cret"})
        assert r.status_code == 422 and r.json()["error"] == "invalid_request"
    fds = len(os.listdir("/proc/self/fd")) if os.path.isdir("/proc/self/fd") else None
    for kwargs, named in (({"max_body_bytes": "1MB"}, "max_body_bytes"), ({"max_body_bytes": 0}, "max_body_bytes"),
                          ({"batch_window": "1ms"}, "batch_window"), ({"batch_window": -1.0}, "batch_window")):
        with pytest.raises(ValueError, match=named):
            create_app(path, verify_k=0, **kwargs)
    if fds is not None:
        assert len(os.listdir("/proc/self/fd")) == fds   # no map left open
