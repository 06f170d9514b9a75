"""Plain data passed between the engine's stages (dataclasses of numpy arrays)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Frame:
    """One posed keyframe as the engine sees it: already rectified to a pinhole image.

    image: (H, W, 3) uint8 RGB. K: (3, 3) float64 pinhole intrinsics of ``image``.
    T_world_cam: (4, 4) float64 camera-to-world pose, metres, OpenCV axes.
    depth: (H, W) float32 client-supplied z-depth in metres (0 = invalid) or None.
    confidence: (H, W) float32 client-supplied confidence (higher is better) or None.
    """

    keyframe_id: str
    timestamp: float
    image: np.ndarray
    K: np.ndarray
    T_world_cam: np.ndarray
    depth: np.ndarray | None = None
    confidence: np.ndarray | None = None
    session: str = "default"


@dataclass
class Submap:
    """A fused, scale-consistent local point cloud of a batch of keyframes.

    Points live in the anchor (middle) keyframe's camera frame; the world point of ``p`` is
    ``t_anchor + scale * R_anchor @ p`` with ``T_world_anchor`` the anchor's *current* pose.

    points: (P, 3) float32 metres (anchor frame, before ``scale``). colors: (P, 3) uint8 RGB.
    confidence: (P,) float32 (summed over fused observations).
    pixel_index: (N, h, w) int32, for each frame pixel the index of the point it produced or was
    fused into, -1 where none. depth / depth_confidence: (N, h, w) float32 scaled depth (metres) and
    confidence at processing resolution. K: (N, 3, 3) intrinsics at processing resolution.
    T_world_cam: (N, 4, 4) the frames' poses when the submap was built.
    frame_scales: (N,) solved per-frame depth scales. timings: stage -> seconds.
    """

    submap_id: str
    keyframe_ids: list[str]
    anchor_keyframe_id: str
    T_world_anchor: np.ndarray
    points: np.ndarray
    colors: np.ndarray
    confidence: np.ndarray
    pixel_index: np.ndarray
    depth: np.ndarray
    depth_confidence: np.ndarray
    K: np.ndarray
    T_world_cam: np.ndarray
    frame_scales: np.ndarray
    scale: float = 1.0
    session: str = "default"
    timings: dict[str, float] = field(default_factory=dict)
    diagnostics: dict = field(default_factory=dict)

    @property
    def anchor_index(self) -> int:
        return self.keyframe_ids.index(self.anchor_keyframe_id)

    def world_points(self, T_world_anchor: np.ndarray | None = None, scale: float | None = None) -> np.ndarray:
        """Points (P, 3) float32 in the world frame for the given (default: stored) anchor pose and scale."""
        T = self.T_world_anchor if T_world_anchor is None else T_world_anchor
        s = self.scale if scale is None else scale
        R = (s * T[:3, :3]).astype(np.float32)
        return self.points @ R.T + T[:3, 3].astype(np.float32)
