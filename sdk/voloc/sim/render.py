"""What KITTI's grey camera and HDL-64E would see in a synthetic world: a ray caster (Embree) and a shader.

The camera is a pinhole with the sequence's P0. Each pixel ray is shaded by its material with textures fixed
in world coordinates, lambertian sun light with cast shadows (traced at half resolution), sky light, a slight
optical blur (which also anti-aliases edges) and sensor noise. The LiDAR casts 64 beams (two blocks, like the
HDL-64E: +2.0..-8.33 deg and -8.83..-24.9 deg) x 2000 azimuth steps, with 2 cm range noise, 120 m range and
a reflectance per material.

Randomness per frame (sensor noise) is seeded by (world seed, frame index), so output is reproducible.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

from ..errors import require
from . import world as W
from .textures import hash01, make_textures, soft_box

LIDAR_MAX_RANGE = 120.0
LIDAR_MIN_RANGE = 2.5  # returns from the ego vehicle are cut, as in KITTI
LIDAR_AZIMUTH_STEPS = 2000
LIDAR_RANGE_NOISE = 0.02


def hdl64_elevations() -> np.ndarray:
    """Beam elevations (radians), top to bottom: 32 beams over +2.0..-8.33 deg, 32 over -8.83..-24.9 deg."""
    return np.deg2rad(np.concatenate([np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.9, 32)]))


# Reflectance per material (LiDAR intensity), before texture-dependent variation.
_GAMMA_LUT = (255.0 * np.linspace(0, 1, 4096) ** (1 / 1.6)).astype(np.float32)
_REFLECTANCE = np.array([0.25, 0.35, 0.35, 0.2, 0.35, 0.45, 0.3, 0.2, 0.5, 0.9, 0.3, 0.05], np.float32)


class Renderer:
    """Renders camera images and LiDAR scans of one world. Build once per world; thread-safe per call."""

    def __init__(self, world: W.World, threads: int = 2):
        embree_scene = require("embreex.rtcore_scene", "sim", "embreex")
        mesh_construction = require("embreex.mesh_construction", "sim", "embreex")
        self.world = world
        self.scene = embree_scene.EmbreeScene()
        mesh_construction.TriangleMesh(self.scene, world.triangles)
        self.textures = make_textures(np.random.default_rng([world.seed, 0x7E47]))
        self.threads = threads
        self._pool = ThreadPoolExecutor(threads) if threads > 1 else None

    # ---------------------------------------------------------------- ray casting

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Closest hit distance (inf on a miss) and triangle index (-1) per ray."""
        origins = np.ascontiguousarray(origins, np.float32)
        dirs = np.ascontiguousarray(dirs, np.float32)

        def run(sl):
            r = self.scene.run(origins[sl], dirs[sl], output=1)
            return r["tfar"], r["primID"]

        n = len(origins)
        if self._pool is None or n < 20000:
            t, prim = run(slice(0, n))
        else:
            bounds = np.linspace(0, n, self.threads * 2 + 1).astype(int)
            parts = list(self._pool.map(run, [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:])]))
            t = np.concatenate([p[0] for p in parts])
            prim = np.concatenate([p[1] for p in parts])
        prim = prim.astype(np.int64)
        t = np.where(prim >= 0, t, np.inf).astype(np.float32)
        return t, prim

    def occluded(self, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """True per ray that hits anything (any-hit query: cheaper than the closest hit)."""
        origins = np.ascontiguousarray(origins, np.float32)
        dirs = np.ascontiguousarray(dirs, np.float32)
        return self.scene.run(origins, dirs, query="OCCLUDED") >= 0

    # ---------------------------------------------------------------- camera

    def camera(self, map_from_cam: np.ndarray, K: np.ndarray, size: tuple[int, int], frame: int = 0) -> np.ndarray:
        """An 8-bit grey image (H, W) seen from camera pose ``map_from_cam`` (x right, y down, z forward)."""
        width, height = size
        rays_cam, vignette = self._camera_rays(K, size)
        R = map_from_cam[:3, :3].astype(np.float32)
        dirs = cv2.transform(rays_cam.reshape(-1, 1, 3), R).reshape(-1, 3)  # no BLAS threads in workers
        origin = map_from_cam[:3, 3].astype(np.float32)
        t, prim = self.cast(np.broadcast_to(origin, dirs.shape), dirs)
        hit = np.flatnonzero(prim >= 0)
        miss = np.flatnonzero(prim < 0)
        radiance = np.empty(len(dirs), np.float32)
        radiance[miss] = self._sky(dirs[miss])
        prim_h, d_h, t_h = prim[hit], dirs[hit], t[hit]
        p = origin + d_h * t_h[:, None]
        n = self.world.normals[prim_h]
        cos_signed = np.einsum("ij,ij->i", n, d_h)
        # Metres per pixel on the surface (stretched on oblique surfaces), for texture filtering.
        footprint = t_h * np.float32(1.0 / K[0, 0]) / np.sqrt(np.maximum(np.abs(cos_signed), 0.05))
        albedo = self._albedo(prim_h, p, footprint)
        n *= np.where(cos_signed > 0, np.float32(-1), np.float32(1))[:, None]
        lambert = np.maximum(n @ self.world.sun, 0)
        shadow = self._shadow(p, n, lambert > 0, hit, (height, width))
        radiance[hit] = albedo * (0.28 + 0.12 * n[:, 2] + 0.9 * lambert * shadow)
        img = radiance.reshape(height, width)
        # Optics: a slight blur (anti-aliasing), vignetting, then a gamma response (a LUT) and sensor noise.
        img = cv2.GaussianBlur(img, (0, 0), 0.65) * vignette
        code = np.clip(img * 4095, 0, 4095).astype(np.uint16)
        out = _GAMMA_LUT[code]
        noise = np.empty(out.shape, np.float32)
        cv2.setRNGSeed(int(self.world.seed * 100003 + frame) & 0x7FFFFFFF)
        cv2.randn(noise, 0.0, 1.6)
        out += noise
        return cv2.convertScaleAbs(out)  # rounds and saturates to 0..255

    def _camera_rays(self, K: np.ndarray, size: tuple[int, int]):
        key = (tuple(np.round(K.ravel(), 6)), tuple(size))
        cached = getattr(self, "_rays_cache", None)
        if cached is None or cached[0] != key:
            width, height = size
            u, v = np.meshgrid(np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32))
            rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
            rays = (rays / np.linalg.norm(rays, axis=1, keepdims=True)).astype(np.float32)
            r2 = ((u - K[0, 2]) / width) ** 2 + ((v - K[1, 2]) / width) ** 2
            vignette = (1.0 - 0.5 * r2).astype(np.float32)
            self._rays_cache = (key, (rays, vignette))
        return self._rays_cache[1]

    def _sky(self, dirs: np.ndarray) -> np.ndarray:
        elevation = np.clip(dirs[:, 2], 0, 1)
        cloud = self.textures["large"].sample(dirs[:, 0] / (dirs[:, 2] + 0.05) * 40, dirs[:, 1] / (dirs[:, 2] + 0.05) * 40,
                                              np.full(len(dirs), 8.0, np.float32))
        return 1.08 - 0.35 * elevation + 0.04 * cloud

    def _shadow(self, p: np.ndarray, n: np.ndarray, facing: np.ndarray, hit: np.ndarray, shape) -> np.ndarray:
        """1 where the sun reaches the point, 0 in shadow; traced on every third pixel (only for surfaces
        that face the sun), then upsampled: shadow edges come out soft, as a penumbra would."""
        height, width = shape
        idx_img = np.full(height * width, -1, np.int64)
        idx_img[hit] = np.arange(len(hit))
        grid = idx_img.reshape(height, width)[::3, ::3]
        sub = grid.ravel()
        valid = sub >= 0
        valid[valid] = facing[sub[valid]]
        lit = np.ones(sub.shape, np.float32)
        q = sub[valid]
        origins = p[q] + n[q] * 0.05
        lit[valid] = ~self.occluded(origins, np.broadcast_to(self.world.sun, origins.shape))
        small = lit.reshape(grid.shape)
        full = cv2.resize(small, (width, height), interpolation=cv2.INTER_LINEAR)
        return full.ravel()[hit]

    # ---------------------------------------------------------------- materials

    def _albedo(self, prim: np.ndarray, p: np.ndarray, fp: np.ndarray) -> np.ndarray:
        world, tex = self.world, self.textures
        mat = world.material[prim]
        out = np.empty(len(prim), np.float32)
        for m in np.unique(mat):
            idx = np.flatnonzero(mat == m)
            pm, tri = p[idx], prim[idx]
            if m == W.GROUND:  # shaded from map xy alone: skip the surface coordinates and parameters
                out[idx] = _shade_ground(self, pm, None, None, None, fp[idx], tex)
                continue
            uu, vv = world.uv_u[tri], world.uv_v[tri]
            u = np.einsum("ij,ij->i", uu[:, :3], pm) + uu[:, 3]
            v = np.einsum("ij,ij->i", vv[:, :3], pm) + vv[:, 3]
            out[idx] = _SHADERS[m](self, pm, u, v, world.params[world.obj[tri]], fp[idx], tex)
        return np.clip(out, 0.02, 1.0)

    # ---------------------------------------------------------------- LiDAR

    def lidar(self, map_from_velo: np.ndarray, frame: int = 0) -> np.ndarray:
        """One HDL-64E-like sweep: (N, 4) float32 x, y, z, reflectance in the velodyne frame."""
        local = _lidar_directions()
        R = map_from_velo[:3, :3].astype(np.float32)
        origin = map_from_velo[:3, 3].astype(np.float32)
        dirs = cv2.transform(local.reshape(-1, 1, 3), R).reshape(-1, 3)
        t, prim = self.cast(np.broadcast_to(origin, local.shape), dirs)
        rng = np.random.default_rng([self.world.seed, frame, 0x11D])
        rng_noisy = t + rng.normal(0, LIDAR_RANGE_NOISE, t.shape).astype(np.float32)
        ok = (prim >= 0) & (rng_noisy < LIDAR_MAX_RANGE) & (rng_noisy > LIDAR_MIN_RANGE)
        mat = self.world.material[np.where(ok, prim, 0)]
        refl = _REFLECTANCE[mat]
        # Glass mostly lets the beam through; very dark or grazing returns are sometimes lost.
        ok &= ~((mat == W.GLASS) & (rng.random(t.shape) < 0.7))
        ok &= rng.random(t.shape) > 0.02 + 0.1 * (rng_noisy / LIDAR_MAX_RANGE) ** 2
        ground = np.flatnonzero(ok & (mat == W.GROUND))
        hit_xy = origin[:2] + dirs[ground, :2] * t[ground, None]
        road, _, mark = self.world.surface.sample(hit_xy)
        refl[ground] = 0.25 + 0.05 * road + 0.45 * mark
        refl = np.clip(refl + rng.normal(0, 0.04, t.shape).astype(np.float32), 0, 1)
        pts = local[ok] * rng_noisy[ok, None]
        return np.concatenate([pts, refl[ok, None]], 1).astype(np.float32)


_LIDAR_DIRS: list = []


def _lidar_directions() -> np.ndarray:
    """Unit beam directions in the velodyne frame, beam-major (64 x 2000), computed once."""
    if not _LIDAR_DIRS:
        el = hdl64_elevations()
        az = np.linspace(np.pi, -np.pi, LIDAR_AZIMUTH_STEPS, endpoint=False)
        E, A = np.meshgrid(el, az, indexing="ij")
        dirs = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
        _LIDAR_DIRS.append(dirs.astype(np.float32))
    return _LIDAR_DIRS[0]


# ---------------------------------------------------------------- shaders: albedo per material


def _shade_ground(r: Renderer, p, u, v, par, fp, tex):
    """Asphalt with markings, paving slabs, or grass and dirt, weighted by the road-surface rasters; each
    surface is shaded only where it has weight."""
    road, walk, mark = r.world.surface.sample(p[:, :2])
    x, y = p[:, 0], p[:, 1]
    med = tex["medium"].sample(x, y, fp)
    a = np.zeros(len(x), np.float32)
    on = np.flatnonzero(road > 0.01)
    if len(on):
        grain = tex["fine"].sample(x[on], y[on], fp[on])
        a[on] += road[on] * (0.30 + 0.15 * grain + 0.05 * med[on] + 0.06 * np.minimum(med[on], 0))
    on = np.flatnonzero(walk > 0.01)
    if len(on):
        xs, ys, f = x[on], y[on], fp[on]
        grain = tex["fine"].sample(xs, ys, f)
        # Paving slabs of 0.3 m with dark joints and a tone per slab.
        joints = soft_box(np.mod(xs, 0.3), 0.0, 0.27, f) * soft_box(np.mod(ys, 0.3), 0.0, 0.27, f)
        slab = _SLAB_TONE[(xs * (1 / 0.3)).astype(np.int64) & 255, (ys * (1 / 0.3)).astype(np.int64) & 255]
        a[on] += walk[on] * (0.42 + slab + 0.14 * grain) * (0.6 + 0.4 * joints)
    rest = 1 - road - walk
    on = np.flatnonzero(rest > 0.01)
    if len(on):
        leaf = tex["leaf"].sample(x[on], y[on], fp[on])
        a[on] += rest[on] * (0.22 + 0.15 * leaf + 0.16 * med[on])
    return a + mark * (0.85 - a)


_SLAB_TONE = np.random.default_rng(0x51AB).uniform(0, 0.08, (256, 256)).astype(np.float32)


def _shade_curb(r, p, u, v, par, fp, tex):
    return 0.5 + 0.12 * tex["fine"].sample(u, v, fp)


def _shade_facade(r, p, u, v, par, fp, tex):
    base, floor_h, spacing, win_w, win_h, kind, win_a, height = (par[:, i] for i in range(8))
    fine = tex["fine"].sample(u, v, fp)
    med = tex["medium"].sample(u, v, fp)
    wall = base * (0.8 + 0.2 * np.tanh(med)) + 0.16 * fine
    # Brick courses (kind 1): 6.5 cm rows with staggered 24 cm bricks; panels (kind 2): 1.2 m joints.
    row = np.floor(v / 0.065)
    brick_u = u + 0.12 * (row % 2)
    brick = soft_box(np.mod(v, 0.065), 0.0, 0.055, fp) * soft_box(np.mod(brick_u, 0.24), 0.0, 0.22, fp)
    brick_tone = 0.85 + 0.3 * hash01(row, np.floor(brick_u / 0.24))
    panel = soft_box(np.mod(u, 1.2), 0.0, 1.16, fp) * soft_box(np.mod(v, floor_h / 2), 0.0, floor_h / 2 - 0.04, fp)
    wall = np.where(kind == 1, wall * (0.7 + 0.3 * brick) * brick_tone, wall)
    wall = np.where(kind == 2, wall * (0.8 + 0.2 * panel), wall)
    # Windows on a grid, none on the ground floor of most buildings nor in the top 0.8 m.
    cu, cv = np.floor(u / spacing), np.floor(v / floor_h)
    wu = soft_box(u - cu * spacing, (spacing - win_w) / 2, (spacing + win_w) / 2, fp)
    wv = soft_box(v - cv * floor_h, 0.3 * floor_h, 0.3 * floor_h + win_h, fp)
    inside = (v > floor_h) & (v < height - 0.8)
    w = wu * wv * inside
    frame = soft_box(u - cu * spacing, (spacing - win_w) / 2 - 0.08, (spacing + win_w) / 2 + 0.08, fp) * soft_box(
        v - cv * floor_h, 0.3 * floor_h - 0.08, 0.3 * floor_h + win_h + 0.08, fp) * inside
    pane = win_a * (0.6 + 0.8 * hash01(cu, cv, par[:, 2] * 1000)) + 0.05 * fine
    # Half-drawn blinds in some windows.
    blind = hash01(cu + 7, cv, par[:, 0] * 1000) < 0.3
    blind_line = (v - cv * floor_h - 0.3 * floor_h) > win_h * (1 - 0.6 * hash01(cu, cv + 3))
    pane = np.where(blind & blind_line, 0.55 + 0.1 * fine, pane)
    a = wall * (1 - frame) + 0.75 * frame
    return a * (1 - w) + pane * w


def _shade_roof(r, p, u, v, par, fp, tex):
    return 0.22 + 0.06 * tex["medium"].sample(u, v, fp) + 0.1 * tex["fine"].sample(u, v, fp)


def _shade_wall(r, p, u, v, par, fp, tex):
    base, kind = par[:, 0], par[:, 1]
    fine = tex["fine"].sample(u, v, fp)
    block = soft_box(np.mod(u + 0.2 * (np.floor(v / 0.2) % 2), 0.4), 0, 0.38, fp) * soft_box(np.mod(v, 0.2), 0, 0.185, fp)
    return base + 0.14 * fine + np.where(kind > 0.5, -0.15 * (1 - block), 0.08 * tex["medium"].sample(u, v, fp))


def _shade_fence(r, p, u, v, par, fp, tex):
    bars = soft_box(np.mod(u, 0.15), 0.0, 0.035, fp) + soft_box(np.mod(v, 1.0), 0.0, 0.05, fp)
    behind = 0.3 + 0.15 * tex["leaf"].sample(u, v, fp)
    return behind * (1 - np.clip(bars, 0, 1)) + par[:, 0] * np.clip(bars, 0, 1)


def _shade_foliage(r, p, u, v, par, fp, tex):
    leaf = tex["leaf"].sample(u, v, fp)
    return (0.16 + 0.28 * leaf) * par[:, 0]


def _shade_bark(r, p, u, v, par, fp, tex):
    return par[:, 0] + 0.12 * tex["fine"].sample(u * 3, v, fp)


def _shade_pole(r, p, u, v, par, fp, tex):
    return par[:, 0] + 0.02 * tex["fine"].sample(u, v, fp)


def _shade_sign(r, p, u, v, par, fp, tex):
    # A bright face with a dark border ring; the plate's (u, v) origin is arbitrary, so use local fractions.
    fu, fv = np.mod(u, 1.0), np.mod(v, 1.0)
    rad = np.hypot(fu - 0.5, fv - 0.5)
    ring = soft_box(rad, 0.3, 0.42, fp)
    return 0.85 - 0.65 * ring + 0.2 * par[:, 1] * soft_box(fv, 0.45, 0.55, fp)


def _shade_car(r, p, u, v, par, fp, tex):
    lower = soft_box(v, -1.0, 0.35, fp)
    return par[:, 0] * (1 - 0.7 * lower) + 0.02 * tex["fine"].sample(u, v, fp)


def _shade_glass(r, p, u, v, par, fp, tex):
    return 0.08 + 0.06 * tex["large"].sample(u * 4, v * 4, fp)


_SHADERS = {
    W.GROUND: _shade_ground, W.CURB: _shade_curb, W.FACADE: _shade_facade, W.ROOF: _shade_roof,
    W.WALL: _shade_wall, W.FENCE: _shade_fence, W.FOLIAGE: _shade_foliage, W.BARK: _shade_bark,
    W.POLE: _shade_pole, W.SIGN: _shade_sign, W.CAR: _shade_car, W.GLASS: _shade_glass,
}
