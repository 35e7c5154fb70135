"""The paper's Table 2 baselines beyond constant velocity and least squares (`predictor.metrics`): a Kalman
filter with a constant-velocity motion model and an MLP from the past to K futures.

Both work on trajectories only, in the canonical frame, metres, 10 Hz: past (N, 20, 2) -> predictions
(N, K, 40, 2). `fit_baseline(name, past, future)` fits one on the train split (past (N, 20, 2), first future
(N, 40, 2)) and `predict` gives the test predictions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from predictor.errors import PredictorError
from predictor.metrics import LinearRegressor, best_of_k_errors, constant_velocity

BASELINES = ("cv", "linear", "kalman", "mlp", "mlp1")  # mlp: K futures (best of K); mlp1: one future (MSE)
NAMES = {"cv": "constant velocity", "linear": "linear", "kalman": "Kalman", "mlp": "MLP", "mlp1": "MLP (K=1)"}


@dataclass
class KalmanFilter:
    """Constant-velocity Kalman filter over the 20 past points, then its mean extrapolated 40 steps.

    State (x, y, vx, vy), metres and metres per 0.1 s step; process noise: white acceleration of variance
    `q` (m² per step⁴) on each axis; measurement noise `r` (m²) on each coordinate; the first point
    initialises the position (variance r), the velocity starts at 0 with variance `p_v`. The gains depend
    on (q, r, p_v) alone, not on the data, so they are computed once and the filter runs vectorised over N.
    `fit` picks (q, r) on a log grid by the lowest mean error over the 40 future steps (ADE@4s) on train.
    """

    q: float = 1e-3
    r: float = 1e-2
    p_v: float = 1.0
    fitted: dict = field(default_factory=dict)  # the grid search: {"q": ..., "r": ..., "train_ade_4s": ...}

    def gains(self, steps: int) -> np.ndarray:
        """Kalman gains (steps - 1, 4, 2) of the updates after the first point."""
        f = np.array([[1, 0, 1, 0], [0, 1, 0, 1], [0, 0, 1, 0], [0, 0, 0, 1]], np.float64)
        g = np.array([[0.5, 0], [0, 0.5], [1, 0], [0, 1]], np.float64)
        h = np.eye(2, 4)
        q, r = self.q * g @ g.T, self.r * np.eye(2)
        p = np.diag([self.r, self.r, self.p_v, self.p_v])
        out = []
        for _ in range(steps - 1):
            p = f @ p @ f.T + q
            k = p @ h.T @ np.linalg.inv(h @ p @ h.T + r)  # (4, 2)
            p = (np.eye(4) - k @ h) @ p
            out.append(k)
        return np.stack(out)

    def filter(self, past: np.ndarray) -> np.ndarray:
        """Filtered state at the present: past (N, P, 2) -> (N, 4)."""
        past = np.asarray(past, np.float64)
        s = np.concatenate([past[:, 0], np.zeros_like(past[:, 0])], axis=1)  # (N, 4)
        for t, k in enumerate(self.gains(past.shape[1]), start=1):
            s = np.concatenate([s[:, :2] + s[:, 2:], s[:, 2:]], axis=1)  # predict
            s = s + (past[:, t] - s[:, :2]) @ k.T  # update with point t
        return s

    def predict(self, past: np.ndarray, steps: int = 40) -> np.ndarray:
        """past (N, P, 2) -> (N, 1, steps, 2): the filtered position moved on at the filtered velocity."""
        s = self.filter(past)
        t = np.arange(1, steps + 1, dtype=np.float64)[None, :, None]
        return (s[:, None, :2] + s[:, None, 2:] * t)[:, None].astype(np.float32)

    def fit(self, past: np.ndarray, future: np.ndarray) -> KalmanFilter:
        """Choose q and r on train: past (N, P, 2), future (N, T, 2), metres."""
        best = (math.inf, self.q, self.r)
        for q in np.logspace(-6, 0, 13):
            for r in np.logspace(-4, 0, 9):
                self.q, self.r = float(q), float(r)
                err = float(best_of_k_errors(self.predict(past, future.shape[1]), future).mean())
                best = min(best, (err, self.q, self.r))
        _, self.q, self.r = best
        self.fitted = {"q": self.q, "r": self.r, "train_ade_4s": best[0]}
        return self


class MLPBaseline(nn.Module):
    """MLP: the 40 past coordinates (/ 10 m) -> K futures (K, 40, 2), two hidden ReLU layers of `hidden`.
    Trained with the best-of-K loss on the first ground truth (mean squared distance of the closest of the
    K predictions), so the K outputs spread over the futures the past allows."""

    def __init__(self, past_len: int = 20, future_len: int = 40, k: int = 5, hidden: int = 256):
        super().__init__()
        self.k, self.future_len = k, future_len
        self.net = nn.Sequential(nn.Linear(2 * past_len, hidden), nn.ReLU(), nn.Linear(hidden, hidden),
                                 nn.ReLU(), nn.Linear(hidden, k * future_len * 2))

    def forward(self, past: torch.Tensor) -> torch.Tensor:
        """past (B, P, 2) metres -> (B, K, T, 2) metres."""
        return 10.0 * self.net(past.flatten(1) / 10.0).reshape(len(past), self.k, self.future_len, 2)

    def fit(self, past: np.ndarray, future: np.ndarray, epochs: int = 20, batch_size: int = 256,
            lr: float = 1e-3, seed: int = 0) -> MLPBaseline:
        """Adam on train: past (N, P, 2), future (N, T, 2), metres; seeded (weights and batch order)."""
        torch.manual_seed(seed)
        for m in self.net:  # initialised from the seed, not from whatever torch drew before
            if isinstance(m, nn.Linear):
                m.reset_parameters()
        x = torch.from_numpy(np.asarray(past, np.float32))
        y = torch.from_numpy(np.asarray(future, np.float32))
        opt = torch.optim.Adam(self.parameters(), lr=lr)
        g = torch.Generator().manual_seed(seed)
        self.train()
        for _ in range(epochs):
            for idx in torch.randperm(len(x), generator=g).split(batch_size):
                pred = self(x[idx])  # (B, K, T, 2)
                loss = (pred - y[idx, None]).square().sum(-1).mean(-1).min(1).values.mean()
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
        self.eval()
        return self

    @torch.inference_mode()
    def predict(self, past: np.ndarray) -> np.ndarray:
        """past (N, P, 2) -> (N, K, T, 2) float32, metres."""
        return self(torch.from_numpy(np.asarray(past, np.float32))).numpy()


def fit_baseline(name: str, past: np.ndarray | None = None, future: np.ndarray | None = None, k: int = 5,
                 seed: int = 0):
    """The baseline `name` (cv, linear, kalman, mlp with k futures, mlp1 with one) fitted on train past
    (N, 20, 2) / future (N, 40, 2); cv needs no training data. Returns an object with
    `predict(past) -> (N, K', 40, 2)`."""
    if name not in BASELINES:
        raise PredictorError(f"--baseline must be one of {', '.join(BASELINES)}, got {name!r}")
    if name == "cv":
        return _ConstantVelocity()
    if past is None or future is None:
        raise PredictorError(f"--baseline {name} needs --train-shards (the split it is fitted on)")
    if name == "linear":
        return LinearRegressor().fit(past, future)
    if name == "kalman":
        return KalmanFilter().fit(past, future)
    heads = 1 if name == "mlp1" else k
    return MLPBaseline(past.shape[1], future.shape[1], heads).fit(past, future, seed=seed)


class _ConstantVelocity:
    def predict(self, past: np.ndarray) -> np.ndarray:
        return constant_velocity(past)
