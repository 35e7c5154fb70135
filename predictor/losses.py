"""Training losses over K predictions and up to 5 padded ground-truth futures.

Shapes: pred (B, K, T, 2) and futures (B, F, T, 2) in metres, mask (B, F) bool (True = a real future; every
sample has at least one). The cost of a prediction/future pair is the mean over the T steps of the squared
Euclidean distance (m², the paper's).

Weighting of the trained terms: `pair` (the paper; our default) averages over every trained (prediction,
future) pair of the batch, so a sample with more futures (or more matched predictions) weighs more; `sample`
averages within each sample first, then over the samples, so every sample weighs the same whatever its
number of futures (with `leftover="none"`, a synthetic sample with 1.9 futures would otherwise count 1.9
times a one-future KITTI sample).
"""

from __future__ import annotations

import functools
from enum import Enum

import torch


class Loss(str, Enum):
    multimodality = "multimodality"
    variety = "variety"
    mse = "mse"


WEIGHTS = ("pair", "sample")


def reduce_terms(cost: torch.Tensor, weight: torch.Tensor, weighting: str = "pair") -> torch.Tensor:
    """Weighted mean of the loss terms cost (B, ...) with 0/1 weights of the same shape (every sample has at
    least one term): over all terms (`pair`) or per sample, then over samples (`sample`). Scalar, the cost's
    unit."""
    if weighting == "pair":
        return (cost * weight).sum() / weight.sum()
    return ((cost * weight).flatten(1).sum(1) / weight.flatten(1).sum(1)).mean()


def pair_costs(pred: torch.Tensor, futures: torch.Tensor) -> torch.Tensor:
    """Cost of every prediction/future pair, (B, K, F): the mean over the steps of the squared distance
    (m²)."""
    diff = pred.unsqueeze(2) - futures.unsqueeze(1)  # (B, K, F, T, 2)
    return diff.square().sum(-1).mean(-1)


def greedy_assignment(costs: torch.Tensor, mask: torch.Tensor, leftover: str = "nearest") -> torch.Tensor:
    """The paper's matching: future index for each prediction, (B, K) long.

    Repeatedly take the cheapest remaining (prediction, future) pair and remove both, until predictions or
    real futures run out. Predictions left over (K > number of futures) go to their closest future
    (`leftover="nearest"`, the paper) or get -1 (`"none"`: they are not trained on this sample).
    Vectorised over the batch: at most min(K, F) rounds, each an argmin over (K·F) per sample.
    """
    b, k, f = costs.shape
    inf = torch.tensor(float("inf"), dtype=costs.dtype, device=costs.device)
    c = torch.where(mask.unsqueeze(1), costs.detach(), inf)  # (B, K, F), padded futures never chosen
    nearest = c.argmin(dim=2)  # (B, K), the fallback for left-over predictions
    assign = torch.full((b, k), -1, dtype=torch.long, device=costs.device)
    rows = torch.arange(b, device=costs.device)
    n_rounds = min(k, f)
    n_real = mask.sum(1)  # (B,)
    for r in range(n_rounds):
        active = n_real > r  # samples that still have an unmatched real future
        flat = c.reshape(b, k * f).argmin(dim=1)  # (B,)
        pi, fi = flat // f, flat % f
        assign[rows[active], pi[active]] = fi[active]
        c[rows[active], pi[active], :] = inf  # remove the prediction
        c[rows[active], :, fi[active]] = inf  # remove the future
    if leftover == "none":
        return assign
    return torch.where(assign >= 0, assign, nearest)


def multimodality_loss(pred: torch.Tensor, futures: torch.Tensor, mask: torch.Tensor,
                       leftover: str = "nearest", weighting: str = "pair") -> torch.Tensor:
    """Mean cost of the predictions against the futures the greedy matching gives them (scalar, m²).

    leftover "nearest" (the paper): every prediction is trained, the left-over ones towards their closest
    future, so with one ground truth all K collapse onto it. "none" (ours): only matched predictions are
    trained, so with one ground truth this is the Variety loss and the other K - 1 keep their own modes."""
    costs = pair_costs(pred, futures)  # (B, K, F)
    assign = greedy_assignment(costs, mask, leftover)  # (B, K), -1 = not trained
    matched = (assign >= 0).to(costs.dtype)
    picked = costs.gather(2, assign.clamp(min=0).unsqueeze(2)).squeeze(2)  # (B, K)
    return reduce_terms(picked, matched, weighting)


def variety_loss(pred: torch.Tensor, futures: torch.Tensor, mask: torch.Tensor,
                 weighting: str = "pair") -> torch.Tensor:
    """Best of K: for every real future the cost of its closest prediction, averaged (scalar, m²)."""
    best = pair_costs(pred, futures).min(dim=1).values  # (B, F)
    return reduce_terms(best, mask.to(best.dtype), weighting)


def mse_loss(pred: torch.Tensor, futures: torch.Tensor, mask: torch.Tensor,
             weighting: str = "pair") -> torch.Tensor:
    """Every prediction against every real future (no multimodality: all K collapse to the mean)."""
    costs = pair_costs(pred, futures)  # (B, K, F)
    return reduce_terms(costs, mask.unsqueeze(1).to(costs.dtype).expand_as(costs), weighting)


LOSSES = {Loss.multimodality: multimodality_loss, Loss.variety: variety_loss, Loss.mse: mse_loss}
LEFTOVER = ("nearest", "none")


def loss_fn(name: str | Loss, leftover: str = "nearest", weighting: str = "pair"):
    """The loss function called `name` (multimodality, variety or mse); `leftover` applies to multimodality,
    `weighting` (pair or sample) to all three."""
    if leftover not in LEFTOVER:
        raise ValueError(f"leftover must be one of {LEFTOVER}, got {leftover!r}")
    if weighting not in WEIGHTS:
        raise ValueError(f"weighting must be one of {WEIGHTS}, got {weighting!r}")
    fn = LOSSES[Loss(name)]
    kw = {"weighting": weighting} if weighting != "pair" else {}
    if fn is multimodality_loss and leftover != "nearest":
        kw["leftover"] = leftover
    return functools.partial(fn, **kw) if kw else fn
