"""The self-contained HTML viewer: its embedded data, and what headless Chromium draws from it.

The browser tests use a precomputed transform (the demo pair's ground truth), never a registration.
"""
from __future__ import annotations

import base64
import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from bufferx.tools.demo import demo_pair
from bufferx.errors import PointCloudError
from bufferx.geometry import make_transform, rotation_z, transform_points
from bufferx.tools.viewer import DEFAULT_MAX_POINTS_PER_CLOUD, viewer_html, write_registration_viewer
from bufferx.tools.viz import CLOUD_COLOURS_RGB

WINDOW = (900, 650)
# A cloud "was drawn" above DRAWN_PIXELS pixels of its colour; the legend swatches (10 x 10) stay below BLANK_PIXELS.
DRAWN_PIXELS = 2000
BLANK_PIXELS = 300


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome", "chrome"):
        found = shutil.which(name)
        if found:
            return found
    return None


needs_chromium = pytest.mark.skipif(_chromium() is None, reason="no chromium binary on PATH (apt-get install chromium)")


def _embedded(page: str) -> tuple[dict, dict[str, np.ndarray]]:
    """-> (meta JSON, blob id -> (K, 3) float32 points) parsed back out of a viewer page."""
    meta = json.loads(re.search(r'<script type="application/json" id="meta">(.*?)</script>', page, re.S).group(1))
    blobs = {key: np.frombuffer(base64.b64decode(value), dtype="<f4").reshape(-1, 3)
             for key, value in re.findall(r'<script type="application/octet-stream" id="(\w+)">(.*?)</script>', page, re.S)}
    return meta, blobs


def _page_points(meta: dict, blobs: dict[str, np.ndarray], role: str) -> np.ndarray:
    """A cloud as the page places it, back in the target frame: affine(stored points) + view_offset."""
    cloud = next(c for c in meta["clouds"] if c["role"] == role)
    affine = np.array(cloud["affine"]).reshape(3, 4)
    return blobs[cloud["blob"]].astype(np.float64) @ affine[:, :3].T + affine[:, 3] + meta["view_offset"]


def _screenshot(tmp_path: Path, page: Path, fragment: str = "") -> np.ndarray:
    """Render ``page`` in headless Chromium -> (H, W, 3) uint8 RGB."""
    import matplotlib.image

    png = tmp_path / f"shot{len(list(tmp_path.glob('shot*.png')))}.png"
    url = page.resolve().as_uri() + (f"#{fragment}" if fragment else "")
    # --no-sandbox: containers run as root; canvas 2D needs no GPU, so --disable-gpu is safe.
    command = [_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
               "--disable-dev-shm-usage", f"--window-size={WINDOW[0]},{WINDOW[1]}", f"--screenshot={png}", url]
    proc = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert png.exists(), f"chromium wrote no screenshot (exit {proc.returncode}): {proc.stderr[-2000:]}"
    rgb = matplotlib.image.imread(png)[..., :3]
    return np.round(rgb * 255).astype(np.uint8)


def _role_masks(rgb: np.ndarray) -> dict[str, np.ndarray]:
    """(H, W) bool per cloud: pixels whose chromaticity (colour regardless of the depth shading) is its colour."""
    pixels = rgb.astype(np.float64)
    brightness = pixels.sum(axis=2)
    chroma = pixels / np.maximum(brightness, 1.0)[..., None]
    masks = {}
    for role, colour in CLOUD_COLOURS_RGB.items():
        reference = np.array(colour, dtype=np.float64) / sum(colour)
        close = np.abs(chroma - reference).max(axis=2) < 0.03
        masks[role] = close & (brightness > 120)  # darker pixels are the background and text
    return masks


def _pixels_per_role(rgb: np.ndarray) -> dict[str, int]:
    return {role: int(mask.sum()) for role, mask in _role_masks(rgb).items()}


@pytest.fixture(scope="module")
def demo_page(tmp_path_factory) -> Path:
    source, target, T_target_source, _ = demo_pair()
    return write_registration_viewer(tmp_path_factory.mktemp("viewer") / "demo.html", source, target,
                                     T_target_source, title="demo pair, ground-truth transform")


# ---------------------------------------------------------------------------
# the page itself (no browser)
# ---------------------------------------------------------------------------
def test_page_is_self_contained(demo_page):
    page = demo_page.read_text(encoding="utf-8")
    assert "://" not in page, "the page must not reference anything over the network"
    assert not re.search(r"<script[^>]*\ssrc=|<link\b|<img\b|@import", page)
    meta, blobs = _embedded(page)
    assert meta["cap"] == DEFAULT_MAX_POINTS_PER_CLOUD and "cap" in page and "points per cloud" in page
    assert set(blobs) == {"target_blob", "source_blob"}  # the aligned source reuses the source's points


def test_embedded_points_place_the_clouds_in_the_target_frame():
    rng = np.random.default_rng(1)
    source = rng.uniform(-5, 5, (500, 3))
    target = rng.uniform(-5, 5, (400, 3))
    T_target_source = make_transform(rotation_z(0.7), [1.0, -2.0, 0.5])
    meta, blobs = _embedded(viewer_html(source, target, T_target_source))
    np.testing.assert_allclose(_page_points(meta, blobs, "target"), target, atol=1e-5)
    np.testing.assert_allclose(_page_points(meta, blobs, "aligned"), transform_points(T_target_source, source), atol=1e-5)
    np.testing.assert_allclose(_page_points(meta, blobs, "source"), source, atol=1e-5)


def test_georeferenced_coordinates_keep_millimetres():
    # UTM-like coordinates: float32 alone would round them to 0.5 m.
    rng = np.random.default_rng(2)
    utm = np.array([500_000.0, 5_000_000.0, 300.0])
    target = utm + rng.uniform(-50, 50, (1000, 3))
    meta, blobs = _embedded(viewer_html(target, target, np.eye(4)))
    assert np.abs(_page_points(meta, blobs, "target") - target).max() < 1e-3
    assert np.abs(_page_points(meta, blobs, "aligned") - target).max() < 1e-3


def test_clouds_are_thinned_to_the_cap_and_the_page_says_so():
    rng = np.random.default_rng(3)
    source, target = rng.normal(size=(5000, 3)), rng.normal(size=(300, 3))
    meta, blobs = _embedded(viewer_html(source, target, np.eye(4), max_points_per_cloud=1000))
    counts = {c["role"]: (c["shown"], c["total"]) for c in meta["clouds"]}
    assert counts == {"target": (300, 300), "aligned": (1000, 5000), "source": (1000, 5000)}
    assert len(blobs["source_blob"]) == 1000 and len(blobs["target_blob"]) == 300
    assert meta["cap"] == 1000


def test_title_cannot_break_out_of_the_page():
    page = viewer_html(np.eye(3) + 1, np.eye(3), np.eye(4), title="a </script><b>bold</b> & more")
    assert "<b>bold</b>" not in page
    assert "a &lt;/script&gt;&lt;b&gt;bold&lt;/b&gt; &amp; more" in page  # the <title>
    assert json.loads(re.search(r'id="meta">(.*?)</script>', page, re.S).group(1))["title"].startswith("a </script>")


def test_bad_transform_and_cloud_shape_are_refused(tmp_path):
    with pytest.raises(PointCloudError, match="T_target_source"):
        viewer_html(np.ones((10, 3)), np.ones((10, 3)), np.eye(3))
    with pytest.raises(PointCloudError, match="source"):
        viewer_html(np.ones((10, 2)), np.ones((10, 3)), np.eye(4))
    with pytest.raises(PointCloudError):
        write_registration_viewer(tmp_path / "bad.html", np.ones((10, 3)), np.ones((10, 3)), np.full((4, 4), np.nan))
    assert list(tmp_path.iterdir()) == []  # nothing half-written


def test_the_panel_folds_and_the_fit_leaves_it_free(demo_page):
    page = demo_page.read_text(encoding="utf-8")
    assert 'id="collapse"' in page and "panel=closed" in page
    assert "<details><summary>T_target_source</summary>" in page  # the matrix folded away by default
    assert "freeArea()" in page  # fit() centres the clouds in the part of the window the panel leaves free


def test_writing_is_atomic_and_replaces_an_old_page(tmp_path):
    path = tmp_path / "view.html"
    path.write_text("old")
    write_registration_viewer(path, np.random.default_rng(0).normal(size=(50, 3)), np.zeros((0, 3)), np.eye(4))
    assert path.read_text(encoding="utf-8").startswith("<!DOCTYPE html>")
    assert [p.name for p in tmp_path.iterdir()] == ["view.html"]  # no temporary file left behind


# ---------------------------------------------------------------------------
# headless Chromium
# ---------------------------------------------------------------------------
@needs_chromium
def test_chromium_draws_target_and_aligned_source(tmp_path, demo_page):
    counts = _pixels_per_role(_screenshot(tmp_path, demo_page))
    assert counts["target"] > DRAWN_PIXELS and counts["aligned"] > DRAWN_PIXELS, counts
    assert counts["source"] < BLANK_PIXELS, counts  # the unaligned source starts hidden


@needs_chromium
def test_chromium_fragment_toggles_the_clouds(tmp_path, demo_page):
    counts = _pixels_per_role(_screenshot(tmp_path, demo_page, fragment="show=source&view=top"))
    assert counts["source"] > DRAWN_PIXELS, counts
    assert counts["target"] < BLANK_PIXELS and counts["aligned"] < BLANK_PIXELS, counts


@needs_chromium
def test_chromium_clouds_are_not_under_the_panel(tmp_path, demo_page):
    cloud = {}
    for fragment in ("", "panel=closed"):
        masks = _role_masks(_screenshot(tmp_path, demo_page, fragment=fragment))
        cloud[fragment] = masks["target"] | masks["aligned"]
    # open, the panel is 290 px wide at the left: the clouds are fitted right of it
    assert cloud[""].sum() > DRAWN_PIXELS and cloud[""][:, :300].sum() < 0.01 * cloud[""].sum()
    # folded to one line at the top left: nothing under it
    assert cloud["panel=closed"].sum() > DRAWN_PIXELS and cloud["panel=closed"][:40, :300].sum() == 0


@needs_chromium
def test_chromium_page_without_points_is_blank(tmp_path):
    page = write_registration_viewer(tmp_path / "empty.html", np.zeros((0, 3)), np.zeros((0, 3)), np.eye(4))
    counts = _pixels_per_role(_screenshot(tmp_path, page))
    assert max(counts.values()) < BLANK_PIXELS, counts


# ---------------------------------------------------------------------------
# N clouds in one frame (bufferx align's align.html): the same page and script
# ---------------------------------------------------------------------------
def _three_clouds():
    rng = np.random.default_rng(5)
    utm = np.array([500_000.0, 5_000_000.0, 300.0])  # georeferenced: millimetres must survive
    return [(f"scan_{k}", utm + np.array([4.0 * k, 0.0, 0.0]) + rng.uniform(-1, 1, (3000, 3))) for k in range(3)]


def _cloud_points(meta: dict, blobs: dict[str, np.ndarray], role: str) -> np.ndarray:
    cloud = next(c for c in meta["clouds"] if c["role"] == role)
    affine = np.array(cloud["affine"]).reshape(3, 4)
    return blobs[cloud["blob"]].astype(np.float64) @ affine[:, :3].T + affine[:, 3] + meta["view_offset"]


def test_n_cloud_page_places_every_cloud_and_is_the_same_page():
    from bufferx.tools.viewer import clouds_html, distinct_colours

    clouds = _three_clouds()
    page = clouds_html(clouds, title="three </script> scans", max_points_per_cloud=5000)
    meta, blobs = _embedded(page)
    assert "://" not in page and not re.search(r"<script[^>]*\ssrc=|<link\b|<img\b|@import", page)
    assert [c["role"] for c in meta["clouds"]] == ["scan_0", "scan_1", "scan_2"] and len(blobs) == 3
    for name, points in clouds:
        assert np.abs(_cloud_points(meta, blobs, name) - points).max() < 1e-3
    assert [c["rgb"] for c in meta["clouds"]] == distinct_colours(3)
    assert len({tuple(c) for c in distinct_colours(12)}) == 12
    assert "<b>" not in page and "three &lt;/script&gt; scans" in page
    assert "freeArea()" in page and 'id="collapse"' in page  # the registration viewer's script and panel
    thinned, _ = _embedded(clouds_html(clouds, max_points_per_cloud=1000))
    assert [(c["shown"], c["total"]) for c in thinned["clouds"]] == [(1000, 3000)] * 3 and thinned["cap"] == 1000


def test_n_cloud_page_labels_paths_by_their_shortest_distinct_suffix():
    from bufferx.tools.viewer import clouds_html, short_labels

    names = ["/data/run1/scan_0.ply", "/data/run2/scan_0.ply", "/data/run1/scan_1.ply"]
    assert short_labels(names) == ["run1/scan_0.ply", "run2/scan_0.ply", "scan_1.ply"]
    assert short_labels(["scan_000", "scan_001"]) == ["scan_000", "scan_001"]  # no path: as given
    assert short_labels(["c.ply", "/x/c.ply", r"C:\\d\\e.pcd"]) == ["c.ply", "x/c.ply", "e.pcd"]
    rng = np.random.default_rng(0)
    meta, _ = _embedded(clouds_html([(name, rng.uniform(-1, 1, (50, 3))) for name in names]))
    assert [c["role"] for c in meta["clouds"]] == short_labels(names)  # also the names #show= takes
    assert [c["label"].split(" (")[0] for c in meta["clouds"]] == short_labels(names)
    assert [c["name"] for c in meta["clouds"]] == names  # the tooltip


def _colour_pixels(rgb: np.ndarray, colour) -> int:
    pixels = rgb.astype(np.float64)
    brightness = pixels.sum(axis=2)
    chroma = pixels / np.maximum(brightness, 1.0)[..., None]
    reference = np.array(colour, dtype=np.float64) / sum(colour)
    return int(((np.abs(chroma - reference).max(axis=2) < 0.03) & (brightness > 120)).sum())


@needs_chromium
def test_chromium_draws_n_clouds_and_the_fragment_picks_them(tmp_path):
    from bufferx.tools.viewer import distinct_colours, write_clouds_viewer

    page = write_clouds_viewer(tmp_path / "n.html", _three_clouds(), title="three scans")
    colours = distinct_colours(3)
    every = [_colour_pixels(_screenshot(tmp_path, page), c) for c in colours]
    assert min(every) > DRAWN_PIXELS, every
    one = [_colour_pixels(_screenshot(tmp_path, page, fragment="show=scan_1&view=top"), c) for c in colours]
    assert one[1] > DRAWN_PIXELS and one[0] < BLANK_PIXELS and one[2] < BLANK_PIXELS, one
