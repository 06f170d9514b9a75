"""Request and response models shared by the HTTP layer and the map service (pydantic v2).

These names are the public contract: see api/openapi.json.
"""

from __future__ import annotations

import math
import re
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from scarf_service.geometry.camera import CAMERA_MODELS, Camera
from scarf_service.geometry.se3 import QUAT_UNIT_TOL

ID_PATTERN = r"^[A-Za-z0-9._-]{1,128}$"
#: The plausible field of view of an uploaded camera, degrees, on each axis (``2 atan(size / 2f)``): a focal length
#: outside it (e.g. fx = 1e-300, or millimetres sent as pixels) is refused.
MIN_FOV_DEG = 1.0
MAX_FOV_DEG = 170.0
#: The principal point may lie at most this many image sizes outside the image (crops shift it a little).
PRINCIPAL_POINT_MARGIN = 0.5
#: The latest accepted keyframe timestamp, seconds (2100-01-01 UTC as Unix time): SLAM clocks count from boot
#: or from the Unix epoch; anything later is a unit error (milli- or nanoseconds sent as seconds).
MAX_TIMESTAMP_S = 4_102_444_800.0
ID_RE = re.compile(ID_PATTERN)


def check_id(value: str, what: str) -> str:
    """Ids are ``[A-Za-z0-9._-]{1,128}`` and not '.' or '..'."""
    if not ID_RE.match(value) or value in (".", ".."):
        raise ValueError(f"{what} must match [A-Za-z0-9._-]{{1,128}}, got {value[:140]!r}")
    return value


def _finite(v: float, name: str) -> float:
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite")
    return v


class CameraIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    model: Literal["pinhole", "opencv", "fisheye"] = Field(..., description=f"one of {list(CAMERA_MODELS)}")
    width: int = Field(..., ge=1, le=4096)
    height: int = Field(..., ge=1, le=4096)
    fx: float = Field(..., gt=0)
    fy: float = Field(..., gt=0)
    cx: float
    cy: float
    distortion: list[float] = Field(default_factory=list, max_length=5)

    @model_validator(mode="after")
    def _check(self) -> CameraIn:
        for k in ("fx", "fy", "cx", "cy"):
            _finite(getattr(self, k), f"camera.{k}")
        for f, size, axis in ((self.fx, self.width, "fx"), (self.fy, self.height, "fy")):
            fov = math.degrees(2.0 * math.atan(size / (2.0 * f)))
            if not MIN_FOV_DEG <= fov <= MAX_FOV_DEG:
                lo = size / (2.0 * math.tan(math.radians(MAX_FOV_DEG) / 2))
                hi = size / (2.0 * math.tan(math.radians(MIN_FOV_DEG) / 2))
                raise ValueError(f"camera.{axis} = {f:.6g} px gives a field of view of {fov:.3g} deg for {size} px; "
                                 f"accepted: {MIN_FOV_DEG:g}-{MAX_FOV_DEG:g} deg ({axis} {lo:.4g}-{hi:.4g} px)")
        m = PRINCIPAL_POINT_MARGIN
        for c, size, axis in ((self.cx, self.width, "cx"), (self.cy, self.height, "cy")):
            if not -m * size <= c <= (1 + m) * size:
                raise ValueError(f"camera.{axis} = {c:.6g} px is far outside the {size} px image "
                                 f"(accepted: {-m * size:g} to {(1 + m) * size:g})")
        Camera(**self.model_dump())  # model-specific checks (distortion length)
        return self

    def to_camera(self) -> Camera:
        return Camera(**self.model_dump())


class PoseIn(BaseModel):
    """Camera-to-world pose: position (metres) and orientation quaternion [qx, qy, qz, qw]."""

    model_config = ConfigDict(extra="forbid")

    position: list[float] = Field(..., min_length=3, max_length=3)
    orientation_xyzw: list[float] = Field(..., min_length=4, max_length=4)

    @field_validator("position")
    @classmethod
    def _pos(cls, v: list[float]) -> list[float]:
        return check_position(v)

    @field_validator("orientation_xyzw")
    @classmethod
    def _quat(cls, v: list[float]) -> list[float]:
        return unit_quaternion(v)


def check_position(v: list[float]) -> list[float]:
    """A position of finite numbers (metres)."""
    if not all(math.isfinite(x) for x in v):
        raise ValueError("position must be finite")
    return v


def unit_quaternion(v: list[float]) -> list[float]:
    """[qx, qy, qz, qw] of finite numbers within QUAT_UNIT_TOL of unit length, normalized."""
    if not all(math.isfinite(x) for x in v):
        raise ValueError("orientation_xyzw must be finite")
    n = math.sqrt(sum(x * x for x in v))
    if abs(n - 1.0) > QUAT_UNIT_TOL:
        raise ValueError(f"orientation_xyzw must be a unit quaternion (|q| within {QUAT_UNIT_TOL} of 1), "
                         f"|q| = {n:.6f}")
    return [x / n for x in v]


class KeyframeMeta(BaseModel):
    """The ``meta`` part of a keyframe upload."""

    model_config = ConfigDict(extra="forbid")

    timestamp: float = Field(..., ge=0, le=MAX_TIMESTAMP_S,
                             description="seconds (from boot or the Unix epoch; at most 4102444800, year 2100)",
                             examples=[1718000000.25])
    session: str = Field("default", description="SLAM session (sessions of one map build their own chains)")
    camera: CameraIn
    pose: PoseIn
    depth_scale: float = Field(1000.0, gt=0, description="16-bit depth PNG units per metre")

    @field_validator("timestamp")
    @classmethod
    def _ts(cls, v: float) -> float:
        return _finite(v, "timestamp")

    @field_validator("session")
    @classmethod
    def _sess(cls, v: str) -> str:
        return check_id(v, "session")


class KeyframeOut(BaseModel):
    keyframe_id: str
    selected: bool
    reason: str
    submap_id: str | None = None


class KeyframeCamera(BaseModel):
    """A stored keyframe's camera as uploaded (pixels; ``distortion`` in the model's own order)."""

    model: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: list[float] = Field(default_factory=list)


class KeyframeDetail(BaseModel):
    """``GET keyframe``: a stored keyframe's metadata and selection. ``position`` metres and
    ``orientation_xyzw`` camera-to-world as uploaded (the current pose is in the trajectory)."""

    keyframe_id: str
    timestamp: float
    session: str = "default"
    camera: KeyframeCamera
    position: list[float]
    orientation_xyzw: list[float]
    depth_scale: float = 1000.0
    image_ext: str
    has_depth: bool = False
    has_confidence: bool = False
    content_hash: str
    received_at: float
    selected: bool = False
    reason: str = ""
    submap_ids: list[str] = Field(default_factory=list)


class MapCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str | None = Field(None, max_length=256)
    config: dict[str, Any] = Field(default_factory=dict, description="engine configuration (see MapConfig)")


class KeyframeCounts(BaseModel):
    received: int
    selected: int


class SubmapCounts(BaseModel):
    total: int
    pending: int
    processing: int
    done: int
    failed: int


class JobCounts(BaseModel):
    """Jobs of one map by kind (depth, submap, map, assemble): queued and running right now."""

    queued: dict[str, int] = Field(default_factory=dict)
    running: dict[str, int] = Field(default_factory=dict)


class MapStatus(BaseModel):
    map_id: str
    name: str | None
    config: dict[str, Any]
    created_at: float
    keyframes: KeyframeCounts
    submaps: SubmapCounts
    map_version: int
    trajectory_version: int
    idle: bool
    jobs: JobCounts = Field(default_factory=JobCounts, description="what is queued and running for this map")
    last_error: str | None = None
    stalled_submaps: list[str] = Field(
        default_factory=list, description="submaps pending or processing with no job queued or running for them "
                                          "(a lost queue); the next reconciliation pass re-enqueues them")


class SubmapOut(BaseModel):
    submap_id: str
    session: str
    keyframe_ids: list[str]
    anchor_keyframe_id: str
    scale: float
    state: Literal["pending", "processing", "done", "failed"]
    point_count: int
    version: int
    timings: dict[str, float]
    error: str | None = None
    failure: Literal["transient", "permanent"] | None = Field(
        None, description="why a failed submap failed: transient (full disk, I/O; retried automatically once the "
                          "cause is gone) or permanent (retried only by POST .../retry)")
    diagnostics: dict[str, Any] = Field(
        default_factory=dict,
        description="what the engine did to this submap: depth source, per-frame scales and whether each was "
                    "solved, the confidence filter's threshold and what it cut, fused fraction")


class TrajectoryPose(PoseIn):
    """A corrected camera-to-world pose of one keyframe (the fields and checks of ``PoseIn``)."""

    keyframe_id: str


class LoopClosure(BaseModel):
    model_config = ConfigDict(extra="forbid")

    a: str
    b: str


class TrajectoryUpdate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    poses: list[TrajectoryPose] = Field(default_factory=list)
    loop_closures: list[LoopClosure] = Field(default_factory=list)


class FlushAccepted(BaseModel):
    """The submaps that the flush created (queued for processing)."""

    submap_ids: list[str]


class TrajectoryAccepted(BaseModel):
    trajectory_version: int


class Problem(BaseModel):
    """RFC 9457 problem details."""

    type: str = "about:blank"
    title: str
    status: int
    detail: str | None = None
    instance: str | None = None
