"""Procedural maps: resampling, road and sidewalk strokes, LiDAR-like holes (pictures: test_drawing.py)."""

from __future__ import annotations

import numpy as np

from synthtraj.generator.maps import (
    ROAD,
    SIDEWALK,
    Holes,
    cell_masks,
    draw,
    group_rows,
    lidar_noise,
    pixel_keep,
    plan_roads,
    resample,
)


def straight(x: float = 0.0, length: float = 200.0) -> np.ndarray:
    return np.array([[x, -length / 2], [x, length / 2]])


def test_resample_spacing_and_padding():
    polys = [straight(0, 40.0), np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 7.0]])]
    roads, counts = resample(polys, 2.0)
    assert roads.shape == (2, counts.max(), 2) and list(counts) == [22, 10]
    np.testing.assert_allclose(np.diff(roads[0, :21, 1]), 2.0)
    np.testing.assert_allclose(roads[0, -1], [0, 20])
    np.testing.assert_allclose(roads[1, counts[1] - 1 :], np.broadcast_to([10, 7], (counts.max() - 9, 2)))
    np.testing.assert_allclose(roads[1, 5], [10, 0])  # the corner is on the resampled path


def test_road_and_sidewalk_widths():
    roads, counts = resample([straight(0.0), straight(40.0)])
    plan = plan_roads(roads, counts, np.array([6.0, 12.0]), 1.5, 12.0, np.random.default_rng(0))
    m = draw(plan)
    cols_road = np.flatnonzero((m == ROAD).mean(axis=0) > 0.99)
    # road 1: 6 m = 12 px around column 180; road 2: 12 m = 24 px around column 260
    assert abs(len(cols_road) - 36) <= 4
    assert cols_road.min() >= 180 - 7 and cols_road.max() <= 260 + 13
    side = np.flatnonzero((m == SIDEWALK).any(axis=0))
    assert len(side) > 0
    # sidewalks only beside roads: within road half width + 1.5 m (3 px) + 1 px of a centre line
    dist = np.minimum(np.abs(side - 180) - 6, np.abs(side - 260) - 12)
    assert dist.max() <= 4
    # the sidewalk width changes along the road: rows differ in how many sidewalk pixels they hold
    per_row = (m[:, 160:200] == SIDEWALK).sum(axis=1)
    assert len(np.unique(per_row)) >= 3
    no_sidewalk = draw(plan_roads(roads, counts, np.array([6.0, 12.0]), 0.0, 12.0, np.random.default_rng(0)))
    assert not (no_sidewalk == SIDEWALK).any()


def test_holes_fall_on_borders_and_cells_grow_with_distance():
    """Only road/sidewalk pixels turn to background; pixel holes are mostly on the sidewalks (the borders of
    the drivable area); cell holes are whole 1 m cells, more of them far from the centre; the same draws
    give the same holes."""
    m = np.zeros((360, 360), np.uint8)
    m[:, 150:210] = ROAD
    m[:, 146:150] = SIDEWALK
    pixels_only = m.copy()
    lidar_noise(pixels_only, np.random.default_rng(0),
                Holes(sidewalk=0.5, road=0.02, cell2=0, cell4=0, cell8=0))
    lost = (m > 0) & (pixels_only == 0)
    assert abs(lost[:, 146:150].mean() - 0.5) < 0.02 and abs(lost[:, 150:210].mean() - 0.02) < 0.005
    assert set(np.unique(pixels_only)) == {0, 1, 2} and (pixels_only[m == 0] == 0).all()
    assert ((pixels_only == m) | (pixels_only == 0)).all()  # labels are dropped, never changed
    full = np.ones((360, 360), np.uint8)
    lidar_noise(full, np.random.default_rng(1),
                Holes(sidewalk=0, road=0, cell2=0.2, cell4=0, cell8=0, growth=1.0))
    cells = full.reshape(180, 2, 180, 2).transpose(0, 2, 1, 3).reshape(-1, 4)
    assert (cells.min(axis=1) == cells.max(axis=1)).all()  # whole 1 m cells
    near, far = 1 - full[150:210, 150:210].mean(), 1 - full[:20].mean()
    assert 0.08 < near < 0.2 and far > near + 0.05
    a, b = np.ones((360, 360), np.uint8), np.ones((360, 360), np.uint8)
    lidar_noise(a, np.random.default_rng(7))
    lidar_noise(b, np.random.default_rng(7))
    np.testing.assert_array_equal(a, b)
    masks = cell_masks(np.random.default_rng(2), Holes(), 3, 376)
    assert masks.shape == (3, 376, 376) and set(np.unique(masks)) == {0, 255}
    keep = pixel_keep(np.arange(256, dtype=np.uint8), Holes(sidewalk=0.5, road=0.25))
    assert ((keep & 2) == 0).sum() == 128 and ((keep & 1) == 0).sum() == 64 and (keep | 3 == 255).all()


def test_cell_masks_drop_whole_cells():
    """Each cell size drops whole aligned cells: 2 px blocks with every size on, 8 px blocks with 4 m cells
    only, and a probability near the given one (at the centre the growth term is -0.5: p * 0.5 ...
    p * 1.2)."""
    masks = cell_masks(np.random.default_rng(3), Holes(), 4, 376)
    assert (masks.reshape(4, 188, 2, 188, 2) == masks[:, ::2, None, ::2, None]).all()
    only8 = cell_masks(np.random.default_rng(3), Holes(cell2=0, cell4=0, cell8=0.5), 40, 376)
    assert (only8.reshape(40, 47, 8, 47, 8) == only8[:, ::8, None, ::8, None]).all()
    assert 0.5 * 0.5 < (only8 == 0).mean() < 0.5 * 1.25
    assert (cell_masks(np.random.default_rng(3), Holes(cell2=0, cell4=0, cell8=0), 2, 376) == 255).all()


def test_group_rows_partitions_rows_by_owner_and_thickness():
    rng = np.random.default_rng(0)
    for owner, thick in [(rng.integers(0, 5, 300), rng.integers(1, 9, 300)),  # 16-bit keys: a radix sort
                         (rng.integers(0, 3, 200), rng.integers(1, 40000, 200))]:  # wider keys
        order, groups = group_rows(owner, thick)
        assert sorted(order.tolist()) == list(range(len(owner)))  # a permutation
        assert len(groups) == len(set(zip(owner.tolist(), thick.tolist())))
        covered = []
        for o, t, rows in groups:
            members = order[rows]
            assert (owner[members] == o).all() and (thick[members] == t).all()
            assert (np.diff(members) > 0).all()  # stable: each group keeps the rows' order
            covered += members.tolist()
        assert sorted(covered) == list(range(len(owner)))
    order, groups = group_rows(np.zeros(0, np.int64), np.zeros(0, np.int64))
    assert len(order) == 0 and groups == []
