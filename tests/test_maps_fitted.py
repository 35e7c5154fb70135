"""Fitted maps (synthtraj.generator.mapfit): the fit recovers planted values, the generator shows what they
say (reach, holes away from the path), the chain file carries them, and the paper's preset keeps the paper's
network."""

from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from synthtraj.errors import ChainError, SynthtrajError
from synthtraj.generator.chain import MarkovChain, default_chain
from synthtraj.generator.mapfit import (
    COLUMNS,
    HOLE_BANDS,
    NO_MAPS,
    MapStats,
    fit_maps,
    line_fields,
    measure_window,
    path_line,
    road_angle,
    turn_map,
)
from synthtraj.generator.maps import ROAD, SHIFT, SIDEWALK, draw, to_pixels
from synthtraj.generator.samples import GeneratorConfig, build_samples
from synthtraj.geometry import MAP_RES, MAP_SIZE

SMALL = GeneratorConfig(bank_size=256, bank_steps=300)
AX = (np.arange(MAP_SIZE) - MAP_SIZE / 2 + 0.5) * MAP_RES  # pixel centres, metres
X, Y = np.meshgrid(AX, AX)  # column x, row y


def toy_window(width=12.0, behind=30.0, ahead=50.0, side=2.0, hole=0.3, seed=0):
    """A straight path along +y at 1 m/step; a road |x| < width/2 from -behind to +ahead with sidewalks `side`
    wide on both sides; pixel holes with probability `hole` at 4..8 m from the path, none nearer."""
    past = np.stack([np.zeros(20), np.arange(-19.0, 1.0)], 1)
    future = np.stack([np.zeros(40), np.arange(1.0, 41.0)], 1)
    along = (Y >= -behind) & (Y < ahead)
    m = np.zeros((MAP_SIZE, MAP_SIZE), np.uint8)
    m[along & (np.abs(X) < width / 2 + side)] = SIDEWALK
    m[along & (np.abs(X) < width / 2)] = ROAD
    rng = np.random.default_rng(seed)
    band = (np.abs(X) >= 4) & (np.abs(X) < 8) & (m == ROAD) & (rng.random(m.shape) < hole)
    m[band] = 0
    return SimpleNamespace(map=m, past=past, future=future)


def test_fit_recovers_planted_values():
    w = toy_window()
    reach, _counts = measure_window(w.map, w.past, w.future)
    assert reach[0] == pytest.approx(12.0, abs=1.0)  # road width at the present
    assert reach[1] == pytest.approx(30.0 - 0.02 * 80, abs=1.5)  # 2nd percentile of the arc behind
    assert reach[2] == pytest.approx(50.0 - 0.02 * 80, abs=1.5)
    assert reach[3] == pytest.approx(0.98 * 8.0, abs=0.6)  # 98th percentile of the distance sideways
    assert reach[4] == pytest.approx(2.0, abs=0.3)  # sidewalk pixels / road pixels x width / 2
    assert 0 < reach[5] < 0.3  # its own hole share
    assert reach[6] == pytest.approx(0.0, abs=0.5) and reach[7] == 0.0 and reach[8] == pytest.approx(1.0)
    stats = fit_maps([toy_window(seed=s) for s in range(12)])
    share = dict(zip(HOLE_BANDS, stats.holes[2]))  # a fast window's (1 m/step); no slow or standing ones:
    np.testing.assert_array_equal(stats.holes[0], stats.holes[2])  # those regimes take every window's
    assert share[0.0] == 0 and share[2.0] == 0  # none under the path
    assert share[4.0] == pytest.approx(0.3 * 2 / 4, abs=0.03)  # 4..6 m of the 4..8 m band is road
    assert len(stats.windows) == 12 and stats.windows[:, 5].mean() == pytest.approx(1.0)  # relative
    assert fit_maps([toy_window()] * 3) is None  # too few windows: the paper's maps


def standing_window(angle: float, shift: float = 0.0):
    """toy_window's road moved `shift` metres to +x (so the present is on its right, -x, side), then turned by
    `angle` radians (counter-clockwise, +y towards -x); the vehicle stands at the present."""
    w = toy_window(ahead=80.0, behind=80.0, hole=0.0)
    m = np.roll(w.map, round(shift / MAP_RES), axis=1)
    return SimpleNamespace(map=turn_map(m, angle), past=np.zeros((20, 2)), future=np.zeros((40, 2)))


def test_standing_window_measured_in_its_road_frame():
    """A standing vehicle's road at 40 deg to its frame: the fit finds the angle and measures width and offset
    across the road; a vehicle parked beside the road has an offset beyond half the width. Moving windows
    keep angle 0."""
    assert road_angle(turn_map(toy_window().map, 0.7)) == pytest.approx(0.7, abs=0.03)
    assert road_angle(turn_map(toy_window().map, -1.2)) == pytest.approx(-1.2, abs=0.03)
    values, _ = measure_window(*vars(standing_window(0.7)).values())
    assert values[COLUMNS.index("angle")] == pytest.approx(0.7, abs=0.03)
    assert values[0] == pytest.approx(12.0, abs=1.5) and values[8] == 0.0
    values, _ = measure_window(*vars(standing_window(0.3, shift=9.0)).values())
    assert values[6] == pytest.approx(9.0, abs=1.0) and values[6] > values[0] / 2  # beside the road, right
    values, _ = measure_window(*vars(toy_window()).values())
    assert values[7] == 0.0


def test_line_fields_distance_and_arc():
    line, present = path_line(np.stack([np.zeros(20), np.arange(-19.0, 1.0)], 1),
                              np.stack([np.zeros(40), np.arange(1.0, 41.0)], 1))
    dist, arc = line_fields(line, present)
    at = lambda x, y: (int(MAP_SIZE / 2 + y / MAP_RES), int(MAP_SIZE / 2 + x / MAP_RES))
    assert dist[at(10, 0)] == pytest.approx(10, abs=1.5) and abs(arc[at(10, 0)]) < 1.5
    assert arc[at(0, 60)] == pytest.approx(60, abs=1.5) and arc[at(-3, -70)] == pytest.approx(-70, abs=1.5)


def planted(behind=20.0, ahead=30.0, side=12.0, holes=(0.0, 0.0, 0.1, 0.2, 0.4, 0.4), width=10.0,
            angle=0.0, offset=0.0):
    """The default chain with planted map statistics: 20 windows of each regime (standing ones at `angle`),
    the same hole shares for all three."""
    row = [width, behind, ahead, side, 1.0, 1.0, offset]
    windows = np.array([row + [angle if v == 0 else 0.0, v] for v in (0.0, 0.2, 1.0) for _ in range(20)],
                       np.float32)
    holes = np.tile(np.array(holes, np.float32), (3, 1))
    return default_chain().with_maps(MapStats(windows, holes, "planted"))


def test_generated_maps_keep_to_the_fitted_reach():
    """Road shows only within the planted reach of the path line, or on the trajectories' own roads; ring road
    shares fall with distance as the reach says (nothing beyond it but the futures' roads)."""
    chain, cfg = planted(), replace(SMALL, lidar_noise=False)
    far, near_rings = 0, []
    for s, _ in build_samples(cfg, chain, 0, range(20)):
        line, present = path_line(s.past, s.futures[0])
        dist, _arc = line_fields(line, present)
        shown = s.map > 0
        # the sample's paths carry the tracker noise (the frame turns by its angle): 3 m of slack
        own_roads = np.zeros(shown.shape, np.uint8)  # within a road's half width and sidewalk (+ 3 m)
        px = int(2 * (10.0 / 2 + cfg.sidewalk_max + 3.0) / MAP_RES)
        cv2.polylines(own_roads, [to_pixels(p.astype(np.float64)) for p in [s.past, *s.futures]], False, 1,
                      px, cv2.LINE_8, SHIFT)
        outside = (dist > 12.0 + 3.0) & (own_roads == 0)
        far += int((shown & outside).sum())
        r = np.hypot(X, Y)
        near_rings.append([shown[(r >= a) & (r < b)].mean() for a, b in ((0, 10), (20, 30), (60, 90))])
    assert far == 0
    rings = np.mean(near_rings, axis=0)
    assert rings[0] > 0.5 and rings[0] > rings[1] > rings[2] and rings[2] < 0.02


def test_holes_avoid_the_path():
    """Planted hole shares 0 near the path line, 0.4 far: holes fall away from the path, none under the own
    past and future, while the paper's maps put holes under them too."""
    chain = planted(side=40.0, ahead=80.0, behind=80.0)
    under_fit, under_paper, away = 0, 0, 0
    for maps in ("fitted", "paper"):
        for (s, plan) in build_samples(replace(SMALL, maps=maps), chain, 1, range(30)):
            clean = draw(plan)
            pts = np.concatenate([s.past, s.futures[0]])
            rows = np.clip((MAP_SIZE / 2 + pts[:, 1] / MAP_RES).astype(int), 0, MAP_SIZE - 1)
            cols = np.clip((MAP_SIZE / 2 + pts[:, 0] / MAP_RES).astype(int), 0, MAP_SIZE - 1)
            on_path = ((s.map[rows, cols] == 0) & (clean[rows, cols] > 0)).sum()
            if maps == "fitted":
                under_fit += on_path
                dist, _ = line_fields(*path_line(s.past, s.futures[0]))
                away += int(((s.map == 0) & (clean > 0) & (dist > 8)).sum())
            else:
                under_paper += on_path
    assert under_fit == 0 and under_paper > 20 and away > 1000


def test_paper_preset_draws_the_paper_network():
    """--maps paper: roads of one or two 6 m lanes that cross the whole map, as the paper's figure; a chain
    without map statistics gives the same maps with either preset."""
    chain = planted()
    paper = replace(SMALL, maps="paper", lidar_noise=False)
    edge_roads = 0
    no_maps = default_chain().with_maps(None)
    bare = build_samples(replace(SMALL, lidar_noise=False), no_maps, 0, range(10))
    for i, (s, plan) in enumerate(build_samples(paper, chain, 0, range(10))):
        np.testing.assert_array_equal(s.map, draw(plan))
        np.testing.assert_array_equal(bare[i][0].map, s.map)  # no map statistics: the paper's maps
        widths = {t for (label, t) in plan.strokes if label == ROAD}
        assert widths <= {12, 24}  # px: 6 and 12 m
        border = np.concatenate([s.map[0], s.map[-1], s.map[:, 0], s.map[:, -1]])
        edge_roads += int((border == ROAD).any())
    assert edge_roads >= 9
    assert "maps" not in paper.to_dict() and GeneratorConfig().to_dict()["maps"] == "fitted"
    with pytest.raises(SynthtrajError, match="--maps"):
        replace(SMALL, maps="kitti").validate()


def test_chain_file_carries_the_map_statistics(tmp_path):
    chain = planted()
    chain.save(tmp_path / "c.npz")
    back = MarkovChain.load(tmp_path / "c.npz")
    np.testing.assert_array_equal(back.maps.windows, chain.maps.windows)
    np.testing.assert_array_equal(back.maps.holes, chain.maps.holes)
    assert back.sha256 == chain.sha256 and "planted" in back.summary()["maps"]
    bare = default_chain().with_maps(None)
    bare.save(tmp_path / "bare.npz")
    assert MarkovChain.load(tmp_path / "bare.npz").maps is None and bare.summary()["maps"] == NO_MAPS
    data = dict(np.load(tmp_path / "c.npz"))
    data["map_windows"] = data["map_windows"][:, :3]  # edited: the digest and the shape catch it
    np.savez(tmp_path / "bad.npz", **data)
    with pytest.raises(ChainError, match="bad.npz"):
        MarkovChain.load(tmp_path / "bad.npz")
    with pytest.raises(SynthtrajError, match="refit"):  # an older chain file's statistics
        MapStats(np.ones((3, 6)), np.zeros(len(HOLE_BANDS)))
    with pytest.raises(SynthtrajError):
        MapStats(np.full((3, len(COLUMNS)), -1.0), np.zeros((3, len(HOLE_BANDS))))


def test_standing_maps_turned_by_the_window_angle():
    """Standing samples' roads lie at the planted angle to their frame, and the futures that pull away turn
    with them (on their road); moving samples' roads run along +y."""
    chain = planted(angle=0.8, width=12.0, side=40.0, ahead=80.0, behind=80.0)
    standing, moving, on = [], [], []
    for s, _ in build_samples(replace(SMALL, lidar_noise=False), chain, 0, range(60)):
        path = np.concatenate([s.past, s.futures[0]])
        speed = np.hypot(*np.diff(path, axis=0).T).mean()
        (standing if speed < 0.02 else moving if speed > 0.2 else []).append(road_angle(s.map))
        if speed < 0.02:
            pts = np.rint(s.futures[1:].reshape(-1, 2) * 2 + MAP_SIZE / 2).astype(int)
            pts = pts[((pts >= 0) & (pts < MAP_SIZE)).all(axis=1)]
            on.extend(s.map[pts[:, 1], pts[:, 0]] > 0)
    assert len(standing) >= 5 and len(moving) >= 5 and len(on) > 100
    assert np.median(standing) == pytest.approx(0.8, abs=0.15)
    assert np.median(np.abs(moving)) < 0.15
    assert np.mean(on) > 0.95  # the futures that pull away stay on their road


def test_offset_is_the_windows():
    """Fitted maps: the vehicle sits the drawn window's offset (metres, > 0 = the driver's right, -x) from its
    road's centre at the present; --no-shift centres it (the switch changes only the offset)."""
    from synthtraj.generator.mapfit import road_area, road_run

    def offsets(chain, cfg):
        out = []
        for s, _ in build_samples(replace(cfg, lidar_noise=False, branching=1, unreachable=False), chain, 0,
                                  range(40)):
            path = np.concatenate([s.past, s.futures[0]])
            if np.hypot(*np.diff(path, axis=0).T).mean() > 0.2:  # moving: the frame is the road's
                out.append(road_run(s.map, road_area(s.map))[1])
        return np.array(out)

    shifted = offsets(planted(offset=3.0, width=14.0), SMALL)
    centred = offsets(planted(offset=3.0, width=14.0), replace(SMALL, shift=False))
    assert len(shifted) >= 10 and np.median(shifted) == pytest.approx(3.0, abs=0.75)
    assert abs(np.median(centred)) < 0.75
