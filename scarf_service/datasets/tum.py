"""TUM RGB-D sequences (``rgb.txt``, ``depth.txt``, ``groundtruth.txt`` + ``rgb/``, ``depth/``).

Association: every RGB frame takes the nearest depth image and the nearest ground-truth pose within
``max_dt`` (0.02 s, as TUM's ``associate.py``); frames without both are dropped. Depth PNGs are uint16
with 5000 units per metre (0 invalid). Intrinsics come from the folder name (``freiburg1/2/3``, the
values published with the dataset; fr1/fr2 colour images are distorted: model ``opencv``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from scarf_service.datasets.base import FrameRecord, SequenceDataset, check_folder_options
from scarf_service.datasets.sevenscenes import read_depth_png, read_rgb
from scarf_service.errors import InvalidInputError
from scarf_service.geometry.camera import Camera
from scarf_service.io.trajectory import read_tum

TUM_DEPTH_SCALE = 5000.0
TUM_MAX_DT = 0.02
#: (fx, fy, cx, cy, (k1, k2, p1, p2, k3)) of the colour cameras, from the TUM RGB-D documentation.
TUM_INTRINSICS: dict[str, tuple[float, float, float, float, tuple[float, ...]]] = {
    "fr1": (517.3, 516.5, 318.6, 255.3, (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "fr2": (520.9, 521.0, 325.1, 249.7, (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "fr3": (535.4, 539.2, 320.1, 247.6, ()),
}
#: ROS default intrinsics, used when the folder name names no Freiburg camera.
TUM_DEFAULT = (525.0, 525.0, 319.5, 239.5, ())


def is_tum_folder(path: str | Path) -> bool:
    p = Path(path)
    return p.is_dir() and all((p / f).is_file() for f in ("rgb.txt", "depth.txt", "groundtruth.txt"))


def tum_camera(folder_name: str, width: int = 640, height: int = 480) -> Camera:
    """Colour camera of a TUM sequence from its folder name (``rgbd_dataset_freiburg1_xyz`` -> fr1)."""
    name = folder_name.lower()
    for key, long in (("fr1", "freiburg1"), ("fr2", "freiburg2"), ("fr3", "freiburg3")):
        if long in name or key in name:
            fx, fy, cx, cy, dist = TUM_INTRINSICS[key]
            break
    else:
        fx, fy, cx, cy, dist = TUM_DEFAULT
    return Camera("opencv" if dist else "pinhole", width, height, fx, fy, cx, cy, dist)


def read_file_list(path: Path) -> tuple[np.ndarray, list[str]]:
    """TUM ``timestamp filename`` list -> (timestamps (N,), file names). Raises with the line number."""
    ts: list[float] = []
    names: list[str] = []
    for ln, raw in enumerate(path.read_text().splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        if len(parts) < 2:
            raise InvalidInputError(f"{path}: line {ln}: expected 'timestamp filename'")
        try:
            ts.append(float(parts[0]))
        except ValueError:
            raise InvalidInputError(f"{path}: line {ln}: timestamp {parts[0]!r} is not a number") from None
        names.append(parts[1])
    return np.asarray(ts, np.float64), names


def associate_nearest(query: np.ndarray, ref: np.ndarray, max_dt: float) -> np.ndarray:
    """For each query time (N,) the index of the nearest reference time (M,, sorted), -1 beyond ``max_dt``."""
    if len(ref) == 0:
        return np.full(len(query), -1)
    j = np.clip(np.searchsorted(ref, query), 1, max(len(ref) - 1, 1))
    j0 = np.clip(j - 1, 0, len(ref) - 1)
    j1 = np.clip(j, 0, len(ref) - 1)
    best = np.where(np.abs(ref[j0] - query) <= np.abs(ref[j1] - query), j0, j1)
    return np.where(np.abs(ref[best] - query) <= max_dt, best, -1)


class TUMDataset(SequenceDataset):
    """A TUM RGB-D folder. Options as for 7-Scenes: ``start``, ``stride``, ``frames``, ``depth``
    ("sensor" | "none"), ``drift``, ``seed``; plus ``max_dt`` for association."""

    poses_gt: np.ndarray  # always known here (the base allows None)

    def __init__(self, root: str | Path, *, start: int = 0, stride: int = 1, frames: int | None = None,
                 depth: str = "sensor", drift: float = 0.0, seed: int = 0, max_dt: float = TUM_MAX_DT,
                 session: str = "default") -> None:
        self.root = Path(root)
        if not is_tum_folder(self.root):
            raise InvalidInputError(
                f"{self.root} is not a TUM RGB-D folder (needs rgb.txt, depth.txt, groundtruth.txt)")
        depth_mode = check_folder_options("TUM", start, stride, frames, depth)
        self.name = f"tum:{self.root.name}"
        self.session = session
        self.depth_mode = depth_mode
        t_rgb, f_rgb = read_file_list(self.root / "rgb.txt")
        t_dep, f_dep = read_file_list(self.root / "depth.txt")
        t_gt, T_gt = read_tum(self.root / "groundtruth.txt")
        od, og = np.argsort(t_dep), np.argsort(t_gt)
        t_dep, f_dep = t_dep[od], [f_dep[k] for k in od]
        t_gt, T_gt = t_gt[og], T_gt[og]
        jd = associate_nearest(t_rgb, t_dep, max_dt)
        jg = associate_nearest(t_rgb, t_gt, max_dt)
        keep = np.flatnonzero((jd >= 0) & (jg >= 0))[start::stride]
        if frames is not None:
            keep = keep[:frames]
        if len(keep) == 0:
            raise InvalidInputError(
                f"{self.root}: no RGB frame has both depth and ground truth within {max_dt} s")
        self._rgb = [self.root / f_rgb[k] for k in keep]
        self._depth = [self.root / f_dep[jd[k]] for k in keep]
        self.timestamps = t_rgb[keep]
        self.poses_gt = T_gt[jg[keep]]
        H, W = read_rgb(self._rgb[0]).shape[:2]
        self.camera = tum_camera(self.root.name, W, H)
        if drift > 0:
            from scarf_service.sim.drift import simulate_drift

            self.poses = simulate_drift(self.poses_gt, seed=seed, trans_sigma=drift)
        else:
            self.poses = self.poses_gt.copy()

    def _load(self, i: int) -> FrameRecord:
        img = read_rgb(self._rgb[i])
        depth = read_depth_png(self._depth[i], TUM_DEPTH_SCALE) if self.depth_mode == "sensor" else None
        return FrameRecord(keyframe_id=self._rgb[i].stem, timestamp=float(self.timestamps[i]),
                           camera=self.camera, T_world_cam=self.poses[i].copy(), image=img, depth=depth,
                           T_world_cam_gt=self.poses_gt[i].copy(), depth_gt=depth, session=self.session,
                           index=i)
