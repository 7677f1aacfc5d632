"""Peak memory of one registration of two large clouds, each in a fresh process.

    python benchmarks/memory.py [--points 1000000] [--preset default] [--kind street]

Builds two overlapping clouds of N points each (a simulated street or room scene, sampled
densely from one mesh with a known motion between the two), registers them in a child
process and prints its peak RSS (ru_maxrss), the time and the pose error.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

CHILD = r"""
import json, resource, sys, time
import numpy as np
import bufferx
data = np.load(sys.argv[1])
start = time.perf_counter()
result = bufferx.register(data["source"], data["target"], preset=sys.argv[2])
seconds = time.perf_counter() - start
T = data["T_target_source"]
rte = float(np.linalg.norm(result.T_target_source[:3, 3] - T[:3, 3]))
cos = (np.trace(result.T_target_source[:3, :3].T @ T[:3, :3]) - 1) / 2
rre = float(np.degrees(np.arccos(np.clip(cos, -1, 1))))
print(json.dumps({"peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "seconds": seconds,
                  "rte": rte, "rre": rre, "warnings": list(result.warnings),
                  "downsampled": result.num_points, "timings": result.timings}))
"""


def dense_pair(num_points: int, kind: str, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Two clouds of num_points sampled from one simulated scene's mesh, the source moved by a known T."""
    from bufferx.geometry import make_transform
    from bufferx.synth import scenes

    rng = np.random.default_rng(seed)
    scene = scenes.street_scene(rng) if kind == "street" else scenes.room_scene(rng)
    vertices = np.asarray(scene.mesh.vertices)
    triangles = np.asarray(scene.mesh.triangles)
    a, b, c = (vertices[triangles[:, i]] for i in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)

    def sample(offset: np.ndarray) -> np.ndarray:
        """Area-uniform points on the mesh within a disc around ``offset`` (the scan's reach)."""
        out, need = [], num_points
        while need > 0:
            tri = rng.choice(len(area), size=2 * need, p=area / area.sum())
            u, v = rng.random((2, 2 * need))
            flip = u + v > 1
            u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
            points = a[tri] + u[:, None] * (b[tri] - a[tri]) + v[:, None] * (c[tri] - a[tri])
            points = points[np.linalg.norm(points[:, :2] - offset, axis=1) < 30.0][:need]
            out.append(points)
            need -= len(points)
        return np.concatenate(out)

    centre = vertices[:, :2].mean(axis=0)
    target = sample(centre)
    source_world = sample(centre + 3.0)
    angle = 0.4
    R = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    T_target_source = make_transform(R, np.array([2.0, -1.0, 0.1]))
    # source frame = world moved by inv(T): x_source = R^T (x_world - t)
    source = (source_world - T_target_source[:3, 3]) @ R
    return source, target, T_target_source


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--points", type=int, default=1_000_000)
    parser.add_argument("--preset", default="default")
    parser.add_argument("--kind", default="street", choices=["street", "room"])
    parser.add_argument("--seed", type=int, default=5)
    args = parser.parse_args()
    source, target, T = dense_pair(args.points, args.kind, args.seed)
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "pair.npz"
        np.savez(path, source=source, target=target, T_target_source=T)
        out = subprocess.run([sys.executable, "-c", CHILD, str(path), args.preset], capture_output=True, text=True)
    if out.returncode != 0:
        sys.exit(f"child failed ({out.returncode}): {out.stderr[-2000:]}")
    figures = json.loads(out.stdout.strip().splitlines()[-1])
    print(f"| {len(source):,} + {len(target):,} points ({args.kind}) | {args.preset} | {figures['peak_rss_mb']:.0f} MB | "
          f"{figures['seconds']:.1f} s | RTE {figures['rte']:.3f} | RRE {figures['rre']:.2f} |")
    print(json.dumps(figures, indent=1))


if __name__ == "__main__":
    main()
