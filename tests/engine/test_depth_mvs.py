"""Plane-sweep MVS against the exact analytic scene."""

from __future__ import annotations

import numpy as np
import pytest

from scarf_service.datasets.analytic import default_room, orbit_trajectory
from scarf_service.engine.depth.base import DepthModel
from scarf_service.engine.depth.mvs import MVSDepth, select_neighbours
from scarf_service.errors import ConfigError, InvalidInputError

pytestmark = pytest.mark.slow  # the MVS model on an analytic scene

W, H = 224, 168
K1 = np.array([[180.0, 0, (W - 1) / 2], [0, 180.0, (H - 1) / 2], [0, 0, 1]])


@pytest.fixture(scope="module")
def scene_batch() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    scene = default_room(0)
    poses = orbit_trajectory(6, arc_deg=60.0)
    renders = [scene.render(K1, W, H, T) for T in poses]
    images = np.stack([r[0] for r in renders])
    gt = np.stack([r[1] for r in renders])
    return images, np.stack([K1] * 6), poses, gt


def test_mvs_accuracy_on_analytic_scene(scene_batch) -> None:
    images, K, poses, gt = scene_batch
    model = MVSDepth()
    assert isinstance(model, DepthModel)
    pred = model.predict(images, K, poses)
    assert pred.depth.shape == (6, H, W) and pred.confidence.shape == (6, H, W)
    assert pred.depth.dtype == np.float32 and pred.confidence.dtype == np.float32
    c = pred.confidence
    assert (c >= 0).all() and (c <= 1).all()
    assert ((c > 0) == (pred.depth > 0)).all()
    assert pred.diagnostics["valid_fraction"] > 0.9
    sel = c > np.percentile(c[c > 0], 25)
    rel = np.abs(pred.depth - gt)[sel] / gt[sel]
    assert np.median(rel) <= 0.03  # the target
    assert np.mean(rel < 0.05) > 0.85
    # confidence ranks errors: the kept pixels are better than the dropped ones
    dropped = (c > 0) & ~sel
    assert np.median(rel) < np.median(np.abs(pred.depth - gt)[dropped] / gt[dropped])
    # the range derived from the poses contains the scene
    lo, hi = pred.diagnostics["depth_range"][0]
    assert lo < gt[0][gt[0] > 0].min() and hi > gt[0].max()


def test_mvs_scales_with_pose_units(scene_batch) -> None:
    images, K, poses, _ = scene_batch
    a = MVSDepth(num_depths=32).predict(images[:3], K[:3], poses[:3])
    p10 = poses[:3].copy()
    p10[:, :3, 3] *= 10.0
    b = MVSDepth(num_depths=32).predict(images[:3], K[:3], p10)
    np.testing.assert_allclose(b.depth, 10.0 * a.depth, rtol=1e-3, atol=1e-4)


def test_mvs_needs_poses_and_parallax(scene_batch) -> None:
    images, K, poses, _ = scene_batch
    with pytest.raises(InvalidInputError, match="needs camera poses"):
        MVSDepth().predict(images, K, None)
    static = MVSDepth(num_depths=8).predict(images[:2], K[:2], np.stack([poses[0]] * 2))
    assert (static.depth == 0).all() and (static.confidence == 0).all()
    assert "warning" in static.diagnostics
    with pytest.raises(ConfigError):
        MVSDepth(window=4)
    with pytest.raises(ConfigError):
        MVSDepth(min_depth=2.0, max_depth=1.0)


def test_neighbour_selection_and_explicit_range(scene_batch) -> None:
    _, _, poses, _ = scene_batch
    line = np.stack([np.eye(4)] * 6)
    line[:, 0, 3] = [0.0, 0.1, 0.2, 0.3, 0.0, 0.05]
    line[5, :3, :3] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]  # looks sideways
    # frame 4 duplicates frame 0 (no parallax); the sideways frame only fills up
    assert select_neighbours(line, 2) == [[3, 2], [3, 0], [0, 4], [0, 4], [3, 2], [0, 1]]
    assert select_neighbours(line, 5)[0] == [3, 2, 1, 5]
    for i, nb in enumerate(select_neighbours(poses, 2)):
        assert len(nb) == 2 and i not in nb
    m = MVSDepth(min_depth=0.5, max_depth=8.0)
    assert m.depth_range(K1, W, 0.2) == (0.5, 8.0)
    lo, hi = MVSDepth().depth_range(K1, W, 0.2)
    assert lo == pytest.approx(180 * 0.2 / (0.5 * W)) and hi == pytest.approx(min(180 * 0.2 / 0.5, 20.0))


def test_box_filter_matches_avg_pool() -> None:
    import torch
    from torch.nn import functional as F  # noqa: N812

    x = torch.rand(2, 3, 17, 23, dtype=torch.float64)
    for win in (1, 3, 5, 9, 25):
        ref = F.avg_pool2d(x, win, 1, win // 2, count_include_pad=False) if win < 17 else None
        out = MVSDepth(window=win)._box(x)
        assert out.shape == x.shape
        if ref is not None:
            torch.testing.assert_close(out, ref)
        else:  # window larger than the image: every pixel averages its whole clipped neighbourhood
            torch.testing.assert_close(out[..., 8, 11], x.mean(dim=(-2, -1)))
