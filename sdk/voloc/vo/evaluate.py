"""Trajectory metrics: Umeyama Sim(3) alignment, ATE, scale error, KITTI drift.

- ATE: RMSE of the camera positions after the least-squares Sim(3) alignment (Umeyama 1991) of the estimated
  positions onto the ground truth, over the frames that have a pose. ``ate_percent`` = ATE / ground-truth path
  length x 100.
- Scale error: ``|s - 1| x 100`` with ``s`` the scale of that alignment; our trajectory is metric already, so
  ``s`` is how far the camera-height scale is off.
- Drift: the KITTI odometry benchmark's translational error, with our own metric scale (no alignment other than
  the relative poses): for every start frame (step 10) and segment length 100, 200, ..., 800 m, the error of the
  relative pose over that distance divided by the distance, averaged; None when the run is shorter than 100 m.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

KITTI_SEGMENTS_M = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)


@dataclass
class Sim3:
    """``x_target = scale * R @ x_source + t``."""

    scale: float
    R: np.ndarray
    t: np.ndarray

    def apply(self, x: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(x) @ self.R.T + self.t

    def apply_pose(self, T: np.ndarray) -> np.ndarray:
        out = np.array(T, dtype=np.float64, copy=True)
        out[..., :3, :3] = self.R @ out[..., :3, :3]
        out[..., :3, 3] = self.apply(out[..., :3, 3])
        return out


def umeyama(source: np.ndarray, target: np.ndarray, with_scale: bool = True) -> Sim3:
    """Least-squares similarity (or rigid, ``with_scale=False``) transform taking ``source`` (N, 3) onto
    ``target`` (N, 3)."""
    x = np.asarray(source, dtype=np.float64).reshape(-1, 3)
    y = np.asarray(target, dtype=np.float64).reshape(-1, 3)
    if len(x) != len(y) or len(x) < 3:
        raise ValueError(f"need at least 3 corresponding points, got {len(x)} and {len(y)}")
    mx, my = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mx, y - my
    cov = yc.T @ xc / len(x)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    var_x = float(np.mean(np.sum(xc**2, axis=1)))
    s = float(np.trace(np.diag(D) @ S) / var_x) if with_scale and var_x > 0 else 1.0
    return Sim3(s, R, my - s * R @ mx)


def path_length(positions: np.ndarray) -> float:
    p = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1))) if len(p) > 1 else 0.0


def kitti_drift(est_world_from_cam: np.ndarray, gt_world_from_cam: np.ndarray,
                lengths: tuple[float, ...] = KITTI_SEGMENTS_M, step: int = 10) -> float | None:
    """Mean translational error (percent) over the KITTI segment lengths; None when no segment fits."""
    est = np.asarray(est_world_from_cam, dtype=np.float64)
    gt = np.asarray(gt_world_from_cam, dtype=np.float64)
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1))])
    errors = []
    for first in range(0, len(gt), step):
        for length in lengths:
            last = int(np.searchsorted(dist, dist[first] + length))
            if last >= len(gt):
                continue
            if not (np.isfinite(est[first]).all() and np.isfinite(est[last]).all()):
                continue
            gt_rel = np.linalg.inv(gt[first]) @ gt[last]
            est_rel = np.linalg.inv(est[first]) @ est[last]
            err = np.linalg.inv(est_rel) @ gt_rel
            errors.append(np.linalg.norm(err[:3, 3]) / length)
    return float(np.mean(errors) * 100.0) if errors else None


def evaluate_trajectory(est_world_from_cam: np.ndarray, gt_world_from_cam: np.ndarray,
                        valid: np.ndarray | None = None) -> dict:
    """The eval-vo figures for an estimated trajectory against the ground truth (both (n, 4, 4))."""
    est = np.asarray(est_world_from_cam, dtype=np.float64)
    gt = np.asarray(gt_world_from_cam, dtype=np.float64)
    if est.shape != gt.shape:
        raise ValueError(f"estimate {est.shape} and ground truth {gt.shape} differ in shape")
    ok = np.isfinite(est).all(axis=(1, 2))
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool)
    length = path_length(gt[:, :3, 3])
    out = {"frames": int(len(gt)), "tracked_fraction": float(ok.mean()) if len(ok) else 0.0,
           "path_length_m": length, "ate_rmse_m": None, "ate_percent": None, "scale_error_percent": None,
           "drift_percent": None}
    if ok.sum() >= 3:
        sim = umeyama(est[ok, :3, 3], gt[ok, :3, 3])
        residual = sim.apply(est[ok, :3, 3]) - gt[ok, :3, 3]
        ate = float(np.sqrt(np.mean(np.sum(residual**2, axis=1))))
        out.update(ate_rmse_m=ate, ate_percent=ate / length * 100.0 if length > 0 else None,
                   scale_error_percent=abs(sim.scale - 1.0) * 100.0, sim3_scale=sim.scale)
        est_masked = est.copy()
        est_masked[~ok] = np.nan
        out["drift_percent"] = kitti_drift(est_masked, gt)
    return out


def plot_trajectory(est_world_from_cam: np.ndarray, gt_world_from_cam: np.ndarray, path, title: str = "") -> None:
    """Top view (x-z, the KITTI ground plane) of the Sim(3)-aligned estimate and the ground truth, as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    est = np.asarray(est_world_from_cam)[:, :3, 3]
    gt = np.asarray(gt_world_from_cam)[:, :3, 3]
    ok = np.isfinite(est).all(axis=1)
    fig, ax = plt.subplots(figsize=(6, 6))
    ax.plot(gt[:, 0], gt[:, 2], "k-", label="ground truth")
    if ok.sum() >= 3:
        sim = umeyama(est[ok], gt[ok])
        aligned = sim.apply(est[ok])
        ax.plot(aligned[:, 0], aligned[:, 2], "r.-", ms=3, label=f"VO, Sim(3)-aligned (s={sim.scale:.3f})")
        ax.plot(est[ok, 0], est[ok, 2], "b--", lw=1, label="VO, own metric scale")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("z [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend()
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
