"""Monocular visual odometry with metric scale from the camera height (the first half of the paper's GRM).

    from voloc.vo import run_vo
    result = run_vo((seq.image(i) for i in range(len(seq))), seq.calib.K)
    result.world_from_cam, result.status, result.points.xyz, result.keyframes

See :mod:`voloc.vo.tracker` for the frame loop, :mod:`voloc.vo.evaluate` for the metrics and
:mod:`voloc.vo.io` for importing other VO systems' outputs.
"""

from .result import FrameStatus, MapPoints, VOResult, rotation_to_z
from .tracker import PRESETS, VisualOdometry, VOConfig, config_from_preset, run_vo

__all__ = ["FrameStatus", "MapPoints", "VOResult", "VOConfig", "VisualOdometry", "PRESETS", "config_from_preset",
           "run_vo", "rotation_to_z"]
