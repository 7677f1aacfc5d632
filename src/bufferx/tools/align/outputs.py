"""Files of ``bufferx align``, each written atomically (``bufferx.io.atomic_write``).

* ``poses.csv``: ``scan,T_world_scan`` (16 numbers row-major; maps the scan's points into the world,
  the reference scan's frame). Only aligned scans have a row.
* ``edges.csv``: one row per registered pair: ``source,target,T_target_source`` (16 numbers, maps the
  source scan's points into the target scan's frame), ``confidence,used,reason`` and the bookkeeping
  a rerun needs (``status,success,num_inliers,seconds,origin,error``).
* ``map.ply``: every aligned scan in the world, voxel-downsampled, with a ``scan`` (int32) property
  holding the scan's index (its row in the summary's ``scans``).
* ``align.html``: one self-contained page, one colour and one toggle per scan (see ``viewer_page``).
* KITTI (``T_world_scan``'s top 3 rows, 12 numbers a line) and TUM (``t tx ty tz qx qy qz qw``).
"""
from __future__ import annotations

import base64
import html
import json
from pathlib import Path
from typing import Sequence

import numpy as np

from ...datasets.results_csv import ResultsCsv
from ...io import atomic_write, parse_transform_text
from ...io.common import check_readable_file
from .graph import Edge

__all__ = ["EDGE_COLUMNS", "read_edges_csv", "write_edges_csv", "write_poses_csv", "read_poses_csv", "write_kitti",
           "write_tum", "write_map_ply", "read_map_ply", "viewer_page", "format_matrix"]

EDGE_COLUMNS = ("source", "target", "T_target_source", "confidence", "used", "reason",
                "status", "success", "num_inliers", "seconds", "origin", "error")


def format_matrix(T: np.ndarray) -> str:
    return " ".join(repr(float(v)) for v in np.asarray(T, dtype=np.float64).ravel())


# Both files are results CSVs (bufferx.datasets.results_csv): one reader / writer for every such file.
EDGES_CSV = ResultsCsv("bufferx align edges file", EDGE_COLUMNS, key=("source", "target"),
                       required=("source", "target", "T_target_source", "status"))
POSES_CSV = ResultsCsv("bufferx align poses file", ("scan", "T_world_scan"), key=("scan",))


# --------------------------------------------------------------------------- #
# edges and poses
# --------------------------------------------------------------------------- #
def edge_row(edge: Edge, names: Sequence[str], extra: dict[str, str] | None = None) -> dict[str, str]:
    row = {"source": names[edge.source], "target": names[edge.target],
           "T_target_source": format_matrix(edge.T_target_source) if edge.T_target_source is not None else "",
           "confidence": f"{edge.confidence:.6f}", "used": "1" if edge.used else "0", "reason": edge.reason,
           "success": "1" if edge.success else "0", "origin": edge.origin}
    row.update(extra or {})
    return row


def write_edges_csv(path: Path, rows: Sequence[dict[str, str]]) -> None:
    EDGES_CSV.write(path, rows)


def read_edges_csv(path: Path) -> list[dict[str, str]]:
    """Rows of an existing edges.csv ([] when there is none); refuses a file that is not one."""
    return EDGES_CSV.read(path)


def write_poses_csv(path: Path, names: Sequence[str], poses: dict[int, np.ndarray]) -> None:
    POSES_CSV.write(path, [{"scan": names[i], "T_world_scan": format_matrix(poses[i])} for i in sorted(poses)])


def read_poses_csv(path: str | Path) -> dict[str, np.ndarray]:
    """{scan name: T_world_scan (4, 4)} of a poses.csv (align's output, or a scan set's ground truth)."""
    path = Path(path)
    check_readable_file(path, "poses file")  # a missing ground truth is an error, not an empty set
    return {row["scan"]: parse_transform_text(row["T_world_scan"], f"{path}: scan {row['scan']}")
            for row in POSES_CSV.read(path)}


def write_kitti(path: Path, poses: dict[int, np.ndarray]) -> None:
    atomic_write(path, "".join(" ".join(f"{v:.9e}" for v in poses[i][:3].ravel()) + "\n" for i in sorted(poses)))


def write_tum(path: Path, poses: dict[int, np.ndarray], stamps: dict[int, float]) -> None:
    from scipy.spatial.transform import Rotation

    lines = []
    for i in sorted(poses):
        x, y, z, w = Rotation.from_matrix(poses[i][:3, :3]).as_quat()
        t = poses[i][:3, 3]
        lines.append(f"{stamps.get(i, float(i)):.9f} {t[0]:.9g} {t[1]:.9g} {t[2]:.9g} {x:.9g} {y:.9g} {z:.9g} {w:.9g}\n")
    atomic_write(path, "".join(lines))


# --------------------------------------------------------------------------- #
# the merged map
# --------------------------------------------------------------------------- #
def voxel_first(points: np.ndarray, labels: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """One point per occupied voxel (the first one, in order) and its label."""
    if len(points) == 0:
        return points, labels
    keys = np.floor((points - points.min(axis=0)) / voxel).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    first.sort()
    return points[first], labels[first]


def write_map_ply(path: Path, points: np.ndarray, scan_index: np.ndarray) -> None:
    """Binary little-endian PLY: float x, y, z and int scan per vertex."""
    records = np.empty(len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("scan", "<i4")])
    for k, axis in enumerate("xyz"):
        records[axis] = points[:, k]
    records["scan"] = scan_index
    header = ("ply\nformat binary_little_endian 1.0\ncomment written by bufferx align: scan = index of the scan\n"
              f"element vertex {len(points)}\nproperty float x\nproperty float y\nproperty float z\n"
              "property int scan\nend_header\n")
    atomic_write(path, header.encode("ascii") + records.tobytes())


def read_map_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """map.ply -> (points (N, 3) float64, scan index (N,) int)."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    count = int(next(line.split()[2] for line in data[:end].decode("ascii").splitlines()
                     if line.startswith("element vertex")))
    records = np.frombuffer(data[end:], dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("scan", "<i4")],
                            count=count)
    return np.stack([records[a].astype(np.float64) for a in "xyz"], 1), records["scan"].astype(int)


# --------------------------------------------------------------------------- #
# the N-cloud page
# --------------------------------------------------------------------------- #
def _colours(n: int) -> list[list[int]]:
    import colorsys

    return [[int(255 * c) for c in colorsys.hsv_to_rgb((k * 0.618034) % 1.0, 0.75, 0.95)] for k in range(n)]


def viewer_page(clouds: Sequence[tuple[str, np.ndarray]], *, title: str = "bufferx align",
                max_points_per_cloud: int = 50_000, seed: int = 0) -> str:
    """One self-contained HTML page: (name, (N, 3) world points) per scan, a colour and a checkbox each.

    Each cloud is thinned to ``max_points_per_cloud`` (uniform random; the cap is stated on the page)
    and stored as base64 float32 relative to the map's bounding-box centre. Canvas 2D, no WebGL, no
    network. Drag: orbit; shift-drag: pan; wheel: zoom.
    """
    rng = np.random.default_rng(seed)
    non_empty = [p for _, p in clouds if len(p)]
    allp = np.concatenate(non_empty) if non_empty else np.zeros((1, 3))
    centre = (allp.min(0) + allp.max(0)) / 2
    meta, blobs = [], []
    for k, ((name, points), rgb) in enumerate(zip(clouds, _colours(len(clouds)))):
        shown = points if len(points) <= max_points_per_cloud else points[
            np.sort(rng.choice(len(points), max_points_per_cloud, replace=False))]
        blob = base64.b64encode(np.ascontiguousarray(shown - centre, dtype="<f4").tobytes()).decode("ascii")
        blobs.append(f'<script type="application/octet-stream" id="b{k}">{blob}</script>')
        meta.append({"name": name, "rgb": rgb, "blob": f"b{k}", "shown": int(len(shown)), "total": int(len(points))})
    data = json.dumps({"title": title, "cap": max_points_per_cloud, "centre": centre.tolist(), "clouds": meta})
    return (_PAGE.replace("__TITLE__", html.escape(title)).replace("__BLOBS__", "\n".join(blobs))
            .replace("__META__", data.replace("</", "<\\/")))


_PAGE = """<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>__TITLE__</title>
<style>body{margin:0;font:13px sans-serif;background:#111;color:#ddd;overflow:hidden}
#panel{position:absolute;top:8px;left:8px;background:rgba(0,0,0,.6);padding:8px;max-height:90vh;overflow:auto}
canvas{display:block}</style></head><body>
<canvas id="c"></canvas><div id="panel"><b id="title"></b><div id="toggles"></div><div id="note"></div></div>
__BLOBS__
<script id="meta" type="application/json">__META__</script>
<script>
const meta = JSON.parse(document.getElementById("meta").textContent);
function decode(id) {
  const s = atob(document.getElementById(id).textContent.trim()), b = new Uint8Array(s.length);
  for (let i = 0; i < s.length; i++) b[i] = s.charCodeAt(i);
  return new Float32Array(b.buffer);
}
const clouds = meta.clouds.map((c) => ({...c, xyz: decode(c.blob), visible: true}));
let ext = 1e-9;
for (const c of clouds) for (let i = 0; i < c.xyz.length; i++) ext = Math.max(ext, Math.abs(c.xyz[i]));
let yaw = 0.6, pitch = -0.9, zoom = 1, panX = 0, panY = 0;
const cv = document.getElementById("c"), ctx = cv.getContext("2d");
function render() {
  cv.width = innerWidth; cv.height = innerHeight;
  const W = cv.width, H = cv.height, img = ctx.createImageData(W, H), depth = new Float32Array(W * H).fill(Infinity);
  const cy = Math.cos(yaw), sy = Math.sin(yaw), cp = Math.cos(pitch), sp = Math.sin(pitch);
  const s = zoom * 0.45 * Math.min(W, H) / ext;
  for (const c of clouds) {
    if (!c.visible) continue;
    const p = c.xyz;
    for (let i = 0; i < p.length; i += 3) {
      const x1 = cy * p[i] - sy * p[i + 1], y1 = sy * p[i] + cy * p[i + 1], z = p[i + 2];
      const y2 = cp * y1 - sp * z, z2 = sp * y1 + cp * z;
      const u = Math.round(W / 2 + panX + s * x1), v = Math.round(H / 2 + panY - s * z2);
      if (u < 0 || v < 0 || u >= W || v >= H) continue;
      const k = v * W + u;
      if (y2 >= depth[k]) continue;
      depth[k] = y2;
      const shade = 0.55 + 0.45 * Math.max(0, Math.min(1, 0.5 - y2 / (2 * ext)));
      img.data[4 * k] = c.rgb[0] * shade; img.data[4 * k + 1] = c.rgb[1] * shade;
      img.data[4 * k + 2] = c.rgb[2] * shade; img.data[4 * k + 3] = 255;
    }
  }
  ctx.fillStyle = "#111"; ctx.fillRect(0, 0, W, H); ctx.putImageData(img, 0, 0);
}
document.getElementById("title").textContent = meta.title;
const toggles = document.getElementById("toggles");
for (const c of clouds) {
  const label = document.createElement("label"), box = document.createElement("input");
  box.type = "checkbox"; box.checked = true;
  box.onchange = () => { c.visible = box.checked; render(); };
  const sw = document.createElement("span");
  sw.textContent = " \\u25A0 "; sw.style.color = `rgb(${c.rgb.join(",")})`;
  label.append(box, sw, document.createTextNode(`${c.name} (${c.shown.toLocaleString()} of ${c.total.toLocaleString()} points)`));
  toggles.append(label, document.createElement("br"));
}
document.getElementById("note").textContent =
  `world = the reference scan's frame, shifted by (${meta.centre.map((v) => v.toPrecision(6)).join(", ")}); at most ${meta.cap.toLocaleString()} points per scan shown`;
let drag = null;
cv.onmousedown = (e) => { drag = {x: e.clientX, y: e.clientY, pan: e.shiftKey || e.button === 2}; };
onmouseup = () => { drag = null; };
onmousemove = (e) => {
  if (!drag) return;
  const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
  drag.x = e.clientX; drag.y = e.clientY;
  if (drag.pan) { panX += dx; panY += dy; } else { yaw += dx * 0.01; pitch += dy * 0.01; }
  render();
};
cv.oncontextmenu = (e) => e.preventDefault();
cv.onwheel = (e) => { e.preventDefault(); zoom *= Math.exp(-e.deltaY * 0.001); render(); };
onresize = render;
render();
</script></body></html>
"""
