"""Classical SIFT features (OpenCV) with mutual-nearest-neighbour + Lowe-ratio matching.

Why OpenCV and not kornia: measured on this shared 2-core CPU, one thread, 2000 features, images at the
processing resolution 504x378; "correct" = transfer error through the ground-truth depth under 3 px.
Matching is the same mutual-NN + ratio 0.8 for both.

=================  =================================  ===================================
7-Scenes / scene   OpenCV SIFT                        kornia ``SIFTFeature(2000)``
=================  =================================  ===================================
frames 000 / 006   502 matches, 95% correct, med 0.4  969 matches, 87% correct, med 0.9 px
frames 000 / 015   487 matches, 93% correct, med 1.0  893 matches, 84% correct, med 1.4 px
analytic room      810 matches, 99% correct, med 0.4  1045 matches, 97% correct, med 0.6 px
extract 2 images   0.08-0.16 s                        1.45-1.70 s
=================  =================================  ===================================

kornia finds more matches but is ~12x slower and less precise; the scale optimization needs precise
matches more than many, so OpenCV it is. RootSIFT descriptors (the default here) raise the share of
correct matches further (7-Scenes 0 / 6: 98%, 0 / 15: 96%, analytic 99.5%); one match per keypoint
location (OpenCV repeats a location once per dominant orientation) leaves 459 / 431 / 749 matches.

Cost: the weak-texture retry (a second detection at a lower contrast threshold where the first gives fewer than
``min_keypoints``) fires on most frames of small images (7-Scenes: 12 of 31 frames at 504 px, 12 of 16 at 378, all at
252); there one detection at the weak threshold gives both results (``SiftMatcher._weak_first``, ``WEAK_FIRST_RATE``).
``extract_resized`` extracts from a smaller image than the processing grid (``MapConfig.feature_resolution``).

Thread safety: ``cv2.SIFT`` objects are not documented as thread-safe, so each thread gets its own
detector (``threading.local``); matching is pure numpy. The running retry share is a plain float that threads may
update concurrently: it only picks between two paths that give the same features.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence

import cv2
import numpy as np

from scarf_service.engine.matching.base import Features, Matches
from scarf_service.errors import ConfigError, InvalidInputError

SIFT_DIM = 128
WEAK_FIRST_RATE = 0.5
"""Where at least this share of recent extractions needed the weak-texture retry, ``extract`` detects once at the
weak threshold and takes the strong detection from it (``SiftMatcher._weak_first``: the same output); below it, the
strong detection first and the weak one only when needed. One weak detection costs about as much as a strong one and
1/2 (504 px: 107 / 70 ms) to 3/5 (378 px: 60 / 34 ms) of a weak one, so it pays from a retry share of 0.35-0.45."""
RETRY_RATE_WEIGHT = 0.2
"""Weight of the newest extraction in the running retry share (about the last 5 frames)."""
SIFT_LAYERS = 3
"""OpenCV SIFT's ``nOctaveLayers`` (its default, as the detectors here are created): its contrast test is
``|D| * nOctaveLayers >= contrastThreshold``."""
#: OpenCV's SIFT reports keypoints a quarter pixel right of and below where they are, in the convention of K
#: (pixel centres at integer coordinates): it doubles the image for its first octave without the half-pixel
#: shift. Measured: Gaussian blobs at known sub-pixel centres, sigma 2.5-20 px, come back at +0.25 px in x
#: and y (std 0.02-0.08 px; tests/engine/test_matching.py). Left in, it gave SIFT matches on exact depth a
#: false common scale of +0.3-0.4 % and a false vertical tilt of 0.3-0.4 % against the SLAM poses.
OPENCV_SIFT_OFFSET_PX = 0.25


def _opencv_order(kps: Sequence[cv2.KeyPoint]) -> np.ndarray:
    """Permutation that sorts ``kps`` as OpenCV's ``KeyPointsFilter::removeDuplicatedSorted`` does (x, y ascending,
    size descending, angle ascending, response and octave descending, then the index): the order of a SIFT detection
    that ``retainBest`` did not cap."""
    a = np.array([(k.pt[0], k.pt[1], k.size, k.angle, k.response, k.octave) for k in kps], np.float64).reshape(-1, 6)
    return np.lexsort((np.arange(len(a)), -a[:, 5], -a[:, 4], a[:, 3], -a[:, 2], a[:, 1], a[:, 0]))


def check_rgb_image(image: np.ndarray) -> np.ndarray:
    """Raise ``InvalidInputError`` unless ``image`` is (H, W, 3) uint8; returns it as a contiguous array."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise InvalidInputError(
            f"image must be (H, W, 3) uint8 RGB, got shape {image.shape} dtype {image.dtype}"
        )
    if image.shape[0] < 1 or image.shape[1] < 1:
        raise InvalidInputError(f"image must not be empty, got shape {image.shape}")
    return np.ascontiguousarray(image)


def mutual_nn_ratio(
    desc_a: np.ndarray, desc_b: np.ndarray, ratio: float = 0.8
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mutual nearest neighbours that pass Lowe's ratio test, from one matrix product.

    desc_a (M, D), desc_b (N, D) float32, each row L2-normalised (so ``|a - b|^2 = 2 - 2 a.b``).
    Returns (index into a (K,), index into b (K,), score (K,) = 1 - d1 / d2 in [0, 1], higher is better).
    With a single descriptor in b there is no second neighbour: the ratio test passes (score 1); the
    pose-aware verification afterwards is the real filter.
    """
    M, N = len(desc_a), len(desc_b)
    if M == 0 or N == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32)
    sim = desc_a @ desc_b.T  # (M, N)
    rows = np.arange(M)
    nn = np.argmax(sim, axis=1)
    # mutual: row i is the first row reaching column nn[i]'s maximum (what argmax over axis 0 gives), from the
    # column maxima (a contiguous reduction; argmax over axis 0 copies the transposed matrix first) and, in the
    # columns that more than one row reaches (equal descriptors), argmax itself
    colmax = sim.max(axis=0)
    mutual = sim[rows, nn] >= colmax[nn]
    tied = np.flatnonzero(np.count_nonzero(sim == colmax, axis=0) > 1)
    if len(tied):
        back = np.full(N, -1, np.int64)
        back[tied] = np.argmax(sim[:, tied], axis=0)
        at_tie = back[nn] >= 0
        mutual[at_tie] = back[nn[at_tie]] == rows[at_tie]
    if N >= 2:
        s1 = sim[rows, nn]
        sim[rows, nn] = -np.inf  # sim is ours: mask the best column in place for the runner-up
        s2 = sim.max(axis=1)
        d1 = np.sqrt(np.maximum(2.0 - 2.0 * s1, 0.0))
        d2 = np.sqrt(np.maximum(2.0 - 2.0 * s2, 0.0))
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.where(d2 > 0, d1 / np.where(d2 > 0, d2, 1.0), 1.0)
    else:
        r = np.zeros(M)
    ok = mutual & (r < ratio)
    ia = rows[ok]
    ib = nn[ok].astype(np.int64)
    return ia, ib, (1.0 - r[ok]).astype(np.float32)


def unique_locations(m: Matches) -> Matches:
    """Drop matches that reuse a keypoint location in a or in b, keeping the highest score.

    OpenCV SIFT returns one keypoint per dominant orientation, so one location can appear several times;
    duplicates would count twice in the scale optimization.
    """
    if len(m) < 2:
        return m
    order = np.argsort(-m.score, kind="stable")
    keep = order
    for uv in (m.uv_a, m.uv_b):
        # one int64 per location (the two float32 bit patterns; + 0.0 turns -0.0 into 0.0): the first occurrence
        # of each, as np.unique(axis=0) finds it, without its per-call cost of structured rows
        loc = np.ascontiguousarray(uv[keep], np.float32) + np.float32(0.0)
        _, first = np.unique(loc.view(np.int64).ravel(), return_index=True)
        keep = keep[np.sort(first)]
    return m.subset(np.sort(keep))


def matches_from_indices(
    fa: Features, fb: Features, ia: np.ndarray, ib: np.ndarray, score: np.ndarray
) -> Matches:
    """Gather pixel matches (float32) from keypoint indices."""
    if len(ia) == 0:
        return Matches.empty()
    return Matches(
        fa.keypoints[ia].astype(np.float32),
        fb.keypoints[ib].astype(np.float32),
        np.asarray(score, np.float32),
    )


class SiftMatcher:
    """OpenCV SIFT keypoints with RootSIFT descriptors; mutual-NN + ratio-test matching.

    max_features: strongest keypoints kept per image; ratio: Lowe's ratio on descriptor distances;
    contrast_threshold / edge_threshold: OpenCV SIFT detector settings; rootsift: Hellinger-normalise
    descriptors (L1, sqrt), which then are unit L2. Weak texture: when an image gives fewer than
    ``min_keypoints`` keypoints at ``contrast_threshold``, it is detected again at ``weak_contrast_threshold``
    (close-ups of weakly textured faces give SIFT 49-108 keypoints at 0.04), keeping the stronger result.
    """

    name = "sift"
    rescalable = True
    """Its features may be extracted from a smaller image than the processing grid (``engine.features.extract_at``)."""

    def __init__(
        self,
        max_features: int = 2000,
        ratio: float = 0.8,
        contrast_threshold: float = 0.04,
        edge_threshold: float = 10.0,
        rootsift: bool = True,
        min_keypoints: int = 500,
        weak_contrast_threshold: float = 0.01,
    ) -> None:
        if max_features < 1:
            raise ConfigError(f"max_features must be >= 1, got {max_features}")
        if not 0.0 < ratio <= 1.0:
            raise ConfigError(f"ratio must be in (0, 1], got {ratio}")
        self.max_features = int(max_features)
        self.ratio = float(ratio)
        self.contrast_threshold = float(contrast_threshold)
        self.edge_threshold = float(edge_threshold)
        self.rootsift = bool(rootsift)
        self.min_keypoints = int(min_keypoints)
        self.weak_contrast_threshold = float(weak_contrast_threshold)
        self._local = threading.local()
        self._retry_rate = 1.0  # running share of extractions that retried (starts with the one-detection path)

    @property
    def signature(self) -> str:
        """Every setting that changes what ``extract`` returns (the key of stored features)."""
        return (f"sift|cv{cv2.__version__}|n{self.max_features}|c{self.contrast_threshold:g}|e{self.edge_threshold:g}"
                f"|root{int(self.rootsift)}|min{self.min_keypoints}|weak{self.weak_contrast_threshold:g}"
                f"|off{OPENCV_SIFT_OFFSET_PX:g}")

    def _detector(self, weak: bool = False) -> cv2.SIFT:
        name = "sift_weak" if weak else "sift"
        det = getattr(self._local, name, None)
        if det is None:
            det = cv2.SIFT.create(
                nfeatures=self.max_features,
                contrastThreshold=self.weak_contrast_threshold if weak else self.contrast_threshold,
                edgeThreshold=self.edge_threshold,
            )
            setattr(self._local, name, det)
        return det

    def extract(self, image: np.ndarray) -> Features:
        """image (H, W, 3) uint8 RGB -> Features: keypoints (M, 2) float32 pixels (x, y), descriptors
        (M, 128) float32 unit-L2 (RootSIFT by default). A texture-less image gives M = 0."""
        return self._extract(check_rgb_image(image), self.min_keypoints)

    def extract_resized(self, image: np.ndarray, size: tuple[int, int]) -> Features:
        """``extract`` of image (H, W, 3) uint8 RGB resized to ``size = (w, h)`` (area interpolation), keypoints
        mapped back to the image's pixels (pixel centres at integer coordinates: ``x = (x' + 0.5) W / w - 0.5``).
        The weak-texture retry counts the keypoints of the resized image (fewer than ``min_keypoints``: measured
        better than keeping the retry's density per processing pixel, docs/benchmarks.md "Cost per 6-frame
        submap")."""
        image = check_rgb_image(image)
        H, W = image.shape[:2]
        w, h = int(size[0]), int(size[1])
        if (w, h) == (W, H):
            return self._extract(image, self.min_keypoints)
        if w < 1 or h < 1:
            raise InvalidInputError(f"extraction size must be positive (w, h), got {size}")
        small = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
        f = self._extract(small, self.min_keypoints)
        xy = np.empty_like(f.keypoints)
        xy[:, 0] = (f.keypoints[:, 0] + np.float32(0.5)) * np.float32(W / w) - np.float32(0.5)
        xy[:, 1] = (f.keypoints[:, 1] + np.float32(0.5)) * np.float32(H / h) - np.float32(0.5)
        return Features(xy, f.descriptors)

    def _extract(self, image: np.ndarray, min_keypoints: int) -> Features:
        """``extract`` of a checked image with the weak-texture retry below ``min_keypoints``: one detection at
        ``weak_contrast_threshold`` (``_weak_first``) where there is a retry, else one at ``contrast_threshold``."""
        gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        resp: np.ndarray | None = None
        kps: Sequence[cv2.KeyPoint]
        desc: np.ndarray | None
        if self.weak_contrast_threshold >= self.contrast_threshold:  # no retry
            kps, desc = self._detector().detectAndCompute(gray, None)
        elif self._retry_rate >= WEAK_FIRST_RATE:
            kps, desc, resp, retried = self._weak_first(gray, min_keypoints)
            self._note_retry(retried)
        else:
            kps, desc = self._detector().detectAndCompute(gray, None)
            retried = len(kps) < min_keypoints
            self._note_retry(retried)
            if retried:
                kps2, desc2 = self._detector(weak=True).detectAndCompute(gray, None)
                if desc2 is not None and len(kps2) > len(kps):
                    kps, desc = kps2, desc2
        if desc is None or len(kps) == 0:
            return Features(np.zeros((0, 2), np.float32), np.zeros((0, SIFT_DIM), np.float32))
        xy = np.asarray(cv2.KeyPoint.convert(kps), np.float32).reshape(-1, 2)
        xy -= OPENCV_SIFT_OFFSET_PX  # into K's pixel convention
        if len(xy) > self.max_features:  # OpenCV may return a few extra on ties
            if resp is None:
                resp = np.array([k.response for k in kps], np.float32)
            keep = np.argsort(-resp, kind="stable")[: self.max_features]
            xy, desc = xy[keep], desc[keep]
        desc = desc.astype(np.float32)
        if self.rootsift:
            desc = np.sqrt(desc / np.maximum(desc.sum(axis=1, keepdims=True), 1e-12))
        desc /= np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-12)
        return Features(xy, desc)

    def _note_retry(self, retried: bool) -> None:
        """Update the running share of extractions that needed the weak-texture retry (``WEAK_FIRST_RATE``)."""
        self._retry_rate += RETRY_RATE_WEIGHT * (float(retried) - self._retry_rate)

    def _weak_first(self, gray: np.ndarray, min_keypoints: int
                    ) -> tuple[Sequence[cv2.KeyPoint], np.ndarray | None, np.ndarray, bool]:
        """What a detection at ``contrast_threshold`` and, when it gives fewer than ``min_keypoints``, a second one at
        ``weak_contrast_threshold`` (kept when it has more) return, from the second detection alone: OpenCV keeps an
        extremum when ``|D| * SIFT_LAYERS >= contrastThreshold`` and reports ``response = |D|``, so the strong
        detection is the weak one's keypoints that pass that test, with the same descriptors (one scale space), in
        the order OpenCV sorts them (``_opencv_order``; it is already so unless the weak detection was capped at
        ``max_features``). Measured on 7-Scenes frames at 504 / 378 / 252 px: the same keypoints, order and
        descriptors as the two detections wherever the strong one had at most ``max_features``; one detection
        instead of two where the retry fires, a weak one instead of a strong one where it does not.
        -> (keypoints, descriptors (M, 128) uint8-valued float32 or None, responses (M,) float32, whether the
        retry fired)."""
        kw, dw = self._detector(weak=True).detectAndCompute(gray, None)
        if dw is None or len(kw) == 0:
            return (), None, np.zeros(0, np.float32), min_keypoints > 0
        resp = np.array([k.response for k in kw], np.float32)  # one attribute per keypoint: no array accessor
        strong = resp * np.float32(SIFT_LAYERS) >= np.float32(self.contrast_threshold)
        n_strong = int(strong.sum())
        if n_strong < min_keypoints and len(kw) > n_strong:
            return kw, dw, resp, True  # the retry's result
        idx = np.flatnonzero(strong)
        if len(kw) >= self.max_features:  # OpenCV's retainBest reordered the capped weak detection
            idx = idx[_opencv_order([kw[int(i)] for i in idx])]
        return [kw[int(i)] for i in idx], dw[idx], resp[idx], n_strong < min_keypoints

    def match(self, fa: Features, fb: Features) -> Matches:
        """Mutual nearest neighbours passing the ratio test, one match per keypoint location;
        score = 1 - d1/d2 (M,) float32."""
        for nm, f in (("fa", fa), ("fb", fb)):
            if f.descriptors.ndim != 2 or (len(f) and f.descriptors.shape[1] != SIFT_DIM):
                raise InvalidInputError(
                    f"{nm}.descriptors must be (M, {SIFT_DIM}), got {f.descriptors.shape}"
                )
            if len(f.keypoints) != len(f.descriptors):
                raise InvalidInputError(
                    f"{nm}: {len(f.keypoints)} keypoints but {len(f.descriptors)} descriptors"
                )
        ia, ib, score = mutual_nn_ratio(
            fa.descriptors.astype(np.float32, copy=False),
            fb.descriptors.astype(np.float32, copy=False),
            self.ratio,
        )
        return unique_locations(matches_from_indices(fa, fb, ia, ib, score))
