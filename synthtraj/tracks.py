"""Adapter for a generic track table (CSV or Parquet, one row per observation) and its optional label maps.

Columns (aliases in brackets, for common exports): `scene` [scenario_id] (optional: the file's stem),
`track_id`, `t` seconds or `timestep` [frame] counted at `--hz`, `x` [position_x] and `y` [position_y] in
metres, and an optional `class` [object_type]. Rows of one (scene, track_id) must have strictly increasing
times in file order; tracks keep the order of their first row. A step longer than `max_gap` seconds (default
1.5 x the track's median step) splits a track into pieces `ID`, `ID#1`, ...; pieces off the 10 Hz grid are
resampled to 10 Hz by linear interpolation (pieces already on it are kept as read).

Maps (optional, for `convert`): `maps/<scene>.png` beside the table, an 8-bit single-channel label image, and
`maps/<scene>.json`: {"origin": [x, y] metres, "resolution": metres per pixel, "shape": [rows, cols],
"labels": {"<png value>": "road" | "sidewalk" | "background", ...}}. World point (x, y) falls at pixel
(row (y - origin_y) / resolution, column (x - origin_x) / resolution). Without "labels", 1 is road, 2 is
sidewalk and every other value background (the KITTI maps' convention).
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from synthtraj.errors import DataError
from synthtraj.geometry import FPS, MAP_RES, MAP_SIZE, rotation
from synthtraj.kitti import Track

ALIASES = {  # canonical column -> accepted names, first match wins
    "scene": ("scene", "scenario_id"),
    "track_id": ("track_id",),
    "t": ("t",),
    "timestep": ("timestep", "frame"),
    "x": ("x", "position_x"),
    "y": ("y", "position_y"),
    "class": ("class", "object_type"),
}
LABELS = {"background": 0, "road": 1, "sidewalk": 2}
DEFAULT_LABELS = {1: "road", 2: "sidewalk"}
SUFFIXES = (".csv", ".parquet")
GRID_TOL = 1e-3  # a time within 0.1 ms of a 10 Hz tick is on the grid


def read_columns(path: Path) -> dict[str, np.ndarray]:
    """Raw columns of a CSV or Parquet file, {name: (R,) array} (strings for CSV). DataError if unreadable."""
    if path.suffix == ".parquet":
        try:
            import pyarrow.parquet as pq
        except ImportError:
            raise DataError(
                f"{path}: reading Parquet needs pyarrow: pip install 'synthtraj[parquet]'"
            ) from None
        try:
            table = pq.read_table(path)
        except (OSError, ValueError) as e:
            raise DataError(f"{path}: cannot read as Parquet ({e})") from None
        return {name: table.column(name).to_numpy(zero_copy_only=False) for name in table.column_names}
    try:
        with open(path, newline="", encoding="utf-8") as f:
            rows = list(csv.reader(f))
    except (OSError, UnicodeDecodeError) as e:
        raise DataError(f"{path}: cannot read ({getattr(e, 'strerror', None) or e})") from None
    if not rows:
        raise DataError(f"{path}: empty file (expected a header row)")
    header = [h.strip() for h in rows[0]]
    body = rows[1:]
    bad = next((i for i, r in enumerate(body) if len(r) != len(header)), None)
    if bad is not None:
        raise DataError(f"{path}: row {bad + 1} has {len(body[bad])} fields, the header {len(header)}")
    cols = list(zip(*body)) if body else [()] * len(header)
    return {h: np.array(c, dtype=str) for h, c in zip(header, cols)}


def resolve(path: Path, raw: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Canonical columns of a raw table (aliases applied); DataError on an ambiguous or missing column."""
    out = {}
    for name, names in ALIASES.items():
        found = [n for n in names if n in raw]
        if len(found) > 1:
            raise DataError(f"{path}: columns {' and '.join(found)} both give {name}; keep one")
        if found:
            out[name] = raw[found[0]]
    if "t" in out and "timestep" in out:
        raise DataError(
            f"{path}: mixed units: both t (seconds) and {_name(raw, 'timestep')} (ticks) given; keep one"
        )
    missing = [n for n in ("track_id", "x", "y") if n not in out]
    if "t" not in out and "timestep" not in out:
        missing.append("t (or timestep)")
    if missing:
        raise DataError(f"{path}: missing column {', '.join(missing)} (see README 'Your own data')")
    return out


def _name(raw: dict, canonical: str) -> str:
    return next(n for n in ALIASES[canonical] if n in raw)


def _floats(path: Path, raw_name: str, col: np.ndarray) -> np.ndarray:
    """(R,) float64 of a column; DataError naming the first row that is not a finite number."""
    try:
        v = np.asarray(col, dtype=np.float64)
    except (ValueError, TypeError):
        for i, s in enumerate(col):
            try:
                float(s)
            except (ValueError, TypeError):
                raise DataError(
                    f"{path}: row {i + 1}, column {raw_name}: {str(s)!r} is not a number"
                ) from None
        raise
    bad = np.flatnonzero(~np.isfinite(v))
    if len(bad):
        raise DataError(f"{path}: row {bad[0] + 1}, column {raw_name}: NaN or inf")
    return v


@dataclass(frozen=True)
class TableConfig:
    """How a table's times are read: hz for a timestep column; max_gap seconds (None: 1.5 x the track's
    median step)."""

    hz: float | None = None
    max_gap: float | None = None


def table_tracks(
    path: Path,
    raw: dict[str, np.ndarray],
    config: TableConfig = TableConfig(),
    default_scene: str | None = None,
) -> list[Track]:
    """Tracks of one table, 10 Hz, in order of their first row; DataError naming the file, column and row."""
    cols = resolve(path, raw)
    if "timestep" in cols:
        if config.hz is None:
            raise DataError(
                f"{path}: column {_name(raw, 'timestep')} counts ticks; give --hz (ticks per second)"
            )
        t = _floats(path, _name(raw, "timestep"), cols["timestep"]) / config.hz
    else:
        if config.hz is not None:
            raise DataError(f"{path}: mixed units: --hz {config.hz:g} given but column t is in seconds")
        t = _floats(path, "t", cols["t"])
    xy = np.stack([_floats(path, _name(raw, "x"), cols["x"]), _floats(path, _name(raw, "y"), cols["y"])], 1)
    n = len(t)
    if n == 0:
        raise DataError(f"{path}: no rows")
    scene = cols["scene"].astype(str) if "scene" in cols else np.full(n, default_scene or path.stem)
    track = cols["track_id"].astype(str)
    cls = cols["class"].astype(str) if "class" in cols else np.full(n, "")
    keys = np.char.add(np.char.add(scene, "\x1f"), track)
    _, first, inv = np.unique(keys, return_index=True, return_inverse=True)
    rank = np.empty(len(first), np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(len(first))
    tid = rank[inv.ravel()]  # track number in order of first appearance
    order = np.lexsort((np.arange(n), tid))  # rows by track, file order within a track
    same = tid[order][1:] == tid[order][:-1]
    dt = np.diff(t[order])
    bad = np.flatnonzero(same & (dt <= 0))
    if len(bad):
        row = order[bad[0] + 1]
        what = "duplicated" if dt[bad[0]] == 0 else "non-monotonic"
        raise DataError(
            f"{path}: row {row + 1}: {what} (track, t): track {track[row]!r} of scene "
            f"{scene[row]!r} at t = {t[row]:g} s follows t = {t[order[bad[0]]]:g} s"
        )
    starts = np.flatnonzero(np.concatenate([[True], ~same]))
    ends = np.append(starts[1:], n)
    out = []
    for a, b in zip(starts, ends):
        rows = order[a:b]
        tt, pts = t[rows], xy[rows]
        steps = np.diff(tt)
        max_gap = config.max_gap or (1.5 * float(np.median(steps)) if len(steps) else 1.5 / FPS)
        cut = np.flatnonzero(steps > max_gap) + 1
        for k, (ta, pa) in enumerate(zip(np.split(tt, cut), np.split(pts, cut))):
            res = resample(ta, pa)
            if len(res):
                name = str(track[rows[0]]) if k == 0 else f"{track[rows[0]]}#{k}"
                out.append(Track(str(scene[rows[0]]), name, str(cls[rows[0]]), res))
    return out


def resample(t: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(T,) seconds, (T, 2) metres -> (T', 2) at 10 Hz on the ticks t0..tN; unchanged if already on them."""
    k = t * FPS
    tick = np.rint(k)
    if np.all(np.abs(k - tick) < GRID_TOL) and np.all(np.diff(tick) == 1):
        return np.ascontiguousarray(xy, dtype=np.float64)
    grid = np.arange(np.ceil(k[0] - GRID_TOL), np.floor(k[-1] + GRID_TOL) + 1)
    return np.stack([np.interp(grid, k, xy[:, 0]), np.interp(grid, k, xy[:, 1])], axis=1)


def table_files(path: Path) -> list[Path]:
    """The table itself, or the *.csv / *.parquet files of a folder (sorted); DataError when none."""
    if path.is_file():
        if path.suffix not in SUFFIXES:
            raise DataError(f"{path}: a track table must end in .csv or .parquet")
        return [path]
    if not path.is_dir():
        raise DataError(f"{path}: no such file or folder")
    files = sorted(p for p in path.iterdir() if p.suffix in SUFFIXES and p.is_file())
    if not files:
        raise DataError(f"{path}: no *.csv or *.parquet track table in this folder")
    return files


def load_tracks(
    path: str | Path, config: TableConfig = TableConfig()
) -> tuple[list[Track], list[Path], bool]:
    """Every track of a table or a folder of tables (files in name order) -> (tracks, files, has_class)."""
    files = table_files(Path(path))
    tracks, time_cols, has_class = [], {}, []
    for f in files:
        raw = read_columns(f)
        cols = resolve(f, raw)
        time_cols[f] = "t" if "t" in cols else "timestep"
        has_class.append("class" in cols)
        tracks += table_tracks(f, raw, config)
    if len(set(time_cols.values())) > 1:
        odd = next(f for f, c in time_cols.items() if c != time_cols[files[0]])
        raise DataError(
            f"{odd}: mixed units: times in {time_cols[odd]} here but in {time_cols[files[0]]} in "
            f"{files[0].name}"
        )
    return tracks, files, all(has_class)


# ------------------------------------------------------------------------------------------------- maps
@dataclass(frozen=True)
class WorldMap:
    """A label map in a world frame: labels 0/1/2; world (x, y) at pixel ((y - oy) / res, (x - ox) / res)."""

    labels: np.ndarray  # (H, W) uint8, 0 background, 1 road, 2 sidewalk
    origin: tuple[float, float]  # metres, world position of pixel (0, 0)
    resolution: float  # metres per pixel

    def crop(self, centre: np.ndarray, angle: float) -> np.ndarray:
        """(360, 360) uint8 canonical crop around `centre` (2,) metres rotated by `angle` radians; nearest
        neighbour, border 0 (the same pixels as geometry.crop_map for origin (0, 0) and 0.5 m/px)."""
        r = rotation(angle)
        t = MAP_SIZE / 2 - (1.0 / MAP_RES) * (r @ (np.asarray(centre, np.float64) - np.asarray(self.origin)))
        m = np.hstack([(self.resolution / MAP_RES) * r, t[:, None]])
        return cv2.warpAffine(
            self.labels,
            m,
            (MAP_SIZE, MAP_SIZE),
            flags=cv2.INTER_NEAREST,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        )


def map_files(maps_dir: Path, scene: str) -> tuple[Path, Path]:
    return maps_dir / f"{scene}.png", maps_dir / f"{scene}.json"


def load_map(maps_dir: Path, scene: str) -> WorldMap:
    """The label map of a scene from maps/<scene>.png and its sidecar; DataError naming the file."""
    png, side = map_files(maps_dir, scene)
    for p in (png, side):
        if not p.is_file():
            raise DataError(f"{p}: map of scene {scene!r} missing (or pass --no-map)")
    try:
        meta = json.loads(side.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DataError(f"{side}: unreadable sidecar ({e})") from None
    try:
        origin = tuple(float(v) for v in meta["origin"])
        res = float(meta["resolution"])
        shape = tuple(int(v) for v in meta["shape"])
        labels = {int(k): str(v) for k, v in meta.get("labels", DEFAULT_LABELS).items()}
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise DataError(
            f"{side}: needs origin [x, y], resolution and shape [rows, cols] ({type(e).__name__}: {e})"
        ) from None
    if (
        len(origin) != 2
        or not np.isfinite(origin).all()
        or not (np.isfinite(res) and res > 0)
        or len(shape) != 2
    ):
        raise DataError(f"{side}: origin must be 2 finite numbers, resolution > 0, shape [rows, cols]")
    unknown = sorted({v for v in labels.values() if v not in LABELS})
    if unknown:
        raise DataError(f"{side}: labels must map to road, sidewalk or background, got {', '.join(unknown)}")
    img = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim != 2 or img.dtype != np.uint8:
        raise DataError(f"{png}: unreadable map (expected an 8-bit single-channel label PNG)")
    if img.shape != shape:
        raise DataError(
            f"{png}: map is {img.shape[0]} x {img.shape[1]} px, its sidecar {side.name} says "
            f"{shape[0]} x {shape[1]}"
        )
    if "labels" in meta:
        extra = np.setdiff1d(np.unique(img), [0, *labels])
        if len(extra):
            r, c = np.argwhere(img == extra[0])[0]
            raise DataError(
                f"{png}: value {extra[0]} at row {r}, column {c} is not in the labels of {side.name}"
            )
    lut = np.zeros(256, np.uint8)
    for value, name in labels.items():
        if 0 <= value < 256:
            lut[value] = LABELS[name]
    return WorldMap(lut[img], origin, res)
