"""The start-up reconciliation pass: re-enqueue work that the stored state implies but nobody is doing.

The data directory is the source of truth; the queue only says what is under way. On start-up (API
and every worker) each map is compared with the queue's outstanding jobs:

- a submap ``pending`` or ``processing`` with no DEPTH or SUBMAP job queued or running gets one again
  (SUBMAP when its depth prediction is already stored, DEPTH otherwise);
- a map with submap-scale optimization whose last map-level job left an older map version than the
  current one, and no map job outstanding, gets a whole-map (``all``) optimization;
- the queue re-issues what it may itself have lost (``JobQueue.resume``: drains of non-empty map lanes).

So even a lost queue (Redis without persistence, a killed embedded server) loses no work: every job is
idempotent, and at worst a job runs twice.
"""

from __future__ import annotations

import logging
from collections import Counter

from scarf_service.engine.config import MapConfig
from scarf_service.errors import NotFoundError
from scarf_service.jobs.kinds import DEPTH, MAP, SUBMAP
from scarf_service.jobs.payloads import MapPayload, SubmapPayload, new_job, submap_id_of
from scarf_service.jobs.queue import JobQueue
from scarf_service.storage.repository import MapRepository

log = logging.getLogger("scarf.reconcile")


def reconcile_map(repo: MapRepository, queue: JobQueue, tenant: str, map_id: str) -> Counter[str]:
    """Enqueue the missing jobs of one map. Returns the number enqueued per kind."""
    counts: Counter[str] = Counter()
    try:
        mrec = repo.get_map(tenant, map_id)
    except NotFoundError:
        return counts
    config = MapConfig(**mrec.config)
    state = repo.get_state(tenant, map_id)
    out = queue.outstanding(tenant, map_id)
    covered = {submap_id_of(j) for j in out}
    for sid in state.submap_order:
        rec = state.submaps[sid]
        if rec.state not in ("pending", "processing") or sid in covered:
            continue
        kind = SUBMAP if repo.storage.exists(repo.depth_key(tenant, map_id, sid)) else DEPTH
        queue.enqueue(new_job(kind, tenant, map_id, SubmapPayload(sid)))
        counts[kind] += 1
    n_done = sum(1 for s in state.submaps.values() if s.state == "done")
    if config.submap_scale_opt and n_done >= 2 and not any(j.kind == MAP for j in out):
        key = repo.map_applied_key(tenant, map_id)
        applied = repo.storage.get_json(key) if repo.storage.exists(key) else {}
        if applied.get("map_version") != state.map_version:
            queue.enqueue(new_job(MAP, tenant, map_id, MapPayload("all")))
            counts[MAP] += 1
    return counts


def reconcile(repo: MapRepository, queue: JobQueue) -> Counter[str]:
    """Reconcile every map of every tenant (under the queue's reconciliation lock). Returns counts per kind."""
    counts: Counter[str] = Counter()
    with queue.reconcile_lock():
        counts["lanes"] += queue.resume()
        for tenant in repo.list_tenants():
            for mrec in repo.list_maps(tenant):
                try:
                    counts += reconcile_map(repo, queue, tenant, mrec.map_id)
                except Exception:  # one broken map must not stop the others
                    log.exception("reconciling map %s/%s failed", tenant, mrec.map_id)
    enq = {k: v for k, v in counts.items() if v}
    log.info("reconciliation: %s", ", ".join(f"{v} {k}" for k, v in enq.items()) if enq else "nothing to do")
    return counts
