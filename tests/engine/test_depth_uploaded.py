"""Uploaded depth backend: resizing to the images' grid against exact analytic depth."""

from __future__ import annotations

import numpy as np
import pytest

from scarf_service.datasets.analytic import default_room, orbit_trajectory
from scarf_service.engine.depth.base import DepthModel
from scarf_service.engine.depth.uploaded import UploadedDepth
from scarf_service.engine.resize import resize_image, resize_intrinsics
from scarf_service.errors import InvalidInputError

K_FULL = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])


@pytest.fixture(scope="module")
def batch() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    scene = default_room(0)
    poses = orbit_trajectory(2)
    renders = [scene.render(K_FULL, 320, 240, T) for T in poses]
    return np.stack([r[0] for r in renders]), np.stack([r[1] for r in renders]), poses


def test_uploaded_resizes_full_res_depth_to_image_grid(batch) -> None:
    images, depth, poses = batch
    size = (154, 112)
    small = np.stack([resize_image(im, size) for im in images])
    K = np.stack([resize_intrinsics(K_FULL, (320, 240), size)] * 2)
    model = UploadedDepth()
    assert isinstance(model, DepthModel)
    pred = model.predict(small, K, poses, depth=depth)
    assert pred.depth.shape == (2, 112, 154) and pred.confidence.shape == (2, 112, 154)
    # exact ground truth at the small grid: render the scene with the rescaled intrinsics
    gt = np.stack([default_room(0).render(K[i], 154, 112, poses[i])[1] for i in range(2)])
    rel = np.abs(pred.depth - gt) / gt
    assert np.median(rel) < 1e-3  # nearest sampling: the same surface point except at edges
    assert np.mean(rel < 0.01) > 0.95
    np.testing.assert_array_equal(pred.confidence, (pred.depth > 0).astype(np.float32))
    np.testing.assert_array_equal(pred.K, K)


def test_uploaded_invalid_pixels_and_given_confidence(batch) -> None:
    images, depth, _poses = batch
    d = depth.copy()
    d[:, :120] = 0.0
    d[0, 200, 300] = np.inf
    conf = np.full((2, 60, 80), 0.7, np.float32)
    pred = UploadedDepth().predict(images, np.stack([K_FULL] * 2), None, depth=d, confidence=conf)
    assert (pred.depth[:, :120] == 0).all() and pred.depth[0, 200, 300] == 0
    assert (pred.confidence[:, :120] == 0).all()
    assert np.allclose(pred.confidence[pred.depth > 0], 0.7)


def test_uploaded_refuses_missing_or_mismatched_depth(batch) -> None:
    images, depth, poses = batch
    K = np.stack([K_FULL] * 2)
    with pytest.raises(InvalidInputError, match="needs client-supplied depth"):
        UploadedDepth().predict(images, K, poses)
    with pytest.raises(InvalidInputError):
        UploadedDepth().predict(images, K, poses, depth=depth[:1])
    with pytest.raises(InvalidInputError):
        UploadedDepth().predict(images, K, poses, depth=depth, confidence=np.ones((1, 240, 320)))


def test_resolve_depth_source_policy() -> None:
    from scarf_service.engine.depth.registry import create_depth_model, resolve_depth_source
    from scarf_service.errors import BackendUnavailableError, ConfigError

    assert resolve_depth_source("auto", True, True) == "uploaded"
    assert resolve_depth_source("auto", False, True) == "da3"
    assert resolve_depth_source("auto", False, False) == "mvs"
    assert resolve_depth_source("mvs", True, True) == "mvs"
    assert resolve_depth_source("da3", True, True) == "da3"
    with pytest.raises(InvalidInputError):
        resolve_depth_source("uploaded", False, True)
    with pytest.raises(BackendUnavailableError, match="SCARF_DA3_WEIGHTS"):
        resolve_depth_source("da3", False, False)
    with pytest.raises(ConfigError):
        resolve_depth_source("lidar", False, False)
    assert create_depth_model("uploaded").name == "uploaded"
    assert create_depth_model("mvs", device="cpu").name == "mvs"
    with pytest.raises(BackendUnavailableError, match="SCARF_DA3_WEIGHTS"):
        create_depth_model("da3", device="cpu")
    with pytest.raises(ConfigError):
        create_depth_model("auto")
