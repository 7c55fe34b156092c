"""Frame sources for the client: whatever an app has, as grey images plus the camera matrix when it is known.

``open_frames(source)`` accepts a list of arrays, a list of image paths, a folder of images, a video file or a
KITTI-layout sequence folder (``image_0/`` + ``calib.txt``, whose P0 gives the intrinsics). It returns
``(frames, K, name)``: a lazy iterator of grey uint8 images, the 3x3 K or None, and a name for logs. Images are
read one at a time, so a long drive never sits in memory.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from .errors import DatasetError, FrameError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm")


def _grey(image: np.ndarray, index: int) -> np.ndarray:
    import cv2

    image = np.asarray(image)
    if image.ndim == 3 and image.shape[2] in (3, 4):
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    if image.ndim != 2:
        raise FrameError(f"frame {index}: expected a grey or colour image, got shape {image.shape}", index)
    if image.dtype != np.uint8:
        if np.issubdtype(image.dtype, np.floating) and image.size and image.max() <= 1.0:
            image = image * 255.0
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


def open_frames(source) -> tuple[Iterable[np.ndarray], np.ndarray | None, str]:
    """``(frames, K, name)`` for any supported source (see the module docstring)."""
    if isinstance(source, (str, os.PathLike)):
        path = Path(source)
        if path.is_dir():
            if (path / "image_0").is_dir() and (path / "calib.txt").is_file():
                from .kitti import load_sequence

                seq = load_sequence(path)
                return (seq.image(i) for i in range(len(seq))), seq.calib.K, seq.name
            files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
            if not files:
                raise DatasetError("no images (png/jpg/...) and not a KITTI sequence (image_0/, calib.txt)", path)
            return (_read(f, i) for i, f in enumerate(files)), None, path.name
        if path.is_file() and path.suffix.lower() in VIDEO_SUFFIXES:
            return _video(path), None, path.name
        if path.is_file() and path.suffix.lower() in IMAGE_SUFFIXES:
            raise DatasetError("a single image cannot be localised; pass a folder, a video or a list of frames", path)
        raise DatasetError("no such folder or video file", path)
    items = list(source)
    if not items:
        raise FrameError("no frames given")
    if all(isinstance(x, (str, os.PathLike)) for x in items):
        return (_read(Path(f), i) for i, f in enumerate(items)), None, f"{len(items)} image files"
    return (_grey(f, i) for i, f in enumerate(items)), None, f"{len(items)} frames"
