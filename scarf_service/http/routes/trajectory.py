"""/v1/maps/{map_id}/trajectory: corrected poses and loop closures in, current poses out (TUM or JSON)."""

from __future__ import annotations

from typing import Literal

import anyio
import numpy as np
from fastapi import APIRouter, Depends, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse, PlainTextResponse, Response
from pydantic import ValidationError

from scarf_service.errors import InvalidInputError, validation_message
from scarf_service.geometry.se3 import pose_to_quat_t
from scarf_service.http.deps import get_service, get_tenant, map_id_param
from scarf_service.http.jsonbody import load_model, read_body
from scarf_service.http.multipart import UnsupportedMediaError
from scarf_service.io.trajectory import format_tum, parse_tum
from scarf_service.jobs.service import MapService
from scarf_service.schemas import Trajectory, TrajectoryAccepted, TrajectoryPose, TrajectoryUpdate

router = APIRouter(prefix="/v1/maps/{map_id}/trajectory", tags=["trajectory"])

MAX_TRAJECTORY_BYTES = 64 * 1024 * 1024
TIMESTAMP_TOL_S = 1e-3
#: Trajectory bodies parsed at once per process: a 64 MiB body takes 1-2.5 GB while it becomes pose models, so
#: concurrent large updates wait for each other instead of adding up (uploads and reads do not wait).
PARSE_SLOTS = 1


def _parse_slots(request: Request) -> anyio.CapacityLimiter:
    """The app's limiter of trajectory parses (one per app: its event loop's)."""
    limiter = getattr(request.app.state, "trajectory_parse_slots", None)
    if limiter is None:
        limiter = request.app.state.trajectory_parse_slots = anyio.CapacityLimiter(PARSE_SLOTS)
    return limiter

_PUT_DOC = {"requestBody": {"required": True, "content": {
    "application/json": {"schema": {"$ref": "#/components/schemas/TrajectoryUpdate"}},
    "text/plain": {"schema": {"type": "string", "description": "TUM lines: timestamp tx ty tz qx qy qz qw, matched "
                                                             "to keyframes by timestamp (within 1 ms)"}},
}}, "responses": {"413": {"description": f"the body exceeds {MAX_TRAJECTORY_BYTES} bytes"},
                  "415": {"description": "a content type other than application/json or text/plain"},
                  "422": {"description": "not valid JSON, a bad pose, an unknown keyframe id, a TUM line that "
                                         "matches no keyframe"}}}


def tum_to_update(text: str, svc: MapService, tenant: str, map_id: str) -> TrajectoryUpdate:
    """TUM lines matched to keyframes by timestamp (within 1 ms); unmatched lines are refused."""
    stamps, T = parse_tum(text)
    recs = svc.trajectory(tenant, map_id)
    if not recs:
        raise InvalidInputError("the map has no keyframes to match TUM timestamps against")
    kts = np.array([r.timestamp for r, _ in recs])
    order = np.argsort(kts)
    kts_sorted = kts[order]
    idx = np.clip(np.searchsorted(kts_sorted, stamps), 1, len(kts_sorted) - 1) if len(kts_sorted) > 1 \
        else np.zeros(len(stamps), int)
    left = np.clip(idx - 1, 0, len(kts_sorted) - 1)
    best = np.where(np.abs(kts_sorted[left] - stamps) <= np.abs(kts_sorted[idx] - stamps), left, idx)
    err = np.abs(kts_sorted[best] - stamps)
    bad = np.nonzero(err > TIMESTAMP_TOL_S)[0]
    if len(bad):
        shown = ", ".join(f"{stamps[i]:.6f}" for i in bad[:10])
        raise InvalidInputError(f"{len(bad)} TUM timestamps match no keyframe within 1 ms: {shown}")
    q, t = pose_to_quat_t(T)
    poses = [TrajectoryPose(keyframe_id=recs[order[b]][0].keyframe_id, position=t[i].tolist(),
                            orientation_xyzw=q[i].tolist()) for i, b in enumerate(best)]
    try:
        return TrajectoryUpdate(poses=poses)
    except ValidationError as e:  # e.g. two lines of one keyframe with different poses
        raise InvalidInputError("TUM text: " + validation_message(e.errors(), limit=20)) from None


def json_to_update(data: bytes) -> TrajectoryUpdate:
    """A JSON body as ``TrajectoryUpdate`` (422 for bad JSON or a bad pose)."""
    return load_model(data, TrajectoryUpdate, "body", MAX_TRAJECTORY_BYTES)


@router.put("", status_code=202, response_model=TrajectoryAccepted, openapi_extra=_PUT_DOC,
            summary="Corrected poses and loop-closure pairs (all or nothing)", operation_id="update_trajectory")
async def put_trajectory(request: Request, map_id: str = Depends(map_id_param), tenant: str = Depends(get_tenant),
                         svc: MapService = Depends(get_service)) -> JSONResponse:
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    body = await read_body(request, MAX_TRAJECTORY_BYTES, "trajectory body")
    if ctype == "application/json":  # (parsed off the event loop: tens of MB take seconds)
        update = await anyio.to_thread.run_sync(json_to_update, body, limiter=_parse_slots(request))
    elif ctype == "text/plain":
        update = await anyio.to_thread.run_sync(tum_to_update, body.decode("utf-8", "replace"), svc, tenant,
                                                map_id, limiter=_parse_slots(request))
    else:
        raise UnsupportedMediaError(f"expected application/json or text/plain, got {ctype or 'no content type'}")
    version = await run_in_threadpool(svc.update_trajectory, tenant, map_id, update)
    request.app.state.events.publish({"tenant": tenant, "map_id": map_id, "event": "trajectory",
                                      "data": {"trajectory_version": version}})
    return JSONResponse({"trajectory_version": version}, status_code=202)


@router.get("", summary="Current poses of the keyframes (JSON; TUM text with ?format=tum or Accept: text/plain)",
            operation_id="get_trajectory", response_model=None,
            responses={200: {"model": Trajectory, "description": "the current poses, by timestamp",
                             "content": {"text/plain": {"schema": {
                                 "type": "string", "description": "TUM lines: timestamp tx ty tz qx qy qz qw"}}}}})
async def get_trajectory(request: Request, map_id: str = Depends(map_id_param), tenant: str = Depends(get_tenant),
                         svc: MapService = Depends(get_service),
                         session: str | None = Query(None, min_length=1, max_length=128,
                                                     description="only this session's keyframes (the `session` "
                                                                 "of their upload); an unknown one gives none"),
                         fmt: Literal["json", "tum"] | None = Query(
                             None, alias="format",
                             description="`json` (the Trajectory schema) or `tum` (text/plain, one `timestamp tx ty "
                                         "tz qx qy qz qw` line per keyframe, camera-to-world); unset: TUM when "
                                         "Accept asks for text/plain and not JSON, else JSON")) -> Response:
    if fmt is None:
        accept = request.headers.get("accept", "")
        fmt = "tum" if "text/plain" in accept and "application/json" not in accept else "json"
    recs = await run_in_threadpool(svc.trajectory, tenant, map_id)
    if session is not None:
        recs = [(rec, T) for rec, T in recs if rec.session == session]
    if fmt == "tum":
        ts = np.array([rec.timestamp for rec, _ in recs], np.float64)
        T_all = np.stack([T for _, T in recs]) if recs else np.zeros((0, 4, 4))
        return PlainTextResponse(format_tum(ts, T_all))
    out = []
    if recs:  # one batched conversion (N, 4, 4) -> (N, 4), (N, 3): 70 us a pose one by one, on the event loop
        q_all, t_all = pose_to_quat_t(np.stack([T for _, T in recs]))
        for (rec, _), q, t in zip(recs, q_all.tolist(), t_all.tolist(), strict=True):
            out.append({"keyframe_id": rec.keyframe_id, "timestamp": rec.timestamp, "session": rec.session,
                        "selected": rec.selected, "position": t, "orientation_xyzw": q})
    st = await run_in_threadpool(svc.status, tenant, map_id)
    return JSONResponse({"trajectory_version": st.trajectory_version, "poses": out})
