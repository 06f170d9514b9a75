"""Trajectory files: TUM, 7-Scenes pose files and EuRoC CSV, read and written.

Every reader returns ``(timestamps (N,) float64 seconds, T_world_cam (N, 4, 4) float64)``; every writer
takes the same. Formats:

- TUM: one pose a line, ``timestamp tx ty tz qx qy qz qw`` (seconds, metres, scalar-last quaternion);
  ``#`` starts a comment; blank lines are skipped.
- 7-Scenes: one file per frame holding a 4x4 camera-to-world matrix as text (4 rows of 4 numbers).
- EuRoC CSV: ``#timestamp [ns], p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [],
  q_RS_y [], q_RS_z []`` (integer nanoseconds, scalar-FIRST quaternion); extra columns (velocities,
  biases in the ground-truth files) are ignored.

Malformed input raises ``InvalidInputError`` naming the source and the 1-based line number.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from scarf_service.errors import InvalidInputError
from scarf_service.geometry.se3 import pose_from_quat_t, pose_to_quat_t

EUROC_HEADER = ("#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],"
                "q_RS_w [],q_RS_x [],q_RS_y [],q_RS_z []")
#: Tolerance on |q| - 1 when reading quaternions from files (they are printed with few digits).
FILE_QUAT_TOL = 1e-2


def _check_traj(timestamps: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ts = np.asarray(timestamps, np.float64).reshape(-1)
    T = np.asarray(T, np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) != len(ts):
        raise InvalidInputError(
            f"trajectory needs timestamps (N,) and poses (N, 4, 4), got {ts.shape} and {T.shape}")
    if not (np.all(np.isfinite(ts)) and np.all(np.isfinite(T))):
        raise InvalidInputError("trajectory contains non-finite timestamps or poses")
    return ts, T


def _quat_rows_to_poses(q_xyzw: np.ndarray, t: np.ndarray, line_numbers: Sequence[int], source: str
                        ) -> np.ndarray:
    n = np.linalg.norm(q_xyzw, axis=1)
    bad = np.flatnonzero(np.abs(n - 1.0) > FILE_QUAT_TOL)
    if len(bad):
        raise InvalidInputError(
            f"{source}: line {line_numbers[bad[0]]}: quaternion is not unit length (|q| = {n[bad[0]]:.6f})")
    return pose_from_quat_t(q_xyzw / n[:, None], t)


# ----------------------------------------------------------------------------------------------- TUM
def parse_tum(text: str, source: str = "TUM text") -> tuple[np.ndarray, np.ndarray]:
    """TUM trajectory text -> (timestamps (N,) s, T_world_cam (N, 4, 4)). Commas are accepted as
    separators too. Raises ``InvalidInputError`` with the line number on a malformed line."""
    rows: list[list[float]] = []
    line_numbers: list[int] = []
    for ln, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.replace(",", " ").split()
        if len(parts) != 8:
            raise InvalidInputError(
                f"{source}: line {ln}: expected 8 values 'timestamp tx ty tz qx qy qz qw', got {len(parts)}")
        try:
            vals = [float(p) for p in parts]
        except ValueError as e:
            raise InvalidInputError(f"{source}: line {ln}: not a number ({e})") from None
        if not all(np.isfinite(vals)):
            raise InvalidInputError(f"{source}: line {ln}: non-finite value")
        rows.append(vals)
        line_numbers.append(ln)
    if not rows:
        return np.zeros(0), np.zeros((0, 4, 4))
    a = np.asarray(rows)
    return a[:, 0].copy(), _quat_rows_to_poses(a[:, 4:8], a[:, 1:4], line_numbers, source)


def format_tum(timestamps: np.ndarray, T_world_cam: np.ndarray) -> str:
    """(timestamps (N,) s, poses (N, 4, 4)) -> TUM text (a header comment, one pose a line)."""
    ts, T = _check_traj(timestamps, T_world_cam)
    q, t = pose_to_quat_t(T)
    a = np.concatenate([ts[:, None], t, q], axis=1)
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    lines += [f"{r[0]:.9f} " + " ".join(f"{x:.9f}" for x in r[1:]) for r in a]
    return "\n".join(lines) + "\n"


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory file."""
    p = Path(path)
    return parse_tum(_read_text(p), source=str(p))


def write_tum(path: str | Path, timestamps: np.ndarray, T_world_cam: np.ndarray) -> None:
    """Write a TUM trajectory file."""
    Path(path).write_text(format_tum(timestamps, T_world_cam))


# ---------------------------------------------------------------------------------------------- EuRoC
def parse_euroc(text: str, source: str = "EuRoC CSV") -> tuple[np.ndarray, np.ndarray]:
    """EuRoC CSV text -> (timestamps (N,) s, T_world_cam (N, 4, 4)) (ns -> s, quaternion w,x,y,z)."""
    stamps_ns: list[int] = []
    rows: list[list[float]] = []
    line_numbers: list[int] = []
    for ln, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = [p.strip() for p in line.split(",")]
        if len(parts) < 8:
            raise InvalidInputError(
                f"{source}: line {ln}: expected >= 8 comma-separated values "
                f"'timestamp_ns, px, py, pz, qw, qx, qy, qz', got {len(parts)}")
        try:
            stamp = int(parts[0])
            vals = [float(p) for p in parts[1:8]]
        except ValueError as e:
            raise InvalidInputError(f"{source}: line {ln}: not a number ({e})") from None
        if not all(np.isfinite(vals)):
            raise InvalidInputError(f"{source}: line {ln}: non-finite value")
        stamps_ns.append(stamp)
        rows.append(vals)
        line_numbers.append(ln)
    if not rows:
        return np.zeros(0), np.zeros((0, 4, 4))
    a = np.asarray(rows)
    q_xyzw = a[:, [4, 5, 6, 3]]
    # integer ns -> seconds: split to keep sub-microsecond precision of large epoch stamps
    ns = np.asarray(stamps_ns, dtype=np.int64)
    ts = (ns // 1_000_000_000).astype(np.float64) + (ns % 1_000_000_000).astype(np.float64) * 1e-9
    return ts, _quat_rows_to_poses(q_xyzw, a[:, 0:3], line_numbers, source)


def format_euroc(timestamps: np.ndarray, T_world_cam: np.ndarray) -> str:
    """(timestamps (N,) s, poses (N, 4, 4)) -> EuRoC CSV text (integer ns, quaternion w,x,y,z)."""
    ts, T = _check_traj(timestamps, T_world_cam)
    q, t = pose_to_quat_t(T)
    ns = np.rint(ts * 1e9).astype(np.int64)
    lines = [EUROC_HEADER]
    for k in range(len(ts)):  # one line per pose (file formatting, not per pixel)
        v = (*t[k], q[k, 3], q[k, 0], q[k, 1], q[k, 2])
        lines.append(f"{ns[k]}," + ",".join(f"{x:.9f}" for x in v))
    return "\n".join(lines) + "\n"


def read_euroc(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read an EuRoC CSV trajectory (e.g. ``state_groundtruth_estimate0/data.csv``)."""
    p = Path(path)
    return parse_euroc(_read_text(p), source=str(p))


def write_euroc(path: str | Path, timestamps: np.ndarray, T_world_cam: np.ndarray) -> None:
    """Write an EuRoC CSV trajectory."""
    Path(path).write_text(format_euroc(timestamps, T_world_cam))


# ------------------------------------------------------------------------------------------- 7-Scenes
def parse_matrix_pose(text: str, source: str = "pose text") -> np.ndarray:
    """A 4x4 matrix as text (4 lines of 4 numbers; 7-Scenes ``frame-XXXXXX.pose.txt``) -> (4, 4)."""
    rows: list[list[float]] = []
    for ln, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 4:
            raise InvalidInputError(
                f"{source}: line {ln}: expected 4 numbers of a 4x4 matrix, got {len(parts)}")
        try:
            rows.append([float(p) for p in parts])
        except ValueError as e:
            raise InvalidInputError(f"{source}: line {ln}: not a number ({e})") from None
    if len(rows) != 4:
        raise InvalidInputError(f"{source}: expected 4 rows of a 4x4 matrix, got {len(rows)}")
    T = np.asarray(rows)
    if not np.all(np.isfinite(T)):
        raise InvalidInputError(f"{source}: non-finite value in pose matrix")
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6):
        raise InvalidInputError(f"{source}: last row of the pose must be [0 0 0 1], got {T[3].tolist()}")
    return T


def format_matrix_pose(T: np.ndarray) -> str:
    """(4, 4) pose -> 4 lines of 4 numbers (7-Scenes style)."""
    T = np.asarray(T, np.float64)
    if T.shape != (4, 4):
        raise InvalidInputError(f"pose must be (4, 4), got {T.shape}")
    return "\n".join(" ".join(f"{x:.9e}" for x in row) for row in T) + "\n"


def read_7scenes_pose(path: str | Path) -> np.ndarray:
    """Read one 7-Scenes pose file -> (4, 4) camera-to-world."""
    p = Path(path)
    return parse_matrix_pose(_read_text(p), source=str(p))


def read_7scenes_poses(folder: str | Path, fps: float = 30.0) -> tuple[np.ndarray, np.ndarray]:
    """All ``frame-XXXXXX.pose.txt`` of a folder, sorted by frame number -> (timestamps = number / fps,
    poses (N, 4, 4))."""
    files = sorted(Path(folder).glob("frame-*.pose.txt"))
    if not files:
        raise InvalidInputError(f"{folder}: no frame-XXXXXX.pose.txt files")
    nums = np.array([_frame_number(f) for f in files])
    order = np.argsort(nums)
    T = np.stack([read_7scenes_pose(files[k]) for k in order])
    return nums[order] / fps, T


def write_7scenes_poses(folder: str | Path, frame_numbers: Sequence[int], T_world_cam: np.ndarray
                        ) -> list[Path]:
    """Write one ``frame-%06d.pose.txt`` per pose into ``folder``; returns the paths."""
    T = np.asarray(T_world_cam, np.float64)
    if T.ndim != 3 or len(T) != len(frame_numbers):
        raise InvalidInputError(
            f"need one (4, 4) pose per frame number, got {T.shape} for {len(frame_numbers)}")
    out = []
    d = Path(folder)
    d.mkdir(parents=True, exist_ok=True)
    for num, Ti in zip(frame_numbers, T, strict=True):
        p = d / f"frame-{int(num):06d}.pose.txt"
        p.write_text(format_matrix_pose(Ti))
        out.append(p)
    return out


def _frame_number(path: Path) -> int:
    try:
        return int(path.name.split(".")[0].split("-")[1])
    except (IndexError, ValueError):
        raise InvalidInputError(f"{path}: not a 7-Scenes frame file name (frame-XXXXXX.*)") from None


# ---------------------------------------------------------------------------------------------- any
def read_trajectory(path: str | Path, fmt: str = "auto") -> tuple[np.ndarray, np.ndarray]:
    """Read a trajectory as ``fmt`` in {"tum", "euroc", "7scenes", "auto"}. ``auto``: a folder ->
    7-Scenes pose files; ``.csv`` -> EuRoC; otherwise TUM."""
    p = Path(path)
    if fmt == "auto":
        fmt = "7scenes" if p.is_dir() else ("euroc" if p.suffix.lower() == ".csv" else "tum")
    if fmt == "tum":
        return read_tum(p)
    if fmt == "euroc":
        return read_euroc(p)
    if fmt == "7scenes":
        return read_7scenes_poses(p)
    raise InvalidInputError(f"unknown trajectory format {fmt!r}; expected tum, euroc, 7scenes or auto")


def _read_text(p: Path) -> str:
    try:
        return p.read_text()
    except FileNotFoundError:
        raise InvalidInputError(f"trajectory file not found: {p}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InvalidInputError(f"cannot read trajectory file {p}: {e}") from None
