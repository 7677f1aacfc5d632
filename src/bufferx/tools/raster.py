"""A small raster canvas for the PNG picture (``bufferx.tools.viz``): points splatted with NumPy, text and
lines drawn by Pillow, the PNG written by Pillow.

Why not matplotlib, which drew it before: measured on EPYC-512 (AMD EPYC, AVX-512; 2 cores, load about 1),
``from matplotlib.figure import Figure`` with the Agg canvas imports in 0.27-0.29 s, and drawing the same
2 x 2 figure (ticks, labels, colour bar) takes 0.26 s more with only 3,000 points a scatter (0.43 s with
20,000): 0.52-0.55 s before any point is placed, above the 0.5 s the picture may add to ``bufferx register``.
Pillow imports in 0.02 s. The text is set in matplotlib's own DejaVu Sans (its file found without importing
matplotlib), Pillow's default font where that file is missing; sizes are given in points at ``DPI``.
"""
from __future__ import annotations

import importlib.util
from functools import lru_cache
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np

DPI = 110
BLACK = (0, 0, 0)
WHITE = (255, 255, 255)

# matplotlib's RdYlGn (ColorBrewer, matplotlib._cm._RdYlGn_data): 11 colours at equal steps, linear between
_RDYLGN = (
    (0.6470588235294118, 0.0, 0.14901960784313725), (0.84313725490196079, 0.18823529411764706, 0.15294117647058825),
    (0.95686274509803926, 0.42745098039215684, 0.2627450980392157), (0.99215686274509807, 0.68235294117647061,
                                                                    0.38039215686274508),
    (0.99607843137254903, 0.8784313725490196, 0.54509803921568623), (1.0, 1.0, 0.74901960784313726),
    (0.85098039215686272, 0.93725490196078431, 0.54509803921568623), (0.65098039215686276, 0.85098039215686272,
                                                                     0.41568627450980394),
    (0.4, 0.74117647058823533, 0.38823529411764707), (0.10196078431372549, 0.59607843137254901, 0.31372549019607843),
    (0.0, 0.40784313725490196, 0.21568627450980393),
)


@lru_cache(maxsize=None)
def _lut(name: str) -> np.ndarray:
    """(256, 3) uint8: the colour map ``name`` ("RdYlGn" or "RdYlGn_r") sampled as matplotlib does (N = 256)."""
    anchors = np.array(_RDYLGN)
    if name == "RdYlGn_r":
        anchors = anchors[::-1]
    elif name != "RdYlGn":
        raise ValueError(f"unknown colour map {name!r}")
    at = np.linspace(0.0, 1.0, len(anchors))
    x = np.linspace(0.0, 1.0, 256)
    return np.round(np.column_stack([np.interp(x, at, anchors[:, k]) for k in range(3)]) * 255).astype(np.uint8)


def colour_map(name: str, values: np.ndarray) -> np.ndarray:
    """(N,) values in 0 .. 1 (clipped) -> (N, 3) uint8 RGB, as matplotlib's ``colormaps[name](values)``."""
    index = np.clip((np.asarray(values, dtype=np.float64) * 256).astype(np.int64), 0, 255)
    return _lut(name)[index]


def hex_rgb(colour: str) -> tuple[int, int, int]:
    value = colour.lstrip("#")
    return int(value[0:2], 16), int(value[2:4], 16), int(value[4:6], 16)


def _font_file() -> Optional[str]:
    """matplotlib's DejaVu Sans, located without importing matplotlib; None if it is not installed."""
    spec = importlib.util.find_spec("matplotlib")
    for folder in (spec.submodule_search_locations or []) if spec else []:
        path = Path(folder) / "mpl-data" / "fonts" / "ttf" / "DejaVuSans.ttf"
        if path.is_file():
            return str(path)
    return None


@lru_cache(maxsize=None)
def font(points: float) -> Any:
    """A Pillow font of ``points`` points at ``DPI``."""
    from PIL import ImageFont

    size = points * DPI / 72.0
    path = _font_file()
    return ImageFont.truetype(path, size) if path else ImageFont.load_default(size)


def text_width(text: str, points: float) -> float:
    return float(font(points).getlength(text))


def line_height(points: float) -> int:
    return int(round(points * DPI / 72.0 * 1.25))


def wrap(text: str, points: float, width: float) -> list[str]:
    """``text`` split at its newlines, and at spaces where a line would be wider than ``width`` pixels."""
    lines = []
    for paragraph in text.split("\n"):
        line = ""
        for word in paragraph.split(" "):
            candidate = f"{line} {word}" if line else word
            if line and text_width(candidate, points) > width:
                lines.append(line)
                line = word
            else:
                line = candidate
        lines.append(line)
    return lines


def nice_ticks(low: float, high: float, max_ticks: int) -> tuple[np.ndarray, int]:
    """(ticks within [low, high], decimals to print them with): steps of 1, 2, 2.5 or 5 x 10^k, at most
    ``max_ticks`` of them (at least 2 where the range allows)."""
    span = high - low
    if not np.isfinite(span) or span <= 0:
        return np.array([low]), 2
    exponent = int(np.floor(np.log10(span / max(max_ticks, 1))))
    for mantissa in (1.0, 2.0, 2.5, 5.0, 10.0, 20.0, 25.0, 50.0):
        step = mantissa * 10.0 ** exponent
        first, last = np.ceil(low / step - 1e-9), np.floor(high / step + 1e-9)
        if last - first + 1 <= max_ticks:
            break
    mantissa = mantissa / 10.0 if mantissa >= 10 else mantissa
    ticks = np.arange(first, last + 1) * step
    decimals = max(0, -int(np.floor(np.log10(step) + 1e-9)) + (1 if mantissa == 2.5 else 0))
    return ticks, decimals


def tick_label(value: float, decimals: int) -> str:
    text = f"{value:.{decimals}f}"
    return "0" + ("." + "0" * decimals if decimals else "") if float(text) == 0 else text.replace("-", "\u2212")


class Canvas:
    """A white RGB picture: splats and translucent boxes go into ``pixels`` (NumPy), then ``draw`` (Pillow)
    takes the lines and text; ``png()`` returns the PNG's bytes."""

    def __init__(self, width: int, height: int) -> None:
        self.width, self.height = width, height
        self.pixels = np.full((height, width, 3), 255, dtype=np.uint8)
        self._image: Any = None
        self._draw: Any = None

    # -- NumPy stage ------------------------------------------------------------------------------------------
    def _flat(self, xy: np.ndarray, box: Sequence[float]) -> np.ndarray:
        """(N, 2) pixel positions -> flat indices of those inside ``box`` (x0, y0, x1, y1), in order."""
        x0, y0, x1, y1 = box
        col = np.floor(xy[:, 0]).astype(np.int64)
        row = np.floor(xy[:, 1]).astype(np.int64)
        inside = (col >= int(x0)) & (col < int(np.ceil(x1))) & (row >= int(y0)) & (row < int(np.ceil(y1)))
        return row[inside] * self.width + col[inside], inside

    def density(self, xy: np.ndarray, box: Sequence[float], colour: tuple[int, int, int], alpha: float) -> None:
        """One-pixel dots of ``colour`` at ``alpha`` over what is there; k dots on a pixel blend k times (as
        overlapping translucent markers do), so the dense parts come out darker."""
        flat, _ = self._flat(xy, box)
        if not len(flat):
            return
        hits, counts = np.unique(flat, return_counts=True)
        keep = (1.0 - alpha) ** counts
        view = self.pixels.reshape(-1, 3)
        view[hits] = np.round(view[hits] * keep[:, None] + np.array(colour) * (1.0 - keep[:, None])).astype(np.uint8)

    def dots(self, xy: np.ndarray, box: Sequence[float], colours: np.ndarray) -> None:
        """One-pixel opaque dots, (N, 3) uint8 ``colours``; where several fall on a pixel the last one shows
        (as later markers cover earlier ones)."""
        flat, inside = self._flat(xy, box)
        if not len(flat):
            return
        hits, first_from_end = np.unique(flat[::-1], return_index=True)
        self.pixels.reshape(-1, 3)[hits] = np.asarray(colours)[inside][::-1][first_from_end]

    def veil(self, box: Sequence[float], alpha: float) -> None:
        """White at ``alpha`` over the box (x0, y0, x1, y1): a background for text over points."""
        x0, y0, x1, y1 = (int(round(v)) for v in box)
        region = self.pixels[max(y0, 0):y1, max(x0, 0):x1]
        region[...] = np.round(region * (1.0 - alpha) + 255 * alpha).astype(np.uint8)

    def image_strip(self, box: Sequence[float], rgb_row: np.ndarray) -> None:
        """Fill the box with a horizontal strip: (K, 3) uint8 colours stretched across its width."""
        x0, y0, x1, y1 = (int(round(v)) for v in box)
        pick = np.minimum((np.arange(x1 - x0) * len(rgb_row)) // max(x1 - x0, 1), len(rgb_row) - 1)
        self.pixels[y0:y1, x0:x1] = rgb_row[pick][None, :, :]

    # -- Pillow stage -----------------------------------------------------------------------------------------
    @property
    def draw(self) -> Any:
        if self._draw is None:
            from PIL import Image, ImageDraw

            self._image = Image.fromarray(self.pixels, "RGB")
            self._draw = ImageDraw.Draw(self._image)
        return self._draw

    def text(self, xy: tuple[float, float], text: str, points: float, anchor: str = "la",
             colour: tuple[int, int, int] = BLACK) -> None:
        self.draw.text(xy, text, fill=colour, font=font(points), anchor=anchor)

    def lines(self, xy: tuple[float, float], lines: Sequence[str], points: float, align: str = "m") -> None:
        """Lines one under the other from ``xy`` (their top), ``align`` "l", "m" or "r" about its x."""
        for k, line in enumerate(lines):
            self.text((xy[0], xy[1] + k * line_height(points)), line, points, anchor=f"{align}a")

    def vertical_text(self, centre: tuple[float, float], text: str, points: float) -> None:
        """Text reading upwards, centred on ``centre``."""
        from PIL import Image, ImageDraw

        face = font(points)
        left, top, right, bottom = face.getbbox(text)
        mask = Image.new("L", (int(np.ceil(right - left)) + 2, int(np.ceil(bottom - top)) + 2), 0)
        ImageDraw.Draw(mask).text((1 - left, 1 - top), text, fill=255, font=face)
        mask = mask.rotate(90, expand=True)
        self.draw  # the Pillow image exists from here on
        self._image.paste(BLACK, (int(round(centre[0] - mask.width / 2)), int(round(centre[1] - mask.height / 2))),
                          mask)

    def frame(self, box: Sequence[float]) -> None:
        x0, y0, x1, y1 = box
        self.draw.rectangle((int(np.floor(x0)) - 1, int(np.floor(y0)) - 1, int(np.ceil(x1)), int(np.ceil(y1))),
                            outline=BLACK, width=1)

    def segment(self, xy0: tuple[float, float], xy1: tuple[float, float]) -> None:
        self.draw.line((xy0, xy1), fill=BLACK, width=1)

    def png(self) -> bytes:
        from io import BytesIO

        self.draw
        buffer = BytesIO()
        # zlib level 1: 0.026 s on the 3DMatch picture against 0.043 s at Pillow's default (6), 7 % larger
        self._image.save(buffer, format="PNG", compress_level=1, dpi=(DPI, DPI))
        return buffer.getvalue()


def axes(canvas: Canvas, box: Sequence[float], xlim: tuple[float, float], ylim: tuple[float, float],
         xlabel: str, ylabel: str, points: float = 7.0) -> None:
    """A frame around ``box`` (x0, y0, x1, y1 in pixels) showing ``xlim`` by ``ylim``, outward ticks with their
    values below and left of it, and the axis labels (the y one reading upwards)."""
    x0, y0, x1, y1 = box
    canvas.frame(box)
    tick, gap = 4, 2
    xticks, xdec = nice_ticks(xlim[0], xlim[1], max(3, int((x1 - x0) / 50)))
    for value in xticks:
        x = x0 + (value - xlim[0]) / (xlim[1] - xlim[0]) * (x1 - x0)
        canvas.segment((x, y1), (x, y1 + tick))
        canvas.text((x, y1 + tick + gap), tick_label(value, xdec), points, anchor="mt")
    yticks, ydec = nice_ticks(ylim[0], ylim[1], max(3, int((y1 - y0) / 35)))
    widest = 0.0
    for value in yticks:
        y = y1 - (value - ylim[0]) / (ylim[1] - ylim[0]) * (y1 - y0)
        canvas.segment((x0 - tick - 1, y), (x0 - 1, y))
        label = tick_label(value, ydec)
        widest = max(widest, text_width(label, points))
        canvas.text((x0 - tick - gap - 1, y), label, points, anchor="rm")
    canvas.text(((x0 + x1) / 2, y1 + tick + gap + line_height(points)), xlabel, points, anchor="mt")
    canvas.vertical_text((x0 - tick - 2 * gap - widest - line_height(points) / 2, (y0 + y1) / 2), ylabel, points)
