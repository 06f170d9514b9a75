"""The depth-model protocol every backend implements."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass
class DepthPrediction:
    """Per-frame depth for a batch at processing resolution.

    depth: (N, h, w) float32 z-depth, metres (the units of the input poses when poses were given;
    0 = invalid). confidence: (N, h, w) float32, higher is better, 0 = invalid.
    K: (N, 3, 3) float64 intrinsics of the (h, w) grid. sky: (N, h, w) bool or None.
    """

    depth: np.ndarray
    confidence: np.ndarray
    K: np.ndarray
    sky: np.ndarray | None = None
    diagnostics: dict = field(default_factory=dict)


@runtime_checkable
class DepthModel(Protocol):
    """A depth backend. ``images`` (N, h, w, 3) uint8 RGB at processing resolution, ``K`` (N, 3, 3),
    ``T_world_cam`` (N, 4, 4) camera-to-world poses in metres or None (pose-free inference).
    ``depth``/``confidence`` (N, h, w) carry client-supplied measurements (used by ``uploaded``).
    Returns depth on the same (h, w) grid as ``images``."""

    name: str

    def predict(
        self,
        images: np.ndarray,
        K: np.ndarray,
        T_world_cam: np.ndarray | None,
        *,
        depth: np.ndarray | None = None,
        confidence: np.ndarray | None = None,
    ) -> DepthPrediction: ...
