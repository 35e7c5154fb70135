"""Checking and summarising a shard directory: `inspect --check` and the `inspect` summary."""

from __future__ import annotations

import collections
import json
import os
from pathlib import Path

import numpy as np

from synthtraj.errors import ShardError
from synthtraj.store.codec import check_sample
from synthtraj.store.outdir import STATE_FILES, is_ours
from synthtraj.store.shards import _READ_ERRORS, ShardReader, _OpenShard, load_manifest


def check_dir(path: str | os.PathLike) -> list[str]:
    """Validate a shard directory against its manifest: every shard's size, sha256, schema, metadata, message
    count, that every sample decodes with the right index, and its values (`codec.check_sample`: finite, in
    range, a 360 x 360 map of labels 0..3). Returns the problems found (empty = valid); a bad sample counts
    once per shard (the first)."""
    path = Path(path)
    try:
        manifest = load_manifest(path)
    except ShardError as e:
        return [str(e)]
    problems = []
    listed = {e["file"] for e in manifest["shards"]}
    for extra in sorted(p for p in path.iterdir() if is_ours(p.name) and p.name not in STATE_FILES):
        if extra.name not in listed:
            problems.append(f"{extra}: not listed in the manifest (left over from an interrupted run?)")
    for e in manifest["shards"]:
        f = path / e["file"]
        try:
            s = _OpenShard(f, e, verify=True)
        except ShardError as err:
            problems.append(str(err))
            continue
        try:
            meta = _file_metadata(s)
            if (meta.get("schema_version") != str(manifest["schema_version"])
                    or meta.get("count") != str(e["count"])):
                problems.append(f"{f}: metadata record disagrees with the manifest")
            elif json.loads(meta.get("metadata", "null")) != manifest["metadata"]:
                problems.append(f"{f}: generator metadata differs from the manifest's")
            for index in range(e["first_index"], e["first_index"] + e["count"]):
                check_sample(s.get(index), f"{f}: sample {index}")
        except ShardError as err:
            problems.append(str(err))
        except _READ_ERRORS as err:
            problems.append(f"{f}: corrupt shard ({type(err).__name__}: {err})")
        finally:
            s.close()
    return problems


def _file_metadata(s: _OpenShard) -> dict:
    records = [m for m in s.reader.iter_metadata() if m.name == "synthtraj"]
    if len(records) != 1:
        raise ShardError(f"{s.path}: expected one synthtraj metadata record, found {len(records)}")
    return dict(records[0].metadata)


def inspect_dir(path: str | os.PathLike, max_samples: int = 5000) -> dict:
    """Summary of a shard directory: counts, bytes, metadata, futures-per-sample histogram, kinematics
    (over up to `max_samples` evenly spaced samples) and map label shares."""
    reader = ShardReader(path)
    n = len(reader)
    m = reader.manifest
    idx = np.unique(np.linspace(0, n - 1, min(n, max_samples)).astype(np.int64)) if n else np.array([], int)
    hist: collections.Counter[int] = collections.Counter()
    sources: collections.Counter[str] = collections.Counter()
    past_speed, fut_speed, fut_len, turn, spread, labels = [], [], [], [], [], np.zeros(3)
    zeroed = 0
    for i in idx:
        s = reader[int(i)]
        hist[len(s.futures)] += 1
        sources[s.source] += 1
        zeroed += s.tags.get("zeroed") == "true"
        past_speed.append(np.linalg.norm(np.diff(s.past, axis=0), axis=1).mean() * 10)
        steps = np.diff(np.concatenate([np.zeros((len(s.futures), 1, 2), np.float32), s.futures], 1), axis=1)
        fut_speed.append(np.linalg.norm(steps, axis=2).mean() * 10)
        fut_len.append(np.linalg.norm(steps, axis=2).sum(1).mean())
        end = s.futures[:, -1]
        turn.append(np.degrees(np.abs(np.arctan2(end[:, 0], np.maximum(end[:, 1], 1e-6)))).mean())
        if len(s.futures) > 1:
            spread.append(np.linalg.norm(end[:, None] - end[None], axis=-1).max())
        labels += np.bincount(s.map.ravel(), minlength=3)[:3]
    reader.close()

    def stats(v: list[float]) -> dict:
        if not v:
            return {}
        a = np.asarray(v, dtype=np.float64)
        return {"mean": round(float(a.mean()), 3), "p5": round(float(np.percentile(a, 5)), 3),
                "p50": round(float(np.median(a)), 3), "p95": round(float(np.percentile(a, 95)), 3)}

    total = labels.sum() or 1
    return {
        "path": str(path),
        "samples": n,
        "shards": len(m["shards"]),
        "bytes": m["bytes"],
        "bytes_per_sample": round(m["bytes"] / n, 1) if n else None,
        "inspected": len(idx),
        "sources": dict(sources),
        "futures_per_sample": {str(k): hist[k] for k in sorted(hist)},
        "zeroed": zeroed,
        "past_speed_mps": stats(past_speed),
        "future_speed_mps": stats(fut_speed),
        "future_length_m": stats(fut_len),
        "future_end_bearing_deg": stats(turn),
        "future_endpoint_spread_m": stats(spread),
        "map_share": {"background": round(float(labels[0] / total), 4),
                      "road": round(float(labels[1] / total), 4),
                      "sidewalk": round(float(labels[2] / total), 4)},
        "metadata": m["metadata"],
    }
