"""`synthtraj compare`: W1 0 against itself, known shifts, the halves reference, bad input, the JSON
schema."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from synthtraj.cli import cli
from synthtraj.geometry import from_offsets, heading, to_offsets
from synthtraj.reports import compare as cmp
from synthtraj.store.sample import Sample
from synthtraj.store.shards import ShardWriter

CFG = cmp.CompareConfig()


def road_map(half_px: int, hole: tuple[int, int] | None = None) -> np.ndarray:
    """(360, 360) map: a vertical road of 2 * half_px columns around the present, sidewalks beside it, and
    optionally a 4 x 4 px hole at (row, column)."""
    m = np.zeros((360, 360), np.uint8)
    m[:, 180 - half_px - 2 : 180 + half_px + 2] = 2
    m[:, 180 - half_px : 180 + half_px] = 1
    if hole is not None:
        m[hole[0] : hole[0] + 4, hole[1] : hole[1] + 4] = 0
    return m


def tracks(n: int, seed: int = 0, points: int = 60) -> np.ndarray:
    """(n, points, 2) metres: moving trajectories (4..12 m/s) with a gently varying turn."""
    rng = np.random.default_rng(seed)
    rho = rng.uniform(0.4, 1.2, (n, 1)) * (1 + 0.2 * np.sin(np.arange(points - 1) / 5
                                                          + rng.uniform(0, 6, (n, 1))))
    theta = rng.normal(0, 1.0, (n, 1)) + rng.normal(0, 0.3, (n, points - 1))
    return from_offsets(np.stack([rho, theta], -1), np.zeros((n, 2)), np.full(n, np.pi / 2))


def make_samples(xy: np.ndarray, maps: list[np.ndarray] | None = None, videos: list[str] | None = None,
                 extra: np.ndarray | None = None) -> list[Sample]:
    """Samples from (n, 60, 2) trajectories: past 20 + future 40, optionally one extra future (n, 40, 2)."""
    n, full = len(xy), xy
    out = []
    for i in range(n):
        fut = full[i, 20:][None]
        if extra is not None:
            fut = np.concatenate([fut, extra[i][None]])
        out.append(Sample(i, "kitti" if videos else "synthetic",
                          maps[i] if maps is not None else road_map(6 + i % 5, (200 + i % 60, 178)),
                          full[i, :20].astype(np.float32), fut.astype(np.float32),
                          {"video": videos[i]} if videos else {}))
    return out


def write(tmp_path, name: str, samples: list[Sample]):
    d = tmp_path / name
    d.mkdir()
    with ShardWriter(d, shard_size=16) as w:
        for s in samples:
            w.write(s)
    return d


def stat(rep: dict, name: str) -> dict:
    return next(e for e in rep["statistics"] if e["name"] == name)


def run(*args):
    return CliRunner().invoke(cli, ["compare", *map(str, args)])


def test_w1_exact():
    a = np.array([0.0, 1.0, 2.0, 3.0])
    assert cmp.w1(a, a) == 0.0
    assert cmp.w1(a, a + 0.75) == pytest.approx(0.75)
    assert cmp.w1(np.zeros(3), np.array([1.0, 1.0, 4.0, 4.0])) == pytest.approx(2.5)  # mean shift, one side


def test_set_against_itself_is_zero():
    s = make_samples(tracks(40), videos=[f"{i % 4:04d}" for i in range(40)])
    m = cmp.measure_samples(s, CFG)
    rep = cmp.report(m, m, CFG)
    for e in rep["statistics"]:
        # one future each, 4-12 m/s: n/a
        if e["name"] in ("endpoint_spread", "other_road", "fast_speed_change"):
            assert (e.get("w1"), e.get("difference")) == (None, None) and e["real"] is None
        elif e["kind"] == "distribution":
            assert e["w1"] == 0.0, e["name"]
        else:
            assert e["difference"] == 0.0, e["name"]
    assert rep["reference"]["split"] == "drive"


def test_fast_speed_change_measures_whether_fast_vehicles_keep_their_speed():
    """Pasts whose last second is >= 15 m/s: future's last-second speed minus the past's; slower pasts give
    none. A set that brakes by 0.5 m/s² is 2 m/s below one that keeps its speed (4 s between the two
    seconds)."""
    t = np.arange(60) / 10.0  # s
    def straight(v0: float, a: float) -> np.ndarray:  # (60, 2) along +y, speed v0 + a t
        return np.stack([np.zeros(60), v0 * t + 0.5 * a * t ** 2], -1)
    keep = np.stack([straight(v, 0.0) for v in np.linspace(16, 24, 20)] + [straight(8, 0.0)] * 5)
    brake = np.stack([straight(v, -0.5) for v in np.linspace(17, 25, 20)] + [straight(8, 0.0)] * 5)
    a = cmp.measure_samples(make_samples(keep), CFG)
    b = cmp.measure_samples(make_samples(brake), CFG)
    assert len(a.values["fast_speed_change"]) == 20  # the 8 m/s pasts give none
    np.testing.assert_allclose(a.values["fast_speed_change"], 0.0, atol=1e-4)
    np.testing.assert_allclose(b.values["fast_speed_change"], -2.0, atol=1e-3)  # -0.5 m/s² over 4 s
    assert stat(cmp.report(a, b, CFG), "fast_speed_change")["w1"] == pytest.approx(2.0, abs=1e-3)


def test_speed_persistence_tells_lasting_speed_changes_from_ones_that_undo_themselves():
    """speed_persistence: the correlation of one second's speed change with the next. Vehicles that each keep
    accelerating (or braking) at their own rate give 1; speeds that swing up and down every other second give
    -1; chords slower than `moving` give no pair."""
    t = np.arange(60) / 10.0  # s
    def straight(v0: float, a: float) -> np.ndarray:  # (60, 2) along +y, speed v0 + a t
        return np.stack([np.zeros(60), v0 * t + 0.5 * a * t ** 2], -1)
    steady = np.stack([straight(10, a) for a in np.linspace(-1, 1, 21)])
    m = cmp.measure_samples(make_samples(steady), CFG)
    assert m.values["speed_persistence"].shape == (21 * 3, 2)
    assert cmp.share("speed_persistence", m.values["speed_persistence"]) == pytest.approx(1.0, abs=1e-4)
    # 10 / 14 m/s by second
    swing = np.cumsum(np.tile([[0.0, 1.0]] * 10 + [[0.0, 1.4]] * 10, (3, 1))[:59], axis=0)
    swing = np.stack([np.concatenate([[[0.0, 0.0]], swing]) * k for k in np.linspace(0.8, 1.2, 9)])
    m = cmp.measure_samples(make_samples(swing), CFG)
    assert cmp.share("speed_persistence", m.values["speed_persistence"]) == pytest.approx(-1.0, abs=1e-3)
    assert len(cmp.measure_samples(make_samples(steady * 0.01), CFG).values["speed_persistence"]) == 0


def test_scaled_speed_shifts_by_the_mean():
    xy = tracks(30)
    a = cmp.measure_samples(make_samples(xy), CFG)
    b = cmp.measure_samples(make_samples(xy * 1.5), CFG)
    rep = cmp.report(a, b, CFG)
    expect = 0.5 * a.values["speed"].mean()  # W1(X, 1.5 X) = 0.5 E[X] for X >= 0
    assert stat(rep, "speed")["w1"] == pytest.approx(expect, rel=1e-6)  # float32 samples
    expect_acc = 0.5 * np.abs(a.values["acceleration"]).mean()
    assert stat(rep, "acceleration")["w1"] == pytest.approx(expect_acc, rel=1e-4)
    assert stat(rep, "yaw_rate")["w1"] == pytest.approx(0.0, abs=1e-2)  # scaling keeps headings (float32)


def test_added_turn_shifts_the_yaw_rate():
    xy = tracks(30, points=61)
    turned = from_offsets(to_offsets(xy) + np.array([0.0, 0.4]), xy[:, 1], heading(xy)[:, 0])  # (30, 60, 2)
    a = cmp.measure_samples(make_samples(xy[:, 1:]), CFG)
    b = cmp.measure_samples(make_samples(turned), CFG)
    rep = cmp.report(a, b, CFG)
    # +0.4 deg of heading change on every step at 10 Hz: the yaw rate moves by 4 deg/s, speeds stay
    assert stat(rep, "yaw_rate")["w1"] == pytest.approx(4.0, abs=1e-4)  # float32 samples
    assert stat(rep, "speed")["w1"] == pytest.approx(0.0, abs=1e-4)


def test_widened_road_shifts_width_and_share():
    xy = tracks(20)
    a = cmp.measure_samples(make_samples(xy, [road_map(6 + i % 5) for i in range(20)]), CFG)
    b = cmp.measure_samples(make_samples(xy, [road_map(8 + i % 5) for i in range(20)]), CFG)
    rep = cmp.report(a, b, CFG)
    assert stat(rep, "road_width")["w1"] == pytest.approx(2.0)  # 2 px more on each side at 0.5 m/px
    assert stat(rep, "road_share")["w1"] == pytest.approx(4 * 360 / 360**2)
    assert stat(rep, "sidewalk_share")["w1"] == pytest.approx(0.0)
    assert stat(rep, "road_width")["real"]["median"] == pytest.approx(8.0)  # 16 px, as many below and above


def test_hole_share_and_size():
    m = road_map(20)
    m[200:204, 170:174] = 0  # 4 x 4 px = 4 m², 10 m ahead: band 0-30 m
    m[180 + 100 : 180 + 103, 170:172] = 0  # 3 x 2 px = 1.5 m², 50 m ahead: band 30-60 m
    meas = cmp.measure_samples(make_samples(tracks(1), [m]), CFG)
    assert sorted(meas.values["hole_size"]) == [1.5, 4.0]
    h = meas.values["hole_share_0_30"][0]
    assert h[0] == 16 and h[1] > 16 * 40  # 16 hole pixels of the road area inside 30 m
    assert meas.values["hole_share_30_60"][0][0] == 6
    assert meas.values["hole_share_60_90"][0][0] == 0


def test_other_road_and_spread():
    t = np.arange(-19, 41, dtype=np.float64)
    xy = np.stack([np.zeros((3, 60)), np.broadcast_to(t, (3, 60))], -1)  # straight along +y at 10 m/s
    own = xy[0, 20:]  # (40, 2)
    # the same road, driven faster: beyond the own end, on its prolongation
    faster = own * np.array([1.0, 1.3])
    side = own + np.linspace(0, 1, 40)[:, None] * np.array([20.0, 0.0])  # drifts 20 m sideways
    lane = own + np.array([3.0, 0.0])  # one lane over: the same road
    meas = cmp.measure_samples(make_samples(xy, extra=np.stack([faster, side, lane])), CFG)
    assert meas.values["other_road"].tolist() == [0.0, 1.0, 0.0]
    assert meas.values["futures"].tolist() == [2.0, 2.0, 2.0]
    assert meas.values["endpoint_spread"][2] == pytest.approx(3.0, abs=1e-4)


def test_halves_by_drive_and_random():
    xy = tracks(30)
    by_drive = cmp.measure_samples(make_samples(xy, videos=[f"{i % 3:04d}" for i in range(30)]), CFG)
    keep, how, drives = cmp.halves(by_drive, 0)
    assert how == "drive" and sorted(drives[0] + drives[1]) == ["0000", "0001", "0002"]
    groups = np.array(by_drive.groups)
    assert not set(groups[keep]) & set(groups[~keep])  # whole drives on each side
    untagged = cmp.measure_samples(make_samples(xy), CFG)
    keep, how, _ = cmp.halves(untagged, 0)
    assert how == "random" and keep.sum() == 15
    assert (cmp.halves(untagged, 0)[0] == keep).all()  # seeded
    rep = cmp.report(by_drive, untagged, CFG)
    assert stat(rep, "speed")["reference_w1"] > 0 and rep["reference"]["samples"] == [20, 10]


def test_zeroed_samples_leave_motion_only():
    s = make_samples(tracks(4))
    s[0].past[:] = 0
    s[0].futures[:] = 0
    s[0].tags["zeroed"] = "true"
    m = cmp.measure_samples(s, CFG)
    assert m.zeroed == 1 and set(m.owner["speed"]) == {1, 2, 3}
    assert m.values["slow_past"].tolist() == [1.0, 0.0, 0.0, 0.0]
    assert len(m.values["road_width"]) == 4


def test_cli_json_png_and_schema(tmp_path):
    real = write(tmp_path, "real", make_samples(tracks(24), videos=[f"{i % 4:04d}" for i in range(24)]))
    xy = tracks(20, seed=1)
    syn = write(tmp_path, "syn", make_samples(xy, extra=xy[:, 20:] + np.array([40.0, 0.0])))
    res = run(real, syn, "--json", tmp_path / "r.json", "--png", tmp_path / "r.png")
    assert res.exit_code == 0, res.output
    assert "| speed |" in res.output and "drive halves" in res.output
    rep = json.loads((tmp_path / "r.json").read_text())
    speed = stat(rep, "speed")  # the table's last column: the distance in units of the real-vs-real reference
    row = next(line for line in res.output.splitlines() if line.startswith("| speed |"))
    assert row.endswith(f"| {abs(speed['w1']) / speed['reference_w1']:.2f}x |")
    assert cmp.times_reference(0.5, 0.25) == "2.00x" and cmp.times_reference(-0.01, 0.02) == "0.50x"
    assert cmp.times_reference(None, 1.0) == cmp.times_reference(1.0, 0.0) == "n/a"
    assert rep["format"] == "synthtraj-compare" and rep["version"] == 1
    assert rep["real"]["samples"] == 24 and rep["synthetic"]["samples"] == 20
    assert set(rep["reference"]) == {"split", "samples", "drives"}
    assert [e["name"] for e in rep["statistics"]] == [s.name for s in cmp.STATISTICS]
    for e in rep["statistics"]:
        if e["kind"] == "distribution":
            assert {"real", "synthetic", "w1", "reference_w1"} <= set(e)
            assert e["synthetic"] is None or set(e["synthetic"]) == {"n", "median", "p5", "p95"}
        else:
            keys = {"real", "synthetic", "difference", "reference_difference", "n_real", "n_synthetic"}
            assert keys <= set(e)
    assert stat(rep, "other_road")["synthetic"] == 1.0 and stat(rep, "other_road")["real"] is None
    assert (tmp_path / "r.png").read_bytes()[:4] == b"\x89PNG"
    assert not list(tmp_path.glob("*.tmp"))


@pytest.mark.parametrize("case", ["missing", "not_shards", "empty", "json_folder"])
def test_bad_input(tmp_path, case):
    good = write(tmp_path, "good", make_samples(tracks(4)))
    other = tmp_path / "other"
    out = tmp_path / "r.json"
    if case == "not_shards":
        other.mkdir()
        (other / "x.txt").write_text("hi")
    elif case == "empty":
        other.mkdir()
        ShardWriter(other).close()
    elif case == "json_folder":
        other, out = good, tmp_path / "nope" / "r.json"
    for args in ((good, other), (other, good)):  # either side
        res = run(*args, "--json", out)
        assert res.exit_code == 2, res.output
        lines = res.output.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in res.output
        assert ("nope" if case == "json_folder" else "other") in lines[0]
        assert not out.exists()


def test_workers_give_the_same_measures(tmp_path):
    d = write(tmp_path, "set", make_samples(tracks(40), videos=[f"{i % 3:04d}" for i in range(40)]))
    cfg = cmp.CompareConfig(batch=7)
    one, two = cmp.measure_dir(d, cfg, workers=1), cmp.measure_dir(d, cfg, workers=2)
    assert one.groups == two.groups and one.values.keys() == two.values.keys()
    for k in one.values:
        assert np.array_equal(one.values[k], two.values[k]) and np.array_equal(one.owner[k], two.owner[k]), k
    whole = cmp.measure_samples(make_samples(tracks(40), videos=[f"{i % 3:04d}" for i in range(40)]), CFG)
    assert np.allclose(np.sort(whole.values["speed"]), np.sort(one.values["speed"]), atol=1e-4)


def test_motion_over_the_own_future_only():
    """futures="own": a sample gives one trajectory (its past + first future), so an extra future moves no
    motion statistic; "each" counts it."""
    xy = tracks(20, seed=4)
    extra = xy[:, 20:] * 2.0  # twice as far in 4 s: other speeds
    base = cmp.measure_samples(make_samples(xy), CFG)
    each = cmp.measure_samples(make_samples(xy, extra=extra), CFG)
    own = cmp.measure_samples(make_samples(xy, extra=extra), cmp.CompareConfig(futures="own"))
    for name in ("speed", "acceleration", "net_turn"):
        np.testing.assert_array_equal(own.values[name], base.values[name])
        assert len(each.values[name]) > len(base.values[name])
    assert own.values["futures"].tolist() == [2.0] * 20  # the futures statistics still see every future
