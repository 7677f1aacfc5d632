"""Step 1 of ``bufferx align``: the settings every pair of a set shares, in ``DIR/settings.json``.

Every scan is read once for its shape; the voxel size is the median of the scans' own voxel sizes
(docs/ALGORITHM.md section 1.1), the patch radii come from the median-size scan, the mode (LRF / gravity) is gravity
only if every scan is disc-like and level. These are pinned in the configuration of every pair, and
clouds are registered in their own frames (``input.subtract_offset`` off), so a scan's features depend
on the scan alone and the feature cache can reuse them in every pair the scan is in, as source or as
target. A rerun reads the file back; a folder holding other scans or settings is refused.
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
    rng = np.random.default_rng([seed, 7])
    voxels, modes, centres, diagonals, counts = [], [], [], [], []
    for i in range(len(store)):
        points = store.load(i)
        shape = B.analyse_shape(points, bcfg.sample_ratio, rng, name=store.refs[i].name)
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
        dense = voxel_downsample(store.load(median_scan), voxel)
        free = estimate_radii(dense, bcfg.scale_shares_percent, bcfg.radius_queries, rng, min_neighbours=1,
                              count_sample=bcfg.radius_sample_points)
        cap = B.radius_cap(bcfg, voxel)
        radii = [float(r if cap is None else min(r, cap)) for r in free]
    mode = "gravity" if all(m == "gravity" for m in modes) else "lrf"
    return {"version": SETTINGS_VERSION, "voxel_size": voxel, "radii": radii, "mode": mode, "seed": seed,
            "scan_voxels": voxels, "centres": centres, "diagonals": diagonals, "num_points": counts,
            "median_diagonal": float(np.median(diagonals))}


def pair_config(cfg: BufferXConfig, settings: dict[str, Any]) -> BufferXConfig:
    """``cfg`` with the set's voxel, radii and mode pinned and clouds kept in their own frames."""
    return cfg.replace(input={"subtract_offset": False},
                       bootstrap={"voxel_size": settings["voxel_size"], "radii": tuple(settings["radii"]),
                                  "gravity_aligned": settings["mode"] == "gravity"})


def load_or_make_settings(out_dir: Path | None, store: ScanStore, cfg: BufferXConfig, seed: int,
                          names: list[str], preset: str) -> dict[str, Any]:
    """The settings of ``out_dir/settings.json`` when they are this set's, else new ones (written there)."""
    from ...io import atomic_write

    path = out_dir / "settings.json" if out_dir else None
    fingerprint = {"names": names, "seed": seed, "bootstrap": cfg.bootstrap.__dict__.__repr__()}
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
