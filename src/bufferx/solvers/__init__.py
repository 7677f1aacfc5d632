"""Solvers: correspondences -> T_target_source (docs/ALGORITHM.md section 7)."""
from __future__ import annotations

from ..config import SolverConfig
from ..errors import ConfigError
from .base import Solver, SolverOutput
from .kiss import KissSolver
from .ransac import RansacSolver
from .refit import kabsch_refit

__all__ = ["Solver", "SolverOutput", "RansacSolver", "KissSolver", "kabsch_refit", "make_solver", "solver_threshold"]


def solver_threshold(cfg: SolverConfig, voxel_size: float) -> float:
    """The residual the chosen solver calls an inlier, in cloud units (also the refinement's tau)."""
    if cfg.name == "ransac":
        return float(cfg.ransac_distance if cfg.ransac_distance is not None else cfg.ransac_distance_voxels * voxel_size)
    return float(cfg.kiss_noise_bound_voxels * voxel_size)


def make_solver(cfg: SolverConfig, voxel_size: float, match_threshold: float | None = None) -> Solver:
    """The solver ``cfg.name`` with its distances in cloud units from the voxel size v.

    "ransac": inlier distance = cfg.ransac_distance, or ransac_distance_voxels * v when None.
    "kiss": noise bound beta = kiss_noise_bound_voxels * v; with ``cfg.kiss_widen`` "consensus", widened
    (doubled) after a failure while at most ``match_threshold`` (the consensus threshold of the matches given).
    """
    if not voxel_size > 0:
        raise ConfigError(f"the solver needs a positive voxel size, got {voxel_size!r}")
    if cfg.name == "ransac":
        return RansacSolver(
            distance=solver_threshold(cfg, voxel_size),
            max_iterations=int(cfg.ransac_iterations),
            confidence=float(cfg.ransac_confidence),
            edge_ratio=float(cfg.ransac_edge_ratio),
        )
    if cfg.name == "kiss":
        if cfg.kiss_widen not in ("consensus", "none"):
            raise ConfigError(f"solver.kiss_widen: {cfg.kiss_widen!r} is not one of consensus, none")
        widen_to = match_threshold if cfg.kiss_widen == "consensus" else None
        return KissSolver(noise_bound=solver_threshold(cfg, voxel_size), max_noise_bound=widen_to)
    raise ConfigError(f"solver.name {cfg.name!r} is not one of ['ransac', 'kiss']")
