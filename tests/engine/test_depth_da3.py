"""DA3 adapter: the real network (random da3-small weights, tiny grids on CPU), poses, scale, weights."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("depth_anything_3")

from scarf_service.datasets.analytic import default_room, orbit_trajectory
from scarf_service.engine.depth.base import DepthModel
from scarf_service.engine.depth.da3 import (
    DA3Depth,
    camera_geometry,
    fit_depth_scale,
    get_da3_network,
    normalize_extrinsics,
    save_da3_weights,
)
from scarf_service.engine.resize import resize_intrinsics
from scarf_service.errors import BackendUnavailableError, ConfigError
from scarf_service.geometry.se3 import quat_to_rotmat

pytestmark = pytest.mark.slow  # the DA3 model (random weights) on CPU

W, H = 168, 126
K1 = np.array([[150.0, 0, 83.5], [0, 150.0, 62.5], [0, 0, 1]])


@pytest.fixture(scope="module")
def scene_batch() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    scene = default_room(0)
    poses = orbit_trajectory(4, arc_deg=40.0, height=-0.2)
    images = np.stack([scene.render(K1, W, H, T)[0] for T in poses])
    return images, np.stack([K1] * 4), poses


@pytest.fixture(scope="module")
def model() -> DA3Depth:
    return DA3Depth("da3-small", device="cpu", processing_resolution=168, allow_random_weights=True)


def test_missing_weights_is_backend_unavailable() -> None:
    with pytest.raises(BackendUnavailableError, match="SCARF_DA3_WEIGHTS"):
        DA3Depth("da3-small", device="cpu")
    with pytest.raises(ConfigError):
        DA3Depth("da3-tiny", device="cpu", allow_random_weights=True)


def test_fit_depth_scale_exact_and_degenerate() -> None:
    rng = np.random.default_rng(3)
    pred = rng.normal(size=(5, 3))
    R = quat_to_rotmat(np.array([0.1, -0.3, 0.2, 0.9]) / np.linalg.norm([0.1, -0.3, 0.2, 0.9]))
    slam = 2.5 * pred @ R.T + np.array([1.0, -2.0, 0.5])
    s, method = fit_depth_scale(pred, slam)
    assert method == "umeyama" and s == pytest.approx(2.5, rel=1e-9)
    line = np.outer(np.arange(4.0), [1.0, 0.0, 0.0])
    s, method = fit_depth_scale(line, 0.3 * line @ R.T)
    assert method == "spread_ratio" and s == pytest.approx(0.3, rel=1e-9)
    assert fit_depth_scale(pred, np.zeros((5, 3))) == (1.0, "none")
    assert camera_geometry(np.zeros((3, 3))) == "static"
    assert camera_geometry(line) == "collinear"
    assert camera_geometry(pred) == "general"


def test_normalize_extrinsics_relative_to_view0() -> None:
    poses = orbit_trajectory(4, radius=3.0)
    ext, norm = normalize_extrinsics(poses)
    np.testing.assert_allclose(ext[0], np.eye(4), atol=1e-12)
    centres = np.linalg.inv(ext)[:, :3, 3]
    assert np.median(np.linalg.norm(centres, axis=1)) == pytest.approx(1.0)
    assert norm == pytest.approx(np.median(np.linalg.norm(poses[:, :3, 3] - poses[0, :3, 3], axis=1)))


def test_prepare_inputs_rescales_images_and_intrinsics(model: DA3Depth) -> None:
    images = np.full((2, 150, 200, 3), 128, np.uint8)
    K = np.stack([np.array([[180.0, 0, 99.5], [0, 180.0, 74.5], [0, 0, 1]])] * 2)
    x, K_net, size = model.prepare_inputs(images, K)
    assert size == (168, 126) and tuple(x.shape) == (1, 2, 3, 126, 168)
    np.testing.assert_allclose(K_net, resize_intrinsics(K, (200, 150), (168, 126)))
    expected = (128 / 255 - 0.485) / 0.229
    assert float(x[0, 0, 0, 0, 0]) == pytest.approx(expected, rel=1e-5)
    assert model.network_size(W, H) == (W, H)  # already on a 14-multiple grid: untouched


def test_pose_conditioned_depth_in_pose_units(model: DA3Depth, scene_batch) -> None:
    images, K, poses = scene_batch
    assert isinstance(model, DepthModel)
    pred = model.predict(images, K, poses)
    assert pred.depth.shape == (4, H, W) and pred.confidence.shape == (4, H, W)
    assert pred.depth.dtype == np.float32 and np.isfinite(pred.depth).all()
    assert (pred.depth > 0).mean() > 0.99 and (pred.confidence[pred.depth > 0] > 0).all()
    np.testing.assert_array_equal(pred.K, K)
    assert pred.diagnostics["mode"] == "pose_conditioned"
    assert pred.diagnostics["camera_geometry"] == "general"
    # the network sees normalized poses: metres -> decimetres only changes the fitted scale
    poses10 = poses.copy()
    poses10[:, :3, 3] *= 10.0
    pred10 = model.predict(images, K, poses10)
    np.testing.assert_allclose(pred10.diagnostics["scale"], 10 * pred.diagnostics["scale"], rtol=1e-4)
    np.testing.assert_allclose(pred10.depth, 10 * pred.depth, rtol=1e-3)


def test_pose_free_path_and_no_poses(scene_batch) -> None:
    images, K, poses = scene_batch
    free = DA3Depth("da3-small", device="cpu", processing_resolution=168, use_pose_input=False,
                    allow_random_weights=True)
    pred = free.predict(images, K, poses)
    assert pred.diagnostics["mode"] == "pose_free"
    assert pred.diagnostics["scale_method"] in ("umeyama", "spread_ratio", "none")
    assert pred.depth.shape == (4, H, W) and (pred.depth > 0).mean() > 0.99
    raw = free.predict(images, K, None)
    assert raw.diagnostics["scale"] == 1.0 and raw.diagnostics["mode"] == "pose_free"
    np.testing.assert_allclose(pred.depth, raw.depth * pred.diagnostics["scale"], rtol=1e-4)


def test_degenerate_poses_fall_back(model: DA3Depth, scene_batch) -> None:
    images, K, poses = scene_batch
    two = model.predict(images[:2], K[:2], poses[:2])
    assert two.diagnostics["mode"] == "pose_free" and "fallback" in two.diagnostics
    assert two.diagnostics["scale_method"] == "spread_ratio"
    assert two.depth.shape == (2, H, W) and np.isfinite(two.depth).all()
    static = np.stack([poses[0]] * 3)
    st = model.predict(images[:3], K[:3], static)
    assert st.diagnostics["camera_geometry"] == "static" and st.diagnostics["scale"] == 1.0
    assert "fallback" in st.diagnostics and (st.depth > 0).mean() > 0.99


def test_weights_round_trip(model: DA3Depth, scene_batch, tmp_path) -> None:
    images, K, poses = scene_batch
    net = get_da3_network("da3-small", None, "cpu", allow_random_weights=True)
    assert net is model.net  # one network per process and key
    save_da3_weights(net, tmp_path / "w", "da3-small")
    assert json.loads((tmp_path / "w" / "config.json").read_text())["model_name"] == "da3-small"
    loaded = DA3Depth("da3-small", weights_dir=tmp_path / "w", device="cpu", processing_resolution=168)
    assert loaded.net is not net and not loaded.random_weights
    a = model.predict(images[:3], K[:3], poses[:3])
    b = loaded.predict(images[:3], K[:3], poses[:3])
    np.testing.assert_array_equal(a.depth, b.depth)
    np.testing.assert_array_equal(a.confidence, b.confidence)
    with pytest.raises(ConfigError, match="are for"):
        DA3Depth("da3-base", weights_dir=tmp_path / "w", device="cpu")
    with pytest.raises(BackendUnavailableError):
        DA3Depth("da3-small", weights_dir=tmp_path / "missing", device="cpu")


@pytest.mark.slow
def test_gpu_check_script_small_mode_on_cpu(tmp_path) -> None:
    """scripts/gpu-check --small runs end to end on CPU (~6 s CPU) and writes its numbers."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    out = tmp_path / "gpu.json"
    env = {**os.environ, "PYTHONPATH": str(root), "CUDA_VISIBLE_DEVICES": ""}
    proc = subprocess.run([sys.executable, str(root / "scripts" / "gpu-check"), "--small", "--skip-pipeline",
                           "--json", str(out)], cwd=root, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    report = json.loads(out.read_text())
    assert report["errors"] == {} and report["small"] is True
    assert report["da3_variant"] == "da3-small" and report["da3_depth_finite"] is True
    assert report["da3_first_call_s"] > 0 and report["mvs_s"] > 0
    assert report["mvs_median_rel_error"] < 0.03
