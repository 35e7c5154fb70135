"""Geometry shared by real and synthetic samples: constants, polar offsets <-> xy, canonical frame, map crop.

Conventions: positions in metres at 10 Hz; headings in radians counter-clockwise from +x; polar offsets are
[rho metres, theta degrees] with theta the change of heading from one step to the next. In the canonical frame
the origin is the present (`past[-1]`) and `past[-5]` lies on the negative y axis (MANTRA's rule), so the
vehicle travels along +y. A canonical point (x, y) falls at map pixel row `180 + 2y`, column `180 + 2x`.
"""

from __future__ import annotations

import cv2
import numpy as np

FPS = 10  # samples per second
PAST_LEN = 20  # observed points, the last one is the present (2 s)
FUTURE_LEN = 40  # points to predict (4 s)
MAP_SIZE = 360  # map side in pixels (180 m)
MAP_RES = 0.5  # metres per pixel: pixel = MAP_SIZE / 2 + position / MAP_RES


def wrap_degrees(angle: np.ndarray) -> np.ndarray:
    """Wrap angles in degrees to (-180, 180]."""
    return 180.0 - np.mod(180.0 - np.asarray(angle, dtype=np.float64), 360.0)


def heading(xy: np.ndarray) -> np.ndarray:
    """Heading of each step. (..., T, 2) metres -> (..., T-1) radians, ccw from +x (0 for a zero-length
    step)."""
    d = np.diff(np.asarray(xy, dtype=np.float64), axis=-2)
    return np.arctan2(d[..., 1], d[..., 0])


def to_offsets(xy: np.ndarray) -> np.ndarray:
    """Polar offsets of steps 1..T-2. (..., T, 2) metres -> (..., T-2, 2) [rho m, theta deg].

    rho_i is the length of step i (from point i to i+1); theta_i is the change of heading from step i-1 to
    step i, wrapped to (-180, 180]. Step 0 has no previous heading, so it only fixes the start heading.
    """
    xy = np.asarray(xy, dtype=np.float64)
    d = np.diff(xy, axis=-2)  # (..., T-1, 2)
    h = np.arctan2(d[..., 1], d[..., 0])  # (..., T-1)
    rho = np.linalg.norm(d[..., 1:, :], axis=-1)  # (..., T-2)
    theta = wrap_degrees(np.rad2deg(h[..., 1:] - h[..., :-1]))  # (..., T-2)
    return np.stack([rho, theta], axis=-1)


def from_offsets(offsets: np.ndarray, start_xy: np.ndarray, start_heading: np.ndarray | float) -> np.ndarray:
    """Integrate polar offsets from a start pose.

    offsets (..., M, 2) [rho m, theta deg]; start_xy (..., 2) metres; start_heading (...) radians, the heading
    of the step before the first offset. Returns (..., M+1, 2) metres, row 0 = start_xy.
    Round trip: `from_offsets(to_offsets(xy), xy[1], heading(xy)[0]) == xy[1:]`.
    """
    offsets = np.asarray(offsets, dtype=np.float64)
    start_xy = np.asarray(start_xy, dtype=np.float64)
    start_heading = np.asarray(start_heading, dtype=np.float64)
    h = start_heading[..., None] + np.cumsum(np.deg2rad(offsets[..., 1]), axis=-1)  # (..., M)
    steps = offsets[..., 0:1] * np.stack([np.cos(h), np.sin(h)], axis=-1)  # (..., M, 2)
    path = np.cumsum(steps, axis=-2) + start_xy[..., None, :]  # (..., M, 2)
    first = np.broadcast_to(start_xy[..., None, :], (*path.shape[:-2], 1, 2))
    return np.concatenate([first, path], axis=-2)


def rotation(angle: float) -> np.ndarray:
    """(2, 2) matrix rotating vectors counter-clockwise by `angle` radians."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s], [s, c]])


def normals(xy: np.ndarray, still: float) -> np.ndarray:
    """Unit normals, left of the direction of travel, of trajectories (..., T, 2) metres by central
    differences: (..., T, 2), 0 where the local step is shorter than `still` m (a standing vehicle has no
    sideways direction)."""
    xy = np.asarray(xy, dtype=np.float64)
    # np.gradient along T, written out (4x faster on small trajectories, the same values)
    d = np.empty_like(xy)
    d[..., 1:-1, :] = (xy[..., 2:, :] - xy[..., :-2, :]) / 2.0
    d[..., 0, :] = xy[..., 1, :] - xy[..., 0, :]
    d[..., -1, :] = xy[..., -1, :] - xy[..., -2, :]
    length = np.hypot(d[..., 0], d[..., 1])
    scale = np.where(length >= still, 1 / np.maximum(length, 1e-9), 0.0)
    return np.stack([-d[..., 1], d[..., 0]], axis=-1) * scale[..., None]


def canonical_angles(v: np.ndarray) -> np.ndarray:
    """Rotations (...) radians that turn vectors v (..., 2) = past[-5] - present onto the negative y axis: the
    angle of the canonical frame (0 for a zero vector, as MANTRA does)."""
    v = np.asarray(v, dtype=np.float64)
    return np.where(np.hypot(v[..., 0], v[..., 1]) > 0, -np.pi / 2 - np.arctan2(v[..., 1], v[..., 0]), 0.0)


def canonical_transform(past: np.ndarray) -> tuple[np.ndarray, float]:
    """Origin and rotation of the canonical frame of a past (P >= 5, 2) metres.

    Returns (origin (2,) = past[-1], angle radians) such that `to_canonical(past[-5], origin, angle)` lies on
    the negative y axis. A past whose past[-5] equals the present gets angle 0 (MANTRA does the same).
    """
    past = np.asarray(past, dtype=np.float64)
    origin = past[-1].copy()
    return origin, float(canonical_angles(past[-5] - origin))


def to_canonical(points: np.ndarray, origin: np.ndarray, angle: float) -> np.ndarray:
    """World -> canonical frame: rotate (points - origin) ccw by `angle` radians. Any (..., 2) metres."""
    p = np.asarray(points, dtype=np.float64) - np.asarray(origin, dtype=np.float64)
    return p @ rotation(angle).T


def from_canonical(points: np.ndarray, origin: np.ndarray, angle: float) -> np.ndarray:
    """Canonical -> world frame (inverse of `to_canonical`). Any (..., 2) metres."""
    p = np.asarray(points, dtype=np.float64) @ rotation(angle)
    return p + np.asarray(origin, dtype=np.float64)


def crop_map(world_map: np.ndarray, origin: np.ndarray, angle: float) -> np.ndarray:
    """Canonical map crop. (H, W) uint8 world map, world point (x, y) at pixel (row 2y, col 2x) ->
    (360, 360) uint8 with canonical point (x, y) at (row 180 + 2y, col 180 + 2x); nearest neighbour, border
    0."""
    scale = 1.0 / MAP_RES
    r = rotation(angle)
    centre = MAP_SIZE / 2
    # dst_pixel = R @ src_pixel + t, with src_pixel = scale * world, dst_pixel = centre + scale * R (world -
    # o)
    t = centre - scale * (r @ np.asarray(origin, dtype=np.float64))
    m = np.hstack([r, t[:, None]])
    return cv2.warpAffine(
        np.ascontiguousarray(world_map, dtype=np.uint8),
        m,
        (MAP_SIZE, MAP_SIZE),
        flags=cv2.INTER_NEAREST,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )
