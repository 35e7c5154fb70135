"""The fitted tracker-noise model (chain.tracker_noise, samples.tracker_noise): what is planted on a known
smooth path is what the fit recovers and what the generator lays back on a smooth synthetic path."""

import numpy as np
import pytest

from synthtraj.errors import ChainError
from synthtraj.generator.chain import (
    NOISE_BLOCKS,
    NOISE_SMOOTH,
    WINDOW,
    ChainConfig,
    MarkovChain,
    held_headings,
    tracker_noise,
)
from synthtraj.generator.regimes import FAST, STANDING
from synthtraj.generator.samples import tracker_noise as lay_noise
from synthtraj.geometry import PAST_LEN

SIGMA = {"slow": (0.03, 0.01), "fast": (0.08, 0.02)}  # planted (along, across) noise std, metres
SPEED = {"slow": 0.2, "fast": 1.2}  # m/step of the straight smooth paths
STILL_SHARE = 0.95  # planted: the standing tracker stays put on this share of steps, else jumps


def _moving(speed: float, sigma: tuple[float, float], n: int, rng) -> list[np.ndarray]:
    """Straight tracks of 200 points at `speed` m/step in random directions, with iid along/across noise."""
    out = []
    for _ in range(n):
        a = rng.uniform(-np.pi, np.pi)
        t, nrm = np.array([np.cos(a), np.sin(a)]), np.array([-np.sin(a), np.cos(a)])
        k = np.arange(200.0)[:, None]
        noise = rng.normal(0, sigma[0], (200, 1)) * t + rng.normal(0, sigma[1], (200, 1)) * nrm
        out.append(rng.uniform(-50, 50, 2) + speed * k * t + noise)
    return out


def _standing(n: int, rng) -> list[np.ndarray]:
    """Parked vehicles: exactly still on STILL_SHARE of the steps, a 0.3 m jump on the others."""
    out = []
    for _ in range(n):
        jumps = (rng.random((199, 1)) > STILL_SHARE) * rng.normal(0, 0.3, (199, 2))
        out.append(rng.uniform(-50, 50, 2) + np.concatenate([np.zeros((1, 2)), np.cumsum(jumps, axis=0)]))
    return out


@pytest.fixture(scope="module")
def toy():
    rng = np.random.default_rng(7)
    tracks = {"slow": _moving(SPEED["slow"], SIGMA["slow"], 30, rng),
              "fast": _moving(SPEED["fast"], SIGMA["fast"], 30, rng), "standing": _standing(30, rng)}
    return tracks, tracker_noise([t for group in tracks.values() for t in group]
                                 + [np.zeros((WINDOW - 1, 2))])


def test_fit_recovers_the_planted_noise_per_regime(toy):
    _, noise = toy
    assert len(noise.starts) == 90 * (200 - WINDOW + 1)  # the short track gives no window
    assert noise.window == NOISE_SMOOTH and noise.points.dtype == np.float32
    regime = np.searchsorted([STANDING, FAST], noise.speed, side="right")
    assert np.bincount(regime, minlength=3).tolist() == [30 * 141] * 3  # each track in its own regime
    for k, name in ((1, "slow"), (2, "fast")):
        w = np.flatnonzero(regime == k)
        res = noise.residuals(w)  # (n, 60, 2) along, across
        np.testing.assert_allclose(res.reshape(-1, 2).std(axis=0), SIGMA[name], rtol=0.08)
        assert abs(res[..., 0].mean()) < 0.1 * SIGMA[name][0]
        np.testing.assert_allclose(noise.speed[w], SPEED[name], rtol=0.02)
    still = noise.residuals(np.flatnonzero(regime == 0))  # whole windows about their mean point
    step = np.hypot(*np.diff(still, axis=1).transpose(2, 0, 1))
    assert abs((step < 1e-6).mean() - STILL_SHARE) < 0.015  # still steps and rare jumps, as planted
    np.testing.assert_allclose(still.mean(axis=1), 0, atol=1e-5)


def test_pick_stays_in_the_regime_and_near_the_speed(toy):
    _, noise = toy
    u = np.random.default_rng(0).random(300)
    for v in (0.0, 0.01, 0.1, 0.3, 0.9, 3.0):
        w = noise.pick(np.full(300, v), u)
        k = np.searchsorted([STANDING, FAST], [v], side="right")[0]
        assert (np.searchsorted([STANDING, FAST], noise.speed[w], side="right") == k).all(), v
        assert len(np.unique(w)) > (100 if v < STANDING else 16)  # standing: any standing window
    np.testing.assert_array_equal(noise.pick(np.full(300, 0.3), u), noise.pick(np.full(300, 0.3), u))


def _draws(n: int, rng) -> dict[str, np.ndarray]:
    """Stage 8's draws for n samples: (n, NOISE_BLOCKS) uniforms per field."""
    return {k: rng.random((n, NOISE_BLOCKS)) for k in ("window", "offset", "mirror")}


def _lay(noise, speed, n: int = 400, seed: int = 1) -> np.ndarray:
    """The generator's stage on n smooth straight paths at `speed` (scalar or (n,)) m/step heading +y:
    (n, 60, 2) canonical."""
    rng = np.random.default_rng(seed)
    path = np.zeros((n, WINDOW, 2))
    path[..., 1] = np.broadcast_to(speed, (n,))[:, None] * (np.arange(WINDOW) - (PAST_LEN - 1))
    futures = np.repeat(path[:, None, PAST_LEN:], 2, axis=1)
    kept = np.zeros((n, 2), bool)
    kept[:, 0] = True
    past, fut, _frame = lay_noise(noise, path[:, :PAST_LEN], futures, kept, _draws(n, rng))
    np.testing.assert_array_equal(fut[:, 1], futures[:, 1])  # a future not kept comes back as it was
    np.testing.assert_allclose(past[:, -1], 0, atol=1e-9)  # the frame is re-taken from the noisy past
    np.testing.assert_allclose(past[:, -5, 0], 0, atol=1e-9)
    return np.concatenate([past, fut[:, 0]], axis=1)


def test_replay_lays_the_fitted_noise_on_smooth_motion(toy):
    tracks, noise = toy
    for name in ("slow", "fast"):
        out = _lay(noise, SPEED[name])
        real = np.stack([t[:WINDOW] for t in tracks[name]])
        speed = np.hypot(*np.diff(out, axis=1).transpose(2, 0, 1))
        want = np.hypot(*np.diff(real, axis=1).transpose(2, 0, 1))
        np.testing.assert_allclose(speed.mean(), want.mean(), rtol=0.02)
        np.testing.assert_allclose(np.diff(speed, axis=1).std(), np.diff(want, axis=1).std(), rtol=0.1)
        h = np.unwrap(held_headings(out), axis=1)
        hr = np.unwrap(held_headings(real), axis=1)
        np.testing.assert_allclose(np.diff(h, axis=1).std(), np.diff(hr, axis=1).std(), rtol=0.15)
    out = _lay(noise, 0.005)  # a creeping smooth motion stands as the parked vehicles do, jumps and all
    step = np.hypot(*np.diff(out, axis=1).transpose(2, 0, 1))
    assert abs((step < 1e-6).mean() - STILL_SHARE) < 0.02


def _nearest(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distance (n,) from each row of a (n, d) to its nearest row of b (m, d)."""
    d2 = (a**2).sum(1)[:, None] + (b**2).sum(1)[None] - 2 * a @ b.T
    return np.sqrt(np.maximum(d2.min(axis=1), 0))


def test_replay_keeps_each_regimes_noise_and_copies_no_window(toy):
    """The block bootstrap gives each regime its planted scale (moving) and its still steps with rare jumps
    (standing), and replays no stored window whole: each sequence mixes NOISE_BLOCKS windows' steps."""
    _, noise = toy
    rng = np.random.default_rng(5)
    regime = np.searchsorted([STANDING, FAST], noise.speed, side="right")
    for k, speed in ((0, 0.0), (1, SPEED["slow"]), (2, SPEED["fast"])):
        res, standing = noise.replay(np.full(300, speed), _draws(300, rng))
        assert res.shape == (300, WINDOW, 2) and (standing == (k == 0)).all()
        np.testing.assert_allclose(res.mean(axis=1), 0, atol=1e-9)
        step = np.diff(res, axis=1)  # (300, 59, 2)
        real = np.diff(noise.residuals(np.flatnonzero(regime == k)), axis=1)  # every stored window's steps
        if k:
            np.testing.assert_allclose(step.reshape(-1, 2).std(axis=0), real.reshape(-1, 2).std(axis=0),
                                       rtol=0.1)
            np.testing.assert_allclose(res.reshape(-1, 2).std(axis=0), SIGMA["slow" if k == 1 else "fast"],
                                       rtol=0.15)
        else:  # still steps with rare jumps, as planted
            assert abs((np.hypot(*step.transpose(2, 0, 1)) < 1e-6).mean() - STILL_SHARE) < 0.02
        flat = step.reshape(300, -1)
        gap = np.minimum(_nearest(flat, real.reshape(len(real), -1)),
                         _nearest(flat, (real * [1.0, -1.0]).reshape(len(real), -1)))  # or its mirror
        copies = (gap < 1e-6).mean()
        # moving: none; standing: only a sequence with at most one jump can be some window's (0.95^59 are
        # still)
        assert copies == 0 if k else copies < 0.1, (k, copies)


def test_chain_file_keeps_the_noise_model_and_refuses_old_files(toy, tmp_path):
    tracks, noise = toy
    chain = MarkovChain.fit([t for group in tracks.values() for t in group],
                            ChainConfig(clusters=10, n_init=1))
    assert chain.summary()["noise_windows"] == len(noise.starts)
    chain.save(tmp_path / "c.npz")
    back = MarkovChain.load(tmp_path / "c.npz")
    for name in ("points", "smooth", "starts", "speed"):
        np.testing.assert_array_equal(getattr(back.noise, name), getattr(chain.noise, name))
    assert back.sha256 == chain.sha256 and back.noise.window == NOISE_SMOOTH
    with np.load(tmp_path / "c.npz") as z:
        good = {k: z[k] for k in z.files}
    for name, change, match in (("v4", {"version": np.int64(4)},
                                 "version 4 holds no tracker-noise model; refit"),
                                ("nan", {"noise_points": good["noise_points"] * np.nan}, "noise_points"),
                                ("starts", {"noise_starts": good["noise_starts"] + len(good["noise_points"])},
                                 "noise_starts"),
                                ("speed", {"noise_speed": good["noise_speed"][:-1]}, "noise_speed"),
                                ("even", {"noise_window": np.int64(30)}, "noise_window")):
        np.savez(tmp_path / f"{name}.npz", **{**good, **change})
        with pytest.raises(ChainError, match=match):
            MarkovChain.load(tmp_path / f"{name}.npz")


def test_the_point_cap_keeps_whole_tracks(toy):
    tracks, _ = toy
    flat = [t for group in tracks.values() for t in group]
    small = tracker_noise(flat, seed=3, max_points=1000)
    assert len(small.points) == 1000 and len(small.starts) == 5 * (200 - WINDOW + 1)
    assert len(tracker_noise(flat, seed=3, max_points=1000).starts) == len(small.starts)
    np.testing.assert_array_equal(tracker_noise(flat, seed=3, max_points=1000).points, small.points)


def test_a_standing_vehicle_pulls_away_smoothly(toy):
    """A standing window replaces the own path by its mean point plus the window, turned along the road so
    that the frame stays the road's; an extra future that pulls away keeps the shift of the point where it
    leaves and goes on as smooth as it came (a standing tracker's jumps are no moving vehicle's noise)."""
    _, noise = toy
    n, j = 200, 25  # the extra future leaves the own (still) path after point j of the 6 s window
    path = np.zeros((n, WINDOW, 2))
    path[..., 1] = 0.001 * (np.arange(WINDOW) - (PAST_LEN - 1))  # creeping: a standing window's regime
    away = path.copy()
    away[:, j + 1 :, 1] = path[:, j, 1, None] + 0.3 * np.arange(1, WINDOW - j)  # pulls away at 3 m/s
    futures = np.stack([path[:, PAST_LEN:], away[:, PAST_LEN:]], axis=1)
    rng = np.random.default_rng(4)
    past, fut, _frame = lay_noise(noise, path[:, :PAST_LEN], futures, np.ones((n, 2), bool),
                                  _draws(n, rng))
    step = np.diff(fut[:, 1, j - PAST_LEN :], axis=1)  # from the point it leaves on
    np.testing.assert_allclose(step, np.diff(away[:, j:], axis=1), atol=1e-9)  # the frame is the road's
    own = np.concatenate([past, fut[:, 0]], axis=1)
    assert (np.hypot(*np.diff(own, axis=1).transpose(2, 0, 1)) < 1e-6).mean() > 0.9  # still, as planted
    np.testing.assert_allclose(fut[:, 1, : j - PAST_LEN + 1], fut[:, 0, : j - PAST_LEN + 1])  # shared before
