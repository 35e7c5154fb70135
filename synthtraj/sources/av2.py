"""Argoverse 2 motion-forecasting adapter: `scenario_<id>.parquet` + `log_map_archive_<id>.json` per scenario.

Tracks: the parquet columns track_id, timestep, position_x, position_y (metres, city frame), object_type,
object_category, observed, focal_track_id and city, at 10 Hz (read through `synthtraj.sources.tracks`, so a
gap in a track's timesteps splits it). Windows are 20 past + 40 future points like KITTI's, every start of
every track (stride 1); `focal_only` keeps one window per scenario, the focal track's, whose present is its
last observed timestep (AV2's own prediction subject and time).

Map: the drivable areas (`drivable_areas[*].area_boundary` polygons) are rasterised straight into each
window's canonical frame as road (1); pedestrian crossings (the quadrilateral `edge1` + reversed `edge2`) as
road, or as label 3 with `crossings="label"` (the predictor's three-class one-hot reads 3 as background).
AV2 has no sidewalk layer, so label 2 never appears.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from synthtraj.errors import DataError
from synthtraj.geometry import FUTURE_LEN, MAP_RES, MAP_SIZE, PAST_LEN, to_canonical
from synthtraj.safety import loads_json
from synthtraj.sources.kitti import Track
from synthtraj.sources.tracks import TableConfig, read_columns, table_tracks

VEHICLES = ("vehicle", "bus")  # --classes vehicles
CROSSING = 3  # label of a pedestrian crossing with crossings="label"
CROSSINGS = ("road", "label")
COLUMNS = (
    "track_id",
    "timestep",
    "position_x",
    "position_y",
    "object_type",
    "observed",
    "focal_track_id",
    "city",
)
HZ = 10.0
SHIFT = 4  # fillPoly sub-pixel bits


@dataclass(frozen=True)
class AV2Map:
    """Polygons of one scenario's map, metres in the city frame."""

    drivable: list[np.ndarray]  # each (V, 2)
    crossings: list[np.ndarray]  # each (4, 2)

    def raster(self, origin: np.ndarray, angle: float, crossings: str = "road") -> np.ndarray:
        """(360, 360) uint8 canonical map around `origin` (2,) metres rotated by `angle` radians: 1 road,
        crossings 1 or 3; canonical (x, y) at row 180 + 2y, column 180 + 2x."""
        img = np.zeros((MAP_SIZE, MAP_SIZE), np.uint8)
        value = 1 if crossings == "road" else CROSSING
        for polys, v in ((self.drivable, 1), (self.crossings, value)):
            for p in polys:  # one call per polygon: one call for all would XOR where they overlap
                px = MAP_SIZE / 2 + to_canonical(p, origin, angle) / MAP_RES  # (V, 2) col, row
                cv2.fillPoly(img, [np.round(px * (1 << SHIFT)).astype(np.int32)], v, cv2.LINE_8, SHIFT)
        return img


@dataclass(frozen=True)
class Scenario:
    """One AV2 scenario: its tracks (10 Hz pieces), focal track id and present timestep, map file."""

    id: str
    city: str
    tracks: list[Track]
    focal: str
    focal_xy: np.ndarray | None  # (60, 2) metres: the focal track's 20 + 40 points around its present
    parquet: Path
    map_path: Path


def scenario_files(path: str | Path) -> list[tuple[Path, Path]]:
    """(parquet, map json) of a scenario file, a scenario folder or a folder of them (sorted by path)."""
    path = Path(path)
    if path.is_file():
        files = [path]
    elif path.is_dir():
        files = sorted(path.rglob("scenario_*.parquet"))
    else:
        raise DataError(f"{path}: no such file or folder")
    if not files:
        raise DataError(f"{path}: no scenario_<id>.parquet in this folder or below")
    out = []
    for f in files:
        sid = f.stem.removeprefix("scenario_")
        m = f.parent / f"log_map_archive_{sid}.json"
        if not m.is_file():
            raise DataError(f"{m}: map of scenario {sid} missing")
        out.append((f, m))
    return out


def load_scenario(parquet: Path, map_path: Path) -> Scenario:
    """Read one scenario's tracks; DataError naming the file and column on malformed content."""
    raw = read_columns(parquet)
    missing = [c for c in COLUMNS if c not in raw]
    if missing:
        raise DataError(
            f"{parquet}: missing column {', '.join(missing)} (an AV2 scenario needs {', '.join(COLUMNS)})"
        )
    sid = parquet.stem.removeprefix("scenario_")
    table = {k: raw[k] for k in ("track_id", "timestep", "position_x", "position_y", "object_type")}
    tracks = table_tracks(parquet, table, TableConfig(hz=HZ, max_gap=1.5 / HZ, av2=True), default_scene=sid)
    focal = str(raw["focal_track_id"][0])
    rows = np.flatnonzero(raw["track_id"].astype(str) == focal)
    ts = np.asarray(raw["timestep"][rows], np.int64)
    srt = np.argsort(ts, kind="stable")
    ts, obs = ts[srt], np.asarray(raw["observed"][rows], bool)[srt]
    xy = np.stack([raw["position_x"][rows], raw["position_y"][rows]], 1).astype(np.float64)[srt]
    focal_xy = None
    if obs.any():
        present = int(ts[obs].max())
        want = np.arange(present - PAST_LEN + 1, present + FUTURE_LEN + 1)  # 20 past (present last) + 40
        pos = np.minimum(np.searchsorted(ts, want), len(ts) - 1)
        if np.array_equal(ts[pos], want):
            focal_xy = xy[pos]
    return Scenario(sid, str(raw["city"][0]), tracks, focal, focal_xy, parquet, map_path)


def load_map(path: Path) -> AV2Map:
    """Drivable areas and pedestrian crossings of a log_map_archive JSON; DataError naming the file."""
    try:
        data = loads_json(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:  # also JSONDecodeError, UnicodeDecodeError
        raise DataError(f"{path}: unreadable map ({e})") from None

    def items(key: str) -> list:
        v = data.get(key, {}) if isinstance(data, dict) else None
        if v is None or not isinstance(v, (dict, list)):
            raise DataError(f"{path}: unreadable map ({key} must be an object or a list)")
        return list(v.values()) if isinstance(v, dict) else v

    def pts(seq, where: str) -> np.ndarray:
        try:
            a = np.array([[float(p["x"]), float(p["y"])] for p in seq], np.float64).reshape(-1, 2)
        except (KeyError, TypeError, ValueError):
            raise DataError(f"{path}: unreadable map ({where}: expected points {{x, y, z}})") from None
        if not np.isfinite(a).all():
            raise DataError(f"{path}: unreadable map ({where} holds NaN or inf)")
        return a

    if not isinstance(data, dict) or "drivable_areas" not in data:
        raise DataError(f"{path}: unreadable map (no drivable_areas)")
    try:
        drivable = [
            pts(a["area_boundary"], f"drivable_areas[{i}].area_boundary")
            for i, a in enumerate(items("drivable_areas"))
        ]
        crossings = [
            np.concatenate(
                [
                    pts(c["edge1"], f"pedestrian_crossings[{i}].edge1"),
                    pts(c["edge2"], f"pedestrian_crossings[{i}].edge2")[::-1],
                ]
            )
            for i, c in enumerate(items("pedestrian_crossings"))
        ]
    except (KeyError, TypeError) as e:
        raise DataError(f"{path}: unreadable map (missing {e})") from None
    return AV2Map(drivable, crossings)
