"""Synthetic samples: a chain trajectory split 20 past + 40 future, 1..5 futures, and a map drawn around them.

The recipe (paper, DESIGN.md "Maps and samples"), in `build_samples` (a batch of samples computed with
array operations over the batch; `build_sample` is a batch of one and gives the same bytes):
1. the vehicle's road is a window of a chain trajectory holding the 60-point segment, prolonged straight at
   both ends so it leaves the map ("roads are born from agents' paths"); one or two lanes wide;
2. more futures: continuations drawn at points of the future segment with the speed found there, kept when
   their end points are distinct; each keeps its own road, so every fork on the vehicle's way is a future;
3. b in 1..branching forks or crossroads start at points of the vehicle's road away from its future;
4. unreachable roads: road fragments that touch no other road (checked on a coarse grid);
5. the trajectory is shifted across its road, biased to the driver's right (-x in the canonical frame, as
   measured on real KITTI samples), then everything goes into the canonical frame (geometry), the roads are
   drawn (maps) and LiDAR-like noise is added.

Chain trajectories come from a bank drawn once per run and process (`make_bank`). Sample i depends only on
(config, chain, seed, i): it draws a fixed-layout vector of uniforms and random bytes from its own stretch
of the run's PCG64 stream (`_draws`) and cuts its windows from the bank, itself a function of (chain, seed,
bank size); every array operation of a batch acts on each sample's own rows. So the same seed gives the same samples for any number
of workers, and an interrupted run can resume.
"""

from __future__ import annotations

import ctypes
import json
import multiprocessing
import os
import signal
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from synthtraj.chain import MarkovChain
from synthtraj.errors import SynthtrajError
from synthtraj.geometry import FUTURE_LEN, MAP_SIZE, PAST_LEN
from synthtraj.maps import (
    HALF,
    SIDEWALK_LEVELS,
    MapPlan,
    apply_noise,
    draw,
    group_rows,
    noise_keep,
    plan_maps,
    resample_rows,
)


@dataclass
class Sample:
    """One sample in the canonical frame (origin = present, moving along +y, map centred on the present)."""

    index: int
    source: str  # "synthetic" | "kitti"
    map: np.ndarray  # (360, 360) uint8 labels 0 background, 1 road, 2 sidewalk; row 180 + 2y, column 180 + 2x
    past: np.ndarray  # (20, 2) float32 metres, past[-1] == (0, 0), past[-5] on the negative y axis
    futures: np.ndarray  # (F, 40, 2) float32 metres, F in 1..5
    tags: dict[str, str] = field(default_factory=dict)  # kitti: video, track, cls, start, protocol, zeroed


@dataclass
class GeneratorConfig:
    """Every parameter of the map and sample recipe. Defaults are the paper's values where it gives one
    (lane 6 m, sidewalk up to 1.5 m, up to 5 branches, up to 5 futures, every augmentation on); the others are
    ours and say so."""

    lane_width: float = 6.0  # m, one lane (paper)
    two_lane_prob: float = 0.3  # share of roads with two lanes, double width (paper: "some"; ours)
    sidewalk_max: float = 1.5  # m, widest sidewalk (paper); width varies along the road in 0..max
    sidewalk_piece: float = 12.0  # m, mean length of a stretch of constant sidewalk width (ours)
    branching: int = 5  # forks/crossroads per sample: b uniform in 1..branching (paper: up to 5)
    crossroad_prob: float = 0.5  # a branch crosses its road (else a T / fork) (ours)
    max_futures: int = 5  # futures per sample: uniform in 1..max_futures, fewer when not distinct (paper)
    min_future_sep: float = 4.0  # m, final points of two futures at least this far apart (ours)
    unreachable: bool = True  # roads not connected to the vehicle's road, or behind it (paper)
    max_unreachable: int = 2  # unreachable roads: uniform in 1..max_unreachable (ours)
    lidar_noise: bool = True  # drop road/sidewalk pixels, more far from the centre (paper)
    noise_near: float = 0.0  # drop probability at the centre (ours)
    noise_far: float = 0.5  # drop probability 90 m from the centre and beyond, quadratic in between (ours)
    noise_block: int = 8  # px, side of the square cells dropped together: 4 m (ours; <= 4 KB/sample, and a
    # cell's row is one 64-bit word, so the noise is one AND per word)
    shift: bool = True  # shift the trajectory orthogonally to its road (paper)
    shift_mean: float = 0.25  # mean lateral offset as a share of the road width, > 0 = right (ours)
    shift_std: float = 0.15  # std of the lateral offset, share of the road width (ours)
    bank_size: int = 1024  # chain trajectories drawn once per run and process (ours; see make_bank)
    bank_steps: int = 400  # steps per bank trajectory (ours)

    def validate(self) -> None:
        """Raise SynthtrajError naming the option for out-of-range values."""
        checks = [
            (self.lane_width > 0, f"--lane-width must be > 0, got {self.lane_width}"),
            (0 <= self.two_lane_prob <= 1, f"--two-lane-prob must be in 0..1, got {self.two_lane_prob}"),
            (self.sidewalk_max >= 0, f"--sidewalk-max must be >= 0, got {self.sidewalk_max}"),
            (self.sidewalk_piece > 0, f"sidewalk_piece must be > 0, got {self.sidewalk_piece}"),
            (self.branching >= 1, f"--branching must be >= 1, got {self.branching}"),
            (0 <= self.crossroad_prob <= 1, f"crossroad_prob must be in 0..1, got {self.crossroad_prob}"),
            (1 <= self.max_futures <= 5, f"--max-futures must be in 1..5, got {self.max_futures}"),
            (self.min_future_sep >= 0, f"--min-future-sep must be >= 0, got {self.min_future_sep}"),
            (self.max_unreachable >= 1, f"--max-unreachable must be >= 1, got {self.max_unreachable}"),
            (0 <= self.noise_near <= 1 and 0 <= self.noise_far <= 1, "noise probabilities must be in 0..1"),
            (self.noise_block >= 1, f"noise_block must be >= 1, got {self.noise_block}"),
            (self.shift_std >= 0, f"shift_std must be >= 0, got {self.shift_std}"),
            (self.bank_size >= 16, f"bank_size must be >= 16, got {self.bank_size}"),
            (self.bank_steps >= 200, f"bank_steps must be >= 200, got {self.bank_steps}"),
        ]
        for ok, message in checks:
            if not ok:
                raise SynthtrajError(message)

    def to_dict(self) -> dict:
        return asdict(self)


# ------------------------------------------------------------------------------------------------- bank
@dataclass
class TrajectoryBank:
    """Chain trajectories drawn once per run (B of L steps, from the origin heading +y) and what the
    generator looks up in them."""

    xy: np.ndarray  # (B, L+1, 2) float64 metres
    heading: np.ndarray  # (B, L) float64 radians, ccw from +x, of step t -> t+1
    speed: np.ndarray  # (B, L) float64 metres per step (0.1 s)
    back: np.ndarray  # (B, L+1) int64: last point at least TANGENT metres before point t (or 0)
    ahead: np.ndarray  # (B, L+1) int64: first point at least TANGENT metres after point t (or L)
    starts: np.ndarray  # (S, 2) int64 (trajectory, step) usable as the start of a new road, sorted by speed
    start_speed: np.ndarray  # (S,) float64 speed of the step before each start, ascending
    below: np.ndarray  # (G,) int64: starts whose speed is below g * SPEED_GRID m/step (searchsorted as a table)


SPEED_GRID = 1e-3  # m/step: resolution of the bank's speed table
BANK_KEY = (0xBA4C, 0x5EED)  # appended to the seed: the bank's random stream, never a sample's [seed, i]
TANGENT = 3.0  # metres over which a road's end direction is measured
_BANKS: dict[tuple, TrajectoryBank] = {}


def make_bank(chain: MarkovChain, seed: int, size: int, steps: int) -> TrajectoryBank:
    """Draw `size` chain trajectories of `steps` steps in one vectorised call, cached per process.

    chain.sample costs ~0.5 us per step and trajectory in a batch but ~4 ms per call for one sample's few
    trajectories, so samples cut their windows from this bank (a function of chain, seed and size only)."""
    key = (chain.sha256, seed, size, steps)
    if key in _BANKS:
        return _BANKS[key]
    xy = chain.sample(size, steps, np.random.default_rng([seed, *BANK_KEY]))  # (B, L+1, 2)
    d = np.diff(xy, axis=1)
    speed = np.linalg.norm(d, axis=2)
    heading = np.arctan2(d[..., 1], d[..., 0])
    still = speed < 1e-9  # exact zero steps have no direction: keep the previous one
    if still.any():
        idx = np.where(still, 0, np.arange(steps)[None, :])
        np.maximum.accumulate(idx, axis=1, out=idx)
        heading = np.take_along_axis(heading, idx, axis=1)
    arc = np.concatenate([np.zeros((size, 1)), np.cumsum(speed, axis=1)], axis=1)  # (B, L+1)
    flat = (arc + (arc[:, -1:].max() + 10 * TANGENT) * np.arange(size)[:, None]).ravel()  # rows never overlap
    row0 = (np.arange(size) * (steps + 1))[:, None]
    back = np.searchsorted(flat, flat - TANGENT, side="right").reshape(size, -1) - 1 - row0
    ahead = np.searchsorted(flat, flat + TANGENT, side="left").reshape(size, -1) - row0
    b, t = np.meshgrid(np.arange(size), np.arange(1, steps - ROAD_STEPS), indexing="ij")
    before = speed[b, t - 1].ravel()
    order = np.argsort(before, kind="stable")
    grid = np.arange(int(before.max() / SPEED_GRID) + 2) * SPEED_GRID
    bank = TrajectoryBank(xy, heading, speed, np.clip(back, 0, steps), np.clip(ahead, 0, steps),
                          np.stack([b.ravel()[order], t.ravel()[order]], axis=1), before[order],
                          np.searchsorted(before[order], grid, side="left"))
    _BANKS.clear()  # one run at a time per process
    _BANKS[key] = bank
    return bank


def _pick_starts(bank: TrajectoryBank, speed: np.ndarray, u: np.ndarray) -> np.ndarray:
    """(n, 2) bank (trajectory, step) whose previous step has about the given speeds (n,) m/step, chosen
    by uniforms u (n,) among the starts within tolerance."""
    tol = 0.05 + 0.1 * speed
    g = len(bank.below) - 1  # the window's ends, rounded inwards to the grid
    lo = bank.below[np.clip(np.ceil((speed - tol) / SPEED_GRID).astype(np.int64), 0, g)]
    hi = np.maximum(bank.below[np.clip(np.floor((speed + tol) / SPEED_GRID).astype(np.int64), 0, g)], lo + 1)
    k = np.minimum(lo + (u * (hi - lo)).astype(np.int64), len(bank.start_speed) - 1)
    return bank.starts[k]


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, 1e-12)


def _cut(bank: TrajectoryBank, b: np.ndarray, s: np.ndarray, length: int, at: np.ndarray | None = None,
         heading: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Windows of `length` steps from bank starts (b, s) (n,), moved rigidly so that the start lies at `at`
    (n, 2) and the step before it points along `heading` (n,) (default: left where they are).
    Returns points (n, length+1, 2) and the outward unit directions (n, 2) at the start and at the end."""
    e = s + length
    row = b * bank.xy.shape[1] + s
    xy = bank.xy.reshape(-1, 2).view(np.complex128)[:, 0]  # points as x + iy: a rotation is one product
    seg = np.take(xy, row[:, None] + np.arange(length + 1)[None, :])  # (n, length+1) complex
    out_start = seg[:, 0] - bank.xy[b, np.minimum(bank.ahead[b, s], e)].view(np.complex128)[:, 0]
    out_end = seg[:, -1] - bank.xy[b, np.maximum(bank.back[b, e], s)].view(np.complex128)[:, 0]
    if at is not None:
        turn = heading - bank.heading[b, s - 1]
        spin = np.cos(turn) + 1j * np.sin(turn)  # (n,)
        seg = seg * spin[:, None] + (np.ascontiguousarray(at).view(np.complex128)[:, 0] - seg[:, 0] * spin)[:, None]
        out_start, out_end = out_start * spin, out_end * spin
    seg = seg.view(np.float64).reshape(len(seg), length + 1, 2)
    out_start = out_start.view(np.float64).reshape(-1, 2)
    out_end = out_end.view(np.float64).reshape(-1, 2)
    return seg, _unit(out_start), _unit(out_end)


def _with_ends(seg: np.ndarray, out_start: np.ndarray, out_end: np.ndarray, start: np.ndarray,
               end: np.ndarray | bool = True) -> np.ndarray:
    """Polylines (n, k, 2) prolonged straight by EXTEND metres at the start and end where `start`, `end`
    (n,) are true (else the end point is repeated). Returns (n, k + 2, 2)."""
    first = seg[:, 0] + EXTEND * out_start * np.asarray(start, dtype=np.float64).reshape(-1, 1)
    last = seg[:, -1] + EXTEND * out_end * np.broadcast_to(np.asarray(end, dtype=np.float64), (len(seg),))[:, None]
    return np.concatenate([first[:, None], seg, last[:, None]], axis=1)


# ------------------------------------------------------------------------------------------------- samples
PRE = (10, 60)  # road steps before the past (uniform range)
POST = (20, 80)  # road steps after the future
ROAD_STEPS = 100  # chain steps of a continuation, fork, crossroad or unreachable road
EXTEND = 150.0  # metres of straight road added at road ends, so roads leave the map
SEGMENT = PAST_LEN + FUTURE_LEN


SPAN_MAX = PRE[1] - 1 + SEGMENT + POST[1] - 1  # most steps of the vehicle's road window
LEVEL_COLUMNS = 96  # sidewalk stretches drawn per road (a longer road reuses them cyclically)


@dataclass(frozen=True)
class _Layout:
    """Where each draw of a sample sits in its vector of uniforms: every sample draws the same number of
    values whatever it uses, so arrays of all samples of a batch line up."""

    nc: int  # continuation candidates: 2 (max_futures - 1)
    nb: int  # fork slots: branching
    nu: int  # unreachable candidates: 3 max_unreachable (0 when off)

    @property
    def slots(self) -> int:  # roads other than the vehicle's
        return self.nc + self.nb + self.nu

    def fields(self) -> dict[str, slice]:
        sizes = [("head", 7), ("j", self.nc), ("fork_u", 4 * self.nb), ("turn", self.nb), ("sign", self.nb),
                 ("speed", self.nb + self.nu), ("at", 2 * self.nu), ("heading", self.nu),
                 ("pick", self.slots), ("cross", self.nb), ("lanes", self.slots), ("want_u", 1), ("normal", 2)]
        out, pos = {}, 0
        for name, n in sizes:
            out[name] = slice(pos, pos + n)
            pos += n
        out["size"] = slice(pos, pos)
        return out


def _floor_int(u: np.ndarray, n) -> np.ndarray:
    """Uniform integers 0..n-1 from uniforms u in [0, 1)."""
    return np.minimum(np.floor(u * n).astype(np.int64), np.asarray(n) - 1)


SAMPLE_KEY = (0x5A3B, 0x1E5D)  # appended to the seed: the samples' random stream


def _draws(seed: int, indices: list[int], size: int) -> np.ndarray:
    """(n, size) uint64 random words of samples `indices`: sample i owns words i*size .. (i+1)*size - 1 of the
    run's PCG64 stream, so they depend only on (seed, i). One generator per run of consecutive indices (one
    per batch of generate_samples), advanced to its first sample: far cheaper than one generator per sample."""
    idx = np.asarray(indices, dtype=np.int64)
    breaks = np.flatnonzero(np.diff(idx) != 1) + 1
    out = []
    for run in np.split(idx, breaks):
        bits = np.random.PCG64([seed, *SAMPLE_KEY])
        bits.advance(int(run[0]) * size)
        out.append(bits.random_raw(len(run) * size).reshape(len(run), size))
    return out[0] if len(out) == 1 else np.concatenate(out)


def build_samples(config: GeneratorConfig, chain: MarkovChain, seed: int, indices) -> list[tuple[Sample, MapPlan]]:
    """Samples `indices` of run `seed` and the plans (strokes) of their maps, computed together; the maps are
    drawn and noised. Sample i draws only its own words of the run's random stream (`_draws`: a fixed number
    of values, in a fixed layout) and every array operation is per sample, so a sample does not depend on the others of
    its batch: build_samples(..., [i])[0] equals the i-th entry of any batch."""
    indices = [int(i) for i in indices]
    n = len(indices)
    if n == 0:
        return []
    bank = make_bank(chain, seed, config.bank_size, config.bank_steps)
    steps = bank.heading.shape[1]
    lane = config.lane_width
    lay = _Layout(2 * (config.max_futures - 1), config.branching,
                  3 * config.max_unreachable if config.unreachable else 0)
    f = lay.fields()
    n_slots = lay.slots
    n_level = (1 + n_slots) * LEVEL_COLUMNS
    cells = -(-MAP_SIZE // config.noise_block)
    n_bytes = n_level + (cells * cells if config.lidar_noise else 0)
    n_uni = f["size"].start
    words = _draws(seed, indices, n_uni + -(-n_bytes // 8))  # (n, W) uint64
    u = (words[:, :n_uni] >> np.uint64(11)) * 2.0**-53  # (n, D) uniforms in [0, 1)
    raw = words[:, n_uni:].view(np.uint8)[:, :n_bytes]  # (n, n_bytes) random bytes
    un = u[:, f["normal"]]  # Box-Muller: a standard normal from two uniforms
    normal = np.sqrt(-2 * np.log1p(-un[:, 0])) * np.cos(2 * np.pi * un[:, 1])
    rows = np.arange(n)
    b_ = rows[:, None]

    # 1. the vehicle's road: a bank window holding the 60-point segment, padded with its last point
    pre = PRE[0] + _floor_int(u[:, 0], PRE[1] - PRE[0])
    post = POST[0] + _floor_int(u[:, 1], POST[1] - POST[0])
    span = pre + SEGMENT + post
    b0 = _floor_int(u[:, 2], len(bank.xy))
    a = 1 + _floor_int(u[:, 3], steps - span)
    e = a + span
    k = np.minimum(np.arange(SPAN_MAX + 1)[None, :], span[:, None])  # (n, L)
    road = bank.xy[b0[:, None], a[:, None] + k]  # (n, L, 2)
    out_s = _unit(road[:, 0] - bank.xy[b0, np.minimum(bank.ahead[b0, a], e)])
    out_e = _unit(bank.xy[b0, e] - bank.xy[b0, np.maximum(bank.back[b0, e], a)])
    first = road[:, 0] + EXTEND * out_s
    last = bank.xy[b0, e] + EXTEND * out_e
    mid = np.where((np.arange(SPAN_MAX + 1) <= span[:, None])[..., None], road, last[:, None])
    main = np.concatenate([first[:, None], mid, last[:, None]], axis=1)  # (n, L+2, 2) straight ends
    p0 = pre + PAST_LEN - 1  # index of the present in `road`
    width0 = lane * np.where(u[:, 4] < config.two_lane_prob, 2, 1)

    # the canonical frame (geometry): origin at the shifted present (step 5), past[-5] on the -y axis; from
    # here on every point is in it, so the roads built below need no transform
    offset = np.zeros(n, np.complex128)
    if config.shift:
        dd = width0 * np.clip(config.shift_mean + config.shift_std * normal, -0.45, 0.45)
        h = bank.heading[b0, a + p0 - 1]
        offset = dd * (-np.sin(h) + 1j * np.cos(h))  # the driver's right: -x canonical
    z_road = road.view(np.complex128)[..., 0]
    origin = z_road[rows, p0] + offset
    v = z_road[rows, p0 - 4] - z_road[rows, p0]
    angle = np.where(v != 0, -np.pi / 2 - np.angle(v), 0.0)
    spin = np.cos(angle) + 1j * np.sin(angle)  # (n,) the rotation as a unit complex number

    def canon(xy: np.ndarray) -> np.ndarray:
        """(n, ..., 2) world metres -> the canonical frame, per sample."""
        z = np.ascontiguousarray(xy).view(np.complex128)[..., 0]
        shape = (n,) + (1,) * (z.ndim - 1)
        return ((z - origin.reshape(shape)) * spin.reshape(shape))[..., None].view(np.float64)

    road, main = canon(road), canon(main)
    offset = offset * spin  # the shift, canonical
    past = road[b_, pre[:, None] + np.arange(PAST_LEN)]  # (n, 20, 2)
    main_future = road[b_, p0[:, None] + 1 + np.arange(FUTURE_LEN)]  # (n, 40, 2)
    present = past[:, -1]  # the unshifted present

    # 2. candidates for every other road, placed by one bank lookup: continuations at points of the future
    #    segment (same speed), forks/crossroads at points of the vehicle's road away from its future,
    #    unreachable roads anywhere
    want = 1 + _floor_int(u[:, 5], config.max_futures)
    n_cont = 2 * (want - 1)
    nb = 1 + _floor_int(u[:, 6], config.branching)
    j = _floor_int(u[:, f["j"]], FUTURE_LEN - 10)  # (n, NC) future points shared before the fork
    q = p0[:, None] + j
    # fork points: uniform along the vehicle's road (with its straight ends) inside the map, off the future
    segs = np.diff(main, axis=1)  # (n, L+1, 2): segment s joins main[s] and main[s+1]; road point k is main[k+1]
    seg_len = np.hypot(segs[..., 0], segs[..., 1])
    s_idx = np.arange(segs.shape[1])[None, :]
    seg_len[(s_idx >= p0[:, None] - 1) & (s_idx < p0[:, None] + FUTURE_LEN + 4)] = 0.0
    cum = np.cumsum(seg_len, axis=1)
    uf = u[:, f["fork_u"]] * cum[:, -1:]  # (n, 4 NB)
    i = np.minimum((cum[:, None, :] <= uf[..., None]).sum(axis=2), segs.shape[1] - 1)
    seg_i, len_i = segs[b_, i], seg_len[b_, i]
    pt = main[b_, i] + seg_i * ((uf - (cum[b_, i] - len_i)) / np.maximum(len_i, 1e-9))[..., None]
    inside = np.max(np.abs(pt - present[:, None]), axis=2) < HALF - 10
    cand_ok = np.arange(4 * lay.nb)[None, :] < 4 * nb[:, None]
    pick = np.argsort(np.where(cand_ok, np.where(inside, 0, 1), 2), axis=1, kind="stable")[:, : lay.nb]
    fork_xy = pt[b_, pick]
    fork_h = np.arctan2(seg_i[b_, pick, 1], seg_i[b_, pick, 0])
    turn = np.radians(40 + 100 * u[:, f["turn"]]) * np.where(u[:, f["sign"]] < 0.5, -1.0, 1.0)
    speeds = np.concatenate([bank.speed[b0[:, None], a[:, None] + q - 1], 0.5 + u[:, f["speed"]]], axis=1)
    at = np.concatenate([road[b_, q], fork_xy,
                         -HALF + 2 * HALF * u[:, f["at"]].reshape(n, lay.nu, 2) + present[:, None]], axis=1)
    heading = np.concatenate([bank.heading[b0[:, None], a[:, None] + q - 1] + angle[:, None], fork_h + turn,
                              np.pi * (2 * u[:, f["heading"]] - 1)], axis=1)  # (n, O)
    slot = np.arange(n_slots)[None, :]
    need = np.concatenate([slot[:, : lay.nc] < n_cont[:, None], slot[:, : lay.nb] < nb[:, None],
                           np.ones((n, lay.nu), bool)], axis=1)  # (n, O) slots a sample uses
    idx_need = np.flatnonzero(need)
    starts = _pick_starts(bank, speeds.ravel()[idx_need], u[:, f["pick"]].ravel()[idx_need])
    cut_n, cs, ce = _cut(bank, starts[:, 0], starts[:, 1], ROAD_STEPS, at.reshape(-1, 2)[idx_need],
                         heading.ravel()[idx_need])
    ext_start = np.zeros((n, n_slots), bool)
    ext_start[:, lay.nc : lay.nc + lay.nb] = u[:, f["cross"]] < config.crossroad_prob
    ext_end = slot < lay.nc + lay.nb  # unreachable roads are fragments: they end in the map
    w_other = lane * np.where(u[:, f["lanes"]] < config.two_lane_prob, 2, 1)  # (n, O)

    # 3. futures: the vehicle's own plus the distinct continuations, each keeping its road
    t = np.arange(FUTURE_LEN)[None, None, :]
    jj = j[..., None]
    pos_c = np.searchsorted(idx_need, rows[:, None] * n_slots + np.arange(lay.nc))  # (n, NC) rows of cut_n
    pos_c = np.where(need[:, : lay.nc], pos_c, 0)  # (unused slots are never accepted)
    flat = pos_c[..., None] * (ROAD_STEPS + 1) + np.clip(t - jj + 1, 0, ROAD_STEPS)  # (n, NC, 40)
    z_cand = np.take(cut_n.reshape(-1, 2).view(np.complex128)[:, 0], flat)
    z_main = main_future.view(np.complex128)[..., 0]  # (n, 40)
    cand = np.where(t >= jj, z_cand, z_main[:, None])[..., None].view(np.float64)  # (n, NC, 40, 2)
    ends = np.zeros((n, 5, 2))
    ends[:, 0] = main_future[:, -1]
    n_fut = np.ones(n, np.int64)
    accepted = np.zeros((n, lay.nc), bool)
    for c in range(lay.nc):
        d = np.hypot(cand[:, c, -1, None, 0] - ends[..., 0], cand[:, c, -1, None, 1] - ends[..., 1])
        d = np.where(np.arange(5)[None, :] < n_fut[:, None], d, np.inf).min(axis=1)
        ok = (c < n_cont) & (n_fut < want) & (d >= config.min_future_sep)
        ends[rows[ok], n_fut[ok]] = cand[ok, c, -1]
        accepted[:, c] = ok
        n_fut += ok

    # 5. shift the trajectory across its road (right-hand bias; its frame was set up after step 1)
    shift = offset.view(np.float64).reshape(n, 1, 2)
    traj_past, traj_cand, traj_main = past + shift, cand + shift[:, None], main_future + shift

    # the roads of every sample as rows: the vehicle's road (main), the kept continuations and the forks
    sel = np.concatenate([accepted, need[:, lay.nc : lay.nc + lay.nb]], axis=1)  # (n, NC + NB)
    owner_o, slot_o = np.nonzero(sel)
    pos = np.searchsorted(idx_need, owner_o * n_slots + slot_o)
    others = _with_ends(cut_n[pos], cs[pos], ce[pos], ext_start[owner_o, slot_o], ext_end[0, slot_o])
    w_o = np.where(slot_o < lay.nc, width0[owner_o], w_other[owner_o, slot_o])

    # 4. unreachable roads: candidates whose points stay off a coarse mask of the reachable roads (grown by
    #    their sidewalks and a gap); the chosen ones join the other roads
    n_unreach = np.zeros(n, np.int64)
    if lay.nu:
        want_u = 1 + _floor_int(u[:, f["want_u"]][:, 0], config.max_unreachable)
        grow = 2 * config.sidewalk_max + 6.0
        taken = np.zeros((n, COARSE_SIZE, COARSE_SIZE), np.uint8)
        # mask strokes join every MASK_STEP-th chain step of a road and its ends; a straight end is one stroke
        every = np.arange(0, SPAN_MAX + MASK_STEP, MASK_STEP)[None, :]
        ends = np.concatenate([np.zeros((n, 1), np.int64), 1 + np.minimum(every, span[:, None]),
                               1 + span[:, None], np.full((n, 1), main.shape[1] - 1)], axis=1)
        _draw_mask(taken, main[b_, ends], rows, width0 + grow)
        _draw_mask(taken, others[:, np.r_[0 : ROAD_STEPS + 1 : MASK_STEP, ROAD_STEPS + 1, ROAD_STEPS + 2]], owner_o,
                   w_o + grow)
        # the candidates: every fourth chain step (2-6 m apart at their 0.5-1.5 m/step: they cannot step
        # over a mask stroke, 15 m or wider) and the last one, each on the mask's 2 m grid
        o, slot_u = np.nonzero(need[:, lay.nc + lay.nb :])  # (U,) sorted by sample, then slot
        slot_u = slot_u + lay.nc + lay.nb
        pos_u = np.searchsorted(idx_need, o * n_slots + slot_u)
        cell = np.floor(cut_n[pos_u][:, np.r_[0 : ROAD_STEPS + 1 : 4, ROAD_STEPS]] / COARSE_CELL
                        + COARSE_SIZE / 2).astype(np.int64)  # (U, 27, 2)
        ok = (cell >= 0) & (cell < COARSE_SIZE)
        ok = ok[..., 0] & ok[..., 1]  # points on the grid
        cell = np.clip(cell, 0, COARSE_SIZE - 1)
        free = ~(taken[o[:, None], cell[..., 1], cell[..., 0]].astype(bool) & ok).any(axis=1)
        total = np.cumsum(free)
        first = np.searchsorted(o, o)  # first candidate row of each one's sample
        rank = total - total[first] + free[first]  # free candidates so far in this sample
        chosen = np.flatnonzero(free & (rank <= want_u[o]))
        n_unreach = np.bincount(o[chosen], minlength=n)
        p = pos_u[chosen]
        others = np.concatenate([others, _with_ends(cut_n[p], cs[p], ce[p], False, False)])
        owner_o, slot_o = np.concatenate([owner_o, o[chosen]]), np.concatenate([slot_o, slot_u[chosen]])
        w_o = np.concatenate([w_o, w_other[o[chosen], slot_u[chosen]]])

    # every road resampled within reach of the map
    main_r, main_n = resample_rows(main, present)
    oth_r, oth_n = resample_rows(others, present[owner_o])
    kmax = max(main_r.shape[1], oth_r.shape[1])
    roads = np.concatenate([_pad_to(main_r, kmax), _pad_to(oth_r, kmax)])  # (R, K, 2)
    counts = np.concatenate([main_n, oth_n])
    owner = np.concatenate([rows, owner_o])
    road_slot = np.concatenate([np.zeros(n, np.int64), 1 + slot_o])
    widths = np.concatenate([width0, w_o])
    levels = raw[:, :n_level].reshape(n, 1 + n_slots, LEVEL_COLUMNS)[owner, road_slot] % SIDEWALK_LEVELS
    plans = plan_maps(roads, counts, widths, owner, levels, n, config.sidewalk_max, config.sidewalk_piece)
    if config.lidar_noise:
        keep = noise_keep(raw[:, n_level:].reshape(n, cells, cells), config.noise_near, config.noise_far,
                          config.noise_block)
    q_past = _quantize(traj_past)
    q_main = _quantize(traj_main)
    q_cand = _quantize(traj_cand)
    maps = []  # one array per map (a batch array would be fresh pages every batch), noised while in cache
    for r, plan in enumerate(plans):
        maps.append(draw(plan))
        if config.lidar_noise:
            apply_noise(maps[-1], keep[r], config.noise_block)
    q_fut = np.concatenate([q_main[:, None], q_cand], axis=1)  # (n, 1 + NC, 40, 2)
    chosen_f = np.concatenate([np.ones((n, 1), bool), accepted], axis=1)
    tags = zip(nb.tolist(), n_unreach.tolist(), np.rint(width0 / lane).astype(np.int64).tolist())
    return [(Sample(index=index, source="synthetic", map=maps[r], past=q_past[r], futures=q_fut[r][chosen_f[r]],
                    tags={"branches": str(b), "unreachable": str(m), "lanes": str(k)}), plans[r])
            for r, (index, (b, m, k)) in enumerate(zip(indices, tags))]


def _draw_mask(taken: np.ndarray, pts: np.ndarray, owner: np.ndarray, width: np.ndarray) -> None:
    """Draw polylines pts (R, k, 2) canonical metres as strokes `width` (R,) metres wide into the coarse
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


def build_sample(config: GeneratorConfig, chain: MarkovChain, seed: int, index: int) -> tuple[Sample, MapPlan]:
    """Sample `index` of run `seed` and the plan (strokes) of its map; the sample's map is drawn and noised."""
    return build_samples(config, chain, seed, [index])[0]


COARSE_CELL, COARSE_SIZE = 2.0, 100  # metres per cell and cells per side of the unreachable-road check
MASK_STEP = 16  # chain steps per mask stroke: ~5 m at the bank's median 0.33 m/step, 32 m at 2 m/step (on
# the gentle curves of fast roads, radius > 60 m: within ~2 m of the road)
QUANTUM = 1024  # synthetic positions are rounded to 1/1024 m (< 0.5 mm): float32 low bytes become zeros


def _quantize(xy: np.ndarray) -> np.ndarray:
    """float32 metres rounded to 1/QUANTUM m: compresses ~25% better in shards, far below any error scale."""
    return (np.rint(xy * QUANTUM) / QUANTUM).astype(np.float32)


def generate_sample(config: GeneratorConfig, chain: MarkovChain, seed: int, index: int) -> Sample:
    """Sample `index` of run `seed`: depends only on (config, chain, seed, index)."""
    return build_sample(config, chain, seed, index)[0]


BATCH = 100  # samples computed together by generate_samples


def generate_samples(config: GeneratorConfig, chain: MarkovChain, seed: int, lo: int, hi: int) -> Iterator[Sample]:
    """Samples lo..hi-1 of run `seed`, computed BATCH at a time (the same samples as generate_sample)."""
    for start in range(lo, hi, BATCH):
        for sample, _ in build_samples(config, chain, seed, range(start, min(hi, start + BATCH))):
            yield sample


# ------------------------------------------------------------------------------------------------- datasets
_WORKER: dict = {}


def _init_worker(config: GeneratorConfig, chain: MarkovChain, seed: int, out: str, metadata: dict,
                 n: int, shard_size: int) -> None:
    _WORKER.update(config=config, chain=chain, seed=seed, out=out, metadata=metadata, n=n,
                   shard_size=shard_size)


def _init_pool_worker(*args) -> None:
    """`_init_worker` in a pool process that ends with its parent: SIGKILL when the parent dies (Linux
    PR_SET_PDEATHSIG), so after a `kill -9` of `generate` no orphan prints BrokenPipeError tracebacks; Ctrl-C
    is left to the parent, which stops the pool."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux: orphans end at their next write instead
        pass
    parent = multiprocessing.parent_process()
    if parent is not None and os.getppid() != parent.pid:  # the parent died before prctl took effect
        os._exit(0)
    _init_worker(*args)


def _write_one(shard: int) -> dict:
    """Generate and write one shard (a pool task); returns its manifest entry."""
    from synthtraj.shards import write_shard

    w = _WORKER
    lo, hi = shard * w["shard_size"], min(w["n"], (shard + 1) * w["shard_size"])
    samples = generate_samples(w["config"], w["chain"], w["seed"], lo, hi)
    return write_shard(w["out"], shard, samples, w["metadata"])


def write_shard_task(args: tuple, shard: int) -> dict:
    """One shard from the pool's arguments in a single call (what a Ray task runs): the same bytes as
    the local pool's task."""
    _init_worker(*args)
    return _write_one(shard)


def run_metadata(config: GeneratorConfig, chain: MarkovChain, seed: int, n: int, shard_size: int) -> dict:
    """What a synthetic run is a function of: recorded in every shard and in the manifest."""
    from synthtraj import __version__

    return {"source": "synthetic", "generator_config": config.to_dict(), "chain_sha256": chain.sha256,
            "seed": seed, "n": n, "shard_size": shard_size, "synthtraj_version": __version__}


def generate_dataset(out: str | os.PathLike, n: int, config: GeneratorConfig, chain: MarkovChain, seed: int = 0,
                     shard_size: int = 1000, workers: int | None = None, resume: bool = False,
                     overwrite: bool = False, on_shard: Callable[[dict], None] | None = None,
                     engine: Callable[[tuple, list[int]], Iterator[dict]] | None = None) -> dict:
    """Generate samples 0..n-1 of run `seed` into shards under `out`, one pool task per shard; returns the
    manifest. The same arguments give the same bytes for any `workers`; `resume` keeps the finished shards
    of an interrupted run with the same arguments and writes the rest. `on_shard(entry)` per shard done.
    `engine(args, shards)`, if given, runs `write_shard_task(args, k)` for each shard k elsewhere (Ray:
    synthtraj.engines) and yields the manifest entries as they finish, instead of the local pool."""
    from synthtraj.shards import (
        PLAN,
        make_manifest,
        prepare_output,
        remove_temps,
        shard_entry,
        shard_metadata,
        write_json_atomic,
    )

    if n < 1:
        raise SynthtrajError(f"--n must be >= 1, got {n}")
    if shard_size < 1:
        raise SynthtrajError(f"--shard-size must be >= 1, got {shard_size}")
    if workers is not None and workers < 1:
        raise SynthtrajError(f"--workers must be >= 1, got {workers}")
    if seed < 0:
        raise SynthtrajError(f"--seed must be >= 0, got {seed}")
    config.validate()
    metadata = run_metadata(config, chain, seed, n, shard_size)
    d = prepare_output(out, resume=resume, overwrite=overwrite)
    plan_path = d / PLAN
    if resume and any(d.iterdir()):
        old = None
        if plan_path.is_file():
            old = json.loads(plan_path.read_text()).get("metadata")
        elif (d / "manifest.json").is_file():
            old = json.loads((d / "manifest.json").read_text()).get("metadata")
        if old is None:  # no plan left: the options recorded in the finished shards
            found = [m for m in map(shard_metadata, sorted(d.glob("shard-*.mcap"))) if m is not None]
            old = found[0] if found else None
        if old != metadata:
            diff = sorted(k for k in set(metadata) | set(old or {}) if (old or {}).get(k) != metadata.get(k))
            raise SynthtrajError(f"--resume: {d} was generated with other options (differs in "
                                 f"{', '.join(diff) or 'everything'}); use --overwrite")
    n_shards = -(-n // shard_size)
    write_json_atomic(plan_path, {"metadata": metadata, "shards": n_shards})
    entries: dict[int, dict] = {}
    if resume:
        for k in range(n_shards):
            e = shard_entry(d, k, metadata)
            if e is not None:
                entries[k] = e
                if on_shard:
                    on_shard(e)
    todo = [k for k in range(n_shards) if k not in entries]
    workers = min(workers or os.cpu_count() or 1, max(len(todo), 1))
    args = (config, chain, seed, str(d), metadata, n, shard_size)
    if engine is not None:
        results, pool = engine(args, todo), None
    elif workers == 1:
        _init_worker(*args)
        results = map(_write_one, todo)
        pool = None
    else:
        methods = multiprocessing.get_all_start_methods()
        ctx = multiprocessing.get_context("fork" if "fork" in methods else "spawn")
        pool = ctx.Pool(workers, initializer=_init_pool_worker, initargs=args)
        results = pool.imap_unordered(_write_one, todo)
    try:
        for e in results:
            entries[int(e["file"][6:12])] = e
            if on_shard:
                on_shard(e)
    finally:
        if hasattr(results, "close"):  # an engine's generator: cancels its unfinished tasks
            results.close()
        if pool is not None:
            pool.terminate()
            pool.join()
        remove_temps(d)  # no writer runs now: the temps of killed (and retried) writers go
    manifest = make_manifest([entries[k] for k in range(n_shards)], metadata, shard_size)
    write_json_atomic(d / "manifest.json", manifest)
    plan_path.unlink(missing_ok=True)
    return manifest


def kitti_sample(index: int, window, split: str, protocol: str) -> Sample:
    """A real KITTI window (synthtraj.kitti.Window) as a Sample with one future."""
    return Sample(
        index=index,
        source="kitti",
        map=window.map,
        past=window.past.astype(np.float32),
        futures=window.future[None].astype(np.float32),
        tags={"video": window.video, "track": window.track, "cls": window.cls, "start": str(window.start),
              "split": split, "protocol": protocol, "zeroed": "true" if window.zeroed else "false"},
    )


def convert_kitti(root: str | os.PathLike, out: str | os.PathLike, split: str = "test", protocol: str = "mantra",
                  shard_size: int = 1000, overwrite: bool = False, on_shard: Callable[[dict], None] | None = None
                  ) -> dict:
    """Write the real windows of a KITTI split (MANTRA format) into shards, one future each; returns the
    manifest (2907 test / 8613 train samples for the real data)."""
    from synthtraj import __version__, kitti
    from synthtraj.shards import ShardWriter, prepare_output

    if shard_size < 1:
        raise SynthtrajError(f"--shard-size must be >= 1, got {shard_size}")
    windows = kitti.iter_windows(root, split, protocol)  # checks the folder before anything is written
    metadata = {"source": "kitti", "split": split, "protocol": protocol,
                "kitti_sha256": kitti.source_hashes(root), "synthtraj_version": __version__}
    created = not Path(out).exists()
    d = prepare_output(out, overwrite=overwrite)
    try:
        with ShardWriter(d, shard_size=shard_size, metadata=metadata, on_shard=on_shard) as w:
            for i, win in enumerate(windows):
                w.write(kitti_sample(i, win, split, protocol))
    except Exception:  # an unreadable map, a full disk: no half-converted folder is left
        remove_output(d, created)
        raise
    return w.manifest


def remove_output(d: Path, created: bool) -> None:
    """Undo a run that failed: this package's files in d (shards, plan, manifest, temp files), and d itself
    when the run created it."""
    from synthtraj.shards import _ours

    for p in d.iterdir():
        if _ours(p.name):
            p.unlink(missing_ok=True)
    if created and not any(d.iterdir()):
        d.rmdir()
