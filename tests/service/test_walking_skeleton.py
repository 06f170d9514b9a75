"""The thinnest end-to-end path over real HTTP: upload -> job -> engine -> fused map download."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from scarf_service.client import ScarfClient
from scarf_service.datasets.loader import load_dataset
from scarf_service.io.trajectory import parse_tum


@pytest.mark.slow  # a whole sequence mapped over HTTP
def test_map_a_sequence_through_http(live_server, tmp_path) -> None:  # type: ignore[no-untyped-def]
    ds = load_dataset("synthetic:room?frames=30&seed=1")
    client = ScarfClient(live_server.url)
    m = client.create_map("skeleton", {"processing_resolution": 252, "keyframe_selection": "all",
                                       "batch_size": 4})
    for i in range(12):
        out = client.upload(m["map_id"], ds.frame(i))
        assert out["selected"]
    client.flush(m["map_id"])
    status = client.wait_idle(m["map_id"], timeout=300)
    assert status["keyframes"] == {"received": 12, "selected": 12}
    assert status["submaps"]["done"] == status["submaps"]["total"] >= 3
    assert status["submaps"]["failed"] == 0 and status["last_error"] is None

    ply = tmp_path / "map.ply"
    client.download_map(m["map_id"], ply)
    cloud = o3d.io.read_point_cloud(str(ply))
    pts = np.asarray(cloud.points)
    assert len(pts) > 1000
    # the fused map lies on the true surface of the synthetic room (uploaded depth is exact here)
    world = ds.world  # type: ignore[attr-defined]
    d = world.distance_to_surface(pts)
    assert np.median(d) < 0.01

    stamps, T = parse_tum(client.trajectory_tum(m["map_id"]))
    assert len(stamps) == 12
    np.testing.assert_allclose(T[0], ds.frame(0).T_world_cam, atol=1e-6)
    client.close()
