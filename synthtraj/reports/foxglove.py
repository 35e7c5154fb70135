"""A companion MCAP of a shard directory for Foxglove: `synthtraj inspect SHARDS --foxglove view.mcap`.

Uses Foxglove's well-known protobuf schemas (`foxglove-schemas-protobuf`, the `foxglove` extra), one sample
per second of log time (sample k of the view at k s). The data are in frame `canonical` (metres; the vehicle
at the origin, driving along +y; +x is the driver's left, so the frame's z points down). `/tf` places it in
`top_view`, the root frame, turned by 180 degrees about y: a 3D panel showing `top_view` from above sees the
scene as the PNG pictures draw it (forward up, +x left), not its mirror image.
- `/tf`         foxglove.FrameTransform: top_view -> canonical, once at 0 s;
- `/map`        foxglove.Grid: the 360 x 360 map, 0.5 m cells, coloured like the pictures (red, green, blue,
                alpha uint8 fields: black background, purple road, pink sidewalk);
- `/image`      foxglove.RawImage: the sample drawn as `inspect --png` draws it (rgb8) with its legend;
- `/trajectories` foxglove.SceneUpdate: the past (red) and each future (green) as line strips, 5 cm above
                the map.
The map, image and trajectories of sample i replace those of the sample before (SceneEntity ids are fixed).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from synthtraj.errors import SynthtrajError
from synthtraj.geometry import MAP_RES, MAP_SIZE
from synthtraj.reports.drawing import LABEL_BGR, render_sample, with_legend
from synthtraj.store.files import atomic_write
from synthtraj.store.shards import ShardReader

FRAME, TOP = "canonical", "top_view"
TOPICS = {"/tf": "foxglove.FrameTransform", "/map": "foxglove.Grid", "/image": "foxglove.RawImage",
          "/trajectories": "foxglove.SceneUpdate"}
PAST_RGBA, FUTURE_RGBA = (1.0, 0.0, 0.0, 1.0), (0.0, 1.0, 0.0, 1.0)
MISSING = "--foxglove needs Foxglove's schemas: pip install 'synthtraj[foxglove]'"


def _schemas():
    try:
        from foxglove_schemas_protobuf import (
            Color_pb2,
            FrameTransform_pb2,
            Grid_pb2,
            LinePrimitive_pb2,
            PackedElementField_pb2,
            Point3_pb2,
            Pose_pb2,
            RawImage_pb2,
            SceneEntity_pb2,
            SceneUpdate_pb2,
            Vector2_pb2,
            Vector3_pb2,
        )
    except ImportError:
        raise SynthtrajError(MISSING) from None
    return (Color_pb2, FrameTransform_pb2, Grid_pb2, LinePrimitive_pb2, PackedElementField_pb2, Point3_pb2,
            Pose_pb2, RawImage_pb2, SceneEntity_pb2, SceneUpdate_pb2, Vector2_pb2, Vector3_pb2)


def pick(n_total: int, n: int) -> list[int]:
    """`n` sample positions evenly spaced over `n_total` (all of them when n >= n_total)."""
    return sorted({round(k * (n_total - 1) / max(n - 1, 1)) for k in range(min(n, n_total))})


def _sample_messages(s, t: int, schemas: tuple) -> list[tuple[str, object]]:
    """(topic, message) of sample `s` shown at second t: the /map grid (RGBA cells in the canonical frame),
    the /image drawing and the /trajectories lines."""
    (Color, _, Grid, Line, Field, Point3, Pose, RawImage, Entity, SceneUpdate, Vector2, Vector3) = schemas
    from google.protobuf.timestamp_pb2 import Timestamp

    rgba = np.concatenate([LABEL_BGR[:, ::-1], np.full((len(LABEL_BGR), 1), 255, np.uint8)], 1)  # BGR -> RGBA
    fields = [Field.PackedElementField(name=c, offset=k, type=Field.PackedElementField.UINT8)
              for k, c in enumerate(("red", "green", "blue", "alpha"))]
    half = MAP_SIZE * MAP_RES / 2
    stamp = Timestamp(seconds=t)
    grid = Grid.Grid(timestamp=stamp, frame_id=FRAME, column_count=s.map.shape[1],
                     cell_size=Vector2.Vector2(x=MAP_RES, y=MAP_RES), row_stride=4 * s.map.shape[1],
                     cell_stride=4, fields=fields, data=rgba[np.minimum(s.map, 2)].tobytes(),
                     pose=Pose.Pose(position=Vector3.Vector3(x=-half, y=-half, z=0.0)))
    grid.pose.orientation.w = 1.0
    img = np.ascontiguousarray(with_legend(render_sample(s, MAP_SIZE))[:, :, ::-1])  # BGR -> RGB
    image = RawImage.RawImage(timestamp=stamp, frame_id=FRAME, width=img.shape[1], height=img.shape[0],
                              encoding="rgb8", step=3 * img.shape[1], data=img.tobytes())
    entity = Entity.SceneEntity(timestamp=stamp, frame_id=FRAME, id="sample", metadata=[])
    entity.metadata.add(key="index", value=str(s.index))
    for xy, colour in [(s.past, PAST_RGBA)] + [(fut, FUTURE_RGBA) for fut in s.futures]:
        line = entity.lines.add(type=Line.LinePrimitive.LINE_STRIP, thickness=0.3,
                                color=Color.Color(r=colour[0], g=colour[1], b=colour[2], a=colour[3]))
        line.pose.orientation.w = 1.0
        line.points.extend(Point3.Point3(x=float(x), y=float(y), z=-0.05) for x, y in xy)
    return [("/map", grid), ("/image", image), ("/trajectories", SceneUpdate.SceneUpdate(entities=[entity]))]


def export(shards: str | os.PathLike, out: str | os.PathLike, n: int = 100) -> int:
    """Write the Foxglove view of `n` samples of `shards` (evenly spaced) to `out` atomically; returns the
    number of samples written."""
    schemas = _schemas()
    from google.protobuf.timestamp_pb2 import Timestamp
    from mcap.writer import IndexType, Writer
    from mcap_protobuf.writer import register_schema

    out = Path(out)
    if not out.parent.is_dir():
        raise SynthtrajError(f"--foxglove {out}: folder {out.parent} does not exist")
    reader = ShardReader(shards)
    picks = pick(len(reader), n)
    if not picks:
        raise SynthtrajError(f"{shards}: no samples to show")
    with atomic_write(out) as f:
        # chunk and message indexes only: no empty attachment/metadata index groups for `mcap doctor` to flag
        w = Writer(f, index_types=IndexType.CHUNK | IndexType.MESSAGE)
        w.start(profile="", library="synthtraj")
        channels: dict[str, int] = {}

        def write(topic: str, message, t: int) -> None:
            if topic not in channels:
                channels[topic] = w.register_channel(topic=topic, message_encoding="protobuf",
                                                     schema_id=register_schema(w, type(message)))
            ns = t * 1_000_000_000
            w.add_message(channels[topic], log_time=ns, data=message.SerializeToString(), publish_time=ns,
                          sequence=t)

        tf = schemas[1].FrameTransform(timestamp=Timestamp(seconds=0), parent_frame_id=TOP,
                                       child_frame_id=FRAME)
        tf.rotation.y = 1.0  # 180 degrees about y: canonical (x, y, z) -> top_view (-x, y, -z)
        write("/tf", tf, 0)
        for t, i in enumerate(picks):
            for topic, message in _sample_messages(reader[i], t, schemas):
                write(topic, message, t)
        w.finish()
    reader.close()
    return len(picks)
