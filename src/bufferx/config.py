"""One typed, frozen configuration tree.

``None`` means "estimate from the data" (voxel size, radii, mode, thresholds).
Estimated values never go back into the config: they are reported in the result.
Items that differ from the reference implementation ("[ours]" in docs/ALGORITHM.md; the list is its section 16)
are switches here, with the reference behaviour as one of the choices, so the
benchmark can compare them. Two presets: ``default`` and ``lite``.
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
    min_points: int = 30  # refuse clouds with fewer finite points than this
    subtract_offset: bool = True  # [ours] subtract the target centroid first (far-from-origin precision)
    max_points: int = 2_000_000  # random cap before anything else; a warning says when it applied
    # the clouds' unit: "m", "cm", "mm" scale them to metres internally (the estimation rules assume metres) and
    # return the pose in these units; None: as given, with a warning when they do not look like metres (median
    # point spacing >= 0.4 units, inputs.check_units); "auto": the unit that check finds likely (a note says which).
    # The pipeline then works in metres: lengths pinned elsewhere in the config are metres
    units: Literal["m", "cm", "mm", "auto"] | None = None


@dataclass(frozen=True)
class BootstrapConfig:
    voxel_size: float | None = None  # None: from sphericity (docs/ALGORITHM.md section 1.1)
    sample_ratio: float = 0.10  # share of the reference cloud used for the PCA
    sphericity_threshold: float = 0.05
    voxel_coef_disc: float = 0.010  # v = coef * sqrt(extent along v3)
    voxel_coef_spheric: float = 0.015
    voxel_floor: float = 0.001
    # [ours] v <= this share of the cloud's bounding-box diagonal (applied last): the sqrt formula is not
    # scale-free, and below ~1 cm extent it (or the floor) gives a voxel as large as the cloud itself;
    # 0.03 binds on none of the shared clouds (at most 0.75 of the cap) nor 480 simulated ones (at most 0.84)
    voxel_max_diagonal_fraction: float = 0.03
    radii: tuple[float, float, float] | None = None  # None: from density, one per scale (global, middle, local)
    scale_shares_percent: tuple[float, float, float] = (5.0, 2.0, 0.5)
    radius_queries: int = 2000
    radius_sample_points: int | None = 20_000  # radii from a random subsample this large (None: all points)
    # reference: absolute 5.0 in cloud units; [ours] "voxel": cap = radius_cap_voxels * v
    radius_cap_rule: Literal["absolute", "voxel", "none"] = "voxel"
    radius_cap: float = 5.0
    radius_cap_voxels: float = 200.0
    # None: automatic per pair ([ours]); True/False pins gravity-aligned (mode B) / LRF (mode A)
    gravity_aligned: bool | None = None
    # [ours] "both": gravity only if both clouds are disc-like and level; "reference_cloud": look at the larger cloud only
    gravity_rule: Literal["both", "reference_cloud"] = "both"
    gravity_min_abs_cos: float = 0.98
    # [ours] the up-direction guard: never gravity when the clouds' up directions (bootstrap.estimate_up)
    # are more than this many degrees apart over all yaws (None: no guard, the reference). Measured
    # (BENCHMARKS.md "Tilted sensors"): at most 0.64 deg on the shared level LiDAR pairs, 2.6-4.8 deg
    # with a level KITTI source tilted 5 deg; 2.5 leaves 4x the level maximum and stays at half the 5 deg
    # success bound, so gravity mode's least rotation error cannot alone make a pair fail
    gravity_max_up_disagreement_deg: float | None = 2.5
    up_lowest_share: float = 0.2  # share of the lowest points whose plane gives a cloud's up direction
    # [ours] where estimate_up starts: "ground_normals" = the most common surface normal within
    # level_max_tilt_deg of the cloud's +z (bootstrap.ground_normal_direction), else v3; "v3" = the
    # smallest principal axis (before). A near-field scanner's v3 can lie 37 deg off up (shared Hesai QT)
    up_start: Literal["ground_normals", "v3"] = "ground_normals"
    # [ours] tilted scanners (docs/ALGORITHM.md section 3.5): "level" = when both clouds are disc-like but mode B is refused
    # only for their tilt (a cloud not level, or the up-direction guard), rotate each cloud so its own up
    # direction (estimate_up) is +z, about the sensor origin, and solve the levelled pair in gravity mode
    # (the pose is composed back; a note says so). Only for tilts up to level_max_tilt_deg: beyond that the
    # cloud is no tilted scanner (a wall, a handheld scan pointing down) and LRF mode stays.
    # "lrf": such pairs go to LRF mode (the behaviour before).
    tilt_rule: Literal["level", "lrf"] = "level"
    level_max_tilt_deg: float = 60.0
    level_max_ground_flatness: float = 0.005  # bootstrap.ground_flatness of each cloud's lowest points
    # [ours] how many of the two clouds must be disc-like for levelling: 1 lets a near-field or wide-field
    # scanner (not disc-like: it sees walls, its own vehicle) be levelled by its flat ground beside a ground
    # vehicle's LiDAR; 2 = both (before). Either way each cloud needs its flat ground
    level_min_disc_like: int = 1
    # [ours] a pair that passes the gravity test is levelled too when a cloud is tilted more than this (deg):
    # the guard compares tilts from z, so two clouds tilted 8 and 9 deg different ways pass it, and yaw-only
    # leaves their ~15 deg relative tilt (simulated handheld pair: 25 deg off). None: only pairs refused
    # mode B are levelled (before). 2.5 = the guard's own bound: a level pair is solved exactly as before
    level_above_tilt_deg: float | None = 2.5
    # [ours] overlap-aware sampling (bootstrap.overlap_region; "whole" = the reference: keypoints and radii
    # from the whole clouds). "co_located": when one cloud reaches overlap_min_reach_ratio times farther from
    # its viewpoint than the other (a near-field sensor beside a long-range one, a scan in a corridor against
    # one in a hall), the far cloud's keypoints and the radius estimate come from its points within
    # overlap_margin x the near reach of its viewpoint; a pair so treated whose pose is not judged a success
    # is solved again on the whole clouds. Viewpoint: where the raw points are densest (estimate_viewpoint).
    # where each cloud's sensor stood, which orients the local frames (z toward it, docs/ALGORITHM.md sections 1.3 and 3.2) and centres
    # the "range" consensus threshold: "origin" (reference): the frame origin; [ours] "estimated": a scan's
    # estimated viewpoint (estimate_viewpoint; the origin for a cloud without one), which moves with the
    # cloud, so a scan given in any pose gets the frames it has in its sensor's frame
    # Measured (BENCHMARKS.md "Overlap region and view points"): with consensus "auto", shared pairs moved by a
    # random motion 14 -> 16 / 18, simulated 13 -> 15 / 18, no wrong pose claimed
    viewpoint: Literal["origin", "estimated"] = "estimated"
    # [ours] with viewpoint "estimated": what a cloud without a view point (fused RGB-D, CAD, merged object scans) turns its
    # LRFs toward: "origin" (the frame origin, as the reference; it moves with the cloud only if the frame
    # does) or "centroid" (the cloud's own downsampled centroid, which moves with the cloud). Measured
    # (BENCHMARKS.md "Rotation robustness: LRF sign"): the 10 LRF-mode shared pairs under 5 SO(3) motions,
    # 47 -> 50 / 50 right; the bunny 180 -> 270 flip, missed at every motion before, is gone
    viewpoint_fallback: Literal["origin", "centroid"] = "centroid"
    overlap_region: Literal["co_located", "whole"] = "co_located"
    overlap_min_reach_ratio: float = 2.0
    overlap_margin: float = 1.25


@dataclass(frozen=True)
class KeypointConfig:
    num_keypoints: int = 1500
    per_scale: bool = False  # reference: the same keypoints for all scales; paper: one FPS per scale


@dataclass(frozen=True)
class PatchConfig:
    points_per_patch: int = 512  # 511 random neighbours + the keypoint in the last slot


@dataclass(frozen=True)
class NetworkConfig:
    weights: str | None = None  # None: the weights shipped in the package
    device: str = "auto"  # "auto" uses CUDA when present
    batch_size: int = 128  # smaller batches are faster on CPU (measured: 2.4 s vs 4.2 s at 512 for 1,500 patches)
    # "costnet" (reference): the learned yaw head; "correlation" [ours]: argmax of the circular
    # cross-correlation of the equivariant maps. Measured (docs/TRAINING.md, BENCHMARKS.md): correlation
    # is closer on simulated validation patches (63 % vs 33 % within one bin) but CostNet registers one
    # more real pair (16/17 vs 15/17), so the default stays with the reference.
    yaw_method: Literal["costnet", "correlation"] = "costnet"
    # "linear": the reference expectation sum p_w w; "circular" [ours]: circular mean (no 19/0 wrap error)
    yaw_expectation: Literal["linear", "circular"] = "circular"
    num_threads: int | None = None  # None: 1 or all cores, whichever a short probe finds faster (threads.py)
    # "auto": bfloat16 where the device runs it natively (CPUs with AVX512-BF16/AMX, recent GPUs), else
    # float32. Measured (BENCHMARKS.md): same successes on the shared pairs, Mini-SpinNet ~3x faster here.
    precision: Literal["auto", "float32", "bfloat16"] = "auto"
    # "spinnet" (reference): Mini-SpinNet from ``weights``; "compact" [ours]: CompactSpinNet (nn/compact.py,
    # 1/8.8 of the multiply-adds, distilled from Mini-SpinNet) from ``compact_weights``; pair it with
    # yaw_method="correlation". Measured (BENCHMARKS.md "Compact descriptor network", lite, correlation yaw):
    # 17/18 shared and 15/18 simulated vs 18/18 and 14/18, fewer right poses flagged, descriptor stage
    # ~3.5x faster. One seed, one pair either way, so the default preset stays with the reference network;
    # the lite preset uses the compact one (PRESETS below).
    architecture: Literal["spinnet", "compact"] = "spinnet"
    compact_weights: str | None = None  # None: the compact weights shipped in the package (weights/compact.pt)


@dataclass(frozen=True)
class ConsensusConfig:
    # "range" (reference): eps_m = |p_m| * pi / W * range_lambda; "voxel" [ours]: eps = voxel_factor * v;
    # "auto" [ours]: max of the two, the range measured from the source's estimated viewpoint, when the source
    # has one (a scanner's cloud, bootstrap.estimate_viewpoint), else "voxel"
    threshold_rule: Literal["range", "voxel", "auto"] = "auto"
    range_lambda: float = 1.0 / 3.0
    voxel_factor: float = 5.0
    chunk_size: int = 256  # hypotheses per block of the N x N check
    # [ours] hypotheses from triples of mutually compatible matches besides the per-match ones
    # (consensus.triple_hypotheses; BENCHMARKS.md "Triple hypotheses"): "lrf" in LRF mode, where a per-match
    # hypothesis needs a whole local frame and its yaw; "all" also in gravity mode (yaw-only fits: measured
    # worse, a loose range-scaled threshold lets 3-point yaws a few degrees off win); "off": the reference.
    # triple_seeds matches seed them, triple_draws triples tried per seed
    triple_hypotheses: Literal["lrf", "all", "off"] = "lrf"
    triple_seeds: int = 512
    triple_draws: int = 16

    def __post_init__(self) -> None:
        if self.triple_seeds < 1 or self.triple_draws < 1:
            raise ConfigError(f"consensus.triple_seeds and triple_draws must be at least 1 (turn the triples off with "
                              f"triple_hypotheses = \"off\"), got {self.triple_seeds}, {self.triple_draws}")


@dataclass(frozen=True)
class SolverConfig:
    name: Literal["ransac", "kiss"] = "ransac"
    ransac_iterations: int = 50_000
    ransac_confidence: float = 0.999
    ransac_distance: float | None = None  # None: ransac_distance_voxels * v ([ours]; reference 0.10 / 0.30 m)
    ransac_distance_voxels: float = 4.0
    ransac_edge_ratio: float = 0.9
    kiss_noise_bound_voxels: float = 1.5  # beta = 1.5 v
    # [ours] "consensus": when KISS finds no valid solution at beta, it prunes and solves again at 2 beta,
    # 4 beta, ... up to the median consensus threshold of its matches (LiDAR: ~50 v at range; RGB-D and
    # objects: 5 v), and reports the inliers within beta under that pose; "none": the reference (a failure
    # stands, the consensus winner's pose is returned unflagged). Measured (BENCHMARKS.md "KISS widening")
    kiss_widen: Literal["consensus", "none"] = "consensus"
    # [ours] least-squares re-fit of the solver pose on the matches within its threshold (Kabsch,
    # iterated); "refit" so it is not confused with config.refine (dense ICP) or the verification
    refit: Literal["none", "kabsch"] = "none"
    refit_iterations: int = 20


@dataclass(frozen=True)
class RefineConfig:
    """Dense refinement of the global pose on the two downsampled clouds (Open3D ICP, ``bufferx[open3d]``).

    Not to be confused with ``solver.refit`` ("kabsch"), which polishes the pose on the sparse
    keypoint matches inside the solver. Distances are multiples of the voxel size v.
    """

    method: Literal["none", "icp"] = "none"
    # "generalized" (GICP): measured on the 17 shared pairs and simulated pairs (docs/API.md), it never
    # diverged; point-to-plane diverged on simulated spinning-LiDAR scans (normals across sparse rings)
    icp_variant: Literal["generalized", "point_to_plane", "point_to_point"] = "generalized"
    # coarse-to-fine stages: (cloud voxel, max correspondence distance) as multiples of v; the first
    # distance must cover the global pose's error (a few v: the solver's inlier threshold is 4 v)
    stages_voxels: tuple[tuple[float, float], ...] = ((2.0, 4.0), (1.0, 1.5))
    # None: the last stage's distance from stages_voxels; a value (cloud units) scales all stage distances to it
    max_correspondence_distance: float | None = None
    max_iterations: int = 30  # per stage
    normal_radius_voxels: float = 3.0  # point_to_plane: target normals from neighbours within this radius (<= 30)
    # keep the ICP pose only if its fitness is at least this share of the global pose's (a divergence guard:
    # good refinements measured 0.93-3.0x, diverged point-to-plane runs 0.02-0.09x); 0 keeps every ICP pose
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
    """Stop after the first scale when its pose is good enough (docs/ALGORITHM.md section 8, BUFFER-X-Lite), else run the rest.

    The reference runs every scale in the full pipeline (``enabled=False``) and exits in Lite on
    ``rule="inliers"`` after the middle scale. [ours] The default preset exits too, after the global scale,
    when the calibrated success flag says that scale's pose is right (``rule="confidence"``). Measured
    (BENCHMARKS.md "Default early exit", seed 0): on 90 moved shared, tilted and simulated pairs the same
    pairs right as with every scale, no wrong pose flagged; over the 18 shared pairs a median 4.3 s
    against 10.5 s (AMD EPYC, AVX2, 2 cores). Pairs whose first scale is not flagged run all three
    scales as before, with the same result.
    """

    enabled: bool = True
    first_scale: Literal["global", "middle", "local"] = "global"  # not in config.scales: the first of those
    # "inliers" (reference): stop when the first scale's solver inliers >= min_inliers (tau_N);
    # "confidence" [ours]: stop when the calibrated success flag (confidence.py) says the first
    # scale's pose is right (KISS's inlier count is near zero on sparse LiDAR keypoints even then);
    # "support" [ours]: stop when the solver's inliers reach min_inliers or the winning hypothesis's
    # consensus inliers reach min_consensus. KISS counts a match only when each residual component is
    # under 1.5 v: LiDAR keypoints at range are rarely that close to their partner, so right first scales
    # counted 0-14 (KITTI 10 -> 0: 3 solver, 333 consensus inliers) and lite ran all three scales. The
    # consensus threshold is >= 5 v, over 3x looser per axis, so its bar is 5 x lite's tau_N. Measured
    # (lite, first scale alone, 45 moved shared + simulated pairs, BENCHMARKS.md "Lite early exit"):
    # wrong first-scale poses with under 20 solver inliers had at most 63 consensus inliers; right ones 9-652.
    rule: Literal["inliers", "confidence", "support"] = "confidence"
    min_inliers: int = 50  # tau_N
    min_consensus: int = 100  # the "support" rule's bar on the consensus inliers
    # [ours] a cheap first look: the first scale with the compact network and the correlation yaw, kept when
    # the calibrated success flag accepts its pose; otherwise the configured networks run as if it had not
    # (the same pose). Off when the pipeline runs the compact network already or has an injected encoder.
    cascade: bool = True


@dataclass(frozen=True)
class VerificationConfig:
    """[ours] Local verification of the global pose (verification.py): a short robust point-to-plane ICP on
    a strided source sample, then the evidence the calibrated confidence reads (overlap, how far the ICP
    moved the pose, how well the overlap pins it). Distances are multiples of the voxel size v."""

    enabled: bool = True
    apply: bool = True  # return the verified (refined) pose; False: measure only, return the global pose
    max_points: int = 3000  # source sample size (evenly strided, no randomness)
    # coarse-to-fine pair cut-offs. Starting at 6 v turned more near-miss poses right (15 vs 11 of 376 simulated
    # registrations) but worsened right ones by > 1 deg (2 of 176) and slid an exact pose 3.4 deg on a 23 %-overlap
    # object (non-overlapping parts snap onto nearby surfaces); from 3 v: none worsened (BENCHMARKS.md "Verification")
    distances_voxels: tuple[float, ...] = (3.0, 2.0, 1.5)
    iterations: int = 5  # Gauss-Newton steps per cut-off at most
    normal_neighbours: int = 10  # target normals from this many nearest target points
    # keep the refined pose only when its overlap is at least this share of the global pose's (a divergence guard)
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
    scales: tuple[str, ...] = SCALE_NAMES  # order in which scales are processed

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
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = value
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
    kwargs = {}
    for key, value in data.items():
        kwargs[key] = _coerce(hints[key], value, f"{where}.{key}")
    return cls(**kwargs)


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
    # BUFFER-X-Lite (docs/ALGORITHM.md section 8): one scale first, KISS solver, early exit on tau_N solver inliers.
    # Chosen by figures (benchmarks/investigations/lite_design.py, BENCHMARKS.md "Lite design", 17 shared + 18
    # simulated pairs): the global scale first (reference code) registers 23/35 alone, the middle
    # (paper) 18/35; tau_N = 20 then gives 26/35 at 1,500 keypoints. 750 keypoints are 2x faster per
    # scale but register 24/35, and exit early less often (3DMatch 4 -> 0: 16 inliers, not 75).
    # Since (issue 14, BENCHMARKS.md "Overlap region and view points", lite table): CompactSpinNet with the
    # correlation yaw registers what Mini-SpinNet with CostNet does (17/18 moved shared, 15/18 simulated, no wrong
    # pose flagged; 14 vs 15 right poses flagged on the shared set) in 2.2-2.3x less time (median 2.5 vs 5.8 s
    # and 6.2 vs 13.9 s, AMD EPYC AVX2). Then the early exit on the consensus support as well (EarlyExitConfig
    # "support"; BENCHMARKS.md "Lite early exit"): LiDAR pairs stop after the first scale.
    "lite": BufferXConfig(
        network=NetworkConfig(architecture="compact", yaw_method="correlation"),
        solver=SolverConfig(name="kiss"),
        early_exit=EarlyExitConfig(enabled=True, first_scale="global", min_inliers=20, rule="support", cascade=False),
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
