"""Pictures that need no display: a before/after PNG (drawn by ``bufferx.tools.raster``: NumPy and Pillow).

The PNG is made to judge a registration at a glance: its two views come from the target's
own shape (principal axes: the view along the axis of least spread, which looks down on a
floor plan or straight at an RGB-D fragment whatever its frame, and a side view), the target
is grey and the source is coloured by its distance to the nearest target point, green within
a tolerance of 1 % of the scene's size (in the clouds' units, stated in the legend) and red from
twice it, so misaligned parts stand out in the "after" column; each column states the share of the
source's surface within that tolerance; the views zoom to the source. The title carries the
verdict and the confidence. The interactive 3D page lives in ``bufferx.tools.viewer``; both use the
subsampling defined here, and the page the role colours.
"""
from __future__ import annotations

import textwrap
from pathlib import Path
from typing import Any, Optional

import numpy as np

from ..errors import require
from ..geometry import transform_points

# One colour per role in the HTML viewer (matplotlib's tab:blue / tab:orange / tab:green).
CLOUD_COLOURS_RGB = {
    "target": (31, 119, 180),
    "aligned": (255, 127, 14),  # the source moved into the target frame by T_target_source
    "source": (44, 160, 44),  # the source as given, in its own frame
}

TARGET_GREY = "#9a9a9a"
# The fit tolerance of the pictures: this share of the smaller cloud's bounding-box diagonal (fit_tolerance).
# Measured (the share of the source's surface within it, surface_within), reference pose vs identity: the demo
# pair 0.94 vs 0.85, 3DMatch 4 -> 0 0.53 vs 0.07, KITTI 10 -> 0 0.97 vs 0.71, bunny 000 -> 045 0.89 vs 0.12;
# the share of points within 2.5 voxels it replaced fell from 0.52 (identity) to 0.44 (right) on the demo pair.
FIT_TOLERANCE_FRACTION = 0.01
# The source's colour scale: distance to the nearest target point, 0 .. DISTANCE_SCALE_TOLERANCES tolerances
# (farther points take the top colour): green within the tolerance, red from twice it.
DISTANCE_SCALE_TOLERANCES = 2.0
DISTANCE_COLOURMAP = "RdYlGn_r"
_KD_TREE_MAX_POINTS = 500_000


def thin_points(points: np.ndarray, limit: int, rng: np.random.Generator) -> np.ndarray:
    """(N, 3) -> at most ``limit`` rows, a uniform random subset in the original order."""
    if len(points) <= limit:
        return points
    return points[np.sort(rng.choice(len(points), limit, replace=False))]


def registration_title(result: Any, source_label: str = "source", target_label: str = "target") -> str:
    """Two to four lines for a picture of ``result`` (a RegistrationResult): the inputs, the verdict
    and confidence (and the unit ``input.units`` "auto" found, when not metres: lengths are in the
    input units), inlier count and voxel size, and (when unsuccessful) why, in plain words, a units
    warning first; a units warning on a success too."""
    from ..inputs import units_found
    from .explain import inlier_summary, plain_reason, units_problem

    verdict = "success" if result.success else "not successful"
    found = units_found(getattr(result, "notes", ()))
    lines = [f"bufferx: {source_label} -> {target_label}: {verdict}, confidence {result.confidence:.2f}"
             + (f", units: {found} (found)" if found else ""),
             f"{inlier_summary(result)}, estimated voxel {result.voxel_size:.4g}" + (f" {found}" if found else "")]
    if not result.success:
        lines += textwrap.wrap(plain_reason(result), 150)
    elif units_problem(result):
        lines += textwrap.wrap(f"Units: {units_problem(result)}.", 150)
    return "\n".join(lines)


def principal_axes(points: np.ndarray) -> np.ndarray:
    """(3, 3) rows e1, e2, e3: the directions of largest to smallest spread of ``points`` (N, 3).

    Signs are fixed so the result is reproducible (e1 and e3 point along the positive side of the
    world axis they are closest to) and right-handed (e2 = e3 x e1), so a projection is never a
    mirror image. Fewer than 3 points or a degenerate cloud: the world axes.
    """
    points = np.asarray(points, dtype=np.float64)
    if len(points) < 3:
        return np.eye(3)
    centred = points - points.mean(axis=0)
    values, vectors = np.linalg.eigh(centred.T @ centred / len(points))
    if not np.isfinite(values).all() or values[-1] <= 0:
        return np.eye(3)
    axes = vectors[:, ::-1].T.copy()  # rows: largest spread first
    for k in (0, 2):
        if axes[k][np.argmax(np.abs(axes[k]))] < 0:
            axes[k] = -axes[k]
    axes[1] = np.cross(axes[2], axes[0])
    return axes


def distances_to(points: np.ndarray, reference: np.ndarray, rng: Optional[np.random.Generator] = None) -> np.ndarray:
    """(N,) distance of each of ``points`` (N, 3) to its nearest point of ``reference`` (M, 3); inf if M = 0."""
    from scipy.spatial import cKDTree

    if len(reference) == 0:
        return np.full(len(points), np.inf)
    reference = thin_points(reference, _KD_TREE_MAX_POINTS, rng or np.random.default_rng(0))
    return cKDTree(reference).query(points, k=1)[0] if len(points) else np.zeros(0)


def _xyz(points: Any) -> np.ndarray:
    """(N, >=3) -> (N, 3) float64; an empty cloud -> (0, 3)."""
    array = np.asarray(points, dtype=np.float64)
    return np.zeros((0, 3)) if array.size == 0 else array.reshape(len(array), -1)[:, :3]


def _axis_text(axis: np.ndarray) -> str:
    return "(" + ", ".join(f"{v:+.2f}" for v in axis) + ")"


def fit_tolerance(source: np.ndarray, target: np.ndarray) -> float:
    """The length a right pose brings the source within of the target: ``FIT_TOLERANCE_FRACTION`` of the
    smaller bounding-box diagonal of the two clouds (the same units), so a small source inside a big
    target is judged at its own scale. 1.0 for empty or degenerate clouds."""
    # per coordinate on a (3, N) copy: a reduction along axis 0 of (N, 3) is 8 times slower (0.03 s on 3DMatch)
    rows = [np.ascontiguousarray(c.T) for c in (source, target) if len(c)]
    diagonals = [float(np.linalg.norm(r.max(axis=1) - r.min(axis=1))) for r in rows]
    diagonals = [d for d in diagonals if np.isfinite(d) and d > 0]
    return FIT_TOLERANCE_FRACTION * min(diagonals) if diagonals else 1.0


def _cell_centres(points: np.ndarray, cell: float) -> np.ndarray:
    """The centroids of the points in each occupied cube of side ``cell``: the surface at even density."""
    if len(points) == 0:
        return points
    keys = np.floor(points / cell).astype(np.int64)
    keys -= keys.min(axis=0)
    span = keys.max(axis=0) + 1
    # one int64 key per cell: np.unique on rows (axis=0) sorts structured rows, several times slower
    packed = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
    _, inverse = np.unique(packed, return_inverse=True)
    inverse = inverse.ravel()
    cells = int(inverse.max()) + 1
    sums = np.column_stack([np.bincount(inverse, weights=points[:, k], minlength=cells) for k in range(3)])
    return sums / np.bincount(inverse, minlength=cells)[:, None]


def surface_within(points: np.ndarray, target: np.ndarray, tolerance: float) -> float:
    """Share of the surface of ``points`` (N, 3) within ``tolerance`` of ``target`` (M, 3): both clouds
    reduced to the centroids of their occupied cells of side tolerance / 2, the share of the source's cells
    with a target cell within ``tolerance``. Counting cells, not points, keeps what a scanner samples densely
    (the ground next to a LiDAR, returns stuck at the sensor's origin) from outweighing the rest of the scene:
    on consecutive LiDAR scans those overlap best with no motion at all. 0 when either cloud is empty."""
    if len(points) == 0 or len(target) == 0:
        return 0.0
    return _SurfaceShare(target, tolerance)(points)


class _SurfaceShare:
    """``surface_within`` against one target for many sources: the target's cells and their tree built once."""

    def __init__(self, target: np.ndarray, tolerance: float) -> None:
        from scipy.spatial import cKDTree

        self.cell, self.tolerance = tolerance / 2.0, tolerance
        self.tree = (cKDTree(_cell_centres(target, self.cell), balanced_tree=False, compact_nodes=False)
                     if len(target) else None)

    def __call__(self, points: np.ndarray) -> float:
        if self.tree is None or len(points) == 0:
            return 0.0
        # the search stops past the tolerance (the bound is exclusive: the next float up keeps "<=")
        bound = float(np.nextafter(self.tolerance, np.inf))
        distances = self.tree.query(_cell_centres(points, self.cell), k=1, distance_upper_bound=bound)[0]
        return float(np.mean(distances <= self.tolerance))


def _length(value: float, unit: Optional[str]) -> str:
    return f"{value:.3g} {unit}" if unit else f"{value:.3g} (the clouds' units)"


def _view_limits(points_2d: list[np.ndarray], margin: float) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) (2,) of the 1st-99th percentile box of the given 2D point sets together, plus ``margin``
    and 5 % a side: the views zoom to the source, not to a much larger target."""
    lows, highs = [], []
    for pts in points_2d:
        if len(pts):
            lows.append(np.percentile(pts, 1, axis=0))
            highs.append(np.percentile(pts, 99, axis=0))
    if not lows:
        return np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    low, high = np.min(lows, axis=0), np.max(highs, axis=0)
    pad = margin + 0.05 * (high - low)
    return low - pad, high + pad


def _nice_exaggeration(needed: float) -> float:
    """The smallest of 1, 2, 5, 10, 20, 50, ... at least ``needed`` (a vertical exaggeration of a side view)."""
    factor = 1.0
    while factor < needed:
        for step in (2.0, 2.5, 2.0):  # 1, 2, 5, 10, 20, 50, ...
            factor *= step
            if factor >= needed:
                break
    return factor


def require_plotting() -> Any:
    """Check what the PNG needs, the ``viz`` extra (matplotlib, whose DejaVu Sans the text is set in, and the
    Pillow it brings, which draws it), without importing matplotlib (0.2-0.3 s): the same error, naming
    matplotlib and ``pip install 'bufferx[viz]'``, when it is missing. Returns ``PIL.Image``."""
    import importlib.util

    if importlib.util.find_spec("matplotlib") is None:
        require("matplotlib", "viz", "Plotting")  # raises MissingDependencyError with the pip hint
    return require("PIL.Image", "viz", "Plotting")


# The picture: 11 x 9 inches at 110 dpi, text sizes in points (as the matplotlib figure it replaces).
_WIDTH, _HEIGHT = 1210, 990


def plot_registration(
    path: str | Path,
    source: np.ndarray,
    target: np.ndarray,
    T_target_source: np.ndarray,
    *,
    title: str = "",
    voxel_size: Optional[float] = None,
    max_points: int = 30_000,
    tolerance: Optional[float] = None,
    unit: Optional[str] = None,
) -> Path:
    """Write the before/after PNG (1210 x 990) atomically; returns the path.

    source (N, 3) in its own frame, target (M, 3), T_target_source (4, 4) maps source into target;
    each cloud thinned to ``max_points`` (a fixed-seed subset: the same inputs give the same picture). Two
    views from the target's principal axes (along its thinnest axis; a side view, its vertical exaggerated,
    and said so, when the scene is flat), zoomed to the source (after: where it was moved to; before: that
    and where it was given). The target grey (darker where denser); the source coloured by its distance to
    the nearest target point, green within ``tolerance`` (default ``fit_tolerance``: 1 % of the smaller
    cloud's diagonal), red from twice that, the nearest drawn on top; each panel states the share of the
    source's surface within the tolerance (``surface_within``). ``unit``: the unit the clouds are in, for
    the legend ("m"; None: "the clouds' units"). ``voxel_size`` is kept for callers and shown in the legend;
    the scale no longer counts in voxels (1.6-6 cm on LiDAR: a right pose came out red). Drawn by
    ``bufferx.tools.raster`` (NumPy and Pillow; why not matplotlib: its docstring), no display needed.
    """
    from scipy.spatial import cKDTree

    from ..io import atomic_write  # the package's one atomic writer (temp file in the folder, os.replace)
    from . import raster

    require_plotting()
    rng = np.random.default_rng(0)
    full_target = _xyz(target)
    full_source = _xyz(source)
    src = thin_points(full_source, max_points, rng)
    tgt = thin_points(full_target, max_points, rng)
    aligned = transform_points(np.asarray(T_target_source, dtype=np.float64), src)
    tol = float(tolerance) if tolerance and np.isfinite(tolerance) and tolerance > 0 else fit_tolerance(
        full_source, full_target)
    axes3 = principal_axes(tgt if len(tgt) else aligned)
    centre = tgt.mean(axis=0) if len(tgt) else (aligned.mean(axis=0) if len(aligned) else np.zeros(3))
    panels = (("before (source as given)", src), ("after (source moved by T_target_source)", aligned))

    tgt_2d = (tgt - centre) @ axes3.T
    panel_2d = [(moved - centre) @ axes3.T for _, moved in panels]
    # per view (plan: e1, e2; side: e1, e3): limits zoomed to the source; the before column also shows
    # where the source was given, the after column where it went
    limits = {}
    for col in range(2):
        shown = [panel_2d[1]] if col == 1 else [panel_2d[0], panel_2d[1]]
        for a, b in ((0, 1), (0, 2)):
            low, high = _view_limits([p[:, [a, b]] for p in shown], 2 * tol)
            limits[col, b] = (low, high)
    # the side view's vertical exaggeration: at least a third as tall as wide (one factor for both columns)
    widths = [limits[col, 2][1][0] - limits[col, 2][0][0] for col in range(2)]
    heights = [limits[col, 2][1][1] - limits[col, 2][0][1] for col in range(2)]
    exaggeration = _nice_exaggeration(max(w / 3.0 / max(h, 1e-12) for w, h in zip(widths, heights)))
    plan_ratio = float(np.clip(max((limits[c, 1][1][1] - limits[c, 1][0][1]) / max(w, 1e-12)
                                   for c, w in zip(range(2), widths)), 0.45, 1.3))
    side_ratio = float(np.clip(max(h * exaggeration / max(w, 1e-12) for w, h in zip(widths, heights)), 0.3, 1.0))
    views = ((f"view along the target's thinnest axis {_axis_text(axes3[2])}", 0, 1, 1.0),
             (f"side view, along {_axis_text(axes3[1])}"
              + (f", vertical x{exaggeration:g}" if exaggeration > 1 else ""), 0, 2, exaggeration))

    # one tree of the target for both panels' distances (built unbalanced: half the time, the same answers),
    # one of its cells for both shares
    target_tree = (cKDTree(thin_points(full_target, _KD_TREE_MAX_POINTS, rng), balanced_tree=False,
                           compact_nodes=False) if len(full_target) else None)
    surface_share = _SurfaceShare(full_target, tol)
    colours, shares = [], []
    for col, (label, moved) in enumerate(panels):
        # distances past the colour scale's end all get its last colour: the search stops there (a source
        # given far from the target would otherwise search the whole tree for every point)
        in_tol = (target_tree.query(moved, k=1, distance_upper_bound=DISTANCE_SCALE_TOLERANCES * tol)[0]
                  if target_tree is not None and len(moved) else np.full(len(moved), np.inf)) / tol
        # nearest drawn last, on top: the parts outside the overlap (far from any target point) never hide the fit
        order = np.argsort(-in_tol, kind="stable")
        panel_2d[col] = panel_2d[col][order]
        colours.append(raster.colour_map(DISTANCE_COLOURMAP, np.minimum(in_tol[order], DISTANCE_SCALE_TOLERANCES)
                                         / DISTANCE_SCALE_TOLERANCES))
        shares.append(surface_share(moved))

    voxel = (f"; estimated voxel {voxel_size:.4g}" if voxel_size and np.isfinite(voxel_size) and voxel_size > 0
             else "")
    caption = raster.wrap(
        f"source colour: distance to the nearest target point in {unit or 'the clouds units'} (green: within "
        f"{_length(tol, unit)}, 1 % of the scene's diagonal; red: misaligned or outside the overlap{voxel}); "
        f"target in grey", 8, _WIDTH - 80)
    title_lines = raster.wrap(title, 10, _WIDTH - 40) if title else []
    line = raster.line_height
    # the layout, top to bottom, in pixels: the title, two rows of panels (each: its title lines, the axes,
    # their tick labels and label), the colour bar with its ticks and caption
    bar = (0.2 * _WIDTH, 0.0, 0.8 * _WIDTH, 0.0)
    bar_y1 = _HEIGHT - 10 - len(caption) * line(8) - 4 - line(7) - 6
    bar = (bar[0], bar_y1 - 16, bar[2], bar_y1)
    title_rows = (2, 1)  # each row's panel title lines
    above = [n * line(9) + 6 for n in title_rows]
    below = 4 + 2 + 2 * line(7) + 12
    left_gutter, right_gutter = 78, 22
    top = 10 + len(title_lines) * line(10) + 10
    free = max(bar[1] - 22 - top - sum(above) - 2 * below, 100)
    row_heights = [free * r / (plan_ratio + side_ratio) for r in (plan_ratio, side_ratio)]
    cell_width = _WIDTH / 2 - left_gutter - right_gutter
    boxes = {}
    for row, (_, _, b, aspect) in enumerate(views):
        cell_top = top + sum(above[:row + 1]) + sum(row_heights[:row]) + row * below
        for col in range(2):
            (x0, y0), (x1, y1) = limits[col, b]
            box_ratio = (y1 - y0) * aspect / max(x1 - x0, 1e-12)  # height / width on the page
            w = min(cell_width, row_heights[row] / box_ratio)
            h = w * box_ratio
            bx0 = col * _WIDTH / 2 + left_gutter + (cell_width - w) / 2  # centred in its cell, as matplotlib's
            by0 = cell_top + (row_heights[row] - h) / 2
            boxes[row, col] = (bx0, by0, bx0 + w, by0 + h)

    def to_pixels(xy: np.ndarray, box: tuple, lim: tuple) -> np.ndarray:
        (x0, y0), (x1, y1) = lim
        return np.column_stack([box[0] + (xy[:, 0] - x0) / (x1 - x0) * (box[2] - box[0]),
                                box[1] + (y1 - xy[:, 1]) / (y1 - y0) * (box[3] - box[1])])

    share_text = {col: raster.wrap(f"{shares[col]:.0%} of the source's surface within {_length(tol, unit)} of the "
                                   f"target", 8, boxes[0, col][2] - boxes[0, col][0] - 12) for col in range(2)}
    pad = 3

    def share_corner(col: int) -> tuple[float, float]:
        x0, y0, x1, y1 = boxes[0, col]
        return x0 + 0.01 * (x1 - x0) + pad, y0 + 0.01 * (y1 - y0) + pad

    # the points and what lies under text, in NumPy ...
    canvas = raster.Canvas(_WIDTH, _HEIGHT)
    for (row, col), box in boxes.items():
        a, b = views[row][1], views[row][2]
        canvas.density(to_pixels(tgt_2d[:, [a, b]], box, limits[col, b]), box, raster.hex_rgb(TARGET_GREY), 0.6)
        canvas.dots(to_pixels(panel_2d[col][:, [a, b]], box, limits[col, b]), box, colours[col])
    for col in range(2):
        tx, ty = share_corner(col)
        text_w = max(raster.text_width(text, 8) for text in share_text[col])
        canvas.veil((tx - pad, ty - pad, tx + text_w + pad, ty + len(share_text[col]) * line(8) + pad), 0.8)
    canvas.image_strip(bar, raster.colour_map(DISTANCE_COLOURMAP, np.linspace(0.0, 1.0, 256)))
    # ... then the lines and text, by Pillow
    canvas.lines((_WIDTH / 2, 10), title_lines, 10)
    for (row, col), box in boxes.items():
        view, _, b, _ = views[row]
        (x0, y0), (x1, y1) = limits[col, b]
        raster.axes(canvas, box, (x0, x1), (y0, y1), f"along e1 {_axis_text(axes3[0])}",
                    f"along {'e2' if b == 1 else 'e3'} {_axis_text(axes3[b])}")
        canvas.lines(((box[0] + box[2]) / 2, box[1] - 4 - title_rows[row] * line(9)),
                     [panels[col][0], view] if row == 0 else [view], 9)
    for col in range(2):
        canvas.lines(share_corner(col), share_text[col], 8, align="l")
    # the colour bar: 0 .. DISTANCE_SCALE_TOLERANCES tolerances, in the clouds' units
    canvas.frame(bar)
    ticks = [0.0, 0.5, 1.0, 1.5, DISTANCE_SCALE_TOLERANCES]
    for t, text in zip(ticks, [f"{t * tol:.3g}" for t in ticks[:-1]] + [f">= {ticks[-1] * tol:.3g}"]):
        x = bar[0] + t / DISTANCE_SCALE_TOLERANCES * (bar[2] - bar[0])
        canvas.segment((x, bar[3]), (x, bar[3] + 4))
        canvas.text((x, bar[3] + 6), text, 7, anchor="mt")
    canvas.lines((_WIDTH / 2, bar[3] + 6 + line(7) + 4), caption, 8)
    path = Path(path)
    atomic_write(path, canvas.png())
    return path
