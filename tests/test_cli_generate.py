"""`synthtraj generate / convert / inspect DIR`: bad input, kills mid-run, resume, check, PNG grid."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from click.testing import CliRunner

from synthtraj.cli import cli
from synthtraj.store.shards import MANIFEST, shard_name

FAST = ["--shard-size", "20", "--workers", "1"]


def run(*args: str):
    return CliRunner().invoke(cli, [str(a) for a in args])


def assert_user_error(res, *words: str) -> None:
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert lines[-1].startswith("error: ") and "Traceback" not in res.output, res.output
    for w in words:
        assert w in lines[-1], res.output


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["--n", "0"], ["--n"]),
        (["--n", "-5"], ["--n"]),
        (["--n", "2.5"], ["--n"]),
        (["--branching", "0"], ["--branching"]),
        (["--max-futures", "0"], ["--max-futures"]),
        (["--max-futures", "6"], ["--max-futures"]),
        (["--seed", "-1"], ["--seed"]),
        (["--shard-size", "0"], ["--shard-size"]),
        (["--workers", "0"], ["--workers"]),
        (["--workers", "many"], ["--workers"]),
        (["--maps", "kitti"], ["--maps"]),
        (["--resume", "--overwrite"], ["--resume", "--overwrite"]),
    ],
)
def test_generate_bad_options(tmp_path, args, words):
    res = run("generate", "-o", tmp_path / "out", "--n", "3", *args)
    assert_user_error(res, *words)
    assert not (tmp_path / "out" / MANIFEST).exists()


def test_generate_bad_chain_and_output(tmp_path):
    assert_user_error(run("generate", "-o", tmp_path / "a", "--n", "3", "--chain", tmp_path / "none.npz"),
                      "none.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"PK\x03\x04 not really a zip")
    assert_user_error(run("generate", "-o", tmp_path / "a", "--n", "3", "--chain", bad), "bad.npz")
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert_user_error(run("generate", "-o", blocker / "sub", "--n", "3", *FAST), "-o/--output")
    assert_user_error(run("generate", "-o", blocker, "--n", "3", *FAST), "is a file")
    full = tmp_path / "full"
    full.mkdir()
    (full / "x.txt").write_text("x")
    assert_user_error(run("generate", "-o", full, "--n", "3", *FAST), "not empty", "--resume")


def test_generate_inspect_check_png(tmp_path):
    out = tmp_path / "s"
    res = run("generate", "-o", out, "--n", "45", *FAST)
    assert res.exit_code == 0, res.output
    last = res.output.strip().splitlines()[-1]
    assert last.startswith("45 samples, 3 shards, ") and "bytes/sample" in last and last.endswith("samples/s")
    res = run("inspect", out, "--check", "--png", tmp_path / "grid.png", "--n", "6")
    assert res.exit_code == 0, res.output
    assert "samples:                  45" in res.output and "futures_per_sample:" in res.output
    assert "check:" in res.output and (tmp_path / "grid.png").stat().st_size > 1000
    # a flipped byte in one shard: --check names the file and exits 2
    path = out / shard_name(1)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x10
    path.write_bytes(bytes(data))
    res = run("inspect", out, "--check")
    assert_user_error(res, shard_name(1))
    assert_user_error(run("inspect", tmp_path / "missing"), "missing")
    assert_user_error(run("inspect", out, "--png", tmp_path / "nodir" / "g.png"), "--png")


def test_convert_bad_folder(tmp_path):
    assert_user_error(run("convert", tmp_path / "nowhere", "-o", tmp_path / "k"))
    assert not (tmp_path / "k").exists()


@pytest.mark.kitti
def test_convert_cli(tmp_path, kitti_root):
    res = run("convert", kitti_root, "-o", tmp_path / "k", "--split", "test", "--protocol", "clean")
    assert res.exit_code == 0, res.output
    assert res.output.strip().splitlines()[-1].startswith("2907 samples, 3 shards")
    assert run("inspect", tmp_path / "k", "--check").exit_code == 0


def generate_cmd(out, n, *extra):
    return [sys.executable, "-m", "synthtraj.cli", "generate", "-o", str(out), "--n", str(n),
            "--shard-size", "25", *extra]


def listing(d):
    return {p.name: p.read_bytes() for p in sorted(d.iterdir())}


@pytest.mark.slow
def test_kill_then_resume_gives_identical_bytes(tmp_path):
    """SIGKILL a real `generate` (and its pool) mid-run: `inspect --check` rejects what is left, `--resume`
    finishes it, and the files equal those of an uninterrupted run."""
    n = 400
    ref = tmp_path / "ref"
    subprocess.run(generate_cmd(ref, n, "--workers", "2"), check=True, capture_output=True)
    rng = np.random.default_rng(0)
    for attempt in range(2):
        out = tmp_path / f"killed{attempt}"
        p = subprocess.Popen(generate_cmd(out, n, "--workers", "2"), stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL, start_new_session=True)
        deadline = time.time() + 60
        want = 1 + attempt * 4 + int(rng.integers(0, 3))  # finished shards to wait for before the kill
        while time.time() < deadline and len(list(out.glob("shard-*.mcap"))) < want and p.poll() is None:
            time.sleep(0.01)
        os.killpg(p.pid, signal.SIGKILL)
        p.wait()
        assert not (out / MANIFEST).exists(), "killed too late: the run had finished"
        res = run("inspect", out, "--check")
        assert res.exit_code == 2 and "manifest.json" in res.output and "--resume" in res.output
        res = subprocess.run(generate_cmd(out, n, "--workers", "2", "--resume"), check=False,
                             capture_output=True, text=True)
        assert res.returncode == 0, res.stderr
        assert listing(out) == listing(ref)
        assert run("inspect", out, "--check").exit_code == 0


@pytest.mark.slow
def test_workers_one_and_two_identical(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    assert run("generate", "-o", a, "--n", "60", "--shard-size", "20", "--workers", "1").exit_code == 0
    assert run("generate", "-o", b, "--n", "60", "--shard-size", "20", "--workers", "2").exit_code == 0
    assert listing(a) == listing(b)


def test_removed_map_flags_are_gone():
    """--lanes and --cell-holes are replaced by the fitted maps (--maps): click refuses them, naming them."""
    for flag in ("--lanes", "--cell-holes"):
        r = run("generate", "-o", "x", flag, "1")
        assert r.exit_code == 2 and flag in r.output


def test_bank_size_is_the_generators_and_recorded(tmp_path):
    """bank_size = N in --config writes the samples of GeneratorConfig(bank_size=N), records N in the shards'
    config (so a resume with another size is refused), and changes the motion: the samples splice from other
    walks."""
    import json

    from synthtraj.generator.chain import default_chain
    from synthtraj.generator.samples import GeneratorConfig, generate_sample
    from synthtraj.store.shards import ShardReader

    out, plain = tmp_path / "big", tmp_path / "plain"
    toml = tmp_path / "bank.toml"
    toml.write_text("[generator]\nbank_size = 2048\n")
    assert run("generate", "-o", out, "--n", "4", *FAST, "--config", toml).exit_code == 0
    assert run("generate", "-o", plain, "--n", "4", *FAST).exit_code == 0
    got, base = list(ShardReader(out)), list(ShardReader(plain))
    cfg = GeneratorConfig(bank_size=2048)
    for i, s in enumerate(got):
        np.testing.assert_array_equal(s.past, generate_sample(cfg, default_chain(), 0, i).past)
    assert any(not np.array_equal(a.past, b.past) for a, b in zip(got, base, strict=True))
    assert json.loads((out / MANIFEST).read_text())["metadata"]["generator_config"]["bank_size"] == 2048
    res = run("generate", "-o", out, "--n", "4", *FAST, "--resume")
    assert_user_error(res, "bank_size")


def test_print_config_then_config_redoes_the_run(tmp_path):
    """--print-config writes the effective settings; --config takes them back: the same bytes, the same
    config (and the manifest records it)."""
    import json

    from synthtraj.generator.samples import GeneratorConfig
    from synthtraj.settings import apply

    flags = ["--n", "4", "--seed", "7", "--branching", "3", "--lane-width", "5", "--no-shift", *FAST]
    a, b, toml = tmp_path / "a", tmp_path / "b", tmp_path / "run.toml"
    assert run("generate", "-o", a, *flags).exit_code == 0
    res = run("generate", *flags, "--print-config")
    assert res.exit_code == 0 and "[run]" in res.output and "lane_width = 5.0" in res.output
    toml.write_text(res.output)
    assert run("generate", "--config", toml, "--print-config").output == res.output
    assert run("generate", "-o", b, "--config", toml).exit_code == 0
    assert listing(a) == listing(b)
    import tomllib

    cfg = apply(GeneratorConfig(), tomllib.loads(res.output)["generator"], "test")
    assert json.loads((b / MANIFEST).read_text())["metadata"]["generator_config"] == cfg.to_dict()


def test_preset_paper_and_precedence(tmp_path):
    """--preset paper is the seed paper's recipe (continuations, none of our motion stages); a --config file
    overrides the preset and a flag both."""
    res = run("generate", "--preset", "paper", "--print-config")
    assert res.exit_code == 0
    for line in ("fork_share = 0.0", "match_speeds = false", "pull_away = false", "branching = 5"):
        assert line in res.output.splitlines()
    toml = tmp_path / "c.toml"
    toml.write_text("[generator]\nbranching = 2\nmax_futures = 2\n")
    res = run("generate", "--preset", "paper", "--config", toml, "--max-futures", "1", "--print-config")
    lines = res.output.splitlines()
    assert "branching = 2" in lines and "max_futures = 1" in lines and "fork_share = 0.0" in lines


@pytest.mark.parametrize(("text", "words"), [
    ("[generator]\nbank_size = 8\n", ["bank_size", "[16, 16384]"]),
    ("[generator]\nlane_width = \"wide\"\n", ["lane_width", "float"]),
    ("[generator]\nlanes = 2\n", ["lanes"]),
    ("[bogus]\n", ["bogus"]),
    ("not toml ===", ["not TOML"]),
])
def test_generate_bad_config_file(tmp_path, text, words):
    toml = tmp_path / "bad.toml"
    toml.write_text(text)
    res = run("generate", "-o", tmp_path / "out", "--config", toml)
    assert_user_error(res, "bad.toml" if "bank_size" not in text else "bank_size", *words)
    assert not (tmp_path / "out").exists()


def test_help_has_at_most_20_options_each_with_help():
    """generate and predictor.train: at most 20 options, every one with help, no version or recipe numbers."""
    import re

    import click

    from synthtraj.cli import fit_chain, generate

    commands = [generate, fit_chain]
    try:
        from predictor.train import main as train_main
        commands.append(train_main)
    except ImportError:  # no torch
        pass
    for cmd in commands:
        opts = [p for p in cmd.params if isinstance(p, click.Option) and not p.hidden]
        assert cmd is fit_chain or len(opts) <= 20, (cmd.name, len(opts))
        for p in opts:
            assert p.help, (cmd.name, p.opts)
            assert not re.search(r"\d+\.\d+\.\d|recipe \d|session \d", p.help), (cmd.name, p.opts, p.help)
