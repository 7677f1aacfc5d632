"""Registration methods of the benchmark, each registered by name and run through the same timed call.

A method has ``prepare()`` (one-time setup in the worker, outside the timer),
``run(source, target, voxel_size=, seed=) -> MethodOutput`` (timed), and
``unavailable_reason()`` (None, or why it cannot run here: the runner then skips
it with that note). Inputs are (N, 3) float64 arrays already loaded; outputs
follow the library convention: ``T_target_source`` maps source into target.

Peers (``fpfh-ransac``, ``fpfh-fgr``, ``kiss-matcher``, ``teaser``) take a voxel
size. ``PEER_VOXEL_BY_DOMAIN`` holds the per-domain "oracle" values the literature
tunes them with (sources beside each entry); ``--peer-voxel`` overrides them.
"""
from __future__ import annotations

import importlib.util
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from ..errors import ConfigError, require

__all__ = [
    "Method",
    "MethodOutput",
    "PEER_VOXEL_BY_DOMAIN",
    "get_method",
    "method_names",
    "register_method",
    "resolve_peer_voxel",
]


@dataclass(frozen=True)
class MethodOutput:
    """What one timed method call returns: ``T_target_source`` (4, 4), inlier count if the method has one, extras."""

    T_target_source: np.ndarray
    num_inliers: int | None = None
    extra: dict[str, Any] = field(default_factory=dict)


class Method:
    """Base class: override ``run``; ``prepare`` and ``unavailable_reason`` as needed."""

    name = ""
    uses_voxel = False

    def unavailable_reason(self) -> str | None:
        return None

    def prepare(self) -> None:
        """One-time setup in the worker (imports, model loading); not timed."""

    def describe(self) -> dict[str, Any]:
        """The method's resolved settings, recorded in the results folder's config.json."""
        return {}

    def run(self, source: np.ndarray, target: np.ndarray, *, voxel_size: float | None, seed: int) -> MethodOutput:
        raise NotImplementedError


_METHODS: dict[str, Callable[[], Method]] = {}


def register_method(name: str) -> Callable:
    """Decorator for a ``Method`` subclass (or a no-argument factory): make it available as ``get_method(name)``."""

    def decorate(factory):
        _METHODS[name] = factory
        if isinstance(factory, type):
            factory.name = name
        return factory

    return decorate


def get_method(name: str) -> Method:
    """A fresh instance of the method registered as ``name``."""
    try:
        factory = _METHODS[name]
    except KeyError:
        raise ConfigError(f"unknown method {name!r}; choose from {', '.join(method_names())}") from None
    method = factory()
    method.name = name
    return method


def method_names() -> list[str]:
    return sorted(_METHODS)


# --------------------------------------------------------------------------- #
# peer voxel sizes
# --------------------------------------------------------------------------- #
PEER_VOXEL_BY_DOMAIN: dict[str, float] = {
    # Indoor RGB-D (3DMatch family): 5 cm, the FPFH setting of PointDSC (Bai et al., CVPR 2021),
    # SC2-PCR (Chen et al., CVPR 2022) and the TEASER++ 3DMatch example.
    "3dmatch": 0.05,
    "3dlomatch": 0.05,
    "indoor_rgbd_3dmatch": 0.05,
    "scannetpp": 0.05,
    # Outdoor LiDAR: 30 cm, the KITTI FPFH setting of PointDSC / SC2-PCR and KISS-Matcher's
    # default (KISSMatcherConfig voxel_size=0.3); used for every outdoor LiDAR set.
    "kitti": 0.3,
    "wod": 0.3,
    "kaist": 0.3,
    "mit": 0.3,
    "oxford": 0.3,
    "lidar": 0.3,
    "outdoor_lidar": 0.3,
    "hetero_lidar": 0.3,
    # Estimates of this harness (no published oracle value found): about 1/50 to 1/100 of
    # the scene or object extent, like the two settings above.
    "tiers": 0.1,
    "indoor_lidar": 0.1,
    "eth": 0.1,
    "modelnet40": 0.02,
    "object_scan": 0.003,
    "object_cad": 0.003,
    # Simulated pairs (bufferx.synth) get the value of the real domain they imitate.
    "synthetic_rgbd": 0.05,
    "synthetic_indoor_lidar": 0.1,
    "synthetic_outdoor_lidar": 0.3,
    "synthetic_solid_state_lidar": 0.3,
    "synthetic_hetero_lidar": 0.3,
    "synthetic_object": 0.003,
    "synthetic_rig_lidar": 0.3,
    "synthetic_handheld_lidar": 0.1,  # rooms and streets: the indoor value
    "synthetic_low_overlap_rgbd": 0.05,  # 3DLoMatch-like room fragments
    "synthetic_low_overlap_object": 0.003,
    # "synthetic_cad" is left out on purpose: its objects vary in size and sampling (0.5-5k points), so
    # the peers get the extent rule below, as ModelNet-style pipelines tune a voxel to the normalised object
}
# Unknown domains: this share of the target's bounding-box diagonal.
FALLBACK_VOXEL_SHARE = 0.02


def resolve_peer_voxel(domain: str, target: np.ndarray, override: float | None = None) -> tuple[float, str]:
    """The voxel size a peer uses on a pair -> (voxel, where it came from: override / table / extent)."""
    if override is not None:
        if not override > 0:
            raise ConfigError(f"--peer-voxel must be positive, got {override}")
        return float(override), "override"
    if domain in PEER_VOXEL_BY_DOMAIN:
        return PEER_VOXEL_BY_DOMAIN[domain], "table"
    diagonal = float(np.linalg.norm(np.ptp(np.asarray(target)[:, :3], axis=0)))
    return float(f"{FALLBACK_VOXEL_SHARE * diagonal:.3g}"), "extent"


# --------------------------------------------------------------------------- #
# BUFFER-X (this library)
# --------------------------------------------------------------------------- #
@register_method("bufferx")
class BufferXMethod(Method):
    """``bufferx.BufferX(preset).register`` with the pair's seed; the pipeline object is built once per worker.

    The transform is evaluated as returned, whatever the pipeline's own success flag
    (kept in ``extra``), so that it is judged like the peers.
    """

    preset = "default"
    config_changes: dict[str, Any] = {}  # sections changed on top of the preset, as BufferXConfig.replace takes them

    def _config(self):
        from ..config import get_preset

        config = get_preset(self.preset)
        return config.replace(**self.config_changes) if self.config_changes else config

    def describe(self) -> dict[str, Any]:
        return {"preset": self.preset, "config": self._config().to_dict()}

    def prepare(self) -> None:
        from ..pipeline import BufferX

        self._pipeline = BufferX(self._config()).load()  # networks load outside the timed call

    def run(self, source, target, *, voxel_size, seed) -> MethodOutput:
        result = self._pipeline.register(source, target, seed=seed)
        extra = {"claimed_success": bool(result.success), "failure_reason": result.failure_reason,
                 "warnings": list(result.warnings), "timings": dict(result.timings)}
        if result.refinement is not None:  # keeps the pose before refinement, for before/after tables
            extra["refinement"] = result.refinement.to_dict()
        return MethodOutput(
            T_target_source=np.asarray(result.T_target_source, dtype=np.float64),
            num_inliers=int(result.num_inliers),
            extra=extra,
        )


@register_method("bufferx-lite")
class BufferXLiteMethod(BufferXMethod):
    preset = "lite"


@register_method("bufferx-all-scales")
class BufferXAllScalesMethod(BufferXMethod):
    """The default preset without its early exit: every scale on every pair, as the reference runs BUFFER-X
    (``early_exit.enabled = False``); the same-run baseline of the exit's timing."""

    config_changes = {"early_exit": {"enabled": False}}


@register_method("bufferx-no-cascade")
class BufferXNoCascadeMethod(BufferXMethod):
    """The default preset without the compact network's screening (``early_exit.cascade = False``): the
    same-run baseline of the cascade's timing."""

    config_changes = {"early_exit": {"cascade": False}}


@register_method("bufferx-icp")
class BufferXIcpMethod(BufferXMethod):
    """The default preset followed by ICP refinement (``refine.method = "icp"``, needs open3d)."""

    config_changes = {"refine": {"method": "icp"}}

    def unavailable_reason(self) -> str | None:
        return None if importlib.util.find_spec("open3d") else "open3d is not installed (pip install 'bufferx[open3d]')"


# --------------------------------------------------------------------------- #
# Open3D FPFH peers
# --------------------------------------------------------------------------- #
def _open3d():
    return require("open3d", "open3d", "the fpfh-ransac / fpfh-fgr / teaser peers")


def fpfh_features(points: np.ndarray, voxel: float):
    """Voxel downsample, normals (radius 2 voxel, 30 nn), FPFH (radius 5 voxel, 100 nn) -> (cloud, feature).

    The radii are those of Open3D's global-registration tutorial, used by PointDSC and
    SC2-PCR for their FPFH baselines.
    """
    o3d = _open3d()
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    down = cloud.voxel_down_sample(voxel)
    search = o3d.geometry.KDTreeSearchParamHybrid
    down.estimate_normals(search(radius=2.0 * voxel, max_nn=30))
    feature = o3d.pipelines.registration.compute_fpfh_feature(down, search(radius=5.0 * voxel, max_nn=100))
    return down, feature


class _Open3DPeer(Method):
    uses_voxel = True

    def unavailable_reason(self) -> str | None:
        return None if importlib.util.find_spec("open3d") else "open3d is not installed (pip install 'bufferx[open3d]')"

    def prepare(self) -> None:
        _open3d()


@register_method("fpfh-ransac")
class FpfhRansac(_Open3DPeer):
    """Open3D RANSAC on mutual FPFH matches: distance 1.5 voxel, edge-length 0.9 and distance checkers,
    RANSACConvergenceCriteria(100000, 0.999), seeded with ``o3d.utility.random.seed``."""

    def run(self, source, target, *, voxel_size, seed) -> MethodOutput:
        o3d = _open3d()
        reg = o3d.pipelines.registration
        src, src_f = fpfh_features(source, voxel_size)
        tgt, tgt_f = fpfh_features(target, voxel_size)
        distance = 1.5 * voxel_size
        o3d.utility.random.seed(int(seed))
        result = reg.registration_ransac_based_on_feature_matching(
            src, tgt, src_f, tgt_f, True, distance,
            reg.TransformationEstimationPointToPoint(False), 3,
            [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(distance)],
            reg.RANSACConvergenceCriteria(100000, 0.999),
        )
        return MethodOutput(np.asarray(result.transformation, dtype=np.float64), len(result.correspondence_set),
                            {"fitness": float(result.fitness), "inlier_rmse": float(result.inlier_rmse)})


@register_method("fpfh-fgr")
class FpfhFgr(_Open3DPeer):
    """Open3D Fast Global Registration on FPFH matches, maximum correspondence distance 0.5 voxel (Open3D tutorial)."""

    def run(self, source, target, *, voxel_size, seed) -> MethodOutput:
        o3d = _open3d()
        reg = o3d.pipelines.registration
        src, src_f = fpfh_features(source, voxel_size)
        tgt, tgt_f = fpfh_features(target, voxel_size)
        o3d.utility.random.seed(int(seed))
        option = reg.FastGlobalRegistrationOption(maximum_correspondence_distance=0.5 * voxel_size)
        result = reg.registration_fgr_based_on_feature_matching(src, tgt, src_f, tgt_f, option)
        return MethodOutput(np.asarray(result.transformation, dtype=np.float64), len(result.correspondence_set),
                            {"fitness": float(result.fitness), "inlier_rmse": float(result.inlier_rmse)})


# --------------------------------------------------------------------------- #
# KISS-Matcher and TEASER++
# --------------------------------------------------------------------------- #
KISS_MIN_VOXEL = 0.01  # smallest voxel handed to the kiss-matcher binding (it refuses < ~5 mm)


@register_method("kiss-matcher")
class KissMatcherPeer(Method):
    """KISS-Matcher's full pipeline: ``KISSMatcher(KISSMatcherConfig(voxel)).estimate(src, tgt)``."""

    uses_voxel = True

    def unavailable_reason(self) -> str | None:
        return None if importlib.util.find_spec("kiss_matcher") else "kiss_matcher is not installed (pip install kiss-matcher)"

    def prepare(self) -> None:
        self._km = require("kiss_matcher", "core", "the kiss-matcher peer")

    def run(self, source, target, *, voxel_size, seed) -> MethodOutput:
        # the binding refuses voxels under ~5 mm ("Too small voxel size"); scaling the clouds up
        # with the voxel is the same problem in other units, and the translation is scaled back
        scale = max(1.0, KISS_MIN_VOXEL / float(voxel_size))
        matcher = self._km.KISSMatcher(self._km.KISSMatcherConfig(float(voxel_size) * scale))
        solution = matcher.estimate(np.ascontiguousarray(np.asarray(source) * scale, dtype=np.float32),
                                    np.ascontiguousarray(np.asarray(target) * scale, dtype=np.float32))
        T = np.eye(4)
        T[:3, :3] = np.asarray(solution.rotation, dtype=np.float64)
        T[:3, 3] = np.asarray(solution.translation, dtype=np.float64).reshape(3) / scale
        return MethodOutput(T, int(matcher.get_num_final_inliers()), {"valid": bool(solution.valid)})


def mutual_feature_matches(src_feature: np.ndarray, tgt_feature: np.ndarray) -> np.ndarray:
    """Mutual nearest neighbours in feature space: (Ns, D), (Nt, D) -> (L, 2) index pairs."""
    from scipy.spatial import cKDTree

    _, s2t = cKDTree(tgt_feature).query(src_feature)
    _, t2s = cKDTree(src_feature).query(tgt_feature)
    src_idx = np.flatnonzero(t2s[s2t] == np.arange(len(src_feature)))
    return np.stack([src_idx, s2t[src_idx]], axis=1)


@register_method("teaser")
class TeaserPeer(Method):
    """TEASER++ (``teaserpp_python``) on mutual FPFH matches, noise bound = voxel, as its FPFH example sets it."""

    uses_voxel = True

    def unavailable_reason(self) -> str | None:
        if importlib.util.find_spec("teaserpp_python") is None:
            return "teaserpp_python is not importable (build TEASER++ with its Python bindings)"
        if importlib.util.find_spec("open3d") is None:
            return "open3d is not installed (pip install 'bufferx[open3d]')"
        return None

    def prepare(self) -> None:
        self._teaser = require("teaserpp_python", "teaser", "the teaser peer")
        _open3d()

    def run(self, source, target, *, voxel_size, seed) -> MethodOutput:
        teaser = self._teaser
        src, src_f = fpfh_features(source, voxel_size)
        tgt, tgt_f = fpfh_features(target, voxel_size)
        matches = mutual_feature_matches(np.asarray(src_f.data).T, np.asarray(tgt_f.data).T)
        params = teaser.RobustRegistrationSolver.Params()
        params.cbar2 = 1.0
        params.noise_bound = float(voxel_size)
        params.estimate_scaling = False
        params.rotation_estimation_algorithm = teaser.RobustRegistrationSolver.ROTATION_ESTIMATION_ALGORITHM.GNC_TLS
        params.rotation_gnc_factor = 1.4
        params.rotation_max_iterations = 100
        params.rotation_cost_threshold = 1e-12
        solver = teaser.RobustRegistrationSolver(params)
        src_pts, tgt_pts = np.asarray(src.points), np.asarray(tgt.points)
        solver.solve(src_pts[matches[:, 0]].T, tgt_pts[matches[:, 1]].T)  # (3, L) each
        solution = solver.getSolution()
        T = np.eye(4)
        T[:3, :3] = np.asarray(solution.rotation, dtype=np.float64)
        T[:3, 3] = np.asarray(solution.translation, dtype=np.float64).reshape(3)
        inliers = len(solver.getTranslationInliers()) if hasattr(solver, "getTranslationInliers") else None
        return MethodOutput(T, inliers, {"matches": int(len(matches))})
