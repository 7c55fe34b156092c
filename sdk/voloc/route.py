"""The map's drive as a route: where a vehicle that queries the map can be, and which way it can face.

A map is cut along the drives that recorded it: one sub-map every 20 m of travel, each with its sequence, the
frame of its key position and its box centre. Joining consecutive centres of one sequence gives the route, a
polyline that runs along the roads the mapping vehicle drove. A query made on those roads lies within a few
metres of it (lane offsets, and the chords cutting a corner), its camera looking along it one way or the other.
``BevVerifier.align`` can gate its fits with it (``VerifyConfig.route_gate_m``): on a grid of similar streets
the best bird's-eye fit of a window is often turned by 90 degrees or shifted onto a parallel street, and both
land off the route or across it. Where drives cross (a loop, two sequences), a place near both roads may face
along either: ``Route.within`` keeps every nearby link's direction, not only the nearest one's.
"""

from __future__ import annotations

import threading
from collections import OrderedDict

import numpy as np

from .checks import finite
from .errors import SettingError

MAX_LINK_M = 45.0   # consecutive centres farther apart than this are not joined (two 20 m steps and some slack)
SMOOTH_STEPS = 4    # straight pieces per link of the route's curve (Route.from_segments)
DIRECTION_BINS = 36  # Route.within's direction bits: 5 degrees each over [0, pi)
END_REACH_M = 20.0  # how far each chain runs on past its last centre (Route.from_segments: one key spacing)
RASTERS = 512       # raster pairs a Route keeps (Route.within): a query's screen of 400 and its 50 verified


class Route:
    """Straight links between consecutive key positions (map frame, metres): ``starts`` and ``ends`` (L, 2)."""

    def __init__(self, starts, ends):
        self.starts = np.asarray(starts, dtype=np.float64).reshape(-1, 2)
        self.ends = np.asarray(ends, dtype=np.float64).reshape(-1, 2)
        if len(self.starts) != len(self.ends):
            raise ValueError(f"a route needs as many link starts as ends, got {len(self.starts)} and {len(self.ends)}")
        if not (np.isfinite(self.starts).all() and np.isfinite(self.ends).all()):
            raise ValueError("route links must be finite")
        self._direction = np.arctan2(*(self.ends - self.starts)[:, ::-1].T)
        self._direction[np.all(self.starts == self.ends, axis=1)] = np.nan   # a lone key position: no direction
        self._rasters: OrderedDict = OrderedDict()
        self._lock = threading.Lock()

    @classmethod
    def from_segments(cls, segments, max_link_m: float = MAX_LINK_M, smooth: int = SMOOTH_STEPS,
                      end_reach_m: float = END_REACH_M) -> Route:
        """The route of a map's ``segments`` (``mapfile.Segment``: sequence, frame, centre): each sequence's
        centres in frame order, chained where consecutive ones are at most ``max_link_m`` apart; each chain a
        Catmull-Rom curve through its centres in ``smooth`` straight pieces per link (1: the chords), which
        follows a turn the way the drive did instead of cutting its corner, and runs on ``end_reach_m`` past
        its last centre along its last link. A drive starts on its first key position and goes on for up to one
        key spacing (20 m) past its last (``mapbuild.key_frames``: one more would have made another sub-map),
        and that sub-map's box holds the road there: without the reach, the gate refused every right fit of
        the drive's last window, whose camera runs past the last centre (the twin of 10's window 44). A centre
        chained to neither neighbour stays as a point (a zero-length link)."""
        if not finite(end_reach_m) or end_reach_m < 0:
            raise SettingError(f"a route's end_reach_m must be >= 0 (0: none), got {end_reach_m!r}")
        if not finite(max_link_m) or max_link_m <= 0:   # NaN would chain every gap, however long
            raise SettingError(f"a route's max_link_m must be a positive number (metres), got {max_link_m!r}")
        if not finite(smooth) or int(smooth) != smooth or smooth < 1:
            raise SettingError(f"a route's smooth must be an integer >= 1 (1: the chords), got {smooth!r}")
        smooth = int(smooth)
        by_sequence: dict[str, list] = {}
        for s in segments:
            by_sequence.setdefault(s.sequence, []).append((s.frame, np.asarray(s.center[:2], dtype=np.float64)))
        starts, ends = [], []
        for entries in by_sequence.values():
            entries.sort(key=lambda e: e[0])
            chain = [entries[0][1]] if entries else []
            for (_, a), (_, b) in zip(entries, entries[1:]):
                if np.linalg.norm(b - a) > max_link_m:
                    cls._add_chain(chain, smooth, starts, ends, end_reach_m)
                    chain = []
                chain.append(b)
            cls._add_chain(chain, smooth, starts, ends, end_reach_m)
        return cls(starts, ends)

    @staticmethod
    def _add_chain(chain: list, smooth: int, starts: list, ends: list, reach: float = 0.0) -> None:
        if len(chain) == 1:
            starts.append(chain[0])
            ends.append(chain[0])
            return
        p = np.array(chain)
        out = p[-1] - p[-2]   # the reach past the last centre, straight on (the drive starts on its first)
        if reach > 0 and np.any(out):
            starts.append(p[-1])
            ends.append(p[-1] + reach * out / np.linalg.norm(out))
        p = np.vstack([p[:1], p, p[-1:]])          # the ends repeat: the curve starts and stops on them
        t = np.arange(max(int(smooth), 1))[:, None] / max(int(smooth), 1)
        for k in range(1, len(p) - 2):
            p0, p1, p2, p3 = p[k - 1], p[k], p[k + 1], p[k + 2]
            curve = 0.5 * (2 * p1 + (p2 - p0) * t + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t ** 2
                           + (3 * p1 - p0 - 3 * p2 + p3) * t ** 3)
            points = np.vstack([curve, p2])
            starts.extend(points[:-1])
            ends.extend(points[1:])

    def __len__(self) -> int:
        return len(self.starts)

    def within(self, centre, half_cells: int, cell_m: float, distance_m: float) -> tuple[np.ndarray, np.ndarray]:
        """Two (2h+1, 2h+1) rasters, h = ``half_cells``, of the cells of ``cell_m`` around ``centre`` (x, y; row
        i, column j at offset ((i - h) cell, (j - h) cell)): whether each lies within ``distance_m`` of the
        route, and (uint64) the directions of every link within ``distance_m`` of it, as bits of
        ``DIRECTION_BINS`` bins over [0, pi) (bin b: directions in [b, b + 1) * pi / DIRECTION_BINS, either way
        along the link; a lone key position sets every bit). Where two drives cross, a cell near both holds both
        directions. The last ``RASTERS`` asked for are kept (a verifier asks once per candidate and query);
        read-only."""
        key = (round(float(centre[0]), 3), round(float(centre[1]), 3), int(half_cells), float(cell_m),
               float(distance_m))
        with self._lock:
            raster = self._rasters.get(key)
            if raster is not None:
                self._rasters.move_to_end(key)
                return raster
        h, side = int(half_cells), 2 * int(half_cells) + 1
        origin = np.asarray(centre[:2], dtype=np.float64) - h * cell_m
        ok, bins = np.zeros((side, side), bool), np.zeros((side, side), np.uint64)
        every = np.uint64((1 << DIRECTION_BINS) - 1)
        # each link only touches the cells of its own bounding box grown by distance_m: a few hundred
        lo_all = (np.minimum(self.starts, self.ends) - distance_m - origin) / cell_m
        hi_all = (np.maximum(self.starts, self.ends) + distance_m - origin) / cell_m
        for k in np.flatnonzero(np.all((hi_all >= 0) & (lo_all <= side - 1), axis=1)):
            lo = np.clip(np.floor(lo_all[k]), 0, side - 1).astype(int)   # a cell more: the test below decides
            hi = np.clip(np.ceil(hi_all[k]), 0, side - 1).astype(int)
            ii, jj = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1), indexing="ij")
            xy = origin + np.stack([ii, jj], axis=-1) * cell_m
            close = _link_distance(xy, self.starts[k], self.ends[k] - self.starts[k]) <= distance_m
            direction = self._direction[k]
            bit = every if np.isnan(direction) else np.uint64(1 << direction_bin(direction))
            window = (slice(lo[0], hi[0] + 1), slice(lo[1], hi[1] + 1))
            ok[window] |= close
            bins[window][close] |= bit
        raster = (ok, bins)
        for a in raster:
            a.setflags(write=False)
        with self._lock:
            self._rasters[key] = raster
            while len(self._rasters) > RASTERS:
                self._rasters.popitem(last=False)
        return raster

    def near(self, xy, reach_m: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
        """For points ``xy`` (P, 2): the distance to the nearest link and that link's direction (radians; NaN
        for a lone key position). Only links that come within ``reach_m`` of the points' bounding box are
        searched (farther points get ``inf``). No points: two empty arrays."""
        if isinstance(reach_m, bool) or not isinstance(reach_m, (int, float, np.integer, np.floating)) \
                or not reach_m >= 0:
            raise SettingError(f"Route.near's reach_m must be a number >= 0 (inf: every link), got {reach_m!r}")
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        if not len(xy):
            return np.zeros(0), np.zeros(0)
        a, b, direction = self.starts, self.ends, self._direction
        if np.isfinite(reach_m) and len(a):
            lo, hi = xy.min(axis=0) - reach_m, xy.max(axis=0) + reach_m
            keep = np.all((np.maximum(a, b) >= lo) & (np.minimum(a, b) <= hi), axis=1)
            a, b, direction = a[keep], b[keep], direction[keep]
        if not len(a):
            return np.full(len(xy), np.inf), np.full(len(xy), np.nan)
        dist = _link_distance(xy[:, None], a[None], (b - a)[None])   # (P, L)
        nearest = dist.argmin(axis=1)
        return dist[np.arange(len(xy)), nearest], direction[nearest]


def _link_distance(xy: np.ndarray, start: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Distance from points ``xy`` (..., 2) to the links from ``start`` along ``delta`` (broadcast with them)."""
    t = np.clip(np.sum((xy - start) * delta, axis=-1) / np.maximum(np.sum(delta * delta, axis=-1), 1e-12), 0.0, 1.0)
    return np.linalg.norm(xy - (start + t[..., None] * delta), axis=-1)


def direction_bin(angle):
    """The ``DIRECTION_BINS`` bin of a direction (radians), either way along it: [0, pi) in equal bins."""
    return (np.floor(np.mod(angle, np.pi) / (np.pi / DIRECTION_BINS)).astype(np.int64) % DIRECTION_BINS)


def direction_bits(angles, tolerance: float) -> np.ndarray:
    """(len(angles),) uint64: for each direction (radians), the bits of every bin whose centre lies within
    ``tolerance`` (radians) plus half a bin of it, either way (what ``Route.within``'s bits are tested
    against)."""
    width = np.pi / DIRECTION_BINS
    centres = (np.arange(DIRECTION_BINS) + 0.5) * width
    gap = np.abs((centres[None, :] - np.asarray(angles, dtype=np.float64).reshape(-1, 1) + np.pi / 2) % np.pi
                 - np.pi / 2)
    weights = np.left_shift(np.uint64(1), np.arange(DIRECTION_BINS, dtype=np.uint64))
    return np.bitwise_or.reduce(np.where(gap <= tolerance + width / 2, weights[None, :], np.uint64(0)), axis=1)
