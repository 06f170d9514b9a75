"""SIFT and LightGlue matchers, the registry and pair selection, on the exact analytic room."""

from __future__ import annotations

import threading
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from scarf_service.datasets.analytic import default_room, look_at, orbit_trajectory
from scarf_service.engine.matching import lightglue as lg_mod
from scarf_service.engine.matching import sift as sift_mod
from scarf_service.engine.matching.base import Features, Matcher, Matches
from scarf_service.engine.matching.lightglue import (
    DISK_FILE,
    LIGHTGLUE_FILE,
    LightGlueMatcher,
    build_disk,
    build_lightglue,
)
from scarf_service.engine.matching.pairs import overlap_fraction, select_pairs
from scarf_service.engine.matching.registry import clear_matcher_cache, create_matcher
from scarf_service.engine.matching.sift import OPENCV_SIFT_OFFSET_PX, SiftMatcher, mutual_nn_ratio, unique_locations
from scarf_service.errors import BackendUnavailableError, ConfigError, InvalidInputError
from scarf_service.geometry.projection import project_points, sample_nearest, unproject_pixels
from scarf_service.geometry.se3 import relative_pose, transform_points

W, H = 320, 240
K = np.array([[260.0, 0.0, (W - 1) / 2], [0.0, 260.0, (H - 1) / 2], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def views() -> tuple[np.ndarray, list[np.ndarray], list[np.ndarray]]:
    """Poses (6, 4, 4) on a 30 degree arc; renders (image, z-depth) of frames 0 and 2 (0.25 m apart)."""
    scene = default_room(0)
    T = orbit_trajectory(6, arc_deg=30.0)
    imgs, depths = [], []
    for i in (0, 2):
        im, d = scene.render(K, W, H, T[i])
        imgs.append(im)
        depths.append(d)
    return T, imgs, depths


def true_error(m: Matches, depth_a: np.ndarray, T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """Exact transfer error (px) of each match through the ground-truth depth of frame a."""
    z, ok = sample_nearest(depth_a, m.uv_a)
    assert ok.all() and (z > 0).all()
    p_b = transform_points(relative_pose(T_b, T_a), unproject_pixels(m.uv_a, z, K))
    uv, _ = project_points(p_b, K)
    return np.linalg.norm(uv - m.uv_b, axis=1)


# --- SIFT ------------------------------------------------------------------------------------------


def test_sift_matches_agree_with_ground_truth(views: tuple) -> None:
    T, imgs, depths = views
    sm = SiftMatcher()
    assert isinstance(sm, Matcher)
    fa, fb = sm.extract(imgs[0]), sm.extract(imgs[1])
    assert fa.keypoints.shape == (len(fa), 2) and fa.keypoints.dtype == np.float32
    assert fa.descriptors.shape == (len(fa), 128) and fa.descriptors.dtype == np.float32
    assert 300 < len(fa) <= 2000
    np.testing.assert_allclose(np.linalg.norm(fa.descriptors, axis=1), 1.0, atol=1e-5)
    m = sm.match(fa, fb)
    assert m.uv_a.shape == (len(m), 2) and m.score.shape == (len(m),) and m.score.dtype == np.float32
    assert len(m) >= 150
    assert np.all((m.score > 0) & (m.score <= 1))
    err = true_error(m, depths[0], T[0], T[2])
    assert np.mean(err < 2.0) >= 0.95  # measured: 99% within 3 px at 504x378
    # mutual: no keypoint used twice on either side
    assert len(np.unique(m.uv_a, axis=0)) == len(m) and len(np.unique(m.uv_b, axis=0)) == len(m)


def _two_detections(m: SiftMatcher, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The weak-texture rule written out with two OpenCV detections (the reference of ``SiftMatcher``'s one):
    keypoints (M, 2) and raw descriptors (M, 128) of the strong detection, or of the weak one where the strong one
    has fewer than ``min_keypoints`` and the weak one has more."""
    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    strong = cv2.SIFT.create(nfeatures=m.max_features, contrastThreshold=m.contrast_threshold,
                             edgeThreshold=m.edge_threshold)
    kps, desc = strong.detectAndCompute(gray, None)
    if len(kps) < m.min_keypoints:
        weak = cv2.SIFT.create(nfeatures=m.max_features, contrastThreshold=m.weak_contrast_threshold,
                               edgeThreshold=m.edge_threshold)
        k2, d2 = weak.detectAndCompute(gray, None)
        if len(k2) > len(kps):
            kps, desc = k2, d2
    return np.array([k.pt for k in kps], np.float32).reshape(-1, 2), desc


@pytest.mark.parametrize("size", [(320, 240), (200, 150), (120, 90)])
def test_sift_one_weak_detection_gives_what_two_detections_give(views: tuple, size: tuple[int, int]) -> None:
    """Whichever path ``extract`` takes (the weak detection first, once most recent frames needed the retry; the
    strong one first otherwise), it returns the two-detection rule's keypoints and descriptors, bit for bit: on a
    textured render (strong detection enough), smaller ones (the retry fires) and one capped at ``max_features``."""
    _, imgs, _ = views
    for max_features in (2000, 150):
        for rate in (1.0, 0.0):  # the weak-first path, the strong-first path
            m = SiftMatcher(max_features=max_features, rootsift=False)
            for im in imgs:
                small = cv2.resize(im, size, interpolation=cv2.INTER_AREA)
                m._retry_rate = rate
                f = m.extract(small)
                xy, desc = _two_detections(m, small)
                if len(xy) > max_features:
                    continue  # OpenCV keeps ties beyond the cap: the trim by response is tested elsewhere
                got_xy, got_d = f.keypoints, f.descriptors
                ref_xy, ref_d = xy - OPENCV_SIFT_OFFSET_PX, desc.astype(np.float32)
                ref_d = ref_d / np.linalg.norm(ref_d, axis=1, keepdims=True)
                if len(xy) == max_features:  # a capped detection: OpenCV's order is arbitrary, the set is not
                    a, b = np.lexsort(np.c_[got_xy, got_d].T), np.lexsort(np.c_[ref_xy, ref_d].T)
                    got_xy, got_d, ref_xy, ref_d = got_xy[a], got_d[a], ref_xy[b], ref_d[b]
                np.testing.assert_array_equal(got_xy, ref_xy)
                np.testing.assert_array_equal(got_d, ref_d)


def test_sift_switches_to_one_detection_where_the_retry_is_common(views: tuple) -> None:
    _, imgs, _ = views
    m = SiftMatcher(min_keypoints=10**6)  # every frame retries
    m._retry_rate = 0.0
    for _ in range(6):
        m.extract(imgs[0])
    assert m._retry_rate >= sift_mod.WEAK_FIRST_RATE
    m = SiftMatcher(min_keypoints=0)  # none does
    for _ in range(6):
        m.extract(imgs[0])
    assert m._retry_rate < sift_mod.WEAK_FIRST_RATE


def test_mutual_nn_equals_the_argmax_rule_with_tied_descriptors() -> None:
    """The mutual check from column maxima gives what ``argmax`` over both axes gives (the first row of a column's
    maximum wins), also where equal descriptors tie; the unique-location filter keeps the first (highest-score)
    match of each location as ``np.unique(axis=0)`` does."""
    rng = np.random.default_rng(3)
    for _ in range(60):
        M, N = (int(x) for x in rng.integers(2, 120, 2))
        a = rng.random((M, 8), np.float32)
        b = rng.random((N, 8), np.float32)
        a[1::7] = a[0]  # equal descriptors: ties in every column's maximum they reach
        b[1::5] = b[0]
        a /= np.linalg.norm(a, axis=1, keepdims=True)
        b /= np.linalg.norm(b, axis=1, keepdims=True)
        ia, ib, _ = mutual_nn_ratio(a.copy(), b.copy(), ratio=1.0)
        sim = a @ b.T
        nn, back = np.argmax(sim, axis=1), np.argmax(sim, axis=0)
        mutual = np.flatnonzero(back[nn] == np.arange(M))
        d = np.sort(-sim, axis=1)
        ratio_ok = np.sqrt(np.maximum(2 + 2 * d[:, 0], 0)) < np.sqrt(np.maximum(2 + 2 * d[:, 1], 0))
        expect = mutual[ratio_ok[mutual]] if N >= 2 else mutual
        np.testing.assert_array_equal(ia, expect)
        np.testing.assert_array_equal(ib, nn[expect])
        uv = rng.integers(0, 6, (M, 2)).astype(np.float32) - 0.25
        m = Matches(uv, uv[::-1].copy(), rng.random(M).astype(np.float32).round(1))
        got = unique_locations(m)
        keep = np.argsort(-m.score, kind="stable")
        for side in (m.uv_a, m.uv_b):
            _, first = np.unique(side[keep], axis=0, return_index=True)
            keep = keep[np.sort(first)]
        np.testing.assert_array_equal(got.uv_a, m.uv_a[np.sort(keep)])
        np.testing.assert_array_equal(got.score, m.score[np.sort(keep)])


def test_sift_max_features_caps_keypoints(views: tuple) -> None:
    _, imgs, _ = views
    assert 0 < len(SiftMatcher(max_features=100).extract(imgs[0])) <= 100


def test_mutual_nn_and_ratio_test_exact() -> None:
    rng = np.random.default_rng(0)
    b = rng.normal(size=(6, 128)).astype(np.float32)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    perm = np.array([3, 0, 5, 1])
    a = b[perm] + 0.01 * rng.normal(size=(4, 128)).astype(np.float32)
    a = np.concatenate([a, (b[2:3] + b[4:5]) / np.sqrt(2.0)])  # equidistant to b2 and b4: ambiguous
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    ia, ib, score = mutual_nn_ratio(a, b, 0.8)
    np.testing.assert_array_equal(ia, [0, 1, 2, 3])
    np.testing.assert_array_equal(ib, perm)
    assert np.all(score > 0.5)
    # a descriptor that is b's nearest neighbour of two a's keeps only the closer (mutual) one
    a2 = np.stack([b[0], 0.9 * b[0] + 0.1 * b[1]])
    a2 /= np.linalg.norm(a2, axis=1, keepdims=True)
    ia, ib, _ = mutual_nn_ratio(a2, b[:1], 0.8)
    np.testing.assert_array_equal(ia, [0])
    np.testing.assert_array_equal(ib, [0])


def test_sift_uniform_image_and_empty_matches(views: tuple) -> None:
    _, imgs, _ = views
    sm = SiftMatcher()
    f0 = sm.extract(np.full((H, W, 3), 128, np.uint8))
    assert f0.keypoints.shape == (0, 2) and f0.descriptors.shape == (0, 128)
    fa = sm.extract(imgs[0])
    for m in (sm.match(f0, fa), sm.match(fa, f0), sm.match(f0, f0)):
        assert m.uv_a.shape == (0, 2) and m.uv_b.shape == (0, 2) and m.score.shape == (0,)
    one = Features(fa.keypoints[:1], fa.descriptors[:1])
    m = sm.match(fa, one)  # single candidate: mutual NN, ratio test cannot reject
    assert len(m) == 1 and np.allclose(m.uv_a, one.keypoints)


def test_sift_rejects_bad_input() -> None:
    sm = SiftMatcher()
    with pytest.raises(InvalidInputError):
        sm.extract(np.zeros((10, 10), np.uint8))
    with pytest.raises(InvalidInputError):
        sm.extract(np.zeros((10, 10, 3), np.float32))
    with pytest.raises(InvalidInputError):
        sm.match(
            Features(np.zeros((2, 2), np.float32), np.zeros((2, 64), np.float32)),
            Features(np.zeros((2, 2), np.float32), np.zeros((2, 128), np.float32)),
        )
    with pytest.raises(ConfigError):
        SiftMatcher(ratio=1.5)


def test_sift_threads_give_the_same_features(views: tuple) -> None:
    _, imgs, _ = views
    sm = SiftMatcher(max_features=500)
    ref = sm.extract(imgs[0])
    out: list[Features] = []
    threads = [threading.Thread(target=lambda: out.append(sm.extract(imgs[0]))) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(out) == 3
    for f in out:
        np.testing.assert_array_equal(f.keypoints, ref.keypoints)
        np.testing.assert_array_equal(f.descriptors, ref.descriptors)


# --- LightGlue plumbing (random weights) -----------------------------------------------------------


@pytest.fixture(scope="module")
def random_weights(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    d = tmp_path_factory.mktemp("lightglue_weights")
    torch.save(build_disk().state_dict(), d / DISK_FILE)
    torch.save(build_lightglue().state_dict(), d / LIGHTGLUE_FILE)
    return d


@pytest.fixture
def no_download(monkeypatch: pytest.MonkeyPatch) -> None:
    """Any attempt of kornia to fetch weights fails the test."""

    def refuse(*args: object, **kwargs: object) -> None:
        raise AssertionError("a weight download was attempted")

    import kornia.feature.disk.disk as kdisk
    import kornia.feature.lightglue as klg

    monkeypatch.setattr(kdisk, "load_state_dict_from_url", refuse)
    monkeypatch.setattr(klg, "load_state_dict_from_url", refuse)
    monkeypatch.setattr(torch.hub, "load_state_dict_from_url", refuse)


def test_lightglue_random_weights_plumbing(random_weights: Path, views: tuple, no_download: None) -> None:
    _, imgs, _ = views
    lgm = LightGlueMatcher(random_weights, max_keypoints=256)
    assert isinstance(lgm, Matcher)
    small = [im[::2, ::2].copy() for im in imgs]  # 160x120: not a multiple of 16, padding path
    fa, fb = lgm.extract(small[0]), lgm.extract(small[1])
    assert 0 < len(fa) <= 256 and fa.keypoints.dtype == np.float32
    assert fa.descriptors.shape == (len(fa), 128)
    assert fa.image_size == (160, 120)
    assert np.all((fa.keypoints >= 0) & (fa.keypoints < [160, 120]))
    m = lgm.match(fa, fb)
    assert m.uv_a.shape == (len(m), 2) and m.uv_b.shape == (len(m), 2) and m.score.shape == (len(m),)
    assert m.uv_a.dtype == np.float32 and m.score.dtype == np.float32
    if len(m):  # every match is a pair of extracted keypoints
        assert (m.uv_a[:, None] == fa.keypoints[None]).all(-1).any(1).all()
    # zero features on one side: Matches of shape (0, 2)
    empty = Features(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32))
    m0 = lgm.match(empty, fb)
    assert m0.uv_a.shape == (0, 2) and m0.score.shape == (0,)
    # plain Features (no image size) still match
    m1 = lgm.match(Features(fa.keypoints, fa.descriptors), Features(fb.keypoints, fb.descriptors))
    assert m1.uv_a.shape[1:] == (2,)


def test_lightglue_loads_reference_checkpoint_layouts(tmp_path: Path, no_download: None) -> None:
    torch.manual_seed(1)
    disk, glue = build_disk(), build_lightglue()
    torch.save({"extractor": disk.state_dict()}, tmp_path / DISK_FILE)  # cvlab-epfl layout
    old = {}
    for k, v in glue.state_dict().items():  # cvg/LightGlue key names, no derived buffer
        if k == "confidence_thresholds":
            continue
        for i in range(9):
            k = k.replace(f"transformers.{i}.self_attn.", f"self_attn.{i}.")
            k = k.replace(f"transformers.{i}.cross_attn.", f"cross_attn.{i}.")
        old[k] = v
    torch.save(old, tmp_path / LIGHTGLUE_FILE)
    lgm = LightGlueMatcher(tmp_path)
    for (k, v), v2 in zip(glue.state_dict().items(), lgm.lightglue.state_dict().values(), strict=True):
        assert torch.equal(v, v2), k
    assert not lgm.lightglue.training and not lgm.disk.training


def test_lightglue_missing_or_bad_weights(tmp_path: Path, random_weights: Path, no_download: None) -> None:
    with pytest.raises(BackendUnavailableError, match="does not exist"):
        LightGlueMatcher(tmp_path / "nope")
    with pytest.raises(BackendUnavailableError, match=DISK_FILE):
        LightGlueMatcher(tmp_path)  # empty directory
    (tmp_path / DISK_FILE).write_bytes(b"not a checkpoint")
    (tmp_path / LIGHTGLUE_FILE).write_bytes((random_weights / LIGHTGLUE_FILE).read_bytes())
    with pytest.raises(BackendUnavailableError, match="cannot read"):
        LightGlueMatcher(tmp_path)
    torch.save(lg_mod.build_disk().state_dict(), tmp_path / LIGHTGLUE_FILE)  # wrong model in the file
    (tmp_path / DISK_FILE).write_bytes((random_weights / DISK_FILE).read_bytes())
    with pytest.raises(BackendUnavailableError, match="does not fit"):
        LightGlueMatcher(tmp_path)


# --- registry --------------------------------------------------------------------------------------


def test_registry(random_weights: Path, no_download: None) -> None:
    clear_matcher_cache()
    s1 = create_matcher("sift")
    assert isinstance(s1, SiftMatcher) and create_matcher("sift") is s1
    with pytest.raises(ConfigError, match="unknown matcher"):
        create_matcher("orb")
    with pytest.raises(BackendUnavailableError, match="SCARF_LIGHTGLUE_WEIGHTS"):
        create_matcher("lightglue")
    with pytest.raises(BackendUnavailableError):
        create_matcher("lightglue", lightglue_weights=random_weights / "missing")
    g1 = create_matcher("lightglue", lightglue_weights=random_weights)
    assert isinstance(g1, LightGlueMatcher)
    assert create_matcher("lightglue", lightglue_weights=str(random_weights)) is g1
    clear_matcher_cache()
    assert create_matcher("sift") is not s1


# --- pair selection --------------------------------------------------------------------------------


def test_select_pairs_overlapping_orbit_keeps_all() -> None:
    T = orbit_trajectory(6, arc_deg=30.0)
    Ks = np.broadcast_to(K, (6, 3, 3))
    pairs = select_pairs(Ks, T, (H, W), np.full((6, 2), [0.5, 4.0]), max_previous=5)
    expected = [(i, j) for i in range(6) for j in range(i - 1, -1, -1)]
    assert pairs == expected
    assert select_pairs(K, T, (H, W), np.full(6, 2.0), max_previous=2) == [
        (i, j) for i in range(6) for j in range(i - 1, max(i - 2, 0) - 1, -1)
    ]


def test_select_pairs_drops_opposite_views() -> None:
    c = np.zeros(3)
    T = np.stack(
        [
            look_at(c, [0.0, 0.0, 1.0]),
            look_at(np.array([0.1, 0.0, 0.0]), [0.1, 0.0, 1.0]),
            look_at(c, [0.0, 0.0, -1.0]),  # looks the other way
            look_at(np.array([0.0, 0.0, -0.05]), [0.0, 0.0, -1.0]),
        ]
    )
    pairs = select_pairs(K, T, (H, W), np.full((4, 2), [0.3, 3.0]))
    assert pairs == [(1, 0), (3, 2)]
    frac = overlap_fraction(
        np.broadcast_to(K, (4, 3, 3)),
        T,
        (H, W),
        np.full((4, 2), [0.3, 3.0]),
        np.array([[1, 0], [2, 0], [3, 2]]),
    )
    assert frac[0] > 0.5 and frac[1] == 0.0 and frac[2] > 0.5
    # a camera turned by 55 degrees shares a sliver of the field of view: kept by default, dropped when a
    # larger overlap share is required; the near-identical pair is kept either way
    yaw = np.deg2rad(55.0)
    T2 = np.stack(
        [
            look_at(c, [0.0, 0.0, 1.0]),
            look_at(c, [np.sin(yaw), 0.0, np.cos(yaw)]),
            look_at(c, [0.02, 0.0, 1.0]),
        ]
    )
    rng2 = np.full((3, 2), [0.3, 3.0])
    assert select_pairs(K, T2, (H, W), rng2) == [(1, 0), (2, 1), (2, 0)]
    assert select_pairs(K, T2, (H, W), rng2, min_overlap=0.3) == [(2, 0)]


def test_select_pairs_input_errors() -> None:
    T = orbit_trajectory(3)
    with pytest.raises(InvalidInputError):
        select_pairs(K, T, (H, W), np.ones((2, 2)))
    with pytest.raises(InvalidInputError):
        select_pairs(K, T, (H, W), np.array([[1.0, 0.5]] * 3))
    with pytest.raises(InvalidInputError):
        select_pairs(np.eye(2), T, (H, W), np.ones(3))
    assert select_pairs(K, T[:1], (H, W), np.ones(1)) == []


def test_sift_keypoints_sit_at_the_blob_centres_in_the_pixel_convention_of_k() -> None:
    """Gaussian blobs drawn at known sub-pixel centres (pixel centres at integer coordinates, as K has them)
    come back where they were drawn: no quarter-pixel offset of OpenCV's doubled first octave."""
    rng = np.random.default_rng(0)
    sift = SiftMatcher(min_keypoints=0)
    yy, xx = np.mgrid[0:160, 0:160].astype(np.float64)
    off = []
    for _ in range(20):
        c = rng.uniform(60, 100, 2)
        s = rng.uniform(2.5, 6.0)
        img = 40 + 180 * np.exp(-((xx - c[0]) ** 2 + (yy - c[1]) ** 2) / (2 * s * s))
        g = np.clip(img, 0, 255).astype(np.uint8)
        f = sift.extract(np.repeat(g[..., None], 3, axis=2))
        d = np.linalg.norm(f.keypoints - c, axis=1)
        if len(d) and d.min() < 1.5:
            off.append(f.keypoints[d.argmin()] - c)
    assert len(off) >= 15
    mean = np.mean(off, axis=0)
    assert np.all(np.abs(mean) < 0.06), mean  # it was +0.25 px in x and y
