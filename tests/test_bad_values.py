"""Input that parses but is wrong or hostile: every case ends as one line `error: …` naming the file or flag,
exit code 2, no traceback, its inputs byte-identical and no output left behind; where the unit was only a
guess, stating it (--time-unit, --xy-unit, a Parquet timestamp column) makes the same input work.

Classes: units (ns/us/ms times, mm coordinates, Parquet timestamp/duration), rows far apart in time,
non-finite and huge coordinates (tables, AV2, KITTI), chain damage (bit flips, truncation), outputs over
inputs (every command), JSON depth and CSV field bombs, the workers cap, a broken stderr.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from test_cli_chain import _videos
from test_datasets import track_rows, wiggly, write_csv, write_scenario
from test_kitti import write_kitti_folder
from test_predictor_data import make_shards

from synthtraj import safety
from synthtraj.cli import cli
from synthtraj.errors import ChainError, DataError
from synthtraj.generator.chain import ChainConfig, MarkovChain
from synthtraj.sources import tracks

ROOT = Path(__file__).resolve().parents[1]
FIT = ["--clusters", "4"]


# ------------------------------------------------------------------------------------------------- helpers
def run(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


def snapshot(*roots: Path) -> dict[str, str]:
    """{path: sha256} of every file under (or at) roots."""
    files = [p for r in roots for p in ([r] if r.is_file() else sorted(r.rglob("*"))) if p.is_file()]
    return {str(p): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}


def refused(args: list, inputs: list[Path], needles: list[str], absent: list[Path] = ()) -> str:
    """Run a command that must fail: exit 2, one `error:` line holding every needle, no traceback, inputs
    byte-identical, nothing at `absent`. Returns the line."""
    before = snapshot(*inputs)
    res = run(*args)
    lines = res.output.strip().splitlines()
    assert res.exit_code == 2, res.output
    assert len(lines) == 1 and lines[0].startswith("error: "), res.output
    assert "Traceback" not in res.output
    assert res.exception is None or isinstance(res.exception, SystemExit), res.exception
    for n in needles:
        assert n in lines[0], lines[0]
    assert snapshot(*inputs) == before
    for p in absent:
        assert not p.exists(), p
    return lines[0]


def table(path: Path, n_tracks: int = 4, t_scale: float = 1.0, xy_scale: float = 1.0, n: int = 80) -> Path:
    """A CSV of vehicle-like tracks at 10 Hz (~10 m/s), times multiplied by t_scale, x/y by xy_scale."""
    rows = []
    for k in range(n_tracks):
        rows += track_rows("s", str(k), wiggly(n, k) * xy_scale, t0=5.0 * k)
    for r in rows:
        r[2] = r[2] * t_scale
    return write_csv(path, rows)


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> Path:
    return table(tmp_path_factory.mktemp("good") / "good.csv")


def tracks_of(path: Path, **config) -> list:
    return tracks.load_tracks(path, tracks.TableConfig(**config))[0]


def same_tracks(a: list, b: list) -> None:
    assert [(t.video, t.track) for t in a] == [(t.video, t.track) for t in b]
    for x, y in zip(a, b):
        np.testing.assert_allclose(x.xy, y.xy, atol=1e-9)


# ------------------------------------------------------------------------------------------------- units
@pytest.mark.parametrize("unit, scale", [("ns", 1e9), ("us", 1e6), ("ms", 1e3)])
def test_time_unit_guessed_refused_then_stated(tmp_path, good, unit, scale):
    f = table(tmp_path / "t.csv", t_scale=scale)
    for cmd, out in ((["fit-chain", f, "-o", tmp_path / "c.npz", *FIT], tmp_path / "c.npz"),
                     (["convert", f, "-o", tmp_path / "out", "--no-map"], tmp_path / "out")):
        refused(cmd, [f], ["t.csv", "column t", "median time step", f"--time-unit {unit}"], [out])
    same_tracks(tracks_of(f, time_unit=unit), tracks_of(good))
    res = run("fit-chain", f, "-o", tmp_path / "c.npz", "--time-unit", unit, *FIT)
    assert res.exit_code == 0, res.output


def test_epoch_nanoseconds_keep_their_precision(tmp_path, good):
    f = table(tmp_path / "t.csv", t_scale=1e9)
    rows = [line.split(",") for line in f.read_text().splitlines()[1:]]
    for r in rows:
        r[2] = str(1_700_000_000_000_000_000 + int(float(r[2])))
    write_csv(f, [[c.strip() for c in r] for r in rows])
    same_tracks(tracks_of(f, time_unit="ns"), tracks_of(good))


def test_millimetres_refused_then_stated(tmp_path, good):
    f = table(tmp_path / "mm.csv", xy_scale=1000)
    outs = [tmp_path / "c.npz", tmp_path / "o"]
    for cmd in (["fit-chain", f, "-o", outs[0], *FIT], ["convert", f, "-o", outs[1], "--no-map"]):
        refused(cmd, [f], ["mm.csv", "columns x, y", "m/s", "--xy-unit"], outs)
    same_tracks(tracks_of(f, xy_unit="mm"), tracks_of(good))
    res = run("convert", f, "-o", tmp_path / "o", "--no-map", "--xy-unit", "mm")
    assert res.exit_code == 0, res.output


def test_unit_options_apply_to_tables_only(tmp_path):
    kitti = write_kitti_folder(tmp_path / "kitti", videos=_videos())
    refused(["fit-chain", kitti, "-o", tmp_path / "c.npz", "--xy-unit", "cm"], [kitti], ["--xy-unit"])
    rows = [["1", i, i * 0.5, 0.0] for i in range(70)]
    f = write_csv(tmp_path / "a.csv", rows, ["track_id", "frame", "x", "y"])
    refused(["fit-chain", f, "-o", tmp_path / "c.npz", "--hz", "5", "--time-unit", "ms"], [f],
            ["a.csv", "--time-unit applies to a t column"])


def _parquet(path: Path, good: Path, kind: str) -> Path:
    pa = pytest.importorskip("pyarrow")
    import pyarrow.parquet as pq

    rows = [line.split(",") for line in good.read_text().splitlines()[1:]]
    ns = np.array([round(float(r[2]) * 1e9) for r in rows], np.int64)
    t = (pa.array(ns + 1_700_000_000 * 10**9, pa.timestamp("ns")) if kind == "timestamp"
         else pa.array(ns // 1000, pa.duration("us")))
    cols = {"scene": [r[0] for r in rows], "track_id": [r[1] for r in rows], "t": t,
            "x": [float(r[3]) for r in rows], "y": [float(r[4]) for r in rows]}
    pq.write_table(pa.table(cols), path)
    return path


@pytest.mark.parametrize("kind", ["timestamp", "duration"])
def test_parquet_time_column_carries_its_unit(tmp_path, good, kind):
    f = _parquet(tmp_path / "t.parquet", good, kind)
    same_tracks(tracks_of(f), tracks_of(good))
    refused(["fit-chain", f, "-o", tmp_path / "c.npz", "--time-unit", "ms"], [f],
            ["t.parquet", "column t", "own unit"], [tmp_path / "c.npz"])


# ------------------------------------------------------------------------------------------------- gaps
def test_rows_far_apart_in_time(tmp_path, good):
    f = write_csv(tmp_path / "far.csv", [["s", "1", 0.0, 0.0, 0.0, "car"], ["s", "1", 1e9, 5.0, 0.0, "car"]])
    for cmd in (["fit-chain", f, "-o", tmp_path / "c.npz"], ["convert", f, "-o", tmp_path / "o", "--no-map"]):
        refused(cmd, [f], ["far.csv", "column t", "median time step"], [tmp_path / "c.npz", tmp_path / "o"])
    # among plausible tracks the far pair is a gap: split there, nothing interpolated over it
    rows = [line.split(",") for line in good.read_text().splitlines()[1:]]
    rows += [["s", "far", "0", "0", "0", "car"], ["s", "far", "1e9", "5", "0", "car"]]
    g = write_csv(tmp_path / "mixed.csv", rows)
    found = tracks_of(g)
    assert [len(t.xy) for t in found if t.track.startswith("far")] == [1, 1]
    assert run("fit-chain", g, "-o", tmp_path / "c.npz", *FIT).exit_code == 0


def test_resampling_bounded_before_allocating(tmp_path, monkeypatch):
    f = write_csv(tmp_path / "slow.csv", [["s", "1", 2.0 * i, i, 0.0, "car"] for i in range(50)])  # 0.5 Hz
    assert len(tracks_of(f)[0].xy) == 981
    monkeypatch.setattr(tracks, "MAX_POINTS", 500)
    with pytest.raises(DataError, match=r"slow\.csv: column t: resampling to 10 Hz would make 981 points"):
        tracks_of(f)


# ------------------------------------------------------------------------------------------------- values
@pytest.mark.parametrize("col, value, needles", [
    (3, "inf", ["row 2, column x: NaN or inf"]),
    (4, "-nan", ["row 2, column y: NaN or inf"]),
    (2, "nan", ["row 2, column t: NaN or inf"]),
    (3, "1e27", ["row 2, column x", "beyond 100 km", "--xy-unit"]),
    (4, "-2e5", ["row 2, column y", "beyond 100 km"]),
])
def test_non_finite_and_huge_values_in_a_table(tmp_path, good, col, value, needles):
    rows = [line.split(",") for line in good.read_text().splitlines()[1:]]
    rows[1][col] = value
    f = write_csv(tmp_path / "v.csv", rows)
    for cmd in (["fit-chain", f, "-o", tmp_path / "c.npz"], ["convert", f, "-o", tmp_path / "o", "--no-map"]):
        refused(cmd, [f], ["v.csv", *needles], [tmp_path / "c.npz", tmp_path / "o"])


def test_a_jump_of_kilometres_is_no_vehicle_motion(tmp_path, good):
    rows = [line.split(",") for line in good.read_text().splitlines()[1:]]
    rows[40][3] = str(float(rows[40][3]) + 5000)
    f = write_csv(tmp_path / "jump.csv", rows)
    refused(["fit-chain", f, "-o", tmp_path / "c.npz"], [f], ["jump.csv", "row 41", "m/s", "tracker glitch"])


def test_av2_scenario_with_huge_coordinates(tmp_path):
    pa = pytest.importorskip("pyarrow")
    import pyarrow.parquet as pq

    write_scenario(tmp_path / "scen", "aaa")
    f = tmp_path / "scen" / "aaa" / "scenario_aaa.parquet"
    t = pq.read_table(f)
    x = t.column("position_x").to_numpy().copy()
    x[5] = 1e27
    pq.write_table(t.set_column(t.column_names.index("position_x"), "position_x", pa.array(x)), f)
    scen = tmp_path / "scen"
    for cmd in (["fit-chain", scen, "-o", tmp_path / "c.npz"], ["convert", scen, "-o", tmp_path / "o"]):
        refused(cmd, [tmp_path / "scen"], ["scenario_aaa.parquet", "row 6, column position_x", "beyond"],
                [tmp_path / "c.npz", tmp_path / "o"])


@pytest.mark.parametrize("point, value, needles", [
    ([1e27, 3.0], None, ["beyond 100 km"]),
    ([3.0, -4e5], None, ["beyond 100 km"]),
    (None, 2000.0, ["m/s from the point before", "not vehicle motion"]),
])
def test_kitti_file_with_huge_coordinates(tmp_path, point, value, needles):
    videos = _videos()
    key = next(iter(videos))
    xy = np.array(videos[key]["track_0"]["trajectory"], np.float64)  # (2, T)
    if point is not None:
        xy[:, 30] = point
    else:
        xy[0, 30:] += value
    videos[key]["track_0"]["trajectory"] = xy.tolist()
    kitti = write_kitti_folder(tmp_path / "kitti", videos=videos)
    for cmd in (["fit-chain", kitti, "-o", tmp_path / "c.npz"],
                ["convert", kitti, "-o", tmp_path / "o", "--split", "train"]):
        refused(cmd, [kitti], ["kitti_dataset.json", f"{key}/track_0", "point 30", *needles],
                [tmp_path / "c.npz", tmp_path / "o"])


def test_fit_chain_never_writes_a_chain_its_readers_refuse(tmp_path, monkeypatch):
    import synthtraj.generator.chain as chain_mod

    xy = [wiggly(80, k) for k in range(4)]
    chain = MarkovChain.fit(xy, ChainConfig(clusters=4))
    monkeypatch.setattr(chain_mod, "_checked_speeds", lambda *args: (_ for _ in ()).throw(
        ChainError("window_speeds is not a vector of speeds in 0..10 m/step")))
    with pytest.raises(ChainError, match=r"c\.npz: not written: .*window_speeds.*metres at 10 Hz"):
        chain.save(tmp_path / "c.npz")
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------------------------------------- chains
@pytest.fixture(scope="module")
def small_chain(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("chain") / "c.npz"
    MarkovChain.fit([wiggly(70, k) for k in range(3)], ChainConfig(clusters=3)).save(path)
    return path


def _loads_same_or_one_line(path: Path, ref: MarkovChain) -> str:
    try:
        c = MarkovChain.load(path)
    except ChainError as e:
        msg = str(e)
        assert msg.startswith(f"{path}: ") and "\n" not in msg, msg
        return "refused"
    assert c.sha256 == ref.sha256
    for name, arr in ref._arrays().items():
        np.testing.assert_array_equal(c._arrays()[name], arr)
    return "identical"


def test_chain_bit_flip_sweep(small_chain, tmp_path):
    data = small_chain.read_bytes()
    ref = MarkovChain.load(small_chain)
    f = tmp_path / "flip.npz"
    outcome = {"refused": 0, "identical": 0}
    for pos in np.linspace(0, len(data) - 1, 400).astype(int):
        b = bytearray(data)
        b[pos] ^= 1 << (pos % 8)
        f.write_bytes(bytes(b))
        outcome[_loads_same_or_one_line(f, ref)] += 1
    assert outcome["refused"] >= 300, outcome  # the zip CRC and the content digest catch nearly all


def test_chain_zip_header_damage(small_chain, tmp_path):
    """Every member's zip headers: the "encrypted" flag (RuntimeError in zipfile), an unknown compression
    method (NotImplementedError) and a flipped deflate byte (zlib.error) are each one ChainError line."""
    import zipfile

    data = small_chain.read_bytes()
    ref = MarkovChain.load(small_chain)
    with zipfile.ZipFile(small_chain) as z:
        local = [i.header_offset for i in z.infolist()]
    central = [i for i in range(len(data)) if data.startswith(b"PK\x01\x02", i)]
    f = tmp_path / "zip.npz"
    edits = [(o + 6, 0x01) for o in local] + [(o + 8, 0x60) for o in local]  # flag bit 0; method 8 -> 104
    edits += [(o + 8, 0x01) for o in central] + [(o + 10, 0x60) for o in central]
    edits += [(o + 40, 0x04) for o in local]  # inside the name or the deflate stream
    for pos, mask in edits:
        b = bytearray(data)
        b[pos] ^= mask
        f.write_bytes(bytes(b))
        assert _loads_same_or_one_line(f, ref) in ("refused", "identical")


def test_chain_truncation_and_damage_one_line_through_the_cli(small_chain, tmp_path):
    data = small_chain.read_bytes()
    f = tmp_path / "cut.npz"
    for n in np.linspace(0, len(data) - 1, 40).astype(int):
        f.write_bytes(data[:n])
        assert _loads_same_or_one_line(f, MarkovChain.load(small_chain)) == "refused"
    refused(["inspect", f], [f], ["cut.npz", "chain file"])
    refused(["generate", "-o", tmp_path / "g", "--chain", f, "--n", "2"], [f], ["cut.npz"], [tmp_path / "g"])
    b = bytearray(data)  # a flip inside the compressed meta stream: zlib, never a traceback
    b[len(b) // 2] ^= 0x10
    f.write_bytes(bytes(b))
    refused(["inspect", f], [f], ["cut.npz", "corrupt chain file"])


def test_chain_of_unknown_version(small_chain, tmp_path):
    with np.load(small_chain) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["version"] = np.int64(99)
    f = tmp_path / "v99.npz"
    np.savez_compressed(f, **arrays)
    refused(["inspect", f], [f], ["v99.npz", "chain file version 99", "reads versions"])


# ------------------------------------------------------------------------------------------------- outputs
def test_fit_chain_output_over_its_input(tmp_path, good):
    kitti = write_kitti_folder(tmp_path / "kitti", videos=_videos())
    refused(["fit-chain", kitti, "-o", kitti / "kitti_dataset.json"], [kitti],
            ["-o/--output", "kitti_dataset.json"])
    refused(["fit-chain", kitti, "-o", kitti / "chain.npz"], [kitti], ["inside the input folder"],
            [kitti / "chain.npz"])
    f = tmp_path / "t.csv"
    f.write_bytes(good.read_bytes())
    refused(["fit-chain", f, "-o", f], [f], ["is the input"])
    (tmp_path / "link.npz").symlink_to(f)  # a symlink resolves to the input
    refused(["fit-chain", f, "-o", tmp_path / "link.npz"], [f], ["link.npz", "is the input"])
    (tmp_path / "k2").symlink_to(kitti, target_is_directory=True)
    refused(["fit-chain", tmp_path / "k2", "-o", kitti / "c.npz"], [kitti], ["inside the input folder"])


def test_inspect_and_compare_outputs_over_their_inputs(tmp_path, small_chain):
    shards = make_shards(tmp_path / "syn", 6)
    real = make_shards(tmp_path / "real", 6, "kitti", n_futures=1)
    shard = next(shards.glob("shard-*.mcap"))
    refused(["inspect", shards, "--foxglove", shard], [shards], ["--foxglove", "inside the input folder"])
    refused(["inspect", shards, "--png", shards / "grid.png"], [shards], ["--png"], [shards / "grid.png"])
    chain = tmp_path / "c.npz"
    chain.write_bytes(small_chain.read_bytes())
    refused(["inspect", chain, "--png", chain], [chain], ["--png", "is the input"])
    refused(["compare", real, shards, "--png", real / "r.png"], [real, shards], ["--png"], [real / "r.png"])
    refused(["compare", real, shards, "--json", shards / "r.json"], [real, shards], ["--json"],
            [shards / "r.json"])


def test_convert_and_generate_outputs_over_their_inputs(tmp_path, good, small_chain):
    d = tmp_path / "in"
    d.mkdir()
    f = d / "t.csv"
    f.write_bytes(good.read_bytes())
    refused(["convert", d, "-o", d / "out", "--no-map"], [d], ["-o/--output", "inside the input folder"],
            [d / "out"])
    refused(["convert", f, "-o", d, "--no-map", "--overwrite"], [d], ["holds the input"])
    chain = tmp_path / "g" / "c.npz"
    chain.parent.mkdir()
    chain.write_bytes(small_chain.read_bytes())
    refused(["generate", "--chain", chain, "-o", chain.parent, "--n", "2", "--overwrite"], [chain.parent],
            ["holds the input"])
    refused(["generate", "--chain", chain, "-o", chain / "x", "--n", "2"], [chain.parent], ["-o/--output"])


def test_check_outputs_allows_siblings(tmp_path):
    (tmp_path / "in").mkdir()
    safety.check_outputs([tmp_path / "in"], files={"-o": tmp_path / "in.npz"},
                         folders={"-x": tmp_path / "out"})
    safety.check_outputs([tmp_path / "t.csv"], files={"-o": tmp_path / "c.npz"})
    safety.check_outputs([None], folders={"-o": tmp_path / "o"})


# ------------------------------------------------------------------------------------------------- bombs
def test_json_depth_bombs(tmp_path, good):
    deep = "[" * 200_000 + "]" * 200_000
    kitti = write_kitti_folder(tmp_path / "kitti", videos=_videos())
    (kitti / "kitti_dataset.json").write_text(deep)
    refused(["fit-chain", kitti, "-o", tmp_path / "c.npz"], [kitti],
            ["kitti_dataset.json", "nested too deeply"])
    d = tmp_path / "tab"
    (d / "maps").mkdir(parents=True)
    (d / "t.csv").write_bytes(good.read_bytes())
    import cv2

    cv2.imwrite(str(d / "maps" / "s.png"), np.ones((10, 10), np.uint8))
    (d / "maps" / "s.json").write_text('{"origin": ' + deep + "}")
    refused(["convert", d, "-o", tmp_path / "o"], [d], ["s.json", "nested too deeply"], [tmp_path / "o"])
    pytest.importorskip("pyarrow")
    write_scenario(tmp_path / "scen", "aaa")
    (tmp_path / "scen" / "aaa" / "log_map_archive_aaa.json").write_text(deep)
    refused(["convert", tmp_path / "scen", "-o", tmp_path / "o"], [tmp_path / "scen"],
            ["log_map_archive_aaa.json", "nested too deeply"], [tmp_path / "o"])


def test_csv_field_bomb(tmp_path, good):
    rows = [line.split(",") for line in good.read_text().splitlines()[1:]]
    rows[3][5] = "x" * 200_000
    f = write_csv(tmp_path / "big.csv", rows)
    refused(["fit-chain", f, "-o", tmp_path / "c.npz"], [f], ["big.csv", "line 5", "131072 characters"])


# ------------------------------------------------------------------------------------------------- resources
def test_workers_capped_with_a_note(tmp_path, monkeypatch):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0})
    assert safety.cap_workers(8) == (1, "--workers 8: capped at the 1 CPUs available")
    assert safety.cap_workers(1) == (1, None)
    res = run("generate", "-o", tmp_path / "g", "--n", "2", "--shard-size", "2", "--workers", "8")
    assert res.exit_code == 0, res.output
    assert "note: --workers 8: capped at the 1 CPUs available" in res.stderr


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": str(ROOT)}


def test_broken_stderr_does_not_end_a_run(tmp_path):
    out = tmp_path / "g"
    cmd = [sys.executable, "-m", "synthtraj.cli", "generate", "-o", str(out), "--n", "6", "--shard-size", "2",
           "--workers", "1"]
    with open("/dev/full", "w") as full:
        res = subprocess.run(cmd, stderr=full, stdout=subprocess.PIPE, text=True, env=_env(), timeout=120,
                             check=False)
        bad = subprocess.run([*cmd[:4], str(out), "--n", "0"], stderr=full, stdout=subprocess.PIPE, text=True,
                             env=_env(), timeout=120, check=False)
    assert res.returncode == 0, res.stdout
    assert "6 samples, 3 shards" in res.stdout and "stderr could not be written" in res.stdout
    check = run("inspect", out, "--check")
    assert check.exit_code == 0 and "ok, every shard matches" in check.output
    # a refused run with a broken stderr: exit 2 and its error line on stdout
    assert bad.returncode == 2 and bad.stdout.startswith("error: ") and len(bad.stdout.splitlines()) == 1
