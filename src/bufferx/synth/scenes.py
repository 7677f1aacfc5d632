"""Procedural scenes (metres) for simulated scanning: rooms, streets, single objects.

Every scene is built from simple primitives (boxes, cylinders, ellipsoids, a height
field) merged into one ``open3d.geometry.TriangleMesh`` with outward-facing triangles,
so a ray that hits a triangle from behind (normal . direction > 0) started inside a
solid. All randomness comes from the ``numpy.random.Generator`` passed in.

Conventions: z is up. Rooms span [0, L] x [0, W] x [0, H] inside (floor top at z = 0);
walls, floor and ceiling are slabs of thickness ``WALL_THICKNESS`` outside that box.
Streets run along +x through y = 0; the road is level across its width, so the road
height depends on x only (``Scene.floor_profile``). Objects are centred at the origin.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError, require
from ..geometry import random_rotation, rotation_z

o3d = require("open3d", "synth", "synthetic scenes")

WALL_THICKNESS = 0.12
SCENE_KINDS = ("room", "street", "object")


@dataclass(frozen=True, eq=False)
class Scene:
    """A scene mesh plus where sensors may stand.

    mesh: the merged triangle mesh (world frame, metres).
    kind: "room", "street" or "object".
    stand_min, stand_max: (2,) xy box in which sensor positions may be drawn.
    floor_profile: (K, 2) rows (x, floor height); the floor/road height at a stand
        position is ``np.interp(x, profile[:, 0], profile[:, 1])``.
    ceiling: height of the ceiling above the floor (inf outdoors).
    size: characteristic size (object: largest extent; room/street: xy diagonal).
    """

    mesh: "o3d.geometry.TriangleMesh"
    kind: str
    stand_min: np.ndarray
    stand_max: np.ndarray
    floor_profile: np.ndarray
    ceiling: float
    size: float

    def floor_height(self, x: np.ndarray | float) -> np.ndarray:
        """Floor (road) height at x: scalar or (N,) -> same shape."""
        return np.interp(x, self.floor_profile[:, 0], self.floor_profile[:, 1])

    def raycasting_scene(self) -> "o3d.t.geometry.RaycastingScene":
        """A fresh ``RaycastingScene`` holding this mesh (build once, cast many); it keeps the
        float64 triangle planes so simulated ranges are exact (see ``sensors.MeshRaycastingScene``)."""
        from .sensors import MeshRaycastingScene

        return MeshRaycastingScene(self.mesh)


# --------------------------------------------------------------------------- primitives


def _template(name: str) -> tuple[np.ndarray, np.ndarray]:
    """Unit primitives centred at the origin: box side 1, cylinder r=1 h=1 (axis z), sphere r=1."""
    if name not in _TEMPLATES:
        if name == "box":
            mesh = o3d.geometry.TriangleMesh.create_box(1.0, 1.0, 1.0).translate((-0.5, -0.5, -0.5))
        elif name == "cylinder":
            mesh = o3d.geometry.TriangleMesh.create_cylinder(1.0, 1.0, resolution=16, split=1)
        elif name == "sphere":
            mesh = o3d.geometry.TriangleMesh.create_sphere(1.0, resolution=8)
        else:  # pragma: no cover - internal names only
            raise KeyError(name)
        _TEMPLATES[name] = (np.asarray(mesh.vertices).copy(), np.asarray(mesh.triangles).copy())
    return _TEMPLATES[name]


_TEMPLATES: dict[str, tuple[np.ndarray, np.ndarray]] = {}


class MeshBuilder:
    """Accumulates transformed primitives as numpy arrays and merges them once."""

    def __init__(self) -> None:
        self._vertices: list[np.ndarray] = []
        self._triangles: list[np.ndarray] = []
        self._count = 0

    def add(self, vertices: np.ndarray, triangles: np.ndarray) -> None:
        """Add a mesh given as (V, 3) vertices and (F, 3) vertex indices."""
        self._vertices.append(np.asarray(vertices, dtype=np.float64))
        self._triangles.append(np.asarray(triangles, dtype=np.int64) + self._count)
        self._count += len(vertices)

    def add_mesh(self, mesh: "o3d.geometry.TriangleMesh") -> None:
        self.add(np.asarray(mesh.vertices), np.asarray(mesh.triangles))

    def primitive(self, name: str, scale, center, R: np.ndarray | None = None) -> None:
        """Unit primitive scaled per axis (3,), rotated by R (3, 3), moved to center (3,)."""
        vertices, triangles = _template(name)
        v = vertices * np.asarray(scale, dtype=np.float64)
        if R is not None:
            v = v @ np.asarray(R).T
        self.add(v + np.asarray(center, dtype=np.float64), triangles)

    def box(self, size, center, R=None) -> None:
        self.primitive("box", size, center, R)

    def cylinder(self, radius: float, height: float, center, R=None) -> None:
        self.primitive("cylinder", (radius, radius, height), center, R)

    def ellipsoid(self, radii, center, R=None) -> None:
        self.primitive("sphere", radii, center, R)

    def build(self) -> "o3d.geometry.TriangleMesh":
        mesh = o3d.geometry.TriangleMesh()
        if self._vertices:
            mesh.vertices = o3d.utility.Vector3dVector(np.concatenate(self._vertices))
            mesh.triangles = o3d.utility.Vector3iVector(np.concatenate(self._triangles).astype(np.int32))
        return mesh


class _Placement:
    """A yawed local frame on the floor: maps local centres/rotations to world ones."""

    def __init__(self, origin, yaw: float) -> None:
        self.origin = np.asarray(origin, dtype=np.float64)
        self.R = rotation_z(yaw)

    def box(self, builder: MeshBuilder, size, local_center, R_local=None) -> None:
        R = self.R if R_local is None else self.R @ R_local
        builder.box(size, self.origin + self.R @ np.asarray(local_center, dtype=np.float64), R)

    def cylinder(self, builder: MeshBuilder, radius, height, local_center) -> None:
        builder.cylinder(radius, height, self.origin + self.R @ np.asarray(local_center, dtype=np.float64), self.R)


def rotation_x(angle: float) -> np.ndarray:
    """Rotation (3, 3) about +x by ``angle`` radians."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def rotation_y(angle: float) -> np.ndarray:
    """Rotation (3, 3) about +y by ``angle`` radians."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


# --------------------------------------------------------------------------- room


def _openings(rng: np.random.Generator, length: float, height: float) -> list[tuple[float, float, float, float]]:
    """Random door/window openings (u0, u1, z0, z1) along a wall of this length, not overlapping."""
    wanted: list[tuple[float, float, float]] = []  # (width, z0, z1)
    if rng.random() < 0.35:
        wanted.append((rng.uniform(0.8, 1.0), 0.0, min(rng.uniform(2.0, 2.1), height - 0.2)))
    for _ in range(rng.integers(0, 3) if rng.random() < 0.45 else 0):
        z0 = rng.uniform(0.8, 1.0)
        wanted.append((rng.uniform(0.8, 2.0), z0, min(z0 + rng.uniform(1.0, 1.5), height - 0.2)))
    placed: list[tuple[float, float, float, float]] = []
    for width, z0, z1 in wanted:
        for _ in range(10):
            if length - 0.6 - width <= 0.3:
                break
            u0 = rng.uniform(0.3, length - 0.3 - width)
            if all(u0 + width + 0.2 < a or u0 > b + 0.2 for a, b, _, _ in placed):
                placed.append((u0, u0 + width, z0, z1))
                break
    return sorted(placed)


def _wall_rectangles(length: float, height: float, openings) -> list[tuple[float, float, float, float]]:
    """Rectangles (u0, u1, z0, z1) covering a wall of length x height minus the openings."""
    rects = []
    u = 0.0
    for u0, u1, z0, z1 in openings:
        if u0 > u:
            rects.append((u, u0, 0.0, height))
        if z0 > 0:
            rects.append((u0, u1, 0.0, z0))
        if z1 < height:
            rects.append((u0, u1, z1, height))
        u = u1
    if u < length:
        rects.append((u, length, 0.0, height))
    return rects


def _add_wall(builder: MeshBuilder, start, along_x: bool, length: float, height: float, thickness: float,
              openings) -> None:
    """A wall slab starting at ``start`` (x, y of its inner-left corner), running along x or y."""
    sx, sy = start
    for u0, u1, z0, z1 in _wall_rectangles(length, height, openings):
        uc, zc = (u0 + u1) / 2, (z0 + z1) / 2
        if along_x:
            builder.box((u1 - u0, thickness, z1 - z0), (sx + uc, sy + thickness / 2, zc))
        else:
            builder.box((thickness, u1 - u0, z1 - z0), (sx + thickness / 2, sy + uc, zc))


def _table(builder: MeshBuilder, place: _Placement, rng: np.random.Generator) -> float:
    """Top + 4 legs; returns the table height (for clutter on top)."""
    w, d, h = rng.uniform(0.8, 2.0), rng.uniform(0.6, 1.0), rng.uniform(0.7, 0.78)
    top = 0.04
    place.box(builder, (w, d, top), (0, 0, h - top / 2))
    leg = rng.uniform(0.04, 0.07)
    for sx in (-1, 1):
        for sy in (-1, 1):
            place.box(builder, (leg, leg, h - top), (sx * (w / 2 - 0.06), sy * (d / 2 - 0.06), (h - top) / 2))
    return h


def _chair(builder: MeshBuilder, place: _Placement, rng: np.random.Generator) -> None:
    s, h = rng.uniform(0.4, 0.5), rng.uniform(0.42, 0.48)
    place.box(builder, (s, s, 0.04), (0, 0, h))
    for sx in (-1, 1):
        for sy in (-1, 1):
            place.box(builder, (0.035, 0.035, h), (sx * (s / 2 - 0.03), sy * (s / 2 - 0.03), h / 2))
    back = rng.uniform(0.35, 0.5)
    place.box(builder, (0.04, s, back), (-s / 2 + 0.02, 0, h + back / 2))


def _shelf(builder: MeshBuilder, place: _Placement, rng: np.random.Generator) -> None:
    """Against a wall: local -x is the wall side. Side panels, back, 3-5 boards, some boxes on them."""
    w, d, h = rng.uniform(0.6, 1.5), rng.uniform(0.3, 0.4), rng.uniform(1.2, 2.2)
    t = 0.02
    for sy in (-1, 1):
        place.box(builder, (d, t, h), (0, sy * (w / 2 - t / 2), h / 2))
    place.box(builder, (t, w, h), (-d / 2 + t / 2, 0, h / 2))
    boards = int(rng.integers(3, 6))
    for z in np.linspace(0.05, h - t / 2, boards):
        place.box(builder, (d, w, t), (0, 0, z))
        for _ in range(int(rng.integers(0, 3))):
            bw, bd, bh = rng.uniform(0.05, 0.3, size=3)
            bh = min(bh, (h / boards) * 0.8)
            place.box(builder, (min(bd, d), bw, bh), (0, rng.uniform(-w / 2 + 0.15, w / 2 - 0.15), z + bh / 2))


def _sofa(builder: MeshBuilder, place: _Placement, rng: np.random.Generator) -> None:
    """Against a wall: local -x is the wall side."""
    w, d = rng.uniform(1.6, 2.4), rng.uniform(0.8, 1.0)
    seat, back, arm = rng.uniform(0.38, 0.45), rng.uniform(0.75, 0.9), rng.uniform(0.12, 0.2)
    place.box(builder, (d, w, seat), (0, 0, seat / 2))
    place.box(builder, (0.2, w, back), (-d / 2 + 0.1, 0, back / 2))
    for sy in (-1, 1):
        place.box(builder, (d, arm, seat + 0.2), (0, sy * (w / 2 - arm / 2), (seat + 0.2) / 2))


def _cabinet(builder: MeshBuilder, place: _Placement, rng: np.random.Generator) -> float:
    w, d, h = rng.uniform(0.4, 1.2), rng.uniform(0.4, 0.6), rng.uniform(0.5, 1.0)
    place.box(builder, (d, w, h), (0, 0, h / 2))
    return h


def _round_thing(builder: MeshBuilder, place: _Placement, rng: np.random.Generator) -> None:
    """A bin, a round table or a floor lamp."""
    choice = rng.integers(3)
    if choice == 0:
        r, h = rng.uniform(0.15, 0.3), rng.uniform(0.3, 0.8)
        place.cylinder(builder, r, h, (0, 0, h / 2))
    elif choice == 1:
        r, h = rng.uniform(0.3, 0.6), rng.uniform(0.7, 0.76)
        place.cylinder(builder, r, 0.04, (0, 0, h - 0.02))
        place.cylinder(builder, 0.04, h - 0.04, (0, 0, (h - 0.04) / 2))
        place.cylinder(builder, r * 0.5, 0.03, (0, 0, 0.015))
    else:
        h = rng.uniform(1.4, 1.8)
        place.cylinder(builder, 0.02, h, (0, 0, h / 2))
        place.cylinder(builder, rng.uniform(0.15, 0.25), 0.25, (0, 0, h))
        place.cylinder(builder, 0.15, 0.03, (0, 0, 0.015))


def _clutter(builder: MeshBuilder, rng: np.random.Generator, center_xy, z_base: float) -> None:
    """One small box, sphere or cylinder at a random rotation resting near (x, y, z_base)."""
    R = random_rotation(rng)
    x, y = center_xy
    kind = rng.integers(3)
    if kind == 0:
        size = rng.uniform(0.05, 0.4, size=3)
        builder.box(size, (x, y, z_base + 0.5 * np.abs(R @ size).max()), R)
    elif kind == 1:
        r = rng.uniform(0.05, 0.25)
        builder.ellipsoid((r, r, r), (x, y, z_base + r))
    else:
        r, h = rng.uniform(0.03, 0.15), rng.uniform(0.05, 0.4)
        builder.cylinder(r, h, (x, y, z_base + 0.5 * max(h, 2 * r)), R)


def room_scene(rng: np.random.Generator) -> Scene:
    """A furnished room 3-10 m x 3-10 m x 2.4-3.2 m with slab walls, openings, furniture and clutter.

    Long rooms sometimes get a partition wall with a doorway, which gives low-overlap
    pairs when two sensors stand on either side.
    """
    L, W, H = rng.uniform(3.0, 10.0), rng.uniform(3.0, 10.0), rng.uniform(2.4, 3.2)
    t = WALL_THICKNESS
    b = MeshBuilder()
    b.box((L + 2 * t, W + 2 * t, t), (L / 2, W / 2, -t / 2))  # floor, top face at z = 0
    b.box((L + 2 * t, W + 2 * t, t), (L / 2, W / 2, H + t / 2))  # ceiling, bottom face at z = H
    _add_wall(b, (-t, -t), True, L + 2 * t, H, t, _openings(rng, L + 2 * t, H))
    _add_wall(b, (-t, W), True, L + 2 * t, H, t, _openings(rng, L + 2 * t, H))
    _add_wall(b, (-t, 0.0), False, W, H, t, _openings(rng, W, H))
    _add_wall(b, (L, 0.0), False, W, H, t, _openings(rng, W, H))
    if L > 6.0 and rng.random() < 0.5:
        x_wall = rng.uniform(0.35, 0.65) * L
        width = rng.uniform(0.9, 1.6)
        u0 = rng.uniform(0.3, W - 0.3 - width)
        _add_wall(b, (x_wall - 0.05, 0.0), False, W, H, 0.1, [(u0, u0 + width, 0.0, min(2.1, H - 0.2))])

    area = L * W
    for _ in range(min(15, int(area / 5) + int(rng.integers(2, 5)))):
        kind = rng.choice(["table", "chair", "shelf", "sofa", "cabinet", "round"], p=[0.22, 0.22, 0.16, 0.1, 0.15, 0.15])
        if kind in ("shelf", "sofa", "cabinet"):
            # against a random wall, back to the wall (local -x points at the wall)
            wall = int(rng.integers(4))
            off = {"shelf": 0.4, "sofa": 1.0, "cabinet": 0.6}[kind] / 2 + 0.02
            u = rng.uniform(0.8, (L if wall < 2 else W) - 0.8)
            origin, yaw = [
                ((u, off, 0.0), np.pi / 2),
                ((u, W - off, 0.0), -np.pi / 2),
                ((off, u, 0.0), 0.0),
                ((L - off, u, 0.0), np.pi),
            ][wall]
            place = _Placement(origin, yaw)
        else:
            place = _Placement((rng.uniform(0.6, L - 0.6), rng.uniform(0.6, W - 0.6), 0.0), rng.uniform(0, 2 * np.pi))
        if kind == "table":
            h = _table(b, place, rng)
            for _ in range(int(rng.integers(0, 4))):
                _clutter(b, rng, place.origin[:2] + rng.uniform(-0.3, 0.3, size=2), h)
        elif kind == "chair":
            _chair(b, place, rng)
        elif kind == "shelf":
            _shelf(b, place, rng)
        elif kind == "sofa":
            _sofa(b, place, rng)
        elif kind == "cabinet":
            h = _cabinet(b, place, rng)
            if rng.random() < 0.5:
                _clutter(b, rng, place.origin[:2], h)
        else:
            _round_thing(b, place, rng)
    for _ in range(int(rng.integers(3, 12))):
        _clutter(b, rng, (rng.uniform(0.3, L - 0.3), rng.uniform(0.3, W - 0.3)), 0.0)

    margin = 0.4
    return Scene(
        mesh=b.build(),
        kind="room",
        stand_min=np.array([margin, margin]),
        stand_max=np.array([L - margin, W - margin]),
        floor_profile=np.array([[-1.0, 0.0], [L + 1.0, 0.0]]),
        ceiling=float(H),
        size=float(np.hypot(L, W)),
    )


# --------------------------------------------------------------------------- street


@dataclass(frozen=True)
class _Terrain:
    """Height field parameters: road height depends on x only; off-road terrain adds (x, y) undulation."""

    slope: float
    waves_x: np.ndarray  # (K, 3): amplitude, wavelength, phase
    waves_xy: np.ndarray  # (J, 5): amplitude, kx, ky, phase, unused
    road_edge: float  # |y| beyond which the off-road undulation blends in

    def road_height(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        h = self.slope * x
        for a, lam, phi in self.waves_x:
            h = h + a * np.sin(2 * np.pi * x / lam + phi)
        return h

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        x, y = np.broadcast_arrays(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
        off = np.zeros_like(x)
        for a, kx, ky, phi, _ in self.waves_xy:
            off = off + a * np.sin(kx * x + ky * y + phi)
        blend = np.clip((np.abs(y) - self.road_edge) / 8.0, 0.0, 1.0)
        blend = blend * blend * (3 - 2 * blend)  # smoothstep: no kink at the sidewalk edge
        return self.road_height(x) + blend * off


def _terrain(rng: np.random.Generator, road_edge: float) -> _Terrain:
    k = int(rng.integers(1, 4))
    waves_x = np.stack([rng.uniform(0.0, 0.8, k), rng.uniform(40.0, 120.0, k), rng.uniform(0, 2 * np.pi, k)], 1)
    j = int(rng.integers(2, 5))
    wavelengths = rng.uniform(10.0, 40.0, j)
    angles = rng.uniform(0, 2 * np.pi, j)
    waves_xy = np.stack(
        [rng.uniform(0.1, 1.0, j), 2 * np.pi / wavelengths * np.cos(angles), 2 * np.pi / wavelengths * np.sin(angles),
         rng.uniform(0, 2 * np.pi, j), np.zeros(j)], 1)
    return _Terrain(float(rng.uniform(-0.04, 0.04)), waves_x, waves_xy, road_edge)


def _height_field(terrain: _Terrain, x_range, y_range, step: float, rng: np.random.Generator,
                  roughness: float) -> tuple[np.ndarray, np.ndarray]:
    """Gridded ground mesh: vertices (nx*ny, 3), triangles with upward normals."""
    xs = np.arange(x_range[0], x_range[1] + step / 2, step)
    ys = np.arange(y_range[0], y_range[1] + step / 2, step)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    Z = terrain.height(X, Y)
    off_road = np.abs(Y) > terrain.road_edge
    Z = Z + off_road * rng.normal(0.0, roughness, size=Z.shape)  # grass/gravel roughness off the road only
    ny = len(ys)
    i, j = np.meshgrid(np.arange(len(xs) - 1), np.arange(ny - 1), indexing="ij")
    a = (i * ny + j).ravel()
    b_, c, d = a + ny, a + ny + 1, a + 1
    # (a, b, c) with b one step in +x and c diagonal: counter-clockwise seen from above -> normal +z
    triangles = np.concatenate([np.stack([a, b_, c], 1), np.stack([a, c, d], 1)])
    return np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1), triangles


def _building(b: MeshBuilder, rng: np.random.Generator, x0: float, x1: float, y_front: float, side: int,
              base_z: float) -> None:
    """A box building whose road-facing facade (at y = y_front, facing -side*y) has recessed windows
    (pillars and floor bands protruding 0.25 m) and sometimes balconies."""
    width = x1 - x0
    depth = rng.uniform(8.0, 15.0)
    floor_h = rng.uniform(2.8, 3.6)
    floors = int(rng.integers(1, 8))
    top = base_z + 0.8 + floors * floor_h + rng.uniform(0.2, 1.0)
    relief = 0.25
    y_main = y_front + side * relief  # recessed main wall
    b.box((width, depth, top - base_z), ((x0 + x1) / 2, y_main + side * depth / 2, (top + base_z) / 2))
    spacing = rng.uniform(2.5, 4.0)
    columns = max(1, int(round(width / spacing)))
    pillar_w = rng.uniform(0.4, 0.8)
    yc = y_front + side * relief / 2
    for x in np.linspace(x0 + pillar_w / 2, x1 - pillar_w / 2, columns + 1):
        b.box((pillar_w, relief, top - base_z), (x, yc, (top + base_z) / 2))
    band_h = rng.uniform(0.3, 0.7)
    ground = base_z + 0.8  # the facade's floor levels start at street level
    for k in range(floors + 1):
        z = ground + k * floor_h + band_h / 2 if k < floors else top - band_h / 2
        b.box((width, relief, band_h), ((x0 + x1) / 2, yc, z))
    b.box((width, relief, ground - base_z + 0.9), ((x0 + x1) / 2, yc, (ground + 0.9 + base_z) / 2))  # plinth
    if floors > 1 and rng.random() < 0.35:
        cell = width / columns
        for k in range(1, floors):
            z = ground + k * floor_h
            for col in range(columns):
                if (col + k) % 2:
                    continue
                xc = x0 + (col + 0.5) * cell
                bw = cell * 0.8
                b.box((bw, 1.0, 0.15), (xc, y_front - side * 0.5, z + 0.075))
                b.box((bw, 0.05, 1.0), (xc, y_front - side * 0.98, z + 0.65))


def _tree(b: MeshBuilder, rng: np.random.Generator, x: float, y: float, z: float) -> None:
    """Trunk cylinder with a cluster of ellipsoids as the crown."""
    trunk_h, trunk_r = rng.uniform(2.0, 4.5), rng.uniform(0.1, 0.25)
    b.cylinder(trunk_r, trunk_h + 0.3, (x, y, z + trunk_h / 2 - 0.15))
    crown = rng.uniform(1.2, 3.0)
    for _ in range(int(rng.integers(3, 9))):
        radii = crown * rng.uniform(0.45, 0.9, size=3)
        offset = rng.normal(0.0, 0.45 * crown, size=3) * np.array([1, 1, 0.6])
        b.ellipsoid(radii, (x + offset[0], y + offset[1], z + trunk_h + 0.6 * crown + offset[2]),
                    rotation_z(rng.uniform(0, np.pi)))


def _bush(b: MeshBuilder, rng: np.random.Generator, x: float, y: float, z: float) -> None:
    for _ in range(int(rng.integers(3, 7))):
        r = rng.uniform(0.3, 0.8)
        off = rng.normal(0.0, 0.5, size=2)
        b.ellipsoid((r, r * rng.uniform(0.7, 1.2), r * rng.uniform(0.6, 1.0)), (x + off[0], y + off[1], z + 0.4 * r))


def _pole(b: MeshBuilder, rng: np.random.Generator, x: float, y: float, z: float, side: int) -> None:
    """Lamp post (with an arm over the road), sign post or bare pole."""
    h, r = rng.uniform(4.0, 9.0), rng.uniform(0.06, 0.15)
    kind = rng.integers(3)
    if kind == 2:
        h = rng.uniform(2.2, 3.0)
    b.cylinder(r, h + 0.3, (x, y, z + h / 2 - 0.15))
    if kind == 0:
        arm = rng.uniform(1.0, 2.5)
        b.box((0.25, arm, 0.15), (x, y - side * arm / 2, z + h))
    elif kind == 2:
        b.box((0.05, rng.uniform(0.4, 0.8), rng.uniform(0.4, 0.8)), (x, y, z + h))


def _vehicle(b: MeshBuilder, rng: np.random.Generator, x: float, y: float, z: float, yaw: float) -> None:
    """Car, van or truck: body box, cabin box, four wheel cylinders (axes along the vehicle's y)."""
    place = _Placement((x, y, z), yaw)
    kind = rng.choice(["car", "van", "truck"], p=[0.7, 0.2, 0.1])
    length, width = {"car": (rng.uniform(3.8, 4.8), rng.uniform(1.7, 1.9)),
                     "van": (rng.uniform(4.8, 5.8), rng.uniform(1.9, 2.1)),
                     "truck": (rng.uniform(7.0, 10.0), rng.uniform(2.3, 2.5))}[kind]
    wheel_r = 0.32 if kind == "car" else 0.45
    clearance = wheel_r * 0.9
    body_h = {"car": rng.uniform(0.6, 0.8), "van": rng.uniform(1.6, 2.0), "truck": rng.uniform(2.5, 3.2)}[kind]
    place.box(b, (length, width, body_h), (0, 0, clearance + body_h / 2))
    if kind == "car":
        cabin_l, cabin_h = length * rng.uniform(0.45, 0.6), rng.uniform(0.45, 0.6)
        place.box(b, (cabin_l, width * 0.9, cabin_h), (-length * 0.05, 0, clearance + body_h + cabin_h / 2))
    elif kind == "truck":
        cab_h = rng.uniform(1.0, 1.5)
        place.box(b, (2.0, width, cab_h), (length / 2 + 1.0, 0, clearance + cab_h / 2 + 0.5))
    R_wheel = rotation_x(np.pi / 2)
    for sx in (-1, 1):
        for sy in (-1, 1):
            b.primitive("cylinder", (wheel_r, wheel_r, 0.22),
                        place.origin + place.R @ np.array([sx * length * 0.33, sy * (width / 2 - 0.05), wheel_r]),
                        place.R @ R_wheel)


def street_scene(rng: np.random.Generator) -> Scene:
    """A 100-200 m street along x: undulating height-field ground, curbs, facades with window
    recesses and balconies, trees and bushes, poles, parked and driving vehicles."""
    length = rng.uniform(100.0, 200.0)
    lanes = int(rng.integers(2, 5))
    road_half = lanes * 3.3 / 2
    sidewalk = rng.uniform(2.0, 4.0)
    edge = road_half + sidewalk
    terrain = _terrain(rng, edge)
    half_width = 35.0
    x_lo, x_hi = -length / 2, length / 2
    b = MeshBuilder()
    b.add(*_height_field(terrain, (x_lo, x_hi), (-half_width, half_width), 1.0, rng, rng.uniform(0.0, 0.03)))

    # curbs: 2 m segments pitched with the road, 0.15 m above it, 0.1 m buried
    for side in (-1, 1):
        for xs in np.arange(x_lo, x_hi - 2.0, 2.0):
            h0, h1 = terrain.road_height(xs), terrain.road_height(xs + 2.0)
            pitch = np.arctan2(h1 - h0, 2.0)
            b.box((2.0, 0.25, 0.25), (xs + 1.0, side * (road_half + 0.125), (h0 + h1) / 2 + 0.025), rotation_y(-pitch))

    for side in (-1, 1):
        x = x_lo + rng.uniform(0, 5)
        while x < x_hi - 8:
            width = rng.uniform(8.0, 25.0)
            x1 = min(x + width, x_hi)
            setback = rng.uniform(0.0, 5.0)
            y_front = side * (edge + setback)
            if rng.random() < 0.85:
                footprint_x = np.linspace(x, x1, 6)
                base = terrain.height(footprint_x, np.full(6, y_front)).min() - 0.8
                _building(b, rng, x, x1, y_front, side, base)
                if setback > 2.0 and rng.random() < 0.5:
                    xb = rng.uniform(x, x1)
                    _bush(b, rng, xb, side * (edge + setback / 2), terrain.height(xb, side * (edge + setback / 2)))
            else:  # empty lot: a small park
                for _ in range(int(rng.integers(1, 4))):
                    xt, yt = rng.uniform(x, x1), side * (edge + rng.uniform(1.0, 12.0))
                    _tree(b, rng, xt, yt, terrain.height(xt, yt))
            x = x1 + (rng.uniform(0.5, 6.0) if rng.random() < 0.5 else 0.0)

        if rng.random() < 0.7:  # avenue trees on the sidewalk
            for xt in np.arange(x_lo + rng.uniform(2, 10), x_hi, rng.uniform(8.0, 15.0)):
                yt = side * (road_half + sidewalk * rng.uniform(0.55, 0.8))
                _tree(b, rng, xt, yt, terrain.height(xt, yt))
        for xp in np.arange(x_lo + rng.uniform(0, 10), x_hi, rng.uniform(15.0, 30.0)):
            yp = side * (road_half + 0.5)
            _pole(b, rng, xp, yp, terrain.road_height(xp), side)
        # parked vehicles along the curb
        xv = x_lo + rng.uniform(0, 8)
        while xv < x_hi - 5:
            if rng.random() < 0.55:
                _vehicle(b, rng, xv, side * (road_half - 1.1), terrain.road_height(xv),
                         rng.normal(0.0, 0.04) + (0.0 if rng.random() < 0.5 else np.pi))
            xv += rng.uniform(5.5, 9.0)
    # a few vehicles driving in the lanes (sensor positions inside them are rejected later)
    for _ in range(int(rng.integers(0, 6))):
        xv = rng.uniform(x_lo + 5, x_hi - 5)
        lane = int(rng.integers(lanes))
        yv = -road_half + 3.3 * (lane + 0.5)
        _vehicle(b, rng, xv, yv, terrain.road_height(xv), rng.normal(0.0, 0.05) + (0.0 if yv > 0 else np.pi))

    profile_x = np.arange(x_lo, x_hi + 0.25, 0.25)
    margin_x = 20.0
    return Scene(
        mesh=b.build(),
        kind="street",
        stand_min=np.array([x_lo + margin_x, -road_half + 1.2]),
        stand_max=np.array([x_hi - margin_x, road_half - 1.2]),
        floor_profile=np.stack([profile_x, terrain.road_height(profile_x)], 1),
        ceiling=float("inf"),
        size=float(np.hypot(length, 2 * half_width)),
    )


# --------------------------------------------------------------------------- object


def _low_frequency_field(rng: np.random.Generator, points: np.ndarray, wavelength: float, terms: int) -> np.ndarray:
    """Smooth scalar field on (N, 3) points: a sum of random plane waves, each in [-1, 1] / terms."""
    k = rng.normal(size=(terms, 3))
    k *= (2 * np.pi / wavelength) / np.linalg.norm(k, axis=1, keepdims=True) * rng.uniform(0.6, 1.4, (terms, 1))
    phase = rng.uniform(0, 2 * np.pi, terms)
    return np.sin(points @ k.T + phase).sum(axis=1) / terms


def _smooth_object(rng: np.random.Generator) -> "o3d.geometry.TriangleMesh":
    """Deformed sphere, torus or superquadric: vertex displacement along normals by a smooth field."""
    kind = rng.integers(3)
    if kind == 0:
        mesh = o3d.geometry.TriangleMesh.create_sphere(1.0, resolution=40)
    elif kind == 1:
        mesh = o3d.geometry.TriangleMesh.create_torus(1.0, rng.uniform(0.25, 0.6), radial_resolution=60,
                                                      tubular_resolution=30)
    else:
        mesh = o3d.geometry.TriangleMesh.create_sphere(1.0, resolution=40)
        v = np.asarray(mesh.vertices)
        e1, e2 = rng.uniform(0.3, 1.6), rng.uniform(0.3, 1.6)  # <1 boxy, >1 pinched
        e = np.array([e2, e2, e1])
        mesh.vertices = o3d.utility.Vector3dVector(np.sign(v) * np.abs(v) ** e)
    mesh.compute_vertex_normals()
    v = np.asarray(mesh.vertices)
    n = np.asarray(mesh.vertex_normals)
    displacement = rng.uniform(0.05, 0.2) * _low_frequency_field(rng, v, rng.uniform(1.0, 3.0), int(rng.integers(3, 7)))
    mesh.vertices = o3d.utility.Vector3dVector(v + n * displacement[:, None])
    mesh.vertices = o3d.utility.Vector3dVector(np.asarray(mesh.vertices) * rng.uniform(0.5, 1.0, size=3))
    mesh.rotate(random_rotation(rng), center=(0, 0, 0))
    return mesh


def _compound_object(rng: np.random.Generator) -> "o3d.geometry.TriangleMesh":
    """Union (overlap) of 2-6 primitives at random rotations and offsets, unit-ish size."""
    b = MeshBuilder()
    for _ in range(int(rng.integers(2, 7))):
        R = random_rotation(rng)
        center = rng.normal(0.0, 0.25, size=3)
        kind = rng.integers(5)
        if kind == 0:
            b.box(rng.uniform(0.15, 1.0, size=3), center, R)
        elif kind == 1:
            b.cylinder(rng.uniform(0.08, 0.35), rng.uniform(0.2, 1.0), center, R)
        elif kind == 2:
            b.ellipsoid(rng.uniform(0.1, 0.45, size=3), center, R)
        elif kind == 3:
            cone = o3d.geometry.TriangleMesh.create_cone(rng.uniform(0.1, 0.35), rng.uniform(0.2, 0.8), resolution=24)
            b.add(np.asarray(cone.vertices) @ R.T + center, np.asarray(cone.triangles))
        else:
            torus = o3d.geometry.TriangleMesh.create_torus(rng.uniform(0.2, 0.4), rng.uniform(0.04, 0.12),
                                                           radial_resolution=30, tubular_resolution=12)
            b.add(np.asarray(torus.vertices) @ R.T + center, np.asarray(torus.triangles))
    return b.build()


def object_scene(rng: np.random.Generator) -> Scene:
    """One object 0.1-1 m across centred at the origin: a compound of primitives or a smooth deformed shape."""
    mesh = _compound_object(rng) if rng.random() < 0.5 else _smooth_object(rng)
    v = np.asarray(mesh.vertices)
    lo, hi = v.min(0), v.max(0)
    size = float(np.exp(rng.uniform(np.log(0.1), np.log(1.0))))  # log-uniform: as many small as large
    v = (v - (lo + hi) / 2) * (size / (hi - lo).max())
    mesh.vertices = o3d.utility.Vector3dVector(v)
    return Scene(
        mesh=mesh,
        kind="object",
        stand_min=np.zeros(2),
        stand_max=np.zeros(2),
        floor_profile=np.array([[-1.0, float(v[:, 2].min())], [1.0, float(v[:, 2].min())]]),
        ceiling=float("inf"),
        size=size,
    )


def make_scene(kind: str, rng: np.random.Generator) -> Scene:
    """``kind`` in ("room", "street", "object") -> the matching procedural scene."""
    builders = {"room": room_scene, "street": street_scene, "object": object_scene}
    if kind not in builders:
        raise ConfigError(f"scene kind {kind!r} is unknown; choose one of {', '.join(SCENE_KINDS)}")
    return builders[kind](rng)
