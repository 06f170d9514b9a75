"""Microsoft 7-Scenes sequences: ``frame-XXXXXX.{color.jpg, depth.png, pose.txt}``, ``camera-intrinsics.txt``.

Frame number i has timestamp i / 30 s (30 Hz capture). Depth PNGs are uint16 millimetres with 0 and
65535 invalid. Poses are camera-to-world (KinectFusion), metres, OpenCV axes. Images are read lazily.
There is no GT mesh: ``gt_surface()`` is None and ``depth_gt`` is the sensor depth (the dataset's own
reference); build GT points with ``eval.recon.backproject_frames(depth, K, poses_gt)``.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from scarf_service.datasets.base import FrameRecord, SequenceDataset, check_folder_options
from scarf_service.errors import InvalidInputError
from scarf_service.geometry.camera import Camera
from scarf_service.io.trajectory import read_7scenes_pose

SEVENSCENES_FPS = 30.0
SEVENSCENES_DEPTH_SCALE = 1000.0  # uint16 units per metre
SEVENSCENES_DEPTH_INVALID = 65535
#: Focal length (px) of the Kinect v1 colour camera. The shipped ``camera-intrinsics.txt`` (f = 585) is the
#: depth camera's; with it the colour images disagree with the metric poses by ~10 % in scale: plane-sweep
#: MVS on the colour images comes out ~9 % too far (~0 with 525) and the frame-scale optimization pulls
#: clean Kinect depth up by 5-9 % (~0 with 525), both measured on this sequence.
SEVENSCENES_COLOR_FOCAL = 525.0


def is_7scenes_folder(path: str | Path) -> bool:
    p = Path(path)
    return p.is_dir() and (p / "camera-intrinsics.txt").is_file() and any(p.glob("frame-*.color.*"))


def read_rgb(path: Path) -> np.ndarray:
    """Colour image -> (H, W, 3) uint8 RGB."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InvalidInputError(f"cannot read image {path}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_depth_png(path: Path, scale: float, invalid: int | None = None) -> np.ndarray:
    """uint16 depth PNG -> (H, W) float32 metres (0 invalid)."""
    d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if d is None or d.ndim != 2:
        raise InvalidInputError(f"cannot read a single-channel depth image {path}")
    d = d.astype(np.float32)
    if invalid is not None:
        d[d == invalid] = 0.0
    return d / np.float32(scale)


class SevenScenesDataset(SequenceDataset):
    """A 7-Scenes folder. ``start``/``stride``/``frames`` select from the sorted available frames
    (``frames=None``: all). ``depth``: "sensor" (Kinect depth, also ``depth_gt``) or "none".
    ``drift`` (m per metre) > 0 gives drifted mapper poses (``sim.drift``), GT in ``T_world_cam_gt``.
    ``color_focal``: the colour camera's focal length (px); the sensor depth is resampled onto the colour
    camera's pixel grid (same centre and orientation, nearest neighbour; pixels the depth camera does not see
    are 0). ``None`` keeps the shipped K for both."""

    poses_gt: np.ndarray  # always known here (the base allows None)

    def __init__(self, root: str | Path, *, start: int = 0, stride: int = 1, frames: int | None = None,
                 depth: str = "sensor", drift: float = 0.0, seed: int = 0, session: str = "default",
                 color_focal: float | None = SEVENSCENES_COLOR_FOCAL) -> None:
        self.root = Path(root)
        if not is_7scenes_folder(self.root):
            raise InvalidInputError(f"{self.root} is not a 7-Scenes folder (needs camera-intrinsics.txt and "
                                    "frame-XXXXXX.color.jpg)")
        depth_mode = check_folder_options("7-Scenes", start, stride, frames, depth)
        self.name = f"7scenes:{self.root.name}"
        self.session = session
        self.depth_mode = depth_mode
        K = np.loadtxt(self.root / "camera-intrinsics.txt")
        if K.shape != (3, 3):
            raise InvalidInputError(f"{self.root}/camera-intrinsics.txt must hold a 3x3 matrix, got {K.shape}"
                                    )
        colors = sorted(self.root.glob("frame-*.color.*"))
        nums = np.array([int(f.name.split(".")[0].split("-")[1]) for f in colors])
        order = np.argsort(nums)
        sel = order[start::stride]
        if frames is not None:
            sel = sel[:frames]
        if len(sel) == 0:
            raise InvalidInputError(f"{self.root}: no frames selected (start={start}, stride={stride})")
        self._color = [colors[k] for k in sel]
        self.numbers = nums[sel]
        first = read_rgb(self._color[0])
        H, W = first.shape[:2]
        self.depth_camera = Camera.pinhole(K, W, H)
        Kc = K.copy()
        if color_focal is not None:
            if not (np.isfinite(color_focal) and color_focal > 0):
                raise InvalidInputError(f"7-Scenes color_focal must be a positive focal length, got {color_focal}")
            Kc[0, 0] = Kc[1, 1] = float(color_focal)
        self.camera = Camera.pinhole(Kc, W, H)
        self._depth_maps = None
        if not np.allclose(Kc, K):
            v, u = np.mgrid[0:H, 0:W].astype(np.float32)
            map_x = (u - Kc[0, 2]) * np.float32(K[0, 0] / Kc[0, 0]) + np.float32(K[0, 2])
            map_y = (v - Kc[1, 2]) * np.float32(K[1, 1] / Kc[1, 1]) + np.float32(K[1, 2])
            self._depth_maps = (map_x.astype(np.float32), map_y.astype(np.float32))
        self.timestamps = self.numbers / SEVENSCENES_FPS
        self.poses_gt = np.stack([read_7scenes_pose(self._path(n, "pose.txt")) for n in self.numbers])
        if drift > 0:
            from scarf_service.sim.drift import simulate_drift

            self.poses = simulate_drift(self.poses_gt, seed=seed, trans_sigma=drift)
        else:
            self.poses = self.poses_gt.copy()

    def _path(self, num: int, suffix: str) -> Path:
        return self.root / f"frame-{int(num):06d}.{suffix}"

    def _load(self, i: int) -> FrameRecord:
        num = int(self.numbers[i])
        img = read_rgb(self._color[i])
        depth = None
        if self.depth_mode == "sensor":
            depth = read_depth_png(self._path(num, "depth.png"), SEVENSCENES_DEPTH_SCALE,
                                   SEVENSCENES_DEPTH_INVALID)
            if self._depth_maps is not None:  # onto the colour camera's grid (z is unchanged: same centre)
                depth = cv2.remap(depth, *self._depth_maps, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                                  borderValue=0.0)
        return FrameRecord(keyframe_id=f"frame-{num:06d}", timestamp=float(self.timestamps[i]),
                           camera=self.camera, T_world_cam=self.poses[i].copy(), image=img, depth=depth,
                           T_world_cam_gt=self.poses_gt[i].copy(), depth_gt=depth, session=self.session,
                           index=i)
