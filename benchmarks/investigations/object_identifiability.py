"""Can any geometric criterion pick the true pose of a scanned pair? An oracle that does not use bufferx.

    python benchmarks/investigations/object_identifiability.py --csv runs/synth_test/pairs.csv --case _object [--starts 200]

For each pair (clouds with their scanner at the frame origin: ``bufferx synth`` sets, whose sources are
re-oriented about their own origin; not ``move_pairs.py`` copies, which translate the source):

* a multi-start point-to-plane ICP (Open3D) from ``--starts`` uniform random rotations, centroids aligned,
  on both clouds voxelised at 1/60 of the target's diagonal (v), cut-offs 4 v then 1.5 v;
* each converged pose, and the true one, scored by its **fit** (share of source points within 1.5 v of the
  target) and its **free-space violations**: the share of one cloud's points that, under the pose, lie more
  than 2 v in front of the other cloud's surface along that scanner's rays (where its scanner saw through
  empty space), both ways. Rays are binned at twice the median angular spacing of the scanner's points.

A pair is *identifiable by fit* when the best-fitting start is the truth (within 10 deg); *by fit and free
space* when the best-fitting start among those with under 2 % violations (both ways) is; *not identifiable*
when a start at least 10 deg from the truth has under 2 % violations and fits at least as well as the true
pose itself (so no criterion built on fit and visibility prefers the truth); otherwise *not settled* (no
start reached the truth, and none beat it). Prints a Markdown table.
"""
from __future__ import annotations

import argparse

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from bufferx.bench.metrics import registration_errors
from bufferx.datasets import get_dataset, load_cloud
from bufferx.geometry import invert_transform, transform_points

FIT_VOXELS = 1.5
FREE_SPACE_VOXELS = 2.0
MAX_VIOLATION = 0.02


class RangeImage:
    """One scanner's view (scanner at the origin of ``points`` (N, 3)): nearest range per angular bin."""

    def __init__(self, points: np.ndarray) -> None:
        unit = points / np.linalg.norm(points, axis=1, keepdims=True)
        self.axis = unit.mean(axis=0) / np.linalg.norm(unit.mean(axis=0))
        helper = np.array([1.0, 0.0, 0.0]) if abs(self.axis[2]) > 0.9 else np.array([0.0, 0.0, 1.0])
        self.x = np.cross(self.axis, helper) / np.linalg.norm(np.cross(self.axis, helper))
        self.y = np.cross(self.axis, self.x)
        self.step = 2.0 * float(np.median(cKDTree(unit).query(unit, k=2)[0][:, 1]))
        keys, _ = self._keys(points)
        self.bins, inverse = np.unique(keys, return_inverse=True)
        self.nearest = np.full(len(self.bins), np.inf)
        np.minimum.at(self.nearest, inverse, np.linalg.norm(points, axis=1))

    def _keys(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        unit = points / np.linalg.norm(points, axis=1, keepdims=True)
        along = unit @ self.axis
        a = np.floor(np.arctan2(unit @ self.x, along) / self.step).astype(np.int64)
        b = np.floor(np.arctan2(unit @ self.y, along) / self.step).astype(np.int64)
        return a * 1_000_003 + b, along > 0

    def violations(self, points: np.ndarray, margin: float) -> float:
        """Share of ``points`` (this scanner's frame) more than ``margin`` in front of its surface."""
        keys, ahead = self._keys(points)
        slot = np.clip(np.searchsorted(self.bins, keys), 0, len(self.bins) - 1)
        seen = ahead & (self.bins[slot] == keys)
        nearer = np.linalg.norm(points, axis=1) < self.nearest[slot] - margin
        return float(np.mean(seen & nearer))


def examine(source: np.ndarray, target: np.ndarray, T_true: np.ndarray, starts: int) -> dict:
    import open3d as o3d

    reg = o3d.pipelines.registration
    v = float(np.linalg.norm(target.max(0) - target.min(0))) / 60.0
    clouds = []
    for points in (source, target):
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
        cloud = cloud.voxel_down_sample(v)
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(15))
        clouds.append(cloud)
    S, T = (np.asarray(c.points) for c in clouds)
    views = RangeImage(S), RangeImage(T)
    tree = cKDTree(T)

    def score(M: np.ndarray) -> tuple[float, float]:
        mapped = transform_points(M, S)
        fit = float(np.mean(tree.query(mapped)[0] < FIT_VOXELS * v))
        violation = max(views[1].violations(mapped, FREE_SPACE_VOXELS * v),
                        views[0].violations(transform_points(invert_transform(M), T), FREE_SPACE_VOXELS * v))
        return fit, violation

    rows = []
    for R in Rotation.random(starts, random_state=1).as_matrix():
        M = np.eye(4)
        M[:3, :3], M[:3, 3] = R, T.mean(0) - R @ S.mean(0)
        for distance, iterations in ((4.0 * v, 30), (FIT_VOXELS * v, 20)):
            M = reg.registration_icp(clouds[0], clouds[1], distance, M, reg.TransformationEstimationPointToPlane(),
                                     reg.ICPConvergenceCriteria(max_iteration=iterations)).transformation
        rows.append((*score(M), registration_errors(M, T_true)[1]))
    rows = np.array(rows)
    by_fit = rows[np.argmax(rows[:, 0])]
    clean = rows[rows[:, 1] < MAX_VIOLATION]
    by_both = clean[np.argmax(clean[:, 0])] if len(clean) else None
    truth = score(np.asarray(T_true, np.float64))
    beaten = bool(np.any((clean[:, 2] >= 10.0) & (clean[:, 0] >= truth[0]))) if len(clean) else False
    return {"truth": truth, "near_truth": int(np.sum(rows[:, 2] < 10.0)), "by_fit": by_fit, "by_both": by_both,
            "beaten": beaten}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--csv", action="append", required=True, help="a pairs CSV (repeat)")
    parser.add_argument("--case", default="", help="only cases whose id contains this")
    parser.add_argument("--starts", type=int, default=200)
    args = parser.parse_args()
    print("| pair | truth: fit / violations | starts within 10 deg | best fit: fit / violations / RRE | "
          f"best fit with violations < {MAX_VIOLATION:.0%}: fit / RRE | identifiable |")
    print("|---|---|---|---|---|---|")
    for csv in args.csv:
        pairs = get_dataset("pairs", root=csv)
        for index in range(len(pairs)):
            pair = pairs[index]
            if args.case not in pair.case_id:
                continue
            out = examine(np.asarray(load_cloud(pair.source)), np.asarray(load_cloud(pair.target)),
                          pair.T_target_source_gt, args.starts)
            fit, both = out["by_fit"], out["by_both"]
            verdict = ("by fit" if fit[2] < 10 else "not identifiable" if out["beaten"]
                       else "by fit and free space" if both is not None and both[2] < 10 else "not settled")
            both_text = "-" if both is None else f"{both[0]:.2f} / {both[2]:.0f} deg"
            print(f"| {pair.case_id} | {out['truth'][0]:.2f} / {out['truth'][1]:.3f} | {out['near_truth']} | "
                  f"{fit[0]:.2f} / {fit[1]:.3f} / {fit[2]:.0f} deg | {both_text} | {verdict} |", flush=True)


if __name__ == "__main__":
    main()
