import numpy as np
import pytest

from bufferx.config import SolverConfig
from bufferx.errors import ConfigError, PointCloudError
from bufferx.geometry import make_transform, random_rotation, transform_errors, transform_points
from bufferx.solvers import KissSolver, RansacSolver, Solver, kabsch_refit, make_solver
from bufferx.solvers import ransac as ransac_module
from scipy.spatial.transform import Rotation


def correspondences(seed, n=1000, inlier_share=0.1, box=10.0, noise=0.01, offset=0.0):
    """n matches in a box of side ``box``; the first inlier_share * n follow a random T, the rest are uniform."""
    rng = np.random.default_rng(seed)
    T = make_transform(random_rotation(rng), rng.uniform(-box / 2, box / 2, 3) + offset)
    p = rng.uniform(0, box, (n, 3))
    q = transform_points(T, p) + rng.normal(0, noise, (n, 3))
    k = int(round(inlier_share * n))
    q[k:] = rng.uniform(q[:k].min(axis=0), q[:k].max(axis=0), (n - k, 3))
    truth = np.zeros(n, dtype=bool)
    truth[:k] = True
    return p, q, T, truth


# ---- RANSAC -------------------------------------------------------------------
def test_ransac_recovers_a_transform_at_90_percent_outliers():
    p, q, T, truth = correspondences(0)
    out = RansacSolver(distance=0.05).solve(p, q, np.random.default_rng(0))
    rte, rre = transform_errors(out.T_target_source, T)
    assert out.valid and rte < 0.01 and rre < 0.5
    assert out.inlier_mask.shape == (1000,) and out.num_inliers == int(out.inlier_mask.sum())
    assert out.inlier_mask[truth].sum() >= 95 and not out.inlier_mask[~truth].any()


def test_ransac_same_seed_same_output_and_other_seeds_succeed():
    p, q, T, _ = correspondences(1)
    solver = RansacSolver(distance=0.05)
    a = solver.solve(p, q, np.random.default_rng(7))
    b = solver.solve(p, q, np.random.default_rng(7))
    np.testing.assert_array_equal(a.T_target_source, b.T_target_source)
    np.testing.assert_array_equal(a.inlier_mask, b.inlier_mask)
    assert a.info["iterations"] == b.info["iterations"] and a.info["best_sample"] == b.info["best_sample"]
    for seed in (1, 2, 3):
        rte, rre = transform_errors(solver.solve(p, q, np.random.default_rng(seed)).T_target_source, T)
        assert rte < 0.01 and rre < 0.5


def test_ransac_stops_adaptively_at_the_confidence_bound():
    p, q, _, _ = correspondences(2)
    solver = RansacSolver(distance=0.05, confidence=0.999)
    out = solver.solve(p, q, np.random.default_rng(0))
    w = out.info["sample_inliers"] / len(p)
    expected = int(np.ceil(np.log(1 - 0.999) / np.log(1 - w**3)))
    assert out.info["iterations"] == expected < 50_000


def test_ransac_batches_replay_the_sequential_loop(monkeypatch):
    p, q, _, _ = correspondences(3, n=200, inlier_share=0.3)
    stream = np.random.default_rng(11)
    triples = ransac_module._distinct_triples(stream, len(p), 50_000)

    def fixed_sequence():
        position = 0

        def draw(rng, n, size):
            nonlocal position
            position += size
            return triples[position - size : position]

        return draw

    results = []
    for batch in (1, 13, 1000):
        monkeypatch.setattr(ransac_module, "_distinct_triples", fixed_sequence())
        results.append(RansacSolver(distance=0.05, batch_size=batch).solve(p, q, np.random.default_rng(0)))
    for other in results[1:]:
        assert other.info["iterations"] == results[0].info["iterations"]
        assert other.info["best_sample"] == results[0].info["best_sample"]
        np.testing.assert_array_equal(other.T_target_source, results[0].T_target_source)


def test_distinct_triples_are_distinct_and_in_range():
    idx = ransac_module._distinct_triples(np.random.default_rng(0), 4, 5000)
    assert idx.min() == 0 and idx.max() == 3
    assert np.all((idx[:, 0] != idx[:, 1]) & (idx[:, 1] != idx[:, 2]) & (idx[:, 0] != idx[:, 2]))
    # every one of the 24 ordered triples of 4 indices occurs
    codes = idx[:, 0] * 16 + idx[:, 1] * 4 + idx[:, 2]
    assert len(np.unique(codes)) == 24


def test_ransac_with_too_few_correspondences_is_invalid():
    out = RansacSolver(distance=0.1).solve(np.zeros((2, 3)), np.zeros((2, 3)), np.random.default_rng(0))
    assert not out.valid and out.num_inliers == 0
    np.testing.assert_array_equal(out.T_target_source, np.eye(4))
    assert out.inlier_mask.shape == (2,)


def test_ransac_with_pure_outliers_reports_few_inliers():
    rng = np.random.default_rng(4)
    p, q = rng.uniform(0, 10, (300, 3)), rng.uniform(0, 10, (300, 3))
    out = RansacSolver(distance=0.05, max_iterations=2000).solve(p, q, rng)
    assert out.info["iterations"] == 2000
    assert out.num_inliers <= 5


def test_ransac_parameter_errors():
    with pytest.raises(ConfigError, match="distance"):
        RansacSolver(distance=0.0)
    with pytest.raises(ConfigError, match="confidence"):
        RansacSolver(distance=0.1, confidence=1.0)
    with pytest.raises(PointCloudError, match="shapes"):
        RansacSolver(distance=0.1).solve(np.zeros((5, 2)), np.zeros((5, 3)), np.random.default_rng(0))


# ---- KISS ---------------------------------------------------------------------
def test_kiss_recovers_a_transform_at_90_percent_outliers():
    p, q, T, truth = correspondences(5, offset=100.0)
    out = KissSolver(noise_bound=0.05).solve(p, q, np.random.default_rng(0))
    rte, rre = transform_errors(out.T_target_source, T)
    assert out.valid and rte < 0.01 and rre < 0.5
    assert out.num_inliers == int(out.inlier_mask.sum())
    assert out.inlier_mask[truth].sum() >= 95 and not out.inlier_mask[~truth].any()
    assert out.info["kiss_final_inliers"] >= 95


def test_kiss_is_deterministic():
    p, q, _, _ = correspondences(6)
    a = KissSolver(noise_bound=0.05).solve(p, q, np.random.default_rng(0))
    b = KissSolver(noise_bound=0.05).solve(p, q, np.random.default_rng(1))
    np.testing.assert_array_equal(a.T_target_source, b.T_target_source)
    np.testing.assert_array_equal(a.inlier_mask, b.inlier_mask)


def test_kiss_small_noise_bound_below_the_binding_limit():
    # the binding refuses voxel sizes < 5e-3; the solver scales the coordinates instead
    p, q, T, _ = correspondences(7, box=0.4, noise=0.0004)
    out = KissSolver(noise_bound=0.002).solve(p, q, None)
    rte, rre = transform_errors(out.T_target_source, T)
    assert out.valid and out.info["coordinate_scale"] == pytest.approx(5.0)
    assert rte < 0.0004 and rre < 0.5


def test_kiss_pure_outliers_and_too_few_points_are_invalid():
    rng = np.random.default_rng(8)
    out = KissSolver(noise_bound=0.05).solve(rng.uniform(0, 10, (500, 3)), rng.uniform(0, 10, (500, 3)), None)
    assert not out.valid and out.num_inliers == 0
    np.testing.assert_array_equal(out.T_target_source, np.eye(4))
    assert not KissSolver(noise_bound=0.05).solve(np.zeros((2, 3)), np.zeros((2, 3)), None).valid


# ---- refinement ---------------------------------------------------------------
def perturbed(T):
    delta = make_transform(Rotation.from_rotvec([0.01, -0.005, 0.008]).as_matrix(), [0.03, -0.02, 0.01])
    return delta @ T


def test_kabsch_refit_converges_from_a_perturbed_transform():
    p, q, T, truth = correspondences(9, inlier_share=0.5)
    T0 = perturbed(T)
    rte0, rre0 = transform_errors(T0, T)
    T1, w = kabsch_refit(T0, p, q, tau=0.05)
    rte1, rre1 = transform_errors(T1, T)
    assert rte0 > 0.05 and rre0 > 0.5
    assert rte1 < 0.005 and rre1 < 0.05
    d = np.linalg.norm(transform_points(T1, p) - q, axis=1)
    np.testing.assert_allclose(w, 1.0 / (1.0 + (d / 0.05) ** 2))
    assert w[truth].mean() > 0.8 and w[~truth].mean() < 0.01


def test_kabsch_refit_inliers_only_is_exact_on_noise_free_inliers():
    p, q, T, truth = correspondences(10, inlier_share=0.5, noise=0.0)
    T1, w = kabsch_refit(perturbed(T), p, q, tau=0.05, inliers_only=True)
    np.testing.assert_allclose(T1, T, atol=1e-9)
    np.testing.assert_array_equal(w > 0, truth)


def test_kabsch_refit_zero_iterations_returns_the_input():
    p, q, T, _ = correspondences(11, n=50)
    T0 = perturbed(T)
    T1, _ = kabsch_refit(T0, p, q, tau=0.05, iterations=0)
    np.testing.assert_array_equal(T1, T0)
    with pytest.raises(ConfigError, match="tau"):
        kabsch_refit(T0, p, q, tau=0.0)


# ---- factory ------------------------------------------------------------------
def test_make_solver_distances_from_the_voxel_size():
    ransac = make_solver(SolverConfig(name="ransac", ransac_distance_voxels=4.0), voxel_size=0.025)
    assert isinstance(ransac, RansacSolver) and ransac.distance == pytest.approx(0.1)
    assert ransac.max_iterations == 50_000 and ransac.confidence == 0.999 and ransac.edge_ratio == 0.9
    fixed = make_solver(SolverConfig(name="ransac", ransac_distance=0.3), voxel_size=0.025)
    assert fixed.distance == 0.3
    kiss = make_solver(SolverConfig(name="kiss", kiss_noise_bound_voxels=1.5), voxel_size=0.02)
    assert isinstance(kiss, KissSolver) and kiss.noise_bound == pytest.approx(0.03)
    assert kiss.max_noise_bound is None  # no consensus threshold given
    widening = make_solver(SolverConfig(name="kiss"), voxel_size=0.02, match_threshold=1.0)
    assert widening.max_noise_bound == 1.0
    assert make_solver(SolverConfig(name="kiss", kiss_widen="none"), 0.02, match_threshold=1.0).max_noise_bound is None
    assert isinstance(ransac, Solver) and isinstance(kiss, Solver)
    assert (ransac.name, kiss.name) == ("ransac", "kiss")


def test_make_solver_errors():
    with pytest.raises(ConfigError, match="solver.name"):
        make_solver(SolverConfig(name="teaser"), voxel_size=0.02)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="voxel size"):
        make_solver(SolverConfig(), voxel_size=0.0)
    with pytest.raises(ConfigError, match="kiss_widen"):
        make_solver(SolverConfig(name="kiss", kiss_widen="always"), voxel_size=0.02)  # type: ignore[arg-type]


def test_kiss_widens_its_bound_up_to_the_limit_when_the_matches_are_far_apart():
    # LiDAR-like keypoint matches: inliers 0.5 m apart (sigma), a 0.05 bound takes in none of them
    p, q, T, truth = correspondences(9, n=300, inlier_share=0.5, box=100.0, noise=0.5)
    reference = KissSolver(noise_bound=0.05).solve(p, q, None)
    assert not reference.valid and reference.info["noise_bound"] == 0.05
    capped = KissSolver(noise_bound=0.05, max_noise_bound=0.09).solve(p, q, None)  # 2 x 0.05 is past the limit
    assert not capped.valid and capped.info["noise_bound"] == 0.05
    widened = KissSolver(noise_bound=0.05, max_noise_bound=5.0).solve(p, q, None)
    rte, rre = transform_errors(widened.T_target_source, T)
    assert widened.valid and widened.info["noise_bound"] > 0.05 and rre < 1.0 and rte < 1.0
    # the inliers it reports are those within the reference bound under the widened pose
    residual = np.abs(transform_points(widened.T_target_source, p) - q)
    np.testing.assert_array_equal(widened.inlier_mask, np.all(residual <= 0.05, axis=1))
    # a bound that solves the first time is never widened: the same result as without a limit
    p, q, _, _ = correspondences(5, offset=100.0)
    a = KissSolver(noise_bound=0.05).solve(p, q, None)
    b = KissSolver(noise_bound=0.05, max_noise_bound=5.0).solve(p, q, None)
    np.testing.assert_array_equal(a.T_target_source, b.T_target_source)
    assert b.info["noise_bound"] == 0.05
