"""The bench scripts stay runnable: each imports (their imports are what rots when a module moves), and the
KITTI ones run their cheapest setting. Timings are the benches' business, not asserted here."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"


def load_bench(script: str, monkeypatch):
    """A bench script as a module: its imports run, not main()."""
    monkeypatch.syspath_prepend(str(BENCH))  # benches may import each other
    spec = importlib.util.spec_from_file_location(f"bench_{script[:-3]}", BENCH / script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("script", sorted(p.name for p in BENCH.glob("*.py")))
def test_bench_script_imports(script, monkeypatch):
    module = load_bench(script, monkeypatch)
    assert callable(getattr(module, "main", None)), f"{script} has no main()"


@pytest.mark.kitti
def test_stationary_bench_runs_on_kitti(kitti_root):
    res = subprocess.run([sys.executable, str(BENCH / "stationary.py"), str(kitti_root), "--generate", "0",
                          "--clusters", "20"], check=False, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    rows = [line for line in res.stdout.splitlines() if line.startswith("| chain, --min-speed")]
    assert len(rows) == 5 and "| chain, --min-speed 0 (21744 offsets) |" in rows[0]


def test_generate_bench_interleaved_ratio_writes_the_runs_own_samples(tmp_path, monkeypatch):
    """The "interleaved" line of bench/generate.py: the floor timed between the pipeline's batches leaves the
    shard as the pipeline alone writes it (the same samples, in order), and the ratio is a finite positive."""
    import zstandard

    from synthtraj.generator.chain import default_chain
    from synthtraj.generator.engines import run_metadata
    from synthtraj.generator.samples import generate_samples
    from synthtraj.store.shards import shard_name, write_shard

    bench = load_bench("generate.py", monkeypatch)
    chain = default_chain()
    plans, stored = bench.planned(chain, 1, 0, 150)  # two batches: 100 + 50
    ratio = bench.interleaved_ratio(chain, 150, tmp_path, plans, stored, zstandard.ZstdCompressor(level=3))
    assert 0 < ratio < 1e3
    (tmp_path / "alone").mkdir()
    write_shard(tmp_path / "alone", 0, generate_samples(bench.CONFIG, chain, 1, 0, 150),
                run_metadata(bench.CONFIG, chain, 1, 150, 150))
    assert (tmp_path / shard_name(0)).read_bytes() == (tmp_path / "alone" / shard_name(0)).read_bytes()
