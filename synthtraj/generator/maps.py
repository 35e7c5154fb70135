"""Procedural semantic maps: roads as thick strokes around trajectories, sidewalks, LiDAR-like noise.

A map is planned as strokes (polylines in pixels grouped by thickness and label) and then drawn with a few
`cv2.polylines` calls: sidewalks first (label 2, road width + 2 x sidewalk width), roads on top (label 1).
A road's sidewalk width changes from one stretch to the next (0..sidewalk_max), which gives irregular
borders. LiDAR-like noise (`apply_holes`) turns road and sidewalk pixels to background as KITTI's LiDAR maps
lose them: single pixels, most on the sidewalks that border the drivable area, and 1, 2 and 4 m cells, a
little more far from the centre. Fitted maps (synthtraj.generator.mapfit) cut a drawn map to a real map's
reach around the path (`reach_mask`) and place the holes by distance from the path (`hole_profile`,
`spare_holes`).

Pixel convention (docs/design.md): canonical point (x, y) metres falls at row 180 + 2y, column 180 + 2x; a cv2
point is (column, row). Labels: 0 background, 1 road, 2 sidewalk.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import cv2
import numpy as np

from synthtraj.errors import SynthtrajError
from synthtraj.generator.mapfit import HOLE_BANDS
from synthtraj.geometry import MAP_RES, MAP_SIZE

BACKGROUND, ROAD, SIDEWALK = 0, 1, 2
SHIFT = 2  # cv2 fractional bits: points are drawn with 1/4 pixel precision
HALF = MAP_SIZE * MAP_RES / 2  # 90 m: half the map side
SIDEWALK_LEVELS = 4  # sidewalk widths 0, 1/3, 2/3, 1 x sidewalk_max
SPACING = 4.0  # metres between the points of a planned road


@dataclass
class MapPlan:
    """Strokes of one map: {(label, thickness px): [int32 (n, k, 2) arrays of n polylines in 1/4 px]}, drawn
    with sidewalks before roads."""

    strokes: dict[tuple[int, int], list[np.ndarray]] = field(default_factory=dict)


def to_pixels(points: np.ndarray) -> np.ndarray:
    """Canonical metres (k, 2) -> int32 cv2 points (k, 2) in 1/2**SHIFT pixel units (column, row)."""
    return np.rint((points / MAP_RES + MAP_SIZE / 2) * (1 << SHIFT)).astype(np.int32)


def resample(polys: list[np.ndarray], spacing: float = SPACING, centre: np.ndarray | None = None,
             radius: float = 135.0) -> tuple[np.ndarray, np.ndarray]:
    """Resample polylines (k_i, 2) to points `spacing` metres apart along each (plus its last point); see
    `resample_rows`. Returns (R, K, 2) padded with each road's last point, and the counts (R,)."""
    size = max(len(p) for p in polys)
    rows = np.stack([np.concatenate([p, np.repeat(p[-1:], size - len(p), axis=0)]) for p in polys])
    centres = (None if centre is None
               else np.broadcast_to(np.asarray(centre, dtype=np.float64), (len(polys), 2)))
    return resample_rows(rows, centres, spacing, radius)


def resample_rows(pts: np.ndarray, centre: np.ndarray | None = None, spacing: float = SPACING,
                  radius: float = 135.0) -> tuple[np.ndarray, np.ndarray]:
    """Resample polylines, one per row of pts (R, L, 2) metres (rows padded by repeating their last point),
    to points `spacing` metres apart along each (plus its last point), all rows at once. With `centre`
    (R, 2), each row keeps only the stretch between its first and last point within `radius` metres of its
    centre, plus one point beyond each end (the map's half diagonal is 127 m). Every row's result depends
    only on that row. Returns (R, K, 2) padded with each row's last point, and the counts (R,)."""
    r, n = pts.shape[:2]
    if r == 0:
        return np.zeros((0, 1, 2)), np.zeros(0, np.int64)
    d = np.diff(pts, axis=1)
    seg = np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2)  # (R, L-1)
    arc = np.zeros((r, n))
    np.cumsum(seg, axis=1, out=arc[:, 1:])
    if centre is not None:
        near = (pts[..., 0] - centre[:, None, 0]) ** 2 + (pts[..., 1] - centre[:, None, 1]) ** 2 < radius**2
        near[:, 1:] |= near[:, :-1].copy()  # keep one point beyond each end of a near stretch
        near[:, :-1] |= near[:, 1:].copy()
        any_near = near.any(axis=1)
        first = np.where(any_near, np.argmax(near, axis=1), n - 1)  # knots where the kept stretch starts/ends
        last = np.where(any_near, n - 1 - np.argmax(near[:, ::-1], axis=1), n - 1)
    else:
        first, last = np.zeros(r, np.int64), np.full(r, n - 1)
    rows = np.arange(r)
    start, stop = arc[rows, first], arc[rows, last]
    counts = np.floor((stop - start) / spacing).astype(np.int64) + 2  # includes the last point
    # positions start + spacing * k, k < counts - 1, fall in segment j where arc[j] <= position < arc[j + 1]:
    # count them per segment from the arc lengths and spread the segment ids with one repeat (no search);
    # a last column per row holds its last point. Only the counts (R,) points are computed, then padded
    kmax = int(counts.max())
    regular = counts - 1
    before = np.ceil((arc - start[:, None]) / spacing).astype(np.int64)
    before = np.clip(before, 0, regular[:, None])  # (R, L)
    per = np.empty((r, n), np.int64)
    np.subtract(before[:, 1:], before[:, :-1], out=per[:, :-1])
    per[:, -2] = regular - before[:, -2]  # anything left goes to the last segment
    per[:, -1] = 1
    knot_tab = np.arange(r * n).reshape(r, n)
    knot_tab[:, -1] = rows * n + last
    len_tab = np.zeros((r, n))
    len_tab[:, :-1] = seg
    g = np.repeat(np.arange(r * n), per.ravel())  # (sum of counts,) table entry of every output point
    knot = knot_tab.ravel()[g]
    length = len_tab.ravel()[g]
    k = np.arange(len(g)) - np.repeat(np.cumsum(counts) - counts, counts)  # index of each point in its row
    at = np.repeat(start, counts) + spacing * k
    t = (at - arc.ravel()[knot]) / np.where(length > 0, length, 1.0)
    t[length == 0] = 0.0
    nxt = np.minimum(knot + 1, r * n - 1)
    z = np.ascontiguousarray(pts, dtype=np.float64).reshape(-1, 2).view(np.complex128)[:, 0]  # x + iy
    p = z[knot]
    out = np.empty((r, kmax), np.complex128)
    out[:] = z[rows * n + last][:, None]  # padding: each row's last point
    out[np.arange(kmax)[None, :] < counts[:, None]] = p + t * (z[nxt] - p)
    return out.view(np.float64).reshape(r, kmax, 2), counts


def plan_roads(roads: np.ndarray, counts: np.ndarray, widths: np.ndarray, sidewalk_max: float,
               piece: float, rng: np.random.Generator) -> MapPlan:
    """Plan roads (R, K, 2) canonical metres, SPACING apart, padded after counts (R,), widths (R,) metres,
    and their sidewalks (see `plan_maps`; one map, sidewalk levels drawn from rng)."""
    n_pieces = -(-(roads.shape[1] - 1) // max(round(piece / SPACING), 1))
    levels = rng.integers(0, SIDEWALK_LEVELS, (len(roads), max(n_pieces, 1)))
    return plan_maps(roads, counts, widths, np.zeros(len(roads), np.int64), levels, 1, sidewalk_max, piece)[0]


def plan_maps(roads: np.ndarray, counts: np.ndarray, widths: np.ndarray, owner: np.ndarray,
              levels: np.ndarray, n_maps: int, sidewalk_max: float | np.ndarray,
              piece: float) -> list[MapPlan]:
    """Plan the roads of several maps at once: roads (R, K, 2) canonical metres, SPACING apart, padded after
    counts (R,); widths (R,) metres; owner (R,) the map of each road (0..n_maps-1); levels (R, P) sidewalk
    levels 0..SIDEWALK_LEVELS-1 of each road's stretches (stretch p uses column p mod P); sidewalk_max metres,
    one for every map or one per map (n_maps,).

    Sidewalk width is constant on stretches of `piece` metres and takes one of SIDEWALK_LEVELS values in
    0..sidewalk_max on each stretch (irregular borders); stretches share end points, so there are no gaps.
    Only a road's own points reach its strokes (padding repeats its last point), so a map's plan does not
    depend on the other maps planned with it."""
    plans = [MapPlan() for _ in range(n_maps)]
    if len(roads) == 0:
        return plans
    px = to_pixels(roads)  # (R, K, 2)
    road_px = np.maximum(np.rint(np.asarray(widths, dtype=np.float64) / MAP_RES).astype(np.int64), 1)
    _group(plans, ROAD, owner, road_px, px)
    side_max = np.broadcast_to(np.asarray(sidewalk_max, np.float64), (n_maps,))
    if not (side_max > 0).any():
        return plans
    k = roads.shape[1]
    step = max(round(piece / SPACING), 1)  # segments per stretch
    n_pieces = -(-(k - 1) // step)
    first = np.arange(n_pieces) * step  # (P,)
    idx = np.minimum(first[:, None] + np.arange(step + 1)[None, :], k - 1)  # (P, step+1)
    seen = np.zeros((len(roads), k + 1), np.int32)  # points in the map up to each one
    near = np.abs(roads) < HALF + 10.0
    np.cumsum(near[..., 0] & near[..., 1], axis=1, out=seen[:, 1:])
    inside = seen[:, idx[:, -1] + 1] > seen[:, first]  # (R, P): a point of the stretch in the map
    level = levels[:, np.arange(n_pieces) % levels.shape[1]]
    keep = (level > 0) & inside & (first[None, :] < counts[:, None] - 1)
    rr, pp = np.nonzero(keep)
    step_px = side_max[owner[rr]] / MAP_RES / (SIDEWALK_LEVELS - 1)
    thick = road_px[rr] + 2 * np.rint(level[rr, pp] * step_px).astype(np.int64)
    _group(plans, SIDEWALK, owner[rr], thick, px[rr[:, None], idx[pp]])
    return plans


def group_rows(owner: np.ndarray, thick: np.ndarray) -> tuple[np.ndarray, list[tuple[int, int, slice]]]:
    """Rows (R,) grouped by (owner, thickness): the stable order that sorts them, and (owner, thickness,
    slice of that order) per group. One sort (a radix sort for 16-bit keys), not one mask per group."""
    if len(owner) == 0:
        return np.zeros(0, np.int64), []
    span = int(thick.max()) + 1
    key = owner * span + thick
    if int(key.max()) < 1 << 16:
        key = key.astype(np.uint16)  # a stable sort of 16-bit keys is a radix sort
    order = np.argsort(key, kind="stable")
    key = key[order]
    starts = np.flatnonzero(np.concatenate([[True], key[1:] != key[:-1]]))
    bounds = [*starts.tolist(), len(order)]
    o, t = np.divmod(key[starts].astype(np.int64), span)
    return order, list(zip(o.tolist(), t.tolist(), map(slice, bounds[:-1], bounds[1:])))


def _group(plans: list[MapPlan], label: int, owner: np.ndarray, thick: np.ndarray, polys: np.ndarray) -> None:
    """Add polylines (n, k, 2) to their maps' plans, one stroke array per (map, thickness)."""
    order, groups = group_rows(owner, thick)
    polys = polys[order]
    for o, t, rows in groups:
        plans[o].strokes[(label, t)] = [polys[rows]]


def draw(plan: MapPlan) -> np.ndarray:
    """Rasterise a plan: (360, 360) uint8 labels. Sidewalks first, then roads on top."""
    canvas = np.zeros((MAP_SIZE, MAP_SIZE), dtype=np.uint8)
    for label in (SIDEWALK, ROAD):
        for (lab, thickness), arrays in plan.strokes.items():
            if lab == label:
                for polys in arrays:
                    cv2.polylines(canvas, polys, False, label, thickness, cv2.LINE_8, SHIFT)
    return canvas


@dataclass(frozen=True)
class Holes:
    """Drop probabilities of the LiDAR-like noise, fitted to the hole shares and sizes of KITTI's maps
    (data/README.md). Cells grow more likely with the distance d from the centre: x (1 + growth (d / 180 m -
    0.5)), so they are the given value at 90 m."""

    sidewalk: float = 0.3  # a sidewalk pixel: the border of the drivable area (ragged borders)
    road: float = 0.01  # a road pixel
    cell2: float = 0.08  # a 2 px (1 m) cell
    cell4: float = 0.07  # a 4 px (2 m) cell
    cell8: float = 0.11  # an 8 px (4 m) cell
    growth: float = 1.0  # relative growth of the cells' probability per 180 m from the centre

    def __post_init__(self) -> None:
        probs = (self.sidewalk, self.road, self.cell2, self.cell4, self.cell8)
        if not all(0 <= p <= 1 for p in probs) or self.growth < 0:
            raise SynthtrajError("hole probabilities must be in 0..1 and growth >= 0")


TEXTURE = 1024  # px: side of the run's random texture that the pixel holes are cut from
CELL_MASKS = 128  # cell-hole masks drawn once per run; a map takes a window of one
CELL_MARGIN = 16  # px a cell mask is larger than the map: 17 x 17 windows of each (the radial growth moves
# by at most 4 m)


@functools.lru_cache(maxsize=2)
def noise_texture(seed: int, holes: Holes) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What the noise of run `seed` draws from, once per process: a pixel-hole texture (TEXTURE, TEXTURE)
    uint8 (a map uses a window at its own offset; see `pixel_keep`), CELL_MASKS cell masks (M, 376, 376)
    uint8 (`cell_masks`; a map uses a 360 px window) and a texture of random bytes (TEXTURE, TEXTURE) that
    fitted maps thin their holes with (`hole_spare`; drawn last, so the others are as without it)."""
    rng = np.random.default_rng([seed, 0x4015E])
    pixels = pixel_keep(rng.integers(0, 256, (TEXTURE, TEXTURE), dtype=np.uint8), holes)
    masks = cell_masks(rng, holes, CELL_MASKS, MAP_SIZE + CELL_MARGIN)
    return pixels, masks, rng.integers(0, 256, (TEXTURE, TEXTURE), dtype=np.uint8)


def pixel_keep(u: np.ndarray, holes: Holes) -> np.ndarray:
    """Random bytes u (...) -> uint8 masks to AND with a map: bit 0 (road, label 1) clear with probability
    holes.road, bit 1 (sidewalk, label 2) clear with probability holes.sidewalk; the other bits set."""
    road = (u >= round(holes.road * 256)).view(np.uint8)
    side = (u >= round(holes.sidewalk * 256)).view(np.uint8) << 1
    return np.uint8(0xFC) | road | side


def cell_masks(rng: np.random.Generator, holes: Holes, count: int, side: int = MAP_SIZE) -> np.ndarray:
    """(count, side, side) uint8 masks of cell holes (side a multiple of 8 px), centred on the map's centre:
    0 = a hole, 255 = kept. The three cell sizes are combined on the 2 px grid, then widened once."""
    fine = side // 2
    keep = np.ones((count, fine, fine), bool)
    for p, size in ((holes.cell2, 2), (holes.cell4, 4), (holes.cell8, 8)):
        c = (np.arange(side // size) + 0.5) * size * MAP_RES - side * MAP_RES / 2  # cell centres, metres
        d = np.hypot(c[None, :], c[:, None]) / (2 * HALF)
        prob = np.clip(p * (1 + holes.growth * (d - 0.5)), 0, 1)
        k, f = rng.random((count, *prob.shape)) >= prob, size // 2  # kept cells; 2 px cells per cell side
        keep &= np.repeat(np.repeat(k, f, axis=1), f, axis=2) if f > 1 else k
    out = np.empty((count, side, side), np.uint8)
    out.reshape(count, fine, 2, fine, 2)[:] = (keep.view(np.uint8) * np.uint8(255))[:, :, None, :, None]
    return out


def apply_holes(canvas: np.ndarray, pixels: np.ndarray, cells: np.ndarray) -> None:
    """Turn road and sidewalk pixels of canvas (360, 360) to background in place, as LiDAR maps lose them:
    single pixels, most on the sidewalks that border the drivable area (pixels (360, 360) uint8, see
    `pixel_keep`), and the cell holes of `cells` (360, 360) uint8 (0 = hole, 255 = kept): two ANDs."""
    np.bitwise_and(canvas, pixels, out=canvas)
    np.bitwise_and(canvas, cells, out=canvas)


def hole_profile(holes: Holes, shares: np.ndarray, headroom: float = 1.0) -> tuple[Holes, np.ndarray]:
    """Holes placed by distance from the vehicle's path as the real maps have them (mapfit.MapStats.holes: the
    hole share per regime and mapfit.HOLE_BANDS band, (R, B)). The road-pixel and cell probabilities are
    scaled by one factor so that a road pixel is a hole with the largest share (no radial growth: the distance
    from the path replaces it); a lookup (R, HOLE_LUT) uint8 per regime and 1/4 m of that distance keeps a
    hole where a random byte is below it (the band's share / the largest). `headroom` >= 1 raises the
    largest share by that factor (capped at 0.9), so that a map with more holes than the mean
    (`spare_holes`' scale) can have them.
    Returns the scaled Holes and the lookup."""
    top = float(np.clip(shares.max() * headroom, 1e-6, 0.9))
    probs = np.array([holes.road, holes.cell2, holes.cell4, holes.cell8])
    lo, hi = 0.0, 1.0 / max(probs.max(), 1e-9)
    for _ in range(40):  # bisection: 1 - prod(1 - k p) = top, increasing in k
        k = (lo + hi) / 2
        lo, hi = (k, hi) if 1 - np.prod(1 - k * probs) < top else (lo, k)
    p = np.minimum(lo * probs, 1.0)
    scaled = Holes(holes.sidewalk, *map(float, p), 0.0)
    band = np.searchsorted(np.asarray(HOLE_BANDS), np.arange(HOLE_LUT) / 4.0, side="right") - 1
    return scaled, np.rint(255 * np.minimum(shares[:, band] / top, 1.0)).astype(np.uint8)


HOLE_BLOCK = 8  # px (4 m): fitted maps keep or drop the holes of a block together (real holes come in clumps)
HOLE_LUT = 4 * int(HOLE_BANDS[-1]) + 1  # entries of hole_profile's lookup: 1/4 m steps up to the last band


def spare_holes(pixels: np.ndarray, cells: np.ndarray, spare: np.ndarray, lut: np.ndarray,
                dist: np.ndarray, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """The pixel and cell masks (360, 360) uint8 of `apply_holes` with the holes that `hole_profile`'s lookup
    `lut` drops, by each pixel's distance `dist` (360, 360) metres from the path, turned back to kept: a hole
    stays where the random byte `spare` (360, 360) uint8 is below lut[distance] x `scale` (this map's hole
    share relative to the mean map's); `dist` may be mapfit's coarse grid, repeated to the pixels."""
    idx = _to_map(np.minimum(dist * 4, len(lut) - 1).astype(np.uint8))
    # one byte per block: holes in clumps
    spare = _to_map(np.ascontiguousarray(spare[::HOLE_BLOCK, ::HOLE_BLOCK]))
    table = np.minimum(np.rint(lut * scale), 255).astype(np.uint8) if scale != 1.0 else lut
    spared = (spare >= table[idx]).view(np.uint8) * np.uint8(255)
    return pixels | (spared & np.uint8(3)), cells | spared


def _to_map(grid: np.ndarray) -> np.ndarray:
    """A uint8 grid (k, k) repeated to the map's pixels (360, 360) (nearest neighbour);
    a map-sized one as it is."""
    if grid.shape[0] == MAP_SIZE:
        return grid
    return cv2.resize(grid, (MAP_SIZE, MAP_SIZE), interpolation=cv2.INTER_NEAREST)


def reach_mask(canvas: np.ndarray, dist: np.ndarray, arc: np.ndarray, reach: np.ndarray,
               paths: list[np.ndarray], radius: float) -> None:
    """Show only what a real map of the vehicle's surroundings shows (mapfit), in place: road and sidewalk
    pixels of canvas (360, 360) stay within reach[3] metres of the path line (`dist`) and between reach[1]
    metres behind and reach[2] ahead along it (`arc`; both (360, 360) or mapfit's coarse grids), and within
    `radius` metres of the trajectories `paths` (each (k, 2) canonical metres: the past and every future stay
    on their road)."""
    keep = _to_map(((dist <= reach[3]) & (arc >= -reach[1]) & (arc <= reach[2])).view(np.uint8))
    px = max(round(2 * radius / MAP_RES), 1)
    pts = [to_pixels(np.asarray(p, np.float64)) for p in paths]
    cv2.polylines(keep, pts, False, 1, px, cv2.LINE_8, SHIFT)
    np.multiply(canvas, keep, out=canvas)


def lidar_noise(canvas: np.ndarray, rng: np.random.Generator, holes: Holes | None = None) -> None:
    """LiDAR-like holes (`apply_holes`) in canvas (360, 360) in place, with draws from rng."""
    holes = holes or Holes()
    pixels = pixel_keep(rng.integers(0, 256, (MAP_SIZE, MAP_SIZE), dtype=np.uint8), holes)
    apply_holes(canvas, pixels, cell_masks(rng, holes, 1)[0])
