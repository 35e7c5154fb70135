"""Chain motion drawn once per run: the bank of trajectories that samples splice their motion from and cut
their other roads from.

`chain.sample` costs ~1-2 us per step and trajectory even in a batch, far too much to draw each sample's
trajectories fresh, so a run draws `size` trajectories once per process (a function of chain, seed and size
only). A sample's own motion is spliced from `piece`-step pieces of the bank: each next piece starts where
the bank's vehicle had the speed and the 1 s turn with which the last piece ended (`pick`), so the joins keep
the chain's speed and turn and no two samples share their motion (a 16k run has 1.2 % of samples sharing 30
of their 59 segment steps with another, against 94.8 % for windows cut whole from a 1024-trajectory bank).
Two more tables serve 0.7.0's motion: starts by the mean speed of the next WINDOW steps (`first_starts`: a
sample's first piece at a real window's speed) and the starts where a standing vehicle pulls away
(`pull_away`: a standing vehicle's extra futures).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from synthtraj.generator.chain import MarkovChain

BANK_KEY = (0xBA4C, 0x5EED)  # appended to the seed: the bank's random stream, never a sample's
TANGENT = 3.0  # metres over which a road's end direction is measured
TURN_STEPS = 10  # steps (1 s) over which the turn before a start is measured
TURN_BINS = 16  # starts are grouped by that turn into bins of equal count
KEY_SPAN = 1000.0  # start key = turn bin * KEY_SPAN + speed before the start (speeds are < 100 m/step)
WINDOW = 100  # longest window cut from one start (steps); also the span a start's speed is averaged over
NEAREST = 32  # a speed-matched first start is one of this many starts of closest mean speed
GO_STILL = 0.1  # m/step (1 m/s, the chain's still steps): a vehicle this slow throughout stands
GO_STEPS, GO_DISTANCE = 40, 5.0  # a pull-away start travels more than GO_DISTANCE m in GO_STEPS steps (4 s)
GO_MOVING, GO_STOP = 0.2, 0.05  # m/step (2 and 0.5 m/s, compare's moving and stopped): once moving, no stop


@dataclass
class TrajectoryBank:
    """Chain trajectories drawn once per run (B of L steps, from the origin heading +y) and the tables that
    find a start of given speed and turn."""

    xy: np.ndarray  # (B, L+1, 2) float64 metres
    heading: np.ndarray  # (B, L) float64 radians, ccw from +x, of step t -> t+1
    speed: np.ndarray  # (B, L) float64 metres per step (0.1 s)
    back: np.ndarray  # (B, L+1) int64: last point at least TANGENT metres before point t (or 0)
    ahead: np.ndarray  # (B, L+1) int64: first point at least TANGENT metres after point t (or L)
    starts: np.ndarray  # (S, 2) int64 (trajectory, step) usable as a start, sorted by key
    key: np.ndarray  # (S,) float64 ascending: turn bin * KEY_SPAN + speed of the step before the start
    turn_edges: np.ndarray  # (TURN_BINS - 1,) radians: bin edges of the 1 s turn before a start
    bin_start: np.ndarray  # (TURN_BINS + 1,) int64: bin k holds starts[bin_start[k]:bin_start[k + 1]]
    mean_speed: np.ndarray  # (S,) float64 ascending: mean speed (m/step) of the WINDOW steps after a start
    by_speed: np.ndarray  # (S,) int64: starts[by_speed[i]] has mean_speed[i]
    go: np.ndarray  # (G,) int64 rows of starts where a standing vehicle pulls away (GO_STEPS), by go_speed
    go_speed: np.ndarray  # (G,) float64 ascending: speed (m/step) of the step before each of them
    arc: np.ndarray  # (B, L+1) float64 metres travelled to point t (mean speeds of any stretch)
    smooth: int  # steps of the moving mean that smooths motion cut from the bank (the chain's noise window)


_BANKS: dict[tuple, TrajectoryBank] = {}


def wrap(a: np.ndarray) -> np.ndarray:
    """Angles (radians) wrapped into [-pi, pi)."""
    return (a + np.pi) % (2 * np.pi) - np.pi


def mean_speed(arc: np.ndarray, b: np.ndarray, t: np.ndarray, steps: int) -> np.ndarray:
    """Mean speed (m/step) of the `steps` steps after points (b, t) of trajectories whose travelled distance
    is arc (B, L+1); b, t int arrays of one shape, the result of that shape."""
    return (arc[b, t + steps] - arc[b, t]) / steps


def moving_mean(x: np.ndarray, window: int) -> np.ndarray:
    """Centred moving mean (B, L) -> (B, L) over `window` steps, the edges padded with the end values."""
    b, n = x.shape
    left = window // 2
    padded = np.concatenate([np.repeat(x[:, :1], left, 1), x, np.repeat(x[:, -1:], window - left, 1)], 1)
    c = np.concatenate([np.zeros((b, 1)), np.cumsum(padded, axis=1)], axis=1)
    return (c[:, window:window + n] - c[:, :n]) / window


def smooth_motion(speed: np.ndarray, heading: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Step speeds (n, L) m/step and headings (n, L) radians of spliced chain motion, each a centred
    `window`-step moving mean (headings unwrapped first): the smooth motion the tracker noise goes onto, as
    smooth as the real paths it was measured around (chain.tracker_noise). A spliced vehicle's speed changes
    from one chain piece to the next undo themselves within a second (compare's speed_persistence 0.20
    against KITTI's 0.78); averaged over seconds they become trends that last. window <= 1: unchanged."""
    if window <= 1:
        return speed, heading
    return moving_mean(speed, window), moving_mean(np.unwrap(heading, axis=1), window)


def make_bank(chain: MarkovChain, seed: int, size: int, steps: int) -> TrajectoryBank:
    """Draw `size` chain trajectories of `steps` steps in one vectorised call, cached per process."""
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
    b, t = np.meshgrid(np.arange(size), np.arange(TURN_STEPS + 1, steps - WINDOW), indexing="ij")
    b, t = b.ravel(), t.ravel()
    turn = wrap(heading[b, t - 1] - heading[b, t - 1 - TURN_STEPS])
    edges = np.quantile(turn, np.arange(1, TURN_BINS) / TURN_BINS)
    k = np.searchsorted(edges, turn) * KEY_SPAN + speed[b, t - 1]
    order = np.argsort(k, kind="stable")
    bin_start = np.searchsorted(k[order], np.arange(TURN_BINS + 1) * KEY_SPAN)
    b, t = b[order], t[order]
    mean = mean_speed(arc, b, t, WINDOW)
    by_speed = np.argsort(mean, kind="stable")
    go = np.flatnonzero((speed[b, t - 1] < GO_STILL) & (arc[b, t + GO_STEPS] - arc[b, t] > GO_DISTANCE))
    window = speed[b[go, None], t[go, None] + np.arange(GO_STEPS)]  # (G, 40) m/step
    moved = np.maximum.accumulate(window >= GO_MOVING, axis=1)  # from the first moving step on
    go = go[~(moved & (window < GO_STOP)).any(axis=1)]  # goes, and does not stop again within 4 s
    go = go[np.argsort(speed[b[go], t[go] - 1], kind="stable")]
    bank = TrajectoryBank(xy, heading, speed, np.clip(back, 0, steps), np.clip(ahead, 0, steps),
                          np.stack([b, t], axis=1), k[order], edges, bin_start, mean[by_speed], by_speed, go,
                          speed[b[go], t[go] - 1], arc, chain.noise.window)
    _BANKS.clear()  # one run at a time per process
    _BANKS[key] = bank
    return bank


def pick(bank: TrajectoryBank, speed: np.ndarray, turn: np.ndarray, u: np.ndarray,
         tol: np.ndarray) -> np.ndarray:
    """(n, 2) bank starts (trajectory, step) whose previous step has about the given speeds (n,) m/step
    (within tol (n,)) and whose last second turned about `turn` (n,) radians (the same bin), chosen by
    uniforms u (n,) among those; the nearest speed of the bin when none is within tol."""
    k = np.searchsorted(bank.turn_edges, turn)
    first, end = bank.bin_start[k], bank.bin_start[k + 1]
    lo = np.clip(np.searchsorted(bank.key, k * KEY_SPAN + speed - tol), first, end - 1)
    hi = np.clip(np.searchsorted(bank.key, k * KEY_SPAN + speed + tol), lo + 1, end)
    return bank.starts[lo + np.minimum((u * (hi - lo)).astype(np.int64), hi - lo - 1)]


def first_starts(bank: TrajectoryBank, target: np.ndarray, u: np.ndarray) -> np.ndarray:
    """(n, 2) bank starts whose next WINDOW steps average about `target` (n,) m/step: one of the NEAREST
    starts of closest mean speed, chosen by uniforms u (n,). With targets drawn from real windows' speeds
    (chain.window_speeds), the samples' speeds follow the real distribution."""
    i = np.searchsorted(bank.mean_speed, target)
    lo = np.clip(i - NEAREST // 2, 0, max(len(bank.mean_speed) - NEAREST, 0))
    j = np.minimum(lo + (u * NEAREST).astype(np.int64), len(bank.mean_speed) - 1)
    return bank.starts[bank.by_speed[j]]


def pull_away(bank: TrajectoryBank, start: np.ndarray, standing: np.ndarray, speed: np.ndarray,
              u: np.ndarray) -> np.ndarray:
    """Starts (n, 2) with those of the `standing` (n,) bool rows replaced by starts where the bank's vehicle
    stands at about the given speed (n,) m/step (join_tol) and then pulls away, chosen by u (n,): a
    standing vehicle's other future is to go."""
    if not standing.any() or len(bank.go) == 0:
        return start
    v, w = speed[standing], u[standing]
    lo = np.clip(np.searchsorted(bank.go_speed, v - join_tol(v)), 0, len(bank.go) - 1)
    hi = np.clip(np.searchsorted(bank.go_speed, v + join_tol(v)), lo + 1, len(bank.go))
    out = start.copy()
    out[standing] = bank.starts[bank.go[lo + np.minimum((w * (hi - lo)).astype(np.int64), hi - lo - 1)]]
    return out


def join_tol(speed: np.ndarray) -> np.ndarray:
    """Speed tolerance (m/step) of a join: 0.05 m/s + 1 %, so a join adds under ~0.6 m/s2 of acceleration."""
    return 0.005 + 0.01 * speed


def motion(bank: TrajectoryBank, start: np.ndarray, length: int,
           heading: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Speeds (n, length) m/step and headings (n, length) radians of bank windows from starts (n, 2), turned
    so that the step before each start points along `heading` (n,)."""
    b, s = start[:, 0:1], start[:, 1:2] + np.arange(length)[None, :]
    rot = heading - bank.heading[start[:, 0], start[:, 1] - 1]
    return bank.speed[b, s], bank.heading[b, s] + rot[:, None]


def splice(bank: TrajectoryBank, u_first: np.ndarray, u_next: np.ndarray, length: int, piece: int,
           first: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Motion of `length` steps per row from pieces of `piece` steps: the first at a uniform bank start
    (u_first (n,)) or at the given starts `first` (n, 2; first_starts), each next one (u_next (n, P-1)) at a
    start that matches the speed and the 1 s turn where the last one ended (`pick`).
    Returns speeds (n, length) m/step, headings (n, length) radians and the bank step each step was taken from
    (n, length) int64 (trajectory * L + step: what tells whether two samples share motion)."""
    n_pieces = -(-length // piece)
    n = len(u_first)
    start = (bank.starts[np.minimum((u_first * len(bank.starts)).astype(np.int64), len(bank.starts) - 1)]
             if first is None else first)
    speed = np.empty((n, n_pieces * piece))
    heading = np.empty((n, n_pieces * piece))
    ids = np.empty((n, n_pieces * piece), np.int64)
    h = bank.heading[start[:, 0], start[:, 1] - 1]
    for p in range(n_pieces):
        e = (p + 1) * piece
        speed[:, e - piece : e], heading[:, e - piece : e] = motion(bank, start, piece, h)
        ids[:, e - piece : e] = (start[:, :1] * bank.speed.shape[1] + start[:, 1:]) + np.arange(piece)
        if p + 1 < n_pieces:
            v, h = speed[:, e - 1], heading[:, e - 1]
            start = pick(bank, v, wrap(h - heading[:, e - 1 - TURN_STEPS]), u_next[:, p], join_tol(v))
    return speed[:, :length], heading[:, :length], ids[:, :length]


def positions(speed: np.ndarray, heading: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Points (n, L+1, 2) metres of motions speed, heading (n, L) from start points at (n, 2)."""
    out = np.empty((len(speed), speed.shape[1] + 1, 2))
    out[:, 0] = at
    out[:, 1:, 0], out[:, 1:, 1] = speed * np.cos(heading), speed * np.sin(heading)
    return np.cumsum(out, axis=1, out=out)


def unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, 1e-12)


def cut(bank: TrajectoryBank, b: np.ndarray, s: np.ndarray, length: int, at: np.ndarray,
        heading: np.ndarray, steps: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Windows of `length` steps from bank starts (b, s) (n,), moved rigidly so that the start lies at `at`
    (n, 2) and the step before it points along `heading` (n,).
    Returns points (n, length+1, 2) (only the window's `steps` (k,) 0..length where given: (n, k, 2), the
    same values) and the outward unit directions (n, 2) at the start and at the end."""
    e = s + length
    row = b * bank.xy.shape[1] + s
    steps = np.arange(length + 1) if steps is None else np.asarray(steps)
    xy = bank.xy.reshape(-1, 2).view(np.complex128)[:, 0]  # points as x + iy: a rotation is one product
    first = np.take(xy, row)  # (n,) complex
    seg = np.take(xy, row[:, None] + steps[None, :])  # (n, k) complex
    out_start = first - bank.xy[b, np.minimum(bank.ahead[b, s], e)].view(np.complex128)[:, 0]
    out_end = xy[row + length] - bank.xy[b, np.maximum(bank.back[b, e], s)].view(np.complex128)[:, 0]
    turn = heading - bank.heading[b, s - 1]
    spin = np.cos(turn) + 1j * np.sin(turn)  # (n,)
    seg = seg * spin[:, None] + (np.ascontiguousarray(at).view(np.complex128)[:, 0] - first * spin)[:, None]
    out_start, out_end = out_start * spin, out_end * spin
    seg = seg.view(np.float64).reshape(len(seg), len(steps), 2)
    return seg, unit(out_start.view(np.float64).reshape(-1, 2)), unit(out_end.view(np.float64).reshape(-1, 2))
