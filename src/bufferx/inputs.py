"""The input stage (docs/ALGORITHM.md section 0): whatever a user hands us -> validated clouds in one working frame.

``as_points`` turns a path, array, torch tensor, open3d cloud or nested list into a ``CloudInput``
((N, 3) float64, finite, not a point or a line) or raises ``PointCloudError`` naming the input.
``prepare_pair`` applies it to both clouds, caps their size, checks their units and moves both by one
common offset so far-from-origin frames (UTM, ECEF) keep their precision; with ``input.units`` set it
also scales them to metres. File formats live in ``bufferx.io``.

Units. The estimation rules downstream (the voxel from sqrt(extent), its floor) are written for metres.
``check_units`` measures the median nearest-neighbour spacing and the extent of a cloud: no real scan in
metres has a median spacing of 0.4 m or more (the 77 metre-scale clouds under ../shared/data: 0.0005 to
0.27 m, bunny scans to sparse multi-beam LiDAR), while millimetre and centimetre clouds of the same
scenes do (3DMatch in mm: 6 units): measured, all 77 in mm and 63 of 77 in cm are flagged (the 14 others,
bunny and candlestick scans in cm, read as 2-3 m objects sampled every 5 mm, plausible metres). Which of
mm and cm is the likelier is a guess from the spacing alone (mm first for 63 of the 77 in mm, cm first
for 31 of the 63 flagged in cm); the warning names both. ``input.units`` "auto" (the default) applies the
likely unit, and a note says which (``units_found`` reads it back; none of the 77 metre clouds is taken
for another unit); "m" / "cm" / "mm" scale them to metres internally (the pose comes back in the input
units, ``PreparedPair.to_input_frame``); None takes them as given (as metres), and such clouds get a
warning naming the likely unit (``units_warning`` picks it out of the warnings). The working frame is in
metres then, and so are the lengths a config pins (bootstrap.voxel_size / radii / radius_cap,
solver.ransac_distance, refine.max_correspondence_distance).
"""
from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass
from typing import Any

import numpy as np

from .config import InputConfig
from .errors import ConfigError, PointCloudError
from .geometry import bounds, make_transform, pca, translate_frames
from .io import read_points
from .kernels import nearest_positive_distances
from .threads import side_by_side

__all__ = ["CloudInput", "PreparedPair", "UnitsCheck", "as_points", "cap_points", "check_units", "prepare_pair",
           "units_found", "units_warning", "UNIT_SCALES"]

# sqrt(l2 / l1) below this means the cloud is a line: no rotation about it is observable.
COLLINEAR_SPREAD_RATIO = 1e-6
# Largest |coordinate| accepted: UTM / ECEF frames (1e6-1e7 m, 1e10 in mm) fit with room to spare; beyond it
# float64 resolves less than 0.1 units and the squared distances the pipeline forms head for overflow.
MAX_ABS_COORDINATE = 1e15

# metres per unit of each ``input.units`` (None and "auto" are decided per pair)
UNIT_SCALES = {"m": 1.0, "cm": 0.01, "mm": 0.001}
_UNIT_NAMES = {"m": "metres", "cm": "centimetres", "mm": "millimetres"}
# a median point spacing at or above this (in metres) is no real scan: the metre-scale clouds under
# ../shared/data have 0.0005-0.27 m; the same scenes in cm or mm have 0.05-115 units (see the module docstring)
MAX_METRE_SPACING = 0.4
# below this (in metres) neither: 20x under the bunny's 0.5 mm, the densest real scan at hand
MIN_METRE_SPACING = 2.5e-5
# bounding-box diagonals beyond these (in metres) are no single scan or map either
MAX_METRE_EXTENT, MIN_METRE_EXTENT = 10_000.0, 0.001
# the candidate units are ranked by how close they bring the spacing to this typical metre spacing
# (geometric middle of the 0.0005-0.27 m range measured)
_TYPICAL_SPACING_M = 0.01
_SPACING_QUERIES = 2000  # evenly strided query points of the spacing estimate (no randomness)


# ---------------------------------------------------------------------------
# in-memory inputs
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class CloudInput:
    """A validated cloud: ``points`` (N, 3) float64, all finite, N >= min_points, not a point or a line.

    ``warnings`` say what hygiene changed (e.g. dropped NaN rows); ``source_label``
    says where it came from (a path, or the kind of in-memory object).
    """

    points: np.ndarray
    warnings: tuple[str, ...]
    source_label: str


def _to_array(obj: Any, name: str) -> tuple[np.ndarray, str]:
    """Anything accepted -> (array of any dtype, label); the array may alias the caller's data."""
    if isinstance(obj, (str, os.PathLike)):
        return read_points(obj), str(obj)
    if isinstance(obj, np.ndarray):
        return obj, "numpy array"
    if hasattr(obj, "detach") and hasattr(obj, "cpu"):  # torch tensor, duck-typed
        tensor = obj.detach().cpu()
        try:
            return tensor.numpy(), "torch tensor"
        except TypeError:  # e.g. bfloat16 has no numpy dtype
            return tensor.double().numpy(), "torch tensor"
    if hasattr(obj, "points"):  # open3d PointCloud (or anything with a points attribute), duck-typed
        return np.asarray(obj.points), f"{type(obj).__name__}"
    if isinstance(obj, (list, tuple)) or hasattr(obj, "__array__"):
        try:
            return np.asarray(obj), f"{type(obj).__name__}"
        except ValueError as exc:  # ragged nested lists
            raise PointCloudError(f"{name}: cannot make an (N, 3) array from the {type(obj).__name__} ({exc})") from None
    raise PointCloudError(f"{name}: unsupported input type {type(obj).__name__}; pass a file path, an (N, >=3) "
                          "array, a torch tensor, an open3d PointCloud or a nested list")


def _xyz_float64(array: np.ndarray, name: str) -> np.ndarray:
    """(N, >=3) numeric array -> a new (N, 3) float64 array (never a view of the caller's data)."""
    if array.size == 0:
        raise PointCloudError(f"{name}: the cloud is empty (shape {array.shape})")
    if array.ndim != 2 or array.shape[1] < 3:
        raise PointCloudError(f"{name}: expected an (N, >=3) array of x, y, z rows, got shape {array.shape}")
    if array.dtype.kind in "iuf":
        return np.array(array[:, :3], dtype=np.float64, copy=True)
    if array.dtype.kind in "OSU":
        try:
            return np.array(array[:, :3], dtype=np.float64, copy=True)
        except (ValueError, TypeError):
            raise PointCloudError(f"{name}: non-numeric values (dtype {array.dtype}) that do not convert to float") from None
    raise PointCloudError(f"{name}: non-numeric dtype {array.dtype}; expected integer or floating-point coordinates")


def _drop_non_finite(points: np.ndarray, name: str, min_points: int) -> tuple[np.ndarray, list[str]]:
    # the flat test first: row by row (axis=1 over three columns) is 3x slower, and most clouds are all finite
    n_dropped = 0
    if not np.isfinite(points).all():
        finite = np.isfinite(points).all(axis=1)
        n_dropped = int(len(points) - finite.sum())
    warnings = []
    if n_dropped:
        warnings.append(f"{name}: dropped {n_dropped} of {len(points)} points with NaN/Inf coordinates")
        points = points[finite]
    if len(points) < min_points:
        raise PointCloudError(f"{name}: only {len(points)} finite points remain ({n_dropped} of "
                              f"{len(points) + n_dropped} dropped with NaN/Inf coordinates); "
                              f"at least {min_points} are needed")
    return points, warnings


def _check_coordinate_range(points: np.ndarray, name: str) -> None:
    low, high = bounds(points)  # |x| is largest at a column's minimum or maximum; no (N, 3) temporary
    largest = float(max(np.abs(low).max(), np.abs(high).max()))
    if largest > MAX_ABS_COORDINATE:
        raise PointCloudError(f"{name}: coordinates reach {largest:.3g}, beyond the {MAX_ABS_COORDINATE:g} bufferx "
                              "accepts (float64 keeps under 0.1 units of resolution there); check the units, "
                              "or whether the file holds garbage")


def _check_not_degenerate(points: np.ndarray, name: str) -> None:
    low, high = bounds(points)
    extent = float((high - low).max())
    if extent == 0:
        raise PointCloudError(f"{name}: all {len(points)} points are identical (zero extent)")
    # PCA of the cloud scaled to unit extent: the ratio below is scale-free, and neither
    # huge nor subnormal coordinates can overflow or underflow the covariance
    # an evenly strided 100k points tell a line from a surface as well as all of them, faster
    sample = points[:: max(1, len(points) // 100_000)]
    eigenvalues, _ = pca((sample - points[0]) / extent)
    l1, l2 = max(eigenvalues[0], 0.0), max(eigenvalues[1], 0.0)
    ratio = np.sqrt(l2 / l1)
    if ratio < COLLINEAR_SPREAD_RATIO:
        raise PointCloudError(f"{name}: the points are collinear (spread across the line / along it = {ratio:.1e} "
                              f"< {COLLINEAR_SPREAD_RATIO:g}); registration needs a surface or a volume")


def as_points(obj: Any, *, name: str = "cloud", min_points: int = 30) -> CloudInput:
    """Validate any accepted cloud -> ``CloudInput`` with (N, 3) float64 finite points.

    Accepts a path (see ``read_points``), a numeric (N, >=3) array (extra columns
    ignored), a torch tensor, an open3d PointCloud or a nested list. Rows with
    NaN/Inf are dropped with a warning. Never modifies ``obj``. Raises
    ``PointCloudError`` naming ``name`` for a wrong shape or dtype, an empty
    cloud, fewer than ``min_points`` finite points, coordinates beyond
    ``MAX_ABS_COORDINATE``, or all-identical / collinear points.
    """
    array, label = _to_array(obj, name)
    if isinstance(obj, (str, os.PathLike)):
        name = f"{name} {label}"  # messages about a file's content name the file
    with np.errstate(all="ignore"):  # casting signalling NaNs warns; they are dropped just below
        points = _xyz_float64(array, name)
    points, warnings = _drop_non_finite(points, name, min_points)
    _check_coordinate_range(points, name)
    _check_not_degenerate(points, name)
    return CloudInput(points=points, warnings=tuple(warnings), source_label=label)


# ---------------------------------------------------------------------------
# units
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class UnitsCheck:
    """How a cloud's scale reads in metres.

    spacing: median distance from an evenly strided sample of at most 2,000 points to their nearest
    other point at a distance (duplicates skipped), in the cloud's units; extent: bounding-box diagonal, in the cloud's units;
    likely: the units ("mm", "cm") under which the spacing would be a real scan's, most plausible first,
    when as metres it is not (``metres_plausible`` False).
    """

    spacing: float
    extent: float
    likely: tuple[str, ...]

    @property
    def metres_plausible(self) -> bool:
        return self.spacing < MAX_METRE_SPACING and MIN_METRE_EXTENT <= self.extent <= MAX_METRE_EXTENT


def check_units(points: np.ndarray) -> UnitsCheck:
    """(N, 3) cloud -> UnitsCheck. Deterministic (no random draws) and cheap (one KD-tree, ~0.05 s at 300k points)."""
    points = np.asarray(points, dtype=np.float64)
    queries = points[:: max(1, len(points) // _SPACING_QUERIES)]
    low, high = bounds(points)
    extent = float(np.linalg.norm(high - low))
    # the nearest point at a distance: a point with 8 or more copies (itself included) is left out, as a
    # k = 8 nearest-neighbour query would see only the copies. A grid around the queries and not a KD-tree: for
    # 2,000 queries the tree's build dominated (32 ms against 6 ms at 313k points), same distances
    nearest = _nearest_positive(np.ascontiguousarray(points), np.ascontiguousarray(queries), extent)
    nearest = nearest[np.isfinite(nearest)]
    spacing = float(np.median(nearest)) if len(nearest) else 0.0
    likely: tuple[str, ...] = ()
    if spacing >= MAX_METRE_SPACING:
        candidates = [unit for unit in ("mm", "cm") if spacing * UNIT_SCALES[unit] < MAX_METRE_SPACING]
        likely = tuple(sorted(candidates, key=lambda u: abs(math.log(spacing * UNIT_SCALES[u] / _TYPICAL_SPACING_M))))
    return UnitsCheck(spacing, extent, likely)


def _nearest_positive(points: np.ndarray, queries: np.ndarray, extent: float) -> np.ndarray:
    """``kernels.nearest_positive_distances`` (k = 8) for every query (Q,): first with cells of about twice a
    surface's spacing (extent / sqrt(N)), then 4x coarser for the queries they left unsettled (sparse regions)."""
    cell = 2.4 * extent / math.sqrt(len(points)) if extent > 0.0 else 1.0
    cell = max(cell, extent / 2.0**20)  # the packed cell index fits in int64
    nearest = np.full(len(queries), np.nan)
    todo = np.arange(len(queries))
    while len(todo):
        nearest[todo] = nearest_positive_distances(points, queries[todo], min(8, len(points)), cell)
        todo = todo[np.isnan(nearest[todo])]
        cell *= 4.0
    return nearest


def _pair_units_check(checks: list[UnitsCheck]) -> UnitsCheck:
    """The pair's check from its clouds' checks: the denser cloud's spacing (a sparse sensor beside a dense one
    is no sign of other units; both clouds in mm are) and the larger extent."""
    denser = min(checks, key=lambda c: c.spacing)
    return UnitsCheck(denser.spacing, max(c.extent for c in checks), denser.likely)


def _as_metres(check: UnitsCheck, scale: float) -> str:
    return f"a {_length_text(check.extent * scale)} scene sampled every {_length_text(check.spacing * scale)}"


def _length_text(metres: float) -> str:
    for unit, size, shown_from in (("km", 1000.0, 1000.0), ("m", 1.0, 0.01), ("mm", 0.001, 1e-5)):
        if metres >= shown_from:
            return f"{metres / size:.3g} {unit}"
    return f"{metres * 1e6:.3g} µm"


def _units_findings(check: UnitsCheck, units: str | None) -> tuple[float, str | None, list[str], list[str]]:
    """``input.units`` and the check -> (metres per input unit, the unit applied or None, warnings, notes).

    Warnings only where the user can act: clouds that do not look like metres while ``units`` is None
    (pass the unit, or units='m' to confirm metres), clouds that come out smaller than any real scan
    (an explicit unit that is wrong, or clouds to scale). What "auto" chose is a note.
    """
    if units is not None and units != "auto" and units not in UNIT_SCALES:
        raise ConfigError(f"input.units must be one of {[*UNIT_SCALES, 'auto']} or None, got {units!r}")
    observed = f"median point spacing {check.spacing:.3g} units over a {check.extent:,.4g}-unit extent"
    if units in UNIT_SCALES:
        scale = UNIT_SCALES[units]
        if check.extent * scale < MIN_METRE_EXTENT or 0 < check.spacing * scale < MIN_METRE_SPACING:
            return scale, units, [f"with units='{units}' the clouds are {_as_metres(check, scale)} ({observed}), "
                                  "smaller than any real scan: check input.units"], []
        return scale, units, [], []
    applied = None if units is None else "m"  # what None / "auto" apply when the clouds look like metres
    if check.metres_plausible:
        return 1.0, applied, [], [] if units is None else [f"{_AUTO_NOTE} taken as metres ({observed})"]
    if check.extent < MIN_METRE_EXTENT:
        return 1.0, applied, [
            f"the clouds span {_length_text(check.extent)} as metres (bounding-box diagonal), smaller than any "
            "real scan; the voxel rule assumes metres: scale them or pin bootstrap.voxel_size"], []
    if units == "auto" and check.likely:
        unit = check.likely[0]
        return UNIT_SCALES[unit], unit, [], [
            f"{_AUTO_NOTE} the clouds look like {_UNIT_NAMES[unit]} ({observed}), registered as "
            f"{_UNIT_NAMES[unit]}: {_as_metres(check, UNIT_SCALES[unit])}"]
    if check.likely:
        first, *others = check.likely
        also = "".join(f", units='{u}' for {_UNIT_NAMES[u]}" for u in others)
        look = f"look like {_UNIT_NAMES[first]}, not metres"
        advice = (f"Pass units='{first}' (CLI --units {first}; config input.units){also}, or units='m' if they are "
                  "metres (silences this)")
    else:
        look = "do not look like metres"
        advice = ("If they are not metres, pass their unit (units='cm' or 'mm'; CLI --units); units='m' confirms "
                  "metres and silences this; or pin bootstrap.voxel_size")
    return 1.0, applied, [f"the clouds {look}: {observed}, which as metres would be {_as_metres(check, 1.0)}; the "
                          f"voxel and radius rules assume metres. {advice}"], []


# How the notes and warnings above begin, read back by ``units_found`` and ``units_warning`` (the PNG's
# title, the plain-words verdict): the texts and their readers in one place.
_AUTO_NOTE = "input.units = 'auto':"
_AUTO_FOUND = re.compile(re.escape(_AUTO_NOTE) + r" the clouds look like (\w+) ")
_UNITS_WARNING = re.compile(r"^(with units='\w+' the clouds are |the clouds span |the clouds (look like \w+, not "
                            r"metres|do not look like metres): )")


def units_found(notes: Any) -> str | None:
    """The unit ("cm", "mm") that ``input.units`` "auto" found in a result's or PreparedPair's ``notes``,
    None when it took the clouds as metres or did not run."""
    names = {name: unit for unit, name in _UNIT_NAMES.items()}
    for note in notes or ():
        match = _AUTO_FOUND.match(str(note))
        if match and match.group(1) in names:
            return names[match.group(1)]
    return None


def units_warning(warnings: Any) -> str | None:
    """The units warning among ``warnings`` (clouds that do not look like metres, or come out smaller than
    any real scan), None when there is none."""
    return next((str(w) for w in warnings or () if _UNITS_WARNING.match(str(w))), None)


# ---------------------------------------------------------------------------
# the pair
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class PreparedPair:
    """Validated clouds in the working frame: ``(original - offset) * scale``.

    source (N, 3), target (M, 3); offset (3,) in the input units; scale: metres per input unit
    (1.0 unless ``input.units`` named another unit); units: the unit applied ("m", "cm", "mm"), None
    when the clouds were taken as given; num_points: finite points of each before any cap;
    spacing: the denser cloud's median point spacing, in the input units (``check_units``).
    warnings: what the user should act on; notes: what was decided for them (informational).
    """

    source: np.ndarray
    target: np.ndarray
    offset: np.ndarray
    num_points: tuple[int, int]
    warnings: tuple[str, ...]
    scale: float = 1.0
    units: str | None = None
    notes: tuple[str, ...] = ()
    spacing: float = 0.0

    @property
    def sensor_origin(self) -> np.ndarray:
        """Both sensors sit at their own frame's origin, i.e. at -offset * scale in the working frame."""
        return -self.offset * self.scale

    def to_input_frame(self, T_work: np.ndarray) -> np.ndarray:
        """A pose (4, 4) between the working frames -> the same pose between the input frames, in the
        input units: the translation scaled back, then the common offset undone."""
        T_work = np.asarray(T_work, dtype=np.float64)
        if self.scale == 1.0:
            return translate_frames(T_work, self.offset)
        return translate_frames(make_transform(T_work[:3, :3], T_work[:3, 3] / self.scale), self.offset)

    def to_working_frame(self, T_input: np.ndarray) -> np.ndarray:
        """The inverse of ``to_input_frame``: a pose (4, 4) between the input frames -> between the working
        frames (the common offset subtracted, the translation scaled to metres)."""
        T = translate_frames(np.asarray(T_input, dtype=np.float64), -self.offset)
        return make_transform(T[:3, :3], T[:3, 3] * self.scale)

    def to_input_length(self, length: float) -> float:
        """A length in the working frame (a voxel, a radius) -> input units."""
        return float(length) / self.scale


def prepare_pair(
    source: Any, target: Any, cfg: InputConfig, rng: np.random.Generator, *, target_is_source: bool = False,
    units_from_target: bool = False,
) -> PreparedPair:
    """docs/ALGORITHM.md section 0: finite rows, point caps, units, a common offset for far-from-origin frames.

    ``target_is_source``: the source stands in for both sides (``bufferx inspect`` of one
    cloud); ``target`` is then ignored and the file is read once. The units check draws no
    random numbers, so the pipeline's stream is the same with and without it.
    ``units_from_target``: the units check looks at the target alone (``scale="estimate"``: the
    source's scale is what is unknown); its unit applies to both clouds.
    """
    roles = (("source", source),) if target_is_source else (("source", source), ("target", target))
    clouds = side_by_side(lambda role: as_points(role[1], name=role[0], min_points=cfg.min_points), roles)
    src_in, tgt_in = clouds[0], clouds[-1]
    warnings = [warning for cloud in clouds for warning in cloud.warnings]
    src = cap_points(src_in.points, cfg.max_points, "source", rng, warnings)  # the draws in a fixed order
    tgt = src if target_is_source else cap_points(tgt_in.points, cfg.max_points, "target", rng, warnings)
    checked = (tgt,) if units_from_target else (src,) if target_is_source else (src, tgt)
    check = _pair_units_check(side_by_side(check_units, checked))
    scale, units, unit_warnings, notes = _units_findings(check, cfg.units)
    warnings += unit_warnings
    offset = tgt.mean(axis=0) if cfg.subtract_offset else np.zeros(3)
    src, tgt = src - offset, tgt - offset
    if scale != 1.0:
        src, tgt = src * scale, tgt * scale
    return PreparedPair(src, tgt, offset, (len(src_in.points), len(tgt_in.points)), tuple(warnings),
                        scale=scale, units=units, notes=tuple(notes), spacing=check.spacing)


def cap_points(points: np.ndarray, cap: int, name: str, rng: np.random.Generator, warnings: list[str]) -> np.ndarray:
    if len(points) <= cap:
        return points
    keep = np.sort(rng.choice(len(points), size=cap, replace=False))
    warnings.append(f"{name}: randomly kept {cap:,} of {len(points):,} points (input.max_points cap)")
    return points[keep]
