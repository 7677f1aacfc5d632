"""SE(3) and small linear-algebra helpers shared by every stage (float64, numpy).

Frame convention: ``T_target_source`` (4, 4) maps source points into the target frame,
``x_target = R @ x_source + t``.
"""
from __future__ import annotations

import numpy as np


def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(3, 3) rotation and (3,) translation -> (4, 4) homogeneous transform."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply (4, 4) ``T`` to (N, 3) points -> (N, 3)."""
    points = np.asarray(points)
    return points @ T[:3, :3].T + T[:3, 3]


def invert_transform(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (4, 4) transform."""
    R = T[:3, :3]
    return make_transform(R.T, -R.T @ T[:3, 3])


def translate_frames(T: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """The pose (4, 4) between the same two frames with every coordinate moved by ``shift`` (3,):
    x' = x + d in both frames, so x_t - d = R (x_s - d) + t  =>  x_t' = R x_s' + (t + d - R d).
    ``translate_frames(T, -o)`` takes a pose into frames centred at o, ``translate_frames(T, o)`` back."""
    R = T[:3, :3]
    d = np.asarray(shift, dtype=np.float64).reshape(3)
    return make_transform(R, T[:3, 3] + d - R @ d)


def median_displacement(points: np.ndarray, T_a: np.ndarray, T_b: np.ndarray) -> float:
    """Median over points (N, 3) of |T_a p - T_b p| (cloud units); 0 for no points."""
    if len(points) == 0:
        return 0.0
    moved = points @ (T_a[:3, :3] - T_b[:3, :3]).T + (T_a[:3, 3] - T_b[:3, 3])
    return float(np.median(np.linalg.norm(moved, axis=1)))


def rotation_z(theta: float | np.ndarray) -> np.ndarray:
    """Rotation(s) about +z by ``theta`` radians: scalar -> (3, 3), (B,) -> (B, 3, 3)."""
    theta = np.asarray(theta, dtype=np.float64)
    c, s = np.cos(theta), np.sin(theta)
    zero, one = np.zeros_like(theta), np.ones_like(theta)
    R = np.stack([np.stack([c, -s, zero], -1), np.stack([s, c, zero], -1), np.stack([zero, zero, one], -1)], -2)
    return R


def rotation_taking_to_z(z: np.ndarray) -> np.ndarray:
    """Minimal rotation(s) A with A @ z = +Z (Rodrigues), for (3,) or (B, 3) unit vectors.

    z = +Z gives the identity; z = -Z gives a rotation by pi about +x (any axis in
    the xy plane is minimal; x is chosen so the result is deterministic).
    Returns (3, 3) or (B, 3, 3).
    """
    z = np.asarray(z, dtype=np.float64)
    single = z.ndim == 1
    z = np.atleast_2d(z)
    z = z / np.linalg.norm(z, axis=1, keepdims=True)
    cos = z[:, 2]
    # axis = z x e_z = (z_y, -z_x, 0); |axis| = sin(angle)
    axis = np.stack([z[:, 1], -z[:, 0], np.zeros_like(cos)], axis=1)
    sin = np.linalg.norm(axis, axis=1)
    A = np.repeat(np.eye(3)[None], len(z), axis=0)
    general = sin > 1e-12
    if np.any(general):
        k = axis[general] / sin[general, None]
        K = np.zeros((len(k), 3, 3))
        K[:, 0, 2], K[:, 1, 2] = k[:, 1], -k[:, 0]
        K[:, 2, 0], K[:, 2, 1] = -k[:, 1], k[:, 0]
        K[:, 0, 1], K[:, 1, 0] = -k[:, 2], k[:, 2]
        s = sin[general, None, None]
        c = cos[general, None, None]
        A[general] = np.eye(3) + s * K + (1 - c) * (K @ K)
    flipped = (~general) & (cos < 0)
    A[flipped] = np.diag([1.0, -1.0, -1.0])
    return A[0] if single else A


def pca(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean-centred PCA of (N, 3) points.

    Returns (eigenvalues (3,), eigenvectors (3, 3) as columns), sorted descending,
    so ``eigenvalues[0] >= eigenvalues[1] >= eigenvalues[2]`` and column 2 is v3.
    """
    points = np.asarray(points, dtype=np.float64)
    centred = points - points.mean(axis=0)
    cov = centred.T @ centred / max(len(points), 1)
    values, vectors = np.linalg.eigh(cov)
    order = np.argsort(values)[::-1]
    return values[order], vectors[:, order]


def canonical_frame(points: np.ndarray, max_points: int = 100_000) -> tuple[np.ndarray, np.ndarray]:
    """A frame that moves with the cloud: (centre (3,), axes (3, 3) as columns), docs/ALGORITHM.md section 1.7.

    centre: the centroid of an evenly strided sample of at most ``max_points`` rows (the stride reads the row
    order only, so a moved copy samples the same rows); axes: that sample's principal axes, largest first, each
    signed so the sample's third moment along it is >= 0, the last one their cross product (right-handed).
    For any rigid motion M of the cloud, the frame of M(points) is M applied to this one (exactly, up to
    rounding, where the eigenvalues and the third moments are distinct from each other and from 0), so a grid
    laid out in it covers the same points however the cloud was placed.
    """
    sample = strided_sample(np.asarray(points, dtype=np.float64), max_points)
    centre = sample.mean(axis=0)
    _, axes = pca(sample)
    along = (sample - centre) @ axes[:, :2]
    skew = np.sum(along * along * along, axis=0)  # not ** 3: NumPy's pow took 10 ms of 18 on 100k points
    axes[:, :2] *= np.where(skew < 0.0, -1.0, 1.0)
    axes[:, 2] = np.cross(axes[:, 0], axes[:, 1])
    return centre, axes


def in_frame(points: np.ndarray, frame: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """points (N, 3) in the coordinates of frame = (centre (3,), axes (3, 3) as columns), ``canonical_frame``'s."""
    return (points - frame[0]) @ frame[1]


def strided_sample(points: np.ndarray, max_points: int) -> np.ndarray:
    """At most ``max_points`` evenly strided rows of points (N, 3): deterministic, spread over the cloud's
    storage order (voxel order after downsampling)."""
    if len(points) <= max_points:
        return points
    # the step (N - 1) / (max_points - 1) exceeds 1, so the floored positions are distinct and increasing
    # already (no np.unique: it cost 10 ms on a 300k-point cloud)
    return points[np.linspace(0, len(points) - 1, max_points).astype(np.int64)]


def local_normals(points: np.ndarray, neighbour_index: np.ndarray) -> np.ndarray:
    """Unit normals (Q, 3), sign arbitrary: the smallest principal axis of each query's neighbours.

    points (N, 3); neighbour_index (Q, k) rows into points (a k-d tree's k nearest, k >= 3).
    """
    local = points[neighbour_index] - points[neighbour_index].mean(axis=1, keepdims=True)
    _, vectors = np.linalg.eigh(np.einsum("nki,nkj->nij", local, local))
    return vectors[:, :, 0]  # smallest eigenvalue's vector


def bounds(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, D) -> per-column (min (D,), max (D,)). Column by column: on a C-ordered (N, 3) array NumPy's
    ``min(axis=0)`` walks rows of three and is 20x slower (21 ms against 0.9 ms for both at 313k points)."""
    points = np.asarray(points)
    columns = range(points.shape[1])
    return (np.array([points[:, k].min() for k in columns]), np.array([points[:, k].max() for k in columns]))


def in_ball(points: np.ndarray, ball: tuple[float, float, float, float]) -> np.ndarray:
    """(N, 3) -> (N,) bool: within the closed ball = (x, y, z, radius)."""
    return np.linalg.norm(np.asarray(points) - np.asarray(ball[:3]), axis=1) <= ball[3]


def rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """RRE = arccos((tr(R_est^T R_gt) - 1) / 2) in degrees."""
    cos = (np.trace(R_est.T @ R_gt) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def translation_error(t_est: np.ndarray, t_gt: np.ndarray) -> float:
    """RTE = |t_est - t_gt| in cloud units."""
    return float(np.linalg.norm(np.asarray(t_est) - np.asarray(t_gt)))


def transform_errors(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    """(RTE, RRE in degrees) between two (4, 4) transforms."""
    return translation_error(T_est[:3, 3], T_gt[:3, 3]), rotation_error_deg(T_est[:3, :3], T_gt[:3, :3])


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniformly random rotation (3, 3) from a seeded generator."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def kabsch(p: np.ndarray, q: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Weighted least-squares rigid transform (4, 4) with q ~ R p + t; p, q (N, 3)."""
    p = np.asarray(p, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    w = np.ones(len(p)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / max(w.sum(), 1e-300)
    mp, mq = w @ p, w @ q
    H = (p - mp).T @ ((q - mq) * w[:, None])
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return make_transform(R, mq - R @ mp)


def batched_kabsch(ps: np.ndarray, qs: np.ndarray, yaw_only: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares R (B, 3, 3), t (B, 3) with qs ~ R ps + t for point sets (B, K, 3).

    yaw_only: R a rotation about z (gravity mode: both clouds levelled), the closed-form 2-D fit of the x, y
    coordinates; t is free in all three axes."""
    mp, mq = ps.mean(axis=1), qs.mean(axis=1)
    if yaw_only:
        a, b = ps - mp[:, None], qs - mq[:, None]
        sin = np.einsum("bk,bk->b", a[..., 0], b[..., 1]) - np.einsum("bk,bk->b", a[..., 1], b[..., 0])
        cos = np.einsum("bk,bk->b", a[..., 0], b[..., 0]) + np.einsum("bk,bk->b", a[..., 1], b[..., 1])
        R = rotation_z(np.arctan2(sin, cos)).reshape(-1, 3, 3)
        return R, mq - np.einsum("bij,bj->bi", R, mp)
    H = np.einsum("bki,bkj->bij", ps - mp[:, None], qs - mq[:, None])
    U, _, Vt = np.linalg.svd(H)
    V = np.swapaxes(Vt, 1, 2)
    d = np.sign(np.linalg.det(V @ np.swapaxes(U, 1, 2)))
    d[d == 0] = 1.0
    V[:, :, 2] *= d[:, None]
    R = V @ np.swapaxes(U, 1, 2)
    t = mq - np.einsum("bij,bj->bi", R, mp)
    return R, t
