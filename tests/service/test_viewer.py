"""The viewer page in a real headless Chromium (WebGL2 on SwiftShader), driven through the DevTools protocol
against a real server: it follows a mapping run live, draws the map and the trajectory, and its camera moves."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image

from scarf_service.client import ScarfClient
from scarf_service.datasets.loader import load_dataset
from tests.service.cdp import CHROMIUM, Page, browser_page

pytestmark = [pytest.mark.slow,  # a headless browser renders the map
              pytest.mark.skipif(CHROMIUM is None,
                                 reason="chromium is not installed (scripts/setup --dev installs it)")]

SIDEBAR_PX = 280  # the viewer's side panel; the canvas is to its right
BACKGROUND = np.array([17, 17, 17])  # #111
TRAJECTORY_RGB = np.array([255, 89, 217])  # viewer.js TRAJECTORY_COLOR
DONE_RGB = np.array([64, 217, 128])  # viewer.js STATE_COLORS.done: a frustum of a done submap
CONFIG = {"keyframe_selection": "all", "batch_size": 4, "processing_resolution": 252}
FRAMES = 16
WAIT_S = 120.0  # generous bounds on the two shared cores; the assertions are about what arrives, not when


def viewer_state(page: Page) -> dict[str, Any]:
    state: dict[str, Any] = page.evaluate("window.scarfViewer.state()")
    return state


def wait_state(page: Page, condition: str, what: str, timeout: float = WAIT_S) -> dict[str, Any]:
    """The viewer's state once ``condition`` (a JavaScript expression over ``s``, the state) holds."""
    state: dict[str, Any] = page.wait_for(f"(s => ({condition}) && s)(window.scarfViewer.state())", timeout, what)
    return state


def choose_colour(page: Page, mode: str) -> None:
    """Pick a colour mode in the page's select, as a person would (a change event)."""
    page.evaluate(f"{{ const c = document.getElementById('color'); c.value = '{mode}'; "
                  "c.dispatchEvent(new Event('change')); }")


def drawn(img: np.ndarray) -> np.ndarray:
    """Canvas pixels (H, W) bool that are not the background."""
    return np.abs(img[:, SIDEBAR_PX + 10:].astype(int) - BACKGROUND).sum(axis=2) > 30


def near(img: np.ndarray, rgb: np.ndarray, tol: int = 40) -> int:
    """How many canvas pixels are within ``tol`` (sum of channel differences) of ``rgb``."""
    return int((np.abs(img[:, SIDEBAR_PX + 10:].astype(int) - rgb).sum(axis=2) <= tol).sum())


def test_viewer_follows_a_mapping_run(live_server, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    ds = load_dataset(f"synthetic:room?frames={FRAMES}&seed=2")
    c = ScarfClient(live_server.url)
    map_id = c.create_map("viewer", CONFIG)["map_id"]
    with browser_page(tmp_path / "profile") as page:
        page.navigate(f"{live_server.url}/viewer?map={map_id}")
        wait_state(page, "s.mapId && s.stream === 'live'", "the event stream to open")

        # the first half of the run: the page shows the first submaps as they are done
        for i in range(8):
            c.upload(map_id, ds.frame(i))
        first = wait_state(page, "s.points > 0 && s.shownVersion >= 1", "the first submap's points")
        # more keyframes, the run not finished (no flush): a newer map version and a new submap arrive live
        for i in range(8, 12):
            c.upload(map_id, ds.frame(i))
        during = wait_state(page, f"s.shownVersion > {first['shownVersion']} && Object.keys(s.submaps).length >= 3",
                            "a newer map version while keyframes are still coming")
        assert during["counters"]["eventTypes"].get("submap", 0) >= 2  # told by the stream, not found by polling
        assert during["counters"]["eventTypes"].get("keyframe", 0) >= 4
        for i in range(12, FRAMES):
            c.upload(map_id, ds.frame(i))
        c.flush(map_id)
        final = c.wait_idle(map_id, timeout=WAIT_S)
        n_with_points = sum(1 for s in c.submaps(map_id) if s["point_count"] > 0)
        c.close()
        done = wait_state(page, f"s.shownVersion >= {final['map_version']} && s.trajectoryPoses === {FRAMES} && "
                                "Object.values(s.submaps).length > 0 && "
                                "Object.values(s.submaps).every(x => x === 'done')",
                          "the finished map")

        # the map list has refreshed too (it was drawn when the map had no submap)
        counts = f"{final['submaps']['done']}/{final['submaps']['total']} submaps"
        page.wait_for(f"document.getElementById('maps').textContent.includes('{counts}')", 30, "the map list")

        # an unchanged map is not downloaded again: the conditional GET is answered 304
        downloads = done["counters"]["plyDownloads"]
        page.evaluate("window.scarfViewer.revalidate()")
        after = viewer_state(page)
        assert after["counters"]["plyNotModified"] >= 1
        assert after["counters"]["plyDownloads"] == downloads

        # (a) the canvas shows the map
        page.evaluate("window.scarfViewer.render()")
        img = page.screenshot()
        Image.fromarray(img).save(tmp_path / "viewer.png")
        shutil.copy(tmp_path / "viewer.png", Path("/tmp/scarf-viewer-last.png"))  # for a person to look at
        assert drawn(img).mean() > 0.02, f"only {drawn(img).mean():.3%} of the canvas is drawn"
        shown = viewer_state(page)
        assert shown["lastFrame"]["pointsDrawn"] == shown["points"] > 1000
        side = img[:, :SIDEBAR_PX]
        assert (np.abs(side.astype(int) - side[-5, 5]).sum(axis=2) > 120).mean() > 0.01  # the panel has text

        # (b) the trajectory (one session: a segment between consecutive keyframes) and one frustum per keyframe
        assert after["trajectoryVertices"] == 2 * (FRAMES - 1)
        assert after["frusta"] == FRAMES
        page.evaluate("document.getElementById('showPoints').click(); window.scarfViewer.render()")
        lines_only = page.screenshot()
        assert viewer_state(page)["lastFrame"]["lineVertices"] > 2 * (FRAMES - 1)
        assert near(lines_only, TRAJECTORY_RGB) > 50, "no trajectory pixels"
        assert near(lines_only, DONE_RGB) > 50, "no frustum pixels in the colour of done submaps"
        assert drawn(lines_only).mean() < drawn(img).mean()  # the points are hidden, the lines remain
        page.evaluate("document.getElementById('showPoints').click()")

        # colour by height: the same points in other colours
        choose_colour(page, "height")
        page.evaluate("window.scarfViewer.render()")
        height_img = page.screenshot()
        assert drawn(height_img).mean() > 0.02
        assert np.abs(height_img.astype(int) - img.astype(int)).sum(axis=2).mean() > 1

        # colour by submap: each done submap's points in its own buffer (one draw call each)
        choose_colour(page, "submap")
        by_submap = wait_state(page, f"s.submapBuffers === {n_with_points}", "every submap's points")
        page.evaluate("window.scarfViewer.render()")
        assert viewer_state(page)["lastFrame"]["pointsDrawn"] > 0
        assert by_submap["colorMode"] == "submap"
        submap_img = page.screenshot()
        assert drawn(submap_img).mean() > 0.02
        assert np.abs(submap_img.astype(int) - img.astype(int)).sum(axis=2).mean() > 1  # other colours

        # (e) nothing went wrong on the page
        assert page.errors == []
        assert viewer_state(page)["errors"] == []


# A deterministic cloud made in the page: a side x side grid on a wavy plane, coloured by position, as a binary
# PLY given to the page as a dropped file would be.
GRID_PLY_JS = """((side) => {
  const n = side * side;
  const head = new TextEncoder().encode(`ply\\nformat binary_little_endian 1.0\\nelement vertex ${n}\\n` +
    "property float x\\nproperty float y\\nproperty float z\\nproperty uchar red\\nproperty uchar green\\n" +
    "property uchar blue\\nproperty float confidence\\nend_header\\n");
  const buf = new ArrayBuffer(head.length + 19 * n);
  new Uint8Array(buf).set(head);
  const dv = new DataView(buf, head.length);
  for (let i = 0; i < n; i++) {
    const u = (i % side) / side, v = Math.floor(i / side) / side, o = 19 * i;
    dv.setFloat32(o, 2 * u - 1, true); dv.setFloat32(o + 4, 0.3 * Math.sin(6 * u), true);
    dv.setFloat32(o + 8, 2 * v - 1, true);
    dv.setUint8(o + 12, 60 + 190 * u); dv.setUint8(o + 13, 60 + 190 * v); dv.setUint8(o + 14, 200);
    dv.setFloat32(o + 15, u, true);
  }
  return window.scarfViewer.showPly(buf);
})"""


def centroid_x(img: np.ndarray) -> float:
    mask = drawn(img)
    return float(np.nonzero(mask)[1].mean())


def test_viewer_camera_pans_orbits_and_zooms(live_server, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    with browser_page(tmp_path / "profile") as page:
        page.navigate(f"{live_server.url}/viewer")
        page.wait_for("window.scarfViewer && window.scarfViewer.state().counters.mapListLoads >= 1", 30,
                      "the viewer to start")
        assert page.evaluate(f"{GRID_PLY_JS}(200)") == 200 * 200
        page.evaluate("window.scarfViewer.render()")
        before, img0 = viewer_state(page), page.screenshot()
        assert drawn(img0).mean() > 0.02

        # (d) pan: a right-button drag moves the target in the view plane, and the picture with the pointer
        cx, cy = SIDEBAR_PX + 360, 350
        page.drag((cx, cy), (cx + 120, cy), button="right")
        page.evaluate("window.scarfViewer.render()")
        panned, img1 = viewer_state(page), page.screenshot()
        cam0, cam1 = before["camera"], panned["camera"]
        assert np.linalg.norm(np.subtract(cam1["target"], cam0["target"])) > 0.05
        assert cam1["yaw"] == cam0["yaw"] and cam1["pitch"] == cam0["pitch"] and cam1["distance"] == cam0["distance"]
        assert centroid_x(img1) - centroid_x(img0) > 40, "the drawn points did not move right with the pointer"
        # shift + left drag pans too
        page.drag((cx, cy), (cx - 120, cy), modifiers=8)
        shifted = viewer_state(page)["camera"]
        assert np.linalg.norm(np.subtract(shifted["target"], cam0["target"])) < 0.5 * np.linalg.norm(
            np.subtract(cam1["target"], cam0["target"]))  # back near where it was

        # orbit: a long vertical drag stops at the pitch limit (the view never flips over the pole)
        page.drag((cx, cy), (cx + 30, cy + 600), steps=20)
        orbited = viewer_state(page)["camera"]
        assert orbited["yaw"] != shifted["yaw"]
        assert abs(orbited["pitch"]) <= np.radians(89) + 1e-9
        assert abs(orbited["pitch"]) > np.radians(80)
        # zoom: the wheel changes the distance only
        page.wheel((cx, cy), 300)
        zoomed = viewer_state(page)["camera"]
        assert zoomed["distance"] > orbited["distance"]
        assert zoomed["target"] == orbited["target"]

        # level of detail: while the view moves a strided subset is drawn (one draw call, every k-th record)
        step = page.evaluate("window.scarfViewer.benchmark(1, 4) >= 0 && window.scarfViewer.state().lastFrame")
        assert step["step"] == 4 and step["pointsDrawn"] == 200 * 200 // 4
        # past what the stride reaches (every 12th record of 20 bytes), a decimated copy is drawn instead
        # (2.9 M points on software WebGL: seconds on a quiet box, more when the box is shared)
        assert page.evaluate(f"{GRID_PLY_JS}(1700)", timeout=180) == 1700 * 1700
        big = page.evaluate("window.scarfViewer.benchmark(1, 1000) >= 0 && window.scarfViewer.state().lastFrame",
                            timeout=180)
        assert 0 < big["pointsDrawn"] <= 200_000 // 12 + 1

        assert page.errors == []
        assert viewer_state(page)["errors"] == []
