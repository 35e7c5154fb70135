"""Every bad input of every command ends as one line `error: …` naming the flag or file, exit code 2, no
traceback, and leaves the file system as it was (names, sizes and mtimes of every file under the test
folders).

Commands: synthtraj fit-chain, generate, convert, inspect, compare; predictor train, evaluate, experiments.
Categories: option values (ranges, finite floats, seeds, documented maxima, impossible combinations), input
files (missing, malformed, edited chain files), output paths (empty, a file, a folder, a special file, a
missing folder, a folder that cannot be written), and a full disk (RLIMIT_FSIZE in a subprocess).

A folder that cannot be written is chmod 0o555; as root (where permissions do not stop writes) the same
PermissionError is raised by a shim around the file-system calls for paths inside that folder.
"""

from __future__ import annotations

import builtins
import contextlib
import errno
import io
import json
import os
import shutil
import signal
import stat
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from test_cli_chain import _videos
from test_kitti import write_kitti_folder
from test_predictor_data import make_shards

from predictor import evaluate, experiments, train
from synthtraj.cli import cli
from synthtraj.generator.chain import DEFAULT_CHAIN_PATH, ChainConfig, MarkovChain

ROOT = Path(__file__).resolve().parents[1]
FAST_TRAIN = ["--width", "8", "--batch-size", "4", "--workers", "0", "--threads", "1"]
GEN = ["--n", "3", "--shard-size", "3", "--workers", "1"]


# ------------------------------------------------------------------------------------------------- fixtures
@dataclass
class World:
    """Inputs every case may read (built once); `base` is snapshotted around every case."""

    base: Path
    kitti: Path  # MANTRA-format folder, wiggly tracks, maps
    chain: Path  # a copy of the embedded chain
    shards: Path  # toy synthetic shards (12 samples)
    test: Path  # toy kitti shards (9 samples)
    empty: Path  # an empty folder
    ckpt: Path  # a width-8 checkpoint
    results: Path  # a folder with a valid results JSON
    file: Path  # a plain file
    fifo: Path  # a special file (a FIFO; a char device node when root)
    ro: Path  # a folder nobody may write into (see `readonly`)
    extra: dict[str, Path] = field(default_factory=dict)


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> World:
    base = tmp_path_factory.mktemp("bad")
    kitti = write_kitti_folder(base / "kitti", videos=_videos())
    chain = base / "chain.npz"
    shutil.copyfile(DEFAULT_CHAIN_PATH, chain)
    shards = make_shards(base / "syn", 12)
    test = make_shards(base / "test", 9, "kitti", seed=5, n_futures=1)
    (base / "empty").mkdir()
    run_dir = base / "run"
    r = CliRunner().invoke(train.main,
                           ["--shards", str(shards), "-o", str(run_dir), *FAST_TRAIN, "--epochs", "1",
                                        "--max-steps", "1"])
    assert r.exit_code == 0, r.output
    results = base / "results"
    results.mkdir()
    shutil.copyfile(ROOT / "results" / "history" / "v0.3" / "main-cpu.json", results / "main-cpu.json")
    (base / "file").write_text("x")
    fifo = base / "special"
    if os.geteuid() == 0:
        os.mknod(fifo, 0o666 | stat.S_IFCHR, os.makedev(1, 7))  # like /dev/full, but ours to lose
    else:
        os.mkfifo(fifo)
    ro = base / "ro"
    ro.mkdir()
    (ro / "kept.txt").write_text("x")
    w = World(base, kitti, chain, shards, test, base / "empty", run_dir / "last.pt", results, base / "file",
              fifo, ro)
    w.extra.update(_chain_variants(base))
    w.extra.update(_results_variants(base))
    w.extra.update(_shard_variants(base, shards))
    w.extra.update(_kitti_variants(base, kitti))
    garbage_run = base / "garbage-run"
    garbage_run.mkdir()
    (garbage_run / "last.pt").write_bytes(b"not a checkpoint")
    w.extra["run:garbage"] = garbage_run
    readme_dir = base / "results-readme-dir"
    shutil.copytree(results, readme_dir)
    (readme_dir / "README.md").mkdir()
    w.extra["results:readme_dir"] = readme_dir
    return w


def _meta_edits(meta: dict) -> dict[str, dict]:
    """Edits of the chain file's JSON meta: `config_X` sets a config field, None drops a key."""

    def meta_with(**kw):
        m = json.loads(json.dumps(meta))
        for k, v in kw.items():
            if k.startswith("config_"):
                m["config"][k[7:]] = v
            elif v is None:
                m.pop(k, None)
            else:
                m[k] = v
        return np.array(json.dumps(m))

    return {
        "no_sha": {"meta": meta_with(sha256=None)},
        "wrong_sha": {"meta": meta_with(sha256="0" * 64)},
        "meta_not_json": {"meta": np.array("{not json")},
        "meta_list": {"meta": np.array("[1, 2]")},
        "no_config": {"meta": meta_with(config=None)},
        "clusters_float": {"meta": meta_with(config_clusters=1e9)},
        "clusters_huge": {"meta": meta_with(config_clusters=10**9)},
        "clusters_string": {"meta": meta_with(config_clusters="40")},
        "clusters_zero": {"meta": meta_with(config_clusters=0)},
        "order_9": {"meta": meta_with(config_order=9)},
        "order_bool": {"meta": meta_with(config_order=True)},
        "rho_nan": {"meta": meta_with(config_rho_min=float("nan"))},
        "extra_field": {"meta": meta_with(config_bogus=1)},
    }


def _array_edits(good: dict) -> dict[str, dict]:
    """Edits of the chain file's arrays (None drops the array)."""
    ms = good["member_start"].copy()
    non_monotone = ms.copy()
    non_monotone[5], non_monotone[6] = non_monotone[6], non_monotone[5]
    beyond = ms.copy()
    beyond[-1] += 1000
    nan_members = good["members"].copy()
    nan_members[3, 0] = np.nan
    inf_centroids = good["centroids"].copy()
    inf_centroids[0, 1] = np.inf
    bad_states = good["states2"].copy()
    bad_states[0, 0] = 999
    bad_trans = good["trans2"].copy()
    bad_trans[0, 0] = 10**6
    neg_counts = good["trans2"].copy()
    neg_counts[0, 2] = -5
    return {
        "member_start_non_monotone": {"member_start": non_monotone},
        "member_start_beyond": {"member_start": beyond},
        "member_start_short": {"member_start": ms[:-1]},
        "member_start_float": {"member_start": ms.astype(np.float64)},
        "members_nan": {"members": nan_members},
        "members_int": {"members": good["members"].astype(np.int32)},
        "members_1d": {"members": good["members"].ravel()},
        "centroids_inf": {"centroids": inf_centroids},
        "centroids_shape": {"centroids": good["centroids"][:-1]},
        "unigram_negative": {"unigram": -good["unigram"]},
        "states_out_of_range": {"states2": bad_states},
        "states_unsorted": {"states2": good["states2"][::-1].copy()},
        "states_too_many": {"states2": np.zeros((10**5, 2), np.int16)},
        "trans_row_out_of_range": {"trans2": bad_trans},
        "trans_negative_count": {"trans2": neg_counts},
        "trans_shape": {"trans2": good["trans2"][:, :2].copy()},
        "no_states": {"states2": None},
        "version_7": {"version": np.int64(7)},
        "no_version": {"version": None},
        "noise_nan": {"noise_points": good["noise_points"] + np.nan},
        "noise_smooth_short": {"noise_smooth": good["noise_smooth"][:-1]},
        "noise_starts_beyond": {"noise_starts": good["noise_starts"] + len(good["noise_points"])},
        "noise_window_even": {"noise_window": np.int64(30)},
        "no_noise": {"noise_points": None},
        "version_4": {"version": np.int64(4)},  # a file before the tracker-noise model: refit
    }


def _chain_variants(base: Path) -> dict[str, Path]:
    """Edited copies of the embedded chain file: each must be refused, one line naming the file."""
    with np.load(DEFAULT_CHAIN_PATH) as z:
        good = {k: z[k] for k in z.files}
    folder = base / "chains"
    folder.mkdir()
    out = {}
    for name, change in (_meta_edits(json.loads(str(good["meta"]))) | _array_edits(good)).items():
        arrays = {k: v for k, v in ({**good, **change}).items() if v is not None}
        path = folder / f"{name}.npz"
        np.savez(path, **arrays)
        out[f"chain:{name}"] = path
    trunc = folder / "truncated.npz"
    trunc.write_bytes(DEFAULT_CHAIN_PATH.read_bytes()[:500])
    out["chain:truncated"] = trunc
    garbage = folder / "garbage.npz"
    garbage.write_bytes(b"PK\x03\x04 not a zip")
    out["chain:garbage"] = garbage
    rng = np.random.default_rng(0)  # a valid chain fitted on tracks too short for a window: no noise windows
    MarkovChain.fit([np.cumsum(rng.normal(0.5, 0.1, (40, 2)), axis=0) for _ in range(20)],
                    ChainConfig(clusters=4, n_init=1)).save(folder / "short.npz")
    out["chain:short"] = folder / "short.npz"
    return out


def _results_variants(base: Path) -> dict[str, Path]:
    """Folders holding one bad results JSON each, for `experiments report`."""
    good = json.loads((ROOT / "results" / "history" / "v0.3" / "main-cpu.json").read_text())
    trained = next(i for i, r in enumerate(good["rows"]) if not r.get("baseline"))

    def with_row(**kw):
        d = json.loads(json.dumps(good))
        for k, v in kw.items():
            if v is None:
                d["rows"][trained].pop(k)
            else:
                d["rows"][trained][k] = v
        return json.dumps(d)

    def metrics(**kw):
        m = dict(good["rows"][trained]["metrics"])
        for k, v in kw.items():
            if v is None:
                m.pop(k)
            else:
                m[k] = v
        return m

    texts = {
        "not_json": "{rows: [",
        "list": "[1, 2, 3]",
        "no_rows": json.dumps({"family": "main", "budget": "cpu"}),
        "rows_object": json.dumps({"family": "main", "budget": "cpu", "rows": {"a": 1}}),
        "family_number": json.dumps({**good, "family": 3}),
        "seed_string": json.dumps({**good, "seed": "1"}),
        "row_string": json.dumps({**good, "rows": ["row"]}),
        "row_no_name": with_row(name=None),
        "row_no_metrics": with_row(metrics=None),
        "metric_string": with_row(metrics=metrics(fde_4s="2.5")),
        "metric_nan": with_row(metrics=metrics(fde_4s=float("nan"))),
        "no_n": with_row(metrics=metrics(n=None)),
        "no_fde": with_row(metrics=metrics(fde_4s=None)),
        "no_budget": with_row(budget=None),
        "budget_string": with_row(budget="cpu"),
        "no_steps": with_row(steps=None),
        "train_seconds_string": with_row(train_seconds="1 min"),
        "protocol_number": with_row(protocol=1),
        "hardware_list": with_row(hardware=[1]),
        "binary": None,
    }
    out = {}
    for name, text in texts.items():
        folder = base / "results-bad" / name
        folder.mkdir(parents=True)
        path = folder / "main-cpu.json"
        if text is None:
            path.write_bytes(b"\xff\xfe\x00garbage")
        else:
            path.write_text(text)
        out[f"results:{name}"] = folder
    return out


def _shard_variants(base: Path, shards: Path) -> dict[str, Path]:
    """Shard folders that must be refused: a shard linked to a file outside, no manifest, a plain file."""
    out = {}
    linked = base / "linked"
    shutil.copytree(shards, linked)
    outside = base / "outside.mcap"
    first = min(linked.glob("shard-*.mcap"))
    shutil.copyfile(first, outside)
    first.unlink()
    first.symlink_to(outside)
    out["shards:link_outside"] = linked
    no_manifest = base / "no-manifest"
    shutil.copytree(shards, no_manifest)
    (no_manifest / "manifest.json").unlink()
    out["shards:no_manifest"] = no_manifest
    truncated = base / "truncated-shard"
    shutil.copytree(shards, truncated)
    shard = min(truncated.glob("shard-*.mcap"))
    shard.write_bytes(shard.read_bytes()[:100])
    out["shards:truncated"] = truncated
    return out


def _kitti_variants(base: Path, kitti: Path) -> dict[str, Path]:
    """MANTRA-format folders that must be refused."""
    out = {}
    bad_json = base / "kitti-badjson"
    bad_json.mkdir()
    (bad_json / "kitti_dataset.json").write_text("{not json")
    (bad_json / "maps").mkdir()
    out["kitti:bad_json"] = bad_json
    top_list = base / "kitti-list"
    top_list.mkdir()
    (top_list / "kitti_dataset.json").write_text("[1, 2]")
    (top_list / "maps").mkdir()
    out["kitti:top_list"] = top_list
    no_maps = base / "kitti-nomaps"
    no_maps.mkdir()
    shutil.copyfile(kitti / "kitti_dataset.json", no_maps / "kitti_dataset.json")
    out["kitti:no_maps"] = no_maps
    bad_map = base / "kitti-badmap"
    shutil.copytree(kitti, bad_map)
    for png in (bad_map / "maps").glob("*.png"):
        png.write_bytes(b"\x89PNG not really")
    out["kitti:bad_map"] = bad_map
    return out


# ------------------------------------------------------------------------------------------------- helpers
def snapshot(*roots: Path) -> dict[str, tuple]:
    """Every path under roots: (kind, size, mtime_ns); folders by name only (their mtime changes on reads of
    nothing, but a created or removed entry shows as a key)."""
    snap = {}
    for root in roots:
        for dirpath, dirnames, filenames in os.walk(root):
            for name in dirnames:
                snap[os.path.join(dirpath, name)] = ("dir",)
            for name in filenames:
                p = os.path.join(dirpath, name)
                st = os.lstat(p)
                snap[p] = (stat.S_IFMT(st.st_mode), st.st_size, st.st_mtime_ns)
    return snap


_REAL = {"open": builtins.open, "io_open": io.open, "os_open": os.open, "mkdir": os.mkdir,
         "replace": os.replace, "rename": os.rename, "mkstemp": tempfile.mkstemp}


@contextlib.contextmanager
def readonly(folder: Path):
    """No file may be created or replaced in `folder`: chmod 0o555, and as root a shim that raises the
    PermissionError the kernel would."""
    folder.chmod(0o555)
    if os.geteuid() != 0:
        try:
            yield
        finally:
            folder.chmod(0o755)
        return
    inside = str(folder.resolve()) + os.sep

    def denied(path) -> bool:
        try:
            return os.path.abspath(os.fspath(path)).startswith(inside)
        except TypeError:  # a file descriptor
            return False

    def fail(path):
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), os.fspath(path))

    def guard_open(real):
        def opener(file, mode="r", *a, **kw):
            if any(c in mode for c in "wax+") and denied(file):
                fail(file)
            return real(file, mode, *a, **kw)
        return opener

    def os_open(path, flags, *a, **kw):
        if flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT) and denied(path):
            fail(path)
        return _REAL["os_open"](path, flags, *a, **kw)

    def guard_path(real):
        def call(src, *a, **kw):
            if denied(src) or any(denied(x) for x in a[:1] if isinstance(x, (str, os.PathLike))):
                fail(src if denied(src) else a[0])
            return real(src, *a, **kw)
        return call

    patches = {(builtins, "open"): guard_open(_REAL["open"]), (io, "open"): guard_open(_REAL["io_open"]),
               (os, "open"): os_open, (os, "mkdir"): guard_path(_REAL["mkdir"]),
               (os, "replace"): guard_path(_REAL["replace"]), (os, "rename"): guard_path(_REAL["rename"])}
    try:
        for (mod, name), fn in patches.items():
            setattr(mod, name, fn)
        yield
    finally:
        builtins.open, io.open, os.open = _REAL["open"], _REAL["io_open"], _REAL["os_open"]
        os.mkdir, os.replace, os.rename = _REAL["mkdir"], _REAL["replace"], _REAL["rename"]
        folder.chmod(0o755)


@dataclass
class Case:
    """One bad invocation: the command, its arguments (callables of World for paths), the words the error
    line must hold, and whether the output folder must be read-only."""

    id: str
    command: str  # synthtraj | train | evaluate | experiments
    args: Callable[[World, Path], list]
    needles: Callable[[World, Path], tuple] = lambda w, t: ()
    ro: bool = False


COMMANDS = {"synthtraj": cli, "train": train.main, "evaluate": evaluate.main, "experiments": experiments.main}


def invoke(case: Case, w: World, tmp: Path):
    args = [str(a) for a in case.args(w, tmp)]
    runner = CliRunner(env={"SYNTHTRAJ_KITTI": None})
    before = snapshot(w.base, tmp)
    with readonly(w.ro) if case.ro else contextlib.nullcontext():
        res = runner.invoke(COMMANDS[case.command], args, catch_exceptions=True)
    after = snapshot(w.base, tmp)
    return res, before, after, args


def assert_one_line(res, args, needles) -> None:
    out = res.output
    assert isinstance(res.exception, SystemExit) or res.exception is None, (args, repr(res.exception), out)
    assert res.exit_code == 2, (args, res.exit_code, out)
    assert "Traceback" not in out, (args, out)
    errors = [ln for ln in out.splitlines() if ln.startswith("error: ")]
    assert len(errors) == 1 and out.strip().splitlines()[-1] == errors[0], (args, out)
    for needle in needles:
        assert str(needle) in errors[0], (args, needle, errors[0])


# ------------------------------------------------------------------------------------------------- cases
def _fit(*extra):
    return lambda w, t: ["fit-chain", w.kitti, "-o", t / "c.npz", "--clusters", "3", *extra]


def _toml(t: Path, table: str, name: str = "s", **values) -> Path:
    """A settings file with one table, under the case's own folder."""
    from synthtraj.settings import to_toml

    path = t / f"{name}.toml"
    path.write_text(to_toml({table: values}))
    return path


def _gen(*extra, out=None):
    return lambda w, t: ["generate", "-o", out(w, t) if out else t / "out", *GEN, *extra]


def _train(*extra, shards=None, out=None):
    return lambda w, t: ["--shards", shards(w) if shards else w.shards, "-o", out(w, t) if out else t / "run",
                         *FAST_TRAIN, "--epochs", "1", "--max-steps", "1", *extra]


def _eval(*extra):
    return lambda w, t: ["--checkpoint", w.ckpt, "--shards", w.test, "--precision", "fp32", "--threads", "1",
                         *extra]


def _report(folder):
    return lambda w, t: ["report", "-o", folder(w, t), "--readme", t / "README.md"]


CASES: list[Case] = []


def add(id, command, args, needles=lambda w, t: (), ro=False) -> None:
    CASES.append(Case(id, command, args, needles if callable(needles) else (lambda w, t, n=needles: n), ro))


# fit-chain: options
for flag, values in {"--clusters": ["0", "-3", "1001", "100000", "x", "1.5", ""], "--order": ["0", "4", "x"],
                     "--seed": ["-1", str(2**32), str(2**40), "x", "1e3"], "--split": ["val", "", "ALL"],
                     "--max-jump": ["-1", "nan", "inf", "x", "101"]}.items():
    for v in values:
        add(f"fit-chain {flag} {v!r}", "synthtraj", _fit(flag, v), (flag,))
add("fit-chain --classes Bogus", "synthtraj", _fit("--classes", "Bogus"), ("--classes Bogus",))
add("fit-chain --bogus", "synthtraj", _fit("--bogus"), ("--bogus",))
add("fit-chain no PATH", "synthtraj", lambda w, t: ["fit-chain", "-o", t / "c.npz"], ("PATH",))
add("fit-chain extra argument", "synthtraj", lambda w, t: ["fit-chain", w.kitti, w.kitti, "-o", t / "c.npz"])
# fit-chain: inputs
add("fit-chain KITTI_DIR missing", "synthtraj", lambda w, t: ["fit-chain", t / "absent", "-o", t / "c.npz"],
    ("absent", "no such folder"))
add("fit-chain PATH empty string", "synthtraj", lambda w, t: ["fit-chain", "", "-o", t / "c.npz"],
    ("PATH", "empty"))
add("fit-chain KITTI_DIR empty folder", "synthtraj", lambda w, t: ["fit-chain", w.empty, "-o", t / "c.npz"],
    ("kitti_dataset.json",))
add("fit-chain KITTI_DIR is a file", "synthtraj", lambda w, t: ["fit-chain", w.file, "-o", t / "c.npz"],
    ("file",))
for k in ("bad_json", "top_list"):
    add(f"fit-chain KITTI_DIR {k}", "synthtraj",
        lambda w, t, k=k: ["fit-chain", w.extra[f"kitti:{k}"], "-o", t / "c.npz"], ("kitti_dataset.json",))
# fit-chain: outputs
add("fit-chain -o empty", "synthtraj", lambda w, t: ["fit-chain", w.kitti, "-o", ""],
    ("-o/--output", "empty"))
def _fit_o(out):
    return lambda w, t: ["fit-chain", w.kitti, "-o", out(w, t), "--clusters", "3"]


add("fit-chain -o missing folder", "synthtraj", _fit_o(lambda w, t: t / "nope" / "c.npz"),
    ("-o/--output", "nope", "does not exist"))
add("fit-chain -o folder", "synthtraj", _fit_o(lambda w, t: w.empty), ("-o/--output", "folder"))
add("fit-chain -o special file", "synthtraj", _fit_o(lambda w, t: w.fifo),
    ("-o/--output", "not a regular file"))
add("fit-chain -o under a file", "synthtraj", _fit_o(lambda w, t: w.file / "c.npz"), ("-o/--output",))
add("fit-chain -o read-only folder", "synthtraj", _fit_o(lambda w, t: w.ro / "c.npz"),
    ("ro", "Permission denied"), ro=True)

# inspect
add("inspect missing file", "synthtraj", lambda w, t: ["inspect", t / "none.npz"],
    ("none.npz", "no such chain file"))
add("inspect missing folder --check", "synthtraj", lambda w, t: ["inspect", t / "MISSING", "--check"],
    ("MISSING", "no such shard directory"))
add("inspect missing folder", "synthtraj", lambda w, t: ["inspect", t / "MISSING"],
    ("MISSING", "shard directory"))
add("inspect empty string", "synthtraj", lambda w, t: ["inspect", ""], ("PATH", "empty"))
add("inspect chain --check", "synthtraj", lambda w, t: ["inspect", w.chain, "--check"], ("--check",))
for v in ("0", "101", "x", "-1"):
    add(f"inspect --n {v}", "synthtraj", lambda w, t, v=v: ["inspect", w.shards, "--n", v], ("--n",))
add("inspect --png --n 101", "synthtraj", lambda w,
    t: ["inspect", w.shards, "--png", t / "g.png", "--n", "101"], ("--n", "at most 100"))
for name, target in {"chain": lambda w: w.chain, "shards": lambda w: w.shards}.items():
    add(f"inspect {name} --png empty", "synthtraj", lambda w, t, g=target: ["inspect", g(w), "--png", ""],
        ("--png", "empty"))
    add(f"inspect {name} --png folder", "synthtraj", lambda w, t,
        g=target: ["inspect", g(w), "--png", w.empty], ("--png", "folder"))
    add(f"inspect {name} --png special", "synthtraj", lambda w, t,
        g=target: ["inspect", g(w), "--png", w.fifo], ("--png", "not a regular file"))
    add(f"inspect {name} --png missing folder", "synthtraj",
        lambda w, t, g=target: ["inspect", g(w), "--png", t / "no" / "x.png"], ("--png", "does not exist"))
    add(f"inspect {name} --png under a file", "synthtraj",
        lambda w, t, g=target: ["inspect", g(w), "--png", w.file / "x.png"], ("--png",))
    add(f"inspect {name} --png read-only", "synthtraj",
        lambda w, t, g=target: ["inspect", g(w), "--png", w.ro / "x.png"], ("ro", "Permission denied"),
        ro=True)
for key in ("link_outside", "truncated"):
    add(f"inspect --check shards {key}", "synthtraj",
        lambda w, t, k=key: ["inspect", w.extra[f"shards:{k}"], "--check"], lambda w, t,
        k=key: (w.extra[f"shards:{k}"],))
add("inspect shards no manifest", "synthtraj", lambda w, t: ["inspect", w.extra["shards:no_manifest"]],
    ("manifest.json",))

# chain files: inspect and generate --chain both refuse every edited file
CHAIN_EDITS = ["no_sha", "wrong_sha", "meta_not_json", "meta_list", "no_config", "clusters_float",
               "clusters_huge", "clusters_string", "clusters_zero", "order_9", "order_bool", "rho_nan",
               "extra_field", "member_start_non_monotone", "member_start_beyond", "member_start_short",
               "member_start_float", "members_nan", "members_int", "members_1d", "centroids_inf",
               "centroids_shape", "unigram_negative", "states_out_of_range", "states_unsorted",
               "states_too_many", "trans_row_out_of_range", "trans_negative_count", "trans_shape",
               "no_states", "version_7", "no_version", "truncated", "garbage", "noise_nan",
               "noise_smooth_short", "noise_starts_beyond", "noise_window_even", "no_noise", "version_4"]
for name in CHAIN_EDITS:
    add(f"inspect chain {name}", "synthtraj", lambda w, t, n=name: ["inspect", w.extra[f"chain:{n}"]],
        lambda w, t, n=name: (w.extra[f"chain:{n}"],))
    add(f"generate --chain {name}", "synthtraj",
        lambda w, t, n=name: ["generate", "-o", t / "out", *GEN, "--chain", w.extra[f"chain:{n}"]],
        lambda w, t, n=name: (w.extra[f"chain:{n}"],))

add("generate with a chain of no noise windows", "synthtraj", lambda w, t: ["generate", "-o", t / "out", *GEN,
    "--chain", w.extra["chain:short"]], ("no tracker-noise windows",))

# generate: options
GEN_BAD = {"--n": ["0", "-5", "2.5", "x"], "--branching": ["0", "21", "100000", "-1"],
           "--max-futures": ["0", "6"], "--seed": ["-1", str(2**63), str(2**64), "x"],
           "--shard-size": ["0", "-1", "x"], "--workers": ["0", "-1", "many", "257", "1.5"],
           "--maps": ["kitti", "", "x"],
           "--lane-width": ["0", "-1", "inf", "nan", "1e300", "31", "-inf"],
           "--sidewalk-max": ["-1", "inf", "nan", "11", "1e300"],
           "--engine": ["bogus"], "--preset": ["bogus"]}
for flag, values in GEN_BAD.items():
    for v in values:
        add(f"generate {flag} {v!r}", "synthtraj", _gen(flag, v), (flag,))
add("generate --resume --overwrite", "synthtraj", _gen("--resume", "--overwrite"),
    ("--resume", "--overwrite"))
add("generate address without ray", "synthtraj", lambda w,
    t: _gen("--config", _toml(t, "run", address="auto"))(w, t), ("address", "--engine ray"))
# generate and train: settings files (the config-only settings are checked there, naming file or setting)
GEN_CONFIG_BAD = {"lane_probs": [[0.5, 0.4], [1.5, -0.5]], "fork_share": [-0.1, 1.5],
                  "lateral_accel": [0.0, 21.0], "max_unreachable": [0, 101],
                  "bank_size": [15, 16385, 2.5, "x"], "hole_road": [1.5], "bogus": [1]}
for key, values in GEN_CONFIG_BAD.items():
    for v in values:
        add(f"generate --config {key} = {v!r}", "synthtraj",
            lambda w, t, k=key, v=v: _gen("--config", _toml(t, "generator", **{k: v}))(w, t), (key,))
add("generate --config missing", "synthtraj", _gen("--config", "none.toml"), ("--config", "none.toml"))
add("generate --config not TOML", "synthtraj", lambda w, t: _gen("--config", w.file)(w, t),
    ("--config", "not TOML"))
add("generate --chain missing", "synthtraj", _gen("--chain", "none.npz"), ("none.npz",))
add("generate --chain empty", "synthtraj", _gen("--chain", ""), ("--chain", "empty"))
add("generate --chain folder", "synthtraj", lambda w,
    t: ["generate", "-o", t / "out", *GEN, "--chain", w.empty], lambda w, t: (w.empty,))
add("generate -o empty", "synthtraj", lambda w, t: ["generate", "-o", "", *GEN], ("-o/--output", "empty"))
add("generate -o file", "synthtraj", _gen(out=lambda w, t: w.file), ("-o/--output", "is a file"))
add("generate -o special", "synthtraj", _gen(out=lambda w, t: w.fifo), ("-o/--output", "not a folder"))
add("generate -o under a file", "synthtraj", _gen(out=lambda w, t: w.file / "sub"), ("-o/--output",))
add("generate -o not empty", "synthtraj", _gen(out=lambda w, t: w.ro), ("-o/--output", "not empty"))
add("generate -o read-only", "synthtraj", _gen(out=lambda w, t: w.ro / "new"), ("ro", "new"), ro=True)
add("generate -o read-only --overwrite", "synthtraj", _gen("--overwrite", out=lambda w, t: w.ro), ("ro",),
    ro=True)
add("generate --n missing value", "synthtraj", lambda w, t: ["generate", "-o", t / "out", "--n"], ("--n",))

# convert
for flag, values in {"--split": ["val", "all", ""], "--protocol": ["x", ""],
                     "--shard-size": ["0", "-1", "x"]}.items():
    for v in values:
        add(f"convert {flag} {v!r}", "synthtraj", lambda w, t, f=flag,
            v=v: ["convert", w.kitti, "-o", t / "k", f, v], (flag,))
for key in ("bad_json", "top_list", "no_maps", "bad_map"):
    add(f"convert KITTI_DIR {key}", "synthtraj",
        lambda w, t, k=key: ["convert", w.extra[f"kitti:{k}"], "-o", t / "k"], lambda w, t,
        k=key: (w.extra[f"kitti:{k}"],))
add("convert KITTI_DIR missing", "synthtraj", lambda w, t: ["convert", t / "nowhere", "-o", t / "k"],
    ("nowhere",))
add("convert PATH empty string", "synthtraj", lambda w, t: ["convert", "", "-o", t / "k"], ("PATH",))
add("convert -o empty", "synthtraj", lambda w, t: ["convert", w.kitti, "-o", ""], ("-o/--output", "empty"))
add("convert -o file", "synthtraj", lambda w, t: ["convert", w.kitti, "-o", w.file],
    ("-o/--output", "is a file"))
add("convert -o special", "synthtraj", lambda w, t: ["convert", w.kitti, "-o", w.fifo], ("-o/--output",))
add("convert -o not empty", "synthtraj", lambda w, t: ["convert", w.kitti, "-o", w.ro],
    ("-o/--output", "not empty"))
add("convert -o read-only", "synthtraj", lambda w, t: ["convert", w.kitti, "-o", w.ro / "k"], ("ro",),
    ro=True)
add("synthtraj unknown command", "synthtraj", lambda w, t: ["bogus"], ("bogus",))

# compare
def _cmp(*extra, real=None, syn=None):
    return lambda w, t: ["compare", real(w, t) if real else w.test, syn(w, t) if syn else w.shards, *extra]


add("compare REAL missing", "synthtraj", _cmp(real=lambda w, t: t / "gone"), ("gone",))
add("compare SYNTHETIC missing", "synthtraj", _cmp(syn=lambda w, t: t / "gone"), ("gone",))
add("compare REAL empty string", "synthtraj", _cmp(real=lambda w, t: ""), ("REAL", "empty"))
add("compare SYNTHETIC empty string", "synthtraj", _cmp(syn=lambda w, t: ""), ("SYNTHETIC", "empty"))
add("compare REAL empty folder", "synthtraj", _cmp(real=lambda w, t: w.empty), ("manifest.json",))
add("compare REAL a file", "synthtraj", _cmp(real=lambda w, t: w.file), lambda w, t: (w.file,))
add("compare SYNTHETIC no manifest", "synthtraj", _cmp(syn=lambda w, t: w.extra["shards:no_manifest"]),
    ("manifest.json",))
add("compare SYNTHETIC truncated", "synthtraj", _cmp(syn=lambda w, t: w.extra["shards:truncated"]),
    lambda w, t: (w.extra["shards:truncated"],))
add("compare SYNTHETIC link outside", "synthtraj", _cmp(syn=lambda w, t: w.extra["shards:link_outside"]),
    lambda w, t: (w.extra["shards:link_outside"],))
add("compare missing SYNTHETIC", "synthtraj", lambda w, t: ["compare", w.test], ("SYNTHETIC",))
for opt in ("--png", "--json"):
    add(f"compare {opt} empty", "synthtraj", _cmp(opt, ""), (opt, "empty"))
    add(f"compare {opt} folder", "synthtraj", lambda w, t, o=opt: _cmp(o, w.empty)(w, t), (opt, "folder"))
    add(f"compare {opt} special", "synthtraj", lambda w, t, o=opt: _cmp(o, w.fifo)(w, t),
        (opt, "not a regular file"))
    add(f"compare {opt} missing folder", "synthtraj", lambda w, t, o=opt: _cmp(o, t / "no" / "x")(w, t),
        (opt, "does not exist"))
    add(f"compare {opt} read-only", "synthtraj", lambda w, t, o=opt: _cmp(o, w.ro / "x")(w, t),
        ("ro", "Permission denied"), ro=True)

# predictor train
TRAIN_BAD = {"--epochs": ["0", "-1", "x", str(10**9)], "--batch-size": ["0", "-1", "x", str(10**6)],
             "--lr": ["0", "-1", "inf", "nan", "1e9", "x", "-inf"],
             "--seed": ["-1", str(2**32), str(2**64), "x"], "--max-steps": ["0", "-1", str(10**12)],
             "--width": ["3", str(10**6)], "--workers": ["-1", "1000"], "--threads": ["0", str(10**6)],
             "--loss": ["huber"], "--mix": ["x"], "--preset": ["bogus"]}
TRAIN_CONFIG_BAD = {"train": {"limit": [0, -1], "synthetic": ["x"], "precision": ["fp8"], "eval_limit": [0],
                              "synthetic_per_epoch": [0, 10**12], "schedule": ["linear"], "leftover": ["x"],
                              "grad_clip": [-1.0], "real_share": [0.0, 1.0, 1.5], "epochs": ["2"],
                              "bogus": [1]},
                    "model": {"dropout": [-0.1, 1.0], "prior": ["x"], "k": [0]}}
for flag, values in TRAIN_BAD.items():
    for v in values:
        add(f"train {flag} {v!r}", "train", _train(flag, v), (flag,))
for dev in ("mps", "meta", "bogus", "cuda:7", "xla", "cpu:x"):
    add(f"train --device {dev}", "train", _train("--device", dev), ("--device",))
add("train no --shards", "train", lambda w, t: ["-o", t / "run", *FAST_TRAIN], ("--shards",))
add("train --shards missing", "train", _train(shards=lambda w: w.base / "missing"), ("missing",))
add("train --shards empty folder", "train", _train(shards=lambda w: w.empty), ("manifest.json",))
add("train --shards empty string", "train", _train(shards=lambda w: ""), ("--shards", "empty"))
add("train --shards no manifest", "train", _train(shards=lambda w: w.extra["shards:no_manifest"]),
    ("manifest.json",))
add("train --shards link outside", "train", _train(shards=lambda w: w.extra["shards:link_outside"]),
    lambda w, t: (w.extra["shards:link_outside"],))
add("train --eval-shards empty", "train", _train("--eval-shards", "", ), ("--eval-shards",))
add("train --eval-shards missing", "train", lambda w, t: [*_train()(w, t), "--eval-shards", w.base / "gone"],
    ("gone",))
add("train --mix balanced one source", "train", _train("--mix", "balanced"), ("both real",))
for table, bad in TRAIN_CONFIG_BAD.items():
    for key, values in bad.items():
        for v in values:
            add(f"train --config {table}.{key} = {v!r}", "train",
                lambda w, t, tb=table, k=key, v=v: _train("--config", _toml(t, tb, **{k: v}))(w, t), (key,))
add("train --init missing", "train", _train("--init", "gone.pt"), ("gone.pt",))
add("train --init garbage", "train", lambda w, t: _train("--init", w.extra["run:garbage"] / "last.pt")(w, t),
    ("last.pt", "not a readable checkpoint"))
add("train --init another width", "train", lambda w, t: _train("--width", "16", "--init", w.ckpt)(w, t),
    ("--init", "another model config"))
add("train --resume nothing to resume", "train", _train("--resume"), ("--resume",))
add("train existing run without --resume", "train",
    lambda w, t: ["--shards", w.shards, "-o", w.ckpt.parent, *FAST_TRAIN], ("--resume",))
add("train --resume garbage last.pt", "train", _train("--resume", out=lambda w, t: w.extra["run:garbage"]),
    ("last.pt", "not a readable checkpoint"))
add("train batch larger than the data", "train", _train("--batch-size", "64"), ("--batch-size",))
add("train too few samples for the anchors", "train", lambda w, t: _train(
    "--batch-size", "2", "--config", _toml(t, "train", limit=2),
    "--config", _toml(t, "model", prior="velocity", anchors=True, name="m"))(w, t),
    ("--shards", "anchors = false"))
add("train -o empty", "train", lambda w, t: ["--shards", w.shards, "-o", "", *FAST_TRAIN],
    ("-o/--out", "empty"))
add("train -o file", "train", lambda w, t: ["--shards", w.shards, "-o", w.file, *FAST_TRAIN],
    ("-o/--out", "file"))
add("train -o special", "train", lambda w, t: ["--shards", w.shards, "-o", w.fifo, *FAST_TRAIN],
    ("-o/--out",))
add("train -o under a file", "train", lambda w, t: ["--shards", w.shards, "-o", w.file / "r", *FAST_TRAIN],
    ("-o/--out",))
add("train -o read-only", "train", _train(out=lambda w, t: w.ro), ("ro", "Permission denied"), ro=True)
add("train -o read-only new folder", "train", _train(out=lambda w, t: w.ro / "r"),
    ("ro", "Permission denied"), ro=True)

# predictor evaluate
EVAL_BAD = {"--batch-size": ["0", "x", str(10**6)], "--limit": ["0"], "--png-count": ["0", str(10**6)],
            "--workers": ["-1", "1000"], "--threads": ["0", str(10**6)], "--precision": ["fp8"]}
for flag, values in EVAL_BAD.items():
    for v in values:
        add(f"evaluate {flag} {v!r}", "evaluate", _eval(flag, v), (flag,))
for dev in ("mps", "meta", "cuda:7"):
    add(f"evaluate --device {dev}", "evaluate", _eval("--device", dev), ("--device",))
add("evaluate neither checkpoint nor baseline", "evaluate", lambda w, t: ["--shards", w.test],
    ("--checkpoint",))
add("evaluate both checkpoint and baseline", "evaluate", _eval("--baseline", "cv"),
    ("--checkpoint", "--baseline"))
add("evaluate linear without train shards", "evaluate", lambda w,
    t: ["--baseline", "linear", "--shards", w.test], ("--train-shards",))
add("evaluate train shards with cv", "evaluate",
    lambda w, t: ["--baseline", "cv", "--shards", w.test, "--train-shards", w.shards], ("--train-shards",))
add("evaluate --by-tag no sample carries", "evaluate",
    lambda w, t: [*_eval("--by-tag", "zeroed")(w, t), "--json", t / "m.json"],
    ("--by-tag zeroed", "no sample"))
add("evaluate --baseline x", "evaluate", lambda w, t: ["--baseline", "x", "--shards", w.test],
    ("--baseline",))
add("evaluate --checkpoint missing", "evaluate", lambda w,
    t: ["--checkpoint", t / "none.pt", "--shards", w.test], ("none.pt",))
add("evaluate --checkpoint empty", "evaluate", lambda w, t: ["--checkpoint", "", "--shards", w.test],
    ("--checkpoint", "empty"))
add("evaluate --checkpoint a chain file", "evaluate", lambda w,
    t: ["--checkpoint", w.chain, "--shards", w.test], lambda w, t: (w.chain,))
add("evaluate --checkpoint folder", "evaluate", lambda w, t: ["--checkpoint", w.empty, "--shards", w.test],
    lambda w, t: (w.empty,))
add("evaluate --shards missing", "evaluate", lambda w, t: ["--baseline", "cv", "--shards", t / "gone"],
    ("gone",))
add("evaluate --shards empty folder", "evaluate", lambda w, t: ["--baseline", "cv", "--shards", w.empty],
    ("manifest.json",))
add("evaluate --shards truncated", "evaluate",
    lambda w, t: ["--baseline", "cv", "--shards", w.extra["shards:truncated"]],
    lambda w, t: (w.extra["shards:truncated"],))
for opt in ("--json", "--markdown"):
    add(f"evaluate {opt} empty", "evaluate", _eval(opt, ""), (opt, "empty"))
    add(f"evaluate {opt} folder", "evaluate", lambda w, t, o=opt: [*_eval()(w, t), o, w.empty],
        (opt, "folder"))
    add(f"evaluate {opt} special", "evaluate", lambda w, t, o=opt: [*_eval()(w, t), o, w.fifo],
        (opt, "not a regular file"))
    add(f"evaluate {opt} missing folder", "evaluate", lambda w, t,
        o=opt: [*_eval()(w, t), o, t / "no" / "m.json"], (opt, "does not exist"))
    add(f"evaluate {opt} read-only", "evaluate", lambda w, t, o=opt: [*_eval()(w, t), o, w.ro / "m.json"],
        ("ro", "Permission denied"), ro=True)
add("evaluate --png file", "evaluate", lambda w, t: [*_eval()(w, t), "--png", w.file], ("--png", "file"))
add("evaluate --png empty", "evaluate", _eval("--png", ""), ("--png", "empty"))
add("evaluate --png special", "evaluate", lambda w, t: [*_eval()(w, t), "--png", w.fifo], ("--png",))
add("evaluate --png read-only", "evaluate", lambda w, t: [*_eval()(w, t), "--png", w.ro],
    ("ro", "Permission denied"), ro=True)
add("evaluate --png read-only new folder", "evaluate", lambda w, t: [*_eval()(w, t), "--png", w.ro / "p"],
    ("ro", "Permission denied"), ro=True)

# predictor experiments
for name in ("not_json", "list", "no_rows", "rows_object", "family_number", "seed_string", "row_string",
             "row_no_name", "row_no_metrics", "metric_string", "metric_nan", "no_n", "no_fde", "no_budget",
             "budget_string", "no_steps", "train_seconds_string", "protocol_number", "hardware_list",
             "binary"):
    add(f"experiments report {name}", "experiments", _report(lambda w, t, n=name: w.extra[f"results:{n}"]),
        lambda w, t, n=name: (w.extra[f"results:{n}"] / "main-cpu.json",))
add("experiments report README.md is a folder", "experiments",
    _report(lambda w, t: w.extra["results:readme_dir"]), ("README.md", "not a regular file"))
add("experiments report -o missing", "experiments", _report(lambda w, t: t / "none"), ("none",))
add("experiments report -o file", "experiments", _report(lambda w, t: w.file), ("-o/--out", "file"))
add("experiments report -o empty", "experiments", _report(lambda w, t: ""), ("-o/--out", "empty"))
add("experiments report -o read-only", "experiments", _report(lambda w, t: w.ro), ("ro", "Permission denied"),
    ro=True)
add("experiments report --readme folder", "experiments",
    lambda w, t: ["report", "-o", w.results, "--readme", w.empty], ("--readme", "folder"))
add("experiments report --readme special", "experiments",
    lambda w, t: ["report", "-o", w.results, "--readme", w.fifo], ("--readme", "not a regular file"))
add("experiments unknown family", "experiments", lambda w, t: ["bogus"], ("FAMILY",))
for flag, v in (("--budget", "x"), ("--seed", "-1"), ("--seed", str(2**32)), ("--steps", "0"),
                ("--synthetic", "0"), ("--threads", "0"), ("--steps", str(10**12))):
    add(f"experiments {flag} {v}", "experiments", lambda w, t, f=flag, v=v: ["main", f, v, "-o", t / "r"],
        (flag,))
add("experiments main without --kitti", "experiments", lambda w,
    t: ["main", "-o", t / "r", "--work", t / "w"], ("--kitti",))
add("experiments --kitti empty folder", "experiments",
    lambda w, t: ["main", "--kitti", w.empty, "-o", t / "r", "--work", t / "w"], ("--kitti",))
add("experiments --work file", "experiments", lambda w, t: ["main", "--work", w.file, "-o", t / "r"],
    ("--work",))


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input(case: Case, world: World, tmp_path: Path) -> None:
    res, before, after, args = invoke(case, world, tmp_path)
    assert_one_line(res, args, case.needles(world, tmp_path))
    assert after == before, (args, set(after) ^ set(before))


def test_enough_cases() -> None:
    assert len(CASES) >= 250
    assert {c.command for c in CASES} == set(COMMANDS)


# ------------------------------------------------------------------------------------------------- disk full
def _limited(limit: int):
    def set_limit():
        import resource

        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return set_limit


DISK_FULL = {
    "fit-chain": (lambda w,
                  t: ["-m", "synthtraj.cli", "fit-chain", w.kitti, "-o", t / "c.npz", "--clusters", "3"],
                  2_000),
    "generate": (lambda w, t: ["-m", "synthtraj.cli", "generate", "-o", t / "out", *GEN], 5_000),
    "convert": (lambda w, t: ["-m", "synthtraj.cli", "convert", w.kitti, "-o", t / "out"], 5_000),
    "train": (lambda w, t: ["-m", "predictor.train", "--shards", w.shards, "-o", t / "run", *FAST_TRAIN,
                            "--epochs", "1", "--max-steps", "1"], 4_000),
}


@pytest.mark.parametrize("command", list(DISK_FULL))
def test_disk_full(command: str, world: World, tmp_path: Path) -> None:
    """RLIMIT_FSIZE (writes past N bytes fail with EFBIG, 'File too large'): one line naming the file, exit 2,
    and nothing of the run left (no temp file, no plan, no empty output folder)."""
    args, limit = DISK_FULL[command]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONDONTWRITEBYTECODE": "1", "OMP_NUM_THREADS": "1"}
    before = snapshot(world.base, tmp_path)
    p = subprocess.run([sys.executable, *[str(a) for a in args(world, tmp_path)]], check=False,
                       capture_output=True, text=True, timeout=600, env=env, preexec_fn=_limited(limit),
                       cwd=tmp_path)
    assert p.returncode == 2, (p.returncode, p.stdout[-2000:], p.stderr[-2000:])
    assert "Traceback" not in p.stderr, p.stderr
    errors = [ln for ln in (p.stdout + p.stderr).splitlines() if ln.startswith("error: ")]
    assert len(errors) == 1 and "File too large" in errors[0] and str(tmp_path) in errors[0], p.stderr
    assert snapshot(world.base, tmp_path) == before, sorted(set(snapshot(world.base, tmp_path)) ^ set(before))


# ------------------------------------------------------------------------------------------------- the rest
def test_ray_address_that_refuses_fails_fast_and_leaves_nothing(tmp_path: Path) -> None:
    """RAY_ADDRESS HOST:PORT where nothing listens: one line within seconds (a TCP probe, not Ray's minutes of
    retries), and no output folder or plan."""
    pytest.importorskip("ray")
    res = CliRunner().invoke(cli, ["generate", "-o", str(tmp_path / "out"), *GEN, "--engine", "ray"],
                             env={"RAY_ADDRESS": "127.0.0.1:1"})
    assert_one_line(res, [], ("address 127.0.0.1:1", "cannot reach Ray"))
    assert not (tmp_path / "out").exists()


def test_metrics_line_only_after_its_checkpoint(world: World, tmp_path: Path, monkeypatch) -> None:
    """A checkpoint write that fails in epoch 1 (disk full): exit 2, last.pt still holds epoch 0, and
    metrics.jsonl lists epoch 0 only."""
    real, calls = train.save_checkpoint, []

    def failing(obj, path):
        calls.append(path.name)
        if obj.get("epoch") == 1:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real(obj, path)

    monkeypatch.setattr(train, "save_checkpoint", failing)
    out = tmp_path / "run"
    res = CliRunner().invoke(train.main, ["--shards", str(world.shards), "-o", str(out), *FAST_TRAIN,
                                          "--epochs", "2"])
    assert res.exit_code == 2 and res.output.strip().splitlines()[-1].startswith("error: "), res.output
    lines = [json.loads(s) for s in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in lines] == [0]
    import torch

    assert torch.load(out / "last.pt", weights_only=True)["epoch"] == 0
    # no temp, no best
    assert sorted(p.name for p in out.iterdir()) == ["config.toml", "last.pt", "metrics.jsonl"]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_pool_workers_end_quietly_when_generate_is_killed(tmp_path: Path) -> None:
    """kill -9 of `generate` (the parent only): its pool workers end at once, with no BrokenPipeError
    traceback on the shared stderr."""
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    p = subprocess.Popen([sys.executable, "-m", "synthtraj.cli", "generate", "-o", str(out), "--n", "400",
                          "--shard-size", "10", "--workers", "2"], stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, text=True, env=env)
    kids: list[str] = []
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not list(out.glob("shard-*.mcap")) and p.poll() is None:
            time.sleep(0.02)
        kids = Path(f"/proc/{p.pid}/task/{p.pid}/children").read_text().split()
        assert len(kids) == 2, kids
        os.kill(p.pid, signal.SIGKILL)
        p.wait(timeout=30)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and any(Path(f"/proc/{k}").exists() for k in kids):
            time.sleep(0.05)
        assert not any(Path(f"/proc/{k}").exists() for k in kids)
        assert "Traceback" not in p.stderr.read()
    finally:
        for k in kids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(int(k), signal.SIGKILL)
        if p.poll() is None:
            p.kill()
        p.stderr.close()
