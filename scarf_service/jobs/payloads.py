"""Typed job payloads: one small record per job kind (the queue carries them as plain JSON dicts)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

from scarf_service.engine.submap_scale import WindowKind
from scarf_service.jobs.fused import DEFAULT_CONFIDENCE_PERCENTILE, DEFAULT_VOXEL_SIZE
from scarf_service.jobs.kinds import ASSEMBLE, DEPTH, MAP, SUBMAP
from scarf_service.jobs.queue import Job


@dataclass(frozen=True)
class SubmapPayload:
    """DEPTH and SUBMAP jobs: the submap to predict depth for, or to build. ``rebuild``: a done submap built
    again from its own stored depth with the current poses (after a trajectory update moved its frames)."""

    submap_id: str
    rebuild: bool = False


@dataclass(frozen=True)
class MapPayload:
    """MAP jobs: the window of submaps whose scales to optimize. ``trajectory_update``: the job follows a
    trajectory update (submaps whose frames moved relative to each other are rebuilt first)."""

    window: WindowKind = "latest3"
    trajectory_update: bool = False


@dataclass(frozen=True)
class AssemblePayload:
    """ASSEMBLE jobs: the fused-map parameters to pre-build (the ``map.ply`` defaults)."""

    voxel_size: float | None = DEFAULT_VOXEL_SIZE
    confidence_percentile: float = DEFAULT_CONFIDENCE_PERCENTILE


Payload = SubmapPayload | MapPayload | AssemblePayload
PAYLOAD_TYPES: dict[str, type[SubmapPayload] | type[MapPayload] | type[AssemblePayload]] = {
    DEPTH: SubmapPayload, SUBMAP: SubmapPayload, MAP: MapPayload, ASSEMBLE: AssemblePayload}


def new_job(kind: str, tenant: str, map_id: str, payload: Payload) -> Job:
    """A job of ``kind`` carrying ``payload`` (checked against the kind)."""
    if not isinstance(payload, PAYLOAD_TYPES[kind]):
        raise TypeError(f"a {kind} job takes a {PAYLOAD_TYPES[kind].__name__}, not {type(payload).__name__}")
    return Job(kind=kind, tenant=tenant, map_id=map_id, payload=asdict(payload))


def payload_of(job: Job) -> Payload:
    """The typed payload of ``job`` (keys that the record does not have are ignored: older jobs)."""
    cls = PAYLOAD_TYPES.get(job.kind)
    if cls is None:
        raise ValueError(f"unknown job kind {job.kind!r}")
    names = {f.name for f in fields(cls)}
    kw: dict[str, Any] = {k: v for k, v in job.payload.items() if k in names}
    return cls(**kw)


def submap_id_of(job: Job) -> str | None:
    """The submap a DEPTH or SUBMAP job works on; None for other kinds."""
    sid = job.payload.get("submap_id") if job.kind in (DEPTH, SUBMAP) else None
    return sid if isinstance(sid, str) else None
