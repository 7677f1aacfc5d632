"""The orchestrator: ``BufferX(config).register(source, target)``.

The body of ``register`` reads like ALGORITHM.md: input hygiene, geometric
bootstrapping, keypoints, patches + local frames, descriptors, mutual matching,
per-match yaw, cross-scale consensus, solver. Each step is a pure function in
its own module; this file only wires them and times them.
"""
from __future__ import annotations

import dataclasses
import functools
import time
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Iterator, Protocol

import numpy as np
import torch

from . import bootstrap as bootstrap_stage
from . import consensus, matching, patches, sampling
from .config import BufferXConfig, resolve_config
from .confidence import MODEL_PATH as CONFIDENCE_MODEL_PATH
from .confidence import Evidence, distinct_rival, scale_agreement_evidence
from .confidence import load_model as load_confidence_model
from .errors import ConfigError
from .geometry import make_transform, translate_frames
from .inputs import prepare_pair
from .result import Refinement, RegistrationResult
from .solvers import make_solver, solver_threshold
from .solvers.refit import kabsch_refit
from .threads import ThreadPolicy
from .verification import TargetSurface, Verification, aligned_overlap, strided_sample, verify_pose


# --------------------------------------------------------------------------- #
# Encoders: what turns a batch of patches into descriptors and equivariant maps
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class PatchBatch:
    """Everything known about one cloud's keypoint patches at one scale.

    offsets: (M, P, 3) unit-ball patches in their local frames (patches.framed_patches).
    keypoints: (M, 3) keypoints in the working frame.
    frames: (M, 3, 3) rotations A taking each local z to +Z (identity in gravity mode).
    role: "source" or "target".
    """

    offsets: np.ndarray
    keypoints: np.ndarray
    frames: np.ndarray
    role: str

    @functools.cached_property
    def binned(self) -> torch.Tensor:
        """(M, 3, 420, 10) float32 spherical grid, Mini-SpinNet's input (built on first use)."""
        return patches.spherical_binning(self.offsets)


class PatchEncoder(Protocol):
    def encode(self, batch: PatchBatch) -> tuple[np.ndarray, torch.Tensor]:
        """-> descriptors (M, D) float32 numpy, equivariant maps (M, 32, 7, 20) torch."""


class YawEstimator(Protocol):
    def yaw_index(self, eqv_source: torch.Tensor, eqv_target: torch.Tensor) -> np.ndarray:
        """(L, 32, 7, 20) x 2 -> yaw index d (L,) in [0, 20); theta = 2 pi d / 20."""


class NetworkEncoder:
    """Mini-SpinNet (its frozen inference copy, nn/inference.py), batched under ``torch.inference_mode``."""

    def __init__(self, spinnet: torch.nn.Module, device: torch.device, batch_size: int):
        self.spinnet, self.device, self.batch_size = spinnet, device, batch_size

    def encode(self, batch: PatchBatch) -> tuple[np.ndarray, torch.Tensor]:
        descriptors, maps = [], []
        weight, bias = self.spinnet.point_layer()
        with torch.inference_mode():
            for start in range(0, len(batch.offsets), self.batch_size):
                # binning fused with the point layer: the dense grid is never built
                features = patches.spherical_point_features(batch.offsets[start : start + self.batch_size], weight, bias)
                desc, eqv = self.spinnet.from_point_features(features.to(self.device))
                descriptors.append(desc.float().cpu())
                maps.append(eqv.float().cpu())
        if not descriptors:
            return np.zeros((0, 32), np.float32), torch.zeros((0, 32, 7, 20))
        return torch.cat(descriptors).numpy(), torch.cat(maps)


class CostNetYaw:
    """The learned yaw head: CostNet scores -> expected index (linear or circular)."""

    def __init__(self, costnet: torch.nn.Module, device: torch.device, batch_size: int, expectation: str):
        self.costnet, self.device, self.batch_size, self.expectation = costnet, device, batch_size, expectation

    def yaw_index(self, eqv_source: torch.Tensor, eqv_target: torch.Tensor) -> np.ndarray:
        from .nn.yaw import expected_yaw_index

        out = []
        with torch.inference_mode():
            for start in range(0, len(eqv_source), self.batch_size):
                s = eqv_source[start : start + self.batch_size].to(self.device)
                t = eqv_target[start : start + self.batch_size].to(self.device)
                scores = self.costnet(s, t)
                out.append(expected_yaw_index(scores.float(), self.expectation).cpu())
        return torch.cat(out).numpy().astype(np.float64) if out else np.zeros(0)


class CorrelationYaw:
    """[ours] argmax of the circular cross-correlation of the two maps, sub-bin refined."""

    def yaw_index(self, eqv_source: torch.Tensor, eqv_target: torch.Tensor) -> np.ndarray:
        from .nn.yaw import correlation_yaw_index

        with torch.inference_mode():
            return correlation_yaw_index(eqv_source, eqv_target).cpu().numpy().astype(np.float64)


# --------------------------------------------------------------------------- #
# Per-cloud, per-scale features
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class ScaleFeatures:
    """Keypoint features of one cloud at one scale. M keypoints."""

    keypoints: np.ndarray  # (M, 3) working frame
    frames: np.ndarray  # (M, 3, 3)
    descriptors: np.ndarray  # (M, D)
    equivariant: torch.Tensor  # (M, 32, 7, 20)


class _Timer:
    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    @contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[stage] = self.seconds.get(stage, 0.0) + time.perf_counter() - start


def _patch_batch(
    points_down: np.ndarray,
    keypoints: np.ndarray,
    radius: float,
    mode: str,
    sensor_origin: np.ndarray,
    points_per_patch: int,
    role: str,
    rng: np.random.Generator,
) -> PatchBatch:
    """Gather, frame and bin the patches of M keypoints -> PatchBatch."""
    framed = patches.framed_patches(points_down, keypoints, radius, points_per_patch, mode, sensor_origin, rng)
    return PatchBatch(framed.offsets, keypoints, framed.rotations, role)


# --------------------------------------------------------------------------- #
# The orchestrator
# --------------------------------------------------------------------------- #
class BufferX:
    """BUFFER-X registration with one verb.

    >>> result = BufferX().register(source_xyz, target_xyz)   # doctest: +SKIP
    >>> result.T_target_source                                 # maps source into target

    ``encoder`` / ``yaw`` replace the networks (tests inject ground-truth oracles;
    research code can plug other descriptors); by default the shipped weights.
    ``feature_cache``: a ``bufferx.feature_cache.FeatureCache`` for target features shared across
    registrations (batch, localisation), read and filled by ``_target_scale_features``: with a
    cache the target's keypoints and patches come from the target's own generators, so a cache
    hit returns exactly what a recomputation would (results then differ slightly from a run
    without a cache, whose target draws follow the source's on one generator).
    """

    def __init__(
        self,
        config: BufferXConfig | None = None,
        *,
        encoder: PatchEncoder | None = None,
        yaw: YawEstimator | None = None,
        feature_cache: Any = None,
    ) -> None:
        self.config = config if config is not None else BufferXConfig()
        if not isinstance(self.config, BufferXConfig):
            raise ConfigError(f"config must be a BufferXConfig, got {type(self.config).__name__}")
        self._encoder = encoder
        self._yaw = yaw
        self.feature_cache = feature_cache
        self._network_warnings: tuple[str, ...] = ()
        self._device_name = "cpu"
        self._precision = torch.float32
        self._threads: ThreadPolicy | None = None

    # ---- networks, loaded once and reused across calls ---------------------
    def load(self) -> "BufferX":
        """Load the networks now (otherwise the first ``register`` does); returns self."""
        self._models()
        return self

    def _models(self) -> tuple[PatchEncoder, YawEstimator]:
        net_cfg = self.config.network
        if self._encoder is None or (self._yaw is None and net_cfg.yaw_method == "costnet"):
            from .nn.inference import InferenceCostNet, InferenceSpinNet, resolve_precision
            from .nn.weights import load_networks

            networks = load_networks(net_cfg.weights, device=net_cfg.device)
            self._device_name = str(networks.device)
            self._precision = resolve_precision(net_cfg.precision, networks.device)
            if not networks.trained:
                self._network_warnings = (
                    f"no trained weights found ({networks.source}); the networks are randomly initialised "
                    "and registration will not be meaningful — pass weights=PATH",
                )
            if self._encoder is None:
                spinnet = InferenceSpinNet(networks.spinnet, self._precision, networks.device)
                self._encoder = NetworkEncoder(spinnet, networks.device, net_cfg.batch_size)
            if self._yaw is None and net_cfg.yaw_method == "costnet":
                costnet = InferenceCostNet(networks.costnet, self._precision, networks.device)
                self._yaw = CostNetYaw(costnet, networks.device, net_cfg.batch_size, net_cfg.yaw_expectation)
        if self._yaw is None:
            self._yaw = CorrelationYaw()
        return self._encoder, self._yaw

    # ---- the verb ---------------------------------------------------------
    def register(self, source: Any, target: Any, *, seed: int = 0) -> RegistrationResult:
        """Estimate ``T_target_source`` (4, 4) mapping ``source`` into ``target``'s frame.

        source, target: (N, >=3) arrays, torch tensors, open3d PointClouds or file paths.
        """
        self._models()
        with self._thread_policy().applied():
            return self._register(source, target, seed)

    def _thread_policy(self) -> ThreadPolicy:
        if self._threads is None:
            probe = None
            if isinstance(self._encoder, NetworkEncoder) and self._encoder.device.type == "cpu":
                features = torch.rand(16, 420, 16)
                spinnet = self._encoder.spinnet

                def probe() -> None:
                    with torch.inference_mode():
                        spinnet.from_point_features(features)

            self._threads = ThreadPolicy(self.config.network.num_threads, probe)
        return self._threads

    def _register(self, source: Any, target: Any, seed: int) -> RegistrationResult:
        cfg = self.config
        rng = np.random.default_rng(seed)
        timer = _Timer()
        warnings: list[str] = []
        t_start = time.perf_counter()

        # 0. input hygiene: finite rows, caps, a common offset for far-from-origin frames
        with timer("input"):
            prepared = prepare_pair(source, target, cfg.input, rng)
            warnings += list(prepared.warnings)
            src, tgt, offset, sensor_origin = prepared.source, prepared.target, prepared.offset, prepared.sensor_origin

        encoder, yaw_estimator = self._models()
        warnings += self._network_warnings

        # 1. geometric bootstrapping: voxel size, radii, mode
        with timer("bootstrap"):
            boot = bootstrap_stage.run_bootstrap(src, tgt, cfg.bootstrap, rng)
            warnings += list(boot.warnings)
        voxel = boot.voxel_size

        # 2. keypoints (shared across scales unless per_scale); with a feature cache the target's
        # keypoints and patches come from its own generators (_target_scale_features)
        cached_target = self.feature_cache is not None
        with timer("keypoints"):
            kp_src = self._keypoints(boot.source_down, rng)
            kp_tgt = None if cached_target else self._keypoints(boot.target_down, rng)

        scale_order = _scale_order(cfg)
        pooled: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []  # p, q, R, t per scale
        scales_used: list[str] = []
        outcome = None
        for index, scale in enumerate(scale_order):
            if cfg.keypoints.per_scale and index > 0:
                with timer("keypoints"):
                    kp_src = self._keypoints(boot.source_down, rng)
                    kp_tgt = None if cached_target else self._keypoints(boot.target_down, rng)
            radius = boot.radii[scale]
            feats = []
            for role, down, kp in (("source", boot.source_down, kp_src), ("target", boot.target_down, kp_tgt)):
                if role == "target" and cached_target:
                    feats.append(self._target_scale_features(
                        down, scale, index, radius, boot.mode, voxel, sensor_origin, seed, encoder, timer))
                    continue
                with timer("patches"):
                    batch = _patch_batch(
                        down, kp, radius, boot.mode, sensor_origin, cfg.patches.points_per_patch, role, rng
                    )
                with timer("descriptor"):
                    desc, eqv = encoder.encode(batch)
                feats.append(ScaleFeatures(kp, batch.frames, desc, eqv))
            f_src, f_tgt = feats
            with timer("matching"):
                pairs = matching.mutual_nearest_neighbours(f_src.descriptors, f_tgt.descriptors)
            with timer("yaw"):
                i, j = pairs[:, 0], pairs[:, 1]
                d = yaw_estimator.yaw_index(f_src.equivariant[i], f_tgt.equivariant[j]) if len(pairs) else np.zeros(0)
                theta = 2.0 * np.pi * d / 20.0
                R, t = consensus.hypotheses_from_matches(
                    f_src.keypoints[i], f_tgt.keypoints[j], f_src.frames[i], f_tgt.frames[j], theta
                )
            pooled.append((f_src.keypoints[i], f_tgt.keypoints[j], R, t))
            scales_used.append(scale)

            last = index == len(scale_order) - 1
            early = cfg.early_exit.enabled and index == 0 and not last
            if early or last:
                outcome = self._consensus_and_solve(pooled, voxel, sensor_origin, rng, timer)
                # a failed early exit goes on: the remaining scales are pooled and solved once at the end
                if early and self._exit_early(outcome, boot, voxel, timer):
                    break

        assert outcome is not None
        # local verification of the pose (a short ICP) and the evidence the confidence reads, on the
        # verified pose; the optional dense refinement (config.refine) polishes it afterwards
        with timer("verify"):
            evidence, verified = _final_evidence(outcome, boot, voxel, cfg)
        T_work = verified.T_target_source if verified is not None and cfg.verify.apply else outcome.T
        T_work, refinement = self._refine(T_work, boot, offset, timer, warnings)  # [hook] config.refine (ICP); no-op when "none"
        T_target_source = translate_frames(T_work, offset)  # undo the common offset

        num_corr = outcome.num_correspondences
        inliers = outcome.num_inliers
        ratio = inliers / num_corr if num_corr else 0.0
        success, confidence, reason = _judge(outcome, cfg, evidence, warnings)
        timer.seconds["total"] = time.perf_counter() - t_start
        return RegistrationResult(
            T_target_source=T_target_source,
            success=success,
            num_inliers=inliers,
            inlier_ratio=ratio,
            num_correspondences=num_corr,
            voxel_size=float(voxel),
            radii={k: float(v) for k, v in boot.radii.items()},
            mode=boot.mode,
            scales_used=tuple(scales_used),
            solver=outcome.solver,
            timings=dict(timer.seconds),
            warnings=tuple(warnings),
            confidence=confidence,
            failure_reason=reason,
            sphericity={k: float(s.sphericity) for k, s in boot.shapes.items()},
            num_points={
                "source": prepared.num_points[0],
                "target": prepared.num_points[1],
                "source_downsampled": len(boot.source_down),
                "target_downsampled": len(boot.target_down),
            },
            config=cfg.to_dict(),
            refinement=refinement,
            evidence=evidence.to_dict(),
            verification=None if verified is None else {
                **verified.to_dict(), "T_target_source_global": translate_frames(outcome.T, offset).tolist()},
        )

    # ---- steps --------------------------------------------------------------
    def _refine(self, T_work: np.ndarray, boot, offset: np.ndarray, timer, warnings: list[str]):
        """Dense refinement after the global pose (``config.refine``) on the downsampled clouds.

        T_work (4, 4) in the working frame -> (T_work refined (4, 4), ``Refinement`` or None when off).
        """
        refine_cfg = self.config.refine
        if refine_cfg.method == "none":
            return T_work, None
        from .refinement import refine_icp

        with timer("refine"):
            out = refine_icp(boot.source_down, boot.target_down, T_work, boot.voxel_size, refine_cfg)
        warnings += list(out.warnings)
        T_global = translate_frames(T_work, offset)  # the pose before refinement, as the result reports poses
        refinement = Refinement(
            method=refine_cfg.method,
            variant=refine_cfg.icp_variant,
            fitness=out.fitness,
            inlier_rmse=out.inlier_rmse,
            fitness_before=out.fitness_before,
            inlier_rmse_before=out.inlier_rmse_before,
            max_correspondence_distance=out.max_correspondence_distance,
            accepted=out.accepted,
            T_target_source_global=T_global,
        )
        return out.T_target_source, refinement

    def _keypoints(self, points_down: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        idx = sampling.farthest_point_sampling(points_down, self.config.keypoints.num_keypoints, rng)
        return points_down[idx]

    def _target_scale_features(
        self,
        target_down: np.ndarray,
        scale: str,
        scale_index: int,
        radius: float,
        mode: str,
        voxel: float,
        sensor_origin: np.ndarray,
        seed: int,
        encoder: PatchEncoder,
        timer: "_Timer",
    ) -> ScaleFeatures:
        """[hook] The target's features at one scale, drawn from the target's own generators.

        target_down (K, 3) in the working frame. Keypoints and patch neighbours come from
        ``feature_cache.target_rng(seed, ...)``, so they depend on the target and the seed only and
        ``self.feature_cache`` (when set) can return them for every source registered against this
        target; without a cache the same features are computed each time.
        """
        from .feature_cache import FeatureKey, cloud_fingerprint, target_rng

        cfg = self.config

        def compute() -> ScaleFeatures:
            kp_index = scale_index if cfg.keypoints.per_scale else 0
            with timer("keypoints"):
                keypoints = self._keypoints(target_down, target_rng(seed, "keypoints", kp_index))
            with timer("patches"):
                batch = _patch_batch(target_down, keypoints, radius, mode, sensor_origin, cfg.patches.points_per_patch,
                                     "target", target_rng(seed, "patches", scale_index))
            with timer("descriptor"):
                desc, eqv = encoder.encode(batch)
            return ScaleFeatures(keypoints, batch.frames, desc, eqv)

        if self.feature_cache is None:
            return compute()
        key = FeatureKey(
            cloud=cloud_fingerprint(target_down),
            sensor_origin=tuple(float(v) for v in sensor_origin),
            voxel_size=float(voxel),
            radius=float(radius),
            mode=mode,
            scale=scale,
            keypoint_seed=int(seed),
            num_keypoints=cfg.keypoints.num_keypoints,
            per_scale_keypoints=cfg.keypoints.per_scale,
            points_per_patch=cfg.patches.points_per_patch,
            encoder=f"{type(encoder).__name__}@{id(encoder):x}",
        )
        return self.feature_cache.get_or_compute(key, compute)

    def _exit_early(self, outcome: "_Outcome", boot, voxel: float, timer) -> bool:
        """Is the first scale's pose good enough to stop (config.early_exit.rule)?"""
        rule = self.config.early_exit
        if rule.rule == "inliers" or outcome.evidence is None:
            return outcome.num_inliers >= rule.min_inliers
        with timer("verify"):
            evidence, _ = _final_evidence(outcome, boot, voxel, self.config)
        success, _, _ = _judge(outcome, self.config, evidence)
        return success

    def _consensus_and_solve(self, pooled, voxel: float, sensor_origin: np.ndarray, rng, timer) -> "_Outcome":
        cfg = self.config
        p = np.concatenate([x[0] for x in pooled])
        q = np.concatenate([x[1] for x in pooled])
        R = np.concatenate([x[2] for x in pooled])
        t = np.concatenate([x[3] for x in pooled])
        solver = make_solver(cfg.solver, voxel)
        if len(p) == 0:
            nothing = Evidence(False, 0, 0, 0, 1.0, (None,) * len(pooled), (None,) * len(pooled))
            return _Outcome(np.eye(4), 0, 0, 0, solver.name, False, 0.0, "no mutual matches between the clouds", nothing)
        with timer("consensus"):
            eps = consensus.inlier_thresholds(
                p,
                cfg.consensus.threshold_rule,
                voxel_size=voxel,
                range_lambda=cfg.consensus.range_lambda,
                voxel_factor=cfg.consensus.voxel_factor,
                origin=sensor_origin,
            )
            best, mask, counts = consensus.best_hypothesis(R, t, p, q, eps, cfg.consensus.chunk_size)
            margin = consensus.consensus_margin(counts, mask)
        with timer("solver"):
            out = solver.solve(p[mask], q[mask], rng)
            T = out.T_target_source
            if not out.valid:
                # the winning hypothesis itself is the best answer the evidence gives
                T = make_transform(R[best], t[best])
            if cfg.solver.refit == "kabsch":
                T, _ = kabsch_refit(T, p, q, tau=solver_threshold(cfg.solver, voxel), iterations=cfg.solver.refit_iterations)
        reason = None if out.valid else f"the {solver.name} solver found no valid solution on {int(mask.sum())} consensus inliers"
        num_inliers = out.num_inliers if out.valid else 0
        with timer("confidence"):  # do the scales agree on the pose; is there a distinct rival pose?
            rotations, shifts = scale_agreement_evidence(pooled, eps, T, voxel, cfg.consensus.chunk_size)
            T_rival, rival_support = distinct_rival(R, t, p, q, eps, counts, T, voxel)
        evidence = Evidence(bool(out.valid), int(num_inliers), len(p), int(mask.sum()), float(margin), rotations, shifts,
                            rival_support=rival_support)
        return _Outcome(T, num_inliers, len(p), int(mask.sum()), solver.name, out.valid, margin, reason, evidence, T_rival)


@dataclass(frozen=True)
class _Outcome:
    T: np.ndarray
    num_inliers: int
    num_correspondences: int
    num_consensus: int
    solver: str
    valid: bool
    margin: float
    reason: str | None
    evidence: Evidence | None = None  # without the overlaps, which _final_evidence measures on the final pose
    T_rival: np.ndarray | None = None  # the best distinct rival pose (confidence.distinct_rival), working frame


def _final_evidence(outcome: _Outcome, boot, voxel: float, cfg: BufferXConfig) -> tuple[Evidence, Verification | None]:
    """The outcome's evidence completed on the downsampled clouds: the local verification of its pose
    (``config.verify``; None when disabled) and the overlap of the aligned clouds under the verified
    pose and under the distinct rival pose (verified the same way)."""
    surface = TargetSurface(boot.target_down, cfg.verify.normal_neighbours)
    sample = strided_sample(boot.source_down, cfg.verify.max_points)
    evidence = dataclasses.replace(outcome.evidence, mode=boot.mode)
    if not cfg.verify.enabled:
        rival = 0.0 if outcome.T_rival is None else aligned_overlap(sample, surface, outcome.T_rival, voxel)
        return evidence.with_overlap(aligned_overlap(sample, surface, outcome.T, voxel), rival), None
    verified = verify_pose(sample, surface, outcome.T, voxel, cfg.verify)
    rival = 0.0 if outcome.T_rival is None else verify_pose(sample, surface, outcome.T_rival, voxel, cfg.verify).overlap
    evidence = evidence.with_overlap(verified.overlap, rival).with_verification(
        verified.rotation_deg, verified.shift_voxels, verified.constraint)
    return evidence, verified


def _judge(
    outcome: _Outcome, cfg: BufferXConfig, evidence: Evidence | None = None, warnings: list[str] | None = None
) -> tuple[bool, float, str | None]:
    """Success decision and a confidence in [0, 1] from the final evidence.

    With the shipped calibrated model (``data/confidence.json``, fitted on simulated pairs by
    ``benchmarks/calibrate_confidence.py``): confidence = the model's probability that the pose is
    right, success = confidence >= its threshold and a valid solver result. Without the file: the
    old uncalibrated rule (``config.success``: >= min_inliers solver inliers), with a warning.
    """
    evidence = evidence if evidence is not None else outcome.evidence
    model = load_confidence_model() if evidence is not None else None
    if model is not None:
        success, confidence, reason = model.judge(evidence)
        if outcome.reason:  # no matches / no valid solver result: that is the reason
            return False, confidence, outcome.reason
        return success, confidence, reason
    if warnings is not None and evidence is not None:
        warnings.append(
            f"no calibrated confidence model ({CONFIDENCE_MODEL_PATH} is missing); success falls back to the "
            f"uncalibrated rule (>= {cfg.success.min_inliers} solver inliers)"
        )
    need = cfg.success.min_inliers
    ratio = outcome.num_inliers / outcome.num_correspondences if outcome.num_correspondences else 0.0
    confidence = float(1.0 - np.exp(-outcome.num_inliers / max(need, 1))) if outcome.valid else 0.0
    if outcome.reason:
        return False, confidence, outcome.reason
    if outcome.num_inliers < need:
        return False, confidence, f"only {outcome.num_inliers} inliers (< {need})"
    if ratio < cfg.success.min_inlier_ratio:
        return False, confidence, f"inlier ratio {ratio:.3f} below {cfg.success.min_inlier_ratio}"
    return True, confidence, None


def _scale_order(cfg: BufferXConfig) -> list[str]:
    order = list(cfg.scales)
    if cfg.early_exit.enabled:
        first = cfg.early_exit.first_scale
        if first not in order:
            raise ConfigError(f"early_exit.first_scale {first!r} is not among config.scales {order}")
        order.remove(first)
        order.insert(0, first)
    return order


def register(
    source: Any,
    target: Any,
    *,
    preset: str = "default",
    config: BufferXConfig | None = None,
    seed: int = 0,
    weights: str | None = None,
    device: str = "auto",
    refine: str | None = None,
) -> RegistrationResult:
    """One call: ``T_target_source`` between two clouds (arrays, tensors, open3d clouds or paths).

    ``config`` overrides ``preset``; ``weights`` and ``device`` override the config's network section;
    ``refine`` ("icp" or "none") overrides ``config.refine.method`` (ICP needs ``bufferx[open3d]``).
    """
    cfg = resolve_config(preset, config, weights=weights, device=device, refine=refine)
    return _cached_pipeline(cfg).register(source, target, seed=seed)


_PIPELINES: dict[str, BufferX] = {}


def _cached_pipeline(cfg: BufferXConfig) -> BufferX:
    """Reuse one loaded model per configuration across calls of ``register``."""
    key = cfg.to_json()
    if key not in _PIPELINES:
        if len(_PIPELINES) > 4:
            _PIPELINES.clear()
        _PIPELINES[key] = BufferX(cfg)
    return _PIPELINES[key]
