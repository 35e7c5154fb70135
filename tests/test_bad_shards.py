"""Bad data that looks like data (issue #38, shards and checkpoints): non-finite or out-of-range samples, maps
of another shape, damaged checkpoints, outputs over inputs, a diverging run, oversized claims and bit flips
that a plain MCAP reader must catch. Each class is a test of the behaviour: one `error:` line, exit 2, and
the inputs and the last good outputs intact."""

from __future__ import annotations

import io
import json
import random
import struct
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from mcap.reader import NonSeekingReader, make_reader
from test_predictor_data import make_shards, toy_sample

from predictor import checkpoint, evaluate, train
from predictor.checkpoint import load_checkpoint, save_checkpoint
from predictor.cli import set_threads
from predictor.data import ShardDataset
from predictor.errors import PredictorError
from predictor.guards import available_cpus, cap_to_cpus
from predictor.model import ModelConfig, Predictor
from synthtraj.cli import cli
from synthtraj.errors import ShardError
from synthtraj.reports.inspection import check_dir
from synthtraj.store import shards as shards_mod
from synthtraj.store.outdir import OutputLock
from synthtraj.store.shards import MANIFEST, ShardReader, ShardWriter

_TMP = Path(tempfile.mkdtemp(prefix="bad-shards-"))
(_TMP / "fp32.toml").write_text('[train]\nprecision = "fp32"\n')
(_TMP / "ckpt2.toml").write_text('[train]\nprecision = "fp32"\ncheckpoint_every = 2\n')
FAST = ["--width", "8", "--batch-size", "4", "--workers", "0", "--config", str(_TMP / "fp32.toml"),
        "--threads", "1"]


def run(main, args) -> tuple[int, str]:
    r = CliRunner().invoke(main, [str(a) for a in args])
    return r.exit_code, r.output


def one_error(code: int, output: str, *words: str) -> None:
    """Exit 2 with a single `error:` line naming every word, and no traceback."""
    errors = [ln for ln in output.splitlines() if ln.startswith("error:")]
    assert code == 2 and len(errors) == 1 and "Traceback" not in output, output
    assert all(w in errors[0] for w in words), errors[0]


def snapshot(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


BAD = {  # what goes wrong -> (edit of a good sample, words of the error)
    "nan past": (lambda s: s.past.__setitem__((3, 0), np.nan), "NaN"),
    "inf future": (lambda s: s.futures.__setitem__((0, 7, 1), np.inf), "infinite"),
    "far future": (lambda s: s.futures.__setitem__((0, 39, 1), 1e27), "beyond 10000 m"),
    "small map": (lambda s: setattr(s, "map", np.zeros((100, 100), np.uint8)), "100 x 100"),
    "label 7": (lambda s: s.map.__setitem__((5, 5), 7), "labels beyond 0..3"),
}


def bad_shards(directory: Path, case: str, n: int = 9, bad: int = 4, source: str = "synthetic",
               monkeypatch=None) -> Path:
    """n toy samples with sample `bad` broken as BAD[case] says, written by the library's own writer with its
    value check switched off (what synthtraj 0.11.0 wrote without a word)."""
    edit = BAD[case][0]
    rng = np.random.default_rng(0)
    directory.mkdir(parents=True)
    with monkeypatch.context() as m:
        m.setattr(shards_mod, "check_sample", lambda s, where: None)
        with ShardWriter(directory, shard_size=4, metadata={"generator": "toy"}) as w:
            for i in range(n):
                s = toy_sample(i, rng, source, 1 if source == "kitti" else None)
                if i == bad:
                    edit(s)
                w.write(s)
    return directory


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("good")
    return {"syn": make_shards(root / "syn", 12), "test": make_shards(root / "test", 9, "kitti", seed=5,
                                                                      n_futures=1)}


@pytest.fixture(scope="module")
def ckpt(good, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("run") / "r"
    code, output = run(train.main, ["--shards", good["syn"], "-o", out, "--max-steps", "2", *FAST])
    assert code == 0, output
    return out / "last.pt"


# ------------------------------------------------------------------------------------------------- the writer
@pytest.mark.parametrize("case", sorted(BAD))
def test_writer_refuses_a_bad_sample_naming_it(tmp_path, case):
    edit, words = BAD[case]
    rng = np.random.default_rng(0)
    d = tmp_path / "ds"
    d.mkdir()
    with pytest.raises(ShardError, match=f"sample 5: .*{words}") as e, ShardWriter(d, shard_size=4) as w:
        for i in range(8):
            s = toy_sample(i, rng, "synthetic", None)
            if i == 5:
                edit(s)
            w.write(s)
    assert "shard-000001.mcap" in str(e.value) and "\n" not in str(e.value)
    assert sorted(p.name for p in d.iterdir()) == ["shard-000000.mcap"]  # no half shard, no manifest


# -------------------------------------------------------------------------------------------- inspect --check
@pytest.mark.parametrize("case", sorted(BAD))
def test_inspect_check_verifies_values_and_map_shape(tmp_path, monkeypatch, case):
    d = bad_shards(tmp_path / "ds", case, monkeypatch=monkeypatch)
    before = snapshot(d)
    problems = check_dir(d)
    assert len(problems) == 1 and "shard-000001.mcap: sample 4" in problems[0] and BAD[case][1] in problems[0]
    one_error(*run(cli, ["inspect", d, "--check"]), "1 problem", "sample 4", BAD[case][1])
    assert snapshot(d) == before
    assert check_dir(make_shards(tmp_path / "fine", 9)) == []


# --------------------------------------------------------------------------------------------- train/evaluate
@pytest.mark.parametrize("option", ["--shards", "--val-shards", "--eval-shards"])
def test_train_checks_every_shard_set_before_the_first_step(tmp_path, monkeypatch, good, option):
    bad = bad_shards(tmp_path / "bad", "nan past", source="kitti", monkeypatch=monkeypatch)
    steps = []
    real_loss = train.loss_fn
    monkeypatch.setattr(train, "loss_fn", lambda *a: steps.append(1) or real_loss(*a))
    sets = {"--shards": good["syn"], "--val-shards": good["test"], "--eval-shards": good["test"]}
    sets |= {option: bad}
    args = [x for k, v in sets.items() for x in (k, v)]
    out = tmp_path / "run"
    one_error(*run(train.main, [*args, "-o", out, "--max-steps", "2", *FAST]), option, "sample 4", "NaN")
    assert not steps and not out.exists()


def test_evaluate_checks_its_shard_sets_before_predicting(tmp_path, monkeypatch, good, ckpt):
    bad = bad_shards(tmp_path / "bad", "small map", source="kitti", monkeypatch=monkeypatch)
    one_error(*run(evaluate.main, ["--checkpoint", ckpt, "--shards", bad, "--threads", "1"]), "--shards",
              "100 x 100")
    one_error(*run(evaluate.main, ["--baseline", "linear", "--train-shards", bad, "--shards", good["test"]]),
              "--train-shards", "sample 4")
    code, output = run(evaluate.main,
                       ["--checkpoint", ckpt, "--shards", good["test"], "--threads", "1", "--workers", "0"])
    assert code == 0, output


def test_a_manifest_claiming_a_trillion_samples_allocates_nothing(tmp_path, good):
    d = make_shards(tmp_path / "ds", 9)
    m = json.loads((d / MANIFEST).read_text())
    m["shards"][-1]["count"] += 10**12
    m["count"] += 10**12
    (d / MANIFEST).write_text(json.dumps(m))
    with pytest.raises(ShardError, match="claims 1000000000002 samples"):
        ShardDataset([d])
    one_error(*run(train.main, ["--shards", d, "-o", tmp_path / "o", *FAST]), "manifest.json", "claims")


def test_a_nan_loss_stops_training_naming_step_and_samples(tmp_path, monkeypatch, good):
    out = tmp_path / "run"
    real_loss = train.loss_fn

    def poisoned(*a):
        crit, calls = real_loss(*a), []

        def loss(pred, futures, mask):
            calls.append(1)
            value = crit(pred, futures, mask)
            return value * np.nan if len(calls) == 3 else value
        return loss

    monkeypatch.setattr(train, "loss_fn", poisoned)
    args = ["--shards", good["syn"], "-o", out, "--epochs", "5", *FAST, "--config", _TMP / "ckpt2.toml"]
    code, output = run(train.main, args)
    one_error(code, output, "step 3", "loss is not finite", str(good["syn"]), "sample")
    kept = load_checkpoint(out / "last.pt")[1]
    assert kept["step"] == 2 and kept["batch"] == 2  # the checkpoint of step 2, intact
    assert not (out / ".lock").exists()


# ------------------------------------------------------------------------------------------------- outputs
def test_train_takes_the_output_lock(tmp_path, good, ckpt):
    out = ckpt.parent
    before = snapshot(out)
    with OutputLock(out, "-o/--out"):
        one_error(*run(train.main, ["--shards", good["syn"], "-o", out, "--resume", "--epochs", "9", *FAST]),
                  "-o/--out", "another synthtraj run")
        assert snapshot(out) == before | {".lock": b""}
    assert snapshot(out) == before


def test_outputs_never_land_on_their_inputs(tmp_path, good, ckpt):
    d = make_shards(tmp_path / "ds", 9, "kitti", n_futures=1)
    before = snapshot(d)
    one_error(*run(train.main, ["--shards", good["syn"], "--val-shards", d, "-o", d / "run", *FAST]),
              "-o/--out", "inside the input folder")
    one_error(*run(evaluate.main, ["--checkpoint", ckpt, "--shards", d, "--png", d]), "--png", "is the input")
    one_error(*run(evaluate.main, ["--checkpoint", ckpt, "--shards", d, "--json", ckpt]), "--json",
              "is the input")
    assert snapshot(d) == before and load_checkpoint(ckpt)


# ------------------------------------------------------------------------------------------------ checkpoints
def test_checkpoint_bit_flips_are_refused_on_load(tmp_path):
    model = Predictor(ModelConfig(width=8))
    path = tmp_path / "last.pt"
    save_checkpoint({"model": model.state_dict(), "optimizer": {}, "config": model.cfg.to_dict(), "epoch": 0,
                     "best_metric": 1.0}, path)
    data = path.read_bytes()
    rng = random.Random(0)
    refused = 0
    flips = 300
    for _ in range(flips):
        bit = rng.randrange(8 * len(data))
        damaged = bytearray(data)
        damaged[bit // 8] ^= 1 << bit % 8
        path.write_bytes(damaged)
        try:
            load_checkpoint(path)
        except PredictorError as e:
            refused += "\n" not in str(e)
    assert refused >= 0.99 * flips


def test_non_finite_weights_are_refused_by_evaluate_resume_and_init(tmp_path, monkeypatch, good, ckpt):
    state = torch.load(ckpt, weights_only=True)
    state["model"][next(k for k, v in state["model"].items() if v.is_floating_point())].view(-1)[0] = np.nan
    run_dir = tmp_path / "nan"
    run_dir.mkdir()
    with pytest.raises(PredictorError, match="not finite"):
        save_checkpoint(state, run_dir / "last.pt")  # a diverged state is never written
    with monkeypatch.context() as m:
        m.setattr(checkpoint, "_non_finite", lambda tree, prefix="": None)
        save_checkpoint(state, run_dir / "last.pt")  # as a damaged or foreign writer would
    bad = run_dir / "last.pt"
    one_error(*run(evaluate.main, ["--checkpoint", bad, "--shards", good["test"]]), "non-finite", "last.pt")
    before = snapshot(run_dir)
    one_error(*run(train.main, ["--shards", good["syn"], "-o", run_dir, "--resume", "--epochs", "9", *FAST]),
              "non-finite")
    one_error(*run(train.main, ["--shards", good["syn"], "-o", tmp_path / "ft", "--init", bad, *FAST]),
              "non-finite")
    assert snapshot(run_dir) == before and not (tmp_path / "ft").exists()


def test_a_checkpoint_without_checksum_loads_with_a_note(tmp_path, capsys, ckpt):
    old = tmp_path / "old.pt"
    torch.save(torch.load(ckpt, weights_only=True), old)  # what predictor 0.11.0 wrote
    _, state = load_checkpoint(old)
    assert state["step"] == 2 and "without a checksum" in capsys.readouterr().err
    old.write_bytes(old.read_bytes()[:-1] + b"\1")  # its comment length changed: not an old file either
    with pytest.raises(PredictorError, match="not a readable checkpoint"):
        load_checkpoint(old)
    signed = tmp_path / "signed.pt"
    data = ckpt.read_bytes()
    signed.write_bytes(data[:-1] + (b"0" if data[-1:] != b"0" else b"1"))  # one hex digit of the digest
    with pytest.raises(PredictorError, match="checksum mismatch"):
        load_checkpoint(signed)


# ------------------------------------------------------------------------------------------------- resources
def test_threads_and_workers_capped_at_the_cpus(capsys):
    cpus = available_cpus()
    before = torch.get_num_threads()
    try:
        set_threads(1024)
        assert torch.get_num_threads() == cpus
        assert f"--threads 1024: capped at the {cpus} CPUs" in capsys.readouterr().err
    finally:
        torch.set_num_threads(before)
    assert cap_to_cpus(cpus + 7, "--workers") == cpus and "--workers" in capsys.readouterr().err
    assert cap_to_cpus(1, "--workers") == 1 and capsys.readouterr().err == ""


# ------------------------------------------------------------------------------------------------- plain MCAP
def test_plain_mcap_reader_with_crcs_catches_bit_flips_anywhere(tmp_path):
    """Maps of random labels (incompressible: 32 KB each) make a shard of ~1 MB of chunks like a real one,
    whose summary (after the data section the CRC covers) is a small part."""
    rng = np.random.default_rng(0)
    d = tmp_path / "ds"
    d.mkdir()
    with ShardWriter(d, shard_size=40) as w:
        for i in range(40):
            s = toy_sample(i, rng, "synthetic", None)
            s.map = rng.integers(0, 3, (360, 360), dtype=np.uint8)
            w.write(s)
    path = d / "shard-000000.mcap"
    data = path.read_bytes()

    def messages(blob: bytes) -> list[bytes]:
        reader = NonSeekingReader(io.BytesIO(blob), validate_crcs=True)
        return [bytes(m.data) for _, _, m in reader.iter_messages()]

    ref = messages(data)
    assert len(ref) == 40 and [s.index for s in ShardReader(d)] == list(range(40))

    def sweep(bits) -> tuple[int, int, int]:  # (caught, the same messages read, other messages read)
        caught = same = wrong = 0
        for bit in bits:
            damaged = bytearray(data)
            damaged[bit // 8] ^= 1 << bit % 8
            try:
                got = messages(bytes(damaged))
            except Exception:  # noqa: BLE001 (any error of the reader is a flip caught)
                caught += 1
                continue
            same += got == ref
            wrong += got != ref
        return caught, same, wrong

    rng = random.Random(1)
    caught, same, wrong = sweep(rng.sample(range(8 * len(data)), 300))
    assert wrong == 0 and caught >= 0.99 * 300, (caught, same, wrong)
    # the bytes outside the chunks' zstd payloads (which their checksums cover): record headers, message
    # indexes, metadata, up to the data end, each flipped once: the data section CRC catches every one
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    # footer: summary start; data end: 13 B
    data_end = struct.unpack_from("<Q", data, len(data) - 8 - 20)[0] - 13
    payload = np.zeros(data_end, bool)
    for c in chunks:
        end = c.chunk_start_offset + c.chunk_length
        payload[end - c.compressed_size : end] = 1
    around = np.flatnonzero(~payload)
    assert 500 < len(around) < 0.01 * len(data)
    picked = rng.sample(around.tolist(), 100)
    assert sweep([8 * b + rng.randrange(8) for b in picked]) == (100, 0, 0)
