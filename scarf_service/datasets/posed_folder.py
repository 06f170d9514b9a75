"""The robot-side folder of the README: ``rgb/<n>.jpg`` (or ``.png``), optionally ``depth/<n>.png`` (16-bit,
``depth_scale`` units per metre, default 1000 = millimetres, 0 invalid), ``poses.tum`` (line ``n`` — comments and
blank lines aside — is the camera-to-world pose of frame ``n``: ``timestamp tx ty tz qx qy qz qw``) and
``camera.json`` (the keyframe ``camera`` object of the API: ``model``, ``width``, ``height``, ``fx``, ``fy``, ``cx``,
``cy``, optional ``distortion``).

Keyframe ids are ``kf-<n>`` with six digits, as in the README's curl walkthrough, so a folder replayed by
``scarf replay`` and one sent with curl name the same keyframes. The poses are SLAM poses: there is no ground
truth (``poses_gt`` is None).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from scarf_service.datasets.base import FrameRecord, SequenceDataset, check_folder_options
from scarf_service.datasets.sevenscenes import read_depth_png, read_rgb
from scarf_service.errors import InvalidInputError
from scarf_service.geometry.camera import Camera
from scarf_service.io.trajectory import read_tum

POSED_FOLDER_OPTIONS = {"start", "stride", "frames", "depth", "session", "depth_scale"}


def is_posed_folder(path: str | Path) -> bool:
    p = Path(path)
    return (p / "poses.tum").is_file() and (p / "rgb").is_dir()


def _image_path(folder: Path, n: int, exts: tuple[str, ...]) -> Path | None:
    for ext in exts:
        p = folder / f"{n}{ext}"
        if p.is_file():
            return p
    return None


class PosedFolderDataset(SequenceDataset):
    """A folder of posed keyframes (see the module docstring). Options: ``start``, ``stride``, ``frames``,
    ``depth`` ("sensor": the folder's ``depth/`` when present | "none"), ``session``, ``depth_scale``."""

    def __init__(self, root: str | Path, *, start: int = 0, stride: int = 1, frames: int | None = None,
                 depth: str = "sensor", session: str = "default", depth_scale: float = 1000.0) -> None:
        self.root = Path(root)
        if not is_posed_folder(self.root):
            raise InvalidInputError(f"{self.root} is not a posed-keyframe folder (needs rgb/ and poses.tum)")
        depth_mode = check_folder_options("posed folder", start, stride, frames, depth)
        if not depth_scale > 0:
            raise InvalidInputError(f"posed folder {self.root}: depth_scale must be above 0, got {depth_scale}")
        cam_file = self.root / "camera.json"
        if not cam_file.is_file():
            raise InvalidInputError(f"posed folder {self.root}: camera.json is missing (the intrinsics: "
                                    '{"model": "pinhole", "width": W, "height": H, "fx": .., "fy": .., "cx": .., '
                                    '"cy": ..})')
        try:
            self.camera = Camera.from_dict(json.loads(cam_file.read_text()))
        except (ValueError, KeyError, TypeError) as e:
            raise InvalidInputError(f"{cam_file}: not a camera object ({type(e).__name__}: {e})") from None
        stamps, poses = read_tum(self.root / "poses.tum")
        idx = np.arange(len(stamps))[start::stride]
        if frames is not None:
            idx = idx[:frames]
        self._rgb: list[Path] = []
        self._depth: list[Path | None] = []
        for n in idx.tolist():
            rgb = _image_path(self.root / "rgb", n, (".jpg", ".jpeg", ".png"))
            if rgb is None:
                raise InvalidInputError(f"posed folder {self.root}: poses.tum has a pose {n} but there is no "
                                        f"rgb/{n}.jpg or rgb/{n}.png")
            self._rgb.append(rgb)
            self._depth.append(_image_path(self.root / "depth", n, (".png",)) if depth_mode == "sensor" else None)
        if not self._rgb:
            raise InvalidInputError(f"posed folder {self.root}: no frames (poses.tum has {len(stamps)} poses)")
        self.name = f"folder:{self.root.name}"
        self.session = session
        self.depth_scale = float(depth_scale)
        self._numbers = idx.tolist()
        self.timestamps = stamps[idx]
        self.poses = poses[idx]
        self.poses_gt = None

    def _load(self, i: int) -> FrameRecord:
        img = read_rgb(self._rgb[i])
        if img.shape[:2] != (self.camera.height, self.camera.width):
            raise InvalidInputError(f"{self._rgb[i]}: {img.shape[1]}x{img.shape[0]} pixels, camera.json says "
                                    f"{self.camera.width}x{self.camera.height}")
        dpath = self._depth[i]
        depth = read_depth_png(dpath, self.depth_scale) if dpath is not None else None
        return FrameRecord(keyframe_id=f"kf-{self._numbers[i]:06d}", timestamp=float(self.timestamps[i]),
                           camera=self.camera, T_world_cam=self.poses[i].copy(), image=img, depth=depth,
                           session=self.session, index=i)
