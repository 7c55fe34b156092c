"""``VOLocClient``: what an app touches. Frames in, a place in the map out.

    client = VOLocClient("http://maps.example.com/v1/maps/07")           # online, descriptor mode
    result = client.localize("path/to/kitti/sequences/07")               # frames: folder, video, list, KITTI
    result.status, result.segment_id, result.position, result.top_k

On the device, per window of ~40 m of travel: our visual odometry -> the query cloud (crop, refine) -> the GPC
encoder -> the aggregator -> a 256-d descriptor. What leaves the device depends on ``mode``:

- ``"descriptor"`` (default): the descriptor, int8 (268 bytes as sent; f16/f32 on request);
- ``"qpc"``: the compressed query cloud (the server aggregates it);
- ``"offline"``: nothing; ``map_url`` is a local ``.vlmap`` or a map URL whose file is downloaded once into the
  cache (``voloc.mapcache``) and searched on the device. The descriptor is rounded exactly as it would be sent, so
  offline and online answers agree. Offline, the client also holds the map's compressed points, so by default it
  re-ranks the descriptor's top ``verify_k`` (50) by geometric verification (``voloc.verify``): ``top_k`` is then
  in verification order, each match carries its ``verify_score`` and ``aligned_position``, ``result.position`` is
  the aligned position of the query box centre, ``result.heading_rad`` the camera's heading in the map and
  ``result.verified`` is True. ``verify_k=0`` gives the
  descriptor's answer, the same as online.

A streaming session (``client.session()``; ``session.add(frame)``) gives a result each time a window completes.
"""

from __future__ import annotations

import enum
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import CalibrationError, FrameError, SettingError
from .verify import DEFAULT_DESCRIPTOR_WEIGHT, DEFAULT_SCREEN_K, DEFAULT_TOP_K as DEFAULT_VERIFY_K, verified_answers, \
    wrap_angle

log = logging.getLogger("voloc.client")

MODES = ("descriptor", "qpc", "offline")


class LocalizationStatus(str, enum.Enum):
    OK = "ok"                  # a query window was matched against the map
    NO_QUERY = "no_query"      # no complete window of travel yet (too short, static camera, tracking lost)


@dataclass(frozen=True)
class Match:
    segment_id: int
    position: tuple[float, float, float]   # the sub-map's box centre, map frame
    score: float                           # cosine similarity of the descriptors
    verify_score: float | None = None      # geometric verification (voloc.verify), where it ran: 0..1
    aligned_position: tuple[float, float, float] | None = None   # the query box centre so aligned, map frame
    aligned_yaw: float | None = None       # the query box frame's yaw in the map frame (radians), so aligned
    aligned_peaks: tuple = ()              # verified: its distinct fits (score, x, y, yaw), best first (verify.py)

    @classmethod
    def from_dict(cls, d: dict) -> "Match":
        aligned, yaw = d.get("aligned_position"), d.get("aligned_yaw")
        return cls(int(d["segment_id"]), tuple(float(v) for v in d["position"]), float(d["score"]),
                   None if d.get("verify_score") is None else float(d["verify_score"]),
                   None if aligned is None else tuple(float(v) for v in aligned),
                   None if yaw is None else float(yaw),
                   _peaks(d.get("aligned_peaks")))


def _peaks(value) -> tuple:
    """``aligned_peaks`` of an answer entry: (score, x, y, yaw) tuples."""
    peaks = tuple(tuple(float(v) for v in pk) for pk in value or ())
    if any(len(pk) != 4 for pk in peaks):
        raise ValueError(f"aligned_peaks: each fit must be [score, x, y, yaw], got {value!r}")
    return peaks


@dataclass
class LocalizationResult:
    status: LocalizationStatus
    reason: str = ""
    segment_id: int | None = None
    position: tuple[float, float, float] | None = None     # aligned position when verified, else the box centre
    score: float | None = None                               # the best match's descriptor cosine
    verified: bool = False                                   # top_k re-ranked by geometric verification
    heading_rad: float | None = None   # verified: the camera's heading in the map at the window's centre frame
    #                                    (its optical axis, counter-clockwise from the map's +x)
    sequence_filtered: bool = False    # a session re-ordered top_k by agreement with the previous windows
    sequence_support: float = 0.0      # what the previous windows added to the answer's value (0: none agreed)
    top_k: list[Match] = field(default_factory=list)
    hypotheses: list[Match] = field(default_factory=list, repr=False)   # every verified candidate with its
    #                                   peaks, by verification (by the sequence filter's values once it ran)
    map_id: str | None = None
    map_version: str | None = None
    bytes_sent: int = 0
    bytes_received: int = 0
    timings: dict[str, float] = field(default_factory=dict)   # milliseconds per stage
    frames: tuple[int, int] | None = None                     # first and last frame of the query window
    query_points: int = 0                                     # compressed points of the query cloud

    @property
    def ok(self) -> bool:
        return self.status is LocalizationStatus.OK


@dataclass
class ClientConfig:
    top_k: int = 5
    verify_k: int = DEFAULT_VERIFY_K      # offline: re-rank this many candidates by geometry (0 = descriptor only);
    #                                       in "qpc" mode the server's setting decides (voloc serve --verify-k) and a
    #                                       session asks it for this many answers, for its sequence filter
    screen_k: int = DEFAULT_SCREEN_K      # offline: > verify_k: the descriptor's top screen_k are screened by a
    #                                       coarse verification and its best verify_k verified (voloc.verify)
    descriptor_weight: float = DEFAULT_DESCRIPTOR_WEIGHT   # offline: verified candidates ranked by fit score +
    #                                       this x descriptor cosine (VerifyConfig.descriptor_weight; 0: the fit alone)
    sequence_filter: bool = True          # sessions: verified windows agree with the previous ones (verify.py)
    descriptor_dtype: str = "int8"        # "int8", "float16" or "float32" on the wire
    camera_height_m: float = 1.65         # metric scale of the VO (KITTI: 1.65 m)
    vo_preset: str = "kitti"
    threads: int = 1                      # onnxruntime threads of the GPC encoder and the aggregator
    timeout: tuple[float, float] = (3.05, 30.0)
    retries: int = 3
    cache_dir: str | None = None          # map cache (default $VOLOC_CACHE or ~/.cache/voloc)
    encoder_path: str | None = None       # default: the shipped int8 models
    aggregator_path: str | None = None

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        """Refuse a bad setting (SettingError naming it): when the config is made and when a client takes it
        (fields may be set in between). Whole floats of the integer settings become ints. The VO preset is
        checked when a session starts, the server's limits (top_k <= 100 in descriptor mode) at its query."""
        from .checks import check_number, finite
        from .wire import DTYPES

        for name, low in (("top_k", 1), ("verify_k", 0), ("screen_k", 0), ("threads", 0), ("retries", 0)):
            value = getattr(self, name)
            if isinstance(value, float) and value.is_integer():
                value = int(value)
                setattr(self, name, value)
            check_number(f"ClientConfig.{name}", value, integer=True, low=low)
        check_number("ClientConfig.descriptor_weight", self.descriptor_weight, low=0)
        check_number("ClientConfig.camera_height_m", self.camera_height_m, low=0, low_allowed=False)
        if self.descriptor_dtype not in DTYPES:
            raise SettingError(f"ClientConfig.descriptor_dtype must be one of {sorted(DTYPES)}, "
                               f"got {self.descriptor_dtype!r}")
        seconds = lambda t: t is None or (finite(t) and t > 0)   # noqa: E731  (None: wait for ever, as requests)
        timeout = self.timeout
        if not (seconds(timeout) or (isinstance(timeout, tuple) and len(timeout) == 2 and all(map(seconds, timeout)))):
            raise SettingError(f"ClientConfig.timeout must be seconds > 0, None, or a (connect, read) tuple of "
                               f"them, got {timeout!r}")


def _camera_matrix(camera) -> np.ndarray | None:
    if camera is None:
        return None
    if isinstance(camera, (str, Path)):
        from .kitti import read_calib

        return read_calib(camera).K
    if hasattr(camera, "K"):
        return np.asarray(camera.K, dtype=np.float64)
    K = np.asarray(camera, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise CalibrationError(f"camera must be a 3x3 intrinsic matrix (fx, fy > 0), a Calib or a calib.txt path; "
                               f"got shape {K.shape}")
    return K


class VOLocClient:
    def __init__(self, map_url, *, mode: str = "descriptor", api_key: str | None = None, camera=None,
                 config: ClientConfig | None = None, map_id: str | None = None):
        if mode not in MODES:
            raise SettingError(f"mode must be one of {MODES}, got {mode!r}")
        self.mode = mode
        self.config = config or ClientConfig()
        self.config.validate()   # its fields may have been set since it was made
        self.camera = _camera_matrix(camera)
        self.map_url = str(map_url)
        self._encoder, self._grid = None, None   # online: the server's maps are built with the defaults
        self._index = self._transport = self._map = self._verifier = self._spectra = self._route = None
        self.map_id, self.map_version = map_id, None
        if mode == "offline":
            self._open_offline(api_key)
        else:
            from .mapcache import parse_map_url
            from .transport import Transport

            base, url_map_id = parse_map_url(self.map_url)
            self.map_id = map_id or url_map_id
            self._transport = Transport(base, api_key, timeout=self.config.timeout, retries=self.config.retries)

    def _open_offline(self, api_key) -> None:
        from .index import DescriptorIndex
        from .mapcache import MapCache
        from .mapfile import MapFile

        cache = MapCache(self.config.cache_dir, api_key=api_key, timeout=self.config.timeout,
                         retries=self.config.retries)
        self.map_path = cache.fetch(self.map_url, map_id=self.map_id)
        from .gpc import file_sha256

        m = MapFile.open(self.map_path)   # kept open: verification reads candidates' points on demand
        try:
            if m.descriptors.shape[1] == 0:
                from .errors import MapFormatError

                raise MapFormatError(f"{self.map_path}: the map has no descriptors (build it with the aggregator)")
            self._index = DescriptorIndex.from_map(m)
            from .aggregate import map_grid

            self._grid = map_grid(m.header)   # queries are snapped as this map's sub-maps were
            self.map_id = m.map_id
            self.map_version = file_sha256(self.map_path)[:16]  # the server's version string of the same file
        except BaseException:
            m.close()
            raise
        self._map = m

    @property
    def encoder(self):
        """The on-device GPC encoder + aggregator (loaded on first use)."""
        if self._encoder is None:
            from .aggregate import PlaceEncoder

            self._encoder = PlaceEncoder(self.config.encoder_path, self.config.aggregator_path, self.config.threads,
                                         grid=self._grid)
        return self._encoder

    def close(self) -> None:
        if self._transport is not None:
            self._transport.close()
        if self._map is not None:
            self._map.close()

    def __enter__(self) -> "VOLocClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- the public calls

    def session(self, camera=None) -> "LocalizationSession":
        K = _camera_matrix(camera) if camera is not None else self.camera
        if K is None:
            raise CalibrationError("no camera intrinsics: pass camera=K (3x3) or a calib.txt, or give a KITTI "
                                   "sequence folder, whose calib.txt is read")
        return LocalizationSession(self, K)

    def localize_all(self, frames, camera=None) -> list[LocalizationResult]:
        """One result per completed window of the drive (the last, partial window included if half full)."""
        from .frames import open_frames

        source, K, _ = open_frames(frames)
        session = self.session(camera if camera is not None else (K if self.camera is None else self.camera))
        results = [r for frame in source if (r := session.add(frame)) is not None]
        while (last := session.flush()) is not None:   # the windows still owed, then the partial one
            results.append(last)
        return results

    def localize(self, frames, camera=None) -> LocalizationResult:
        """Where the drive ends up: the result of its last window that found a place (the last, partial window
        included when half full, as in :meth:`localize_all`; NO_QUERY if it made none)."""
        results = self.localize_all(frames, camera)
        matched = [r for r in results if r.ok]
        if matched:
            return matched[-1]
        return LocalizationResult(LocalizationStatus.NO_QUERY, reason="the frames made no complete query window "
                                  "(drive at least ~40 m with a moving camera)", map_id=self.map_id)

    # ---- one query cloud -> a result

    def query(self, qpc, hypotheses: bool = False) -> LocalizationResult:
        """One query cloud -> a result. ``hypotheses``: in "qpc" mode, also fetch every verified candidate
        (``verify_k`` answers instead of ``top_k``, ~0.4 KB each) into ``result.hypotheses``, as a session's
        sequence filter needs; offline they are always there (nothing is sent)."""
        t0 = time.perf_counter()
        compressed = self.encoder.compress(qpc.points)
        t1 = time.perf_counter()
        timings = {"refine": float(qpc.refine_ms), "gpc": 1e3 * (t1 - t0)}
        if self.mode == "qpc":
            # the server verifies its own verify_k; a session asks for as many, for its filter
            from .wire import MAX_TOP_K

            depth = min(max(self.config.top_k, self.config.verify_k if hypotheses else 0), MAX_TOP_K)
            heading = qpc.stats.get("heading_box_rad")
            answer = self._transport.localize_qpc(self.map_id, compressed, depth, heading=heading,
                                                  path=None if heading is None else qpc.path,
                                                  free=qpc.free)
            timings["request"] = 1e3 * (time.perf_counter() - t1)
            return self._result(answer, qpc, compressed, timings)
        descriptor = self.encoder.aggregator.describe(compressed[:, :3], compressed[:, 3:])
        t2 = time.perf_counter()
        timings["aggregate"] = 1e3 * (t2 - t1)
        if self.mode == "descriptor":
            answer = self._transport.localize_descriptor(self.map_id, descriptor, self.config.top_k,
                                                         dtype=self.config.descriptor_dtype)
            timings["request"] = 1e3 * (time.perf_counter() - t2)
            return self._result(answer, qpc, compressed, timings)
        from .wire import as_sent

        k = self.config.verify_k
        depth = max(self.config.top_k, self.verifier.config.depth if k else 0)
        hits = self._index.search(as_sent(descriptor, self.config.descriptor_dtype), depth)
        t3 = time.perf_counter()
        timings["search"] = 1e3 * (t3 - t2)
        top = [h.to_dict() for h in hits]
        if k:
            top = verified_answers(*self.verifier.verify(
                compressed, hits, self._map.segment_points, spectra=self._spectra, route=self._route,
                heading=qpc.stats.get("heading_box_rad"), path=qpc.path, free=qpc.free))
            timings["verify"] = 1e3 * (time.perf_counter() - t3)
        answer = {"map_id": self.map_id, "map_version": self.map_version, "top_k": top[:max(self.config.top_k, k)]}
        return self._result(answer, qpc, compressed, timings)

    @property
    def verifier(self):
        """The geometric verifier of offline mode (``voloc.verify``), made on first use."""
        if self._verifier is None:
            from .verify import BevVerifier, CandidateSpectra, VerifyConfig

            self._verifier = BevVerifier(VerifyConfig(top_k=self.config.verify_k, screen_k=self.config.screen_k,
                                                      descriptor_weight=self.config.descriptor_weight))
            if self._map is not None:   # consecutive windows share most candidates: keep their spectra
                from .route import Route

                self._spectra = CandidateSpectra(self._verifier, self._map.segment_points)
                self._route = Route.from_segments(self._map.segments)
        return self._verifier

    def _result(self, answer: dict, qpc, compressed, timings) -> LocalizationResult:
        every = [Match.from_dict(d) for d in answer.get("top_k", [])]
        top = every[:self.config.top_k]
        return LocalizationResult(
            LocalizationStatus.OK, **_answer(top, qpc), top_k=top,
            hypotheses=[m for m in every if m.aligned_position is not None],
            map_id=answer.get("map_id", self.map_id), map_version=answer.get("map_version", self.map_version),
            bytes_sent=int(answer.get("bytes_sent", 0)), bytes_received=int(answer.get("bytes_received", 0)),
            timings=timings, frames=tuple(qpc.frames), query_points=len(compressed))


def _answer(top: list[Match], qpc) -> dict:
    """The result's answer fields from its first match: aligned position and heading when verified."""
    best = top[0] if top else None
    if best is None:
        return {"segment_id": None, "position": None, "score": None, "verified": False, "heading_rad": None}
    verified = best.aligned_position is not None
    heading = None
    if verified and best.aligned_yaw is not None and "heading_box_rad" in qpc.stats:
        heading = float(wrap_angle(best.aligned_yaw + qpc.stats["heading_box_rad"]))
    return {"segment_id": best.segment_id, "position": best.aligned_position if verified else best.position,
            "score": best.score, "verified": verified, "heading_rad": heading}


class LocalizationSession:
    """Frames one at a time; ``add`` returns a result whenever a window of travel completes, else None.

    Verified windows (offline, or QPC mode) pass through a ``WindowSequence``: each window's top-k is re-ordered
    by how well its candidates' fits agree with the past windows' (same yaw to the map, positions moved by the
    VO's travel); ``result.sequence_filtered`` says so (``ClientConfig(sequence_filter=False)``: off)."""

    def __init__(self, client: VOLocClient, K: np.ndarray):
        from .qpc import QPCStream
        from .vo import VisualOdometry, config_from_preset

        self.client = client
        vo = VisualOdometry(K, config_from_preset(client.config.vo_preset,
                                                  camera_height_m=client.config.camera_height_m))
        self._stream = QPCStream(vo)
        self._sequence = WindowSequence(client.config.top_k) if client.config.sequence_filter else None
        self._vo_ms = 0.0
        self._frames = 0
        self._shape = None

    def add(self, frame: np.ndarray) -> LocalizationResult | None:
        from .frames import _grey

        image = _grey(frame, self._frames)
        if self._shape is None:
            self._shape = image.shape
        elif image.shape != self._shape:
            raise FrameError(f"size {image.shape[::-1]} differs from the first frame's {self._shape[::-1]}",
                             self._frames)
        self._frames += 1
        t0 = time.perf_counter()
        qpc = self._stream.add(image)
        self._vo_ms += 1e3 * (time.perf_counter() - t0)
        return self._emit(qpc)

    def flush(self) -> LocalizationResult | None:
        """At the end of a drive, one result per call until None: the complete windows the VO still owes (when its
        running distance lagged, e.g. after a re-initialisation), then the last, partial window if at least half
        full."""
        t0 = time.perf_counter()   # the window's VO result and refine, as add() times them
        qpc = self._stream.flush()
        self._vo_ms += 1e3 * (time.perf_counter() - t0)
        return self._emit(qpc)

    def _emit(self, qpc) -> LocalizationResult | None:
        if qpc is None:
            return None
        result = self.client.query(qpc, hypotheses=self._sequence is not None)
        result.timings = {"vo": self._vo_ms - qpc.refine_ms, **result.timings}
        self._vo_ms = 0.0
        if self._sequence is not None:
            self._sequence.apply(result, qpc)
        return result


class WindowSequence:
    """A drive's results, window after window, through a ``voloc.verify.SequenceFilter`` (what a
    ``LocalizationSession`` does to its verified windows): ``apply(result, qpc)`` re-orders a result in place by
    how well its candidates' fits agree with the past windows', and answers with the supported fit. An unverified
    result breaks the chain."""

    def __init__(self, top_k: int):
        from .verify import SequenceFilter

        self.top_k = top_k
        self.filter = SequenceFilter()
        self._previous = None   # the last verified QPC

    def apply(self, result: LocalizationResult, qpc) -> None:
        from dataclasses import replace

        from .qpc import motion_between

        verified = [m for m in result.hypotheses if m.aligned_position is not None and m.aligned_yaw is not None]
        if not verified:
            self.filter.reset()
            self._previous = None
            return
        motion = None if self._previous is None else motion_between(self._previous, qpc)
        # an answer without peaks (an older server) still has its best fit
        fits = [m.aligned_peaks or ((m.verify_score or 0.0, *m.aligned_position[:2], m.aligned_yaw),) for m in verified]
        order, values, winner = self.filter.rank(fits, motion)
        # each candidate answers with its best-supported fit; the unverified rest keeps the descriptor's order
        ranked = [replace(verified[i], verify_score=winner[i][0], aligned_yaw=winner[i][3],
                          aligned_position=(winner[i][1], winner[i][2], verified[i].aligned_position[2]))
                  for i in order]
        seen = {m.segment_id for m in ranked}
        result.hypotheses = ranked
        result.top_k = (ranked + [m for m in result.top_k if m.segment_id not in seen])[:self.top_k]
        for name, value in _answer(result.top_k, qpc).items():
            setattr(result, name, value)
        result.sequence_filtered = True
        top = values[order[0]]   # -inf: no candidate had a fit of positive score
        result.sequence_support = float(top - winner[order[0]][0]) if np.isfinite(top) else 0.0
        self._previous = qpc
