"""Features as a per-keyframe product (engine.features): extracted once, reused by the next batch that holds the
keyframe and by a rebuild, with the same submap as without the cache."""

from __future__ import annotations

import numpy as np
import pytest

from scarf_service.datasets.analytic import default_room, orbit_trajectory
from scarf_service.engine.config import MapConfig
from scarf_service.engine.depth.uploaded import UploadedDepth
from scarf_service.engine.features import (
    FeatureCache,
    extract_at,
    extraction_size,
    feature_plan,
    feature_signature,
    frame_features,
)
from scarf_service.engine.matching.base import Features
from scarf_service.engine.matching.sift import SiftMatcher
from scarf_service.engine.pipeline import build_submap, feature_grid, prepare_batch, stored_prediction
from scarf_service.engine.types import Frame, Submap

W, H = 320, 240
K = np.array([[260.0, 0, (W - 1) / 2], [0, 260.0, (H - 1) / 2], [0, 0, 1]])
CONFIG = MapConfig(processing_resolution=322)
pytestmark = pytest.mark.slow  # 11 rendered frames and six submap builds: 10-40 s on the shared box


@pytest.fixture(scope="module")
def frames() -> list[Frame]:
    """11 orbit frames of the analytic room with per-frame depth scale errors: two batches sharing frame 5."""
    scene = default_room(seed=2)
    err = 1.0 + 0.05 * np.sin(np.arange(11))
    out = []
    for i, T in enumerate(orbit_trajectory(11, radius=1.0, arc_deg=70.0)):
        img, depth = scene.render(K, W, H, T)
        out.append(Frame(keyframe_id=f"kf{i}", timestamp=0.5 * i, image=img, K=K, T_world_cam=T,
                         depth=(depth * err[i]).astype(np.float32)))
    return out


def _same_submap(a: Submap, b: Submap) -> None:
    for name in ("points", "colors", "confidence", "pixel_index", "depth", "frame_scales"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.diagnostics["frame_opt"]["n_matches"] == b.diagnostics["frame_opt"]["n_matches"]


def test_overlap_frame_and_rebuild_reuse_features_with_identical_results(frames: list[Frame]) -> None:
    matcher = SiftMatcher()
    cache: FeatureCache = {}
    first = build_submap("sm0", frames[:6], CONFIG, UploadedDepth(), matcher, features=cache)
    assert first.diagnostics["matching"]["features"] == {"extracted": 6, "reused": 0}
    assert sorted(cache) == [f"kf{i}" for i in range(6)]
    # the next batch shares kf5: five extractions, one reuse
    second = build_submap("sm1", frames[5:], CONFIG, UploadedDepth(), matcher, features=cache)
    assert second.diagnostics["matching"]["features"] == {"extracted": 5, "reused": 1}
    assert len(cache) == 11
    # ... and its submap is the one built without any cache
    _same_submap(second, build_submap("sm1", frames[5:], CONFIG, UploadedDepth(), matcher))
    # a rebuild from the stored depth (as after a trajectory update) extracts nothing
    rebuilt = build_submap("sm0", frames[:6], CONFIG, None, matcher, prediction=stored_prediction(first),
                           features=cache)
    assert rebuilt.diagnostics["matching"]["features"] == {"extracted": 0, "reused": 6}
    _same_submap(rebuilt, build_submap("sm0", frames[:6], CONFIG, None, matcher,
                                       prediction=stored_prediction(first)))


def test_frame_features_extract_what_is_missing_once(frames: list[Frame]) -> None:
    matcher = SiftMatcher(max_features=300)
    images = np.stack([f.image for f in frames[:3]])
    cached = matcher.extract(images[1])
    cache: FeatureCache = {"kf1": cached}
    feats, use = frame_features(["kf0", "kf1", "kf0"], images[[0, 1, 0]], matcher, cache)
    assert use.extracted == ["kf0"] and use.reused == ["kf1", "kf0"]
    assert feats[1] is cached and feats[0] is feats[2] and isinstance(feats[0], Features)
    np.testing.assert_array_equal(feats[0].descriptors, matcher.extract(images[0]).descriptors)


def test_signature_changes_with_the_settings_that_change_features(frames: list[Frame]) -> None:
    grid = feature_grid(frames, CONFIG)
    h, w = prepare_batch(frames[:6], CONFIG.processing_resolution).images.shape[1:3]
    assert grid == (w, h)
    base = feature_signature(SiftMatcher(), grid)
    assert base == feature_signature(SiftMatcher(), grid)
    others = {feature_signature(SiftMatcher(max_features=4000), grid),
              feature_signature(SiftMatcher(contrast_threshold=0.02), grid),
              feature_signature(SiftMatcher(), feature_grid(frames, MapConfig(processing_resolution=168)))}
    assert base not in others and len(others) == 3


def test_features_extracted_at_a_smaller_size_land_at_the_processing_grid(frames: list[Frame]) -> None:
    """``feature_resolution`` below the grid: SIFT sees the image at that long side, its keypoints come back in the
    grid's pixels (a match between two frames transfers through the exact depth as well as at the full size), and
    the signature names the extraction size; matchers that cannot be rescaled and larger limits change nothing."""
    matcher = SiftMatcher()
    grid = (W, H)
    at = extraction_size(matcher, grid, 240)
    assert at == (240, 180)
    assert extraction_size(matcher, grid, 0) == grid and extraction_size(matcher, grid, 400) == grid
    assert extraction_size(None, grid, 240) == grid
    assert feature_signature(matcher, grid, at) != feature_signature(matcher, grid)
    assert feature_signature(matcher, grid, grid) == feature_signature(matcher, grid)
    assert feature_plan(matcher, grid, 240) == (at, feature_signature(matcher, grid, at))  # what the jobs store under
    # the keypoints of the downscaled image, mapped back, sit where the full-size keypoints of the same corners are
    scene = default_room(seed=2)
    T = orbit_trajectory(2, radius=1.0, arc_deg=6.0)
    (img0, d0), (img1, _) = (scene.render(K, W, H, t) for t in T)
    errs = {}
    for name, size in (("full", None), ("small", at)):
        f0, f1 = (extract_at(matcher, im, size) for im in (img0, img1))
        assert len(f0) > 50 and f0.keypoints[:, 0].max() > 0.8 * W  # the grid's pixels, not the small image's
        m = matcher.match(f0, f1)
        u, v = m.uv_a[:, 0], m.uv_a[:, 1]
        z = d0[np.clip(np.rint(v).astype(int), 0, H - 1), np.clip(np.rint(u).astype(int), 0, W - 1)]
        ok = z > 0
        Xc = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=1)[ok]
        T10 = np.linalg.inv(T[1]) @ T[0]
        Y = Xc @ T10[:3, :3].T + T10[:3, 3]
        p = (Y[:, :2] / Y[:, 2:]) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        errs[name] = float(np.median(np.linalg.norm(p - m.uv_b[ok], axis=1)))
    assert errs["small"] < 1.0 and errs["small"] < 2.5 * errs["full"] + 0.2, errs
