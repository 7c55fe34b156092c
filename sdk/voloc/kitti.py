"""KITTI odometry I/O: poses, calibration, timestamps, Velodyne scans, images, and a sequence loader.

Layout (the odometry benchmark's)::

    root/sequences/XX/image_0/000000.png ...   left grey camera (camera 0)
    root/sequences/XX/velodyne/000000.bin ...  float32 x, y, z, reflectance in the velodyne frame
    root/sequences/XX/calib.txt                P0..P3 (3x4 projection matrices), Tr (velodyne -> camera 0)
    root/sequences/XX/times.txt                one timestamp (s) per frame
    root/poses/XX.txt                          one 3x4 row-major pose per frame

Frames, named as the transforms are (``a_from_b`` maps points in frame b to frame a), all 4x4 float64:

- ``cam0``: camera 0 of frame i (x right, y down, z forward).
- ``velo``: the Velodyne of frame i (x forward, y left, z up).
- ``world``: KITTI's pose frame, the camera 0 frame of the first frame. A pose file holds ``world_from_cam0``.
- ``map``: voloc's map frame for a KITTI sequence, the velodyne frame of the first scan (metric, z up).

``Tr`` in calib.txt is ``cam0_from_velo`` (the same for all frames), so
``world_from_velo = pose @ Tr`` and ``map_from_velo = inv(Tr) @ pose @ Tr``.

The readers raise :class:`voloc.errors.DatasetError` naming the file (and the 1-based line) on malformed input;
the writers replace their file atomically (temporary file in the same folder, then ``os.replace``).
"""

from __future__ import annotations

import logging
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .atomic import write_atomic
from .errors import DatasetError

log = logging.getLogger("voloc.kitti")

PathLike = str | os.PathLike

_PROJECTION_KEY = re.compile(r"P\d+")
_TR_ALIASES = ("Tr", "Tr_velo_to_cam")


# ----------------------------------------------------------------------------------------------------------------
# helpers


def _atomic_write(path: PathLike, data: str | bytes) -> Path:
    """Write text or bytes so that ``path`` is either the old file or the whole new one (parents created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, [data.encode("utf-8") if isinstance(data, str) else data])
    return path


def _read_text(path: PathLike) -> list[str]:
    try:
        return Path(path).read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        raise DatasetError("file not found", path) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"cannot read file ({exc})", path) from None


def _parse_numbers(text: str, path: PathLike, line: int, count: int | None = None) -> np.ndarray:
    """Parse whitespace-separated finite numbers; ``count`` if given is the exact number expected."""
    fields = text.split()
    if count is not None and len(fields) != count:
        raise DatasetError(f"expected {count} numbers, found {len(fields)}", path, line)
    try:
        values = np.array([float(v) for v in fields], dtype=np.float64)
    except ValueError:
        raise DatasetError(f"non-numeric value in {text.strip()[:60]!r}", path, line) from None
    if not np.all(np.isfinite(values)):
        raise DatasetError("non-finite value (nan or inf)", path, line)
    return values


def _rows(path: PathLike, count: int) -> np.ndarray:
    """Read a file of ``count`` numbers per line; trailing empty lines are tolerated, inner ones are not."""
    lines = _read_text(path)
    while lines and not lines[-1].strip():
        lines.pop()
    rows = [_parse_numbers(text, path, i + 1, count) for i, text in enumerate(lines)]
    return np.array(rows, dtype=np.float64).reshape(len(rows), count)


def _pad_3x4(m: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :] = m.reshape(3, 4)
    return out


def _fmt_row(values: np.ndarray) -> str:
    return " ".join(f"{v:.12e}" for v in np.asarray(values, dtype=np.float64).ravel())


# ----------------------------------------------------------------------------------------------------------------
# poses


def read_poses(path: PathLike) -> np.ndarray:
    """Read a KITTI pose file: (N, 4, 4) float64 ``world_from_cam0``, one 3x4 row-major matrix per line."""
    rows = _rows(path, 12)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :] = rows.reshape(-1, 3, 4)
    return poses


def write_poses(path: PathLike, poses: np.ndarray) -> Path:
    """Write (N, 4, 4) or (N, 3, 4) poses as KITTI does (top 3x4 rows, row-major, one pose per line)."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] not in ((4, 4), (3, 4)):
        raise ValueError(f"poses must be (N, 4, 4) or (N, 3, 4), got {poses.shape}")
    if not np.all(np.isfinite(poses)):
        raise ValueError("poses contain nan or inf")
    text = "".join(_fmt_row(p[:3, :]) + "\n" for p in poses)
    return _atomic_write(path, text)


# ----------------------------------------------------------------------------------------------------------------
# calibration


@dataclass
class Calib:
    """Calibration of one sequence.

    ``P``: 3x4 projection matrices by name (``'P0'`` .. ``'P3'``), each mapping homogeneous points in the
    rectified camera-0 frame to pixels of camera k. ``Tr``: 4x4 ``cam0_from_velo``, or None where calib.txt has
    no Tr (sequence 06 of the excerpt).
    """

    P: dict[str, np.ndarray]
    Tr: np.ndarray | None = None

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsics of camera 0 (the left 3x3 block of P0, whose translation column is zero)."""
        return np.array(self.P["P0"][:, :3], dtype=np.float64)


def read_calib(path: PathLike) -> Calib:
    """Read calib.txt (``key: 12 numbers`` per line). P0 is required; ``Tr_velo_to_cam`` is read as ``Tr``.

    Keys other than ``P<k>`` and ``Tr`` (e.g. ``R0_rect`` of the raw recordings) are ignored.
    """
    projections: dict[str, np.ndarray] = {}
    tr: np.ndarray | None = None
    for i, text in enumerate(_read_text(path)):
        if not text.strip():
            continue
        key, sep, values = text.partition(":")
        key = key.strip()
        if not sep or not key or " " in key:
            raise DatasetError(f"expected 'key: values', got {text.strip()[:60]!r}", path, i + 1)
        if _PROJECTION_KEY.fullmatch(key):
            projections[key] = _parse_numbers(values, path, i + 1, 12).reshape(3, 4)
        elif key in _TR_ALIASES:
            tr = _pad_3x4(_parse_numbers(values, path, i + 1, 12))
        else:
            log.debug("%s:%d: ignoring calibration key %r", path, i + 1, key)
    if "P0" not in projections:
        raise DatasetError("no P0 (camera 0 projection matrix)", path)
    return Calib(P=projections, Tr=tr)


def write_calib(path: PathLike, calib: Calib) -> Path:
    """Write calib.txt: the P matrices in key order, then ``Tr`` (3x4) if present."""
    lines = []
    for key in sorted(calib.P, key=lambda k: int(k[1:]) if _PROJECTION_KEY.fullmatch(k) else 1 << 30):
        matrix = np.asarray(calib.P[key], dtype=np.float64)
        if matrix.shape != (3, 4):
            raise ValueError(f"calib.P[{key!r}] must be 3x4, got {matrix.shape}")
        lines.append(f"{key}: {_fmt_row(matrix)}\n")
    if calib.Tr is not None:
        tr = np.asarray(calib.Tr, dtype=np.float64)
        if tr.shape not in ((4, 4), (3, 4)):
            raise ValueError(f"calib.Tr must be 4x4 or 3x4, got {tr.shape}")
        lines.append(f"Tr: {_fmt_row(tr[:3, :])}\n")
    text = "".join(lines)
    return _atomic_write(path, text)


# ----------------------------------------------------------------------------------------------------------------
# timestamps, scans, images


def read_times(path: PathLike) -> np.ndarray:
    """Read times.txt: (N,) float64 seconds, one per line."""
    return _rows(path, 1)[:, 0]


def write_times(path: PathLike, times: np.ndarray) -> Path:
    """Write times.txt, one timestamp (s) per line."""
    times = np.asarray(times, dtype=np.float64).ravel()
    if not np.all(np.isfinite(times)):
        raise ValueError(f"times contain nan or inf (first at index {int(np.flatnonzero(~np.isfinite(times))[0])})")
    text = "".join(f"{t:.12e}\n" for t in times)
    return _atomic_write(path, text)


def read_velodyne(path: PathLike) -> np.ndarray:
    """Read one Velodyne scan: (N, 4) float32 x, y, z (m, velodyne frame), reflectance."""
    path = Path(path)
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise DatasetError("file not found", path) from None
    if size % 16:
        raise DatasetError(f"size {size} B is not a multiple of 16 (4 float32 per point)", path)
    return np.fromfile(path, dtype="<f4").reshape(-1, 4)


def write_velodyne(path: PathLike, points: np.ndarray) -> Path:
    """Write one Velodyne scan, (N, 4) x, y, z, reflectance, as little-endian float32."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 4:
        raise ValueError(f"points must be (N, 4) x, y, z, reflectance, got {points.shape}")
    data = np.ascontiguousarray(points, dtype="<f4").tobytes()
    return _atomic_write(path, data)


def read_image(path: PathLike) -> np.ndarray:
    """Read an image as (H, W) uint8 grey."""
    if not Path(path).is_file():  # checked here so that OpenCV does not log its own warning
        raise DatasetError("image not found", path)
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise DatasetError("cannot read image (not an image or corrupted)", path)
    return image


# ----------------------------------------------------------------------------------------------------------------
# sequences


@dataclass
class KittiSequence:
    """One odometry sequence on disk. ``len(seq)`` frames, indexed from 0.

    ``poses``: (n, 4, 4) ``world_from_cam0`` (camera 0 of frame i in the camera-0 frame of frame 0), or None.
    ``times``: (n,) seconds, or None. ``velodyne_paths`` is empty where the sequence has no scans.
    """

    seq_dir: Path
    name: str
    image_paths: list[Path]
    velodyne_paths: list[Path]
    calib: Calib
    times: np.ndarray | None = None
    poses: np.ndarray | None = None
    _image_size: tuple[int, int] | None = field(default=None, init=False, repr=False, compare=False)

    def __len__(self) -> int:
        return len(self.image_paths) if self.image_paths else len(self.velodyne_paths)

    def image(self, i: int) -> np.ndarray:
        """Grey image of camera 0 at frame ``i``, (H, W) uint8."""
        if not self.image_paths:
            raise DatasetError("sequence has no images (image_0/)", self.seq_dir)
        return read_image(self.image_paths[i])

    def scan(self, i: int) -> np.ndarray:
        """Velodyne scan at frame ``i``, (N, 4) float32 in the velodyne frame of that frame."""
        if not self.velodyne_paths:
            raise DatasetError("sequence has no Velodyne scans (velodyne/)", self.seq_dir)
        return read_velodyne(self.velodyne_paths[i])

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) of camera 0, read from the first image."""
        if self._image_size is None:
            height, width = self.image(0).shape[:2]
            self._image_size = (int(width), int(height))
        return self._image_size

    @property
    def velo_poses(self) -> np.ndarray:
        """(n, 4, 4) ``world_from_velo`` = pose @ Tr: scan i into KITTI's world (first camera-0) frame."""
        return self._require_poses() @ self._require_tr()

    @property
    def map_from_velo(self) -> np.ndarray:
        """(n, 4, 4) ``map_from_velo`` = inv(Tr) @ pose @ Tr: scan i into the map frame (first scan's velodyne)."""
        tr = self._require_tr()
        return np.linalg.inv(tr) @ self._require_poses() @ tr

    def _require_poses(self) -> np.ndarray:
        if self.poses is None:
            raise DatasetError(f"sequence {self.name} has no poses (poses/{self.name}.txt)", self.seq_dir)
        return self.poses

    def _require_tr(self) -> np.ndarray:
        if self.calib.Tr is None:
            raise DatasetError("calibration has no Tr (velodyne -> camera 0)", self.seq_dir / "calib.txt")
        det = float(np.linalg.det(self.calib.Tr[:3, :3]))
        if abs(det) < 1e-6:   # checked where it is used (inverted for the map frame), not where a camera-only
            raise DatasetError(f"Tr (velodyne -> camera 0) is singular: its rotation part has determinant {det:.3g}, "
                               "a rotation's is 1", self.seq_dir / "calib.txt")   # run reads it
        return self.calib.Tr


def _frame_files(folder: Path, suffix: str) -> list[Path]:
    """The frame files of a folder, which must be named 000000<suffix>, 000001<suffix>, ... without gaps."""
    if not folder.is_dir():
        return []
    paths = sorted(folder.glob(f"*{suffix}"))
    for i, p in enumerate(paths):
        if p.name != f"{i:06d}{suffix}":
            raise DatasetError(f"frame files must be numbered from {0:06d}{suffix} without gaps; "
                               f"file {i} is {p.name}", folder)
    return paths


def _first_rows(values: np.ndarray, n: int, path: Path, what: str) -> np.ndarray:
    if len(values) < n:
        raise DatasetError(f"{len(values)} {what} for {n} frames", path)
    return values[:n]


def load_sequence(seq_dir: PathLike, poses: PathLike | None = None) -> KittiSequence:
    """Load a sequence folder ``.../sequences/XX``.

    The frame count n comes from ``image_0/*.png`` (or ``velodyne/*.bin`` where there are no images), never from
    the pose file, which may cover a longer drive: its first n poses are used. ``poses`` is a pose file path;
    by default ``seq_dir/../../poses/XX.txt`` where it exists, else the sequence has no poses. ``times.txt``
    is optional and is cut to n likewise.
    """
    seq_dir = Path(seq_dir)
    if not seq_dir.is_dir():
        raise DatasetError("sequence folder not found", seq_dir)
    name = seq_dir.name
    image_paths = _frame_files(seq_dir / "image_0", ".png")
    velodyne_paths = _frame_files(seq_dir / "velodyne", ".bin")
    if image_paths and velodyne_paths and len(image_paths) != len(velodyne_paths):
        raise DatasetError(f"{len(image_paths)} images in image_0/ but {len(velodyne_paths)} scans in velodyne/",
                           seq_dir)
    n = len(image_paths) or len(velodyne_paths)
    if n == 0:
        raise DatasetError("no frames (neither image_0/*.png nor velodyne/*.bin)", seq_dir)

    calib = read_calib(seq_dir / "calib.txt")

    times = None
    times_path = seq_dir / "times.txt"
    if times_path.exists():
        times = _first_rows(read_times(times_path), n, times_path, "timestamps")

    pose_path = Path(poses) if poses is not None else seq_dir.parent.parent / "poses" / f"{name}.txt"
    pose_array = None
    if poses is not None or pose_path.exists():
        pose_array = _first_rows(read_poses(pose_path), n, pose_path, "poses")

    log.debug("loaded sequence %s: %d frames, %d scans, poses=%s, times=%s", name, n, len(velodyne_paths),
              pose_array is not None, times is not None)
    return KittiSequence(seq_dir=seq_dir, name=name, image_paths=image_paths, velodyne_paths=velodyne_paths,
                         calib=calib, times=times, poses=pose_array)


def frame_paths(root: PathLike, name: str, i: int) -> tuple[Path, Path]:
    """(image path, velodyne path) of frame ``i`` of sequence ``name`` under ``root``, KITTI's 6-digit names."""
    seq_dir = Path(root) / "sequences" / name
    return seq_dir / "image_0" / f"{i:06d}.png", seq_dir / "velodyne" / f"{i:06d}.bin"


def write_sequence_meta(root: PathLike, name: str, calib: Calib, times: np.ndarray | None,
                        poses: np.ndarray | None) -> Path:
    """Write ``root/sequences/<name>/calib.txt``, ``times.txt`` and ``root/poses/<name>.txt``.

    ``times`` or ``poses`` may be None (not written). Also creates the empty ``image_0/`` and ``velodyne/``
    folders that :func:`frame_paths` points into. Returns the sequence folder.
    """
    seq_dir = Path(root) / "sequences" / name
    (seq_dir / "image_0").mkdir(parents=True, exist_ok=True)
    (seq_dir / "velodyne").mkdir(parents=True, exist_ok=True)
    write_calib(seq_dir / "calib.txt", calib)
    if times is not None:
        write_times(seq_dir / "times.txt", times)
    if poses is not None:
        write_poses(Path(root) / "poses" / f"{name}.txt", poses)
    return seq_dir
