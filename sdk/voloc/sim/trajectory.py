"""Trajectories a synthetic world is laid along: a KITTI ground-truth pose file, or a procedural loop.

Frames (see DESIGN.md): the *map* frame is metric and z up; for a KITTI sequence it is the velodyne frame of
the first scan. KITTI pose files hold ``world_from_cam`` where the world is the first camera-0 frame; with
``Tr = cam_from_velo`` the velodyne poses in the map frame are ``map_from_velo = inv(Tr) @ pose @ Tr``.
"""

from __future__ import annotations

import operator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..checks import finite
from ..errors import DatasetError, SettingError

# Camera intrinsics and image sizes of the KITTI odometry sequences (P0 of each group's calib.txt).
_KITTI_CAMERAS = {
    "00-02": ((718.856, 607.1928, 185.2157), (1241, 376)),
    "03": ((721.5377, 609.5593, 172.854), (1242, 375)),
    "04-10": ((707.0912, 601.8873, 183.1104), (1226, 370)),
}
# Tr (cam0_from_velo) of sequence 04; used for every twin so that all twins share one rig.
KITTI_TR = np.array(
    [
        [-1.857739385241e-03, -9.999659513510e-01, -8.039975204516e-03, -4.784029760483e-03],
        [-6.481465826011e-03, 8.051860151134e-03, -9.999466081774e-01, -7.337429464231e-02],
        [9.999773098287e-01, -1.805528627661e-03, -6.496203536139e-03, -3.339968064433e-01],
        [0.0, 0.0, 0.0, 1.0],
    ]
)
VELODYNE_HEIGHT = 1.73  # metres above the road (KITTI setup); the camera sits 1.65 m above it


def check_seed(seed) -> int:
    """``seed`` as an int, or SettingError naming --seed: a world or loop is reproducible only from a whole number
    >= 0 (numpy's seeding refuses negative ones, and None would give a random, unrepeatable one)."""
    try:
        value = operator.index(seed)
    except TypeError:
        raise SettingError(f"--seed must be a whole number >= 0, got {seed!r}") from None
    if value < 0:
        raise SettingError(f"--seed must be a whole number >= 0, got {value}")
    return value


def kitti_camera(sequence: str) -> tuple[np.ndarray, tuple[int, int]]:
    """P0 (3x4) and image size (width, height) of a KITTI odometry sequence ('00'..'21')."""
    n = int(sequence)
    group = "00-02" if n <= 2 else "03" if n == 3 else "04-10"
    (f, cx, cy), size = _KITTI_CAMERAS[group]
    P0 = np.array([[f, 0, cx, 0], [0, f, cy, 0], [0, 0, 1, 0]], dtype=np.float64)
    return P0, size


@dataclass
class Trajectory:
    """A drive: one velodyne pose per frame in the map frame, plus the KITTI camera poses it corresponds to."""

    name: str
    map_from_velo: np.ndarray  # (N, 4, 4)
    cam_from_velo: np.ndarray  # Tr (4, 4)
    levelled_m: float = 0.0    # the largest height change ``level_revisits`` made (0: heights as recorded)

    @property
    def kitti_poses(self) -> np.ndarray:
        """KITTI pose-file poses: ``world_from_cam`` with the world = the first camera frame of the drive."""
        Tr, Tr_inv = self.cam_from_velo, np.linalg.inv(self.cam_from_velo)
        return Tr @ self.map_from_velo @ Tr_inv

    @property
    def positions(self) -> np.ndarray:
        return self.map_from_velo[:, :3, 3]

    @property
    def along_m(self) -> np.ndarray:
        """(N,) metres travelled to each frame from the first."""
        return np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(self.positions, axis=0), axis=1))]

    def __len__(self) -> int:
        return len(self.map_from_velo)


def from_kitti_poses(poses: np.ndarray, name: str, cam_from_velo: np.ndarray = KITTI_TR) -> Trajectory:
    """Wrap KITTI camera poses (N,4,4) as a trajectory of velodyne poses in the map frame."""
    Tr_inv = np.linalg.inv(cam_from_velo)
    return Trajectory(name, Tr_inv @ poses @ cam_from_velo, cam_from_velo.copy())


def kitti_twin_trajectory(pose_file: str | Path, name: str | None = None, level: bool = True) -> Trajectory:
    """The trajectory of a KITTI ground-truth pose file (e.g. ``poses/07.txt``), its revisits brought to one
    height (``level_revisits``) unless ``level`` is false."""
    from ..kitti import read_poses

    pose_file = Path(pose_file)
    if not pose_file.is_file():
        raise DatasetError("pose file not found", pose_file)
    poses = read_poses(pose_file)
    if not len(poses):
        raise DatasetError("pose file has no poses", pose_file)
    traj = from_kitti_poses(poses, name or pose_file.stem)
    return level_revisits(traj) if level else traj


REVISIT_RADIUS_M = 4.0      # two passes this close (xy) drive the same road ...
REVISIT_GAP_M = 60.0        # ... when they are this far apart along the drive
REVISIT_TOLERANCE_M = 0.25  # height disagreements up to this are left as recorded (07's loop: 0.12 m)
LEVEL_KNOT_M = 10.0         # the height correction is linear between knots this far apart along the drive


def revisit_pairs(traj: Trajectory, radius_m: float = REVISIT_RADIUS_M, gap_m: float = REVISIT_GAP_M) -> np.ndarray:
    """(P, 2) frame pairs of a drive that pass the same place (within ``radius_m`` in xy) on different visits
    (more than ``gap_m`` apart along the drive)."""
    from scipy.spatial import cKDTree

    p, along = traj.positions, traj.along_m
    pairs = cKDTree(p[:, :2]).query_pairs(radius_m, output_type="ndarray").reshape(-1, 2)
    return pairs[np.abs(along[pairs[:, 0]] - along[pairs[:, 1]]) > gap_m]


def revisit_conflicts(traj: Trajectory, pairs: np.ndarray) -> np.ndarray:
    """(P,) how much higher frame i of each revisit pair (i, j) is than the pass of frame j at i's place: j's
    height carried along its road's slope to the foot of i on j's heading (two frames 4 m apart on a 5% hill
    differ by 0.2 m without any disagreement)."""
    p, along = traj.positions, traj.along_m
    grid = np.arange(0.0, along[-1] + 1.0, 1.0)           # the height profile z(s) on a 1 m grid, its slope
    first = np.r_[True, np.diff(along) > 0]
    slope = np.interp(along, grid, np.gradient(np.interp(grid, along[first], p[first, 2]), grid))
    heading = traj.map_from_velo[:, :2, 0]
    heading = heading / np.maximum(np.linalg.norm(heading, axis=1, keepdims=True), 1e-12)
    i, j = pairs[:, 0], pairs[:, 1]
    ahead = np.einsum("ij,ij->i", p[i, :2] - p[j, :2], heading[j])
    return p[i, 2] - (p[j, 2] + slope[j] * ahead)


def level_revisits(traj: Trajectory, tolerance_m: float = REVISIT_TOLERANCE_M, smoothness: float = 10.0) -> Trajectory:
    """The drive with its heights made to agree where it passes the same place twice.

    A twin lays one road surface under the recorded heights, so where a KITTI ground truth returns to a road at
    another height (its z drifts: up to 6.4 m between the passes of 08, 4.6 on 02, 3.3 on 09, 0.6 on 05) the terrain
    under both passes is a blend, tilted up to 20 degrees across and 0.7-5 m under the sensor, where a camera's
    road plane then gives a wrong scale. This adds a height correction c(s), linear between knots every
    ``LEVEL_KNOT_M`` along the drive, that makes the passes agree in the least-squares sense, with its second
    differences held small (``smoothness``), and pitches each pose by the slope it adds (so the vehicle stays
    parallel to its road). A drive whose revisits agree within ``tolerance_m`` (or that has none) is returned as it is.
    """
    pairs = revisit_pairs(traj)
    if not len(pairs):
        return traj
    conflict = revisit_conflicts(traj, pairs)
    if np.abs(conflict).max() <= tolerance_m:
        return traj
    p, along = traj.positions, traj.along_m
    knots = np.arange(0.0, along[-1] + LEVEL_KNOT_M, LEVEL_KNOT_M)
    k = np.minimum((along // LEVEL_KNOT_M).astype(int), len(knots) - 2)
    w = (along - knots[k]) / LEVEL_KNOT_M
    A = np.zeros((len(p), len(knots)))
    A[np.arange(len(p)), k], A[np.arange(len(p)), k + 1] = 1.0 - w, w      # c = A @ v
    rows = [A[pairs[:, 0]] - A[pairs[:, 1]]]                                  # c_i - c_j = -conflict
    rhs = [-conflict]
    second = np.zeros((len(knots) - 2, len(knots)))
    idx = np.arange(len(knots) - 2)
    second[idx, idx], second[idx, idx + 1], second[idx, idx + 2] = 1.0, -2.0, 1.0
    rows += [smoothness * second, 1e-3 * np.eye(len(knots))]                 # smooth, and zero where free
    rhs += [np.zeros(len(second)), np.zeros(len(knots))]
    v, *_ = np.linalg.lstsq(np.concatenate(rows), np.concatenate(rhs), rcond=None)
    c = A @ v
    slope = A @ np.gradient(v, LEVEL_KNOT_M)   # dc/ds, central differences at the knots, linear between them
    out = traj.map_from_velo.copy()
    out[:, 2, 3] += c
    for i, pose in enumerate(out):
        forward = pose[:3, 0].copy()
        forward[2] = 0.0
        if np.linalg.norm(forward) < 1e-9:
            continue
        forward /= np.linalg.norm(forward)
        left = np.array([-forward[1], forward[0], 0.0])
        pitch, _ = cv2.Rodrigues(left * -np.arctan(slope[i]))               # nose up where c climbs
        pose[:3, :3] = pitch @ pose[:3, :3]
    return Trajectory(traj.name, out, traj.cam_from_velo.copy(), levelled_m=float(np.abs(c).max()))


def procedural_loop(seed: int, length_m: float = 600.0, laps: float = 1.3, step_m: float = 1.0) -> Trajectory:
    """A closed, wobbly road loop driven ``laps`` times, so its start is revisited.

    The loop is a smooth closed curve through random control points around a circle; the drive advances
    ``step_m`` metres per frame (10 m/s at KITTI's 10 Hz) with a gentle hill profile. Raises SettingError for a
    seed that is not a whole number >= 0, a length, laps or step that is not a finite number > 0, or a drive of
    fewer than 2 frames.
    """
    seed = check_seed(seed)
    for option, value in (("--length", length_m), ("--laps", laps), ("step_m", step_m)):
        if not (finite(value) and value > 0):
            raise SettingError(f"{option} must be a finite number > 0, got {value!r}")
    rng = np.random.default_rng(seed)
    radius = length_m / (2 * np.pi)
    n_ctrl = 9
    angles = np.linspace(0, 2 * np.pi, n_ctrl, endpoint=False) + rng.uniform(-0.15, 0.15, n_ctrl)
    radii = radius * rng.uniform(0.8, 1.2, n_ctrl)
    ctrl = np.stack([radii * np.cos(angles), radii * np.sin(angles)], 1)
    # Periodic Catmull-Rom spline, densely sampled, then resampled by arc length.
    dense = []
    for i in range(n_ctrl):
        p0, p1, p2, p3 = (ctrl[(i + k) % n_ctrl] for k in (-1, 0, 1, 2))
        t = np.linspace(0, 1, 200, endpoint=False)[:, None]
        dense.append(
            0.5 * ((2 * p1) + (-p0 + p2) * t + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t**2 + (-p0 + 3 * p1 - 3 * p2 + p3) * t**3)
        )
    dense = np.concatenate(dense)
    seg = np.linalg.norm(np.diff(dense, axis=0, append=dense[:1]), axis=1)
    s_dense = np.concatenate([[0], np.cumsum(seg)])
    loop_len = s_dense[-1]
    closed = np.concatenate([dense, dense[:1]])
    s = np.arange(0, laps * loop_len, step_m)
    if len(s) < 2:
        raise SettingError(f"a loop of --length {length_m:g} m driven --laps {laps:g} times is {laps * loop_len:.2f} "
                           f"m long: {len(s)} frame at {step_m:g} m per frame, and a drive needs at least 2")
    s_mod = s % loop_len
    xy = np.stack([np.interp(s_mod, s_dense, closed[:, k]) for k in range(2)], 1)
    # Hills as a function of the place on the loop, so a revisit is at the same height.
    phase = 2 * np.pi * s_mod / loop_len
    z = 1.5 * np.sin(phase * 2 + rng.uniform(0, 6.3)) + 0.8 * np.sin(phase * 3 + rng.uniform(0, 6.3))
    ahead = np.roll(xy, -1, axis=0)
    ahead[-1] = xy[-1] + (xy[-1] - xy[-2])
    yaw = np.arctan2(ahead[:, 1] - xy[:, 1], ahead[:, 0] - xy[:, 0])
    slope = np.gradient(z, step_m)
    pitch = -np.arctan(slope)  # nose up when climbing (rotation about the left-pointing y axis)
    poses = np.tile(np.eye(4), (len(s), 1, 1))
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    # R = Rz(yaw) @ Ry(pitch)
    poses[:, 0, 0], poses[:, 0, 1], poses[:, 0, 2] = cy * cp, -sy, cy * sp
    poses[:, 1, 0], poses[:, 1, 1], poses[:, 1, 2] = sy * cp, cy, sy * sp
    poses[:, 2, 0], poses[:, 2, 1], poses[:, 2, 2] = -sp, 0.0, cp
    poses[:, 0, 3], poses[:, 1, 3], poses[:, 2, 3] = xy[:, 0], xy[:, 1], z + VELODYNE_HEIGHT
    # Express in the frame of the first scan, as a KITTI map frame would be.
    poses = np.linalg.inv(poses[0]) @ poses
    return Trajectory(f"loop{seed}", poses, KITTI_TR.copy())
