#!/usr/bin/env bash
# Training curves at the long budget (width 128, 6000 steps of 32, one core): the paper's recipe
# (predictor.train --preset paper) against ours, real-only, seed 0, on KITTI train without drives 9, 13, 28,
# validated on those drives every epoch (mantra protocol) and evaluated on two of the training drives, 5 and
# 11 (--eval-shards: "train FDE", windows the model trains on). Nothing here touches the test split.
# Resumable: rerun the same line.
# usage: results/paper-recipe/run.sh RECIPE(paper|ours) WORK   (WORK: where fit/, val/ and the runs go)
set -euo pipefail
RECIPE=$1; WORK=$2; SEED=${SEED:-0}
PY=${PY:-python}
: "${SYNTHTRAJ_KITTI:?set SYNTHTRAJ_KITTI to the KITTI folder}"
mkdir -p "$WORK"
( flock 9
  [ -f "$WORK/fit/manifest.json" ] || $PY -m synthtraj.cli convert "$SYNTHTRAJ_KITTI" -o "$WORK/fit" --split train --val-drives 9,13,28
  [ -f "$WORK/val/manifest.json" ] || $PY -m synthtraj.cli convert "$SYNTHTRAJ_KITTI" -o "$WORK/val" --split val --val-drives 9,13,28
  [ -f "$WORK/seen/manifest.json" ] || $PY -m synthtraj.cli convert "$SYNTHTRAJ_KITTI" -o "$WORK/seen" --split val --val-drives 5,11
) 9>"$WORK/.lock"
R="$WORK/run-$RECIPE-real-s$SEED"
PRESET=(); [ "$RECIPE" = paper ] && PRESET=(--preset paper)
RESUME=(); [ -f "$R/last.pt" ] && RESUME=(--resume)
$PY -m predictor.train "${PRESET[@]}" --shards "$WORK/fit" --val-shards "$WORK/val" --eval-shards "$WORK/seen" \
  --epochs 1000 --max-steps 6000 --batch-size 32 --width 128 --workers 0 --threads 1 --seed "$SEED" \
  -o "$R" "${RESUME[@]}"
