"""Engines: Ray writes the same bytes as the local pool, survives a worker killed mid-shard, and an
interrupted run resumes with either engine; without Ray, `--engine ray` is one line saying how to install
it."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from synthtraj.cli import cli
from synthtraj.errors import SynthtrajError
from synthtraj.generator import engines
from synthtraj.generator.chain import default_chain
from synthtraj.generator.engines import generate_dataset
from synthtraj.generator.samples import GeneratorConfig
from synthtraj.store.shards import MANIFEST, PLAN

N, SHARD = 80, 10  # 8 shards: enough that an interrupt leaves work to resume
SEED = 11


def files(d: Path) -> dict[str, bytes]:
    """Every file of a finished output directory, by name (shards, manifest; nothing else may be left)."""
    return {p.name: p.read_bytes() for p in sorted(d.iterdir())}


def run(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


def assert_user_error(res, *words: str) -> None:
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in res.output, res.output
    for w in words:
        assert w in lines[0], res.output


# ------------------------------------------------------------------------------------------------- no Ray
def test_ray_missing_is_one_line(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    res = run("generate", "-o", tmp_path / "out", "--n", "4", "--engine", "ray")
    assert_user_error(res, "--engine ray needs Ray", "pip install 'synthtraj[ray]'")
    assert not (tmp_path / "out").exists()  # nothing written
    with pytest.raises(SynthtrajError, match="synthtraj\\[ray\\]"):
        engines.generate(tmp_path / "lib", 4, GeneratorConfig(), default_chain(), engine="ray")
    assert not (tmp_path / "lib").exists()


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["address"], ["address (RAY_ADDRESS or [run] address in --config) needs --engine ray"]),
        (["--engine", "spark"], ["--engine"]),
    ],
)
def test_engine_bad_options(tmp_path, args, words):
    if args == ["address"]:
        (tmp_path / "a.toml").write_text('[run]\naddress = "auto"\n')
        args = ["--config", tmp_path / "a.toml"]
    assert_user_error(run("generate", "-o", tmp_path / "out", "--n", "4", *args), *words)
    assert not (tmp_path / "out").exists()


def test_parse_address():
    assert engines.parse_address(None) is None
    assert engines.parse_address("auto") == "auto"
    assert engines.parse_address("10.0.0.5:6379") == "10.0.0.5:6379"
    assert engines.parse_address("ray://head:10001") == "ray://head:10001"
    for bad in ["head", "head:", ":6379", "head:port", "head:70000"]:
        with pytest.raises(SynthtrajError, match="address"):
            engines.parse_address(bad)


# ------------------------------------------------------------------------------------------------- with Ray
@pytest.fixture(scope="module")
def ray_session():
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING")
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> dict[str, bytes]:
    """The local engine's output for (N, SHARD, SEED), one worker."""
    d = tmp_path_factory.mktemp("ref") / "local"
    generate_dataset(d, N, GeneratorConfig(), default_chain(), seed=SEED, shard_size=SHARD, workers=1)
    return files(d)


def ray_generate(out: Path, **kwargs) -> dict:
    return engines.generate(out, N, GeneratorConfig(), default_chain(), seed=SEED, shard_size=SHARD,
                            engine="ray", **kwargs)


def test_ray_same_bytes_as_local(ray_session, reference, tmp_path):
    done = []
    manifest = ray_generate(tmp_path / "ray", on_shard=done.append)
    assert files(tmp_path / "ray") == reference  # every shard and the manifest, byte for byte
    assert manifest["count"] == N and sorted(e["file"] for e in done) == sorted(set(reference) - {MANIFEST})


def test_ray_cli_same_bytes(ray_session, reference, tmp_path):
    res = run("generate", "-o", tmp_path / "cli", "--n", N, "--shard-size", SHARD, "--seed", SEED,
              "--engine", "ray")
    assert res.exit_code == 0, res.output
    assert f"{N} samples, {N // SHARD} shards" in res.output
    assert files(tmp_path / "cli") == reference


def _dies_once(marker: str, shard_to_kill: int, after: int = 5):
    """A shard task whose worker process exits (os._exit) after writing `after` samples of shard
    `shard_to_kill`, once per marker file: the shard's .tmp file is half written when it dies."""

    def task(args: tuple, shard: int) -> dict:
        import synthtraj.generator.engines
        import synthtraj.store.shards

        real = synthtraj.store.shards.write_shard

        def dying(directory, k, samples, metadata):
            def feed():
                for count, sample in enumerate(samples):
                    if count == after and not os.path.exists(marker):
                        Path(marker).write_text(str(os.getpid()))
                        os._exit(1)
                    yield sample

            return real(directory, k, feed() if k == shard_to_kill else samples, metadata)

        synthtraj.store.shards.write_shard = dying
        try:
            return synthtraj.generator.engines.write_shard_task(args, shard)
        finally:
            synthtraj.store.shards.write_shard = real

    return task


def test_ray_worker_killed_mid_shard_is_retried(ray_session, reference, tmp_path):
    marker = tmp_path / "killed"
    engine = engines.RayEngine(max_retries=2, task=_dies_once(str(marker), 3))
    out = tmp_path / "ray"
    generate_dataset(out, N, GeneratorConfig(), default_chain(), seed=SEED, shard_size=SHARD, engine=engine)
    assert marker.exists()  # the worker did die once
    assert files(out) == reference  # no .tmp left over, identical bytes

    marker.unlink()  # without retries the death is one clear error naming the shard
    engine = engines.RayEngine(max_retries=0, task=_dies_once(str(marker), 3))
    with pytest.raises(SynthtrajError, match="shard 3: its Ray worker died on all 1 attempt"):
        generate_dataset(tmp_path / "no-retry", N, GeneratorConfig(), default_chain(), seed=SEED,
                         shard_size=SHARD, engine=engine)
    assert not (tmp_path / "no-retry" / MANIFEST).exists()
    assert not [p for p in (tmp_path / "no-retry").iterdir() if p.name.endswith(".tmp")]  # its temp went too
    generate_dataset(tmp_path / "no-retry", N, GeneratorConfig(), default_chain(), seed=SEED,
                     shard_size=SHARD, workers=1, resume=True)
    assert files(tmp_path / "no-retry") == reference


def test_ray_task_error_is_one_message(ray_session, tmp_path):
    def broken(args: tuple, shard: int) -> dict:
        raise SynthtrajError(f"shard {shard}: disk full")

    engine = engines.RayEngine(task=broken)
    with pytest.raises(SynthtrajError, match=r"^shard \d: disk full$"):
        generate_dataset(tmp_path / "out", N, GeneratorConfig(), default_chain(), seed=SEED, shard_size=SHARD,
                         engine=engine)
    assert not (tmp_path / "out" / MANIFEST).exists()


class Stop(KeyboardInterrupt):
    """Ctrl-C after the first finished shard."""


def _interrupt(entry: dict) -> None:
    raise Stop


@pytest.mark.parametrize(("first", "then"), [("ray", "local"), ("ray", "ray"), ("local", "ray")])
def test_interrupt_then_resume_with_either_engine(ray_session, reference, tmp_path, first, then):
    out = tmp_path / "out"
    with pytest.raises(Stop):  # the local engine in-process: no fork of a process that runs a Ray driver
        engines.generate(out, N, GeneratorConfig(), default_chain(), seed=SEED, shard_size=SHARD, workers=1,
                         engine=first, on_shard=_interrupt)
    assert (out / PLAN).exists() and not (out / MANIFEST).exists()  # reads as incomplete
    assert len(list(out.glob("shard-*.mcap"))) < N // SHARD
    engines.generate(out, N, GeneratorConfig(), default_chain(), seed=SEED, shard_size=SHARD, workers=1,
                     engine=then, resume=True)
    assert files(out) == reference
