"""Bring your own data: track tables (CSV/Parquet), AV2 scenarios, filters, provenance, the public API, and
the equivalence of a KITTI export with `--format kitti`. Fixtures are written by the tests themselves."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

import synthtraj
from synthtraj import datasets
from synthtraj.cli import cli
from synthtraj.generator.chain import MarkovChain
from synthtraj.generator.samples import kitti_sample
from synthtraj.reports.inspection import check_dir
from synthtraj.sources import kitti, tracks
from synthtraj.store.shards import ShardReader

HEADER = ["scene", "track_id", "t", "x", "y", "class"]


def run(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


def one_line_error(res, *needles: str) -> None:
    assert res.exit_code == 2, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), res.output
    for n in needles:
        assert n in lines[0], lines[0]


def wiggly(n: int, seed: int, speed: float = 1.0) -> np.ndarray:
    """(n, 2) metres: a vehicle-like track at ~speed m/step."""
    rng = np.random.default_rng(seed)
    h = np.cumsum(rng.normal(0, 0.05, n - 1))
    rho = np.clip(speed + np.cumsum(rng.normal(0, 0.03, n - 1)), 0.05, 3)
    return np.vstack([[0.0, 0.0], np.cumsum(rho[:, None] * np.stack([np.cos(h), np.sin(h)], 1), 0)])


def write_csv(path: Path, rows: list[list], header=HEADER) -> Path:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)
    return path


def track_rows(scene: str, tid: str, xy: np.ndarray, t0: float = 0.0, hz: float = 10.0, cls="car") -> list:
    return [[scene, tid, t0 + i / hz, x, y, cls] for i, (x, y) in enumerate(xy)]


# ------------------------------------------------------------------------------------------------- tables
def test_aliases_resampling_and_gap_split(tmp_path):
    xy = wiggly(41, 0)  # 2 s at 20 Hz
    rows = [["s", "7", i / 20, x, y, "Car"] for i, (x, y) in enumerate(xy)]
    rows += [["s", "8", i / 10, i, 0.0, "Car"] for i in range(10)]
    rows += [["s", "8", 3.0 + i / 10, i, 0.0, "Car"] for i in range(5)]  # 2 s gap: a second piece
    f = write_csv(
        tmp_path / "a.csv", rows, ["scenario_id", "track_id", "t", "position_x", "position_y", "object_type"]
    )
    found, files, has_class = tracks.load_tracks(f)
    assert files == [f] and has_class
    assert [(t.video, t.track, len(t.xy)) for t in found] == [("s", "7", 21), ("s", "8", 10), ("s", "8#1", 5)]
    np.testing.assert_allclose(found[0].xy, xy[::2])  # 20 Hz -> every other point
    assert found[0].cls == "Car"


def test_timestep_needs_hz_and_mixed_units(tmp_path):
    f = write_csv(
        tmp_path / "a.csv", [["1", i, i * 0.5, 0.0] for i in range(70)], ["track_id", "frame", "x", "y"]
    )
    with pytest.raises(synthtraj_errors(), match="give --hz"):
        tracks.load_tracks(f)
    (t,), _, has_class = tracks.load_tracks(f, tracks.TableConfig(hz=5.0))
    assert not has_class and t.video == "a" and len(t.xy) == 139  # 5 Hz -> 10 Hz over 13.8 s
    g = write_csv(tmp_path / "b.csv", [["1", 0, 0, 0.0, 0.0]], ["track_id", "t", "timestep", "x", "y"])
    with pytest.raises(synthtraj_errors(), match="mixed units"):
        tracks.load_tracks(g)


def synthtraj_errors():
    from synthtraj.errors import DataError

    return DataError


def drop_t(rows: list) -> list:
    return [x[:2] + x[3:] for x in rows]


@pytest.mark.parametrize(
    "mutate, needles",
    [
        (drop_t, ["missing column t"]),
        (lambda r: r[:5] + [r[5][:3] + ["nan"] + r[5][4:]] + r[6:], ["row 6, column x: NaN or inf"]),
        (lambda r: r[:5] + [r[4]] + r[5:], ["row 6: duplicated (track, t)"]),
        (lambda r: r[:4] + [r[5], r[4]] + r[6:], ["row 6: non-monotonic (track, t)"]),
        (
            lambda r: r[:3] + [r[3][:3] + ["abc"] + r[3][4:]] + r[4:],
            ["row 4, column x: 'abc' is not a number"],
        ),
    ],
)
def test_bad_tables_one_line_nothing_written(tmp_path, mutate, needles):
    rows = track_rows("s", "1", wiggly(80, 1))
    header = drop_t([HEADER])[0] if mutate is drop_t else HEADER
    f = write_csv(tmp_path / "bad.csv", mutate(rows), header)
    for cmd in (
        ["fit-chain", f, "-o", tmp_path / "c.npz"],
        ["convert", f, "-o", tmp_path / "out", "--no-map"],
    ):
        one_line_error(run(*cmd), "bad.csv", *needles)
    assert not (tmp_path / "c.npz").exists() and not (tmp_path / "out").exists()


def test_empty_selection_and_classes(tmp_path):
    f = write_csv(tmp_path / "p.csv", track_rows("s", "1", wiggly(80, 2), cls="pedestrian"))
    one_line_error(run("fit-chain", f, "-o", tmp_path / "c.npz"), "empty selection", "--classes vehicles")
    res = run("fit-chain", f, "-o", tmp_path / "c.npz", "--classes", "Pedestrian", "--clusters", "4")
    assert res.exit_code == 0, res.output
    assert "format:               tracks" in res.output and "classes:              Pedestrian" in res.output
    one_line_error(run("fit-chain", f, "-o", tmp_path / "d.npz", "--split", "train"), "--split")


def test_stationary_filter_cuts_parked_stretches():
    moving = wiggly(60, 3, speed=1.0)  # 10 m/s
    parked = moving[-1] + np.random.default_rng(0).normal(0, 0.03, (40, 2))  # tracker jitter, ~0.4 m/s
    xy = np.vstack([moving, parked, parked[-1] + np.cumsum(np.full((30, 2), 0.7), 0)])
    pieces = datasets.still_split(xy, 1.0)
    assert len(pieces) == 2 and 50 <= len(pieces[0]) <= 60 and 20 <= len(pieces[1]) <= 30
    assert datasets.still_split(parked, 1.0) == [] and len(datasets.still_split(xy, 0.0)[0]) == len(xy)


# ------------------------------------------------------------------------------------------------- maps
def write_map(maps: Path, scene: str, img: np.ndarray, origin=(0.0, 0.0), res=0.5, **extra) -> None:
    maps.mkdir(exist_ok=True)
    cv2.imwrite(str(maps / f"{scene}.png"), img)
    side = {"origin": list(origin), "resolution": res, "shape": list(img.shape), **extra}
    (maps / f"{scene}.json").write_text(json.dumps(side))


def test_convert_tracks_with_sidecar_map_and_no_map(tmp_path):
    d = tmp_path / "data"
    d.mkdir()
    xy = np.stack([np.full(80, 1000.0), 2000.0 + np.arange(80) * 1.0], 1)  # north at 10 m/s, far from 0
    write_csv(d / "drive.csv", track_rows("s1", "1", xy))
    img = np.zeros((200, 100), np.uint8)  # 1 m/px, origin (950, 1950): x 950..1050, y 1950..2150
    img[:, 45:55] = 1  # road x 995..1005
    img[:, 55:57] = 5  # sidewalk x 1005..1007, as value 5 in this dataset's labels
    write_map(d / "maps", "s1", img, (950.0, 1950.0), 1.0, labels={"1": "road", "5": "sidewalk"})
    res = run("convert", d, "-o", tmp_path / "out", "--name", "fleet")
    assert res.exit_code == 0, res.output
    r = ShardReader(tmp_path / "out")
    assert len(r) == 20 and check_dir(tmp_path / "out") == []
    s = r[0]
    assert s.source == "fleet" and s.tags["scene"] == "s1" and s.tags["protocol"] == "clean"
    np.testing.assert_allclose(s.past[-1], 0) and np.testing.assert_allclose(
        s.futures[0][-1], [0, 40], atol=1e-4
    )
    assert s.map[200, 180] == 1 and s.map[200, 180 + 12] == 2 and s.map[200, 180 + 30] == 0  # 1 m px -> 2 px
    meta = r.manifest["metadata"]
    assert meta["source"] == "fleet" and meta["format"] == "tracks"
    assert set(meta["sources_sha256"]) == {"drive.csv", "maps/s1.png", "maps/s1.json"}
    # sidecar and PNG must agree; an unreadable PNG is named
    write_map(d / "maps", "s1", img, (950.0, 1950.0), 1.0, labels={"1": "road"})
    one_line_error(run("convert", d, "-o", tmp_path / "o2"), "s1.png", "value 5", "not in the labels")
    (d / "maps" / "s1.json").write_text(json.dumps({"origin": [0, 0], "resolution": 1, "shape": [10, 10]}))
    one_line_error(run("convert", d, "-o", tmp_path / "o2"), "s1.png", "sidecar s1.json says 10 x 10")
    (d / "maps" / "s1.png").write_bytes(b"not a png")
    one_line_error(run("convert", d, "-o", tmp_path / "o2"), "s1.png", "unreadable map")
    assert not (tmp_path / "o2").exists()
    res = run("convert", d, "-o", tmp_path / "o3", "--no-map")
    assert res.exit_code == 0, res.output
    s = ShardReader(tmp_path / "o3")[3]
    assert not s.map.any() and s.tags["map"] == "none" and s.source == "data"


# ------------------------------------------------------------------------------------------------- AV2
def write_scenario(root: Path, sid: str, x0: float = 0.0) -> Path:
    """An AV2-like scenario: focal vehicle F along +x at 10 m/s, a parked vehicle P (jitter), a pedestrian W;
    a drivable strip |y| < 5 m and a pedestrian crossing at x 60..64."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    d = root / sid
    d.mkdir(parents=True)
    rng = np.random.default_rng(len(sid))
    ts = np.arange(110)
    parts = {
        "F": ("vehicle", np.stack([x0 + ts * 1.0, 0.3 * np.sin(ts / 15)], 1), 3),
        "P": ("vehicle", np.stack([x0 + 30 + rng.normal(0, 0.02, 110), 8 + rng.normal(0, 0.02, 110)], 1), 1),
        "W": ("pedestrian", np.stack([x0 + 20 + ts * 0.1, -6 + 0 * ts], 1), 1),
    }
    cols = {
        k: []
        for k in (
            "observed",
            "track_id",
            "object_type",
            "object_category",
            "timestep",
            "position_x",
            "position_y",
            "heading",
            "scenario_id",
            "focal_track_id",
            "city",
        )
    }
    for tid, (kind, xy, cat) in parts.items():
        for t, (x, y) in zip(ts, xy):
            for k, v in zip(
                cols, (bool(t < 50), tid, kind, cat, int(t), float(x), float(y), 0.0, sid, "F", "PIT")
            ):
                cols[k].append(v)
    pq.write_table(pa.table(cols), d / f"scenario_{sid}.parquet")

    def pts(a):
        return [{"x": float(x), "y": float(y), "z": 0.0} for x, y in a]

    m = {
        "drivable_areas": {
            "1": {
                "id": 1,
                "area_boundary": pts([[x0 - 100, -5], [x0 + 300, -5], [x0 + 300, 5], [x0 - 100, 5]]),
            }
        },
        "pedestrian_crossings": {
            "2": {
                "id": 2,
                "edge1": pts([[x0 + 60, -5], [x0 + 60, 5]]),
                "edge2": pts([[x0 + 64, -5], [x0 + 64, 5]]),
            }
        },
        "lane_segments": {},
    }
    (d / f"log_map_archive_{sid}.json").write_text(json.dumps(m))
    return d


@pytest.fixture()
def av2_root(tmp_path) -> Path:
    pytest.importorskip("pyarrow", reason="AV2 scenarios are Parquet: pip install 'synthtraj[parquet]'")
    root = tmp_path / "av2"
    write_scenario(root, "aaa")
    write_scenario(root, "bbb", x0=5000.0)
    return root


def test_av2_tracks_windows_and_raster(av2_root, tmp_path):
    assert datasets.detect(av2_root) == "av2" and datasets.detect(av2_root / "aaa") == "av2"
    res = run("convert", av2_root, "-o", tmp_path / "all", "--classes", "vehicles", "--crossings", "label")
    assert res.exit_code == 0, res.output
    assert "no sidewalk layer" in res.output
    r = ShardReader(tmp_path / "all")
    assert len(r) == 2 * 2 * 50  # 2 scenarios x (F, P) x 110 - 60 starts; the pedestrian is filtered out
    assert {r[i].tags["track"] for i in range(len(r))} == {"F", "P"} and r[0].source == "av2"
    s = r[29]  # F, start 29: present = timestep 48, x = 48 m
    assert s.tags["scenario"] == "aaa" and s.tags["focal"] == "true" and s.tags["city"] == "PIT"
    assert s.map[180 + 2 * 8, 180] == 1 and s.map[180 + 2 * 8, 180 + 2 * 8] == 0  # road ahead, off-road aside
    assert (
        s.map[180 + 2 * 14, 180] == 3 and not (s.map == 2).any()
    )  # the crossing 12..16 m ahead, no sidewalk
    assert r.manifest["metadata"]["filters"]["classes"] == "vehicles"
    res = run("convert", av2_root, "-o", tmp_path / "focal", "--focal-only")
    assert res.exit_code == 0, res.output
    r = ShardReader(tmp_path / "focal")
    assert len(r) == 2 and [r[i].tags["scenario"] for i in range(2)] == ["aaa", "bbb"]
    s = r[1]  # present at the last observed timestep (49), future 50..89
    np.testing.assert_allclose(
        s.futures[0][-1, 1], np.linalg.norm([40, 0.3 * (np.sin(89 / 15) - np.sin(49 / 15))]), atol=0.3
    )
    assert s.map[180 + 2 * 13, 180] == 1  # crossings default to road


def test_av2_fit_chain_filters_parked_and_records_provenance(av2_root, tmp_path):
    out = tmp_path / "c.npz"
    res = run("fit-chain", av2_root, "-o", out, "--clusters", "4")
    assert res.exit_code == 0, res.output
    ch = MarkovChain.load(out)
    prov = ch.meta["provenance"]
    assert prov == {"format": "av2", "classes": "vehicles", "min_speed": "1", "still_time": "1"}
    assert ch.meta["tracks"] == 2  # the parked vehicle is cut away entirely, the pedestrian is no vehicle
    assert len(ch.meta["sources"]) == 4 and all(len(v) == 64 for v in ch.meta["sources"].values())
    res = run("fit-chain", av2_root, "-o", out, "--clusters", "4", "--min-speed", "0", "--classes", "all")
    assert res.exit_code == 0 and MarkovChain.load(out).meta["tracks"] == 6
    res = run("fit-chain", av2_root, "-o", out, "--clusters", "4", "--focal-only")
    assert res.exit_code == 0 and MarkovChain.load(out).meta["provenance"]["focal_only"] == "true"
    (av2_root / "bbb" / "log_map_archive_bbb.json").write_text("{")
    one_line_error(
        run("convert", av2_root, "-o", tmp_path / "x"), "log_map_archive_bbb.json", "unreadable map"
    )
    assert not (tmp_path / "x").exists()


def test_parquet_missing_pyarrow_names_the_extra(tmp_path, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_pyarrow(name, *a, **k):
        if name.startswith("pyarrow"):
            raise ImportError(name)
        return real_import(name, *a, **k)

    (tmp_path / "t.parquet").write_bytes(b"PAR1")
    monkeypatch.setattr(builtins, "__import__", no_pyarrow)
    one_line_error(
        run("fit-chain", tmp_path / "t.parquet", "-o", tmp_path / "c.npz"),
        "t.parquet",
        "pip install 'synthtraj[parquet]'",
    )


# ------------------------------------------------------------------------------------------------- API
def test_public_api(tmp_path):
    assert set(synthtraj.__all__) == {"fit_chain", "write_samples", "WorldMap"}
    xs = [wiggly(90, s) for s in range(6)]
    chain = synthtraj.fit_chain(xs, clusters=5, seed=1)
    assert chain.config.clusters == 5 and chain.meta["tracks"] == 6
    img = np.zeros((400, 400), np.uint8)
    img[:, :] = 1
    wm = synthtraj.WorldMap(img, (-100.0, -100.0), 0.5)
    m = synthtraj.write_samples(tmp_path / "s", xs[:2], name="mine", maps=wm)
    r = ShardReader(tmp_path / "s")
    assert m["count"] == len(r) == 60 and r[0].source == "mine" and r[0].map[180, 180] == 1


# ----------------------------------------------------------------------------------------- KITTI equivalence
def export_kitti(root: Path, split: str, out: Path, parquet: bool = False, drives=None) -> Path:
    """The KITTI tracks of a split (or of some of its drives) as a track table (t in seconds for CSV, frame
    at 10 Hz for Parquet)."""
    out.mkdir(parents=True, exist_ok=True)
    found = [t for t in kitti.load_tracks(root, split) if drives is None or int(t.video) in drives]
    scene = np.concatenate([[t.video] * len(t.xy) for t in found])
    tid = np.concatenate([[t.track] * len(t.xy) for t in found])
    cls = np.concatenate([[t.cls] * len(t.xy) for t in found])
    frame = np.concatenate([np.arange(len(t.xy)) for t in found])
    xy = np.concatenate([t.xy for t in found])
    if parquet:
        import pyarrow as pa
        import pyarrow.parquet as pq

        pq.write_table(
            pa.table(
                {
                    "scenario_id": scene,
                    "track_id": tid,
                    "frame": frame,
                    "position_x": xy[:, 0],
                    "position_y": xy[:, 1],
                    "object_type": cls,
                }
            ),
            out / "kitti.parquet",
        )
    else:
        write_csv(
            out / "kitti.csv",
            [[s, k, f / 10, x, y, c] for s, k, f, (x, y), c in zip(scene, tid, frame, xy.tolist(), cls)],
        )
    return out


def same_chain(a: MarkovChain, b: MarkovChain) -> None:
    np.testing.assert_array_equal(a.centroids, b.centroids)
    np.testing.assert_array_equal(a.members, b.members)
    np.testing.assert_array_equal(a.member_start, b.member_start)
    for ta, tb in zip(a.tables, b.tables, strict=True):
        np.testing.assert_array_equal(ta.states, tb.states)
        np.testing.assert_array_equal(ta.counts, tb.counts)
    # the same chain; maps only from a KITTI folder
    assert a.with_maps(None).sha256 == b.with_maps(None).sha256


@pytest.mark.kitti
@pytest.mark.parametrize("parquet", [False, True], ids=["csv", "parquet"])
def test_kitti_export_fits_the_same_chain(kitti_root, tmp_path, parquet):
    if parquet:
        pytest.importorskip("pyarrow", reason="Parquet tables need pyarrow: pip install 'synthtraj[parquet]'")
    table = export_kitti(kitti_root, "train", tmp_path / "t", parquet)
    ref = tmp_path / "ref.npz"
    assert run("fit-chain", kitti_root, "-o", ref, "--format", "kitti").exit_code == 0
    out = tmp_path / "c.npz"
    args = ["--hz", "10"] if parquet else []
    res = run("fit-chain", table, "-o", out, "--min-speed", "0", *args)
    assert res.exit_code == 0, res.output
    same_chain(MarkovChain.load(ref), MarkovChain.load(out))
    assert MarkovChain.load(out).meta["provenance"]["format"] == "tracks"
    # a table has no maps
    assert MarkovChain.load(ref).maps is not None and MarkovChain.load(out).maps is None


@pytest.mark.kitti
def test_kitti_export_converts_to_the_same_samples(kitti_root, tmp_path):
    """The first four test drives (761 windows, 175 zeroed by mantra) through --format tracks."""
    drives = kitti.TEST_DRIVES[:4]
    table = export_kitti(kitti_root, "test", tmp_path / "t", drives=drives)
    for drive in drives:
        img = cv2.imread(str(kitti.map_path(kitti_root, drive)), cv2.IMREAD_UNCHANGED)
        write_map(table / "maps", f"{drive:04d}", img)  # origin 0, 0.5 m/px, default labels: KITTI's maps
    res = run("convert", table, "-o", tmp_path / "c", "--protocol", "mantra")
    assert res.exit_code == 0, res.output
    b = ShardReader(tmp_path / "c")
    ref = kitti.iter_windows(kitti_root, "test", "mantra")  # what convert --format kitti writes, in order
    n = 0
    for i, win in zip(range(len(b)), ref):
        sa, sb = kitti_sample(i, win, "test", "mantra"), b[i]
        assert (sa.tags["video"], sa.tags["track"], sa.tags["start"]) == (
            sb.tags["scene"],
            sb.tags["track"],
            sb.tags["start"],
        )
        np.testing.assert_array_equal(sa.past, sb.past)
        np.testing.assert_array_equal(sa.futures, sb.futures)
        np.testing.assert_array_equal(sa.map, sb.map)
        n += sa.tags["zeroed"] == "true"
    assert len(b) > 500 and n > 0 and int(next(ref).video) not in drives  # every window of the 4 drives
    assert b[0].source == "t" and b.manifest["metadata"]["protocol"] == "mantra"


def test_readme_example_csv_reads(tmp_path):
    text = (Path(__file__).parents[1] / "README.md").read_text()
    block = text.split("```csv\n", 1)[1].split("```", 1)[0]
    (tmp_path / "ex.csv").write_text(block)
    found, _, has_class = tracks.load_tracks(tmp_path / "ex.csv")
    assert has_class and [(t.video, t.track, len(t.xy), t.cls) for t in found] == [
        ("drive_01", "7", 3, "car"),
        ("drive_01", "9", 1, "pedestrian"),
    ]
