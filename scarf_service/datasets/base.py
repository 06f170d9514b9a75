"""The common frame record and the dataset interface shared by every source (synthetic, 7-Scenes, TUM).

A dataset is a lazily loaded sequence of posed RGB(-D) frames: ``frame(i)`` reads or renders one frame
on demand, so a 334-frame sequence never sits in memory. Poses are camera-to-world ``T_world_cam``
(4, 4) float64, metres, OpenCV camera axes.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from scarf_service.engine.types import Frame
from scarf_service.errors import InvalidInputError
from scarf_service.geometry.camera import Camera


@dataclass
class FrameRecord:
    """One frame of a dataset.

    T_world_cam: (4, 4) float64 pose given to the mapper (may be drifted by a simulator).
    image: (H, W, 3) uint8 RGB. depth: (H, W) float32 metres, 0 invalid (sensor or simulated-GFM depth),
    or None. confidence: (H, W) float32 (higher is better) for simulated-GFM depth, else None.
    index: position of the frame in its dataset.
    T_world_cam_gt: (4, 4) ground-truth pose when known. depth_gt: (H, W) float32 exact depth when known.
    """

    keyframe_id: str
    timestamp: float
    camera: Camera
    T_world_cam: np.ndarray
    image: np.ndarray
    depth: np.ndarray | None
    T_world_cam_gt: np.ndarray | None = None
    depth_gt: np.ndarray | None = None
    session: str = "default"
    confidence: np.ndarray | None = None
    index: int = 0

    def to_engine_frame(self) -> Frame:
        """The engine's ``Frame`` (pinhole K of ``camera``; the mapper's pose; depth and confidence).
        Distorted cameras (TUM fr1/fr2) must be rectified first: raises ``InvalidInputError``."""
        if not self.camera.is_pinhole:
            raise InvalidInputError(f"frame {self.keyframe_id}: camera model {self.camera.model!r} with "
                                    "distortion needs rectification before it can become an engine Frame")
        return Frame(keyframe_id=self.keyframe_id, timestamp=self.timestamp, image=self.image,
                     K=self.camera.K, T_world_cam=self.T_world_cam, depth=self.depth,
                     confidence=self.confidence, session=self.session)


@runtime_checkable
class Dataset(Protocol):
    """What every dataset offers. ``gt_surface`` gives (M, 3) float32 world points sampled on the true
    surface (for reconstruction metrics) or None when unknown (real data without a mesh)."""

    name: str

    def __len__(self) -> int: ...

    def __iter__(self) -> Iterator[FrameRecord]: ...

    def frame(self, i: int) -> FrameRecord: ...

    def gt_surface(self) -> np.ndarray | None: ...


class SequenceDataset:
    """Base class with the shared plumbing: subclasses set ``name``, ``camera``, ``timestamps`` (N,),
    ``poses`` (N, 4, 4) (given to the mapper) and ``poses_gt`` (N, 4, 4) or None, and implement
    ``_load(i) -> FrameRecord``. Pose arrays are available without reading any image."""

    name: str
    camera: Camera
    timestamps: np.ndarray
    poses: np.ndarray
    poses_gt: np.ndarray | None

    def __len__(self) -> int:
        return len(self.timestamps)

    def __iter__(self) -> Iterator[FrameRecord]:
        for i in range(len(self)):
            yield self.frame(i)

    def frame(self, i: int) -> FrameRecord:
        """Read / render frame ``i`` (negative indices count from the end)."""
        n = len(self)
        if not isinstance(i, int | np.integer) or not -n <= int(i) < n:
            raise InvalidInputError(f"{self.name}: frame index {i!r} out of range for {n} frames")
        return self._load(int(i) % n)

    def _load(self, i: int) -> FrameRecord:
        raise NotImplementedError

    def gt_surface(self) -> np.ndarray | None:
        return None

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, frames={len(self)})"


def travelled_distance(T_world_cam: np.ndarray) -> np.ndarray:
    """Cumulative camera-centre path length (N,) in metres along poses (N, 4, 4); starts at 0."""
    p = np.asarray(T_world_cam, np.float64)[:, :3, 3]
    steps = np.linalg.norm(np.diff(p, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def check_folder_options(kind: str, start: int, stride: int, frames: int | None, depth: str) -> str:
    """Validate the options every folder loader takes; returns the depth mode ("sensor" or "none")."""
    if stride < 1 or start < 0 or (frames is not None and frames < 1):
        raise InvalidInputError(f"{kind} options need start >= 0, stride >= 1, frames >= 1; got "
                                f"start={start}, stride={stride}, frames={frames}")
    if depth not in ("sensor", "none", "gt"):
        raise InvalidInputError(f"{kind} depth option must be 'sensor' or 'none', got {depth!r}")
    return "none" if depth == "none" else "sensor"
