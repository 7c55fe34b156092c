"""Camera views of a sub-map: what our VO would triangulate of it, made from the map's own LiDAR points.

A query cloud and a LiDAR sub-map of the same place look different: the camera sees the facades and road ahead
of it, some 20k points after the refine, where the scanners filled the whole box with 250k. Describing, for each
sub-map, what a camera driving the map's route would see of it puts both sides of the search in the query's
domain (``voloc build-map --views``; off by default). Measured 2026-12-17 (session 17), our VO's queries of the
twins against their 80 m maps, Recall@1:

| database | 07 | 10 | 05 | 08 |
|---|---|---|---|---|
| Scan Context, raw sub-maps | 27.3 | 13.3 | 14.5 | 18.6 |
| Scan Context, camera views | 57.6 | 35.6 | 26.4 | 22.4 |
| the 2026-12-14 aggregator, sub-maps | 27.3 | 20.0 | 13.6 | 6.8 |
| the 2026-12-14 aggregator, camera views | 30.3 | 31.1 | 11.8 | 8.1 |

The handcrafted descriptor gains on every twin; the shipped aggregator, trained to match queries with
sub-maps, gains on the test twins and not on the validation twins (05, 08), so the default stays. Fine-tunes of
it against views: ``tools/export/README.md``, session 17 (``aggregator_data.py --kinds view``,
``train_aggregator.py --maps view``). For
reference, world-cast pseudo queries as the database (``tools/export/make_pseudo_queries.py``, which needs
the world a map server does not have) give Scan Context 81.8 on 07.

A view (:func:`view_cloud`) is made without any world model, from the sub-map's points alone:

1. virtual cameras every ``every_m`` along the map's route (the chords through the neighbouring key positions,
   ``route_cameras``), within ``half_window_m`` of travel of the key: the 40 m of a query window, facing the
   way the mapping drive went, level, ``camera_below_centre_m`` under the box centre (a query's box is centred
   4 m above its camera);
2. each camera projects the points (KITTI's camera 0) into z-buffers whose cell matches a point's footprint
   (``footprint`` x the 0.1 m voxel at its depth, in the smallest of the ``levels`` px cells at least that large,
   the largest beyond them), so that near surfaces hide what is
   behind them although the LiDAR left gaps between their points;
3. a jittered grid of rays (one per ``grid_px`` cell, as ``tools/export/make_pseudo_queries.py`` casts them)
   takes the nearest surface of each ray; points off the road are kept with probability ``keep_off_ground``
   (ORB finds no corners on some of them), and each moves along its ray by a depth error that grows with the
   square of the distance, as a short-baseline triangulation's does;
4. the points are cropped to the box and refined like a query cloud (``voloc.qpc.refine``).

The randomness is seeded by the sub-map, so a map's views and descriptors are reproducible. It is not small:
with four seeds the shipped aggregator's Recall@1 on 07 / 10 ranged over 30.3-42.4 / 28.9-35.6.

The footprint of half a voxel leaves gaps where a facade is seen at a grazing angle, and some of what lies
behind it shows through (a VO sees through gaps in trees and fences too). A whole voxel closes them, but
described no better on 07 / 10 (shipped aggregator, seeds 0 and 1: Recall@1 30.3-33.3 / 17.8-24.4 against
30.3-33.3 / 28.9-31.1 at half; Scan Context 48.5-51.5 / 35.6 against 54.5-57.6 / 33.3-35.6).

Direction matters: views facing the other way describe a query that drives the route backwards no better than
the sub-map itself does (07: 30.3 against 27.3), and keeping both directions in the database lets the reversed
views of wrong places crowd out the right ones (36.4 / 24.4).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from .checks import finite
from .errors import SettingError
from .qpc import QPCConfig, refine
from .route import MAX_LINK_M
from .sim.trajectory import kitti_camera

# The virtual camera of every view: KITTI's camera 0 of sequences 04-10 (the twins' cameras).
_P0, IMAGE_SIZE = kitti_camera("07")
CAMERA = (float(_P0[0, 0]), float(_P0[0, 2]), float(_P0[1, 2]))   # f, cx, cy
CAMERA_HEIGHT_M = 1.65   # above the road (KITTI's camera 0)


@dataclass(frozen=True)
class ViewConfig:
    """How the camera views of a sub-map are made (the module docstring's steps)."""

    half_window_m: float = 20.0
    every_m: float = 3.0
    camera_below_centre_m: float = QPCConfig.box_centre_above_camera_m
    grid_px: int = 34
    max_range_m: float = 40.0
    depth_noise: float = 0.004     # depth sigma / distance^2 (1/m)
    footprint: float = 0.5         # a point covers this x voxel_m at its depth ...
    voxel_m: float = 0.1
    levels: tuple[int, ...] = (4, 8, 16)   # ... in the z-buffer cell of these sizes (px) that covers it
    keep_off_ground: float = 0.8
    ground_band_m: float = 0.3     # points this close above the road count as road (always kept)
    seed: int = 0

    def __post_init__(self):
        def bad(name: str, rule: str):
            raise SettingError(f"ViewConfig.{name} must be {rule}, got {getattr(self, name)!r}")

        for name in ("half_window_m", "every_m", "footprint", "voxel_m"):
            if not finite(getattr(self, name)) or getattr(self, name) <= 0:
                bad(name, "a positive number")
        if not finite(self.max_range_m) or self.max_range_m <= 1:
            bad("max_range_m", "a number > 1 (metres)")
        for name in ("camera_below_centre_m", "ground_band_m"):   # NaN: no point would be kept
            if not finite(getattr(self, name)):
                bad(name, "a finite number (metres)")
        if not finite(self.depth_noise) or self.depth_noise < 0:
            bad("depth_noise", "a finite number >= 0 (0: exact depths)")
        if not finite(self.keep_off_ground) or not 0.0 <= self.keep_off_ground <= 1.0:
            bad("keep_off_ground", "in [0, 1]")
        for name, low in (("grid_px", 1), ("seed", 0)):
            value = getattr(self, name)
            if not finite(value) or int(value) != value or value < low:
                bad(name, f"an integer >= {low}")
        levels = tuple(self.levels) if isinstance(self.levels, (tuple, list)) else ()
        if (not levels or not all(finite(c) and int(c) == c and c >= 1 for c in levels)
                or list(levels) != sorted(levels)):
            bad("levels", "increasing whole cell sizes >= 1 px")

    def to_dict(self) -> dict:
        return {**asdict(self), "levels": list(self.levels)}


def drive_neighbours(sequences, frames, centres, max_link_m: float = MAX_LINK_M) -> list[tuple[int, int]]:
    """For each sub-map, the indices of the key positions before and after it on its drive (-1: none): the same
    sequence, the neighbours in frame order, at most ``max_link_m`` away (``voloc.route``'s rule)."""
    if not finite(max_link_m) or max_link_m <= 0:
        raise SettingError(f"drive_neighbours' max_link_m must be a positive number (metres), got {max_link_m!r}")
    centres = np.asarray(centres, np.float64).reshape(-1, 3)
    out = [(-1, -1)] * len(centres)
    by_sequence: dict[str, list[int]] = {}
    for i, s in enumerate(sequences):
        by_sequence.setdefault(str(s), []).append(i)
    for rows in by_sequence.values():
        rows.sort(key=lambda i: frames[i])

        def linked(i: int, r: int) -> int:   # row r of the drive, if it exists and is near enough to i
            ok = 0 <= r < len(rows) and np.linalg.norm(centres[rows[r], :2] - centres[i, :2]) <= max_link_m
            return rows[r] if ok else -1

        for j, i in enumerate(rows):
            out[i] = (linked(i, j - 1), linked(i, j + 1))
    return out


def route_cameras(centre, before=None, after=None, config: ViewConfig = ViewConfig()) -> tuple[np.ndarray, np.ndarray]:
    """Virtual camera positions (n, 3) and unit forward vectors (n, 3), map frame, for the key at box ``centre``
    with its drive's previous and next box centres (None: the drive starts or ends there): along the chords
    through them, every ``every_m`` within ``half_window_m`` of the key, facing the way the drive went. A key
    with no neighbour gets no camera."""
    centre = np.asarray(centre, np.float64)
    pts = [np.asarray(p, np.float64)[:2] for p in (before, centre, after) if p is not None]
    pts = np.array([p for i, p in enumerate(pts) if i == 0 or np.linalg.norm(p - pts[i - 1]) > 1e-6])
    if len(pts) < 2:
        return np.zeros((0, 3)), np.zeros((0, 3))
    seg = np.diff(pts, axis=0)
    length = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(length)])
    at_key = cum[int(np.argmin(np.linalg.norm(pts - centre[:2], axis=1)))]
    s = np.arange(max(at_key - config.half_window_m, 0.0), min(at_key + config.half_window_m, cum[-1]) + 1e-9,
                  config.every_m)
    i = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(length) - 1)
    forward = seg[i] / length[i, None]
    xy = pts[i] + forward * (s - cum[i])[:, None]
    z = np.full(len(xy), centre[2] - config.camera_below_centre_m)
    return np.column_stack([xy, z]), np.column_stack([forward, np.zeros(len(xy))])


def visible_points(points: np.ndarray, position: np.ndarray, forward: np.ndarray, config: ViewConfig,
                   rng: np.random.Generator) -> np.ndarray:
    """Indices into ``points`` (map frame) of the surfaces the rays of one level camera at ``position`` looking
    along ``forward`` hit (step 2-3 of the module docstring, before the ground rule and the depth noise)."""
    f, cx, cy = CAMERA
    width, height = IMAGE_SIZE
    right = np.array([forward[1], -forward[0], 0.0])
    cam = (points - position) @ np.stack([right, [0.0, 0.0, -1.0], forward]).T   # x right, y down, z ahead
    ahead = np.flatnonzero((cam[:, 2] > 1.0) & (cam[:, 2] < config.max_range_m))
    cam = cam[ahead]
    u, v = f * cam[:, 0] / cam[:, 2] + cx, f * cam[:, 1] / cam[:, 2] + cy
    inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    ahead, cam, u, v = ahead[inside], cam[inside], u[inside], v[inside]
    depth = np.linalg.norm(cam, axis=1)
    gu, gv = np.meshgrid(np.arange(0.0, width, config.grid_px), np.arange(0.0, height, config.grid_px))
    ru = np.minimum(gu.ravel() + rng.uniform(0, config.grid_px, gu.size), width - 1)
    rv = np.minimum(gv.ravel() + rng.uniform(0, config.grid_px, gv.size), height - 1)
    cover = config.footprint * f * config.voxel_m / depth
    level = np.minimum(np.searchsorted(np.asarray(config.levels), cover), len(config.levels) - 1)
    best_depth, best = np.full(ru.size, np.inf), np.full(ru.size, -1, np.int64)
    for li, cell_px in enumerate(config.levels):
        sel = np.flatnonzero(level == li)
        if len(sel) == 0:
            continue
        cols = int(np.ceil(width / cell_px))
        cell = (v[sel] // cell_px).astype(np.int64) * cols + (u[sel] // cell_px).astype(np.int64)
        order = np.lexsort((depth[sel], cell))                       # nearest first within each cell
        first = order[np.unique(cell[order], return_index=True)[1]]
        zdepth = np.full(int(np.ceil(height / cell_px)) * cols, np.inf)
        zindex = np.full(zdepth.size, -1, np.int64)
        zdepth[cell[first]], zindex[cell[first]] = depth[sel[first]], sel[first]
        ray_cell = (rv // cell_px).astype(np.int64) * cols + (ru // cell_px).astype(np.int64)
        nearer = zdepth[ray_cell] < best_depth
        best_depth[nearer], best[nearer] = zdepth[ray_cell][nearer], zindex[ray_cell][nearer]
    return ahead[best[best >= 0]]


def camera_view(points: np.ndarray, positions: np.ndarray, forwards: np.ndarray, config: ViewConfig,
                rng: np.random.Generator) -> np.ndarray:
    """VO-like points (map frame) of ``points`` seen from every camera (steps 2-3)."""
    out = []
    for position, forward in zip(positions, forwards):
        p = points[visible_points(points, position, forward, config, rng)]
        road = p[:, 2] < position[2] - CAMERA_HEIGHT_M + config.ground_band_m
        p = p[road | (rng.random(len(p)) < config.keep_off_ground)]
        ray = p - position
        t = np.linalg.norm(ray, axis=1)
        noisy = t + rng.normal(0.0, 1.0, len(t)) * config.depth_noise * t ** 2
        out.append(position + ray * (noisy / t)[:, None])
    return np.concatenate(out) if out else np.zeros((0, 3))


def view_cloud(points: np.ndarray, centre, before=None, after=None, config: ViewConfig = ViewConfig(),
               key: int = 0, qpc: QPCConfig = QPCConfig()) -> np.ndarray:
    """The camera view of one sub-map: ``points`` (N, 3) relative to its box ``centre`` (map frame), ``before``
    / ``after`` its drive's neighbouring box centres (:func:`drive_neighbours`; None where there is none), ``key``
    seeds the randomness (the sub-map's id). Returns the refined cloud (M, 3) float32 relative to the box
    centre, as a query's; empty for a sub-map with no neighbour (no route to look along)."""
    positions, forwards = route_cameras(centre, before, after, config)
    rng = np.random.default_rng([config.seed, int(key), 0xCA3])
    centre = np.asarray(centre, np.float64)
    raw = camera_view(np.asarray(points, np.float64) + centre, positions, forwards, config, rng) - centre
    half = np.asarray(qpc.box_m) / 2.0
    raw = raw[np.all(np.abs(raw) <= half, axis=1)]
    if len(raw) < qpc.min_points:
        return raw.astype(np.float32)
    refined, _ = refine(raw, qpc)
    return refined[np.all(np.abs(refined) <= half, axis=1)].astype(np.float32)
