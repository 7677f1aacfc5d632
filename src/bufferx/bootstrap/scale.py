"""The per-cloud bootstrap of ``scale="estimate"`` (docs/ALGORITHM.md section 19.1): each cloud's own
voxel and patch radii, in its own units, and the prior scale between the two clouds.

Every length here is a function of the cloud's own geometry with no length constant, so scaling a cloud
by s scales its voxel and radii by s (exactly, up to float rounding): the voxel is a fixed share of the
cloud's RMS distance from its centroid, the radii the patch-radius rule (section 1.2) on the cloud
downsampled at that voxel (which evens out its density: a photogrammetry surface and a LiDAR scan of it
get comparable statistics). The prior ``target / source`` radius ratio is then the scale that makes the
two clouds' patches cover the same surface.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..config import BootstrapConfig
from ..errors import PointCloudError
from ..patch_radii import check_cloud, estimate_radii
from ..sampling import voxel_downsample

# the cloud's own voxel: this share of its RMS distance from its centroid (about 1 % of a scene's diagonal,
# the size the sphericity rule gives the shared clouds); no absolute floor or cap, so the rule is scale-free
OWN_VOXEL_SHARE_OF_RMS = 1.0 / 30.0
# at most this many points enter the statistics (a uniform random subset): bounds the time on huge clouds
MAX_STATISTIC_POINTS = 200_000


@dataclass(frozen=True)
class CloudScale:
    """One cloud's own length scale (its input units).

    voxel_size: the density-evening voxel; radii (3,): patch radii per scale (global, middle, local) on the
    cloud downsampled at that voxel; num_downsampled: the points they were measured on.
    """

    voxel_size: float
    radii: tuple[float, float, float]
    num_downsampled: int

    @property
    def length(self) -> float:
        """The cloud's characteristic length: the geometric mean of its three radii."""
        return float(math.exp(np.mean(np.log(self.radii))))


def cloud_scale(points: np.ndarray, cfg: BootstrapConfig, rng: np.random.Generator, name: str) -> CloudScale:
    """points (N, 3) -> its ``CloudScale``. Draws: the subset (only above MAX_STATISTIC_POINTS), the FPS start
    and the count subsample of the radius estimate; the draws do not depend on the cloud's scale."""
    points = check_cloud(points, name)
    if len(points) > MAX_STATISTIC_POINTS:
        points = points[np.sort(rng.choice(len(points), size=MAX_STATISTIC_POINTS, replace=False))]
    centred = points - points.mean(axis=0)
    rms = float(np.sqrt(np.mean(np.einsum("ij,ij->i", centred, centred))))
    if not rms > 0.0:
        raise PointCloudError(f"the {name} cloud's points all coincide: it has no scale to estimate")
    voxel = rms * OWN_VOXEL_SHARE_OF_RMS
    down = voxel_downsample(centred, voxel)
    if len(down) < 3:
        raise PointCloudError(f"the {name} cloud has {len(down)} point(s) after downsampling at its own voxel "
                              f"{voxel:.4g}: too few to estimate its scale")
    radii = estimate_radii(down, cfg.scale_shares_percent, cfg.radius_queries, rng, min_neighbours=1,
                           count_sample=cfg.radius_sample_points)
    return CloudScale(voxel, tuple(float(r) for r in radii), len(down))


def prior_scale(source: CloudScale, target: CloudScale) -> float:
    """The scale s that brings the source to the target's units: target length / source length."""
    return target.length / source.length
