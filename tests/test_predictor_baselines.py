"""The Kalman filter and MLP baselines on trajectories whose answer is known."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from predictor.baselines import KalmanFilter, MLPBaseline, fit_baseline
from predictor.errors import PredictorError
from predictor.metrics import constant_velocity, evaluate_arrays


def noisy_lines(n: int, noise: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """n constant-speed tracks along +y (0.3-1.5 m per step) with Gaussian position noise, past and future."""
    rng = np.random.default_rng(seed)
    v = rng.uniform(0.3, 1.5, (n, 1, 1))
    t = np.arange(-19, 41)[None, :, None]
    xy = np.concatenate([np.zeros((n, 60, 1)), v * t], axis=2) + rng.normal(0, noise, (n, 60, 2))
    return xy[:, :20].astype(np.float32), xy[:, 20:].astype(np.float32)


def test_kalman_without_noise_is_constant_velocity_and_filters_noise():
    past, fut = noisy_lines(50, 0.0)
    kf = KalmanFilter(q=1e-3, r=1e-2)
    np.testing.assert_allclose(kf.predict(past), constant_velocity(past), atol=1e-3)  # exact lines: the same
    past, fut = noisy_lines(400, 0.1)
    fitted = KalmanFilter().fit(past, fut)
    assert fitted.fitted["q"] < 1e-3  # the tracks do not accelerate: little process noise is chosen
    kalman, cv = evaluate_arrays(fitted.predict(past), fut), evaluate_arrays(constant_velocity(past), fut)
    assert kalman["fde_4s"] < cv["fde_4s"] / 5  # averaging the noisy past beats the last step by far
    assert kalman["fde_4s"] < 0.5


@pytest.fixture()
def one_thread():
    """One torch thread: immune to other processes on the cores (OpenMP spin-waits)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_mlp_learns_k_futures_and_is_seeded(one_thread):
    past, fut = noisy_lines(200, 0.02, seed=1)
    a = MLPBaseline(k=3, hidden=32).fit(past, fut, epochs=20, batch_size=32, seed=4)
    b = MLPBaseline(k=3, hidden=32).fit(past, fut, epochs=20, batch_size=32, seed=4)
    pred = a.predict(past[:10])
    assert pred.shape == (10, 3, 40, 2) and pred.dtype == np.float32
    np.testing.assert_array_equal(pred, b.predict(past[:10]))  # same seed, same model
    untrained = evaluate_arrays(MLPBaseline(k=3, hidden=32).predict(past), fut)["fde_4s"]
    assert evaluate_arrays(a.predict(past), fut)["fde_4s"] < untrained / 5


def test_fit_baseline_names_and_needs():
    past, fut = noisy_lines(20, 0.0)
    assert fit_baseline("cv").predict(past).shape == (20, 1, 40, 2)
    assert fit_baseline("linear", past, fut).predict(past).shape == (20, 1, 40, 2)
    with pytest.raises(PredictorError, match="--train-shards"):
        fit_baseline("kalman")
    with pytest.raises(PredictorError, match="--baseline"):
        fit_baseline("lstm", past, fut)
