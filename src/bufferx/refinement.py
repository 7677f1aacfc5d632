"""Dense refinement of a global pose: coarse-to-fine ICP with Open3D (``config.refine.method = "icp"``).

Runs after the global registration on the two downsampled clouds, starting from
its ``T_target_source``. Each stage voxelises both clouds at a multiple of the
voxel size v and runs ICP with a maximum correspondence distance that shrinks
from stage to stage, so the first stage can pull in the few-voxel error of the
global pose and the last one fits at the resolution of the clouds.

Open3D is optional (``pip install 'bufferx[open3d]'``); it is imported only here.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import RefineConfig
from .errors import PointCloudError, require
from .result import IcpQuality

__all__ = ["IcpOutput", "refine_icp", "stage_schedule"]


@dataclass(frozen=True)
class IcpOutput(IcpQuality):
    """T_target_source (4, 4) to use (the refined pose, or the initial one when rejected), the fit's
    ``IcpQuality`` (fitness / inlier_rmse at the returned pose, with the last stage's distance; *_before: at
    the initial pose; accepted) and the warnings. ``result.Refinement.of(output, ...)`` records it.
    """

    T_target_source: np.ndarray
    warnings: tuple[str, ...]


def stage_schedule(voxel_size: float, cfg: RefineConfig) -> list[tuple[float, float]]:
    """-> [(cloud voxel, max correspondence distance)] in cloud units, coarse to fine.

    With ``cfg.max_correspondence_distance`` set, every stage distance is scaled so the last one equals it.
    """
    if not voxel_size > 0:
        raise PointCloudError(f"ICP refinement needs a positive voxel size, got {voxel_size}")
    stages = [(voxel_mult * voxel_size, dist_mult * voxel_size) for voxel_mult, dist_mult in cfg.stages_voxels]
    if cfg.max_correspondence_distance is not None:
        scale = cfg.max_correspondence_distance / stages[-1][1]
        stages = [(voxel, distance * scale) for voxel, distance in stages]
    return stages


def refine_icp(
    source_down: np.ndarray,
    target_down: np.ndarray,
    T_target_source_init: np.ndarray,
    voxel_size: float,
    cfg: RefineConfig,
) -> IcpOutput:
    """Coarse-to-fine ICP of source (N, 3) onto target (M, 3) from the initial pose (4, 4), both in one frame.

    The clouds are not modified. ``cfg.icp_variant``: "generalized" (GICP; Open3D estimates the
    covariances), "point_to_plane" (target normals from neighbours within ``normal_radius_voxels``
    times the stage voxel) or "point_to_point". The refined pose is kept only when its fitness is at
    least ``cfg.min_fitness_ratio`` times the initial pose's (otherwise the initial pose, ``accepted`` False).
    """
    o3d = require("open3d", "open3d", "refine='icp'")
    reg = o3d.pipelines.registration
    stages = stage_schedule(voxel_size, cfg)
    source_cloud = _cloud(o3d, source_down)
    target_cloud = _cloud(o3d, target_down)
    T_init = np.asarray(T_target_source_init, dtype=np.float64)
    final_distance = stages[-1][1]
    before = reg.evaluate_registration(source_cloud, target_cloud, final_distance, T_init)

    T = T_init.copy()
    warnings: list[str] = []
    for cloud_voxel, distance in stages:
        # at the clouds' own resolution there is nothing to gain from another voxel pass
        coarse = cloud_voxel > voxel_size * 1.01
        src = source_cloud.voxel_down_sample(cloud_voxel) if coarse else source_cloud
        tgt = target_cloud.voxel_down_sample(cloud_voxel) if coarse else target_cloud
        if len(src.points) < 3 or len(tgt.points) < 3:
            warnings.append(f"refine: ICP stage at voxel {cloud_voxel:.4g} skipped (fewer than 3 points left)")
            continue
        criteria = reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=cfg.max_iterations)
        if cfg.icp_variant == "point_to_plane":
            radius = cfg.normal_radius_voxels * cloud_voxel
            tgt.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=30))
            stage = reg.registration_icp(src, tgt, distance, T, reg.TransformationEstimationPointToPlane(), criteria)
        elif cfg.icp_variant == "generalized":
            stage = reg.registration_generalized_icp(
                src, tgt, distance, T, reg.TransformationEstimationForGeneralizedICP(), criteria
            )
        else:
            stage = reg.registration_icp(src, tgt, distance, T, reg.TransformationEstimationPointToPoint(False), criteria)
        if stage.fitness == 0.0:
            # no pair within the distance: ICP returns its input unchanged; later (smaller) stages cannot do better
            warnings.append(f"refine: no correspondences within {distance:.4g} at the ICP stage of voxel {cloud_voxel:.4g}")
            break
        T = np.asarray(stage.transformation, dtype=np.float64).copy()

    after = reg.evaluate_registration(source_cloud, target_cloud, final_distance, T)
    accepted = after.fitness >= cfg.min_fitness_ratio * before.fitness
    if not accepted:
        warnings.append(
            f"refine: ICP lowered the fitness from {before.fitness:.3f} to {after.fitness:.3f} (below "
            f"refine.min_fitness_ratio = {cfg.min_fitness_ratio} of it); kept the global pose"
        )
        T, after = T_init.copy(), before
    return IcpOutput(
        T_target_source=T,
        fitness=float(after.fitness),
        inlier_rmse=float(after.inlier_rmse),
        fitness_before=float(before.fitness),
        inlier_rmse_before=float(before.inlier_rmse),
        max_correspondence_distance=float(final_distance),
        accepted=accepted,
        warnings=tuple(warnings),
    )


def _cloud(o3d, points: np.ndarray):
    """(N, 3) -> open3d PointCloud (a float64 copy; the caller's array is untouched)."""
    xyz = np.array(np.asarray(points)[:, :3], dtype=np.float64, order="C", copy=True)
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
