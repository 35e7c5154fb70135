"""Real datasets behind one interface: format detection, filters, provenance, and the public API.

Formats: `kitti` (the MANTRA folder, `synthtraj.sources.kitti`, unchanged), `tracks` (a CSV/Parquet table,
`synthtraj.sources.tracks`) and `av2` (Argoverse 2 scenarios, `synthtraj.sources.av2`); `auto` tells them from
the path.
`fit_tracks` gives the tracks a chain is fitted on with their provenance; `plan_convert` the real windows
that `convert` writes. `fit_chain` and `write_samples` are the same for tracks held in memory.

Stationary filter (`min_speed` m/s, `still_time` s): every stretch where a track moves less than
`min_speed * still_time` metres in `still_time` seconds (a parked or waiting vehicle) is cut out and the
track split there. Off for `kitti` (the embedded chain's recipe) and for `convert` unless given.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from synthtraj import __version__
from synthtraj.errors import DataError, KittiError, SynthtrajError
from synthtraj.geometry import FPS, MAP_SIZE, PAST_LEN, canonical_transform
from synthtraj.sources import av2, kitti, tracks
from synthtraj.sources.kitti import Track, Window
from synthtraj.sources.tracks import TableConfig, WorldMap

FORMATS = ("auto", "kitti", "tracks", "av2")
FIT_MIN_SPEED = 1.0  # m/s, the fit-chain default for tracks and av2 (measured: docs/experiments.md)
STILL_TIME = 1.0  # s
VEHICLES = {"kitti": kitti.VEHICLES, "tracks": ("car", "van", "truck", "bus", "vehicle"), "av2": av2.VEHICLES}
MANY_SOURCES = 20  # more source files than this are recorded as one digest of their listing


def detect(path: str | Path) -> str:
    """The format of a path: kitti (folder with kitti_dataset.json), av2 (scenario_*.parquet), tracks."""
    p = Path(path)
    if p.is_file() or p.suffix in tracks.SUFFIXES:
        return "av2" if p.name.startswith("scenario_") and p.suffix == ".parquet" else "tracks"
    if not p.is_dir() or (p / kitti.JSON_NAME).is_file():
        return "kitti"  # a missing path gets KITTI's "no such folder" message, as before
    if any(f.suffix in tracks.SUFFIXES for f in p.iterdir()) and not any(p.glob("scenario_*.parquet")):
        return "tracks"
    if next(p.rglob("scenario_*.parquet"), None) is not None:
        return "av2"
    raise DataError(
        f"{p}: cannot tell the format (no kitti_dataset.json, *.csv/*.parquet table or "
        "scenario_*.parquet); give --format"
    )


@dataclass(frozen=True)
class Filters:
    """Which tracks a dataset gives: classes spec (None: the command's default), stationary filter."""

    classes: str | None = None  # "vehicles", "all" or a comma list; matched case-blind for tracks and av2
    min_speed: float | None = None  # m/s; None: FIT_MIN_SPEED for fit-chain on tracks/av2, else off
    still_time: float = STILL_TIME  # s
    focal_only: bool = False  # av2: only the focal track

    def validate(self) -> None:
        if self.min_speed is not None and not (np.isfinite(self.min_speed) and self.min_speed >= 0):
            raise SynthtrajError(f"--min-speed must be >= 0 m/s, got {self.min_speed}")
        if not (np.isfinite(self.still_time) and self.still_time > 0):
            raise SynthtrajError(f"--still-time must be > 0 s, got {self.still_time}")


def class_set(fmt: str, spec: str) -> tuple[str, ...] | None:
    """'all' -> None; 'vehicles' -> the format's vehicle classes; 'a,b' -> (a, b); lower case but kitti."""
    if spec == "all":
        return None
    names = VEHICLES[fmt] if spec == "vehicles" else tuple(s.strip() for s in spec.split(",") if s.strip())
    if not names:
        raise SynthtrajError("--classes: no class given")
    return names if fmt == "kitti" else tuple(n.lower() for n in names)


def still_split(xy: np.ndarray, min_speed: float, still_time: float = STILL_TIME) -> list[np.ndarray]:
    """Cut the still stretches out of a track (T, 2) metres at 10 Hz: every point inside a span of
    `still_time` s that moves less than `min_speed * still_time` m. Returns the moving pieces in order."""
    if min_speed <= 0 or len(xy) < 2:
        return [xy]
    w = min(max(1, round(still_time * FPS)), len(xy) - 1)
    slow = np.linalg.norm(xy[w:] - xy[:-w], axis=1) < min_speed * w / FPS  # (T - w,) span i..i+w is still
    still = np.convolve(slow.astype(np.int64), np.ones(w + 1, np.int64))[: len(xy)] > 0  # (T,)
    cut = np.flatnonzero(np.diff(still)) + 1
    return [p for p, s in zip(np.split(xy, cut), np.split(still, cut)) if not s[0]]


def base_id(track: str) -> str:
    """The dataset's track id of a piece: 'ID#k' (split at a gap) and 'ID/k' (split by the filter) -> 'ID'."""
    return track.split("#")[0].split("/")[0]


def _filter(
    found: list[Track], fmt: str, classes: tuple[str, ...] | None, min_speed: float, still_time: float
) -> list[Track]:
    out = []
    for t in found:
        if classes is not None and (t.cls if fmt == "kitti" else t.cls.lower()) not in classes:
            continue
        for k, xy in enumerate(still_split(t.xy, min_speed, still_time)):
            out.append(t if k == 0 and len(xy) == len(t.xy) else Track(t.video, f"{t.track}/{k}", t.cls, xy))
    return out


def sha256_files(files: list[Path], root: Path) -> dict[str, str]:
    """{name: sha256} of source files (names relative to root); more than MANY_SOURCES: one digest of the
    sorted "name sha256" lines, keyed "<N> files under <root>"."""

    def rel(f: Path) -> str:
        return f.name if root.is_file() or root == f else str(f.relative_to(root))

    found = {rel(f): hashlib.sha256(f.read_bytes()).hexdigest() for f in files}
    if len(found) <= MANY_SOURCES:
        return found
    listing = "".join(f"{k} {v}\n" for k, v in sorted(found.items())).encode()
    return {f"{len(found)} files under {root}": hashlib.sha256(listing).hexdigest()}


@dataclass
class Dataset:
    """Tracks read from one path with their provenance; av2 keeps its scenarios (maps, focal windows)."""

    format: str
    root: Path
    tracks: list[Track]
    files: list[Path]
    has_class: bool = True
    scenarios: list[av2.Scenario] = field(default_factory=list)


def _not_kitti(fmt: str, split: str | None, filters: Filters) -> None:
    if split is not None:
        raise SynthtrajError(f"--split applies to --format kitti; give the {fmt} files of one split instead")
    if filters.focal_only and fmt != "av2":
        raise SynthtrajError("--focal-only applies to --format av2")


def _units_apply(fmt: str, time_unit: str, xy_unit: str) -> None:
    if (time_unit, xy_unit) != ("s", "m"):
        what = "AV2 is 10 Hz ticks and metres" if fmt == "av2" else "KITTI is metres at 10 Hz"
        raise SynthtrajError(f"--time-unit and --xy-unit apply to --format tracks; {what}")


def _units(time_unit: str, xy_unit: str) -> dict[str, str]:
    """Provenance of the units a table was read in (nothing for the defaults, as before)."""
    return {"units": f"t {time_unit}, x/y {xy_unit}"} if (time_unit, xy_unit) != ("s", "m") else {}


def read(path: str | Path, fmt: str, hz: float | None = None, time_unit: str = "s", xy_unit: str = "m"
         ) -> Dataset:
    """Every track of a tracks table (or folder) or of AV2 scenarios, unfiltered; DataError on bad input.
    time_unit and xy_unit: of a table's t and x, y columns (tracks.TIME_UNITS, tracks.XY_UNITS)."""
    root = Path(path)
    if fmt == "tracks":
        found, files, has_class = tracks.load_tracks(root, TableConfig(hz=hz, time_unit=time_unit,
                                                                       xy_unit=xy_unit))
        return Dataset("tracks", root, found, files, has_class)
    _units_apply(fmt, time_unit, xy_unit)
    if hz is not None:
        raise SynthtrajError("--hz applies to --format tracks (a timestep column); AV2 is 10 Hz")
    pairs = av2.scenario_files(root)
    scenarios = [av2.load_scenario(p, m) for p, m in pairs]
    return Dataset(
        "av2",
        root,
        [t for s in scenarios for t in s.tracks],
        [f for pair in pairs for f in pair],
        True,
        scenarios,
    )


def fit_tracks(
    path: str | Path,
    fmt: str = "auto",
    split: str | None = None,
    filters: Filters = Filters(),
    hz: float | None = None,
    time_unit: str = "s",
    xy_unit: str = "m",
) -> tuple[list[np.ndarray], dict[str, str], dict[str, str]]:
    """(tracks (T, 2) metres at 10 Hz, sources {file: sha256}, provenance) to fit a chain on."""
    filters.validate()
    fmt = detect(path) if fmt == "auto" else fmt
    classes = filters.classes or "vehicles"
    if fmt == "kitti":
        if filters.focal_only or hz is not None:
            raise SynthtrajError("--focal-only and --hz do not apply to --format kitti")
        _units_apply(fmt, time_unit, xy_unit)
        split = split or "train"
        found = kitti.load_tracks(path, split, kitti.resolve_classes(classes))
        if not found:
            raise KittiError(f"--classes {classes}: no track of these classes in the {split} split")
        provenance = {"split": split, "classes": classes}
        if filters.min_speed:  # off by default: the embedded chain's recipe, byte for byte
            found = _filter(found, fmt, None, filters.min_speed, filters.still_time)
            provenance.update(min_speed=f"{filters.min_speed:g}", still_time=f"{filters.still_time:g}")
        return [t.xy for t in found], kitti.source_hashes(path), provenance
    _not_kitti(fmt, split, filters)
    ds = read(path, fmt, hz, time_unit, xy_unit)
    if not ds.has_class and filters.classes is None:
        classes = "all"  # a table without a class column: every track
    elif not ds.has_class:
        raise DataError(f"{ds.files[0]}: --classes {classes} needs a class column (or object_type)")
    min_speed = FIT_MIN_SPEED if filters.min_speed is None else filters.min_speed
    pool = ds.tracks
    if filters.focal_only:
        pool = [t for s in ds.scenarios for t in s.tracks if base_id(t.track) == s.focal]
    found = _filter(pool, fmt, class_set(fmt, classes), min_speed, filters.still_time)
    if not any(len(t.xy) >= 3 for t in found):
        raise DataError(
            f"{path}: empty selection: no track of --classes {classes} with 3 or more points left "
            f"after the stationary filter (--min-speed {min_speed:g})"
        )
    provenance = {
        "format": fmt,
        "classes": classes,
        "min_speed": f"{min_speed:g}",
        "still_time": f"{filters.still_time:g}",
    }
    if fmt == "tracks":
        provenance["hz"] = "t in seconds" if hz is None else f"{hz:g}"
        provenance.update(_units(time_unit, xy_unit))
    if filters.focal_only:
        provenance["focal_only"] = "true"
    return [t.xy for t in found], sha256_files(ds.files, ds.root), provenance


# ------------------------------------------------------------------------------------------------- convert
def _sample(index: int, win: Window, crop: np.ndarray, source: str, tags: dict[str, str]):
    from synthtraj.store.sample import Sample

    return Sample(
        index=index,
        source=source,
        map=crop,
        past=win.past.astype(np.float32),
        futures=win.future[None].astype(np.float32),
        tags={"start": str(win.start), "zeroed": "true" if win.zeroed else "false", **tags},
    )


def _frame(win: Window, track: Track) -> tuple[np.ndarray, float]:
    """Origin and angle the window was canonicalised with (angle 0 for a zeroed mantra past)."""
    origin, angle = canonical_transform(track.xy[win.start : win.start + PAST_LEN])
    return origin, 0.0 if win.zeroed else angle


@dataclass
class ConvertPlan:
    """Real windows ready to write: `count` samples, `windows()` yields (Window, map, tags) lazily."""

    count: int
    metadata: dict
    windows: Callable[[], Iterator[tuple[Window, np.ndarray, dict[str, str]]]]
    kitti_args: tuple | None = None  # kitti: (root, split, protocol, val_drives) for samples.convert_kitti
    label: str = "convert"  # progress bar label
    notes: list[str] = field(default_factory=list)  # printed by the CLI before writing

    def write(
        self,
        out: str | os.PathLike,
        shard_size: int = 1000,
        overwrite: bool = False,
        on_shard: Callable[[dict], None] | None = None,
    ) -> dict:
        """Write the windows into shards under out; returns the manifest. Nothing is written on bad input."""
        from synthtraj.generator.samples import convert_kitti
        from synthtraj.store.outdir import OutputLock, prepare_output, remove_ours
        from synthtraj.store.shards import ShardWriter

        if self.kitti_args is not None:
            root, split, protocol, val_drives = self.kitti_args
            return convert_kitti(
                root,
                out,
                split=split,
                protocol=protocol,
                val_drives=val_drives,
                shard_size=shard_size,
                overwrite=overwrite,
                on_shard=on_shard,
            )
        if shard_size < 1:
            raise SynthtrajError(f"--shard-size must be >= 1, got {shard_size}")
        with OutputLock(out):
            d = prepare_output(out, overwrite=overwrite)
            try:
                with ShardWriter(d, shard_size=shard_size, metadata=self.metadata, on_shard=on_shard) as w:
                    for i, (win, crop, tags) in enumerate(self.windows()):
                        w.write(_sample(i, win, crop, self.metadata["source"], tags))
            except Exception:  # an unreadable map, a full disk: no half-converted folder is left
                remove_ours(d)  # then the lock removes the folder if it created it
                raise
        return w.manifest


def _check_name(name: str) -> str:
    if not name or name == "synthetic" or not name.isprintable():
        raise SynthtrajError(f"--name must be a dataset name other than 'synthetic', got {name!r}")
    return name


Unit = tuple[Track, "av2.Scenario | None", range]  # a track, its AV2 scenario (None: a table), window starts
CropTags = Callable[[Track, "av2.Scenario | None", np.ndarray, float], tuple[np.ndarray, dict[str, str]]]


def _plan_kitti(path: str | Path, split: str | None, protocol: str | None, name: str | None, filters: Filters,
                hz: float | None, no_map: bool, val_drives: tuple[int, ...], time_unit: str, xy_unit: str
                ) -> ConvertPlan:
    """The plan of a KITTI split: every window, written by samples.convert_kitti."""
    _units_apply("kitti", time_unit, xy_unit)
    if filters != Filters() or hz is not None or no_map or name not in (None, "kitti"):
        raise SynthtrajError(
            "--classes, --min-speed, --focal-only, --hz, --no-map and --name apply to "
            "--format tracks or av2; convert --format kitti writes every window of a split"
        )
    split, protocol = split or "test", protocol or "mantra"
    return ConvertPlan(
        kitti.count_windows(path, split, val_drives),
        {},
        lambda: iter(()),
        (path, split, protocol, val_drives),
        f"convert {split}",
    )


def _check_real_options(fmt: str, split: str | None, protocol: str | None, filters: Filters, crossings: str,
                        val_drives: tuple[int, ...]) -> str:
    """SynthtrajError for options a tracks table or AV2 does not take; returns the protocol (default
    clean)."""
    if val_drives:
        raise SynthtrajError("--val-drives applies to --format kitti")
    _not_kitti(fmt, split, filters)
    protocol = protocol or "clean"
    if protocol not in kitti.PROTOCOLS:
        raise SynthtrajError(f"--protocol must be one of {', '.join(kitti.PROTOCOLS)}, got {protocol!r}")
    if crossings not in av2.CROSSINGS:
        raise SynthtrajError(f"--crossings must be road or label, got {crossings!r}")
    return protocol


def _table_units(ds: Dataset, found: list[Track], no_map: bool
                 ) -> tuple[list[Unit], CropTags, str, list[Path]]:
    """(units, crop and tags of a window, map kind, map files read) of a tracks table's filtered tracks; the
    scenes' maps are loaded here (DataError now, not while writing)."""
    found = [t for t in found if kitti.window_count(len(t.xy))]
    maps_dir = ds.files[0].parent / "maps"
    maps: dict[str, WorldMap] = {}
    files: list[Path] = []
    if not no_map:
        for scene in dict.fromkeys(t.video for t in found):
            maps[scene] = tracks.load_map(maps_dir, scene)
            files += list(tracks.map_files(maps_dir, scene))

    def crop_tags(t: Track, _scen: None, origin: np.ndarray, angle: float
                  ) -> tuple[np.ndarray, dict[str, str]]:
        crop = np.zeros((MAP_SIZE, MAP_SIZE), np.uint8) if no_map else maps[t.video].crop(origin, angle)
        return crop, {"scene": t.video, "track": t.track, "cls": t.cls, **({"map": "none"} if no_map else {})}

    units = [(t, None, range(kitti.window_count(len(t.xy)))) for t in found]
    map_kind = "none (background only)" if no_map else "label PNG + JSON sidecar per scene"
    return units, crop_tags, map_kind, files


def _av2_units(ds: Dataset, pick: Callable[[], list[Track]], focal_only: bool, crossings: str, no_map: bool
               ) -> tuple[list[Unit], CropTags, str]:
    """(units, crop and tags of a window, map kind) of AV2 scenarios: the focal track's one window around the
    present (focal_only) or every window of the tracks `pick()` gives."""
    if no_map:
        raise SynthtrajError("--no-map applies to --format tracks; AV2 scenarios carry their maps")
    av2_maps = {s.id: av2.load_map(s.map_path) for s in ds.scenarios}
    if focal_only:
        units = [(Track(s.id, s.focal, next((t.cls for t in s.tracks if t.track == s.focal), ""), s.focal_xy),
                  s, range(1)) for s in ds.scenarios if s.focal_xy is not None]
    else:
        by_id = {s.id: s for s in ds.scenarios}
        units = [(t, by_id[t.video], range(kitti.window_count(len(t.xy)))) for t in pick()]

    def crop_tags(t: Track, scen: av2.Scenario, origin: np.ndarray, angle: float
                  ) -> tuple[np.ndarray, dict[str, str]]:
        focal = "true" if base_id(t.track) == scen.focal else "false"
        return av2_maps[scen.id].raster(origin, angle, crossings), {
            "scenario": scen.id, "track": t.track, "cls": t.cls, "city": scen.city, "focal": focal}

    map_kind = (f"drivable areas as road, pedestrian crossings as {'road' if crossings == 'road' else 3}; "
                "no sidewalk layer")
    return units, crop_tags, map_kind


def _convert_metadata(ds: Dataset, source: str, protocol: str, map_kind: str, classes: str, min_speed: float,
                      filters: Filters, files: list[Path], time_unit: str, xy_unit: str) -> dict:
    """The shard metadata of a converted tracks table or AV2 set (provenance, sha256 of every file read)."""
    return {
        "source": source,
        "format": ds.format,
        "protocol": protocol,
        "map": map_kind,
        "filters": {
            "classes": classes,
            "min_speed": min_speed,
            "still_time": filters.still_time,
            "focal_only": filters.focal_only,
        },
        **_units(time_unit, xy_unit),
        "sources_sha256": sha256_files(files, ds.root),
        "synthtraj_version": __version__,
    }


def plan_convert(
    path: str | Path,
    fmt: str = "auto",
    split: str | None = None,
    protocol: str | None = None,
    name: str | None = None,
    filters: Filters = Filters(),
    hz: float | None = None,
    no_map: bool = False,
    crossings: str = "road",
    val_drives: tuple[int, ...] = (),
    time_unit: str = "s",
    xy_unit: str = "m",
) -> ConvertPlan:
    """Read and check everything `convert` needs (tracks, maps) before anything is written; `val_drives`
    (kitti) are train drives held out: split train leaves them out, split val is them alone."""
    filters.validate()
    fmt = detect(path) if fmt == "auto" else fmt
    if fmt == "kitti":
        return _plan_kitti(path, split, protocol, name, filters, hz, no_map, val_drives, time_unit, xy_unit)
    protocol = _check_real_options(fmt, split, protocol, filters, crossings, val_drives)
    ds = read(path, fmt, hz, time_unit, xy_unit)
    classes = filters.classes or "all"
    if not ds.has_class and classes != "all":
        raise DataError(f"{ds.files[0]}: --classes {classes} needs a class column (or object_type)")
    cset, min_speed = class_set(fmt, classes), filters.min_speed or 0.0

    def pick() -> list[Track]:
        return _filter(ds.tracks, fmt, cset, min_speed, filters.still_time)

    files = list(ds.files)
    if fmt == "tracks":
        units, crop_tags, map_kind, map_files = _table_units(ds, pick(), no_map)
        files += map_files
    else:
        units, crop_tags, map_kind = _av2_units(ds, pick, filters.focal_only, crossings, no_map)
    count = sum(len(starts) for _, _, starts in units)
    if count == 0:
        raise DataError(
            f"{path}: empty selection: no track of --classes {classes} is long enough for a window "
            f"(more than 60 points at 10 Hz)" + (" around its present" if filters.focal_only else "")
        )
    source = _check_name(name or (fmt if fmt == "av2" else Path(path).stem))

    def windows() -> Iterator[tuple[Window, np.ndarray, dict[str, str]]]:
        for t, scen, starts in units:
            for start in starts:
                win = kitti.make_window(t, start, None, protocol)
                crop, tags = crop_tags(t, scen, *_frame(win, t))
                yield win, crop, {**tags, "protocol": protocol}

    metadata = _convert_metadata(ds, source, protocol, map_kind, classes, min_speed, filters, files,
                                 time_unit, xy_unit)
    notes = ["av2 maps have no sidewalk layer: label 2 never appears"] if fmt == "av2" else []
    if fmt == "tracks" and no_map:
        notes.append("--no-map: every map is background only (tag map=none)")
    return ConvertPlan(count, metadata, windows, None, f"convert {fmt}", notes)


# ------------------------------------------------------------------------------------------------- public API
def fit_chain(
    tracks: Iterable,
    min_speed: float = 0.0,
    still_time: float = STILL_TIME,
    sources: Mapping[str, str] | None = None,
    provenance: Mapping[str, str] | None = None,
    **config,
):
    """Fit a Markov chain on tracks held in memory: each a (T, 2) array (metres, 10 Hz) or a Track.

    `min_speed` m/s > 0 cuts still stretches first (see the module doc); `config` are ChainConfig fields
    (clusters=80, order=2, seed=0, ...). Returns a MarkovChain (`.save(path)`, `.sample(...)`)."""
    from synthtraj.generator.chain import ChainConfig, MarkovChain

    xys = [np.asarray(getattr(t, "xy", t), np.float64) for t in tracks]
    pieces = [p for xy in xys for p in still_split(xy, min_speed, still_time)] if min_speed > 0 else xys
    prov = dict(provenance or {})
    if min_speed > 0:
        prov.update(min_speed=f"{min_speed:g}", still_time=f"{still_time:g}")
    return MarkovChain.fit(pieces, ChainConfig(**config), dict(sources or {}), prov)


def write_samples(
    out: str | os.PathLike,
    tracks: Iterable,
    name: str,
    maps: WorldMap | Mapping[str, WorldMap] | None = None,
    protocol: str = "clean",
    shard_size: int = 1000,
    overwrite: bool = False,
    metadata: Mapping | None = None,
    on_shard: Callable[[dict], None] | None = None,
) -> dict:
    """Write the 20 + 40 point windows of real tracks into shards (what `convert` writes); returns the
    manifest.

    tracks: (T, 2) arrays (metres, 10 Hz, one world frame) or Tracks; maps: None (background), one WorldMap
    for every track, or {scene (Track.video): WorldMap}; `name` goes into every sample's `source`."""
    found = [
        t if isinstance(t, Track) else Track("", str(i), "", np.asarray(t, np.float64))
        for i, t in enumerate(tracks)
    ]
    if protocol not in kitti.PROTOCOLS:
        raise SynthtrajError(f"protocol must be one of {', '.join(kitti.PROTOCOLS)}, got {protocol!r}")
    count = sum(kitti.window_count(len(t.xy)) for t in found)
    if count == 0:
        raise SynthtrajError("write_samples: no track is long enough for a window (more than 60 points)")
    if isinstance(maps, Mapping):
        missing = sorted({t.video for t in found} - set(maps))
        if missing:
            raise SynthtrajError(f"write_samples: no map for scene {missing[0]!r}")

    def windows() -> Iterator[tuple[Window, np.ndarray, dict[str, str]]]:
        for t in found:
            wm = maps.get(t.video) if isinstance(maps, Mapping) else maps
            for start in range(kitti.window_count(len(t.xy))):
                win = kitti.make_window(t, start, None, protocol)
                crop = np.zeros((MAP_SIZE, MAP_SIZE), np.uint8) if wm is None else wm.crop(*_frame(win, t))
                yield (
                    win,
                    crop,
                    {
                        "scene": t.video,
                        "track": t.track,
                        "cls": t.cls,
                        "protocol": protocol,
                        **({"map": "none"} if wm is None else {}),
                    },
                )

    meta = {
        "source": _check_name(name),
        "format": "api",
        "protocol": protocol,
        "map": "none (background only)" if maps is None else "WorldMap",
        **dict(metadata or {}),
        "synthtraj_version": __version__,
    }
    return ConvertPlan(count, meta, windows).write(out, shard_size, overwrite, on_shard)
