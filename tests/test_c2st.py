"""Two-sample tests (synthtraj/reports/c2st.py) and compare's map statistics along the path and memorisation
guard."""

from __future__ import annotations

import numpy as np
import pytest

from synthtraj.geometry import from_offsets
from synthtraj.reports import c2st
from synthtraj.reports import compare as cmp
from synthtraj.store.sample import Sample

CFG = cmp.CompareConfig()


def moving(n: int, seed: int, turn: float = 0.0) -> np.ndarray:
    """(n, 60, 2) metres: tracks along +y at 0.3..1.5 m per step (3..15 m/s) with small heading noise; `turn`
    deg per step added to the future's steps."""
    rng = np.random.default_rng(seed)
    rho = rng.uniform(0.3, 1.5, (n, 1)) * (1 + 0.05 * rng.normal(size=(n, 59)))
    theta = rng.normal(0, 0.3, (n, 59))
    theta[:, 19:] += turn
    return from_offsets(np.stack([rho, theta], -1), np.zeros((n, 2)), np.full(n, np.pi / 2))


def standing(n: int, seed: int, jitter: float) -> np.ndarray:
    """(n, 60, 2) metres: standing vehicles, each point displaced by Gaussian noise of `jitter` m."""
    return np.random.default_rng(seed).normal(0, jitter, (n, 60, 2)) if jitter else np.zeros((n, 60, 2))


def samples(xy: np.ndarray, maps: np.ndarray | None = None, videos: list[str] | None = None) -> list[Sample]:
    """Samples of (n, 60, 2) trajectories on one map (default: all road)."""
    m = np.ones((360, 360), np.uint8) if maps is None else maps
    return [Sample(i, "synthetic", m, xy[i, :20].astype(np.float32), xy[i, 20:][None].astype(np.float32),
                   {"video": videos[i]} if videos else {}) for i in range(len(xy))]


def test_same_distribution_near_half_shifted_copy_near_one():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(250, 6)), rng.normal(size=(250, 6))
    # shift: 1.5 sd per feature
    same, shifted = c2st.accuracies(a, b, 5, 0), c2st.accuracies(a, a + 1.5, 5, 0)
    for family in c2st.FAMILIES:
        assert abs(same[family] - 0.5) < 0.1 and shifted[family] > 0.9, family
    assert c2st.accuracies(a, b, 5, 0, jobs=2) == same  # folds on two processes: the same


def test_quantise_keeps_each_columns_order_in_at_most_64_codes():
    x = np.random.default_rng(0).normal(size=(500, 3)) * [1.0, 100.0, 0.01]
    x[:, 2] = np.round(x[:, 2], 3)  # ties
    q = c2st.quantise(x, np.arange(300))
    assert q.dtype == np.uint8 and q.max() < 64 and len(np.unique(q[:300, 0])) == 64
    for j in range(3):  # monotone: a larger value never gets a smaller code
        order = np.argsort(x[:, j], kind="stable")
        assert np.all(np.diff(q[order, j].astype(int)) >= 0)


def test_two_sample_draws_equal_counts_deterministically_and_reports_the_higher():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(200, 3)), rng.normal(size=(100, 3))
    b[:, 0] *= 4  # wider, same mean: a tree sees it, a linear model does not
    one, two = c2st.two_sample(a, b, 1000, 5, 3, 50), c2st.two_sample(a, b, 1000, 5, 3, 50)
    assert one == two and one["n"] == 100
    assert one["accuracy"] == max(one["boosting"], one["logistic"]) and one["boosting"] > one["logistic"]
    too_few = c2st.two_sample(a, b, 40, 5, 3, 50)
    assert too_few == {"n": 40, "boosting": None, "logistic": None, "accuracy": None, "se": None}
    acc = one["accuracy"]  # balanced accuracy on 100 rows a side: se = sqrt(acc (1 - acc) / 200) when even
    assert 0.0 < one["se"] < 0.05 and one["se"] == pytest.approx(np.sqrt(acc * (1 - acc) / 200), rel=0.2)
    ia, ib = c2st.draw(300, 120, 100, 3)
    assert len(ia) == len(ib) == 100 and len(set(ia)) == 100 and ib.max() < 120 and np.all(np.diff(ia) > 0)


def test_speed_bins_find_the_standing_vehicles_that_give_synthetic_away():
    """Moving tracks of one distribution on both sides; standing vehicles exactly still in real, jittering in
    synthetic: the < 0.5 m/s bin tells them apart, the moving bins do not."""
    real = np.concatenate([moving(200, 0), standing(100, 1, 0.0)])
    syn = np.concatenate([moving(200, 2), standing(100, 3, 0.01)])  # about 0.2 m/s of jitter
    fa, fb = cmp.track_features(real, CFG), cmp.track_features(syn, CFG)
    speed = [np.linalg.norm(np.diff(x, axis=1), axis=-1).sum(1) / 5.9 for x in (real, syn)]
    bins = [np.searchsorted(np.asarray(CFG.speed_bins), v, side="right") for v in speed]
    halves = (np.arange(300) % 2 == 0, np.arange(300) % 2 == 1)
    out = c2st.breakdown(fa, fb, halves, bins[0], bins[1], cmp.speed_bin_names(CFG), {}, 4000, 3, 0, 50)
    assert [b["bin"] for b in out["bins"]] == ["< 0.5 m/s", "0.5-5 m/s", ">= 5 m/s"]
    still, slow, fast = out["bins"]
    assert still["test"]["accuracy"] > 0.95 and still["test"]["n"] == 100
    assert fast["test"]["accuracy"] < 0.66
    assert slow["test"]["n"] < 50 and slow["test"]["accuracy"] is None  # 3-5 m/s: too few to test
    assert still["reference"]["accuracy"] < 0.6  # the real halves: exactly still on both sides
    assert out["test"]["accuracy"] > 0.6  # a third of the rows differ
    assert out["test"] == c2st.two_sample(fa, fb, 4000, 3, 0, 50)  # pooled fits: the same as one test alone


def test_feature_groups_say_where_synthetic_differs():
    """Synthetic futures turn 1 deg per step more than real ones; pasts and speeds are alike."""
    real, syn = moving(150, 0), moving(150, 1, turn=1.0)
    groups = cmp.track_groups()
    assert sorted(np.concatenate([groups["past"], groups["future"]]).tolist()) == list(range(175))
    assert sorted(np.concatenate([groups["speed"], groups["heading"]]).tolist()) == list(range(175))
    assert len(groups["past"]) == 19 + 18 + 18  # steps, accelerations, heading changes ending by the present
    fa, fb = cmp.track_features(real, CFG), cmp.track_features(syn, CFG)
    none = np.full(150, -1)
    halves = (np.arange(150) < 75, np.arange(150) >= 75)
    out = c2st.breakdown(fa, fb, halves, none, none, [], groups, 4000, 3, 0, 50)
    acc = {g["group"]: g["test"]["accuracy"] for g in out["groups"]}
    assert acc["future"] > 0.9 and acc["heading"] > 0.9
    assert acc["past"] < 0.65 and acc["speed"] < 0.65
    np.testing.assert_allclose(fb[:, 117 + 19 :].mean(), 10.0, atol=0.5)  # 1 deg per step at 10 Hz, deg/s


def test_map_statistics_on_a_road_disc():
    """Road within 10 m of the present, background beyond: label rings, the 20 m disc and points on road of a
    straight 5 m/s path (future points beyond 10 m fall off the road)."""
    ax = (np.arange(360) - 180) * 0.5
    m = (np.hypot(ax[:, None], ax[None, :]) < 10.0).astype(np.uint8)
    t = np.arange(60) - 19
    xy = np.stack([np.zeros(60), 0.5 * t], -1)[None].repeat(3, 0)  # along +y, 0.5 m per step
    meas = cmp.measure_samples(samples(xy, m), CFG)
    rep = cmp.label_rings(meas, meas, np.array([True, False, True]), CFG)
    road = [r[1] for r in rep["real"]]
    assert road[:2] == [1.0, 1.0] and road[2:] == [0.0] * 6
    assert rep["labels"] == ["background", "road", "sidewalk"]
    assert cmp.share("road_disc", meas.values["road_disc"]) == pytest.approx(0.25, abs=0.01)
    assert cmp.share("past_on_road", meas.values["past_on_road"]) == 1.0
    assert cmp.share("future_on_road", meas.values["future_on_road"]) == pytest.approx(19 / 40)
    still = cmp.measure_samples(samples(np.zeros((2, 60, 2)), m), CFG)
    assert len(still.values["past_on_road"]) == 0  # standing vehicles do not count


def test_map_cells_sectors_are_centred_on_the_direction_of_travel():
    m = np.zeros((360, 360), np.uint8)
    m[181:, :] = 1  # road on y > 0: ahead of the vehicle
    m[:180, :170] = 2  # sidewalk behind and left of x = -5 m
    shares, _, disc = cmp.map_cells(m[None], CFG)
    cells = shares.reshape(6, 8, 3)  # rings, sectors, labels
    assert np.all(cells[2:, 0, 1] == 1.0) and np.all(cells[:, 4, 1] == 0.0)  # sector 0 ahead, 4 behind
    assert np.all(cells[3:, 3, 2] == 1.0)  # sector 3 (135 deg ccw from +y): behind on the left, the sidewalk
    groups = cmp.map_groups(CFG)
    assert list(groups)[:2] == ["ring 0-5 m", "ring 5-10 m"] and len(groups["ring 0-5 m"]) == 24
    assert np.all(shares[0, groups["road"]] == cells[..., 1].reshape(-1))
    assert disc[0] == pytest.approx(0.5, abs=0.02)


def test_memorisation_guard_flags_replayed_training_tracks():
    """A set that replays the first real half's tracks sits at distance ~0 from them, closer than the held-out
    half: flagged. A set drawn afresh (with its own noise) is not."""
    real = moving(200, 0)
    videos = [f"{i % 4:04d}" for i in range(200)]
    rm = cmp.measure_samples(samples(real, videos=videos), CFG)
    first, how, _ = cmp.halves(rm, 0)
    assert how == "drive"
    replay = real[first] + np.random.default_rng(5).normal(0, 0.01, real[first].shape)
    g = cmp.memorisation(rm, cmp.measure_samples(samples(replay), CFG), first, CFG)
    assert g["memorised"] is True and g["synthetic"]["median"] < 0.05 < g["held_out"]["median"]
    fresh = moving(200, 7) + np.random.default_rng(6).normal(0, 0.3, (200, 60, 2))
    g = cmp.memorisation(rm, cmp.measure_samples(samples(fresh), CFG), first, CFG)
    assert g["memorised"] is False and g["index"] == first.sum() and g["synthetic"]["n"] == 200


def test_report_and_table_carry_the_tests(monkeypatch):
    from sklearn.linear_model import LogisticRegression

    monkeypatch.setattr(c2st, "classifier", lambda family, seed: LogisticRegression())  # fast; layout counts
    cfg = cmp.CompareConfig(c2st_folds=2, c2st_least=20)
    real = np.concatenate([moving(40, 0), standing(40, 1, 0.0)])
    syn = np.concatenate([moving(40, 2), standing(40, 3, 0.05)])
    videos = [f"{i % 4:04d}" for i in range(80)]
    rep = cmp.report(cmp.measure_samples(samples(real, videos=videos), cfg),
                     cmp.measure_samples(samples(syn), cfg), cfg)
    ts = rep["two_sample"]
    assert set(ts) == {"trajectory", "map"} and len(ts["map"]["groups"]) == 6 + 3
    assert ts["trajectory"]["test"]["n"] == 80 and ts["trajectory"]["reference"]["n"] == 40
    assert ts["map"]["test"]["accuracy"] <= 0.6  # one map on both sides
    assert {"index", "synthetic", "held_out", "memorised"} <= set(rep["memorisation"])
    text = cmp.table(rep)
    assert "| trajectory, < 0.5 m/s |" in text and "| road: synthetic |" in text
    assert "memorisation guard" in text
    assert cmp.two_sample_png(rep, 1280).shape == (420, 1280, 3)
