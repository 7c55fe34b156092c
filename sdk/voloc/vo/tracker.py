"""Monocular visual odometry: ORB corners tracked with KLT, two-view initialisation, PnP tracking, keyframes,
triangulation, windowed bundle adjustment, metric scale from the camera height.

The frame loop (:meth:`VisualOdometry.track`), per frame:

1. check the frame (size, dtype, value range; colour to grey); black or blurred frames get BAD_IMAGE and are skipped;
2. follow the live corners from the last good frame with pyramidal KLT;
3. not initialised: once the corners have moved enough, essential matrix (USAC MAGSAC) + recoverPose between the
   reference frame and this one, triangulate, and accept if the parallax is large enough;
4. initialised: PnP RANSAC against the map points the corners carry, refined by Levenberg-Marquardt;
5. keyframe when the map points seen drop or enough frames passed: triangulate corners first seen in earlier
   keyframes (parallax, cheirality and reprojection checks), detect new corners in empty grid cells, bundle-adjust
   the recent keyframes (at every ``ba_every``-th keyframe, over at most ``ba_max_points`` points: the adjustment
   is most of the cost), and measure the camera height over the road plane (scale, gravity);
6. tracking failed: LOST; the next frames try again from the last good frame (relocalisation against the map
   that frame saw); after ``reinit_after_lost`` failures a new segment is initialised and chained on.

The VO runs in its own units per segment; :meth:`VisualOdometry.result` chains the keyframes with the smoothed
metric scale measured at each and returns metric poses and points. No ground truth is used anywhere.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import asdict, dataclass

import cv2
import numpy as np

from ..checks import check_number
from ..errors import CalibrationError, FrameError, SettingError
from ..frames import FLOAT_UNIT_MAX
from .bundle import bundle_adjust
from .features import GridDetector
from .result import FrameStatus, MapPoints, VOResult
from .scale import ScaleFilter, fit_road_plane

log = logging.getLogger("voloc.vo")


@dataclass
class VOConfig:
    """Tracker settings. ``camera_height_m`` is the camera's height above the road (KITTI: 1.65 m).

    Checked when made (and by :class:`VisualOdometry`): a numeric field out of its range (``_LIMITS``) raises
    SettingError (a ValueError) naming the field."""

    camera_height_m: float = 1.65
    max_features: int = 1000
    grid_rows: int = 6
    grid_cols: int = 20
    fast_threshold: int = 10
    klt_window: int = 15
    klt_levels: int = 3
    init_min_flow_px: float = 15.0       # median corner displacement before an initialisation is tried
    init_min_parallax_deg: float = 1.0   # median triangulation angle an initialisation needs
    init_min_points: int = 100
    ransac_threshold_px: float = 1.0     # essential matrix
    pnp_threshold_px: float = 2.0
    min_pnp_inliers: int = 30
    min_pnp_inlier_ratio: float = 0.3    # of the followed corners with a map point; fewer: a wrong pose, LOST
    klt_max_error: float = 30.0          # mean absolute patch difference (grey levels) a followed corner may have
    min_tracks: int = 60                 # fewer live corners: re-detect (and, initialising, restart)
    keyframe_max_gap: int = 3            # frames between keyframes at most
    keyframe_min_flow_px: float = 4.0    # ... and at least this median motion since the last keyframe
    keyframe_tracked_ratio: float = 0.6  # or: map points seen fell below this fraction of the last keyframe's
    min_triangulation_deg: float = 1.0
    max_reprojection_px: float = 2.0
    ba_window: int = 6
    ba_fixed: int = 3
    ba_iterations: int = 10
    ba_outlier_px: float = 4.0
    ba_max_points: int = 800             # points per adjustment at most (0: all)
    ba_every: int = 2                    # adjust at every n-th keyframe (the others only triangulate)
    scale_window: int = 9
    plane_keyframes: int = 4             # keyframes whose points feed a road-plane fit
    up_max_tilt_deg: float = 10.0        # road planes tilted more from the camera's horizontal: not in up_world
    min_brightness: float = 8.0          # mean grey below this: black frame
    min_contrast: float = 4.0            # grey std below this: featureless frame
    blur_ratio: float = 0.3              # sharpness below this fraction of the recent median: blurred
    reinit_after_lost: int = 3
    seed: int = 0

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise SettingError naming the first numeric field that is not a finite number in its range (see
        ``_LIMITS``): a zero or negative camera height or window would otherwise run and quietly give wrong or
        unscaled poses."""
        for name, (integer, low, high, low_allowed) in _LIMITS.items():
            check_number(f"VOConfig.{name}", getattr(self, name), integer, low, low_allowed, high)

    def to_dict(self) -> dict:
        return asdict(self)


# The valid range of each numeric VOConfig field: (integer, low, high (None: no bound), low itself allowed).
# The lower bounds of the counts are what the solvers need: PnP four points, the essential matrix five
# correspondences, KLT a window of at least 3 pixels; a window, gap or count of 0 would slice the whole history.
_LIMITS: dict[str, tuple[bool, float, float | None, bool]] = {
    "camera_height_m": (False, 0, None, False),
    "max_features": (True, 1, None, True),
    "grid_rows": (True, 1, None, True),
    "grid_cols": (True, 1, None, True),
    "fast_threshold": (True, 0, None, True),
    "klt_window": (True, 3, None, True),
    "klt_levels": (True, 0, None, True),
    "init_min_flow_px": (False, 0, None, True),
    "init_min_parallax_deg": (False, 0, 180, True),
    "init_min_points": (True, 1, None, True),
    "ransac_threshold_px": (False, 0, None, False),
    "pnp_threshold_px": (False, 0, None, False),
    "min_pnp_inliers": (True, 4, None, True),
    "min_pnp_inlier_ratio": (False, 0, 1, True),
    "klt_max_error": (False, 0, None, False),
    "min_tracks": (True, 5, None, True),
    "keyframe_max_gap": (True, 1, None, True),
    "keyframe_min_flow_px": (False, 0, None, True),
    "keyframe_tracked_ratio": (False, 0, 1, True),
    "min_triangulation_deg": (False, 0, 180, True),
    "max_reprojection_px": (False, 0, None, False),
    "ba_window": (True, 1, None, True),
    "ba_fixed": (True, 1, None, True),
    "ba_iterations": (True, 1, None, True),
    "ba_outlier_px": (False, 0, None, False),
    "ba_max_points": (True, 0, None, True),
    "ba_every": (True, 1, None, True),
    "scale_window": (True, 1, None, True),
    "plane_keyframes": (True, 1, None, True),
    "up_max_tilt_deg": (False, 0, 90, True),
    "min_brightness": (False, 0, 255, True),
    "min_contrast": (False, 0, 255, True),
    "blur_ratio": (False, 0, 1, True),
    "reinit_after_lost": (True, 1, None, True),
    "seed": (True, 0, None, True),
}


PRESETS: dict[str, dict] = {
    "kitti": {},
    "fast": {"max_features": 700, "keyframe_max_gap": 4, "ba_window": 5, "ba_iterations": 6},
    "accurate": {"max_features": 1500, "klt_window": 21, "keyframe_max_gap": 2, "keyframe_tracked_ratio": 0.7,
                 "ba_iterations": 20, "ba_every": 1, "ba_max_points": 0},
}


def config_from_preset(name: str = "kitti", **overrides) -> VOConfig:
    if name not in PRESETS:
        raise SettingError(f"unknown VO preset {name!r}; known: {sorted(PRESETS)}")
    return VOConfig(**{**PRESETS[name], **overrides})


@dataclass
class _Keyframe:
    id: int
    frame: int
    segment: int
    cam_from_world: np.ndarray          # VO units, segment world
    plane_normal: np.ndarray | None = None  # road normal in this camera's frame
    scale: float | None = None          # smoothed metres per VO unit when this keyframe was made


@dataclass
class _Frame:
    status: FrameStatus
    keyframe: int = -1                  # reference keyframe id
    kf_from_cam: np.ndarray | None = None


@dataclass
class _Segment:
    first_keyframe: int
    anchor_frame: int                   # last good frame before the segment (-1: none; the world origin)


def _inv(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    R = T[:3, :3]
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def _pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t).reshape(3)
    return T


class VisualOdometry:
    """Stateful monocular VO. Feed frames in order with :meth:`track`; get the run with :meth:`result`."""

    def __init__(self, K: np.ndarray | None, config: VOConfig | None = None, progress=None):
        if K is None:
            raise CalibrationError("camera intrinsics K are missing")
        K = np.asarray(K, dtype=np.float64)
        # The focal lengths are checked after the normalisation by K[2, 2] (a K[2, 2] of -1 flips their signs).
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[2, 2] == 0 or K[0, 0] / K[2, 2] <= 0 \
                or K[1, 1] / K[2, 2] <= 0:
            raise CalibrationError(f"camera intrinsics K must be a finite 3x3 matrix with positive focal lengths "
                                   f"K[0, 0] / K[2, 2] and K[1, 1] / K[2, 2], "
                                   f"got {K.tolist() if K.size <= 16 else K.shape}")
        self.K = K / K[2, 2]
        self.config = config or VOConfig()
        self.config.validate()  # again: fields may have been set after the config was made
        self.progress = progress
        cfg = self.config
        self._rng = np.random.default_rng(cfg.seed)
        self._ba_rng = np.random.default_rng(cfg.seed + 1)
        self._detector = GridDetector(cfg.max_features, cfg.grid_rows, cfg.grid_cols, cfg.fast_threshold)
        self._klt = dict(winSize=(cfg.klt_window, cfg.klt_window), maxLevel=cfg.klt_levels,
                         criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 0.03))
        self._shape: tuple[int, ...] | None = None
        self._dtype = None
        self.frames: list[_Frame] = []
        self.keyframes: list[_Keyframe] = []
        self.segments: list[_Segment] = []
        # live corners: positions in the last good frame, track ids, map point ids (-1: none yet)
        self._prev: np.ndarray | None = None
        self._pts = np.zeros((0, 2), np.float32)
        self._tid = np.zeros(0, np.int64)
        self._pid = np.zeros(0, np.int64)
        self._next_tid = 0
        self._track_obs: dict[int, list[tuple[int, np.ndarray]]] = {}  # track id -> [(keyframe id, uv)]
        # map points (VO units, their segment's world)
        self._xyz: dict[int, np.ndarray] = {}
        self._obs: dict[int, list[tuple[int, np.ndarray]]] = {}
        self._ref_kf: dict[int, int] = {}
        self._err: dict[int, float] = {}
        self._next_pid = 0
        self._kf_pids: dict[int, np.ndarray] = {}  # keyframe id -> map points it observes
        # state machine
        self._initialized = False
        self._init_ref: tuple[int, np.ndarray, np.ndarray] | None = None  # (frame, tids, pts)
        self._init_history: list[tuple[int, np.ndarray, np.ndarray]] = []
        self._cam_from_world: np.ndarray | None = None  # last good pose (VO units)
        self._last_good_frame = -1
        self._lost_count = 0
        self._sharpness: list[float] = []   # of the last frames the VO tracked (not lost)
        self._sharp = 0.0
        self._blur_rejects = 0
        self._scale = ScaleFilter(cfg.camera_height_m, cfg.scale_window)
        self._kf_seen_at_last = 0
        self._timing = {"frames": 0, "seconds": 0.0}
        self._steps: list[tuple[float, float | None]] = []  # (VO-unit step length, scale then) per good frame

    # ------------------------------------------------------------------------------------------------------------
    # the frame loop

    def track(self, image: np.ndarray) -> FrameStatus:
        """Process the next frame; returns its status.

        ``image``: (H, W) grey or (H, W, 3|4) BGR(A), of the first frame's size and dtype: uint8 (0..255); uint16
        over the full 16-bit range (shifted right by 8 bits: 12-bit data in 0..4095 must be shifted left by 4
        first, or it comes out nearly black and every frame is BAD_IMAGE); float32/float64 with grey levels in
        0..1 (a little above 1, an interpolation's overshoot, is clipped; above 1.5, taken for 0..255 data, or
        non-finite values raise FrameError: divide 0..255 data by 255). Unusable input raises FrameError naming
        the frame index.
        """
        t0 = time.perf_counter()
        index = len(self.frames)
        grey = self._check_frame(image, index)
        if not self._usable(grey):
            status = FrameStatus.BAD_IMAGE
            self.frames.append(_Frame(status))
        elif self._prev is None:
            self._start_segment_reference(grey, index)
            status = self.frames[-1].status
        else:
            status = self._track_good(grey, index)
        if status not in (FrameStatus.BAD_IMAGE, FrameStatus.LOST):
            self._sharpness = (self._sharpness + [self._sharp])[-10:]
        self._timing["frames"] += 1
        self._timing["seconds"] += time.perf_counter() - t0
        if self.progress is not None:
            self.progress(index, status)
        log.debug("frame %d: %s", index, status.name)
        return status

    def _track_good(self, grey: np.ndarray, index: int) -> FrameStatus:
        cfg = self.config
        pts, tid, pid = self._follow(grey)
        if not self._initialized:
            return self._try_initialize(grey, index, pts, tid, pid)

        cam_from_world = self._pnp(pts, pid)
        if cam_from_world is None:
            self._lost_count += 1
            self.frames.append(_Frame(FrameStatus.LOST))
            log.info("frame %d: tracking lost (%d/%d)", index, self._lost_count, cfg.reinit_after_lost)
            if self._lost_count >= cfg.reinit_after_lost:
                self._start_segment_reference(grey, index, status=FrameStatus.LOST)
            return FrameStatus.LOST
        inliers = self._pnp_inliers
        pts, tid, pid = pts[inliers], tid[inliers], pid[inliers]
        status = FrameStatus.RELOCALIZED if self._lost_count else FrameStatus.OK
        self._lost_count = 0
        self._commit(grey, pts, tid, pid)
        step = np.linalg.norm(_inv(cam_from_world)[:3, 3] - _inv(self._cam_from_world)[:3, 3])
        self._steps.append((float(step), self._scale.scale))
        self._cam_from_world = cam_from_world
        self._last_good_frame = index

        kf = self.keyframes[-1]
        self.frames.append(_Frame(status, kf.id, kf.cam_from_world @ _inv(cam_from_world)))
        if self._needs_keyframe(pts, tid, pid, index):
            self._make_keyframe(grey, index, cam_from_world)
        return status

    # ------------------------------------------------------------------------------------------------------------
    # input checks

    def _check_frame(self, image: np.ndarray, index: int) -> np.ndarray:
        if not isinstance(image, np.ndarray):
            raise FrameError(f"expected a numpy array, got {type(image).__name__}", index)
        if image.ndim == 3 and image.shape[2] == 1:
            image = image[:, :, 0]
        if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (3, 4)):
            raise FrameError(f"expected an (H, W) grey or (H, W, 3|4) colour image, got shape {image.shape}", index)
        if self._shape is None:
            if image.dtype not in (np.uint8, np.uint16, np.float32, np.float64):
                raise FrameError(f"unsupported dtype {image.dtype} (uint8, uint16, float32 or float64)", index)
            if min(image.shape[:2]) < 32:
                raise FrameError(f"image too small: {image.shape[:2]}", index)
            self._shape, self._dtype = image.shape, image.dtype
        elif image.shape[:2] != self._shape[:2] or image.ndim != len(self._shape):
            raise FrameError(f"size {image.shape} differs from the first frame's {self._shape}", index)
        elif image.dtype != self._dtype:
            raise FrameError(f"dtype {image.dtype} differs from the first frame's {self._dtype}", index)
        if image.dtype == np.uint16:
            if index == 0 and int(image.max()) < 4096:
                log.warning("frame 0: uint16 values all below 4096 (12-bit data?); uint16 frames are read as "
                            "16-bit, so these come out nearly black: shift them to 16 bits (<< 4) first")
            image = (image >> 8).astype(np.uint8)
        elif image.dtype in (np.float32, np.float64):
            low, high = float(image.min()), float(image.max())
            if not (math.isfinite(low) and math.isfinite(high)):
                raise FrameError("float frame with non-finite values (NaN or inf); float frames must hold grey "
                                 "levels in 0..1", index)
            if high > FLOAT_UNIT_MAX:   # 0..255 data (a frame bright enough to be used reaches far higher)
                raise FrameError(f"float frame with values up to {high:g}; float frames must hold grey levels in "
                                 f"0..1 (divide 0..255 data by 255)", index)
            image = np.clip(image * 255.0, 0, 255).astype(np.uint8)
        if image.ndim == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
        return np.ascontiguousarray(image)

    def _usable(self, grey: np.ndarray) -> bool:
        """Reject black, featureless and (relative to the recent frames) blurred images."""
        cfg = self.config
        small = grey[::4, ::4]
        mean, std = cv2.meanStdDev(small)
        if mean[0, 0] < cfg.min_brightness or std[0, 0] < cfg.min_contrast:
            return False
        sharp = float(np.mean(np.abs(cv2.Laplacian(grey[::2, ::2], cv2.CV_16S))))
        if len(self._sharpness) >= 3 and sharp < cfg.blur_ratio * float(np.median(self._sharpness)):
            self._blur_rejects += 1
            if self._blur_rejects <= 5:  # a lasting change of scene is accepted after a few frames
                return False
            self._sharpness.clear()
        self._blur_rejects = 0
        self._sharp = sharp   # joins the history once tracked (track): frames the VO lost there (noise, glare)
        return True           # must not become the sharpness the next real frames are judged by

    # ------------------------------------------------------------------------------------------------------------
    # corners

    def _follow(self, grey: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """KLT from the last good frame; the corners that were followed (positions, track ids, point ids)."""
        if len(self._pts) == 0:
            return self._pts, self._tid, self._pid
        nxt, st, err = cv2.calcOpticalFlowPyrLK(self._prev, grey, self._pts.reshape(-1, 1, 2), None, **self._klt)
        nxt = nxt.reshape(-1, 2)
        h, w = grey.shape
        ok = (st.reshape(-1) == 1) & (err.reshape(-1) < self.config.klt_max_error)
        ok &= (nxt[:, 0] >= 0) & (nxt[:, 0] < w - 1) & (nxt[:, 1] >= 0) & (nxt[:, 1] < h - 1)
        return nxt[ok], self._tid[ok], self._pid[ok]

    def _commit(self, grey, pts, tid, pid) -> None:
        self._prev, self._pts, self._tid, self._pid = grey, pts.astype(np.float32), tid, pid

    def _new_tracks(self, grey: np.ndarray, pts: np.ndarray, tid: np.ndarray, pid: np.ndarray):
        new = self._detector.detect(grey, pts)
        n = len(new)
        new_tid = np.arange(self._next_tid, self._next_tid + n, dtype=np.int64)
        self._next_tid += n
        return (np.vstack([pts.reshape(-1, 2), new]).astype(np.float32), np.concatenate([tid, new_tid]),
                np.concatenate([pid, np.full(n, -1, np.int64)]))

    # ------------------------------------------------------------------------------------------------------------
    # initialisation

    def _start_segment_reference(self, grey: np.ndarray, index: int, status=FrameStatus.INITIALIZING) -> None:
        """Make this frame the reference of a new two-view initialisation."""
        if status is FrameStatus.INITIALIZING:
            self.frames.append(_Frame(FrameStatus.INITIALIZING))
        self._initialized = False
        self._lost_count = 0
        pts, tid, pid = self._new_tracks(grey, np.zeros((0, 2), np.float32), np.zeros(0, np.int64),
                                         np.zeros(0, np.int64))
        self._commit(grey, pts, tid, pid)
        self._init_ref = (index, tid.copy(), pts.copy())
        self._init_history = []

    def _try_initialize(self, grey, index, pts, tid, pid) -> FrameStatus:
        cfg = self.config
        ref_index, ref_tid, ref_pts = self._init_ref
        if len(pts) < cfg.min_tracks:
            self._start_segment_reference(grey, index)
            return FrameStatus.INITIALIZING
        self._commit(grey, pts, tid, pid)
        self._init_history.append((index, tid.copy(), pts.copy()))
        where = np.searchsorted(ref_tid, tid)
        p0 = ref_pts[where].astype(np.float64)
        p1 = pts.astype(np.float64)
        flow = float(np.median(np.linalg.norm(p1 - p0, axis=1)))
        if flow < cfg.init_min_flow_px:
            self.frames.append(_Frame(FrameStatus.NOT_ENOUGH_MOTION))
            return FrameStatus.NOT_ENOUGH_MOTION
        E, mask = cv2.findEssentialMat(p0, p1, self.K, method=cv2.USAC_MAGSAC, prob=0.999,
                                       threshold=cfg.ransac_threshold_px)
        if E is None or E.shape != (3, 3):
            self.frames.append(_Frame(FrameStatus.INITIALIZING))
            return FrameStatus.INITIALIZING
        n_in, R, t, mask = cv2.recoverPose(E, p0, p1, self.K, mask=mask.copy())
        inl = mask.reshape(-1) > 0
        T1 = _pose(R, t)
        X, good, angle = self._triangulate(np.eye(4), T1, p0, p1)
        good &= inl
        median_angle = float(np.median(angle[good])) if good.any() else 0.0
        if good.sum() < cfg.init_min_points or median_angle < cfg.init_min_parallax_deg:
            log.debug("frame %d: init rejected (%d points, parallax %.2f deg)", index, good.sum(), median_angle)
            self.frames.append(_Frame(FrameStatus.INITIALIZING))
            return FrameStatus.INITIALIZING

        # Accept: keyframes at the reference and here, map points from the good correspondences.
        seg = len(self.segments)
        kf0 = _Keyframe(len(self.keyframes), ref_index, seg, np.eye(4))
        kf1 = _Keyframe(kf0.id + 1, index, seg, T1)
        self.keyframes += [kf0, kf1]
        self.segments.append(_Segment(kf0.id, self._last_good_frame))
        for t_, uv0, uv1 in zip(tid, p0, p1):
            self._track_obs[int(t_)] = [(kf0.id, uv0), (kf1.id, uv1)]
        pid = pid.copy()
        for k in np.flatnonzero(good):
            pid[k] = self._add_point(X[k], [(kf0.id, p0[k]), (kf1.id, p1[k])], kf1.id)
        keep = inl  # drop the outliers of the essential matrix, keep the untriangulated inliers
        pts, tid, pid = pts[keep], tid[keep], pid[keep]
        self._initialized = True
        self._steps.append((float(np.linalg.norm(T1[:3, 3])), None))
        self._cam_from_world = T1
        self._last_good_frame = index
        self._kf_seen_at_last = int(good.sum())
        self._kf_pids[kf0.id] = self._kf_pids[kf1.id] = pid[pid >= 0].copy()
        # The reference frame and the frames in between get their poses now.
        self.frames[ref_index] = _Frame(FrameStatus.OK, kf0.id, np.eye(4))
        for f_index, f_tid, f_pts in self._init_history[:-1]:
            self._backfill(f_index, f_tid, f_pts, tid, pid, kf0)
        self.frames.append(_Frame(FrameStatus.OK, kf1.id, np.eye(4)))
        pts, tid, pid = self._new_tracks(grey, pts, tid, pid)
        for t_, uv in zip(tid, pts):
            if int(t_) not in self._track_obs:
                self._track_obs[int(t_)] = [(kf1.id, uv.astype(np.float64))]
        self._commit(grey, pts, tid, pid)
        self._init_ref, self._init_history = None, []
        self._scale = ScaleFilter(cfg.camera_height_m, cfg.scale_window)   # a new segment has its own VO units
        self._measure_scale(kf1)
        log.info("initialised at frame %d from frame %d: %d points, parallax %.2f deg", index, ref_index,
                 int(good.sum()), median_angle)
        return FrameStatus.OK

    def _backfill(self, f_index, f_tid, f_pts, tid, pid, kf0) -> None:
        have = pid >= 0
        common, ia, ib = np.intersect1d(f_tid, tid[have], return_indices=True)
        if len(common) >= self.config.min_pnp_inliers:
            obj = np.array([self._xyz[int(p)] for p in pid[have][ib]])
            T = self._solve_pnp(obj, f_pts[ia].astype(np.float64))
            if T is not None:
                self.frames[f_index] = _Frame(FrameStatus.OK, kf0.id, _inv(T))
                return
        self.frames[f_index] = _Frame(FrameStatus.INITIALIZING)

    # ------------------------------------------------------------------------------------------------------------
    # tracking

    def _pnp(self, pts: np.ndarray, pid: np.ndarray) -> np.ndarray | None:
        have = np.flatnonzero(pid >= 0)
        self._pnp_inliers = np.zeros(len(pts), bool)
        if len(have) < self.config.min_pnp_inliers:
            return None
        obj = np.array([self._xyz[int(p)] for p in pid[have]])
        T = self._solve_pnp(obj, pts[have].astype(np.float64), guess=self._cam_from_world)
        if T is None or len(self._last_inliers) < self.config.min_pnp_inlier_ratio * len(have):
            return None
        # Keep the corners without a map point (they may be triangulated later) and the PnP inliers.
        keep = pid < 0
        keep[have[self._last_inliers]] = True
        self._pnp_inliers = keep
        return T

    def _solve_pnp(self, obj: np.ndarray, img: np.ndarray, guess: np.ndarray | None = None) -> np.ndarray | None:
        cfg = self.config
        if guess is not None:
            rvec, _ = cv2.Rodrigues(guess[:3, :3])
            tvec = guess[:3, 3].reshape(3, 1).copy()
            ok, rvec, tvec, inliers = cv2.solvePnPRansac(obj, img, self.K, None, rvec, tvec, useExtrinsicGuess=True,
                                                         iterationsCount=100, reprojectionError=cfg.pnp_threshold_px,
                                                         confidence=0.999, flags=cv2.SOLVEPNP_ITERATIVE)
        else:
            ok, rvec, tvec, inliers = cv2.solvePnPRansac(obj, img, self.K, None, iterationsCount=200,
                                                         reprojectionError=cfg.pnp_threshold_px, confidence=0.999,
                                                         flags=cv2.SOLVEPNP_EPNP)
        if not ok or inliers is None or len(inliers) < cfg.min_pnp_inliers:
            return None
        inliers = inliers.reshape(-1)
        rvec, tvec = cv2.solvePnPRefineLM(obj[inliers], img[inliers], self.K, None, rvec, tvec)
        R, _ = cv2.Rodrigues(rvec)
        # Re-select the inliers with the refined pose.
        proj = (obj @ R.T + tvec.reshape(1, 3))
        z = proj[:, 2]
        uv = proj[:, :2] / np.maximum(z[:, None], 1e-9) * [self.K[0, 0], self.K[1, 1]] + self.K[:2, 2]
        err = np.linalg.norm(uv - img, axis=1)
        self._last_inliers = np.flatnonzero((err < cfg.pnp_threshold_px) & (z > 0))
        if len(self._last_inliers) < cfg.min_pnp_inliers:
            return None
        return _pose(R, tvec)

    # ------------------------------------------------------------------------------------------------------------
    # keyframes, triangulation, bundle adjustment

    def _needs_keyframe(self, pts, tid, pid, index) -> bool:
        cfg = self.config
        kf = self.keyframes[-1]
        seen = int(np.count_nonzero(pid >= 0))
        if seen < max(cfg.min_pnp_inliers * 3, cfg.keyframe_tracked_ratio * self._kf_seen_at_last):
            return True
        if index - kf.frame < cfg.keyframe_max_gap:
            return False
        uv_kf = np.array([o[-1][1] if o[-1][0] == kf.id else (np.nan, np.nan)
                          for o in (self._track_obs.get(int(t), [(-1, None)]) for t in tid)], dtype=np.float64)
        d = np.linalg.norm(uv_kf - pts, axis=1)
        d = d[np.isfinite(d)]
        return len(d) == 0 or float(np.median(d)) >= cfg.keyframe_min_flow_px

    def _make_keyframe(self, grey, index, cam_from_world) -> None:
        kf = _Keyframe(len(self.keyframes), index, len(self.segments) - 1, cam_from_world.copy())
        self.keyframes.append(kf)
        self.frames[-1] = _Frame(self.frames[-1].status, kf.id, np.eye(4))
        pts, tid, pid = self._pts, self._tid, self._pid
        # Observations at this keyframe.
        for k in range(len(tid)):
            uv = pts[k].astype(np.float64)
            self._track_obs.setdefault(int(tid[k]), []).append((kf.id, uv))
            if pid[k] >= 0:
                self._obs[int(pid[k])].append((kf.id, uv))
        pid = self._triangulate_new(kf, pts, tid, pid)
        self._kf_pids[kf.id] = pid[pid >= 0].copy()
        if kf.id % max(self.config.ba_every, 1) == 0:
            self._bundle_adjust(kf)
        pid = np.array([p if (p >= 0 and int(p) in self._xyz) else -1 for p in pid], dtype=np.int64)
        # Forget the observation histories of finished tracks, then top the corners up.
        pts, tid, pid = self._new_tracks(grey, pts, tid, pid)
        live = set(int(t) for t in tid)
        for t in [t for t in self._track_obs if t not in live]:
            del self._track_obs[t]
        for t_, uv in zip(tid, pts):
            if int(t_) not in self._track_obs:
                self._track_obs[int(t_)] = [(kf.id, uv.astype(np.float64))]
        self._commit(grey, pts, tid, pid)
        self._cam_from_world = kf.cam_from_world
        self._kf_seen_at_last = int(np.count_nonzero(pid >= 0))
        self._measure_scale(kf)

    def _triangulate(self, T0, T1, uv0, uv1):
        """Triangulate pairs; returns (world points, good mask, parallax angle in degrees)."""
        cfg = self.config
        P0, P1 = self.K @ T0[:3], self.K @ T1[:3]
        Xh = cv2.triangulatePoints(P0, P1, uv0.T.astype(np.float64), uv1.T.astype(np.float64))
        w = Xh[3]
        X = (Xh[:3] / np.where(np.abs(w) < 1e-12, 1e-12, w)).T
        good = np.ones(len(X), bool)
        for T, uv in ((T0, uv0), (T1, uv1)):
            Xc = X @ T[:3, :3].T + T[:3, 3]
            z = Xc[:, 2]
            proj = Xc[:, :2] / np.maximum(z[:, None], 1e-9) * [self.K[0, 0], self.K[1, 1]] + self.K[:2, 2]
            good &= (z > 0) & (np.linalg.norm(proj - uv, axis=1) < cfg.max_reprojection_px)
        c0, c1 = -T0[:3, :3].T @ T0[:3, 3], -T1[:3, :3].T @ T1[:3, 3]
        r0, r1 = X - c0, X - c1
        cosang = np.sum(r0 * r1, axis=1) / np.maximum(np.linalg.norm(r0, axis=1) * np.linalg.norm(r1, axis=1), 1e-12)
        angle = np.degrees(np.arccos(np.clip(cosang, -1, 1)))
        good &= angle >= cfg.min_triangulation_deg
        return X, good & np.all(np.isfinite(X), axis=1), angle

    def _triangulate_new(self, kf: _Keyframe, pts, tid, pid) -> np.ndarray:
        pid = pid.copy()
        by_first: dict[int, list[int]] = {}
        for k in np.flatnonzero(pid < 0):
            obs = self._track_obs.get(int(tid[k]))
            if obs and len(obs) >= 2 and obs[0][0] != kf.id:
                by_first.setdefault(obs[0][0], []).append(k)
        kf_by_id = {k.id: k for k in self.keyframes[-(self.config.ba_window + 6):]}
        for first, ks in by_first.items():
            kf0 = kf_by_id.get(first)
            if kf0 is None or kf0.segment != kf.segment:
                continue
            ks = np.array(ks)
            uv0 = np.array([self._track_obs[int(tid[k])][0][1] for k in ks])
            X, good, _ = self._triangulate(kf0.cam_from_world, kf.cam_from_world, uv0, pts[ks].astype(np.float64))
            for j in np.flatnonzero(good):
                k = ks[j]
                pid[k] = self._add_point(X[j], list(self._track_obs[int(tid[k])]), kf.id)
        return pid

    def _add_point(self, xyz, obs, ref_kf) -> int:
        p = self._next_pid
        self._next_pid += 1
        self._xyz[p] = np.asarray(xyz, dtype=np.float64)
        self._obs[p] = list(obs)
        self._ref_kf[p] = ref_kf
        return p

    def _bundle_adjust(self, kf: _Keyframe) -> None:
        cfg = self.config
        seg = self.segments[-1]
        seg_kfs = [k for k in self.keyframes[seg.first_keyframe:]]
        window = seg_kfs[-cfg.ba_window:]
        window_ids = {k.id for k in window}
        fixed_ids = {k.id for k in seg_kfs[:-cfg.ba_window][-cfg.ba_fixed:]}
        if not fixed_ids:  # segment start: hold the first two keyframes (the initialisation) constant
            fixed_ids = {seg_kfs[0].id, seg_kfs[1].id}
        variable = window_ids - fixed_ids
        if not variable:
            return
        kfs = {k.id: k for k in seg_kfs if k.id in window_ids | fixed_ids}
        pids = {int(p) for i in window_ids for p in self._kf_pids.get(i, ()) if int(p) in self._xyz}
        observations = {p: [o for o in self._obs[p] if o[0] in kfs] for p in pids}
        observations = {p: o for p, o in observations.items() if len(o) >= 2}
        if len(observations) < 20:
            return
        if cfg.ba_max_points and len(observations) > cfg.ba_max_points:
            # The adjustment's cost (building the problem in Python, solving it) grows with its points, and a few
            # hundred fix the poses about as well as all of them. Kept first: the points the new keyframe sees
            # (the newest pose and the points just triangulated need the adjustment most), then the longest
            # tracks; ties in random order.
            cand = np.fromiter(observations, dtype=np.int64, count=len(observations))
            obs = [observations[int(p)] for p in cand]
            n_obs = np.fromiter(map(len, obs), dtype=np.int64, count=len(cand))
            seen_now = np.fromiter((o[-1][0] == kf.id for o in obs), dtype=bool, count=len(cand))
            order = np.lexsort((self._ba_rng.random(len(cand)), -n_obs, ~seen_now))[:cfg.ba_max_points]
            observations = {int(p): observations[int(p)] for p in cand[order]}
        poses = {i: k.cam_from_world for i, k in kfs.items()}
        new_poses, new_points = bundle_adjust(self.K, (self._shape[1], self._shape[0]), poses, variable,
                                              observations, {p: self._xyz[p] for p in observations},
                                              iterations=cfg.ba_iterations)
        for i, T in new_poses.items():
            kfs[i].cam_from_world = T
        # Refresh the points; drop observations (and points) that stay far off after the adjustment (vectorised
        # over all observations of the problem).
        pids = list(new_points)
        X = np.array([new_points[p] for p in pids]).reshape(-1, 3)
        obs_lists = [self._obs[p] for p in pids]
        lens = np.fromiter(map(len, obs_lists), dtype=np.int64, count=len(pids))
        flat = [o for ol in obs_lists for o in ol]
        kfi = np.fromiter((o[0] for o in flat), dtype=np.int64, count=len(flat))
        uv = np.array([o[1] for o in flat]).reshape(-1, 2)
        row = np.repeat(np.arange(len(pids)), lens)
        offsets = np.concatenate([[0], np.cumsum(lens)])
        in_problem = np.isin(kfi, list(kfs))
        err = np.zeros(len(row))
        ids = kfi[in_problem]
        order = sorted(kfs)
        Rs = np.array([kfs[i].cam_from_world[:3, :3] for i in order])
        ts = np.array([kfs[i].cam_from_world[:3, 3] for i in order])
        pos = np.searchsorted(order, ids)
        Xc = np.einsum("nij,nj->ni", Rs[pos], X[row[in_problem]]) + ts[pos]
        z = Xc[:, 2]
        proj = Xc[:, :2] / np.maximum(z, 1e-9)[:, None] * [self.K[0, 0], self.K[1, 1]] + self.K[:2, 2]
        e = np.linalg.norm(proj - uv[in_problem], axis=1)
        e[z <= 0] = np.inf
        err[in_problem] = e
        keep = err < cfg.ba_outlier_px
        n_keep = np.bincount(row[keep], minlength=len(pids))
        err_sum = np.bincount(row[keep & in_problem], weights=err[keep & in_problem], minlength=len(pids))
        n_err = np.bincount(row[keep & in_problem], minlength=len(pids))
        all_kept = np.bincount(row[~keep], minlength=len(pids)) == 0
        for j, p in enumerate(pids):
            if n_keep[j] < 2 or n_err[j] == 0:
                self._delete_point(p)
                continue
            self._xyz[p] = X[j]
            if not all_kept[j]:
                k_sel = keep[offsets[j]:offsets[j + 1]]
                self._obs[p] = [o for o, k in zip(obs_lists[j], k_sel) if k]
            self._err[p] = float(err_sum[j] / n_err[j])

    def _delete_point(self, p: int) -> None:
        for d in (self._xyz, self._obs, self._ref_kf, self._err):
            d.pop(p, None)

    # ------------------------------------------------------------------------------------------------------------
    # scale and gravity

    def _measure_scale(self, kf: _Keyframe) -> None:
        cfg = self.config
        recent = {k.id for k in self.keyframes[-cfg.plane_keyframes:] if k.segment == kf.segment}
        pids = sorted({int(p) for i in recent for p in self._kf_pids.get(i, ()) if int(p) in self._xyz})
        if len(pids) >= 20:
            X = np.array([self._xyz[p] for p in pids])
            Xc = X @ kf.cam_from_world[:3, :3].T + kf.cam_from_world[:3, 3]
            fit = fit_road_plane(Xc, rng=self._rng)
            if fit is not None:
                kf.plane_normal = fit.normal
                self._scale.add(fit.height)
                log.debug("keyframe %d (frame %d): road plane %.3f VO units below, %d inliers", kf.id, kf.frame,
                          fit.height, fit.inliers)
        kf.scale = self._scale.scale

    # ------------------------------------------------------------------------------------------------------------
    # output

    @property
    def travelled_m(self) -> float:
        """Approximate metric distance travelled so far (steps before the first scale use the current scale)."""
        current = self._scale.scale or 1.0
        return float(sum(d * (s if s is not None else current) for d, s in self._steps))

    def _up_world(self, kf_world: dict) -> np.ndarray | None:
        """The mean road normal of the keyframes, in the world. Planes tilted more than ``up_max_tilt_deg`` from
        the camera's horizontal are left out: the car stands on the road, so a true road plane keeps nearly the
        camera's mounting attitude, while a wrong fit (a slope beside the road, a car's side) tilts. On the
        recorded-height twin of 08 the ground itself tilted 10-15 degrees under the camera over frames 90-250 (two
        passes of one road at two heights, levelled in the twins since session 15); the running mean of those
        planes put a streaming session's up 10 degrees off for its first windows and 2 for 40 more. All planes
        count where none is level enough."""
        fits = [(kf_world[k.id][:3, :3] @ k.plane_normal, -k.plane_normal[1]) for k in self.keyframes
                if k.plane_normal is not None and k.id in kf_world]
        if not fits:
            return None
        level = [u for u, cos_tilt in fits if cos_tilt >= np.cos(np.deg2rad(self.config.up_max_tilt_deg))]
        up = np.mean(level or [u for u, _ in fits], axis=0)
        return up / np.linalg.norm(up)

    def _metric_points(self, kf_world: dict, kf_scale: dict) -> MapPoints:
        """The map points in the metric world: each through its reference keyframe (VO units -> that keyframe's
        camera, times its scale, -> its metric world pose), one affine map per keyframe applied to all at once."""
        pids = [p for p in self._xyz if self._ref_kf[p] in kf_world]
        if not pids:
            return MapPoints.empty()
        row = {k.id: j for j, k in enumerate(self.keyframes)}
        affine = np.zeros((len(self.keyframes), 3, 4))   # s R_w R_c | s R_w t_c + t_w
        for k in self.keyframes:
            if k.id in kf_world:
                w, c, s = kf_world[k.id], k.cam_from_world, kf_scale[k.id]
                affine[row[k.id], :, :3] = s * w[:3, :3] @ c[:3, :3]
                affine[row[k.id], :, 3] = s * w[:3, :3] @ c[:3, 3] + w[:3, 3]
        ref = np.fromiter((row[self._ref_kf[p]] for p in pids), np.int64, len(pids))
        A = affine[ref]
        xyz = np.einsum("nij,nj->ni", A[:, :, :3], np.array([self._xyz[p] for p in pids])) + A[:, :, 3]
        nobs = np.fromiter((len(self._obs[p]) for p in pids), np.int64, len(pids))
        err = np.fromiter((self._err.get(p, np.nan) for p in pids), np.float64, len(pids))
        return MapPoints(xyz, nobs, err, ref)

    def result(self) -> VOResult:
        """The run so far, metric: keyframes chained with their smoothed scales."""
        n = len(self.frames)
        world_from_cam = np.full((n, 4, 4), np.nan)
        kf_world: dict[int, np.ndarray] = {}   # metric world_from_kf
        kf_scale: dict[int, float] = {}
        known = [k.scale for k in self.keyframes if k.scale is not None]
        fallback = known[0] if known else 1.0

        def frame_world(i: int) -> np.ndarray | None:
            """Frame ``i``'s metric world_from_cam: its keyframe's, times its scaled pose relative to it (None
            while that keyframe has no world pose)."""
            f = self.frames[i]
            if not f.status.has_pose or f.keyframe not in kf_world:
                return None
            rel = f.kf_from_cam.copy()
            rel[:3, 3] *= kf_scale[f.keyframe]
            return kf_world[f.keyframe] @ rel

        for si, seg in enumerate(self.segments):
            end = self.segments[si + 1].first_keyframe if si + 1 < len(self.segments) else len(self.keyframes)
            kfs = self.keyframes[seg.first_keyframe:end]
            seg_known = [k.scale for k in kfs if k.scale is not None]
            first_scale = seg_known[0] if seg_known else fallback
            # A new segment starts where the last one's last good frame was. That frame is seldom a keyframe, so
            # its pose comes from its keyframe's (placed by the segments before); the world origin only for the
            # first segment (or an anchor without a pose).
            anchor = frame_world(seg.anchor_frame) if seg.anchor_frame >= 0 else None
            base = anchor if anchor is not None and np.isfinite(anchor).all() else np.eye(4)
            prev = None
            for k in kfs:
                s = k.scale if k.scale is not None else first_scale
                if prev is None:  # a segment's world is its first keyframe's camera, placed at the anchor
                    kf_world[k.id] = base @ _inv(k.cam_from_world)
                else:
                    rel = prev.cam_from_world @ _inv(k.cam_from_world)  # prev_from_k
                    rel[:3, 3] *= s
                    kf_world[k.id] = kf_world[prev.id] @ rel
                kf_scale[k.id] = s
                prev = k
            for k in kfs:
                world_from_cam[k.frame] = kf_world[k.id]
        for i in range(n):
            pose = frame_world(i)
            if pose is not None:
                world_from_cam[i] = pose
        status = [f.status for f in self.frames]
        frame_segments = [-1] * n   # the segment of each frame's pose (-1: none)
        for i in range(n):
            if status[i].has_pose and not np.isfinite(world_from_cam[i]).all():
                status[i] = FrameStatus.LOST
            elif status[i].has_pose:
                frame_segments[i] = self.keyframes[self.frames[i].keyframe].segment

        points = self._metric_points(kf_world, kf_scale)

        up = self._up_world(kf_world)
        fps = self._timing["frames"] / self._timing["seconds"] if self._timing["seconds"] > 0 else None
        return VOResult(world_from_cam, status, points, np.array([k.frame for k in self.keyframes]), up_world=up,
                        scale=self._scale.scale, info={"config": self.config.to_dict(), "fps": fps,
                                                       "segments": len(self.segments),
                                                       "frame_segments": frame_segments})


def run_vo(frames, K: np.ndarray | None, config: VOConfig | None = None, progress=None) -> VOResult:
    """Run the VO over an iterable of frames (at least two) and return the metric result."""
    vo = VisualOdometry(K, config, progress)
    for image in frames:
        vo.track(image)
    if len(vo.frames) < 2:
        raise FrameError(f"the VO needs at least two frames, got {len(vo.frames)}")
    return vo.result()
