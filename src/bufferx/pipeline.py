"""The orchestrator: ``BufferX(config).register(source, target)``.

``_register`` reads like docs/ALGORITHM.md ("The pipeline at a glance"): input hygiene, geometric
bootstrapping, then per scale keypoints, patches + local frames and descriptors (feature_cache), mutual
matching and per-match yaw; cross-scale consensus and the solver (early exit after the first scale, the
compact screen before it), the verification, the optional refinement and the calibrated judgement. Each
step is a function in its own module; this file only wires them, times them and reports them.

Frames: every pose here is ``T_target_source`` (4, 4) in the working frame (the input frames minus
the common offset of ``inputs.prepare_pair``, in metres) until ``PreparedPair.to_input_frame`` maps it
back to the input frames and units for the result; lengths the result reports go back likewise.
"""
from __future__ import annotations

import dataclasses
import functools
import threading
import weakref
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import bootstrap as bootstrap_stage
from . import consensus, initial_pose, matching, overlap_pass, similarity
from .bootstrap import BootstrapEstimate
from .config import BufferXConfig
from .confidence import evidence_report, judge
from .errors import ConfigError
from .evidence import Evidence, ScaleMatches
from .feature_cache import CandidateMask, CloudFeatures, FeatureCache, FeatureSettings, stream_rng
from .geometry import make_transform
from .inputs import PreparedPair, prepare_pair
from .nn.encoders import Models, PatchEncoder, YawEstimator, load_models, thread_probe
from .nn.yaw import yaw_radians
from .overlap_pass import Attempt
from .result import Refinement, RegistrationResult, ScaleTrace, VerificationReport, with_alternatives
from .run_log import Progress, RunLog
from .solvers import make_solver, solver_threshold
from .solvers.refit import kabsch_refit
from .threads import ThreadPolicy
from .verification import PoseCheck, TargetSurface, check_pose

@dataclass(frozen=True)
class _Solution:
    """One consensus + solve over the scales pooled so far (working frame).

    evidence: what the solve knows (the overlaps and the verification come from ``check_pose``);
    failure_reason: set when there were no matches or no valid solver result; T_rival (4, 4): the
    best distinct rival pose (consensus.distinct_rival) or None; scale_consensus: per pooled scale,
    the inliers of its own best hypothesis (None without matches); residual_scale: with scale "estimate",
    the scale of the similarity its matches support (similarity.similarity_consensus), else 1.
    """

    T_target_source: np.ndarray
    solver: str
    evidence: Evidence
    failure_reason: str | None
    T_rival: np.ndarray | None
    scale_consensus: tuple[int | None, ...]
    residual_scale: float = 1.0


class BufferX:
    """BUFFER-X registration with one verb.

    >>> result = BufferX().register(source_xyz, target_xyz)   # doctest: +SKIP
    >>> result.T_target_source                                 # maps source points into target

    ``encoder`` / ``yaw`` replace the networks (nn/encoders.py; tests inject ground-truth oracles,
    research code can plug other descriptors); by default the shipped weights. ``feature_cache``: a
    ``bufferx.feature_cache.FeatureCache`` shared across registrations (batch, alignment): each cloud's
    per-scale features are a function of the cloud, the settings and the seed only, so a hit returns
    what a recomputation would and the result is the same with and without a cache.
    """

    def __init__(self, config: BufferXConfig | None = None, *, encoder: PatchEncoder | None = None,
                 yaw: YawEstimator | None = None, feature_cache: FeatureCache | None = None) -> None:
        self.config = config if config is not None else BufferXConfig()
        if not isinstance(self.config, BufferXConfig):
            raise ConfigError(f"config must be a BufferXConfig, got {type(self.config).__name__}")
        self._encoder = encoder
        self._yaw = yaw
        self._injected = encoder is not None or yaw is not None
        self.feature_cache = feature_cache
        self._loaded: Models | None = None
        self._screening: Models | None = None
        self._threads: ThreadPolicy | None = None
        # per bootstrap estimate, the target's k-d tree and normals that every pose check of its registration
        # reads (the screen's, the first scale's, the final one, the overlap pass's): built once, not per check
        self._surfaces: weakref.WeakKeyDictionary[BootstrapEstimate, TargetSurface] = weakref.WeakKeyDictionary()
        self._surfaces_lock = threading.Lock()

    # ---- networks, loaded once and reused across calls ---------------------
    def load(self) -> "BufferX":
        """Load the networks now (otherwise the first ``register`` does); returns self."""
        self._models()
        self._screen_models()
        return self

    def _models(self) -> Models:
        if self._loaded is None:
            self._loaded = load_models(self.config.network, self._encoder, self._yaw)
            self._encoder, self._yaw = self._loaded.encoder, self._loaded.yaw
        return self._loaded

    def _screen_models(self) -> Models | None:
        """The compact network and correlation yaw of ``early_exit.cascade``; the configured networks when they are
        the compact one and the screen sees fewer keypoints (``screen_keypoints``); None when it does not apply
        (off, the compact network on every keypoint, or injected networks)."""
        cfg = self.config
        if not (cfg.early_exit.enabled and cfg.early_exit.cascade) or self._injected:
            return None
        if cfg.network.architecture == "compact":
            return self._models() if cfg.early_exit.screen_keypoints is not None else None
        if self._screening is None:
            self._screening = load_models(dataclasses.replace(cfg.network, architecture="compact",
                                                              yaw_method="correlation"))
        return self._screening

    def _thread_policy(self) -> ThreadPolicy:
        if self._threads is None:
            self._threads = ThreadPolicy(self.config.network.num_threads, thread_probe(self._models().encoder))
        return self._threads

    # ---- the verb ---------------------------------------------------------
    def register(self, source: Any, target: Any, *, seed: int = 0, progress: Progress | None = None,
                 init: Any = None) -> RegistrationResult:
        """Estimate ``T_target_source`` (4, 4) mapping ``source`` into ``target``'s frame.

        source, target: (N, >=3) arrays, torch tensors, open3d PointClouds or file paths. seed: all random draws
        follow from it (the same seed gives the same transform). progress: optional callable, called with the name
        of each stage as it starts: "input", ("scale" with scale "estimate": its passes repeat the rest), "bootstrap",
        then per scale run "features <scale>" and "matching <scale>" (scale: global / middle / local), "consensus"
        (once per solve: after the first scale with the early exit, after the last), "verify" and, with
        ``config.refine``, "refine"; it does not change the result. init: a rough T_target_source (4, 4): registered
        locally from it, globally if that fails (initial_pose.py); rigid, so only with scale "fixed".
        """
        if init is not None and self.config.scale != "fixed":
            raise ConfigError("init= (--init) is a rigid pose: it needs config.scale = 'fixed' (--scale fixed)")
        if init is not None:  # no network unless the local registration is not judged a success
            return initial_pose.register_from_init(source, target, init, self.config, seed, progress, self.register)
        self._models()
        with self._thread_policy().applied():
            return self._register(source, target, seed, RunLog(progress))

    def _register(self, source: Any, target: Any, seed: int, run: RunLog) -> RegistrationResult:
        cfg = self.config
        rng = np.random.default_rng(seed)  # input and bootstrap; features and solver draw from their own streams
        with run.stage("input"):  # 0. finite rows, caps, a common offset for far-from-origin frames
            prepared = prepare_pair(source, target, cfg.input, rng, units_from_target=cfg.scale == "estimate")
        run.warnings += prepared.warnings
        models = self._models()
        run.warnings += models.warnings
        screen = self._screen_models()  # the cascade's networks: untrained weights warn as the others do
        run.warnings += screen.warnings if screen is not None else ()
        solve_rigid = lambda pair: self._register_rigid(pair, models, seed, run, rng)  # noqa: E731
        result = solve_rigid(prepared) if cfg.scale == "fixed" else \
            similarity.register_similarity(prepared, solve_rigid, cfg, rng, run)  # a similarity (section 19)
        return dataclasses.replace(result, timings={**run.seconds, "total": run.elapsed()},
                                   warnings=tuple(dict.fromkeys(run.warnings)))

    def _register_rigid(self, prepared: PreparedPair, models: Models, seed: int, run: RunLog,
                        rng: np.random.Generator) -> RegistrationResult:
        """Steps 1-9 on a prepared pair, then the retry and the overlap pass (sections 1.6, 1.8) -> the result."""
        cfg = self.config
        with run.stage("bootstrap"):  # 1. voxel size, overlap region, radii, mode
            boot = bootstrap_stage.run_bootstrap(prepared.source, prepared.target, cfg.bootstrap, rng,
                                                  prepared.sensor_origin)
        run.warnings += boot.warnings
        attempt = self._register_from(boot, prepared, models, seed, run)
        if not attempt.result.success:
            # the overlap region assumes the scans were taken together, the levelling that the lowest points are
            # ground, gravity mode that the ups are right: when the pose is not judged right, solve once more
            # without that assumption
            with run.timed("retry"):  # the whole second try; its stages are also under their own names
                with run.stage("bootstrap"):
                    plan = bootstrap_stage.retry_estimate(boot, cfg.bootstrap, rng)
                screen = self._screen_models() or models  # the compact network when there is one: ~1.1-1.4x, not 2x
                retry = self._second_attempt(plan.estimate, prepared, screen, seed, run) if plan is not None else None
            if retry is not None:
                attempt = overlap_pass.more_confident(attempt, retry, f"the pose from {plan.dropped}",
                                                      f"on {plan.instead}")
        if not attempt.result.success and cfg.overlap_pass.enabled:  # keypoints only where its poses overlap
            with run.timed("overlap pass"):
                solve = functools.partial(self._second_attempt, attempt.boot, prepared, models, seed, run)
                attempt = overlap_pass.second_look(attempt, cfg.overlap_pass, solve)
        return attempt.final()

    def _register_from(self, boot: BootstrapEstimate, prepared: PreparedPair, models: Models, seed: int, run: RunLog
                       ) -> Attempt:
        """Steps 2-9 on one bootstrap estimate -> the attempt (its result: timings and warnings so far).

        With ``early_exit.cascade`` the compact network screens the first scale first: its result when the
        calibrated flag accepts it (with confidence >= ``early_exit.cascade_min_confidence`` when that is set),
        else the configured networks' result as without the screening (the same pose; its trace starts with the
        screening's step)."""
        clouds = self._cloud_features(boot, prepared, models, seed, run)
        order = _scale_order(self.config)
        screen = self._screen_models()
        if screen is None:
            return self._attempt(boot, prepared, models, clouds, seed, run, order)
        screened = self._attempt(boot, prepared, screen, clouds, seed, run, order[:1], True)
        if screened.result.trace[0].exited:
            return screened
        return self._attempt(boot, prepared, models, clouds, seed, run, order).after(screened.result.trace)

    def _second_attempt(self, boot: BootstrapEstimate, prepared: PreparedPair, models: Models, seed: int, run: RunLog,
                        regions: dict[str, CandidateMask] | None = None) -> Attempt:
        """The first scale alone with ``models``: the retry on the fallback estimate, or the overlap pass with its
        keypoints per role in ``regions`` (docs/ALGORITHM.md sections 1.6, 1.8)."""
        clouds = self._cloud_features(boot, prepared, models, seed, run, regions)
        return self._attempt(boot, prepared, models, clouds, seed, run, _scale_order(self.config)[:1])

    def _attempt(self, boot: BootstrapEstimate, prepared: PreparedPair, models: Models, clouds: list[CloudFeatures],
                 seed: int, run: RunLog, order: list[str], screening: bool = False) -> Attempt:
        """Steps 2-9 with ``models`` over the scales of ``order``; ``screening``: the cascade's compact first look
        (its patches are kept for the configured networks, its trace step says it was the screening)."""
        cfg = self.config
        # per scale: features, matches, hypotheses; consensus and solver (early exit after the first)
        solution, check, trace = self._solve_scales(boot, prepared, models, clouds, seed, run, order, screening)
        # the local verification's pose (docs/ALGORITHM.md section 12), then the optional refinement (section 14)
        verified = check.verification
        T_work = verified.T_target_source if verified is not None and cfg.verify.apply else solution.T_target_source
        T_work, refinement = self._refine(T_work, boot, prepared, run)
        # the calibrated success / confidence on the evidence at the verified pose (docs/ALGORITHM.md section 13)
        evidence = solution.evidence.with_check(check)
        success, confidence, reason = judge(evidence, solution.failure_reason)
        report = evidence_report(evidence)
        if screening:  # kept only when confidently right: a screen not kept costs time, not accuracy
            bar = cfg.early_exit.cascade_min_confidence  # None: the flag's own threshold, which success is
            kept = success and (bar is None or confidence >= bar)
            trace = (dataclasses.replace(trace[0], T_target_source=_to_input(prepared, boot, solution.T_target_source),
                                         num_solver_inliers=evidence.num_inliers, exited=kept, cascade=True,
                                         confidence=confidence, evidence=report),)
        run.seconds["total"] = run.elapsed()
        result = RegistrationResult(
            T_target_source=_to_input(prepared, boot, T_work),  # undo levelling, offset, units
            success=success, confidence=confidence, failure_reason=reason,
            num_inliers=evidence.num_inliers, inlier_ratio=evidence.inlier_ratio,
            num_correspondences=evidence.num_correspondences,
            voxel_size=prepared.to_input_length(boot.voxel_size),
            radii={k: prepared.to_input_length(v) for k, v in boot.radii.items()},
            mode=boot.mode, scales_used=tuple(step.scale for step in trace), solver=solution.solver,
            timings=dict(run.seconds), warnings=tuple(run.warnings),
            sphericity={k: float(s.sphericity) for k, s in boot.shapes.items()},
            num_points={"source": prepared.num_points[0], "target": prepared.num_points[1],
                        "source_downsampled": len(boot.source_down), "target_downsampled": len(boot.target_down)},
            config=cfg.to_dict(), refinement=refinement, evidence=report,
            verification=None if verified is None else VerificationReport.of(
                verified, _to_input(prepared, boot, solution.T_target_source)),
            trace=trace, notes=prepared.notes + boot.notes, runtime=models.runtime,
            scale=solution.residual_scale,  # scale "estimate": the pass's residual, composed by register_similarity
        )
        result = with_alternatives(result, check.alike, lambda T: _to_input(prepared, boot, T))  # fit alike: listed
        return Attempt.of(result, boot, T_work, check)

    # ---- steps --------------------------------------------------------------
    def _cloud_features(self, boot: BootstrapEstimate, prepared: PreparedPair, models: Models, seed: int, run: RunLog,
                        regions: dict[str, CandidateMask] | None = None) -> list[CloudFeatures]:
        """The source's and the target's ``CloudFeatures`` for one bootstrap estimate; keypoints in ``regions[role]``
        when given (the overlap pass), else in the bootstrap's ``keypoint_region``."""
        cfg = self.config
        clouds = []
        for role, points in (("source", boot.source_down), ("target", boot.target_down)):
            view = boot.view_point(role, prepared.sensor_origin, cfg.bootstrap)
            settings = FeatureSettings(boot.mode, tuple(float(v) for v in view), int(seed),
                                       cfg.keypoints.num_keypoints, cfg.keypoints.per_scale, cfg.patches.points_per_patch)
            region = boot.keypoint_region(role) if regions is None else regions[role]
            clouds.append(CloudFeatures(points, role, settings, models.encoder, self.feature_cache, run.timed, region))
        return clouds

    def _solve_scales(self, boot: BootstrapEstimate, prepared: PreparedPair, models: Models,
                      clouds: list[CloudFeatures], seed: int, run: RunLog, order: list[str], screening: bool
                      ) -> tuple[_Solution, PoseCheck, tuple[ScaleTrace, ...]]:
        """Scale by scale (``order``): matches and hypotheses, pooled; solved after the last scale, and after
        the first one alone with the early exit (a failed exit goes on to the other scales).

        -> (the solution, its pose check, one ScaleTrace per scale run).
        """
        cfg = self.config
        source_view = np.asarray(clouds[0].settings.sensor_origin)
        scales: list[ScaleMatches] = []
        trace: list[ScaleTrace] = []
        check: PoseCheck | None = None
        for index, scale in enumerate(order):
            matches, step = self._match_scale(scale, boot.radii[scale], clouds, models, run, screening)
            scales.append(matches)
            trace.append(step)
            if cfg.early_exit.enabled and index == 0 and len(order) > 1:
                solution = self._solve(scales, boot, source_view, seed, run)
                exited, check, confidence = self._exits_early(solution, boot, run)
                judged = None if check is None else evidence_report(solution.evidence.with_check(check))
                trace[-1] = dataclasses.replace(
                    step, T_target_source=_to_input(prepared, boot, solution.T_target_source),
                    num_solver_inliers=solution.evidence.num_inliers, exited=exited, elapsed_s=run.elapsed(),
                    confidence=confidence, evidence=judged)
                if exited:
                    break
                check = None  # it checked the first scale's pose, not the pooled one
        else:
            solution = self._solve(scales, boot, source_view, seed, run)
            trace[-1] = dataclasses.replace(trace[-1], elapsed_s=run.elapsed())
        if check is None:
            check = self._check_pose(solution, boot, run)
        trace = [dataclasses.replace(step, num_consensus=n, radius=prepared.to_input_length(step.radius))
                 for step, n in zip(trace, solution.scale_consensus)]
        return solution, check, tuple(trace)

    def _match_scale(self, scale: str, radius: float, clouds: list[CloudFeatures], models: Models, run: RunLog,
                     screening: bool) -> tuple[ScaleMatches, ScaleTrace]:
        """Both clouds' features at one scale -> mutual matches (L) -> per-match yaw -> one hypothesis each.
        screening: the cascade's look (its patches, and its first keypoints' features, are kept for what follows)."""
        run.announce(f"features {scale}")
        first = self.config.early_exit.screen_keypoints if screening else None
        source, target = (cloud.at(scale, radius, models.encoder, keep_patches=screening, first=first)
                          for cloud in clouds)
        yaw = models.yaw
        run.announce(f"matching {scale}")
        with run.timed("matching"):
            pairs = matching.mutual_nearest_neighbours(source.descriptors, target.descriptors)  # (L, 2)
        i, j = pairs[:, 0], pairs[:, 1]
        with run.timed("yaw"):
            d = yaw.yaw_index(source.equivariant[i], target.equivariant[j]) if len(pairs) else np.zeros(0)
            R, t = consensus.hypotheses_from_matches(
                source.keypoints[i], target.keypoints[j], source.frames[i], target.frames[j], yaw_radians(d))
        step = ScaleTrace(scale, float(radius), len(source.keypoints), len(target.keypoints), len(pairs),
                          elapsed_s=run.elapsed())
        return ScaleMatches(source.keypoints[i], target.keypoints[j], R, t), step

    def _solve(self, scales: list[ScaleMatches], boot: BootstrapEstimate, source_view: np.ndarray, seed: int,
               run: RunLog) -> _Solution:
        """Consensus over the pooled hypotheses, the solver on the winner's inliers, the evidence of the pose.

        source_view (3,): where the source's sensor stood (the "range" threshold grows with the distance from it);
        the solver draws from its own stream (numbered by how many scales are pooled).
        """
        cfg, voxel = self.config, boot.voxel_size
        pooled = ScaleMatches.pool(scales)
        if len(pooled) == 0:
            unknown = (None,) * len(scales)
            nothing = Evidence(False, 0, 0, 0, 1.0, unknown, unknown, mode=boot.mode)
            return _Solution(np.eye(4), cfg.solver.name, nothing, "no mutual matches between the clouds", None,
                             unknown)
        with run.stage("consensus"):
            has_view = boot.viewpoint.get("source") is not None
            rule = consensus.resolve_threshold_rule(cfg.consensus.threshold_rule, has_view)
            eps = consensus.inlier_thresholds(pooled.p, rule, voxel_size=voxel, range_lambda=cfg.consensus.range_lambda,
                                              voxel_factor=cfg.consensus.voxel_factor, origin=source_view)
            R, t, triples = pooled.R, pooled.t, None
            # triples after the per-match ones, as consensus_margin and distinct_rival read them
            if consensus.uses_triples(cfg.consensus.triple_hypotheses, boot.mode):
                R3, t3, triples = consensus.triple_hypotheses(
                    pooled.p, pooled.q, eps, stream_rng(seed, "triples", len(scales)), cfg.consensus.triple_seeds,
                    cfg.consensus.triple_draws, yaw_only=boot.mode == "gravity")
                R, t = np.concatenate([R, R3]), np.concatenate([t, t3])
            best, mask, counts = consensus.best_hypothesis(R, t, pooled.p, pooled.q, eps, cfg.consensus.chunk_size)
            margin = consensus.consensus_margin(counts, mask, triples)
        solver = make_solver(cfg.solver, voxel, match_threshold=float(np.median(eps[mask])) if mask.any() else None)
        with run.timed("solver"):
            out = solver.solve(pooled.p[mask], pooled.q[mask], stream_rng(seed, "solver", len(scales)))
            # without a valid solver result the winning hypothesis itself is the best answer the evidence gives
            T = out.T_target_source if out.valid else make_transform(R[best], t[best])
            if cfg.solver.refit == "kabsch":
                T, _ = kabsch_refit(T, pooled.p, pooled.q, tau=solver_threshold(cfg.solver, voxel),
                                    iterations=cfg.solver.refit_iterations)
        reason = None if out.valid else (
            f"the {solver.name} solver found no valid solution on {int(mask.sum())} consensus inliers")
        with run.timed("confidence"):  # do the scales agree on the pose; is there a distinct rival pose?
            agreement = consensus.scale_agreement_evidence(scales, eps, T, voxel, cfg.consensus.chunk_size)
            T_rival, rival_support = consensus.distinct_rival(R, t, pooled.p, pooled.q, eps, counts, T, voxel,
                                                              triples=triples)
        evidence = Evidence(bool(out.valid), int(out.num_inliers if out.valid else 0), len(pooled), int(mask.sum()),
                            float(margin), agreement.rotation_deg, agreement.shift_voxels, rival_support=rival_support,
                            mode=boot.mode)
        residual = 1.0 if cfg.scale == "fixed" else similarity.similarity_consensus(  # under gravity: scale and yaw
            pooled.p, pooled.q, eps, T, stream_rng(seed, "similarity", len(scales)), boot.mode == "gravity").scale
        return _Solution(T, solver.name, evidence, reason, T_rival, agreement.consensus, residual)

    def _exits_early(self, solution: _Solution, boot: BootstrapEstimate, run: RunLog
                     ) -> tuple[bool, PoseCheck | None, float | None]:
        """Is the first scale's pose good enough to stop (config.early_exit.rule)? -> (stop, the pose check the
        "confidence" rule took, reused when it stops, and the confidence it gave; None, None for the others)."""
        rule = self.config.early_exit
        if rule.rule == "inliers":
            return solution.evidence.num_inliers >= rule.min_inliers, None, None
        if rule.rule == "support":
            evidence = solution.evidence
            return evidence.num_inliers >= rule.min_inliers or evidence.num_consensus >= rule.min_consensus, None, None
        check = self._check_pose(solution, boot, run)
        success, confidence, _ = judge(solution.evidence.with_check(check), solution.failure_reason)
        return success, check, confidence

    def _check_pose(self, solution: _Solution, boot: BootstrapEstimate, run: RunLog) -> PoseCheck:
        """The local verification of the pose and the overlaps the confidence reads (config.verify)."""
        with run.stage("verify"):
            return check_pose(boot.source_down, self._target_surface(boot), solution.T_target_source,
                              solution.T_rival, boot.voxel_size, self.config.verify)

    def _target_surface(self, boot: BootstrapEstimate) -> TargetSurface:
        """The verification's ``TargetSurface`` of ``boot.target_down``, one per bootstrap estimate (released
        with it). Sharing it changes no check: each normal comes from the target's own neighbours."""
        with self._surfaces_lock:
            surface = self._surfaces.get(boot)
            if surface is None:
                surface = self._surfaces[boot] = TargetSurface(boot.target_down, self.config.verify.normal_neighbours)
            return surface

    def _refine(self, T_work: np.ndarray, boot: BootstrapEstimate, prepared: PreparedPair, run: RunLog
                ) -> tuple[np.ndarray, Refinement | None]:
        """Dense refinement after the global pose (``config.refine``) on the downsampled clouds.

        T_work (4, 4) in the working frame -> (T_work refined (4, 4), ``Refinement`` or None when off).
        """
        refine_cfg = self.config.refine
        if refine_cfg.method == "none":
            return T_work, None
        from .refinement import refine_icp
        with run.stage("refine"):
            out = refine_icp(boot.source_down, boot.target_down, T_work, boot.voxel_size, refine_cfg)
        run.warnings += out.warnings
        refinement = Refinement.of(out, method=refine_cfg.method, variant=refine_cfg.icp_variant,
                                   T_target_source_global=_to_input(prepared, boot, T_work))  # the pose before
        return out.T_target_source, refinement


def _to_input(prepared: PreparedPair, boot: BootstrapEstimate, T: np.ndarray) -> np.ndarray:
    """A pose (4, 4) between the bootstrap's clouds (levelled, when they were) -> between the input frames."""
    return prepared.to_input_frame(boot.to_working_frame(T))


def _scale_order(cfg: BufferXConfig) -> list[str]:
    """config.scales, with early_exit.first_scale moved to the front when the early exit is on. When config.scales
    leaves it out, the exit is tried after the first of them (the default "global" must not refuse a subset)."""
    order = list(cfg.scales)
    if cfg.early_exit.enabled and cfg.early_exit.first_scale in order:
        order.remove(cfg.early_exit.first_scale)
        order.insert(0, cfg.early_exit.first_scale)
    return order
