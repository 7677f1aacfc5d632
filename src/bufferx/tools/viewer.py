"""One self-contained HTML page to look at a registration in 3D: no network, no server, no library.

``write_registration_viewer(path, source, target, T_target_source)`` embeds the
clouds as base64 little-endian float32 (each thinned to ``max_points_per_cloud``,
the cap stated on the page) and a canvas-2D point renderer written here (about 220
lines of JavaScript: orthographic camera, z-buffer, depth shading), so the file
opens in any browser offline and renders without WebGL. Mouse: drag to orbit,
shift- or right-drag to pan, wheel to zoom. Checkboxes show the target, the
aligned source and the source as given; the panel folds to one line (its "-" button)
and the clouds are fitted into the part of the window it leaves free. The URL fragment
sets the start state, e.g. ``viewer.html#show=target,source&view=top&panel=closed``.

Each cloud is stored relative to its own bounding-box centre, subtracted in float64
before the cast to float32, so georeferenced clouds (UTM coordinates of 10^6 m)
keep millimetres; the page shows everything in the target frame shifted by the
target's bounding-box centre (stated on the page).

``clouds_html(clouds)`` / ``write_clouds_viewer(path, clouds)``: the same page for N clouds already in one
frame (``bufferx align``'s ``align.html``), one colour and one checkbox each, ``#show=NAME,NAME`` in the URL
fragment. Both kinds of page are one template and one script (``_page``), so there is one HTML writer.
A cloud named by a path is labelled by its file name, or by as many trailing parts of the path as tell it from
the others (``short_labels``); the full name is the label's tooltip.
"""
from __future__ import annotations

import base64
import html
import json
import re
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..errors import PointCloudError
from .viz import CLOUD_COLOURS_RGB, thin_points

DEFAULT_MAX_POINTS_PER_CLOUD = 200_000

_LABELS = {"target": "target", "aligned": "source, aligned (T_target_source)", "source": "source, as given"}


def _cloud_array(points: Any, name: str) -> np.ndarray:
    """(N, >=3) numeric -> (N, 3) float64 finite rows; an empty cloud (0, 3) is allowed (an empty view)."""
    array = np.asarray(points, dtype=np.float64)
    if array.size == 0:
        return np.zeros((0, 3))
    if array.ndim != 2 or array.shape[1] < 3:
        raise PointCloudError(f"{name}: expected an (N, >=3) array of x, y, z rows, got shape {array.shape}")
    array = array[:, :3]
    return array[np.isfinite(array).all(axis=1)]


def _bbox_centre(points: np.ndarray) -> np.ndarray:
    return (points.min(axis=0) + points.max(axis=0)) / 2.0 if len(points) else np.zeros(3)


def _encode(points: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(points, dtype="<f4").tobytes()).decode("ascii")


def viewer_html(
    source: Any,
    target: Any,
    T_target_source: Any,
    *,
    title: str = "",
    max_points_per_cloud: int = DEFAULT_MAX_POINTS_PER_CLOUD,
    seed: int = 0,
) -> str:
    """The page as a string. source (N, 3) in its own frame, target (M, 3), T_target_source (4, 4).

    Each cloud is thinned to ``max_points_per_cloud`` (uniform random, ``seed``). The
    aligned source is computed in the page from the stored source and T_target_source.
    """
    T = np.asarray(T_target_source, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise PointCloudError(f"T_target_source: expected a finite (4, 4) matrix, got shape {T.shape}")
    if max_points_per_cloud < 1:
        raise PointCloudError(f"max_points_per_cloud must be >= 1, got {max_points_per_cloud}")
    source_points = _cloud_array(source, "source")
    target_points = _cloud_array(target, "target")
    rng = np.random.default_rng(seed)
    shown_source = thin_points(source_points, max_points_per_cloud, rng)
    shown_target = thin_points(target_points, max_points_per_cloud, rng)

    # The page works in the target frame shifted by view_offset; each cloud is stored relative to its own
    # bounding-box centre and carries the 3x4 affine map into that shifted frame.
    view_offset = _bbox_centre(target_points if len(target_points) else source_points)
    source_offset = _bbox_centre(source_points)
    target_offset = _bbox_centre(target_points)
    R, t = T[:3, :3], T[:3, 3]

    def affine(rotation: np.ndarray, translation: np.ndarray) -> list[float]:
        return np.hstack([rotation, translation[:, None]]).ravel().tolist()

    clouds = [
        ("target", shown_target - target_offset, affine(np.eye(3), target_offset - view_offset), len(target_points)),
        ("aligned", shown_source - source_offset, affine(R, R @ source_offset + t - view_offset), len(source_points)),
        ("source", shown_source - source_offset, affine(np.eye(3), source_offset - view_offset), len(source_points)),
    ]
    counts = (f"showing {len(shown_target):,} of {len(target_points):,} target and {len(shown_source):,} of "
              f"{len(source_points):,} source points (random subsample, cap {max_points_per_cloud:,} points per cloud)")
    matrix = "\n".join(" ".join(f"{v:.6f}".rjust(11) for v in row) for row in T)
    details = (f"T_target_source (maps source into target):\n{matrix}\n"
               f"view origin (target frame): {', '.join(f'{v:.3f}' for v in view_offset)}")
    meta_clouds = [
        {"role": role, "label": _LABELS[role], "rgb": list(CLOUD_COLOURS_RGB[role]), "affine": matrix_,
         "shown": int(len(points)), "total": int(total), "blob": blob, "visible": role != "source"}
        for (role, points, matrix_, total), blob in zip(clouds, ("target_blob", "source_blob", "source_blob"))
    ]
    # The aligned source reuses the source's stored points with its own affine: the source is embedded once.
    blobs = {"target_blob": _encode(clouds[0][1]), "source_blob": _encode(clouds[2][1])}
    return _page(title or "bufferx registration", meta_clouds, blobs, cap=max_points_per_cloud, counts=counts,
                 details_summary="T_target_source", details=details,
                 extra={"T_target_source": T.tolist(), "view_offset": view_offset.tolist()})


def _page(title: str, meta_clouds: list[dict], blobs: dict[str, str], *, cap: int, counts: str,
          details_summary: str, details: str, extra: dict | None = None) -> str:
    """The one page template: clouds (role, label, rgb, affine into the page frame, shown, total, blob, visible),
    their base64 blobs by id, the counts line and a folded details block (plain text)."""
    data = {"title": title, "cap": int(cap), "counts": counts, "details": details, "clouds": meta_clouds,
            **(extra or {})}
    # "</" inside a <script> would end it early; JSON allows the escaped form.
    meta_json = json.dumps(data).replace("</", "<\\/")
    blob_tags = "\n".join(f'<script type="application/octet-stream" id="{key}">{value}</script>'
                          for key, value in blobs.items())
    return (_PAGE.replace("__TITLE__", html.escape(title))
                 .replace("__SUMMARY__", html.escape(details_summary))
                 .replace("__BLOBS__", blob_tags)
                 .replace("__META__", meta_json)
                 .replace("__SCRIPT__", _SCRIPT))


def distinct_colours(n: int) -> list[list[int]]:
    """n well-separated RGB colours (golden-ratio hues), the same for the same index in every page."""
    import colorsys

    return [[int(255 * c) for c in colorsys.hsv_to_rgb((k * 0.618034) % 1.0, 0.75, 0.95)] for k in range(n)]


def short_labels(names: Sequence[str]) -> list[str]:
    """Each name cut to its shortest run of trailing path parts that no other name ends with: the file name, or
    ``run2/scan.ply`` beside ``run1/scan.ply``; a name without a path, or one no suffix tells apart, as it is."""
    parts = [[p for p in re.split(r"[\\/]", str(name)) if p] for name in names]
    labels = []
    for k, (name, own) in enumerate(zip(names, parts)):
        others = [p for j, p in enumerate(parts) if j != k]
        m = next((m for m in range(1, len(own) + 1) if all(p[-m:] != own[-m:] for p in others)), None)
        labels.append(str(name) if m is None else "/".join(own[-m:]))
    return labels


def clouds_html(
    clouds: Sequence[tuple[str, Any]],
    *,
    title: str = "",
    max_points_per_cloud: int = DEFAULT_MAX_POINTS_PER_CLOUD,
    seed: int = 0,
    frame: str = "the clouds' common frame",
) -> str:
    """The page for N clouds already in one frame: (name, (N, 3) points) each, one colour and one checkbox each.

    Each cloud is thinned to ``max_points_per_cloud`` (uniform random, ``seed``) and stored relative to its
    own bounding-box centre; the page shows the frame shifted by the bounding-box centre of all clouds.
    ``frame`` names that frame on the page. Clouds are labelled by ``short_labels`` of their names (the full name
    is the tooltip); the URL fragment ``#show=LABEL,LABEL`` starts with those shown.
    """
    if max_points_per_cloud < 1:
        raise PointCloudError(f"max_points_per_cloud must be >= 1, got {max_points_per_cloud}")
    arrays = [(str(name), _cloud_array(points, str(name))) for name, points in clouds]
    non_empty = [p for _, p in arrays if len(p)]
    if non_empty:
        view_offset = (np.min([p.min(axis=0) for p in non_empty], axis=0)
                       + np.max([p.max(axis=0) for p in non_empty], axis=0)) / 2.0
    else:
        view_offset = np.zeros(3)
    rng = np.random.default_rng(seed)
    meta_clouds, blobs = [], {}
    labels = short_labels([name for name, _ in arrays])
    for k, ((name, points), label, rgb) in enumerate(zip(arrays, labels, distinct_colours(len(arrays)))):
        shown = thin_points(points, max_points_per_cloud, rng)
        offset = _bbox_centre(points)
        blobs[f"b{k}"] = _encode(shown - offset)
        affine = np.hstack([np.eye(3), (offset - view_offset)[:, None]]).ravel().tolist()
        meta_clouds.append({"role": label, "label": f"{label} ({len(shown):,} of {len(points):,} points)",
                            "name": name, "rgb": rgb, "affine": affine, "shown": int(len(shown)),
                            "total": int(len(points)), "blob": f"b{k}", "visible": True})
    shown_total = sum(c["shown"] for c in meta_clouds)
    counts = (f"{len(arrays)} clouds, showing {shown_total:,} of {sum(c['total'] for c in meta_clouds):,} points "
              f"(random subsample, cap {max_points_per_cloud:,} points per cloud)")
    details = f"frame: {frame}\nview origin (in it): {', '.join(f'{v:.3f}' for v in view_offset)}"
    return _page(title or "bufferx clouds", meta_clouds, blobs, cap=max_points_per_cloud, counts=counts,
                 details_summary="frame", details=details, extra={"view_offset": view_offset.tolist()})


def write_clouds_viewer(
    path: str | Path,
    clouds: Sequence[tuple[str, Any]],
    *,
    title: str = "",
    max_points_per_cloud: int = DEFAULT_MAX_POINTS_PER_CLOUD,
    seed: int = 0,
    frame: str = "the clouds' common frame",
) -> Path:
    """Write the N-cloud page (see ``clouds_html``) atomically to ``path``; returns the path."""
    from ..io import atomic_write

    page = clouds_html(clouds, title=title, max_points_per_cloud=max_points_per_cloud, seed=seed,
                       frame=frame).encode("utf-8")
    path = Path(path)
    atomic_write(path, page)
    return path


def write_registration_viewer(
    path: str | Path,
    source: Any,
    target: Any,
    T_target_source: Any,
    *,
    title: str = "",
    max_points_per_cloud: int = DEFAULT_MAX_POINTS_PER_CLOUD,
    seed: int = 0,
) -> Path:
    """Write the interactive 3D page (see ``viewer_html``) atomically to ``path``; returns the path.

    source (N, 3) in its own frame, target (M, 3), T_target_source (4, 4) maps source into target.
    """
    from ..io import atomic_write  # the package's one atomic writer (temp file in the folder, os.replace)

    page = viewer_html(source, target, T_target_source, title=title,
                       max_points_per_cloud=max_points_per_cloud, seed=seed).encode("utf-8")
    path = Path(path)
    atomic_write(path, page)
    return path


_PAGE = """<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>__TITLE__</title>
<style>
  html, body { margin: 0; height: 100%; overflow: hidden; background: #111; color: #ccc;
               font: 12px/1.35 system-ui, sans-serif; }
  canvas { position: absolute; inset: 0; display: block; cursor: grab; }
  #panel { position: absolute; top: 6px; left: 6px; width: 290px; max-height: calc(100% - 12px); overflow: auto;
           padding: 6px 8px; box-sizing: border-box; background: rgba(0, 0, 0, 0.55); border-radius: 4px; }
  #panel.collapsed { width: auto; max-width: 290px; }
  #panel.collapsed #body { display: none; }
  #head { display: flex; align-items: flex-start; gap: 6px; }
  #panel h1 { flex: 1; font-size: 12px; margin: 0; color: #eee; font-weight: 600; white-space: pre-line; }
  #panel.collapsed h1 { white-space: nowrap; overflow: hidden; text-overflow: ellipsis; max-width: 240px; }
  #collapse { padding: 0 5px; line-height: 16px; }
  #body > div { margin-top: 4px; }
  .swatch { display: inline-block; width: 10px; height: 10px; margin: 0 4px 0 2px; }
  .muted { color: #999; font-size: 11px; }
  summary { cursor: pointer; color: #999; font-size: 11px; }
  pre { margin: 2px 0 0; font-size: 10px; color: #bbb; }
  button { font-size: 11px; }
</style>
</head>
<body>
<canvas id="view"></canvas>
<div id="panel">
  <div id="head"><h1 id="title"></h1><button id="collapse" title="hide or show this panel">&minus;</button></div>
  <div id="body">
    <div id="toggles"></div>
    <div>
      <button data-view="3d">3D</button> <button data-view="top">top</button>
      <button data-view="side">side</button> <button id="fit">fit</button>
      size <input id="size" type="range" min="1" max="5" value="2" style="width: 60px">
    </div>
    <div class="muted">drag: orbit &middot; shift- or right-drag: pan &middot; wheel: zoom</div>
    <div class="muted" id="counts"></div>
    <details><summary>__SUMMARY__</summary><pre id="matrix"></pre></details>
  </div>
</div>
__BLOBS__
<script type="application/json" id="meta">__META__</script>
<script>
__SCRIPT__
</script>
</body>
</html>
"""

_SCRIPT = r"""
"use strict";
const meta = JSON.parse(document.getElementById("meta").textContent);

function decodeFloat32(id) {
  const text = document.getElementById(id).textContent.trim();
  const bytes = atob(text);
  const raw = new Uint8Array(bytes.length);
  for (let i = 0; i < bytes.length; i++) raw[i] = bytes.charCodeAt(i);
  return new Float32Array(raw.buffer);
}

// Each cloud: its points mapped into the page frame (target frame minus view_offset) once, at load.
const decoded = {};
const clouds = meta.clouds.map((c) => {
  if (!(c.blob in decoded)) decoded[c.blob] = decodeFloat32(c.blob);
  const p = decoded[c.blob], a = c.affine, n = p.length / 3;
  const xyz = new Float32Array(p.length);
  for (let i = 0; i < n; i++) {
    const x = p[3 * i], y = p[3 * i + 1], z = p[3 * i + 2];
    xyz[3 * i] = a[0] * x + a[1] * y + a[2] * z + a[3];
    xyz[3 * i + 1] = a[4] * x + a[5] * y + a[6] * z + a[7];
    xyz[3 * i + 2] = a[8] * x + a[9] * y + a[10] * z + a[11];
  }
  // 32 shades from dark (far) to full colour (near), packed as little-endian RGBA words for ImageData.
  const shades = new Uint32Array(32);
  for (let s = 0; s < 32; s++) {
    const f = 0.55 + 0.45 * s / 31;
    const [r, g, b] = c.rgb.map((v) => Math.round(v * f));
    shades[s] = (255 << 24 | b << 16 | g << 8 | r) >>> 0;
  }
  return { ...c, xyz, n, shades, visible: c.visible !== false };
});

// Start state from the URL fragment, e.g. #show=target,source&view=top&panel=closed
const fragment = new URLSearchParams(location.hash.slice(1));
if (fragment.has("show")) {
  const wanted = fragment.get("show").split(",");
  clouds.forEach((c) => { c.visible = wanted.includes(c.role); });
}

const canvas = document.getElementById("view");
const ctx = canvas.getContext("2d");
const background = (255 << 24 | 17 << 16 | 17 << 8 | 17) >>> 0;
const camera = { yaw: -Math.PI / 3, pitch: Math.PI / 5, cx: 0, cy: 0, cz: 0, scale: 1, ox: 0, oy: 0 };
const panel = document.getElementById("panel");
let pointSize = 2, image = null, pixels = null, depth = null;

function fit() {
  let lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
  for (const c of clouds) {
    if (!c.visible) continue;
    for (let i = 0; i < c.xyz.length; i++) {
      const k = i % 3, v = c.xyz[i];
      if (v < lo[k]) lo[k] = v;
      if (v > hi[k]) hi[k] = v;
    }
  }
  if (!(lo[0] <= hi[0])) { lo = [-1, -1, -1]; hi = [1, 1, 1]; }
  [camera.cx, camera.cy, camera.cz] = [0, 1, 2].map((k) => (lo[k] + hi[k]) / 2);
  const radius = Math.max(1e-9, 0.5 * Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]));
  camera.radius = radius;
  const free = freeArea();
  camera.ox = free.x + free.w / 2;
  camera.oy = free.y + free.h / 2;
  camera.scale = 0.48 * Math.min(free.w, free.h) / radius;
}

function freeArea() {
  // The part of the window the panel leaves free: right of it or below it, whichever holds the larger
  // picture; the whole window when the panel leaves too little.
  const W = canvas.width, H = canvas.height, r = panel.getBoundingClientRect();
  const right = { x: r.right, y: 0, w: W - r.right, h: H };
  const below = { x: 0, y: r.bottom, w: W, h: H - r.bottom };
  const score = (a) => Math.min(a.w, a.h) * 1e6 + a.w * a.h;  // the larger fitted scale, then the larger area
  const best = score(right) >= score(below) ? right : below;
  return Math.min(best.w, best.h) < 0.35 * Math.min(W, H) ? { x: 0, y: 0, w: W, h: H } : best;
}

function setView(name) {
  if (name === "top") { camera.yaw = -Math.PI / 2; camera.pitch = Math.PI / 2 - 1e-4; }
  else if (name === "side") { camera.yaw = -Math.PI / 2; camera.pitch = 0; }
  else { camera.yaw = -Math.PI / 3; camera.pitch = Math.PI / 5; }
}

function basis() {
  // eye direction d (centre -> eye); right and up span the screen; z is up in the world.
  const cp = Math.cos(camera.pitch), sp = Math.sin(camera.pitch);
  const cyw = Math.cos(camera.yaw), syw = Math.sin(camera.yaw);
  const d = [cp * cyw, cp * syw, sp];
  const right = [-syw, cyw, 0];
  const up = [-sp * cyw, -sp * syw, cp];
  return { d, right, up };
}

function resize() {
  canvas.width = Math.max(1, window.innerWidth);
  canvas.height = Math.max(1, window.innerHeight);
  image = ctx.createImageData(canvas.width, canvas.height);
  pixels = new Uint32Array(image.data.buffer);
  depth = new Float32Array(canvas.width * canvas.height);
}

function render(fast) {
  const W = canvas.width, H = canvas.height;
  pixels.fill(background);
  depth.fill(-Infinity);
  const { d, right, up } = basis();
  const visible = clouds.filter((c) => c.visible);
  const total = visible.reduce((sum, c) => sum + c.n, 0);
  // While dragging draw about 150k points so orbiting stays smooth; the full set on release.
  const stride = fast ? Math.max(1, Math.ceil(total / 150000)) : 1;
  const size = pointSize, half = size >> 1, radius = camera.radius || 1;
  for (const c of visible) {
    const xyz = c.xyz, shades = c.shades;
    for (let i = 0; i < c.n; i += stride) {
      const x = xyz[3 * i] - camera.cx, y = xyz[3 * i + 1] - camera.cy, z = xyz[3 * i + 2] - camera.cz;
      const u = Math.round(camera.ox + camera.scale * (right[0] * x + right[1] * y + right[2] * z)) - half;
      const v = Math.round(camera.oy - camera.scale * (up[0] * x + up[1] * y + up[2] * z)) - half;
      if (u < -size || v < -size || u >= W || v >= H) continue;
      const near = d[0] * x + d[1] * y + d[2] * z;
      const s = Math.max(0, Math.min(31, Math.round(15.5 + 15.5 * near / radius)));
      const colour = shades[s];
      for (let dv = 0; dv < size; dv++) {
        const row = v + dv;
        if (row < 0 || row >= H) continue;
        for (let du = 0; du < size; du++) {
          const col = u + du;
          if (col < 0 || col >= W) continue;
          const k = row * W + col;
          if (near > depth[k]) { depth[k] = near; pixels[k] = colour; }
        }
      }
    }
  }
  ctx.putImageData(image, 0, 0);
}

let pending = false, dragging = false;
function requestRender() {
  if (pending) return;
  pending = true;
  requestAnimationFrame(() => { pending = false; render(dragging); });
}

// panel: title, toggles, counts, the matrix
document.getElementById("title").textContent = meta.title || "bufferx registration";
const toggles = document.getElementById("toggles");
for (const c of clouds) {
  const label = document.createElement("label");
  const box = document.createElement("input");
  box.type = "checkbox";
  box.checked = c.visible;
  box.dataset.role = c.role;
  box.addEventListener("change", () => { c.visible = box.checked; requestRender(); });
  const swatch = document.createElement("span");
  swatch.className = "swatch";
  swatch.style.background = "rgb(" + c.rgb.join(",") + ")";
  label.append(box, swatch, c.label);
  if (c.name) label.title = c.name;  // the full name (a path) behind a short label
  toggles.append(label, document.createElement("br"));
}
document.getElementById("counts").textContent = meta.counts;
document.getElementById("matrix").textContent = meta.details;

document.querySelectorAll("button[data-view]").forEach((b) =>
  b.addEventListener("click", () => { setView(b.dataset.view); requestRender(); }));
document.getElementById("fit").addEventListener("click", () => { fit(); requestRender(); });
const collapse = document.getElementById("collapse");
function setCollapsed(collapsed) {
  panel.classList.toggle("collapsed", collapsed);
  collapse.innerHTML = collapsed ? "+" : "&minus;";
}
collapse.addEventListener("click", () => {
  setCollapsed(!panel.classList.contains("collapsed")); fit(); requestRender();
});
if (fragment.get("panel") === "closed") setCollapsed(true);
document.getElementById("size").addEventListener("input", (e) => { pointSize = +e.target.value; requestRender(); });

// mouse: orbit, pan, zoom
let last = null, panning = false;
canvas.addEventListener("contextmenu", (e) => e.preventDefault());
canvas.addEventListener("mousedown", (e) => {
  dragging = true; panning = e.shiftKey || e.button === 2; last = [e.clientX, e.clientY];
  canvas.style.cursor = "grabbing";
});
window.addEventListener("mouseup", () => {
  if (!dragging) return;
  dragging = false; canvas.style.cursor = "grab"; requestRender();
});
window.addEventListener("mousemove", (e) => {
  if (!dragging) return;
  const dx = e.clientX - last[0], dy = e.clientY - last[1];
  last = [e.clientX, e.clientY];
  if (panning) {
    const { right, up } = basis();
    const k = 1 / camera.scale;
    camera.cx -= k * (dx * right[0] - dy * up[0]);
    camera.cy -= k * (dx * right[1] - dy * up[1]);
    camera.cz -= k * (dx * right[2] - dy * up[2]);
  } else {
    camera.yaw -= dx * 0.01;
    camera.pitch = Math.max(-Math.PI / 2 + 1e-4, Math.min(Math.PI / 2 - 1e-4, camera.pitch + dy * 0.01));
  }
  requestRender();
});
canvas.addEventListener("wheel", (e) => {
  e.preventDefault();
  camera.scale *= Math.exp(-e.deltaY * 0.0015);
  requestRender();
}, { passive: false });
window.addEventListener("resize", () => { resize(); fit(); requestRender(); });

resize();
fit();
setView(fragment.get("view") || "3d");
render(false);  // synchronously, so a headless screenshot taken at load shows the clouds
"""
