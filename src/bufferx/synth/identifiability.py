"""Can a simulated object pair's true pose be told from its data? The identifiability oracle of ``write_pairs``.

A pair is *unidentifiable* when a pose distinct from the truth fits the target alike: no method can prefer
the truth from the two clouds (a solid of revolution turned about its axis, a near-sphere, an ellipsoid
turned 180 deg). The oracle knows the object (its mesh) and tries its likely symmetries: turns about each of
the object's principal axes through its centre (``TURN_STEP_DEG`` apart) and the 59 turns of the icosahedral
group about its centre (rotations spread over all of SO(3), within about 45 deg of any rotation: for
symmetries about other axes, as a 180 deg flip about a diagonal), applied on top of the true pose in the
target frame, each refined by the pipeline's own local verification (``verification.verify_pose``: a short
robust point-to-plane ICP) so a near-symmetry settles into its best fit. A refined candidate is *distinct*
when it is more than the verification's rival bounds from the truth (10 deg, or 10 voxels of median
displacement), and *fits alike* when it puts the source on the target at least as closely as the truth does,
by the benchmark's rule "right up to symmetry" (``bench.metrics.fits_alike``, docs/ALGORITHM.md section 10.1):
a pair is unidentifiable exactly when a distinct pose would score right up to symmetry. (The pipeline's coarser
bar, overlaps within 2.5 voxels not significantly apart, also passed poses the truth fits twice as closely.)
The voxel is half of ``pairs.overlap_radius(target)`` (the simulated pairs' "two voxels"). Deterministic.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..config import VerificationConfig
from ..geometry import make_transform, median_displacement, rotation_error_deg
from ..verification import RIVAL_MIN_ROTATION_DEG, RIVAL_MIN_SHIFT_VOXELS, TargetSurface, strided_sample, verify_pose

__all__ = ["TURN_STEP_DEG", "AlikeTruth", "Identifiability", "identifiability", "object_axes"]

TURN_STEP_DEG = 30.0  # candidate turns about each principal axis: 30, 60, ..., 330 deg


@dataclass(frozen=True)
class AlikeTruth:
    """A pose distinct from the truth that fits alike. T_target_source (4, 4); rotation_deg / shift_voxels: from
    the truth (degrees; median displacement of the source sample, voxels); distance / truth_distance: the fit
    distances ``bench.metrics.FitComparison.estimate_distance`` / ``truth_distance`` (cloud units)."""

    T_target_source: np.ndarray
    rotation_deg: float
    shift_voxels: float
    distance: float
    truth_distance: float


@dataclass(frozen=True)
class Identifiability:
    """The oracle's verdict: identifiable (no candidate fits alike), the alike poses found (best fit first), the
    candidates tried and the voxel (metres) the fit was measured at."""

    identifiable: bool
    alike: tuple[AlikeTruth, ...]
    candidates: int
    voxel: float

    def to_dict(self) -> dict:
        """JSON-ready (a simulated pair's ``meta["identifiability"]``)."""
        return {"identifiable": self.identifiable, "candidates": self.candidates, "voxel": self.voxel,
                "alike": [{"rotation_deg": a.rotation_deg, "shift_voxels": a.shift_voxels, "distance": a.distance,
                           "truth_distance": a.truth_distance} for a in self.alike]}


def object_axes(surface_points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(centre (3,), axes (3, 3), one unit principal axis per row) of an object's surface sample (K, 3)."""
    centre = surface_points.mean(axis=0)
    _, vectors = np.linalg.eigh(np.cov((surface_points - centre).T))
    return centre, vectors.T


def _turn(centre: np.ndarray, axis: np.ndarray, degrees: float) -> np.ndarray:
    """(4, 4): a turn by ``degrees`` about the line through centre (3,) along the unit axis (3,)."""
    from scipy.spatial.transform import Rotation

    R = Rotation.from_rotvec(math.radians(degrees) * axis).as_matrix()
    return make_transform(R, centre - R @ centre)


def identifiability(source: np.ndarray, target: np.ndarray, T_target_source: np.ndarray, centre: np.ndarray,
                    axes: np.ndarray, voxel: float) -> Identifiability:
    """The oracle (module docstring) on source (N, 3), target (M, 3) and the true T_target_source (4, 4), with the
    object's centre (3,) and principal axes (3, 3) in the target frame and the voxel (cloud units)."""
    from ..bench.metrics import fits_alike  # the one rule of "fits as closely as the truth"

    cfg = VerificationConfig()
    surface = TargetSurface(target, cfg.normal_neighbours)
    sample = strided_sample(np.asarray(source, dtype=np.float64), cfg.max_points)
    T_true = np.asarray(T_target_source, dtype=np.float64)
    alike: list[AlikeTruth] = []
    turns = [_turn(centre, axis, float(degrees)) for axis in np.asarray(axes, dtype=np.float64)
             for degrees in np.arange(TURN_STEP_DEG, 360.0 - 1e-9, TURN_STEP_DEG)]
    turns += [_turn(centre, rotvec / np.linalg.norm(rotvec), math.degrees(np.linalg.norm(rotvec)))
              for rotvec in _icosahedral_rotvecs()]
    for turn in turns:
        T = verify_pose(sample, surface, turn @ T_true, voxel, cfg).T_target_source
        rotation = rotation_error_deg(T[:3, :3], T_true[:3, :3])
        shift = median_displacement(sample, T, T_true) / voxel
        if rotation <= RIVAL_MIN_ROTATION_DEG and shift <= RIVAL_MIN_SHIFT_VOXELS:
            continue  # the refinement went back to the truth
        fit = fits_alike(sample, target, T, T_true)
        if fit is not None and fit.alike:
            alike.append(AlikeTruth(T, rotation, shift, fit.estimate_distance, fit.truth_distance))
    alike.sort(key=lambda a: a.distance)
    return Identifiability(not alike, tuple(alike), len(turns), float(voxel))


def _icosahedral_rotvecs() -> np.ndarray:
    """(59, 3): the rotation vectors of the icosahedral group's 59 turns other than the identity."""
    from scipy.spatial.transform import Rotation

    rotvecs = Rotation.create_group("I").as_rotvec()
    return rotvecs[np.linalg.norm(rotvecs, axis=1) > 1e-6]
