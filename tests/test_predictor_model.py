"""The model's shapes, integration of offsets, determinism, ablation switch and the FLOP count."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from predictor.metrics import LinearRegressor, constant_velocity, slope_weights
from predictor.model import (
    ModelConfig,
    Predictor,
    base_path,
    count_flops,
    fit_anchors,
    fit_linear_prior,
    fit_mlp_prior,
)

SMALL = ModelConfig(width=32, crop=32, crop_shift=16, cnn_channels=(4, 8, 8, 8), prior="velocity",
                    anchors=True)


def inputs(b: int, cfg: ModelConfig, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    past = torch.randn(b, cfg.past_len, 2, generator=g).cumsum(1)
    crops = torch.randint(0, 3, (b, 3, cfg.crop, cfg.crop), generator=g, dtype=torch.uint8)
    return past, crops


@pytest.mark.parametrize("attention", [True, False])
def test_output_shape_and_distinct_futures(attention):
    cfg = ModelConfig(**{**SMALL.to_dict(), "attention": attention})
    torch.manual_seed(0)
    model = Predictor(cfg).eval()
    out = model(*inputs(4, cfg))
    assert out.shape == (4, 5, 40, 2) and out.dtype == torch.float32
    assert torch.isfinite(out).all()
    assert (out[:, 0] - out[:, 1]).abs().max() > 1e-6  # the K controller steps give different futures


def test_positions_are_integrated_offsets():
    torch.manual_seed(0)
    model = Predictor(ModelConfig(**{**SMALL.to_dict(), "velocity_prior": False})).eval()
    with torch.no_grad():  # the output layer emits the constant offset (0.5, 1.0) m per step
        model.out.weight.zero_()
        model.out.bias.copy_(torch.tensor([0.5, 1.0]))
    pos = model(*inputs(2, SMALL))
    t = torch.arange(1, 41, dtype=torch.float32)[:, None]
    torch.testing.assert_close(pos[1, 3], t * torch.tensor([0.5, 1.0]))


def test_velocity_prior_starts_at_constant_velocity():
    torch.manual_seed(0)
    model = Predictor(SMALL).eval()
    with torch.no_grad():  # residual offsets zero: the prediction is the constant-velocity extrapolation
        model.out.weight.zero_()
        model.out.bias.zero_()
    past, crops = inputs(3, SMALL)
    past = past - past[:, -1:]  # canonical frame: the present at the origin
    cv = torch.from_numpy(constant_velocity(past.numpy()))  # (3, 1, 40, 2)
    torch.testing.assert_close(model(past, crops), cv.expand(3, 5, 40, 2))


def test_deleted_velocity_points_loads_at_two_only():
    """velocity_points (deleted): checkpoints that hold 2, the one value the code runs, load; others are
    refused."""
    assert slope_weights(2).tolist() == [-1.0, 1.0]
    d = SMALL.to_dict()
    assert ModelConfig.from_dict({**d, "velocity_points": 2}) == SMALL
    with pytest.raises(ValueError, match="velocity_points"):
        ModelConfig.from_dict({**d, "velocity_points": 3})
    older = {k: v for k, v in d.items() if k not in ("prior", "anchors")}
    assert ModelConfig.from_dict(older).prior == "velocity"


def test_anchors_offset_each_future_and_are_fitted_around_the_baseline():
    torch.manual_seed(0)
    model = Predictor(SMALL).eval()
    with torch.no_grad():
        model.out.weight.zero_()
        model.out.bias.zero_()
    past, crops = inputs(3, SMALL)
    past = past - past[:, -1:]
    cv = torch.from_numpy(constant_velocity(past.numpy()))  # (3, 1, 40, 2)
    # four kinds of future around constant velocity (slower, faster, left, right) and zeroed windows
    rng = np.random.default_rng(0)
    p = rng.normal(size=(400, 20, 2)).cumsum(1).astype(np.float32)
    p -= p[:, -1:]
    t = np.arange(1, 41, dtype=np.float32)[None, :, None]
    kinds = np.array([[-0.2, 0], [0.2, 0], [0, -0.3], [0, 0.3], [0, 0]], np.float32)  # per step, m
    f = base_path(p, 40, True) + kinds[np.arange(400) % 5][:, None] * t + rng.normal(0, 0.05, (400, 40, 2))
    p[::7], f[::7] = 0, 0  # MANTRA's zeroed windows: left out of the fit
    anchors = fit_anchors(p, f.astype(np.float32), SMALL)
    assert anchors.shape == (5, 40, 2)
    np.testing.assert_allclose(np.sort(anchors[:, -1, 0]), np.sort(kinds[:, 0] * 40), atol=0.5)
    assert np.array_equal(anchors, fit_anchors(p, f.astype(np.float32), SMALL))  # same seed, same anchors
    with torch.no_grad():
        model.anchors.copy_(torch.from_numpy(anchors))
    torch.testing.assert_close(model(past, crops), cv + model.anchors)  # future k = baseline + anchor k
    off = Predictor(ModelConfig(**{**SMALL.to_dict(), "anchors": False})).eval()
    off.load_state_dict(model.state_dict())
    torch.testing.assert_close(off(past, crops), cv.expand(3, 5, 40, 2))


def test_eval_is_deterministic_and_dropout_only_in_training():
    torch.manual_seed(0)
    model = Predictor(SMALL)
    x = inputs(3, SMALL)
    model.eval()
    a, b = model(*x), model(*x)
    assert torch.equal(a, b)
    model.train()
    torch.manual_seed(1)
    c = model(*x)
    torch.manual_seed(2)
    d = model(*x)
    assert not torch.equal(c, d)  # locked dropout between decoder layers draws new masks


def test_same_seed_same_weights():
    torch.manual_seed(5)
    a = Predictor(SMALL).state_dict()
    torch.manual_seed(5)
    b = Predictor(SMALL).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_every_parameter_gets_a_gradient():
    torch.manual_seed(0)
    model = Predictor(SMALL)
    model(*inputs(2, SMALL)).square().mean().backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or p.grad.abs().sum() == 0]
    assert missing == []


def test_map_changes_the_prediction():
    torch.manual_seed(0)
    model = Predictor(SMALL).eval()
    past, crops = inputs(1, SMALL)
    other = torch.zeros_like(crops)
    assert not torch.allclose(model(past, crops), model(past, other))


def test_config_round_trip_and_unknown_keys():
    d = ModelConfig(width=64).to_dict()
    assert ModelConfig.from_dict(d) == ModelConfig(width=64)
    with pytest.raises(ValueError, match="unknown"):
        ModelConfig.from_dict({**d, "heads": 4})


def test_paper_model_size_and_flops():
    cfg = ModelConfig()
    assert cfg.width == 256 and cfg.k == 5 and cfg.decoder_layers == 3 and cfg.dropout == 0.2
    n = sum(p.numel() for p in Predictor(cfg).parameters())
    assert 2e6 < n < 5e6
    # the decoder dominates: 5 futures × 40 steps × 3 GRU layers
    dec = 5 * 40 * 3 * 2 * 3 * 2 * 256 * 256
    assert dec < count_flops(cfg) < 1.3 * dec


def test_mirrored_anchors_are_left_right_symmetric():
    """Futures that only ever turn right: as-is anchors have no left turn, mirrored ones turn both ways, each
    anchor's mirror image among them (the distribution `--mirror` trains on)."""
    rng = np.random.default_rng(0)
    p = np.zeros((600, 20, 2), np.float32)
    p[:, :, 1] = np.arange(-19, 1, dtype=np.float32)  # 10 m/s straight ahead, the present at the origin
    t = np.arange(1, 41, dtype=np.float32)[None, :, None]
    # per step, m: right only
    kinds = np.array([[0, -0.2], [0, 0], [0, 0.2], [0.3, 0], [0.3, -0.1]], np.float32)
    f = base_path(p, 40, True) + kinds[np.arange(600) % 5][:, None] * t + rng.normal(0, 0.05, (600, 40, 2))
    f = f.astype(np.float32)
    as_is = fit_anchors(p, f, SMALL)
    assert as_is[:, -1, 0].min() > -1.0  # no anchor turns left
    both = fit_anchors(p, f, SMALL, mirror=True)
    ends = both[:, -1]  # (5, 2)
    assert ends[:, 0].min() < -5 < 5 < ends[:, 0].max()
    mirrored = ends * np.array([-1, 1], np.float32)
    # each anchor's mirror is one too
    assert np.abs(mirrored[:, None] - ends[None]).sum(-1).min(1).max() < 0.5


def _turning_windows(n: int = 600, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Pasts (n, 20, 2) at 2-12 m/s with noisy last steps, futures (n, 40, 2) that keep the mean velocity and
    drift right by a quarter of it: a law no last-step extrapolation gets, an affine map of the past does."""
    rng = np.random.default_rng(seed)
    v = np.stack([rng.normal(0, 0.1, n), rng.uniform(0.2, 1.2, n)], 1).astype(np.float32)  # m per step
    tp = np.arange(-19, 1, dtype=np.float32)[None, :, None]
    past = tp * v[:, None] + rng.normal(0, 0.05, (n, 20, 2)).astype(np.float32)
    past -= past[:, -1:]
    tf = np.arange(1, 41, dtype=np.float32)[None, :, None]
    fut = tf * (v + np.stack([0.25 * v[:, 1], np.zeros(n)], 1).astype(np.float32))[:, None]
    return past, fut.astype(np.float32)


def test_linear_prior_is_the_least_squares_map_mirrored_and_what_an_untrained_model_predicts():
    """--prior linear: the base path is the least-squares affine map of the past (fitted on the samples and
    their mirror images, so a mirrored past gets the mirrored prior), closer to these futures than the last
    step; with zero residuals and no anchors the model predicts it for every K, and the anchors are fitted
    around it."""
    past, fut = _turning_windows()
    w = fit_linear_prior(past, fut, mirror=False)
    assert w.shape == (41, 80)
    np.testing.assert_allclose(w, LinearRegressor().fit(past, fut).weights, rtol=1e-4, atol=1e-5)
    wm = fit_linear_prior(past, fut, mirror=True)
    m = np.array([-1, 1], np.float32)
    np.testing.assert_allclose(base_path(past * m, 40, True, linear=wm),
                               base_path(past, 40, True, linear=wm) * m, atol=1e-3)
    lin_err = np.linalg.norm(base_path(past, 40, True, linear=w) - fut, axis=-1)[:, -1].mean()
    cv_err = np.linalg.norm(base_path(past, 40, True) - fut, axis=-1)[:, -1].mean()
    assert lin_err < 0.5 * cv_err
    cfg = ModelConfig(**{**SMALL.to_dict(), "prior": "linear", "anchors": False})
    torch.manual_seed(0)
    model = Predictor(cfg).eval()
    assert torch.count_nonzero(model.linear) == 0  # set by training, not by the constructor
    with torch.no_grad():
        model.out.weight.zero_()
        model.out.bias.zero_()
        model.linear.copy_(torch.from_numpy(w))
    out = model(torch.from_numpy(past[:4]), inputs(4, cfg)[1])
    want = torch.from_numpy(base_path(past[:4], 40, True, linear=w))[:, None].expand(4, 5, 40, 2)
    torch.testing.assert_close(out, want, atol=1e-4, rtol=1e-5)
    anchors = fit_anchors(past, fut, cfg, linear=w)
    assert np.abs(anchors).max() < 0.5  # the prior explains these futures: the anchors sit on it
    assert np.abs(fit_anchors(past, fut, cfg)).max() > 2.0  # around constant velocity they do not
    assert "linear" not in Predictor(SMALL).state_dict()  # checkpoints without the prior load as they did


def test_mlp_prior_is_the_fitted_past_only_mlp_frozen_and_what_an_untrained_model_predicts():
    """--prior mlp: the model's K futures start as the past-only MLP's, fitted (best-of-K) on the samples and
    their mirror images, then frozen; it has no anchors; a bad prior name is refused."""
    past, fut = _turning_windows(400)
    cfg = ModelConfig(**{**SMALL.to_dict(), "prior": "mlp", "anchors": False})
    torch.manual_seed(0)
    model = Predictor(cfg).eval()
    before = np.linalg.norm(model.mlp.predict(past)[:, :, -1] - fut[:, None, -1], axis=-1).min(1).mean()
    fit_mlp_prior(model, past, fut, seed=0)
    assert not any(p.requires_grad for p in model.mlp.parameters())
    assert all(p.requires_grad for n, p in model.named_parameters() if not n.startswith("mlp."))
    pred = model.mlp.predict(past)  # (N, K, 40, 2)
    after = np.linalg.norm(pred[:, :, -1] - fut[:, None, -1], axis=-1).min(1).mean()
    assert after < 0.5 * before
    with torch.no_grad():
        model.out.weight.zero_()
        model.out.bias.zero_()
    out = model(torch.from_numpy(past[:4]), inputs(4, cfg)[1])
    torch.testing.assert_close(out, torch.from_numpy(pred[:4]), atol=1e-4, rtol=1e-5)
    with pytest.raises(ValueError, match="without anchors"):
        Predictor(ModelConfig(**{**SMALL.to_dict(), "prior": "mlp"}))
    with pytest.raises(ValueError, match="prior must be one of"):
        Predictor(ModelConfig(**{**SMALL.to_dict(), "prior": "kalman"}))
