"""Training curves of run folders: validation and `--eval-shards` FDE@4s against optimiser steps, from each
run's metrics.jsonl, in one PNG.

    python -m predictor.curves RUN [RUN ...] -o curves.png [--label NAME ...]

Each run is one colour; validation is the solid line, the eval set (e.g. windows of the training drives)
dashed. A run still training is drawn as far as it got.
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import click
import cv2
import numpy as np

from predictor.cli import Command
from predictor.errors import PredictorError
from synthtraj.reports.drawing import FONT, Axes, draw_axes, nice_ticks, write_png

# BGR, one per run
COLOURS = ((180, 90, 30), (40, 120, 230), (60, 160, 60), (150, 60, 170), (40, 40, 200), (120, 120, 0))
SIZE = (760, 420)  # px (width, height)
BOX = (70, 60, 740, 370)  # plot window (left, top, right, bottom) px; the legend above it (more runs: lower)
DASH = 8.0  # px of each dash and gap of the eval curves


def read_curve(run: Path) -> dict[str, np.ndarray]:
    """(steps, val FDE@4s, eval FDE@4s) arrays of a run folder's metrics.jsonl (NaN where not measured)."""
    path = run / "metrics.jsonl"
    try:
        rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    except (OSError, ValueError) as e:
        raise PredictorError(f"{path}: cannot read the run's metrics ({e})") from None
    rows = [r for r in rows if "step" in r]
    if not rows:
        raise PredictorError(f"{path}: no finished epoch yet")
    keys = {"step": "step", "val": "val_fde_4s", "eval": "eval_fde_4s"}
    return {k: np.array([r.get(key, np.nan) for r in rows], np.float64) for k, key in keys.items()}


def draw_curves(curves: list[dict[str, np.ndarray]], labels: list[str]) -> np.ndarray:
    """(H, W, 3) uint8 BGR: every curve's val (solid) and eval (dashed) FDE@4s against steps, with axes and a
    legend."""
    img = np.full((SIZE[1], SIZE[0], 3), 255, np.uint8)
    ys = np.concatenate([np.concatenate([c["val"], c["eval"]]) for c in curves])
    ys = ys[np.isfinite(ys)]
    box = (BOX[0], max(BOX[1], 28 + 16 * len(curves)), *BOX[2:])
    ax = Axes(box, (0.0, max(float(c["step"].max()) for c in curves)),
              (0.0, float(np.ceil(ys.max())) if len(ys) else 1.0))
    draw_axes(img, ax, [(v, f"{v:g}") for v in nice_ticks(*ax.xlim, 6)],
              [(v, f"{v:g}") for v in nice_ticks(*ax.ylim, 5)], "optimiser steps", "FDE@4s, m")
    for k, (c, label) in enumerate(zip(curves, labels)):
        colour = COLOURS[k % len(COLOURS)]
        for key, dashed in (("val", False), ("eval", True)):
            ok = np.isfinite(c[key])
            pts = np.stack([ax.x(c["step"][ok]), ax.y(c[key][ok])], axis=1)
            for a, b in itertools.pairwise(pts):
                n = max(1, int(np.hypot(*(b - a)) / DASH)) if dashed else 1
                t = np.linspace(0.0, 1.0, n + 1)[:, None]
                ends = np.rint(a + (b - a) * t).astype(int)
                for j in range(0, n, 2 if dashed else 1):
                    cv2.line(img, tuple(map(int, ends[j])), tuple(map(int, ends[j + 1])), colour, 2,
                             cv2.LINE_AA)
        cv2.putText(img, f"{label}: validation (solid), eval set (dashed)", (BOX[0] + 60, 16 + 16 * k), FONT,
                    0.42, colour, 1, cv2.LINE_AA)
    return img


@click.command(cls=Command, context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("runs", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("-o", "--out", required=True, type=click.Path(path_type=Path), help="PNG to write.")
@click.option("--label", "labels", multiple=True, help="A name per run, in order (default: folder names).")
def main(runs: tuple[Path, ...], out: Path, labels: tuple[str, ...]) -> None:
    """Draw the validation and eval FDE@4s of RUNS (run folders) against steps into OUT."""
    names = list(labels) + [r.name for r in runs[len(labels):]]
    write_png(out, draw_curves([read_curve(r) for r in runs], names))
    click.echo(f"wrote {out}")


if __name__ == "__main__":
    main()
