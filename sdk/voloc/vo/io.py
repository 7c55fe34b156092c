"""External VO outputs as a :class:`VOResult`: a TUM trajectory plus a PLY point cloud.

ORB-SLAM3, DSO and VINS-Mono can all be made to write these, so their clouds can be compared with ours on equal
terms. TUM lines are ``timestamp tx ty tz qx qy qz qw`` (``world_from_cam``, Hamilton quaternion, scalar last);
``#`` starts a comment. PLY: ``ascii`` or ``binary_little_endian``/``binary_big_endian``, a ``vertex`` element
with ``x``, ``y``, ``z`` and optionally ``observations`` and ``reprojection_error`` (which our writer adds).

The writers exist for the round trip and for exporting our own runs to other tools.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..atomic import write_atomic
from ..errors import DatasetError
from .result import FrameStatus, MapPoints, VOResult

_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


# ----------------------------------------------------------------------------------------------------------------
# rotations


def quaternion_to_matrix(q_xyzw: np.ndarray) -> np.ndarray:
    x, y, z, w = np.asarray(q_xyzw, dtype=np.float64) / np.linalg.norm(q_xyzw)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w), w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    t = np.trace(R)
    if t > 0:
        s = 2.0 * np.sqrt(t + 1.0)
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
        q = [0.0, 0.0, 0.0, (R[k, j] - R[j, k]) / s]
        q[i] = 0.25 * s
        q[j] = (R[j, i] + R[i, j]) / s
        q[k] = (R[k, i] + R[i, k]) / s
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


# ----------------------------------------------------------------------------------------------------------------
# TUM


def read_tum(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """(timestamps (n,), world_from_cam (n, 4, 4))."""
    path = Path(path)
    try:
        lines = path.read_bytes().decode("utf-8").splitlines()
    except FileNotFoundError:
        raise DatasetError("file not found", path) from None
    except IsADirectoryError:
        raise DatasetError("is a folder, not a TUM trajectory file", path) from None
    except UnicodeDecodeError as exc:
        raise DatasetError(f"not UTF-8 text (byte {exc.start}): not a TUM trajectory file", path) from None
    stamps, poses = [], []
    for number, line in enumerate(lines, start=1):
        text = line.split("#", 1)[0].strip()
        if not text:
            continue
        fields = text.replace(",", " ").split()
        if len(fields) != 8:
            raise DatasetError(f"expected 8 numbers (t tx ty tz qx qy qz qw), found {len(fields)}", path, number)
        try:
            v = np.array([float(f) for f in fields])
        except ValueError:
            raise DatasetError(f"non-numeric value in {text[:60]!r}", path, number) from None
        if not np.all(np.isfinite(v)) or np.linalg.norm(v[4:]) < 1e-9:
            raise DatasetError("non-finite value or zero quaternion", path, number)
        T = np.eye(4)
        T[:3, :3] = quaternion_to_matrix(v[4:])
        T[:3, 3] = v[1:4]
        stamps.append(v[0])
        poses.append(T)
    return np.array(stamps, dtype=np.float64), np.array(poses, dtype=np.float64).reshape(-1, 4, 4)


def write_tum(path: str | os.PathLike, timestamps: np.ndarray, world_from_cam: np.ndarray) -> Path:
    """Write the poses that are finite; frames without a pose are left out, as TUM files do."""
    path = Path(path)
    rows = []
    for t, T in zip(np.asarray(timestamps, dtype=np.float64), np.asarray(world_from_cam, dtype=np.float64)):
        if not np.isfinite(T).all():
            continue
        q = matrix_to_quaternion(T[:3, :3])
        rows.append(" ".join(f"{v:.9f}" for v in [t, *T[:3, 3], *q]))
    text = "# timestamp tx ty tz qx qy qz qw (world_from_cam)\n" + "\n".join(rows) + "\n"
    write_atomic(path, [text.encode("utf-8")])
    return path


# ----------------------------------------------------------------------------------------------------------------
# PLY


def write_ply(path: str | os.PathLike, points: MapPoints, binary: bool = True) -> Path:
    """The points as a PLY file (binary little-endian or ascii), written atomically: a failed write keeps the old
    file."""
    path = Path(path)
    n = len(points)
    header = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0", f"element vertex {n}",
              "property double x", "property double y", "property double z", "property int observations",
              "property float reprojection_error", "end_header"]
    dtype = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("observations", "<i4"),
                      ("reprojection_error", "<f4")])
    data = np.empty(n, dtype=dtype)
    data["x"], data["y"], data["z"] = points.xyz.T
    data["observations"] = points.observations
    data["reprojection_error"] = points.reprojection_error
    parts = [("\n".join(header) + "\n").encode("ascii")]
    if binary:
        parts.append(data.tobytes())
    else:
        parts += [f"{r['x']:.9g} {r['y']:.9g} {r['z']:.9g} {r['observations']} {r['reprojection_error']:.6g}\n"
                  .encode("ascii") for r in data]
    write_atomic(path, parts)
    return path


def read_ply(path: str | os.PathLike) -> MapPoints:
    """The vertices of a PLY file; other elements (faces) after the vertices are ignored."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise DatasetError("file not found", path) from None
    except IsADirectoryError:
        raise DatasetError("is a folder, not a PLY file", path) from None
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise DatasetError("not a PLY file (no 'ply' magic or 'end_header')", path)
    newline = raw.find(b"\n", end)
    if newline < 0:
        raise DatasetError("no newline after 'end_header' (truncated header)", path)
    body_start = newline + 1
    header = raw[:end].decode("ascii", errors="replace").splitlines()
    fmt, elements, current = None, [], None
    for number, line in enumerate(header, start=1):
        f = line.split()
        if not f or f[0] in ("comment", "obj_info", "ply"):
            continue
        if f[0] == "format":
            if len(f) < 2:
                raise DatasetError("'format' line without a format", path, number)
            fmt = f[1]
        elif f[0] == "element":
            if len(f) != 3 or not f[2].isdigit():
                raise DatasetError(f"expected 'element NAME COUNT' with a whole-number count, got {line.strip()!r}",
                                   path, number)
            current = (f[1], int(f[2]), [])
            elements.append(current)
        elif f[0] == "property":
            if current is None:
                raise DatasetError("property before any element", path, number)
            if len(f) < (5 if f[1:2] == ["list"] else 3):
                raise DatasetError(f"incomplete property line {line.strip()!r}", path, number)
            if f[1] == "list":
                current[2].append((f[-1], None))
            else:
                if f[1] not in _PLY_TYPES:
                    raise DatasetError(f"unknown PLY property type {f[1]!r}", path, number)
                current[2].append((f[2], _PLY_TYPES[f[1]]))
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise DatasetError(f"unsupported PLY format {fmt!r}", path)
    if not elements or elements[0][0] != "vertex":
        raise DatasetError("the first PLY element must be 'vertex'", path)
    _, n, props = elements[0]
    if any(t is None for _, t in props):
        raise DatasetError("list properties on vertices are not supported", path)
    names = [p for p, _ in props]
    for axis in "xyz":
        if axis not in names:
            raise DatasetError(f"vertex has no {axis!r} property", path)
    if fmt == "ascii":
        lines = [line for line in raw[body_start:].decode("ascii", errors="replace").split("\n")[:n] if line.strip()]
        if len(lines) != n:
            raise DatasetError(f"{len(lines)} vertices for the declared {n}", path)
        rows = []
        for k, line in enumerate(lines):
            values = line.split()[:len(names)]
            if len(values) != len(names):
                raise DatasetError(f"vertex {k} has {len(values)} values for the {len(names)} properties", path)
            try:
                rows.append([float(v) for v in values])
            except ValueError:
                raise DatasetError(f"non-numeric value in vertex {k}: {line.strip()[:60]!r}", path) from None
        table = np.array(rows, dtype=np.float64).reshape(-1, len(names))
        col = {name: table[:, i] for i, name in enumerate(names)}
    else:
        order = "<" if fmt == "binary_little_endian" else ">"
        dtype = np.dtype([(name, order + t) for name, t in props])
        if len(raw) - body_start < n * dtype.itemsize:
            raise DatasetError(f"truncated: {n} vertices of {dtype.itemsize} bytes declared", path)
        data = np.frombuffer(raw, dtype=dtype, count=n, offset=body_start)
        col = {name: data[name].astype(np.float64) for name in names}
    xyz = np.stack([col["x"], col["y"], col["z"]], axis=1)
    obs = col.get("observations", np.zeros(n)).astype(np.int64)
    err = col.get("reprojection_error", np.full(n, np.nan))
    return MapPoints(xyz, obs, err)


# ----------------------------------------------------------------------------------------------------------------
# import / export of whole runs


def import_tum_ply(tum_path, ply_path=None, frame_timestamps: np.ndarray | None = None,
                   max_time_difference_s: float = 0.02) -> VOResult:
    """An external VO's run as a :class:`VOResult`.

    Without ``frame_timestamps`` every TUM line is a frame (all OK, all keyframes, as ORB-SLAM3's keyframe
    trajectory is). With them, each frame gets the TUM pose nearest in time within ``max_time_difference_s`` and
    LOST where there is none; keyframes are the frames that got a pose.
    """
    stamps, poses = read_tum(tum_path)
    points = read_ply(ply_path) if ply_path is not None else MapPoints.empty()
    if frame_timestamps is None:
        return VOResult(poses, [FrameStatus.OK] * len(poses), points, np.arange(len(poses)), timestamps=stamps,
                        info={"source": str(tum_path)})
    frame_timestamps = np.asarray(frame_timestamps, dtype=np.float64)
    world_from_cam = np.full((len(frame_timestamps), 4, 4), np.nan)
    status = [FrameStatus.LOST] * len(frame_timestamps)
    if len(stamps):
        order = np.argsort(stamps)
        s_sorted = stamps[order]
        j = np.clip(np.searchsorted(s_sorted, frame_timestamps), 1, max(len(s_sorted) - 1, 1))
        cand = np.stack([j - 1, np.minimum(j, len(s_sorted) - 1)], axis=1)
        diff = np.abs(s_sorted[cand] - frame_timestamps[:, None])
        best = cand[np.arange(len(cand)), np.argmin(diff, axis=1)]
        for i, b in enumerate(best):
            if abs(s_sorted[b] - frame_timestamps[i]) <= max_time_difference_s:
                world_from_cam[i] = poses[order[b]]
                status[i] = FrameStatus.OK
    keyframes = np.flatnonzero([s.has_pose for s in status])
    return VOResult(world_from_cam, status, points, keyframes, timestamps=frame_timestamps,
                    info={"source": str(tum_path)})


def export_tum_ply(result: VOResult, tum_path, ply_path, timestamps: np.ndarray | None = None) -> None:
    """Write a run as TUM + PLY (frames without a pose are left out of the TUM file)."""
    if timestamps is None:
        timestamps = result.timestamps if result.timestamps is not None else np.arange(len(result), dtype=float)
    write_tum(tum_path, timestamps, result.world_from_cam)
    write_ply(ply_path, result.points)


# ---------------------------------------------------------------------------------------------- whole runs (npz)


def save_result(path: str | os.PathLike, result: VOResult) -> Path:
    """Write a whole run (poses, statuses, points with their reference keyframes, keyframes, up vector) to one
    ``.npz``, atomically, so a long VO run can be reused without re-running it."""
    import io as _io
    import json

    buf = _io.BytesIO()
    np.savez_compressed(
        buf, world_from_cam=result.world_from_cam, status=np.array([int(s) for s in result.status], np.int8),
        xyz=result.points.xyz, observations=result.points.observations,
        reprojection_error=result.points.reprojection_error, reference_keyframe=result.points.reference_keyframe,
        keyframes=result.keyframes, up_world=np.full(3, np.nan) if result.up_world is None else result.up_world,
        timestamps=np.zeros(0) if result.timestamps is None else result.timestamps,
        scale=np.nan if result.scale is None else result.scale,
        info=np.array(json.dumps(result.info, default=str)))
    write_atomic(path, [buf.getvalue()])
    return Path(path)


def load_result(path: str | os.PathLike) -> VOResult:
    """Read a run written by :func:`save_result`."""
    import json

    try:
        with np.load(path, allow_pickle=False) as z:
            if not isinstance(z, np.lib.npyio.NpzFile):
                raise ValueError("a single array, not a saved run's .npz")
            up = z["up_world"]
            points = MapPoints(z["xyz"], z["observations"], z["reprojection_error"], z["reference_keyframe"])
            return VOResult(z["world_from_cam"], [FrameStatus(int(s)) for s in z["status"]], points, z["keyframes"],
                            up_world=None if np.isnan(up).any() else up,
                            timestamps=z["timestamps"] if len(z["timestamps"]) else None,
                            scale=None if np.isnan(z["scale"]) else float(z["scale"]),
                            info=json.loads(str(z["info"])))
    except (OSError, KeyError, ValueError, EOFError, AttributeError, TypeError) as exc:
        raise DatasetError(f"not a saved VO run: {exc or type(exc).__name__}", path) from exc
