"""Microsoft 7-Scenes sequences: ``frame-XXXXXX.{color.jpg, depth.png, pose.txt}``, ``camera-intrinsics.txt``.

Frame number i has timestamp i / 30 s (30 Hz capture). Depth PNGs are uint16 millimetres with 0 and
65535 invalid. The shipped poses are camera-to-world of the *depth* camera (KinectFusion), metres, OpenCV
axes; the colour images come from the Kinect's colour camera, a few cm beside it and slightly rotated
(``SEVENSCENES_T_DEPTH_COLOR``). By default the loader gives each frame the colour camera's pose and the
depth registered onto the colour camera's pixel grid, so that images, depth and poses agree as a robot's
calibrated RGB-D driver would give them. Images are read lazily.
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
#: The colour camera's pose in the depth camera's frame, T_depth_color (X_depth = R X_color + t): t in metres,
#: R from x-y-z Euler angles in degrees. The dataset ships no colour calibration ("not calibrated"); measured
#: here by projecting the near side of the Kinect depth edges into the colour image and maximizing the colour
#: gradient there, on three disjoint sets of 23 frames (every 45th from 0, 12, 21): 2.5-2.8 cm along x (the
#: Kinect v1's colour-IR baseline), a roll of -0.54 deg (all three fits), a tilt of -0.25 deg (or cy = 237.5,
#: equivalent); the fits left f within 2.4 px of 525 and cx within 2 px of 320. Mean colour gradient at the
#: projected depth edges (relative to the image's mean): 1.50-1.53 with the colour camera at the depth
#: camera's centre and orientation, 2.20-2.28 with this transform (translation alone 1.77, rotation alone 1.70).
SEVENSCENES_COLOR_IN_DEPTH_T = (0.025, 0.0, 0.0)
SEVENSCENES_COLOR_IN_DEPTH_EULER_DEG = (-0.25, 0.0, -0.54)
COLOR_EXTRINSICS = ("measured", "none")


def sevenscenes_T_depth_color() -> np.ndarray:
    """The measured colour-to-depth-camera transform T_depth_color (4, 4) (metres, OpenCV axes)."""
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", SEVENSCENES_COLOR_IN_DEPTH_EULER_DEG, degrees=True).as_matrix()
    T[:3, 3] = SEVENSCENES_COLOR_IN_DEPTH_T
    return T


def register_depth(depth: np.ndarray, K_depth: np.ndarray, K_color: np.ndarray, T_depth_color: np.ndarray,
                   shape: tuple[int, int]) -> np.ndarray:
    """Depth (H, W) metres (0 = invalid) of the depth camera (intrinsics ``K_depth`` (3, 3)) -> z-depth on the
    colour camera's grid ``shape`` = (h, w) (intrinsics ``K_color`` (3, 3), pose ``T_depth_color`` (4, 4) in the
    depth camera's frame). Every depth pixel is moved into the colour camera and splatted to the nearest pixel,
    the nearest surface winning; a pixel left empty with at least 5 of its 8 neighbours filled takes the
    nearest of them (the grids differ in scale, so forward splatting leaves such isolated holes). 0 where
    the depth camera sees nothing."""
    d = np.asarray(depth, np.float32)
    h, w = shape
    v, u = np.nonzero(d > 0)
    z = d[v, u].astype(np.float64)
    X = np.linalg.inv(K_depth) @ np.stack([u, v, np.ones_like(u)]).astype(np.float64) * z  # (3, M) depth cam
    T_cd = np.linalg.inv(T_depth_color)
    Xc = T_cd[:3, :3] @ X + T_cd[:3, 3:4]
    front = Xc[2] > 1e-6
    p = K_color @ Xc[:, front]
    uc = np.rint(p[0] / p[2]).astype(np.int64)
    vc = np.rint(p[1] / p[2]).astype(np.int64)
    zc = Xc[2, front]
    ok = (uc >= 0) & (uc < w) & (vc >= 0) & (vc < h)
    uc, vc, zc = uc[ok], vc[ok], zc[ok]
    order = np.argsort(-zc)  # far first: the nearest write wins
    out = np.zeros((h, w), np.float32)
    out[vc[order], uc[order]] = zc[order]
    filled = (out > 0).astype(np.float32)
    count = cv2.boxFilter(filled, -1, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT) - filled
    nearest = cv2.erode(np.where(out > 0, out, np.float32(np.inf)), np.ones((3, 3), np.uint8),
                        borderType=cv2.BORDER_CONSTANT, borderValue=float(np.inf))
    hole = (out == 0) & (count >= 5) & np.isfinite(nearest)
    out[hole] = nearest[hole]
    return out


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
    camera's pixel grid. ``None`` keeps the shipped K for both.
    ``color_extrinsic``: "measured" (default): the frames' poses are the colour camera's,
    T_world_depth @ ``sevenscenes_T_depth_color()``, and the depth is registered onto the colour grid with that
    transform (``register_depth``); "none": the colour camera is taken to sit at the depth camera's centre and
    orientation (the shipped poses unchanged; depth resampled about the same centre, nearest neighbour)."""

    poses_gt: np.ndarray  # always known here (the base allows None)

    def __init__(self, root: str | Path, *, start: int = 0, stride: int = 1, frames: int | None = None,
                 depth: str = "sensor", drift: float = 0.0, seed: int = 0, session: str = "default",
                 color_focal: float | None = SEVENSCENES_COLOR_FOCAL, color_extrinsic: str = "measured") -> None:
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
        if color_extrinsic not in COLOR_EXTRINSICS:
            raise InvalidInputError(f"7-Scenes color_extrinsic must be one of {COLOR_EXTRINSICS}, got "
                                    f"{color_extrinsic!r}")
        self.color_extrinsic = color_extrinsic
        self.T_depth_color = sevenscenes_T_depth_color() if color_extrinsic == "measured" else np.eye(4)
        self._depth_maps = None
        if color_extrinsic == "none" and not np.allclose(Kc, K):
            v, u = np.mgrid[0:H, 0:W].astype(np.float32)
            map_x = (u - Kc[0, 2]) * np.float32(K[0, 0] / Kc[0, 0]) + np.float32(K[0, 2])
            map_y = (v - Kc[1, 2]) * np.float32(K[1, 1] / Kc[1, 1]) + np.float32(K[1, 2])
            self._depth_maps = (map_x.astype(np.float32), map_y.astype(np.float32))
        self.timestamps = self.numbers / SEVENSCENES_FPS
        #: the shipped poses: the depth camera's, camera-to-world (N, 4, 4)
        self.poses_depth_camera = np.stack([read_7scenes_pose(self._path(n, "pose.txt")) for n in self.numbers])
        self.poses_gt = self.poses_depth_camera @ self.T_depth_color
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
            if self.color_extrinsic == "measured":
                depth = register_depth(depth, self.depth_camera.K, self.camera.K, self.T_depth_color,
                                       depth.shape[:2])
            elif self._depth_maps is not None:  # onto the colour camera's grid (z is unchanged: same centre)
                depth = cv2.remap(depth, *self._depth_maps, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                                  borderValue=0.0)
        return FrameRecord(keyframe_id=f"frame-{num:06d}", timestamp=float(self.timestamps[i]),
                           camera=self.camera, T_world_cam=self.poses[i].copy(), image=img, depth=depth,
                           T_world_cam_gt=self.poses_gt[i].copy(), depth_gt=depth, session=self.session,
                           index=i)
