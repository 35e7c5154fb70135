"""Map statistics fitted from real maps: how far a recording car's LiDAR map reaches around a vehicle's path.

A real map (KITTI's are LiDAR scans aggregated along the recording car's drive) shows one corridor around the
road the vehicle drives on, side roads only as far as the sensor saw them, and holes mostly away from where
cars drive. The generator draws the paper's roads and then shows only what such a map would show; what it
needs is measured here on real windows, in the canonical frame, around the vehicle's **path line** (its 6 s
path, past + future, prolonged straight by EXTEND metres at both ends):

- per window (`MapStats.windows`, (W, 9) float32): the road width at the present (compare's
  definition: the run of road area, not sidewalk, through the present, across the direction of travel; for a
  present off the road, the nearest such run on its row) and the present's offset from that run's centre
  (metres, > 0 = the driver's right, -x), how
  far the map reaches: behind and ahead (the 2nd and 98th percentile of the arc position along the path line
  of the mapped pixels within CORRIDOR metres of it) and sideways (the 98th percentile of the mapped pixels'
  distance to the path line), and the sidewalk width: sidewalk pixels / road pixels x road width / 2 (a road
  of width w with a sidewalk of width s each side has that ratio 2 s / w), all in metres; and the window's
  hole share (holes / road area) relative to the mean over the windows: LiDAR maps are sparse in some
  places and solid in others; the road's angle (radians; below), and the window's mean speed (m/step). The
  generator draws one real window of about the vehicle's speed (regimes.SpeedIndex) and takes its values
  together.
- A standing vehicle's frame is its tracker's jitter, not its road (canonical_angles of past[-5] - present):
  the road of a KITTI standing window lies at any angle to the frame, where a moving one's runs along +y. So a
  standing window is measured in its road's frame: the map turned by -angle (`road_angle`, the principal
  axis of the road within ANGLE_DISC metres of the present), and generate turns a standing sample's map by
  the drawn window's angle. Moving windows store angle 0.
- `MapStats.holes` (3, len(HOLE_BANDS)): per speed regime (regimes.REGIMES), the hole share (background
  pixels of the road area, compare's closing) in bands of distance from the path line: holes sit at the
  road's edges and far from the path, rarely under a moving vehicle's (KITTI train: 4 % under a fast one's,
  13 % under a slow one's; a standing vehicle's path line is no road, its shares are flat).

Windows with no road on the present's row give no width and are left out. A chain fitted on tracks
without maps has no MapStats: the generator then draws the paper's maps.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass

import cv2
import numpy as np

from synthtraj.errors import SynthtrajError
from synthtraj.generator.regimes import REGIMES, STANDING, SpeedIndex, mean_speed, regime
from synthtraj.geometry import MAP_RES, MAP_SIZE

EXTEND = 150.0  # m the path line is prolonged straight at both ends (beyond the map's half diagonal, 127 m)
LINE_STEP = 0.5  # m between the path line's points (half a field cell: no cell of the line is skipped)
CORRIDOR = 10.0  # m: mapped pixels this close to the path line say how far the map reaches along it
REACH_Q = (2.0, 98.0)  # percentiles of the arc position (behind, ahead) and of the distance (sideways)
HOLE_BANDS = (0.0, 2.0, 4.0, 8.0, 16.0, 32.0)  # m from the path line: lower edges of hole bands (last open)
FIELD_CELL = 1.0  # m: cells of the grid line_fields measures on (2 x 2 map pixels)
FIELD_SIZE = int(MAP_SIZE * MAP_RES / FIELD_CELL)
CLOSING_PX = 13  # px: the closing that makes the road area (compare.CompareConfig.closing_px, 6.5 m)
CENTRE = MAP_SIZE // 2
# MapStats.windows: metres, a ratio, metres, radians, m/step
COLUMNS = ("width", "behind", "ahead", "sideways", "sidewalk", "holes", "offset", "angle", "speed")
MIN_WINDOWS = 10  # fewer usable real windows give no MapStats
MAP_NEAREST = 256  # a sample's map statistics come from one of this many real windows of closest speed
ANGLE_DISC = 15.0  # m: the road pixels this close to the present give a standing window's road angle


@dataclass(frozen=True)
class MapStats:
    """Fitted map statistics (module docstring): windows (W, 9) float32 (COLUMNS: [width, behind, ahead,
    sideways, sidewalk] metres, a relative hole share, offset metres, angle radians, speed m/step), holes
    (3, B) float32 hole share per regime and HOLE_BANDS band, and where they come from."""

    windows: np.ndarray
    holes: np.ndarray
    source: str = ""

    def __post_init__(self) -> None:
        w, h = np.asarray(self.windows), np.asarray(self.holes)
        if (w.ndim == 2 and w.shape[1] == 6) or h.ndim == 1:
            raise SynthtrajError("map statistics of an older synthtraj (6 columns, no offsets, angles or "
                                 "speeds): refit the chain with synthtraj fit-chain")
        signed = [COLUMNS.index("offset"), COLUMNS.index("angle")]
        if w.ndim != 2 or w.shape[1] != len(COLUMNS) or len(w) < 1 or not np.isfinite(w).all() \
                or (np.delete(w, signed, axis=1) < 0).any() or (np.abs(w[:, signed[1]]) > np.pi / 2).any():
            raise SynthtrajError(f"map statistics: windows must be (W, {len(COLUMNS)}) finite values, >= 0 "
                                 "but the offset and the angle (within +-pi/2)")
        if h.shape != (len(REGIMES), len(HOLE_BANDS)) or not np.isfinite(h).all() or (h < 0).any() \
                or (h > 1).any():
            raise SynthtrajError(f"map statistics: holes must be {len(REGIMES)} x {len(HOLE_BANDS)} "
                                 "shares in 0..1")

        object.__setattr__(self, "index", SpeedIndex(w[:, COLUMNS.index("speed")]))

    def pick(self, speed: np.ndarray, u: np.ndarray) -> np.ndarray:
        """(n, 9) float64: the windows' rows for vehicles of mean speeds `speed` (n,) m/step, one of the
        MAP_NEAREST of closest speed in the vehicle's regime each, by uniforms u (n,)."""
        return self.windows[self.index.pick(speed, u, MAP_NEAREST)].astype(np.float64)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The arrays a chain file stores (keys map_windows, map_holes)."""
        return {"map_windows": self.windows.astype(np.float32), "map_holes": self.holes.astype(np.float32)}

    @classmethod
    def from_arrays(cls, data: dict, source: str = "") -> MapStats | None:
        """Read `to_arrays`'s keys back; None when the file has none (a chain fitted without maps)."""
        if "map_windows" not in data:
            return None
        return cls(np.asarray(data["map_windows"], np.float32), np.asarray(data["map_holes"], np.float32),
                   source)

    def summary(self) -> str:
        """One line: windows and the median width and reach."""
        med = np.median(self.windows, axis=0)
        source = f" ({self.source})" if self.source else ""
        return (f"{len(self.windows)} real windows{source}; median road width {med[0]:.1f} m, reach "
                f"{med[1]:.0f} m behind, {med[2]:.0f} m ahead, {med[3]:.0f} m sideways, "
                f"sidewalks {med[4]:.1f} m; "
                "hole shares by distance from the path " + "; ".join(
                    f"{name} " + " ".join(f"{h:.2f}" for h in row) for name, row in zip(REGIMES, self.holes)))


NO_MAPS = "no map statistics (fitted on tracks without maps): generate draws the paper's maps"


def path_line(past: np.ndarray, future: np.ndarray) -> tuple[np.ndarray, int]:
    """The path line (k, 2) metres: past (P, 2) + future (F, 2) prolonged straight by EXTEND at both ends
    (along the first and last second's direction; -y and +y where the vehicle stands), and the index of the
    present in it."""
    path = np.concatenate([past, future]).astype(np.float64)
    start = _unit(path[0] - path[min(10, len(path) - 1)], np.array([0.0, -1.0]))
    end = _unit(path[-1] - path[max(len(path) - 11, 0)], np.array([0.0, 1.0]))
    line = np.concatenate([[path[0] + EXTEND * start], path, [path[-1] + EXTEND * end]])
    return line, len(past)


def _unit(v: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    n = float(np.hypot(*v))
    return v / n if n > 0.1 else fallback


def line_fields(line: np.ndarray, present: int, coarse: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(distance, arc) (360, 360) float32 metres: each pixel's distance to the polyline `line` (k, 2)
    canonical metres and the arc position (along the line, from point `present`; < 0 behind) of its nearest
    line point. One cv2 distance transform with labels (a label per line cell, in row-major order) on a grid
    of FIELD_CELL metres, repeated to the map's pixels (the reach it cuts is a statistic, not a border to the
    pixel); with `coarse`, the (FIELD_SIZE, FIELD_SIZE) grids themselves."""
    seg = np.diff(line, axis=0)
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])
    at = np.arange(0.0, arc[-1], LINE_STEP)
    pts = np.stack([np.interp(at, arc, line[:, 0]), np.interp(at, arc, line[:, 1])], axis=1)
    px = np.floor(pts / FIELD_CELL + FIELD_SIZE / 2).astype(np.int64)  # (column, row) cells
    inside = ((px >= 0) & (px < FIELD_SIZE)).all(axis=1)
    src = np.ones((FIELD_SIZE, FIELD_SIZE), np.uint8)
    side = FIELD_SIZE if coarse else MAP_SIZE
    if not inside.any():
        return np.full((side, side), np.float32(1e4)), np.zeros((side, side), np.float32)
    col, row, s = px[inside, 0], px[inside, 1], at[inside] - arc[present]
    src[row, col] = 0
    flat = row * FIELD_SIZE + col
    order = np.argsort(flat, kind="stable")
    first = np.concatenate([[True], np.diff(flat[order]) > 0])  # the first line point in each cell
    lut = np.zeros(first.sum() + 1, np.float32)
    lut[1:] = s[order][first]  # label k: the k-th line cell in row-major order
    dist, labels = cv2.distanceTransformWithLabels(src, cv2.DIST_L2, 3, labelType=cv2.DIST_LABEL_PIXEL)
    dist, arc = dist * np.float32(FIELD_CELL), lut[labels]
    if coarse:
        return dist, arc
    up = MAP_SIZE // FIELD_SIZE
    return dist.repeat(up, axis=0).repeat(up, axis=1), arc.repeat(up, axis=0).repeat(up, axis=1)


def road_area(label_map: np.ndarray) -> np.ndarray:
    """(360, 360) bool: compare's road area, the closing of road | sidewalk by CLOSING_PX."""
    kernel = np.ones((CLOSING_PX, CLOSING_PX), np.uint8)
    return cv2.morphologyEx(cv2.compare(label_map, 0, cv2.CMP_GT), cv2.MORPH_CLOSE, kernel) > 0


def road_run(label_map: np.ndarray, area: np.ndarray) -> tuple[float, float]:
    """(width, offset) metres: the run of road area (not sidewalk) on the present's map row through the
    present, or the nearest one where the present is off the road, and the present's offset from its
    centre (> 0 = the driver's right, -x); NaN, NaN with no road on the row."""
    cols = np.flatnonzero(area[CENTRE] & (label_map[CENTRE] != 2))
    if len(cols) == 0:
        return float("nan"), float("nan")
    cut = np.flatnonzero(np.diff(cols) > 1)
    first, last = np.r_[cols[0], cols[cut + 1]], np.r_[cols[cut], cols[-1]]
    k = int(np.argmin(np.maximum(first - CENTRE, 0) + np.maximum(CENTRE - last, 0)))
    return float((last[k] - first[k] + 1) * MAP_RES), float(((first[k] + last[k]) / 2 - CENTRE) * MAP_RES)


def road_angle(label_map: np.ndarray) -> float:
    """Radians in (-pi/2, pi/2]: the road's direction near the present, the principal axis of the road
    pixels within ANGLE_DISC metres, as +y turned counter-clockwise (towards -x) by it; 0 with too few road
    pixels to tell (under 1 % of the disc)."""
    ax = (np.arange(MAP_SIZE) - CENTRE) * MAP_RES
    x, y = np.meshgrid(ax, ax)  # canonical metres of each pixel: column x, row y
    on = (label_map == 1) & (x * x + y * y < ANGLE_DISC**2)
    if np.count_nonzero(on) < 0.01 * np.pi * (ANGLE_DISC / MAP_RES) ** 2:
        return 0.0
    px, py = x[on] - x[on].mean(), y[on] - y[on].mean()
    axis = 0.5 * np.arctan2(2 * (px * py).mean(), (px * px).mean() - (py * py).mean())  # from +x
    turn = axis - np.pi / 2  # +y turned by `turn` is the axis, modulo pi
    return float(np.pi / 2 - np.mod(np.pi / 2 - turn, np.pi))


def turn_map(label_map: np.ndarray, angle: float) -> np.ndarray:
    """The map (360, 360) uint8 turned counter-clockwise (+y towards -x) by `angle` radians about the
    present, nearest-neighbour (labels stay labels); what turns out of the map is lost, what turns in is
    background."""
    c, s = np.cos(angle), np.sin(angle)
    # canonical (x, y) -> (c x - s y, s x + c y), in pixel coordinates (column x, row y) about the centre
    m = np.array([[c, -s, CENTRE - c * CENTRE + s * CENTRE], [s, c, CENTRE - s * CENTRE - c * CENTRE]])
    return cv2.warpAffine(label_map, m, (MAP_SIZE, MAP_SIZE), flags=cv2.INTER_NEAREST,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def measure_window(label_map: np.ndarray, past: np.ndarray, future: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """One real window: COLUMNS' values (9,) (width and offset NaN with no road on the present's row; a
    standing window measured in its road's frame, module docstring) and the (hole, road-area) pixel counts
    per HOLE_BANDS band (B, 2)."""
    speed = float(mean_speed(np.concatenate([past, future])))
    angle = road_angle(label_map) if speed < STANDING else 0.0
    if angle:
        label_map = turn_map(label_map, -angle)
    line, present = path_line(past, future)
    dist, arc = line_fields(line, present)
    mapped = label_map > 0
    area = road_area(label_map)
    near = mapped & (dist <= CORRIDOR)
    if near.any():
        behind, ahead = np.percentile(arc[near], REACH_Q)
    else:
        behind = ahead = 0.0
    side = float(np.percentile(dist[mapped], REACH_Q[1])) if mapped.any() else 0.0
    width, offset = road_run(label_map, area)
    n_road, n_side = np.count_nonzero(label_map == 1), np.count_nonzero(label_map == 2)
    sidewalk = n_side / max(n_road, 1) * width / 2 if np.isfinite(width) else 0.0
    n_area = np.count_nonzero(area)
    own = np.count_nonzero(area & ~mapped) / n_area if n_area else 0.0
    values = np.array([width, max(-behind, 0.0), max(ahead, 0.0), side, sidewalk, own, offset, angle, speed])
    band = np.searchsorted(np.asarray(HOLE_BANDS), dist, side="right") - 1
    hole = area & ~mapped
    counts = np.stack([np.bincount(band[hole], minlength=len(HOLE_BANDS)),
                       np.bincount(band[area], minlength=len(HOLE_BANDS))], axis=1)
    return values, counts


def fit_maps(windows: Iterable, source: str = "") -> MapStats | None:
    """MapStats from real windows (objects with .map (360, 360) uint8, .past (20, 2), .future (40, 2)); None
    when fewer than MIN_WINDOWS have a map and their present on the road area."""
    rows, counts = [], np.zeros((len(REGIMES), len(HOLE_BANDS), 2))
    for w in windows:
        if w.map is None:
            continue
        values, c = measure_window(w.map, w.past, w.future)
        counts[regime(values[-1])] += c
        if np.isfinite(values[0]):
            rows.append(values)
    if len(rows) < MIN_WINDOWS or counts[..., 1].sum() == 0:
        return None
    pooled = counts.sum(axis=0, keepdims=True)  # a regime with no road area takes every window's shares
    counts = np.where(counts[..., 1:].sum(axis=1, keepdims=True) > 0, counts, pooled)
    share = counts[..., 0] / np.maximum(counts[..., 1], 1)
    rows = np.asarray(rows, np.float32)
    rows[:, 5] /= max(float(rows[:, 5].mean()), 1e-9)  # relative to the mean window
    return MapStats(rows, share.astype(np.float32), source)


def fit_path_maps(path: str | os.PathLike, fmt: str, split: str) -> MapStats | None:
    """The map statistics of fit-chain's input of format `fmt` (as synthtraj.datasets.detect names it): a
    KITTI folder's split (its maps/ next to kitti_dataset.json); None for inputs without maps (track tables,
    AV2: the generator then draws the paper's maps)."""
    from synthtraj.sources import kitti

    if fmt != "kitti":
        return None
    if not all(kitti.map_path(path, d).is_file() for d in kitti.SPLITS[split]):
        return None  # a KITTI folder without its maps: the tracks alone
    return fit_kitti(path, split)


def fit_kitti(root: str | os.PathLike, split: str, val_drives: tuple[int, ...] = ()) -> MapStats | None:
    """MapStats of a KITTI split's windows (clean protocol: every real past, its map rotated)."""
    from synthtraj.sources import kitti

    windows = kitti.iter_windows(root, split, "clean", with_maps=True, val_drives=val_drives)
    return fit_maps(windows, f"KITTI {split} maps")

