"""What a visual-odometry run returns: a pose and a status per frame, the map points and the keyframes.

The same structure holds the output of our own tracker and of external VO systems imported from a TUM
trajectory plus a PLY cloud (:mod:`voloc.vo.io`), so their clouds can be compared on equal terms.

Frames: ``world`` is the VO's world frame, metric (scaled by the camera height) and otherwise the camera frame of
the first tracked frame (x right, y down, z forward), as KITTI's pose files are. ``up_world`` is the unit vector
opposite to gravity in that frame, from the road plane; ``gravity_from_world`` rotates it to z up.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np


class FrameStatus(enum.IntEnum):
    """Why a frame has (or lacks) a pose."""

    OK = 0                 # tracked: the pose is valid
    INITIALIZING = 1       # waiting for a two-view initialisation; no pose yet
    NOT_ENOUGH_MOTION = 2  # initialising, but the camera has not moved enough since the reference frame
    LOST = 3               # tracking failed on this frame (too few PnP inliers); relocalising
    BAD_IMAGE = 4          # black, featureless or blurred frame; skipped
    RELOCALIZED = 5        # pose recovered against the map after a loss (valid pose)

    @property
    def has_pose(self) -> bool:
        return self in (FrameStatus.OK, FrameStatus.RELOCALIZED)


@dataclass
class MapPoints:
    """Map points in the world frame: ``xyz`` (N, 3) metres, ``observations`` (N,) keyframes that see each,
    ``reprojection_error`` (N,) mean pixels (nan where unknown, e.g. imported clouds)."""

    xyz: np.ndarray
    observations: np.ndarray
    reprojection_error: np.ndarray
    # Keyframe (index into VOResult.keyframes) that created each point; -1 where unknown.
    reference_keyframe: np.ndarray | None = None

    def __post_init__(self):
        self.xyz = np.asarray(self.xyz, dtype=np.float64).reshape(-1, 3)
        n = len(self.xyz)
        self.observations = np.asarray(self.observations, dtype=np.int64).reshape(n)
        self.reprojection_error = np.asarray(self.reprojection_error, dtype=np.float64).reshape(n)
        if self.reference_keyframe is None:
            self.reference_keyframe = np.full(n, -1, dtype=np.int64)
        self.reference_keyframe = np.asarray(self.reference_keyframe, dtype=np.int64).reshape(n)

    def __len__(self) -> int:
        return len(self.xyz)

    @classmethod
    def empty(cls) -> "MapPoints":
        return cls(np.zeros((0, 3)), np.zeros(0), np.zeros(0))


@dataclass
class VOResult:
    """A VO run. ``world_from_cam`` (n, 4, 4), nan where ``status[i]`` has no pose; ``keyframes``: frame
    indices of the keyframes, ascending."""

    world_from_cam: np.ndarray
    status: list[FrameStatus]
    points: MapPoints
    keyframes: np.ndarray
    up_world: np.ndarray | None = None
    timestamps: np.ndarray | None = None
    scale: float | None = None  # metres per VO unit (last estimate); None where the scale is unknown
    info: dict = field(default_factory=dict)

    def __post_init__(self):
        self.world_from_cam = np.asarray(self.world_from_cam, dtype=np.float64).reshape(-1, 4, 4)
        self.status = [FrameStatus(s) for s in self.status]
        self.keyframes = np.asarray(self.keyframes, dtype=np.int64).reshape(-1)
        if len(self.status) != len(self.world_from_cam):
            raise ValueError(f"{len(self.status)} statuses for {len(self.world_from_cam)} poses")

    def __len__(self) -> int:
        return len(self.world_from_cam)

    @property
    def valid(self) -> np.ndarray:
        """(n,) bool: frames with a pose."""
        return np.array([s.has_pose for s in self.status], dtype=bool)

    @property
    def tracked_fraction(self) -> float:
        return float(self.valid.mean()) if len(self) else 0.0

    @property
    def frame_segments(self) -> np.ndarray | None:
        """(n,) int64: the VO segment (0, then 1, ... after each re-initialisation: a new, separately scaled VO
        frame) of each frame's pose, -1 where the frame has none. From ``info["frame_segments"]`` (our tracker
        writes it; its first n entries for a result cut to its first n frames); a run without it that calls
        itself one segment (``info["segments"]`` 1 or absent, as an imported trajectory) has every pose in
        segment 0; None where the run does not tell."""
        given = self.info.get("frame_segments")
        if given is None:
            if self.info.get("segments", 1) != 1:
                return None
            return np.where(self.valid, 0, -1).astype(np.int64)
        given = np.asarray(given, dtype=np.int64).reshape(-1)
        if len(given) < len(self):
            return None
        return np.where(self.valid, given[:len(self)], -1)

    @property
    def positions(self) -> np.ndarray:
        """(n, 3) camera centres in the world frame (nan where no pose)."""
        return self.world_from_cam[:, :3, 3]

    @property
    def gravity_from_world(self) -> np.ndarray:
        """3x3 rotation taking ``up_world`` to +z (identity where unknown): the gravity-aligned frame."""
        return rotation_to_z(self.up_world if self.up_world is not None else np.array([0.0, 0.0, 1.0]))


def rotation_to_z(up: np.ndarray) -> np.ndarray:
    """The smallest rotation taking the unit vector ``up`` to (0, 0, 1)."""
    up = np.asarray(up, dtype=np.float64)
    up = up / np.linalg.norm(up)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(up, z)
    s, c = np.linalg.norm(axis), float(np.dot(up, z))
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = axis / s
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * kx + (1 - c) * kx @ kx
