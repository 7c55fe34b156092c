"""Map download into the cache: verified, resumed, re-fetched when corrupted, reused, used offline, and safe
when two processes fetch the same map at once."""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
from pathlib import Path

import pytest

from loopback import FaultyMapServer, dead_url, fetch_in_child, make_map
from voloc.errors import DownloadError, MapNotFoundError, OfflineError, ServerError
from voloc.mapcache import MapCache, TqdmProgress, parse_map_url
from voloc.mapfile import MapFile
from voloc.transport import Transport


@pytest.fixture()
def map_path(tmp_path):
    (tmp_path / "src").mkdir()
    return make_map(tmp_path / "src" / "city.vlmap", 400, map_id="city")[0]


@pytest.fixture()
def server(map_path):
    with FaultyMapServer(map_path) as s:
        yield s


def _cache(root, api_key=None, **kwargs):
    """A cache that does not wait between resumes, with short timeouts."""
    kwargs.setdefault("transport_factory", lambda base: Transport(base, api_key, timeout=(1, 5), retries=1,
                                                                  sleep=lambda s: None))
    return MapCache(root, sleep=lambda s: None, **kwargs)


def _sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_parse_map_url():
    assert parse_map_url("http://h:8000/v1/maps/07") == ("http://h:8000", "07")
    assert parse_map_url("https://h/api/v1/maps/a%20b/file") == ("https://h/api", "a b")
    assert parse_map_url("http://h:8000/") == ("http://h:8000", None)
    with pytest.raises(ValueError):
        parse_map_url("ftp://h/v1/maps/x")


def test_download_is_verified_cached_and_reused(server, map_path, tmp_path):
    cache = _cache(tmp_path / "cache")
    seen = []
    path = cache.fetch(f"{server.url}/v1/maps/city", progress=lambda d, n: seen.append((d, n)))
    assert _sha(path) == server.sha256 and path.name == "map.vlmap"
    with MapFile.open(path) as m:
        assert m.map_id == "city" and len(m) == 400
    meta = json.loads((path.parent / "map.json").read_text())
    assert meta["sha256"] == server.sha256 and meta["etag"] == f'"{server.sha256}"'
    assert meta["size"] == path.stat().st_size
    assert seen[0] == (0, len(server.data)) and seen[-1] == (len(server.data), len(server.data))
    assert not list(path.parent.glob("*.incomplete"))
    # Second fetch: the manifest's digest matches the sidecar, nothing is downloaded.
    assert cache.fetch(server.url) == path  # server root: its only map
    assert server.file_requests == 1


def test_a_transfer_that_keeps_ending_short_is_offline_not_a_digest_failure(server, tmp_path):
    """A server that ends the body early without an error (no length to check): after the resumes, OfflineError
    saying how far it got, with the partial file kept, instead of a misleading failed SHA-256 check."""
    class Short(Transport):
        def download(self, map_id, out, *, offset=0, etag=None, progress=None):
            out.write(server.data[offset:offset + 1000])   # 1000 bytes a time, then the body "ends"
            return offset + 1000

    cache = _cache(tmp_path / "cache", resumes=2,
                   transport_factory=lambda base: Short(base, timeout=(1, 5), retries=0, sleep=lambda s: None))
    with pytest.raises(OfflineError, match=f"stopped at 3000 of {len(server.data)} bytes"):
        cache.fetch(f"{server.url}/v1/maps/city")
    assert [p.stat().st_size for p in (tmp_path / "cache").rglob("*.incomplete")] == [3000]


def test_cut_transfer_is_resumed_with_a_range_request(server, tmp_path):
    size = len(server.data)
    server.cut_after = [size // 3, size // 4]  # two cuts: from 0, then from size/3
    seen = []
    path = _cache(tmp_path / "cache").fetch(f"{server.url}/v1/maps/city", progress=lambda d, n: seen.append(d))
    assert _sha(path) == server.sha256
    ranges = [h.get("range") for m, p, h in server.requests if p.endswith("/file")]
    assert len(ranges) == 3 and ranges[0] is None
    # Each resume starts where the bytes on disk end (the client may lose the last partial read of a cut).
    first, second = (int(r.split("=")[1].rstrip("-")) for r in ranges[1:])
    assert 0 < first <= size // 3 and first < second <= first + size // 4
    assert all(h.get("if-range") == f'"{server.sha256}"' for m, p, h in server.requests if h.get("range"))
    assert server.full_downloads == 1
    assert first in seen and second in seen  # progress restarts from the resumed size, not from 0


def test_partial_file_is_kept_and_resumed_by_a_later_call(server, tmp_path):
    size = len(server.data)
    server.cut_after = [size // 2]
    cache = _cache(tmp_path / "cache", resumes=0)
    with pytest.raises(OfflineError, match="partial file is kept"):
        cache.fetch(f"{server.url}/v1/maps/city")
    partial = list((tmp_path / "cache").rglob("*.incomplete"))
    kept = partial[0].stat().st_size
    assert len(partial) == 1 and 0 < kept <= size // 2
    path = cache.fetch(f"{server.url}/v1/maps/city")
    assert _sha(path) == server.sha256 and not partial[0].exists()
    assert [h.get("range") for m, p, h in server.requests if p.endswith("/file")][-1] == f"bytes={kept}-"


def test_corrupted_download_is_deleted_and_fetched_again(server, tmp_path):
    server.corrupt = 1
    path = _cache(tmp_path / "cache").fetch(f"{server.url}/v1/maps/city")
    assert _sha(path) == server.sha256 and server.full_downloads == 2


def test_download_that_never_verifies_leaves_nothing(server, tmp_path):
    server.corrupt = 5
    cache = _cache(tmp_path / "cache")
    with pytest.raises(DownloadError, match="SHA-256"):
        cache.fetch(f"{server.url}/v1/maps/city")
    folder = cache.entry(server.url, "city").folder
    assert sorted(p.name for p in folder.iterdir()) == [".lock"]
    assert cache.cached(f"{server.url}/v1/maps/city") is None


def test_cache_is_used_when_the_server_is_down(server, tmp_path):
    cache = _cache(tmp_path / "cache")
    url = f"{server.url}/v1/maps/city"
    path = cache.fetch(url)
    server.close()
    assert cache.fetch(url) == path  # offline: the verified copy
    assert cache.fetch(server.url) == path  # the server root finds its only cached map too
    with pytest.raises(OfflineError, match="not cached") as info:
        cache.fetch(f"{dead_url()}/v1/maps/city")
    assert isinstance(info.value, ConnectionError)


def test_damaged_cached_copy_is_not_used_offline(server, tmp_path):
    cache = _cache(tmp_path / "cache")
    url = f"{server.url}/v1/maps/city"
    path = cache.fetch(url)
    data = bytearray(path.read_bytes())
    data[-1] ^= 1
    path.write_bytes(bytes(data))
    server.close()
    with pytest.raises(OfflineError, match="not cached"):
        cache.fetch(url)


def test_new_version_on_the_server_replaces_the_cached_one(server, tmp_path):
    cache = _cache(tmp_path / "cache")
    url = f"{server.url}/v1/maps/city"
    old = _sha(cache.fetch(url))
    new_map, _, _ = make_map(tmp_path / "v2.vlmap", 401, seed=9, map_id="city")
    server.set_map(new_map)
    path = cache.fetch(url)
    assert _sha(path) == server.sha256 != old
    assert json.loads((path.parent / "map.json").read_text())["sha256"] == server.sha256


def test_a_failing_file_server_falls_back_to_the_cached_version(server, tmp_path):
    """The manifest names a new version, then the file's server answers 503: the verified old copy is used."""
    cache = _cache(tmp_path / "cache")
    url = f"{server.url}/v1/maps/city"
    old = cache.fetch(url)
    old_sha = _sha(old)
    server.set_map(make_map(tmp_path / "v2.vlmap", 401, seed=9, map_id="city")[0])
    down = (503, {}, json.dumps({"detail": "storage down"}).encode())
    server.file_canned = [down] * 2   # both attempts (retries=1)
    assert cache.fetch(url) == old and _sha(old) == old_sha
    server.file_canned = [down] * 2   # with nothing cached the server's error stands
    with pytest.raises(ServerError, match="storage down"):
        _cache(tmp_path / "empty").fetch(url)
    assert _sha(cache.fetch(url)) == server.sha256   # the file's server is back: the new version


class _Crash(BaseException):
    pass


def _crash_before_the_sidecar_rename(monkeypatch):
    """os.replace as a crash between the map file's rename and its sidecar's."""
    import os

    real = os.replace

    def replace(src, dst, *args, **kwargs):
        if Path(src).name == "map.json.next":
            raise _Crash
        return real(src, dst, *args, **kwargs)

    monkeypatch.setattr(os, "replace", replace)


@pytest.mark.parametrize("first", [True, False])
def test_a_crash_between_the_file_and_its_sidecar_keeps_the_new_version_usable(server, tmp_path, monkeypatch,
                                                                                first):
    """The new file is in place, the sidecar still the old one's (or none): offline the file is used, and the next
    fetch finishes the update without downloading the map again."""
    cache = _cache(tmp_path / "cache")
    url = f"{server.url}/v1/maps/city"
    if not first:
        cache.fetch(url)
        server.set_map(make_map(tmp_path / "v2.vlmap", 401, seed=9, map_id="city")[0])
    downloads = server.full_downloads
    with monkeypatch.context() as m:
        _crash_before_the_sidecar_rename(m)
        with pytest.raises(_Crash):
            cache.fetch(url)
    assert server.full_downloads == downloads + 1
    folder = next((tmp_path / "cache" / "maps").glob("*/city"))
    assert (folder / "map.json.next").is_file() and (folder / "map.json").is_file() != first
    path = cache.cached(url)
    assert path is not None and _sha(path) == server.sha256
    assert cache.cached(server.url) == path  # the server's only map, found by its pending sidecar too
    assert _sha(cache.fetch(url)) == server.sha256
    assert server.full_downloads == downloads + 1  # settled, not fetched again
    assert not (folder / "map.json.next").exists()
    assert json.loads((folder / "map.json").read_text())["sha256"] == server.sha256


def test_a_stale_pending_sidecar_is_dropped_and_the_file_kept(server, tmp_path):
    """A crash before the file's rename leaves the old file, its sidecar, and a pending sidecar that describes
    no file on disk: the old file stays usable and the next fetch deletes the pending one."""
    cache = _cache(tmp_path / "cache")
    url = f"{server.url}/v1/maps/city"
    path = cache.fetch(url)
    stale = json.loads((path.parent / "map.json").read_text())
    stale["sha256"] = "0" * 64
    (path.parent / "map.json.next").write_text(json.dumps(stale))
    assert cache.cached(url) == path
    server.set_map(make_map(tmp_path / "v2.vlmap", 401, seed=9, map_id="city")[0])
    assert _sha(cache.fetch(url)) == server.sha256
    assert not (path.parent / "map.json.next").exists()


def test_resume_of_a_changed_file_starts_over(server, tmp_path):
    """A partial download of the old version is not glued onto the new one (If-Range, digest-named parts)."""
    size = len(server.data)
    server.cut_after = [size // 2]
    cache = _cache(tmp_path / "cache", resumes=0)
    with pytest.raises(OfflineError):
        cache.fetch(f"{server.url}/v1/maps/city")
    new_map, _, _ = make_map(tmp_path / "v2.vlmap", 399, seed=4, map_id="city")
    server.set_map(new_map)
    path = cache.fetch(f"{server.url}/v1/maps/city")
    assert _sha(path) == server.sha256
    assert not list(path.parent.glob("*.incomplete"))


def test_local_paths_pass_through(map_path, tmp_path):
    cache = _cache(tmp_path / "cache")
    assert cache.fetch(map_path) == map_path and cache.fetch(str(map_path)) == map_path
    with pytest.raises(MapNotFoundError):
        cache.fetch(tmp_path / "missing.vlmap")


def test_two_processes_fetching_the_same_map_share_one_download(server, tmp_path):
    server.chunk_delay = 0.1  # ~0.7 s in all: long enough for the second process to arrive while the first downloads
    ctx = mp.get_context("spawn")
    barrier, results = ctx.Barrier(2), ctx.Queue()
    root, url = str(tmp_path / "cache"), f"{server.url}/v1/maps/city"
    procs = [ctx.Process(target=fetch_in_child, args=(root, url, barrier, results)) for _ in range(2)]
    for p in procs:
        p.start()
    got = [results.get(timeout=120) for _ in procs]
    for p in procs:
        p.join(timeout=60)
    assert [g[0] for g in got] == ["ok", "ok"], got
    assert got[0][1] == got[1][1]
    path = MapCache(root).entry(server.url, "city").file
    assert _sha(path) == server.sha256
    assert sorted(p.name for p in path.parent.iterdir()) == [".lock", "map.json", "map.vlmap"]
    assert server.full_downloads == 1 and server.file_requests == 1


def test_tqdm_progress_starts_at_the_resumed_size():
    pytest.importorskip("tqdm")
    bar = TqdmProgress("map")
    bar(500, 2000)
    assert bar._bar.n == 500 and bar._bar.total == 2000
    bar(1500, 2000)
    assert bar._bar.n == 1500
    bar.close()


def test_fetch_from_the_real_server_and_the_fetch_command(map_path, tmp_path, capsys):
    pytest.importorskip("fastapi")
    pytest.importorskip("uvicorn")
    from loopback import uvicorn_server
    from voloc.cli import main
    from voloc.server import create_app

    keys = tmp_path / "keys"
    keys.write_text("k\n")
    with uvicorn_server(create_app([map_path], api_keys=["k"])) as url:
        cache_dir = tmp_path / "cache"
        assert main(["fetch", f"{url}/v1/maps/city", "--cache", str(cache_dir), "--api-key-file", str(keys),
                     "--no-progress"]) == 0
        printed = capsys.readouterr().out.strip()
        assert _sha(Path(printed)) == _sha(map_path)
        # Resume against the real server: keep the first half as a partial download of this version.
        entry = MapCache(cache_dir).entry(url, "city")
        entry.file.unlink()
        entry.sidecar.unlink()
        sha = _sha(map_path)
        entry.incomplete(sha).write_bytes(map_path.read_bytes()[: map_path.stat().st_size // 2])
        seen = []
        path = _cache(cache_dir, api_key="k").fetch(f"{url}/v1/maps/city", progress=lambda d, n: seen.append(d))
        assert _sha(path) == sha and seen[0] == map_path.stat().st_size // 2


def test_a_map_that_changes_during_its_download_is_fetched_in_its_new_version(server, tmp_path):
    """The manifest names one version, the file server already holds the next: the file used to be downloaded whole
    six times and the fetch end as "interrupted"; now its ETag is checked and the manifest read once more."""
    new_map = make_map(tmp_path / "v2.vlmap", 150, seed=9, map_id="city")[0]

    class Swapping(Transport):
        swapped = False

        def manifest(self, map_id):
            m = super().manifest(map_id)
            if not Swapping.swapped:
                Swapping.swapped = True
                server.set_map(new_map)   # the new version goes up right after the first manifest
            return m

    cache = _cache(tmp_path / "cache", transport_factory=lambda base: Swapping(base, timeout=(1, 5), retries=0,
                                                                            sleep=lambda s: None))
    path = cache.fetch(f"{server.url}/v1/maps/city")
    assert _sha(path) == server.sha256 == _sha(new_map)
    assert server.file_requests == 2   # the first answer refused by its ETag, the second taken (not 6 whole files)
