"""Small constructed clouds shared by the benchmark tests."""
from __future__ import annotations

import numpy as np


def box_scene(rng: np.random.Generator, n: int = 2000) -> np.ndarray:
    """Points on the faces of a floor, a wall and two boxes: (n, 3), a few metres across."""
    boxes = [((0, 0, 0), (4, 3, 0.2)), ((0.5, 0.5, 0.2), (1.0, 0.8, 1.2)),
             ((2.5, 1.5, 0.2), (0.6, 1.2, 0.7)), ((0, 0, 0.2), (0.2, 3, 2.0))]
    per = n // len(boxes)
    parts = []
    for origin, size in boxes:
        u = rng.uniform(0, 1, (per, 3))
        u[np.arange(per), rng.integers(0, 3, per)] = rng.integers(0, 2, per)
        parts.append(np.asarray(origin) + u * np.asarray(size))
    return np.concatenate(parts)


class ListDataset:
    """The benchmark's dataset protocol over a list of Pairs."""

    def __init__(self, pairs):
        self.pairs = list(pairs)

    def __len__(self):
        return len(self.pairs)

    def __getitem__(self, k):
        return self.pairs[k]
