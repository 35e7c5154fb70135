"""`synthtraj fit-chain` and `synthtraj inspect CHAIN`: summaries, the cluster PNG, and every bad input."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from test_kitti import write_kitti_folder

from synthtraj.cli import cli
from synthtraj.generator.chain import MarkovChain
from synthtraj.sources import kitti


def _wiggly(n: int, seed: int) -> list[list[float]]:
    """[[x...], [y...]]: a random vehicle-like track of n points."""
    rng = np.random.default_rng(seed)
    h = np.cumsum(rng.normal(0, 0.05, n - 1)) + rng.uniform(-np.pi, np.pi)
    rho = np.clip(1.0 + np.cumsum(rng.normal(0, 0.05, n - 1)), 0.05, 3)
    steps = rho[:, None] * np.stack([np.cos(h), np.sin(h)], 1)
    return np.vstack([[50.0, 50.0], 50.0 + np.cumsum(steps, 0)]).T.tolist()


def _videos(n_points: int = 80, **extra) -> dict:
    videos = {}
    for i, drive in enumerate(kitti.TRAIN_DRIVES):
        tracks = {f"track_{j}": {"trajectory": _wiggly(n_points, 10 * i + j), "cls": "Car"} for j in range(2)}
        tracks["track_7"] = {
            "trajectory": [1.0, 2.0],
            "cls": "Van",
        }  # a flat single point, like the real file
        videos[kitti.video_key(drive)] = tracks
    videos.update(extra)
    return videos


@pytest.fixture()
def folder(tmp_path) -> Path:
    return write_kitti_folder(tmp_path / "kitti", videos=_videos())


def run(*args: str):
    return CliRunner().invoke(cli, [str(a) for a in args])


def assert_one_line_error(result, *needles: str) -> None:
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    assert "Traceback" not in result.output
    for needle in needles:
        assert needle in lines[0], lines[0]


def test_fit_chain_then_inspect(folder, tmp_path):
    out = tmp_path / "chain.npz"
    res = run("fit-chain", folder, "-o", out, "--clusters", "6", "--order", "2", "--seed", "3")
    assert res.exit_code == 0, res.output
    assert "clusters:             6" in res.output and "order:                2" in res.output
    assert "tracks:               48" in res.output and "time:" in res.output  # 16 drives x 3 tracks
    assert "split:                train" in res.output and "classes:              vehicles" in res.output
    chain = MarkovChain.load(out)
    assert chain.config.clusters == 6 and chain.config.seed == 3
    assert chain.summary()["tracks_used"] == 32  # single points skipped
    png = tmp_path / "clusters.png"
    res = run("inspect", out, "--png", png)
    assert res.exit_code == 0, res.output
    assert f"sha256:               {chain.sha256}" in res.output
    img = cv2.imread(str(png))
    assert img is not None and img.shape == (600, 900, 3) and len(np.unique(img.reshape(-1, 3), axis=0)) > 6


def test_fit_chain_needs_no_maps(tmp_path):
    root = write_kitti_folder(tmp_path / "k", videos=_videos(), maps=False)
    res = run("fit-chain", root, "-o", tmp_path / "c.npz", "--clusters", "4", "--classes", "Car")
    assert res.exit_code == 0, res.output
    assert "tracks:               32" in res.output
    assert "maps:                 no map statistics" in res.output  # one line: the paper's maps
    res = run("inspect", tmp_path / "c.npz")
    assert res.exit_code == 0 and "maps:                 no map statistics" in res.output


def test_help_explains_units():
    res = run("fit-chain", "--help")
    assert res.exit_code == 0 and "rho m, theta deg" in res.output and "--classes" in res.output
    assert run("inspect", "--help").exit_code == 0


def _fit_fails(tmp_path, root, *extra, needles=()):
    out = tmp_path / "out" / "chain.npz"
    out.parent.mkdir(exist_ok=True)
    res = run("fit-chain", root, "-o", out, *extra)
    assert_one_line_error(res, *needles)
    assert list(out.parent.iterdir()) == []  # nothing written, no temp file left


def test_missing_folder(tmp_path):
    _fit_fails(tmp_path, tmp_path / "absent", needles=("absent", "no such folder"))


def test_folder_without_json(tmp_path):
    (tmp_path / "empty").mkdir()
    _fit_fails(tmp_path, tmp_path / "empty", needles=("empty", "kitti_dataset.json"))


def test_malformed_json(tmp_path, folder):
    (folder / "kitti_dataset.json").write_text("{not json")
    _fit_fails(tmp_path, folder, needles=("kitti_dataset.json", "malformed JSON"))


@pytest.mark.parametrize("value", ["NaN", "Infinity"])
def test_track_with_nan_or_inf(tmp_path, value):
    root = tmp_path / "k"
    write_kitti_folder(root, videos=_videos())
    text = (root / "kitti_dataset.json").read_text()
    data = json.loads(text)
    data[kitti.video_key(11)]["track_1"]["trajectory"][0][4] = float(value.replace("Infinity", "inf"))
    (root / "kitti_dataset.json").write_text(json.dumps(data))
    _fit_fails(tmp_path, root, needles=("kitti_dataset.json", "drive_0011_sync/track_1", "NaN or inf"))


def test_tracks_too_short(tmp_path):
    videos = {
        kitti.video_key(d): {
            "track_0": {"trajectory": [[0.0, 1.0], [0.0, 1.0]], "cls": "Car"},
            "track_1": {"trajectory": [3.0, 4.0], "cls": "Car"},
        }
        for d in kitti.TRAIN_DRIVES
    }
    root = write_kitti_folder(tmp_path / "k", videos=videos)
    _fit_fails(tmp_path, root, needles=("no offsets to fit", "shorter than 3 points"))


@pytest.mark.parametrize(
    ("args", "needles"),
    [
        (("--clusters", "100000"), ("--clusters", "[1, 1000]")),
        (("--clusters", "0"), ("--clusters",)),
        (("--clusters", "-3"), ("--clusters",)),
        (("--order", "0"), ("--order",)),
        (("--order", "4"), ("--order",)),
        (("--split", "val"), ("--split",)),
        (("--classes", "Bogus"), ("--classes Bogus",)),
        (("--seed", "x"), ("--seed",)),
    ],
)
def test_bad_options(tmp_path, folder, args, needles):
    _fit_fails(tmp_path, folder, *args, needles=needles)


def test_output_in_missing_folder(tmp_path, folder):
    res = run("fit-chain", folder, "-o", tmp_path / "nope" / "c.npz")
    assert_one_line_error(res, "-o/--output", "nope")
    assert not (tmp_path / "nope").exists()


def test_output_defaults_to_chain_npz_here(folder, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    res = run("fit-chain", folder, "--clusters", "5")
    assert res.exit_code == 0, res.output
    assert res.output.strip().splitlines()[-1] == "wrote chain.npz"
    assert MarkovChain.load("chain.npz").config.clusters == 5


def test_config_file_and_preset_set_the_chain(folder, tmp_path):
    """--preset paper is the paper's chain (C = 40, raw offsets); --config sets any ChainConfig field, a flag
    overrides both; --print-config writes what would be fitted."""
    res = run("fit-chain", folder, "--preset", "paper", "--print-config")
    assert res.exit_code == 0 and "clusters = 40" in res.output and "sqrt_rho = false" in res.output
    toml = tmp_path / "c.toml"
    toml.write_text("[chain]\nclusters = 7\nsmooth = 3\n")
    out = tmp_path / "c.npz"
    assert run("fit-chain", folder, "-o", out, "--config", toml, "--seed", "2").exit_code == 0
    cfg = MarkovChain.load(out).config
    assert (cfg.clusters, cfg.smooth, cfg.seed) == (7, 3, 2)
    toml.write_text("[chain]\nsmooth = 4\n")
    assert_one_line_error(run("fit-chain", folder, "-o", out, "--config", toml), "smooth", "odd")
    toml.write_text("[chain]\nclusterz = 4\n")
    assert_one_line_error(run("fit-chain", folder, "-o", out, "--config", toml), "clusterz")


@pytest.fixture()
def chain_file(tmp_path, folder) -> Path:
    out = tmp_path / "chain.npz"
    assert run("fit-chain", folder, "-o", out, "--clusters", "5").exit_code == 0
    return out


def test_inspect_truncated_chain(tmp_path, chain_file):
    bad = tmp_path / "trunc.npz"
    bad.write_bytes(chain_file.read_bytes()[:300])
    png = tmp_path / "c.png"
    assert_one_line_error(run("inspect", bad, "--png", png), "trunc.npz", "truncated or corrupt")
    assert not png.exists()


def test_inspect_chain_of_another_version(tmp_path, chain_file):
    with np.load(chain_file) as z:
        arrays = {k: z[k] for k in z.files}
    old = tmp_path / "v7.npz"
    np.savez(old, **{**arrays, "version": np.int64(7)})
    assert_one_line_error(run("inspect", old), "v7.npz", "version 7")


def test_inspect_missing_file(tmp_path):
    assert_one_line_error(run("inspect", tmp_path / "none.npz"), "none.npz")


def test_inspect_png_in_missing_folder(tmp_path, chain_file):
    assert_one_line_error(run("inspect", chain_file, "--png", tmp_path / "no" / "c.png"), "--png", "no")


@pytest.mark.kitti
def test_fit_chain_on_real_kitti(kitti_root, tmp_path):
    out = tmp_path / "chain.npz"
    res = run("fit-chain", kitti_root, "-o", out)
    assert res.exit_code == 0, res.output
    assert "clusters:             80" in res.output and "order:                2" in res.output
    assert "tracks:               400" in res.output and "classes:              vehicles" in res.output
    res = run("fit-chain", kitti_root, "-o", out, "--classes", "all")
    assert res.exit_code == 0 and "tracks:               518" in res.output
    assert (
        MarkovChain.load(out).summary()["offsets"]
        > 20000
    )
