"""Pictures: one orientation (forward up, +x left) and one colour scheme in every picture function, with a
legend, a scale bar and the sample id; compare's axes."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from synthtraj.geometry import MAP_SIZE
from synthtraj.reports import drawing
from synthtraj.reports.drawing import LABEL_BGR, STRIP_BGR, TEXT_BGR, Axes, View, nice_ticks
from synthtraj.store.sample import Sample
from synthtraj.store.shards import ShardWriter

ROAD = tuple(int(c) for c in LABEL_BGR[1])


def plus_x_sample(index: int = 0) -> Sample:
    """A road only on the +x side and ahead: x 4..16 m, y -10..60 m, in the stored convention (row 180 + 2y,
    column 180 + 2x); the past and the futures run along x = 10 m on it, forward = +y."""
    m = np.zeros((MAP_SIZE, MAP_SIZE), np.uint8)
    m[180 - 20 : 180 + 120, 180 + 8 : 180 + 32] = 1
    past = np.stack([np.full(20, 10.0), np.linspace(-9.5, 0, 20)], 1).astype(np.float32)
    fut = np.stack([np.full(40, 10.0), np.linspace(1, 40, 40)], 1).astype(np.float32)
    bend = fut + np.stack([np.linspace(0, 3, 40), np.zeros(40)], 1).astype(np.float32)
    return Sample(index, "synthetic", m, past, np.stack([fut, bend]), {})


def masks(img: np.ndarray) -> dict[str, np.ndarray]:
    """Road, past (red), future (green), prediction (cyan) pixels of a BGR picture."""
    b, g, r = (img[..., k].astype(int) for k in range(3))
    return {"road": (img == ROAD).all(-1), "past": (r > 200) & (g < 80) & (b < 80),
            "future": (g > 200) & (r < 80) & (b < 80), "pred": (b > 200) & (g > 200) & (r < 80)}


def assert_oriented(panel: np.ndarray, paths=("past", "future")) -> None:
    """Road and paths on the same side, the picture's left (+x); forward (the futures, the road) up."""
    m = masks(panel)
    w = panel.shape[1]
    cols = {k: np.nonzero(v)[1].mean() for k, v in m.items() if v.any()}
    rows = {k: np.nonzero(v)[0].mean() for k, v in m.items() if v.any()}
    assert set(paths) | {"road"} <= set(cols), sorted(cols)
    for k in paths:
        assert cols[k] < w / 2 and abs(cols[k] - cols["road"]) < 0.08 * w, (k, cols, w)
    assert cols["road"] < w / 2
    assert rows["future"] < rows["past"] and rows["road"] < rows["past"], rows


def assert_legend(strip: np.ndarray, colours) -> None:
    """Every colour has pixels in the legend strip."""
    for c in colours:
        assert (strip == np.asarray(c, np.uint8)).all(-1).any(), c


def assert_scale_bar(panel: np.ndarray) -> None:
    """A white bar on a dark box in the bottom left quarter."""
    corner = panel[-panel.shape[0] // 4 :, : panel.shape[1] // 4]
    white = (corner == np.asarray(TEXT_BGR, np.uint8)).all(-1)
    assert white.sum(1).max() >= 10 and (corner == np.asarray(STRIP_BGR, np.uint8)).all(-1).any()


def test_view_pixels_match_the_map_picture():
    """A canonical point lands on the picture pixel of its stored map pixel, at every scale."""
    for view in (View.whole(360), View.whole(720), View.around(45, 25, 70, 6)):
        m = np.zeros((MAP_SIZE, MAP_SIZE), np.uint8)
        m[180 + 2 * 30, 180 + 2 * 12] = 1  # canonical (12, 30)
        img = drawing.colour_map(m, view)
        rows, cols = np.nonzero((img == ROAD).all(-1))
        u, v = view.pixels(np.array([12.0, 30.0]))
        assert cols.min() - 0.5 <= u <= cols.max() + 0.5 and rows.min() - 0.5 <= v <= rows.max() + 0.5
        assert u < view.shape[1] / 2 and v < view.shape[0] / 2  # +x left, +y up


def test_inspect_tile_and_grid(tmp_path):
    s = plus_x_sample()
    tile = drawing.render_sample(s, 240)
    assert tile.shape == (240, 240, 3)
    assert_oriented(tile)
    assert_scale_bar(tile)
    path = drawing.render_grid([s, plus_x_sample(1), plus_x_sample(2)], tmp_path / "g.png", cols=2, size=240)
    img = cv2.imread(str(path))
    assert img.shape[:2][1] == 2 * 244 + 4 and img.shape[0] > 2 * 244 + 4
    assert np.array_equal(img[4 : 4 + 240, 4 : 4 + 240], tile)  # lossless, the tile as drawn
    assert_legend(img[2 * 244 + 4 :], [ROAD, LABEL_BGR[2], drawing.PAST_BGR, drawing.FUTURE_BGR])
    again = drawing.render_grid([s, plus_x_sample(1), plus_x_sample(2)], tmp_path / "h.png", cols=2, size=240)
    assert path.read_bytes() == again.read_bytes()  # deterministic


def test_title_is_drawn_top_left():
    """The sample id changes the picture's top left corner only."""
    a = drawing.render_sample(plus_x_sample(3), 240)
    b = drawing.render_sample(plus_x_sample(47), 240)
    diff = (a != b).any(-1)
    assert diff.any() and not diff[40:].any() and not diff[:, 120:].any()


def test_evaluate_picture(tmp_path):
    pytest.importorskip("torch")
    from predictor.data import ShardDataset
    from predictor.evaluate import VIEW, draw_sample, write_pngs
    from predictor.model import ModelConfig

    s = plus_x_sample()
    pred = s.futures[:1] + np.array([1.0, 0.0], np.float32)  # one prediction 1 m further +x
    img = draw_sample(s.map, s.past, s.futures, pred, ModelConfig(), "synthetic #0")
    h = VIEW.shape[0]
    assert_oriented(img[:h], ("past", "future", "pred"))
    assert_scale_bar(img[:h])
    assert_legend(img[h:], [ROAD, drawing.PAST_BGR, drawing.FUTURE_BGR, drawing.PRED_BGR, drawing.CROP_BGR])
    d = tmp_path / "ds"
    d.mkdir()
    with ShardWriter(d, shard_size=10) as wr:
        wr.write(s)
    ds = ShardDataset([d], ModelConfig())
    (png,) = write_pngs(tmp_path / "png", ds, pred[None], 1, ModelConfig())
    assert np.array_equal(cv2.imread(str(png)), img)


def test_foxglove_image_and_frame(tmp_path):
    pytest.importorskip("foxglove_schemas_protobuf")
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    from synthtraj.reports.foxglove import export

    d = tmp_path / "ds"
    d.mkdir()
    with ShardWriter(d, shard_size=10) as wr:
        wr.write(plus_x_sample())
    assert export(d, tmp_path / "v.mcap", n=1) == 1
    with open(tmp_path / "v.mcap", "rb") as f:
        got = {c.topic: m for _, c, _, m in make_reader(f, decoder_factories=[DecoderFactory()])
               .iter_decoded_messages()}
    im = got["/image"]
    rgb = np.frombuffer(im.data, np.uint8).reshape(im.height, im.width, 3)
    panel = np.ascontiguousarray(rgb[:MAP_SIZE, :, ::-1])  # RGB -> BGR, the picture above its legend
    assert_oriented(panel)
    assert_legend(rgb[MAP_SIZE:, :, ::-1], [ROAD, drawing.PAST_BGR, drawing.FUTURE_BGR])
    # the 3D scene: canonical sits in top_view turned by 180 degrees about y, so +x shows on the left too
    tf = got["/tf"]
    assert (tf.parent_frame_id, tf.child_frame_id) == ("top_view", "canonical")
    q = np.array([tf.rotation.w, tf.rotation.x, tf.rotation.y, tf.rotation.z])
    end = got["/trajectories"].entities[0].lines[1].points[-1]
    x, y, z = rotate(q, np.array([end.x, end.y, end.z]))
    assert x < 0 and y > 0 and z > 0  # left, ahead, above the map


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate v (3,) by the unit quaternion q = (w, x, y, z)."""
    w, u = q[0], q[1:]
    return v + 2 * np.cross(u, np.cross(u, v) + w * v)


def test_nice_ticks_and_axes():
    assert nice_ticks(0, 1, 4).tolist() == [0.0, 0.2, 0.4, 0.6, 0.8, 1.0]
    assert nice_ticks(-23.4, 21.7).tolist() == [-20.0, -10.0, 0.0, 10.0, 20.0]
    assert nice_ticks(3.0, 3.0).tolist() == [3.0]
    ax = Axes((10, 20, 110, 220), (0.0, 10.0), (0.0, 1.0))
    assert ax.x(5.0) == 60 and ax.y(0.0) == 220 and ax.y(1.0) == 20  # y grows up the picture


def test_compare_panels_have_axes():
    from synthtraj.reports.compare import BY_NAME, _panel

    rng = np.random.default_rng(0)
    entry = {"w1": 1.0, "reference_w1": 0.5}
    img = _panel(BY_NAME["speed"], entry, rng.uniform(0, 20, 500), rng.uniform(0, 20, 500))
    axis = (img == np.asarray(drawing.AXIS_BGR, np.uint8)).all(-1)
    assert axis.sum(1).max() > 200 and axis.sum(0).max() > 100  # an x axis line and a y axis line
    bottom = int(np.argmax(axis.sum(1)))
    assert (img[bottom + 4 :] != 255).any()  # tick labels and the unit below the x axis
    share = _panel(BY_NAME["stop_and_go"], {"real": 0.2, "synthetic": -0.1, "difference": -0.3,
                                            "reference_difference": 0.1}, np.zeros(0), np.zeros(0))
    assert (share == np.asarray(drawing.AXIS_BGR, np.uint8)).all(-1).sum(0).max() > 100


def test_kitti_vehicles_keep_to_minus_x(kitti_root):
    """The fact the orientation rests on: on KITTI's train drives (right-hand traffic) a moving vehicle's
    road reaches farther on its +x side, so +x is the driver's left and a top view shows +x on the left."""
    from synthtraj.sources.kitti import iter_windows

    plus, minus = [], []
    for w in iter_windows(kitti_root, "train", "clean"):
        row = w.map[180]  # across the road at the present
        if np.linalg.norm(w.past[-1] - w.past[0]) < 1.9 * 5 or row[180] != 1:
            continue  # slower than 5 m/s or off the road
        off = np.flatnonzero(row != 1) - 180
        if (off > 0).any() and (off < 0).any():
            plus.append(off[off > 0].min() * 0.5)
            minus.append(-off[off < 0].max() * 0.5)
    plus, minus = np.array(plus), np.array(minus)
    assert len(plus) > 1000
    assert (plus > minus).mean() > 0.65 and np.median(plus) > np.median(minus) + 2  # metres
