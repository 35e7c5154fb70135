"""Command line: a thin layer over the library. Every bad input ends as one line `error: …` and exit code 2.

Commands live beside each other in this file; each one parses its options into the library's config
dataclass and calls one library function.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import click

from synthtraj import __version__
from synthtraj.errors import SynthtrajError, os_error_message
from synthtraj.options import (
    CLUSTERS,
    MAX_BANK_SIZE,
    MAX_BRANCHING,
    MAX_CELL_HOLES,
    MAX_CLUSTERS,
    MAX_LANE_WIDTH,
    MAX_LATERAL_ACCEL,
    MAX_SIDEWALK,
    MAX_WORKERS,
    SEED32_MAX,
    SEED_MAX,
    Finite,
    InputPath,
    LaneProbs,
    OutputDir,
    OutputFile,
    seed_type,
)
from synthtraj.safety import SafeStderr, cap_workers, check_outputs


class CliError(click.ClickException):
    """A one-line user error, exit code 2 (like click's own usage errors)."""

    exit_code = 2

    def show(self, file=None) -> None:
        """The error line on stderr; on stdout when stderr cannot be written (a full disk, a closed pipe)."""
        try:
            click.echo(f"error: {self.format_message()}", file=file or sys.stderr)
        except (OSError, ValueError):
            click.echo(f"error: {self.format_message()}")


class OneLineErrors:
    """Mixin for click commands and groups: usage errors, library errors and I/O errors (permission, disk full,
    file too large, is a directory: `error: PATH: reason`) end as one line `error: …`, exit 2. The library's
    writers remove their temp files before the error gets here."""

    def make_context(self, info_name, args, parent=None, **extra):
        try:
            return super().make_context(info_name, args, parent=parent, **extra)
        except click.UsageError as e:
            raise CliError(_usage_message(e)) from None

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except SynthtrajError as e:
            raise CliError(str(e)) from None
        except click.UsageError as e:
            raise CliError(_usage_message(e)) from None
        except OSError as e:
            raise CliError(os_error_message(e)) from None


def _usage_message(e: click.UsageError) -> str:
    """click's message; a bad value as `--flag: message` (the flag as written in --help)."""
    if isinstance(e, click.BadParameter) and not isinstance(e, click.MissingParameter) and e.param is not None \
            and e.param_hint is None:
        p = e.param
        name = "/".join(p.opts) if isinstance(p, click.Option) else p.human_readable_name
        return f"{name}: {e.message}"
    return e.format_message()


class Group(OneLineErrors, click.Group):
    """The `synthtraj` group: every subcommand's bad input ends as one line, exit 2."""


@click.group(cls=Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="synthtraj")
def cli() -> None:
    """Build trajectory-prediction datasets from synthetic Markov-chain trajectories.

    \b
    synthtraj fit-chain PATH -o chain.npz        fit the Markov chain on real tracks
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
        click.option("--time-unit", default="s", show_default=True, type=click.Choice(["s", "ms", "us", "ns"]),
                     help="tracks: unit of a numeric t column (a Parquet timestamp/duration column carries "
                          "its own)."),
        click.option("--xy-unit", default="m", show_default=True, type=click.Choice(["m", "cm", "mm"]),
                     help="tracks: unit of the x and y columns."),
    ]
    for opt in reversed(opts):
        f = opt(f)
    return f


@cli.command("fit-chain")
@click.argument("path", type=InputPath())
@click.option("-o", "--output", required=True, type=OutputFile(),
              help="Chain file to write (.npz); its folder must exist. Written atomically.")
@click.option("--clusters", default=CLUSTERS, show_default=True, type=click.IntRange(1, MAX_CLUSTERS),
              help=f"K-means clusters C over the (rho m, theta deg) offsets (1..{MAX_CLUSTERS}; the paper: "
                   "40).")
@click.option("--order", default=2, show_default=True, type=click.IntRange(1, 3),
              help="States are N consecutive clusters (1..3).")
@click.option("--split", type=click.Choice(["train", "test", "all"]),
              help="kitti: drives to fit on (DESIRE split; default train).")
@click.option("--seed", default=0, show_default=True, type=seed_type(SEED32_MAX),
              help=f"K-means seed (0..{SEED32_MAX}).")
@click.option("--max-jump", default=1.0, show_default=True, type=Finite(0, 100),
              help="m/step: a step this much longer than the step before or after it is a tracker glitch "
                   "(1.0: 10 m/s in 0.1 s), never drawn; 0 keeps every step (0.7.0's chain).")
@click.option("--classes",
              help="Tracks to fit on: vehicles (default; kitti Car, Van, Truck, the embedded chain's choice; "
                   "av2 vehicle, bus; tracks car, van, truck, bus, vehicle, any case), all, or a comma list "
                   "such as Car,Van. A table without a class column keeps every track.")
@_dataset_options
def fit_chain(path: Path, output: Path, clusters: int, order: int, split: str | None, seed: int,
              max_jump: float, classes: str | None, fmt: str, hz: float | None, min_speed: float | None, still_time: float,
              focal_only: bool, time_unit: str, xy_unit: str) -> None:
    """Fit the Markov chain of polar offsets on the real tracks in PATH.

    PATH is a MANTRA-format KITTI folder (kitti_dataset.json), a track table or a folder of them, or AV2
    scenarios (see README "Your own data"). Offsets are steps of rho metres and theta degrees of heading
    change at 10 Hz.
    """
    from synthtraj.chain import ChainConfig, MarkovChain
    from synthtraj.datasets import Filters, fit_tracks

    check_outputs([path], files={"-o/--output": output})
    t0 = time.perf_counter()
    config = ChainConfig(clusters=clusters, order=order, seed=seed, max_jump=max_jump)
    tracks, sources, provenance = fit_tracks(path, fmt, split, Filters(classes, min_speed, still_time,
                                                                       focal_only), hz,
                                             time_unit=time_unit, xy_unit=xy_unit)
    chain = MarkovChain.fit(tracks, config, sources, provenance)
    chain.save(output)
    _print_summary(chain.summary())
    click.echo(f"{'time:':<22}{time.perf_counter() - t0:.1f} s")
    click.echo(f"wrote {output}")


@cli.command("inspect")
@click.argument("path", type=InputPath())
@click.option("--png", type=OutputFile(),
              help="Chain files: draw the clusters in (rho m, theta deg), coloured by cluster, into this PNG. "
                   "Shard directories: a grid of samples like the paper's Fig. 1 (purple road, pink sidewalk, "
                   "red past, green futures; the vehicle drives up).")
@click.option("--n", "n_png", type=click.IntRange(1, 100000),
              help="Shard directories: samples in the --png grid (default 12, at most 100) or the --foxglove view "
                   "(default 100), evenly spaced over the set.")
@click.option("--foxglove", type=OutputFile(),
              help="Shard directories: write a companion MCAP for Foxglove (foxglove.Grid map in Fig. 1 colours, "
                   "foxglove.RawImage, past and futures as foxglove.SceneUpdate line strips), one sample per "
                   "second of log time. Needs pip install 'synthtraj[foxglove]'.")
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
    from synthtraj.chain import MarkovChain, cluster_image

    chain = MarkovChain.load(path)
    _print_summary(chain.summary())
    if png is not None:
        _write_png(png, cluster_image(chain))
        click.echo(f"wrote {png}")


def _inspect_shards(path: Path, png: Path | None, n_png: int | None, check: bool, foxglove: Path | None) -> None:
    """The shard-directory branch of `inspect`: summary, optional full check, grid PNG, Foxglove view."""
    import json

    from synthtraj import foxglove as fox
    from synthtraj.drawing import render_grid
    from synthtraj.inspection import check_dir, inspect_dir
    from synthtraj.shards import ShardReader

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


def _workers(value: str) -> int:
    """--workers: 'auto' (the CPUs available) or 1..MAX_WORKERS, capped at the CPUs available (with a note)."""
    if value == "auto":
        return cap_workers(MAX_WORKERS)[0]
    try:
        n = int(value)
    except ValueError:
        raise click.UsageError(f"--workers must be 'auto' or an integer in 1..{MAX_WORKERS}, got {value!r}") from None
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


@cli.command("generate")
@click.option("-o", "--output", required=True, type=OutputDir(),
              help="Shard directory to write (created; must be empty unless --resume/--overwrite).")
@click.option("--n", "n", default=16000, show_default=True, type=click.IntRange(min=1), help="Samples.")
@click.option("--branching", default=5, show_default=True, type=click.IntRange(1, MAX_BRANCHING),
              help="Branching factor b in 1..B, at least the futures: b - 1 forks/crossroads (1 = no "
              f"intersection; paper: up to 5; at most {MAX_BRANCHING}).")
@click.option("--max-futures", default=5, show_default=True, type=click.IntRange(1, 5),
              help="Futures wanted per sample: uniform in 1..F, each extra one leaving the own future 0.2-1.5 s "
                   "ahead (paper: 5).")
@click.option("--fork-share", default=1.0, show_default=True, type=Finite(0, 1),
              help="Share of extra futures that turn onto a fork road (0..1); the others continue the chain "
                   "from their point of the future with other transitions (mostly other speeds on the same "
                   "road). Default 1 since 0.9.0, adopted on validation drives; 0.8.0 and before: 0 "
                   "(data/README.md, \"Futures\").")
@click.option("--fork-fallback/--no-fork-fallback", default=True, show_default=True,
              help="Keep the extra futures that continuations would keep, each on its fork where the fork ends "
                   "more than a lane off the vehicle's path, else the continuation (futures per sample and speeds "
                   "as with --fork-share 0); without it a fork that stays near the path is dropped.")
@click.option("--lateral-accel", default=2.0, show_default=True, type=Finite(0, MAX_LATERAL_ACCEL, min_open=True),
              help="Most lateral acceleration in m/s2 of a future turning onto its fork; 2 keeps the yaw rates "
                   f"over every future KITTI-like (0.8.0 and before: 3; data/README.md; at most {MAX_LATERAL_ACCEL:g}).")
@click.option("--chain", "chain_path", type=InputPath(),
              help="Chain file from fit-chain (default: the embedded KITTI chain). An order-1 chain gives the "
                   "paper's single-state ablation.")
@click.option("--seed", default=0, show_default=True, type=seed_type(SEED_MAX),
              help="Run seed (0..2**63-1): sample i depends only on (seed, i).")
@click.option("--workers", default="auto", show_default=True,
              help="Processes (auto = CPU cores); any number gives the same bytes.")
@click.option("--shard-size", default=1000, show_default=True, type=click.IntRange(min=1),
              help="Samples per shard file.")
@click.option("--resume", is_flag=True, help="Finish an interrupted run with the same options.")
@click.option("--overwrite", is_flag=True, help="Replace an existing shard directory.")
@click.option("--lane-width", default=6.0, show_default=True, type=Finite(0, MAX_LANE_WIDTH, min_open=True),
              help=f"Metres per lane (paper: 6; at most {MAX_LANE_WIDTH:g}).")
@click.option("--two-lane-prob", default=0.3, show_default=True, type=Finite(0, 1),
              help="Share of roads with two lanes (double width).")
@click.option("--lanes", "lane_probs", default="paper", show_default=True, type=LaneProbs(),
              help="Lanes of the vehicle's road: 'paper' (one, or two with --two-lane-prob, like every other "
                   "road), 'kitti' (1..8 lanes, fitted to the road width at the present of KITTI's maps; "
                   "data/README.md) or probabilities of 1, 2, ... lanes, e.g. 0.5,0.3,0.2.")
@click.option("--sidewalk-max", default=1.5, show_default=True, type=Finite(0, MAX_SIDEWALK),
              help=f"Widest sidewalk in metres (paper: 1.5; at most {MAX_SIDEWALK:g}); the width varies along "
                   "each road.")
@click.option("--cell-holes", default=1.0, show_default=True, type=Finite(0, MAX_CELL_HOLES),
              help="Multiply the probabilities of the LiDAR noise's 1, 2 and 4 m cell holes (0.096, 0.084, "
                   f"0.132: fitted to KITTI's hole shares) by this (at most {MAX_CELL_HOLES:g}); 1.08 with --lanes "
                   "kitti keeps KITTI's hole shares on the wider roads (data/README.md).")
@click.option("--bank-size", default=1024, show_default=True, type=click.IntRange(16, MAX_BANK_SIZE),
              help="Chain walks of 400 steps drawn once per run and process, that every sample's motion "
                   f"is spliced from (16..{MAX_BANK_SIZE}); more walks: more varied motion, slower to draw.")
@click.option("--no-lidar-noise", is_flag=True, help="Ablation: no LiDAR-like noise.")
@click.option("--no-shift", is_flag=True, help="Ablation: no lateral shift of the trajectory on its road.")
@click.option("--no-unreachable", is_flag=True, help="Ablation: no unreachable roads.")
@click.option("--match-speeds/--no-match-speeds", default=True, show_default=True,
              help="Start each vehicle's motion where the chain's next 10 s average the speed of a real window "
                   "(the chain's window speeds): sample speeds like the real data's, not the chain's long run.")
@click.option("--keep-speed/--no-keep-speed", default=False, show_default=True,
              help="Each join of the vehicle's motion takes, of 4 fitting chain pieces, the one that keeps it nearest "
                   "its own 10 s mean speed: fast vehicles stay fast, as KITTI's do (the chain alone regresses to "
                   "its mean speed; compare's fast_speed_change).")
@click.option("--keep-speed-min", default=0.0, show_default=True, type=Finite(0, 100), metavar="M/S",
              help="--keep-speed holds only vehicles whose first 10 s average at least this speed (slower ones "
                   "start and stop as the chain has them).")
@click.option("--pull-away/--no-pull-away", default=True, show_default=True,
              help="Let the extra futures of a vehicle that stands pull away (chain motion that stands, then "
                   "goes), so standing vehicles get several futures too.")
@click.option("--engine", default="local", show_default=True, type=click.Choice(["local", "ray"]),
              help="local: a process pool here; ray: one Ray task per shard (pip install 'synthtraj[ray]'), "
                   "the same bytes. Ray nodes must all see OUTPUT.")
@click.option("--address", help="--engine ray: 'auto' (this machine's cluster) or HOST:PORT; default: start a "
                                "local Ray with --workers CPUs.")
def generate(output: Path, n: int, branching: int, max_futures: int, fork_share: float, fork_fallback: bool,
             lateral_accel: float, chain_path: Path | None, seed: int,
             workers: str, shard_size: int, resume: bool, overwrite: bool, lane_width: float,
             two_lane_prob: float, lane_probs: tuple[float, ...], sidewalk_max: float, cell_holes: float,
             bank_size: int, no_lidar_noise: bool,
             no_shift: bool, no_unreachable: bool, match_speeds: bool, keep_speed: bool, keep_speed_min: float,
             pull_away: bool, engine: str,
             address: str | None) -> None:
    """Generate synthetic samples (map, past, 1..5 futures) into MCAP shards in OUTPUT."""
    from synthtraj import engines
    from synthtraj.chain import MarkovChain, default_chain
    from synthtraj.samples import GeneratorConfig, scaled_cell_holes

    if resume and overwrite:
        raise click.UsageError("--resume and --overwrite exclude each other")
    check_outputs([chain_path], folders={"-o/--output": output})
    n_workers = _workers(workers)
    chain = MarkovChain.load(chain_path) if chain_path is not None else default_chain()
    config = GeneratorConfig(lane_width=lane_width, two_lane_prob=two_lane_prob, lane_probs=lane_probs,
                             sidewalk_max=sidewalk_max,
                             branching=branching, max_futures=max_futures, fork_share=fork_share,
                             fork_fallback=fork_fallback, lateral_accel=lateral_accel,
                             lidar_noise=not no_lidar_noise,
                             shift=not no_shift, unreachable=not no_unreachable,
                             match_speeds=match_speeds, keep_speed=keep_speed, keep_speed_min=keep_speed_min,
                             pull_away=pull_away,
                             bank_size=bank_size,
                             **scaled_cell_holes(cell_holes))
    engines.check(engine, address)
    progress = _Progress(n, "generate")
    manifest = engines.generate(output, n, config, chain, seed=seed, shard_size=shard_size, workers=n_workers,
                                resume=resume, overwrite=overwrite, on_shard=progress, engine=engine,
                                address=address)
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
@click.option("--no-map", is_flag=True, help="tracks: background-only maps (tag map=none), for data without maps.")
@click.option("--crossings", default="road", show_default=True, type=click.Choice(["road", "label"]),
              help="av2: draw pedestrian crossings as road (1) or as label 3.")
@_dataset_options
def convert(path: Path, output: Path, split: str | None, val_drives: str, protocol: str | None, shard_size: int,
            overwrite: bool, classes: str | None, name: str | None, no_map: bool, crossings: str, fmt: str, hz: float | None,
            min_speed: float | None, still_time: float, focal_only: bool, time_unit: str, xy_unit: str) -> None:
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
              help="Draw each statistic's two distributions overlaid (real blue, synthetic orange) into this PNG.")
@click.option("--json", "json_path", type=OutputFile(),
              help="Write the full report (every statistic, the reference split) as JSON. Written atomically.")
@click.option("--workers", default="auto", show_default=True,
              help="Processes that read and measure (auto = CPU cores); any number gives the same report.")
@click.option("--futures", default="each", show_default=True, type=click.Choice(["each", "own"]),
              help="Motion over the past + each future (a sample with F futures gives F trajectories), or + the "
                   "vehicle's own (first) future only, one trajectory per sample as in real data.")
def compare(real: Path, synthetic: Path, png: Path | None, json_path: Path | None, workers: str,
            futures: str) -> None:
    """Realism report of the SYNTHETIC shard directory against the REAL one.

    Per statistic (motion, maps, futures; definitions in synthtraj/compare.py and the README): median
    [p5, p95] of both sets and their Wasserstein-1 distance, or for shares the two values and their difference;
    beside it the same distance between two halves of REAL (split by drive), what real data is to itself.
    """
    from synthtraj import compare as cmp
    from synthtraj.shards import write_json_atomic

    check_outputs([real, synthetic], files={"--png": png, "--json": json_path})
    n_workers = _workers(workers)
    t0 = time.perf_counter()
    report, real_m, syn_m = cmp.compare(real, synthetic, cmp.CompareConfig(futures=futures), workers=n_workers)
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

    from synthtraj.files import write_atomic

    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise click.UsageError(f"--png {path}: could not encode the image")
    write_atomic(path, buf.tobytes())


def main() -> None:
    """Console entry point (`synthtraj`)."""
    cli(prog_name="synthtraj")


if __name__ == "__main__":
    main()
