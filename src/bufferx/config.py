"""One typed, frozen configuration tree.

``None`` means "estimate from the data" (voxel size, radii, mode, thresholds). Estimated values never go back
into the config: they are reported in the result. Items that differ from the reference implementation ("[ours]" in
docs/ALGORITHM.md; the list is its section 16) are switches here, with the reference behaviour as one of the
choices, so the benchmark can compare them. Two presets: ``default`` and ``lite``.

Each field's comment says what it means, in which unit (metres in the working frame, docs/ALGORITHM.md
section 0; "_voxels" fields in multiples of the voxel size v; degrees; shares in [0, 1]), which values it
takes, and why it has its value, citing where the figures behind it are (docs/ALGORITHM.md or BENCHMARKS.md).
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any, Literal, get_args, get_origin, get_type_hints

from .errors import ConfigError

SCALE_NAMES = ("global", "middle", "local")


@dataclass(frozen=True)
class InputConfig:
    """Input hygiene (docs/ALGORITHM.md section 0)."""

    # refuse a cloud with fewer finite points than this; >= 1
    min_points: int = 30
    # [ours] subtract the target's centroid from both clouds first and add it back into the pose; True / False.
    # Why: clouds in far-from-origin frames (UTM, ECEF) keep their float precision (docs/ALGORITHM.md section 0)
    subtract_offset: bool = True
    # each cloud is capped at this many points by a uniform random subset, as the first step (a warning says
    # so); >= 1. Why: bounds memory on huge inputs (BENCHMARKS.md "Threads and memory")
    max_points: int = 2_000_000
    # the clouds' unit. "auto" (default): the unit their point spacing suggests (inputs.check_units; a note
    # says which); "m", "cm", "mm" pin it ("m": metres, nothing guessed), scaled to metres inside, the pose
    # returned in these units; None: as given, warned when not metre-like. Lengths pinned elsewhere in the
    # config are metres. Why: every rule is written for metres (docs/ALGORITHM.md section 0)
    units: Literal["m", "cm", "mm", "auto"] | None = "auto"


@dataclass(frozen=True)
class BootstrapConfig:
    """Geometric bootstrapping: voxel size, radii, mode, levelling, view points, overlap region
    (docs/ALGORITHM.md sections 1 and 3.3-3.5). A value pinned here is used as given."""

    # voxel size v, metres; None: from the reference cloud's sphericity (v = c sqrt(extent along v3)); > 0 pins it.
    # Why: no per-dataset setting (docs/ALGORITHM.md section 1.1)
    voxel_size: float | None = None
    # share of the reference cloud's points in the seeded random sample whose PCA gives v3 and the sphericity;
    # (0, 1]. Why: the reference's figure (docs/ALGORITHM.md section 1.1)
    sample_ratio: float = 0.10
    # a cloud is disc-like (LiDAR) when its sphericity l3 / l1 is under this, else spheric (RGB-D, objects);
    # (0, 1). Why: separates the shared LiDAR scans from the RGB-D and object clouds (docs/ALGORITHM.md section 3.3)
    sphericity_threshold: float = 0.05
    # c in v = c sqrt(s) for a disc-like cloud, s its extent along v3 in metres (c in m^1/2); > 0.
    # Why: the reference code's figures, not the paper's swapped ones (docs/ALGORITHM.md section 1.1)
    voxel_coef_disc: float = 0.010
    # the same c for a spheric cloud; > 0. Why: as voxel_coef_disc (docs/ALGORITHM.md section 1.1)
    voxel_coef_spheric: float = 0.015
    # smallest estimated v, metres; > 0 (docs/ALGORITHM.md section 1.1)
    voxel_floor: float = 0.001
    # [ours] cap: v <= this share of the reference cloud's bounding-box diagonal, applied last; (0, 1].
    # Why: the sqrt rule is not scale-free (a cloud under ~1 cm gets a voxel its own size); the cap binds on none
    # of the measured clouds (docs/ALGORITHM.md section 1.1)
    voxel_max_diagonal_fraction: float = 0.03
    # patch radii, metres, one per scale (global, middle, local); None: from density; three values > 0 pin them
    # (docs/ALGORITHM.md section 1.2)
    radii: tuple[float, float, float] | None = None
    # percent of the density reference's points a patch ball holds on average, per scale (global, middle,
    # local); each in (0, 100]. Why: the paper's and the reference's; larger shares gained nothing
    # (docs/ALGORITHM.md section 1.2; BENCHMARKS.md "Tried and not kept")
    scale_shares_percent: tuple[float, float, float] = (5.0, 2.0, 0.5)
    # farthest-point-sampled query points of the radius estimate; >= 1. Why: fewer move the radii by several
    # percent (BENCHMARKS.md "Tried and not kept")
    radius_queries: int = 2000
    # the radius estimate counts pairs against a uniform random subsample of this many points; None: all points;
    # >= 1. Why: shares are fractions, so the radii agree in expectation at a fraction of the cost
    # (docs/ALGORITHM.md section 1.2)
    radius_sample_points: int | None = 20_000
    # cap on every patch radius: "absolute" (reference): radius_cap metres; [ours] "voxel": radius_cap_voxels * v;
    # "none": no cap. Why: the voxel cap equals the reference's at the common 2.5 cm voxel and scales with the
    # cloud (docs/ALGORITHM.md section 1.2)
    radius_cap_rule: Literal["absolute", "voxel", "none"] = "voxel"
    # the "absolute" cap, metres; > 0. Why: the reference's figure (docs/ALGORITHM.md section 1.2)
    radius_cap: float = 5.0
    # the "voxel" cap, multiples of v; > 0. Why: see radius_cap_rule (docs/ALGORITHM.md section 1.2)
    radius_cap_voxels: float = 200.0
    # the mode: None: chosen per pair from both clouds ([ours]); True pins gravity-aligned (mode B, yaw-only
    # hypotheses), False the PCA local frames (mode A). Why: the reference picks by dataset name, and bufferx
    # has none (docs/ALGORITHM.md section 3.3)
    gravity_aligned: bool | None = None
    # [ours] the mode test: "both": mode B only if both clouds are disc-like and level; "reference_cloud": look at the
    # larger cloud only. Why: a tilted side LiDAR beside a level one must not get mode B (docs/ALGORITHM.md section 3.3)
    gravity_rule: Literal["both", "reference_cloud"] = "both"
    # a cloud is level when |v3 . e_z| > this (a cosine: 0.98 is about 11.5 deg); (0, 1].
    # Why: passes the shared level LiDAR scans, not the tilted ones (docs/ALGORITHM.md section 3.3)
    gravity_min_abs_cos: float = 0.98
    # [ours] the up-direction guard: never mode B when the clouds' up directions (bootstrap.estimate_up) are
    # more than this many degrees apart over all yaws; None: no guard (the reference); degrees >= 0.
    # Why: well above the level pairs' disagreement and half the LiDAR success bound, so mode B's least rotation
    # error cannot alone make a pair fail (docs/ALGORITHM.md section 3.4; BENCHMARKS.md "Tilted sensors")
    gravity_max_up_disagreement_deg: float | None = 2.5
    # share of a cloud's lowest points (along its current up) whose plane gives its up direction; (0, 1].
    # Why: the most consistent up estimator measured (docs/ALGORITHM.md section 3.4; BENCHMARKS.md "Tilted sensors")
    up_lowest_share: float = 0.2
    # [ours] where estimate_up starts: "ground_normals": the most common surface normal within level_max_tilt_deg
    # of the cloud's +z (bootstrap.ground_normal_direction), else v3; "v3": the smallest principal axis.
    # Why: a near-field scanner's v3 can lie far off up, its ground normal does not (docs/ALGORITHM.md section 3.4;
    # BENCHMARKS.md "Tilted sensors")
    up_start: Literal["ground_normals", "v3"] = "ground_normals"
    # [ours] tilted scanners: "level": when mode B is refused only for the clouds' tilt (a cloud not level, or the
    # up-direction guard), or passes with a cloud tilted more than level_above_tilt_deg, rotate each cloud about
    # the sensor origin so its own up (estimate_up) is +z and solve the levelled pair in mode B (the pose is
    # composed back; a note says so); clouds tilted more than level_max_tilt_deg stay in mode A. "lrf": such
    # pairs go to mode A. Why: a tilted scanner's ground still gives its up (docs/ALGORITHM.md section 3.5;
    # BENCHMARKS.md "Tilted sensors")
    tilt_rule: Literal["level", "lrf"] = "level"
    # largest tilt of a cloud (degrees between its up and its own +z) for levelling, and the cone in which
    # up_start looks for the ground normal; (0, 90]. Why: beyond it a cloud is no tilted scanner (a wall, a
    # handheld scan pointing down) (docs/ALGORITHM.md section 3.5)
    level_max_tilt_deg: float = 60.0
    # a cloud is levelled only when its lowest points are flat: bootstrap.ground_flatness (l3 / l2 of their
    # covariance) <= this; >= 0. Why: a LiDAR's ground lies under it, lowest points that are no ground (whose
    # normal is far off up) above it (docs/ALGORITHM.md section 3.5; BENCHMARKS.md "Tilted sensors")
    level_max_ground_flatness: float = 0.005
    # [ours] how many of the two clouds must be disc-like for levelling; 0, 1 or 2 (each cloud needs its flat
    # ground either way). Why: a near-field or wide-field scanner is not disc-like (it sees walls, its own vehicle)
    # yet has a flat ground beside a ground vehicle's LiDAR (docs/ALGORITHM.md section 3.5; BENCHMARKS.md
    # "Tilted sensors")
    level_min_disc_like: int = 1
    # [ours] a pair that passes the mode B test is levelled too when a cloud is tilted more than this many
    # degrees; None: only pairs refused mode B are levelled; degrees >= 0. Why: the guard compares tilts from z,
    # so two clouds tilted alike in different directions pass it and yaw-only leaves their relative tilt; at the
    # guard's own bound a level pair is solved exactly as without the rule (docs/ALGORITHM.md section 3.5)
    level_above_tilt_deg: float | None = 2.5
    # where each cloud's sensor stood, which orients the local frames (z toward it) and centres the range-scaled
    # consensus threshold: "origin" (reference): the sensor origin, the input frames' origin; [ours] "estimated":
    # a scan's view point (bootstrap.estimate_viewpoint: where its raw points are densest; viewpoint_fallback for
    # a cloud without one), which moves with the cloud. Why: a scan given in any pose gets the frames it has in
    # its sensor's frame (docs/ALGORITHM.md section 1.3; BENCHMARKS.md "Overlap region and view points")
    viewpoint: Literal["origin", "estimated"] = "estimated"
    # [ours] with viewpoint "estimated": what a cloud without a view point (fused RGB-D, CAD, merged object scans)
    # turns its local frames toward: "centroid": its own downsampled centroid, which moves with the cloud;
    # "origin": the sensor origin (the reference's; it moves with the cloud only if the input frame does).
    # Why: such clouds given in any pose keep their frames (docs/ALGORITHM.md section 1.3; BENCHMARKS.md
    # "Rotation robustness: LRF sign of clouds without a view point")
    viewpoint_fallback: Literal["origin", "centroid"] = "centroid"
    # [ours] overlap-aware sampling (bootstrap.overlap_region): "co_located": when one cloud reaches
    # overlap_min_reach_ratio times farther from its view point than the other (a near-field sensor beside a
    # long-range one, a corridor scan against a hall scan), the far cloud's keypoints and the radius estimate come
    # from its points within overlap_margin x the near reach of its view point; a pair so treated whose pose is not
    # judged a success is solved again on the whole clouds. "whole" (reference): keypoints and radii from the
    # whole clouds. Why: farthest point sampling otherwise spreads the far cloud's keypoints where the near one has
    # nothing (docs/ALGORITHM.md sections 1.4, 1.6; BENCHMARKS.md "Overlap region and view points")
    overlap_region: Literal["co_located", "whole"] = "co_located"
    # the reach ratio (far / near; reach = the 99th percentile of a downsampled cloud's distances from its view point)
    # from which the region applies; > 1. Why: it fires on the heterogeneous pairs only (docs/ALGORITHM.md section 1.4)
    overlap_min_reach_ratio: float = 2.0
    # the region's radius, a multiple of the near cloud's reach; > 0. Why: if the sensors stood together nothing
    # beyond the near reach can overlap; the margin leaves room (docs/ALGORITHM.md section 1.4)
    overlap_margin: float = 1.25


@dataclass(frozen=True)
class KeypointConfig:
    # M, farthest-point-sampling keypoints per downsampled cloud; >= 1. Why: fewer lose pairs and exit early less
    # often (docs/ALGORITHM.md section 2; BENCHMARKS.md "Lite design: first scale, tau_N, keypoints")
    num_keypoints: int = 1500
    # False (reference code): the same keypoints for all scales; True (paper): one FPS per scale
    # (docs/ALGORITHM.md section 2)
    per_scale: bool = False


@dataclass(frozen=True)
class PatchConfig:
    # P, points per patch: P - 1 random neighbours strictly within the radius + the keypoint in the last slot
    # (padding: the keypoint); >= 2 (docs/ALGORITHM.md section 3.1)
    points_per_patch: int = 512


@dataclass(frozen=True)
class NetworkConfig:
    # Mini-SpinNet + CostNet checkpoint file, or a reference run's folder; None: the weights shipped in the package,
    # trained on simulated scans only (docs/ALGORITHM.md section 9)
    weights: str | None = None
    # "auto" (CUDA when present, else CPU), "cpu", "cuda", "cuda:N"
    device: str = "auto"
    # patches per network call; >= 1. Why: smaller batches are faster on CPU (docs/ALGORITHM.md section 4.2)
    batch_size: int = 128
    # the yaw of each match: "costnet" (reference): the learned yaw head; [ours] "correlation": argmax of the circular
    # cross-correlation of the equivariant maps. Why: correlation is closer on simulated patches but CostNet registers
    # one more real pair, so the default stays with the reference (docs/ALGORITHM.md section 5.2; docs/TRAINING.md)
    yaw_method: Literal["costnet", "correlation"] = "costnet"
    # how CostNet's scores give a yaw: "linear" (reference): the expectation sum p_w w; [ours] "circular": the
    # circular mean. Why: the linear one puts scores split between bins 19 and 0 at the opposite yaw
    # (docs/ALGORITHM.md section 5.2)
    yaw_expectation: Literal["linear", "circular"] = "circular"
    # threads of the network and the kernels; None: 1 or all cores, whichever a short probe finds faster
    # (threads.py, checked again every few seconds); >= 1 pins it. Why: threads that wait for each other stall
    # when another process shares the cores (BENCHMARKS.md "Threads and memory")
    num_threads: int | None = None
    # network arithmetic: "auto": bfloat16 where the device runs it natively (CPUs with AVX512-BF16 / AMX,
    # recent GPUs), else float32; "float32"; "bfloat16". Why: the same successes with a faster Mini-SpinNet;
    # "float32" makes poses identical across CPUs (docs/ALGORITHM.md sections 4.2, 15)
    precision: Literal["auto", "float32", "bfloat16"] = "auto"
    # the descriptor network: "spinnet" (reference): Mini-SpinNet from ``weights``; [ours] "compact": CompactSpinNet
    # (nn/compact.py, distilled from Mini-SpinNet) from ``compact_weights``, to be paired with yaw_method="correlation".
    # Why: the compact one is several times faster but loses a pair the reference network registers, so only the lite
    # preset uses it (PRESETS below; docs/ALGORITHM.md section 4.3; BENCHMARKS.md "Compact descriptor network")
    architecture: Literal["spinnet", "compact"] = "spinnet"
    # CompactSpinNet checkpoint file; None: the compact weights shipped in the package (weights/compact.pt)
    compact_weights: str | None = None
    # what runs the networks: "auto" = ONNX Runtime (float32, no torch) for the shipped weights on a CPU without
    # native bfloat16, else torch; "torch" / "onnx" pin it. Why: there ORT is faster and starts without torch,
    # where bf16 is native torch's bf16 kernels are faster (docs/ALGORITHM.md section 4.4)
    runtime: Literal["auto", "torch", "onnx"] = "auto"


@dataclass(frozen=True)
class ConsensusConfig:
    # per-match inlier threshold eps_m: "range" (reference): eps_m = |p_m - o| * pi / W * range_lambda, o the source's
    # view point (bootstrap.viewpoint); [ours] "voxel": eps = voxel_factor * v; [ours] "auto": the larger of the two,
    # the range measured from the source's estimated view point, when the source has one (a scanner's cloud,
    # bootstrap.estimate_viewpoint), else "voxel". Why: a true match's position error grows with range on scans and
    # stays a few voxels elsewhere (docs/ALGORITHM.md section 6.1; BENCHMARKS.md "Overlap region and view points")
    threshold_rule: Literal["range", "voxel", "auto"] = "auto"
    # lambda of "range" (the share of a half-bin yaw error's displacement at the match's range); > 0.
    # Why: the reference's indoor value (docs/ALGORITHM.md section 6.1)
    range_lambda: float = 1.0 / 3.0
    # the "voxel" threshold, multiples of v; > 0 (docs/ALGORITHM.md section 6.1)
    voxel_factor: float = 5.0
    # hypotheses per block of the hypotheses x matches inlier check; >= 1; bounds memory, changes no result
    # (docs/ALGORITHM.md sections 6.4, 17)
    chunk_size: int = 256
    # [ours] hypotheses also from triples of mutually compatible matches (consensus.triple_hypotheses), besides
    # the per-match ones: "lrf": in LRF mode (mode A), where a per-match hypothesis needs a whole local frame and
    # its yaw; "all": in gravity mode too (yaw-only fits); "off": the reference. Why: three right matches fix a
    # pose from their positions alone where small smooth patches give wrong frames; "all" was measured worse
    # (docs/ALGORITHM.md section 6.3; BENCHMARKS.md "Triple hypotheses")
    triple_hypotheses: Literal["lrf", "all", "off"] = "lrf"
    # seed matches of the triples, drawn without replacement; >= 1. Why: on the plateau of the counts measured
    # (docs/ALGORITHM.md section 6.3; BENCHMARKS.md "Triple hypotheses")
    triple_seeds: int = 512
    # pairs of compatible matches tried per seed; >= 1 (docs/ALGORITHM.md section 6.3)
    triple_draws: int = 16

    def __post_init__(self) -> None:
        if self.triple_seeds < 1 or self.triple_draws < 1:
            raise ConfigError(f"consensus.triple_seeds and triple_draws must be at least 1 (turn the triples off with "
                              f"triple_hypotheses = \"off\"), got {self.triple_seeds}, {self.triple_draws}")


@dataclass(frozen=True)
class SolverConfig:
    # the solver on the winning hypothesis's inliers: "ransac" (default preset) or "kiss" (KISS-Matcher, lite
    # preset) (docs/ALGORITHM.md section 7)
    name: Literal["ransac", "kiss"] = "ransac"
    # most RANSAC samples; >= 1. Why: the reference's figure (docs/ALGORITHM.md section 7.1)
    ransac_iterations: int = 50_000
    # RANSAC stops once this confidence of an all-inlier sample is reached; (0, 1). Why: the reference's figure
    # (docs/ALGORITHM.md section 7.1)
    ransac_confidence: float = 0.999
    # RANSAC inlier distance, metres; None: ransac_distance_voxels * v ([ours]; the reference pins metres by
    # domain); > 0 pins it (docs/ALGORITHM.md section 7.1)
    ransac_distance: float | None = None
    # the RANSAC distance, multiples of v; > 0. Why: the reference's indoor distance at the usual indoor voxel,
    # scaling with the cloud (docs/ALGORITHM.md section 7.1)
    ransac_distance_voxels: float = 4.0
    # a sample's edge lengths must agree within this ratio both ways; [0, 1]. Why: the reference's figure
    # (docs/ALGORITHM.md section 7.1)
    ransac_edge_ratio: float = 0.9
    # KISS-Matcher's noise bound beta, multiples of v; > 0 (docs/ALGORITHM.md section 7.2)
    kiss_noise_bound_voxels: float = 1.5
    # [ours] "consensus": when KISS finds no valid solution at beta, it prunes and solves again at 2 beta,
    # 4 beta, ... while the bound stays at most the median consensus threshold of its matches, and reports the
    # inliers within beta under that pose; "none": the reference (a failure stands: the consensus winner's pose
    # is returned, never a success). Why: LiDAR keypoints at range rarely lie within beta of their partners even
    # under the right pose (docs/ALGORITHM.md section 7.2; BENCHMARKS.md "KISS widening")
    kiss_widen: Literal["consensus", "none"] = "consensus"
    # [ours] least-squares re-fit of the solver pose on the pooled matches (Cauchy-weighted Kabsch, iterated):
    # "kabsch" or "none" (off). Named "refit" so it is not confused with config.refine (dense ICP) or the
    # verification (docs/ALGORITHM.md section 7.4)
    refit: Literal["none", "kabsch"] = "none"
    # at most this many re-fit iterations; >= 0 (docs/ALGORITHM.md section 7.4)
    refit_iterations: int = 20
    # [ours] scale "estimate": features run again on the source rescaled by the consensus's residual scale while it is
    # off by more than this share, at most scale_passes runs; when none is judged a success, they start again from the
    # prior times each scale_search factor in turn; > 0, >= 1, each > 0 (docs/ALGORITHM.md section 19)
    scale_rerun_above: float = 0.02
    scale_passes: int = 3
    scale_search: tuple[float, ...] = (1.25, 0.8, 1.5625, 0.64)

    def __post_init__(self) -> None:
        if not self.scale_rerun_above > 0 or self.scale_passes < 1 or not all(f > 0 for f in self.scale_search):
            raise ConfigError(f"solver: scale_rerun_above > 0, scale_passes >= 1 and scale_search factors > 0 needed, "
                              f"got {self.scale_rerun_above}, {self.scale_passes}, {self.scale_search}")


@dataclass(frozen=True)
class RefineConfig:
    """Dense refinement of the global pose on the two downsampled clouds (Open3D ICP, ``bufferx[open3d]``).

    Not to be confused with ``solver.refit`` ("kabsch"), which polishes the pose on the sparse keypoint matches
    inside the solver. Distances are multiples of the voxel size v (docs/ALGORITHM.md section 14).
    """

    # "none" (off) or "icp"
    method: Literal["none", "icp"] = "none"
    # "generalized" (GICP), "point_to_plane" or "point_to_point". Why: GICP never diverged on the shared and
    # simulated pairs, point-to-plane did on simulated spinning-LiDAR scans (docs/ALGORITHM.md section 14)
    icp_variant: Literal["generalized", "point_to_plane", "point_to_point"] = "generalized"
    # coarse-to-fine stages: (cloud voxel, max correspondence distance), multiples of v; non-empty, all > 0.
    # Why: the first distance must cover the global pose's error (docs/ALGORITHM.md section 14)
    stages_voxels: tuple[tuple[float, float], ...] = ((2.0, 4.0), (1.0, 1.5))
    # None: the stage distances of stages_voxels; a value (metres, > 0) rescales all stage distances so that the
    # last equals it
    max_correspondence_distance: float | None = None
    # ICP iterations per stage at most; >= 1
    max_iterations: int = 30
    # point_to_plane: target normals from at most 30 neighbours within this radius, multiples of the stage's
    # cloud voxel; > 0
    normal_radius_voxels: float = 3.0
    # keep the ICP pose only if its fitness is at least this share of the initial pose's (a divergence guard);
    # >= 0 (0 keeps every ICP pose). Why: good refinements and diverged runs lie far on either side of it
    # (docs/ALGORITHM.md section 14)
    min_fitness_ratio: float = 0.8

    def __post_init__(self) -> None:
        if not self.stages_voxels or any(len(stage) != 2 or min(stage) <= 0 for stage in self.stages_voxels):
            raise ConfigError(f"refine.stages_voxels must be non-empty (voxel, distance) pairs > 0, got {self.stages_voxels}")
        if self.max_correspondence_distance is not None and not self.max_correspondence_distance > 0:
            raise ConfigError(f"refine.max_correspondence_distance must be positive, got {self.max_correspondence_distance}")
        if self.max_iterations < 1:
            raise ConfigError(f"refine.max_iterations must be at least 1, got {self.max_iterations}")
        if not 0.0 <= self.min_fitness_ratio:
            raise ConfigError(f"refine.min_fitness_ratio must be >= 0, got {self.min_fitness_ratio}")


@dataclass(frozen=True)
class EarlyExitConfig:
    """Stop after the first scale when its pose is good enough, else run the rest (docs/ALGORITHM.md section 8).

    The reference runs every scale in the full pipeline (``enabled=False``) and exits only in BUFFER-X-Lite,
    on ``rule="inliers"``. [ours] The default preset exits too, after the global scale, when the calibrated
    success flag says that scale's pose is right (``rule="confidence"``): the same pairs right as with every
    scale, in less than half the time (BENCHMARKS.md "Default early exit"). A pair whose first scale is not
    accepted runs every scale, with the same result as with the exit off.
    """

    # True / False (False: every scale, the reference's full pipeline)
    enabled: bool = True
    # the scale tried first: "global" (reference code), "middle" (paper) or "local"; when config.scales leaves it
    # out, the first of config.scales. Why: the global scale alone registers more pairs than the middle
    # (docs/ALGORITHM.md section 8; BENCHMARKS.md "Lite design: first scale, tau_N, keypoints")
    first_scale: Literal["global", "middle", "local"] = "global"
    # when to stop: "inliers" (reference): the first scale's solver inliers >= min_inliers (tau_N); [ours]
    # "confidence": the calibrated success flag (confidence.py) says the first scale's pose is right; [ours]
    # "support": the solver's inliers reach min_inliers or the winning hypothesis's consensus inliers reach
    # min_consensus. Why: KISS counts a match only when each residual component is under beta, which LiDAR
    # keypoints at range rarely are even under the right pose, and the consensus threshold is looser
    # (docs/ALGORITHM.md section 8; BENCHMARKS.md "Default early exit", "Lite early exit")
    rule: Literal["inliers", "confidence", "support"] = "confidence"
    # tau_N, solver inliers; >= 0. Why: the reference's figure; lite's 20 (PRESETS) gives the same pairs as 10
    # or 50 (docs/ALGORITHM.md section 8; BENCHMARKS.md "Lite design: first scale, tau_N, keypoints")
    min_inliers: int = 50
    min_consensus: int = 100  # "support"'s bar on consensus inliers; above every wrong first scale (section 8)
    # [ours] a cheap first look: the first scale with the compact network and the correlation yaw (on the first
    # screen_keypoints keypoints), kept when the flag accepts its pose, with confidence >= cascade_min_confidence
    # when that is set (None: the flag's own threshold); else the configured networks run as if it had not. Off for
    # injected encoders, and for the compact network unless screen_keypoints is set. Why None: the screens the flag
    # accepts were right on the calibration records' screens (174 of 488, none wrong) and on the test sets (21
    # more than at a 0.95 bar, all right); a higher bar only costs time (docs/ALGORITHM.md section 8;
    # BENCHMARKS.md "Default cascade")
    cascade: bool = True
    cascade_min_confidence: float | None = None
    # the screen's keypoints: the first of the farthest-point keypoints (a prefix, so the next networks reuse its
    # patches, and its descriptors when the network is the same); None: all. Lite: 500 (docs/ALGORITHM.md section 8)
    screen_keypoints: int | None = None

    def __post_init__(self) -> None:
        if self.screen_keypoints is not None and self.screen_keypoints < 1:
            raise ConfigError(f"early_exit.screen_keypoints must be None or at least 1, got {self.screen_keypoints}")
        bar = self.cascade_min_confidence
        if bar is not None and not (isinstance(bar, (int, float)) and 0.0 <= bar <= 1.0):
            raise ConfigError(f"early_exit.cascade_min_confidence must be None (the flag's threshold) or in [0, 1], "
                              f"got {bar!r}")


@dataclass(frozen=True)
class VerificationConfig:
    """[ours] Local verification of the global pose (verification.py): a short robust point-to-plane ICP on a
    strided source sample, then the evidence the calibrated confidence reads (overlap, how far the ICP moved the
    pose, how well the overlap pins it). Distances are multiples of the voxel size v (docs/ALGORITHM.md section 12)."""

    # True / False (False: only the overlaps and the rival's advantage at the unverified poses are measured)
    enabled: bool = True
    # True: return the verified (refined) pose; False: measure only, return the global pose
    apply: bool = True
    # source sample size (evenly strided, no randomness); >= 10. Why: a smaller sample is faster but loses
    # accuracy (docs/ALGORITHM.md section 12; BENCHMARKS.md "Verification and ICP refinement")
    max_points: int = 3000
    # coarse-to-fine pair cut-offs, multiples of v; non-empty, each > 0. Why: a wider first cut-off lets
    # non-overlapping parts snap onto nearby surfaces and worsens right poses; from 3 v none worsened
    # (docs/ALGORITHM.md section 12; BENCHMARKS.md "Verification and ICP refinement")
    distances_voxels: tuple[float, ...] = (3.0, 2.0, 1.5)
    # Gauss-Newton steps per cut-off at most; >= 1
    iterations: int = 5
    # target normals from this many nearest target points; >= 3
    normal_neighbours: int = 10
    # keep the refined pose only when its overlap is at least this share of the global pose's (a divergence
    # guard); >= 0 (docs/ALGORITHM.md section 12)
    min_overlap_ratio: float = 0.8

    def __post_init__(self) -> None:
        if not self.distances_voxels or any(not d > 0 for d in self.distances_voxels):
            raise ConfigError(f"verify.distances_voxels must be non-empty and positive, got {self.distances_voxels}")
        if self.max_points < 10 or self.iterations < 1 or self.normal_neighbours < 3:
            raise ConfigError("verify: max_points >= 10, iterations >= 1 and normal_neighbours >= 3 are needed, got "
                              f"{self.max_points}, {self.iterations}, {self.normal_neighbours}")
        if not 0.0 <= self.min_overlap_ratio:
            raise ConfigError(f"verify.min_overlap_ratio must be >= 0, got {self.min_overlap_ratio}")


@dataclass(frozen=True)
class OverlapPassConfig:
    """[ours] One more look at a pair whose pose is not judged a success, after the retry: the first scale again,
    its keypoints drawn only in the overlap the pose and its distinct rival imply (docs/ALGORITHM.md section 1.8)."""

    # True / False (False: no pass, the reference)
    enabled: bool = True
    # a point lies in a pose's overlap when a point of the other cloud is within this many voxels under the pose;
    # > 0. Why: the verification's widest cut-off (verify.distances_voxels), so a pose a degree or a voxel off
    # still marks its whole overlap (docs/ALGORITHM.md section 1.8)
    radius_voxels: float = 3.0

    def __post_init__(self) -> None:
        if not self.radius_voxels > 0:
            raise ConfigError(f"overlap_pass.radius_voxels must be > 0, got {self.radius_voxels}")


@dataclass(frozen=True)
class BufferXConfig:
    input: InputConfig = field(default_factory=InputConfig)
    bootstrap: BootstrapConfig = field(default_factory=BootstrapConfig)
    keypoints: KeypointConfig = field(default_factory=KeypointConfig)
    patches: PatchConfig = field(default_factory=PatchConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    consensus: ConsensusConfig = field(default_factory=ConsensusConfig)
    solver: SolverConfig = field(default_factory=SolverConfig)
    early_exit: EarlyExitConfig = field(default_factory=EarlyExitConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    verify: VerificationConfig = field(default_factory=VerificationConfig)
    overlap_pass: OverlapPassConfig = field(default_factory=OverlapPassConfig)
    # the scales run, in this order: a non-empty subset of SCALE_NAMES (the reference code's order); the early
    # exit moves its first scale to the front (docs/ALGORITHM.md section 6.2)
    scales: tuple[str, ...] = SCALE_NAMES
    # "fixed" (reference): a rigid pose; [ours] "estimate": a similarity [s R | t] (docs/ALGORITHM.md section 19)
    scale: Literal["fixed", "estimate"] = "fixed"

    def __post_init__(self) -> None:
        for name in self.scales:
            if name not in SCALE_NAMES:
                raise ConfigError(f"unknown scale {name!r} in config.scales; choose from {SCALE_NAMES}")
        if not self.scales:
            raise ConfigError("config.scales is empty; give at least one of " + ", ".join(SCALE_NAMES))

    # --- (de)serialisation -------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "BufferXConfig":
        return _build(cls, data, "config")

    @classmethod
    def from_file(cls, path: str | Path) -> "BufferXConfig":
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as exc:
            raise ConfigError(f"cannot read config file {path}: {exc.strerror or exc}") from exc
        if path.suffix in (".yaml", ".yml"):
            try:
                import yaml  # type: ignore
            except ImportError as exc:
                raise ConfigError(f"{path}: YAML configs need PyYAML (pip install pyyaml); or use JSON") from exc
            data = yaml.safe_load(text)
        else:
            try:
                data = json.loads(text)
            except json.JSONDecodeError as exc:
                raise ConfigError(f"{path}: not valid JSON ({exc})") from exc
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: expected a mapping at the top level")
        return cls.from_dict(data)

    def replace(self, **sections: Any) -> "BufferXConfig":
        """Copy with some values changed: ``cfg.replace(solver={"name": "kiss"})``."""
        merged = _deep_merge(self.to_dict(), sections)
        return BufferXConfig.from_dict(merged)


def _deep_merge(base: dict, update: dict) -> dict:
    out = dict(base)
    for key, value in update.items():
        if dataclasses.is_dataclass(value):
            value = dataclasses.asdict(value)
        out[key] = _deep_merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


# Keys renamed since a release, so an old config file gets told the new name.
RENAMED_KEYS = {("config.solver", "refine"): "refit", ("config.solver", "refine_iterations"): "refit_iterations"}
# Keys removed since a release: what replaced them.
REMOVED_KEYS = {("config", "success"): "success is decided by the calibrated confidence model (data/confidence.json); "
                                       "delete the section"}


def _build(cls: type, data: Any, where: str):
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping, got {type(data).__name__}")
    hints = get_type_hints(cls)
    known = {f.name for f in fields(cls)}
    unknown = set(data) - known
    if unknown:
        renamed = [f"{where}.{key} is now {where}.{RENAMED_KEYS[(where, key)]}" for key in sorted(unknown)
                   if (where, key) in RENAMED_KEYS]
        renamed += [f"{where}.{key} was removed: {REMOVED_KEYS[(where, key)]}" for key in sorted(unknown)
                    if (where, key) in REMOVED_KEYS]
        hint = f" ({'; '.join(renamed)})" if renamed else ""
        raise ConfigError(f"{where}: unknown key(s) {sorted(unknown)}{hint}; known: {sorted(known)}")
    return cls(**{key: _coerce(hints[key], value, f"{where}.{key}") for key, value in data.items()})


def _coerce(hint: Any, value: Any, where: str):
    if is_dataclass(hint):
        return _build(hint, value, where)
    origin = get_origin(hint)
    args = get_args(hint)
    if origin is Literal:
        if value not in args:
            raise ConfigError(f"{where}: {value!r} is not one of {list(args)}")
        return value
    if origin in (tuple,):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        inner = args[0] if args else Any
        if len(args) > 1 and args[1] is not Ellipsis and len(value) != len(args):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(_coerce(inner, v, where) for v in value)
    if args and type(None) in args:  # Optional[...] / X | None
        if value is None:
            return None
        inner = [a for a in args if a is not type(None)][0]
        return _coerce(inner, value, where)
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if hint in (int, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        if hint is int and float(value) != int(value):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return hint(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    return value


PRESETS: dict[str, BufferXConfig] = {
    "default": BufferXConfig(),
    # BUFFER-X-Lite (docs/ALGORITHM.md section 8): the global scale first, CompactSpinNet with the correlation yaw,
    # the KISS solver and the early exit on the solver's or the consensus support ("support", tau_N = 20); the
    # screen on the first 500 keypoints. Why: each choice registers as many pairs as the one it replaces in less
    # time (docs/ALGORITHM.md section 8; BENCHMARKS.md "Lite design: first scale, tau_N, keypoints", "Compact
    # descriptor network", "Lite early exit"). No overlap pass: lite's attempt is often one first scale, which the
    # pass repeats (up to 0.97x more), and at the screen's 500 keypoints it changed no pose (docs/ALGORITHM.md 1.8)
    "lite": BufferXConfig(
        network=NetworkConfig(architecture="compact", yaw_method="correlation"),
        solver=SolverConfig(name="kiss"),
        early_exit=EarlyExitConfig(enabled=True, first_scale="global", min_inliers=20, rule="support",
                                   screen_keypoints=500),
        overlap_pass=OverlapPassConfig(enabled=False),
    ),
}


def resolve_config(
    preset: str = "default",
    config: BufferXConfig | None = None,
    *,
    weights: str | None = None,
    device: str = "auto",
    refine: str | None = None,
) -> BufferXConfig:
    """The configuration a call asks for: ``config`` (else the ``preset``), with ``weights`` (a Mini-SpinNet
    checkpoint: it also sets ``network.architecture = "spinnet"``), ``device`` (unless "auto") and ``refine``
    (unless None) overriding their config fields."""
    cfg = config if config is not None else get_preset(preset)
    network: dict[str, Any] = {}
    if weights is not None:  # a Mini-SpinNet / reference checkpoint: the full network reads it
        network["weights"] = str(weights)
        network["architecture"] = "spinnet"
    if device != "auto":
        network["device"] = device
    if network:
        cfg = cfg.replace(network=network)
    if refine is not None:
        cfg = cfg.replace(refine={"method": refine})
    return cfg


def load_config(preset: str, config_file: str | Path | None, *, units: str | None = None) -> BufferXConfig:
    """The CLI's ``--preset`` / ``--config FILE`` (the file wins), and ``--units`` (``input.units``) over either."""
    cfg = BufferXConfig.from_file(config_file) if config_file else get_preset(preset)
    return cfg if units is None else cfg.replace(input={"units": units})


def get_preset(name: str) -> BufferXConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise ConfigError(f"unknown preset {name!r}; choose from {sorted(PRESETS)}") from None
