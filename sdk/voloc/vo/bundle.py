"""Windowed bundle adjustment with pycolmap: a small Reconstruction built in Python, solved with Ceres.

Only keyframes enter. The recent ``window`` keyframes are variable; older keyframes that see the same points
enter with constant poses, which fixes the gauge (and the scale) to the part of the map already settled. When
there are no older keyframes (start of a segment) the two oldest window keyframes are held constant instead.
"""

from __future__ import annotations

import numpy as np
import pycolmap


def bundle_adjust(K: np.ndarray, image_size: tuple[int, int], poses: dict[int, np.ndarray],
                  variable: set[int], observations: dict[int, list[tuple[int, np.ndarray]]],
                  points: dict[int, np.ndarray], *, iterations: int = 10, loss_scale_px: float = 1.5,
                  threads: int = 1) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray]]:
    """Refine keyframe poses and points.

    ``poses``: keyframe id -> 4x4 ``cam_from_world``; ``variable``: the ids whose pose may move (the others are
    constant); ``observations``: point id -> [(keyframe id, uv)]; ``points``: point id -> xyz. Returns the
    refined (poses of the variable keyframes, points). Only the points with at least two observations in
    keyframes of ``poses`` enter the adjustment and the returned points; the others are left out of both (not
    returned unchanged), so a caller that needs every point keeps its own copies of those.
    """
    width, height = image_size
    rec = pycolmap.Reconstruction()
    camera = pycolmap.Camera.create_from_model_name(1, "PINHOLE", float(K[0, 0]), int(width), int(height))
    camera.params = [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])]
    rec.add_camera_with_trivial_rig(camera)

    # Gather each keyframe's 2D observations in the order their points are listed.
    per_image: dict[int, list[np.ndarray]] = {kf: [] for kf in poses}
    point_elements: dict[int, list[tuple[int, int]]] = {}
    for pid, obs in observations.items():
        elements = []
        for kf, uv in obs:
            if kf in per_image:
                elements.append((kf, len(per_image[kf])))
                per_image[kf].append(uv)
        if len(elements) >= 2:  # fewer: not constrained, left out (and not returned)
            point_elements[pid] = elements
    image_id = {kf: i + 1 for i, kf in enumerate(sorted(poses))}
    for kf, cam_from_world in poses.items():
        uv = np.asarray(per_image[kf], dtype=np.float64).reshape(-1, 2)
        image = pycolmap.Image(name=str(kf), keypoints=uv, camera_id=1, image_id=image_id[kf])
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(np.asarray(cam_from_world)[:3, :]))

    colmap_point = {}
    for pid, elements in point_elements.items():
        track = pycolmap.Track()
        for kf, idx in elements:
            track.add_element(image_id[kf], idx)
        colmap_point[pid] = rec.add_point3D(np.asarray(points[pid], dtype=np.float64), track)

    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = False
    options.refine_principal_point = False
    options.refine_extra_params = False
    options.print_summary = False
    options.ceres.loss_function_type = pycolmap.LossFunctionType.HUBER
    options.ceres.loss_function_scale = float(loss_scale_px)
    options.ceres.solver_options.num_threads = int(threads)
    options.ceres.solver_options.max_num_iterations = int(iterations)
    config = pycolmap.BundleAdjustmentConfig()
    for kf in poses:
        config.add_image(image_id[kf])
        if kf not in variable:
            config.set_constant_rig_from_world_pose(image_id[kf])
    config.set_constant_cam_intrinsics(1)
    pycolmap.create_default_bundle_adjuster(options, config, rec).solve()

    new_poses = {}
    for kf in variable:
        m = np.eye(4)
        m[:3, :] = rec.image(image_id[kf]).cam_from_world().matrix()
        new_poses[kf] = m
    new_points = {pid: np.array(rec.points3D[cid].xyz) for pid, cid in colmap_point.items()}
    return new_poses, new_points
