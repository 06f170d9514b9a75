"""Loop-closure edges between submaps (ScaRF method step 9).

When the SLAM system closes a loop it sends an updated trajectory; the two loop-closure frames live in
two (usually distant) submaps. Feature matches between those frames, verified against the frames' new
poses (epipolar Sampson distance, plus depth-interval transfer when the submaps' depth is given), are
turned into 3-D correspondences between the submaps through each frame's ``pixel_index`` row: a
``SubmapLink(kind="loop")`` for the submap scale optimization.
"""

from __future__ import annotations

import numpy as np

from scarf_service.engine.matching.base import Features, Matcher, Matches
from scarf_service.engine.matching.verify import verify_matches
from scarf_service.engine.submap_scale import SubmapLink
from scarf_service.engine.types import Submap
from scarf_service.errors import InvalidInputError
from scarf_service.geometry.projection import sample_nearest
from scarf_service.geometry.se3 import relative_pose, rotation_angle

#: Verified matches needed for a loop edge (the authors' configuration).
MIN_LOOP_INLIERS = 30
#: Loop candidate limits (the authors' configuration): distance (m), view angle (deg), time apart (s).
LOOP_MAX_DISTANCE = 3.0
LOOP_MAX_ANGLE_DEG = 30.0
LOOP_MIN_DT = 5.0


def is_loop_candidate(T_world_a: np.ndarray, T_world_b: np.ndarray, time_a: float, time_b: float, *,
                      max_distance: float = LOOP_MAX_DISTANCE, max_angle_deg: float = LOOP_MAX_ANGLE_DEG,
                      min_dt: float = LOOP_MIN_DT) -> bool:
    """Whether two frames (poses (4, 4), timestamps in s) may close a loop: camera centres within
    ``max_distance`` m, viewing directions within ``max_angle_deg``, at least ``min_dt`` s apart."""
    T = relative_pose(T_world_a, T_world_b)
    return bool(np.linalg.norm(T[:3, 3]) <= max_distance
                and np.rad2deg(rotation_angle(T[:3, :3])) <= max_angle_deg
                and abs(time_b - time_a) >= min_dt)


def _to_grid(uv: np.ndarray, image_shape: tuple[int, int], grid_shape: tuple[int, int]) -> np.ndarray:
    """Pixel coordinates (M, 2) of an image of ``image_shape`` (h, w) -> the pixel grid of ``grid_shape``."""
    if image_shape == grid_shape:
        return uv
    sx = grid_shape[1] / image_shape[1]
    sy = grid_shape[0] / image_shape[0]
    return np.stack([(uv[:, 0] + 0.5) * sx - 0.5, (uv[:, 1] + 0.5) * sy - 0.5], axis=1).astype(np.float32)


def _frame_index(sub: Submap, idx: int, name: str) -> int:
    n = len(sub.keyframe_ids)
    if not -n <= idx < n:
        raise InvalidInputError(f"{name} = {idx} out of range for submap {sub.submap_id!r} with {n} frames")
    return idx % n


def loop_link(sub_a: Submap, frame_idx_a: int, sub_b: Submap, frame_idx_b: int, image_a: np.ndarray,
              image_b: np.ndarray, T_world_a: np.ndarray, T_world_b: np.ndarray, matcher: Matcher, *,
              min_inliers: int = MIN_LOOP_INLIERS, epipolar_px: float = 2.0, use_depth: bool = True,
              scale_a: float | None = None, scale_b: float | None = None, features_a: Features | None = None,
              features_b: Features | None = None) -> tuple[SubmapLink | None, str]:
    """A loop edge between the submaps holding the two loop-closure frames, or (None, why).

    sub_a / frame_idx_a: the submap and the frame's index in it (likewise b). image_a, image_b: the
    frames' stored RGB images (h, w, 3) uint8, ideally at processing resolution (other sizes are mapped
    onto the ``pixel_index`` grid). T_world_a, T_world_b: the frames' *new* camera-to-world poses
    (4, 4). matcher: any ``Matcher``. Matches are verified with these poses (Sampson distance below
    ``epipolar_px`` pixels; with ``use_depth``, also the submaps' depth of those frames times their
    scale (default: the submaps' stored scales), within verify_matches' tolerance). Each verified match
    gives the point its pixel produced in each submap; pairs are deduplicated. At least ``min_inliers``
    are needed. features_a / features_b: the frames' features already extracted from ``image_a`` / ``image_b``
    (``engine.features``: a keyframe's stored features); None: extracted here.
    """
    if min_inliers < 1:
        raise InvalidInputError(f"min_inliers must be >= 1, got {min_inliers}")
    if sub_a.submap_id == sub_b.submap_id:
        return None, f"both loop frames are in submap {sub_a.submap_id!r}: no edge between submaps"
    ia = _frame_index(sub_a, frame_idx_a, "frame_idx_a")
    ib = _frame_index(sub_b, frame_idx_b, "frame_idx_b")
    grid_a = sub_a.pixel_index[ia]
    grid_b = sub_b.pixel_index[ib]
    K_a = np.asarray(sub_a.K[ia], np.float64)
    K_b = np.asarray(sub_b.K[ib], np.float64)

    fa = matcher.extract(image_a) if features_a is None else features_a
    fb = matcher.extract(image_b) if features_b is None else features_b
    m = matcher.match(fa, fb)
    n_raw = len(m)
    if n_raw < min_inliers:
        return None, f"too few matches: {n_raw} < {min_inliers}"
    m = Matches(_to_grid(m.uv_a, image_a.shape[:2], grid_a.shape),
                _to_grid(m.uv_b, image_b.shape[:2], grid_b.shape), m.score)
    depth_a = depth_b = None
    if use_depth:
        s_a = sub_a.scale if scale_a is None else scale_a
        s_b = sub_b.scale if scale_b is None else scale_b
        depth_a = np.asarray(sub_a.depth[ia], np.float32) * np.float32(s_a)
        depth_b = np.asarray(sub_b.depth[ib], np.float32) * np.float32(s_b)
    verified, stats = verify_matches(m, K_a, K_b, T_world_a, T_world_b, depth_a, depth_b,
                                     epipolar_px=epipolar_px)
    if len(verified) < min_inliers:
        return None, f"too few verified inliers: {len(verified)} < {min_inliers} (of {n_raw} matches)"

    pa, ok_a = sample_nearest(grid_a, verified.uv_a)
    pb, ok_b = sample_nearest(grid_b, verified.uv_b)
    ok = ok_a & ok_b & (pa >= 0) & (pb >= 0)
    pairs = np.unique(np.stack([pa[ok], pb[ok]], axis=1).astype(np.int64), axis=0)
    if len(pairs) < min_inliers:
        return None, (f"too few verified inliers with a point in both submaps: {len(pairs)} < {min_inliers} "
                      f"({len(verified)} verified)")
    link = SubmapLink(sub_a.submap_id, sub_b.submap_id, sub_a.points[pairs[:, 0]], sub_b.points[pairs[:, 1]],
                      kind="loop", info={"frames": (sub_a.keyframe_ids[ia], sub_b.keyframe_ids[ib]),
                                         "matches": n_raw, "epipolar": stats.n_epipolar,
                                         "verified": len(verified), "points": len(pairs)})
    return link, f"ok: {len(pairs)} correspondences from {len(verified)} verified of {n_raw} matches"
