"""Small constructed clouds (and a dataset over them) shared by the tests; importable as ``scenes``
(pyproject: ``[tool.pytest.ini_options] pythonpath = ["tests"]``)."""
from __future__ import annotations

import math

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


def ring_scan(sensor, max_range: float, seed: int, rings: int = 24, per_ring: int = 600,
              steepest_beam_deg: float = 60.0) -> np.ndarray:
    """A spinning sensor 1.8 m above a flat ground at ``sensor`` (x, y): one ring of returns per beam, so
    the points thin out with range as a real scan's do; plus posts (vertical structure) up to max_range."""
    rng = np.random.default_rng(seed)
    elevations = np.linspace(math.radians(steepest_beam_deg), math.atan(1.8 / max_range), rings)  # even in angle
    ranges = 1.8 / np.tan(elevations)
    phi = rng.uniform(0, 2 * math.pi, (rings, per_ring))
    r = ranges[:, None] * (1 + rng.normal(0, 0.003, phi.shape))
    ground = np.c_[(r * np.cos(phi)).ravel(), (r * np.sin(phi)).ravel(), rng.normal(0, 0.02, phi.size)]
    num_posts = max(10, per_ring // 10)
    posts = np.c_[rng.uniform(-max_range, max_range, (num_posts, 2)).repeat(30, axis=0),
                  np.tile(np.linspace(0, 3, 30), num_posts)]
    posts = posts[np.linalg.norm(posts[:, :2], axis=1) < max_range]
    return np.vstack([ground, posts]) + np.r_[sensor[0], sensor[1], 0.0]


class ListDataset:
    """The benchmark's dataset protocol over a list of Pairs."""

    def __init__(self, pairs):
        self.pairs = list(pairs)

    def __len__(self):
        return len(self.pairs)

    def __getitem__(self, k):
        return self.pairs[k]


def candlestick(rng: np.random.Generator, n: int = 4000) -> np.ndarray:
    """Points (n, 3) on a candlestick, a solid of revolution about the z axis (metres, 0.3 m tall): a base disc,
    a stem, a drip pan and a cup; any rotation about z maps it onto itself."""
    # (z, radius) knots of the profile, linear between them; the surface weighted by its radius
    z_knots = np.array([0.0, 0.02, 0.03, 0.19, 0.20, 0.21, 0.23, 0.30])
    r_knots = np.array([0.06, 0.06, 0.015, 0.015, 0.045, 0.02, 0.02, 0.025])
    z = rng.uniform(0.0, 0.30, 6 * n)
    radius = np.interp(z, z_knots, r_knots)
    keep = rng.uniform(0.0, r_knots.max(), len(z)) < radius  # area grows with the radius
    z, radius = z[keep][:n], radius[keep][:n]
    phi = rng.uniform(0.0, 2 * math.pi, len(z))
    side = np.c_[radius * np.cos(phi), radius * np.sin(phi), z]
    base = int(0.1 * n)
    rho, psi = 0.06 * np.sqrt(rng.uniform(0, 1, base)), rng.uniform(0.0, 2 * math.pi, base)
    return np.vstack([side[: n - base], np.c_[rho * np.cos(psi), rho * np.sin(psi), np.zeros(base)]])
