"""Preview PNGs of a synthetic sequence: the world from above with the drive, one camera frame, one scan."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..errors import require
from .trajectory import kitti_camera
from .world import World

TOP_DOWN_RES = 0.5  # m per pixel


def top_down(world: World, renderer=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Height (m) and material index images of the world seen straight down, and the map xy of pixel (0, 0)."""
    from .render import Renderer

    renderer = renderer or Renderer(world, threads=1)
    lo = world.surface.origin
    h, w = world.surface.road.shape
    extent = np.array([w, h]) * world.surface.res
    nx, ny = (extent / TOP_DOWN_RES).astype(int)
    xs = lo[0] + (np.arange(nx) + 0.5) * TOP_DOWN_RES
    ys = lo[1] + (np.arange(ny) + 0.5) * TOP_DOWN_RES
    X, Y = np.meshgrid(xs, ys)
    top = float(world.triangles[..., 2].max()) + 10
    origins = np.stack([X.ravel(), Y.ravel(), np.full(X.size, top)], 1)
    dirs = np.broadcast_to(np.array([0, 0, -1.0], np.float32), origins.shape)
    t, prim = renderer.cast(origins, dirs)
    height = np.where(np.isfinite(t), top - t, np.nan).reshape(ny, nx)
    material = np.where(prim >= 0, world.material[np.maximum(prim, 0)], -1).reshape(ny, nx)
    return height, material, lo


def write_previews(world: World, spec, out_dir: Path, indices: list[int]) -> list[Path]:
    """``preview_map.png``, ``preview_camera.png`` and ``preview_lidar.png`` in ``out_dir``."""
    require("matplotlib", "sim")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .render import Renderer

    renderer = Renderer(world, threads=1)
    traj = spec.trajectory
    paths = []

    height, material, lo = top_down(world, renderer)
    ground = world.triangles[..., 2].min()
    fig, ax = plt.subplots(figsize=(10, 10 * height.shape[0] / max(height.shape[1], 1) + 0.5))
    extent = [lo[0], lo[0] + height.shape[1] * TOP_DOWN_RES, lo[1], lo[1] + height.shape[0] * TOP_DOWN_RES]
    ax.imshow(np.nan_to_num(height - ground), origin="lower", extent=extent, cmap="gray_r", vmin=0, vmax=30)
    road = world.surface.road[::5, ::5]
    ax.contour(np.linspace(extent[0], extent[1], road.shape[1]), np.linspace(extent[2], extent[3], road.shape[0]),
               road, levels=[128], colors="tab:orange", linewidths=0.5)
    pos = traj.positions
    ax.plot(pos[:, 0], pos[:, 1], color="tab:blue", lw=1, label="drive")
    sel = pos[indices]
    ax.plot(sel[:, 0], sel[:, 1], color="tab:red", lw=2, label=f"frames {indices[0]}-{indices[-1]}")
    ax.set_title(f"world {world.trajectory_name} seed {world.seed}: height above lowest ground (m), roads in orange")
    ax.set_xlabel("map x (m)")
    ax.set_ylabel("map y (m)")
    ax.legend(loc="upper right")
    ax.set_aspect("equal")
    fig.tight_layout()
    paths.append(out_dir / "preview_map.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    mid = indices[len(indices) // 2]
    P0, size = kitti_camera(spec.camera_sequence)
    image = renderer.camera(traj.map_from_velo[mid] @ np.linalg.inv(traj.cam_from_velo), P0[:, :3], size, mid)
    paths.append(out_dir / "preview_camera.png")
    cv2.imwrite(str(paths[-1]), image)

    scan = renderer.lidar(traj.map_from_velo[mid], mid)
    fig, ax = plt.subplots(figsize=(8, 8))
    r = np.linalg.norm(scan[:, :3], axis=1)
    near = r < 60
    sc = ax.scatter(scan[near, 0], scan[near, 1], c=scan[near, 2], s=0.2, cmap="viridis", vmin=-2, vmax=4)
    fig.colorbar(sc, ax=ax, label="z in the velodyne frame (m)")
    ax.set_aspect("equal")
    ax.set_title(f"LiDAR scan of frame {mid} from above ({len(scan)} points, {100 * (r > 40).mean():.1f}% beyond 40 m)")
    ax.set_xlabel("x forward (m)")
    ax.set_ylabel("y left (m)")
    fig.tight_layout()
    paths.append(out_dir / "preview_lidar.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths

