"""A static synthetic city laid along a trajectory: roads, sidewalks, buildings, vegetation, street furniture.

The world is a pure function of ``(seed, trajectory)``. Everything about a *place* (road width, sidewalk
width, the kind of district) is a smooth function of its map coordinates, and objects are placed once along
the road with an occupancy raster, so a place driven past twice shows the same objects.

Geometry is a triangle soup for the ray caster; each triangle carries a material, an object index (into a
table of per-object parameters such as window spacing) and an affine (u, v) surface parametrisation in metres
so textures stay fixed in the world. The road surface is described by 0.1 m rasters (road, sidewalk, marking)
that the shader samples at the hit point.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import cv2
import numpy as np

from ..errors import DatasetError
from .trajectory import VELODYNE_HEIGHT, Trajectory, check_seed

log = logging.getLogger("voloc.sim")

# Materials (triangle attribute).
GROUND, CURB, FACADE, ROOF, WALL, FENCE, FOLIAGE, BARK, POLE, SIGN, CAR, GLASS = range(12)
MATERIAL_NAMES = ["ground", "curb", "facade", "roof", "wall", "fence", "foliage", "bark", "pole", "sign", "car", "glass"]

RASTER_RES = 0.1  # m per cell of the road-surface rasters
GROUND_STEP = 1.5  # m between vertices of the ground mesh
MARGIN = 130.0  # m of world around the trajectory (LiDAR range is 120 m)
MIN_ROAD_M = 120.0  # a shorter drive's road is extended beyond both of its ends to this length
N_PARAMS = 8


@dataclass
class SurfaceRasters:
    """Road-surface masks over the world's bounding box (uint8, 255 = fully inside)."""

    origin: np.ndarray  # (2,) map xy of cell (0, 0)'s corner
    res: float
    walk: np.ndarray  # road + sidewalk
    road: np.ndarray
    mark: np.ndarray  # painted markings

    def __post_init__(self):
        # One interleaved (H, W, 3) raster, so a lookup gathers all three masks at once; the named
        # attributes become views into it.
        self.packed = np.ascontiguousarray(np.stack([self.road, self.walk, self.mark], -1))
        self.road, self.walk, self.mark = self.packed[..., 0], self.packed[..., 1], self.packed[..., 2]

    def sample(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Bilinear road, sidewalk-only and marking weights in [0, 1] at map points (M, 2)."""
        g = (xy - self.origin) * (1.0 / self.res) - 0.5
        h, w = self.road.shape
        if max(h, w) < 32000:  # cv2.remap's limit; it interpolates all three masks in one C++ pass
            from .textures import remap_points

            m = remap_points(self.packed, g[:, 0].astype(np.float32), g[:, 1].astype(np.float32))
            m *= np.float32(1 / 255.0)
            road = m[:, 0]
            return road, np.clip(m[:, 1] - road, 0, 1), m[:, 2]
        x = np.clip(g[:, 0], 0, w - 1.001)
        y = np.clip(g[:, 1], 0, h - 1.001)
        x0 = x.astype(np.int64)
        y0 = y.astype(np.int64)
        fx = (x - x0).astype(np.float32)[:, None]
        fy = (y - y0).astype(np.float32)[:, None]
        flat = self.packed.reshape(-1, 3)
        i00 = y0 * w + x0
        a00, a01 = flat[i00].astype(np.float32), flat[i00 + 1].astype(np.float32)
        a10, a11 = flat[i00 + w].astype(np.float32), flat[i00 + w + 1].astype(np.float32)
        top = a00 + (a01 - a00) * fx
        bottom = a10 + (a11 - a10) * fx
        m = (top + (bottom - top) * fy) * np.float32(1 / 255.0)
        road = m[:, 0]
        return road, np.clip(m[:, 1] - road, 0, 1), m[:, 2]


@dataclass
class Centerline:
    """The road centre sampled every metre along the drive, with per-place road properties."""

    xy: np.ndarray  # (K, 2)
    z: np.ndarray  # (K,) road surface height
    tangent: np.ndarray  # (K, 2) unit
    s: np.ndarray  # (K,) arc length
    width: np.ndarray  # (K,) road width 7-12 m
    walk: np.ndarray  # (K,) sidewalk width
    zone: np.ndarray  # (K,) 0 = green/open ... 1 = dense city

    @property
    def left(self) -> np.ndarray:
        return np.stack([-self.tangent[:, 1], self.tangent[:, 0]], 1)


@dataclass
class World:
    seed: int
    trajectory_name: str
    triangles: np.ndarray  # (T, 3, 3) float32
    material: np.ndarray  # (T,) uint8
    obj: np.ndarray  # (T,) int32
    uv: np.ndarray  # (T, 2, 4) float32: u = uv[0,:3].p + uv[0,3]
    params: np.ndarray  # (O, N_PARAMS) float32 per-object parameters
    object_kind: np.ndarray  # (O,) str: "building", "tree", "car", ...
    surface: SurfaceRasters
    centerline: Centerline
    sun: np.ndarray  # (3,) unit vector towards the sun
    counts: dict = field(default_factory=dict)

    def __post_init__(self):
        # Normals from the winding order; the shader flips them to face the viewer.
        e1 = self.triangles[:, 1] - self.triangles[:, 0]
        e2 = self.triangles[:, 2] - self.triangles[:, 0]
        n = np.cross(e1, e2)
        self.normals = (n / (np.linalg.norm(n, axis=1, keepdims=True) + 1e-12)).astype(np.float32)
        self.uv_u = np.ascontiguousarray(self.uv[:, 0])
        self.uv_v = np.ascontiguousarray(self.uv[:, 1])


# --------------------------------------------------------------------------------------------------------
# Place-based smooth fields: the same map point always gets the same value.


def _place_field(rng: np.random.Generator, scale_m: float, n_waves: int = 5):
    dirs = rng.uniform(0, 2 * np.pi, n_waves)
    freqs = rng.uniform(0.6, 1.4, n_waves) * 2 * np.pi / scale_m
    phases = rng.uniform(0, 2 * np.pi, n_waves)
    k = np.stack([np.cos(dirs), np.sin(dirs)], 1) * freqs[:, None]

    def f(xy: np.ndarray) -> np.ndarray:
        v = np.sin(xy @ k.T + phases).sum(1) / np.sqrt(n_waves / 2)
        return 0.5 + 0.5 * np.tanh(v)  # in (0, 1), roughly uniform

    return f


def _centerline(traj: Trajectory, rng: np.random.Generator) -> Centerline:
    p = traj.positions
    step = np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1)
    s = np.concatenate([[0], np.cumsum(step)])
    keep = np.concatenate([[True], np.diff(s) > 1e-6])
    p, s = p[keep], s[keep]
    if len(p) < 2 or s[-1] < 5:
        # A parked or very short drive: lay a straight road along the vehicle's heading.
        heading = traj.map_from_velo[0, :3, 0]
        p0 = traj.positions[0]
        p = np.stack([p0 + heading * d for d in (-60.0, 60.0)])
        s = np.array([0.0, 120.0])
    elif s[-1] < MIN_ROAD_M:
        # A short drive: extend its road straight (and level) beyond both ends, along the direction of the
        # drive over its first and last 5 m, so that the world around it has room for frontage.
        extra = (MIN_ROAD_M - s[-1]) / 2
        ends = []
        for end, inner, sign in ((p[0], 5.0, -1.0), (p[-1], s[-1] - 5.0, 1.0)):
            out = end[:2] - np.array([np.interp(inner, s, p[:, k]) for k in range(2)])
            if np.linalg.norm(out) < 1.0:  # the drive curls up: follow the vehicle's heading at that end
                out = sign * traj.map_from_velo[0 if sign < 0 else -1, :2, 0]
            out = out / (np.linalg.norm(out) + 1e-12)
            ends.append(np.array([*(end[:2] + out * extra), end[2]]))
        p = np.concatenate([ends[0][None], p, ends[1][None]])
        s = np.concatenate([[0.0], s + extra, [s[-1] + 2 * extra]])
    s_new = np.arange(0, s[-1] + 1e-9, 1.0)
    xyz = np.stack([np.interp(s_new, s, p[:, k]) for k in range(3)], 1)
    tangent = np.gradient(xyz[:, :2], axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True) + 1e-12
    # Smooth the tangent so kinks of the recorded path do not twist the road.
    kernel = np.ones(9) / 9
    tangent = np.stack([np.convolve(np.pad(tangent[:, k], 4, mode="edge"), kernel, "valid") for k in range(2)], 1)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True) + 1e-12
    width_f, walk_f, zone_f = (_place_field(rng, sc) for sc in (220.0, 160.0, 400.0))
    width = 7.0 + 5.0 * width_f(xyz[:, :2])
    left = np.stack([-tangent[:, 1], tangent[:, 0]], 1)
    # The car keeps to the right lane: the road centre lies half a lane to its left.
    centre = xyz[:, :2] + left * 1.75
    return Centerline(
        xy=centre,
        z=xyz[:, 2] - VELODYNE_HEIGHT,
        tangent=tangent,
        s=s_new,
        width=width,
        walk=1.5 + 2.5 * walk_f(centre),
        zone=zone_f(centre),
    )


# --------------------------------------------------------------------------------------------------------
# Mesh assembly


class _Mesh:
    def __init__(self):
        self.tris, self.mat, self.obj, self.uv = [], [], [], []
        self.params = [np.zeros(N_PARAMS, np.float32)]  # object 0: no parameters
        self.kinds = ["ground"]

    def new_object(self, params=(), kind: str = "") -> int:
        p = np.zeros(N_PARAMS, np.float32)
        p[: len(params)] = params
        self.params.append(p)
        self.kinds.append(kind)
        return len(self.params) - 1

    def add(self, tris: np.ndarray, material: int, obj: int, u_axis, u_off, v_axis, v_off):
        n = len(tris)
        self.tris.append(np.asarray(tris, np.float32))
        self.mat.append(np.full(n, material, np.uint8))
        self.obj.append(np.full(n, obj, np.int32))
        uv = np.zeros((n, 2, 4), np.float32)
        uv[:, 0, :3], uv[:, 0, 3], uv[:, 1, :3], uv[:, 1, 3] = u_axis, u_off, v_axis, v_off
        self.uv.append(uv)

    def quad(self, a, b, c, d, material, obj, u_axis, u_off, v_axis, v_off):
        """Quad a-b-c-d (counter-clockwise seen from outside)."""
        self.add(np.array([[a, b, c], [a, c, d]]), material, obj, u_axis, u_off, v_axis, v_off)

    def box(self, centre_xy, yaw, width, depth, z0, height, material, obj, top_material=None, faces_uv_origin=True):
        """Oriented box: ``width`` along the yaw direction, ``depth`` across it, from z0 up ``height``."""
        t = np.array([np.cos(yaw), np.sin(yaw)])
        n = np.array([-t[1], t[0]])
        c = np.asarray(centre_xy, float)
        corners = [c - t * width / 2 - n * depth / 2, c + t * width / 2 - n * depth / 2,
                   c + t * width / 2 + n * depth / 2, c - t * width / 2 + n * depth / 2]
        z1 = z0 + height
        for i in range(4):
            a2, b2 = corners[i], corners[(i + 1) % 4]
            edge = b2 - a2
            length = np.linalg.norm(edge)
            ua = np.array([edge[0] / length, edge[1] / length, 0.0])
            a, b = np.array([*a2, z0]), np.array([*b2, z0])
            self.quad(a, b, b + [0, 0, height], a + [0, 0, height], material, obj,
                      ua, -float(ua[:2] @ a2), [0, 0, 1], -z0)
        top = [np.array([*q, z1]) for q in corners]
        self.quad(*top, top_material if top_material is not None else material, obj, [1, 0, 0], 0.0, [0, 1, 0], 0.0)

    def cylinder(self, x, y, z0, radius, height, material, obj, sides=8):
        ang = np.linspace(0, 2 * np.pi, sides + 1)
        for a0, a1 in zip(ang[:-1], ang[1:]):
            p0 = np.array([x + radius * np.cos(a0), y + radius * np.sin(a0), z0])
            p1 = np.array([x + radius * np.cos(a1), y + radius * np.sin(a1), z0])
            ua = (p1 - p0) / (np.linalg.norm(p1 - p0) + 1e-12)
            self.quad(p0, p1, p1 + [0, 0, height], p0 + [0, 0, height], material, obj, ua, -float(ua @ p0), [0, 0, 1], -z0)

    def blob(self, rng, centre, radii, material, obj, rings=6, segments=10, jitter=0.18):
        """A lumpy ellipsoid (tree crown, bush)."""
        th = np.linspace(0, np.pi, rings + 1)
        ph = np.linspace(0, 2 * np.pi, segments, endpoint=False)
        T, P = np.meshgrid(th, ph, indexing="ij")
        unit = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], -1)
        scale = 1 + rng.uniform(-jitter, jitter, T.shape)
        scale[0], scale[-1] = scale[0].mean(), scale[-1].mean()
        V = np.asarray(centre) + unit * np.asarray(radii) * scale[..., None]
        tris = []
        for i in range(rings):
            for j in range(segments):
                j1 = (j + 1) % segments
                a, b, c, d = V[i, j], V[i + 1, j], V[i + 1, j1], V[i, j1]
                if i > 0:
                    tris.append([a, b, d])
                if i < rings - 1:
                    tris.append([b, c, d])
        tris = np.array(tris)
        # Per-triangle projection (u horizontal along the facet, v up; plan view for facets facing up or
        # down), so leaves keep their size on every side of the crown instead of smearing.
        nrm = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True) + 1e-12
        flat = np.abs(nrm[:, 2]) > 0.7
        u_axis = np.stack([-nrm[:, 1], nrm[:, 0], np.zeros(len(nrm))], 1)
        u_axis /= np.linalg.norm(u_axis, axis=1, keepdims=True) + 1e-12
        v_axis = np.tile([0.0, 0.0, 1.0], (len(nrm), 1))
        u_axis[flat], v_axis[flat] = [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]
        offset = rng.uniform(0, 100)
        self.add(tris, material, obj, u_axis, offset, v_axis, offset)

    def finish(self):
        return (np.concatenate(self.tris), np.concatenate(self.mat), np.concatenate(self.obj),
                np.concatenate(self.uv), np.stack(self.params), np.array(self.kinds))


# --------------------------------------------------------------------------------------------------------
# The builder


def build_world(seed: int, traj: Trajectory) -> World:
    """Generate the world of ``seed`` around ``traj``. Deterministic: same inputs, same world. Raises SettingError
    for a seed that is not a whole number >= 0, DatasetError for a trajectory without poses."""
    seed = check_seed(seed)
    if not len(traj):
        raise DatasetError(f"trajectory {traj.name!r} has no poses: a world needs at least one")
    rng = np.random.default_rng([seed, 0x5EED])
    cl = _centerline(traj, rng)
    lo = np.minimum(cl.xy.min(0), traj.positions[:, :2].min(0)) - MARGIN
    hi = np.maximum(cl.xy.max(0), traj.positions[:, :2].max(0)) + MARGIN
    surface = _surface_rasters(cl, lo, hi)
    mesh = _Mesh()
    heights = _ground(mesh, cl, traj, lo, hi, rng)
    _sidewalks_and_curbs(mesh, cl)
    placer = _Placer(cl, traj, surface, lo, hi, heights)
    counts = _populate(mesh, cl, placer, rng)
    tris, mat, obj, uv, params, kinds = mesh.finish()
    az, el = rng.uniform(0, 2 * np.pi), np.deg2rad(rng.uniform(35, 55))
    sun = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], np.float32)
    counts["triangles"] = int(len(tris))
    log.info("world %s/%d: %s", traj.name, seed, counts)
    return World(seed, traj.name, tris, mat, obj, uv, params, kinds, surface, cl, sun, counts)


def _surface_rasters(cl: Centerline, lo, hi) -> SurfaceRasters:
    res = RASTER_RES
    shape = (int(np.ceil((hi[1] - lo[1]) / res)), int(np.ceil((hi[0] - lo[0]) / res)))
    walk = np.zeros(shape, np.uint8)
    road = np.zeros(shape, np.uint8)
    mark = np.zeros(shape, np.uint8)
    shift = 3  # sub-pixel precision for cv2 drawing
    scale = (1 << shift) / res

    def px(xy):
        return np.round((xy - lo) * scale).astype(np.int32)

    left = cl.left
    for k in range(len(cl.xy) - 1):
        for mask, half in ((walk, cl.width[k] / 2 + cl.walk[k]), (road, cl.width[k] / 2)):
            h1 = half
            h2 = cl.width[k + 1] / 2 + (cl.walk[k + 1] if mask is walk else 0)
            poly = np.array([cl.xy[k] + left[k] * h1, cl.xy[k + 1] + left[k + 1] * h2,
                             cl.xy[k + 1] - left[k + 1] * h2, cl.xy[k] - left[k] * h1])
            cv2.fillConvexPoly(mask, px(poly), 255, cv2.LINE_AA, shift)
    # Markings: solid edge lines 0.3 m inside the kerb, a dashed centre line (3 m dash, 6 m gap).
    line_px = max(1, int(round(0.14 / res)))
    for side in (-1, 1):
        off = side * (cl.width / 2 - 0.35)
        pts = px(cl.xy + left * off[:, None])
        cv2.polylines(mark, [pts.reshape(-1, 1, 2)], False, 255, line_px, cv2.LINE_AA, shift)
    dash = (cl.s % 9.0) < 3.0
    pts = px(cl.xy)
    for k in np.flatnonzero(dash[:-1] & dash[1:]):
        cv2.line(mark, tuple(pts[k]), tuple(pts[k + 1]), 255, line_px, cv2.LINE_AA, shift)
    mark = np.minimum(mark, road)  # paint only on the road
    return SurfaceRasters(lo.astype(np.float64), res, walk, road, mark)


def _ground(mesh: _Mesh, cl: Centerline, traj: Trajectory, lo, hi, rng) -> "_HeightField":
    """Terrain mesh: the road's height near it, blending into gentle hills away from it."""
    from scipy.spatial import cKDTree

    step = GROUND_STEP
    xs = np.arange(lo[0], hi[0] + step, step)
    ys = np.arange(lo[1], hi[1] + step, step)
    X, Y = np.meshgrid(xs, ys)
    grid = np.stack([X.ravel(), Y.ravel()], 1)
    dist, idx = cKDTree(cl.xy).query(grid, k=1, workers=1)
    # Road height at the nearest centre sample, extended along its slope, then smoothed.
    slope = np.gradient(cl.z, cl.s)
    along = np.einsum("ij,ij->i", grid - cl.xy[idx], cl.tangent[idx])
    Z = (cl.z[idx] + slope[idx] * np.clip(along, -5, 5)).reshape(X.shape).astype(np.float32)
    Z = cv2.GaussianBlur(Z, (0, 0), 3.0)
    hills = _place_field(rng, 90.0)(grid).reshape(X.shape) - 0.5
    d = dist.reshape(X.shape)
    away = np.clip((d - 25.0) / 40.0, 0, 1)
    # Roads run in gentle valleys: the land rises ~3% beyond 30 m, so the near-horizontal beams find ground
    # far away as they do in real scans, and hills vary it.
    Z = Z + (1.5 * hills * away + 0.03 * np.maximum(d - 30.0, 0.0)).astype(np.float32)
    # Keep only cells within LiDAR range of the drive.
    keep_v = dist.reshape(X.shape) < MARGIN
    ny, nx = X.shape
    i, j = np.meshgrid(np.arange(ny - 1), np.arange(nx - 1), indexing="ij")
    cell_keep = keep_v[:-1, :-1] | keep_v[1:, 1:]
    i, j = i[cell_keep], j[cell_keep]
    V = np.stack([X, Y, Z], -1)
    a, b, c, d = V[i, j], V[i, j + 1], V[i + 1, j + 1], V[i + 1, j]
    tris = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    mesh.add(tris, GROUND, 0, [1, 0, 0], 0.0, [0, 1, 0], 0.0)
    return _HeightField(xs[0], ys[0], step, Z)


@dataclass
class _HeightField:
    x0: float
    y0: float
    step: float
    Z: np.ndarray

    def __call__(self, xy) -> np.ndarray:
        xy = np.atleast_2d(xy)
        j = np.clip(np.round((xy[:, 0] - self.x0) / self.step).astype(int), 0, self.Z.shape[1] - 1)
        i = np.clip(np.round((xy[:, 1] - self.y0) / self.step).astype(int), 0, self.Z.shape[0] - 1)
        return self.Z[i, j]


def _inside_other_road(cl: Centerline, pts: np.ndarray, own_s: np.ndarray, tree) -> np.ndarray:
    """True where a point lies on the road of another stretch of the drive (a loop crossing or revisit)."""
    out = np.zeros(len(pts), bool)
    for n, (p, s0) in enumerate(zip(pts, own_s)):
        for k in tree.query_ball_point(p, 6.5):
            if abs(cl.s[k] - s0) > 30 and abs((p - cl.xy[k]) @ cl.left[k]) < cl.width[k] / 2 + 0.2:
                out[n] = True
                break
    return out


def _sidewalks_and_curbs(mesh: _Mesh, cl: Centerline):
    """Raised sidewalk strips (12 cm) with their kerb faces, skipped where they would cross another road."""
    from scipy.spatial import cKDTree

    tree = cKDTree(cl.xy)
    left = cl.left
    kerb = 0.12
    for side in (-1, 1):
        inner = cl.xy + left * (side * cl.width / 2)[:, None]
        outer = cl.xy + left * (side * (cl.width / 2 + cl.walk))[:, None]
        mid = 0.5 * (inner + outer)
        blocked = _inside_other_road(cl, mid, cl.s, tree)
        for k in range(len(cl.xy) - 1):
            if blocked[k] or blocked[k + 1]:
                continue
            z0, z1 = cl.z[k], cl.z[k + 1]
            a, b = np.array([*inner[k], z0 + kerb]), np.array([*inner[k + 1], z1 + kerb])
            c, d = np.array([*outer[k + 1], z1 + kerb]), np.array([*outer[k], z0 + kerb])
            if side > 0:
                a, b, c, d = a, d, c, b
            mesh.quad(a, b, c, d, GROUND, 0, [1, 0, 0], 0.0, [0, 1, 0], 0.0)
            # Kerb face down to the road.
            a2, b2 = np.array([*inner[k], z0 - 0.05]), np.array([*inner[k + 1], z1 - 0.05])
            t3 = np.array([*cl.tangent[k], 0.0])
            mesh.quad(a2, b2, b2 + [0, 0, kerb + 0.05], a2 + [0, 0, kerb + 0.05], CURB, 0, t3, -float(t3 @ a2), [0, 0, 1], -z0)


class _Placer:
    """Answers "is this footprint free?" against roads, the drive itself and already placed objects."""

    RES = 0.5

    def __init__(self, cl: Centerline, traj: Trajectory, surface: SurfaceRasters, lo, hi, heights):
        from scipy.spatial import cKDTree

        self.lo = lo
        self.heights = heights
        # Road + sidewalk at 0.5 m, dilated a little: nothing but street furniture may stand there.
        f = int(round(self.RES / surface.res))
        walk = surface.walk[: surface.walk.shape[0] // f * f, : surface.walk.shape[1] // f * f]
        self.walk = walk.reshape(walk.shape[0] // f, f, walk.shape[1] // f, f).max(axis=(1, 3)) > 0
        road = surface.road[: walk.shape[0], : walk.shape[1]]
        self.road = road.reshape(road.shape[0] // f, f, road.shape[1] // f, f).max(axis=(1, 3)) > 0
        self.occupied = np.zeros(self.walk.shape, bool)
        # The corridor the car drives through (vehicle half-width 0.85 m plus a margin) stays clear.
        corridor = np.zeros(self.walk.shape, np.uint8)
        pts = np.round((traj.positions[:, :2] - lo) / self.RES * 8).astype(np.int32)
        cv2.polylines(corridor, [pts.reshape(-1, 1, 2)], False, 1, int(round(2 * 1.1 / self.RES)), cv2.LINE_8, 3)
        self.corridor = corridor.astype(bool)
        self.drive = cKDTree(traj.positions[:, :2])

    def _cells(self, poly: np.ndarray) -> np.ndarray:
        mask = np.zeros(self.walk.shape, np.uint8)
        cv2.fillConvexPoly(mask, np.round((poly - self.lo) / self.RES * 8).astype(np.int32), 1, cv2.LINE_8, 3)
        return mask.astype(bool)

    def try_place(self, poly: np.ndarray, allow_walk=False, allow_road=False, overhang=0.0) -> bool:
        """Reserve the footprint polygon (map xy) if it is free; return whether it was.

        ``allow_walk``: may stand on the sidewalk (street furniture); ``allow_road``: on the road (parked
        cars); ``overhang``: a radius around the footprint centre that must not reach the drive (tree crowns).
        """
        cells = self._cells(poly)
        if not cells.any():
            return False
        blocked = self.occupied | self.corridor
        if not allow_road:
            blocked = blocked | (self.road if allow_walk else self.walk)
        if (cells & blocked).any():
            return False
        if overhang and self.drive.query_ball_point(poly.mean(0), overhang + 1.0, return_length=True) > 0:
            return False
        self.occupied |= cells
        return True


def _rect(centre, t, n, width, depth):
    return np.array([centre - t * width / 2 - n * depth / 2, centre + t * width / 2 - n * depth / 2,
                     centre + t * width / 2 + n * depth / 2, centre - t * width / 2 + n * depth / 2])


def _populate(mesh: _Mesh, cl: Centerline, placer: _Placer, rng) -> dict:
    """Walk both sides of the road placing frontage (buildings, walls, fences, hedges, trees) and street
    furniture (poles, signs, street trees, parked cars)."""
    counts = dict(buildings=0, walls=0, fences=0, hedges=0, trees=0, poles=0, signs=0, cars=0)
    left = cl.left
    L = cl.s[-1]
    for side in (1, -1):
        s = rng.uniform(0, 10)
        while s < L - 3:
            k = int(s)
            zone = cl.zone[k]
            t, n = cl.tangent[k], left[k] * side
            front = cl.width[k] / 2 + cl.walk[k]
            r = rng.random()
            p_build = 0.25 + 0.65 * zone
            if r < p_build:
                urban = zone > 0.55
                W = rng.uniform(12, 40) if urban else rng.uniform(6, 18)
                D = rng.uniform(10, 20) if urban else rng.uniform(8, 13)
                H = float(np.clip(rng.lognormal(np.log(16 if urban else 7), 0.45), 3, 35))
                setback = rng.uniform(0.3, 3.0) if urban else rng.uniform(3, 10)
                centre = cl.xy[k] + t * W / 2 + n * (front + setback + D / 2)
                if placer.try_place(_rect(centre, t, n, W, D)):
                    _building(mesh, rng, centre, np.arctan2(t[1], t[0]), W, D, H, placer.heights(centre)[0])
                    counts["buildings"] += 1
                    s += W + (rng.uniform(0, 2) if urban else rng.uniform(2, 12))
                    continue
                s += 3
            elif r < p_build + 0.2:
                # Wall, fence or hedge along the plot line, with trees behind.
                length = rng.uniform(8, 30)
                kind = str(rng.choice(["wall", "fence", "hedge"]))
                built = _plot_line(mesh, rng, cl, placer, s, length, side, kind)
                if built:
                    counts[kind + "s"] += 1
                    for _ in range(int(built // 7)):
                        pos = cl.xy[k] + t * rng.uniform(0, built) + n * (front + rng.uniform(3, 9))
                        counts["trees"] += _tree(mesh, rng, placer, pos)
                s += max(built, 3.0) + rng.uniform(1, 6)
            else:
                # Open ground: a stand of trees and bushes, or nothing.
                length = rng.uniform(10, 40)
                if rng.random() < 0.92:
                    for _ in range(int(length * rng.uniform(0.3, 0.8))):
                        pos = cl.xy[k] + t * rng.uniform(0, length) + n * (front + rng.uniform(1, 20))
                        counts["trees"] += _tree(mesh, rng, placer, pos)
                s += length
        # Rows behind, 18-70 m and 60-110 m back: buildings and woods that give the far returns and the
        # skyline.
        for near, far, density in ((18, 70, 1.0), (60, 110, 0.5)):
            counts_row = _back_row(mesh, cl, placer, rng, side, near, far, density)
            for key, value in counts_row.items():
                counts[key] += value

        # Street furniture on this side.
        s = rng.uniform(0, 20)
        while s < L - 1:
            k = int(s)
            t, n = cl.tangent[k], left[k] * side
            edge = cl.width[k] / 2
            r = rng.random()
            if r < 0.45:
                pos = cl.xy[k] + n * (edge + 0.8)
                counts["poles"] += _pole(mesh, rng, placer, pos, n, cl.z[k])
            elif r < 0.65:
                pos = cl.xy[k] + n * (edge + 0.75)
                counts["signs"] += _sign(mesh, rng, placer, pos, t, cl.z[k])
            else:
                pos = cl.xy[k] + n * (edge + cl.walk[k] - 0.7)
                counts["trees"] += _tree(mesh, rng, placer, pos, allow_walk=True, z0=cl.z[k] + 0.12)
            s += rng.uniform(8, 30)
        # Parked cars on wide roads.
        s = rng.uniform(0, 15)
        while s < L - 5:
            k = int(s)
            if cl.width[k] >= 9.5 and rng.random() < 0.15 + 0.6 * cl.zone[k]:
                t, n = cl.tangent[k], left[k] * side
                pos = cl.xy[k] + n * (cl.width[k] / 2 - 1.05)
                counts["cars"] += _car(mesh, rng, placer, pos, t, n, cl.z[k])
            s += rng.uniform(5.5, 9)
    return counts


def _plot_line(mesh: _Mesh, rng, cl: Centerline, placer: _Placer, s0: float, length: float, side: int,
               kind: str) -> float:
    """A wall, fence or hedge 1 m behind the sidewalk from arc length ``s0``, built from 4 m pieces that follow
    the road's curve; it ends at the first piece that would collide. Returns the length built."""
    depth = {"wall": 0.3, "fence": 0.08, "hedge": rng.uniform(0.8, 1.5)}[kind]
    height = {"wall": rng.uniform(1.0, 2.5), "fence": rng.uniform(1.1, 2.0), "hedge": rng.uniform(1.0, 2.2)}[kind]
    material = {"wall": WALL, "fence": FENCE, "hedge": FOLIAGE}[kind]
    params = {"wall": [rng.uniform(0.35, 0.7), float(rng.random() < 0.5)], "fence": [rng.uniform(0.08, 0.2)],
              "hedge": [rng.uniform(0.7, 1.3)]}[kind]
    obj = None
    built = 0.0
    left = cl.left
    while built < length:
        k0 = int(s0 + built)
        k1 = min(k0 + 4, len(cl.xy) - 1)
        if k1 <= k0:
            break
        off0 = cl.width[k0] / 2 + cl.walk[k0] + 1.0 + depth / 2
        off1 = cl.width[k1] / 2 + cl.walk[k1] + 1.0 + depth / 2
        p0 = cl.xy[k0] + left[k0] * side * off0
        p1 = cl.xy[k1] + left[k1] * side * off1
        piece = np.linalg.norm(p1 - p0)
        if piece < 0.5:
            break
        t = (p1 - p0) / piece
        n = np.array([-t[1], t[0]])
        centre = (p0 + p1) / 2
        if not placer.try_place(_rect(centre, t, n, piece, depth)):
            break
        if obj is None:
            obj = mesh.new_object(params, kind)
        mesh.box(centre, np.arctan2(t[1], t[0]), piece + 0.05, depth, placer.heights(centre)[0], height, material, obj)
        built += k1 - k0
    return built


def _back_row(mesh: _Mesh, cl: Centerline, placer: _Placer, rng, side: int, near: float, far: float,
              density: float) -> dict:
    """Buildings and stands of trees ``near``-``far`` m behind the sidewalk on one side of the road, covering
    about ``density`` of its length."""
    counts = {"buildings": 0, "trees": 0}
    left = cl.left
    s = rng.uniform(0, 20)
    while s < cl.s[-1] - 3:
        k = int(s)
        t, n = cl.tangent[k], left[k] * side
        back = cl.width[k] / 2 + cl.walk[k] + rng.uniform(near, far)
        if rng.random() > density:
            s += rng.uniform(10, 40)
        elif rng.random() < 0.3 + 0.5 * cl.zone[k]:
            W, D = rng.uniform(10, 45), rng.uniform(10, 25)
            H = float(np.clip(rng.lognormal(np.log(8 + 14 * cl.zone[k]), 0.5), 3, 35))
            centre = cl.xy[k] + t * W / 2 + n * (back + D / 2)
            if placer.try_place(_rect(centre, t, n, W, D)):
                _building(mesh, rng, centre, np.arctan2(t[1], t[0]), W, D, H, placer.heights(centre)[0])
                counts["buildings"] += 1
            s += W + rng.uniform(0, 10)
        else:
            length = rng.uniform(10, 50)
            for _ in range(int(length * rng.uniform(0.2, 0.5))):
                pos = cl.xy[k] + t * rng.uniform(0, length) + n * (back + rng.uniform(0, 25))
                counts["trees"] += _tree(mesh, rng, placer, pos)
            s += length
    return counts


def _building(mesh: _Mesh, rng, centre, yaw, W, D, H, z0):
    floor_h = rng.uniform(2.8, 3.8)
    spacing = rng.uniform(1.8, 4.0)
    params = [
        rng.uniform(0.35, 0.8),  # 0 wall albedo
        floor_h,  # 1 floor height
        spacing,  # 2 window spacing along the wall
        rng.uniform(0.35, 0.7) * spacing,  # 3 window width
        rng.uniform(0.4, 0.65) * floor_h,  # 4 window height
        float(rng.integers(0, 3)),  # 5 texture: 0 plaster, 1 brick, 2 panels
        rng.uniform(0.05, 0.3),  # 6 window albedo
        H,  # 7 height (windows stop below the roof line)
    ]
    obj = mesh.new_object(params, "building")
    mesh.box(centre, yaw, W, D, z0 - 0.5, H + 0.5, FACADE, obj, top_material=ROOF)
    if rng.random() < 0.3 and H < 15:
        # Gable roof ridge along the building.
        t = np.array([np.cos(yaw), np.sin(yaw)])
        n = np.array([-t[1], t[0]])
        top = z0 + H
        ridge = top + rng.uniform(1.5, 4)
        c = np.asarray(centre)
        e = [np.array([*(c + sx * t * W / 2 + sy * n * D / 2), top]) for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
        r0, r1 = np.array([*(c - t * W / 2), ridge]), np.array([*(c + t * W / 2), ridge])
        t3 = np.array([*t, 0.0])
        mesh.quad(e[0], e[1], r1, r0, ROOF, obj, t3, 0.0, [0, 0, 1], 0.0)
        mesh.quad(e[2], e[3], r0, r1, ROOF, obj, t3, 0.0, [0, 0, 1], 0.0)
        n3 = np.array([*n, 0.0])
        mesh.add(np.array([[e[1], e[2], r1], [e[3], e[0], r0]]), FACADE, obj, n3, 0.0, [0, 0, 1], -(z0 - 0.5))


def _tree(mesh: _Mesh, rng, placer: _Placer, pos, allow_walk=False, z0=None) -> int:
    crown_r = rng.uniform(1.5, 4.5)
    trunk_r = rng.uniform(0.12, 0.3)
    foot = np.array([pos + [-trunk_r, -trunk_r], pos + [trunk_r, -trunk_r], pos + [trunk_r, trunk_r], pos + [-trunk_r, trunk_r]])
    if not placer.try_place(foot, allow_walk=allow_walk, overhang=crown_r):
        return 0
    z0 = placer.heights(pos)[0] if z0 is None else z0
    trunk_h = rng.uniform(1.8, 4.0)
    mesh.cylinder(pos[0], pos[1], z0, trunk_r, trunk_h + crown_r * 0.5, BARK, mesh.new_object([rng.uniform(0.15, 0.35)]))
    obj = mesh.new_object([rng.uniform(0.6, 1.4)], "tree")
    mesh.blob(rng, [pos[0], pos[1], z0 + trunk_h + crown_r * 0.8], [crown_r, crown_r * rng.uniform(0.8, 1.2), crown_r * rng.uniform(0.8, 1.3)], FOLIAGE, obj)
    return 1


def _pole(mesh: _Mesh, rng, placer: _Placer, pos, n, z0) -> int:
    foot = np.array([pos + [-0.15, -0.15], pos + [0.15, -0.15], pos + [0.15, 0.15], pos + [-0.15, 0.15]])
    if not placer.try_place(foot, allow_walk=True):
        return 0
    h = rng.uniform(6, 9)
    obj = mesh.new_object([rng.uniform(0.3, 0.6)], "pole")
    mesh.cylinder(pos[0], pos[1], z0, 0.1, h, POLE, obj, sides=6)
    # Lamp arm reaching over the road.
    arm = pos - n * 1.5
    yaw = np.arctan2(-n[1], -n[0])
    mesh.box((pos + arm) / 2, yaw, 1.6, 0.12, z0 + h - 0.15, 0.15, POLE, obj)
    return 1


def _sign(mesh: _Mesh, rng, placer: _Placer, pos, t, z0) -> int:
    foot = np.array([pos + [-0.1, -0.1], pos + [0.1, -0.1], pos + [0.1, 0.1], pos + [-0.1, 0.1]])
    if not placer.try_place(foot, allow_walk=True):
        return 0
    mesh.cylinder(pos[0], pos[1], z0, 0.04, 2.2, POLE, mesh.new_object([0.5]), sides=5)
    size = rng.uniform(0.5, 0.9)
    obj = mesh.new_object([float(rng.integers(0, 3)), rng.uniform(0.1, 0.5)], "sign")
    # The plate faces the traffic: it lies across the road direction.
    yaw = np.arctan2(t[1], t[0]) + np.pi / 2
    mesh.box(pos, yaw, size, 0.04, z0 + 2.2, size, SIGN, obj)
    return 1


def _car(mesh: _Mesh, rng, placer: _Placer, pos, t, n, z0) -> int:
    length, width = rng.uniform(3.8, 4.8), rng.uniform(1.7, 1.9)
    if not placer.try_place(_rect(pos, t, n, length, width), allow_road=True):
        return 0
    yaw = np.arctan2(t[1], t[0])
    obj = mesh.new_object([rng.choice([0.08, 0.2, 0.45, 0.7, 0.85]) + rng.uniform(-0.05, 0.05)], "car")
    mesh.box(pos, yaw, length, width, z0 + 0.25, 0.75, CAR, obj)
    mesh.box(pos - t * rng.uniform(0, 0.4), yaw, length * 0.55, width * 0.92, z0 + 1.0, 0.5, GLASS, obj, top_material=CAR)
    # Wheels as dark blocks at the corners.
    for sx in (-1, 1):
        for sy in (-1, 1):
            c = pos + t * sx * length * 0.32 + n * sy * width * 0.42
            mesh.box(c, yaw, 0.6, 0.22, z0, 0.5, BARK, obj)
    return 1
