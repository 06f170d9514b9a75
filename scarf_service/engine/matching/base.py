"""The matcher protocol and the plain data it returns."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass
class Features:
    """Keypoints (M, 2) float32 pixels (x, y) and descriptors (M, D) float32 of one image."""

    keypoints: np.ndarray
    descriptors: np.ndarray

    def __len__(self) -> int:
        return len(self.keypoints)


@dataclass
class Matches:
    """Pixel matches between images a and b: uv_a, uv_b (M, 2) float32 (x, y), score (M,) float32."""

    uv_a: np.ndarray
    uv_b: np.ndarray
    score: np.ndarray

    def __len__(self) -> int:
        return len(self.uv_a)

    def subset(self, mask: np.ndarray) -> Matches:
        return Matches(self.uv_a[mask], self.uv_b[mask], self.score[mask])

    @staticmethod
    def empty() -> Matches:
        return Matches(np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32), np.zeros(0, np.float32))


@runtime_checkable
class Matcher(Protocol):
    """Extracts features once per image, then matches feature sets pairwise."""

    name: str

    def extract(self, image: np.ndarray) -> Features:
        """image: (H, W, 3) uint8 RGB."""
        ...

    def match(self, fa: Features, fb: Features) -> Matches: ...
