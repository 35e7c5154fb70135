"""Adapter for a generic track table (CSV or Parquet, one row per observation) and its optional label maps.

Columns (aliases in brackets, for common exports): `scene` [scenario_id] (optional: the file's stem),
`track_id`, `t` seconds (`--time-unit` ms/us/ns; a Parquet timestamp or duration column in its own unit) or
`timestep` [frame] counted at `--hz`, `x` [position_x] and `y` [position_y] in metres (`--xy-unit` cm/mm),
and an optional `class` [object_type]. Rows of one (scene, track_id) must have strictly increasing times in
file order; tracks keep the order of their first row. A step longer than `max_gap` seconds (default 1.5 x the
track's median step, at most MAX_STEP) splits a track into pieces `ID`, `ID#1`, ...; pieces off the 10 Hz grid
are resampled to 10 Hz by linear interpolation (pieces already on it are kept as read).

Values that are no vehicle motion are refused naming the file, column, row and likely cause: NaN or inf, a
median time step outside MIN_STEP..MAX_STEP (a unit), |x| or |y| beyond MAX_COORD, a step faster than
MAX_SPEED, more than MAX_POINTS resampled points (counted before they are allocated).

Maps (optional, for `convert`): `maps/<scene>.png` beside the table, an 8-bit single-channel label image, and
`maps/<scene>.json`: {"origin": [x, y] metres, "resolution": metres per pixel, "shape": [rows, cols],
"labels": {"<png value>": "road" | "sidewalk" | "background", ...}}. World point (x, y) falls at pixel
(row (y - origin_y) / resolution, column (x - origin_x) / resolution). Without "labels", 1 is road, 2 is
sidewalk and every other value background (the KITTI maps' convention).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from synthtraj.errors import DataError
from synthtraj.geometry import FPS, MAP_RES, MAP_SIZE, rotation
from synthtraj.safety import loads_json
from synthtraj.sources.kitti import Track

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
TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}  # --time-unit: seconds per unit
XY_UNITS = {"m": 1.0, "cm": 100.0, "mm": 1000.0}  # --xy-unit: units per metre (divided by: exact)
MAX_COORD = 1e5  # m: |x| or |y| beyond 100 km of the frame's origin is no city's
MAX_SPEED = 100.0  # m/s between two rows of a track (360 km/h); KITTI's fastest step is 54 m/s
MIN_STEP, MAX_STEP = 1e-3, 2.0  # s: a table's median time step (1000 Hz .. 0.5 Hz); the longest interpolated
MAX_POINTS = 10**8  # 10 Hz points resampled from one table (1.6 GB of float64 x, y), counted first
CSV_FIELD_MAX = 1 << 17  # characters: the csv module's field limit (128 KiB)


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
            reader = csv.reader(f)
            try:
                rows = list(reader)
            except csv.Error as e:
                raise DataError(
                    f"{path}: line {reader.line_num}: unreadable CSV ({e}; a field may hold at most "
                    f"{CSV_FIELD_MAX} characters): not a track table?"
                ) from None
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
    """How a table's values are read: hz for a timestep column; max_gap seconds (None: 1.5 x the track's
    median step, at most MAX_STEP); time_unit of a numeric t column and xy_unit of x, y (TIME_UNITS,
    XY_UNITS); av2: the values are an AV2 scenario's (10 Hz ticks, metres), so no unit option applies."""

    hz: float | None = None
    max_gap: float | None = None
    time_unit: str = "s"
    xy_unit: str = "m"
    av2: bool = False

    def validate(self) -> None:
        if self.time_unit not in TIME_UNITS:
            raise DataError(f"--time-unit must be one of {', '.join(TIME_UNITS)}, got {self.time_unit!r}")
        if self.xy_unit not in XY_UNITS:
            raise DataError(f"--xy-unit must be one of {', '.join(XY_UNITS)}, got {self.xy_unit!r}")


def _seconds(path: Path, raw: dict, cols: dict, config: TableConfig) -> tuple[np.ndarray, str]:
    """(R,) times in seconds from the t or timestep column and the column's name. A Parquet timestamp or
    duration column carries its own unit; a numeric t is in `config.time_unit`. Times in a unit finer than
    seconds are counted from a whole second before the first, so epoch times keep their precision."""
    if "timestep" in cols:
        name = _name(raw, "timestep")
        if config.hz is None:
            raise DataError(f"{path}: column {name} counts ticks; give --hz (ticks per second)")
        if config.time_unit != "s":
            raise DataError(f"{path}: --time-unit applies to a t column; column {name} counts ticks at --hz")
        if cols["timestep"].dtype.kind in "mM":
            raise DataError(f"{path}: column {name} holds timestamps, not ticks; name it t")
        return _floats(path, name, cols["timestep"]) / config.hz, name
    if config.hz is not None:
        raise DataError(f"{path}: mixed units: --hz {config.hz:g} given but column t is in seconds")
    col = cols["t"]
    if col.dtype.kind in "mM":  # Parquet timestamp / duration: numpy datetime64 / timedelta64
        if config.time_unit != "s":
            raise DataError(f"{path}: column t is a timestamp/duration with its own unit; drop --time-unit")
        if np.isnat(col).any():
            raise DataError(f"{path}: row {np.flatnonzero(np.isnat(col))[0] + 1}, column t: a null time")
        unit, count = np.datetime_data(col.dtype)
        seconds = count * float(np.timedelta64(1, unit) / np.timedelta64(1, "s"))  # seconds per unit
        ticks = col.view(np.int64)
    else:
        ticks, seconds = _floats(path, "t", col), TIME_UNITS[config.time_unit]
    if seconds >= 1:  # seconds or coarser: no precision to keep
        return ticks * seconds if seconds != 1 else ticks, "t"
    per_second = round(1 / seconds)
    base = (ticks.min() // per_second) * per_second
    return (ticks - base).astype(np.float64) / per_second, "t"


def _unit_hint(path: Path, name: str, median: float, config: TableConfig) -> str:
    """The error for a table whose median time step `median` s is outside MIN_STEP..MAX_STEP, with the unit
    that would make it 0.1 s-like."""
    where = f"{path}: column {name}: the median time step of a track is {median:.3g} s"
    if config.av2:
        return f"{where}, not an AV2 scenario's 0.1 s (timestep counts 10 Hz ticks)"
    if name != "t":
        return f"{where}, not vehicle tracking ({MIN_STEP:g}..{MAX_STEP:g} s): is --hz {config.hz:g} right?"
    raw = median / TIME_UNITS[config.time_unit]
    unit = min(TIME_UNITS, key=lambda u: abs(np.log10(raw * TIME_UNITS[u] / 0.1)))
    if unit == config.time_unit:
        return f"{where}, not vehicle tracking ({MIN_STEP:g}..{MAX_STEP:g} s between a track's rows)"
    return (f"{where}, not vehicle tracking ({MIN_STEP:g}..{MAX_STEP:g} s): times in {unit}? "
            f"give --time-unit {unit} (a Parquet timestamp/duration column carries its own unit)")


def _check_xy(path: Path, raw: dict, xy: np.ndarray, config: TableConfig) -> None:
    """Refuse coordinates beyond MAX_COORD metres, naming the row and column and the likely cause."""
    far = np.abs(xy) > MAX_COORD
    if far.any():
        row, j = np.argwhere(far)[0]
        cause = ("not an AV2 city frame" if config.av2 else
                 "coordinates in cm or mm (give --xy-unit), or a global frame such as UTM (subtract a local "
                 "origin first)?")
        raise DataError(
            f"{path}: row {row + 1}, column {_name(raw, 'xy'[j])}: {xy[row, j]:.4g} m is beyond "
            f"{MAX_COORD / 1000:g} km of the origin: {cause}"
        )


def _check_speed(path: Path, raw: dict, rows: np.ndarray, t: np.ndarray, xy: np.ndarray, max_gap: float,
                 config: TableConfig) -> None:
    """Refuse a step of one track (rows (N,) of the file in time order, t (N,) s, xy (N, 2) m) faster than
    MAX_SPEED m/s; steps over a gap (longer than max_gap s, where the track is split) do not count."""
    dt = np.diff(t)
    speed = np.linalg.norm(np.diff(xy, axis=0), axis=1) / dt
    fast = np.flatnonzero((speed > MAX_SPEED) & (dt <= max_gap))
    if not len(fast):
        return
    i = fast[0]
    if np.median(speed[dt <= max_gap]) > MAX_SPEED:
        cause = ("not an AV2 scenario (metres at 10 Hz)" if config.av2 else
                 "coordinates in cm or mm (give --xy-unit) or times in ms or finer (give --time-unit)?")
    else:
        cause = "a tracker glitch, or two objects under one track id?"
    raise DataError(
        f"{path}: row {rows[i + 1] + 1}, columns {_name(raw, 'x')}, {_name(raw, 'y')}: {speed[i]:.4g} m/s "
        f"from the row before, not vehicle motion (at most {MAX_SPEED:g} m/s): {cause}"
    )


def _track_order(path: Path, t: np.ndarray, scene: np.ndarray, track: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(order, same): the rows (n,) by track (in order of first appearance), file order within a track, and
    whether each row of that order but the first belongs to the previous one's track (n - 1,); DataError at
    a duplicated or non-monotonic (track, t)."""
    keys = np.char.add(np.char.add(scene, "\x1f"), track)
    _, first, inv = np.unique(keys, return_index=True, return_inverse=True)
    rank = np.empty(len(first), np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(len(first))
    tid = rank[inv.ravel()]  # track number in order of first appearance
    order = np.lexsort((np.arange(len(t)), tid))  # rows by track, file order within a track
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
    return order, same


def _pieces(path: Path, raw: dict[str, np.ndarray], t: np.ndarray, xy: np.ndarray, order: np.ndarray,
            same: np.ndarray, names: tuple[np.ndarray, np.ndarray, np.ndarray], config: TableConfig) -> list:
    """(scene, name, cls, t (P,) s, xy (P, 2) m) of every piece of every track between gaps longer than
    max_gap (config, or 1.5 median steps); names: the (scene, track, class) columns. Speeds checked."""
    scene, track, cls = names
    starts = np.flatnonzero(np.concatenate([[True], ~same]))
    ends = np.append(starts[1:], len(t))
    pieces = []
    for a, b in zip(starts, ends):
        rows = order[a:b]
        tt, pts = t[rows], xy[rows]
        steps = np.diff(tt)
        default_gap = min(1.5 * float(np.median(steps)), MAX_STEP) if len(steps) else 1.5 / FPS
        max_gap = config.max_gap or default_gap
        _check_speed(path, raw, rows, tt, pts, max_gap, config)
        cut = np.flatnonzero(steps > max_gap) + 1
        for k, (ta, pa) in enumerate(zip(np.split(tt, cut), np.split(pts, cut))):
            name = str(track[rows[0]]) if k == 0 else f"{track[rows[0]]}#{k}"
            pieces.append((str(scene[rows[0]]), name, str(cls[rows[0]]), ta, pa))
    return pieces


def table_tracks(
    path: Path,
    raw: dict[str, np.ndarray],
    config: TableConfig = TableConfig(),
    default_scene: str | None = None,
) -> list[Track]:
    """Tracks of one table, 10 Hz, in order of their first row; DataError naming the file, column and row,
    also for values that are not plausible vehicle motion (units, speeds, far coordinates, a resampling
    that would not fit in memory)."""
    config.validate()
    cols = resolve(path, raw)
    t, time_name = _seconds(path, raw, cols, config)
    per_metre = XY_UNITS[config.xy_unit]
    xy = np.stack([_floats(path, _name(raw, "x"), cols["x"]), _floats(path, _name(raw, "y"), cols["y"])], 1)
    xy = xy / per_metre if per_metre != 1 else xy
    n = len(t)
    if n == 0:
        raise DataError(f"{path}: no rows")
    _check_xy(path, raw, xy, config)
    scene = cols["scene"].astype(str) if "scene" in cols else np.full(n, default_scene or path.stem)
    track = cols["track_id"].astype(str)
    cls = cols["class"].astype(str) if "class" in cols else np.full(n, "")
    order, same = _track_order(path, t, scene, track)
    dt = np.diff(t[order])
    if same.any() and not MIN_STEP <= np.median(dt[same]) <= MAX_STEP:
        raise DataError(_unit_hint(path, time_name, float(np.median(dt[same])), config))
    pieces = _pieces(path, raw, t, xy, order, same, (scene, track, cls), config)
    points = sum(grid_size(p[3]) for p in pieces)
    if points > MAX_POINTS:
        raise DataError(
            f"{path}: column {time_name}: resampling to {FPS:g} Hz would make {points:.3g} points "
            f"({points * 16 / 2**30:.3g} GiB) from {n} rows: are the times in seconds?"
        )
    out = []
    for sc, name, c, ta, pa in pieces:
        res = resample(ta, pa)
        if len(res):
            out.append(Track(sc, name, c, res))
    return out


def grid_size(t: np.ndarray) -> int:
    """Points `resample` gives for times t (T,) seconds, counted before anything is allocated."""
    k = t * FPS
    return max(int(np.floor(k[-1] + GRID_TOL) - np.ceil(k[0] - GRID_TOL)) + 1, 0)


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
        meta = loads_json(side.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:  # also JSONDecodeError, UnicodeDecodeError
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
