"""Breaking the cycle check's ties with the scans themselves (``graph.cycle_check``'s ``tie_breaker``).

A tie: an inconsistent triangle whose third edge other triangles clear, and two (or more) edges the
triangles blame equally, with confidences too close to say which one is wrong. When all the tied
edges attach one scan ``s`` (e.g. ``s -> a`` and ``s -> b``), each is a placement of ``s`` in the
frame of the other scans (placed by the graph's remaining edges, a maximum spanning tree from the
edge's other end; the ``MAP_SCANS`` (8) whose origins are nearest the placement). Each placement is refined by coarse-to-fine GICP against those scans, fused, and
scored by the share of ``s``'s points that land on them (within ``translation_tol / 20``, at least
3 voxels). The best
is kept when

* its score is at least ``GraphSettings.tie_map_ratio`` (1.25) times the runner-up's, and
* GICP moved it less than the cycle tolerances (it is the same hypothesis, only polished),

and the kept edge's pose becomes the refined one when that scores ``tie_map_ratio`` times the edge's own
pose (else the edge keeps its own; its reason says which); the others are rejected.
Otherwise nothing is kept and the tie stands (all tied edges rejected). The pairwise registrations
are not redone; this uses the scans, the graph's poses and ``refinement.refine_icp`` (Open3D, ``bufferx[open3d]``) only.
"""
from __future__ import annotations

from dataclasses import replace
from typing import Callable

import numpy as np

from ...config import RefineConfig
from ...geometry import invert_transform
from ...refinement import refine_icp
from ...sampling import voxel_downsample
from .graph import Edge, GraphSettings, _rotation_deg, spanning_poses

__all__ = ["MapTieBreaker", "MAP_STAGES"]

# GICP stages: max correspondence distance as translation_tol / k (cloud voxel: a third of it)
MAP_STAGES = (2.0, 6.0, 20.0, 60.0)
# the map: at most this many placed scans, those whose origin is nearest the placement's
MAP_SCANS = 8
# a placement's score: share of its points within translation_tol / SCORE_DIVISOR of the map
SCORE_DIVISOR = 20.0


class MapTieBreaker:
    """``tie_breaker(edges, tied) -> (kept index, refined edge) | None`` over the scans of ``load``.

    load: scan index -> (N, 3) points in the scan's frame; voxel: the set's voxel (the finest cloud
    voxel used). ``decisions``: one dict per tie it was asked about (scan, kept edge or None, scores).
    """

    def __init__(self, n: int, load: Callable[[int], np.ndarray], settings: GraphSettings, voxel: float) -> None:
        self.n, self.load, self.settings, self.voxel = n, load, settings, float(voxel)
        self.decisions: list[dict] = []

    def __call__(self, edges: list[Edge], tied: set[int]) -> tuple[int, Edge] | None:
        if not self.settings.tie_map_ratio > 0:
            return None
        common = set.intersection(*({edges[k].source, edges[k].target} for k in tied))
        if len(common) != 1:
            return None
        s = common.pop()
        without = [replace(e, used=False) if k in tied else e for k, e in enumerate(edges)]
        hypotheses = []
        for k in sorted(tied):
            e = edges[k]
            other = e.target if e.source == s else e.source
            poses = spanning_poses(self.n, without, other)
            poses.pop(s, None)
            if len(poses) < 1:
                return None
            T_other_s = e.T_target_source if e.source == s else invert_transform(e.T_target_source)
            hypotheses.append((k, other, poses, poses[other] @ T_other_s))
        scored = []
        for k, other, poses, T_world_s in hypotheses:
            refined, score = self._refine_and_score(s, poses, T_world_s)
            moved_rot = _rotation_deg(invert_transform(T_world_s)[:3, :3] @ refined[:3, :3])
            moved = float(np.linalg.norm(refined[:3, 3] - T_world_s[:3, 3]))
            stable = moved_rot <= self.settings.rotation_tol_deg and moved <= self.settings.translation_tol
            scored.append({"edge": k, "other": other, "score": score, "stable": stable, "moved_deg": moved_rot,
                           "moved": moved, "T_other_s": invert_transform(poses[other]) @ refined})
        scored.sort(key=lambda h: -h["score"])
        best, runner = scored[0], scored[1]
        keep = best["stable"] and best["score"] >= self.settings.tie_map_ratio * runner["score"] and best["score"] > 0
        self.decisions.append({"scan": s, "kept": edges[best["edge"]].key if keep else None,
                               "stable": best["stable"], "moved": [round(best["moved_deg"], 2), round(best["moved"], 4)],
                               "scores": {f"{edges[h['edge']].source}->{edges[h['edge']].target}": round(h["score"], 3)
                                          for h in scored}})
        if not keep:
            return None
        e = edges[best["edge"]]
        T = best["T_other_s"] if e.source == s else invert_transform(best["T_other_s"])
        why = (f"used (cycle-check tie broken by the map: {best['score']:.2f} of scan {s}'s points on the other "
               f"scans vs {runner['score']:.2f}; " + (f"pose GICP-refined on them, moved {best['moved_deg']:.1f} deg / "
               f"{best['moved']:.3g})" if best["moved"] > 0 or best["moved_deg"] > 0 else "its own pose)"))
        return best["edge"], replace(e, T_target_source=T, reason=why)

    def _refine_and_score(self, s: int, poses: dict[int, np.ndarray], T_world_s: np.ndarray) -> tuple[np.ndarray, float]:
        """A placement T_world_s (4, 4) of scan ``s`` -> (the pose to keep, its score) against the nearest placed scans."""
        from scipy.spatial import cKDTree

        tol = self.settings.translation_tol
        near = sorted(poses, key=lambda i: float(np.linalg.norm(poses[i][:3, 3] - T_world_s[:3, 3])))[:MAP_SCANS]
        world = np.concatenate([self.load(i) @ poses[i][:3, :3].T + poses[i][:3, 3] for i in near])
        points = np.asarray(self.load(s), dtype=np.float64)
        T_world_s = np.asarray(T_world_s, dtype=np.float64)
        # the pipeline's dense refinement (refinement.refine_icp), with the map's stages: at the set's voxel
        # the clouds are used as they come, so they come downsampled to it
        T = refine_icp(voxel_downsample(points, self.voxel), voxel_downsample(world, self.voxel), T_world_s,
                       self.voxel, self._gicp_stages()).T_target_source
        close = max(tol / SCORE_DIVISOR, 3.0 * self.voxel)
        probe = voxel_downsample(points, max(close / 3.0, self.voxel))
        tree = cKDTree(voxel_downsample(world, max(close / 3.0, self.voxel)))

        def score(M: np.ndarray) -> float:
            d, _ = tree.query(probe @ M[:3, :3].T + M[:3, 3], distance_upper_bound=close)
            return float(np.mean(np.isfinite(d)))

        # GICP's pose only where it lands clearly more of the scan on the map than the edge's own (the same ratio)
        before, after = score(T_world_s), score(T)
        if after >= self.settings.tie_map_ratio * before and after > 0:
            return T, after
        return T_world_s, before

    def _gicp_stages(self) -> RefineConfig:
        """``MAP_STAGES`` as a GICP schedule: distance translation_tol / k, cloud voxel a third of it (at least
        the set's voxel), both in multiples of the set's voxel; every pose kept (the score above judges it)."""
        distances = [self.settings.translation_tol / k for k in MAP_STAGES]
        stages = tuple((max(d / 3.0, self.voxel) / self.voxel, d / self.voxel) for d in distances)
        return RefineConfig(method="icp", icp_variant="generalized", stages_voxels=stages, max_iterations=30,
                            min_fitness_ratio=0.0)
