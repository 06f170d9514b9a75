"""Keyframe features kept between jobs: a per-process LRU in front of a stored blob per keyframe.

The engine extracts a keyframe's features at most once per ``engine.features.feature_signature`` when it is
handed them (``build_submap(..., features=...)``, ``loop_link(..., features_a=...)``); this module finds them
for it: in memory (the same process built the neighbouring submap a moment ago), else in the keyframe's
stored ``features-*.npz`` (another worker, a rebuild after a trajectory update, a loop edge), and stores what
the engine extracted. Stored features name the keyframe's content hash: a replaced keyframe (new image) never
gets the old image's features.
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from threading import Lock
from typing import Any

import numpy as np

from scarf_service.engine.matching.base import Features
from scarf_service.errors import NotFoundError, StorageError
from scarf_service.storage.repository import MapRepository

log = logging.getLogger("scarf.features")
FEATURE_CACHE_BYTES = 96 * 1024 * 1024
"""Bytes of features a process keeps in memory (SIFT, 2000 keypoints: ~1 MiB a keyframe)."""
_Key = tuple[str, str, str, str, str]  # tenant, map, keyframe, content hash, signature


def features_arrays(f: Features) -> dict[str, np.ndarray]:
    """``f`` as named arrays: keypoints (M, 2) float32, descriptors (M, D) float32, image_size (2,) when set."""
    arrays = {"keypoints": np.asarray(f.keypoints, np.float32), "descriptors": np.asarray(f.descriptors, np.float32)}
    size = getattr(f, "image_size", None)
    if size is not None:
        arrays["image_size"] = np.asarray(size, np.int64)
    return arrays


def features_from_arrays(z: Mapping[str, np.ndarray]) -> Features:
    """Inverse of ``features_arrays`` (a LightGlue image size comes back as the ``image_size`` attribute)."""
    f = Features(np.asarray(z["keypoints"], np.float32), np.asarray(z["descriptors"], np.float32))
    if "image_size" in z:
        f.image_size = (int(z["image_size"][0]), int(z["image_size"][1]))  # type: ignore[attr-defined]
    return f


def _nbytes(f: Features) -> int:
    return int(f.keypoints.nbytes + f.descriptors.nbytes)


@dataclass
class FeatureStats:
    """Where features came from in this process: memory, stored blobs, or nowhere (the engine extracted)."""

    memory_hits: int = 0
    stored_hits: int = 0
    misses: int = 0
    saved: int = 0


class KeyframeFeatures:
    """Per-keyframe features of the maps this process works on (see the module docstring)."""

    def __init__(self, repo: MapRepository, max_bytes: int = FEATURE_CACHE_BYTES) -> None:
        self.repo = repo
        self.max_bytes = int(max_bytes)
        self.nbytes = 0
        self.stats = FeatureStats()
        self._d: OrderedDict[_Key, tuple[Features, int]] = OrderedDict()
        self._lock = Lock()

    def _content(self, tenant: str, map_id: str, kf: str) -> str | None:
        try:
            return self.repo.get_keyframe(tenant, map_id, kf).content_hash
        except NotFoundError:
            return None

    def _remember(self, key: _Key, f: Features) -> None:
        size = _nbytes(f)
        with self._lock:
            if key in self._d:
                self._d.move_to_end(key)
                return
            self._d[key] = (f, size)
            self.nbytes += size
            while self._d and self.nbytes > self.max_bytes:
                self.nbytes -= self._d.popitem(last=False)[1][1]

    def load(self, tenant: str, map_id: str, keyframe_ids: Sequence[str], signature: str) -> dict[str, Features]:
        """keyframe id -> features of ``signature`` for those of ``keyframe_ids`` that have them (memory first,
        then the stored blob); the others are missing from the result."""
        out: dict[str, Features] = {}
        for kf in dict.fromkeys(keyframe_ids):
            content = self._content(tenant, map_id, kf)
            if content is None:
                continue
            key = (tenant, map_id, kf, content, signature)
            with self._lock:
                hit = self._d.get(key)
                if hit is not None:
                    self._d.move_to_end(key)
            if hit is not None:
                out[kf] = hit[0]
                self.stats.memory_hits += 1
                continue
            stored = self._stored(tenant, map_id, kf, signature, content)
            if stored is None:
                self.stats.misses += 1
                continue
            out[kf] = stored
            self.stats.stored_hits += 1
            self._remember(key, stored)
        return out

    def _stored(self, tenant: str, map_id: str, kf: str, signature: str, content: str) -> Features | None:
        try:
            got = self.repo.get_keyframe_features(tenant, map_id, kf, signature)
        except (OSError, ValueError, KeyError) as e:  # a damaged blob is extracted again
            log.warning("stored features of %s unreadable (%s): extracting again", kf, e)
            return None
        if got is None:
            return None
        arrays, meta = got
        if meta.get("signature") != signature or meta.get("content_hash") != content:
            return None  # another image (the keyframe was replaced) or a hash collision of the name
        return features_from_arrays(arrays)

    def save(self, tenant: str, map_id: str, features: Mapping[str, Features], signature: str,
             skip: Sequence[str] = ()) -> None:
        """Keep ``features`` (keyframe id -> features of ``signature``) in memory and store those not in
        ``skip`` (the ones ``load`` found). Best effort: a write that fails (storage full) is logged, not raised."""
        known = set(skip)
        for kf, f in features.items():
            content = self._content(tenant, map_id, kf)
            if content is None:
                continue  # the keyframe is gone
            self._remember((tenant, map_id, kf, content, signature), f)
            if kf in known:
                continue
            meta: dict[str, Any] = {"signature": signature, "content_hash": content, "keypoints": len(f)}
            try:
                self.repo.put_keyframe_features(tenant, map_id, kf, signature, features_arrays(f), meta)
            except (StorageError, OSError) as e:  # a cache: the job goes on, a later use extracts again
                log.warning("features of %s not stored (%s)", kf, e)
                continue
            self.stats.saved += 1

    def clear(self) -> None:
        """Forget what this process holds in memory (stored blobs stay)."""
        with self._lock:
            self._d.clear()
            self.nbytes = 0
