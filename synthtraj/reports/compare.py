"""Realism report: how close a synthetic shard set is to a real one, statistic by statistic.

`compare(real_dir, synthetic_dir)` measures both sets and, for every statistic, gives the two distributions'
median, p5 and p95 and their Wasserstein-1 distance (W1, in the statistic's unit; exact, from the two
empirical CDFs). A **reference** beside it is the same distance between two halves of REAL: split by drive
(the `video` tag that `convert` writes) with the halves' sample counts balanced, or random halves (seeded)
where the samples carry no drive. It tells what "as close as real data is to itself" means. Scalar shares have
no distribution: they get the two values, their difference (synthetic - real) and, as reference, the absolute
difference between the two halves.

Statistics (canonical frame, 10 Hz, metres; `CompareConfig` holds every threshold):

*motion*, over each 6 s trajectory = the past (20 points) followed by one future (40 points), so a sample with
F futures gives F trajectories (`futures="each"`, the default; `"own"`: only the first future, the vehicle's
own, so a sample gives one trajectory as a real one does). Samples tagged `zeroed=true` (MANTRA's loader
zeroed their past and future, `convert --protocol mantra`) give none: their trajectories are not measurements.
- `speed` m/s: |p[t+1] - p[t]| * 10 over every step.
- `acceleration` m/s²: difference of consecutive speeds * 10 over every step.
- `yaw_rate` deg/s: wrapped heading change between consecutive steps * 10, where both steps are at least
  `moving` (2 m/s) fast (a still vehicle's heading is tracking noise).
- `net_turn` deg: |wrapped heading of the last moving step - that of the first|, per trajectory with two or
  more moving steps.
- `turn_persistence` (a correlation, reported like a share): Pearson correlation of the heading change of
  one second and the next. Points p[9], p[19], ..., p[59] cut a trajectory into five 1 s chords; the heading
  change between consecutive chords gives four changes per trajectory and three (change, next change) pairs,
  kept where the three chords are each at least `moving` * 1 s long. 1 = a turn goes on, 0 = no memory.
- `speed_persistence` (a correlation, like `turn_persistence`): Pearson correlation of the speed change of one
  second and the next, over the same chords and pairs (chord speed = chord length / 1 s). 1 = a vehicle that
  speeds up or slows down goes on doing so, 0 = no memory, below 0 = speed changes that undo themselves.
- `stop_and_go` (share): trajectories with two moving steps that have a step slower than `still` (0.5 m/s)
  between their first and last moving step.
- `fast_speed_change` m/s: on trajectories whose past's last second (p[9] -> p[19]) averages at least `fast`
  (15 m/s), the speed of the future's last second (p[49] -> p[59]) minus that one: whether fast vehicles keep
  their speed over the 4 s (a chain regresses towards its mean speed; real fast drives stay fast).
- `slow_past` (share): samples whose past is slower than `slow_past` (1 m/s) on average (path length / 1.9 s).
  Zeroed pasts count (they are still: MANTRA zeroes pasts whose x and y variances are below 0.1 m²).

*maps* (360 x 360 labels, 0.5 m per pixel, the present at pixel (180, 180)), every sample:
- `road_share`, `sidewalk_share`: share of the map's pixels labelled road (1), sidewalk (2).
- road area: the morphological closing of road | sidewalk with a square kernel of `closing_px` (13 px,
  6.5 m): it closes gaps up to about 6 m wide inside and between road pixels, not the blocks between roads.
  A **hole** is a background pixel of the road area; holes are its 4-connected components.
- `road_width` m: along the map row through the present (across the direction of travel), the run of road
  area that is not sidewalk and holds the present; samples whose present is outside it are left out.
- `hole_share_0_30`, `_30_60`, `_60_90` (share): hole pixels / road-area pixels at 0-30, 30-60, 60-90 m from
  the present, pooled over the set.
- `hole_size` m²: the area of every hole (component) of every map.

*futures*:
- `futures`: futures per sample.
- `endpoint_spread` m: the largest distance between two futures' end points, on samples with two or more.
- `other_road` (share): extra futures (all but the first, the vehicle's own) that leave on another road: their
  end point lies more than `other_road_m` (6 m, a lane) from the vehicle's own future, that is its 40-point
  path prolonged straight for `prolong_m` (100 m) along its last second's heading (so a faster or slower copy
  of the own future counts as the same road).
Real KITTI samples have one future: the spread and other-road statistics are n/a there (null in JSON) and
`futures` is 1 everywhere.

*maps along the path* (each sample's 6 s path: its past and its own, first, future; a point's nearest pixel):
- `past_on_road`, `future_on_road` (share): past / future points on a road pixel, pooled over the samples that
  move (mean speed over the 6 s at least `still`).
- `road_disc` (share): road pixels / pixels of the disc of `disc_m` (20 m) around the present, mean over maps.
- label shares by ring (report key `label_rings`): background, road and sidewalk pixels / pixels of each ring
  `label_rings` (0-5, 5-10, 10-20, 20-30, 30-45, 45-60, 60-90 m, 90+ m: the map's corners), pooled over maps.

*two-sample tests* (report key `two_sample`; synthtraj/reports/c2st.py): a classifier is trained to tell real
samples from synthetic ones; its 5-fold balanced accuracy on equal counts (at most `c2st_samples` per side,
drawn by `seed`) is 0.5 where it cannot tell them apart. Two families (gradient boosting, logistic regression
on standardised features) judge each test; the higher is the headline. The same test between the two halves of
REAL is its reference. Each test is also run per speed bin (mean speed over the 6 s: `speed_bins`; with its
reference) and on each feature group alone. A real drive's samples stay in one cross-validation fold: its
overlapping windows and its map are near copies of each other, which a classifier would otherwise recognise.
- `trajectory`: per sample the 6 s path's 59 step speeds, 58 accelerations and 58 heading changes of
  consecutive steps both at least `moving` fast (0 elsewhere); groups: the past's steps, the future's, speed
  (speeds and accelerations), heading.
- `map`: the background, road and sidewalk shares of each cell of `cell_rings` (0, 5, 10, 20, 30, 60, 90 m) x
  `cell_sectors` (8 of 45 deg, the first centred on the direction of travel); groups: each ring, each label.

*memorisation guard* (report key `memorisation`): the median distance from each synthetic 6 s path to its
nearest real path (root mean square of the 60 point distances, canonical frame), beside the same for real
paths the generator never saw, per speed bin; `memorised` is true when synthetic's moving paths are the
closer. With `--held-out DIR` (real samples the chain was not fitted on: `convert --split val --val-drives
...` beside a chain fitted without those drives) the index is REAL, the chain's training windows, and DIR the
held-out set. Without it the index is the first real half and the held-out set the second; a chain fitted on
all of REAL saw both, so this design is conservative (a faithful generator can come out closer).
"""

from __future__ import annotations

import functools
import itertools
import multiprocessing
import os
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import cv2
import numpy as np

from synthtraj.errors import SynthtrajError
from synthtraj.geometry import FPS, FUTURE_LEN, MAP_RES, MAP_SIZE, PAST_LEN, wrap_degrees
from synthtraj.reports.drawing import Axes, draw_axes, nice_ticks

REPORT_FORMAT = "synthtraj-compare"
REPORT_VERSION = 1
CENTRE = MAP_SIZE // 2  # pixel of the present


@dataclass
class CompareConfig:
    """Thresholds of the statistics (ours; see the module docstring)."""

    moving: float = 2.0  # m/s: steps at least this fast have a heading (yaw rate, net turn, persistence)
    still: float = 0.5  # m/s: slower steps are stopped (stop-and-go)
    slow_past: float = 1.0  # m/s: mean past speed below which a past is slow
    fast: float = 15.0  # m/s: pasts whose last second is at least this fast give fast_speed_change
    closing_px: int = 13  # px, kernel of the closing that makes the road area (6.5 m)
    bands: tuple[float, ...] = (0.0, 30.0, 60.0, 90.0)  # m from the present, hole-share bands
    other_road_m: float = 6.0  # m, an extra future ending farther than this from the own path: another road
    prolong_m: float = 100.0  # m, the own future is prolonged straight this far
    futures: str = "each"  # motion over the past + "each" future, or + the "own" (first) future only
    seed: int = 0  # random halves when REAL carries no drive tag; the two-sample tests' draws and folds
    batch: int = 500  # samples measured at once (memory: about 0.2 MB per sample)
    # two-sample tests (synthtraj/reports/c2st.py), map statistics along the path, memorisation guard
    c2st_samples: int = 2000  # rows per side at most in a two-sample test (equal counts, drawn by `seed`)
    c2st_folds: int = 5  # cross-validation folds of a two-sample test
    c2st_least: int = 50  # rows per side below which a two-sample test is n/a
    speed_bins: tuple[float, ...] = (0.5, 5.0)  # m/s, mean speed over the 6 s: < 0.5, 0.5-5, >= 5
    cell_rings: tuple[float, ...] = (0.0, 5.0, 10.0, 20.0, 30.0, 60.0, 90.0)  # m, rings of the map test
    cell_sectors: int = 8  # sectors of the map test, the first centred on the direction of travel (+y)
    label_rings: tuple[float, ...] = (0.0, 5.0, 10.0, 20.0, 30.0, 45.0, 60.0, 90.0)  # m, label shares by ring
    disc_m: float = 20.0  # m, radius of the disc around the present whose road share is reported
    guard_samples: int = 4000  # paths per set that the memorisation guard queries


@dataclass(frozen=True)
class Statistic:
    """How one statistic is named, reduced and shown. kind "distribution" (W1) or "share" (one value)."""

    name: str
    group: str
    unit: str
    kind: str
    title: str
    log: bool = False  # PNG: histogram over log10 of the values


STATISTICS = [
    Statistic("speed", "motion", "m/s", "distribution", "speed"),
    Statistic("acceleration", "motion", "m/s^2", "distribution", "acceleration"),
    Statistic("yaw_rate", "motion", "deg/s", "distribution", "yaw rate (moving)"),
    Statistic("net_turn", "motion", "deg", "distribution", "net turn over 6 s"),
    Statistic("turn_persistence", "motion", "corr", "share", "turn persistence"),
    Statistic("speed_persistence", "motion", "corr", "share", "speed persistence"),
    Statistic("stop_and_go", "motion", "share", "share", "stop-and-go"),
    Statistic("slow_past", "motion", "share", "share", "past < 1 m/s"),
    Statistic("fast_speed_change", "motion", "m/s", "distribution", "speed change over 4 s, pasts >= 15 m/s"),
    Statistic("road_share", "maps", "share", "distribution", "road share"),
    Statistic("sidewalk_share", "maps", "share", "distribution", "sidewalk share"),
    Statistic("road_width", "maps", "m", "distribution", "road width at present"),
    Statistic("hole_share_0_30", "maps", "share", "share", "holes 0-30 m"),
    Statistic("hole_share_30_60", "maps", "share", "share", "holes 30-60 m"),
    Statistic("hole_share_60_90", "maps", "share", "share", "holes 60-90 m"),
    Statistic("hole_size", "maps", "m^2", "distribution", "hole size", log=True),
    Statistic("past_on_road", "maps", "share", "share", "past points on road (moving)"),
    Statistic("future_on_road", "maps", "share", "share", "future points on road (moving)"),
    Statistic("road_disc", "maps", "share", "share", "road share of the disc around the present"),
    Statistic("futures", "futures", "count", "distribution", "futures per sample"),
    Statistic("endpoint_spread", "futures", "m", "distribution", "end-point spread"),
    Statistic("other_road", "futures", "share", "share", "extra futures on another road"),
]
BY_NAME = {s.name: s for s in STATISTICS}


@dataclass
class Measures:
    """Raw measurements of a set: per statistic, the values (n,) or (n, 2) and the sample each belongs to."""

    values: dict[str, np.ndarray] = field(default_factory=dict)
    owner: dict[str, np.ndarray] = field(default_factory=dict)  # (n,) int64, the sample's position in the set
    groups: list[str] = field(default_factory=list)  # per sample: its drive ("" when untagged)
    zeroed: int = 0  # samples left out of the 6 s motion statistics

    @property
    def n(self) -> int:
        return len(self.groups)

    def subset(self, keep: np.ndarray) -> Measures:
        """The measurements of the samples where keep (n,) bool is True."""
        return Measures({k: v[keep[self.owner[k]]] for k, v in self.values.items()},
                        {k: o[keep[o]] for k, o in self.owner.items()},
                        [g for g, k in zip(self.groups, keep) if k])


# ------------------------------------------------------------------------------------------------ measuring
def motion(tracks: np.ndarray, cfg: CompareConfig) -> dict[str, np.ndarray]:
    """Per-trajectory motion measurements. tracks (T, 60, 2) metres at 10 Hz -> name: values with T rows
    (per step quantities stay 2-D with NaN where a step does not count)."""
    d = np.diff(tracks, axis=1)  # (T, 59, 2)
    speed = np.linalg.norm(d, axis=-1) * FPS  # (T, 59) m/s
    accel = np.diff(speed, axis=1) * FPS  # (T, 58) m/s²
    h = np.rad2deg(np.arctan2(d[..., 1], d[..., 0]))  # (T, 59) deg
    moving = speed >= cfg.moving
    yaw = np.where(moving[:, 1:] & moving[:, :-1], wrap_degrees(np.diff(h, axis=1)) * FPS, np.nan)  # (T, 58)
    steps = np.arange(speed.shape[1])
    first = np.where(moving, steps, speed.shape[1]).min(1)  # (T,)
    last = np.where(moving, steps, -1).max(1)
    ok = last > first
    rows = np.arange(len(tracks))
    turn = np.abs(wrap_degrees(h[rows, np.maximum(last, 0)] - h[rows, np.minimum(first, speed.shape[1] - 1)]))
    inside = (steps > first[:, None]) & (steps < last[:, None])
    stop_go = ((speed < cfg.still) & inside).any(1).astype(np.float64)
    # Turn persistence: five 1 s chords between p[9], p[19], ..., p[59]; (change, next change) pairs.
    c = np.diff(tracks[:, PAST_LEN - 11 :: FPS], axis=1)  # (T, 5, 2)
    ch = np.rad2deg(np.arctan2(c[..., 1], c[..., 0]))
    long = np.linalg.norm(c, axis=-1) >= cfg.moving * 1.0  # (T, 5)
    dh = wrap_degrees(np.diff(ch, axis=1))  # (T, 4)
    pair_ok = long[:, :-2] & long[:, 1:-1] & long[:, 2:]  # (T, 3)
    pairs = np.stack([dh[:, :-1], dh[:, 1:]], axis=-1)  # (T, 3, 2)
    pairs = np.where(pair_ok[..., None], pairs, np.nan)
    chord = np.linalg.norm(c, axis=-1) / 1.0  # (T, 5) m/s; chord 0 is the past's last second, 4 the future's
    dv = np.diff(chord, axis=1)  # (T, 4) m/s per second
    # (T, 3, 2)
    speed_pairs = np.where(pair_ok[..., None], np.stack([dv[:, :-1], dv[:, 1:]], axis=-1), np.nan)
    keeps = np.where(chord[:, 0] >= cfg.fast, chord[:, 4] - chord[:, 0], np.nan)  # (T,)
    return {"speed": speed, "acceleration": accel, "yaw_rate": yaw, "net_turn": np.where(ok, turn, np.nan),
            "stop_and_go": np.where(ok, stop_go, np.nan), "turn_persistence": pairs,
            "speed_persistence": speed_pairs, "fast_speed_change": keeps}


def _band_index(cfg: CompareConfig) -> np.ndarray:
    """(360, 360) int: the distance band of each pixel from the present, -1 outside every band."""
    ax = (np.arange(MAP_SIZE) - CENTRE) * MAP_RES
    dist = np.hypot(ax[:, None], ax[None, :])
    band = np.searchsorted(np.asarray(cfg.bands), dist, side="right") - 1
    return np.where(dist < cfg.bands[-1], band, -1)


def map_measures(maps: np.ndarray,
                 cfg: CompareConfig) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """maps (B, 360, 360) uint8 -> (per-sample values by name, hole sizes m² (H,), their sample rows (H,)).

    Per-sample: road and sidewalk shares (B,), road width at the present (B,) m (NaN when the present is
    outside the road area) and per band the (hole pixels, road-area pixels) counts (B, 2)."""
    kernel = np.ones((cfg.closing_px, cfg.closing_px), np.uint8)
    band = _band_index(cfg)
    bands = [(band == k).view(np.uint8) * 255 for k in range(len(cfg.bands) - 1)]  # 0/255 masks
    counts = np.empty((len(maps), len(bands), 2), np.float64)  # per sample and band: hole, road-area pixels
    lane = np.empty((len(maps), MAP_SIZE), bool)  # the row through the present: road area, not sidewalk
    sizes, rows = [], []
    for b, m in enumerate(maps):  # whole-image cv2 operations, one map at a time (cache-sized)
        area = cv2.morphologyEx(cv2.compare(m, 0, cv2.CMP_GT), cv2.MORPH_CLOSE, kernel)  # 0/255
        hole = cv2.bitwise_and(area, cv2.compare(m, 0, cv2.CMP_EQ))
        for k, mask in enumerate(bands):
            counts[b, k] = (cv2.countNonZero(cv2.bitwise_and(hole, mask)),
                            cv2.countNonZero(cv2.bitwise_and(area, mask)))
        n, labels = cv2.connectedComponents(hole, connectivity=4)
        sizes.append(np.bincount(labels[hole > 0], minlength=n)[1:])
        rows.append(np.full(n - 1, b))
        lane[b] = (area[CENTRE] > 0) & (m[CENTRE] != 2)
    out = {"road_share": np.count_nonzero(maps == 1, axis=(1, 2)) / MAP_SIZE**2,
           "sidewalk_share": np.count_nonzero(maps == 2, axis=(1, 2)) / MAP_SIZE**2}
    for k, (lo, hi) in enumerate(zip(cfg.bands[:-1], cfg.bands[1:])):
        out[f"hole_share_{lo:.0f}_{hi:.0f}"] = counts[:, k]
    cols = np.arange(MAP_SIZE)
    left = np.where(~lane & (cols <= CENTRE), cols, -1).max(1)  # last column outside, left of the present
    right = np.where(~lane & (cols >= CENTRE), cols, MAP_SIZE).min(1)
    out["road_width"] = np.where(lane[:, CENTRE], (right - left - 1) * MAP_RES, np.nan)
    return out, np.concatenate(sizes) * MAP_RES**2, np.concatenate(rows)


LABELS = ("background", "road", "sidewalk")  # map label values 0, 1, 2


def track_features(tracks: np.ndarray, cfg: CompareConfig) -> np.ndarray:
    """Features of the trajectory two-sample test. tracks (T, 60, 2) metres at 10 Hz -> (T, 175) float32: the
    59 step speeds m/s, the 58 accelerations m/s² and the 58 heading changes deg/s of consecutive steps both
    at least `moving` fast (0 elsewhere), in this order (`track_groups` names the columns)."""
    d = np.diff(tracks, axis=1)  # (T, 59, 2)
    speed = np.linalg.norm(d, axis=-1) * FPS
    h = np.rad2deg(np.arctan2(d[..., 1], d[..., 0]))
    moving = speed >= cfg.moving
    turn = np.where(moving[:, 1:] & moving[:, :-1], wrap_degrees(np.diff(h, axis=1)) * FPS, 0.0)
    return np.concatenate([speed, np.diff(speed, axis=1) * FPS, turn], axis=1).astype(np.float32)


def track_groups() -> dict[str, np.ndarray]:
    """Columns of `track_features` by feature group: the past's steps (columns whose points all lie at or
    before the present), the future's (the others), speed (speeds, accelerations), heading (its changes)."""
    steps = PAST_LEN + FUTURE_LEN - 1  # 59
    last = np.concatenate([np.arange(steps) + 1, np.arange(steps - 1) + 2, np.arange(steps - 1) + 2])  # point
    col = np.arange(len(last))
    past = last <= PAST_LEN - 1
    speed = col < 2 * steps - 1
    return {"past": col[past], "future": col[~past], "speed": col[speed], "heading": col[~speed]}


@functools.lru_cache(maxsize=8)
def _pixel_polar() -> tuple[np.ndarray, np.ndarray]:
    """(360, 360) distance m of each pixel from the present and its angle deg in [0, 360), counter-clockwise
    from the direction of travel (+y)."""
    ax = (np.arange(MAP_SIZE) - CENTRE) * MAP_RES
    x, y = ax[None, :], ax[:, None]  # column -> x, row -> y
    angle = np.mod(np.rad2deg(np.arctan2(np.broadcast_to(y, (MAP_SIZE, MAP_SIZE)), x)) - 90.0, 360.0)
    return np.hypot(x, y), angle


@functools.lru_cache(maxsize=8)
def _cell_index(rings: tuple[float, ...], sectors: int) -> tuple[np.ndarray, int]:
    """((360, 360) int64 cell of each pixel = ring * sectors + sector, `n` outside the last ring; n cells)."""
    dist, angle = _pixel_polar()
    ring = np.searchsorted(np.asarray(rings), dist, side="right") - 1
    sector = (np.mod(angle + 180.0 / sectors, 360.0) // (360.0 / sectors)).astype(np.int64) % sectors
    n = (len(rings) - 1) * sectors
    return np.where(dist < rings[-1], ring * sectors + sector, n), n


@functools.lru_cache(maxsize=8)
def _regions(rings: tuple[float, ...], sectors: int, edges: tuple[float, ...], disc_m: float
             ) -> tuple[np.ndarray, tuple[int, int, int]]:
    """(360, 360) int64 joint region of each pixel, (n cells + 1, label rings, 2) flattened: its cell of the
    map test (`_cell_index`, n outside), its label ring (k for edges[k] <= distance < edges[k + 1], the last
    ring open) and whether it lies inside the disc of disc_m; and that shape."""
    dist = _pixel_polar()[0]
    cell, n = _cell_index(rings, sectors)
    ring = np.searchsorted(np.asarray(edges[1:]), dist, side="right")
    shape = (n + 1, len(edges), 2)
    return (cell * shape[1] + ring) * 2 + (dist < disc_m), shape


def map_cells(maps: np.ndarray, cfg: CompareConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """maps (B, 360, 360) uint8 labels 0..2 -> (label shares of the map test's cells (B, cells * 3) float32,
    column cell * 3 + label; pixel counts per label ring and label (B, rings * 3); road share of the disc of
    `disc_m` around the present (B,)). One bincount of (region, label) per 32 maps."""
    region, shape = _regions(tuple(cfg.cell_rings), cfg.cell_sectors, tuple(cfg.label_rings), cfg.disc_m)
    k, size = len(LABELS), int(np.prod(shape)) * len(LABELS)
    flat = region.reshape(-1) * k
    counts = np.empty((len(maps), *shape, k), np.int64)
    for lo in range(0, len(maps), 32):
        m = maps[lo : lo + 32].reshape(-1, MAP_SIZE * MAP_SIZE)
        idx = flat[None] + m + size * np.arange(len(m))[:, None]
        c = np.bincount(idx.reshape(-1), minlength=size * len(m))
        counts[lo : lo + len(m)] = c.reshape(-1, *shape, k)
    cells = counts[:, :-1].sum((2, 3))  # (B, n, 3)
    shares = (cells / np.maximum(cells.sum(-1, keepdims=True), 1)).reshape(len(maps), -1).astype(np.float32)
    disc = counts[:, :, :, 1].sum((1, 2))  # (B, 3)
    return shares, counts.sum((1, 3)).reshape(len(maps), -1), disc[:, 1] / np.maximum(disc.sum(1), 1)


def on_road(maps: np.ndarray, paths: np.ndarray) -> np.ndarray:
    """maps (B, 360, 360) uint8, paths (B, 60, 2) canonical metres -> (B, 4) counts: past points on a road
    pixel, past points on the map, then the same for the future's points (the pixel nearest each point)."""
    px = np.rint(CENTRE + paths / MAP_RES).astype(np.int64)  # (B, 60, 2) column, row
    inside = ((px >= 0) & (px < MAP_SIZE)).all(-1)
    px = np.clip(px, 0, MAP_SIZE - 1)
    road = (maps[np.arange(len(maps))[:, None], px[..., 1], px[..., 0]] == 1) & inside  # (B, 60)
    return np.stack([road[:, :PAST_LEN].sum(1), inside[:, :PAST_LEN].sum(1),
                     road[:, PAST_LEN:].sum(1), inside[:, PAST_LEN:].sum(1)], axis=1).astype(np.float64)


def future_measures(futures: list[np.ndarray], cfg: CompareConfig) -> dict[str, np.ndarray]:
    """futures: per sample (F, 40, 2) metres -> futures per sample (B,), end-point spread (B,) (NaN with one
    future), and other-road flags of the extra futures (E,) with their sample rows (E,) under
    "other_road_row"."""
    count = np.array([len(f) for f in futures])
    ends = [f[:, -1].astype(np.float64) for f in futures]
    spread = np.array([np.linalg.norm(e[:, None] - e[None], axis=-1).max() if len(e) > 1 else np.nan
                       for e in ends])
    multi = np.flatnonzero(count > 1)
    if len(multi) == 0:
        return {"futures": count.astype(np.float64), "endpoint_spread": spread,
                "other_road": np.zeros(0), "other_road_row": np.zeros(0, np.int64)}
    own = np.stack([futures[b][0] for b in multi]).astype(np.float64)  # (M, 40, 2)
    tail = own[:, -1] - own[:, -1 - FPS]  # last second's direction (M, 2)
    norm = np.linalg.norm(tail, axis=1, keepdims=True)
    tail = np.where(norm > 1e-6, tail / np.maximum(norm, 1e-9), 0.0)
    path = np.concatenate([own, (own[:, -1] + cfg.prolong_m * tail)[:, None]], axis=1)  # (M, 41, 2)
    extra_row = np.concatenate([np.full(count[b] - 1, k) for k, b in enumerate(multi)])  # into multi
    extra_end = np.concatenate([ends[b][1:] for b in multi])  # (E, 2)
    a, s = path[extra_row, :-1], np.diff(path, axis=1)[extra_row]  # (E, 40, 2) segment starts and vectors
    t = np.clip(((extra_end[:, None] - a) * s).sum(-1) / np.maximum((s * s).sum(-1), 1e-12), 0.0, 1.0)
    dist = np.linalg.norm(a + t[..., None] * s - extra_end[:, None], axis=-1).min(1)  # (E,) m
    return {"futures": count.astype(np.float64), "endpoint_spread": spread,
            "other_road": (dist > cfg.other_road_m).astype(np.float64), "other_road_row": multi[extra_row]}


def _put(m: Measures, name: str, v: np.ndarray, rows: np.ndarray) -> None:
    """Store values (n,) or (n, 2) of samples rows (n,), leaving out rows with a NaN."""
    keep = ~np.isnan(v).reshape(len(v), -1).any(1) if len(v) else np.zeros(0, bool)
    m.values[name], m.owner[name] = v[keep], rows[keep]


def _put_motion(m: Measures, tracks: np.ndarray, rows: np.ndarray, past: np.ndarray, past_rows: np.ndarray,
                cfg: CompareConfig) -> None:
    """The motion statistics of trajectories (T, 60, 2) of samples rows (T,) and pasts (P, 20, 2) of samples
    past_rows (P,)."""
    for name, v in motion(tracks, cfg).items():  # (T,), (T, steps) or (T, 3, 2): flatten to rows
        per = v.shape[1] if v.ndim > 1 else 1
        _put(m, name, v.reshape(len(v) * per, *v.shape[2:]), np.repeat(rows, per))
    pace = np.linalg.norm(np.diff(past, axis=1), axis=-1).sum(1) / ((PAST_LEN - 1) / FPS)  # (P,) m/s
    _put(m, "slow_past", (pace < cfg.slow_past).astype(np.float64), past_rows)


def _put_two_sample(m: Measures, maps: np.ndarray, past: np.ndarray, futures: list[np.ndarray],
                    live: np.ndarray, rows: np.ndarray, cfg: CompareConfig) -> None:
    """The two-sample tests' features, the on-road and ring statistics and the memorisation guard's paths of a
    batch: maps (B, 360, 360), pasts (B, 20, 2), futures per sample; live (L,) the samples with motion."""
    own = np.zeros((0, PAST_LEN + FUTURE_LEN, 2))
    if len(live):
        own = np.stack([np.concatenate([past[b], futures[b][0]]) for b in live]).astype(np.float64)  # L,60,2
    pace = np.linalg.norm(np.diff(own, axis=1), axis=-1).sum(1) / ((PAST_LEN + FUTURE_LEN - 1) / FPS)  # m/s
    _put(m, "mean_speed", pace, rows[live])
    _put(m, "c2st_track", track_features(own, cfg), rows[live])
    _put(m, "path", own.reshape(len(own), -1).astype(np.float32), rows[live])
    counts = np.where((pace >= cfg.still)[:, None], on_road(maps[live], own), np.nan)  # moving samples only
    _put(m, "past_on_road", counts[:, :2], rows[live])
    _put(m, "future_on_road", counts[:, 2:], rows[live])
    cells, ring_counts, disc = map_cells(maps, cfg)
    _put(m, "c2st_map", cells, rows)
    _put(m, "label_rings", ring_counts, rows)
    _put(m, "road_disc", disc, rows)


def measure_tracks(tracks: np.ndarray, groups: list[str], cfg: CompareConfig | None = None) -> Measures:
    """The motion statistics alone of 6 s trajectories (T, 60, 2) metres at 10 Hz (any frame), one per sample,
    with their drives (T,) ("" when unknown); for chain output and raw tracks (bench/kinematics.py)."""
    cfg = cfg or CompareConfig()
    m = Measures(groups=list(groups))
    rows = np.arange(len(tracks))
    paths = np.asarray(tracks, np.float64)
    _put_motion(m, paths, rows, paths[:, :PAST_LEN], rows, cfg)
    return m


def measure_samples(samples: list, cfg: CompareConfig, first: int = 0) -> Measures:
    """Every statistic's raw values for a batch of Samples; `first` is the batch's position in the set."""
    rows = first + np.arange(len(samples))
    out = Measures(groups=[s.tags.get("video", "") for s in samples])
    zeroed = np.array([s.tags.get("zeroed") == "true" for s in samples])
    out.zeroed = int(zeroed.sum())
    past = np.stack([s.past for s in samples]).astype(np.float64)  # (B, 20, 2)
    live = np.flatnonzero(~zeroed)
    nf = np.array([len(samples[b].futures) if cfg.futures == "each" else 1 for b in live], dtype=np.int64)
    tracks = np.zeros((0, PAST_LEN + FUTURE_LEN, 2))
    if len(live):
        tracks = np.concatenate([np.concatenate([np.broadcast_to(past[b], (f, PAST_LEN, 2)),
                                                 samples[b].futures[:f].astype(np.float64)], axis=1)
                                 for b, f in zip(live, nf)])  # (T, 60, 2): the past, then each future
    _put_motion(out, tracks, np.repeat(rows[live], nf), past, rows, cfg)
    maps = np.stack([s.map for s in samples])
    _put_two_sample(out, maps, past, [s.futures for s in samples], live, rows, cfg)
    per_map, hole_sizes, hole_rows = map_measures(maps, cfg)
    for name, v in per_map.items():
        _put(out, name, v, rows)
    _put(out, "hole_size", hole_sizes, first + hole_rows)
    fut = future_measures([s.futures for s in samples], cfg)
    _put(out, "futures", fut["futures"], rows)
    _put(out, "endpoint_spread", fut["endpoint_spread"], rows)
    _put(out, "other_road", fut["other_road"], first + fut["other_road_row"])
    return out


def concat(parts: list[Measures]) -> Measures:
    """One Measures from consecutive batches."""
    out = Measures(groups=[g for p in parts for g in p.groups], zeroed=sum(p.zeroed for p in parts))
    for k in parts[0].values:
        out.values[k] = np.concatenate([p.values[k] for p in parts])
        out.owner[k] = np.concatenate([p.owner[k] for p in parts])
    return out


def check_set(path: str | os.PathLike) -> None:
    """SynthtrajError naming `path` unless it is a shard directory with samples (reads the manifest only)."""
    from synthtraj.store.shards import load_manifest

    if load_manifest(path)["count"] == 0:
        raise SynthtrajError(f"{path}: the shard set holds no samples")


def _measure_range(args: tuple) -> Measures:
    reader, a, b, cfg = args
    return measure_samples([reader[i] for i in range(a, b)], cfg, a)


def measure_dir(path: str | os.PathLike, cfg: CompareConfig | None = None,
                workers: int | None = 1) -> Measures:
    """Read a shard directory in batches (the shard reader, every file checked against its manifest) and
    measure it, on `workers` processes (None: every core). SynthtrajError naming the directory when it is
    missing, not a shard set, corrupt or empty."""
    from synthtraj.store.shards import ShardReader

    cfg = cfg or CompareConfig()
    check_set(path)
    reader = ShardReader(path)
    n = len(reader)
    jobs = [(reader, a, min(a + cfg.batch, n), cfg) for a in range(0, n, cfg.batch)]
    workers = min(workers or os.cpu_count() or 1, len(jobs))
    try:
        if workers == 1:
            parts = [_measure_range(j) for j in jobs]
        else:  # the reader reopens its files in each process; batches come back in order
            ctx = multiprocessing.get_context("fork" if "fork" in multiprocessing.get_all_start_methods()
                                              else "spawn")
            with ctx.Pool(workers) as pool:
                parts = pool.map(_measure_range, jobs, chunksize=1)
    finally:
        reader.close()
    return concat(parts)


# ------------------------------------------------------------------------------------------------ reducing
def w1(a: np.ndarray, b: np.ndarray) -> float:
    """Exact Wasserstein-1 distance of two 1-D samples: the integral of |F_a(x) - F_b(x)| dx, from one sort of
    both samples together; F_a - F_b is a running sum of +len(b) and -len(a) steps over len(a) * len(b), in
    integers (a set against itself gives exactly 0). A stable sort (timsort) merges sorted inputs in linear
    time."""
    x = np.concatenate([np.asarray(a, np.float64), np.asarray(b, np.float64)])
    order = np.argsort(x, kind="stable")
    step = np.where(order < len(a), len(b), -len(a))
    return float(np.sum(np.abs(np.cumsum(step)[:-1]) * np.diff(x[order])) / (len(a) * len(b)))


def share(name: str, v: np.ndarray) -> float | None:
    """The scalar of a share statistic; None when nothing counts."""
    if len(v) == 0:
        return None
    if name.endswith("_persistence"):
        if len(v) < 3 or np.std(v[:, 0]) == 0 or np.std(v[:, 1]) == 0:
            return None
        return float(np.corrcoef(v[:, 0], v[:, 1])[0, 1])
    if name.startswith("hole_share") or name.endswith("_on_road"):
        return float(v[:, 0].sum() / v[:, 1].sum()) if v[:, 1].sum() else None
    return float(v.mean())


def summary(v: np.ndarray) -> dict | None:
    """n, median, p5, p95 of a sorted distribution (linear interpolation, as
    np.percentile); None when empty."""
    if len(v) == 0:
        return None
    q = np.array([0.5, 0.05, 0.95]) * (len(v) - 1)
    lo = np.floor(q).astype(np.int64)
    p50, p5, p95 = v[lo] + (v[np.minimum(lo + 1, len(v) - 1)] - v[lo]) * (q - lo)
    return {"n": len(v), "median": float(p50), "p5": float(p5), "p95": float(p95)}


def halves(m: Measures, seed: int) -> tuple[np.ndarray, str, list[list[str]]]:
    """Split the samples of a set in two: by drive where they carry one (whole drives, the larger first, each
    to the half with fewer samples), else at random. Returns (in the first half (n,) bool, "drive" | "random",
    the drives of each half)."""
    groups = np.array(m.groups)
    names, counts = np.unique(groups, return_counts=True)
    if len(names) >= 2 and "" not in names:
        size, first = [0, 0], []
        for k in np.argsort(-counts, kind="stable"):
            side = int(size[1] < size[0])
            size[side] += counts[k]
            if side == 0:
                first.append(names[k])
        keep = np.isin(groups, first)
        return keep, "drive", [sorted(first), sorted(set(names) - set(first))]
    keep = np.zeros(m.n, dtype=bool)
    keep[np.random.default_rng(seed).permutation(m.n)[: m.n // 2]] = True
    return keep, "random", [[], []]


def _distance(st: Statistic, a: np.ndarray, b: np.ndarray) -> float | None:
    if st.kind == "distribution":
        return w1(a, b) if len(a) and len(b) else None
    x, y = share(st.name, a), share(st.name, b)
    return None if x is None or y is None else y - x


def _per_sample(m: Measures, name: str) -> np.ndarray:
    """(n,) a measure with at most one value per sample, by sample; NaN where a sample has none."""
    out = np.full(m.n, np.nan)
    out[m.owner[name]] = m.values[name]
    return out


def speed_bin_names(cfg: CompareConfig) -> list[str]:
    """Names of the speed bins: "< 0.5 m/s", "0.5-5 m/s", ">= 5 m/s" for the default edges."""
    e = [f"{v:g}" for v in cfg.speed_bins]
    return [f"< {e[0]} m/s", *[f"{a}-{b} m/s" for a, b in itertools.pairwise(e)], f">= {e[-1]} m/s"]


def map_groups(cfg: CompareConfig) -> dict[str, np.ndarray]:
    """Columns of the map test's features (`map_cells`) by group: each ring alone, each label alone."""
    rings, k = cfg.cell_rings, len(LABELS)
    col = np.arange((len(rings) - 1) * cfg.cell_sectors * k)
    ring = col // (cfg.cell_sectors * k)
    out = {f"ring {a:g}-{b:g} m": col[ring == r] for r, (a, b) in enumerate(itertools.pairwise(rings))}
    return out | {name: col[col % k == v] for v, name in enumerate(LABELS)}


def two_sample_tests(real: Measures, syn: Measures, first: np.ndarray, cfg: CompareConfig, jobs: int = 1,
                     note: Callable[[str], None] | None = None) -> dict:
    """The trajectory and the map C2ST (synthtraj/reports/c2st.py) of real against synthetic, each with the
    reference between the real halves (`first` (n,) bool), speed bins and feature groups; a real drive's
    samples stay in one cross-validation fold. The classifiers run on `jobs` processes (any number gives the
    same report); `note` gets a line as each kind's tests start."""
    from synthtraj.reports import c2st

    out = {}
    drives = np.unique(real.groups, return_inverse=True)[1] if real.n else np.zeros(0, np.int64)
    if len(set(real.groups)) < 2 or "" in real.groups:  # untagged: every sample its own group
        drives = np.arange(real.n)
    kinds = (("trajectory", "c2st_track", track_groups()), ("map", "c2st_map", map_groups(cfg)))
    for kind, name, groups in kinds:
        bins = []
        for m in (real, syn):  # each row's speed bin, -1 where the sample has no 6 s motion
            v = _per_sample(m, "mean_speed")[m.owner[name]]
            k = np.searchsorted(np.asarray(cfg.speed_bins), v, side="right")
            bins.append(np.where(np.isnan(v), -1, k))
        own = real.owner[name]
        say = None if note is None else functools.partial(lambda k, ln: note(f"{k} two-sample test: {ln}"),
                                                          kind)
        out[kind] = c2st.breakdown(real.values[name], syn.values[name], (first[own], ~first[own]), bins[0],
                                   bins[1], speed_bin_names(cfg), groups, cfg.c2st_samples, cfg.c2st_folds,
                                   cfg.seed, cfg.c2st_least, drives[own], jobs, say)
    return out


def label_rings(real: Measures, syn: Measures, first: np.ndarray, cfg: CompareConfig) -> dict:
    """Shares of each label by ring around the present, pooled over the maps of each set and of the real
    halves: {"edges" m (the last ring open), "labels", "real", "synthetic", "real_halves"}, [ring][label]."""
    def shares(m: Measures, keep: np.ndarray | None = None) -> list | None:
        v = m.values["label_rings"] if keep is None else m.values["label_rings"][keep[m.owner["label_rings"]]]
        if len(v) == 0:
            return None
        c = v.reshape(len(v), len(cfg.label_rings), len(LABELS)).sum(0).astype(np.float64)
        return (c / np.maximum(c.sum(1, keepdims=True), 1)).round(6).tolist()

    return {"edges": list(cfg.label_rings), "labels": list(LABELS), "real": shares(real),
            "synthetic": shares(syn), "real_halves": [shares(real, first), shares(real, ~first)]}


def memorisation(real: Measures, syn: Measures, first: np.ndarray, cfg: CompareConfig,
                 held: Measures | None = None) -> dict:
    """Memorisation guard: the median distance of synthetic 6 s paths (canonical frame, the own future) to
    their nearest path of an index set, beside the same for real paths that the generator never saw; over
    every path, the moving ones (mean speed at least `still`) and per speed bin. Distance: the root mean
    square of the 60 point distances, m.

    With `held` (real samples the chain was not fitted on, e.g. KITTI train's validation drives with a chain
    fitted without them) the index is all of REAL (the chain's training windows) and `held` the held-out set:
    the sound test. Without it the index is the first real half and the held-out set the second; the chain
    usually saw both halves, so even a faithful generator may come out closer (a conservative test).
    "memorised" is true when synthetic's moving paths are the closer (standing vehicles' paths are alike
    whatever made them); "closer_bins" says it per speed bin."""
    from sklearn.neighbors import NearestNeighbors

    paths, own = real.values["path"], real.owner["path"]
    index = paths[first[own]] if held is None else paths
    nn = NearestNeighbors(n_neighbors=1).fit(index) if len(index) else None

    def nearest(m: Measures, keep: np.ndarray) -> dict:
        rows = np.sort(np.random.default_rng(cfg.seed).permutation(np.flatnonzero(keep))[: cfg.guard_samples])
        d = np.zeros(0) if nn is None or len(rows) == 0 else nn.kneighbors(m.values["path"][rows])[0][:, 0]
        d = d / np.sqrt(PAST_LEN + FUTURE_LEN)
        speed = _per_sample(m, "mean_speed")[m.owner["path"][rows]][: len(d)]
        b = np.searchsorted(np.asarray(cfg.speed_bins), speed, side="right")
        med = lambda x: float(np.median(x)) if len(x) else None
        return {"n": len(d), "median": med(d), "median_moving": med(d[speed >= cfg.still]),
                "bins": [med(d[b == k]) for k in range(len(cfg.speed_bins) + 1)]}

    other = real if held is None else held
    keep = ~first[own] if held is None else np.ones(len(other.values["path"]), bool)
    s, h = nearest(syn, np.ones(len(syn.values["path"]), bool)), nearest(other, keep)
    closer = lambda a, b: None if a is None or b is None else bool(a < b)
    return {"index": len(index), "design": "real halves" if held is None else "held-out set",
            "bins": speed_bin_names(cfg), "synthetic": s, "held_out": h,
            "memorised": closer(s["median_moving"], h["median_moving"]),
            "closer_bins": [closer(a, b) for a, b in zip(s["bins"], h["bins"])]}


def report(real: Measures, syn: Measures, cfg: CompareConfig, real_path: str = "", syn_path: str = "",
           workers: int = 1, held: Measures | None = None, held_path: str = "",
           note: Callable[[str], None] | None = None) -> dict:
    """The full report (JSON-ready): inputs, the reference split, one entry per statistic and, for sets of
    samples, the two-sample tests (classifiers on `workers` processes), label rings and memorisation guard
    (against the held-out real set `held` where given); `note` gets a line per stage."""
    first, how, drives = halves(real, cfg.seed)
    ha, hb = real.subset(first), real.subset(~first)
    stats = []
    for st in (st for st in STATISTICS if st.name in real.values and st.name in syn.values):
        r, s, a, b = real.values[st.name], syn.values[st.name], ha.values[st.name], hb.values[st.name]
        if st.kind == "distribution":  # sorted once: quantiles by index, W1 merges sorted runs
            r, s, a, b = np.sort(r), np.sort(s), np.sort(a), np.sort(b)
        ref = _distance(st, a, b)
        entry = {"name": st.name, "group": st.group, "unit": st.unit, "kind": st.kind, "title": st.title}
        if st.kind == "distribution":
            entry |= {"real": summary(r), "synthetic": summary(s), "w1": _distance(st, r, s),
                      "reference_w1": ref}
        else:
            entry |= {"real": share(st.name, r), "synthetic": share(st.name, s),
                      "difference": _distance(st, r, s),
                      "reference_difference": None if ref is None else abs(ref),
                      "n_real": len(r), "n_synthetic": len(s)}
        stats.append(entry)
    held_entry = ({} if held is None
                  else {"held_out": {"path": held_path, "samples": held.n, "zeroed": held.zeroed}})
    paths = "path" in real.values and "path" in syn.values
    return {
        "format": REPORT_FORMAT,
        "version": REPORT_VERSION,
        "real": {"path": real_path, "samples": real.n, "zeroed": real.zeroed},
        "synthetic": {"path": syn_path, "samples": syn.n, "zeroed": syn.zeroed},
    } | held_entry | {
        "reference": {"split": how, "samples": [ha.n, hb.n], "drives": drives},
        "config": asdict(cfg),
        "statistics": stats,
    } | (_path_reports(real, syn, first, cfg, workers, held, note) if paths else {})


def _path_reports(real: Measures, syn: Measures, first: np.ndarray, cfg: CompareConfig, jobs: int,
                  held: Measures | None = None, note: Callable[[str], None] | None = None) -> dict:
    """The two-sample tests, the label shares by ring and the memorisation guard (sets of samples only)."""
    note = note or (lambda line: None)
    tests = two_sample_tests(real, syn, first, cfg, jobs, note)
    note("memorisation guard")
    return {"two_sample": tests, "label_rings": label_rings(real, syn, first, cfg),
            "memorisation": memorisation(real, syn, first, cfg,
                                         held if held is not None and "path" in held.values else None)}


def compare(real_dir: str | os.PathLike, synthetic_dir: str | os.PathLike, cfg: CompareConfig | None = None,
            workers: int | None = 1, held_out_dir: str | os.PathLike | None = None,
            note: Callable[[str], None] | None = None) -> tuple[dict, Measures, Measures]:
    """Measure both shard directories (on `workers` processes, None: every core) and build the report; with
    `held_out_dir` (real samples the chain never saw) the memorisation guard compares against those; `note`
    gets a line as each stage starts (measuring each set, each two-sample test, the guard).
    Returns (report, real measures, synthetic measures); the measures feed `render_png`."""
    cfg = cfg or CompareConfig()
    note = note or (lambda line: None)
    dirs = [real_dir, synthetic_dir] + ([] if held_out_dir is None else [held_out_dir])
    for d in dirs:
        check_set(d)  # all checked before minutes of measuring
    measured = []
    for d in dirs:
        note(f"measuring {d}")
        measured.append(measure_dir(d, cfg, workers))
    real, syn, held = (measured + [None])[:3]
    jobs = workers or os.cpu_count() or 1
    rep = report(real, syn, cfg, str(real_dir), str(synthetic_dir), jobs, held, str(held_out_dir or ""), note)
    return rep, real, syn


# ------------------------------------------------------------------------------------------------ showing
def fmt(v: float | None, unit: str) -> str:
    """A value for the table: 3 decimals for shares and small values, "n/a" for None."""
    if v is None:
        return "n/a"
    return f"{v:.3f}" if unit in ("share", "corr") or abs(v) < 10 else f"{v:.1f}"


def fmt_summary(d: dict | None, unit: str) -> str:
    """"median [p5, p95]" of a summary."""
    return "n/a" if d is None else f"{fmt(d['median'], unit)} [{fmt(d['p5'], unit)}, {fmt(d['p95'], unit)}]"


def times_reference(distance: float | None, reference: float | None) -> str:
    """How many times the real-vs-real reference a distance is ("0.85x": synthetic is as close to real as real
    data is to itself; "3.10x": three times farther); "n/a" where either is missing or the reference is 0."""
    if distance is None or not reference:
        return "n/a"
    return f"{abs(distance) / reference:.2f}x"


def table(rep: dict) -> str:
    """Markdown table of a report: one row per statistic; W1 (or the difference of shares, synthetic - real)
    beside the real-vs-real reference, and their ratio."""
    head = ("| statistic | unit | real: median [p5, p95] or value | synthetic | W1 or difference "
            "| real halves | x real halves |")
    lines = [head, "|---|---|---|---|---|---|---|"]
    for e in rep["statistics"]:
        u = e["unit"]
        if e["kind"] == "distribution":
            d, ref = e["w1"], e["reference_w1"]
            cells = [fmt_summary(e["real"], u), fmt_summary(e["synthetic"], u), fmt(d, u), fmt(ref, u)]
        else:
            d, ref = e["difference"], e["reference_difference"]
            cells = [fmt(e["real"], u), fmt(e["synthetic"], u), "n/a" if d is None else f"{d:+.3f}",
                     fmt(ref, u)]
        lines.append(f"| {e['title']} | {u} | " + " | ".join([*cells, times_reference(d, ref)]) + " |")
    if "two_sample" in rep:
        lines += ["", two_sample_table(rep["two_sample"]), "", rings_table(rep["label_rings"]), "",
                  guard_line(rep["memorisation"])]
    return "\n".join(lines)


def two_sample_table(tests: dict) -> str:
    """Markdown table of the two-sample tests: per test, bin and feature group the accuracy of each classifier
    family, the higher with its binomial standard error, and the higher of the same test between the real
    halves (not run for groups)."""
    lines = [("| two-sample test (5-fold balanced accuracy, 0.5 = cannot tell) | per side | boosting "
              "| logistic | higher ± se | real halves ± se |"), "|---|---|---|---|---|---|"]
    for kind, t in tests.items():
        rows = [(kind, t)] + [(f"{kind}, {b['bin']}", b) for b in t["bins"]]
        rows += [(f"{kind}, {g['group']} alone", g) for g in t["groups"]]
        for name, r in rows:
            x = r["test"]
            cells = [str(x["n"]), fmt(x["boosting"], "share"), fmt(x["logistic"], "share"), _with_se(x),
                     _with_se(r.get("reference"))]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _with_se(test: dict | None) -> str:
    """"0.612 ± 0.011": a test's accuracy and its standard error ("n/a" where not run; older reports without
    the error give the accuracy alone)."""
    if test is None or test["accuracy"] is None:
        return "n/a"
    se = test.get("se")
    return fmt(test["accuracy"], "share") + ("" if se is None else f" ± {se:.3f}")


def rings_table(rings: dict) -> str:
    """Markdown table of the label shares by ring: real, synthetic and the two real halves per label."""
    e = rings["edges"]
    names = [f"{a:g}-{b:g} m" for a, b in itertools.pairwise(e)] + [f"{e[-1]:g}+ m"]
    lines = ["| label share by ring | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for k, label in enumerate(rings["labels"]):
        for who in ("real", "synthetic"):
            v = rings[who]
            cells = ["n/a"] * len(names) if v is None else [f"{r[k]:.3f}" for r in v]
            lines.append(f"| {label}: {who} | " + " | ".join(cells) + " |")
        a, b = rings["real_halves"]
        cells = (["n/a"] * len(names) if a is None or b is None
                 else [f"{x[k]:.3f} / {y[k]:.3f}" for x, y in zip(a, b)])
        lines.append(f"| {label}: real halves | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def guard_line(guard: dict) -> str:
    """The memorisation guard's medians (moving paths, all paths, per speed bin) and its verdict."""
    s, h = guard["synthetic"], guard["held_out"]
    verdict = {None: "n/a", True: "MEMORISED: synthetic paths lie closer to real ones than held-out real do",
               False: "ok, synthetic is not closer than held-out real"}[guard["memorised"]]
    halves = guard.get("design", "real halves") == "real halves"
    index, other = (("the first real half", "the second half") if halves else ("REAL", "the held-out set"))
    bins = ", ".join(f"{b} {fmt(a, 'm')} / {fmt(c, 'm')}"
                     for b, a, c in zip(guard["bins"], s["bins"], h["bins"]))
    note = (" (conservative: the chain may have seen both halves; --held-out gives the sound test)" if halves
            else "")
    return (f"memorisation guard{note}: median distance to the nearest of {guard['index']} paths of {index} "
            f"(RMS over 60 points, m), synthetic / {other}: moving paths {fmt(s['median_moving'], 'm')} / "
            f"{fmt(h['median_moving'], 'm')}, all paths {fmt(s['median'], 'm')} / {fmt(h['median'], 'm')}; "
            f"by speed: {bins}: " + verdict)


REAL_BGR, SYN_BGR = (180, 90, 30), (20, 140, 250)  # blue, orange (cv2 colour order)


def _tick(v: float) -> str:
    """A tick label: at most 3 significant digits, no trailing zeros."""
    return f"{v + 0.0:.3g}"  # + 0.0: no "-0"


def _panel(st: Statistic, entry: dict, real: np.ndarray, syn: np.ndarray, w: int = 320, h: int = 230
           ) -> np.ndarray:
    """One panel (h, w, 3) uint8 with axes: the two distributions' histograms (share of values per bin, 50
    bins over the pooled p1..p99) overlaid, or two bars for a share; the title carries W1 or the difference
    and the reference."""
    img = np.full((h, w, 3), 255, np.uint8)
    box = (46, 48, w - 12, h - 36)  # left, top, right, bottom of the plot area
    if st.kind == "distribution":
        d, ref = entry["w1"], entry["reference_w1"]
        label = f"W1 {fmt(d, st.unit)} (ref {fmt(ref, st.unit)})"
        _histograms(img, box, st, real, syn)
    else:
        d, ref = entry["difference"], entry["reference_difference"]
        label = f"diff {'n/a' if d is None else f'{d:+.3f}'} (ref {fmt(ref, st.unit)})"
        _bars(img, box, st, [entry["real"], entry["synthetic"]])
    cv2.putText(img, f"{st.title} ({st.unit})", (10, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1,
                cv2.LINE_AA)
    cv2.putText(img, label, (10, 29), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (60, 60, 60), 1, cv2.LINE_AA)
    return img


def _histograms(img: np.ndarray, box: tuple[int, int, int, int], st: Statistic, real: np.ndarray,
                syn: np.ndarray) -> None:
    """Step histograms of real and synthetic values on axes (x in the statistic's unit, log scale for
    `st.log`)."""
    if st.log:
        real, syn = np.log10(np.maximum(real, 1e-9)), np.log10(np.maximum(syn, 1e-9))
    both = np.concatenate([real, syn]) if len(real) + len(syn) else np.zeros(1)
    lo, hi = np.percentile(both, [1, 99])
    hi = hi if hi > lo else lo + 1.0
    edges = np.linspace(lo, hi, 51)
    hists = [np.histogram(np.clip(v, lo, hi), edges)[0] / max(len(v), 1) for v in (real, syn)]
    peak = max(float(np.max(hh)) for hh in hists) or 1.0
    ax = Axes(box, (lo, hi), (0.0, peak * 1.05))
    xs = ax.x(edges)
    for hh, v, colour in zip(hists, (real, syn), (REAL_BGR, SYN_BGR)):
        if len(v) == 0:
            continue
        ys = ax.y(hh)
        pts = np.stack([np.repeat(xs, 2)[1:-1], np.repeat(ys, 2)], axis=1).astype(np.int32)  # steps
        cv2.polylines(img, [pts], False, colour, 2, cv2.LINE_AA)
    decades = np.arange(np.ceil(lo), np.floor(hi) + 1)
    xt = decades if st.log and len(decades) >= 2 else nice_ticks(lo, hi)
    xticks = [(v, _tick(10**v if st.log else v)) for v in xt]
    yticks = [(v, _tick(v)) for v in nice_ticks(0.0, peak, 3)]
    draw_axes(img, ax, xticks, yticks, f"{st.unit}, log scale" if st.log else st.unit, "share per bin")


def _bars(img: np.ndarray, box: tuple[int, int, int, int], st: Statistic, vals: list[float | None]) -> None:
    """Bars of the real and synthetic value (None: no bar) on axes from 0, value labels above the bars."""
    known = [v for v in vals if v is not None]
    lo, hi = min([0.0, *known]), max([0.0, *known])
    hi = hi if hi > lo else lo + 1.0
    ax = Axes(box, (0.0, 2.0), (lo, hi + 0.12 * (hi - lo)))
    zero = round(float(ax.y(0.0)))
    for k, (v, colour) in enumerate(zip(vals, (REAL_BGR, SYN_BGR))):
        xc = round(float(ax.x(k + 0.5)))
        y = zero if v is None else round(float(ax.y(v)))
        if v is not None:
            cv2.rectangle(img, (xc - 30, min(y, zero)), (xc + 30, max(y, zero)), colour, -1)
        cv2.putText(img, fmt(v, st.unit), (xc - 20, min(y, zero) - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (0, 0, 0), 1, cv2.LINE_AA)
    yticks = [(v, _tick(v)) for v in nice_ticks(lo, hi, 3)]
    draw_axes(img, ax, [(0.5, "real"), (1.5, "synthetic")], yticks, "", st.unit)


def render_png(rep: dict, real: Measures, syn: Measures, cols: int = 4) -> np.ndarray:
    """(H, W, 3) uint8 BGR: one panel per statistic, real in blue and synthetic in orange, in report order."""
    panels = [_panel(BY_NAME[e["name"]], e, real.values[e["name"]], syn.values[e["name"]])
              for e in rep["statistics"]]
    panels += [np.full_like(panels[0], 255)] * (-len(panels) % cols)
    grid = np.concatenate([np.concatenate(panels[r : r + cols], axis=1) for r in range(0, len(panels), cols)])
    head = np.full((28, grid.shape[1], 3), 255, np.uint8)
    cv2.putText(head, f"real {rep['real']['path']}", (10, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, REAL_BGR, 1,
                cv2.LINE_AA)
    cv2.putText(head, f"synthetic {rep['synthetic']['path']}", (grid.shape[1] // 2, 19),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, SYN_BGR, 1, cv2.LINE_AA)
    return np.concatenate([head, grid, two_sample_png(rep, grid.shape[1])])


def _accuracy_bars(title: str, rows: list[tuple[str, float | None, float | None]], w: int, h: int
                   ) -> np.ndarray:
    """(h, w, 3) panel: per row a bar of the test's accuracy (orange) on a 0.5..1 axis and a blue tick at the
    real halves' accuracy."""
    img = np.full((h, w, 3), 255, np.uint8)
    font, left, right, top = cv2.FONT_HERSHEY_SIMPLEX, 170, w - 50, 40
    step = (h - top - 24) / max(len(rows), 1)
    x = lambda v: int(left + (min(max(v, 0.5), 1.0) - 0.5) / 0.5 * (right - left))
    for v in (0.5, 0.75, 1.0):
        cv2.line(img, (x(v), top - 4), (x(v), h - 22), (210, 210, 210), 1)
        cv2.putText(img, f"{v:.2f}", (x(v) - 14, h - 8), font, 0.38, (80, 80, 80), 1, cv2.LINE_AA)
    for k, (name, acc, ref) in enumerate(rows):
        y0, y1 = int(top + k * step + 2), int(top + (k + 1) * step - 2)
        cv2.putText(img, name[:26], (6, y1 - 2), font, 0.36, (0, 0, 0), 1, cv2.LINE_AA)
        if acc is not None:
            cv2.rectangle(img, (left, y0), (x(acc), y1), SYN_BGR, -1)
            cv2.putText(img, f"{acc:.2f}", (right + 4, y1 - 2), font, 0.36, (0, 0, 0), 1, cv2.LINE_AA)
        if ref is not None:
            cv2.line(img, (x(ref), y0 - 1), (x(ref), y1 + 1), REAL_BGR, 3)
    cv2.putText(img, title, (6, 16), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "higher of two classifiers; blue: real halves", (6, 32), font, 0.38, (60, 60, 60), 1,
                cv2.LINE_AA)
    return img


def _road_rings(rings: dict, w: int, h: int) -> np.ndarray:
    """(h, w, 3) panel: road (solid) and background (thin) share by ring, real blue, synthetic orange."""
    img = np.full((h, w, 3), 255, np.uint8)
    font, left, right, top, bottom = cv2.FONT_HERSHEY_SIMPLEX, 40, w - 14, 40, h - 36
    e = rings["edges"]
    names = [f"{a:g}" for a in e]
    xs = np.linspace(left, right, len(names)).astype(int)
    cv2.rectangle(img, (left, top), (right, bottom), (200, 200, 200), 1)
    for v in (0.0, 0.5, 1.0):
        y = int(bottom - v * (bottom - top))
        cv2.putText(img, f"{v:.1f}", (6, y + 4), font, 0.36, (80, 80, 80), 1, cv2.LINE_AA)
    for xx, n in zip(xs, names):
        cv2.putText(img, n, (xx - 8, bottom + 14), font, 0.36, (80, 80, 80), 1, cv2.LINE_AA)
    for who, colour in (("real", REAL_BGR), ("synthetic", SYN_BGR)):
        if rings[who] is None:
            continue
        v = np.asarray(rings[who])  # (rings, labels)
        for label, thick in ((1, 2), (0, 1)):
            pts = np.stack([xs, bottom - v[:, label] * (bottom - top)], 1).astype(np.int32)
            cv2.polylines(img, [pts], False, colour, thick, cv2.LINE_AA)
    cv2.putText(img, "road (thick) and background share by ring", (6, 16), font, 0.45, (0, 0, 0), 1,
                cv2.LINE_AA)
    cv2.putText(img, "ring's inner edge, m from the present", (left, h - 6), font, 0.36, (60, 60, 60), 1,
                cv2.LINE_AA)
    return img


def two_sample_png(rep: dict, width: int) -> np.ndarray:
    """(H, width, 3) uint8 BGR strip of the two-sample tests (bars by test, bin and feature group) and the
    road share by ring; empty (0, width, 3) for a report without them."""
    if "two_sample" not in rep:
        return np.zeros((0, width, 3), np.uint8)
    w, h = width // 3, 420
    panels = []
    for kind, t in rep["two_sample"].items():
        rows = [(kind, t["test"]["accuracy"], t["reference"]["accuracy"])]
        rows += [(b["bin"], b["test"]["accuracy"], b["reference"]["accuracy"]) for b in t["bins"]]
        rows += [(f"{g['group']} alone", g["test"]["accuracy"], None) for g in t["groups"]]
        panels.append(_accuracy_bars(f"{kind} two-sample test", rows, w, h))
    panels.append(_road_rings(rep["label_rings"], width - 2 * w, h))
    return np.concatenate(panels, axis=1)
