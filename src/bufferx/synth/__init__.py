"""Procedural scenes, simulated range sensors and scan pairs with exact ground truth.

For training the networks and for tests only. Needs open3d (``pip install 'bufferx[synth]'``).

    from bufferx.synth import make_pair, write_pairs
    pair = make_pair(seed=3, kind="outdoor_lidar")
    pair.source, pair.target, pair.T_target_source, pair.overlap
"""
from __future__ import annotations

from .pairs import (
    DOMAINS,
    PAIR_KINDS,
    SET_KINDS,
    SyntheticPair,
    make_pair,
    overlap_fraction,
    overlap_radius,
    pair_identifiability,
    pair_scene,
    success_thresholds,
    write_pairs,
)
from .scenes import SCENE_KINDS, Scene, make_scene, object_scene, room_scene, street_scene
from .sensors import (
    HDL32,
    HDL64,
    LIVOX_AVIA,
    LIVOX_MID40,
    OS128,
    TILTING_LASER,
    VLP16,
    DepthCamera,
    ObjectScanner,
    SolidStateLidar,
    SpinningLidar,
    fused_views,
    look_at,
    short_trajectory,
    turntable_poses,
)

__all__ = [
    "DOMAINS", "PAIR_KINDS", "SET_KINDS", "SyntheticPair", "make_pair", "overlap_fraction", "overlap_radius",
    "pair_identifiability", "pair_scene",
    "success_thresholds", "write_pairs", "SCENE_KINDS", "Scene", "make_scene", "object_scene", "room_scene",
    "street_scene", "HDL32", "HDL64", "LIVOX_AVIA", "LIVOX_MID40", "OS128", "TILTING_LASER", "VLP16",
    "DepthCamera", "ObjectScanner", "SolidStateLidar", "SpinningLidar", "fused_views", "look_at",
    "short_trajectory", "turntable_poses",
]
