"""Pictures: one orientation and one colour scheme for `inspect --png`, `predictor.evaluate --png`, Foxglove's
`/image` and the axes of `compare --png` (numpy and cv2 only, so `predictor` can import it).

Orientation: a top view with the vehicle driving up the picture and canonical +x on the picture's left. The
stored maps put canonical (x, y) at row 180 + 2y, column 180 + 2x, a top view seen from above with forward
down, in which -x is the driver's right (KITTI's right-hand traffic: the road of a moving vehicle lies mostly
on its +x side; the generator shifts vehicles to -x for the same reason). Forward up is that picture turned
by 180 degrees, a rotation and never a mirror, so roads keep their sides.

Colours (BGR, the paper's Fig. 1 plus predictions): background black, road purple, sidewalk pink, past red,
ground-truth futures green, predictions cyan, the model's map crops white. Every sample picture carries its
id, a scale bar in metres and the axes of the frame; a legend strip says what each colour is.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from synthtraj.errors import SynthtrajError
from synthtraj.geometry import MAP_RES, MAP_SIZE
from synthtraj.store.files import write_atomic

LABEL_BGR = np.array([[0, 0, 0], [128, 0, 128], [203, 192, 255]], np.uint8)  # background, road, sidewalk
PAST_BGR = (0, 0, 255)  # red
FUTURE_BGR = (0, 255, 0)  # green: ground truth
PRED_BGR = (255, 255, 0)  # cyan
CROP_BGR = (255, 255, 255)  # white
TEXT_BGR = (255, 255, 255)
STRIP_BGR = (48, 48, 48)  # legend strip and text boxes
FONT = cv2.FONT_HERSHEY_SIMPLEX
SHIFT = 2  # cv2 fractional bits of drawn points (1/4 pixel)
CENTRE = MAP_SIZE // 2  # map pixel of the present
NICE_M = (1, 2, 5, 10, 20, 50, 100)  # scale bar lengths, metres

# legend entries: (label, BGR, "patch" | "line" | "box")
Entry = tuple[str, tuple[int, int, int], str]
Box = tuple[int, int, int, int]
ROAD = ("road", tuple(int(c) for c in LABEL_BGR[1]), "patch")
SIDEWALK = ("sidewalk", tuple(int(c) for c in LABEL_BGR[2]), "patch")
PAST = ("past 2 s", PAST_BGR, "line")
FUTURES = ("ground-truth futures 4 s", FUTURE_BGR, "line")
PREDICTIONS = ("predictions 4 s", PRED_BGR, "line")
CROPS = ("model's map crops", CROP_BGR, "box")
SAMPLE_LEGEND = (ROAD, SIDEWALK, PAST, FUTURES)


@dataclass(frozen=True)
class View:
    """A window of the canonical frame, stored map rows r0:r1 and columns c0:c1 (may leave the map:
    background), drawn at `ppm` pixels per metre, forward up and +x left."""

    rows: tuple[int, int] = (0, MAP_SIZE)
    cols: tuple[int, int] = (0, MAP_SIZE)
    ppm: float = 1 / MAP_RES

    @classmethod
    def whole(cls, size: int) -> View:
        """The whole 180 m map in a (size, size) picture."""
        return cls(ppm=size / (MAP_SIZE * MAP_RES))

    @classmethod
    def around(cls, half: float, behind: float, ahead: float, ppm: float) -> View:
        """half width, metres behind and ahead of the present (multiples of 0.5 m), at ppm pixels/metre."""
        r = (CENTRE - round(behind / MAP_RES), CENTRE + round(ahead / MAP_RES))
        return cls(r, (CENTRE - round(half / MAP_RES), CENTRE + round(half / MAP_RES)), ppm)

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width) pixels of the picture."""
        k = self.ppm * MAP_RES
        return round((self.rows[1] - self.rows[0]) * k), round((self.cols[1] - self.cols[0]) * k)

    def pixels(self, xy: np.ndarray) -> np.ndarray:
        """Canonical metres (..., 2) -> (..., 2) float (column, row) pixel centres of the picture."""
        xy = np.asarray(xy, dtype=np.float64)
        x_hi = (self.cols[1] - CENTRE - 0.5) * MAP_RES  # far edge of the last column: the picture's left edge
        y_hi = (self.rows[1] - CENTRE - 0.5) * MAP_RES  # ... of the last row: the picture's top edge
        return np.stack([self.ppm * (x_hi - xy[..., 0]), self.ppm * (y_hi - xy[..., 1])], axis=-1) - 0.5

    def fixed(self, xy: np.ndarray) -> np.ndarray:
        """Canonical metres (k, 2) -> int32 cv2 points (k, 2) with SHIFT fractional bits."""
        return np.rint(self.pixels(xy) * (1 << SHIFT)).astype(np.int32)


def colour_map(labels: np.ndarray, view: View) -> np.ndarray:
    """(360, 360) stored labels -> (h, w, 3) BGR picture of the view: turned by 180 degrees, scaled (nearest
    neighbour up, area average down)."""
    (r0, r1), (c0, c1) = view.rows, view.cols
    pad = max(0, -r0, -c0, r1 - labels.shape[0], c1 - labels.shape[1])
    padded = np.pad(labels, pad) if pad else labels
    crop = padded[r0 + pad : r1 + pad, c0 + pad : c1 + pad][::-1, ::-1]
    img = LABEL_BGR[np.minimum(crop, len(LABEL_BGR) - 1)]
    h, w = view.shape
    inter = cv2.INTER_NEAREST if view.ppm * MAP_RES >= 1 else cv2.INTER_AREA
    return cv2.resize(np.ascontiguousarray(img), (w, h), interpolation=inter)


def draw_paths(img: np.ndarray, view: View, paths: Iterable[np.ndarray], colour: tuple[int, int, int],
               thickness: int) -> None:
    """Polylines of canonical points, each (k, 2) metres, onto img in place (anti-aliased)."""
    pts = [view.fixed(p) for p in paths if len(p)]
    if pts:
        cv2.polylines(img, pts, False, colour, thickness, cv2.LINE_AA, SHIFT)


def draw_boxes(img: np.ndarray, view: View, boxes: Iterable[Box]) -> None:
    """Rectangles given in stored map pixels (row0, row1, col0, col1), exclusive ends, onto img in place."""
    for r0, r1, c0, c1 in boxes:
        corners = (np.array([[c0, r0], [c1, r1]], np.float64) - 0.5 - CENTRE) * MAP_RES  # pixel edges, metres
        (u0, v0), (u1, v1) = np.rint(view.pixels(corners)).astype(int)
        cv2.rectangle(img, (min(u0, u1), min(v0, v1)), (max(u0, u1), max(v0, v1)), CROP_BGR, 1)


def font_scale(width: int) -> float:
    """Text size for a picture `width` pixels wide."""
    return float(np.clip(width / 700, 0.35, 0.5))


def text_width(text: str, scale: float) -> int:
    """Pixels wide of text in FONT at scale."""
    return cv2.getTextSize(text, FONT, scale, 1)[0][0]


def text_box(img: np.ndarray, text: str, org: tuple[int, int], scale: float) -> None:
    """White text on a dark box; org is the box's top-left corner."""
    (tw, th), base = cv2.getTextSize(text, FONT, scale, 1)
    x, y = org
    cv2.rectangle(img, (x, y), (x + tw + 6, y + th + base + 4), STRIP_BGR, -1)
    cv2.putText(img, text, (x + 3, y + th + 2), FONT, scale, TEXT_BGR, 1, cv2.LINE_AA)


def scale_bar(img: np.ndarray, ppm: float, scale: float) -> None:
    """A scale bar in metres at the bottom left: the longest of 1, 2, 5, ... 100 m within a quarter width."""
    h, w = img.shape[:2]
    metres = max([m for m in NICE_M if m * ppm <= w / 4] or [NICE_M[0]])
    length = round(metres * ppm)
    (tw, th), base = cv2.getTextSize(f"{metres} m", FONT, scale, 1)
    x0, y1 = 4, h - 4
    y0 = y1 - th - base - 14
    cv2.rectangle(img, (x0, y0), (x0 + max(length, tw) + 12, y1), STRIP_BGR, -1)
    bar_y = y1 - 5
    cv2.rectangle(img, (x0 + 6, bar_y - 2), (x0 + 6 + length, bar_y), TEXT_BGR, -1)
    cv2.putText(img, f"{metres} m", (x0 + 6, bar_y - 6), FONT, scale, TEXT_BGR, 1, cv2.LINE_AA)


def axes_glyph(img: np.ndarray, scale: float) -> None:
    """The frame's axes in the bottom right corner: +y (forward) up, +x left, labelled inside the corner."""
    h, w = img.shape[:2]
    n = int(12 + 24 * scale)  # arrow length, px
    tw, th = cv2.getTextSize("y", FONT, scale, 1)[0]
    ox, oy = w - tw - 8, h - 7
    cv2.rectangle(img, (ox - n - 5, oy - n - 5), (w - 2, h - 2), STRIP_BGR, -1)
    cv2.arrowedLine(img, (ox, oy), (ox, oy - n), TEXT_BGR, 1, cv2.LINE_AA, tipLength=0.3)
    cv2.arrowedLine(img, (ox, oy), (ox - n, oy), TEXT_BGR, 1, cv2.LINE_AA, tipLength=0.3)
    cv2.putText(img, "y", (ox + 3, oy - n + th), FONT, scale, TEXT_BGR, 1, cv2.LINE_AA)  # right of the tip
    cv2.putText(img, "x", (ox - n, oy - 5), FONT, scale, TEXT_BGR, 1, cv2.LINE_AA)  # above the tip


def sample_panel(labels: np.ndarray, past: np.ndarray, futures: np.ndarray, view: View, title: str = "",
                 predictions: np.ndarray | None = None, boxes: Iterable[Box] = ()) -> np.ndarray:
    """One sample in the view, (h, w, 3) uint8 BGR: map, crop boxes, ground-truth futures, predictions, past,
    the title (sample id) top left, a scale bar and the axes. past (20, 2), futures and predictions (F, 40, 2)
    metres; boxes in stored map pixels (row0, row1, col0, col1)."""
    img = colour_map(labels, view)
    draw_boxes(img, view, boxes)
    draw_paths(img, view, futures, FUTURE_BGR, 2)
    if predictions is not None:
        draw_paths(img, view, predictions, PRED_BGR, 1 + (view.ppm >= 4))
    draw_paths(img, view, [past], PAST_BGR, 2)
    scale = font_scale(img.shape[1])
    if title:
        text_box(img, title, (2, 2), scale)
    scale_bar(img, view.ppm, scale)
    axes_glyph(img, scale)
    return img


def legend(width: int, entries: Sequence[Entry] = SAMPLE_LEGEND, note: str = "top view, forward up, metres"
           ) -> np.ndarray:
    """A dark strip (h, width, 3) naming each colour (line, patch or box swatch + label), in rows."""
    scale = font_scale(width)
    th = cv2.getTextSize("Ag", FONT, scale, 1)[0][1]
    row_h, sw = th + 10, int(th * 2.2)
    items = [(label, colour, kind, sw + 6 + text_width(label, scale) + 14) for label, colour, kind in entries]
    items.append((note, None, "", text_width(note, scale)))
    rows, x = [[]], 6
    for item in items:
        if x + item[3] > width - 4 and rows[-1]:
            rows.append([])
            x = 6
        rows[-1].append((x, *item[:3]))
        x += item[3]
    img = np.full((len(rows) * row_h + 6, width, 3), STRIP_BGR, np.uint8)
    for k, row in enumerate(rows):
        yc = 3 + k * row_h + row_h // 2
        for x, label, colour, kind in row:
            if kind == "patch":
                cv2.rectangle(img, (x, yc - th // 2 - 1), (x + sw, yc + th // 2 + 1), colour, -1)
            elif kind == "line":
                cv2.line(img, (x, yc), (x + sw, yc), colour, 2, cv2.LINE_AA)
            elif kind == "box":
                cv2.rectangle(img, (x, yc - th // 2 - 1), (x + sw, yc + th // 2 + 1), colour, 1)
            tx = x if colour is None else x + sw + 6
            cv2.putText(img, label, (tx, yc + th // 2), FONT, scale, TEXT_BGR, 1, cv2.LINE_AA)
    return img


def with_legend(panel: np.ndarray, entries: Sequence[Entry] = SAMPLE_LEGEND) -> np.ndarray:
    """The panel above its legend strip."""
    return np.concatenate([panel, legend(panel.shape[1], entries)])


def sample_title(sample) -> str:
    """A sample's id as pictures show it: source and index, and the KITTI drive where known."""
    drive = sample.tags.get("video")
    return f"{sample.source} #{sample.index}" + (f" drive {drive}" if drive else "")


def render_sample(sample, size: int = 240) -> np.ndarray:
    """A Sample as a (size, size, 3) BGR panel of its whole map (inspect's tile)."""
    return sample_panel(sample.map, sample.past, sample.futures, View.whole(size), sample_title(sample))


def grid(panels: list[np.ndarray], cols: int, entries: Sequence[Entry] = SAMPLE_LEGEND, gap: int = 4
         ) -> np.ndarray:
    """Equal panels in a white-gapped grid of `cols` columns above one legend strip, BGR uint8."""
    h, w = panels[0].shape[:2]
    rows = -(-len(panels) // cols)
    out = np.full((rows * (h + gap) + gap, cols * (w + gap) + gap, 3), 255, dtype=np.uint8)
    for k, p in enumerate(panels):
        r, c = divmod(k, cols)
        out[gap + r * (h + gap) : gap + r * (h + gap) + h, gap + c * (w + gap) : gap + c * (w + gap) + w] = p
    return np.concatenate([out, legend(out.shape[1], entries)])


def write_png(path: str | Path, img: np.ndarray) -> Path:
    """Encode img (BGR) as PNG and write it atomically; SynthtrajError naming path when encoding fails."""
    path = Path(path)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise SynthtrajError(f"{path}: cannot encode the PNG")
    write_atomic(path, buf.tobytes())
    return path


def render_grid(samples: Iterable, path: str | Path, cols: int = 4, size: int = 240) -> Path:
    """Write a grid PNG of samples (like the paper's Fig. 1) with its legend. Returns the path."""
    samples = list(samples)
    if not samples:
        raise SynthtrajError(f"{path}: no samples to draw")
    return write_png(path, grid([render_sample(s, size) for s in samples], min(cols, len(samples))))


# ------------------------------------------------------------------------------------------------ plot axes
AXIS_BGR = (90, 90, 90)
Tick = tuple[float, str]  # a value in data units and its label


@dataclass(frozen=True)
class Axes:
    """A plot's data window: box (left, top, right, bottom) pixels, xlim and ylim (lo, hi) data units."""

    box: tuple[int, int, int, int]
    xlim: tuple[float, float]
    ylim: tuple[float, float]

    def x(self, v) -> np.ndarray:
        """Data x -> pixel column (float)."""
        (left, _, right, _), (lo, hi) = self.box, self.xlim
        return left + (np.asarray(v, np.float64) - lo) / ((hi - lo) or 1.0) * (right - left)

    def y(self, v) -> np.ndarray:
        """Data y -> pixel row (float), up the picture."""
        (_, top, _, bottom), (lo, hi) = self.box, self.ylim
        return bottom - (np.asarray(v, np.float64) - lo) / ((hi - lo) or 1.0) * (bottom - top)


def nice_ticks(lo: float, hi: float, n: int = 4) -> np.ndarray:
    """Round tick values (1, 2 or 5 x 10^k apart, the spacing whose count is nearest n) within [lo, hi]."""
    if not hi > lo:
        return np.array([lo])
    mag = 10.0 ** np.floor(np.log10((hi - lo) / max(n, 1)))
    step = min((m * mag for m in (1, 2, 5, 10)), key=lambda st: abs((hi - lo) / st - n))  # count nearest n
    ticks = np.arange(np.ceil(lo / step - 1e-9), np.floor(hi / step + 1e-9) + 1) * step
    return np.round(ticks, 12) + 0.0  # + 0.0: no -0


def draw_axes(img: np.ndarray, ax: Axes, xticks: Iterable[Tick], yticks: Iterable[Tick], xlabel: str = "",
              ylabel: str = "") -> None:
    """Axis lines along the box's left and bottom, ticks [(value, text)] on each, the x label centred below
    the tick labels and the y label above the y axis, in place."""
    left, top, right, bottom = ax.box
    scale = 0.35
    cv2.line(img, (left, bottom), (right, bottom), AXIS_BGR, 1)
    cv2.line(img, (left, top), (left, bottom), AXIS_BGR, 1)
    for v, text in xticks:
        u = round(float(ax.x(v)))
        cv2.line(img, (u, bottom), (u, bottom + 3), AXIS_BGR, 1)
        tw = cv2.getTextSize(text, FONT, scale, 1)[0][0]
        cv2.putText(img, text, (u - tw // 2, bottom + 14), FONT, scale, AXIS_BGR, 1, cv2.LINE_AA)
    for v, text in yticks:
        r = round(float(ax.y(v)))
        cv2.line(img, (left - 3, r), (left, r), AXIS_BGR, 1)
        tw = cv2.getTextSize(text, FONT, scale, 1)[0][0]
        cv2.putText(img, text, (left - 5 - tw, r + 4), FONT, scale, AXIS_BGR, 1, cv2.LINE_AA)
    if xlabel:
        tw = cv2.getTextSize(xlabel, FONT, 0.38, 1)[0][0]
        cv2.putText(img, xlabel, ((left + right - tw) // 2, bottom + 28), FONT, 0.38, (0, 0, 0), 1,
                    cv2.LINE_AA)
    if ylabel:
        cv2.putText(img, ylabel, (max(2, left - 30), top - 5), FONT, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
