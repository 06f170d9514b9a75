"""Job queues. ``EmbeddedQueue``: in-process worker threads (default, no external service).

The distributed queue (``redis_queue.RedisQueue``) implements the same interface; the job functions
are the same. Both give the same guarantees to the job code:

- at least once: a job may run again after a crash, so every job is idempotent;
- map-level jobs (kind ``map``) of one map run one at a time, in the order they were enqueued
  (a per-map *lane*: the queue holds them in a FIFO and one worker at a time drains it);
- a failing job is retried with exponential back-off, then ``on_failure`` is called once.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
import time
import uuid
from abc import ABC, abstractmethod
from collections import Counter, deque
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from typing import Any

from scarf_service.jobs.kinds import JOB_KINDS, MAP
from scarf_service.logs import job_id_var

log = logging.getLogger("scarf.jobs")


@dataclass
class Job:
    """A unit of work. ``payload`` is JSON-serializable; jobs are idempotent and run at least once.

    ``seq`` is the per-map sequence number of a map-level job (set by the queue on enqueue).
    """

    kind: str
    tenant: str
    map_id: str
    payload: dict = field(default_factory=dict)
    job_id: str = field(default_factory=lambda: uuid.uuid4().hex[:16])
    attempt: int = 0
    enqueued_at: float = field(default_factory=time.time)
    seq: int = 0

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> Job:
        names = set(cls.__dataclass_fields__)
        return cls(**{k: v for k, v in d.items() if k in names})


JobHandler = Callable[[Job], None]
FailureHandler = Callable[[Job, BaseException], None]


class JobQueue(ABC):
    """Enqueue side used by the service; consume side started by workers."""

    @abstractmethod
    def enqueue(self, job: Job) -> str: ...

    @abstractmethod
    def pending(self, kind: str | None = None) -> int:
        """Jobs queued but not started (of ``kind`` or all)."""

    @abstractmethod
    def running(self) -> int: ...

    def start(self, handler: JobHandler, on_failure: FailureHandler) -> None:  # noqa: B027 - optional
        """Start consuming (embedded mode); the distributed queue consumes in `scarf worker`."""

    def stop(self, timeout: float = 10.0) -> None:  # noqa: B027 - optional
        """Stop consuming, letting running jobs finish."""

    def busy_maps(self) -> set[tuple[str, str]]:
        """(tenant, map_id) pairs with queued or running jobs."""
        return set()

    def healthy(self) -> bool:
        return True

    def outstanding(self, tenant: str, map_id: str) -> list[Job]:
        """Jobs of one map that are queued or running (not yet completed or failed for good)."""
        return []

    def map_jobs(self, tenant: str, map_id: str) -> dict[str, dict[str, int]]:
        """What is queued and running for one map: ``{"queued": {kind: n}, "running": {kind: n}}``."""
        return {"queued": {}, "running": {}}

    def record_stages(self, timings: dict[str, float]) -> None:  # noqa: B027 - optional
        """Per-stage seconds of one submap, for fleet-wide metrics (distributed: kept in Redis)."""

    def resume(self) -> int:
        """Re-issue what the queue itself may have lost in a crash (distributed: map-lane drains)."""
        return 0

    @contextlib.contextmanager
    def reconcile_lock(self) -> Iterator[None]:
        """Held while a reconciliation pass runs (several processes may start at once)."""
        yield


def backoff_delay(backoff_s: float, attempt: int, max_s: float = 60.0) -> float:
    """Seconds before retry ``attempt`` (1-based): ``backoff_s * 2**(attempt-1)``, at most ``max_s``."""
    return min(max_s, backoff_s * 2 ** max(0, attempt - 1))


class EmbeddedQueue(JobQueue):
    """Worker threads in this process. Retries with exponential back-off, then ``on_failure``.

    Map-level jobs go to a per-map lane (a FIFO); a token in the shared queue makes one thread drain
    the lane, so map jobs of one map never overlap and run in enqueue order, whatever ``workers`` is.
    """

    def __init__(self, workers: int = 1, retries: int = 3, backoff_s: float = 0.5) -> None:
        self.workers = workers
        self.retries = retries
        self.backoff_s = backoff_s
        self._q: queue.PriorityQueue[tuple[float, int, Job]] = queue.PriorityQueue()
        self._seq = 0
        self._lock = threading.Lock()
        self._pending: Counter[str] = Counter()
        self._running_kinds: Counter[str] = Counter()
        self._jobs: dict[str, Job] = {}  # outstanding: queued, delayed or running
        self._started: set[str] = set()
        self._lanes: dict[tuple[str, str], deque[Job]] = {}
        self._draining: set[tuple[str, str]] = set()
        self._map_seq: Counter[tuple[str, str]] = Counter()
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()
        self._handler: JobHandler | None = None
        self._on_failure: FailureHandler | None = None

    # -- enqueue side ------------------------------------------------------------------------------
    def enqueue(self, job: Job, delay: float = 0.0) -> str:
        with self._lock:
            self._seq += 1
            self._jobs[job.job_id] = job
            self._pending[job.kind] += 1
            if job.kind == MAP:
                key = (job.tenant, job.map_id)
                self._map_seq[key] += 1
                job.seq = self._map_seq[key]
                self._lanes.setdefault(key, deque()).append(job)
                token = Job(kind="lane", tenant=job.tenant, map_id=job.map_id)
                self._q.put((time.monotonic(), self._seq, token))
            else:
                self._q.put((time.monotonic() + delay, self._seq, job))
        return job.job_id

    def _requeue(self, job: Job, delay: float) -> None:
        with self._lock:
            self._seq += 1
            self._q.put((time.monotonic() + delay, self._seq, job))

    def pending(self, kind: str | None = None) -> int:
        with self._lock:
            return self._pending[kind] if kind else sum(self._pending.values())

    def running(self) -> int:
        with self._lock:
            return sum(self._running_kinds.values())

    def busy_maps(self) -> set[tuple[str, str]]:
        with self._lock:
            return {(j.tenant, j.map_id) for j in self._jobs.values()}

    def outstanding(self, tenant: str, map_id: str) -> list[Job]:
        with self._lock:
            return [j for j in self._jobs.values() if (j.tenant, j.map_id) == (tenant, map_id)]

    def map_jobs(self, tenant: str, map_id: str) -> dict[str, dict[str, int]]:
        queued: Counter[str] = Counter()
        running: Counter[str] = Counter()
        with self._lock:
            for j in self._jobs.values():
                if (j.tenant, j.map_id) == (tenant, map_id):
                    (running if j.job_id in self._started else queued)[j.kind] += 1
        return {"queued": dict(queued), "running": dict(running)}

    # -- consume side ------------------------------------------------------------------------------
    def start(self, handler: JobHandler, on_failure: FailureHandler) -> None:
        self._handler, self._on_failure = handler, on_failure
        self._stop.clear()
        for i in range(self.workers):
            t = threading.Thread(target=self._loop, name=f"scarf-worker-{i}", daemon=True)
            t.start()
            self._threads.append(t)

    def stop(self, timeout: float = 10.0) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout)
        self._threads.clear()

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                due, seq, job = self._q.get(timeout=0.1)
            except queue.Empty:
                continue
            wait = due - time.monotonic()
            if wait > 0:  # delayed retry not due yet: put it back
                self._q.put((due, seq, job))
                time.sleep(min(wait, 0.05))
                continue
            if job.kind == "lane":
                self._drain((job.tenant, job.map_id))
            else:
                self._run_one(job)

    def _drain(self, key: tuple[str, str]) -> None:
        """Run the map's lane jobs in order; a second token for a lane being drained is dropped."""
        with self._lock:
            if key in self._draining:
                return
            self._draining.add(key)
        try:
            while not self._stop.is_set():
                with self._lock:
                    lane = self._lanes.get(key)
                    if not lane:
                        self._draining.discard(key)
                        self._lanes.pop(key, None)
                        return
                    job = lane[0]
                for attempt in range(self.retries + 1):
                    job.attempt = attempt
                    if self._run_one(job, lane_retry=attempt < self.retries):
                        break
                    time.sleep(backoff_delay(self.backoff_s, attempt + 1))
                with self._lock:
                    lane.popleft()
        finally:
            with self._lock:
                self._draining.discard(key)
                if self._lanes.get(key) and not self._stop.is_set():  # jobs left (stopping): a new token
                    self._seq += 1
                    self._q.put((time.monotonic(), self._seq, Job(kind="lane", tenant=key[0], map_id=key[1])))

    def _run_one(self, job: Job, lane_retry: bool | None = None) -> bool:
        """Run ``job`` once. True when it is finished (done or failed for good)."""
        with self._lock:
            if job.job_id not in self._started:
                self._pending[job.kind] -= 1
                self._started.add(job.job_id)
            self._running_kinds[job.kind] += 1
        token = job_id_var.set(job.job_id)
        finished = True
        try:
            assert self._handler is not None
            self._handler(job)
        except Exception as e:
            can_retry = lane_retry if lane_retry is not None else job.attempt < self.retries
            if can_retry:
                _count_retry(job.kind)
                finished = False
                log.warning("job %s (%s) failed, retry %d: %s", job.job_id, job.kind, job.attempt + 1, e)
                if lane_retry is None:  # lane jobs are retried in place by the drainer
                    job.attempt += 1
                    self._requeue(job, backoff_delay(self.backoff_s, job.attempt))
            else:
                log.error("job %s (%s) failed for good: %s", job.job_id, job.kind, e, exc_info=True)
                if self._on_failure:
                    self._on_failure(job, e)
        finally:
            job_id_var.reset(token)
            with self._lock:
                self._running_kinds[job.kind] -= 1
                if finished:
                    self._jobs.pop(job.job_id, None)
                    self._started.discard(job.job_id)
                elif lane_retry is None:  # waiting for its retry: queued again
                    self._started.discard(job.job_id)
                    self._pending[job.kind] += 1
        return finished

    def join(self, timeout: float = 60.0) -> bool:
        """Wait until nothing is queued or running (tests, offline runs). True when idle."""
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            with self._lock:
                if not self._jobs:
                    return True
            time.sleep(0.02)
        return False


def instrumented(handler: JobHandler) -> JobHandler:
    """``handler`` that also records its duration in the job-duration histogram."""
    from scarf_service.metrics import JOB_SECONDS

    def handle(job: Job) -> None:
        t0 = time.perf_counter()
        try:
            handler(job)
        finally:
            JOB_SECONDS.labels(kind=job.kind).observe(time.perf_counter() - t0)

    return handle


def counted_failures(on_failure: FailureHandler) -> FailureHandler:
    """``on_failure`` that also counts jobs failed for good."""
    from scarf_service.metrics import JOB_FAILURES

    def handle(job: Job, exc: BaseException) -> None:
        JOB_FAILURES.labels(kind=job.kind).inc()
        on_failure(job, exc)

    return handle


def _count_retry(kind: str) -> None:
    from scarf_service.metrics import JOB_RETRIES  # late: keeps the queue importable without metrics

    JOB_RETRIES.labels(kind=kind).inc()


def parse_kinds(kinds: Any) -> set[str]:
    """A set of job kinds from ``"all"``, a comma string or an iterable; raises ValueError on unknown kinds."""
    items = kinds.split(",") if isinstance(kinds, str) else list(kinds)
    ks = {k.strip() for k in items if k and k.strip()}
    if "all" in ks:
        return set(JOB_KINDS)
    bad = sorted(ks - set(JOB_KINDS))
    if bad or not ks:
        raise ValueError(f"unknown job kinds {bad}; expected a comma list of {list(JOB_KINDS)}")
    return ks
