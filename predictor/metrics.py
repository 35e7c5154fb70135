"""MANTRA's evaluation protocol and the two baselines, in numpy (no torch needed).

Per sample, of the K predictions the one with the lowest mean Euclidean error over all 40 steps against the
first ground-truth future is chosen; for it, FDE at 1/2/3/4 s is the error at steps 10/20/30/40 and ADE at
1/2/3/4 s the mean error over the first 10/20/30/40 steps. Metres, averaged over the samples.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

HORIZONS = (10, 20, 30, 40)  # steps at 10 Hz: 1, 2, 3, 4 s


def best_of_k_errors(pred: np.ndarray, future: np.ndarray) -> np.ndarray:
    """Per-step Euclidean errors of the best prediction: pred (N, K, T, 2), future (N, T, 2) -> (N, T), m."""
    err = np.linalg.norm(pred - future[:, None], axis=-1)  # (N, K, T)
    best = err.mean(axis=2).argmin(axis=1)  # (N,)
    return err[np.arange(len(err)), best]


@dataclass
class MetricAccumulator:
    """Sums ADE/FDE over batches; `result()` gives the means in metres."""

    sums: np.ndarray = field(default_factory=lambda: np.zeros(2 * len(HORIZONS)))
    count: int = 0

    def add(self, pred: np.ndarray, future: np.ndarray) -> None:
        """pred (N, K, T, 2) metres, future (N, T, 2) metres (the first ground truth)."""
        err = best_of_k_errors(np.asarray(pred, np.float64), np.asarray(future, np.float64))  # (N, T)
        ade = [err[:, :h].mean(axis=1).sum() for h in HORIZONS]
        fde = [err[:, h - 1].sum() for h in HORIZONS]
        self.sums += np.array(ade + fde)
        self.count += len(err)

    def result(self) -> dict[str, float]:
        """{'ade_1s': …, …, 'fde_4s': …, 'n': samples}."""
        means = self.sums / max(self.count, 1)
        out = {f"ade_{i + 1}s": float(means[i]) for i in range(len(HORIZONS))}
        out |= {f"fde_{i + 1}s": float(means[len(HORIZONS) + i]) for i in range(len(HORIZONS))}
        out["n"] = self.count
        return out


def evaluate_arrays(pred: np.ndarray, future: np.ndarray) -> dict[str, float]:
    """ADE/FDE of pred (N, K, T, 2) against future (N, T, 2) in one call."""
    acc = MetricAccumulator()
    acc.add(pred, future)
    return acc.result()


def slope_weights(points: int) -> np.ndarray:
    """Weights (points,) that give the least-squares velocity (metres per step) of the last `points` past
    points as a weighted sum of them: s_i / sum(s^2), s the centred step indices. 2 points: (-1, 1), exactly
    the last step, past[-1] - past[-2]; more points average out the tracker's noise."""
    s = np.arange(points, dtype=np.float64) - (points - 1) / 2
    return s / (s ** 2).sum()


def constant_velocity(past: np.ndarray, steps: int = 40) -> np.ndarray:
    """Constant-velocity baseline: past (N, P, 2) -> (N, 1, steps, 2).

    The velocity is the last observed step, past[-1] - past[-2] (per 0.1 s), extrapolated from past[-1].
    """
    v = past[:, -1] - past[:, -2]  # (N, 2), metres per step
    t = np.arange(1, steps + 1, dtype=past.dtype)[None, :, None]
    return (past[:, -1:, :] + v[:, None, :] * t)[:, None]


@dataclass
class LinearRegressor:
    """Least-squares linear baseline: the 40 future points as an affine function of the 20 past points.

    Fitted in the canonical frame on the train split: W (2·P + 1, 2·T) minimises ‖[past, 1] W − future‖².
    """

    weights: np.ndarray | None = None  # (2·P + 1, 2·T)

    def fit(self, past: np.ndarray, future: np.ndarray) -> LinearRegressor:
        """past (N, P, 2), future (N, T, 2), metres."""
        x = np.concatenate([past.reshape(len(past), -1), np.ones((len(past), 1))], axis=1).astype(np.float64)
        y = future.reshape(len(future), -1).astype(np.float64)
        self.weights, *_ = np.linalg.lstsq(x, y, rcond=None)
        return self

    def predict(self, past: np.ndarray) -> np.ndarray:
        """past (N, P, 2) -> (N, 1, T, 2)."""
        if self.weights is None:
            raise RuntimeError("LinearRegressor.predict before fit")
        x = np.concatenate([past.reshape(len(past), -1), np.ones((len(past), 1))], axis=1)
        return (x @ self.weights).reshape(len(past), 1, -1, 2).astype(np.float32)


def format_table(rows: dict[str, dict[str, float]]) -> str:
    """The paper's Table 2 layout: one row per method, ADE 1–4 s then FDE 1–4 s, metres."""
    head = f"{'method':<34}" + "".join(f"{f'ADE {i}s':>8}" for i in range(1, 5))
    head += "".join(f"{f'FDE {i}s':>8}" for i in range(1, 5))
    lines = [head, "-" * len(head)]
    for name, m in rows.items():
        vals = [m[f"ade_{i}s"] for i in range(1, 5)] + [m[f"fde_{i}s"] for i in range(1, 5)]
        lines.append(f"{name:<34}" + "".join(f"{v:>8.2f}" for v in vals))
    return "\n".join(lines)


def format_markdown(rows: dict[str, dict[str, float]]) -> str:
    """The same table as GitHub markdown."""
    cols = [f"ADE {i}s" for i in range(1, 5)] + [f"FDE {i}s" for i in range(1, 5)]
    lines = ["| method | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for name, m in rows.items():
        vals = [m[f"ade_{i}s"] for i in range(1, 5)] + [m[f"fde_{i}s"] for i in range(1, 5)]
        lines.append(f"| {name} | " + " | ".join(f"{v:.2f}" for v in vals) + " |")
    return "\n".join(lines)
