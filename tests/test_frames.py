"""Frame sources of the client (voloc.frames): the order, the camera's part of a KITTI folder, pixel types,
lazy iterators."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from voloc.errors import DatasetError, FrameError
from voloc.frames import open_frames
from voloc.kitti import Calib, write_calib


def _image(value: int) -> np.ndarray:
    return np.full((8, 10), value, np.uint8)


def test_a_folder_of_images_goes_in_the_natural_order_of_the_names(tmp_path):
    for i in (1, 2, 10, 11, 3):   # ffmpeg's default %d.png: frame_10 sorts before frame_2 as text
        cv2.imwrite(str(tmp_path / f"frame_{i}.png"), _image(i))
    frames, K, name = open_frames(tmp_path)
    assert [int(f[0, 0]) for f in frames] == [1, 2, 3, 10, 11] and K is None and name == tmp_path.name


def test_a_kitti_folder_needs_only_its_images_and_calib(tmp_path):
    """Poses that do not cover the drive, a partial velodyne/ and no times.txt: localization reads none of them."""
    seq = tmp_path / "sequences" / "11"
    (seq / "image_0").mkdir(parents=True)
    for i in range(3):
        cv2.imwrite(str(seq / "image_0" / f"{i:06d}.png"), _image(10 * i))
    P0 = np.array([[700.0, 0, 600, 0], [0, 700.0, 180, 0], [0, 0, 1, 0]])
    write_calib(seq / "calib.txt", Calib({k: P0 for k in ("P0", "P1", "P2", "P3")}))
    (seq / "velodyne").mkdir()
    (seq / "velodyne" / "000000.bin").write_bytes(np.zeros(4, np.float32).tobytes())
    (tmp_path / "poses").mkdir()
    (tmp_path / "poses" / "11.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n")
    frames, K, name = open_frames(seq)
    assert [int(f[0, 0]) for f in frames] == [0, 10, 20] and name == "11"
    np.testing.assert_array_equal(K, P0[:, :3])
    for f in (seq / "image_0").iterdir():
        f.unlink()
    with pytest.raises(DatasetError, match="no frames in image_0"):
        open_frames(seq)


def test_wide_integer_frames_are_scaled_not_clipped():
    ramp = np.linspace(0, 65535, 80).astype(np.uint16).reshape(8, 10)
    (grey,) = open_frames([ramp])[0]
    np.testing.assert_array_equal(grey, (ramp >> 8).astype(np.uint8))
    (unit,) = open_frames([np.full((8, 10), 0.5)])[0]   # floats in [0, 1]
    assert unit.dtype == np.uint8 and int(unit[0, 0]) == 127


def test_float_frames_follow_the_vo_rule_and_odd_layouts_are_read():
    """One pixel at 1.2 in a [0, 1] frame took the whole frame for 0..255 (black); NaN gave a black frame with a
    RuntimeWarning; an (H, W, 1) frame was refused; the error said "frame 0: frame 0:"."""
    unit = np.full((8, 10), 0.5)
    unit[0, 0] = 1.2
    (grey,) = open_frames([unit])[0]
    assert int(grey[1, 1]) == 127 and int(grey[0, 0]) == 255
    (wide,) = open_frames([np.full((8, 10), 200.0)])[0]   # 0..255 floats, as documented
    assert int(wide[0, 0]) == 200
    (single,) = open_frames([np.full((8, 10, 1), 77, np.uint8)])[0]
    assert single.shape == (8, 10) and int(single[0, 0]) == 77
    bad = unit.copy()
    bad[3] = np.nan
    with pytest.raises(FrameError, match="^frame 1: float frame with NaN"):
        list(open_frames([unit, bad])[0])
    with pytest.raises(FrameError, match=r"^frame 0: expected a grey or colour image, got shape \(8, 10, 2\)$"):
        list(open_frames([np.zeros((8, 10, 2), np.uint8)])[0])


def test_an_iterator_of_frames_is_read_as_the_drive_goes():
    taken = []

    def camera():
        for i in range(5):
            taken.append(i)
            yield _image(i)

    frames, _, name = open_frames(camera())
    assert taken == [0] and name == "frames"   # only the first frame, to check there is one
    assert [int(f[0, 0]) for f in frames] == [0, 1, 2, 3, 4] and taken == [0, 1, 2, 3, 4]
    with pytest.raises(FrameError, match="no frames"):
        open_frames(iter([]))
    frames, _, name = open_frames(["a.png", np.zeros((8, 10))])
    assert name == "2 image files"
    with pytest.raises(DatasetError, match="frame 0"):   # read when its turn comes: a.png does not exist
        next(iter(frames))
