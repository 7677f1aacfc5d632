"""The pose graph of a multi-scan alignment: edges, cycle check, robust optimisation.

Nodes are scans with poses ``T_world_scan`` (4, 4). An edge says ``T_target_source`` (4, 4), which maps
the source scan's points into the target scan's frame, so ``T_world_target @ T_target_source ~
T_world_source``. Every edge is weighted by the registration's calibrated confidence.

The order of judgement, each step saying why an edge was dropped (``Edge.reason``):

1. ``select_edges``: an edge whose registration failed or whose confidence is below ``min_confidence``
   is not used.
2. ``cycle_check``: for every triangle of used edges the composed transform is compared with the
   identity. A triangle off by more than ``rotation_tol_deg`` / ``translation_tol`` is inconsistent;
   the edge that is in more inconsistent than consistent triangles (the worst one first) is rejected
   and the triangles are counted again. When other edges of its inconsistent triangle are as much to
   blame while the triangle's remaining edge is cleared by consistent triangles, the least confident
   one alone is rejected if the calibrated confidences make it at least ``tie_odds`` (10) times
   likelier the wrong one (odds ratio); otherwise the triangles cannot tell which one is wrong and all
   of them are rejected (a scan they alone attach is reported unaligned). Before rejecting them all,
   ``solve_graph``'s ``tie_breaker`` (``bufferx align``: ``verify.MapTieBreaker``, the scans themselves)
   may keep one: the tied edges that all attach one scan are each its placement against the map of
   the other scans, and one that clearly fits that map better is kept and the others go.
   A triangle no other triangle informs (all three edges equally blamed) loses its least confident edge.
   An inconsistent triangle whose edges are all explained by as many consistent triangles is left to
   the robust kernel.
3. ``optimise``: the poses minimising the robust (Cauchy) cost of all used edges, with gtsam
   (``bufferx[align]``) or a small SciPy fallback (``scipy.optimize.least_squares``, loss "cauchy").
   An edge whose residual at the optimum exceeds the tolerances is rejected and the graph solved
   once more without it.

Scans that join no used edge to the reference's connected component get no pose: they are
reported, never guessed.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field, replace
from typing import Callable, Iterable, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from ...errors import ConfigError
from ...geometry import invert_transform, make_transform

__all__ = ["Edge", "GraphSettings", "GraphSolution", "solve_graph", "select_edges", "cycle_check", "optimise",
           "components", "edge_residual", "spanning_poses"]


@dataclass(frozen=True)
class Edge:
    """One pairwise registration: ``T_target_source`` maps scan ``source``'s points into scan ``target``'s frame.

    source / target: scan indices; used: part of the final graph; reason: why not (or how it was judged).
    """

    source: int
    target: int
    T_target_source: np.ndarray
    confidence: float
    success: bool = True
    used: bool = True
    reason: str = ""
    origin: str = "registered"  # "registered" or "given" (an edge handed in by the caller)
    # a distinct T_target_source (4, 4) the registration found to fit alike, or None (sequence.py may pick it)
    alternative: np.ndarray | None = None
    weight: float = 1.0  # information multiplier in the optimisation (sequence.py: consecutive edges)

    @property
    def key(self) -> tuple[int, int]:
        return (self.source, self.target)


@dataclass(frozen=True)
class GraphSettings:
    """Tolerances of the cycle check and the residual check; translations in cloud units.

    ``translation_tol`` None: 3 % of the scans' median bounding-box diagonal (set by the caller).
    Sigmas of an edge of confidence c: ``sigma_rotation_deg / sqrt(c)`` and ``sigma_translation / sqrt(c)``.
    """

    min_confidence: float = 0.3
    rotation_tol_deg: float = 6.0
    translation_tol: float | None = None
    sigma_rotation_deg: float = 1.0
    sigma_translation: float | None = None  # None: translation_tol / 6
    robust_kernel: str = "cauchy"
    kernel_width: float = 3.0  # in sigmas
    tie_odds: float = 10.0  # cycle check: equally blamed edges, the least confident alone goes at this odds ratio
    # cycle check, tied edges attaching one scan (verify.MapTieBreaker): one is kept when its map-refined placement
    # has at least this many times the runner-up's share of points on the map; 0: never (reject them all)
    tie_map_ratio: float = 1.25
    backend: str = "auto"  # "auto" (gtsam if installed), "gtsam", "scipy"
    # ``align(sequence=True)`` (sequence.py): the largest turn between consecutive scans, and the largest an edge
    # may differ from the chain of consecutive edges; halfway to a half turn
    sequence_turn_deg: float = 90.0
    # ``align(sequence=True)``: an edge of at most ``neighbours`` steps may be this many voxels (times sqrt(steps))
    # from the chain's translation; consecutive edges are the most accurate of a sequence
    sequence_shift_voxels: float = 5.0
    # ``align(sequence=True)``: information of a kept consecutive edge in the optimisation, as a multiple of an
    # edge of its confidence (sigmas / sqrt of it)
    sequence_weight: float = 16.0

    def __post_init__(self) -> None:
        if not 0 < self.sequence_turn_deg < 180:
            raise ConfigError("align: sequence_turn_deg (--max-step-turn) must be between 0 and 180 degrees "
                              f"(exclusive), got {self.sequence_turn_deg:g}")

    def resolved(self, diagonal: float) -> "GraphSettings":
        tol = self.translation_tol if self.translation_tol is not None else 0.03 * diagonal
        if not tol > 0:
            raise ConfigError(f"align: translation tolerance must be positive, got {tol}")

        sigma = self.sigma_translation if self.sigma_translation is not None else tol / 6.0
        return replace(self, translation_tol=float(tol), sigma_translation=float(sigma))


@dataclass
class GraphSolution:
    """poses: scan index -> T_world_scan (only the reference's component); edges: every edge, judged."""

    poses: dict[int, np.ndarray]
    edges: list[Edge]
    reference: int
    unaligned: list[int]
    backend: str
    triangles: dict[str, int] = field(default_factory=dict)


# --------------------------------------------------------------------------- #
# small SE(3) helpers
# --------------------------------------------------------------------------- #
def _rotation_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def edge_residual(T_world: dict[int, np.ndarray], edge: Edge) -> tuple[float, float]:
    """(rotation deg, translation) of ``inv(T_world_source) @ T_world_target @ T_target_source`` vs identity."""
    E = invert_transform(T_world[edge.source]) @ T_world[edge.target] @ edge.T_target_source
    return _rotation_deg(E[:3, :3]), float(np.linalg.norm(E[:3, 3]))


def components(n: int, edges: Iterable[Edge]) -> list[set[int]]:
    """Connected components of the scans 0..n-1 under the used edges, largest first."""
    parent = list(range(n))

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for e in edges:
        if e.used:
            parent[find(e.source)] = find(e.target)
    groups: dict[int, set[int]] = {}
    for i in range(n):
        groups.setdefault(find(i), set()).add(i)
    return sorted(groups.values(), key=lambda g: (-len(g), min(g)))


# --------------------------------------------------------------------------- #
# 1. which registrations are edges at all
# --------------------------------------------------------------------------- #
def select_edges(edges: Sequence[Edge], settings: GraphSettings) -> list[Edge]:
    out = []
    for e in edges:
        T = np.asarray(e.T_target_source, dtype=np.float64)
        if not e.success and e.origin == "registered" and e.reason.startswith("error"):
            out.append(replace(e, used=False))
        elif T.shape != (4, 4) or not np.isfinite(T).all():
            out.append(replace(e, used=False, reason="no pose"))
        elif e.confidence < settings.min_confidence:
            out.append(replace(e, used=False, reason=f"low confidence {e.confidence:.2f} < {settings.min_confidence:.2f}"))
        else:
            out.append(replace(e, used=True, reason="used"))
    return out


# --------------------------------------------------------------------------- #
# 2. cycle consistency on triangles
# --------------------------------------------------------------------------- #
def _relative(edges: Sequence[Edge]) -> dict[tuple[int, int], tuple[np.ndarray, int]]:
    """(a, b) -> (T_a_b, edge index) for both directions of every used edge (the more confident one per pair)."""
    rel: dict[tuple[int, int], tuple[np.ndarray, int]] = {}
    for k, e in enumerate(edges):
        if not e.used:
            continue
        key = (e.target, e.source)
        if key in rel and edges[rel[key][1]].confidence >= e.confidence:
            continue
        rel[key] = (e.T_target_source, k)
        rel[(e.source, e.target)] = (invert_transform(e.T_target_source), k)
    return rel


def _triangles(edges: Sequence[Edge], settings: GraphSettings):
    """-> list of (edge indices (3,), consistent?, rotation deg, translation) over the used edges."""
    rel = _relative(edges)
    neighbours: dict[int, set[int]] = {}
    for a, b in rel:
        neighbours.setdefault(a, set()).add(b)
    out = []
    for a in sorted(neighbours):
        for b, c in itertools.combinations(sorted(x for x in neighbours[a] if x > a), 2):
            if c not in neighbours.get(b, ()):
                continue
            T = rel[(a, b)][0] @ rel[(b, c)][0] @ rel[(c, a)][0]  # a <- b <- c <- a: the identity if consistent
            rot, shift = _rotation_deg(T[:3, :3]), float(np.linalg.norm(T[:3, 3]))
            ok = rot <= settings.rotation_tol_deg and shift <= settings.translation_tol
            out.append(((rel[(a, b)][1], rel[(b, c)][1], rel[(c, a)][1]), ok, rot, shift))
    return out


def _odds(confidence: float) -> float:
    c = min(max(float(confidence), 1e-6), 1.0 - 1e-6)
    return c / (1.0 - c)


def _clearly_least_confident(tied: set[int], edges: Sequence[Edge], tie_odds: float) -> set[int]:
    """Of edges equally blamed, the least confident alone when it is ``tie_odds`` times likelier the wrong one
    (calibrated confidences: P(a wrong, b right) / P(b wrong, a right) = odds(b) / odds(a)), else all."""
    if len(tied) < 2:
        return tied
    order = sorted(tied, key=lambda k: edges[k].confidence)
    if _odds(edges[order[1]].confidence) >= tie_odds * _odds(edges[order[0]].confidence):
        return {order[0]}
    return tied


def cycle_check(edges: Sequence[Edge], settings: GraphSettings,
                tie_breaker: Callable[[list[Edge], set[int]], tuple[int, Edge] | None] | None = None
                ) -> tuple[list[Edge], dict[str, int]]:
    """Reject edges that inconsistent triangles blame (module docstring, step 2); -> (edges, counts).

    ``tie_breaker(edges, tied)``: asked when tied edges would all be rejected; returns (index kept, its edge,
    possibly with a new pose and reason) or None (reject them all)."""
    edges = list(edges)
    rejected = 0
    ties_broken = 0
    while True:
        tris = _triangles(edges, settings)
        bad = [t for t in tris if not t[1]]
        if not bad:
            break
        good_count: dict[int, int] = {}
        bad_count: dict[int, int] = {}
        for ids, ok, _, _ in tris:
            for k in ids:
                (good_count if ok else bad_count)[k] = (good_count if ok else bad_count).get(k, 0) + 1
        worst = max(bad_count, key=lambda k: (bad_count[k] - good_count.get(k, 0), -edges[k].confidence))
        if bad_count[worst] - good_count.get(worst, 0) <= 0:
            for ids, _, rot, shift in bad:
                for k in ids:
                    if edges[k].reason == "used":
                        edges[k] = replace(edges[k], reason="used (in an inconsistent triangle: left to the robust kernel)")
            break
        blame = bad_count[worst] - good_count.get(worst, 0)
        # edges of the worst one's inconsistent triangles blamed as much. When another edge of such a triangle
        # is cleared by consistent triangles, the fault is pinned to the tied ones: the least confident goes
        # alone only when the confidences clearly say so, else all of them go. A triangle no other triangle
        # informs (all three tied) loses its least confident edge, the residual check still watching the rest.
        tied = {k for ids, ok, _, _ in bad if worst in ids for k in ids
                if bad_count.get(k, 0) - good_count.get(k, 0) == blame}
        pinned = any(worst in ids and any(k not in tied for k in ids) for ids, _, _, _ in bad)
        tied = _clearly_least_confident(tied, edges, settings.tie_odds) if pinned else {min(
            tied, key=lambda k: edges[k].confidence)}
        kept = tie_breaker(edges, set(tied)) if len(tied) > 1 and tie_breaker is not None else None
        if kept is not None:
            edges[kept[0]] = kept[1]
            tied = tied - {kept[0]}
            ties_broken += 1
        for k in sorted(tied):
            e = edges[k]
            why = f"cycle check: in {bad_count[k]} inconsistent triangle(s), {good_count.get(k, 0)} consistent"
            if kept is not None:
                why += (f"; as much to blame as {edges[kept[0]].source} -> {edges[kept[0]].target}, which fits the "
                        "other scans better (map check)")
            elif len(tied) > 1:
                why += "; as much to blame as another edge of the triangle and not clearly less confident: none of them is used"
            edges[k] = replace(e, used=False, reason=why)
            rejected += 1
    tris = _triangles(edges, settings)
    return edges, {"triangles": len(tris), "inconsistent_left": sum(not t[1] for t in tris),
                   "rejected_by_cycles": rejected, "ties_broken_by_map": ties_broken}


# --------------------------------------------------------------------------- #
# 3. the robust pose graph
# --------------------------------------------------------------------------- #
def spanning_poses(n: int, edges: Sequence[Edge], reference: int) -> dict[int, np.ndarray]:
    """Initial poses by chaining the most confident edges outward from the reference (a maximum spanning tree)."""
    poses = {reference: np.eye(4)}
    used = [e for e in edges if e.used]
    while True:
        best = None
        for e in used:
            if (e.source in poses) != (e.target in poses) and (best is None or e.confidence > best.confidence):
                best = e
        if best is None:
            return poses
        if best.target in poses:  # T_world_source = T_world_target @ T_target_source
            poses[best.source] = poses[best.target] @ best.T_target_source
        else:
            poses[best.target] = poses[best.source] @ invert_transform(best.T_target_source)


def _sigmas(e: Edge, settings: GraphSettings) -> tuple[float, float]:
    c = max(float(e.confidence), 1e-3) * max(float(e.weight), 1e-3)
    return math.radians(settings.sigma_rotation_deg) / math.sqrt(c), settings.sigma_translation / math.sqrt(c)


def _optimise_gtsam(gtsam, poses, edges, reference, settings):
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for i, T in poses.items():
        values.insert(i, gtsam.Pose3(T))
    graph.add(gtsam.PriorFactorPose3(reference, gtsam.Pose3(poses[reference]),
                                     gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    kernels = {"cauchy": gtsam.noiseModel.mEstimator.Cauchy, "huber": gtsam.noiseModel.mEstimator.Huber}
    for e in edges:
        sr, st = _sigmas(e, settings)
        base = gtsam.noiseModel.Diagonal.Sigmas(np.array([sr, sr, sr, st, st, st]))
        noise = gtsam.noiseModel.Robust.Create(kernels[settings.robust_kernel].Create(settings.kernel_width), base)
        # BetweenFactor(a, b, m): m = inv(T_world_a) @ T_world_b, here a = target, b = source
        graph.add(gtsam.BetweenFactorPose3(e.target, e.source, gtsam.Pose3(e.T_target_source), noise))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    return {i: np.asarray(result.atPose3(i).matrix(), dtype=np.float64) for i in poses}


def _optimise_scipy(poses, edges, reference, settings):
    """Cauchy-robust least squares over (rotation vector, translation) of every non-reference pose."""
    from scipy.optimize import least_squares
    from scipy.sparse import lil_matrix

    free = [i for i in sorted(poses) if i != reference]
    slot = {i: k for k, i in enumerate(free)}
    x0 = np.concatenate([np.concatenate([Rotation.from_matrix(poses[i][:3, :3]).as_rotvec(), poses[i][:3, 3]])
                         for i in free]) if free else np.zeros(0)
    if not free:
        return dict(poses)
    meas = [(e.source, e.target, e.T_target_source, *_sigmas(e, settings)) for e in edges]

    def unpack(x):
        out = {reference: poses[reference]}
        for i, k in slot.items():
            out[i] = make_transform(Rotation.from_rotvec(x[6 * k: 6 * k + 3]).as_matrix(), x[6 * k + 3: 6 * k + 6])
        return out

    def residuals(x):
        T = unpack(x)
        res = np.empty(6 * len(meas))
        for m, (s, t, Z, sr, st) in enumerate(meas):
            E = invert_transform(Z) @ invert_transform(T[t]) @ T[s]
            res[6 * m: 6 * m + 3] = Rotation.from_matrix(E[:3, :3]).as_rotvec() / sr
            res[6 * m + 3: 6 * m + 6] = E[:3, 3] / st
        return res

    sparsity = lil_matrix((6 * len(meas), 6 * len(free)), dtype=int)
    for m, (s, t, *_rest) in enumerate(meas):
        for node in (s, t):
            if node in slot:
                sparsity[6 * m: 6 * m + 6, 6 * slot[node]: 6 * slot[node] + 6] = 1
    fit = least_squares(residuals, x0, loss=settings.robust_kernel if settings.robust_kernel != "huber" else "huber",
                        f_scale=settings.kernel_width, jac_sparsity=sparsity, x_scale="jac", max_nfev=200)
    return unpack(fit.x)


def _backend(name: str):
    if name not in ("auto", "gtsam", "scipy"):
        raise ConfigError(f"align: unknown pose-graph backend {name!r}; choose auto, gtsam or scipy")
    if name == "scipy":
        return None
    try:
        import gtsam
    except ImportError:
        if name == "gtsam":
            from ...errors import require

            require("gtsam", "align", "the gtsam pose-graph backend")
        return None
    return gtsam


def optimise(n: int, edges: Sequence[Edge], reference: int, settings: GraphSettings) -> tuple[dict[int, np.ndarray], str]:
    """Robust poses of the reference's component -> ({scan: T_world_scan}, backend name)."""
    poses = spanning_poses(n, edges, reference)
    inside = [e for e in edges if e.used and e.source in poses and e.target in poses]
    if len(poses) == 1 or not inside:
        return poses, "none"
    gtsam = _backend(settings.backend)
    if gtsam is not None:
        return _optimise_gtsam(gtsam, poses, inside, reference, settings), "gtsam"
    return _optimise_scipy(poses, inside, reference, settings), "scipy"


def solve_graph(n: int, edges: Sequence[Edge], reference: int, settings: GraphSettings,
                tie_breaker: Callable[[list[Edge], set[int]], tuple[int, Edge] | None] | None = None) -> GraphSolution:
    """Steps 1-3 of the module docstring on ``n`` scans -> poses, judged edges, unaligned scans."""
    if not 0 <= reference < n:
        raise ConfigError(f"align: reference scan {reference} is not among the {n} scans")
    edges = select_edges(edges, settings)
    edges, counts = cycle_check(edges, settings, tie_breaker)
    poses, backend = optimise(n, edges, reference, settings)
    # residual check at the optimum: an edge the other edges disagree with is rejected, then solve again
    outliers = 0
    for k, e in enumerate(edges):
        if e.used and e.source in poses and e.target in poses:
            rot, shift = edge_residual(poses, e)
            if rot > settings.rotation_tol_deg or shift > settings.translation_tol:
                edges[k] = replace(e, used=False, reason=(
                    f"robust kernel: residual {rot:.1f} deg / {shift:.3g} at the optimum "
                    f"(> {settings.rotation_tol_deg:g} deg / {settings.translation_tol:.3g})"))
                outliers += 1
    if outliers:
        poses, backend = optimise(n, edges, reference, settings)
    counts["rejected_by_residual"] = outliers
    for k, e in enumerate(edges):
        if e.used and not (e.source in poses and e.target in poses):
            edges[k] = replace(e, used=False, reason="not connected to the reference scan")
    unaligned = [i for i in range(n) if i not in poses]
    return GraphSolution(poses=poses, edges=edges, reference=reference, unaligned=unaligned, backend=backend,
                         triangles=counts)
