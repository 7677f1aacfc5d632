"""KISS-Matcher solver (BUFFER-X-Lite, docs/ALGORITHM.md section 7.2) through the ``kiss_matcher`` binding.

``KISSMatcher.prune_and_solve`` builds the pairwise-compatibility graph, keeps
its maximum k-core (ROBIN), then runs GNC-TLS for the rotation and a
component-wise TLS for the translation. (``solve`` skips the pruning and breaks
down below about 10 % inliers, so it is not used.)

How the binding's parameters map to the noise bound beta (read from the
KISS-Matcher 1.0 sources and checked by experiment):

- ``robin_noise_bound = voxel_size * robin_noise_bound_gain``; ROBIN links
  correspondences i, j when | |q_i - q_j| - |p_i - p_j| | <= robin_noise_bound.
  docs/ALGORITHM.md section 7.2 asks for an edge at <= 2 beta, so the gain is 2 with voxel_size = beta.
- ``solver_noise_bound = voxel_size * solver_noise_bound_gain``; GNC-TLS
  truncates the residuals of the chained translation-invariant differences at
  2 * solver_noise_bound, and the translation TLS accepts a component when
  |residual| <= solver_noise_bound. Gain 1 makes the TLS noise bound beta.
- ``enable_noise_bound_clamping`` would silently cap both bounds at 1.0 (cloud
  units): disabled. ``voxel_size`` itself only sizes FPFH / voxel sampling,
  which prune_and_solve does not use, but the binding refuses values below
  5e-3, so for tiny beta the coordinates are scaled up (every step is scale
  invariant; checked: identical results at scales 0.2, 1 and 20).

``get_final_correspondences`` stays empty after prune_and_solve (it belongs to
the FPFH ``match`` path). The inlier mask applies KISS's own translation-TLS
test, every component of R p + t - q within beta, to all input correspondences
(KISS counts it on the pruned set only: ``info["kiss_final_inliers"]``).
Results are deterministic (same input -> same output).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError, require
from ..geometry import make_transform
from .base import SolverOutput, as_correspondences, invalid_output

_MIN_SCALED_BOUND = 0.01  # the binding refuses voxel_size < 5e-3; stay clear of it
_ROBIN_GAIN = 2.0  # compatibility edge at 2 beta
_SOLVER_GAIN = 1.0  # TLS noise bound beta


@dataclass(frozen=True)
class KissSolver:
    """Max k-core pruning + GNC-TLS with noise bound beta (cloud units).

    max_noise_bound (None: off): when KISS finds no valid solution at beta, prune and solve again at 2 beta,
    4 beta, ... while the bound stays at most this (the pipeline passes the consensus threshold the matches
    passed: a wider bound than that would take in matches the consensus rejected). The inliers reported are
    always those within beta under the pose found; ``info["noise_bound"]`` is the bound that solved it.
    """

    noise_bound: float
    max_noise_bound: float | None = None
    name: str = "kiss"

    def __post_init__(self) -> None:
        if not (self.noise_bound > 0 and math.isfinite(self.noise_bound)):
            raise ConfigError(f"KISS noise bound must be a positive finite number, got {self.noise_bound!r}")

    def solve(self, p: np.ndarray, q: np.ndarray, rng: np.random.Generator | None = None) -> SolverOutput:
        """p, q (N, 3) correspondences with q ~ R p + t -> SolverOutput. ``rng`` is unused (deterministic)."""
        start_time = time.perf_counter()
        p, q = as_correspondences(p, q)
        if len(p) < 3:  # no bound helps: not widened
            return invalid_output(len(p), reason=f"{len(p)} correspondences, KISS-Matcher needs at least 3",
                                  noise_bound=self.noise_bound)
        bound = self.noise_bound
        out = self._solve_at(p, q, bound)
        # LiDAR keypoint matches sit metres apart (two scans' FPS points): the consensus allows for it with
        # its range-scaled threshold, beta = 1.5 v does not and KISS finds 0-14 inliers on right poses
        while not out.valid and self.max_noise_bound is not None and 2 * bound <= self.max_noise_bound:
            bound *= 2
            out = self._solve_at(p, q, bound)
        out.info.update(noise_bound=bound, time_s=time.perf_counter() - start_time)
        return out

    def _solve_at(self, p: np.ndarray, q: np.ndarray, bound: float) -> SolverOutput:
        """One prune-and-solve at noise bound ``bound`` on at least 3 correspondences; inliers counted within
        ``self.noise_bound``."""
        n = len(p)
        kiss_matcher = require("kiss_matcher", "core", "the KISS-Matcher solver")

        # centred (and, for tiny bounds, scaled) float32 coordinates
        centre_p, centre_q = p.mean(axis=0), q.mean(axis=0)
        scale = max(1.0, _MIN_SCALED_BOUND / bound)
        src = list(((p - centre_p) * scale).astype(np.float32))
        tgt = list(((q - centre_q) * scale).astype(np.float32))
        config = kiss_matcher.KISSMatcherConfig(
            voxel_size=bound * scale,
            robin_noise_bound_gain=_ROBIN_GAIN,
            solver_noise_bound_gain=_SOLVER_GAIN,
            enable_noise_bound_clamping=False,
        )
        matcher = kiss_matcher.KISSMatcher(config)
        solution = matcher.prune_and_solve(src, tgt)
        kiss_inliers = int(matcher.get_num_final_inliers())
        info = {
            "kiss_valid": bool(solution.valid),
            "kiss_final_inliers": kiss_inliers,
            "kiss_rotation_inliers": int(matcher.get_num_rotation_inliers()),
            "coordinate_scale": scale,
        }
        if not solution.valid:
            return invalid_output(n, **info)

        R = np.asarray(solution.rotation, dtype=np.float64)
        # undo centring and scaling: q - c_q = R (p - c_p) + t_s / s
        t = np.asarray(solution.translation, dtype=np.float64).reshape(3) / scale + centre_q - R @ centre_p
        T = make_transform(R, t)
        residual = np.abs(p @ R.T + t - q)
        if min(int(np.all(residual <= bound, axis=1).sum()), kiss_inliers) < 3:
            return invalid_output(n, **info, reason="fewer than 3 inliers under the KISS solution")
        mask = np.all(residual <= self.noise_bound, axis=1)
        return SolverOutput(T, mask, int(mask.sum()), True, info)
