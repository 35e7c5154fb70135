"""Scale-out figures, measured side by side in one run.

python bench/scale.py [--n 6000] [--shard-size 200] [--rounds 3] [--stream-n 512] [--train-seconds 10]

Prints:
  - samples/s of `generate` on the local engine with 1 and 2 worker processes, and their ratio
    (target >= 1.8x), best of --rounds alternating rounds; as a control, the 2:1 ratio of a pure-Python busy
    loop in the same rounds (what the machine gives 2 processes now); bytes per sample of the shards;
  - samples/s of the Ray engine on a local Ray with 2 CPUs, in a child process per round (the cluster start
    is timed apart; workers warmed by a 2-shard run), against the local engine with 2 workers (target: within
    20 %), and whether every run of both engines wrote the same bytes;
  - samples/s of the on-the-fly stream (predictor.stream) through a DataLoader with one worker, against the
    samples/s one training step of the paper's model (width 256, batch 64, multimodality loss, Adam) consumes
    with all cores (target: stream >= 10x).
Every run uses a new seed, so each worker process builds the run's trajectory bank once (~0.25 s CPU): a fixed
cost per worker that small runs feel. Everything is written under a temporary folder removed at the end.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.util
import json
import multiprocessing
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader
from train_speed import make_step  # bench/ is on sys.path when this script runs

from predictor.cli import cpu_has_amx
from predictor.data import collate
from predictor.model import ModelConfig, Predictor
from predictor.stream import SyntheticStream
from synthtraj.generator import engines
from synthtraj.generator.chain import default_chain
from synthtraj.generator.samples import GeneratorConfig


def digest(d: Path) -> str:
    """sha256 over every file of an output directory (names and bytes)."""
    h = hashlib.sha256()
    for p in sorted(d.iterdir()):
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def cpu_seconds() -> float:
    """CPU time of this process and its reaped children (pool and DataLoader workers), user + system."""
    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


CPU: dict[str, list[float]] = {}  # samples per CPU-second of each local measurement (load-independent)


def _spin(_: int) -> int:
    s = 0
    for i in range(2_000_000):
        s += i
    return s


def ceiling(processes: int, tasks: int = 8) -> float:
    """Tasks/s of a pure-Python busy loop on `processes` forked processes: what this machine gives this
    session now. On a shared machine 2 processes may get no more than 1 (the kernel shares CPU per
    session)."""
    t0 = time.perf_counter()
    with multiprocessing.get_context("fork").Pool(processes) as pool:
        pool.map(_spin, range(tasks), chunksize=1)
    return tasks / (time.perf_counter() - t0)


def timed_generate(out: Path, n: int, shard_size: int, seed: int = 0, **kwargs) -> tuple[float, dict]:
    """samples/s of one generate run (a new seed builds its trajectory bank in every worker, as a run
    does)."""
    c0, t0 = cpu_seconds(), time.perf_counter()
    manifest = engines.generate(out, n, GeneratorConfig(), default_chain(), seed=seed, shard_size=shard_size,
                                **kwargs)
    dt = time.perf_counter() - t0
    CPU.setdefault(out.name.split("-")[0], []).append(n / (cpu_seconds() - c0))
    return n / dt, manifest


def stream_rate(n: int, batch: int) -> tuple[float, float]:
    """Samples/s of the stream through a DataLoader with one worker process (worker start included), and
    samples per CPU-second of worker and main process together."""
    stream = SyntheticStream(per_epoch=n, batch_size=batch, cfg=ModelConfig(), seed=0)
    loader = DataLoader(stream, batch_size=batch, num_workers=1, collate_fn=collate, drop_last=True)
    c0, t0, seen = cpu_seconds(), time.perf_counter(), 0
    for b in loader:
        seen += len(b["past"])
    dt = time.perf_counter() - t0
    del loader  # reap the worker so that its CPU time is counted
    return seen / dt, seen / (cpu_seconds() - c0)


def train_rate(batch: dict, seconds: float, bf16: bool) -> float:
    """Samples/s of forward + multimodality loss + backward + Adam on one in-memory batch, paper model."""
    torch.manual_seed(0)
    step = make_step(Predictor(ModelConfig()), batch, bf16)
    step()
    reps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds or reps < 3:
        step()
        reps += 1
    return reps * len(batch["past"]) / (time.perf_counter() - t0)


def ray_child(out: Path, n: int, shard_size: int, seed: int) -> None:
    """--ray-child: start a local Ray with 2 CPUs, start its workers with a run of another seed, then time
    one run of `seed` into `out`; print JSON."""
    import ray

    t0 = time.perf_counter()
    ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING")
    t_init = time.perf_counter() - t0
    timed_generate(out.with_name(out.name + "-warm"), 2 * shard_size, shard_size, seed=seed + 1000,
                   engine="ray")
    rate, _ = timed_generate(out, n, shard_size, seed=seed, engine="ray")
    ray.shutdown()
    print(json.dumps({"rate": rate, "init": t_init}))


def generate_rounds(args: argparse.Namespace, root: Path, has_ray: bool) -> dict:
    """Each round measures, back to back: the busy-loop control, the local engine with 1 and 2 workers, and
    Ray in a child process (its driver never forks a pool). Other load only slows a round, so the best round
    of each counts, and each round's ratios compare figures taken minutes apart at most. Returns the rates per
    round ({"r1", "r2", "ray", "c1", "c2", "init"}: lists), whether all bytes agreed ("same") and the
    1-worker manifest ("m1")."""
    res: dict = {k: [] for k in ("r1", "r2", "ray", "c1", "c2", "init")} | {"same": True}
    for k in range(args.rounds):
        res["c1"].append(ceiling(1))
        res["c2"].append(ceiling(2))
        # round k runs seed k everywhere; 2 workers first, so that no bank is inherited through fork
        res["r2"].append(timed_generate(root / f"local2-{k}", args.n, args.shard_size, seed=k, workers=2)[0])
        r, res["m1"] = timed_generate(root / f"local1-{k}", args.n, args.shard_size, seed=k, workers=1)
        res["r1"].append(r)
        res["same"] &= digest(root / f"local1-{k}") == digest(root / f"local2-{k}")
        if has_ray:
            out = subprocess.run([sys.executable, __file__, "--ray-child", str(root / f"ray-{k}"), "--n",
                                  str(args.n), "--shard-size", str(args.shard_size), "--seed", str(k)],
                                 check=True, capture_output=True, text=True).stdout
            got = json.loads(out.strip().splitlines()[-1])
            res["ray"].append(got["rate"])
            res["init"].append(got["init"])
            res["same"] &= digest(root / f"ray-{k}") == digest(root / f"local1-{k}")
    return res


def _show(rates: list[float]) -> str:
    return f"(rounds: {', '.join(f'{x:.0f}' for x in rates)})"


def _ratios(a: list[float], b: list[float]) -> str:
    return ", ".join(f"{y / x:.2f}" for x, y in zip(a, b))


def print_generate(args: argparse.Namespace, res: dict, has_ray: bool) -> tuple[float, float]:
    """The generate table of `generate_rounds`' figures; returns (best 1-worker rate, bytes per sample)."""
    r1s, r2s, rrs, c1s, c2s, inits = (res[k] for k in ("r1", "r2", "ray", "c1", "c2", "init"))
    r1, r2 = max(r1s), max(r2s)
    per_sample = res["m1"]["bytes"] / res["m1"]["count"]
    print(f"\ngenerate {args.n} samples, shards of {args.shard_size}, best of {args.rounds}   samples/s")
    print(f"  local engine, 1 worker                     {r1:9.1f}   {_show(r1s)}")
    print(f"  local engine, 2 workers                    {r2:9.1f}   {r2 / r1:.2f}x one worker "
          f"(target >= 1.8; per round {_ratios(r1s, r2s)})   {_show(r2s)}")
    print(f"  control: busy loop, 2 vs 1 processes      {max(c2s) / max(c1s):9.2f}x   "
          f"(what this machine gave 2 processes; per round {_ratios(c1s, c2s)})")
    if has_ray:
        rr = max(rrs)
        print(f"  ray engine, local Ray with 2 CPUs          {rr:9.1f}   {rr / r2:.2f}x local 2 workers "
              f"(target >= 0.8; per round {_ratios(r2s, rrs)})   {_show(rrs)}   (ray.init {min(inits):.1f}-"
              f"{max(inits):.1f} s and a 2-shard warm-up of another seed not counted)")
    else:
        print("  ray engine: Ray is not installed (pip install 'synthtraj[ray]')")
    print(f"  same bytes from every run and engine: {res['same']}")
    print(f"  shards: {per_sample:.0f} bytes/sample; samples per CPU-second (local): 1 worker "
          f"{max(CPU['local1']):.0f}, 2 workers {max(CPU['local2']):.0f}")
    return r1, per_sample


def print_stream(args: argparse.Namespace, cores: int) -> None:
    """The on-the-fly stream's rate against one training step's consumption."""
    s, s_cpu = stream_rate(args.stream_n, args.batch_size)
    batch = collate([it for _, it in zip(range(args.batch_size),
                                         SyntheticStream(args.batch_size, args.batch_size, ModelConfig()))])
    bf16 = cpu_has_amx()
    torch.set_num_threads(cores)
    t = train_rate(batch, args.train_seconds, bf16)
    print("\non-the-fly stream vs training                samples/s")
    print(f"  stream, DataLoader with 1 worker           {s:9.1f}   ({args.stream_n} samples, worker start "
          f"and trajectory bank included; {s_cpu:.0f} per CPU-second)")
    print(f"  training step, paper model (width 256),    {t:9.1f}   (batch {args.batch_size}, "
          f"{'bf16 autocast' if bf16 else 'fp32'}, {cores} threads)")
    print(f"  stream / training                          {s / t:9.1f}x (target >= 10)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=6000, help="samples per generate measurement")
    ap.add_argument("--shard-size", type=int, default=200)
    ap.add_argument("--rounds", type=int, default=3, help="generate measurements per engine (best counts)")
    ap.add_argument("--stream-n", type=int, default=4096,
                    help="samples drawn from the stream (an epoch is 16000; 512 is mostly worker start-up)")
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--train-seconds", type=float, default=10.0)
    ap.add_argument("--ray-child", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.ray_child:
        ray_child(args.ray_child, args.n, args.shard_size, args.seed)
        return
    cores = os.cpu_count() or 1
    print(f"{cores} cores, torch {torch.__version__}, load average {os.getloadavg()[0]:.2f} at the start")
    root = Path(tempfile.mkdtemp(prefix="synthtraj-scale-"))
    try:
        has_ray = importlib.util.find_spec("ray") is not None
        r1, per_sample = print_generate(args, generate_rounds(args, root, has_ray), has_ray)
        print_stream(args, cores)
        print(f"\nper core: {r1:.0f} samples/s generated into shards (1 worker, wall clock), "
              f"{per_sample:.0f} bytes/sample; "
              f"load average {os.getloadavg()[0]:.2f} at the end (other processes on these cores lower every "
              f"figure)")
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
