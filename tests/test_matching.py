import numpy as np
import pytest
import torch

from bufferx import matching
from bufferx.errors import PointCloudError
from bufferx.matching import mutual_nearest_neighbours


def unit(deg):
    a = np.radians(np.asarray(deg, dtype=np.float64))
    return np.stack([np.cos(a), np.sin(a)], axis=1)


def brute_force_mnn(a, b):
    d = ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)
    s2t, t2s = d.argmin(1), d.argmin(0)
    return np.array([[i, j] for i, j in enumerate(s2t) if t2s[j] == i], dtype=np.int64).reshape(-1, 2)


def test_hand_made_example_keeps_only_mutual_pairs():
    source = unit([0, 90, 180, 10])
    target = unit([2, 95, 250])
    # source 3 (10 deg) picks target 0, but target 0 prefers source 0 (0 deg): not mutual
    pairs = mutual_nearest_neighbours(source, target)
    assert pairs.dtype == np.int64
    np.testing.assert_array_equal(pairs, [[0, 0], [1, 1], [2, 2]])


def test_ties_go_to_the_lowest_index_on_both_sides():
    a = unit([30])
    np.testing.assert_array_equal(mutual_nearest_neighbours(np.vstack([a, a]), a), [[0, 0]])
    np.testing.assert_array_equal(mutual_nearest_neighbours(a, np.vstack([a, a])), [[0, 0]])


def test_empty_input_gives_no_pairs():
    assert mutual_nearest_neighbours(np.zeros((0, 32)), np.ones((5, 32))).shape == (0, 2)
    assert mutual_nearest_neighbours(np.ones((5, 32)), np.zeros((0, 32))).shape == (0, 2)


def test_blocked_computation_equals_brute_force(monkeypatch):
    rng = np.random.default_rng(0)
    a = rng.normal(size=(300, 8))
    b = rng.normal(size=(250, 8))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    expected = brute_force_mnn(a, b)
    assert len(expected) > 20
    monkeypatch.setattr(matching, "_BLOCK_BYTES", 7 * 250 * 8)  # 7 source rows per block
    np.testing.assert_array_equal(mutual_nearest_neighbours(a, b), expected)


def test_accepts_torch_tensors():
    source = torch.tensor(unit([0, 90, 180, 10]), dtype=torch.float32)
    target = torch.tensor(unit([2, 95, 250]), dtype=torch.float32)
    np.testing.assert_array_equal(mutual_nearest_neighbours(source, target), [[0, 0], [1, 1], [2, 2]])


def test_bad_shapes_are_refused():
    with pytest.raises(PointCloudError, match="channels"):
        mutual_nearest_neighbours(np.ones((3, 4)), np.ones((3, 5)))
    with pytest.raises(PointCloudError, match="desc_source"):
        mutual_nearest_neighbours(np.ones(4), np.ones((3, 4)))
    with pytest.raises(PointCloudError, match="non-finite"):
        mutual_nearest_neighbours(np.full((2, 4), np.nan), np.ones((3, 4)))
