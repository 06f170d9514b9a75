"""Reconciliation: re-enqueue work that the stored state implies but nobody is doing.

The data directory is the source of truth; the queue only says what is under way. At start-up (API
and every worker), then every ``SCARF_RECONCILE_INTERVAL_S`` (``Reconciler``), and on request
(``POST /v1/maps/{id}/reconcile``), each map is compared with the queue's outstanding jobs:

- a submap ``pending`` or ``processing`` with no DEPTH or SUBMAP job queued or running gets one again
  (SUBMAP when its depth prediction is already stored, DEPTH otherwise);
- a map with submap-scale optimization whose last map-level job left an older map version than the
  current one, and no map job outstanding, gets a whole-map (``all``) optimization;
- the queue re-issues what it may itself have lost (``JobQueue.resume``: drains of non-empty map lanes);
- a submap failed by a *transient* error (a full disk) is retried once storage has room again;
- leftovers of interrupted writes (temp files) are removed (at start-up and every ``SWEEP_EVERY`` passes).

So even a lost queue (Redis without persistence, a killed embedded server) loses no work: every job is
idempotent, and at worst a job runs twice.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from dataclasses import dataclass

from scarf_service.engine.config import MapConfig
from scarf_service.errors import NotFoundError
from scarf_service.jobs.kinds import DEPTH, MAP, SUBMAP
from scarf_service.jobs.payloads import MapPayload, SubmapPayload, new_job, submap_id_of
from scarf_service.jobs.queue import Job, JobQueue
from scarf_service.storage.records import MapState, SubmapRecord
from scarf_service.storage.repository import MapRepository

log = logging.getLogger("scarf.reconcile")
STALL_GRACE_S = 5.0  # a submap's job is enqueued right after its state is stored: not stalled before this
LEFTOVER_MAX_AGE_S = 600.0  # temp files older than this belong to no write in progress (writes take seconds)
RETRY_MIN_FREE_BYTES = 1 << 20  # free bytes below which transiently failed work is not retried yet
SWEEP_EVERY = 120  # passes between sweeps of leftovers (a walk of the data directory): hourly at 30 s


def submap_job(repo: MapRepository, tenant: str, map_id: str, submap_id: str) -> Job:
    """The job that (re)starts a submap: SUBMAP when its depth prediction is stored, else DEPTH."""
    kind = SUBMAP if repo.storage.exists(repo.depth_key(tenant, map_id, submap_id)) else DEPTH
    return new_job(kind, tenant, map_id, SubmapPayload(submap_id))


def stalled_submaps(state: MapState, out: list[Job], grace_s: float = STALL_GRACE_S,
                    now: float | None = None) -> list[str]:
    """Submaps `pending` or `processing` with no job queued or running for them (``out``: the map's outstanding
    jobs) for longer than ``grace_s`` since their work was queued."""
    now = time.time() if now is None else now
    covered = {submap_id_of(j) for j in out}
    return [sid for sid in state.submap_order
            if state.submaps[sid].state in ("pending", "processing") and sid not in covered
            and now - (state.submaps[sid].queued_at or 0.0) >= grace_s]


def retry_failed(repo: MapRepository, queue: JobQueue, tenant: str, map_id: str, submap_ids: list[str] | None = None,
                 *, transient_only: bool = False) -> list[SubmapRecord]:
    """Failed submaps (of ``submap_ids``, default all; ``transient_only``: only those failed by a transient
    error) back to `pending` with fresh attempts, and their jobs enqueued. Returns their records as reset."""
    with repo.map_lock(tenant, map_id):
        state = repo.get_state(tenant, map_id)
        ids = [sid for sid in (state.submap_order if submap_ids is None else submap_ids)
               if sid in state.submaps and state.submaps[sid].state == "failed"
               and (not transient_only or state.submaps[sid].failure == "transient")]
        now = time.time()
        for sid in ids:
            rec = state.submaps[sid]
            rec.state, rec.attempts, rec.error, rec.failure, rec.failed_at = "pending", 0, None, None, None
            rec.queued_at = now
        if ids:
            if state.last_error and not any(s.state == "failed" for s in state.submaps.values()):
                state.last_error = None
            repo.put_state(tenant, map_id, state)
        reset = [state.submaps[sid].model_copy(deep=True) for sid in ids]
    for sid in ids:
        queue.enqueue(submap_job(repo, tenant, map_id, sid))
    if ids:
        log.info("submaps retried", extra={"map_id": map_id, "submaps": ids})
    return reset


def has_room(repo: MapRepository, min_free_bytes: int = 0) -> bool:
    """Whether storage has room to retry work that failed for lack of it: at least ``min_free_bytes`` and
    ``RETRY_MIN_FREE_BYTES`` free."""
    return repo.storage.free_bytes() >= max(min_free_bytes, RETRY_MIN_FREE_BYTES)


class QueueSnapshot:
    """The queue's outstanding jobs of every map, read once (lazily, by the first map that needs them) for a
    reconciliation pass over many maps; ``at`` is the time of the read. A submap queued after it is not in it
    and is judged at ``at`` (so not stalled); a map job it does not show is asked of the queue again before one
    is enqueued."""

    def __init__(self, queue: JobQueue) -> None:
        self.queue = queue
        self.at = 0.0
        self._jobs: dict[tuple[str, str], list[Job]] | None = None

    def outstanding(self, tenant: str, map_id: str) -> list[Job]:
        if self._jobs is None:
            self.at = time.time()
            self._jobs = self.queue.outstanding_by_map()
        return self._jobs.get((tenant, map_id), [])


def reconcile_map(repo: MapRepository, queue: JobQueue, tenant: str, map_id: str, *,
                  retry_transient: bool = False, stall_grace_s: float = 0.0,
                  snapshot: QueueSnapshot | None = None) -> Counter[str]:
    """Enqueue the missing jobs of one map (``retry_transient``: also retry submaps failed by a transient
    error; ``stall_grace_s``: see ``stalled_submaps``; 0 at start-up, when this process enqueues nothing yet;
    ``snapshot``: the pass's one read of the queue, else the queue is asked about this map alone).
    Returns the number enqueued per kind, and ``stalled``: submaps found without their job."""
    counts: Counter[str] = Counter()
    try:
        mrec = repo.get_map(tenant, map_id)
    except NotFoundError:
        return counts
    config = MapConfig(**mrec.config)
    state = repo.get_state(tenant, map_id)
    in_work = any(s.state in ("pending", "processing") for s in state.submaps.values())
    n_done = sum(1 for s in state.submaps.values() if s.state == "done")
    map_behind = False  # the last map job left an older map version than the current one
    # a trajectory update whose map job was lost (stored, then the queue was unreachable: its PUT answered 503
    # and the client's re-send is a no-op): the submaps it bent are not rebuilt until a map job does it
    trajectory_behind = False
    if (config.submap_scale_opt and n_done >= 2) or (n_done and state.trajectory_version):
        key = repo.map_applied_key(tenant, map_id)
        applied = repo.storage.get_json(key) if repo.storage.exists(key) else {}
        map_behind = config.submap_scale_opt and n_done >= 2 and applied.get("map_version") != state.map_version
        # (a record written before this field existed counts as up to date: no rebuild pass over old maps)
        done_version = applied.get("trajectory_version", state.trajectory_version if applied else 0)
        trajectory_behind = int(done_version) < state.trajectory_version
    # the queue is asked only about maps with something to check (an idle, settled map costs no queue call)
    out: list[Job] = []
    now: float | None = None
    if in_work or map_behind or trajectory_behind:
        if snapshot is None:
            out = queue.outstanding(tenant, map_id)
        else:
            out, now = snapshot.outstanding(tenant, map_id), snapshot.at
    for sid in stalled_submaps(state, out, stall_grace_s, now=now):
        job = submap_job(repo, tenant, map_id, sid)
        queue.enqueue(job)
        counts[job.kind] += 1
        counts["stalled"] += 1
    if retry_transient and any(s.state == "failed" and s.failure == "transient" for s in state.submaps.values()):
        counts["retried"] += len(retry_failed(repo, queue, tenant, map_id, transient_only=True))
    # only when nothing of the map is under way: a submap job in work enqueues its own map job when it ends
    if ((map_behind or trajectory_behind) and not out and not counts
            and (snapshot is None or not queue.outstanding(tenant, map_id))):
        queue.enqueue(new_job(MAP, tenant, map_id, MapPayload("all", trajectory_update=trajectory_behind)))
        counts[MAP] += 1
    return counts


def reconcile(repo: MapRepository, queue: JobQueue, *, sweep: bool = True, retry_transient: bool = True,
              min_free_bytes: int = 0, leftover_max_age_s: float = LEFTOVER_MAX_AGE_S,
              stall_grace_s: float = 0.0) -> Counter[str]:
    """Reconcile every map of every tenant (under the queue's reconciliation lock). ``sweep``: also remove
    leftovers of interrupted writes; ``retry_transient``: retry submaps failed by a transient error when storage
    has at least ``min_free_bytes`` free. Returns counts per kind (and ``stalled``, ``retried``, ``leftovers``)."""
    counts: Counter[str] = Counter()
    retry = retry_transient and has_room(repo, min_free_bytes)
    with queue.reconcile_lock():
        counts["lanes"] += queue.resume()
        snapshot = QueueSnapshot(queue)  # one read of the queue for every map (not one per map)
        for tenant in repo.list_tenants():
            for mrec in repo.list_maps(tenant):
                try:
                    counts += reconcile_map(repo, queue, tenant, mrec.map_id, retry_transient=retry,
                                            stall_grace_s=stall_grace_s, snapshot=snapshot)
                except Exception:  # one broken map must not stop the others
                    log.exception("reconciling map %s/%s failed", tenant, mrec.map_id)
    if sweep:
        counts["leftovers"] += repo.storage.sweep_leftovers(leftover_max_age_s)
    enq = {k: v for k, v in counts.items() if v}
    log.info("reconciliation: %s", ", ".join(f"{v} {k}" for k, v in enq.items()) if enq else "nothing to do")
    return counts


@dataclass(frozen=True)
class ReconcileReport:
    """One reconciliation pass: when it ran (Unix s), what it did (``counts``), or the error that stopped it."""

    at: float
    counts: dict[str, int]
    error: str | None = None


class Reconciler:
    """Runs ``reconcile`` at start-up and then every ``interval_s`` seconds (0: start-up only) in a daemon
    thread, so that a lost queue (Redis data gone while the processes run) stalls nothing for longer than one
    interval. ``last`` is the latest pass (readiness reports it)."""

    def __init__(self, repo: MapRepository, queue: JobQueue, interval_s: float, *, min_free_bytes: int = 0,
                 leftover_max_age_s: float = LEFTOVER_MAX_AGE_S) -> None:
        self.repo = repo
        self.queue = queue
        self.interval_s = interval_s
        self.min_free_bytes = min_free_bytes
        self.leftover_max_age_s = leftover_max_age_s
        self.last: ReconcileReport | None = None
        self.passes = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()

    def run_pass(self) -> ReconcileReport:
        """One pass now (the first, and every ``SWEEP_EVERY``-th, also sweeps leftovers)."""
        with self._lock:
            sweep = self.passes % SWEEP_EVERY == 0
            self.passes += 1
            try:
                counts = reconcile(self.repo, self.queue, sweep=sweep, min_free_bytes=self.min_free_bytes,
                                   leftover_max_age_s=self.leftover_max_age_s,
                                   stall_grace_s=0.0 if self.passes == 1 else STALL_GRACE_S)
                report = ReconcileReport(time.time(), {k: v for k, v in counts.items() if v})
            except Exception as e:  # e.g. Redis unreachable: the next pass tries again
                log.exception("reconciliation pass failed")
                report = ReconcileReport(time.time(), {}, f"{type(e).__name__}: {e}")
            self.last = report
            return report

    def start(self) -> None:
        """The start-up pass and the periodic ones, in a daemon thread (the caller goes on at once)."""
        self._spawn(first=True)

    def start_periodic(self) -> None:
        """Only the periodic passes (the start-up pass was run with ``run_pass``)."""
        self._spawn(first=False)

    def _spawn(self, first: bool) -> None:
        self._stop.clear()
        self._thread = threading.Thread(target=self._loop, args=(first,), name="scarf-reconcile", daemon=True)
        self._thread.start()

    def _loop(self, first: bool) -> None:
        if first:
            self.run_pass()
        while self.interval_s > 0 and not self._stop.wait(self.interval_s):
            self.run_pass()

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
