"""Synthetic samples and datasets: frame, futures on their roads, augmentations, determinism, resume."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from synthtraj.errors import SynthtrajError
from synthtraj.generator.chain import default_chain
from synthtraj.generator.engines import generate_dataset
from synthtraj.generator.maps import draw
from synthtraj.generator.samples import (
    GeneratorConfig,
    build_sample,
    build_samples,
    convert_kitti,
    generate_sample,
)
from synthtraj.reports.inspection import check_dir
from synthtraj.store.files import temp_name
from synthtraj.store.shards import MANIFEST, ShardReader, shard_name

SMALL = GeneratorConfig(bank_size=256, bank_steps=300)  # a small bank keeps the tests fast
# metres the tracker noise may bring two futures' ends closer than min_future_sep, which holds on the smooth
# motion: a standing vehicle's own path becomes a point, so its creep (up to ~1 m in 4 s) leaves the ends
NOISE_SEP = 1.0


@pytest.fixture(scope="module")
def chain():
    return default_chain()


@pytest.fixture(scope="module")
def samples(chain):
    return [build_sample(SMALL, chain, 0, i) for i in range(120)]


def test_frame_shapes_and_dtypes(samples):
    for s, _ in samples:
        assert s.source == "synthetic" and s.map.shape == (360, 360) and s.map.dtype == np.uint8
        assert s.past.shape == (20, 2) and s.past.dtype == np.float32
        assert s.futures.dtype == np.float32 and s.futures.shape[1:] == (40, 2) and 1 <= len(s.futures) <= 5
        assert set(np.unique(s.map)) <= {0, 1, 2}
        np.testing.assert_allclose(s.past[-1], 0, atol=1e-3)
        if np.hypot(*s.past[-5]) > 0.5:  # past[-5] on the negative y axis, like MANTRA's real samples
            assert abs(s.past[-5, 0]) < 1e-2 and s.past[-5, 1] < 0


def test_futures_distinct_and_start_from_present(samples):
    counts = np.bincount([len(s.futures) for s, _ in samples], minlength=6)
    assert counts[1] > 0 and counts[2:].sum() > 20 and counts[3:].sum() > 0
    for s, _ in samples:
        ends = s.futures[:, -1]
        d = np.linalg.norm(ends[:, None] - ends[None], axis=-1) + np.eye(len(ends)) * 1e9
        assert d.min() >= SMALL.min_future_sep - NOISE_SEP  # kept >= min_future_sep on the smooth motion
        step0 = np.linalg.norm(s.futures[:, 0] - s.past[-1], axis=1)  # continuous with the present
        assert step0.max() < 4.0


def test_every_future_runs_on_a_road(samples):
    on, total = 0, 0
    for s, plan in samples:
        m = draw(plan)  # the noise-free map
        pts = np.concatenate([s.past, s.futures.reshape(-1, 2)])
        rc = np.rint(pts * 2 + 180).astype(int)
        inside = (rc >= 0).all(1) & (rc < 360).all(1)
        on += (m[rc[inside, 1], rc[inside, 0]] > 0).sum()
        total += inside.sum()
    assert on / total > 0.97


def test_right_hand_shift_like_kitti(chain):
    """The paper's maps: vehicles sit ~1.5 m on the -x side of their road's centre (the driver's right in this
    frame, as on KITTI); the shift reproduces that, and --no-shift centres them. (Fitted maps take the real
    window's offset: test_maps_fitted.)"""

    def offsets(cfg):
        out = []
        for i in range(80):
            s, plan = build_sample(replace(cfg, branching=1, unreachable=False, max_futures=1), chain, 1, i)
            if np.linalg.norm(s.futures[0, -1]) < 10:
                continue
            row = (draw(plan)[178:183] == 1).mean(0) > 0.5
            if not row[180]:
                continue
            left = 180 - np.argmin(row[180::-1]) + 1
            right = 180 + np.argmin(row[180:]) - 1
            out.append((180 - (left + right) / 2) / 2)
        return np.array(out)

    paper = replace(SMALL, maps="paper")
    shifted, centred = offsets(paper), offsets(replace(paper, shift=False))
    assert np.median(shifted) < -0.8 and (shifted < 0).mean() > 0.8
    assert abs(np.median(centred)) < 0.6


def test_augmentation_switches(chain):
    # the plan, drawn
    plain = replace(SMALL, lidar_noise=False, unreachable=False, max_futures=1, maps="paper")
    for i in range(15):
        s, plan = build_sample(plain, chain, 0, i)
        np.testing.assert_array_equal(s.map, draw(plan))
        assert len(s.futures) == 1 and s.tags["unreachable"] == "0"
    noisy = [build_sample(SMALL, chain, 0, i) for i in range(15)]
    assert sum((s.map != draw(p)).any() for s, p in noisy) >= 14
    assert sum(int(s.tags["unreachable"]) for s, _ in noisy) >= 10
    assert all(1 <= int(s.tags["branches"]) <= 5 for s, _ in noisy)
    one = [generate_sample(replace(SMALL, branching=1), chain, 0, i).tags["branches"] for i in range(10)]
    assert set(one) == {"1"}


def test_sample_depends_only_on_seed_and_index(chain):
    a = generate_sample(SMALL, chain, 5, 17)
    for i in range(3):
        generate_sample(SMALL, chain, 5, i)
    b = generate_sample(SMALL, chain, 5, 17)
    np.testing.assert_array_equal(a.map, b.map)
    np.testing.assert_array_equal(a.futures, b.futures)
    c = generate_sample(SMALL, chain, 6, 17)
    assert not np.array_equal(a.map, c.map)


def test_config_validation():
    for bad in [{"branching": 0}, {"max_futures": 0}, {"max_futures": 6}, {"lane_width": 0},
                {"two_lane_prob": 1.5}, {"sidewalk_max": -1}, {"maps": "kitti"}]:
        with pytest.raises(SynthtrajError):
            replace(GeneratorConfig(), **bad).validate()


def listing(d):
    return {p.name: p.read_bytes() for p in sorted(d.iterdir())}


def test_dataset_workers_resume_and_output_rules(tmp_path, chain):
    a, b = tmp_path / "a", tmp_path / "b"
    ma = generate_dataset(a, 50, SMALL, chain, seed=3, shard_size=20, workers=1)
    generate_dataset(b, 50, SMALL, chain, seed=3, shard_size=20, workers=2)
    assert listing(a) == listing(b) and sorted(listing(a)) == [MANIFEST] + [shard_name(i) for i in range(3)]
    assert ma["count"] == 50 and check_dir(a) == []
    assert [s.index for s in ShardReader(a)] == list(range(50))
    # one shard lost, a temp file left; --resume rewrites only what is missing from the manifest's record
    (b / shard_name(1)).unlink()
    temp_name(b / shard_name(2)).write_bytes(b"partial")
    kept = (b / shard_name(0)).stat().st_mtime_ns
    with pytest.raises(SynthtrajError, match="not empty"):
        generate_dataset(b, 50, SMALL, chain, seed=3, shard_size=20)
    with pytest.raises(SynthtrajError, match="other options"):
        generate_dataset(b, 50, SMALL, chain, seed=4, shard_size=20, resume=True)
    generate_dataset(b, 50, SMALL, chain, seed=3, shard_size=20, resume=True, workers=2)
    assert listing(a) == listing(b) and (b / shard_name(0)).stat().st_mtime_ns == kept
    # --overwrite replaces; it refuses a directory holding other files
    generate_dataset(b, 10, SMALL, chain, seed=3, shard_size=20, overwrite=True)
    assert json.loads((b / MANIFEST).read_text())["count"] == 10 and len(listing(b)) == 2
    (b / "notes.txt").write_text("mine")
    with pytest.raises(SynthtrajError, match="did not write"):
        generate_dataset(b, 10, SMALL, chain, seed=3, overwrite=True)
    for bad in [{"n": 0}, {"n": -3}, {"shard_size": 0}, {"workers": 0}, {"seed": -1}]:
        args = {"n": 10, "seed": 0, "shard_size": 5, "workers": 1} | bad
        with pytest.raises(SynthtrajError):
            generate_dataset(tmp_path / "c", args.pop("n"), SMALL, chain, **args)


@pytest.mark.kitti
def test_convert_test_split(tmp_path, kitti_root):
    m = convert_kitti(kitti_root, tmp_path / "k", split="test", protocol="mantra")
    assert m["count"] == 2907 and check_dir(tmp_path / "k") == []
    r = ShardReader(tmp_path / "k")
    s = r[100]
    assert s.source == "kitti" and s.futures.shape == (1, 40, 2) and s.tags["protocol"] == "mantra"
    assert {"video", "track", "cls", "start", "zeroed", "split"} <= set(s.tags)
    assert sum(r[i].tags["zeroed"] == "true" for i in range(len(r))) == 356
    assert m["bytes"] / m["count"] < 4096


def test_batch_equals_single(chain):
    """build_samples computes a batch with array operations; every sample equals the one built alone, and the
    shard writer's batched generator gives the same samples."""
    from synthtraj.generator.samples import generate_samples
    from synthtraj.store.codec import encode

    batch = build_samples(SMALL, chain, 4, range(30, 70))
    for k in (0, 7, 23, 39):
        alone, plan = build_sample(SMALL, chain, 4, 30 + k)
        assert encode(alone) == encode(batch[k][0])
        assert plan.strokes.keys() == batch[k][1].strokes.keys()
    streamed = list(generate_samples(SMALL, chain, 4, 30, 70))
    assert [encode(s) for s in streamed] == [encode(s) for s, _ in batch]
    shuffled = build_samples(SMALL, chain, 4, [55, 31, 55])
    assert encode(shuffled[0][0]) == encode(batch[25][0]) == encode(shuffled[2][0])


def _off_own_path(future: np.ndarray, own: np.ndarray) -> float:
    """Metres from a future's end to the own future's path (from the present, prolonged 200 m straight)."""
    d = own[-1] - own[-11]
    path = np.concatenate([[[0.0, 0.0]], own, [own[-1] + 200 * d / max(np.linalg.norm(d), 1e-9)]])
    a, ab = path[:-1], np.diff(path, axis=0)
    t = np.clip(((future[-1] - a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-12), 0, 1)
    return float(np.linalg.norm(future[-1] - a - t[:, None] * ab, axis=1).min())


def _extra_futures(cfg, chain, n: int = 120):
    """(extra future, own future, noise-free map) of the first n samples of run 0 (the map of the same sample
    without LiDAR noise: the switch changes only the holes)."""
    clean = build_samples(replace(cfg, lidar_noise=False), chain, 0, range(n))
    return [(f, s.futures[0], c.map) for (s, _), (c, _) in zip(build_samples(cfg, chain, 0, range(n)), clean)
            for f in s.futures[1:]]


def _on_road(f: np.ndarray, m: np.ndarray) -> tuple[int, int]:
    """(points of future f on a road or sidewalk of map m, points inside the map)."""
    rc = np.rint(f * 2 + 180).astype(int)
    inside = (rc >= 0).all(1) & (rc < 360).all(1)
    return int((m[rc[inside, 1], rc[inside, 0]] > 0).sum()), int(inside.sum())


def test_default_futures_leave_on_another_road(chain):
    """Since 0.9.0 the default turns every kept extra future onto a fork where that leaves the path (#10:
    at least half of the extra futures on another road), and `synthtraj generate` has the config's
    defaults."""
    from synthtraj.cli import generate

    cfg = GeneratorConfig()
    assert (cfg.fork_share, cfg.lateral_accel) == (1.0, 2.0)
    import tomllib
    from click.testing import CliRunner

    from synthtraj.settings import apply

    printed = CliRunner().invoke(generate, ["--print-config"]).output  # what a run without flags generates
    assert apply(GeneratorConfig(), tomllib.loads(printed)["generator"], "printed") == cfg
    extra = _extra_futures(SMALL, chain, 200)
    assert len(extra) > 50
    off = np.mean([_off_own_path(f, own) > SMALL.lane_width for f, own, _ in extra])
    assert off > 0.5
    on, total = np.sum([_on_road(f, m) for f, _, m in extra], axis=0)
    assert on / total > 0.97
    # fork_share 0 alone gives 0.8.0's continuations: without forks the turn limit is idle
    cont = [generate_sample(replace(SMALL, fork_share=0.0, **kw), chain, 0, i) for i in range(40)
            for kw in ({}, {"lateral_accel": 3.0})]
    assert all(np.array_equal(a.futures, b.futures) and np.array_equal(a.map, b.map)
               for a, b in zip(cont[::2], cont[1::2]))
    assert sum(len(s.futures) for s in cont) > len(cont)


def test_continuations_are_other_speeds_of_the_chain(chain):
    """With fork_share 0 the extra futures continue the chain from a point of the own future (the paper's
    mechanism): they keep its heading within a few degrees, differ from it by at least min_future_sep at
    the end, and stay on a road."""
    cont = _extra_futures(replace(SMALL, fork_share=0.0, pull_away=False), chain, 200)
    assert len(cont) > 10
    ends = np.array([np.linalg.norm(f[-1] - own[-1]) for f, own, _ in cont])
    assert (ends >= SMALL.min_future_sep - 1e-3).all()

    def bearing(f):
        d = f[-1] - f[-11]
        return np.degrees(np.arctan2(d[0], d[1]))

    turn = np.abs([(bearing(f) - bearing(own) + 180) % 360 - 180 for f, own, _ in cont])
    assert np.median(turn) < 10
    on, total = np.sum([_on_road(f, m) for f, _, m in cont], axis=0)
    assert on / total > 0.97


def test_forks_keep_the_continuations_count(chain):
    """With forks (fork_share 1) the tries kept are the ones continuations would keep, each on its fork where
    that leaves the path, else the continuation itself: futures per sample as without forks (so the speeds
    over every future stay), the past and own future paired, most extra futures on another road, every future
    on a road of the noise-free map."""
    base = replace(SMALL, fork_share=0.0)
    fb = replace(SMALL, fork_share=1.0)
    a = [s for s, _ in build_samples(base, chain, 0, range(200))]
    b = [s for s, _ in build_samples(fb, chain, 0, range(200))]
    assert all(np.array_equal(x.past, y.past) and np.array_equal(x.futures[0], y.futures[0])
               for x, y in zip(a, b))
    assert base.to_dict()["fork_fallback"] is True  # recorded as before the setting was deleted
    same = np.mean([len(x.futures) == len(y.futures) for x, y in zip(a, b)])
    assert same > 0.97 and sum(len(s.futures) for s in b) > 250
    extra = _extra_futures(fb, chain, 200)
    off = np.array([_off_own_path(f, own) > SMALL.lane_width for f, own, _ in extra])
    assert off.mean() > 0.5
    by_slot = {(i, tuple(np.round(f[-1], 3))) for i, s in enumerate(a) for f in s.futures[1:]}
    # near the own path, by this test's straight prolongation of it (the generator measures against the
    # vehicle's road, which may bend: a 20 % margin); of moving vehicles (a standing one's path points
    # anywhere)
    stayed = [(i, f) for i, s in enumerate(b) for f in s.futures[1:]
              if np.linalg.norm(s.futures[0, -1] - s.past[0]) > 1
              and _off_own_path(f, s.futures[0]) <= 0.8 * SMALL.lane_width]
    # continuations, as without forks
    assert stayed and all((i, tuple(np.round(f[-1], 3))) in by_slot for i, f in stayed)
    on, total = np.sum([_on_road(f, m) for f, _, m in extra], axis=0)
    assert on / total > 0.97


def test_branching_one_is_a_road_without_intersections(chain):
    cfg = replace(SMALL, branching=1, unreachable=False)
    for i in range(20):
        s, plan = build_sample(cfg, chain, 2, i)
        assert len(s.futures) == 1 and s.tags["branches"] == "1"
        roads = [a for (label, _), arrays in plan.strokes.items() if label == 1 for a in arrays]
        assert sum(len(a) for a in roads) == 1  # one road polyline: the vehicle's


@pytest.mark.parametrize("maps", ["fitted", "paper"])
def test_paired_switches(chain, maps):
    """A switch changes only its own feature: every other draw of a sample stays the same, with fitted maps
    (the real window a map's reach is drawn from stays too) and with the paper's."""
    from synthtraj.generator.maps import ROAD

    cfg = replace(SMALL, maps=maps)

    def built(c, i):
        return build_sample(c, chain, 9, i)

    for i in range(12):
        s, plan = built(cfg, i)
        quiet, quiet_plan = built(replace(cfg, lidar_noise=False), i)  # same trajectories and noise-free map
        np.testing.assert_array_equal(s.past, quiet.past)
        np.testing.assert_array_equal(s.futures, quiet.futures)
        assert s.tags == quiet.tags
        if maps == "paper":
            np.testing.assert_array_equal(draw(plan), quiet.map)
        else:  # the same cut plan: the noise only turns pixels to background
            np.testing.assert_array_equal(draw(plan), draw(quiet_plan))
            assert ((s.map > 0) <= (quiet.map > 0)).all() and (s.map[s.map > 0] == quiet.map[s.map > 0]).all()
        alone, alone_plan = built(replace(cfg, unreachable=False, lidar_noise=False), i)  # same road, futures
        np.testing.assert_array_equal(s.past, alone.past)
        np.testing.assert_array_equal(s.futures, alone.futures)
        full, part = draw(plan), draw(alone_plan)
        assert ((part == ROAD) <= (full > 0)).all()  # its roads are the full map's, less the unreachable ones
        assert ((alone.map == ROAD) <= (quiet.map > 0)).all()  # and so is the shown map
        assert alone.tags["branches"] == s.tags["branches"] and alone.tags["unreachable"] == "0"
        centred = built(replace(cfg, shift=False), i)[0]  # the trajectory stays, the map moves
        np.testing.assert_array_equal(s.past, centred.past)
        np.testing.assert_array_equal(s.futures, centred.futures)
        assert s.tags == centred.tags


def test_a_chain_without_noise_windows_is_refused(chain):
    """A chain fitted on no track of 60 points has neither tracker-noise windows nor window speeds: generate
    says so, naming match_speeds for the second."""
    from synthtraj.generator.chain import ChainConfig, MarkovChain
    from synthtraj.generator.samples import check_chain

    rng = np.random.default_rng(0)
    short = MarkovChain.fit([np.cumsum(rng.normal(0.5, 0.1, (40, 2)), axis=0) for _ in range(20)],
                            ChainConfig(clusters=4, n_init=1))
    assert len(short.noise.starts) == 0 and len(short.window_speeds) == 0
    with pytest.raises(SynthtrajError, match="no tracker-noise windows"):
        check_chain(SMALL, short)
    check_chain(SMALL, chain)


def test_every_switch_keeps_the_other_draws():
    """Paired switches: turning a stage off (or on) leaves the words of every other stage, and of every other
    field of its own stage, as they were for every sample; a stage switched off draws nothing."""
    from synthtraj.generator.samples import stage_draws

    base = stage_draws(SMALL, 3, list(range(50)))
    for switch in ("lidar_noise", "shift", "unreachable", "match_speeds", "pull_away"):
        other = stage_draws(replace(SMALL, **{switch: not getattr(SMALL, switch)}), 3, list(range(50)))
        assert set(base) - set(other) <= {"noise", "shift", "unreachable"}
        for stage, fields in other.items():
            for name, values in fields.items():
                np.testing.assert_array_equal(values, base[stage][name], err_msg=f"{switch}: {stage}.{name}")


def test_smooth_motion_makes_speed_changes_last(chain):
    """bank.smooth_motion: the chain's spliced speeds and headings averaged over the noise window (a steady
    trend stays, 1.2 s swings go, headings across the +-pi wrap are averaged unwrapped); in generated samples
    the speed change of one second then goes on in the next (compare's speed_persistence, KITTI 0.78) where
    the spliced chain motion's undo themselves."""
    from synthtraj.generator.bank import smooth_motion
    from synthtraj.reports.compare import measure_tracks, share

    trend = np.linspace(0.5, 1.5, 200)[None]  # m/step: a steady acceleration
    wobble = 0.3 * np.sin(np.arange(200) * 2 * np.pi / 12)[None]  # 1.2 s speed swings
    heading = np.full((1, 200), np.pi - 0.01) + 0.02 * (np.arange(200) % 2)  # +-0.01 about pi, wrapped
    speed, h = smooth_motion(trend + wobble, (heading + np.pi) % (2 * np.pi) - np.pi, 31)
    inner = slice(20, 180)
    assert np.abs(speed - trend)[:, inner].max() < 0.15 * np.abs(wobble).max()  # 1/8 left of the swings
    np.testing.assert_allclose(np.cos(h[:, inner]), -1, atol=1e-3)
    same = smooth_motion(trend, heading, 1)
    assert same[0] is trend and same[1] is heading  # window 1: unchanged
    samples = [s for s, _ in build_samples(SMALL, chain, 4, range(500))]
    tracks = np.stack([np.concatenate([s.past, s.futures[0]]) for s in samples])
    persistence = measure_tracks(tracks, [""] * len(tracks)).values["speed_persistence"]
    assert share("speed_persistence", persistence) > 0.5


def _speeds(samples) -> np.ndarray:
    """Mean speed (m/s) of each sample's past + own future."""
    own = np.stack([np.concatenate([s.past, s.futures[0]]) for s in samples])
    return np.linalg.norm(np.diff(own, axis=1), axis=-1).mean(axis=1) * 10


def test_matched_speeds_follow_the_real_windows(chain):
    """--match-speeds: the samples' 6 s mean speeds follow the chain's real window speeds (KITTI train's)
    closer than the chain's long run does: the quantiles of 300 samples within a fraction of those of the
    real windows, and closer to them than with uniform first pieces. With the paper's maps only the vehicle's
    motion changes: the same lane tags (fitted maps take a real map window of the vehicle's speed)."""
    matched = [s for s, _ in build_samples(SMALL, chain, 5, range(300))]
    uniform = [s for s, _ in build_samples(replace(SMALL, match_speeds=False), chain, 5, range(300))]
    q = np.linspace(0.05, 0.95, 19)
    real = np.quantile(chain.window_speeds * 10, q)
    err = [np.abs(np.quantile(_speeds(x), q) - real).mean() for x in (matched, uniform)]
    assert err[0] < 1.0 and err[0] < 0.7 * err[1]  # m/s
    paper = [replace(SMALL, maps="paper", match_speeds=m) for m in (True, False)]
    tags = [[s.tags["lanes"] for s, _ in build_samples(cfg, chain, 5, range(100))] for cfg in paper]
    assert tags[0] == tags[1]


def test_standing_vehicles_get_futures_that_pull_away(chain):
    """--pull-away: a vehicle that stands through its past gets extra futures that go (they end at least
    min_future_sep from the standing own future) where without it its continuations stand too and are
    dropped; moving vehicles keep the same futures either way."""
    on = [s for s, _ in build_samples(SMALL, chain, 6, range(300))]
    off = [s for s, _ in build_samples(replace(SMALL, pull_away=False), chain, 6, range(300))]
    standing = [i for i, s in enumerate(on) if np.linalg.norm(np.diff(s.past, axis=0), axis=1).max() < 0.1]
    assert len(standing) > 50
    extra_on = sum(len(on[i].futures) - 1 for i in standing)
    extra_off = sum(len(off[i].futures) - 1 for i in standing)
    assert extra_on > 0.5 * len(standing) and extra_off < 0.1 * len(standing)
    for i in standing:
        for f in on[i].futures[1:]:
            assert np.linalg.norm(f[-1] - on[i].futures[0, -1]) >= SMALL.min_future_sep - NOISE_SEP
    moving = [i for i, s in enumerate(on) if np.linalg.norm(np.diff(s.past, axis=0), axis=1).min() > 0.3]
    assert len(moving) > 30
    for i in moving:
        np.testing.assert_array_equal(on[i].futures, off[i].futures)
        np.testing.assert_array_equal(on[i].map, off[i].map)


def test_distance_to_path_is_the_nearest_segment_distance():
    from synthtraj.generator.samples import _distance_to_path

    rng = np.random.default_rng(3)
    path = np.cumsum(rng.normal(size=(4, 12, 2)), axis=1)  # (n, m, 2) metres
    points = rng.normal(scale=4.0, size=(4, 5, 2))
    got = _distance_to_path(points, path)
    for i in range(4):
        for k in range(5):
            p, best = points[i, k], np.inf
            for a, b in zip(path[i, :-1], path[i, 1:]):  # point-to-segment, one segment at a time
                t = np.clip(np.dot(p - a, b - a) / max(np.dot(b - a, b - a), 1e-12), 0, 1)
                best = min(best, float(np.linalg.norm(p - (a + t * (b - a)))))
            assert got[i, k] == pytest.approx(best, abs=1e-9)
    # a point on the path is at distance 0; one beside a straight path at its offset
    line = np.stack([np.zeros(5), np.arange(5.0)], axis=1)[None]
    np.testing.assert_allclose(_distance_to_path(np.array([[[0.0, 2.5], [3.0, 1.0], [0.0, 7.0]]]), line),
                               [[0.0, 3.0, 3.0]], atol=1e-12)
