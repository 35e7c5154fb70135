"""Speed regimes and the draw of a real window of about a vehicle's speed.

What the generator adds to the chain's motion and maps comes from real windows of the vehicle's own regime
(standing < STANDING <= slow < FAST <= fast, mean step length over the window): tracker noise
(chain.TrackerNoise) and map statistics (mapfit.MapStats) both draw through `SpeedIndex`.
"""

from __future__ import annotations

import numpy as np

STANDING, FAST = 0.05, 0.5  # m/step (0.5 and 5 m/s): edges of the three regimes (fixed)
REGIMES = ("standing", "slow", "fast")


def mean_speed(paths: np.ndarray) -> np.ndarray:
    """(...) m/step: the mean step length of paths (..., T, 2) metres, the speed the regimes are of."""
    step = np.diff(paths, axis=-2)
    return np.hypot(step[..., 0], step[..., 1]).mean(axis=-1)


def regime(speed: np.ndarray) -> np.ndarray:
    """(...) int64: the regime (0 standing, 1 slow, 2 fast) of mean speeds `speed` (...) m/step."""
    return np.searchsorted([STANDING, FAST], speed, side="right")


class SpeedIndex:
    """Real windows of mean speeds `speed` (W,) m/step, sorted for `pick`."""

    def __init__(self, speed: np.ndarray) -> None:
        self.speed = np.asarray(speed)
        self.order = np.argsort(self.speed, kind="stable")  # (W,) windows by speed
        # (4,) rows of `order` where each regime starts, and W
        self.edges = np.searchsorted(self.speed[self.order], [-np.inf, STANDING, FAST, np.inf])

    def pick(self, speed: np.ndarray, u: np.ndarray, nearest: int) -> np.ndarray:
        """(n,) windows for vehicles of mean speeds `speed` (n,) m/step: of the windows of the same regime,
        one of the `nearest` of closest speed, chosen by uniforms u (n,); any regime's where that regime has
        no window. A standing vehicle takes any standing window: its smooth path is a point, whatever the
        chain's creep (the nearest ones would be the real windows that move least)."""
        k = regime(speed)
        lo, hi = self.edges[k], self.edges[k + 1]
        empty = lo == hi
        lo, hi = np.where(empty, 0, lo), np.where(empty, len(self.order), hi)
        m = np.where(k == 0, hi - lo, np.minimum(hi - lo, nearest))
        first = np.clip(np.searchsorted(self.speed[self.order], speed) - m // 2, lo, hi - m)
        return self.order[first + np.minimum((u * m).astype(np.int64), m - 1)]
