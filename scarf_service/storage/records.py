"""Persistent records of maps, keyframes and submaps (JSON via pydantic)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, Field, PrivateAttr

SubmapStateName = Literal["pending", "processing", "done", "failed"]
FailureKind = Literal["transient", "permanent"]
LoopState = Literal["pending", "linked", "rejected"]


class MapRecord(BaseModel):
    map_id: str
    tenant: str
    name: str | None = None
    config: dict[str, Any] = Field(default_factory=dict)
    created_at: float


class CameraRecord(BaseModel):
    model: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: list[float] = Field(default_factory=list)


class KeyframeRecord(BaseModel):
    """One uploaded keyframe. ``position`` metres and ``orientation_xyzw`` camera-to-world as uploaded."""

    keyframe_id: str
    timestamp: float
    session: str = "default"
    camera: CameraRecord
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


class SubmapRecord(BaseModel):
    submap_id: str
    session: str
    keyframe_ids: list[str]
    anchor_keyframe_id: str
    state: SubmapStateName = "pending"
    scale: float = 1.0
    point_count: int = 0
    version: int = 0
    d_max: float | None = None
    timings: dict[str, float] = Field(default_factory=dict)
    diagnostics: dict[str, Any] = Field(default_factory=dict)
    error: str | None = None
    attempts: int = 0
    #: why a `failed` submap failed: ``transient`` (full disk, I/O: retried by reconciliation once the cause is
    #: gone) or ``permanent`` (bad input, missing weights: retried only on request); ``failed_at`` Unix seconds
    failure: FailureKind | None = None
    failed_at: float | None = None
    #: Unix seconds when its current work was queued (created, retried); reconciliation gives a submap without
    #: a queued or running job this long before calling it stalled (its job may be about to be enqueued)
    queued_at: float | None = None
    #: a done submap queued to be built again after a trajectory update; it stays in the map meanwhile
    rebuilding: bool = False


class SessionState(BaseModel):
    selector: dict[str, Any] = Field(default_factory=dict)
    batcher: dict[str, Any] = Field(default_factory=dict)
    submap_ids: list[str] = Field(default_factory=list)
    flushed: bool = False
    #: storage only: on disk, this many of the first ``submap_ids`` are left out (those in sealed segments of the map
    #: state, re-derived from their records' ``session`` when read); in memory ``submap_ids`` holds them all
    sealed_submap_ids: int = 0


class MapState(BaseModel):
    """Mapping state of one map (no per-keyframe data). On disk ``state.json`` holds the most recent submaps and
    names the sealed segment files that hold the others (``MapRepository``: the file does not grow with the map)."""

    map_version: int = 0
    trajectory_version: int = 0
    keyframes_received: int = 0
    keyframes_selected: int = 0
    next_submap: int = 0
    sessions: dict[str, SessionState] = Field(default_factory=dict)
    submaps: dict[str, SubmapRecord] = Field(default_factory=dict)
    submap_order: list[str] = Field(default_factory=list)
    scales_version: int = 0
    last_error: str | None = None
    trajectory_hashes: list[str] = Field(default_factory=list)
    loop_closures: list[LoopRecord] = Field(default_factory=list)
    #: the last few accepted keyframes: state.json is written before their meta.json, so an upload that
    #: crashed between the two is completed from here when it is retried (never counted twice, never lost)
    recent_keyframes: dict[str, KeyframeRecord] = Field(default_factory=dict)
    #: storage only: the sealed segment files (``state-submaps/``) that hold the first submaps of ``submap_order``
    #: on disk; in memory ``submaps`` and ``submap_order`` always hold every submap (``MapRepository``)
    submap_segments: list[str] = Field(default_factory=list)
    #: the sealed segments as last read or written (``repository.Segment``): unchanged ones are not written again
    _sealed: list[Any] = PrivateAttr(default_factory=list)
    #: per session, how many of its first ``submap_ids`` those segments hold (None: not derivable, stored in full)
    _stripped: dict[str, int | None] = PrivateAttr(default_factory=dict)


class LoopRecord(BaseModel):
    """A loop-closure pair from a trajectory update and what became of it (a stored loop link or why not)."""

    a: str
    b: str
    trajectory_version: int
    state: LoopState = "pending"
    link_key: str | None = None
    reason: str = ""
