"""Image features as a per-keyframe product: extracted once at the processing grid, then reused.

A keyframe's features depend only on its image, the processing grid ``(w, h)`` it is resized to and the
matcher's settings, not on the batch it is in, its pose or its depth. So the overlap frame that two
consecutive submaps share, a rebuild after a trajectory update (same images, new poses) and a loop edge
between two stored keyframes can all use what one extraction produced. The engine takes and fills a plain
mapping keyframe id -> ``Features`` (``FeatureCache``) for one ``feature_signature``; where the mapping
comes from (memory, a stored blob) is the job layer's business.
"""

from __future__ import annotations

from collections.abc import MutableMapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from scarf_service.engine.matching.base import Features, Matcher
from scarf_service.errors import InvalidInputError

FeatureCache = MutableMapping[str, Features]
"""keyframe id -> its features at the processing grid of one ``feature_signature``."""
FEATURES_FORMAT = 1
"""Bump when what ``extract`` returns changes for the same settings (stored features become stale)."""


def matcher_signature(matcher: Matcher) -> str:
    """The matcher's name and every setting that changes its features (``matcher.signature`` where it has
    one, else its name)."""
    sig = getattr(matcher, "signature", None)
    return str(sig) if sig else str(matcher.name)


def extraction_size(matcher: Matcher | None, size: tuple[int, int], max_side: int = 0) -> tuple[int, int]:
    """The image size ``(w, h)`` pixels that ``matcher`` extracts the features of a processing grid ``size = (w, h)``
    at: the grid itself, or, for a matcher that allows it (``rescalable``, SIFT) and ``max_side`` > 0 below the
    grid's long side, the grid scaled to that long side (both sides by the same factor, rounded)."""
    w, h = int(size[0]), int(size[1])
    if matcher is None or not getattr(matcher, "rescalable", False) or max_side <= 0 or max(w, h) <= max_side:
        return w, h
    s = max_side / max(w, h)
    return max(1, round(w * s)), max(1, round(h * s))


def feature_signature(matcher: Matcher, size: tuple[int, int], extract: tuple[int, int] | None = None) -> str:
    """What a keyframe's stored features are valid for: format, matcher settings, the processing grid
    ``size = (w, h)`` pixels and, where it differs, the size ``extract`` they were extracted at
    (``extraction_size``). Any change (another matcher, more keypoints, another processing or feature
    resolution) gives another signature, so features of the old one are never used."""
    w, h = int(size[0]), int(size[1])
    if w <= 0 or h <= 0:
        raise InvalidInputError(f"feature grid size must be positive (w, h), got {size}")
    at = "" if extract is None or tuple(extract) == (w, h) else f"|at{int(extract[0])}x{int(extract[1])}"
    return f"v{FEATURES_FORMAT}|{matcher_signature(matcher)}|{w}x{h}{at}"


def feature_plan(matcher: Matcher, size: tuple[int, int], max_side: int = 0) -> tuple[tuple[int, int], str]:
    """Where and under which name a keyframe's features are made for a processing grid ``size = (w, h)`` pixels:
    ``(extraction_size, feature_signature)``. The one place the job layer and the pipeline derive both, so that
    features stored by one are found by the other."""
    at = extraction_size(matcher, size, max_side)
    return at, feature_signature(matcher, size, at)


def extract_at(matcher: Matcher, image: np.ndarray, extract: tuple[int, int] | None = None) -> Features:
    """``matcher.extract`` of ``image`` (h, w, 3) uint8, or, where ``extract = (w', h')`` differs from its size (a
    ``rescalable`` matcher: ``extraction_size``), the matcher's ``extract_resized``: keypoints in ``image``'s
    pixels."""
    h, w = image.shape[:2]
    if extract is None or (int(extract[0]), int(extract[1])) == (w, h):
        return matcher.extract(image)
    if not getattr(matcher, "rescalable", False):
        raise InvalidInputError(f"matcher {matcher.name} extracts at the processing grid only, not at {extract}")
    return matcher.extract_resized(image, (int(extract[0]), int(extract[1])))  # type: ignore[attr-defined]


@dataclass
class FeatureUse:
    """Which keyframes' features were extracted here and which came from the cache."""

    extracted: list[str] = field(default_factory=list)
    reused: list[str] = field(default_factory=list)

    def summary(self) -> dict[str, int]:
        return {"extracted": len(self.extracted), "reused": len(self.reused)}


def frame_features(keyframe_ids: Sequence[str], images: np.ndarray | Sequence[np.ndarray], matcher: Matcher,
                   cache: FeatureCache | None = None, extract: tuple[int, int] | None = None
                   ) -> tuple[list[Features], FeatureUse]:
    """Features of each frame: from ``cache`` where it has the keyframe, else ``matcher.extract`` of the image at
    ``extract = (w, h)`` (``extract_at``; None: as it is), then added to ``cache``. images: (N, h, w, 3) uint8 RGB
    at the grid the cache's signature names. A keyframe id that appears twice is extracted once. Returns (features
    per frame, what was reused)."""
    if len(keyframe_ids) != len(images):
        raise InvalidInputError(f"{len(keyframe_ids)} keyframe ids for {len(images)} images")
    store: FeatureCache = {} if cache is None else cache
    use = FeatureUse()
    out: list[Features] = []
    for kf, image in zip(keyframe_ids, images, strict=True):
        f = store.get(kf)
        if f is None:
            f = extract_at(matcher, image, extract)
            store[kf] = f
            use.extracted.append(kf)
        else:
            use.reused.append(kf)
        out.append(f)
    return out, use
