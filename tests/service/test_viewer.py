"""The viewer page in a real headless Chromium: it lists the maps and draws the fused map's points."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from scarf_service.client import ScarfClient
from scarf_service.datasets.loader import load_dataset

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
SIDEBAR_PX = 280  # the viewer's side panel; the canvas is to its right
BACKGROUND = np.array([17, 17, 17])  # #111


@pytest.mark.slow  # a headless browser renders the map
@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (scripts/setup --dev installs it)")
def test_viewer_draws_the_map(live_server, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    ds = load_dataset("synthetic:room?frames=16&seed=2")
    c = ScarfClient(live_server.url)
    m = c.create_map("viewer", {"keyframe_selection": "all", "batch_size": 4, "processing_resolution": 252})
    for i in range(16):
        c.upload(m["map_id"], ds.frame(i))
    c.flush(m["map_id"])
    c.wait_idle(m["map_id"], timeout=120)
    c.close()
    shot = tmp_path / "viewer.png"
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           f"--user-data-dir={tmp_path / 'profile'}", "--window-size=1000,700", "--virtual-time-budget=10000",
           f"--screenshot={shot}", f"{live_server.url}/viewer?map={m['map_id']}"]
    subprocess.run(cmd, capture_output=True, timeout=90, check=False)
    shutil.copy(shot, Path("/tmp/scarf-viewer-last.png"))  # for a person to look at after a run
    img = np.asarray(Image.open(shot).convert("RGB")).astype(int)
    canvas = img[:, SIDEBAR_PX + 10:]
    drawn = np.abs(canvas - BACKGROUND).sum(axis=2) > 30
    assert drawn.mean() > 0.01, f"only {drawn.mean():.3%} of the canvas has points"
    side = img[:, :SIDEBAR_PX]
    assert np.all(side[-5, 5] == [27, 27, 27])  # the side panel (#1b1b1b) is laid out beside the canvas
    assert (np.abs(side - side[-5, 5]).sum(axis=2) > 120).mean() > 0.01  # with text: the map list and status
