"""Step 1 of ``bufferx align``: the settings every pair of a set shares, in ``DIR/settings.json``.

Every scan is read once for its shape; the voxel size is the median of the scans' own voxel sizes
(docs/ALGORITHM.md section 1.1), the patch radii come from the median-size scan, the mode (LRF / gravity) is gravity
only if every scan is disc-like and level. These are pinned in the configuration of every pair, and
clouds are registered in their own frames (``input.subtract_offset`` off), so a scan's features depend
on the scan alone and the feature cache can reuse them in every pair the scan is in, as source or as
target. A rerun reads the file back; a folder holding other scans or settings is refused.

Units (``config.input.units``, ``--units``): one unit for the whole set, decided here ("auto": by the
densest scan's point spacing, the rule a pair uses) and pinned in every pair. The voxel and radii are
found on the scans in metres, as a single registration finds them, and kept in ``settings.json`` in
the scans' units (``scale``: metres per unit), the units of the map and the graph.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from ...config import BufferXConfig
from ...errors import ConfigError, InputFileError
from .scans import ScanStore

__all__ = ["SETTINGS_VERSION", "load_or_make_settings", "pair_config", "set_settings"]

SETTINGS_VERSION = 1


def set_settings(store: ScanStore, cfg: BufferXConfig, seed: int) -> dict[str, Any]:
    """Voxel, radii, mode shared by all pairs, plus each scan's centre and bounding-box diagonal."""
    from ... import bootstrap as B
    from ...patch_radii import estimate_radii
    from ...sampling import voxel_downsample

    bcfg = cfg.bootstrap
    scale, units = set_units(cfg.input.units, store)

    def metres(points: np.ndarray) -> np.ndarray:
        return points if scale == 1.0 else points * scale

    rng = np.random.default_rng([seed, 7])
    voxels, modes, centres, diagonals, counts = [], [], [], [], []
    for i in range(len(store)):
        points = store.load(i)
        shape = B.analyse_shape(metres(points), bcfg.sample_ratio, rng, name=store.refs[i].name)
        voxels.append(B.voxel_size_from_shape(shape, bcfg))
        modes.append(B.choose_mode(shape, shape, bcfg))
        centres.append(points.mean(axis=0).tolist())
        diagonals.append(float(np.linalg.norm(np.ptp(points, axis=0))))
        counts.append(len(points))
    voxel = float(bcfg.voxel_size) if bcfg.voxel_size is not None else float(np.median(voxels))
    if bcfg.radii is not None:
        radii = [float(r) for r in bcfg.radii]
    else:
        median_scan = int(np.argsort(counts)[len(counts) // 2])
        dense = voxel_downsample(metres(store.load(median_scan)), voxel)
        free = estimate_radii(dense, bcfg.scale_shares_percent, bcfg.radius_queries, rng, min_neighbours=1,
                              count_sample=bcfg.radius_sample_points)
        cap = B.radius_cap(bcfg, voxel)
        radii = [float(r if cap is None else min(r, cap)) for r in free]
    mode = "gravity" if all(m == "gravity" for m in modes) else "lrf"
    # found in metres, kept in the scans' units
    return {"version": SETTINGS_VERSION, "voxel_size": voxel / scale, "radii": [r / scale for r in radii],
            "mode": mode, "seed": seed, "scan_voxels": [v / scale for v in voxels], "centres": centres,
            "diagonals": diagonals, "num_points": counts, "median_diagonal": float(np.median(diagonals)),
            "units": units, "scale": scale}


def set_units(units: str | None, store: ScanStore) -> tuple[float, str | None]:
    """``input.units`` for the whole set -> (metres per scan unit, the unit every pair is pinned to or None)."""
    from ...inputs import UNIT_SCALES, UnitsCheck, _units_findings, check_units

    if units is None:
        return 1.0, None
    if units == "auto":  # the pair rule on the set: the densest scan's spacing, the largest extent
        checks = [check_units(store.load(i)) for i in range(len(store))]
        denser = min(checks, key=lambda c: c.spacing)
        scale, units, _, _ = _units_findings(UnitsCheck(denser.spacing, max(c.extent for c in checks),
                                                        denser.likely), "auto")
        return scale, units or "m"
    if units not in UNIT_SCALES:
        raise ConfigError(f"input.units must be one of {[*UNIT_SCALES, 'auto']} or None, got {units!r}")
    return UNIT_SCALES[units], units


def pair_config(cfg: BufferXConfig, settings: dict[str, Any]) -> BufferXConfig:
    """``cfg`` with the set's voxel, radii (in metres), mode and unit pinned and clouds kept in their own frames."""
    # the set's unit pinned as settings.json has it; None (a set made with input.units None): as given, as then
    scale, units = settings.get("scale", 1.0), settings.get("units")
    return cfg.replace(input={"subtract_offset": False, "units": units},
                       bootstrap={"voxel_size": settings["voxel_size"] * scale,
                                  "radii": tuple(r * scale for r in settings["radii"]),
                                  "gravity_aligned": settings["mode"] == "gravity"})


def load_or_make_settings(out_dir: Path | None, store: ScanStore, cfg: BufferXConfig, seed: int,
                          names: list[str], preset: str | None) -> dict[str, Any]:
    """The settings of ``out_dir/settings.json`` when they are this set's, else new ones (written there).
    ``preset``: the preset's name, recorded (None when a configuration was given)."""
    from ...io import atomic_write

    path = out_dir / "settings.json" if out_dir else None
    fingerprint = {"names": names, "seed": seed, "bootstrap": cfg.bootstrap.__dict__.__repr__()}
    if cfg.input.units not in (None, "auto"):  # "auto", the default, resumes the folders made before it was
        fingerprint["units"] = cfg.input.units  # (their settings.json pins the unit they were made with)
    if path is not None and path.exists():
        try:
            saved = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise InputFileError(f"{path}: cannot read it to resume: {exc}") from None
        if saved.get("fingerprint") == fingerprint and saved.get("version") == SETTINGS_VERSION:
            return saved
        raise ConfigError(f"{out_dir}: holds an alignment of other scans or settings (settings.json differs); "
                          "choose another --out or delete that folder")
    settings = set_settings(store, cfg, seed)
    settings["fingerprint"] = fingerprint
    settings["preset"] = preset
    if path is not None:
        atomic_write(path, json.dumps(settings, indent=1))
    return settings
