"""Geometric verification: re-rank the descriptor's shortlist by aligning the query cloud with each candidate.

The aggregator ranks places by one 256-d vector; its first answer is often wrong while the right sub-map is
among its first 25 (R@1 27 / 20 %, R@10 88 / 87 %, R@25 100 % on the twins of 07 / 10, 35 / 46 sub-maps). The
map file holds every segment's compressed points, so whoever has the map (an offline client, or a server that
received the compressed query cloud) can check each of the top ``k`` candidates against the geometry itself
and keep the one that fits.
Re-ranking a descriptor shortlist by a registration score is common practice in LiDAR place recognition (e.g.
Vidanapathirana et al., "Spectral Geometric Verification", 2022); this one is deliberately simple:

1. Both clouds keep the points above ``min_z_m`` in the box frame (the box centre sits 4 m above the sensor,
   so the default -3.5 m is ~2 m above a KITTI road): walls, poles and trees; the road (and the cars on it)
   would match everywhere. (A LiDAR whose beams rise at most 2 degrees sees a wall 8 m beside the road only up
   to ~2 m, so the map holds little of the nearest houses above this height; the camera sees them whole.)
   The candidate keeps what is inside its box, the query what is within ``box_half_m * sqrt(2)`` of its
   centre (its box may lie at any yaw to its axes); the grid holds that much.
2. Each becomes a bird's-eye occupancy grid of ``cell_m`` cells; the map's is dilated by ``dilate_cells`` to
   absorb VO noise and the compressor's 1 m grid.
3. The query grid is turned through ``360 / yaw_step_deg`` yaws (the yaw between a VO cloud and the map is
   unknown). For each yaw one FFT cross-correlation gives the overlap at every shift up to ``max_shift_m``.
4. Score = the largest, over yaws, of (the best overlap at that yaw - the mean overlap over that yaw's shifts),
   divided by the query's occupied cells: how far the best fit stands above an arbitrary placement of the query
   on this candidate. The plain best overlap saturates on dense candidates (any placement lands walls on walls
   there); subtracting the mean removes that.
   Query structure outside the candidate's box does not match, so candidates whose box holds the whole query
   (the nearer ones) are preferred. The best yaw and shift place the query box centre in the map frame
   (``Alignment.position``), to about one cell when the candidate is right; the yaw is refined between the
   steps by the parabola through the best step's score and its neighbours'.
5. The route gate: a query is made on a road the map was driven along. With the map's route
   (``voloc.route.Route``: each sequence's sub-map centres joined in frame order as a curve) a fit counts only
   when it puts the query box centre and every point of the camera's path through the window (``QPC.path``, 5
   positions) within ``route_gate_m`` (5 m) of the route, the camera heading along it one way or the other
   (``route_heading_deg``, 30 degrees). On a grid of similar streets a window's best fit is often turned by 90
   degrees, shifted onto a parallel street or laid across a corner: those leave the route. 5 m allows a query
   one lane (3.5 m) beside the mapping drive; a query without heading or path is gated by what it has.
6. Free space: a VO point was seen from the keyframe that made it, so the cells between that camera and the
   point are empty (``QPC.free``, ``voloc.freespace``). The map's structure on those cells costs
   ``free_weight`` (0.2) a cell: the overlap becomes (query structure on the map's dilated structure) - 0.2 x
   (query free space on the map's undilated structure), one FFT correlation as before (the two products are
   summed before the inverse transform). On a road lined with look-alike trees and houses the wrong stretch
   fits the query's structure as well as the right one, but puts its trees where the camera looked through.
7. The screen: on a large map the descriptor's top ``top_k`` often miss the true place (on the unseen 162-sub-map
   twin of 08, 14% of windows). With ``screen_k`` > ``top_k`` (``BevVerifier.verify``) the descriptor's top
   ``screen_k`` (400, every sub-map of a map up to 8 km of road) are first verified by a coarser copy of this
   verifier (1.5 m cells, 15-degree yaws, one fit each: ~1 ms a candidate against ~2.6, spectra and route
   rasters kept), and only its best ``top_k`` get the full verification.

Chosen on validation twins (03, 05, 08; never the test twins 07 and 10) in session 8, R@1 after re-ranking the
top 25, summed over the three (at min_z -4 m): the best overlap alone 122, peak-to-sidelobe ratio 127, peak
minus the mean over all yaws 153, this score 148; at -3.5 m 119 / - / 156 / 169 (the pick); at -4.5, -3 and
-2.5 m this score 141, 155 and 123. Dividing by the query cells inside the candidate's box lost too (see
``tools/export/README.md``). Session 9 (the same validation twins, all windows): 10-degree steps scored the same
as 5 (R@1 after re-ranking 25: 165.5 against 166.7; in sequence 232.3 both) at 0.43x the cost, and the saving went
into a deeper shortlist: the top 50 at 10 degrees cost about what the top 25 did at 5 and scored 175.5 (in
sequence 269.5).

Session 10 (the same validation twins, all windows, maps of the shipped aggregator): the route gate took R@1
after re-ranking 50 from 96.3 / 57.3 / 38.5 to 100 / 68.2 / 50.3 (in sequence 96.3 / 86.4 / 80.7 to 100 / 91.8 /
83.9). Tighter gates scored higher on these twins, whose queries retrace the map's drive exactly (3 m: 72.7 on
05, 54.7 on 08), but 3 m fell to 50.0 on 05 when the route was moved 3.5 m sideways (queries from the next lane)
while 5 m kept 70.0; the centre and heading alone (no path) gave 60.9 on 05.

Session 11 (the same twins and maps): the free-space term took R@1 after re-ranking 50 on 03 / 05 / 08 from
100 / 68.2 / 50.3 to 100 / 80.0 / 60.2 and the whole-map verification from 100 / 66.4 / 49.1 to 100 / 82.7 / 54.0
(in sequence 100 / 91.8 / 83.9 both). Weights 0.1 / 0.2 / 0.3 (a prototype): re-rank 50 summed 234.8 / 240.9 /
243.1, whole map 234.1 / 236.1 / 222.9 (0.3 fell to 42.9 on 08), in sequence 275.7 / 276.6 / 272.6: 0.2 is
the best over the three measures. The map's dilated grid instead of its raw one under the free space lost
(05: 77.3 against 80.0), as did stopping rays 4 m short of their points (78.2) or tracing only rays to points
below the box centre (79.1).
Then the structure height, with the free-space term (sums over 03 / 05 / 08 of R@1 after re-ranking 50, over
the whole map, in sequence): min_z -3.0 m 237.6 / 229.7 / 270.4; -3.5 (session 8's) 240.2 / 236.7 / 275.7;
-4.0 244.7 / 252.0 / 273.8; -4.25 248.2 / 254.5 / 273.8; -4.5 242.9 / 250.6 / 275.0; the map's structure
alone lowered to -4 m 240.8 / 242.5 / 273.8. Not taken: on real KITTI 04 (its camera against its own LiDAR
map, the one real check) the third window's aligned position moved from 0.6 m off its road to 4.0 m at -4.0
and -4.25 m (1.2 m at -3.75). Real streets hold parked cars and clutter 1.4-2 m up that the twins lack.

Session 16 (validation twins 05 / 08 with their revisits levelled, all windows, descriptor order vs every
sub-map verified vs screens of every sub-map keeping 50): R@1 / R@5 / in sequence on 05 90.0 / 94.5 / 96.4 for the
descriptor's top 50, 92.7 / 98.2 / 100 for all 111 verified; on 08 52.2 / 72.7 / 82.6 and 55.3 / 81.4 / 97.5
(162). Screens at 2 m and 20 degrees: 05 88.2 / 95.5 / 94.5, 08 54.7 / 77.6 / 88.2; at 2 m and 10 degrees 92.7 /
98.2 / 100 and 54.7 / 81.4 / 92.5; at 1.5 m and 15 degrees (the pick) 92.7 / 98.2 / 99.1 and 55.3 / 83.2 / 97.5.
Keeping the descriptor's first 10 or 25 besides the screen's best moved a window or two either way.

Grids are small (N ~ 80 cells a side at 1 m), so a candidate costs 36 small FFTs (~1.5 ms here, one thread, with
its 6 best fits) and the query's own grids are made once per query. Pure numpy.
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict
from dataclasses import asdict, dataclass, replace

import numpy as np

from .checks import finite
from .errors import SettingError
from .freespace import FREE_CELL_M, raster_centres
from .route import direction_bits

DEFAULT_TOP_K = 50   # candidates verified per query (session 9: at 10-degree yaws 50 cost what 25 did at 5)
DEFAULT_SCREEN_K = 400   # descriptor candidates screened coarsely for the top_k verified (session 16: 8 km of road)
# The descriptor's cosine as the fit score's tie-breaker (session 21): chosen on five twins the aggregator never
# saw (05, 08, 09, 07 and 10 along their drives in world seed 7): verified R@1 +14 points summed, never lower on one.
DEFAULT_DESCRIPTOR_WEIGHT = 0.2


@dataclass(frozen=True)
class VerifyConfig:
    top_k: int = DEFAULT_TOP_K   # candidates of the descriptor search that are verified (0 = no verification)
    cell_m: float = 1.0          # bird's-eye grid cell
    min_z_m: float = -3.5        # keep points above this height in the box frame (centre = sensor + 4 m)
    yaw_step_deg: float = 10.0
    max_shift_m: float = 22.0    # the farthest offset between query and candidate box centres that is tried
    dilate_cells: int = 1        # the candidate's grid is grown by this many cells
    box_half_m: float = 20.0     # half the box's horizontal size (40 x 40 m sub-maps)
    peaks: int = 6               # distinct fits kept per candidate (Alignment.peaks) for the SequenceFilter
    route_gate_m: float = 5.0    # > 0: only fits within this of the map's route (voloc.route) when one is given
    route_heading_deg: float = 30.0   # ... whose camera heading is within this of the route's direction (either way)
    free_weight: float = 0.2     # > 0: the map's structure where the query's camera saw through (QPC.free) costs this
    screen_k: int = DEFAULT_SCREEN_K   # > top_k: the descriptor's top screen_k are screened, the best top_k verified
    screen_cell_m: float = 1.5         # the screen's grid cell ...
    screen_yaw_step_deg: float = 15.0  # ... and yaw step (the same verification, ~1/3 the cost a candidate)
    descriptor_weight: float = DEFAULT_DESCRIPTOR_WEIGHT   # verified ranked by fit + this x descriptor cosine
    shift_weight: float = 0.0    # ... - this x |shift| / max_shift_m: a fit placing the query far from the
    #                              candidate's centre overlaps it only in part (opt-in, session 22: see README)

    def __post_init__(self):
        def bad(name: str, rule: str):
            raise SettingError(f"VerifyConfig.{name} must be {rule}, got {getattr(self, name)!r}")

        for name in ("cell_m", "yaw_step_deg", "box_half_m", "screen_cell_m", "screen_yaw_step_deg"):
            if not finite(getattr(self, name)) or getattr(self, name) <= 0:
                bad(name, "a positive number")
        for name in ("yaw_step_deg", "screen_yaw_step_deg"):   # the step from the last yaw back to 0 is one step too
            if not _divides_circle(getattr(self, name)):
                bad(name, "a whole fraction of 360 degrees (the yaws go round in equal steps, e.g. 10 or 15)")
        if not finite(self.min_z_m):
            bad("min_z_m", "a finite height (metres, box frame)")
        if not finite(self.max_shift_m) or self.max_shift_m < 0:
            bad("max_shift_m", ">= 0")
        for name, low in (("top_k", 0), ("screen_k", 0), ("dilate_cells", 0), ("peaks", 1)):
            value = getattr(self, name)
            if not finite(value) or int(value) != value or value < low:
                bad(name, f"an integer >= {low}")
            object.__setattr__(self, name, int(value))   # 50.0 is 50 (it slices the shortlist)
        for name, zero in (("route_gate_m", "no gate"), ("free_weight", "no free-space term"),
                           ("descriptor_weight", "fit score alone"), ("shift_weight", "no shift penalty")):
            if not finite(getattr(self, name)) or getattr(self, name) < 0:
                bad(name, f">= 0 (0: {zero})")
        if not finite(self.route_heading_deg) or not 0 < self.route_heading_deg <= 180:
            bad("route_heading_deg", "in (0, 180]")

    def to_dict(self) -> dict:
        return asdict(self)

    @property
    def depth(self) -> int:
        """How many descriptor candidates a query hands to ``BevVerifier.verify``: the screened ones, or the
        verified ones when there is no screen."""
        return max(self.top_k, self.screen_k) if self.top_k else 0


@dataclass(frozen=True)
class Alignment:
    """The best fit of a query on one candidate: score in [0, 1], the query box frame's yaw in the map frame
    (map = R(yaw) box + position), the shift of the query box centre from the candidate's (metres, map axes) and
    so the query box centre in the map frame. ``peaks``: the ``VerifyConfig.peaks`` best distinct fits on this
    candidate as (score, x, y, yaw) in the map frame, this one first (others at least ``PEAK_SEPARATION`` apart
    on the grid's steps, each yaw then refined like this one's): on a grid of streets the right fit is often the
    second or third, and the ``SequenceFilter`` picks it out by its agreement with the previous windows.
    ``aligned`` False: there was nothing to align (no structure above ``min_z_m`` in the query or on the
    candidate, or no placement anywhere beats the mean one): score 0, no shift, yaw 0, ``position`` the
    candidate's centre (where an unverified answer stands) and ``peaks`` that one fit at score 0, which the
    ``SequenceFilter`` takes for no hypothesis; ``verified_answers`` gives it no aligned position."""

    score: float
    yaw_rad: float
    shift: tuple[float, float]
    position: tuple[float, float, float]
    peaks: tuple[tuple[float, float, float, float], ...] = ()
    aligned: bool = True


PEAK_SEPARATION = (4.0, 15.0)   # metres, degrees: two fits closer than both are one peak


class QueryGrids:
    """A query cloud made ready for alignment (once per query): the conjugate FFTs of its grid at every yaw of
    its verifier, its count of occupied cells, where known the camera's heading (radians) and path ((K, 2)
    positions, metres) in its box frame, and the conjugate FFTs of its free space (``free``, the cells its camera
    saw through that its own structure does not occupy) at every yaw, or None."""

    def __init__(self, spectra: np.ndarray, cells: int, heading: float | None = None, path=None, free=None):
        self.spectra, self.cells, self.heading, self.path, self.free = spectra, cells, heading, path, free


class BevVerifier:
    def __init__(self, config: VerifyConfig | None = None):
        self.config = c = config or VerifyConfig()
        self.radius = int(round(c.max_shift_m / c.cell_m))
        # no wrap-around: a rotated query reaches box_half * sqrt(2) cells, a dilated candidate box_half plus
        # dilate_cells, and the shift adds up to radius cells; one more cell on each side for the floor()
        reach = int(np.ceil(c.box_half_m * np.sqrt(2) / c.cell_m)) + int(np.ceil(c.box_half_m / c.cell_m))
        self.n = _fft_size(reach + c.dilate_cells + self.radius + 2)
        self.yaws = np.deg2rad(np.arange(0.0, 360.0, c.yaw_step_deg))
        self._shifts = np.arange(-self.radius, self.radius + 1) % self.n   # grid rows of the shifts -r..r
        self.screener = None   # the coarse verifier of the screen, the same in all but grid, yaws and peaks
        if c.top_k and c.screen_k > c.top_k:
            self.screener = BevVerifier(replace(c, cell_m=c.screen_cell_m, yaw_step_deg=c.screen_yaw_step_deg,
                                                peaks=1, screen_k=0, descriptor_weight=0.0, shift_weight=0.0))

    def query(self, points, heading: float | None = None, path=None, free=None,
              free_cell_m: float = FREE_CELL_M) -> QueryGrids:
        """``points`` (N, 3+) in the query box frame; ``heading`` and ``path`` (the camera's,
        ``QPC.stats["heading_box_rad"]`` and ``QPC.path``) feed the route gate; ``free`` (``QPC.free``, a square
        bool raster of ``free_cell_m`` cells centred on the box) the free-space term (``free_weight``)."""
        if free is not None and (not finite(free_cell_m) or free_cell_m <= 0):
            raise ValueError(f"the query's free_cell_m must be a positive number (metres), got {free_cell_m!r}")
        if heading is not None and not np.isfinite(heading):
            raise ValueError(f"the query's camera heading must be a finite angle in radians, got {heading!r}")
        if path is not None:
            path = np.asarray(path, dtype=np.float64)
            if path.ndim != 2 or path.shape[1] != 2 or not np.isfinite(path).all():
                raise ValueError(f"the query's camera path must be finite (K, 2) positions in its box frame, got "
                                 f"shape {path.shape}")
        xy = self._structure(points, "query")
        seen = None
        if free is not None and self.config.free_weight > 0:
            seen = raster_centres(free, free_cell_m)
            half = self.config.box_half_m
            seen = seen[(seen ** 2).sum(axis=1) <= 2.0 * half * half]
        spectra, free_spectra = [], []
        for a in self.yaws:
            c, s = np.cos(a), np.sin(a)
            turn = np.array([[c, s], [-s, c]], np.float32)
            grid = self._grid(xy @ turn)
            spectra.append(np.fft.rfft2(grid))
            if seen is not None:   # seen through and not occupied by the query itself, at this yaw
                free_spectra.append(np.fft.rfft2(self._grid(seen @ turn) * (1.0 - grid)))
        cells = len(np.unique(np.floor(xy / self.config.cell_m).astype(np.int64), axis=0)) if len(xy) else 0
        return QueryGrids(np.conj(np.array(spectra)), cells, None if heading is None else float(heading), path,
                          None if seen is None else np.conj(np.array(free_spectra)))

    def candidate(self, points) -> np.ndarray:
        """The FFT of a candidate's dilated grid (cache it per segment when one map serves many queries); with
        ``free_weight`` > 0, (2, ...): that and the FFT of its grid as it is (the free-space term's: a ray passing
        one cell beside a tree has not seen through it)."""
        raw = g = self._grid(self._structure(points, "candidate"))
        for _ in range(self.config.dilate_cells):   # grow by one cell: the max over the 3 x 3 neighbourhood
            g = np.maximum.reduce([np.roll(g, (i, j), axis=(0, 1)) for i in (-1, 0, 1) for j in (-1, 0, 1)])
        if self.config.free_weight > 0:
            return np.fft.rfft2(np.stack([g, raw]))
        return np.fft.rfft2(g)

    def align(self, query: QueryGrids, candidate: np.ndarray, centre=(0.0, 0.0, 0.0), route=None) -> Alignment:
        """Best yaw and shift of ``query`` on a candidate whose box centre (map frame) is ``centre``. With the
        map's ``route`` (``voloc.route.Route``) and ``route_gate_m`` > 0, only fits the route allows count; a
        candidate on which it allows none keeps its best fit at score 0 (last among the verified). A query or
        candidate with no structure, or one on which no placement beats the mean, aligns nothing
        (``Alignment.aligned`` False)."""
        n, r, cell = self.n, self.radius, self.config.cell_m
        spectrum = query.spectra * (candidate if candidate.ndim == 2 else candidate[0])[None]
        if query.free is not None and candidate.ndim == 3:   # minus the map's structure where the camera saw through
            spectrum -= self.config.free_weight * query.free * candidate[1][None]
        match = self._crop(np.fft.irfft2(spectrum, s=(n, n)))
        flat = match.reshape(len(match), -1)
        flat = flat - flat.mean(axis=1, keepdims=True)        # per yaw: each shift's overlap - the mean shift's
        c = np.asarray(centre, dtype=np.float64)
        allowed = None if route is None else self._route_gate(route, c, query.heading, query.path)
        refused = allowed is not None and not allowed.any()   # no fit on the route: the best one, at score 0
        if refused:
            allowed = None
        pick = flat if allowed is None else np.where(allowed, flat, -np.inf)
        peaks = pick.argmax(axis=1)
        excess = pick[np.arange(len(pick)), peaks]
        y = int(np.argmax(excess))
        i, j = np.unravel_index(int(peaks[y]), match.shape[1:])
        shift = ((i - r) * cell, (j - r) * cell)
        norm = 1.0 / query.cells if query.cells else 0.0
        if _score(excess[y], norm) == 0.0 and _score(flat.max(), norm) == 0.0:   # nothing to align, anywhere
            return Alignment(0.0, 0.0, (0.0, 0.0), (float(c[0]), float(c[1]), float(c[2])),
                             ((0.0, float(c[0]), float(c[1]), 0.0),), aligned=False)
        score = 0.0 if refused else _score(excess[y], norm)
        e = excess if allowed is None else np.where(np.isfinite(excess), excess, flat[:, peaks[y]])
        yaw = self._refined_yaw(y, e[y - 1], e[y], e[(y + 1) % len(e)])
        position = (float(c[0] + shift[0]), float(c[1] + shift[1]), float(c[2]))
        best = (score, position[0], position[1], yaw)
        if refused:
            return Alignment(score, yaw, shift, position, (best,))
        return Alignment(score, yaw, shift, position, (best,) + self._other_peaks(flat, best, c, norm, pick))

    def _route_gate(self, route, centre: np.ndarray, heading: float | None, path=None) -> np.ndarray | None:
        """(yaws, shifts) mask of the fits that put the query box centre, and every point of the camera's
        ``path`` (box frame), within ``route_gate_m`` of the route, with the camera heading (``heading`` in the
        box frame, turned by the fit's yaw) along it either way (``route_heading_deg``); what is unknown is not
        checked. None: no gate."""
        cfg, r = self.config, self.radius
        if cfg.route_gate_m <= 0 or not len(route):
            return None
        # the route near the candidate, once per candidate (cached): wide enough for a box-sized path at any yaw
        reach = int(np.ceil(self.config.box_half_m * 1.25 / cfg.cell_m))
        ok, bins = route.within(centre[:2], r + reach, cfg.cell_m, cfg.route_gate_m)
        inner = slice(reach, reach + 2 * r + 1)
        near, bins = ok[inner, inner].ravel(), bins[inner, inner].ravel()
        if heading is None or cfg.route_heading_deg >= 90:
            allowed = np.repeat(near[None], len(self.yaws), axis=0)
        else:   # the camera's heading at each yaw against the directions of every link near each cell (a
            #     crossing holds two), where the distance allows
            cells = np.flatnonzero(near)
            along = direction_bits(self.yaws + heading, np.deg2rad(cfg.route_heading_deg))   # (yaws,)
            allowed = np.zeros((len(self.yaws), near.size), bool)
            allowed[:, cells] = (bins[cells][None, :] & along[:, None]) != 0
        if path is not None and len(path):   # the path last, and only at the yaws still open (a third or so)
            open_yaws = np.flatnonzero(allowed.any(axis=1))
            allowed[open_yaws] &= self._path_near(ok, reach, path, open_yaws)
        return allowed

    def _path_near(self, ok: np.ndarray, reach: int, path: np.ndarray, yaws: np.ndarray) -> np.ndarray:
        """(len(yaws), shifts): at the given yaw steps, every point of ``path`` on a cell of the raster ``ok``
        (``Route.within`` around the candidate, ``reach`` cells wider than the shifts on each side; points
        farther out are clipped to its rim). Each (yaw, point) reads a shifted window of it, to the nearest
        cell."""
        cfg, r = self.config, self.radius
        n = 2 * r + 1
        c, s = np.cos(self.yaws[yaws])[:, None], np.sin(self.yaws[yaws])[:, None]
        di = np.clip(np.rint((c * path[:, 0] - s * path[:, 1]) / cfg.cell_m).astype(np.int64), -reach, reach) + reach
        dj = np.clip(np.rint((s * path[:, 0] + c * path[:, 1]) / cfg.cell_m).astype(np.int64), -reach, reach) + reach
        out = np.empty((len(yaws), n, n), bool)
        for y in range(len(yaws)):
            np.logical_and.reduce([ok[a:a + n, b:b + n] for a, b in zip(di[y], dj[y])], out=out[y])
        return out.reshape(len(yaws), n * n)

    def _refined_yaw(self, y: int, e0: float, e1: float, e2: float) -> float:
        """The yaw between the grid's steps: the vertex of the parabola through step ``y``'s value ``e1`` and its
        neighbours' (``e0`` before, ``e2`` after), wrapped into (-pi, pi]."""
        curve = e0 - 2.0 * e1 + e2
        offset = float(np.clip(0.5 * (e0 - e2) / curve, -0.5, 0.5)) if curve < 0 else 0.0
        return float(wrap_angle(self.yaws[y] + offset * np.deg2rad(self.config.yaw_step_deg)))

    def _other_peaks(self, flat: np.ndarray, best, centre: np.ndarray, norm: float, pick=None) -> tuple:
        """Up to ``peaks - 1`` further fits of the excess volume ``flat`` (yaws, shifts), best first, each at least
        ``PEAK_SEPARATION`` (metres or degrees) from every fit already kept; greedy over the 256 best cells of
        ``pick`` (``flat`` with the fits a route gate forbids at -inf; default ``flat``). Each yaw is refined like
        the best fit's, through its neighbouring steps at the same shift."""
        want = self.config.peaks - 1
        if want <= 0:
            return ()
        values = (flat if pick is None else pick).ravel()
        top = np.argpartition(-values, min(256, values.size - 1))[:256]
        top = top[np.argsort(-values[top], kind="stable")]
        top = top[np.isfinite(values[top])]
        side, r, cell = 2 * self.radius + 1, self.radius, self.config.cell_m
        yi, rest = np.divmod(top, side * side)
        i, j = np.divmod(rest, side)
        xs, ys = (centre[0] + (i - r) * cell).tolist(), (centre[1] + (j - r) * cell).tolist()
        far2, turn = PEAK_SEPARATION[0] ** 2, np.deg2rad(PEAK_SEPARATION[1])
        kept = [best[1:]]
        out = []
        steps = len(flat)
        for f, x, y, a, k, cell_index in zip(top.tolist(), xs, ys, self.yaws[yi].tolist(), yi.tolist(),
                                             rest.tolist()):   # greedy on plain floats: the fastest here
            if any((x - kx) ** 2 + (y - ky) ** 2 < far2 and abs(math.remainder(a - ka, 2 * math.pi)) < turn
                   for kx, ky, ka in kept):
                continue
            yaw = self._refined_yaw(k, flat[k - 1, cell_index], flat[k, cell_index], flat[(k + 1) % steps, cell_index])
            out.append((_score(flat.flat[f], norm), x, y, yaw))
            kept.append((x, y, a))
            if len(out) == want:
                break
        return tuple(out)

    def rerank(self, points, candidates, candidate_points, spectra=None, route=None,
               heading: float | None = None, path=None, free=None,
               free_cell_m: float = FREE_CELL_M) -> list[tuple[object, Alignment]]:
        """``candidates`` (objects with a ``row`` and a ``position``, e.g. ``index.Candidate``), best first by
        descriptor, re-ordered by alignment score (ties keep the descriptor's order; with
        ``descriptor_weight`` w > 0 by score + w x the candidate's descriptor cosine, its ``score``, a tie-breaker
        between fits of near-equal score; with ``shift_weight`` s > 0 less s x |shift| / ``max_shift_m``).
        ``candidate_points(row)`` returns a candidate's compressed points (N, 3+F) in its box frame;
        ``spectra(row)``, when given (a ``CandidateSpectra`` of this verifier), its spectrum instead. ``route``,
        ``heading`` and ``path`` (the camera's, in the query box frame): the route gate's (``align``); ``free``:
        the query's free space (``QPC.free``, cells of ``free_cell_m``)."""
        q = self.query(points, heading, path, free, free_cell_m)
        spectrum = spectra or (lambda row: self.candidate(candidate_points(row)))
        scored = [(c, self.align(q, spectrum(c.row), c.position, route)) for c in candidates]
        w, sw = self.config.descriptor_weight, self.config.shift_weight / (self.config.max_shift_m or 1.0)

        def rank(k):   # the fit's score (+ w x the descriptor's cosine - the shift penalty), then the descriptor's
            candidate, alignment = scored[k]
            return -(alignment.score + w * getattr(candidate, "score", 0.0) - sw * math.hypot(*alignment.shift)), k

        order = sorted(range(len(scored)), key=rank)
        return [scored[k] for k in order]

    def verify(self, points, hits, candidate_points, spectra=None, route=None, heading: float | None = None,
               path=None, free=None, free_cell_m: float = FREE_CELL_M) -> tuple[list, list]:
        """A descriptor shortlist ``hits`` (best first) verified: its first ``top_k``, or with a screen
        (``screen_k`` > ``top_k``) the ``top_k`` of its first ``screen_k`` that the screener's coarse fits score
        best, go through ``rerank``. Returns that ranking and the rest of ``hits``: the screened-out ones in the
        screen's order, then those beyond it (``verified_answers(*verify(...))`` is a query's answer). Arguments
        as ``rerank``'s; ``spectra`` (a ``CandidateSpectra`` of this verifier) keeps the screen's spectra too."""
        k = self.config.top_k
        hits = list(hits)
        if self.screener is None or len(hits) <= k:
            return self.rerank(points, hits[:k], candidate_points, spectra, route, heading, path, free,
                               free_cell_m), hits[k:]
        screened = self.screener.rerank(points, hits[:self.config.screen_k], candidate_points,
                                        None if spectra is None else spectra.screen, route, heading, path, free,
                                        free_cell_m)
        kept = [c for c, _ in screened[:k]]
        ranked = self.rerank(points, kept, candidate_points, spectra, route, heading, path, free, free_cell_m)
        return ranked, [c for c, _ in screened[k:]] + hits[self.config.screen_k:]

    # ---- helpers

    def _structure(self, points, what: str) -> np.ndarray:
        p = np.asarray(points)
        if p.ndim != 2 or p.shape[1] < 3:
            raise ValueError(f"the {what} cloud must be (N, 3+) points in its box frame, got shape {p.shape}")
        p = p[np.isfinite(p[:, :3]).all(axis=1)]
        half = self.config.box_half_m
        if what == "query":   # a box at any yaw to the query's axes (a LiDAR query is cut in map axes)
            inside = (p[:, 0] ** 2 + p[:, 1] ** 2) <= 2.0 * half * half
        else:                 # a sub-map: the axis-aligned box
            inside = (np.abs(p[:, :2]) <= half).all(axis=1)
        keep = inside & (p[:, 2] > self.config.min_z_m)
        return np.ascontiguousarray(p[keep, :2], dtype=np.float32)

    def _crop(self, corr: np.ndarray) -> np.ndarray:
        """(yaws, n, n) circular correlation -> (yaws, 2r+1, 2r+1) over the shifts -r..r cells."""
        return corr[:, self._shifts[:, None], self._shifts[None, :]]

    def _grid(self, xy: np.ndarray) -> np.ndarray:
        g = np.zeros((self.n, self.n), np.float32)
        ij = np.floor(xy / self.config.cell_m).astype(np.int64) + self.n // 2
        ok = ((ij >= 0) & (ij < self.n)).all(axis=1)
        g[ij[ok, 0], ij[ok, 1]] = 1.0
        return g


class CandidateSpectra:
    """One map's candidate spectra (``BevVerifier.candidate`` of ``candidate_points(row)``), made on first use
    and kept for the ``size`` rows used last: the windows of a drive share most of their 50 candidates, and a
    server's queries share its map (a spectrum is ~26 KB, ~52 KB with the free-space term's raw grid). Call it with a
    row; thread-safe (a server verifies in worker threads)."""

    def __init__(self, verifier: BevVerifier, candidate_points, size: int = 256):
        if int(size) != size or size < 1:
            raise SettingError(f"CandidateSpectra size must be an integer >= 1, got {size!r}")
        self.verifier, self.candidate_points, self.size = verifier, candidate_points, int(size)
        # the screen's own spectra (~45% the size at 1.5 m cells): enough for one query's screen
        self.screen = (None if verifier.screener is None else
                       CandidateSpectra(verifier.screener, candidate_points, max(self.size, verifier.config.screen_k)))
        self._items: OrderedDict = OrderedDict()
        self._lock = threading.Lock()
        self.hits = self.misses = 0

    def __call__(self, row: int) -> np.ndarray:
        with self._lock:
            spectrum = self._items.get(row)
            if spectrum is not None:
                self._items.move_to_end(row)
                self.hits += 1
                return spectrum
        spectrum = self.verifier.candidate(self.candidate_points(row))   # outside the lock: reads the map file
        spectrum.setflags(write=False)                                    # shared by every caller
        with self._lock:
            self.misses += 1
            self._items[row] = spectrum
            self._items.move_to_end(row)
            while len(self._items) > self.size:
                self._items.popitem(last=False)
        return spectrum


def verified_answers(ranked, rest=()) -> list[dict]:
    """The answer entries of a re-ranked shortlist (``rerank``'s output), in its order, each
    ``Candidate.to_dict()`` plus ``verify_score``, ``aligned_position``, ``aligned_yaw`` and ``aligned_peaks``
    (None, None and [] where the fit aligned nothing, ``Alignment.aligned``: a client reads it as unverified);
    then the unverified ``rest`` of the shortlist as they were (the offline client and the QPC endpoint answer
    alike)."""
    def entry(c, a: Alignment) -> dict:
        if not a.aligned:
            return dict(c.to_dict(), verify_score=a.score, aligned_position=None, aligned_yaw=None, aligned_peaks=[])
        return dict(c.to_dict(), verify_score=a.score, aligned_position=list(a.position), aligned_yaw=a.yaw_rad,
                    aligned_peaks=[[pk[0], round(pk[1], 3), round(pk[2], 3), round(pk[3], 5)] for pk in a.peaks])

    return [entry(c, a) for c, a in ranked] + [h.to_dict() for h in rest]


def _divides_circle(step_deg: float) -> bool:
    """Whether a positive yaw step (degrees) goes round 360 in a whole number of steps, as many as
    ``np.arange(0, 360, step)`` makes (the step from the last yaw back to 0 is as long as the others)."""
    steps = round(360.0 / step_deg)
    return steps >= 1 and abs(steps * step_deg - 360.0) <= 1e-9 * 360.0 and math.ceil(360.0 / step_deg) == steps


def _score(excess, norm: float) -> float:
    """An excess overlap as a score: divided by the query's occupied cells (``norm`` = 1 / cells), in [0, 1]."""
    return round(min(max(float(excess) * norm, 0.0), 1.0), 6)


def wrap_angle(a):
    """Angles (radians) wrapped into (-pi, pi]."""
    return np.angle(np.exp(1j * np.asarray(a, dtype=np.float64)))


def _fft_size(n: int) -> int:
    """The smallest even 2^a 3^b 5^c >= n (fast for numpy's pocketfft)."""
    while True:
        m = n
        for p in (2, 3, 5):
            while m % p == 0:
                m //= p
        if m == 1 and n % 2 == 0:
            return n
        n += 1


class SequenceFilter:
    """Consecutive query windows of one drive, verified, agree with each other: the same VO frame gives them the
    same yaw to the map, and their box centres move by what the VO travelled. ``update`` adds to each hypothesis
    (a fit: position and yaw in the map) of the current window ``gamma`` times the best value of an earlier
    window's hypothesis it agrees with: yaw within ``yaw_tol_deg``, position within ``position_tol_m`` of where
    the VO's travel since then puts it. The last ``memory`` windows count, the value of one ``a`` windows before
    the previous weighted by ``decay ** a`` and its tolerance grown by ``1 + tol_growth * a`` (drift), so that a
    window whose right fit is missing does not break the chain. Causal: it uses past windows only, so a streaming
    client applies it as windows complete.

    Chosen on the validation twins 03, 05 and 08 (all windows in drive order; see ``tools/export/README.md``).
    Session 8's filter (the previous window only, each candidate's best fit, the 5 a client receives) took R@1
    from 88.9 / 55.5 / 22.4 to 92.6 / 61.8 / 29.8 (sum 184.2); session 9's (10 windows, the 6 distinct fits of
    each of the 25 verified candidates) to 96.3 / 76.4 / 59.6 (232.3), and over the top 50 at 10-degree yaws (the
    defaults) to 100.0 / 90.0 / 79.5 (269.5). It helps most where single windows are
    ambiguous: a grid of streets fits many places, a sequence of them few."""

    def __init__(self, gamma: float = 0.7, position_tol_m: float = 5.0, yaw_tol_deg: float = 15.0,
                 memory: int = 10, decay: float = 0.9, tol_growth: float = 0.3):
        if not finite(gamma) or not 0.0 <= gamma < 1.0:
            raise SettingError(f"SequenceFilter gamma must be in [0, 1), got {gamma!r}")
        for name, value in (("position_tol_m", position_tol_m), ("yaw_tol_deg", yaw_tol_deg)):
            if not finite(value) or value <= 0:   # a NaN tolerance agrees with nothing: the filter would be off
                raise SettingError(f"SequenceFilter tolerances must be finite and > 0, got {name}={value!r}")
        if not finite(memory) or int(memory) != memory or memory < 1:
            raise SettingError(f"SequenceFilter needs memory >= 1 windows (an integer), got memory={memory!r}")
        if not finite(decay) or not 0.0 < decay <= 1.0 or not finite(tol_growth) or tol_growth < 0:
            raise SettingError(f"SequenceFilter needs decay in (0, 1] and a finite tol_growth >= 0, got "
                               f"decay={decay!r}, tol_growth={tol_growth!r}")
        self.gamma, self.position_tol_m, self.yaw_tol = gamma, position_tol_m, np.deg2rad(yaw_tol_deg)
        self.memory, self.decay, self.tol_growth = int(memory), decay, tol_growth
        self._past = []            # the last windows, oldest first: (positions (H, 2), yaws (H,), values (H,), travel)
        self._travel = np.zeros(2)  # the VO's travel summed since the chain began (box frame)

    def reset(self) -> None:
        """Forget the past (a new drive, or the VO restarted in a new frame)."""
        self._past, self._travel = [], np.zeros(2)

    def update(self, positions, yaws, scores, motion=None) -> np.ndarray:
        """``positions`` (H, 2+) aligned positions, ``yaws`` (H,) aligned yaws, ``scores`` (H,) verification
        scores of the current window's hypotheses; ``motion`` (2,) the VO displacement of the box centre since the
        previous window, in the box frame (None: the chain is broken, nothing earlier agrees). Returns (H,)
        values."""
        values = np.asarray(scores, dtype=np.float64).reshape(-1).copy()
        p = np.asarray(positions, dtype=np.float64).reshape(len(values), -1)[:, :2] if len(values) else np.zeros((0, 2))
        y = np.asarray(yaws, dtype=np.float64).reshape(-1)
        if motion is None:
            self.reset()
        else:
            self._travel = self._travel + np.asarray(motion, dtype=np.float64)[:2]
        support = np.zeros(len(values))
        for age, (p0, y0, v0, travel0) in enumerate(reversed(self._past)):
            if not len(values) or not len(v0):
                continue
            c, s = np.cos(y0), np.sin(y0)
            m = self._travel - travel0
            expected = p0 + np.stack([c * m[0] - s * m[1], s * m[0] + c * m[1]], axis=1)   # (H0, 2)
            near = (np.linalg.norm(p[:, None, :] - expected[None], axis=2)
                    < self.position_tol_m * (1.0 + self.tol_growth * age))
            same_yaw = np.abs(wrap_angle(y[:, None] - y0[None])) < self.yaw_tol
            support = np.maximum(support, self.decay ** age * np.where(near & same_yaw, v0[None], 0.0).max(axis=1))
        values += self.gamma * support
        self._past = (self._past + [(p, y, values, self._travel.copy())])[-self.memory:]
        return values.copy()   # the filter keeps its own

    def rank(self, candidate_peaks, motion=None) -> tuple[np.ndarray, np.ndarray, list]:
        """One window's verified candidates through ``update``: ``candidate_peaks`` holds each candidate's fits
        (``Alignment.peaks``, ``Match.aligned_peaks``: (score, x, y, yaw) each); every fit is a hypothesis and a
        candidate's value is its best fit's. A fit of score 0 (no better than an arbitrary placement, or the one a
        route gate left a candidate) is no hypothesis: it neither gains nor gives support, and its candidate goes
        last (value -inf) with that fit as its winner. Returns the candidates' order (best first, ties keep the
        given order), their values and the winning fit of each."""
        owner = np.array([i for i, fits in enumerate(candidate_peaks) for _ in fits], dtype=np.int64)
        peaks = np.array([pk for fits in candidate_peaks for pk in fits], dtype=np.float64).reshape(-1, 4)
        live = peaks[:, 0] > 0
        values = np.full(len(peaks), -np.inf)
        values[live] = self.update(peaks[live, 1:3], peaks[live, 3], peaks[live, 0], motion)
        best = np.full(len(candidate_peaks), -np.inf)
        winner = [None] * len(candidate_peaks)
        for h in np.argsort(-values, kind="stable"):
            if winner[owner[h]] is None:
                best[owner[h]], winner[owner[h]] = values[h], tuple(peaks[h])
        return np.argsort(-best, kind="stable"), best, winner
