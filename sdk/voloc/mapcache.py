"""Download a map from a map server into a local cache for offline use, safely and resumably.

``MapCache(root).fetch(url_or_path, progress=None) -> Path`` gives the path of a verified ``.vlmap`` file:

- a local path is returned as it is (``MapNotFoundError`` when it does not exist);
- an ``http(s)://HOST[:PORT]/v1/maps/ID`` URL (``.../file`` also accepted; ``http(s)://HOST[:PORT]`` alone
  when the server holds one map) is looked up in the cache under ``root/maps/<server>/<map id>/``.

The cache follows huggingface_hub's file download:

- the server's manifest (``GET /v1/maps/ID``) gives the file's SHA-256, which is also its ETag; a cached file
  whose metadata sidecar (``map.json``) records that digest is reused without downloading anything;
- otherwise the download runs under an exclusive ``fcntl.flock`` lock on ``.lock`` in the map's folder, so two
  processes fetching the same map never write the same file: the second waits, then finds the first one's
  verified file and reuses it;
- bytes go to ``<sha256>.incomplete``; a transfer cut in the middle is resumed with ``Range: bytes=N-`` (and
  ``If-Range`` with the expected ETag, so a file that changed on the server is fetched whole again), by the next
  attempt of this call or by a later call;
- the finished file is checked against the manifest's SHA-256 and opened as a map; its sidecar is written
  (atomically) as ``map.json.next``, the file renamed (``os.replace``) to ``map.vlmap``, then the sidecar to
  ``map.json``. A crash at any point leaves a file that one of the two sidecars describes: a reader accepts the
  file when its digest matches either, and the next fetch (under the lock) keeps the sidecar that matches and
  deletes the other, so an interrupted update is neither lost nor mistaken for a damaged file. A file that
  fails the check is deleted and fetched once more from scratch; if that fails too, ``DownloadError`` is raised
  and nothing is put into the cache;
- when the server cannot be reached (or fails with 5xx), a cached copy is used after re-checking its digest
  (with a warning in the log); with none, ``OfflineError`` is raised ("offline and not cached").

Progress is reported through ``progress(done_bytes, total_bytes)``, first with the size already on disk when a
download resumes; :class:`TqdmProgress` turns that into a tqdm byte bar for command lines.
"""

from __future__ import annotations

import datetime as _dt
import errno
import hashlib
import importlib.util
import json
import logging
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

from .atomic import _fsync_directory, write_atomic
from .errors import (DownloadError, MapChangedError, MapFormatError, MapNotFoundError, OfflineError,
                     RequestRejectedError, ServerError, SettingError)
from .transport import DEFAULT_TIMEOUT, Progress, Transport

log = logging.getLogger("voloc.mapcache")

MAP_FILE = "map.vlmap"
SIDECAR = "map.json"
PENDING = SIDECAR + ".next"  # the sidecar of a version being put in place
LOCK_FILE = ".lock"
_MAP_PATH = re.compile(r"^(?P<prefix>.*?)/v1/maps/(?P<id>[^/]+)(?:/file)?/?$")
_SAFE = re.compile(r"^[A-Za-z0-9._-]{1,100}$")


def default_cache_root() -> Path:
    """``$VOLOC_CACHE`` or ``~/.cache/voloc`` (maps go under its ``maps/`` folder)."""
    return Path(os.environ.get("VOLOC_CACHE") or Path.home() / ".cache" / "voloc")


def parse_map_url(url: str) -> tuple[str, str | None]:
    """``(base_url, map_id or None)`` of a map URL: ``http://h:8000/v1/maps/07`` -> ``("http://h:8000", "07")``."""
    from urllib.parse import unquote

    parts = urlsplit(url)
    if parts.scheme not in ("http", "https") or not parts.netloc:
        raise SettingError(f"not an http(s) map URL: {url!r}")
    m = _MAP_PATH.match(parts.path)
    if m:
        return f"{parts.scheme}://{parts.netloc}{m['prefix']}", unquote(m["id"])
    return f"{parts.scheme}://{parts.netloc}{parts.path.rstrip('/')}", None


@dataclass(frozen=True)
class CacheEntry:
    """Where one map of one server lives in the cache."""

    folder: Path

    @property
    def file(self) -> Path:
        return self.folder / MAP_FILE

    @property
    def sidecar(self) -> Path:
        return self.folder / SIDECAR

    @property
    def pending(self) -> Path:
        return self.folder / PENDING

    @property
    def lock(self) -> Path:
        return self.folder / LOCK_FILE

    def incomplete(self, sha256: str) -> Path:
        return self.folder / f"{sha256}.incomplete"

    def metadata(self, pending: bool = False) -> dict | None:
        """The sidecar's record (``pending``: the one of a version being put in place), or None."""
        try:
            meta = json.loads((self.pending if pending else self.sidecar).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None
        return meta if isinstance(meta, dict) and isinstance(meta.get("sha256"), str) else None


class MapCache:
    """A folder of downloaded maps (default ``$VOLOC_CACHE`` or ``~/.cache/voloc``, maps under ``maps/``).

    ``api_key``, ``timeout`` and ``retries`` configure the ``Transport`` used for each fetch; ``resumes`` bounds
    how many times one fetch resumes a cut transfer; ``lock_timeout`` how long it waits for another process
    downloading the same map (``TimeoutError`` after that). ``transport_factory(base_url)`` builds the
    ``Transport`` (tests inject short timeouts through it).
    """

    def __init__(self, root: str | os.PathLike | None = None, *, api_key: str | None = None,
                 timeout=DEFAULT_TIMEOUT, retries: int = 3, resumes: int = 5, lock_timeout: float = 600.0,
                 transport_factory=None, sleep=time.sleep):
        self.root = Path(root) if root is not None else default_cache_root()
        self.api_key = api_key
        self.timeout = timeout
        self.retries = retries
        self.resumes = resumes
        self.lock_timeout = lock_timeout
        self._sleep = sleep
        self._transport_factory = transport_factory or (
            lambda base: Transport(base, self.api_key, timeout=self.timeout, retries=self.retries))

    # ---- public

    def entry(self, base_url: str, map_id: str) -> CacheEntry:
        """The cache folder of map ``map_id`` of the server at ``base_url``."""
        return CacheEntry(self._server_folder(base_url) / _safe_name(map_id))

    def fetch(self, url_or_path: str | os.PathLike, progress: Progress | None = None, *,
              map_id: str | None = None) -> Path:
        """The path of a verified map file for ``url_or_path`` (see the module docstring), downloading it when
        the cache does not hold the server's current version."""
        if not _is_url(url_or_path):
            path = Path(url_or_path)
            if not path.is_file():
                raise MapNotFoundError(f"map file not found: {path}", url=os.fspath(path))
            return path
        base, url_map_id = parse_map_url(str(url_or_path))
        map_id = map_id or url_map_id
        with self._transport_factory(base) as transport:
            try:
                return self._fetch(transport, url_or_path, base, map_id, progress)
            except MapChangedError as exc:   # a new version went up during the download: its manifest, once more
                log.info("%s; reading the manifest again", exc)
                return self._fetch(transport, url_or_path, base, map_id, progress)

    def _fetch(self, transport: Transport, url_or_path, base: str, map_id: str | None,
               progress: Progress | None) -> Path:
        try:
            manifest = self._manifest(transport, map_id)
        except (OfflineError, ServerError) as exc:
            cached = self.cached(url_or_path, map_id=map_id)
            if cached is not None:
                log.warning("%s: map server unavailable (%s); using the cached copy %s", base, exc, cached)
                return cached
            raise OfflineError(f"{url_or_path}: the map server is unavailable and the map is not cached "
                               f"in {self.root} ({exc})", url=str(url_or_path)) from exc
        entry = self.entry(base, manifest["id"])
        if self._is_current(entry, manifest):
            return entry.file
        entry.folder.mkdir(parents=True, exist_ok=True)
        with _FileLock(entry.lock, self.lock_timeout):
            self._settle(entry)
            if self._is_current(entry, manifest):  # another process finished it while we waited
                return entry.file
            try:
                return self._download(transport, entry, manifest, base, progress)
            except (OfflineError, ServerError) as exc:   # cut off, or the file's server failing
                cached = self._verified(entry)
                if cached is None:
                    if isinstance(exc, ServerError):
                        raise
                    raise OfflineError(f"{url_or_path}: download interrupted and no earlier version is "
                                       f"cached ({exc}); the partial file is kept and resumed next time",
                                       url=str(url_or_path)) from exc
                log.warning("%s: download of version %s interrupted (%s); using the cached version %s", base,
                            manifest["version"], exc, (entry.metadata() or {}).get("version"))
                return cached

    def cached(self, url_or_path: str | os.PathLike, *, map_id: str | None = None) -> Path | None:
        """The cached, digest-checked file for a map URL without any network access, or None. With no map id
        in the URL, the server's only cached map."""
        if not _is_url(url_or_path):
            path = Path(url_or_path)
            return path if path.is_file() else None
        base, url_map_id = parse_map_url(str(url_or_path))
        map_id = map_id or url_map_id
        if map_id is not None:
            return self._verified(self.entry(base, map_id))
        folders = [f for f in self._server_folder(base).glob("*") if (f / SIDECAR).is_file() or (f / PENDING).is_file()]
        if len(folders) != 1:
            return None
        return self._verified(CacheEntry(folders[0]))

    # ---- steps

    def _server_folder(self, base_url: str) -> Path:
        return self.root / "maps" / _server_folder_name(base_url)

    def _manifest(self, transport: Transport, map_id: str | None) -> dict:
        if map_id is not None:
            manifest = transport.manifest(map_id)
        else:
            maps = transport.maps()
            if len(maps) != 1:
                raise RequestRejectedError(f"{transport.base_url} holds {len(maps)} maps "
                                           f"({', '.join(m['id'] for m in maps)}); name one: "
                                           f"{transport.base_url}/v1/maps/ID", url=transport.base_url)
            manifest = maps[0]
        for key, kind in (("id", str), ("sha256", str), ("size", int), ("version", str)):
            if not isinstance(manifest.get(key), kind):
                raise DownloadError(f"{transport.base_url}: manifest field {key!r} is missing or not {kind.__name__}",
                                    url=transport.base_url)
        if not re.fullmatch(r"[0-9a-f]{64}", manifest["sha256"]):
            raise DownloadError(f"{transport.base_url}: manifest sha256 is not 64 hex digits", url=transport.base_url)
        return manifest

    def _is_current(self, entry: CacheEntry, manifest: dict) -> bool:
        meta = entry.metadata()
        if meta is None or meta["sha256"] != manifest["sha256"]:
            return False
        try:
            return entry.file.stat().st_size == manifest["size"]
        except FileNotFoundError:
            return False

    def _verified(self, entry: CacheEntry) -> Path | None:
        """The file when its digest matches the sidecar or the pending one (a crash between the file's rename
        and the sidecar's; the sidecar read again last, in case another process just renamed it), else None."""
        digest = None
        for meta in (entry.metadata(), entry.metadata(pending=True), entry.metadata()):
            if meta is None:
                continue
            if digest is None:
                if not entry.file.is_file():
                    return None
                digest = _file_sha256(entry.file)
            if digest == meta["sha256"]:
                return entry.file
        if digest is not None:
            log.warning("%s does not match the digest in %s; not using it", entry.file, entry.sidecar)
        return None

    def _settle(self, entry: CacheEntry) -> None:
        """Finish or undo an update a crash interrupted (called under the lock): the pending sidecar becomes
        the sidecar when it describes the file, and is deleted when it does not."""
        meta = entry.metadata(pending=True)
        if meta is None:
            entry.pending.unlink(missing_ok=True)
            return
        if entry.file.is_file() and _file_sha256(entry.file) == meta["sha256"]:
            log.info("%s: finishing the update to version %s a crash interrupted", entry.folder, meta.get("version"))
            os.replace(entry.pending, entry.sidecar)
        else:
            entry.pending.unlink()
        _fsync_directory(entry.folder)

    def _download(self, transport: Transport, entry: CacheEntry, manifest: dict, base: str,
                  progress: Progress | None) -> Path:
        sha, size, map_id = manifest["sha256"], manifest["size"], manifest["id"]
        partial = entry.incomplete(sha)
        for stale in entry.folder.glob("*.incomplete"):  # partial downloads of other versions
            if stale != partial:
                stale.unlink(missing_ok=True)
        for fresh in range(2):
            self._transfer(transport, map_id, partial, sha, size, progress)
            got = _file_sha256(partial)
            if got == sha:
                break
            log.warning("%s: downloaded map %s has sha256 %s, the manifest says %s; deleting it%s", base, map_id,
                        got[:16], sha[:16], " and fetching it again" if fresh == 0 else "")
            partial.unlink(missing_ok=True)
        else:
            raise DownloadError(f"{base}: map {map_id} failed its SHA-256 check twice; nothing was cached",
                                url=base)
        try:
            from .mapfile import MapFile

            MapFile.open(partial).close()
        except MapFormatError as exc:
            partial.unlink(missing_ok=True)
            raise DownloadError(f"{base}: map {map_id} matches its digest but is not a valid map ({exc})",
                                url=base) from exc
        meta = {"url": f"{base}/v1/maps/{map_id}", "base_url": base, "map_id": map_id, "sha256": sha,
                "etag": f'"{sha}"', "size": size, "version": manifest["version"],
                "fetched_at": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                "manifest": manifest}
        # the new sidecar before the file it describes, so every crash leaves a file one sidecar describes
        write_atomic(entry.pending, [json.dumps(meta, indent=2, sort_keys=True).encode("utf-8")])
        os.replace(partial, entry.file)
        _fsync_directory(entry.folder)
        os.replace(entry.pending, entry.sidecar)
        _fsync_directory(entry.folder)
        log.info("cached map %s version %s (%d bytes) at %s", map_id, manifest["version"], size, entry.file)
        return entry.file

    def _transfer(self, transport: Transport, map_id: str, partial: Path, sha: str, size: int,
                  progress: Progress | None) -> None:
        """Bring ``partial`` to ``size`` bytes, resuming after cut transfers (``OfflineError`` after the last)."""
        for attempt in range(self.resumes + 1):
            offset = partial.stat().st_size if partial.exists() else 0
            if offset > size:
                log.warning("%s is longer than the map (%d > %d bytes); starting over", partial, offset, size)
                partial.unlink()
                offset = 0
            if offset == size:
                if progress:
                    progress(size, size)
                return
            if offset:
                log.info("resuming %s from byte %d of %d", partial.name, offset, size)
            with open(partial, "ab") as out:
                try:
                    got = transport.download(map_id, out, offset=offset, etag=f'"{sha}"', progress=progress)
                except OfflineError:
                    if attempt == self.resumes:
                        raise
                    self._sleep(min(4.0, 0.25 * 2 ** attempt))
                    continue
                os.fsync(out.fileno())
            if got > size:
                raise DownloadError(f"map {map_id}: the server sent {got} bytes, the manifest says {size}")
            if got == size:
                return
        have = partial.stat().st_size if partial.exists() else 0
        raise OfflineError(f"map {map_id}: the transfer stopped at {have} of {size} bytes, {self.resumes + 1} "
                           f"time(s) without an error; the partial file is kept", url=transport.base_url)


class TqdmProgress:
    """A ``progress(done, total)`` callback drawing one tqdm byte bar that starts at the resumed size; a no-op
    when tqdm is not installed. Call ``close()`` when done."""

    def __init__(self, desc: str = "download"):
        self.desc = desc
        self._bar = None
        self._enabled = importlib.util.find_spec("tqdm") is not None

    def __call__(self, done: int, total: int | None) -> None:
        if not self._enabled:
            return
        if self._bar is None:
            from tqdm import tqdm

            self._bar = tqdm(total=total, initial=done, unit="B", unit_scale=True, unit_divisor=1024,
                             desc=self.desc)
            return
        if done < self._bar.n:  # restarted from scratch
            self._bar.reset(total=total)
        self._bar.update(done - self._bar.n)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


class _FileLock:
    """An exclusive ``flock`` on a lock file (per open file, so it also serialises threads of one process),
    polled until ``timeout``. Without fcntl (Windows) it only logs that downloads are not serialised."""

    def __init__(self, path: Path, timeout: float):
        self.path = path
        self.timeout = timeout
        self._fd = None

    def __enter__(self):
        try:
            import fcntl
        except ImportError:  # pragma: no cover - not POSIX
            log.warning("no fcntl on this platform: concurrent downloads of %s are not serialised", self.path.parent)
            return self
        self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
        deadline = time.monotonic() + self.timeout
        waited = False
        while True:
            try:
                fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                return self
            except OSError as exc:
                if exc.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                    raise
            if not waited:
                log.info("waiting for another process downloading into %s", self.path.parent)
                waited = True
            if time.monotonic() > deadline:
                os.close(self._fd)
                self._fd = None
                raise TimeoutError(f"{self.path}: another process held the download lock for {self.timeout:.0f} s")
            time.sleep(0.05)

    def __exit__(self, *exc):
        if self._fd is not None:
            import fcntl

            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _is_url(value) -> bool:
    return isinstance(value, str) and value.startswith(("http://", "https://"))


def _safe_name(name: str) -> str:
    name = str(name)
    if _SAFE.match(name) and name not in (".", ".."):
        return name
    cleaned = re.sub(r"[^A-Za-z0-9._-]", "_", name)[:60].strip(".") or "map"
    return f"{cleaned}-{hashlib.sha256(name.encode()).hexdigest()[:8]}"


def _server_folder_name(base_url: str) -> str:
    parts = urlsplit(base_url)
    port = parts.port or (443 if parts.scheme == "https" else 80)
    return _safe_name(f"{parts.scheme}_{parts.hostname}_{port}{parts.path.replace('/', '_')}")

