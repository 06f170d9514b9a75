"""Reconstruction metrics on hand-made cases with known distances."""

from __future__ import annotations

import numpy as np
import pytest

from scarf_service.errors import InvalidInputError
from scarf_service.eval.recon import (
    backproject_frames,
    confidence_mask,
    preprocess,
    recon_metrics,
    voxel_downsample,
)


def _plane(n: int = 60, spacing: float = 0.01, z: float = 0.0) -> np.ndarray:
    g = np.arange(n) * spacing
    x, y = np.meshgrid(g, g)
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], 1)


def test_shifted_plane_distances() -> None:
    gt = _plane()
    near = recon_metrics(_plane(z=0.02), gt, voxel=None)  # every point exactly 2 cm off
    assert near.precision == 1.0 and near.recall == 1.0 and near.f1 == 1.0
    assert near.error == pytest.approx(0.02) and near.completion == pytest.approx(0.02)
    assert near.chamfer == pytest.approx(0.02) and near.median_error == pytest.approx(0.02)
    far = recon_metrics(_plane(z=0.04), gt, voxel=None)
    assert far.precision == 0.0 and far.recall == 0.0 and far.f1 == 0.0
    assert far.error == pytest.approx(0.04)
    assert recon_metrics(_plane(z=0.04), gt, voxel=None, threshold=0.05).precision == 1.0


def test_partial_reconstruction_precision_and_recall() -> None:
    gt = _plane(60)
    half = gt[gt[:, 0] < 0.295]  # exact half of the columns
    r = recon_metrics(half, gt, voxel=None)
    assert r.precision == 1.0 and r.error == 0.0
    assert r.recall == pytest.approx(0.5 + 2 / 60)  # the half plus the 2 columns strictly within 3 cm
    outliers = np.concatenate([gt, gt[:900] + np.array([0, 0, 1.0])])
    r2 = recon_metrics(outliers, gt, voxel=None)
    assert r2.precision == pytest.approx(3600 / 4500) and r2.recall == 1.0
    assert r2.error == pytest.approx(900 * 1.0 / 4500)
    assert r2.to_dict()["n_recon"] == 4500


def test_confidence_filter_and_voxels() -> None:
    c = np.array([0.0, 1, 2, 3, 4, 5, 6, 7, 8])
    keep = confidence_mask(c, 25)
    np.testing.assert_array_equal(keep, c > 2.75)  # 25th percentile of the non-zero confidences
    p = np.array([[0.001, 0.001, 0.001], [0.009, 0.009, 0.009], [0.5, 0.5, 0.5]])
    np.testing.assert_allclose(voxel_downsample(p, 0.02), [[0.005, 0.005, 0.005], [0.5, 0.5, 0.5]])
    gt = _plane()
    conf = np.ones(len(gt))
    noisy = np.concatenate([gt, gt + np.array([0, 0, 0.5])])
    conf = np.concatenate([conf * 10, conf])  # the off-surface copy has the low confidence
    r = recon_metrics(noisy, gt, confidence=conf, voxel=0.02)
    assert r.precision == 1.0 and r.n_recon == 900  # 60x60 at 1 cm -> 30x30 voxels of 2 cm
    assert len(preprocess(noisy, conf, percentile=25, voxel=None)) == 3600
    with pytest.raises(InvalidInputError):
        recon_metrics(np.zeros((3, 2)), gt)


def test_backproject_frames_gives_frame_index() -> None:
    K = np.array([[10.0, 0, 1.5], [0, 10.0, 1.5], [0, 0, 1]])
    D = np.full((2, 4, 4), 2.0, np.float32)
    D[1, 0, 0] = 0
    T = np.tile(np.eye(4), (2, 1, 1))
    T[1, :3, 3] = [1, 0, 0]
    p, fi = backproject_frames(D, K, T)
    assert p.shape == (31, 3) and np.bincount(fi).tolist() == [16, 15]
    np.testing.assert_allclose(p[:, 2], 2.0)
    np.testing.assert_allclose(p[0], [(0 - 1.5) / 10 * 2, (0 - 1.5) / 10 * 2, 2.0])
    assert p[fi == 1, 0].min() == pytest.approx(1 + (0 - 1.5) / 10 * 2)
