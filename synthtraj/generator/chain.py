"""The Markov chain of polar offsets: fit on real tracks, vectorised sampling, one versioned .npz file.

Each step of a track is a polar offset [rho m, theta deg] (`track_offsets`): rho the step's length, theta the
change of heading, with headings taken from the track smoothed over `smooth` points and held where the vehicle
is still (a stopped vehicle does not spin; its tracker jitter is smoothed away). K-means groups the offsets
into C clusters, on (sqrt rho, theta, the speed averaged over `regime` points), so a state knows how fast the
vehicle has been going for a few seconds; a state is the tuple of the last N cluster ids; transition
probabilities are the counts of observed (N+1)-grams within each track, normalised per state. Sampling starts
from the states at which real 6 s windows start, draws the next cluster from the row of the current state
(backing off to shorter histories for states never left) and then an offset from that cluster's real members,
so synthetic steps are real steps re-ordered. data/README.md gives the numbers behind each departure from
the paper.
"""

from __future__ import annotations

import functools
import hashlib
import io
import itertools
import json
import os
import struct
import zipfile
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
from sklearn.cluster import KMeans

from synthtraj import __version__
from synthtraj.errors import ChainError, SynthtrajError
from synthtraj.generator.mapfit import NO_MAPS, MapStats
from synthtraj.generator.regimes import STANDING, SpeedIndex
from synthtraj.geometry import FUTURE_LEN, PAST_LEN, from_offsets, wrap_degrees
from synthtraj.limits import CLUSTERS, MAX_CLUSTERS, SEED32_MAX
from synthtraj.safety import loads_json
from synthtraj.settings import check, setting
from synthtraj.store.files import atomic_write

FORMAT_VERSION = 6  # the .npz layout written by MarkovChain.save (2: initial-state weights, 3: jitter,
#   4: window speeds, 5: the tracker-noise model replaces the jitter bank, 6: map windows' offsets, angles
#   and speeds, hole shares per regime)
READ_VERSIONS = (6,)  # older files hold no tracker-noise model or per-regime map statistics: refit them
NOISE_SMOOTH = 31  # points (3.1 s) of the moving average a track's tracker noise is measured around
NOISE_MAX_POINTS = 60_000  # most track points the noise model keeps (~1 MB in the file; KITTI train: 29k)
NOISE_NEAREST = 32  # a sample's noise blocks come from this many real windows of closest speed in its regime
HELD = 1e-3  # m/step: a smoothed step shorter than this has no direction of its own (held_headings)
# points of a sample; chain walks start where real windows of this length start
WINDOW = PAST_LEN + FUTURE_LEN
# steps (2 s) per bootstrap block: KITTI's residual steps decorrelate within ~15 (|acf| < 0.1)
NOISE_BLOCK = 20
NOISE_BLOCKS = -(-(WINDOW - 1) // NOISE_BLOCK)  # blocks that give a window's WINDOW - 1 steps (3)
DEFAULT_CHAIN_PATH = Path(__file__).parents[1] / "data" / "default_chain.npz"


@dataclass
class ChainConfig:
    """Fit parameters: N = 2 is the paper's; C = 80 (the paper's is 40), smooth, still, regime and sqrt_rho
    are ours (data/README.md; clusters=40, smooth=1, still=0, regime=0, sqrt_rho=False cluster raw offsets as
    the paper does)."""

    clusters: int = setting(CLUSTERS, "K-means clusters C over the (rho m, theta deg) offsets (paper: 40).",
                            range=f"[1, {MAX_CLUSTERS}]")
    order: int = setting(2, "States are N consecutive clusters (paper: 2; 1 is its single-state ablation).",
                         range="[1, 3]")
    seed: int = setting(0, "K-means seed.", range=f"[0, {SEED32_MAX}]")
    smooth: int = setting(9, "Points (odd) of the moving average of positions that gives headings; 1: raw "
                          "headings.", range="[1, 1001]")
    still: float = setting(0.1, "m/step: smoothed steps shorter than this are still (heading held).",
                           range="[0, inf)")
    regime: int = setting(41, "Points (odd) of the moving average of step lengths clustered with each step; "
                          "0: none.", range="[0, 1001]")
    sqrt_rho: bool = setting(
        True, "K-means on sqrt(rho): finer clusters at low speed, where tracker noise is.")
    n_init: int = setting(4, "K-means restarts (the best inertia wins).", range="[1, 100]")
    standardize: bool = setting(True, "K-means coordinates divided by their standard deviations.")
    max_jump: float = setting(
        1.0, "m/step: a step this much longer than the step before or after it is a tracker glitch (1.0: "
        "10 m/s in 0.1 s), clustered but never drawn; 0 draws every step.", range="[0, 100]")

    def validate(self) -> None:
        """Raise ChainError naming the setting for values outside their range."""
        check(self, ChainError, FIT_CHAIN_FLAGS)
        if self.smooth % 2 == 0:
            raise ChainError(f"smooth must be an odd number of points >= 1, got {self.smooth}")
        if self.regime and self.regime % 2 == 0:
            raise ChainError(f"regime must be 0 or an odd number of points, got {self.regime}")


FIT_CHAIN_FLAGS = ("clusters", "order", "seed", "max_jump")  # the settings fit-chain has a flag for
# The seed paper's chain as its text gives it (fit-chain --preset paper): C = 40 clusters of the raw (rho,
# theta) offsets, states of N = 2 clusters, every step drawn
PAPER = {"clusters": 40, "smooth": 1, "still": 0.0, "regime": 0, "sqrt_rho": False, "max_jump": 0.0}


@dataclass
class _Table:
    """Transitions of one order k: states (S, k) cluster ids, sorted by their integer code; cdf (S, C)."""

    states: np.ndarray  # (S, k) int64
    counts: np.ndarray  # (S, C) int64 transition counts
    codes: np.ndarray = field(init=False)  # (S,) int64 sorted codes of the states
    cdf: np.ndarray = field(init=False)  # (S, C) float64 cumulative probabilities

    def __post_init__(self) -> None:
        c = self.counts.shape[1]
        self.codes = _encode(self.states, c)
        self.cdf = np.cumsum(self.counts, axis=1) / np.maximum(self.counts.sum(1, keepdims=True), 1)

    def lookup(self, hist: np.ndarray) -> np.ndarray:
        """Row of each history (m, k) in this table, -1 where the state was never left."""
        code = _encode(hist, self.counts.shape[1])
        idx = np.searchsorted(self.codes, code)
        idx = np.minimum(idx, len(self.codes) - 1)
        return np.where(self.codes[idx] == code, idx, -1) if len(self.codes) else np.full(len(code), -1)


def _encode(states: np.ndarray, c: int) -> np.ndarray:
    """Integer code of cluster tuples (..., k): sum of id_j * C**(k-1-j)."""
    states = np.asarray(states, dtype=np.int64)
    code = np.zeros(states.shape[:-1], dtype=np.int64)
    for j in range(states.shape[-1]):
        code = code * c + states[..., j]
    return code


def _moving_average(a: np.ndarray, w: int, mode: str) -> np.ndarray:
    """Centred moving average of w points along axis 0 of a (T, ...), w cut to the largest odd <= T; the ends
    are padded by np.pad `mode` ("reflect" with reflect_type odd extrapolates
    positions, "edge" holds speeds)."""
    w = min(w, len(a) - (1 - len(a) % 2))
    if w <= 1:
        return a
    pad = [(w // 2, w // 2)] + [(0, 0)] * (a.ndim - 1)
    p = np.pad(a, pad, mode="reflect", reflect_type="odd") if mode == "reflect" else np.pad(a, pad, mode=mode)
    c = np.cumsum(np.concatenate([np.zeros((1, *a.shape[1:])), p]), axis=0)
    return (c[w:] - c[:-w]) / w


def track_offsets(xy: np.ndarray, smooth: int = 9, still: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Polar offsets of steps 1..T-2 of a track (T, 2) metres at 10 Hz -> (T-2, 2) [rho m, theta deg], and
    (T-2,) bool: which of those steps are still.

    Headings are those of the track smoothed by a moving average of `smooth` points; a step whose smoothed
    length is below `still` m keeps the heading of the last moving step (theta = 0) and takes its smoothed
    length as rho (the tracker's jitter of a standing vehicle, removed); other steps keep their real length.
    smooth=1, still=0 give `geometry.to_offsets` (the paper's offsets)."""
    xy = np.asarray(xy, dtype=np.float64)
    d = np.diff(xy, axis=0)  # (T-1, 2)
    s = np.diff(_moving_average(xy, smooth, "reflect"), axis=0)
    s_len = np.hypot(s[:, 0], s[:, 1])
    rho = np.where(s_len < still, s_len, np.hypot(d[:, 0], d[:, 1]))
    moving = s_len >= still
    last = np.where(moving, np.arange(len(s)), -1)
    np.maximum.accumulate(last, out=last)  # index of the last moving step (-1 before the first)
    first = np.flatnonzero(moving)[0] if moving.any() else 0
    h = np.arctan2(s[:, 1], s[:, 0])[np.where(last >= 0, last, first)]
    theta = wrap_degrees(np.rad2deg(np.diff(h)))
    return np.stack([rho[1:], theta], axis=1), ~moving[1:]


def glitch_offsets(xy: np.ndarray, max_jump: float) -> np.ndarray:
    """Which of the offsets `track_offsets` gives for a track (T, 2) metres at 10 Hz are tracker glitches ->
    (T-2,) bool. Where consecutive step lengths differ by more than `max_jump` m (1.0: 10 m/s gained or lost
    in 0.1 s, which no car does; KITTI's track identity switches and position jumps do), the longer of the two
    steps is a glitch. Without this a chain learns them as moves: a standing car 2.7 m further in one step,
    then driving on. max_jump 0: none."""
    step = np.hypot(*np.diff(xy, axis=0).T)  # (T-1,) metres
    bad = np.zeros(len(step), bool)
    if max_jump > 0:
        i = np.flatnonzero(np.abs(np.diff(step)) > max_jump)  # a jump between steps i and i + 1
        bad[np.where(step[i] > step[i + 1], i, i + 1)] = True
    return bad[1:]  # offset k is step k + 1


def split_at(seq: np.ndarray, cut: np.ndarray) -> list[np.ndarray]:
    """The runs of seq (n,) between the elements where cut (n,) bool is set, those elements left out."""
    return [p[1:] if k else p for k, p in enumerate(np.split(seq, np.flatnonzero(cut)))]


def window_speeds(tracks: list[np.ndarray], config: ChainConfig) -> np.ndarray:
    """The mean step length (m/step) of every window of WINDOW consecutive points of the tracks (in their
    order), with steps measured as the chain's offsets are (track_offsets: still
    steps at their smoothed length): (W,) float32. A run picks its samples' motion so that their speeds follow
    this distribution (bank.first_starts), not the chain's long-run one, which drifts away from it."""
    out = []
    for xy in tracks:
        xy = np.asarray(xy, dtype=np.float64)
        if len(xy) < WINDOW:
            continue
        rho = track_offsets(xy, config.smooth, config.still)[0][:, 0]  # (T-2,) steps 1..T-2
        c = np.concatenate([[0.0], np.cumsum(rho)])
        k = WINDOW - 2  # offsets inside a window of WINDOW points
        out.append((c[k:] - c[:-k]) / k)  # (T - WINDOW + 1,)
    return np.concatenate(out).astype(np.float32) if out else np.zeros(0, np.float32)


def held_headings(xy: np.ndarray, still: float = HELD) -> np.ndarray:
    """Directions of travel (..., T) radians of paths (..., T, 2) metres by central differences; where the
    local step is shorter than `still` m the last direction is held (before the first such step, the first
    one; a path that never moves: 0, the +x axis)."""
    d = np.empty_like(xy)
    d[..., 1:-1, :] = (xy[..., 2:, :] - xy[..., :-2, :]) / 2.0
    d[..., 0, :], d[..., -1, :] = xy[..., 1, :] - xy[..., 0, :], xy[..., -1, :] - xy[..., -2, :]
    moving = np.hypot(d[..., 0], d[..., 1]) >= still  # (..., T)
    t = xy.shape[-2]
    idx = np.maximum.accumulate(np.where(moving, np.arange(t), -1), axis=-1)
    idx = np.where(idx >= 0, idx, moving.argmax(axis=-1)[..., None])
    angle = np.take_along_axis(np.arctan2(d[..., 1], d[..., 0]), idx, axis=-1)
    return np.where(moving.any(axis=-1)[..., None], angle, 0.0)


@dataclass
class TrackerNoise:
    """What real tracks do around their smoothed path, fitted by `tracker_noise`: the tracks' points and
    their NOISE_SMOOTH-point moving average, and every window of WINDOW points in them with the mean speed
    of its smoothed path. A synthetic vehicle of about a window's speed gets a residual sequence put together
    from the steps of several such windows (`replay`, a block bootstrap) on its own smooth motion
    (samples.tracker_noise)."""

    points: np.ndarray  # (P, 2) float32 metres: track points, each track's first point at the origin
    smooth: np.ndarray  # (P, 2) float32 metres: their moving average (NOISE_SMOOTH points, odd reflection)
    starts: np.ndarray  # (W,) int32: window w is points[starts[w] : starts[w] + WINDOW]
    speed: np.ndarray  # (W,) float32 m/step: mean step length of each window's smoothed path
    window: int = NOISE_SMOOTH  # points of that moving average; synthetic motion is smoothed alike
    index: SpeedIndex = field(init=False)  # the windows by speed, for `pick`

    def __post_init__(self) -> None:
        self.index = SpeedIndex(self.speed)

    def pick(self, speed: np.ndarray, u: np.ndarray) -> np.ndarray:
        """(n,) windows for smooth motions of mean speeds `speed` (n,) m/step: one of the NOISE_NEAREST of
        closest speed in the same regime, by uniforms u (n,) (regimes.SpeedIndex.pick)."""
        return self.index.pick(speed, u, NOISE_NEAREST)

    def residuals(self, w: np.ndarray) -> np.ndarray:
        """(n, WINDOW, 2) [along, across] metres of windows w (n,): each point's offset from the smoothed path
        in the frame of that path's direction (held_headings); for a standing window (its smoothed speed below
        STANDING) the offset from the window's mean point, in the frame of the direction at its present
        (point PAST_LEN - 1): a standing vehicle's smooth path is a point, its tracker's still steps and jumps
        the whole of its motion."""
        rows = self.starts[w][:, None] + np.arange(WINDOW)
        x, s = self.points[rows].astype(np.float64), self.smooth[rows].astype(np.float64)
        phi = held_headings(s)  # (n, WINDOW)
        standing = (self.speed[w] < STANDING)[:, None]
        r = np.where(standing[..., None], x - x.mean(axis=1, keepdims=True), x - s)
        phi = np.where(standing, phi[:, PAST_LEN - 1 : PAST_LEN], phi)
        c, sn = np.cos(phi), np.sin(phi)
        return np.stack([c * r[..., 0] + sn * r[..., 1], c * r[..., 1] - sn * r[..., 0]], axis=-1)

    def replay(self, speed: np.ndarray, u: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """A residual sequence (n, WINDOW, 2) [along, across] metres for smooth motions of mean speeds `speed`
        (n,) m/step, and (n,) bool: which are standing (their regime's). A moving block bootstrap of residual
        steps: NOISE_BLOCKS blocks of NOISE_BLOCK consecutive steps, each from its own window (`pick`,
        uniforms u["window"] (n, B)) at its own offset (u["offset"]), mirrored across where u["mirror"] < 0.5,
        concatenated and summed up again. So the steps, their short-range correlation and the regime's scale
        are real, and no sample replays a real window whole. A moving sequence loses its least-squares line
        (the seams' random walk; the real residuals hover about the smoothed path), a standing one its mean
        point (a line would make its still steps move)."""
        n = len(speed)
        w = self.pick(np.repeat(speed, NOISE_BLOCKS), u["window"].ravel()).reshape(n, NOISE_BLOCKS)
        o = np.minimum((u["offset"] * (WINDOW - NOISE_BLOCK)).astype(np.int64), WINDOW - NOISE_BLOCK - 1)
        steps = np.diff(self.residuals(w.ravel()), axis=1).reshape(n, NOISE_BLOCKS, WINDOW - 1, 2)
        block = np.take_along_axis(steps, (o[..., None] + np.arange(NOISE_BLOCK))[..., None], axis=2)
        block[..., 1] *= np.where(u["mirror"] < 0.5, -1.0, 1.0)[..., None]
        flat = block.reshape(n, NOISE_BLOCKS * NOISE_BLOCK, 2)[:, : WINDOW - 1]
        r = np.concatenate([np.zeros((n, 1, 2)), np.cumsum(flat, axis=1)], axis=1)  # (n, WINDOW, 2)
        standing = self.speed[w[:, 0]] < STANDING
        t = np.arange(WINDOW) - (WINDOW - 1) / 2
        slope = (r * t[:, None]).sum(axis=1, keepdims=True) / (t**2).sum()  # (n, 1, 2) per step
        line = np.where(standing[:, None, None], 0.0, slope * t[:, None])
        return r - r.mean(axis=1, keepdims=True) - line, standing


def tracker_noise(tracks: list[np.ndarray], seed: int = 0, window: int = NOISE_SMOOTH,
                  max_points: int = NOISE_MAX_POINTS) -> TrackerNoise:
    """The tracker-noise model of real tracks (each (T, 2) metres at 10 Hz): the tracks of at least WINDOW
    points, all of them where they hold at most `max_points` points, else as many as fit of them in an order
    shuffled by `seed`; their `window`-point moving averages, and the window starts and smoothed speeds."""
    long = [np.asarray(t, dtype=np.float64) for t in tracks if len(t) >= WINDOW]
    if sum(len(t) for t in long) > max_points:
        long = [long[i] for i in np.random.default_rng(seed).permutation(len(long))]
    pts, sm, starts, speed, pos = [], [], [], [], 0
    for xy in long:
        if pos + len(xy) > max_points:
            continue
        s = _moving_average(xy, window, "reflect")
        c = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(s, axis=0).T))])
        speed.append((c[WINDOW - 1 :] - c[: len(c) - WINDOW + 1]) / (WINDOW - 1))  # (T - WINDOW + 1,)
        pts.append(xy - xy[0])
        sm.append(s - xy[0])
        starts.append(pos + np.arange(len(xy) - WINDOW + 1))
        pos += len(xy)
    if not pts:
        z = np.zeros((0, 2), np.float32)
        return TrackerNoise(z, z.copy(), np.zeros(0, np.int32), np.zeros(0, np.float32), window)
    return TrackerNoise(np.concatenate(pts).astype(np.float32), np.concatenate(sm).astype(np.float32),
                        np.concatenate(starts).astype(np.int32), np.concatenate(speed).astype(np.float32),
                        window)


def _features(off: np.ndarray, config: ChainConfig) -> np.ndarray:
    """K-means coordinates of a track's offsets (M, 2) [rho m, theta deg] -> (M, 2 or 3): rho (its square root
    with sqrt_rho), theta, and with `regime` the step length averaged over that many points (m/step)."""
    rho = np.sqrt(off[:, 0]) if config.sqrt_rho else off[:, 0]
    cols = [rho, off[:, 1]]
    if config.regime:
        cols.append(_moving_average(off[:, 0], config.regime, "edge"))
    return np.stack(cols, axis=1)


def _draw(cdf: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Inverse-CDF draw per row: cdf (m, C), u (m,) in [0, 1) -> (m,) column ids."""
    return np.minimum((cdf <= u[:, None]).sum(axis=1), cdf.shape[1] - 1)


def _track_offsets_all(tracks: list[np.ndarray], config: ChainConfig):
    """MarkovChain.fit's first step: per usable track its offsets (T-1, 2), K-means features and glitch flags,
    with the count of tracks skipped as too short and of offsets whose heading was held."""
    seqs, feats, glitches, n_skipped, n_still = [], [], [], 0, 0
    for i, xy in enumerate(tracks):
        xy = np.asarray(xy, dtype=np.float64)
        if xy.ndim != 2 or xy.shape[1] != 2:
            raise ChainError(f"track {i}: expected shape (T, 2), got {xy.shape}")
        if not np.isfinite(xy).all():
            raise ChainError(f"track {i} holds NaN or inf")
        if len(xy) < 3:
            n_skipped += 1
            continue
        off, still = track_offsets(xy, config.smooth, config.still)
        n_still += int(still.sum())
        seqs.append(off)
        feats.append(_features(off, config))
        glitches.append(glitch_offsets(xy, config.max_jump))
    if not seqs:
        raise ChainError("no offsets to fit: every track is shorter than 3 points")
    return seqs, feats, glitches, n_skipped, n_still


def _cluster(offsets: np.ndarray, feat: np.ndarray, config: ChainConfig):
    """K-means on the features feat (M, F): (labels (M,), centroids (C, 2), the fitted KMeans), the clusters
    relabelled by increasing centroid rho, then theta, so ids are stable and readable."""
    n_distinct = len(np.unique(feat, axis=0))
    if config.clusters > n_distinct:
        raise ChainError(
            f"--clusters {config.clusters} is larger than the {n_distinct} distinct offsets available"
        )
    km = KMeans(n_clusters=config.clusters, n_init=config.n_init, random_state=config.seed)
    scale = feat.std(axis=0) if config.standardize else np.ones(feat.shape[1])
    labels = km.fit_predict(feat / np.where(scale > 0, scale, 1.0))
    c = config.clusters
    sizes = np.bincount(labels, minlength=c)
    sums = np.stack([np.bincount(labels, offsets[:, j], minlength=c) for j in (0, 1)], 1)
    centers = sums / sizes[:, None]
    order = np.lexsort((centers[:, 1], centers[:, 0]))
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    labels = rank[labels]
    centroids = centers[order].astype(np.float64)  # (C, 2) mean member [rho m, theta deg]
    return labels, centroids, km


def _members(offsets: np.ndarray, labels: np.ndarray, glitch: np.ndarray, c: int):
    """(members (K, 2) float32 sorted by cluster, member_start (C + 1,), unigram (C,)).

    Glitch steps are clustered (the clusters stay those of every real step) but never drawn: they are no
    cluster's members (but of a cluster that only they fill, which no count leads to), no unigram count, and
    the tracks are split at them, so no transition runs through one."""
    keep = ~glitch | ~np.isin(labels, labels[~glitch])
    by_cluster = np.argsort(labels[keep], kind="stable")
    members = offsets[keep][by_cluster].astype(np.float32)
    member_start = np.concatenate([[0], np.cumsum(np.bincount(labels[keep], minlength=c))])
    member_start = member_start.astype(np.int64)
    unigram = np.bincount(labels[~glitch], minlength=c).astype(np.int64)
    return members, member_start, unigram


def _ngram_tables(label_seqs: list[np.ndarray], c: int, order: int) -> list[_Table]:
    """The (k+1)-gram counts of the cluster sequences for every order k = 1..order."""
    tables = []
    for k in range(1, order + 1):
        grams = [np.lib.stride_tricks.sliding_window_view(s, k + 1) for s in label_seqs if len(s) > k]
        grams = np.concatenate(grams) if grams else np.zeros((0, k + 1), dtype=np.int64)
        codes, inverse = np.unique(_encode(grams[:, :k], c), return_inverse=True)
        counts = np.zeros((len(codes), c), dtype=np.int64)
        np.add.at(counts, (inverse.ravel(), grams[:, k]), 1)
        states = np.stack([(codes // c ** (k - 1 - j)) % c for j in range(k)], axis=1)
        tables.append(_Table(states.astype(np.int64), counts))
    if len(tables[-1].codes) == 0:
        raise ChainError(f"--order {order}: no track has more than {order} usable offsets")
    return tables


def _walk_starts(label_seqs: list[np.ndarray], tables: list[_Table], c: int, n: int):
    """(window starts (S, n), initial weight of each order-n state (S,), dead-end states seen but never left).

    Walks start where real windows start: the state of offsets s..s+N-1 for every window start s (a track of
    T points has T - WINDOW of them, as kitti.window_count; offset s is the window's second step); without
    any window, where states were left."""
    seen = [np.lib.stride_tricks.sliding_window_view(s, n) for s in label_seqs if len(s) >= n]
    seen = np.unique(_encode(np.concatenate(seen), c))
    dead_ends = int(len(seen) - np.isin(seen, tables[-1].codes).sum())
    starts = [np.lib.stride_tricks.sliding_window_view(q, n)[: max(len(q) + 2 - WINDOW, 0)]
              for q in label_seqs if len(q) >= n]
    starts = np.concatenate(starts) if starts else np.zeros((0, n), dtype=np.int64)
    initial = np.bincount(np.searchsorted(tables[-1].codes, _encode(starts, c)),
                          minlength=len(tables[-1].codes))
    if initial.sum() == 0:
        initial = tables[-1].counts.sum(axis=1)
    return starts, initial, dead_ends


class MarkovChain:
    """A fitted chain: centroids (C, 2) [rho m, theta deg], members per cluster, transitions of order 1..N."""

    def __init__(
        self,
        config: ChainConfig,
        centroids: np.ndarray,
        members: np.ndarray,
        member_start: np.ndarray,
        tables: list[_Table],
        unigram: np.ndarray,
        initial: np.ndarray,
        meta: dict,
        noise: TrackerNoise,
        speeds: np.ndarray,
        maps: MapStats | None = None,
    ) -> None:
        self.config = config
        self.centroids = centroids  # (C, 2) float64 [rho m, theta deg]
        self.members = members  # (M, 2) float32 real offsets, grouped by cluster
        self.member_start = member_start  # (C+1,) int64: cluster c owns members[start[c]:start[c+1]]
        self.tables = tables  # tables[k-1] holds the transitions of order k, k = 1..N
        self.unigram = unigram  # (C,) int64 cluster frequencies, the last back-off
        # (S,) int64 weight of each order-N state as a walk's start (real window starts)
        self.initial = initial
        self.meta = meta  # provenance: sources, counts, package version
        self.noise = noise  # what real tracks do around their smoothed path (tracker_noise)
        # (W,) float32 mean step length (m/step) of each real window (window_speeds)
        self.window_speeds = speeds
        # map statistics fitted from the real maps the tracks come with (synthtraj.generator.mapfit); None:
        # fitted without maps (a tracks table), the generator draws the paper's maps
        self.maps = maps
        self.sha256 = self._digest()

    def with_maps(self, maps: MapStats | None) -> MarkovChain:
        """This chain carrying `maps` (fit-chain adds them where the tracks come with maps)."""
        meta = dict(self.meta, maps=maps.source if maps is not None else None)
        return MarkovChain(self.config, self.centroids, self.members, self.member_start, self.tables,
                           self.unigram, self.initial, meta, self.noise, self.window_speeds, maps)

    # ---------------------------------------------------------------- fit
    @classmethod
    def fit(
        cls,
        tracks: list[np.ndarray],
        config: ChainConfig | None = None,
        sources: dict[str, str] | None = None,
        provenance: dict[str, str] | None = None,
    ) -> MarkovChain:
        """Fit on tracks, each (T, 2) metres at 10 Hz. Tracks with fewer than 3 points give no offset and are
        skipped. sources: {file name: sha256} and provenance (for example {"split": "train", "classes":
        "all"}) are recorded in the file. Raises ChainError on bad input."""
        config = config or ChainConfig()
        config.validate()
        seqs, feats, glitches, n_skipped, n_still = _track_offsets_all(tracks, config)
        offsets = np.concatenate(seqs)  # (M, 2) [rho m, theta deg]
        labels, centroids, km = _cluster(offsets, np.concatenate(feats), config)
        c = config.clusters
        glitch = np.concatenate(glitches)  # (M,) bool
        members, member_start, unigram = _members(offsets, labels, glitch, c)
        # Cluster sequences per track (split at glitches), then (k+1)-gram counts for every order k = 1..N.
        bounds = np.cumsum([0] + [len(s) for s in seqs])
        label_seqs = [run for a, b in itertools.pairwise(bounds)
                      for run in split_at(labels[a:b], glitch[a:b])]
        tables = _ngram_tables(label_seqs, c, config.order)
        starts, initial, dead_ends = _walk_starts(label_seqs, tables, c, config.order)

        meta = {
            "format_version": FORMAT_VERSION,
            "package_version": __version__,
            "config": asdict(config),
            "sources": dict(sources or {}),
            "provenance": dict(provenance or {}),
            "tracks": len(tracks),
            "tracks_used": len(seqs),
            "tracks_skipped_short": n_skipped,
            "glitch_steps": int(glitch.sum()),
            "offsets": len(offsets),
            "offsets_still": n_still,
            "window_starts": len(starts),
            "inertia": float(km.inertia_),
            "dead_end_states": dead_ends,
        }
        noise = tracker_noise(tracks, config.seed)
        meta["noise_windows"] = len(noise.starts)
        return cls(config, centroids, members, member_start, tables, unigram, initial.astype(np.int64), meta,
                   noise, window_speeds(tracks, config))

    # ---------------------------------------------------------------- sample
    def sample(
        self,
        n: int,
        steps: int,
        rng: np.random.Generator,
        start_xy: np.ndarray | None = None,
        start_heading: np.ndarray | float | None = None,
        start_rho: np.ndarray | None = None,
    ) -> np.ndarray:
        """Sample n trajectories of `steps` steps: (n, steps + 1, 2) float64 metres, row 0 = start_xy.

        start_xy (2,) or (n, 2) metres, default the origin; start_heading scalar or (n,) radians, the heading
        the first step turns from (default pi/2, +y); start_rho (n,) metres/step: initial states whose last
        cluster has a centroid speed close to it, so a continuation keeps the speed of the point it starts at.
        """
        start_xy = np.zeros(2) if start_xy is None else np.asarray(start_xy, dtype=np.float64)
        start_heading = np.pi / 2 if start_heading is None else start_heading
        hist = self._initial_states(n, rng, start_rho)  # (n, N)
        labels = np.empty((n, steps), dtype=np.int64)
        for t in range(steps):
            u = rng.random(n)
            nxt = np.full(n, -1, dtype=np.int64)
            for table in reversed(self.tables):  # order N first, then back off
                todo = np.flatnonzero(nxt < 0)
                if len(todo) == 0:
                    break
                k = table.states.shape[1]
                row = table.lookup(hist[todo, -k:])
                ok = row >= 0
                nxt[todo[ok]] = _draw(table.cdf[row[ok]], u[todo[ok]])
            todo = np.flatnonzero(nxt < 0)
            if len(todo):
                uni = np.cumsum(self.unigram) / self.unigram.sum()
                nxt[todo] = _draw(np.broadcast_to(uni, (len(todo), len(uni))), u[todo])
            labels[:, t] = nxt
            hist = np.concatenate([hist[:, 1:], nxt[:, None]], axis=1)
        size = np.diff(self.member_start)[labels]  # (n, steps)
        pick = self.member_start[labels] + np.minimum(
            (rng.random((n, steps)) * size).astype(np.int64), size - 1
        )
        offsets = self.members[pick].astype(np.float64)  # (n, steps, 2) [rho m, theta deg]
        xy0 = np.broadcast_to(start_xy, (n, 2))
        h0 = np.broadcast_to(np.asarray(start_heading, dtype=np.float64), (n,))
        return from_offsets(offsets, xy0, h0)

    def _initial_states(self, n: int, rng: np.random.Generator, start_rho: np.ndarray | None) -> np.ndarray:
        """(n, N) initial histories: without start_rho, states drawn by how often real windows start in them;
        with it, states ending in a cluster of about that speed, weighted by how often each was left."""
        top = self.tables[-1]
        if start_rho is None:
            cdf = np.cumsum(self.initial) / self.initial.sum()
            return top.states[np.minimum(np.searchsorted(cdf, rng.random(n), side="right"), len(cdf) - 1)]
        weight = top.counts.sum(axis=1).astype(np.float64)  # (S,)
        start_rho = np.broadcast_to(np.asarray(start_rho, dtype=np.float64), (n,))
        if not np.isfinite(start_rho).all() or (start_rho < 0).any():
            raise ChainError("start_rho must be finite and >= 0 (metres per step)")
        # States grouped by their last cluster; pick a cluster of close speed, then a state ending in it.
        last = top.states[:, -1]
        by_last = np.argsort(last, kind="stable")
        cum = np.concatenate([[0.0], np.cumsum(weight[by_last])])
        lo = np.searchsorted(last[by_last], np.arange(len(self.centroids)), side="left")
        hi = np.searchsorted(last[by_last], np.arange(len(self.centroids)), side="right")
        w_cluster = cum[hi] - cum[lo]  # (C,) weight of states ending in each cluster
        dist = np.abs(self.centroids[None, :, 0] - start_rho[:, None])  # (n, C)
        dist = np.where(w_cluster[None] > 0, dist, np.inf)
        tol = dist.min(axis=1, keepdims=True) + 0.05 + 0.1 * start_rho[:, None]
        w = np.where(dist <= tol, w_cluster[None], 0.0)  # (n, C)
        cdf = np.cumsum(w, axis=1) / w.sum(axis=1, keepdims=True)
        cluster = _draw(cdf, rng.random(n))
        target = cum[lo[cluster]] + rng.random(n) * w_cluster[cluster]
        idx = np.clip(np.searchsorted(cum, target, side="right") - 1, lo[cluster], hi[cluster] - 1)
        return top.states[by_last[idx]]

    # ---------------------------------------------------------------- file
    def _arrays(self) -> dict[str, np.ndarray]:
        arrays = {
            "centroids": self.centroids.astype(np.float64),
            "members": self.members.astype(np.float32),
            "member_start": self.member_start.astype(np.int64),
            "unigram": self.unigram.astype(np.int64),
            "initial": self.initial.astype(np.int64),
        }
        for k, table in enumerate(self.tables, start=1):
            rows, cols = np.nonzero(table.counts)
            arrays[f"states{k}"] = table.states.astype(np.int16)
            arrays[f"trans{k}"] = np.stack([rows, cols, table.counts[rows, cols]], axis=1).astype(np.int32)
        arrays["window_speeds"] = self.window_speeds.astype(np.float32)
        arrays["noise_points"] = self.noise.points.astype(np.float32)
        arrays["noise_smooth"] = self.noise.smooth.astype(np.float32)
        arrays["noise_starts"] = self.noise.starts.astype(np.int32)
        arrays["noise_speed"] = self.noise.speed.astype(np.float32)
        arrays["noise_window"] = np.int64(self.noise.window)
        if self.maps is not None:  # optional keys: absent from chains fitted without maps
            arrays |= self.maps.to_arrays()
        return arrays

    def _digest(self) -> str:
        h = hashlib.sha256()
        config = asdict(self.config)
        if config["max_jump"] == 0:  # as in files before the glitch cut: their digests stay valid
            del config["max_jump"]
        h.update(json.dumps(config, sort_keys=True).encode())
        for name, arr in sorted(self._arrays().items()):
            h.update(name.encode())
            h.update(np.ascontiguousarray(arr).tobytes())
        return h.hexdigest()

    def save(self, path: str | os.PathLike) -> None:
        """Write one versioned .npz (atomic: files.atomic_write)."""
        path = Path(path)
        if not path.parent.is_dir():
            raise ChainError(f"{path}: folder {path.parent} does not exist")
        meta = dict(self.meta, sha256=self.sha256)
        buf = io.BytesIO()
        np.savez_compressed(buf, version=np.int64(FORMAT_VERSION), meta=np.array(json.dumps(meta)),
                            **self._arrays())
        try:  # never write a chain that load (inspect, generate) refuses
            type(self)._read(io.BytesIO(buf.getvalue()), path)
        except ChainError as e:
            raise ChainError(f"{path}: not written: the fitted chain fails the checks of every reader "
                             f"({_reason(e, path)}); are the tracks metres at 10 Hz?") from None
        with atomic_write(path) as f:
            f.write(buf.getvalue())

    @classmethod
    def load(cls, path: str | os.PathLike) -> MarkovChain:
        """Read a file written by `save`. ChainError naming the file if missing, truncated, corrupt, edited
        (the recorded sha256 is required and must match; every value is checked before it is used) or of an
        unknown version."""
        path = Path(path)
        if not path.is_file():
            raise ChainError(f"{path}: no such chain file")
        return cls._read(path, path)

    @classmethod
    def _read(cls, file: Path | io.BytesIO, path: Path) -> MarkovChain:
        """The chain in `file` (a path or the bytes of one), every value checked; ChainError naming `path`."""
        try:
            with np.load(file, allow_pickle=False) as z:
                if "version" not in z.files:
                    raise ChainError(f"{path}: not a synthtraj chain file (no version)")
                version = int(z["version"])
                if version in (2, 3, 4):
                    raise ChainError(f"{path}: chain file version {version} holds no tracker-noise model; "
                                     "refit it with synthtraj fit-chain")
                if version not in READ_VERSIONS:
                    raise ChainError(f"{path}: chain file version {version}; this synthtraj reads versions "
                                     f"{', '.join(map(str, READ_VERSIONS))} (refit it with synthtraj "
                                     "fit-chain)")
                data = {name: z[name] for name in z.files}
            meta = loads_json(str(data["meta"]))
            config = _checked_config(meta)
            c = config.clusters
            centroids, members, member_start, unigram = _checked_arrays(data, c)
            tables = []
            for k in range(1, config.order + 1):
                states, trans = _checked_table(data, k, c, len(members))
                counts = np.zeros((len(states), c), dtype=np.int64)
                counts[trans[:, 0], trans[:, 1]] = trans[:, 2]
                tables.append(_Table(states, counts))
            initial = data["initial"].astype(np.int64)
            if initial.shape != (len(tables[-1].codes),) or (initial < 0).any():
                raise ChainError(f"{path}: corrupt chain file (initial weights do not match the states)")
            try:
                maps = MapStats.from_arrays(data, meta.get("maps") or "")
            except SynthtrajError as e:
                raise ChainError(str(e)) from None
            chain = cls(config, centroids, members, member_start, tables, unigram, initial,
                        {k: v for k, v in meta.items() if k != "sha256"}, _checked_noise(data),
                        _checked_speeds(data), maps)
        except ChainError as e:
            msg = str(e)
            msg = msg if msg.startswith(f"{path}:") else f"{path}: corrupt chain file ({msg})"
            raise ChainError(msg) from None
        except (OSError, ValueError, KeyError, IndexError, TypeError, EOFError, MemoryError, OverflowError,
                RuntimeError, struct.error, zlib.error, zipfile.BadZipFile) as e:  # RuntimeError: zipfile's
            # "encrypted" flag and unknown compression methods (NotImplementedError), too deep JSON
            reason = " ".join(str(e).split())  # one line
            raise ChainError(
                f"{path}: truncated or corrupt chain file ({type(e).__name__}: {reason})") from None
        if meta["sha256"] != chain.sha256:
            raise ChainError(f"{path}: corrupt chain file (content does not match its recorded sha256)")
        return chain

    # ---------------------------------------------------------------- summary
    def summary(self) -> dict:
        """Counts and provenance, for `synthtraj fit-chain` and `synthtraj inspect`."""
        top = self.tables[-1]
        nonzero = int((top.counts > 0).sum())
        return {
            "tracks": self.meta.get("tracks"),
            "tracks_used": self.meta.get("tracks_used"),
            "offsets": self.meta.get("offsets"),
            "offsets_still": self.meta.get("offsets_still"),  # heading held, smoothed length
            # clustered, never drawn (None: fitted before 0.8.0)
            "glitch_steps": self.meta.get("glitch_steps"),
            "window_starts": self.meta.get("window_starts"),  # where walks start
            "clusters": self.config.clusters,
            "order": self.config.order,
            "states": len(top.codes),
            "nonzero_transitions": nonzero,
            "dead_end_states": self.meta.get("dead_end_states"),  # seen only at a track's end: back off
            "noise_windows": len(self.noise.starts),  # real windows of tracker noise
            "maps": self.maps.summary() if self.maps is not None else NO_MAPS,
            "seed": self.config.seed,
            **self.meta.get("provenance", {}),
            "sources": self.meta.get("sources", {}),
            "package_version": self.meta.get("package_version"),
            "sha256": self.sha256,
        }


def _reason(e: ChainError, path: Path) -> str:
    """What a ChainError of `load` says about a file, without the file's name and the "corrupt" wrapper."""
    msg = str(e).removeprefix(f"{path}: ")
    return msg[len("corrupt chain file ("):-1] if msg.startswith("corrupt chain file (") else msg


def _checked_config(meta) -> ChainConfig:
    """The ChainConfig recorded in a file's meta, every field of the right type and range (ChainError)."""
    if not isinstance(meta, dict) or not isinstance(meta.get("config"), dict):
        raise ChainError("meta holds no config")
    if not isinstance(meta.get("sha256"), str):
        raise ChainError("meta holds no sha256")
    fields = ChainConfig.__dataclass_fields__
    raw = {"max_jump": 0.0, **meta["config"]}  # files before 0.8.0 were fitted without the glitch cut
    if set(raw) != set(fields):
        raise ChainError(f"config fields {sorted(raw)} differ from {sorted(fields)}")
    for name, value in raw.items():
        want = type(getattr(ChainConfig(), name))
        ok = isinstance(value, want) and not (want is not bool and isinstance(value, bool))
        if want is float:
            ok = isinstance(value, (int, float)) and not isinstance(value, bool) and np.isfinite(value)
        if not ok:
            raise ChainError(f"config {name} = {value!r} is not a valid {want.__name__}")
    config = ChainConfig(**raw)
    if not 1 <= config.clusters <= MAX_CLUSTERS:
        raise ChainError(f"clusters {config.clusters} outside 1..{MAX_CLUSTERS}")
    config.validate()
    return config


def _checked_arrays(data: dict, c: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """centroids (C, 2), members (M, 2), member_start (C+1,) and unigram (C,), checked (ChainError)."""
    centroids, members = data["centroids"], data["members"]
    member_start, unigram = data["member_start"], data["unigram"]
    if centroids.shape != (c, 2) or member_start.shape != (c + 1,) or unigram.shape != (c,):
        raise ChainError(f"array shapes do not match {c} clusters")
    if members.ndim != 2 or members.shape[1] != 2 or len(members) < c:
        raise ChainError(f"members of shape {members.shape}, expected (M >= {c}, 2)")
    for name, arr in (("centroids", centroids), ("members", members)):
        if arr.dtype.kind != "f" or not np.isfinite(arr).all():
            raise ChainError(f"{name} hold NaN, inf or non-floats")
    for name, arr in (("member_start", member_start), ("unigram", unigram)):
        if arr.dtype.kind not in "iu":
            raise ChainError(f"{name} are not integers")
    sizes = np.diff(member_start)
    if member_start[0] != 0 or member_start[-1] != len(members) or (sizes < 1).any():
        raise ChainError(f"member_start is not increasing from 0 to {len(members)}")
    if (unigram < 0).any() or unigram.sum() <= 0:
        raise ChainError("unigram counts must be >= 0 and not all 0")
    return (centroids.astype(np.float64), members.astype(np.float32), member_start.astype(np.int64),
            unigram.astype(np.int64))


def _checked_noise(data: dict) -> TrackerNoise:
    """The tracker-noise arrays: points and smooth (P, 2) finite floats, starts (W,) window starts in
    0..P - WINDOW, speed (W,) finite in 0..10 m/step, window an odd count of points (ChainError)."""
    pts, sm, starts, speed = (data[f"noise_{k}"] for k in ("points", "smooth", "starts", "speed"))
    window = data["noise_window"]
    for name, arr in (("noise_points", pts), ("noise_smooth", sm)):
        if arr.ndim != 2 or arr.shape[1] != 2 or arr.dtype.kind != "f" or not np.isfinite(arr).all():
            raise ChainError(f"{name} is not a (P, 2) array of finite values")
    if sm.shape != pts.shape:
        raise ChainError("noise_smooth and noise_points differ in shape")
    if (starts.ndim != 1 or starts.dtype.kind not in "iu"
            or (len(starts) and (starts.min() < 0 or starts.max() > len(pts) - WINDOW))):
        raise ChainError(f"noise_starts are not window starts in 0..{len(pts) - WINDOW}")
    if (speed.shape != starts.shape or speed.dtype.kind != "f" or not np.isfinite(speed).all()
            or (speed < 0).any() or (speed > 10).any()):
        raise ChainError(f"noise_speed is not a vector of {len(starts)} speeds in 0..10 m/step")
    if window.shape != () or window.dtype.kind not in "iu" or not (1 <= int(window) <= 1001 and window % 2):
        raise ChainError("noise_window is not an odd number of points")
    return TrackerNoise(pts.astype(np.float32), sm.astype(np.float32), starts.astype(np.int32),
                        speed.astype(np.float32), int(window))


def _checked_speeds(data: dict) -> np.ndarray:
    """window_speeds (W,) finite floats in 0..10 m/step (100 m/s) (ChainError)."""
    v = data["window_speeds"]
    if v.ndim != 1 or v.dtype.kind != "f" or not np.isfinite(v).all() or (v < 0).any() or (v > 10).any():
        raise ChainError("window_speeds is not a vector of speeds in 0..10 m/step")
    return v.astype(np.float32)


def _checked_table(data: dict, k: int, c: int, n_members: int) -> tuple[np.ndarray, np.ndarray]:
    """states (S, k) and transitions (T, 3) [row, next cluster, count] of order k, checked before the (S, C)
    count table is allocated: S <= M (every state was left at least once), sorted unique ids in 0..C-1."""
    states, trans = data[f"states{k}"], data[f"trans{k}"]
    if states.dtype.kind not in "iu" or trans.dtype.kind not in "iu":
        raise ChainError(f"states{k}/trans{k} are not integers")
    if states.ndim != 2 or states.shape[1] != k or len(states) > n_members:
        raise ChainError(f"states{k} of shape {states.shape}, expected (S <= {n_members}, {k})")
    if trans.ndim != 2 or trans.shape[1] != 3:
        raise ChainError(f"trans{k} of shape {trans.shape}, expected (T, 3)")
    states, trans = states.astype(np.int64), trans.astype(np.int64)
    if ((states < 0) | (states >= c)).any() or (np.diff(_encode(states, c)) <= 0).any():
        raise ChainError(f"states{k} hold cluster ids outside 0..{c - 1} or are not sorted and unique")
    if (((trans[:, 0] < 0) | (trans[:, 0] >= len(states)) | (trans[:, 1] < 0) | (trans[:, 1] >= c)).any()
            or (trans[:, 2] < 1).any()):
        raise ChainError(f"trans{k} holds rows, clusters or counts out of range")
    if len(np.unique(trans[:, 0])) != len(states):
        raise ChainError(f"states{k} holds a state without transitions")
    return states, trans


@functools.lru_cache(maxsize=1)
def default_chain() -> MarkovChain:
    """The embedded chain (synthtraj/data/default_chain.npz: KITTI train split, C = 80, N = 2, seed 0)."""
    return MarkovChain.load(DEFAULT_CHAIN_PATH)


def cluster_image(chain: MarkovChain, width: int = 900, height: int = 600) -> np.ndarray:
    """Members of each cluster in the (rho m, theta deg) plane coloured by cluster, centroids circled, like
    the paper's Fig. 5. Returns (height, width, 3) uint8 BGR (write it with cv2.imwrite)."""
    img = np.full((height, width, 3), 255, dtype=np.uint8)
    left, right, top, bottom = 70, 20, 20, 50
    pw, ph = width - left - right, height - top - bottom
    rho_max = float(np.quantile(chain.members[:, 0], 0.999)) * 1.05 or 1.0
    c = len(chain.centroids)

    def to_px(rho: np.ndarray, theta: np.ndarray) -> np.ndarray:
        x = left + np.clip(rho / rho_max, 0, 1) * pw
        y = top + (1 - (np.clip(theta, -180, 180) + 180) / 360) * ph
        return np.stack([x, y], axis=-1).round().astype(np.int32)

    hsv = np.stack([np.arange(c) * 180 // c, np.full(c, 220), np.full(c, 200)], axis=1).astype(np.uint8)
    colors = cv2.cvtColor(hsv[None], cv2.COLOR_HSV2BGR)[0]  # (C, 3)
    labels = np.repeat(np.arange(c), np.diff(chain.member_start))
    pts = to_px(chain.members[:, 0].astype(np.float64), chain.members[:, 1].astype(np.float64))
    img[pts[:, 1], pts[:, 0]] = colors[labels]  # one pixel per member, vectorised
    for k, (x, y) in enumerate(to_px(chain.centroids[:, 0], chain.centroids[:, 1])):
        cv2.circle(img, (int(x), int(y)), 6, tuple(int(v) for v in colors[k]), -1, cv2.LINE_AA)
        cv2.circle(img, (int(x), int(y)), 6, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.rectangle(img, (left, top), (left + pw, top + ph), (0, 0, 0), 1)
    font = cv2.FONT_HERSHEY_SIMPLEX
    for theta in (-180, -90, 0, 90, 180):
        x, y = to_px(np.array(0.0), np.array(float(theta)))
        cv2.putText(img, f"{theta}", (8, int(y) + 4), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    for i in range(6):
        rho = rho_max * i / 5
        x, _ = to_px(np.array(rho), np.array(0.0))
        cv2.putText(img, f"{rho:.2f}", (int(x) - 14, top + ph + 18), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "rho (m per step)", (left + pw // 2 - 60, height - 10), font, 0.5, (0, 0, 0), 1)
    cv2.putText(img, "theta (deg)", (4, height - 10), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    title = f"{c} clusters, order {chain.config.order}, {len(chain.members)} offsets"
    cv2.putText(img, title, (left + pw - 300, top + 18), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return img
