"""Request and response models shared by the HTTP layer and the map service (pydantic v2).

These names are the public contract: see api/openapi.json.
"""

from __future__ import annotations

import math
import re
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, RootModel, WithJsonSchema, field_validator, model_validator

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
#: The largest accepted distortion coefficient (absolute): real calibrations stay within tens; 1e308 overflows the
#: (un)distortion polynomials to inf/NaN and fails the whole submap in processing.
MAX_DISTORTION_COEFF = 1e4
ID_RE = re.compile(ID_PATTERN)


def check_id(value: str, what: str) -> str:
    """Ids are ``[A-Za-z0-9._-]{1,128}`` and not '.' or '..'."""
    if not ID_RE.fullmatch(value) or value in (".", ".."):
        raise ValueError(f"{what} must match [A-Za-z0-9._-]{{1,128}}, got {value[:140]!r}")
    return value


def _finite(v: float, name: str) -> float:
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite")
    return v


class CameraIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    model: Literal["pinhole", "opencv", "fisheye"] = Field(
        ..., description=f"camera model, one of {list(CAMERA_MODELS)}: 'opencv' = radial-tangential "
                         "(k1 k2 p1 p2 [k3]), 'fisheye' = equidistant (k1 k2 k3 k4)", examples=["pinhole"])
    width: int = Field(..., ge=1, le=4096, description="image width (pixels); must equal the uploaded image's",
                       examples=[640])
    height: int = Field(..., ge=1, le=4096, description="image height (pixels); must equal the uploaded image's",
                        examples=[480])
    fx: float = Field(..., gt=0, description="focal length along x (pixels); the field of view must be "
                                             f"{MIN_FOV_DEG:g}-{MAX_FOV_DEG:g} deg", examples=[525.0])
    fy: float = Field(..., gt=0, description="focal length along y (pixels)", examples=[525.0])
    cx: float = Field(..., description="principal point x (pixels, from the left edge of the first pixel)",
                      examples=[319.5])
    cy: float = Field(..., description="principal point y (pixels, from the top edge of the first pixel)",
                      examples=[239.5])
    distortion: list[float] = Field(default_factory=list, max_length=5,
                                    description="distortion coefficients in the model's order (empty for "
                                                "'pinhole')", examples=[[]])

    @model_validator(mode="after")
    def _check(self) -> CameraIn:
        for k in ("fx", "fy", "cx", "cy"):
            _finite(getattr(self, k), f"camera.{k}")
        for i, d in enumerate(self.distortion):
            if not (math.isfinite(d) and abs(d) <= MAX_DISTORTION_COEFF):
                raise ValueError(f"camera.distortion[{i}] = {d:.6g} must be finite and at most "
                                 f"{MAX_DISTORTION_COEFF:g} in absolute value")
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

    position: list[float] = Field(..., min_length=3, max_length=3,
                                  description="camera centre in the world frame [x, y, z] (metres)",
                                  examples=[[0.0, 0.0, 1.5]])
    orientation_xyzw: list[float] = Field(..., min_length=4, max_length=4,
                                          description="camera-to-world rotation as a unit quaternion "
                                                      "[qx, qy, qz, qw] (normalized on receipt)",
                                          examples=[[0.0, 0.0, 0.0, 1.0]])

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
    session: str = Field("default", description="SLAM session (sessions of one map build their own chains)",
                         examples=["default"])
    camera: CameraIn = Field(..., description="the intrinsics of this keyframe's image")
    pose: PoseIn = Field(..., description="the SLAM pose of this keyframe (camera-to-world)")
    depth_scale: float = Field(1000.0, gt=0, description="16-bit depth PNG units per metre", examples=[1000.0])

    @field_validator("timestamp")
    @classmethod
    def _ts(cls, v: float) -> float:
        return _finite(v, "timestamp")

    @field_validator("depth_scale")
    @classmethod
    def _depth_scale(cls, v: float) -> float:
        return _finite(v, "depth_scale")  # inf (JSON 1e400) would be stored as null and break the keyframe

    @field_validator("session")
    @classmethod
    def _sess(cls, v: str) -> str:
        return check_id(v, "session")


class KeyframeOut(BaseModel):
    """The answer to a keyframe upload: whether keyframe selection kept it, and the submap it went into."""

    model_config = ConfigDict(json_schema_extra={"examples": [
        {"keyframe_id": "kf-000006", "selected": True, "reason": "translation 0.23 m >= tau_t 0.20 m",
         "submap_id": "sm-000001"}]})

    keyframe_id: str = Field(..., description="the keyframe's id (from the URL)", examples=["kf-000006"])
    selected: bool = Field(..., description="whether keyframe selection kept it for mapping")
    reason: str = Field(..., description="why it was (not) selected, for people",
                        examples=["translation 0.23 m >= tau_t 0.20 m"])
    submap_id: str | None = Field(None, description="the submap batch it completed (null while its batch is "
                                                     "still filling, or when not selected)")


class KeyframeCamera(BaseModel):
    """A stored keyframe's camera as uploaded (pixels; ``distortion`` in the model's own order)."""

    model: str = Field(..., description="camera model: pinhole, opencv or fisheye")
    width: int = Field(..., description="image width (pixels)")
    height: int = Field(..., description="image height (pixels)")
    fx: float = Field(..., description="focal length along x (pixels)")
    fy: float = Field(..., description="focal length along y (pixels)")
    cx: float = Field(..., description="principal point x (pixels)")
    cy: float = Field(..., description="principal point y (pixels)")
    distortion: list[float] = Field(default_factory=list, description="distortion coefficients (model order)")


class KeyframeDetail(BaseModel):
    """``GET keyframe``: a stored keyframe's metadata and selection. ``position`` metres and
    ``orientation_xyzw`` camera-to-world as uploaded (the current pose is in the trajectory)."""

    keyframe_id: str = Field(..., description="the keyframe's id", examples=["kf-000006"])
    timestamp: float = Field(..., description="capture time (seconds) as uploaded", examples=[1718000000.25])
    session: str = Field("default", description="the SLAM session it belongs to")
    camera: KeyframeCamera = Field(..., description="the camera as uploaded")
    position: list[float] = Field(..., description="uploaded camera centre [x, y, z] (metres, world frame)")
    orientation_xyzw: list[float] = Field(..., description="uploaded camera-to-world quaternion [qx, qy, qz, qw]")
    depth_scale: float = Field(1000.0, description="16-bit depth PNG units per metre")
    image_ext: str = Field(..., description="stored image format: png or jpg")
    has_depth: bool = Field(False, description="whether a depth part was uploaded")
    has_confidence: bool = Field(False, description="whether a confidence part was uploaded")
    content_hash: str = Field(..., description="hash of the uploaded content; also the ETag (send it as If-Match "
                                               "to replace a keyframe whose submaps failed)")
    received_at: float = Field(..., description="when the server stored it (Unix time, seconds)")
    selected: bool = Field(False, description="whether keyframe selection kept it")
    reason: str = Field("", description="why it was (not) selected")
    submap_ids: list[str] = Field(default_factory=list, description="the submaps it is part of")


#: ``MapCreate.config`` is validated by ``MapConfig`` in the map service (so that its errors name ``config.<key>``
#: and stored maps keep their own dicts); the contract (http/contract.py) shows it as the MapConfig schema.
_MAP_CONFIG_SCHEMA = WithJsonSchema({"allOf": [{"$ref": "#/components/schemas/MapConfig"}]})


class MapCreate(BaseModel):
    """A new map: an optional name and the engine configuration (omitted keys take MapConfig's defaults)."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"name": "lab", "config": {"batch_size": 6, "depth_source": "auto"}}]})

    name: str | None = Field(None, max_length=256, description="a label for people (not unique)",
                             examples=["lab"])
    config: Annotated[dict[str, Any], _MAP_CONFIG_SCHEMA] = Field(
        default_factory=dict, description="engine configuration (MapConfig); omitted keys take their defaults, an "
                                          "unknown key is a 422")

    @field_validator("config")
    @classmethod
    def _finite_config(cls, v: dict[str, Any]) -> dict[str, Any]:
        """No inf/NaN (JSON 1e400): stored as null, it would make every later upload to the map fail."""
        for k, x in v.items():
            if isinstance(x, float) and not math.isfinite(x):
                raise ValueError(f"config.{k} must be finite, got {x}")
        return v


class KeyframeCounts(BaseModel):
    """Keyframes of one map."""

    received: int = Field(..., description="keyframes uploaded (each id once)", examples=[12])
    selected: int = Field(..., description="keyframes kept by keyframe selection", examples=[10])


class SubmapCounts(BaseModel):
    """Submaps of one map by state."""

    total: int = Field(..., description="all submaps", examples=[2])
    pending: int = Field(..., description="waiting for their jobs", examples=[0])
    processing: int = Field(..., description="being built now", examples=[0])
    done: int = Field(..., description="built; their points are in the map", examples=[2])
    failed: int = Field(..., description="failed (see SubmapOut.failure)", examples=[0])


class JobCounts(BaseModel):
    """Jobs of one map by kind (depth, submap, map, assemble): queued and running right now."""

    queued: dict[str, int] = Field(default_factory=dict, description="queued jobs by kind",
                                   examples=[{"depth": 1, "submap": 0, "map": 0, "assemble": 0}])
    running: dict[str, int] = Field(default_factory=dict, description="running jobs by kind",
                                    examples=[{"depth": 0, "submap": 1, "map": 0, "assemble": 0}])


class MapStatus(BaseModel):
    """A map and where its processing stands."""

    model_config = ConfigDict(json_schema_extra={"examples": [{
        "map_id": "m-3f2a9c1b7d4e", "name": "lab", "config": {"batch_size": 6, "overlap": 1},
        "created_at": 1718000000.0, "keyframes": {"received": 12, "selected": 10},
        "submaps": {"total": 2, "pending": 0, "processing": 0, "done": 2, "failed": 0}, "map_version": 3,
        "trajectory_version": 1, "idle": True, "jobs": {"queued": {}, "running": {}}, "last_error": None,
        "stalled_submaps": []}]})

    map_id: str = Field(..., description="the map's id (server-assigned)", examples=["m-3f2a9c1b7d4e"])
    name: str | None = Field(..., description="the name given at creation", examples=["lab"])
    config: dict[str, Any] | None = Field(
        None, description="the map's full engine configuration as stored (every MapConfig key, defaults filled "
                          "in); in the map list only with `?include=config`",
        examples=[{"batch_size": 6, "overlap": 1, "depth_source": "auto"}])
    created_at: float = Field(..., description="creation time (Unix time, seconds)", examples=[1718000000.0])
    keyframes: KeyframeCounts = Field(..., description="keyframes received and selected")
    submaps: SubmapCounts = Field(..., description="submaps by state")
    map_version: int = Field(..., description="bumped whenever the fused map changes (part of map.ply's ETag)",
                             examples=[3])
    trajectory_version: int = Field(..., description="bumped by every accepted trajectory update", examples=[1])
    idle: bool = Field(..., description="true when nothing is queued, running, pending or processing: the map "
                                        "is up to date", examples=[True])
    jobs: JobCounts = Field(default_factory=JobCounts, description="what is queued and running for this map")
    last_error: str | None = Field(None, description="the latest processing error of this map, if any")
    stalled_submaps: list[str] = Field(
        default_factory=list, description="submaps pending or processing with no job queued or running for them "
                                          "(a lost queue); the next reconciliation pass re-enqueues them",
        examples=[[]])


class SubmapOut(BaseModel):
    """One submap: a batch of keyframes fused into a point cloud in its anchor keyframe's frame."""

    submap_id: str = Field(..., description="the submap's id", examples=["sm-000001"])
    session: str = Field(..., description="the SLAM session of its keyframes", examples=["default"])
    keyframe_ids: list[str] = Field(..., description="its keyframes, in order",
                                    examples=[["kf-000000", "kf-000001", "kf-000002"]])
    anchor_keyframe_id: str = Field(..., description="the keyframe whose pose carries the submap (the middle one)",
                                    examples=["kf-000001"])
    scale: float = Field(..., description="the submap's scale factor from submap-scale optimization",
                         examples=[1.0])
    state: Literal["pending", "processing", "done", "failed"] = Field(..., description="processing state",
                                                                      examples=["done"])
    point_count: int = Field(..., description="points in the submap (0 until done)", examples=[48211])
    version: int = Field(..., description="bumped when the submap is built again", examples=[1])
    timings: dict[str, float] = Field(..., description="seconds spent per processing stage",
                                      examples=[{"depth": 0.8, "matching": 0.2, "frame_opt": 0.05, "fusion": 0.1}])
    error: str | None = Field(None, description="why it failed (state failed)")
    failure: Literal["transient", "permanent"] | None = Field(
        None, description="why a failed submap failed: transient (full disk, I/O; retried automatically once the "
                          "cause is gone) or permanent (retried only by POST .../retry)")
    diagnostics: dict[str, Any] = Field(
        default_factory=dict,
        description="what the engine did to this submap: depth source, per-frame scales and whether each was "
                    "solved, the confidence filter's threshold and what it cut, fused fraction")


class TrajectoryPose(PoseIn):
    """A corrected camera-to-world pose of one keyframe (the fields and checks of ``PoseIn``)."""

    keyframe_id: str = Field(..., description="an uploaded keyframe of this map", examples=["kf-000006"])

    @field_validator("keyframe_id")
    @classmethod
    def _kf(cls, v: str) -> str:
        return check_id(v, "keyframe_id")


class LoopClosure(BaseModel):
    """Two keyframes the SLAM system found to see the same place (a loop-closure pair)."""

    model_config = ConfigDict(extra="forbid")

    a: str = Field(..., description="one keyframe of the pair", examples=["kf-000000"])
    b: str = Field(..., description="the other keyframe of the pair", examples=["kf-000118"])

    @field_validator("a", "b")
    @classmethod
    def _kf(cls, v: str) -> str:
        return check_id(v, "keyframe_id")


class TrajectoryUpdate(BaseModel):
    """Corrected poses (after a loop closure or bundle adjustment) and loop-closure pairs; applied all or
    nothing. Sending the latest update again is a no-op."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{
        "poses": [{"keyframe_id": "kf-000006", "position": [0.51, 0.0, 1.49],
                   "orientation_xyzw": [0.0, 0.0871557, 0.0, 0.9961947]}],
        "loop_closures": [{"a": "kf-000000", "b": "kf-000118"}]}]})

    poses: list[TrajectoryPose] = Field(default_factory=list, description="new poses of some or all keyframes")
    loop_closures: list[LoopClosure] = Field(default_factory=list,
                                             description="keyframe pairs that see the same place")

    @model_validator(mode="after")
    def _one_pose_each(self) -> TrajectoryUpdate:
        """A keyframe given twice with different poses is ambiguous (which one is the correction?)."""
        seen: dict[str, tuple[list[float], list[float]]] = {}
        for p in self.poses:
            prev = seen.setdefault(p.keyframe_id, (p.position, p.orientation_xyzw))
            if prev != (p.position, p.orientation_xyzw):
                raise ValueError(f"keyframe {p.keyframe_id!r} is given twice with different poses")
        return self


class TrajectoryPoseOut(BaseModel):
    """The current pose of one keyframe (the uploaded one, or the latest correction)."""

    keyframe_id: str = Field(..., description="the keyframe's id", examples=["kf-000006"])
    timestamp: float = Field(..., description="capture time (seconds)", examples=[1718000000.25])
    session: str = Field(..., description="the SLAM session", examples=["default"])
    selected: bool = Field(..., description="whether keyframe selection kept it")
    position: list[float] = Field(..., description="camera centre [x, y, z] (metres, world frame)",
                                  examples=[[0.51, 0.0, 1.49]])
    orientation_xyzw: list[float] = Field(..., description="camera-to-world quaternion [qx, qy, qz, qw]",
                                          examples=[[0.0, 0.0871557, 0.0, 0.9961947]])


class Trajectory(BaseModel):
    """The current poses of all keyframes of a map, by timestamp."""

    trajectory_version: int = Field(..., description="the version these poses are at", examples=[1])
    poses: list[TrajectoryPoseOut] = Field(..., description="one pose per keyframe, by timestamp")


class FlushAccepted(BaseModel):
    """The submaps that the flush created (queued for processing)."""

    model_config = ConfigDict(json_schema_extra={"examples": [{"submap_ids": ["sm-000002"]}]})

    submap_ids: list[str] = Field(..., description="the new submaps (empty when nothing was pending)",
                                  examples=[["sm-000002"]])


class TrajectoryAccepted(BaseModel):
    """A trajectory update was accepted; the affected submaps move or are rebuilt in the background."""

    model_config = ConfigDict(json_schema_extra={"examples": [{"trajectory_version": 2}]})

    trajectory_version: int = Field(..., description="the trajectory version after this update", examples=[2])


class ReconcileCounts(RootModel[dict[str, int]]):
    """What reconciling a map did, by action, only those not zero: jobs re-enqueued by kind (depth, submap, map,
    assemble), ``stalled`` submaps found, transiently failed submaps ``retried``."""

    model_config = ConfigDict(json_schema_extra={"examples": [{"submap": 1, "stalled": 1}]})


class Health(BaseModel):
    """Liveness: the process answers."""

    status: Literal["ok"] = Field(..., description="always 'ok'")
    version: str = Field(..., description="the scarf version", examples=["0.1.0"])


class Readiness(BaseModel):
    """Readiness: every check passed (when one fails the answer is a 503 problem with the same fields)."""

    model_config = ConfigDict(extra="allow")

    status: Literal["ready"] = Field(..., description="always 'ready' (a failed check is a 503)")
    checks: dict[str, str] = Field(..., description="each check ('storage', 'queue', 'workers', model weights): "
                                                    "'ok' or 'error: why'", examples=[{"storage": "ok", "queue": "ok",
                                                                                       "workers": "ok"}])
    free_bytes: int | None = Field(None, description="free bytes of the data directory's storage")
    workers: int | None = Field(None, description="live workers (threads in embedded mode, processes in "
                                                  "distributed mode)")
    reconciliation: dict[str, Any] | None = Field(None, description="the last reconciliation pass: at (Unix "
                                                                     "time), counts, error")


class Problem(BaseModel):
    """RFC 9457 problem details: the body of every error (media type ``application/problem+json``)."""

    model_config = ConfigDict(json_schema_extra={"examples": [{
        "type": "about:blank", "title": "Not Found", "status": 404, "detail": "map 'm-000000000000' not found",
        "instance": "/v1/maps/m-000000000000"}]})

    type: str = Field("about:blank", description="a URI reference that identifies the problem type "
                                                 "('about:blank': the status code says it all)",
                      examples=["about:blank"])
    title: str = Field(..., description="the status code's standard reason phrase", examples=["Not Found"])
    status: int = Field(..., description="the HTTP status code", examples=[404])
    detail: str | None = Field(None, description="what went wrong, for people (names the field or the id)",
                               examples=["map 'm-000000000000' not found"])
    instance: str | None = Field(None, description="the request path the problem occurred on",
                                 examples=["/v1/maps/m-000000000000"])
