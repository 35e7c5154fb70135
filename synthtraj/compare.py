"""Realism report: how close a synthetic shard set is to a real one, statistic by statistic.

`compare(real_dir, synthetic_dir)` measures both sets and, for every statistic, gives the two distributions'
median, p5 and p95 and their Wasserstein-1 distance (W1, in the statistic's unit; exact, from the two
empirical CDFs). A **reference** beside it is the same distance between two halves of REAL: split by drive
(the `video` tag that `convert` writes) with the halves' sample counts balanced, or random halves (seeded)
where the samples carry no drive. It tells what "as close as real data is to itself" means. Scalar shares have
no distribution: they get the two values, their difference (synthetic - real) and, as reference, the absolute
difference between the two halves.

Statistics (canonical frame, 10 Hz, metres; `CompareConfig` holds every threshold):

*motion*, over each 6 s trajectory = the past (20 points) followed by one future (40 points), so a sample
with F futures gives F trajectories (`futures="each"`, the default; `"own"`: only the first future, the
vehicle's own, so a sample gives one trajectory as a real one does). Samples tagged `zeroed=true` (MANTRA's loader zeroed their past and
future, `convert --protocol mantra`) give none: their trajectories are not measurements.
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
  end point lies more than `other_road_m` (6 m, a lane) from the vehicle's own future, that is its 40-point path
  prolonged straight for `prolong_m` (100 m) along its last second's heading (so a faster or slower copy of the
  own future counts as the same road).
Real KITTI samples have one future: the spread and other-road statistics are n/a there (null in JSON) and
`futures` is 1 everywhere.
"""

from __future__ import annotations

import multiprocessing
import os
from dataclasses import asdict, dataclass, field

import cv2
import numpy as np

from synthtraj.drawing import Axes, draw_axes, nice_ticks
from synthtraj.errors import SynthtrajError
from synthtraj.geometry import FPS, FUTURE_LEN, MAP_RES, MAP_SIZE, PAST_LEN, wrap_degrees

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
    other_road_m: float = 6.0  # m, an extra future ending farther than this from the own path leaves on another
    prolong_m: float = 100.0  # m, the own future is prolonged straight this far
    futures: str = "each"  # motion over the past + "each" future, or + the "own" (first) future only
    seed: int = 0  # random halves when REAL carries no drive tag
    batch: int = 500  # samples measured at once (memory: about 0.2 MB per sample)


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
    speed_pairs = np.where(pair_ok[..., None], np.stack([dv[:, :-1], dv[:, 1:]], axis=-1), np.nan)  # (T, 3, 2)
    keeps = np.where(chord[:, 0] >= cfg.fast, chord[:, 4] - chord[:, 0], np.nan)  # (T,)
    return {"speed": speed, "acceleration": accel, "yaw_rate": yaw, "net_turn": np.where(ok, turn, np.nan),
            "stop_and_go": np.where(ok, stop_go, np.nan), "turn_persistence": pairs, "speed_persistence": speed_pairs,
            "fast_speed_change": keeps}


def _band_index(cfg: CompareConfig) -> np.ndarray:
    """(360, 360) int: the distance band of each pixel from the present, -1 outside every band."""
    ax = (np.arange(MAP_SIZE) - CENTRE) * MAP_RES
    dist = np.hypot(ax[:, None], ax[None, :])
    band = np.searchsorted(np.asarray(cfg.bands), dist, side="right") - 1
    return np.where(dist < cfg.bands[-1], band, -1)


def map_measures(maps: np.ndarray, cfg: CompareConfig) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """maps (B, 360, 360) uint8 -> (per-sample values by name, hole sizes m² (H,), their sample rows (H,)).

    Per-sample: road and sidewalk shares (B,), road width at the present (B,) m (NaN when the present is outside
    the road area) and per band the (hole pixels, road-area pixels) counts (B, 2)."""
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


def future_measures(futures: list[np.ndarray], cfg: CompareConfig) -> dict[str, np.ndarray]:
    """futures: per sample (F, 40, 2) metres -> futures per sample (B,), end-point spread (B,) (NaN with one
    future), and other-road flags of the extra futures (E,) with their sample rows (E,) under "other_road_row"."""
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


def measure_tracks(tracks: np.ndarray, groups: list[str], cfg: CompareConfig | None = None) -> Measures:
    """The motion statistics alone of 6 s trajectories (T, 60, 2) metres at 10 Hz (any frame), one per sample,
    with their drives (T,) ("" when unknown); for chain output and raw tracks (bench/kinematics.py)."""
    cfg = cfg or CompareConfig()
    m = Measures(groups=list(groups))
    rows = np.arange(len(tracks))
    _put_motion(m, np.asarray(tracks, np.float64), rows, np.asarray(tracks, np.float64)[:, :PAST_LEN], rows, cfg)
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
    per_map, hole_sizes, hole_rows = map_measures(np.stack([s.map for s in samples]), cfg)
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
    from synthtraj.shards import load_manifest

    if load_manifest(path)["count"] == 0:
        raise SynthtrajError(f"{path}: the shard set holds no samples")


def _measure_range(args: tuple) -> Measures:
    reader, a, b, cfg = args
    return measure_samples([reader[i] for i in range(a, b)], cfg, a)


def measure_dir(path: str | os.PathLike, cfg: CompareConfig | None = None, workers: int | None = 1) -> Measures:
    """Read a shard directory in batches (the shard reader, every file checked against its manifest) and
    measure it, on `workers` processes (None: every core). SynthtrajError naming the directory when it is
    missing, not a shard set, corrupt or empty."""
    from synthtraj.shards import ShardReader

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
    if name.startswith("hole_share"):
        return float(v[:, 0].sum() / v[:, 1].sum()) if v[:, 1].sum() else None
    return float(v.mean())


def summary(v: np.ndarray) -> dict | None:
    """n, median, p5, p95 of a sorted distribution (linear interpolation, as np.percentile); None when empty."""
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


def report(real: Measures, syn: Measures, cfg: CompareConfig, real_path: str = "", syn_path: str = "") -> dict:
    """The full report (JSON-ready): inputs, the reference split and one entry per statistic."""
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
            entry |= {"real": summary(r), "synthetic": summary(s), "w1": _distance(st, r, s), "reference_w1": ref}
        else:
            entry |= {"real": share(st.name, r), "synthetic": share(st.name, s), "difference": _distance(st, r, s),
                      "reference_difference": None if ref is None else abs(ref),
                      "n_real": len(r), "n_synthetic": len(s)}
        stats.append(entry)
    return {
        "format": REPORT_FORMAT,
        "version": REPORT_VERSION,
        "real": {"path": real_path, "samples": real.n, "zeroed": real.zeroed},
        "synthetic": {"path": syn_path, "samples": syn.n, "zeroed": syn.zeroed},
        "reference": {"split": how, "samples": [ha.n, hb.n], "drives": drives},
        "config": asdict(cfg),
        "statistics": stats,
    }


def compare(real_dir: str | os.PathLike, synthetic_dir: str | os.PathLike, cfg: CompareConfig | None = None,
            workers: int | None = 1) -> tuple[dict, Measures, Measures]:
    """Measure both shard directories (on `workers` processes, None: every core) and build the report.
    Returns (report, real measures, synthetic measures); the measures feed `render_png`."""
    cfg = cfg or CompareConfig()
    check_set(real_dir)
    check_set(synthetic_dir)  # both checked before minutes of measuring
    real = measure_dir(real_dir, cfg, workers)
    syn = measure_dir(synthetic_dir, cfg, workers)
    return report(real, syn, cfg, str(real_dir), str(synthetic_dir)), real, syn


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
    head = ("| statistic | unit | real: median [p5, p95] or value | synthetic | W1 or difference | real halves "
            "| x real halves |")
    lines = [head, "|---|---|---|---|---|---|---|"]
    for e in rep["statistics"]:
        u = e["unit"]
        if e["kind"] == "distribution":
            d, ref = e["w1"], e["reference_w1"]
            cells = [fmt_summary(e["real"], u), fmt_summary(e["synthetic"], u), fmt(d, u), fmt(ref, u)]
        else:
            d, ref = e["difference"], e["reference_difference"]
            cells = [fmt(e["real"], u), fmt(e["synthetic"], u), "n/a" if d is None else f"{d:+.3f}", fmt(ref, u)]
        lines.append(f"| {e['title']} | {u} | " + " | ".join([*cells, times_reference(d, ref)]) + " |")
    return "\n".join(lines)


REAL_BGR, SYN_BGR = (180, 90, 30), (20, 140, 250)  # blue, orange (cv2 colour order)


def _tick(v: float) -> str:
    """A tick label: at most 3 significant digits, no trailing zeros."""
    return f"{v + 0.0:.3g}"  # + 0.0: no "-0"


def _panel(st: Statistic, entry: dict, real: np.ndarray, syn: np.ndarray, w: int = 320, h: int = 230
           ) -> np.ndarray:
    """One panel (h, w, 3) uint8 with axes: the two distributions' histograms (share of values per bin, 50
    bins over the pooled p1..p99) overlaid, or two bars for a share; the title carries W1 or the difference and
    the reference."""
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
    cv2.putText(head, f"synthetic {rep['synthetic']['path']}", (grid.shape[1] // 2, 19), cv2.FONT_HERSHEY_SIMPLEX,
                0.5, SYN_BGR, 1, cv2.LINE_AA)
    return np.concatenate([head, grid])
