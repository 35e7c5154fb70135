"""predictor.curves: training curves drawn from run folders' metrics.jsonl; bad input is one line, exit 2."""

from __future__ import annotations

import json

import cv2
from click.testing import CliRunner

from predictor.curves import COLOURS, main, read_curve


def _run(path, val, seen):
    path.mkdir()
    rows = [{"epoch": i, "step": 100 * (i + 1), "val_fde_4s": v, "eval_fde_4s": e}
            for i, (v, e) in enumerate(zip(val, seen))]
    (path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows) + '{"final": true}\n')
    return path


def test_curves_drawn_per_run(tmp_path):
    a = _run(tmp_path / "a", [6.0, 5.0, 4.5], [3.0, 2.0, 1.0])
    b = _run(tmp_path / "b", [3.0, 2.5, 2.4], [2.0, 1.5, 1.2])
    assert list(read_curve(a)["step"]) == [100, 200, 300]  # the line without a step is no epoch
    out = tmp_path / "c.png"
    res = CliRunner().invoke(main, [str(a), str(b), "-o", str(out), "--label", "paper"])
    assert res.exit_code == 0, res.output
    img = cv2.imread(str(out))
    for colour in COLOURS[:2]:  # each run's colour is drawn
        assert ((abs(img.astype(int) - colour) < 30).all(axis=2)).sum() > 200


def test_bad_run_folder_is_one_line(tmp_path):
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "metrics.jsonl").write_text("")
    for run in (tmp_path / "missing", tmp_path / "empty"):
        res = CliRunner().invoke(main, [str(run), "-o", str(tmp_path / "c.png")])
        assert res.exit_code == 2 and str(run) in res.output and "Traceback" not in res.output
    assert not (tmp_path / "c.png").exists()
