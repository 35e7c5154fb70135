"""The paper's experiments on KITTI, one command per family; each generates its data, trains, evaluates.

python -m predictor.experiments main      --budget cpu -o results/   # Table 2: real / synthetic / mixed + baselines
python -m predictor.experiments losses    --budget cpu -o results/   # Table 3: MSE / Variety / Multimodality, mixed
python -m predictor.experiments ablations --budget cpu -o results/   # Table 4: no noise / shift / unreachable, N=1, no attention
python -m predictor.experiments clusters  --budget cpu -o results/   # Fig. 4: C = 20, 40, 60, 80
python -m predictor.experiments report -o results/                   # results/README.md (+ README headline) from the JSON

Every run of a family trains for the same number of optimiser steps (the budget), on the KITTI train split
converted once, synthetic data generated once per generator setting, and is evaluated once at its end on the
2907 KITTI test windows (`mantra` protocol): the model of the last step, never one picked on the test set.
Everything lands under --work (data, run folders with checkpoints every epoch); a family that is run again
skips finished runs and resumes an interrupted one from its last checkpoint. Raw numbers go to
results/<family>.json with protocol, budget, seed, hardware, wall time and git commit.
"""

from __future__ import annotations

import json
import math
import os
import platform
import subprocess
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import click
import torch

from predictor.cli import Command, PredictorError, set_threads
from predictor.data import ShardDataset
from predictor.evaluate import evaluate_model, load_checkpoint, trajectories, write_text_atomic
from predictor.metrics import LinearRegressor, constant_velocity, evaluate_arrays
from predictor.model import ModelConfig
from predictor.train import MAX_SAMPLES, MAX_STEPS, TrainConfig, train
from synthtraj.options import MAX_THREADS, SEED32_MAX, InputPath, OutputDir, OutputFile, seed_type

# Paper, Tables 2-4 (KITTI, K = 5, metres): ADE and FDE at 1-4 s where the paper gives them.
PAPER = {
    "main": {
        "Kalman": {"ade_4s": 3.03, "fde_4s": 7.41},
        "Linear": {"ade_4s": 1.64, "fde_4s": 4.73},
        "MLP": {"ade_4s": 1.53, "fde_4s": 4.12},
        "MANTRA": {"ade_4s": 0.94, "fde_4s": 2.48},
        "ours synthetic": {"ade_4s": 1.31, "fde_4s": 3.44},
        "ours real": {"ade_4s": 1.24, "fde_4s": 2.95},
        "ours mixed": {"ade_4s": 0.89, "fde_4s": 2.27},
    },
}


RECIPE = 3  # the training recipe's version (model head, loss rule, augmentation, schedule): in run folder names,
# so runs of an older recipe are never mistaken for finished runs of this one. 2: anchors, leftover none,
# mirror, cosine schedule. 3: the mirror is exact (column c -> 360 - c; 2 put the map 0.5 m off the track).


@dataclass(frozen=True)
class Budget:
    """How much training each run of a family gets. `full` is the paper-size setting for a GPU."""

    name: str
    width: int  # model width (paper: 256)
    steps: int  # optimiser steps per run, the same for every row of a family
    batch_size: int
    synthetic: int  # synthetic samples generated per generator setting (paper: ~16k)
    lr: float = 1e-3
    workers: int = 1  # DataLoader worker processes
    precision: str = "auto"  # bf16 autocast where the hardware runs it fast (AMX CPUs, CUDA), else fp32
    threads: int | None = None  # torch CPU threads (None: every core; 1 is far faster on a busy machine)


BUDGETS = {
    "cpu": Budget("cpu", width=128, steps=1500, batch_size=32, synthetic=16000, workers=0),
    "full": Budget("full", width=256, steps=20000, batch_size=64, synthetic=16000),
}


@dataclass(frozen=True)
class Run:
    """One row of a table: which data (synthetic generator overrides, chain), which loss, which model."""

    name: str
    real: bool = True  # train on the KITTI train split
    synthetic: bool = False  # train on synthetic shards
    loss: str = "multimodality"
    single_future: bool = False  # keep only the first ground truth of each sample (the paper's MSE/Variety)
    generator: tuple[tuple[str, object], ...] = ()  # GeneratorConfig overrides
    chain_order: int = 2
    chain_clusters: int = 40
    attention: bool = True
    anchors: bool = True  # K k-means anchors of the training futures (ours; False: the paper's head)
    leftover: str = "none"  # multimodality's unmatched predictions: "none" (ours) or "nearest" (the paper)

    def key(self) -> str:
        """Folder name of the run: its settings, not its name, so equal rows of two families share one run
        (main's mixed is losses' multimodality and ablations' full model)."""
        parts = [self.data_key() if self.synthetic else "nosyn", "real" if self.real else "noreal", self.loss]
        parts += ["single"] * self.single_future + ["noattn"] * (not self.attention)
        parts += ["noanchors"] * (not self.anchors) + [f"left-{self.leftover}"] * (self.leftover != "none")
        return "_".join(parts).replace("=", "-")

    def data_key(self) -> str:
        """Name of the synthetic dataset this run needs (runs with equal keys share it)."""
        parts = [f"{k}={v}" for k, v in self.generator]
        if (self.chain_order, self.chain_clusters) != (2, 40):
            parts.append(f"chain-C{self.chain_clusters}-N{self.chain_order}")
        return "syn-" + ("-".join(parts) if parts else "default")


MIXED = Run("mixed", real=True, synthetic=True)
FAMILIES: dict[str, list[Run]] = {
    "main": [Run("real", real=True), Run("synthetic", real=False, synthetic=True), MIXED],
    "losses": [
        replace(MIXED, name="mse", loss="mse", single_future=True),
        replace(MIXED, name="variety", loss="variety", single_future=True),
        replace(MIXED, name="multimodality"),
    ],
    "ablations": [
        replace(MIXED, name="no lidar noise", generator=(("lidar_noise", False),)),
        replace(MIXED, name="no shift", generator=(("shift", False),)),
        replace(MIXED, name="no unreachable roads", generator=(("unreachable", False),)),
        replace(MIXED, name="single chain states (N=1)", chain_order=1),
        replace(MIXED, name="no attention", attention=False),
        replace(MIXED, name="no anchors", anchors=False),
        replace(MIXED, name="paper's head (no anchors, leftover nearest)", anchors=False, leftover="nearest"),
        replace(MIXED, name="full model"),
    ],
    "clusters": [replace(MIXED, name=f"C={c}", chain_clusters=c) for c in (20, 40, 60, 80)],
}


def hardware() -> dict:
    """What the numbers were measured on."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    return {"cpu": cpu, "cores": os.cpu_count(), "gpu": gpu, "torch": torch.__version__}


def git_commit() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).parent, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


# ------------------------------------------------------------------------------------------------ data
def kitti_shards(kitti: Path, work: Path, split: str) -> Path:
    """The KITTI split converted once (mantra protocol) under work/."""
    from synthtraj.samples import convert_kitti
    from synthtraj.shards import check_dir

    out = work / f"kitti-{split}"
    if not (out / "manifest.json").exists() or check_dir(out):
        convert_kitti(kitti, out, split=split, protocol="mantra", overwrite=True)
    return out


def chain_for(run: Run, kitti: Path, work: Path):
    """The embedded chain for C=40, N=2; other settings are fitted on the KITTI train split and cached."""
    from synthtraj import kitti as kitti_mod
    from synthtraj.chain import MarkovChain, default_chain

    if (run.chain_order, run.chain_clusters) == (2, 40):
        return default_chain()
    path = work / f"chain-C{run.chain_clusters}-N{run.chain_order}.npz"
    if not path.exists():  # the embedded chain's recipe (split, classes, seed) with this run's C and N
        base = default_chain()
        prov = base.meta.get("provenance", {})
        split, classes = prov.get("split", "train"), prov.get("classes", "vehicles")
        tracks = [t.xy for t in kitti_mod.load_tracks(kitti, split, kitti_mod.resolve_classes(classes))]
        cfg = replace(base.config, clusters=run.chain_clusters, order=run.chain_order)
        MarkovChain.fit(tracks, cfg, kitti_mod.source_hashes(kitti), prov).save(path)
    return MarkovChain.load(path)


def synthetic_shards(run: Run, budget: Budget, kitti: Path, work: Path, seed: int) -> Path:
    """The run's synthetic dataset, generated once (resumed if interrupted)."""
    from synthtraj.samples import GeneratorConfig, generate_dataset

    out = work / f"{run.data_key()}-n{budget.synthetic}-s{seed}"
    if not (out / "manifest.json").exists():
        cfg = replace(GeneratorConfig(), **dict(run.generator))
        generate_dataset(out, budget.synthetic, cfg, chain_for(run, kitti, work), seed=seed,
                         resume=out.exists())
    return out


# ------------------------------------------------------------------------------------------------ runs
def run_folder(run: Run, budget: Budget, work: Path, seed: int) -> Path:
    """Where a run's checkpoints and result.json live: keyed by budget, recipe, settings and seed."""
    budget_key = f"{budget.name}-w{budget.width}-s{budget.steps}-n{budget.synthetic}-r{RECIPE}"
    return work / "runs" / budget_key / (run.key() + (f"_seed{seed}" if seed else ""))


def run_one(run: Run, family: str, budget: Budget, kitti: Path, work: Path, seed: int,
            test: ShardDataset, log=click.echo) -> dict:
    """Train one row (resuming its folder) and evaluate its last model on the test split."""
    folder = run_folder(run, budget, work, seed)
    done = folder / "result.json"
    if done.exists():  # this run, or the same settings under another family's name, is finished
        return json.loads(done.read_text()) | {"name": run.name, "family": family}
    shards = ([str(kitti_shards(kitti, work, "train"))] if run.real else []) + (
        [str(synthetic_shards(run, budget, kitti, work, seed))] if run.synthetic else [])
    model_cfg = ModelConfig(width=budget.width, attention=run.attention, anchors=run.anchors)
    probe = ShardDataset(shards, model_cfg)
    steps_per_epoch = max(1, len(probe) // budget.batch_size)
    epochs = -(-budget.steps // steps_per_epoch)
    cfg = TrainConfig(shards=shards, out=str(folder), epochs=epochs, loss=run.loss,
                      mix="balanced" if run.real and run.synthetic else "none",
                      batch_size=budget.batch_size, lr=budget.lr, seed=seed, max_steps=budget.steps,
                      single_future=run.single_future, leftover=run.leftover, workers=budget.workers,
                      precision=budget.precision,
                      threads=budget.threads,
                      resume=(folder / "last.pt").exists())
    log(f"[{family}] {run.name}: {len(probe)} training samples, {budget.steps} steps of {budget.batch_size}")
    t0 = time.perf_counter()
    previous = _elapsed(folder)
    train(cfg, model_cfg, log=log)
    train_s = previous + time.perf_counter() - t0
    (folder / "elapsed.txt").write_text(f"{train_s:.1f}\n")
    model, ckpt = load_checkpoint(folder / "last.pt")
    t1 = time.perf_counter()
    metrics = evaluate_model(model, test, batch_size=256)
    result = {"name": run.name, "family": family, "run": asdict(run), "metrics": metrics,
              "protocol": "mantra", "budget": asdict(budget), "seed": seed, "steps": ckpt["step"],
              "train_samples": len(probe), "train_seconds": round(train_s, 1),
              "eval_seconds": round(time.perf_counter() - t1, 1), "hardware": hardware(),
              "commit": git_commit()}
    write_text_atomic(done, json.dumps(result, indent=2) + "\n")
    log(f"[{family}] {run.name}: FDE@4s {metrics['fde_4s']:.2f} m, ADE@4s {metrics['ade_4s']:.2f} m "
        f"({train_s / 60:.1f} min training)")
    return result


def _elapsed(folder: Path) -> float:
    """Training seconds spent by earlier, interrupted attempts of a run."""
    try:
        return float((folder / "elapsed.txt").read_text())
    except (OSError, ValueError):
        return 0.0


def baselines(kitti: Path, work: Path, test: ShardDataset) -> list[dict]:
    """Constant velocity and least-squares linear on the same test split, by the same metric code."""
    past, future = trajectories(test)
    train_ds = ShardDataset([kitti_shards(kitti, work, "train")])
    rows = {"constant velocity": constant_velocity(past),
            "linear": LinearRegressor().fit(*trajectories(train_ds)).predict(past)}
    return [{"name": name, "family": "main", "baseline": True, "metrics": evaluate_arrays(pred, future),
             "protocol": "mantra", "hardware": hardware(), "commit": git_commit()} for name, pred in rows.items()]


def run_family(family: str, budget: Budget, kitti: Path, work: Path, out: Path, seed: int,
               only: tuple[str, ...] = (), readme: Path | None = None) -> list[dict]:
    test = ShardDataset([kitti_shards(kitti, work, "test")], ModelConfig(width=budget.width))
    results = baselines(kitti, work, test) if family == "main" else []
    for run in FAMILIES[family]:
        if only and run.name not in only:
            continue
        results.append(run_one(run, family, budget, kitti, work, seed, test))
        _write_results(out, family, budget, results, seed)
    _write_results(out, family, budget, results, seed)
    report(out, readme)
    return results


def _write_results(out: Path, family: str, budget: Budget, results: list[dict], seed: int = 0) -> None:
    """Write the family's rows; rows of earlier calls (e.g. with --only) that this one did not run stay."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{family}-{budget.name}{f'-seed{seed}' if seed else ''}.json"
    if path.exists():
        new = {r["name"] for r in results}
        kept = [r for r in load_results(path)["rows"] if r["name"] not in new]
        order = {name: i for i, name in enumerate(
            ["constant velocity", "linear"] + [r.name for r in FAMILIES[family]])}
        results = sorted(kept + results, key=lambda r: order.get(r["name"], len(order)))
    write_text_atomic(path, json.dumps({"family": family, "budget": budget.name, "seed": seed, "rows": results},
                                       indent=2) + "\n")


# ------------------------------------------------------------------------------------------------ report
def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _row_problem(r) -> str | None:
    """What is wrong with one results row (None: a row `family_table` and `seed_table` can print)."""
    if not isinstance(r, dict) or not isinstance(r.get("name"), str):
        return "a row without a name"
    m = r.get("metrics")
    if not isinstance(m, dict) or not all(_number(v) for v in m.values()) or not _number(m.get("n")):
        return f"row {r['name']!r}: metrics must be numbers, n included"
    if not isinstance(r.get("protocol"), str) or not isinstance(r.get("hardware", {}), dict):
        return f"row {r['name']!r}: protocol must be a string and hardware an object"
    if not isinstance(r.get("seed", 0), int):
        return f"row {r['name']!r}: seed must be an integer"
    if not r.get("baseline"):
        b = r.get("budget")
        if not (isinstance(b, dict) and isinstance(b.get("name"), str) and _number(b.get("width"))
                and _number(b.get("batch_size")) and _number(r.get("steps")) and _number(r.get("train_seconds"))):
            return f"row {r['name']!r}: needs budget (name, width, batch_size), steps and train_seconds"
        if not all(k in m for k in ("fde_4s", "ade_4s")):
            return f"row {r['name']!r}: metrics need fde_4s and ade_4s"
    return None


def load_results(path: Path) -> dict:
    """A family's results JSON ({family, budget, seed, rows}), checked; PredictorError naming the file."""
    try:
        data = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise PredictorError(f"{path}: not a results JSON ({e})") from None
    if not (isinstance(data, dict) and isinstance(data.get("family"), str) and isinstance(data.get("budget"), str)
            and isinstance(data.get("seed", 0), int) and isinstance(data.get("rows"), list)):
        raise PredictorError(f"{path}: not a results JSON (needs family, budget, seed and a list of rows)")
    for r in data["rows"]:
        problem = _row_problem(r)
        if problem:
            raise PredictorError(f"{path}: {problem}")
    return data


COLS = [f"ade_{i}s" for i in range(1, 5)] + [f"fde_{i}s" for i in range(1, 5)]


def _row(name: str, m: dict, extra: str = "") -> str:
    vals = " | ".join(f"{m[c]:.2f}" if c in m else "–" for c in COLS)
    return f"| {name} | {vals} | {extra} |"


def family_table(data: dict) -> str:
    """One family's results as a markdown table in the paper's layout, the paper's numbers beside ours."""
    head = "| method | " + " | ".join(f"{c[:3].upper()} {c[4:]}" for c in COLS) + " | budget, wall time |"
    lines = [head, "|---" * (len(COLS) + 2) + "|"]
    for r in data["rows"]:
        extra = "–" if r.get("baseline") else (
            f"{r['budget']['name']}: width {r['budget']['width']}, {r['steps']} steps × "
            f"{r['budget']['batch_size']}, {r['train_seconds'] / 60:.1f} min")
        lines.append(_row(f"ours: {r['name']}", r["metrics"], extra))
    for name, m in PAPER.get(data["family"], {}).items():
        lines.append(_row(f"paper: {name}", m, "paper, Table 2 (its full training)"))
    return "\n".join(lines)


def seed_table(out: Path, family: str = "main", budget: str = "cpu") -> str:
    """Trained rows of one family and budget over every seed in out/ (`<family>-<budget>[-seedN].json`):
    FDE@4s and ADE@4s as mean and range; '' when no row was run with more than one seed."""
    runs: dict[str, list[dict]] = {}
    for path in sorted(out.glob(f"{family}-{budget}*.json")):
        data = load_results(path)
        if data.get("family") != family or data.get("budget") != budget:
            continue
        for r in data["rows"]:
            if not r.get("baseline"):
                runs.setdefault(r["name"], []).append(r)
    if not any(len(v) > 1 for v in runs.values()):
        return ""
    lines = ["| method | seeds | FDE 4s mean (min–max) | ADE 4s mean (min–max) |", "|---|---|---|---|"]
    for name, rows in runs.items():
        rows = sorted(rows, key=lambda r: r.get("seed", 0))
        cells = []
        for col in ("fde_4s", "ade_4s"):
            v = [r["metrics"][col] for r in rows]
            cells.append(f"{sum(v) / len(v):.2f} ({min(v):.2f}–{max(v):.2f})")
        seeds = ", ".join(str(r.get("seed", 0)) for r in rows)
        lines.append(f"| ours: {name} | {seeds} | {cells[0]} | {cells[1]} |")
    return "\n".join(lines)


def report(out: Path, readme: Path | None = None) -> str:
    """Write out/README.md from every out/*.json; with `readme`, refresh its headline table (the main family
    at the cpu budget) between the markers `<!-- results:main -->` and `<!-- /results:main -->`."""
    sections = []
    if not out.is_dir():
        raise PredictorError(f"-o/--out {out}: no such folder of results JSON")
    for path in sorted(out.glob("*.json")):
        data = load_results(path)
        if not data.get("rows"):
            continue
        hw = next((r["hardware"] for r in data["rows"] if "hardware" in r), {})
        sections.append(f"## {data['family']} ({data['budget']} budget, seed {data.get('seed', 0)})\n\n"
                        f"KITTI test split, {data['rows'][0]['metrics']['n']} samples, protocol "
                        f"`{data['rows'][0]['protocol']}`, K = 5, metres. Hardware: {hw.get('cpu')}, "
                        f"{hw.get('cores')} cores, GPU {hw.get('gpu')}, torch {hw.get('torch')}. From "
                        f"`{path.name}`.\n\n{family_table(data)}\n")
    seeds = seed_table(out)
    if seeds:
        sections.insert(0, f"## main (cpu budget), over seeds\n\n{seeds}\n")
    text = ("# Results\n\nGenerated by `python -m predictor.experiments report -o results/` from the JSON files "
            "beside this page; do not edit by hand.\n\n" + "\n".join(sections))
    write_text_atomic(out / "README.md", text)
    main = out / "main-cpu.json"
    if readme is not None and readme.exists() and main.exists():
        start, end = "<!-- results:main -->", "<!-- /results:main -->"
        body = readme.read_text()
        if start in body and end in body:
            table = family_table(load_results(main))
            if seeds:
                table += "\n\nOver seeds (the same budget, each seed its own synthetic set and training run):\n\n" + seeds
            body = body[: body.index(start) + len(start)] + "\n" + table + "\n" + body[body.index(end):]
            write_text_atomic(readme, body)
    return text


# ------------------------------------------------------------------------------------------------ CLI
@click.command(cls=Command, context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("family", type=click.Choice([*FAMILIES, "report"]))
@click.option("--budget", type=click.Choice(list(BUDGETS)), default="cpu", show_default=True,
              help="cpu: reduced width and steps for a 2-core machine; full: paper-size, for a GPU.")
@click.option("-o", "--out", type=OutputDir(), default=Path("results"), show_default=True,
              help="Where <family>-<budget>.json and README.md go.")
@click.option("--work", type=OutputDir(), default=Path("work"), show_default=True,
              help="Data and run folders (large; not for git).")
@click.option("--kitti", type=InputPath(), envvar="SYNTHTRAJ_KITTI",
              help="MANTRA-format KITTI folder [env SYNTHTRAJ_KITTI].")
@click.option("--seed", default=0, show_default=True, type=seed_type(SEED32_MAX), help=f"0..{SEED32_MAX}.")
@click.option("--only", multiple=True, help="Run only the rows with this name (repeatable).")
@click.option("--steps", type=click.IntRange(1, MAX_STEPS), help="Override the budget's optimiser steps per run.")
@click.option("--synthetic", type=click.IntRange(1, MAX_SAMPLES), help="Override the budget's synthetic samples.")
@click.option("--threads", type=click.IntRange(1, MAX_THREADS), help="Torch CPU threads (default: all cores).")
@click.option("--readme", type=OutputFile(), default=Path("README.md"), show_default=True,
              help="README whose headline table (between <!-- results:main --> markers) is refreshed.")
def main(family, budget, out, work, kitti, seed, only, steps, synthetic, threads, readme) -> None:
    """Run one experiment family of the paper on KITTI (resumable), or rebuild the report."""
    if family == "report":
        report(out, readme)
        click.echo(f"wrote {out / 'README.md'}")
        return
    if kitti is None or not (Path(kitti) / "kitti_dataset.json").is_file():
        raise PredictorError("--kitti: give the MANTRA-format KITTI folder (or set SYNTHTRAJ_KITTI)")
    b = replace(BUDGETS[budget], steps=steps or BUDGETS[budget].steps,
                synthetic=synthetic or BUDGETS[budget].synthetic, threads=threads or BUDGETS[budget].threads)
    set_threads(b.threads)
    run_family(family, b, Path(kitti), work, out, seed, only, readme)


if __name__ == "__main__":
    main(prog_name="python -m predictor.experiments")
