"""KITTI adapter (synthtraj.sources.kitti): small synthetic MANTRA-format folders, and the real data when
present."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from synthtraj.errors import KittiError
from synthtraj.generator.chain import ChainConfig, MarkovChain, default_chain
from synthtraj.geometry import from_canonical
from synthtraj.sources import kitti

MAP_SHAPE = (200, 240)  # rows (2y), cols (2x): a 120 m x 100 m world


def straight(n: int, start=(20.0, 30.0), step=(1.0, 0.5)) -> list[list[float]]:
    """[[x...], [y...]] of a straight track of n points (the JSON layout)."""
    xy = np.asarray(start) + np.arange(n)[:, None] * np.asarray(step)
    return xy.T.tolist()


def write_kitti_folder(root: Path, lengths=(70, 65), videos: dict | None = None, maps: bool = True) -> Path:
    """A MANTRA-format folder: every drive of both splits with straight tracks of the given lengths, plus one
    flat single-point track; maps with a road (1), a sidewalk (2), a building (3) and vegetation (4)."""
    root.mkdir(parents=True, exist_ok=True)
    data = {}
    for drive in kitti.SPLITS["all"]:
        tracks = {
            f"track_{i}": {"trajectory": straight(n), "cls": "Car", "start": 0, "end": n - 1}
            for i, n in enumerate(lengths)
        }
        tracks["track_9"] = {"trajectory": [5.0, 6.0], "cls": "Pedestrian", "start": 3, "end": 3}
        data[kitti.video_key(drive)] = tracks
    data.update(videos or {})
    (root / kitti.JSON_NAME).write_text(json.dumps(data))
    if maps:
        (root / "maps").mkdir(exist_ok=True)
        img = np.zeros(MAP_SHAPE, dtype=np.uint8)
        img[:, 100:140] = 1
        img[:, 140:150] = 2
        img[:, 150:170] = 3
        img[:, 170:190] = 4
        for drive in kitti.SPLITS["all"]:
            cv2.imwrite(str(kitti.map_path(root, drive)), img)
    return root


@pytest.fixture()
def folder(tmp_path) -> Path:
    return write_kitti_folder(tmp_path / "kitti")


def test_load_tracks_keeps_single_points_and_filters_classes(folder):
    tracks = kitti.load_tracks(folder, "test")
    assert len(tracks) == 3 * len(kitti.TEST_DRIVES)
    assert [t.video for t in tracks[:3]] == ["0001"] * 3 and [t.track for t in tracks[:3]] == ["0", "1", "9"]
    assert tracks[0].xy.shape == (70, 2) and tracks[2].xy.shape == (1, 2)
    np.testing.assert_allclose(tracks[0].xy[1], [21.0, 30.5])
    cars = kitti.load_tracks(folder, "train", classes=("Car",))
    assert len(cars) == 2 * len(kitti.TRAIN_DRIVES) and {t.cls for t in cars} == {"Car"}
    assert kitti.resolve_classes("vehicles") == ("Car", "Van", "Truck")
    assert kitti.resolve_classes("all") is None and kitti.resolve_classes("Car, Van") == ("Car", "Van")


def test_window_counts_and_order(folder):
    assert kitti.count_windows(folder, "train") == (10 + 5) * 16
    assert kitti.count_windows(folder, "test") == (10 + 5) * 8
    wins = list(kitti.iter_windows(folder, "test"))
    assert len(wins) == 120
    assert [(w.video, w.track, w.start) for w in wins[:12:5]] == [
        ("0001", "0", 0),
        ("0001", "0", 5),
        ("0001", "1", 0),
    ]
    w = wins[0]
    assert w.past.shape == (20, 2) and w.future.shape == (40, 2) and w.past.dtype == np.float32
    assert w.map.shape == (360, 360) and w.map.dtype == np.uint8 and not w.zeroed


def test_window_is_canonical_and_map_crop_is_aligned(folder):
    w = next(kitti.iter_windows(folder, "train"))
    step = np.hypot(1.0, 0.5)
    np.testing.assert_allclose(w.past[-1], [0, 0], atol=1e-5)
    np.testing.assert_allclose(w.past[-5], [0, -4 * step], atol=1e-5)
    np.testing.assert_allclose(w.future[:, 0], 0, atol=1e-4)
    np.testing.assert_allclose(w.future[-1], [0, 40 * step], atol=1e-4)
    assert set(np.unique(w.map)) <= {0, 1, 2}  # building (3) and vegetation (4) became background
    # Every crop pixel shows the world pixel of the same point (present at (39, 39.5) m, heading (1, 0.5)).
    origin = np.array([39.0, 39.5])
    angle = -np.pi / 2 - np.arctan2(-0.5, -1.0)
    rows, cols = np.mgrid[0:360:9, 0:360:9]
    canon = np.stack([(cols - 180) / 2, (rows - 180) / 2], -1).reshape(-1, 2)
    world = np.round(from_canonical(canon, origin, angle) * 2).astype(int)
    inside = (
        (world[:, 0] >= 0) & (world[:, 0] < MAP_SHAPE[1]) & (world[:, 1] >= 0) & (world[:, 1] < MAP_SHAPE[0])
    )
    lut = np.array([0, 1, 2, 0, 0])
    src = cv2.imread(str(kitti.map_path(folder, 5)), cv2.IMREAD_UNCHANGED)
    expect = np.where(inside, lut[src[np.clip(world[:, 1], 0, 199), np.clip(world[:, 0], 0, 239)]], 0)
    agree = (w.map[rows.ravel(), cols.ravel()] == expect).mean()
    assert agree > 0.97  # all but the pixels on label edges (rounding ties)
    assert (w.map == 1).sum() > 1000 and (w.map == 2).sum() > 100


def test_mantra_protocol_zeroes_still_past_and_its_future(tmp_path):
    still = np.full((2, 80), 30.0)
    still[:, 20:] += np.arange(60) * 1.5  # parked for 2 s, then drives off
    root = write_kitti_folder(
        tmp_path / "k",
        lengths=(61,),
        videos={kitti.video_key(1): {"track_0": {"trajectory": still.tolist(), "cls": "Car"}}},
    )
    mantra = list(kitti.iter_windows(root, "test", "mantra", with_maps=False))
    clean = list(kitti.iter_windows(root, "test", "clean", with_maps=False))
    assert mantra[0].zeroed and not clean[0].zeroed
    assert np.all(mantra[0].past == 0) and np.all(mantra[0].future == 0)
    assert np.abs(clean[0].future).max() > 10  # the real future moves
    assert not mantra[-1].zeroed  # a moving past is not zeroed
    assert mantra[0].map is None


def test_window_count_rule_is_strict():
    assert kitti.window_count(60) == 0 and kitti.window_count(61) == 1 and kitti.window_count(1) == 0


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda p: p / "absent", "absent: no such folder"),
        (lambda p: p, "no kitti_dataset.json"),
    ],
)
def test_missing_folder_or_json(tmp_path, make, match):
    with pytest.raises(KittiError, match=match):
        kitti.load_tracks(make(tmp_path), "train")


def test_missing_maps(tmp_path):
    root = write_kitti_folder(tmp_path / "k", maps=False)
    assert len(kitti.load_tracks(root, "train")) > 0  # tracks alone need no maps
    with pytest.raises(KittiError, match="no maps/ folder"):
        kitti.iter_windows(root, "train")
    (root / "maps").mkdir()
    with pytest.raises(KittiError, match="drive_0005_sync_map.png: map file missing"):
        kitti.iter_windows(root, "train")
    assert len(list(kitti.iter_windows(root, "train", with_maps=False))) == 15 * 16


def test_malformed_json(tmp_path):
    root = write_kitti_folder(tmp_path / "k")
    (root / "kitti_dataset.json").write_text('{"video_": [1, 2')
    with pytest.raises(KittiError, match="kitti_dataset.json: malformed JSON"):
        kitti.load_tracks(root, "train")
    (root / "kitti_dataset.json").write_text("[1, 2]")
    with pytest.raises(KittiError, match="kitti_dataset.json: expected an object"):
        kitti.load_tracks(root, "train")


@pytest.mark.parametrize(
    ("trajectory", "match"),
    [
        ([[0.0, float("nan"), 2.0], [0.0, 1.0, 2.0]], "track_5: trajectory holds NaN or inf"),
        ([[0.0, 1.0, 2.0], [0.0, float("inf"), 2.0]], "track_5: trajectory holds NaN or inf"),
        ([[0.0, 1.0], [0.0, 1.0], [3.0, 4.0]], "track_5: trajectory must be"),
        ("abc", "track_5: trajectory"),
        ([], "track_5: trajectory must be"),
    ],
)
def test_bad_track(tmp_path, trajectory, match):
    videos = {kitti.video_key(9): {"track_5": {"trajectory": trajectory, "cls": "Car"}}}
    root = write_kitti_folder(tmp_path / "k", videos=videos)
    with pytest.raises(KittiError, match=match):
        kitti.load_tracks(root, "train")
    assert kitti.load_tracks(root, "test")  # the bad track is in a train drive only


def test_missing_drive(tmp_path):
    root = write_kitti_folder(tmp_path / "k")
    data = json.loads((root / "kitti_dataset.json").read_text())
    del data[kitti.video_key(52)]
    (root / "kitti_dataset.json").write_text(json.dumps(data))
    with pytest.raises(KittiError, match="drive 0052 of the test split is missing"):
        kitti.load_tracks(root, "test")


def test_tracks_too_short_for_any_window(tmp_path):
    root = write_kitti_folder(tmp_path / "k", lengths=(60, 30))
    assert kitti.count_windows(root, "test") == 0
    with pytest.raises(KittiError, match="no track of the test split is long enough"):
        kitti.iter_windows(root, "test")


def test_bad_split_and_protocol(folder):
    with pytest.raises(KittiError, match="--split"):
        kitti.load_tracks(folder, "val")
    with pytest.raises(KittiError, match="--protocol"):
        kitti.iter_windows(folder, "test", protocol="other")


# ------------------------------------------------------------------ real data (SYNTHTRAJ_KITTI)


@pytest.mark.kitti
def test_real_split_counts(kitti_root):
    assert kitti.count_windows(kitti_root, "train") == 8613
    assert kitti.count_windows(kitti_root, "test") == 2907
    tracks = kitti.load_tracks(kitti_root, "all")
    assert sum(len(t.xy) == 1 for t in tracks) == 2  # the two flat single-point tracks, kept


@pytest.mark.kitti
def test_real_test_windows_mantra_and_clean(kitti_root):
    mantra = list(kitti.iter_windows(kitti_root, "test", "mantra"))
    assert len(mantra) == 2907 and sum(w.zeroed for w in mantra) == 356
    assert all(np.all(w.future == 0) for w in mantra if w.zeroed)
    clean = list(kitti.iter_windows(kitti_root, "test", "clean", with_maps=False))
    assert not any(w.zeroed for w in clean)
    moving = [i for i, w in enumerate(mantra) if not w.zeroed]
    np.testing.assert_array_equal(mantra[moving[0]].future, clean[moving[0]].future)
    labels = np.unique(np.stack([w.map for w in mantra[::50]]))
    assert set(labels) <= {0, 1, 2} and {1, 2} <= set(labels)


def _mantra_window(points: np.ndarray, count: int, scene: np.ndarray):
    """Independent re-statement of MANTRA's TrackDataset loop body (its int() crop, cv2 rotation matrices)."""
    past, future = points[count : count + 20].copy(), points[count + 20 : count + 60].copy()
    origin = past[-1]
    past, future = past - origin, future - origin
    v = past[-5]
    deg = np.rad2deg(np.arccos(np.clip(v @ np.array([0, -1]) / np.linalg.norm(v), -1, 1)))
    deg = deg if v[0] > 0 else -deg
    m = cv2.getRotationMatrix2D((0, 0), deg, 1)
    clip = scene[
        int(origin[1]) * 2 - 180 : int(origin[1]) * 2 + 180,
        int(origin[0]) * 2 - 180 : int(origin[0]) * 2 + 180,
    ]
    crop = cv2.warpAffine(
        clip, cv2.getRotationMatrix2D((180, 180), deg, 1), (360, 360), borderValue=0, flags=cv2.INTER_NEAREST
    )
    return (
        cv2.transform(past.reshape(-1, 1, 2), m).squeeze(),
        cv2.transform(future.reshape(-1, 1, 2), m).squeeze(),
        crop,
    )


@pytest.mark.kitti
def test_real_windows_match_mantra_loader(kitti_root):
    data = json.loads((kitti_root / "kitti_dataset.json").read_text())
    scene = kitti.load_map(kitti_root, 5)
    wins = [w for w in kitti.iter_windows(kitti_root, "train", "clean") if w.video == "0005"]
    checked = 0
    for w in wins[::7]:
        points = np.array(data[kitti.video_key(5)][f"track_{w.track}"]["trajectory"]).T
        o = points[w.start + 19]
        if not (
            180 <= 2 * int(o[1]) <= scene.shape[0] - 180 and 180 <= 2 * int(o[0]) <= scene.shape[1] - 180
        ):
            continue  # MANTRA's slicing breaks at the map border; ours pads with background
        if np.linalg.norm(points[w.start + 15] - o) == 0:
            continue
        past, future, crop = _mantra_window(points, w.start, scene)
        np.testing.assert_allclose(w.past, past, atol=1e-4)
        np.testing.assert_allclose(w.future, future, atol=1e-4)
        # MANTRA crops at int(origin) * 2, up to 2 px off the exact centre: the crops agree but for edges.
        assert (w.map == crop).mean() > 0.9
        checked += 1
    assert checked >= 5


@pytest.mark.kitti
def test_shipped_default_chain_matches_a_refit(kitti_root):
    tracks = kitti.load_tracks(kitti_root, "train", classes=kitti.VEHICLES)
    refit = MarkovChain.fit([t.xy for t in tracks], ChainConfig(clusters=80, order=2, seed=0))
    shipped = default_chain()
    assert shipped.config == refit.config
    np.testing.assert_allclose(shipped.centroids, refit.centroids, rtol=1e-6, atol=1e-9)
    np.testing.assert_array_equal(shipped.member_start, refit.member_start)
    for a, b in zip(shipped.tables, refit.tables, strict=True):
        np.testing.assert_array_equal(a.states, b.states)
        np.testing.assert_array_equal(a.counts, b.counts)
    assert shipped.summary()["sources"] == kitti.source_hashes(kitti_root)


def test_val_drives_are_carved_out_of_train(folder, tmp_path):
    train = kitti.count_windows(folder, "train")
    fit = list(kitti.iter_windows(folder, "train", val_drives=(14, 91), with_maps=False))
    val = list(kitti.iter_windows(folder, "val", val_drives=(91, 14), with_maps=False))
    assert {w.video for w in val} == {"0014", "0091"} and not {w.video for w in fit} & {"0014", "0091"}
    assert len(fit) + len(val) == train and len(val) == 2 * 15
    with pytest.raises(KittiError, match="--val-drives 1: not a train drive"):
        kitti.load_tracks(folder, "train", val_drives=(1,))
    with pytest.raises(KittiError, match="--val-drives applies"):
        kitti.load_tracks(folder, "test", val_drives=(14,))
    with pytest.raises(KittiError, match="--split val needs --val-drives"):
        kitti.load_tracks(folder, "val")
    from click.testing import CliRunner

    from synthtraj.cli import cli

    r = CliRunner().invoke(cli, ["convert", str(folder), "--split", "val", "--val-drives", "14,91", "-o",
                                 str(tmp_path / "val")])
    assert r.exit_code == 0, r.output
    m = json.loads((tmp_path / "val" / "manifest.json").read_text())
    assert m["metadata"]["split"] == "val" and m["metadata"]["val_drives"] == [14, 91]
    r = CliRunner().invoke(cli, ["convert", str(folder), "--split", "train", "--val-drives", "14,x", "-o",
                                 str(tmp_path / "bad")])
    assert r.exit_code == 2 and r.output.startswith("error: --val-drives") and not (tmp_path / "bad").exists()
