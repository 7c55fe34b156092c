"""Frame sources for the client: whatever an app has, as grey images plus the camera matrix when it is known.

``open_frames(source)`` accepts a list of arrays, a list of image paths, a folder of images, a video file or a
KITTI-layout sequence folder (``image_0/`` + ``calib.txt``, whose P0 gives the intrinsics; its poses,
``times.txt`` and ``velodyne/`` are not read). It returns ``(frames, K, name)``: a lazy iterator of grey uint8
images, the 3x3 K or None, and a name for logs. Images are read one at a time, and an iterator of frames is
consumed as the drive goes, so a long drive never sits in memory. A folder's images go in the natural order of
their names (``frame_2`` before ``frame_10``). Integer frames wider than 8 bits are scaled by their type's
range (uint16: ``>> 8``); floating ones whose values stay within [0, 1.5] hold grey levels in [0, 1] (as the VO
reads floats: scaled by 255, a little overshoot clipped), larger ones are taken for 0..255 and clipped; NaN or
inf is a ``FrameError`` naming the frame.
"""

from __future__ import annotations

import itertools
import os
import re
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from .errors import DatasetError, FrameError

# Float frames whose values stay up to this hold grey levels in [0, 1] (a little above 1, an interpolation's
# overshoot, is clipped); the VO's tracker reads them by the same rule.
FLOAT_UNIT_MAX = 1.5
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm")


def _grey(image: np.ndarray, index: int) -> np.ndarray:
    import cv2

    image = np.asarray(image)
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 3 and image.shape[2] in (3, 4):
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    if image.ndim != 2:
        raise FrameError(f"expected a grey or colour image, got shape {image.shape}", index)
    if image.dtype != np.uint8:
        if np.issubdtype(image.dtype, np.unsignedinteger) and image.dtype.itemsize > 1:   # 16-bit sensors
            image = image >> (8 * image.dtype.itemsize - 8)
        elif np.issubdtype(image.dtype, np.signedinteger) and image.dtype.itemsize > 1:
            image = image.astype(np.float64) * (255.0 / np.iinfo(image.dtype).max)
        elif np.issubdtype(image.dtype, np.floating):
            if not np.isfinite(image).all():
                raise FrameError("float frame with NaN or inf values", index)
            if image.size and image.max() <= FLOAT_UNIT_MAX:   # grey levels in [0, 1]: one bright pixel at 1.2
                image = image * 255.0                            # no longer turns the frame black
        image = np.clip(image, 0, 255).astype(np.uint8)
    return image


def _read(path: Path, index: int) -> np.ndarray:
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise DatasetError(f"frame {index}: not a readable image", path)
    return image


def _video(path: Path) -> Iterator[np.ndarray]:
    import cv2

    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise DatasetError("cannot open the video (codec or file)", path)
    try:
        i = 0
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            yield _grey(frame, i)
            i += 1
    finally:
        cap.release()


def _paths(items) -> Iterator[np.ndarray]:
    for i, f in enumerate(items):
        if not isinstance(f, (str, os.PathLike)):
            raise FrameError(f"a list of image paths holds a {type(f).__name__}", i)
        yield _read(Path(f), i)


def natural_key(name: str) -> list:
    """Sort key that orders the digit runs of a name by value: ``frame_2`` before ``frame_10``."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def open_frames(source) -> tuple[Iterable[np.ndarray], np.ndarray | None, str]:
    """``(frames, K, name)`` for any supported source (see the module docstring)."""
    if isinstance(source, (str, os.PathLike)):
        path = Path(source)
        if path.is_dir():
            if (path / "image_0").is_dir() and (path / "calib.txt").is_file():   # the camera's part only
                from .kitti import _frame_files, read_calib, read_image

                K = read_calib(path / "calib.txt").K
                files = _frame_files(path / "image_0", ".png")
                if not files:
                    raise DatasetError("no frames in image_0/ (000000.png, 000001.png, ...)", path)
                return (read_image(f) for f in files), K, path.name
            files = sorted((p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES),
                           key=lambda p: natural_key(p.name))
            if not files:
                raise DatasetError("no images (png/jpg/...) and not a KITTI sequence (image_0/, calib.txt)", path)
            return (_read(f, i) for i, f in enumerate(files)), None, path.name
        if path.is_file() and path.suffix.lower() in VIDEO_SUFFIXES:
            return _video(path), None, path.name
        if path.is_file() and path.suffix.lower() in IMAGE_SUFFIXES:
            raise DatasetError("a single image cannot be localised; pass a folder, a video or a list of frames", path)
        raise DatasetError("no such folder or video file", path)
    items = iter(source)   # consumed lazily: a camera feed or a decoder's generator is never held whole
    first = next(items, None)
    if first is None:
        raise FrameError("no frames given")
    items = itertools.chain([first], items)
    count = f"{len(source)} " if hasattr(source, "__len__") else ""
    if isinstance(first, (str, os.PathLike)):
        return _paths(items), None, f"{count}image files"
    return (_grey(f, i) for i, f in enumerate(items)), None, f"{count}frames"
