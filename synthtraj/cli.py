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
    MAX_BRANCHING,
    MAX_CLUSTERS,
    MAX_LANE_WIDTH,
    MAX_SIDEWALK,
    MAX_WORKERS,
    SEED32_MAX,
    SEED_MAX,
    Finite,
    InputPath,
    OutputDir,
    OutputFile,
    seed_type,
)


class CliError(click.ClickException):
    """A one-line user error, exit code 2 (like click's own usage errors)."""

    exit_code = 2

    def show(self, file=None) -> None:
        click.echo(f"error: {self.format_message()}", file=file or sys.stderr)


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
    synthtraj fit-chain KITTI_DIR -o chain.npz   fit the Markov chain on real tracks
    synthtraj generate -o shards/                synthetic samples into MCAP shards
    synthtraj convert KITTI_DIR -o kitti-test/   real KITTI windows into the same format
    synthtraj inspect PATH                       summarise a chain file or a shard directory
    synthtraj compare REAL/ SYNTHETIC/           realism report: statistics, W1, real-vs-real reference
    """


def _print_summary(summary: dict) -> None:
    for key, value in summary.items():
        if isinstance(value, dict):
            value = ", ".join(f"{k} sha256 {v}" for k, v in value.items()) or "-"
        click.echo(f"{key + ':':<22}{value}")


@cli.command("fit-chain")
@click.argument("kitti_dir", type=InputPath())
@click.option("-o", "--output", required=True, type=OutputFile(),
              help="Chain file to write (.npz); its folder must exist. Written atomically.")
@click.option("--clusters", default=40, show_default=True, type=click.IntRange(1, MAX_CLUSTERS),
              help=f"K-means clusters C over the (rho m, theta deg) offsets (1..{MAX_CLUSTERS}).")
@click.option("--order", default=2, show_default=True, type=click.IntRange(1, 3),
              help="States are N consecutive clusters (1..3).")
@click.option("--split", default="train", show_default=True, type=click.Choice(["train", "test", "all"]),
              help="KITTI drives to fit on (DESIRE split).")
@click.option("--seed", default=0, show_default=True, type=seed_type(SEED32_MAX),
              help=f"K-means seed (0..{SEED32_MAX}).")
@click.option("--classes", default="vehicles", show_default=True,
              help="Tracks to fit on: vehicles (Car, Van, Truck; the embedded chain's choice, see "
                   "data/README.md), all, or a comma list such as Car,Van.")
def fit_chain(kitti_dir: Path, output: Path, clusters: int, order: int, split: str, seed: int,
              classes: str) -> None:
    """Fit the Markov chain of polar offsets on the KITTI tracks in KITTI_DIR.

    KITTI_DIR is a MANTRA-format folder holding kitti_dataset.json (see data/README.md). Offsets are steps of
    rho metres and theta degrees of heading change at 10 Hz.
    """
    from synthtraj import kitti
    from synthtraj.chain import ChainConfig, MarkovChain

    t0 = time.perf_counter()
    config = ChainConfig(clusters=clusters, order=order, seed=seed)
    tracks = kitti.load_tracks(kitti_dir, split, kitti.resolve_classes(classes))
    if not tracks:
        raise click.UsageError(f"--classes {classes}: no track of these classes in the {split} split")
    provenance = {"split": split, "classes": classes}
    chain = MarkovChain.fit([t.xy for t in tracks], config, kitti.source_hashes(kitti_dir), provenance)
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
@click.option("--n", "n_png", default=12, show_default=True, type=click.IntRange(1, 100),
              help="Shard directories: samples in the --png grid (evenly spaced over the set).")
@click.option("--check", is_flag=True,
              help="Shard directories: validate every shard against the manifest (size, sha256, schema, "
                   "counts, every sample decodes); exit 2 naming what is wrong.")
def inspect(path: Path, png: Path | None, n_png: int, check: bool) -> None:
    """Summarise PATH: a chain file (.npz) or a shard directory."""
    if path.is_dir():
        _inspect_shards(path, png, n_png, check)
        return
    if not path.exists():
        what = "chain file" if path.suffix == ".npz" and not check else "shard directory"
        raise CliError(f"{path}: no such {what}")
    if check:
        raise CliError(f"{path}: --check needs a shard directory, this is a file")
    from synthtraj.chain import MarkovChain, cluster_image

    chain = MarkovChain.load(path)
    _print_summary(chain.summary())
    if png is not None:
        _write_png(png, cluster_image(chain))
        click.echo(f"wrote {png}")


def _inspect_shards(path: Path, png: Path | None, n_png: int, check: bool) -> None:
    """The shard-directory branch of `inspect`: summary, optional full check, optional grid PNG."""
    import json

    from synthtraj.maps import render_grid
    from synthtraj.shards import ShardReader, check_dir, inspect_dir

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
        reader = ShardReader(path, verify=False)
        picks = sorted({round(k * (len(reader) - 1) / max(n_png - 1, 1)) for k in range(min(n_png, len(reader)))})
        render_grid([reader[i] for i in picks], png)
        click.echo(f"wrote {png}")


def _workers(value: str) -> int | None:
    if value == "auto":
        return None
    try:
        n = int(value)
    except ValueError:
        raise click.UsageError(f"--workers must be 'auto' or an integer in 1..{MAX_WORKERS}, got {value!r}") from None
    if not 1 <= n <= MAX_WORKERS:
        raise click.UsageError(f"--workers must be 'auto' or an integer in 1..{MAX_WORKERS}, got {value}")
    return n


class _Progress:
    """Shard-level progress on stderr and the closing figures."""

    def __init__(self, total: int, label: str) -> None:
        self.bar = click.progressbar(length=total, label=label, file=sys.stderr, show_pos=True)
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


@cli.command("generate")
@click.option("-o", "--output", required=True, type=OutputDir(),
              help="Shard directory to write (created; must be empty unless --resume/--overwrite).")
@click.option("--n", "n", default=16000, show_default=True, type=click.IntRange(min=1), help="Samples.")
@click.option("--branching", default=5, show_default=True, type=click.IntRange(1, MAX_BRANCHING),
              help=f"Forks/crossroads per map: uniform in 1..B (paper: up to 5; at most {MAX_BRANCHING}).")
@click.option("--max-futures", default=5, show_default=True, type=click.IntRange(1, 5),
              help="Futures per sample: uniform in 1..F, each a continuation with its own road (paper: 5).")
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
@click.option("--sidewalk-max", default=1.5, show_default=True, type=Finite(0, MAX_SIDEWALK),
              help=f"Widest sidewalk in metres (paper: 1.5; at most {MAX_SIDEWALK:g}); the width varies along "
                   "each road.")
@click.option("--no-lidar-noise", is_flag=True, help="Ablation: no LiDAR-like noise.")
@click.option("--no-shift", is_flag=True, help="Ablation: no lateral shift of the trajectory on its road.")
@click.option("--no-unreachable", is_flag=True, help="Ablation: no unreachable roads.")
@click.option("--engine", default="local", show_default=True, type=click.Choice(["local", "ray"]),
              help="local: a process pool here; ray: one Ray task per shard (pip install 'synthtraj[ray]'), "
                   "the same bytes. Ray nodes must all see OUTPUT.")
@click.option("--address", help="--engine ray: 'auto' (this machine's cluster) or HOST:PORT; default: start a "
                                "local Ray with --workers CPUs.")
def generate(output: Path, n: int, branching: int, max_futures: int, chain_path: Path | None, seed: int,
             workers: str, shard_size: int, resume: bool, overwrite: bool, lane_width: float,
             two_lane_prob: float, sidewalk_max: float, no_lidar_noise: bool, no_shift: bool,
             no_unreachable: bool, engine: str, address: str | None) -> None:
    """Generate synthetic samples (map, past, 1..5 futures) into MCAP shards in OUTPUT."""
    from synthtraj import engines
    from synthtraj.chain import MarkovChain, default_chain
    from synthtraj.samples import GeneratorConfig

    if resume and overwrite:
        raise click.UsageError("--resume and --overwrite exclude each other")
    n_workers = _workers(workers)
    chain = MarkovChain.load(chain_path) if chain_path is not None else default_chain()
    config = GeneratorConfig(lane_width=lane_width, two_lane_prob=two_lane_prob, sidewalk_max=sidewalk_max,
                             branching=branching, max_futures=max_futures, lidar_noise=not no_lidar_noise,
                             shift=not no_shift, unreachable=not no_unreachable)
    engines.check(engine, address)
    progress = _Progress(n, "generate")
    manifest = engines.generate(output, n, config, chain, seed=seed, shard_size=shard_size, workers=n_workers,
                                resume=resume, overwrite=overwrite, on_shard=progress, engine=engine,
                                address=address)
    progress.finish(manifest)


@cli.command("convert")
@click.argument("kitti_dir", type=InputPath())
@click.option("-o", "--output", required=True, type=OutputDir(),
              help="Shard directory to write (created; must be empty unless --overwrite).")
@click.option("--split", default="test", show_default=True, type=click.Choice(["train", "test"]),
              help="KITTI drives (DESIRE split): 8613 train / 2907 test windows.")
@click.option("--protocol", default="mantra", show_default=True, type=click.Choice(["mantra", "clean"]),
              help="mantra zeroes stationary pasts and their futures like MANTRA's loader; clean keeps them.")
@click.option("--shard-size", default=1000, show_default=True, type=click.IntRange(min=1),
              help="Samples per shard file.")
@click.option("--overwrite", is_flag=True, help="Replace an existing shard directory.")
def convert(kitti_dir: Path, output: Path, split: str, protocol: str, shard_size: int, overwrite: bool) -> None:
    """Write the real KITTI windows of KITTI_DIR (MANTRA format) into shards, one future each."""
    from synthtraj import kitti
    from synthtraj.samples import convert_kitti

    progress = _Progress(kitti.count_windows(kitti_dir, split), f"convert {split}")
    manifest = convert_kitti(kitti_dir, output, split=split, protocol=protocol, shard_size=shard_size,
                             overwrite=overwrite, on_shard=progress)
    progress.finish(manifest)


@cli.command("compare")
@click.argument("real", type=InputPath())
@click.argument("synthetic", type=InputPath())
@click.option("--png", type=OutputFile(),
              help="Draw each statistic's two distributions overlaid (real blue, synthetic orange) into this PNG.")
@click.option("--json", "json_path", type=OutputFile(),
              help="Write the full report (every statistic, the reference split) as JSON. Written atomically.")
def compare(real: Path, synthetic: Path, png: Path | None, json_path: Path | None) -> None:
    """Realism report of the SYNTHETIC shard directory against the REAL one.

    Per statistic (motion, maps, futures; definitions in synthtraj/compare.py and the README): median
    [p5, p95] of both sets and their Wasserstein-1 distance, or for shares the two values and their difference;
    beside it the same distance between two halves of REAL (split by drive), what real data is to itself.
    """
    from synthtraj import compare as cmp
    from synthtraj.shards import write_json_atomic

    t0 = time.perf_counter()
    report, real_m, syn_m = cmp.compare(real, synthetic)
    dt = time.perf_counter() - t0
    ref = report["reference"]
    click.echo(f"real {real}: {report['real']['samples']} samples ({report['real']['zeroed']} zeroed by the "
               f"mantra protocol, left out of the 6 s motion statistics); synthetic {synthetic}: "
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
