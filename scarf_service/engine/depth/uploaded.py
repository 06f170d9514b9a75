"""The ``uploaded`` depth backend: client-supplied depth (e.g. an RGB-D sensor) on the images' grid."""

from __future__ import annotations

import numpy as np

from scarf_service.engine.depth.base import DepthPrediction
from scarf_service.engine.resize import resize_confidence, resize_depth
from scarf_service.errors import InvalidInputError


def _check_batch(images: np.ndarray, K: np.ndarray) -> tuple[int, int, int]:
    if images.ndim != 4 or images.shape[-1] != 3:
        raise InvalidInputError(f"images must be (N, h, w, 3), got shape {images.shape}")
    n, h, w = images.shape[:3]
    if np.shape(K) != (n, 3, 3):
        raise InvalidInputError(f"K must be ({n}, 3, 3), got shape {np.shape(K)}")
    return n, h, w


class UploadedDepth:
    """Pass the client's depth through, resized (nearest, invalid-aware) to the images' (h, w) grid.

    ``depth`` (N, H0, W0) metres at any resolution (0 / non-finite = invalid); ``confidence``
    (N, H1, W1) optional (default 1 where depth is valid), also resized to (h, w) and set to 0 where
    the depth is invalid. The depth must describe the same field of view as the image (the usual
    registered RGB-D case); ``K`` is returned unchanged since it already belongs to the images' grid.
    """

    name = "uploaded"

    def predict(
        self,
        images: np.ndarray,
        K: np.ndarray,
        T_world_cam: np.ndarray | None,
        *,
        depth: np.ndarray | None = None,
        confidence: np.ndarray | None = None,
    ) -> DepthPrediction:
        """Depth (N, h, w) float32 metres and confidence (N, h, w) float32 on the images' grid."""
        n, h, w = _check_batch(images, K)
        if depth is None:
            raise InvalidInputError("depth source 'uploaded' needs client-supplied depth, got none")
        depth = np.asarray(depth)
        if depth.ndim != 3 or depth.shape[0] != n:
            raise InvalidInputError(
                f"uploaded depth must be ({n}, H, W) for {n} images, got shape {depth.shape}"
            )
        d = resize_depth(depth, (w, h))
        valid = d > 0
        if confidence is None:
            c = valid.astype(np.float32)
        else:
            confidence = np.asarray(confidence)
            if confidence.ndim != 3 or confidence.shape[0] != n:
                raise InvalidInputError(
                    f"uploaded confidence must be ({n}, H, W) for {n} images, got shape {confidence.shape}"
                )
            c = np.where(valid, resize_confidence(confidence, (w, h)), np.float32(0.0)).astype(np.float32)
        diagnostics = {
            "backend": self.name,
            "input_size": [int(depth.shape[2]), int(depth.shape[1])],
            "valid_fraction": float(valid.mean()),
        }
        return DepthPrediction(
            depth=np.ascontiguousarray(d, dtype=np.float32),
            confidence=np.ascontiguousarray(c, dtype=np.float32),
            K=np.array(K, dtype=np.float64),
            sky=None,
            diagnostics=diagnostics,
        )
