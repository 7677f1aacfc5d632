"""Multi-scan alignment: ``bufferx.align(scans) -> AlignmentResult`` and ``bufferx align SCAN... --out DIR``.

Modules: ``run`` (the verb, resumable), ``candidates`` (which pairs), ``graph`` (cycle check, robust
pose graph), ``outputs`` (poses.csv, edges.csv, map.ply, align.html, KITTI / TUM), ``scans`` (files,
arrays, bag messages via ``bufferx.io.rosbag``, loaded on demand).
"""
from __future__ import annotations

from .graph import Edge, GraphSettings
from .run import AlignmentResult, align

__all__ = ["AlignmentResult", "Edge", "GraphSettings", "align"]
