"""Losses on hand-made cases whose answer is known, and the vectorised matching against a per-sample loop."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from predictor.losses import (
    greedy_assignment,
    loss_fn,
    mse_loss,
    multimodality_loss,
    pair_costs,
    variety_loss,
)


def line(dx: float, dy: float, t: int = 40) -> torch.Tensor:
    """A straight trajectory of t steps with step (dx, dy): (t, 2)."""
    s = torch.arange(1, t + 1, dtype=torch.float32)[:, None]
    return s * torch.tensor([dx, dy])


def test_pair_costs_is_mean_squared_distance():
    pred = torch.zeros(1, 1, 40, 2)
    fut = torch.full((1, 1, 40, 2), 1.0)  # every point (1, 1) away: squared distance 2
    assert pair_costs(pred, fut).item() == pytest.approx(2.0)


def test_crossed_assignment():
    # prediction 0 follows future 1 and prediction 1 follows future 0: the matching must cross
    futures = torch.stack([line(0, 1), line(1, 1)])[None]  # (1, 2, 40, 2)
    pred = torch.stack([line(1, 1) + 0.1, line(0, 1) - 0.1])[None]  # (1, 2, 40, 2)
    mask = torch.tensor([[True, True]])
    assert greedy_assignment(pair_costs(pred, futures), mask).tolist() == [[1, 0]]
    # both pairs are off by (0.1, 0.1) at every step: cost 0.02 each
    assert multimodality_loss(pred, futures, mask).item() == pytest.approx(0.02, rel=1e-4)


def test_greedy_is_not_hungarian():
    # cheapest pair first (0,0)=1, then (1,1)=100 is forced; the optimal assignment would cross (2+3)
    costs = torch.tensor([[[1.0, 2.0], [3.0, 100.0]]])
    assert greedy_assignment(costs, torch.tensor([[True, True]])).tolist() == [[0, 1]]


def test_left_over_predictions_go_to_their_closest_future():
    # 3 predictions, 2 futures: after matching, prediction 2 (closest to future 0) joins future 0
    costs = torch.tensor([[[5.0, 1.0], [0.5, 9.0], [2.0, 4.0]]])
    assert greedy_assignment(costs, torch.tensor([[True, True]])).tolist() == [[1, 0, 0]]


def test_padded_futures_are_never_matched():
    # future 1 is padding (zeros) and would be a perfect match for prediction 0; it must be ignored
    futures = torch.stack([line(0, 1), torch.zeros(40, 2)])[None]
    pred = torch.stack([torch.zeros(40, 2), line(0, 1)])[None]
    mask = torch.tensor([[True, False]])
    assert greedy_assignment(pair_costs(pred, futures), mask).tolist() == [[0, 0]]
    expected = pair_costs(pred[:, :1], futures[:, :1]).item() / 2  # prediction 1 is exact
    assert multimodality_loss(pred, futures, mask).item() == pytest.approx(expected)
    assert variety_loss(pred, futures, mask).item() == pytest.approx(0.0)


def reference_assignment(costs: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The matching written as the paper states it, one sample at a time."""
    out = np.zeros(costs.shape[:2], dtype=int)
    for b in range(len(costs)):
        c = costs[b].copy()
        c[:, ~mask[b]] = np.inf
        preds, futs = set(range(c.shape[0])), set(np.flatnonzero(mask[b]))
        while preds and futs:
            sub = [(c[p, f], p, f) for p in preds for f in futs]
            _, p, f = min(sub)
            out[b, p] = f
            preds.remove(p)
            futs.remove(f)
        for p in preds:
            out[b, p] = int(np.argmin(c[p]))
    return out


def test_vectorised_matching_equals_per_sample_loop():
    rng = np.random.default_rng(0)
    costs = rng.random((200, 5, 5)).astype(np.float32)
    n = rng.integers(1, 6, size=200)
    mask = np.arange(5)[None] < n[:, None]
    got = greedy_assignment(torch.from_numpy(costs), torch.from_numpy(mask)).numpy()
    np.testing.assert_array_equal(got, reference_assignment(costs, mask))


def test_variety_is_best_of_k_per_future():
    futures = line(0, 1)[None, None]  # one future
    pred = torch.stack([line(0, 1) + 3.0, line(0, 1) + 1.0])[None]  # offsets (3,3) and (1,1)
    mask = torch.tensor([[True]])
    assert variety_loss(pred, futures, mask).item() == pytest.approx(2.0)  # best: (1,1) -> 2 m²
    assert mse_loss(pred, futures, mask).item() == pytest.approx((18.0 + 2.0) / 2)
    assert multimodality_loss(pred, futures, mask).item() == pytest.approx((18.0 + 2.0) / 2)


def test_gradients_reach_only_the_matched_pairs():
    futures = torch.stack([line(0, 1), line(1, 0)])[None]
    pred = torch.stack([line(0, 1) + 0.5, line(1, 0) + 0.5, line(5, 5)])[None].requires_grad_()
    mask = torch.tensor([[True, True]])
    variety_loss(pred, futures, mask).backward()
    assert pred.grad[0, 2].abs().sum() == 0  # the far prediction is no one's best
    assert pred.grad[0, :2].abs().sum() > 0


def test_loss_fn_by_name():
    assert loss_fn("variety") is variety_loss
    with pytest.raises(ValueError):
        loss_fn("huber")


def test_leftover_none_trains_only_matched_predictions():
    # one ground truth, three predictions: with leftover "none" only the closest one is trained, which is
    # the Variety loss; the paper's "nearest" pulls all three onto the ground truth
    futures = torch.zeros(2, 5, 40, 2)
    futures[:, 0] = line(0, 1)
    mask = torch.tensor([[True] + [False] * 4] * 2)
    pred = torch.stack([line(0, 1) + 0.5, line(1, 0), line(-1, 0)])[None].repeat(2, 1, 1, 1).requires_grad_()
    none = multimodality_loss(pred, futures, mask, leftover="none")
    assert none.item() == pytest.approx(variety_loss(pred, futures, mask).item())
    none.backward()
    assert pred.grad[:, 1:].abs().sum() == 0 and pred.grad[:, 0].abs().sum() > 0
    nearest = multimodality_loss(pred, futures, mask, leftover="nearest")
    assert nearest.item() > none.item()
    assert greedy_assignment(pair_costs(pred, futures), mask, "none").tolist() == [[0, -1, -1]] * 2


def test_leftover_is_checked():
    with pytest.raises(ValueError):
        loss_fn("multimodality", "all")
    assert loss_fn("multimodality") is multimodality_loss
    assert loss_fn("multimodality", "none").keywords == {"leftover": "none"}


def test_per_sample_weighting_gives_every_sample_the_same_weight():
    """Sample 0 has three futures all predicted 1 m off (cost 1 each), sample 1 one future 3 m off (cost 9).
    Over pairs: (3·1 + 9) / 4 = 3; per sample: (1 + 9) / 2 = 5, whatever the number of futures."""
    pred = torch.zeros(2, 5, 40, 2)
    fut = torch.zeros(2, 5, 40, 2)
    mask = torch.tensor([[True, True, True, False, False], [True, False, False, False, False]])
    pred[0, :3, :, 0] = torch.tensor([-10.0, 0.0, 10.0])[:, None]  # three well separated modes
    fut[0, :3, :, 0] = torch.tensor([-10.0, 0.0, 10.0])[:, None] + 1.0
    pred[1, :, :, 0] = 3.0 + 20.0 * torch.arange(5.0)[:, None]  # only the first is near the future
    for name, pair, sample in [("multimodality", 3.0, 5.0), ("variety", 3.0, 5.0)]:
        assert loss_fn(name, "none")(pred, fut, mask).item() == pytest.approx(pair)
        assert loss_fn(name, "none", "sample")(pred, fut, mask).item() == pytest.approx(sample)
    one = mask & (torch.arange(5) == 0)  # one future each: the two weightings agree
    m = loss_fn("multimodality", "none")
    by_sample = loss_fn("multimodality", "none", "sample")
    assert m(pred, fut, one).item() == pytest.approx(by_sample(pred, fut, one).item())
    mse_pair = loss_fn("mse")(pred, fut, mask)
    mse_sample = loss_fn("mse", weighting="sample")(pred, fut, mask)
    assert mse_pair.item() != pytest.approx(mse_sample.item())
    with pytest.raises(ValueError, match="weighting"):
        loss_fn("mse", weighting="future")
