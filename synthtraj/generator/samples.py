"""Synthetic samples: the paper's recipe as named stages, computed for a batch of samples at once.

The recipe (paper, docs/design.md), one function per stage, called in this order by
`iter_samples`:
1. `vehicle_road`: the vehicle's motion, spliced from pieces of the run's chain bank (bank.splice), its first
   piece where the chain's next 10 s average a real window's speed (--match-speeds, bank.first_starts),
   holds the 60-point segment (20 past + 40 future); its road is that motion prolonged straight at both ends
   so it leaves the map ("roads are born from agents' paths"), one or two lanes wide. Everything is then in
   the road frame: origin at the present, past[-5] on the -y axis.
2. `extra_futures`: up to max_futures - 1 more futures leaving the own one 0.2-1.5 s ahead: chain
   continuations from that point (the paper's mechanism; a standing vehicle's pull away, `pull_away`), each
   kept one steering onto a fork road of its own where that fork leaves the path (`fork_share` 1). Kept when
   they end at least min_future_sep from the others; one that ends off the vehicle's path gets its road.
3. `forks`: the other intersections of the b - 1 (forks, T junctions and crossroads) start at points of the
   vehicle's road away from its future: behind the vehicle or beyond its reach. b = 1 is a road without
   intersections.
4. `unreachable_roads`: road fragments that touch no other road (checked on a coarse grid).
5. `shift_offset`: the trajectory shifted across its road, biased to the driver's right (-x canonical, as
   measured on real KITTI samples): the map moves, the trajectory stays in the canonical frame.
6. `rasterise`: roads and sidewalks planned as strokes and drawn (maps). With fitted maps (the default,
   --maps fitted; the chain's map statistics, synthtraj.generator.mapfit) each map then shows only what a real
   map around a vehicle shows (`show_reach`): the vehicle's road as wide, its sidewalks as wide, and the map
   reaching as far behind, ahead and sideways of the path as in one real window drawn at random (stage
   "maps"), so side roads are stubs and the map fades with distance; the roads under the past and every future
   stay. --maps paper (or a chain fitted without maps): the paper's roads across the whole map.
7. `noise_windows`: holes like those of KITTI's LiDAR maps (maps.apply_holes), applied to each map as it is
   drawn; with fitted maps placed by distance from the path as in the real maps (few under the path).
8. `tracker_noise`: a residual sequence of the vehicle's speed regime, bootstrapped from blocks of real
   windows' residual steps (the chain's tracker-noise model, chain.TrackerNoise.replay), laid onto the smooth
   motion of the past and every future (the chain's splice smoothed as the real tracks were:
   bank.smooth_motion), the frame re-taken from the noisy past (the map stays, as with real tracks).

Sample i depends only on (config, chain, seed, i). Each stage draws from its own random stream (`_stream`:
sample i owns a fixed stretch of the stage's PCG64 stream, a function of seed and i only), so switching a
stage off (--no-lidar-noise, --no-unreachable, --no-shift; match_speeds, pull_away in --config) leaves every
other draw of every sample as it was: the switches are paired. The bank is a function of (chain, seed, bank
size); every array operation of a batch acts on each sample's own rows. So the same seed gives the
same samples for any number of workers, and an interrupted run can resume.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass

import cv2
import numpy as np

from synthtraj.errors import SynthtrajError
from synthtraj.generator.bank import (
    GO_STILL,
    TURN_STEPS,
    WINDOW,
    TrajectoryBank,
    cut,
    first_starts,
    join_tol,
    make_bank,
    motion,
    pick,
    positions,
    pull_away,
    smooth_motion,
    splice,
    unit,
    wrap,
)
from synthtraj.generator.chain import NOISE_BLOCKS, MarkovChain, TrackerNoise, held_headings
from synthtraj.generator.mapfit import COLUMNS, line_fields, path_line, turn_map
from synthtraj.generator.maps import (
    HALF,
    SIDEWALK_LEVELS,
    TEXTURE,
    Holes,
    MapPlan,
    apply_holes,
    draw,
    group_rows,
    hole_profile,
    noise_texture,
    plan_maps,
    reach_mask,
    resample_rows,
    spare_holes,
)
from synthtraj.generator.regimes import mean_speed, regime
from synthtraj.geometry import FUTURE_LEN, MAP_SIZE, PAST_LEN, canonical_angles
from synthtraj.limits import MAX_BANK_SIZE
from synthtraj.settings import check, setting
from synthtraj.store.sample import Sample

__all__ = ["GeneratorConfig", "Sample", "build_sample", "build_samples", "generate_sample",
           "generate_samples", "iter_samples", "make_bank"]


@dataclass
class GeneratorConfig:
    """Every parameter of the map and sample recipe, each with its default, range and help
    (synthtraj.settings): the paper's values where it gives one (lane 6 m, sidewalk up to 1.5 m, branching
    factor up to 5, up to 5 futures, every augmentation on); the others are ours, fitted to KITTI where the
    help says so."""

    maps: str = setting(
        "fitted", "fitted: maps like the real ones the chain was fitted with (its map statistics, "
        "synthtraj.generator.mapfit): the vehicle's road, sidewalks, side roads and the map's reach as in a "
        "real window, holes by distance from the path; paper: the paper's one- or two-lane roads across the "
        "whole map (also what a chain fitted without maps gives).", choices=("fitted", "paper"))
    lane_width: float = setting(6.0, "Metres per lane (paper: 6).", range="(0, 30]")
    two_lane_prob: float = setting(0.3, "Share of roads with two lanes, double width (paper: 'some').",
                                   range="[0, 1]")
    sidewalk_max: float = setting(
        1.5, "Widest sidewalk in metres (paper: 1.5); the width varies along each road.", range="[0, 10]")
    sidewalk_piece: float = setting(12.0, "Mean length in metres of a stretch of constant sidewalk width.",
                                    range="(0, inf)")
    branching: int = setting(
        5, "Branching factor b: 1..b - 1 forks or crossroads per map, at least the futures (1: no "
        "intersection; paper: up to 5).", range="[1, 20]")
    crossroad_prob: float = setting(
        0.5, "Share of intersections off the future that cross its road (else a T or fork).", range="[0, 1]")
    max_futures: int = setting(
        5, "Futures per sample: uniform in 1..F, each extra one leaving the own future 0.2-1.5 s ahead onto "
        "a fork (paper: 5).", range="[1, 5]")
    min_future_sep: float = setting(4.0, "Metres between the final points of two futures, at least.",
                                    range="[0, inf)")
    fork_share: float = setting(
        1.0, "Share of extra futures that steer onto a fork road where it leaves the path; the others, and "
        "the forks that stay near it, continue the chain (0: the paper's continuations).", range="[0, 1]")
    turn_min: float = setting(30.0, "Degrees, least turn of a fork ahead off the vehicle's heading.",
                              range="[0, 180]")
    turn_max: float = setting(90.0, "Degrees, largest turn of a fork ahead.", range="[0, 180]")
    lateral_accel: float = setting(
        2.0, "Most lateral acceleration in m/s2 of a future steering onto its fork (keeps the yaw rates over "
        "every future KITTI-like).", range="(0, 20]")
    max_yaw_rate: float = setting(30.0, "Degrees/s, fastest turn onto a fork.", range="(0, inf)")
    unreachable: bool = setting(
        True, "Roads not connected to the vehicle's road, or behind it (paper; off: its ablation).",
        flag="--no-unreachable")
    max_unreachable: int = setting(2, "Unreachable roads per map: uniform in 1..this.", range="[1, 100]")
    lidar_noise: bool = setting(
        True, "LiDAR-like holes, road and sidewalk pixels turned to background (paper; off: its ablation).",
        flag="--no-lidar-noise")
    hole_sidewalk: float = setting(
        0.3, "Drop probability of a sidewalk pixel: ragged borders (fitted to KITTI).", range="[0, 1]")
    hole_road: float = setting(0.01, "Drop probability of a road pixel (fitted to KITTI; maps.Holes).",
                               range="[0, 1]")
    hole_cell2: float = setting(
        0.096, "Drop probability of a 1 m cell (fitted to KITTI's hole shares per distance band).",
        range="[0, 1]")
    hole_cell4: float = setting(0.084, "Drop probability of a 2 m cell (fitted to KITTI).", range="[0, 1]")
    hole_cell8: float = setting(0.132, "Drop probability of a 4 m cell (fitted to KITTI).", range="[0, 1]")
    hole_growth: float = setting(
        1.0, "Relative growth of the hole probabilities per 180 m from the centre (fitted to KITTI).",
        range="[0, inf)")
    shift: bool = setting(True, "Shift the trajectory across its road (paper; off: its ablation).",
                          flag="--no-shift")
    shift_mean: float = setting(0.25, "Paper maps: mean lateral offset, share of the road width, > 0 right.",
                                range="[-1, 1]")
    shift_std: float = setting(0.15, "Paper maps: std of the lateral offset, share of the road width.",
                               range="[0, 1]")
    bank_size: int = setting(
        1024, "Chain walks drawn once per run and process that every sample's motion is spliced from "
        "(synthtraj.generator.bank).", range=f"[16, {MAX_BANK_SIZE}]")
    bank_steps: int = setting(400, "Steps per bank walk.", range="[200, 100000]")
    piece: int = setting(20, "Steps of each bank piece a vehicle's motion is spliced from.",
                         range=f"[{TURN_STEPS + 1}, {WINDOW}]")
    match_speeds: bool = setting(
        True, "Start the vehicle's motion where the chain's next 10 s average a real window's speed "
        "(chain.window_speeds): sample speeds like the real data's.")
    pull_away: bool = setting(
        True, "A standing vehicle's extra futures may pull away (chain motion that stands, then goes).")

    def validate(self) -> None:
        """Raise SynthtrajError naming the setting (its flag where generate has one) for a bad value."""
        check(self, SynthtrajError, GENERATE_FLAGS)
        if self.turn_min > self.turn_max:
            raise SynthtrajError("turn_min..turn_max must lie in 0..180 degrees")

    def to_dict(self) -> dict:
        """The run's settings as written into its shards; maps only where fitted (as before it existed)."""
        d = asdict(self)
        d["fork_fallback"] = True  # recorded as before its setting was deleted: the shards' bytes stay
        if self.maps == "paper":
            del d["maps"]
        return d

    @property
    def holes(self) -> Holes:
        return Holes(self.hole_sidewalk, self.hole_road, self.hole_cell2, self.hole_cell4, self.hole_cell8,
                     self.hole_growth)


# The seed paper's recipe as its text gives it (generate --preset paper): extra futures that continue the
# chain from a point of the future with other transitions, and neither speed matching nor pull-away; its
# roads across the whole map; its lane, sidewalk, branching and future counts are the defaults already
PAPER = {"fork_share": 0.0, "match_speeds": False, "pull_away": False, "maps": "paper"}
# the settings `synthtraj generate` has a flag for (their errors name the flag; the others live in --config)
GENERATE_FLAGS = ("maps", "lane_width", "sidewalk_max", "branching", "max_futures", "unreachable",
                  "lidar_noise", "shift")
# fitted maps' holes can reach this many times the mean real map's (capped at 0.9 a pixel)
HOLE_HEADROOM = 2.5
# fitted maps: columns of the drawn window
OFFSET, ANGLE, SPEED = COLUMNS.index("offset"), COLUMNS.index("angle"), COLUMNS.index("speed")
SIDEWALK_FIT_MAX = 6.0  # m: widest sidewalk of fitted maps (the real ratio of sidewalk to road, at its p99)
# 0.5.0-0.8.0's default futures, the chain's continuations only (mostly other speeds on the same road): with
# no fork, lateral_accel changes nothing, so this alone gives 0.8.0's samples (and the paper's mechanism)
CONTINUATIONS = {"fork_share": 0.0}

PRE = (10, 60)  # road steps before the past (uniform range)
POST = (20, 80)  # road steps after the future
SEGMENT = PAST_LEN + FUTURE_LEN
SPAN_MAX = PRE[1] - 1 + SEGMENT + POST[1] - 1  # most steps of the vehicle's road
ROAD_STEPS = WINDOW  # chain steps of a fork, crossroad or unreachable road, and of a future's fork road
EXTEND = 150.0  # metres of straight road added at road ends, so roads leave the map
FORK_AHEAD = (2, 15)  # future steps before a fork ahead: it is 0.2-1.5 s ahead of the present (ours)
LEVEL_COLUMNS = 96  # sidewalk stretches drawn per road (a longer road reuses them cyclically)
COARSE_CELL, COARSE_SIZE = 2.0, 100  # metres per cell and cells per side of the unreachable-road check
MASK_STEP = 16  # chain steps per mask stroke: ~5 m at the bank's median 0.33 m/step, 32 m at 2 m/step
QUANTUM = 1 << 16  # synthetic positions are rounded to 1/65536 m: float32 low bytes become zeros, and
# steps stay finer than KITTI's standing tracks' (0.15 mm at their p10; 1/1024 m made 1 mm steps exact zeros)


# ------------------------------------------------------------------------------------------------- draws
SAMPLE_KEY = (0x5A3B, 0x1E5D)  # appended to the seed with a stage number: one random stream per stage
STAGES = {"road": 1, "futures": 2, "forks": 3, "unreachable": 4, "shift": 5, "noise": 6, "tracker_noise": 8,
          "maps": 9}


def _draws(seed: int, stage: int, indices: list[int], size: int) -> np.ndarray:
    """(n, size) uint64 random words of samples `indices` in a stage's stream: sample i owns words
    i*size .. (i+1)*size - 1 of that PCG64 stream, so they depend only on (seed, stage, i). One generator
    per run of consecutive indices, advanced to its first sample: far cheaper than one per sample."""
    idx = np.asarray(indices, dtype=np.int64)
    breaks = np.flatnonzero(np.diff(idx) != 1) + 1
    out = []
    for run in np.split(idx, breaks):
        bits = np.random.PCG64([seed, *SAMPLE_KEY, stage])
        bits.advance(int(run[0]) * size)
        out.append(bits.random_raw(len(run) * size).reshape(len(run), size))
    return out[0] if len(out) == 1 else np.concatenate(out)


def _stream(seed: int, stage: str, indices: list[int], fields: dict[str, int], n_bytes: int = 0) -> dict:
    """A stage's draws for samples `indices`: {name: (n, k) uniforms in [0, 1)} for each field, and "bytes"
    (n, n_bytes) uint8. The layout is fixed by the stage's own options, whatever a sample uses."""
    n_uni = sum(fields.values())
    words = _draws(seed, STAGES[stage], indices, n_uni + -(-n_bytes // 8))
    u = (words[:, :n_uni] >> np.uint64(11)) * 2.0**-53
    out, pos = {}, 0
    for name, k in fields.items():
        out[name] = u[:, pos : pos + k]
        pos += k
    out["bytes"] = words[:, n_uni:].view(np.uint8)[:, :n_bytes]
    return out


def _floor_int(u: np.ndarray, n) -> np.ndarray:
    """Uniform integers 0..n-1 from uniforms u in [0, 1)."""
    return np.minimum(np.floor(u * n).astype(np.int64), np.asarray(n) - 1)


def _lanes(config: GeneratorConfig, u: np.ndarray) -> np.ndarray:
    """Road widths (metres) from uniforms: one lane, or two with probability two_lane_prob."""
    return config.lane_width * np.where(u < config.two_lane_prob, 2, 1)


def _levels(raw: np.ndarray, roads: int) -> np.ndarray:
    """Sidewalk levels (n, roads, LEVEL_COLUMNS) from random bytes (n, roads * LEVEL_COLUMNS)."""
    return raw.reshape(len(raw), roads, LEVEL_COLUMNS) & np.uint8(SIDEWALK_LEVELS - 1)  # a power of 2


def _direction(a: np.ndarray, b: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Unit vectors (n, 2) from a to b, or along the heading `fallback` (n,) radians where a == b."""
    d = b - a
    ok = np.hypot(d[:, 0], d[:, 1]) > 1e-6
    return np.where(ok[:, None], unit(d), np.stack([np.cos(fallback), np.sin(fallback)], axis=1))


def _with_ends(seg: np.ndarray, out_start: np.ndarray, out_end: np.ndarray, start, end) -> np.ndarray:
    """Polylines (n, k, 2) prolonged straight by EXTEND metres at the start and end where `start`, `end`
    (n,) are true (else the end point is repeated). Returns (n, k + 2, 2)."""
    first = (seg[:, 0]
             + EXTEND * out_start * np.broadcast_to(np.asarray(start, np.float64), (len(seg),))[:, None])
    last = seg[:, -1] + EXTEND * out_end * np.broadcast_to(np.asarray(end, np.float64), (len(seg),))[:, None]
    return np.concatenate([first[:, None], seg, last[:, None]], axis=1)


@dataclass
class Roads:
    """Roads of a batch as rows: polylines (R, K, 2) road-frame metres (padded with their last point), the
    sample owning each (R,), widths (R,) metres and sidewalk levels (R, LEVEL_COLUMNS)."""

    points: list[np.ndarray]
    owner: list[np.ndarray]
    width: list[np.ndarray]
    levels: list[np.ndarray]

    def add(self, points: np.ndarray, owner: np.ndarray, width: np.ndarray, levels: np.ndarray) -> None:
        self.points.append(points)
        self.owner.append(owner)
        self.width.append(width)
        self.levels.append(levels)


# ------------------------------------------------------------------------------------------------- stages
@dataclass
class Vehicle:
    """The vehicle's motion and road in the road frame (origin at the present, past[-5] on -y)."""

    road: np.ndarray  # (n, SPAN_MAX + 1, 2) metres: its motion, padded after `span` with the last point
    polyline: np.ndarray  # (n, SPAN_MAX + 3, 2) metres: the road prolonged straight at both ends
    span: np.ndarray  # (n,) steps of the road's motion
    present: np.ndarray  # (n,) index of the present in `road`
    speed: np.ndarray  # (n, SPAN_MAX) m/step of each step
    heading: np.ndarray  # (n, SPAN_MAX) radians, road frame
    width: np.ndarray  # (n,) metres
    levels: np.ndarray  # (n, LEVEL_COLUMNS) sidewalk levels
    past: np.ndarray  # (n, 20, 2) metres
    future: np.ndarray  # (n, 40, 2) metres, the vehicle's own future
    motion_ids: np.ndarray  # (n, 59) int64 bank steps of the segment's 59 steps (see bank.splice)


def vehicle_road(config: GeneratorConfig, bank: TrajectoryBank, d: dict,
                 speeds: np.ndarray | None = None) -> Vehicle:
    """Stage 1: the vehicle's motion (spliced from the bank: its own, shared with no other sample) and road.
    With `speeds` (real windows' mean speeds, m/step; --match-speeds), the motion starts where the bank's
    next 10 s average one of them, drawn uniformly: the samples' speeds follow the real windows'."""
    n = len(d["pre"])
    rows = np.arange(n)
    pre = PRE[0] + _floor_int(d["pre"][:, 0], PRE[1] - PRE[0])
    span = pre + SEGMENT + POST[0] + _floor_int(d["post"][:, 0], POST[1] - POST[0])
    first = None if speeds is None else first_starts(bank, speeds[_floor_int(d["first"][:, 0], len(speeds))],
                                                      d["near"][:, 0])
    speed, heading, ids = splice(bank, d["first"][:, 0], d["joins"], SPAN_MAX, config.piece, first)
    speed, heading = smooth_motion(speed, heading, bank.smooth)
    z = positions(speed, heading, np.zeros((n, 2))).view(np.complex128)[..., 0]  # (n, SPAN_MAX + 1)
    p0 = pre + PAST_LEN - 1  # the present
    v = z[rows, p0 - 4] - z[rows, p0]
    angle = canonical_angles(v[:, None].view(np.float64))  # (n,) turns past[-5] onto the -y axis
    z = (z - z[rows, p0][:, None]) * np.exp(1j * angle)[:, None]
    heading = heading + angle[:, None]
    z = z[rows[:, None], np.minimum(np.arange(SPAN_MAX + 1)[None, :], span[:, None])]
    road = z[..., None].view(np.float64)
    end = np.minimum(span, SPAN_MAX)
    out_s = _direction(road[:, 10], road[:, 0], heading[:, 0] + np.pi)
    out_e = _direction(road[rows, end - 10], road[rows, end], heading[rows, end - 1])
    polyline = _with_ends(road, out_s, out_e, True, True)
    past = road[rows[:, None], pre[:, None] + np.arange(PAST_LEN)]
    future = road[rows[:, None], p0[:, None] + 1 + np.arange(FUTURE_LEN)]
    return Vehicle(road, polyline, span, p0, speed, heading, _lanes(config, d["lanes"][:, 0]),
                   _levels(d["bytes"], 1)[:, 0], past, future,
                   ids[rows[:, None], pre[:, None] + np.arange(SEGMENT - 1)])


def _distance_to_path(points: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Distances (n, k) metres of points (n, k, 2) to the polylines path (n, m, 2)."""
    # x and y apart (the same sums as over a last axis of 2, a third of the time): (n, k, m-1) each
    ax, ay = path[:, None, :-1, 0], path[:, None, :-1, 1]
    bx, by = np.diff(path[..., 0], axis=1)[:, None], np.diff(path[..., 1], axis=1)[:, None]
    px, py = points[..., 0, None] - ax, points[..., 1, None] - ay
    t = np.clip((px * bx + py * by) / np.maximum(bx * bx + by * by, 1e-12), 0, 1)
    dx, dy = px - t * bx, py - t * by
    return np.sqrt(dx * dx + dy * dy).min(axis=2)


def own_path(vehicle: Vehicle) -> np.ndarray:
    """(n, 42, 2) metres: the present, the own future and a point 200 m on along its final direction, the
    path another road's future must leave."""
    rows = np.arange(len(vehicle.future))
    f = vehicle.future
    out = _direction(f[:, -11], f[:, -1], vehicle.heading[rows, vehicle.present + FUTURE_LEN - 1])
    return np.concatenate([np.zeros((len(f), 1, 2)), f, (f[:, -1] + 200.0 * out)[:, None]], axis=1)


def extra_futures(config: GeneratorConfig, bank: TrajectoryBank, vehicle: Vehicle, want: np.ndarray, d: dict,
                  roads: Roads) -> tuple[np.ndarray, np.ndarray]:
    """Stage 2: want - 1 (n,) extra futures tried, each leaving the own future 0.2-1.5 s ahead and continuing
    the chain from that point with other transitions (the paper's "new trajectories initialised from points
    in the future segment"). A share `fork_share` of the tries steer onto a fork road (alternate sides). The
    tries kept are those a continuation would keep, each taking its fork where the fork ends farther than a
    lane width from the own path (prolonged), else its continuation. Every kept future ends at least
    min_future_sep from the other futures' ends; the ones that end off the own path get a road.
    Returns the futures (n, max_futures, 40, 2) metres (own first) and which are kept (n, max_futures)."""
    n, ne = len(vehicle.future), config.max_futures - 1
    futures = np.repeat(vehicle.future[:, None], ne + 1, axis=1)
    kept = np.zeros((n, ne + 1), bool)
    kept[:, 0] = True
    if ne == 0:
        return futures, kept
    b_ = np.arange(n)[:, None]
    j, h, start = _try_starts(config, bank, vehicle, d)
    # steer onto the fork: the heading ramps to +-alpha at a bounded lateral acceleration and yaw rate;
    # a continuation (alpha 0) keeps the chain's own headings
    fork = d["kind"] < config.fork_share  # (n, NE)
    alpha = (np.radians(config.turn_min + (config.turn_max - config.turn_min) * d["angle"]) * fork).ravel()
    side = (np.where(d["side"][:, :1] < 0.5, -1.0, 1.0) * (-1.0) ** np.arange(ne)).ravel()  # alternate sides
    at = vehicle.road[b_, vehicle.present[:, None] + j].reshape(-1, 2)

    def steer(r: np.ndarray, steps: int, turn_to: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Speeds (len(r), steps), chain headings and the added heading of a turn by turn_to (len(r),) radians
        (both (len(r), steps)) of the tries r (flat n * NE indices): the futures need their first steps only,
        a road the whole ROAD_STEPS (a prefix is computed alike)."""
        speed, heading = motion(bank, start[r], steps, h.ravel()[r])
        speed, heading = smooth_motion(speed, heading, bank.smooth)  # as the own motion
        rate = np.minimum(config.lateral_accel / np.maximum(10 * speed, 0.1),
                          np.radians(config.max_yaw_rate)) / 10
        return speed, heading, side[r, None] * np.minimum(np.cumsum(rate, axis=1), turn_to[:, None])

    t = np.arange(FUTURE_LEN)[None, None, :]
    own = t + 1 <= j[..., None]  # (n, NE, 40): still on the vehicle's road

    def candidates(speed: np.ndarray, heading: np.ndarray) -> np.ndarray:
        """(n, NE, 40, 2): the own future up to each try's point, then the try's motion."""
        pts = positions(speed, heading, at).reshape(n, ne, -1, 2)
        return np.where(own[..., None], vehicle.future[:, None],
                        pts[b_[..., None], np.arange(ne)[None, :, None], np.maximum(t + 1 - j[..., None], 0)])

    speed, heading, ramp = steer(np.arange(n * ne), FUTURE_LEN - FORK_AHEAD[0], alpha)
    path = own_path(vehicle)
    cand = candidates(speed, heading + ramp)  # forks where `fork`, continuations elsewhere
    ends = cand[:, :, -1].copy()  # (n, NE, 2)
    off = _distance_to_path(ends, path) > config.lane_width
    cont = candidates(speed, heading) if fork.any() else cand
    c_end = cont[:, :, -1]
    chosen = _keep_tries(want, fork, off, ends, c_end, kept,
                         functools.partial(_separate, config.min_future_sep, vehicle.future[:, None, -1]))
    cand = np.where(chosen[..., None, None], cand, cont)
    off = np.where(chosen, True, _distance_to_path(c_end, path) > config.lane_width)
    alpha = alpha * chosen.ravel()  # a road drawn for a continuation that ends off the path goes straight on
    futures[:, 1:] = cand
    owner, slot = np.nonzero(kept[:, 1:] & off)
    speed, heading, ramp = steer(owner * ne + slot, ROAD_STEPS, alpha[owner * ne + slot])
    _add_try_roads(config, roads, d, speed, heading + ramp, at[owner * ne + slot], owner, slot, ne)
    return futures, kept


def _try_starts(config: GeneratorConfig, bank: TrajectoryBank, vehicle: Vehicle,
                d: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """extra_futures' tries: (future steps before each try's point j (n, NE), the heading there (n, NE), the
    bank start of each try (n * NE,)). A vehicle that stood through its past up to the try's point may go
    instead (`pull_away`)."""
    b_ = np.arange(len(vehicle.future))[:, None]
    j = FORK_AHEAD[0] + _floor_int(d["j"], FORK_AHEAD[1] - FORK_AHEAD[0] + 1)  # (n, NE) future steps before
    q = vehicle.present[:, None] + j  # road point of each fork
    v, h = vehicle.speed[b_, q - 1], vehicle.heading[b_, q - 1]
    turn = wrap(h - vehicle.heading[b_, q - 1 - TURN_STEPS])
    start = pick(bank, v.ravel(), turn.ravel(), d["pick"].ravel(), join_tol(v.ravel()))
    if config.pull_away:  # a vehicle that stood through its past up to the try's point may go instead
        steps = vehicle.present[:, None] - PAST_LEN + 1 + np.arange(PAST_LEN - 1 + FORK_AHEAD[1])  # (n, 33)
        fastest = np.maximum.accumulate(vehicle.speed[b_, steps], axis=1)  # (n, 33) m/step so far
        standing = fastest[b_, PAST_LEN - 2 + j] < GO_STILL  # (n, NE): up to step q - 1
        start = pull_away(bank, start, standing.ravel(), v.ravel(), d["pick"].ravel())
    return j, h, start


def _separate(min_sep: float, own_end: np.ndarray, end: np.ndarray, others: np.ndarray,
              ok: np.ndarray) -> np.ndarray:
    """(n,): end (n, 2) at least min_sep from the own future's end own_end (n, 1, 2) and the kept `others`
    (n, NE, 2)."""
    prev = np.linalg.norm(end[:, None] - np.concatenate([own_end, others], axis=1), axis=-1)
    return np.where(ok, prev, np.inf).min(axis=1) >= min_sep


def _keep_tries(want: np.ndarray, fork: np.ndarray, off: np.ndarray, ends: np.ndarray, c_end: np.ndarray,
                kept: np.ndarray, separate: Callable) -> np.ndarray:
    """Keep the tries as continuations would be kept (`kept` (n, NE + 1) and `ends` (n, NE, 2) updated in
    place); each kept try takes its fork where that leaves the path. Returns the forks taken (n, NE)."""
    n, ne = fork.shape
    c_kept = kept.copy()
    chosen = np.zeros((n, ne), bool)
    for k in range(ne):
        c_kept[:, k + 1] = (k < want - 1) & separate(c_end[:, k], c_end, c_kept)
        chosen[:, k] = c_kept[:, k + 1] & fork[:, k] & off[:, k] & separate(ends[:, k], ends, kept)
        ends[:, k] = np.where(chosen[:, k, None], ends[:, k], c_end[:, k])
        kept[:, k + 1] = c_kept[:, k + 1] & separate(ends[:, k], ends, kept)
    return chosen


def _add_try_roads(config: GeneratorConfig, roads: Roads, d: dict, speed: np.ndarray, fh: np.ndarray,
                   at: np.ndarray, owner: np.ndarray, slot: np.ndarray, ne: int) -> None:
    """The road of each kept extra future that ends off the own path: its motion (speed, headings fh) from
    its point `at`, with a straight end; joins `roads` for sample `owner`, try `slot`."""
    seg = positions(speed, fh, at)
    out_e = _direction(seg[:, -11], seg[:, -1], fh[:, -1])
    roads.add(_with_ends(seg, out_e, out_e, False, True), owner, _lanes(config, d["lanes"][owner, slot]),
              _levels(d["bytes"], ne)[owner, slot])


def forks(config: GeneratorConfig, bank: TrajectoryBank, vehicle: Vehicle, count: np.ndarray, d: dict,
          roads: Roads) -> None:
    """Stage 3: `count` (n,) intersections at points of the vehicle's road (with its straight ends) inside
    the map and away from its future: forks and T junctions, or crossroads (crossroad_prob)."""
    nb = config.branching - 1
    if nb == 0:
        return
    n = len(count)
    b_ = np.arange(n)[:, None]
    main = vehicle.polyline
    p0 = vehicle.present
    segs = np.diff(main, axis=1)  # segment s joins main[s] and main[s+1]; road point k is main[k+1]
    seg_len = np.hypot(segs[..., 0], segs[..., 1])
    s_idx = np.arange(segs.shape[1])[None, :]
    seg_len[(s_idx >= p0[:, None] - 1) & (s_idx < p0[:, None] + FUTURE_LEN + 4)] = 0.0
    cum = np.cumsum(seg_len, axis=1)
    uf = d["at"] * cum[:, -1:]  # (n, 4 NB) candidate points: the first ones inside the map win
    i = np.minimum((cum[:, None, :] <= uf[..., None]).sum(axis=2), segs.shape[1] - 1)
    seg_i, len_i = segs[b_, i], seg_len[b_, i]
    pt = main[b_, i] + seg_i * ((uf - (cum[b_, i] - len_i)) / np.maximum(len_i, 1e-9))[..., None]
    inside = np.max(np.abs(pt), axis=2) < HALF - 10
    cand_ok = np.arange(4 * nb)[None, :] < 4 * count[:, None]
    best = np.argsort(np.where(cand_ok, np.where(inside, 0, 1), 2), axis=1, kind="stable")[:, :nb]
    owner, slot = np.nonzero(np.arange(nb)[None, :] < count[:, None])
    at = pt[b_, best][owner, slot]
    sk = seg_i[b_, best][owner, slot]
    turn = np.radians(40 + 100 * d["turn"][owner, slot]) * np.where(d["sign"][owner, slot] < 0.5, -1.0, 1.0)
    heading = np.arctan2(sk[:, 1], sk[:, 0]) + turn
    speed = 0.5 + d["speed"][owner, slot]
    start = pick(bank, speed, np.zeros_like(speed), d["pick"][owner, slot], join_tol(speed))
    seg, cs, ce = cut(bank, start[:, 0], start[:, 1], ROAD_STEPS, at, heading)
    cross = d["cross"][owner, slot] < config.crossroad_prob
    roads.add(_with_ends(seg, cs, ce, cross, True), owner, _lanes(config, d["lanes"][owner, slot]),
              _levels(d["bytes"], nb)[owner, slot])


def unreachable_roads(config: GeneratorConfig, bank: TrajectoryBank, vehicle: Vehicle, roads: Roads,
                      d: dict) -> np.ndarray:
    """Stage 4: road fragments placed anywhere whose points stay off a coarse mask of the reachable roads
    (grown by their sidewalks and a gap); 1..max_unreachable of them join the roads.
    Returns their count (n,)."""
    n = len(vehicle.span)
    nu = 3 * config.max_unreachable
    rows = np.arange(n)
    want = 1 + _floor_int(d["want"][:, 0], config.max_unreachable)
    grow = 2 * config.sidewalk_max + 6.0
    taken = np.zeros((n, COARSE_SIZE, COARSE_SIZE), np.uint8)
    # mask strokes join every MASK_STEP-th chain step of a road and its ends; a straight end is one stroke
    every = np.arange(0, SPAN_MAX + MASK_STEP, MASK_STEP)[None, :]
    span = vehicle.span[:, None]
    ends = np.concatenate([np.zeros((n, 1), np.int64), 1 + np.minimum(every, span), 1 + span,
                           np.full((n, 1), vehicle.polyline.shape[1] - 1)], axis=1)
    _draw_mask(taken, vehicle.polyline[rows[:, None], ends], rows, vehicle.width + grow)
    for pts, owner, width in zip(roads.points, roads.owner, roads.width):
        _draw_mask(taken, pts[:, np.r_[0 : ROAD_STEPS + 1 : MASK_STEP, ROAD_STEPS + 1, ROAD_STEPS + 2]],
                   owner, width + grow)
    o = np.arange(n * nu) // nu
    at = -HALF + 2 * HALF * d["at"].reshape(n * nu, 2)
    speed = 0.5 + d["speed"].ravel()
    start = pick(bank, speed, np.zeros_like(speed), d["pick"].ravel(), join_tol(speed))
    heading = np.pi * (2 * d["heading"].ravel() - 1)
    # the candidates: every fourth chain step (2-6 m apart at their 0.5-1.5 m/step: they cannot step over a
    # mask stroke, 15 m or wider) and the last one, each on the mask's 2 m grid; only the chosen are cut whole
    probe = cut(bank, start[:, 0], start[:, 1], ROAD_STEPS, at, heading,
                np.r_[0 : ROAD_STEPS + 1 : 4, ROAD_STEPS])
    cell = np.floor(probe[0] / COARSE_CELL + COARSE_SIZE / 2).astype(np.int64)
    ok = ((cell >= 0) & (cell < COARSE_SIZE)).all(axis=2)  # points on the grid
    cell = np.clip(cell, 0, COARSE_SIZE - 1)
    free = ~(taken[o[:, None], cell[..., 1], cell[..., 0]].astype(bool) & ok).any(axis=1)
    rank = np.cumsum(free.reshape(n, nu), axis=1).ravel()  # free candidates so far in this sample
    chosen = np.flatnonzero(free & (rank <= want[o]))
    seg, cs, ce = cut(bank, start[chosen, 0], start[chosen, 1], ROAD_STEPS, at[chosen], heading[chosen])
    roads.add(_with_ends(seg, cs, ce, False, False), o[chosen],
              _lanes(config, d["lanes"].ravel()[chosen]), _levels(d["bytes"], nu).reshape(n * nu, -1)[chosen])
    return np.bincount(o[chosen], minlength=n)


def shift_offset(config: GeneratorConfig, vehicle: Vehicle, d: dict, reach: np.ndarray | None = None,
                 leaves: np.ndarray | None = None) -> np.ndarray:
    """Stage 5: (n, 2) metres, the vehicle's offset from its road's centre line across the road at the
    present, > 0 = the driver's right: the drawn real window's (its offset column, fitted maps; a vehicle
    parked beside its road is moved onto its edge where `leaves` (n,) bool, an extra future drives off along
    the road), else a share N(shift_mean, shift_std) of the road width clipped to +-0.45."""
    if reach is not None:
        dd = reach[:, OFFSET]
        if leaves is not None:
            dd = np.where(leaves, np.clip(dd, -vehicle.width / 2, vehicle.width / 2), dd)
    else:
        un = d["normal"]  # Box-Muller: a standard normal from two uniforms
        normal = np.sqrt(-2 * np.log1p(-un[:, 0])) * np.cos(2 * np.pi * un[:, 1])
        dd = vehicle.width * np.clip(config.shift_mean + config.shift_std * normal, -0.45, 0.45)
    h = vehicle.heading[np.arange(len(dd)), vehicle.present - 1]
    return dd[:, None] * np.stack([-np.sin(h), np.cos(h)], axis=1)  # the driver's right: -x canonical


def tracker_noise(noise: TrackerNoise, past: np.ndarray, futures: np.ndarray, kept: np.ndarray,
                  d: dict, road_angle: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stage 8, trajectories only: a residual sequence bootstrapped from blocks of real windows' steps
    (noise.replay: of the regime and about the speed of the own smooth 6 s path; draws d["window"],
    d["offset"], d["mirror"] (n, NOISE_BLOCKS)) laid onto the smooth past + each kept future, (n, 20, 2) and
    (n, F, 40, 2) metres (`kept` (n, F); the own future, column 0, always is), along and across each path's
    direction. A standing sequence replaces the own path by its mean point, turned so that its past[-5] lies
    behind past[-1] along the road; a future that pulls away from it goes on smooth from where it leaves. Then
    past and futures are re-expressed in the frame of the noisy past (origin past[-1], past[-5] on -y), as
    `convert` takes a real track's frame from its noisy points; the map is not moved. Futures not kept are
    returned as they came. `road_angle` (n,) radians (fitted maps: a standing window's road angle, 0 for the
    others) turns a standing sample's jitter, and so its frame, by that angle to the road, as a real standing
    vehicle's frame lies at any angle to its road; one whose past[-5] is its present takes the angle itself.
    Returns the past, the futures and the frame's angle (n,) radians: the road frame turned by it is the
    sample's (the map of a standing sample is turned alike)."""
    r, f = np.nonzero(kept)  # row-major: each sample's own future first
    tracks = np.concatenate([past[r], futures[r, f]], axis=1)  # (m, 60, 2): past + one kept future
    own = tracks[f == 0]  # (n, 60, 2)
    res, stands = noise.replay(mean_speed(own), d)
    standing = stands[r, None]  # (m, 1); res (n, 60, 2) [along, across]
    # a standing window turned so that its past[-5] - past[-1] lies along the road's -y turned by -theta:
    # the frame re-taken below is the road's turned by theta, the futures that pull away along the road with
    # it (the map is turned by the same angle)
    theta = np.zeros(len(own)) if road_angle is None else np.where(stands, road_angle, 0.0)  # (n,)
    turn = (canonical_angles(res[:, PAST_LEN - 5] - res[:, PAST_LEN - 1]) - theta)[r, None]  # (m, 1)
    phi = np.where(standing, turn, held_headings(tracks))  # (m, 60)
    a, b = res[r, :, 0], res[r, :, 1]
    c, s = np.cos(phi), np.sin(phi)
    shift = np.stack([c * a - s * b, s * a + c * b], axis=-1)  # (m, 60, 2) road frame
    # standing: every track moves by what moves the own path onto its mean point plus the window; a future
    # that pulls away keeps the shift of the point where it leaves the own path (a standing tracker's jumps
    # are no moving vehicle's noise)
    shared = np.maximum.accumulate(np.where((tracks == own[r]).all(axis=-1), np.arange(SEGMENT), 0), axis=1)
    at = shared[..., None]
    still = (tracks - np.take_along_axis(own[r], at, axis=1)) + np.take_along_axis(own.mean(axis=1)[r, None]
                                                                                   + shift, at, axis=1)
    tracks = np.where(standing[..., None], still, tracks + shift)  # the own path exactly its point + window
    own = tracks[f == 0]
    origin = own[:, PAST_LEN - 1]
    jitter = own[:, PAST_LEN - 5] - origin
    free = (jitter == 0).all(axis=1)  # past[-5] at the present: any frame is canonical, take theta's
    angle = np.where(free & (theta != 0), theta, canonical_angles(jitter))  # (n,)
    c, s = np.cos(angle)[r, None], np.sin(angle)[r, None]
    x, y = (tracks - origin[r, None]).transpose(2, 0, 1)  # (m, 60) each
    out = np.stack([c * x - s * y, s * x + c * y], axis=-1)  # counter-clockwise by angle
    noisy = futures.copy()
    noisy[r, f] = out[:, PAST_LEN:]
    return out[f == 0, :PAST_LEN], noisy, angle


def rasterise(config: GeneratorConfig, vehicle: Vehicle, roads: Roads, offset: np.ndarray,
              sidewalk_max: np.ndarray | None = None) -> list[MapPlan]:
    """Stage 6: every road moved by the shift (the map is centred on the shifted present), resampled within
    reach of the map and planned as road and sidewalk strokes, one plan per sample; sidewalks up to
    config.sidewalk_max metres wide, or `sidewalk_max` (n,) metres per sample (fitted maps)."""
    n = len(offset)
    owner = np.concatenate([np.arange(n), *roads.owner])
    # every second chain point (<= 4 m apart, the resampling's spacing) and the ends: half the work
    main_r, main_n = resample_rows(vehicle.polyline[:, ::2] - offset[:, None], np.zeros((n, 2)))
    others = np.concatenate(roads.points) if roads.points else np.zeros((0, ROAD_STEPS + 3, 2))
    oth_r, oth_n = resample_rows(others[:, ::2] - offset[owner[n:], None], np.zeros((len(others), 2)))
    kmax = max(main_r.shape[1], oth_r.shape[1])
    pts = np.concatenate([_pad_to(main_r, kmax), _pad_to(oth_r, kmax)])  # (R, K, 2)
    return plan_maps(pts, np.concatenate([main_n, oth_n]), np.concatenate([vehicle.width, *roads.width]),
                     owner, np.concatenate([vehicle.levels, *roads.levels]), n,
                     config.sidewalk_max if sidewalk_max is None else sidewalk_max, config.sidewalk_piece)


def noise_windows(config: GeneratorConfig, seed: int, d: dict, shares: np.ndarray | None = None,
                  level: list | None = None, kind: list | None = None
                  ) -> Callable[[np.ndarray, int, np.ndarray | None], None]:
    """Stage 7: LiDAR-like holes (maps.apply_holes) for the drawn map of row r, in place: pixel draws from a
    window of the run's texture at the sample's own offset, cell holes from a window of one of the run's cell
    masks. With `shares` (fitted maps: the real maps' hole share per regime by distance from the path, (R, B),
    mapfit) the holes are placed by each pixel's distance from the path line as in the regime `kind` (n,) of
    the drawn real window (maps.hole_profile), and `level` (n,) scales them per map (that window's hole share
    relative to the mean). Returns noise(map, r, dist),
    applied to each map as it is drawn (so it is still in the CPU's cache)."""
    headroom = 1.0 if level is None else HOLE_HEADROOM
    holes, lut = (config.holes, None) if shares is None else hole_profile(config.holes, shares, headroom)
    texture, masks, spare = noise_texture(seed, holes)
    at = _floor_int(d["at"], TEXTURE - MAP_SIZE).tolist()  # (n, 2) window corners in the texture
    span = masks.shape[1] - MAP_SIZE + 1  # window offsets in a cell mask
    cell_at = _floor_int(d["mask"], [len(masks), span, span]).tolist()  # (n, 3): mask, row, column

    def noise(m: np.ndarray, r: int, dist: np.ndarray | None = None) -> None:
        (y, x), (k, dy, dx) = at[r], cell_at[r]
        pixels = texture[y : y + MAP_SIZE, x : x + MAP_SIZE]
        cells = masks[k, dy : dy + MAP_SIZE, dx : dx + MAP_SIZE]
        if lut is not None and dist is not None:
            scale = 1.0 if level is None else level[r]  # the lookup's largest share has the headroom
            pixels, cells = spare_holes(pixels, cells, spare[y : y + MAP_SIZE, x : x + MAP_SIZE],
                                        lut[kind[r]], dist, scale)
        apply_holes(m, pixels, cells)

    return noise


def map_reach(config: GeneratorConfig, chain: MarkovChain, vehicle: Vehicle, d: dict) -> np.ndarray | None:
    """Fitted maps: (n, 9) the values (mapfit.COLUMNS: road width, reach, sidewalk, holes, offset, angle) of
    one real window per sample, of about the vehicle's own mean speed (MapStats.pick; the angle kept for a
    standing vehicle only); None for the paper's maps or a chain without them."""
    stats = chain.maps if config.maps == "fitted" else None
    if stats is None:
        return None
    speed = mean_speed(np.concatenate([vehicle.past, vehicle.future], axis=1))  # (n,) the smooth 6 s path
    reach = stats.pick(speed, d["window"][:, 0])
    reach[regime(speed) != 0, ANGLE] = 0.0  # only a standing vehicle's road lies at an angle to its frame
    return reach


def fitted_sidewalks(config: GeneratorConfig, reach: np.ndarray) -> np.ndarray:
    """Fitted maps: (n,) metres, the widest sidewalk of each sample's roads, so that their mean visible width
    (the levels' mean half of it, less the pixel holes) is the real window's sidewalk width reach[:, 4]; the
    same with --no-lidar-noise (the switch changes only the holes)."""
    seen = 0.5 * (1 - config.hole_sidewalk)
    return np.minimum(reach[:, 4] / seen, SIDEWALK_FIT_MAX)


def show_reach(config: GeneratorConfig, canvas: np.ndarray, reach: np.ndarray, past: np.ndarray,
               futures: np.ndarray) -> np.ndarray:
    """Fitted maps: cut canvas (360, 360) to what a real map shows around the path line of past (20, 2) and
    the own future futures[0] (maps.reach_mask with reach (4,)); the past and every future (F, 40, 2) keep
    their road (a lane and a sidewalk to each side). Returns the distance from the path line (mapfit's coarse
    grid, metres), by which the noise places its holes."""
    dist, arc = line_fields(*path_line(past, futures[0]), coarse=True)
    radius = max(reach[0], config.lane_width) / 2 + config.sidewalk_max
    reach_mask(canvas, dist, arc, reach, [past, *futures], radius)
    return dist


def hole_paths(reach: np.ndarray, past: np.ndarray, futures: np.ndarray, kept: np.ndarray
               ) -> tuple[list[int], list[int]]:
    """Fitted maps: by which path each sample's holes are placed, and as in which regime (noise_windows).
    The own path and the drawn window's regime, but for a standing sample whose fastest kept future pulls
    away (is slow or fast over past + future): that future, in its regime. A real standing vehicle's future
    stands, so the real maps say nothing of holes under one that drives off; a driving one's say where they
    are. Returns (n,) future indices (0: the own) and (n,) regimes, as lists."""
    path = np.concatenate([np.repeat(past[:, None], futures.shape[1], axis=1), futures], axis=2)  # n,F,60,2
    speed = np.where(kept, mean_speed(path), -1.0)
    fastest = speed.argmax(axis=1)
    fast_kind = regime(speed[np.arange(len(speed)), fastest])
    kind = regime(reach[:, SPEED])
    away = (kind == 0) & (fast_kind > 0)
    return np.where(away, fastest, 0).tolist(), np.where(away, fast_kind, kind).tolist()


def _draw_mask(taken: np.ndarray, pts: np.ndarray, owner: np.ndarray, width: np.ndarray) -> None:
    """Draw polylines pts (R, k, 2) road-frame metres as strokes `width` (R,) metres wide into the coarse
    masks taken[owner] (n, COARSE_SIZE, COARSE_SIZE), one cv2 call per (mask, width)."""
    px = np.rint((pts / COARSE_CELL + COARSE_SIZE / 2) * 4).astype(np.int32)  # 1/4 cells
    thick = np.maximum(np.rint(width / COARSE_CELL).astype(np.int64), 1)
    order, groups = group_rows(owner, thick)
    px = px[order]
    for o, t, rows in groups:
        cv2.polylines(taken[o], px[rows], False, 1, t, cv2.LINE_8, 2)


def _pad_to(roads: np.ndarray, k: int) -> np.ndarray:
    """(R, K0, 2) -> (R, k, 2) by repeating each row's last point."""
    if roads.shape[1] >= k:
        return roads
    return np.concatenate([roads, np.repeat(roads[:, -1:], k - roads.shape[1], axis=1)], axis=1)


def _quantize(xy: np.ndarray) -> np.ndarray:
    """float32 metres rounded to 1/QUANTUM m: compresses ~25% better in shards, far below any error scale."""
    return (np.rint(xy * QUANTUM) / QUANTUM).astype(np.float32)


# ------------------------------------------------------------------------------------------------- samples
def stage_draws(config: GeneratorConfig, seed: int, indices: list[int]) -> dict[str, dict]:
    """Every stage's draws for samples `indices` (see `_stream`); a switched-off stage draws nothing."""
    ne, nb, nu = config.max_futures - 1, config.branching - 1, 3 * config.max_unreachable
    joins = -(-SPAN_MAX // config.piece) - 1
    spec = {
        "road": ({"pre": 1, "post": 1, "lanes": 1, "first": 1, "joins": joins, "near": 1}, LEVEL_COLUMNS),
        "futures": ({"want": 1, "j": ne, "side": 1, "angle": ne, "pick": ne, "lanes": ne, "kind": ne},
                    ne * LEVEL_COLUMNS),
        "forks": ({"branching": 1, "at": 4 * nb, "turn": nb, "sign": nb, "speed": nb, "pick": nb, "cross": nb,
                   "lanes": nb}, nb * LEVEL_COLUMNS),
    }
    if config.unreachable:
        spec["unreachable"] = ({"want": 1, "at": 2 * nu, "heading": nu, "speed": nu, "pick": nu, "lanes": nu},
                               nu * LEVEL_COLUMNS)
    if config.shift:
        spec["shift"] = ({"normal": 2}, 0)
    if config.lidar_noise:
        spec["noise"] = ({"at": 2, "mask": 3}, 0)
    spec["tracker_noise"] = ({"window": NOISE_BLOCKS, "offset": NOISE_BLOCKS, "mirror": NOISE_BLOCKS}, 0)
    if config.maps == "fitted":
        spec["maps"] = ({"window": 1}, 0)
    return {stage: _stream(seed, stage, indices, fields, n_bytes)
            for stage, (fields, n_bytes) in spec.items()}


def check_chain(config: GeneratorConfig, chain: MarkovChain) -> None:
    """SynthtrajError unless `chain` holds what `config` draws from (the tracker-noise windows, the real
    window speeds of `match_speeds`): a chain fitted on no track of SEGMENT points holds neither."""
    if len(chain.noise.starts) == 0:
        raise SynthtrajError(f"the chain has no tracker-noise windows (fitted on no track of {SEGMENT} "
                             "points); refit it on longer tracks")
    if config.match_speeds and len(chain.window_speeds) == 0:
        raise SynthtrajError(f"match_speeds: the chain has no real window speeds (fitted on no track of "
                             f"{SEGMENT} points); set match_speeds = false in --config")


def iter_samples(config: GeneratorConfig, chain: MarkovChain, seed: int,
                 indices) -> Iterator[tuple[Sample, MapPlan]]:
    """Samples `indices` of run `seed` and the plans (strokes) of their maps: planned together, each map drawn
    and noised as its sample is yielded (one map at a time in the cache, not a batch of them in memory).
    Sample i draws only its own words of each stage's random stream and every array operation is per sample,
    so a sample does not depend on the others of its batch: build_samples(..., [i])[0] equals the i-th entry
    of any batch."""
    indices = [int(i) for i in indices]
    n = len(indices)
    if n == 0:
        return
    bank = make_bank(chain, seed, config.bank_size, config.bank_steps)
    d = stage_draws(config, seed, indices)
    roads = Roads([], [], [], [])
    check_chain(config, chain)
    vehicle = vehicle_road(config, bank, d["road"], chain.window_speeds if config.match_speeds else None)
    reach = map_reach(config, chain, vehicle, d["maps"]) if "maps" in d else None
    if reach is not None:  # the vehicle's road as wide as the real window's
        vehicle.width = np.maximum(reach[:, 0], 1.0)
    want = 1 + _floor_int(d["futures"]["want"][:, 0], config.max_futures)  # futures, uniform in 1..max
    low = np.minimum(want, config.branching)  # b: b - 1 intersections, room for the wanted futures if it can
    branching = low + _floor_int(d["forks"]["branching"][:, 0], config.branching - low + 1)
    futures, kept = extra_futures(config, bank, vehicle, np.minimum(want, branching), d["futures"], roads)
    forks(config, bank, vehicle, branching - kept.sum(axis=1), d["forks"], roads)
    n_unreach = (unreachable_roads(config, bank, vehicle, roads, d["unreachable"]) if config.unreachable
                 else np.zeros(n, np.int64))
    offset = (shift_offset(config, vehicle, d["shift"], reach, kept[:, 1:].any(axis=1)) if config.shift
              else np.zeros((n, 2)))
    plans = rasterise(config, vehicle, roads, offset,
                      None if reach is None else fitted_sidewalks(config, reach))
    shares = None if reach is None else chain.maps.holes.astype(np.float64)
    level = None if reach is None else reach[:, 5].tolist()
    past, futures, frame = tracker_noise(chain.noise, vehicle.past, futures, kept, d["tracker_noise"],
                                         None if reach is None else reach[:, ANGLE])
    by, kind = (None, None) if reach is None else hole_paths(reach, past, futures, kept)
    noise = noise_windows(config, seed, d["noise"], shares, level, kind) if config.lidar_noise else None
    q_past, q_fut = _quantize(past), _quantize(futures)
    lanes = np.rint(vehicle.width / config.lane_width).astype(int)
    tags = zip(branching.tolist(), n_unreach.tolist(), lanes.tolist())
    for r, (index, (b, m, k)) in enumerate(zip(indices, tags)):
        canvas = draw(plans[r])
        dist = None if reach is None else show_reach(config, canvas, reach[r], past[r], futures[r][kept[r]])
        if noise is not None and by is not None and by[r]:  # holes along the future that pulls away
            dist = line_fields(*path_line(past[r], futures[r, by[r]]), coarse=True)[0]
        if noise is not None:
            noise(canvas, r, dist)
        if reach is not None and reach[r, ANGLE]:  # a standing sample: its road at its angle to the frame
            canvas = turn_map(canvas, frame[r])
        yield (Sample(index=index, source="synthetic", map=canvas, past=q_past[r], futures=q_fut[r][kept[r]],
                      tags={"branches": str(b), "unreachable": str(m), "lanes": str(k)}), plans[r])


def build_samples(config: GeneratorConfig, chain: MarkovChain, seed: int,
                  indices) -> list[tuple[Sample, MapPlan]]:
    """Samples `indices` of run `seed` and the plans of their maps, as a list (see `iter_samples`)."""
    return list(iter_samples(config, chain, seed, indices))


def build_sample(config: GeneratorConfig, chain: MarkovChain, seed: int,
                 index: int) -> tuple[Sample, MapPlan]:
    """Sample `index` of run `seed` and the plan (strokes) of its map; the sample's map is drawn and
    noised."""
    return build_samples(config, chain, seed, [index])[0]


def generate_sample(config: GeneratorConfig, chain: MarkovChain, seed: int, index: int) -> Sample:
    """Sample `index` of run `seed`: depends only on (config, chain, seed, index)."""
    return build_sample(config, chain, seed, index)[0]


BATCH = 100  # samples computed together by generate_samples


def generate_samples(config: GeneratorConfig, chain: MarkovChain, seed: int, lo: int,
                     hi: int) -> Iterator[Sample]:
    """Samples lo..hi-1 of run `seed`, computed BATCH at a time (the same samples as generate_sample)."""
    for start in range(lo, hi, BATCH):
        for sample, _ in iter_samples(config, chain, seed, range(start, min(hi, start + BATCH))):
            yield sample


# ------------------------------------------------------------------------------------------------- KITTI
def kitti_sample(index: int, window, split: str, protocol: str) -> Sample:
    """A real KITTI window (synthtraj.sources.kitti.Window) as a Sample with one future."""
    return Sample(
        index=index,
        source="kitti",
        map=window.map,
        past=window.past.astype(np.float32),
        futures=window.future[None].astype(np.float32),
        tags={"video": window.video, "track": window.track, "cls": window.cls, "start": str(window.start),
              "split": split, "protocol": protocol, "zeroed": "true" if window.zeroed else "false"},
    )


def convert_kitti(root: str | os.PathLike, out: str | os.PathLike, split: str = "test",
                  protocol: str = "mantra", shard_size: int = 1000, overwrite: bool = False,
                  on_shard: Callable[[dict], None] | None = None, val_drives: tuple[int, ...] = ()) -> dict:
    """Write the real windows of a KITTI split (MANTRA format) into shards, one future each; returns the
    manifest (2907 test / 8613 train samples for the real data). With `val_drives`, split "train" leaves
    those train drives out and "val" writes them alone."""
    from synthtraj import __version__
    from synthtraj.sources import kitti
    from synthtraj.store.outdir import OutputLock, prepare_output, remove_ours
    from synthtraj.store.shards import ShardWriter

    if shard_size < 1:
        raise SynthtrajError(f"--shard-size must be >= 1, got {shard_size}")
    windows = kitti.iter_windows(root, split, protocol, val_drives=val_drives)  # checks before writing
    metadata = {"source": "kitti", "split": split, "protocol": protocol,
                "kitti_sha256": kitti.source_hashes(root), "synthtraj_version": __version__}
    if val_drives:
        metadata["val_drives"] = sorted(val_drives)
    with OutputLock(out):
        d = prepare_output(out, overwrite=overwrite)
        try:
            with ShardWriter(d, shard_size=shard_size, metadata=metadata, on_shard=on_shard) as w:
                for i, win in enumerate(windows):
                    w.write(kitti_sample(i, win, split, protocol))
        except Exception:  # an unreadable map, a full disk: no half-converted folder is left
            remove_ours(d)  # then the lock removes the folder if it created it
            raise
    return w.manifest
