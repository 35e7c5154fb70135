"""Synthetic samples and datasets: frame, futures on their roads, augmentations, determinism, resume."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from synthtraj.chain import default_chain
from synthtraj.errors import SynthtrajError
from synthtraj.files import temp_name
from synthtraj.maps import draw
from synthtraj.samples import GeneratorConfig, build_sample, convert_kitti, generate_dataset, generate_sample
from synthtraj.shards import MANIFEST, ShardReader, check_dir, shard_name

SMALL = GeneratorConfig(bank_size=256, bank_steps=300)  # a small bank keeps the tests fast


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
    assert counts[1] > 0 and counts[2:].sum() > 20 and counts[5] > 0
    for s, _ in samples:
        ends = s.futures[:, -1]
        d = np.linalg.norm(ends[:, None] - ends[None], axis=-1) + np.eye(len(ends)) * 1e9
        assert d.min() >= SMALL.min_future_sep - 1e-3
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
    """Real KITTI vehicles sit ~1.5 m on the -x side of their road's centre (the driver's right in this
    frame); the shift reproduces that, and --no-shift centres them."""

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

    shifted, centred = offsets(SMALL), offsets(replace(SMALL, shift=False))
    assert np.median(shifted) < -0.8 and (shifted < 0).mean() > 0.8
    assert abs(np.median(centred)) < 0.6


def test_augmentation_switches(chain):
    plain = replace(SMALL, lidar_noise=False, unreachable=False, max_futures=1)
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
                {"two_lane_prob": 1.5}, {"sidewalk_max": -1}]:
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
    # an interrupted run: one shard lost, a temp file left; --resume rewrites only what is missing
    (b / shard_name(1)).unlink()
    (b / MANIFEST).unlink()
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
    from synthtraj.samples import build_samples, generate_samples
    from synthtraj.shards import encode

    batch = build_samples(SMALL, chain, 4, range(30, 70))
    for k in (0, 7, 23, 39):
        alone, plan = build_sample(SMALL, chain, 4, 30 + k)
        assert encode(alone) == encode(batch[k][0])
        assert plan.strokes.keys() == batch[k][1].strokes.keys()
    streamed = list(generate_samples(SMALL, chain, 4, 30, 70))
    assert [encode(s) for s in streamed] == [encode(s) for s, _ in batch]
    shuffled = build_samples(SMALL, chain, 4, [55, 31, 55])
    assert encode(shuffled[0][0]) == encode(batch[25][0]) == encode(shuffled[2][0])
