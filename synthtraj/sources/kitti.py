"""KITTI adapter for the MANTRA-format folder (`kitti_dataset.json` + `maps/`): split, windows, raw tracks.

Windows follow MANTRA's loader (docs/design.md): drives in split order, tracks in file order, 20 past + 40
future points with stride 1 while `len(track) - start > 60`, giving 8613 train and 2907 test windows. Each
window is moved to the canonical frame (origin past[-1], past[-5] on -y) with its 360 x 360 map crop.

Protocols: `mantra` reproduces MANTRA's stationary-past quirk (a past whose x and y variances are both below
0.1 m^2 is zeroed, and so is its future: the loader tests the past twice; the map is then not rotated);
`clean` keeps every real past and future.

Single-point tracks (two in the real file, stored as a flat [x, y]) are kept by `load_tracks` as (1, 2)
arrays; they give no window and no offset.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from synthtraj.errors import KittiError
from synthtraj.geometry import FPS, FUTURE_LEN, PAST_LEN, canonical_transform, crop_map, to_canonical
from synthtraj.safety import loads_json

TRAIN_DRIVES = (5, 9, 11, 13, 14, 17, 27, 28, 48, 51, 56, 57, 59, 60, 84, 91)
TEST_DRIVES = (1, 2, 15, 18, 29, 32, 52, 70)
SPLITS = {"train": TRAIN_DRIVES, "test": TEST_DRIVES, "all": tuple(sorted(TRAIN_DRIVES + TEST_DRIVES))}
PROTOCOLS = ("mantra", "clean")
VEHICLES = ("Car", "Van", "Truck")
JSON_NAME = "kitti_dataset.json"
STATIONARY_VAR = 0.1  # m^2: MANTRA zeroes a past whose x and y variances are both below this
MAX_COORD = 1e5  # m: a point beyond 100 km of its drive's origin is no drive's (the real file's: 765 m)
MAX_SPEED = 100.0  # m/s between two points (the real file's fastest step: 54 m/s)


@dataclass(frozen=True)
class Track:
    """One real track: video = drive number ('0005'), track = its id in the file ('3'), cls = KITTI class."""

    video: str
    track: str
    cls: str
    xy: np.ndarray  # (T, 2) float64 metres, per-video world frame, 10 Hz


@dataclass(frozen=True)
class Window:
    """One real sample in the canonical frame; start = index of past[0] in the track."""

    video: str
    track: str
    cls: str
    start: int
    past: np.ndarray  # (20, 2) float32 metres, canonical frame
    future: np.ndarray  # (40, 2) float32 metres, canonical frame
    map: np.ndarray | None  # (360, 360) uint8, 0 background, 1 road, 2 sidewalk
    zeroed: bool  # mantra protocol: past and future were zeroed (stationary past)


def video_key(drive: int) -> str:
    return f"video_2011_09_26__2011_09_26_drive_{drive:04d}_sync"


def map_path(root: str | Path, drive: int) -> Path:
    return Path(root) / "maps" / f"2011_09_26__2011_09_26_drive_{drive:04d}_sync_map.png"


def _check_root(root: str | Path, with_maps: bool) -> Path:
    root = Path(root)
    if not root.is_dir():
        raise KittiError(f"{root}: no such folder (expected kitti_dataset.json and maps/)")
    if not (root / JSON_NAME).is_file():
        raise KittiError(f"{root}: no {JSON_NAME} in this folder")
    if with_maps and not (root / "maps").is_dir():
        raise KittiError(f"{root}: no maps/ folder")
    return root


def _drives(split: str, val_drives: tuple[int, ...] = ()) -> tuple[int, ...]:
    """Drives of a split; `val_drives` (train drives) are held out of "train" and make up "val"."""
    if split == "val" and not val_drives:
        raise KittiError("--split val needs --val-drives (the train drives to hold out)")
    if split not in (*SPLITS, "val"):
        raise KittiError(f"--split must be one of {', '.join(SPLITS)}, val, got {split!r}")
    if val_drives and split not in ("train", "val"):
        raise KittiError(f"--val-drives applies to --split train or val, not {split}")
    bad = sorted(set(val_drives) - set(TRAIN_DRIVES))
    if bad:
        raise KittiError(f"--val-drives {bad[0]}: not a train drive ({', '.join(map(str, TRAIN_DRIVES))})")
    if split == "val":
        return tuple(d for d in TRAIN_DRIVES if d in val_drives)
    return tuple(d for d in SPLITS[split] if d not in val_drives)


def _read_json(path: Path) -> dict:
    try:
        with open(path, "rb") as f:
            data = loads_json(f.read())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise KittiError(f"{path}: malformed JSON ({e})") from None
    except ValueError as e:  # nested too deeply
        raise KittiError(f"{path}: malformed JSON ({e})") from None
    except OSError as e:
        raise KittiError(f"{path}: cannot read ({e.strerror})") from None
    if not isinstance(data, dict):
        raise KittiError(f"{path}: expected an object of videos at the top level")
    return data


def _parse_track(path: Path, vkey: str, tkey: str, rec) -> tuple[str, np.ndarray]:
    """(cls, xy (T, 2)) of one record; KittiError naming the file and track on malformed content."""
    where = f"{path}: {vkey}/{tkey}"
    if not isinstance(rec, dict) or "trajectory" not in rec:
        raise KittiError(f"{where}: expected an object with 'trajectory' and 'cls'")
    try:
        xy = np.asarray(rec["trajectory"], dtype=np.float64)
    except (TypeError, ValueError):
        raise KittiError(f"{where}: trajectory is not a list of numbers") from None
    if xy.shape == (2,):  # a single point stored flat as [x, y] (two such tracks in the real file)
        xy = xy[None, :]
    elif xy.ndim == 2 and xy.shape[0] == 2:
        xy = xy.T
    else:
        raise KittiError(f"{where}: trajectory must be [[x...], [y...]], got shape {xy.shape}")
    if len(xy) == 0:
        raise KittiError(f"{where}: empty trajectory")
    if not np.isfinite(xy).all():
        raise KittiError(f"{where}: trajectory holds NaN or inf")
    if (np.abs(xy) > MAX_COORD).any():
        i, j = np.argwhere(np.abs(xy) > MAX_COORD)[0]
        raise KittiError(f"{where}: trajectory point {i}: {'xy'[j]} = {xy[i, j]:.4g} m is beyond "
                         f"{MAX_COORD / 1000:g} km of the drive's origin (coordinates in metres?)")
    speed = np.linalg.norm(np.diff(xy, axis=0), axis=1) * FPS
    if (speed > MAX_SPEED).any():
        i = int(np.argmax(speed > MAX_SPEED))
        raise KittiError(f"{where}: trajectory point {i + 1}: {speed[i]:.4g} m/s from the point before, not "
                         f"vehicle motion (at most {MAX_SPEED:g} m/s; KITTI is metres at 10 Hz)")
    return str(rec.get("cls", "")), np.ascontiguousarray(xy)


def resolve_classes(spec: str | tuple[str, ...] | None) -> tuple[str, ...] | None:
    """'all' or None -> None (every class); 'vehicles' -> Car, Van, Truck; 'Car,Van' -> ('Car', 'Van')."""
    if spec is None or spec == "all":
        return None
    if spec == "vehicles":
        return VEHICLES
    if isinstance(spec, str):
        spec = tuple(s.strip() for s in spec.split(",") if s.strip())
    if not spec:
        raise KittiError("--classes: no class given")
    return tuple(spec)


def load_tracks(
    root: str | Path, split: str = "train", classes: tuple[str, ...] | None = None,
    val_drives: tuple[int, ...] = (),
) -> list[Track]:
    """Every track of the split's drives, in file order; classes=None keeps every class. With `val_drives`,
    "train" leaves those drives out and "val" is those drives alone (a validation set carved from train)."""
    drives = _drives(split, val_drives)
    root = _check_root(root, with_maps=False)
    path = root / JSON_NAME
    data = _read_json(path)
    out = []
    for drive in drives:
        vkey = video_key(drive)
        if vkey not in data:
            raise KittiError(f"{path}: drive {drive:04d} of the {split} split is missing ({vkey})")
        video = data[vkey]
        if not isinstance(video, dict):
            raise KittiError(f"{path}: {vkey} must be an object of tracks")
        for tkey, rec in video.items():
            cls, xy = _parse_track(path, vkey, tkey, rec)
            if classes is not None and cls not in classes:
                continue
            out.append(Track(f"{drive:04d}", tkey.removeprefix("track_"), cls, xy))
    return out


def source_hashes(root: str | Path) -> dict[str, str]:
    """{file name: sha256} of kitti_dataset.json, the provenance a fitted chain records."""
    path = _check_root(root, with_maps=False) / JSON_NAME
    return {JSON_NAME: hashlib.sha256(path.read_bytes()).hexdigest()}


def window_count(length: int) -> int:
    """Windows of a track of `length` points: starts with length - start > 60."""
    return max(0, length - (PAST_LEN + FUTURE_LEN))


def load_map(root: str | Path, drive: int) -> np.ndarray:
    """World label map of a drive, (H, W) uint8 with building (3) and vegetation (4) turned into
    background."""
    path = map_path(root, drive)
    if not path.is_file():
        raise KittiError(f"{path}: map file missing")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim != 2 or img.dtype != np.uint8:
        raise KittiError(f"{path}: not an 8-bit single-channel label PNG")
    lut = np.zeros(256, dtype=np.uint8)
    lut[1], lut[2] = 1, 2
    return lut[img]


def count_windows(root: str | Path, split: str, val_drives: tuple[int, ...] = ()) -> int:
    """Number of windows of a split (8613 train, 2907 test for the real data)."""
    return sum(window_count(len(t.xy)) for t in load_tracks(root, split, val_drives=val_drives))


def make_window(track: Track, start: int, world_map: np.ndarray | None, protocol: str) -> Window:
    """Window of `track` starting at `start`, normalised to the canonical frame under `protocol`."""
    past = track.xy[start : start + PAST_LEN]
    future = track.xy[start + PAST_LEN : start + PAST_LEN + FUTURE_LEN]
    zeroed = protocol == "mantra" and bool(
        np.var(past[:, 0]) < STATIONARY_VAR and np.var(past[:, 1]) < STATIONARY_VAR
    )
    origin, angle = canonical_transform(past)
    if (
        zeroed
    ):  # MANTRA: past and future zeroed (its second test sees the zeroed past); zero vector -> angle 0
        angle = 0.0
        past_c, future_c = np.zeros((PAST_LEN, 2)), np.zeros((FUTURE_LEN, 2))
    else:
        past_c, future_c = to_canonical(past, origin, angle), to_canonical(future, origin, angle)
    crop = None if world_map is None else crop_map(world_map, origin, angle)
    return Window(
        track.video,
        track.track,
        track.cls,
        start,
        past_c.astype(np.float32),
        future_c.astype(np.float32),
        crop,
        zeroed,
    )


def iter_windows(
    root: str | Path, split: str, protocol: str = "mantra", with_maps: bool = True,
    val_drives: tuple[int, ...] = (),
) -> Iterator[Window]:
    """Stream the split's windows in DESIGN order (drive, track in file order, start). KittiError if the
    folder is incomplete or no track is long enough for a window (more than 60 points)."""
    if protocol not in PROTOCOLS:
        raise KittiError(f"--protocol must be one of {', '.join(PROTOCOLS)}, got {protocol!r}")
    root = _check_root(root, with_maps)
    tracks = load_tracks(root, split, val_drives=val_drives)
    if sum(window_count(len(t.xy)) for t in tracks) == 0:
        raise KittiError(
            f"{root / JSON_NAME}: no track of the {split} split is long enough for a window "
            f"(needs more than {PAST_LEN + FUTURE_LEN} points)"
        )
    if with_maps:
        for drive in _drives(split, val_drives):  # fail before the first window rather than half-way
            if not map_path(root, drive).is_file():
                raise KittiError(f"{map_path(root, drive)}: map file missing")
    return _windows(root, split, tracks, protocol, with_maps)


def _windows(root: Path, split: str, tracks: list[Track], protocol: str, with_maps: bool) -> Iterator[Window]:
    world_map, loaded = None, None
    for track in tracks:
        if with_maps and loaded != track.video:
            world_map, loaded = load_map(root, int(track.video)), track.video
        for start in range(window_count(len(track.xy))):
            yield make_window(track, start, world_map, protocol)
