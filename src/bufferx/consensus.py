"""Per-match pose hypotheses and cross-scale consensus maximisation (docs/ALGORITHM.md sections 5.3 and 6).

Every mutual match m gives one rigid hypothesis (R_m, t_m) from its two local
frames and its yaw; [ours] in LRF mode, triples of mutually compatible matches
give more, from the matched positions alone (``triple_hypotheses``), for
surfaces whose local frames or yaws are unreliable. Match m is an inlier of hypothesis n when
``|R_n p_m + t_n - q_m| < eps_m``; the hypothesis with the most inliers wins.

What the hypotheses say about the final pose, for the confidence (``evidence.Evidence``):
``scale_agreement_evidence`` compares each scale's own best hypothesis with it, ``distinct_rival``
finds the best-supported *different* pose (refined on its own inliers).

The H x L check is done in blocks of hypotheses, so memory is O(chunk * L). The
squared residual of a block is one matrix product: with centred coordinates
|R p + t - q|^2 = |p|^2 + |q|^2 + |t|^2 + 2 (R^T t).p - 2 t.q - 2 <R, q p^T>,
evaluated in float64 (float32 loses too much to cancellation at 100 m ranges).
"""
from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import TYPE_CHECKING, Sequence

import numpy as np
from scipy.spatial.distance import cdist

from .errors import ConfigError, PointCloudError
from .evidence import AGREEMENT_MAX_ROTATION_DEG, AGREEMENT_MAX_SHIFT_VOXELS, ScaleMatches
from .geometry import batched_kabsch, make_transform, median_displacement, rotation_error_deg, rotation_z
from .patches import NUM_AZIMUTH
from .solvers.refit import kabsch_refit

if TYPE_CHECKING:  # torch is imported only by _inlier_blocks, and only off the numpy path (_use_numpy)
    import torch


def hypotheses_from_matches(
    p: np.ndarray, q: np.ndarray, A_p: np.ndarray, A_q: np.ndarray, theta: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """One rigid hypothesis per match: R = A_q^T Rz(theta) A_p, t = q - R p.

    p, q (L, 3) matched keypoints (source, target); A_p, A_q (L, 3, 3) the local
    frame rotations taking each patch's z axis to +Z, then about +Z by the patch's canonical yaw (patches.framed_patches; gravity mode: that yaw only);
    theta (L,) yaw in radians. Returns R (L, 3, 3), t (L, 3), float64.
    """
    p = np.asarray(p, dtype=np.float64).reshape(-1, 3)
    q = np.asarray(q, dtype=np.float64).reshape(-1, 3)
    A_p = np.asarray(A_p, dtype=np.float64).reshape(-1, 3, 3)
    A_q = np.asarray(A_q, dtype=np.float64).reshape(-1, 3, 3)
    theta = np.asarray(theta, dtype=np.float64).reshape(-1)
    sizes = {len(p), len(q), len(A_p), len(A_q), len(theta)}
    if len(sizes) != 1:
        raise PointCloudError(
            f"hypotheses_from_matches: p, q, A_p, A_q, theta must have the same length, got "
            f"{len(p)}, {len(q)}, {len(A_p)}, {len(A_q)}, {len(theta)}"
        )
    Rz = rotation_z(theta).reshape(-1, 3, 3)
    R = np.einsum("lji,ljk,lkm->lim", A_q, Rz, A_p)  # A_q^T @ Rz @ A_p
    t = q - np.einsum("lij,lj->li", R, p)
    return R, t


def triple_hypotheses(
    p: np.ndarray,
    q: np.ndarray,
    eps: np.ndarray,
    rng: np.random.Generator,
    num_seeds: int,
    draws_per_seed: int = 16,
    yaw_only: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """[ours] Rigid hypotheses from triples of mutually compatible matches, for where the local frames fail.

    A per-match hypothesis needs both patches' local frames and their yaw to be right; on small, smooth or
    sparse surfaces they often are not, while the matched points themselves are (measured on simulated CAD
    samples: none of 80 right matches gave a hypothesis within 10 deg of the truth). Three right matches fix
    a pose from their positions alone. Two matches i, j are compatible when a rigid motion can keep their
    distance: ``| |p_i - p_j| - |q_i - q_j| | < (eps_i + eps_j) / 2``. For ``num_seeds`` matches drawn
    at random, ``draws_per_seed`` pairs (j, k) are drawn from the seed's compatible matches; a triple is
    kept when j and k are compatible too and its triangle is not degenerate (every side longer than twice
    the largest of its eps, the angle at the seed between 6 and 174 deg); Kabsch fits each kept triple,
    about z alone with ``yaw_only`` (gravity mode, where every hypothesis is a yaw).

    p, q (L, 3) matches, eps (L,) their inlier thresholds -> R (K, 3, 3), t (K, 3) and the triples (K, 3)
    int64 (match indices), K <= num_seeds * draws_per_seed (none when L < 3 or num_seeds < 1).
    """
    p = np.asarray(p, dtype=np.float64).reshape(-1, 3)
    q = np.asarray(q, dtype=np.float64).reshape(-1, 3)
    eps = np.asarray(eps, dtype=np.float64).reshape(-1)
    L = len(p)
    if L < 3 or int(num_seeds) < 1 or int(draws_per_seed) < 1:
        return _no_triples()
    seeds = rng.choice(L, size=min(int(num_seeds), L), replace=False)
    # (S, L); the side-length bound also drops the seed itself
    compatible = _compatible(cdist(p[seeds], p), cdist(q[seeds], q), eps[seeds, None], eps[None])
    triples = []
    for row, seed in enumerate(seeds):
        partners = np.flatnonzero(compatible[row])
        if len(partners) < 2:
            continue
        draws = rng.choice(len(partners), size=(int(draws_per_seed), 2))
        j, k = partners[draws[:, 0]], partners[draws[:, 1]]
        keep = j != k
        triples.append(np.stack([np.full(int(keep.sum()), seed), j[keep], k[keep]], axis=1))
    if not triples:
        return _no_triples()
    i, j, k = np.concatenate(triples).T
    keep = _compatible(np.linalg.norm(p[j] - p[k], axis=1), np.linalg.norm(q[j] - q[k], axis=1), eps[j], eps[k])
    a, b = p[j] - p[i], p[k] - p[i]
    sine = np.linalg.norm(np.cross(a, b), axis=1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1),
                                                               1e-300)
    keep &= sine > 0.1
    i, j, k = i[keep], j[keep], k[keep]
    if len(i) == 0:
        return _no_triples()
    index = np.stack([i, j, k], axis=1).astype(np.int64)  # (K, 3)
    R, t = batched_kabsch(p[index], q[index], yaw_only=yaw_only)
    return R, t, index


def _compatible(d_p: np.ndarray, d_q: np.ndarray, eps_a: np.ndarray, eps_b: np.ndarray) -> np.ndarray:
    """Match pairs (a, b) a rigid motion can hold and a triangle can use: their distances in the source (d_p) and
    the target (d_q) differ by under (eps_a + eps_b) / 2, and d_p exceeds twice the larger eps. Broadcasts."""
    return (np.abs(d_p - d_q) < 0.5 * (eps_a + eps_b)) & (d_p > 2.0 * np.maximum(eps_a, eps_b))


def _no_triples() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)


def resolve_threshold_rule(rule: str, source_has_viewpoint: bool) -> str:
    """``consensus.threshold_rule`` with "auto" resolved: "scanner" for a source with an estimated view point
    (bootstrap.estimate_viewpoint), else "voxel"."""
    if rule != "auto":
        return rule
    return "scanner" if source_has_viewpoint else "voxel"


def uses_triples(rule: str, mode: str) -> bool:
    """``consensus.triple_hypotheses`` for a pair in ``mode``: "all" always, "lrf" in LRF mode only."""
    return rule == "all" or (rule == "lrf" and mode == "lrf")


def inlier_thresholds(
    p: np.ndarray,
    rule: str,
    *,
    voxel_size: float | None = None,
    range_lambda: float | None = None,
    voxel_factor: float | None = None,
    origin: np.ndarray | None = None,
    num_azimuth_bins: int = NUM_AZIMUTH,
) -> np.ndarray:
    """Per-match inlier threshold eps (L,) for source keypoints p (L, 3).

    "range" (reference): eps_m = |p_m - origin| * (pi / W) * range_lambda, the
    displacement a half-bin yaw error causes at the point's range; ``origin`` is
    the sensor origin expressed in the working (offset-subtracted) frame.
    "voxel" [ours]: eps_m = voxel_factor * voxel_size for every match.
    "scanner" [ours]: the larger of the two, for a source taken by one scanner from ``origin`` (its
    keypoints thin out with range, and so do the true matches' position errors).
    """
    p = np.asarray(p, dtype=np.float64).reshape(-1, 3)
    if rule == "scanner":
        return np.maximum(
            inlier_thresholds(p, "range", range_lambda=range_lambda, origin=origin, num_azimuth_bins=num_azimuth_bins),
            inlier_thresholds(p, "voxel", voxel_size=voxel_size, voxel_factor=voxel_factor))
    if rule == "range":
        if range_lambda is None or not range_lambda > 0:
            raise ConfigError(f"consensus.range_lambda must be a positive number for the 'range' rule, got {range_lambda!r}")
        o = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64).reshape(3)
        return np.linalg.norm(p - o, axis=1) * (np.pi / num_azimuth_bins) * range_lambda
    if rule == "voxel":
        if voxel_factor is None or not voxel_factor > 0:
            raise ConfigError(f"consensus.voxel_factor must be a positive number for the 'voxel' rule, got {voxel_factor!r}")
        if voxel_size is None or not voxel_size > 0:
            raise ConfigError(f"the 'voxel' consensus rule needs a positive voxel size, got {voxel_size!r}")
        return np.full(len(p), float(voxel_factor) * float(voxel_size))
    # the pipeline resolves consensus.threshold_rule "auto" to "scanner" or "voxel" before calling here
    raise ConfigError(f"consensus.threshold_rule {rule!r} is not one of ['range', 'voxel', 'scanner']")


def count_inliers(
    R: np.ndarray,
    t: np.ndarray,
    p: np.ndarray,
    q: np.ndarray,
    eps: np.ndarray,
    chunk_size: int = 256,
    device: str | torch.device = "cpu",
) -> np.ndarray:
    """Inlier count of every hypothesis: counts (H,) int64.

    R (H, 3, 3), t (H, 3) hypotheses; p, q (L, 3) matches; eps (L,) thresholds.
    Match m counts for hypothesis n when |R_n p_m + t_n - q_m| < eps_m.
    """
    counts = np.zeros(len(np.asarray(t).reshape(-1, 3)), dtype=np.int64)
    for start, mask in _inlier_blocks(R, t, p, q, eps, chunk_size, device):
        counts[start : start + len(mask)] = _to_numpy(mask).sum(axis=1)
    return counts


def best_hypothesis(
    R: np.ndarray,
    t: np.ndarray,
    p: np.ndarray,
    q: np.ndarray,
    eps: np.ndarray,
    chunk_size: int = 256,
    device: str | torch.device = "cpu",
) -> tuple[int, np.ndarray, np.ndarray]:
    """The hypothesis with the most inliers (ties: lowest index).

    Returns (best_index, inlier_mask (L,) bool of the winner, counts (H,) int64).
    With no hypotheses: (-1, all-False mask, empty counts).
    """
    counts = count_inliers(R, t, p, q, eps, chunk_size, device)
    num_matches = len(np.asarray(p).reshape(-1, 3))
    if len(counts) == 0:
        return -1, np.zeros(num_matches, dtype=bool), counts
    best = int(np.argmax(counts))  # argmax returns the first maximum
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    t = np.asarray(t, dtype=np.float64).reshape(-1, 3)
    # same kernel as the counts, so the mask always agrees with counts[best]
    _, mask = next(_inlier_blocks(R[best : best + 1], t[best : best + 1], p, q, eps, 1, device))
    return best, _to_numpy(mask)[0], counts


def consensus_margin(counts: np.ndarray, inlier_mask: np.ndarray | None = None,
                     triples: np.ndarray | None = None) -> float:
    """How clearly the winner stands out: rival count / best count, in [0, 1].

    Lower is clearer. Without ``inlier_mask`` the rival is simply the second
    highest count; but the hypotheses of the winner's own inliers are near
    copies of the winner, so that ratio is close to 1 on every success. With
    ``inlier_mask`` (the winner's inliers over the L matches; the first L
    hypotheses one per match) those copies are left out and the rival is the
    best hypothesis none of whose own matches is a winner inlier. ``triples``
    (K, 3): the matches of hypotheses L .. L + K - 1 (``triple_hypotheses``),
    so len(counts) == L + K. 1.0 when the best count is 0; 0.0 when there is
    no rival.
    """
    counts = np.asarray(counts, dtype=np.int64).reshape(-1)
    if len(counts) == 0:
        return 1.0
    best = int(counts.max())
    if best == 0:
        return 1.0
    if inlier_mask is None:
        if len(counts) < 2:
            return 0.0
        rival = int(np.partition(counts, -2)[-2])
    else:
        inlier_mask = np.asarray(inlier_mask, dtype=bool).reshape(-1)
        triples = np.zeros((0, 3), dtype=np.int64) if triples is None else np.asarray(triples).reshape(-1, 3)
        if len(inlier_mask) + len(triples) != len(counts):
            raise PointCloudError(
                f"consensus_margin: inlier_mask has {len(inlier_mask)} entries and {len(triples)} triples but there "
                f"are {len(counts)} hypotheses; it needs one hypothesis per match, then one per triple"
            )
        copies = np.concatenate([inlier_mask, inlier_mask[triples].any(axis=1)])
        others = counts[~copies]
        rival = int(others.max()) if len(others) else 0
    return rival / best


@dataclass(frozen=True)
class ScaleAgreement:
    """Per scale that ran (in run order): its own best hypothesis against the final pose, None for a
    scale without matches. rotation_deg: rotation angle to the final pose; shift_voxels: median
    displacement |T_k p - T p| / voxel over that hypothesis' inlier matches; consensus: its inliers."""

    rotation_deg: tuple[float | None, ...]
    shift_voxels: tuple[float | None, ...]
    consensus: tuple[int | None, ...]


def scale_agreement_evidence(
    scales: Sequence[ScaleMatches],
    eps: np.ndarray,
    T: np.ndarray,
    voxel: float,
    chunk_size: int = 256,
) -> ScaleAgreement:
    """Per scale: how far its own best hypothesis is from the final pose T (4, 4).

    scales: each scale's matches as the pipeline pools them (``ScaleMatches.pool``); eps: the pooled
    per-match inlier thresholds (sum L_k,). Each scale's best hypothesis is chosen on that scale's
    own matches (independent of the other scales).
    """
    rotations: list[float | None] = []
    shifts: list[float | None] = []
    consensus: list[int | None] = []
    start = 0
    for scale in scales:
        p, q, R, t = scale.p, scale.q, scale.R, scale.t
        n = len(p)
        eps_k = eps[start : start + n]
        start += n
        if n == 0:
            rotations.append(None)
            shifts.append(None)
            consensus.append(None)
            continue
        best, mask, _ = best_hypothesis(R, t, p, q, eps_k, chunk_size)
        T_k = make_transform(R[best], t[best])
        rotations.append(rotation_error_deg(T_k[:3, :3], T[:3, :3]))
        support = p[mask] if mask.any() else p[best : best + 1]
        shifts.append(median_displacement(support, T_k, T) / voxel)
        consensus.append(int(mask.sum()))
    return ScaleAgreement(tuple(rotations), tuple(shifts), tuple(consensus))


def distinct_rival(
    R: np.ndarray,
    t: np.ndarray,
    p: np.ndarray,
    q: np.ndarray,
    eps: np.ndarray,
    counts: np.ndarray,
    T: np.ndarray,
    voxel: float,
    max_rotation_deg: float = AGREEMENT_MAX_ROTATION_DEG,
    max_shift_voxels: float = 2.0 * AGREEMENT_MAX_SHIFT_VOXELS,
    candidates: int = 256,
    triples: np.ndarray | None = None,
) -> tuple[np.ndarray | None, float]:
    """The best-supported hypothesis that is a *different* answer from T (4, 4), refined on its own inliers.

    R (H, 3, 3), t (H, 3): the hypotheses (one per match, then any triples'); p, q (L, 3), eps (L,): the matches
    and their thresholds; counts (H,): each hypothesis' inliers. A rival must be a different pose
    (rotation to T above ``max_rotation_deg`` or, at the centroid of p, a displacement above
    ``max_shift_voxels`` voxels), before and after its refinement, and be supported by other matches
    than T (at most half of its inliers are inliers of T): a noisy copy of the winner is no rival.
    The ``candidates`` best-supported different poses are tried in order. ``triples`` (K, 3): the matches
    the last K hypotheses were fitted to (``consensus.triple_hypotheses``); one fitted to an inlier of T is
    left out before the candidates are chosen (thousands of such near copies would fill the list).
    Returns (T_rival (4, 4) or None when there is none, its support / the best support).
    """
    if len(counts) == 0 or counts.max() <= 0:
        return None, 0.0
    centre = p.mean(axis=0)

    def different(R_h: np.ndarray, t_h: np.ndarray) -> np.ndarray:
        """(H,) bool for poses R_h (H, 3, 3), t_h (H, 3)."""
        cos = (np.einsum("ij,hij->h", T[:3, :3], R_h) - 1.0) / 2.0
        angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
        shift = np.linalg.norm(R_h @ centre + t_h - (T[:3, :3] @ centre + T[:3, 3]), axis=1) / voxel
        return (angle > max_rotation_deg) | (shift > max_shift_voxels)

    final_inliers = np.linalg.norm(p @ T[:3, :3].T + T[:3, 3] - q, axis=1) < eps
    candidate = different(R, t)
    if triples is not None and len(triples):
        triples = np.asarray(triples).reshape(-1, 3)
        candidate[len(R) - len(triples):] &= ~final_inliers[triples].any(axis=1)
    order = np.flatnonzero(candidate)
    order = order[np.argsort(-counts[order], kind="stable")][:candidates]
    if len(order) == 0:
        return None, 0.0
    # inlier masks of the candidates (C, L) in one go
    residual = p[None] @ R[order].transpose(0, 2, 1) + (t[order][:, None, :] - q[None])
    owns = np.einsum("cli,cli->cl", residual, residual) < (eps * eps)[None]
    for index, own in zip(order, owns):
        if not own.any() or (own & final_inliers).sum() > 0.5 * own.sum():
            continue
        T_rival = make_transform(R[index], t[index])
        if own.sum() >= 3:
            T_rival, _ = kabsch_refit(T_rival, p[own], q[own], tau=float(np.median(eps)), iterations=10, inliers_only=True)
            if not different(T_rival[None, :3, :3], T_rival[None, :3, 3])[0]:
                continue
        return T_rival, float(counts[index] / counts.max())
    return None, 0.0


def _inlier_blocks(R, t, p, q, eps, chunk_size: int, device):
    """Yield (start, mask (c, L) bool) for consecutive blocks of hypotheses.

    numpy arrays when ``_use_numpy(device)`` (the CPU without torch loaded: the ONNX Runtime path
    never imports torch), torch tensors on ``device`` otherwise. Both evaluate the same float64
    expression; their matrix products (OpenBLAS vs MKL) may differ in the last bits, which changes a
    mask only where |R p + t - q| equals eps to the last bit (measured: no difference on 41 M random
    and 9.9 M real entries, 11 in 24 M entries built to sit on the threshold), so whenever torch is
    loaded the CPU keeps torch's product, as before.
    """
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    t = np.asarray(t, dtype=np.float64).reshape(-1, 3)
    p = np.asarray(p, dtype=np.float64).reshape(-1, 3)
    q = np.asarray(q, dtype=np.float64).reshape(-1, 3)
    eps = np.asarray(eps, dtype=np.float64).reshape(-1)
    if len(R) != len(t):
        raise PointCloudError(f"count_inliers: {len(R)} rotations but {len(t)} translations")
    if not (len(p) == len(q) == len(eps)):
        raise PointCloudError(f"count_inliers: p, q, eps must have the same length, got {len(p)}, {len(q)}, {len(eps)}")
    if int(chunk_size) < 1:
        raise ConfigError(f"consensus.chunk_size must be at least 1, got {chunk_size!r}")
    use_numpy = _use_numpy(device)
    if len(p) == 0:
        for start in range(0, len(R), int(chunk_size)):
            shape = (min(int(chunk_size), len(R) - start), 0)
            if use_numpy:
                yield start, np.zeros(shape, dtype=bool)
            else:
                import torch

                yield start, torch.zeros(shape, dtype=torch.bool)
        return

    # centre both sides: the residual is unchanged (t absorbs the shift) and the
    # expanded squared norm below keeps its precision
    centre_p, centre_q = p.mean(axis=0), q.mean(axis=0)
    pc, qc = p - centre_p, q - centre_q
    tc = t + R @ centre_p - centre_q
    match_features = np.concatenate([pc, qc, (qc[:, :, None] * pc[:, None, :]).reshape(-1, 9)], axis=1)  # (L, 15)
    hyp_features = np.concatenate(
        [2.0 * np.einsum("hji,hj->hi", R, tc), -2.0 * tc, -2.0 * R.reshape(-1, 9)], axis=1
    )  # (H, 15)
    match_offset = np.einsum("lk,lk->l", pc, pc) + np.einsum("lk,lk->l", qc, qc) - eps**2  # (L,)
    hyp_offset = np.einsum("hk,hk->h", tc, tc)  # (H,)

    if use_numpy:
        F, G, b_match, b_hyp = match_features, hyp_features, match_offset, hyp_offset
        positive_eps = eps > 0  # e < eps is impossible when eps <= 0
    else:
        import torch

        f64 = torch.float64
        F = torch.as_tensor(match_features, dtype=f64, device=device)
        G = torch.as_tensor(hyp_features, dtype=f64, device=device)
        b_match = torch.as_tensor(match_offset, dtype=f64, device=device)
        b_hyp = torch.as_tensor(hyp_offset, dtype=f64, device=device)
        positive_eps = torch.as_tensor(eps > 0, device=device)
    step = int(chunk_size)
    for start in range(0, len(R), step):
        stop = min(start + step, len(R))
        # |R p + t - q|^2 - eps^2 for the block (c, L)
        excess = G[start:stop] @ F.T + b_hyp[start:stop, None] + b_match[None, :]
        yield start, (excess < 0) & positive_eps[None, :]


def _use_numpy(device) -> bool:
    """numpy for a CPU ``device`` ("cpu", "cpu:N" or a torch CPU device) while torch is not loaded."""
    if "torch" in sys.modules:
        return False
    kind = getattr(device, "type", None)
    if kind is None:
        kind = str(device).split(":", 1)[0]
    return kind == "cpu"


def _to_numpy(mask) -> np.ndarray:
    return mask if isinstance(mask, np.ndarray) else mask.cpu().numpy()
