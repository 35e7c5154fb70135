"""Benchmark of `synthtraj generate` against its raster floor, storage, read speed and memory.

    taskset -c 1 python bench/generate.py [--n 16000] [--workers 2] [--cpu-n 2000] [--rss 2000,8000,32000]

Prints, measured in one run on this machine:
  1. one process, CPU time (time.process_time, robust to other load): microseconds per sample of the whole
     pipeline (batched generation, encode, MCAP + zstd, write one shard) and of the raster floor (only
     drawing and packing the same samples' strokes, planned beforehand and untimed, and zstd-compressing the
     maps as shards store them: with their LiDAR holes, four labels a byte, at level 3, the `mcap` writer's
     default, a fixed reference; the ratio to the floor at our writer's own level, ZSTD_LEVEL, is printed
     beside),
     alternated round by round (medians, and the range of the rounds' ratios; target <= 2), and interleaved
     block by block (the floor of each 100-sample batch timed just before the pipeline makes that batch, and
     taken out of the pipeline's time: both see the same moment of this machine's drifting speed), the
     projected 2-core rate 2 / (CPU s/sample), and what a process computes once (chain bank, noise texture);
  2. end to end: generate_dataset with --workers processes (what `synthtraj generate --n N --branching 5`
     runs), wall-clock samples/s and the floor's wall-clock rate over the same processes: measured under
     whatever else loads the machine; bytes/sample of the shards;
  3. reading + decoding the shards on one core (ShardReader): samples per CPU second sequentially, and
     wall-clock sequential, chunk-shuffled (chunks in random order, each read through; target >= 0.8 x
     sequential) and plain random-access rates;
  4. the integrity cost: CPU microseconds per sample of the zstd content checksum each chunk carries
     (compressing the same chunks with and without it) and of the MCAP chunk CRC32 that is not written
     (zlib.crc32 of the same chunks), next to the pipeline's CPU per sample;
  5. peak RSS of the generating processes for growing n (flat = memory does not grow with n);
  6. the cost of the value checks (issue #38), CPU per sample, each arm alternated round by round: writing a
     shard with `codec.check_sample` on and off (and the data section CRC32 the writer adds), against the
     pipeline's CPU per sample; reading: the up-front `shards.verify_dirs` pass of predictor.train/evaluate
     (bytes and values of every sample) against one epoch of `predictor.data.ShardDataset` items in the
     training's default (random) order, and the per-sample cost of those checks against the decode they
     spare. `--checks-only` runs this part alone, on a fresh set of --n samples.
Run it pinned (taskset) and read the CPU figures; the wall-clock ones move with the machine's load.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zstandard

from synthtraj.generator.bank import make_bank
from synthtraj.generator.chain import default_chain
from synthtraj.generator.engines import generate_dataset
from synthtraj.generator.maps import draw
from synthtraj.generator.samples import GeneratorConfig, build_samples
from synthtraj.store.codec import pack_map
from synthtraj.store.mcap_writer import zstd_params
from synthtraj.store.shards import ShardReader

CONFIG = GeneratorConfig(branching=5)


def planned(chain, seed: int, lo: int, hi: int) -> tuple[list, list[bytes]]:
    """Samples lo..hi's map plans (strokes) and their maps as the shards store them (noised, packed): what the
    floor draws and compresses, computed untimed."""
    plans, stored = [], []
    for start in range(lo, hi, 100):
        for sample, plan in build_samples(CONFIG, chain, seed, range(start, min(hi, start + 100))):
            plans.append(plan)
            stored.append(pack_map(sample.map)[0].tobytes())
    return plans, stored


def floor_pass(plans: list, stored: list[bytes], cctx: zstandard.ZstdCompressor) -> None:
    """The raster floor of these samples: draw and pack each map, and zstd-compress the map the shard
    stores."""
    for plan, kept in zip(plans, stored):
        pack_map(draw(plan))
        cctx.compress(kept)


def _floor_task(args: tuple[int, int, int]) -> float:
    """Plan samples lo..hi (untimed), then time their raster floor."""
    seed, lo, hi = args
    chain = default_chain()
    make_bank(chain, seed, CONFIG.bank_size, CONFIG.bank_steps)
    plans, stored = planned(chain, seed, lo, hi)
    cctx = zstandard.ZstdCompressor(level=3)  # the level mcap's writer uses
    t = time.perf_counter()
    floor_pass(plans, stored, cctx)
    return time.perf_counter() - t


def floor(n: int, workers: int, seed: int = 0, block: int = 1000) -> float:
    """Raster floor throughput (samples/s) over `workers` processes: n / (timed seconds / workers)."""
    tasks = [(seed, lo, min(n, lo + block)) for lo in range(0, n, block)]
    with multiprocessing.get_context("fork").Pool(workers) as pool:
        times = pool.map(_floor_task, tasks)
    return n / (sum(times) / workers)


def timed_shard(out: Path, samples, chain, seed: int, n: int) -> float:
    """CPU seconds to write `samples` (n of run `seed`) as out's shard 0, the pipeline's own write. The
    previous round's shard is unlinked first, untimed: a run writes new files and never frees an old one in
    its rename."""
    from synthtraj.generator.engines import run_metadata
    from synthtraj.store.shards import shard_name, write_shard

    (out / shard_name(0)).unlink(missing_ok=True)
    t = time.process_time()
    write_shard(out, 0, samples, run_metadata(CONFIG, chain, seed, n, n))
    return time.process_time() - t


def interleaved_ratio(chain, n: int, out: Path, plans: list, stored: list[bytes],
                      cctx: zstandard.ZstdCompressor, seed: int = 1) -> float:
    """Pipeline / floor CPU of one shard of n samples with the floor of each batch of BATCH samples timed just
    before the pipeline makes that batch (and taken out of the shard's time): the two share every moment of
    this machine's drift, which alternating whole rounds does not."""
    from synthtraj.generator.samples import BATCH, generate_samples

    spent = 0.0

    def batches():
        nonlocal spent
        for lo in range(0, n, BATCH):
            t = time.process_time()
            floor_pass(plans[lo : lo + BATCH], stored[lo : lo + BATCH], cctx)
            spent += time.process_time() - t
            yield from generate_samples(CONFIG, chain, seed, lo, min(n, lo + BATCH))

    total = timed_shard(out, batches(), chain, seed, n)
    return (total - spent) / spent


def cpu_per_sample(n: int, out: Path, seed: int = 1,
                   rounds: int = 6) -> tuple[float, float, list[float], float, list[float], dict]:
    """CPU microseconds per sample in this process (time.process_time: robust to other load, unlike wall
    time): the whole pipeline into one shard (generate, encode, MCAP + zstd, write) and the raster floor on
    the same samples' strokes (planned beforehand, untimed). Rounds alternate so both see the same load; the
    medians, each round's ratio and the median ratio to the floor compressed at the writer's level are
    returned (this machine's speed drifts by tens of percent within a minute), then each round's
    interleaved ratio (`interleaved_ratio`). What a process computes once (the chain bank, the noise texture)
    is timed apart, in ms."""
    from synthtraj.generator.maps import noise_texture
    from synthtraj.generator.samples import generate_samples

    chain = default_chain()
    once = {}
    t = time.process_time()
    make_bank(chain, seed, CONFIG.bank_size, CONFIG.bank_steps)
    once["chain bank"] = (time.process_time() - t) * 1e3
    t = time.process_time()
    noise_texture(seed, CONFIG.holes)
    once["noise texture"] = (time.process_time() - t) * 1e3
    out.mkdir(parents=True, exist_ok=True)
    plans, stored = planned(chain, seed, 0, n)
    reference = zstandard.ZstdCompressor(level=3)
    ours = zstandard.ZstdCompressor(compression_params=zstd_params())
    full, floor_t, ours_t, mixed = [], [], [], []
    for _ in range(rounds):
        mixed.append(interleaved_ratio(chain, n, out, plans, stored, reference, seed))
        full.append(timed_shard(out, generate_samples(CONFIG, chain, seed, 0, n), chain, seed, n) / n * 1e6)
        for spent, cctx in ((floor_t, reference), (ours_t, ours)):
            t = time.process_time()
            floor_pass(plans, stored, cctx)
            spent.append((time.process_time() - t) / n * 1e6)
    at_ours = float(np.median([a / b for a, b in zip(full, ours_t)]))
    return (float(np.median(full)), float(np.median(floor_t)), [a / b for a, b in zip(full, floor_t)],
            at_ours, mixed, once)


def read_cpu(path: Path, rounds: int = 3) -> float:
    """Sequential read + decode, samples per CPU second on one core: a fresh ShardReader per round (sha256
    check of every shard included), the best of `rounds` (the files are in the page cache after the first)."""
    best = 0.0
    for _ in range(rounds):
        r = ShardReader(path)
        t = time.process_time()
        for s in r:
            _ = s.map, s.futures
        best = max(best, len(r) / (time.process_time() - t))
    return best


def end_to_end(n: int, workers: int, out: Path, seed: int = 0) -> tuple[float, dict]:
    t = time.perf_counter()
    manifest = generate_dataset(out, n, CONFIG, default_chain(), seed=seed, workers=workers, overwrite=True)
    return n / (time.perf_counter() - t), manifest


def read_speed(path: Path) -> tuple[float, float, float]:
    """Sequential, chunk-shuffled (the chunks in random order, each read through) and random-access samples/s
    of ShardReader on one core (each on a fresh reader; first open checks sha256)."""
    r = ShardReader(path)
    t = time.perf_counter()
    for s in r:
        _ = s.map, s.futures
    seq = len(r) / (time.perf_counter() - t)
    r = ShardReader(path)
    starts = np.append(r.chunk_starts(), len(r))
    chunks = np.random.default_rng(0).permutation(len(starts) - 1)
    order = [i for c in chunks for i in range(starts[c], starts[c + 1])]
    r = ShardReader(path)
    t = time.perf_counter()
    for i in order:
        _ = r[i]
    shuffled = len(order) / (time.perf_counter() - t)
    r = ShardReader(path)
    idx = np.random.default_rng(0).permutation(len(r))[:2000]
    t = time.perf_counter()
    for i in idx:
        _ = r[int(i)]
    return seq, shuffled, len(idx) / (time.perf_counter() - t)


def integrity_cost(path: Path, rounds: int = 3) -> tuple[float, float]:
    """CPU microseconds per sample of (the zstd content checksum, a chunk CRC32) over a shard's chunks:
    compressing each chunk's records with the writer's parameters with and without the checksum, and
    zlib.crc32 of the same records."""
    import zlib

    from mcap.reader import make_reader

    from synthtraj.store.shards import shard_name

    chunks = _chunk_records(path / shard_name(0))
    with open(path / shard_name(0), "rb") as f:
        n = make_reader(f).get_summary().statistics.message_count
    ctx = {ck: zstandard.ZstdCompressor(compression_params=zstd_params(checksum=ck)) for ck in (False, True)}
    spent = {False: 0.0, True: 0.0, "crc": 0.0}
    for _ in range(rounds):
        for ck in (False, True):
            t = time.process_time()
            for c in chunks:
                ctx[ck].compress(c)
            spent[ck] += time.process_time() - t
        t = time.process_time()
        for c in chunks:
            zlib.crc32(c)
        spent["crc"] += time.process_time() - t
    per = 1e6 / rounds / n
    return (spent[True] - spent[False]) * per, spent["crc"] * per


def _chunk_records(path: Path) -> list[bytes]:
    """The uncompressed records of every chunk of one shard (via its chunk index)."""
    import struct

    from mcap.reader import make_reader

    out = []
    with open(path, "rb") as f:
        for c in make_reader(f).get_summary().chunk_indexes:
            f.seek(c.chunk_start_offset + 9)
            body = f.read(c.chunk_length - 9)
            (n,) = struct.unpack_from("<I", body, 28)
            out.append(zstandard.ZstdDecompressor().decompress(body[40 + n :],
                                                               max_output_size=c.uncompressed_size))
    return out


def write_check_cost(n: int, out: Path, seed: int = 1, rounds: int = 5) -> dict[str, float]:
    """CPU microseconds per sample: to write one shard of n samples (generated beforehand) with the writer's
    value check ("on") and without it ("off"), medians of alternated rounds; the check alone over the same
    samples ("check"), the data section CRC32 alone (zlib.crc32 of the shard's bytes, "crc") and generating
    the samples ("generate", once)."""
    import zlib

    from synthtraj.generator.engines import run_metadata
    from synthtraj.generator.samples import generate_samples
    from synthtraj.store import shards
    from synthtraj.store.shards import shard_name, write_shard

    chain = default_chain()
    make_bank(chain, seed, CONFIG.bank_size, CONFIG.bank_steps)
    t = time.process_time()
    samples = list(generate_samples(CONFIG, chain, seed, 0, n))
    generate = (time.process_time() - t) / n * 1e6
    meta = run_metadata(CONFIG, chain, seed, n, n)
    out.mkdir(parents=True, exist_ok=True)
    checked, unchecked, crc, alone = [], [], [], []
    check = shards.check_sample
    for _ in range(rounds):
        t = time.process_time()
        for s in samples:
            check(s, "bench")
        alone.append((time.process_time() - t) / n * 1e6)
        for spent, fn in ((checked, check), (unchecked, lambda s, where: None)):
            shards.check_sample = fn
            (out / shard_name(0)).unlink(missing_ok=True)
            t = time.process_time()
            write_shard(out, 0, samples, meta)
            spent.append((time.process_time() - t) / n * 1e6)
        shards.check_sample = check
        data = (out / shard_name(0)).read_bytes()
        t = time.process_time()
        zlib.crc32(data)
        crc.append((time.process_time() - t) / n * 1e6)
    return {"on": float(np.median(checked)), "off": float(np.median(unchecked)),
            "check": float(np.median(alone)), "crc": float(np.median(crc)), "generate": generate}


def read_check_cost(path: Path, rounds: int = 3) -> tuple[float, float, float, float]:
    """CPU microseconds per sample of (the up-front verify_dirs pass, one epoch of ShardDataset items in a
    random order, the same epoch in order, decode of every message), each the best of `rounds`, alternated."""
    from predictor.data import ShardDataset
    from synthtraj.store import codec
    from synthtraj.store.shards import verify_dirs

    n = len(ShardReader(path))
    order = np.random.default_rng(0).permutation(n).tolist()
    reader = ShardReader(path)
    msgs = [codec.encode(reader[i]) for i in range(min(n, 2000))]
    best = [float("inf")] * 4

    def verify():
        verify_dirs([path])

    def epoch(idx):
        ds = ShardDataset([path])
        for i in idx:
            ds[i]

    def decode():
        for m in msgs:
            codec.decode(m)

    for _ in range(rounds):
        for k, fn in enumerate((verify, lambda: epoch(order), lambda: epoch(range(n)), decode)):
            t = time.process_time()
            fn()
            best[k] = min(best[k], (time.process_time() - t) / (len(msgs) if k == 3 else n) * 1e6)
    return tuple(best)


def print_check_costs(n: int, out: Path, pipeline: float | None) -> None:
    """Section 7: the value checks' cost on the write and the read path (see the module docstring)."""
    w = write_check_cost(min(n, 2000), out / "write")
    base = pipeline if pipeline is not None else w["generate"] + w["off"]
    cost = w["check"] + w["crc"]
    print(f"checks, write  {w['check']:8.1f} us CPU/sample value check alone "
          f"({w['on'] - w['off']:.0f} us between write_shard on {w['on']:.0f} and off {w['off']:.0f}), "
          f"{w['crc']:.1f} us data section CRC32: "
          f"{100 * cost / base:.1f} % of the pipeline's {base:.0f} us CPU/sample (target <= 5 %)")
    if not (out / "shards").is_dir():
        generate_dataset(out / "shards", n, CONFIG, default_chain(), seed=0, workers=1, overwrite=True)
    verify, rnd, seq, dec = read_check_cost(out / "shards")
    print(f"checks, read   {verify:8.1f} us CPU/sample verify_dirs once before the first step; an epoch of "
          f"items {rnd:.0f} us random order ({100 * verify / rnd:.1f} % of one epoch, "
          f"{10 * verify / rnd:.1f} % of the default 10; target <= 5 %), {seq:.0f} us in order; decode alone "
          f"{dec:.0f} us")


def peak_rss_mb(n: int, workers: int) -> float:
    """Largest RSS (MB) of the parent and any pool process of a fresh `synthtraj generate --n n`."""
    out = Path(tempfile.mkdtemp(prefix="synthtraj-rss-"))
    code = (
        "import resource, sys\n"
        "from synthtraj.cli import cli\n"
        "try:\n"
        f"    cli(['generate', '-o', {str(out)!r}, '--n', '{n}', '--workers', '{workers}', '--overwrite'])\n"
        "except SystemExit:\n"
        "    pass\n"
        "me = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
        "kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss\n"
        "print(max(me, kids) / 1024)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    shutil.rmtree(out, ignore_errors=True)
    return float(res.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=16000)
    ap.add_argument("--workers", type=int, default=os.cpu_count())
    ap.add_argument("--cpu-n", type=int, default=2000, help="samples for the one-process CPU comparison")
    ap.add_argument("--rss", default="2000,8000,32000", help="n values for the memory check ('' skips)")
    ap.add_argument("--checks-only", action="store_true", help="only section 6, the value checks' cost")
    args = ap.parse_args()
    print(f"cores: {os.cpu_count()}, affinity: {sorted(os.sched_getaffinity(0))}, workers: {args.workers}, "
          f"n: {args.n}, branching 5, max futures 5, load average before: {os.getloadavg()[0]:.2f}")
    out = Path(tempfile.mkdtemp(prefix="synthtraj-bench-"))
    if args.checks_only:
        try:
            print_check_costs(args.n, out, None)
        finally:
            shutil.rmtree(out, ignore_errors=True)
        return
    try:
        full, fl_cpu, ratios, at_ours, mixed, once = cpu_per_sample(args.cpu_n, out / "cpu")
        print(f"one process    {full:8.0f} us CPU/sample pipeline, {fl_cpu:.0f} us CPU/sample raster floor "
              f"(draw + pack + zstd level 3 of the stored map), medians of {len(ratios)} alternating rounds: "
              f"{np.median(ratios):.2f} x floor (rounds {min(ratios):.2f}-{max(ratios):.2f}; target <= 2); "
              f"{at_ours:.2f} x the floor compressed at the writer's level instead")
        print(f"interleaved    {np.median(mixed):8.2f} x floor, the floor timed batch by batch inside the "
              f"pipeline's run (rounds {min(mixed):.2f}-{max(mixed):.2f}; target <= 2)")
        costs = ", ".join(f"{k} {v:.0f} ms" for k, v in once.items())
        print(f"once a process {costs} (outside the figures above; "
              f"{sum(once.values()) * 1e3 / (args.n / args.workers):.0f} us/sample over --n on --workers)")
        print(f"projected      {2e6 / full:8.0f} samples/s on 2 cores (2 / CPU s per sample; target >= 2000)")
        e2e, manifest = end_to_end(args.n, args.workers, out / "shards")
        fl = floor(args.n, args.workers)
        bps = manifest["bytes"] / manifest["count"]
        print(f"end to end     {e2e:8.0f} samples/s wall, {args.workers} workers ({args.n / e2e:.1f} s; "
              f"measured under load {os.getloadavg()[0]:.1f}); floor {fl:.0f} samples/s wall: "
              f"{fl / e2e:.2f} x")
        print(f"storage        {bps:8.0f} bytes/sample (target <= 4096)")
        cpu_rate = read_cpu(out / "shards")
        seq, shuffled, rnd = read_speed(out / "shards")
        print(f"read + decode  {cpu_rate:8.0f} samples per CPU second, one core (target >= 10000); wall "
              f"{seq:.0f} sequential, {shuffled:.0f} chunk-shuffled ({shuffled / seq:.2f} x sequential, "
              f"target >= 0.8), {rnd:.0f} random access")
        zck, crc = integrity_cost(out / "shards")
        print(f"integrity      {zck:8.1f} us CPU/sample zstd content checksum (written), "
              f"{crc:.1f} us CPU/sample a chunk CRC32 would add (not written); "
              f"pipeline {full:.0f} us CPU/sample")
        print_check_costs(args.n, out, full)
        if args.rss:
            for n in (int(v) for v in args.rss.split(",")):
                print(f"peak RSS       {peak_rss_mb(n, args.workers):8.0f} MB   generate --n {n}")
        print(f"load average after: {os.getloadavg()[0]:.2f}; own max RSS "
              f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")
    finally:
        shutil.rmtree(out, ignore_errors=True)


if __name__ == "__main__":
    main()
