"""Command line: a thin layer over the library. Every bad input ends as one line `error: …` and exit code 2.

Commands live beside each other in this file; each one parses its options into the library's config
dataclass and calls one library function.
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import click

from synthtraj import __version__
from synthtraj.clierrors import CliError, Group
from synthtraj.generator.chain import FIT_CHAIN_FLAGS, ChainConfig
from synthtraj.generator.engines import RUN_FLAGS, RunConfig
from synthtraj.generator.samples import GENERATE_FLAGS, GeneratorConfig
from synthtraj.limits import MAX_WORKERS
from synthtraj.options import InputPath, OutputDir, OutputFile
from synthtraj.safety import SafeStderr, cap_workers, check_outputs
from synthtraj.settings import config_options, options, resolve, table, to_toml


@click.group(cls=Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="synthtraj")
def cli() -> None:
    """Build trajectory-prediction datasets from synthetic Markov-chain trajectories.

    \b
    synthtraj fit-chain PATH                     fit the Markov chain on real tracks (chain.npz)
    synthtraj generate -o shards/                synthetic samples into MCAP shards
    synthtraj convert PATH -o real-test/         real windows (KITTI, tracks, AV2) into the same format
    synthtraj inspect PATH                       summarise a chain file or a shard directory
    synthtraj compare REAL/ SYNTHETIC/           realism report: statistics, W1, real-vs-real reference
    """


def _print_summary(summary: dict) -> None:
    for key, value in summary.items():
        if isinstance(value, dict):
            value = ", ".join(f"{k} sha256 {v}" for k, v in value.items()) or "-"
        click.echo(f"{key + ':':<22}{value}")


def _dataset_options(f):
    """Options fit-chain and convert share: the input format and the track filters (synthtraj.datasets)."""
    opts = [
        click.option("--format", "fmt", default="auto", show_default=True,
                     type=click.Choice(["auto", "kitti", "tracks", "av2"]),
                     help="Input: kitti (MANTRA folder), tracks (CSV/Parquet table or a folder of them), av2 "
                          "(Argoverse 2 scenario folders); auto tells them from PATH."),
        click.option("--hz", type=click.FloatRange(min=0, min_open=True),
                     help="tracks: ticks per second of a timestep/frame column (t in seconds needs none)."),
        click.option("--min-speed", type=click.FloatRange(min=0),
                     help="Stationary filter, m/s: cut stretches moving less than this over --still-time "
                          "(parked cars). Default: fit-chain on tracks/av2 1.0; kitti and convert off (0)."),
        click.option("--still-time", default=1.0, show_default=True,
                     type=click.FloatRange(min=0, min_open=True),
                     help="Stationary filter: span in seconds a still stretch must last."),
        click.option("--focal-only", is_flag=True, help="av2: only each scenario's focal track."),
        click.option("--time-unit", default="s", show_default=True,
                     type=click.Choice(["s", "ms", "us", "ns"]),
                     help="tracks: unit of a numeric t column (a Parquet timestamp/duration column carries "
                          "its own)."),
        click.option("--xy-unit", default="m", show_default=True, type=click.Choice(["m", "cm", "mm"]),
                     help="tracks: unit of the x and y columns."),
    ]
    for opt in reversed(opts):
        f = opt(f)
    return f


CHAIN_PRESETS = {"paper": {"chain": __import__("synthtraj.generator.chain", fromlist=["PAPER"]).PAPER}}


@cli.command("fit-chain")
@click.argument("path", type=InputPath())
@click.option("-o", "--output", default="chain.npz", show_default=True, type=OutputFile(),
              help="Chain file to write (.npz); its folder must exist. Written atomically.")
@options(ChainConfig, FIT_CHAIN_FLAGS[:2])
@click.option("--split", type=click.Choice(["train", "test", "all"]),
              help="kitti: drives to fit on (DESIRE split; default train).")
@options(ChainConfig, FIT_CHAIN_FLAGS[2:])
@click.option("--classes",
              help="Tracks to fit on: vehicles (default; kitti Car, Van, Truck, the embedded chain's choice; "
                   "av2 vehicle, bus; tracks car, van, truck, bus, vehicle, any case), all, or a comma list "
                   "such as Car,Van. A table without a class column keeps every track.")
@_dataset_options
@config_options(tuple(CHAIN_PRESETS))
@click.pass_context
def fit_chain(ctx: click.Context, path: Path, output: Path, split: str | None, classes: str | None, fmt: str,
              hz: float | None, min_speed: float | None, still_time: float, focal_only: bool, time_unit: str,
              xy_unit: str, **_) -> None:
    """Fit the Markov chain of polar offsets on the real tracks in PATH.

    PATH is a MANTRA-format KITTI folder (kitti_dataset.json), a track table or a folder of them, or AV2
    scenarios (see README "Your own data"). Offsets are steps of rho metres and theta degrees of heading
    change at 10 Hz. --preset paper fits the seed paper's chain (C = 40 clusters of the raw offsets).
    """
    from synthtraj.datasets import Filters, detect, fit_tracks
    from synthtraj.generator.chain import MarkovChain
    from synthtraj.generator.mapfit import fit_path_maps

    config = resolve(ctx, {"chain": ChainConfig()}, {"chain": FIT_CHAIN_FLAGS}, CHAIN_PRESETS)["chain"]
    if ctx.params["print_config"]:
        click.echo(to_toml({"chain": table(config)}), nl=False)
        return
    config.validate()
    check_outputs([path], files={"-o/--output": output})
    t0 = time.perf_counter()
    tracks, sources, provenance = fit_tracks(path, fmt, split, Filters(classes, min_speed, still_time,
                                                                       focal_only), hz,
                                             time_unit=time_unit, xy_unit=xy_unit)
    chain = MarkovChain.fit(tracks, config, sources, provenance)
    # where the tracks come with maps
    chain = chain.with_maps(fit_path_maps(path, detect(path) if fmt == "auto" else fmt, split or "train"))
    chain.save(output)
    _print_summary(chain.summary())
    click.echo(f"{'time:':<22}{time.perf_counter() - t0:.1f} s")
    click.echo(f"wrote {output}")


@cli.command("inspect")
@click.argument("path", type=InputPath())
@click.option("--png", type=OutputFile(),
              help="Chain files: draw the clusters in (rho m, theta deg), coloured by cluster, "
                   "into this PNG. Shard directories: a grid of samples like the paper's Fig. 1 "
                   "(purple road, pink sidewalk, red past, green futures; the vehicle drives up).")
@click.option("--n", "n_png", type=click.IntRange(1, 100000),
              help="Shard directories: samples in the --png grid "
                   "(default 12, at most 100) or the --foxglove view (default 100), "
                   "evenly spaced over the set.")
@click.option("--foxglove", type=OutputFile(),
              help="Shard directories: write a companion MCAP for Foxglove "
                   "(foxglove.Grid map in Fig. 1 colours, foxglove.RawImage, past and futures as "
                   "foxglove.SceneUpdate line strips), one sample per second of log time. Needs pip install "
                   "'synthtraj[foxglove]'.")
@click.option("--check", is_flag=True,
              help="Shard directories: validate every shard against the manifest (size, sha256, schema, "
                   "counts, every sample decodes); exit 2 naming what is wrong.")
def inspect(path: Path, png: Path | None, n_png: int | None, foxglove: Path | None, check: bool) -> None:
    """Summarise PATH: a chain file (.npz) or a shard directory."""
    if n_png is not None and png is None and foxglove is None:
        raise click.UsageError("--n: says how many samples --png or --foxglove draws; give one of them")
    check_outputs([path], files={"--png": png, "--foxglove": foxglove})
    if path.is_dir():
        _inspect_shards(path, png, n_png, check, foxglove)
        return
    if not path.exists():
        what = "chain file" if path.suffix == ".npz" and not check else "shard directory"
        raise CliError(f"{path}: no such {what}")
    if check:
        raise CliError(f"{path}: --check needs a shard directory, this is a file")
    if foxglove is not None:
        raise click.UsageError(f"--foxglove needs a shard directory, {path} is not one")
    from synthtraj.generator.chain import MarkovChain, cluster_image

    chain = MarkovChain.load(path)
    _print_summary(chain.summary())
    if png is not None:
        _write_png(png, cluster_image(chain))
        click.echo(f"wrote {png}")


def _inspect_shards(path: Path, png: Path | None, n_png: int | None, check: bool,
                    foxglove: Path | None) -> None:
    """The shard-directory branch of `inspect`: summary, optional full check, grid PNG, Foxglove view."""
    import json

    from synthtraj.reports import foxglove as fox
    from synthtraj.reports.drawing import render_grid
    from synthtraj.reports.inspection import check_dir, inspect_dir
    from synthtraj.store.shards import ShardReader

    if png is not None and (n_png or 12) > 100:
        raise click.UsageError(f"--n {n_png}: at most 100 samples in a --png grid")
    if check:
        problems = check_dir(path)
        for p in problems:
            click.echo(f"problem: {p}", err=True)
        if problems:
            raise CliError(f"{path}: {len(problems)} problem(s); first: {problems[0]}")
    info = inspect_dir(path)
    meta = info.pop("metadata")
    for key, value in info.items():
        if isinstance(value, dict):
            value = ", ".join(f"{k} {v}" for k, v in value.items()) or "-"
        click.echo(f"{key + ':':<26}{value}")
    click.echo(f"{'metadata:':<26}{json.dumps(meta, sort_keys=True)}")
    if check:
        click.echo(f"{'check:':<26}ok, every shard matches the manifest")
    if png is not None:
        reader = ShardReader(path)
        render_grid([reader[i] for i in fox.pick(len(reader), n_png or 12)], png)
        click.echo(f"wrote {png}")
    if foxglove is not None:
        count = fox.export(path, foxglove, n_png or 100)
        click.echo(f"wrote {foxglove} ({count} samples, one per second)")


class Workers(click.ParamType):
    """--workers: 'auto' (None) or an integer (its range: RunConfig's, or compare's 1..MAX_WORKERS)."""

    name = "auto|N"

    def convert(self, value, param, ctx):
        if value is None or value == "auto" or isinstance(value, int):
            return None if value == "auto" else value
        try:
            return int(value)
        except ValueError:
            self.fail(f"must be 'auto' or an integer in 1..{MAX_WORKERS}, got {value!r}", param, ctx)


def _workers(value: str | int | None) -> int:
    """--workers: 'auto' or None (the CPUs available) or 1..MAX_WORKERS, capped at the CPUs available (with a
    note)."""
    n = Workers().convert(value, None, None)
    if n is None:
        return cap_workers(MAX_WORKERS)[0]
    if not 1 <= n <= MAX_WORKERS:
        raise click.UsageError(f"--workers must be 'auto' or an integer in 1..{MAX_WORKERS}, got {value}")
    n, note = cap_workers(n)
    if note:
        click.echo(f"note: {note}", file=SafeStderr(sys.stderr))
    return n


class _Progress:
    """Shard-level progress on stderr and the closing figures. The bar starts with the first shard, so a run
    refused before it writes anything prints only its error line."""

    def __init__(self, total: int, label: str) -> None:
        self.err = SafeStderr(sys.stderr)  # a stderr that fails (2>/dev/full) must not end the run
        self.bar = click.progressbar(length=total, label=label, file=self.err, show_pos=True)
        self.started = False  # drawn from the first finished shard on: a run refused at once prints one line
        self.t0 = time.perf_counter()

    def __call__(self, entry: dict) -> None:
        if not self.started:
            self.bar.__enter__()
            self.started = True
        self.bar.update(entry["count"])

    def finish(self, manifest: dict) -> None:
        if self.started:
            self.bar.__exit__(None, None, None)
        n, dt = manifest["count"], time.perf_counter() - self.t0
        click.echo(f"{n} samples, {len(manifest['shards'])} shards, {manifest['bytes'] / max(n, 1):.0f} "
                   f"bytes/sample, {n / max(dt, 1e-9):.0f} samples/s")
        if self.err.broken:
            click.echo("note: stderr could not be written; no progress was shown")


GENERATE_PRESETS = {
    "paper": {"generator": __import__("synthtraj.generator.samples", fromlist=["PAPER"]).PAPER}}
# the maps' preset and the paper's map parameters (two_lane_prob: --config), then its ablations
_PAPER_MAP = ("maps", "lane_width", "sidewalk_max")


@cli.command("generate")
@click.option("-o", "--output", type=OutputDir(),
              help="Shard directory to write (created; must be empty unless --resume/--overwrite).")
@options(RunConfig, ("n",))
@options(GeneratorConfig, ("branching", "max_futures"))
@options(RunConfig, RUN_FLAGS[1:], types={"chain": InputPath(), "workers": Workers()})
@click.option("--resume", is_flag=True, help="Finish an interrupted run with the same settings.")
@click.option("--overwrite", is_flag=True, help="Replace an existing shard directory.")
@options(GeneratorConfig, _PAPER_MAP + ("lidar_noise", "shift", "unreachable"))
@config_options(tuple(GENERATE_PRESETS))
@click.pass_context
def generate(ctx: click.Context, output: Path | None, resume: bool, overwrite: bool, **_) -> None:
    """Generate synthetic samples (map, past, 1..5 futures) into MCAP shards in OUTPUT.

    Every setting has a default (shown below; the rest in --print-config); --preset paper starts from the seed
    paper's recipe, --config FILE.toml from a file (a shard directory's manifest records its settings).
    """
    from synthtraj.generator import engines
    from synthtraj.generator.chain import MarkovChain, default_chain

    objs = resolve(ctx, {"run": RunConfig(), "generator": GeneratorConfig()},
                   {"run": RUN_FLAGS, "generator": GENERATE_FLAGS}, GENERATE_PRESETS)
    run, config = objs["run"], objs["generator"]
    if ctx.params["print_config"]:
        click.echo(to_toml({"run": table(run), "generator": table(config)}), nl=False)
        return
    if output is None:
        raise click.UsageError("Missing option '-o' / '--output'.")
    if resume and overwrite:
        raise click.UsageError("--resume and --overwrite exclude each other")
    run.validate()
    config.validate()
    if run.engine == "ray" and run.address is None and os.environ.get("RAY_ADDRESS"):
        run = replace(run, address=os.environ["RAY_ADDRESS"])  # Ray's own way to name a cluster
    check_outputs([run.chain], folders={"-o/--output": output})
    n_workers = _workers(run.workers)
    chain = MarkovChain.load(Path(run.chain)) if run.chain is not None else default_chain()
    if config.maps == "fitted" and chain.maps is None:
        from synthtraj.generator.mapfit import NO_MAPS

        click.echo(f"note: the chain has {NO_MAPS}", err=True)
    engines.check(run.engine, run.address)
    progress = _Progress(run.n, "generate")
    manifest = engines.generate(output, run.n, config, chain, seed=run.seed, shard_size=run.shard_size,
                                workers=n_workers, resume=resume, overwrite=overwrite, on_shard=progress,
                                engine=run.engine, address=run.address)
    progress.finish(manifest)


@cli.command("convert")
@click.argument("path", type=InputPath())
@click.option("-o", "--output", required=True, type=OutputDir(),
              help="Shard directory to write (created; must be empty unless --overwrite).")
@click.option("--split", type=click.Choice(["train", "test", "val"]),
              help="kitti: drives (DESIRE split; default test): 8613 train / 2907 test windows; val: the "
                   "--val-drives alone.")
@click.option("--val-drives", default="", help="kitti: train drives held out for validation, e.g. 14,91 (837 "
              "windows): --split train leaves them out, --split val writes them alone.")
@click.option("--protocol", type=click.Choice(["mantra", "clean"]),
              help="mantra zeroes stationary pasts and their futures like MANTRA's loader; clean keeps them. "
                   "Default: mantra for kitti, clean otherwise.")
@click.option("--shard-size", default=1000, show_default=True, type=click.IntRange(min=1),
              help="Samples per shard file.")
@click.option("--overwrite", is_flag=True, help="Replace an existing shard directory.")
@click.option("--classes", help="tracks/av2: classes to convert (default all; vehicles or a comma list).")
@click.option("--name", help="Dataset name recorded in every sample's source (default: kitti, av2, or the "
                             "table's file/folder name); any name but 'synthetic' counts as real.")
@click.option("--no-map", is_flag=True, help="tracks: background-only maps (tag map=none), "
                                             "for data without maps.")
@click.option("--crossings", default="road", show_default=True, type=click.Choice(["road", "label"]),
              help="av2: draw pedestrian crossings as road (1) or as label 3.")
@_dataset_options
def convert(path: Path, output: Path, split: str | None, val_drives: str, protocol: str | None,
            shard_size: int, overwrite: bool, classes: str | None, name: str | None, no_map: bool,
            crossings: str, fmt: str, hz: float | None, min_speed: float | None, still_time: float,
            focal_only: bool, time_unit: str, xy_unit: str) -> None:
    """Write the real windows of PATH (KITTI, a track table or AV2 scenarios) into shards, one future each."""
    from synthtraj.datasets import Filters, plan_convert

    check_outputs([path], folders={"-o/--output": output})
    try:
        held = tuple(int(d) for d in val_drives.split(",") if d.strip())
    except ValueError:
        raise click.UsageError(f"--val-drives {val_drives}: give drive numbers, e.g. 14,91") from None
    plan = plan_convert(path, fmt, split, protocol, name, Filters(classes, min_speed, still_time, focal_only),
                        hz, no_map, crossings, val_drives=held, time_unit=time_unit, xy_unit=xy_unit)
    for note in plan.notes:
        click.echo(f"note: {note}", file=SafeStderr(sys.stderr))
    progress = _Progress(plan.count, plan.label)
    manifest = plan.write(output, shard_size=shard_size, overwrite=overwrite, on_shard=progress)
    progress.finish(manifest)


@cli.command("compare")
@click.argument("real", type=InputPath())
@click.argument("synthetic", type=InputPath())
@click.option("--png", type=OutputFile(),
              help="Draw each statistic's two distributions overlaid (real blue, synthetic orange) into "
                   "this PNG.")
@click.option("--json", "json_path", type=OutputFile(),
              help="Write the full report (every statistic, the reference split) as JSON. Written "
                   "atomically.")
@click.option("--workers", default="auto", show_default=True,
              help="Processes that read and measure (auto = CPU cores); any number gives the same report.")
@click.option("--futures", default="each", show_default=True, type=click.Choice(["each", "own"]),
              help="Motion over the past + each future (a sample with F futures gives F trajectories), or "
                   "+ the vehicle's own (first) future only, one trajectory per sample as in real data.")
@click.option("--held-out", type=InputPath(),
              help="Real shards the chain was not fitted on (e.g. convert --split val --val-drives 9,13,28 "
                   "beside a chain fitted without them): the memorisation guard compares synthetic and these "
                   "paths' distances to REAL's. Without it: REAL's halves (conservative).")
def compare(real: Path, synthetic: Path, png: Path | None, json_path: Path | None, workers: str,
            futures: str, held_out: Path | None) -> None:
    """Realism report of the SYNTHETIC shard directory against the REAL one.

    Per statistic (motion, maps, futures; definitions in synthtraj/reports/compare.py and the README): median
    [p5, p95] of both sets and their Wasserstein-1 distance, or for shares the two values and their
    difference; beside it the same distance between two halves of REAL (split by drive), what real data
    is to itself.
    """
    from synthtraj.reports import compare as cmp
    from synthtraj.store.shards import write_json_atomic

    check_outputs([real, synthetic, held_out], files={"--png": png, "--json": json_path})
    n_workers = _workers(workers)
    t0 = time.perf_counter()
    err = SafeStderr(sys.stderr)
    note = lambda line: click.echo(f"compare: {line} ({time.perf_counter() - t0:.0f} s)", file=err)
    report, real_m, syn_m = cmp.compare(real, synthetic, cmp.CompareConfig(futures=futures),
                                        workers=n_workers, held_out_dir=held_out, note=note)
    dt = time.perf_counter() - t0
    ref = report["reference"]
    zeroed = report["real"]["zeroed"]
    note = f" ({zeroed} zeroed by the mantra protocol: no 6 s motion)" if zeroed else ""
    click.echo(f"real {real}: {report['real']['samples']} samples{note}; synthetic {synthetic}: "
               f"{report['synthetic']['samples']} samples; reference: {ref['split']} halves of real "
               f"({ref['samples'][0]} / {ref['samples'][1]} samples)")
    click.echo(cmp.table(report))
    click.echo(f"measured in {dt:.1f} s")
    if json_path is not None:
        write_json_atomic(json_path, report)
        click.echo(f"wrote {json_path}")
    if png is not None:
        _write_png(png, cmp.render_png(report, real_m, syn_m))
        click.echo(f"wrote {png}")


def _write_png(path: Path, image) -> None:
    """Atomic PNG write (files.write_atomic)."""
    import cv2

    from synthtraj.store.files import write_atomic

    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise click.UsageError(f"--png {path}: could not encode the image")
    write_atomic(path, buf.tobytes())


def main() -> None:
    """Console entry point (`synthtraj`)."""
    cli(prog_name="synthtraj")


if __name__ == "__main__":
    main()
