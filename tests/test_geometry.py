"""Polar offsets, canonical frame and map crop (synthtraj.geometry)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from synthtraj.geometry import (
    MAP_SIZE,
    canonical_angles,
    canonical_transform,
    crop_map,
    from_canonical,
    from_offsets,
    heading,
    normals,
    to_canonical,
    to_offsets,
    wrap_degrees,
)


@st.composite
def tracks(draw, min_len: int = 3, max_len: int = 40) -> np.ndarray:
    """A (T, 2) track in metres whose steps are 1 mm .. 5 m long (heading is undefined for zero steps)."""
    t = draw(st.integers(min_len, max_len))
    rho = draw(arrays(np.float64, t - 1, elements=st.floats(1e-3, 5.0)))
    h = draw(arrays(np.float64, t - 1, elements=st.floats(-np.pi, np.pi)))
    start = draw(arrays(np.float64, 2, elements=st.floats(-500, 500)))
    steps = rho[:, None] * np.stack([np.cos(h), np.sin(h)], axis=1)
    return np.vstack([start, start + np.cumsum(steps, axis=0)])


def test_wrap_degrees_half_open_interval():
    got = wrap_degrees(np.array([180.0, -180.0, 190.0, -190.0, 540.0, 0.0, 359.0]))
    np.testing.assert_allclose(got, [180.0, 180.0, -170.0, 170.0, 180.0, 0.0, -1.0])


def test_offsets_of_known_track():
    # east 1 m, east 2 m, then a left turn of 90 degrees (north 1 m), then a right turn (east 3 m)
    xy = np.array([[0, 0], [1, 0], [3, 0], [3, 1], [6, 1]], dtype=float)
    np.testing.assert_allclose(heading(xy), [0, 0, np.pi / 2, 0])
    np.testing.assert_allclose(to_offsets(xy), [[2, 0], [1, 90], [3, -90]], atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(tracks())
def test_round_trip_xy_offsets_xy(xy):
    back = from_offsets(to_offsets(xy), xy[1], heading(xy)[0])
    np.testing.assert_allclose(back, xy[1:], atol=1e-6)


@settings(max_examples=200, deadline=None)
@given(tracks(), st.floats(-np.pi, np.pi), arrays(np.float64, 2, elements=st.floats(-1e3, 1e3)))
def test_offsets_invariant_under_rotation_and_translation(xy, angle, shift):
    c, s = np.cos(angle), np.sin(angle)
    moved = xy @ np.array([[c, -s], [s, c]]).T + shift
    a, b = to_offsets(xy), to_offsets(moved)
    np.testing.assert_allclose(a[:, 0], b[:, 0], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(wrap_degrees(a[:, 1] - b[:, 1]), 0.0, atol=1e-4)  # 180 and -180 are one angle


def test_from_offsets_batched_shapes():
    off = np.zeros((4, 3, 7, 2))
    off[..., 0] = 1.0
    out = from_offsets(off, np.zeros((4, 3, 2)), np.full((4, 3), np.pi / 2))
    assert out.shape == (4, 3, 8, 2)
    np.testing.assert_allclose(out[..., -1, :], np.broadcast_to([0.0, 7.0], (4, 3, 2)), atol=1e-12)
    empty = from_offsets(np.zeros((5, 0, 2)), np.ones(2), 0.0)  # no offsets: just the start
    np.testing.assert_array_equal(empty, np.ones((5, 1, 2)))


@pytest.mark.parametrize("deg", np.arange(0, 360, 15))
def test_straight_track_in_any_direction_moves_along_plus_y(deg):
    a = np.deg2rad(deg)
    xy = np.array([12.0, -7.0]) + np.arange(60)[:, None] * 1.3 * np.array([np.cos(a), np.sin(a)])
    origin, angle = canonical_transform(xy[:20])
    c = to_canonical(xy, origin, angle)
    np.testing.assert_allclose(c[19], [0, 0], atol=1e-9)
    np.testing.assert_allclose(c[15], [0, -4 * 1.3], atol=1e-9)  # past[-5] on -y
    np.testing.assert_allclose(c[:, 0], 0.0, atol=1e-9)
    assert np.all(np.diff(c[:, 1]) > 0)  # future in front: increasing y
    np.testing.assert_allclose(from_canonical(c, origin, angle), xy, atol=1e-9)


def test_canonical_transform_matches_mantra_rotation():
    """MANTRA: angle = +-acos(v . (0,-1)) with cv2.getRotationMatrix2D((0,0), deg, 1) applied to the past."""
    rng = np.random.default_rng(3)
    for _ in range(50):
        past = np.cumsum(rng.normal(size=(20, 2)), axis=0)
        v = past[-5] - past[-1]
        deg = np.rad2deg(np.arccos(np.clip(v @ [0, -1] / np.linalg.norm(v), -1, 1)))
        deg = deg if v[0] > 0 else -deg
        m = cv2.getRotationMatrix2D((0, 0), deg, 1)
        mantra = cv2.transform((past - past[-1]).reshape(-1, 1, 2), m).reshape(-1, 2)
        origin, angle = canonical_transform(past)
        np.testing.assert_allclose(to_canonical(past, origin, angle), mantra, atol=1e-9)


def test_still_past_gets_angle_zero():
    origin, angle = canonical_transform(np.ones((20, 2)))
    assert angle == 0.0
    np.testing.assert_array_equal(origin, [1.0, 1.0])


def test_canonical_angles_batch_the_transform():
    """The batched angles (samples.py) equal canonical_transform's for every past, a still one included."""
    rng = np.random.default_rng(0)
    pasts = np.concatenate([rng.normal(0, 5, (50, 20, 2)), np.ones((1, 20, 2))])
    angles = canonical_angles(pasts[:, -5] - pasts[:, -1])
    np.testing.assert_array_equal(angles, [canonical_transform(p)[1] for p in pasts])
    moved = np.einsum("nij,nj->ni", np.stack([np.stack([np.cos(angles), -np.sin(angles)], -1),
                                              np.stack([np.sin(angles), np.cos(angles)], -1)], -2),
                      pasts[:, -5] - pasts[:, -1])
    np.testing.assert_allclose(moved[:-1, 0], 0, atol=1e-9)
    assert (moved[:-1, 1] < 0).all()


def test_normals_point_left_and_vanish_when_still():
    """Along +x the left normal is +y, along +y it is -x; a standing stretch (steps < still) has none."""
    xy = np.concatenate([np.c_[np.arange(10.0), np.zeros(10)], np.full((5, 2), [9.0, 0.0]),
                         np.c_[np.full(10, 9.0), np.arange(1.0, 11)]])
    n = normals(xy, still=0.1)
    np.testing.assert_allclose(n[1:9], np.tile([0.0, 1.0], (8, 1)))
    np.testing.assert_array_equal(n[11:14], 0)
    np.testing.assert_allclose(n[17:-1], np.tile([-1.0, 0.0], (7, 1)))
    length = np.linalg.norm(normals(np.random.default_rng(1).normal(0, 3, (4, 30, 2)), 0.1), axis=-1)
    np.testing.assert_allclose(length[length > 0], 1.0)  # unit length wherever defined


def test_crop_pixel_convention_on_random_map():
    """Canonical pixel (r, c) shows the world pixel of the same point: (row 2y, col 2x) in the world map."""
    rng = np.random.default_rng(0)
    world = rng.integers(0, 3, size=(500, 600), dtype=np.uint8)
    for origin, angle in [((150.0, 120.0), 0.0), ((151.3, 118.7), 0.7), ((100.0, 140.0), -2.5)]:
        crop = crop_map(world, np.array(origin), angle)
        assert crop.shape == (MAP_SIZE, MAP_SIZE) and crop.dtype == np.uint8
        rows, cols = np.mgrid[0:MAP_SIZE:7, 0:MAP_SIZE:7]
        canon = np.stack([(cols - 180) / 2, (rows - 180) / 2], axis=-1).reshape(-1, 2)  # metres
        w = from_canonical(canon, origin, angle) * 2  # world pixel (col, row), fractional
        frac = np.abs(w - np.round(w))
        ok = (frac.max(1) < 0.45) & (w.min(1) >= 0) & (w[:, 0] < 599) & (w[:, 1] < 499)  # clear of ties
        wc, wr = np.round(w[ok]).astype(int).T
        assert ok.sum() > 1000
        np.testing.assert_array_equal(crop[rows.reshape(-1)[ok], cols.reshape(-1)[ok]], world[wr, wc])


def test_crop_border_is_background():
    world = np.ones((100, 100), dtype=np.uint8)
    crop = crop_map(world, np.array([25.0, 25.0]), 0.3)
    assert crop[180, 180] == 1
    assert crop[0, 0] == 0 and crop[359, 359] == 0


@pytest.mark.parametrize("deg", [0, 37, 90, 145, 200, 290])
def test_road_under_world_track_is_under_canonical_track(deg):
    a = np.deg2rad(deg)
    xy = np.array([150.0, 140.0]) + np.arange(60)[:, None] * 1.0 * np.array([np.cos(a), np.sin(a)])
    world = np.zeros((600, 600), dtype=np.uint8)
    pts = np.round(xy * 2).astype(np.int32)
    cv2.polylines(world, [pts.reshape(-1, 1, 2)], False, 1, thickness=6)  # road, 3 m wide
    assert np.all(world[pts[:, 1], pts[:, 0]] == 1)
    origin, angle = canonical_transform(xy[:20])
    crop = crop_map(world, origin, angle)
    c = to_canonical(xy, origin, angle)
    r, col = np.round(180 + 2 * c[:, 1]).astype(int), np.round(180 + 2 * c[:, 0]).astype(int)
    assert np.all(crop[r, col] == 1)
    assert crop[180 + 40, 180] == 1 and crop[180 - 30, 180] == 1  # road ahead and behind along the y axis
    assert crop[180, 180 + 20] == 0 and crop[180, 180 - 20] == 0  # background 10 m to the sides
