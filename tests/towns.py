"""A hand-built town for the geometric-verification tests: walls, trees and a road, and box crops of it."""

from __future__ import annotations

import numpy as np

GROUND = -5.65  # box centre 4 m above a sensor 1.65 m above the road


def town(seed: int = 0, extent: float = 130.0, walls: int = 450) -> np.ndarray:
    """A hand-built town in the map frame: wall segments of random place, direction and length (5-25 m) sampled
    every 0.25 m up to 6-14 m high, trees, and a flat road."""
    rng = np.random.default_rng(seed)
    parts = [np.column_stack([rng.uniform(-extent, extent, (20000, 2)), np.full(20000, GROUND)])]
    for _ in range(walls):
        a = rng.uniform(-extent, extent, 2)
        heading, length = rng.uniform(0, np.pi), rng.uniform(5, 25)
        t = np.arange(0, length, 0.25)[:, None]
        z = rng.uniform(GROUND, GROUND + rng.uniform(6, 14), len(t))
        parts.append(np.column_stack([a + t * [np.cos(heading), np.sin(heading)], z]))
    trees = rng.uniform(-extent, extent, (150, 2))
    parts.append(np.column_stack([np.repeat(trees, 12, axis=0) + rng.normal(0, 1.0, (1800, 2)),
                                  rng.uniform(GROUND + 2, GROUND + 7, 1800)]))
    return np.vstack(parts)


def crop(world: np.ndarray, centre, yaw: float = 0.0) -> np.ndarray:
    """The 40 x 40 x 15 m box around ``centre`` (xy; z as in the world), in a frame turned by ``yaw``
    (map = R(yaw) box + centre)."""
    c, s = np.cos(yaw), np.sin(yaw)
    local = (world[:, :2] - np.asarray(centre)) @ np.array([[c, -s], [s, c]])
    inside = np.all(np.abs(local) <= 20.0, axis=1) & (np.abs(world[:, 2]) <= 7.5)
    return np.column_stack([local[inside], world[inside, 2]]).astype(np.float32)


def repeated_block() -> tuple[np.ndarray, np.ndarray]:
    """A town block and its copy 30 m east, in one candidate whose box centre lies between them: the copies sit
    at x = -15 and +15 of it (a grid of streets repeats itself like this). Returns (query, candidate): the query
    sees one copy, unturned, its box centred on it, half its points kept."""
    rng = np.random.default_rng(7)
    block = crop(town(seed=5), (0.0, 0.0))
    block = block[(np.abs(block[:, 0]) <= 9) & (np.abs(block[:, 1]) <= 18)]
    twin = block.copy()
    twin[:, 0] += 30.0
    candidate = np.concatenate([block, twin])
    candidate[:, 0] -= 15.0
    return block[rng.random(len(block)) < 0.5], candidate
