"""Job queues. ``EmbeddedQueue``: in-process worker threads (default, no external service).

The distributed queue (``redis_queue.RedisQueue``) implements the same interface; both run jobs with
the same ``executor.JobExecutor``, so they give the same guarantees to the job code:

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
from abc import ABC, abstractmethod
from collections import Counter, deque
from collections.abc import Iterator

from scarf_service.jobs.executor import JobExecutor, Outcome, backoff_delay, wait_until
from scarf_service.jobs.job import FailureHandler, Job, JobHandler
from scarf_service.jobs.kinds import DEPTH, JOB_KINDS, MAP, SUBMAP, parse_kinds
from scarf_service.process import lower_os_thread_priority, name_os_thread

__all__ = ["EmbeddedQueue", "FailureHandler", "Job", "JobHandler", "JobQueue", "backoff_delay",
           "counted_failures", "instrumented", "parse_kinds"]

log = logging.getLogger("scarf.jobs")
MapJobCounts = dict[str, dict[str, int]]  # {"queued": {kind: n}, "running": {kind: n}}
LANE = "lane"  # the kind of the token that makes a worker drain a map's lane (embedded queue)
POLL_S = 0.1  # how long an idle embedded worker waits on its queue before checking for stop
JOIN_POLL_S = 0.02  # how often ``join`` looks whether the queue is idle


class JobQueue(ABC):
    """Enqueue side used by the service; consume side started by workers. Every method is part of the
    contract (reconciliation, the status endpoint and the metrics rely on each of them)."""

    @abstractmethod
    def enqueue(self, job: Job, delay: float = 0.0) -> str:
        """Queue ``job`` (after ``delay`` seconds; map jobs: at the end of their map's lane). Returns its id."""

    @abstractmethod
    def pending(self, kind: str | None = None) -> int:
        """Jobs queued but not started (of ``kind`` or all)."""

    def backlog(self, max_age_s: float = 0.0) -> int:
        """Queued depth and submap jobs, the figure uploads are refused on (``SCARF_MAX_QUEUE_DEPTH``). A backend
        whose count costs a round trip may answer from a count up to ``max_age_s`` old (plus its own enqueues
        since); this default counts now."""
        return self.pending(DEPTH) + self.pending(SUBMAP)

    @abstractmethod
    def running(self) -> int:
        """Jobs running now."""

    @abstractmethod
    def start(self, handler: JobHandler, on_failure: FailureHandler, *, kinds: set[str] | None = None,
              threads: int | None = None) -> None:
        """Consume jobs of ``kinds`` (default: all) with ``threads`` worker threads (default: the backend's)."""

    @abstractmethod
    def stop(self, timeout: float = 10.0) -> None:
        """Stop consuming, letting running jobs finish."""

    @abstractmethod
    def join(self, timeout: float = 60.0) -> bool:
        """Wait until no job is queued or running (tests, offline runs). True when idle."""

    @abstractmethod
    def busy_maps(self) -> set[tuple[str, str]]:
        """(tenant, map_id) pairs with queued or running jobs."""

    @abstractmethod
    def healthy(self) -> bool:
        """Whether the queue can take jobs (distributed: Redis answers)."""

    @abstractmethod
    def live_workers(self) -> int:
        """Worker threads (embedded) or worker processes (distributed: heartbeating) consuming now."""

    @abstractmethod
    def outstanding(self, tenant: str, map_id: str) -> list[Job]:
        """Jobs of one map that are queued or running (not yet completed or failed for good)."""

    @abstractmethod
    def outstanding_by_map(self) -> dict[tuple[str, str], list[Job]]:
        """Every queued or running job, by (tenant, map_id): one read of the queue for a pass over many maps
        (reconciliation), where ``outstanding`` per map would read the whole queue once per map."""

    @abstractmethod
    def map_jobs(self, tenant: str, map_id: str) -> MapJobCounts:
        """What is queued and running for one map: ``{"queued": {kind: n}, "running": {kind: n}}``."""

    @abstractmethod
    def record_stages(self, timings: dict[str, float]) -> None:
        """Per-stage seconds of one submap, for fleet-wide metrics (distributed: kept in Redis)."""

    @abstractmethod
    def resume(self) -> int:
        """Re-issue what the queue itself may have lost in a crash (distributed: map-lane drains). Returns how
        many."""

    @abstractmethod
    def reconcile_lock(self) -> contextlib.AbstractContextManager[None]:
        """Held while a reconciliation pass runs (several processes may start at once)."""


class EmbeddedQueue(JobQueue):
    """Worker threads in this process. Retries with exponential back-off, then ``on_failure``.

    Map-level jobs go to a per-map lane (a FIFO); a token in the shared queue makes one thread drain
    the lane, so map jobs of one map never overlap and run in enqueue order, whatever ``workers`` is.
    """

    def __init__(self, workers: int = 1, retries: int = 3, backoff_s: float = 0.5, nice: int = 0) -> None:
        """``nice``: added to each worker thread's nice value (0: none), so that the API threads of the same
        process are scheduled first when the cores are busy."""
        self.workers = workers
        self.nice = nice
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
        self._executor: JobExecutor | None = None
        self._reconciling = threading.Lock()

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
                token = Job(kind=LANE, tenant=job.tenant, map_id=job.map_id)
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

    def outstanding_by_map(self) -> dict[tuple[str, str], list[Job]]:
        out: dict[tuple[str, str], list[Job]] = {}
        with self._lock:
            for j in self._jobs.values():
                out.setdefault((j.tenant, j.map_id), []).append(j)
        return out

    def map_jobs(self, tenant: str, map_id: str) -> MapJobCounts:
        queued: Counter[str] = Counter()
        running: Counter[str] = Counter()
        with self._lock:
            for j in self._jobs.values():
                if (j.tenant, j.map_id) == (tenant, map_id):
                    (running if j.job_id in self._started else queued)[j.kind] += 1
        return {"queued": dict(queued), "running": dict(running)}

    def healthy(self) -> bool:
        return True  # in-process: nothing to reach

    def live_workers(self) -> int:
        return sum(t.is_alive() for t in self._threads)

    def record_stages(self, timings: dict[str, float]) -> None:
        """Nothing to share: this process's stage histogram is the fleet's (``tasks.observe_stages``)."""

    def resume(self) -> int:
        return 0  # the queue lives and dies with the process: nothing of it survives a crash

    @contextlib.contextmanager
    def reconcile_lock(self) -> Iterator[None]:
        with self._reconciling:
            yield

    # -- consume side ------------------------------------------------------------------------------
    def start(self, handler: JobHandler, on_failure: FailureHandler, *, kinds: set[str] | None = None,
              threads: int | None = None) -> None:
        if kinds is not None and set(kinds) != set(JOB_KINDS):
            raise ValueError("the embedded queue runs every job kind")
        self._executor = JobExecutor(handler, on_failure, self, retries=self.retries, backoff_s=self.backoff_s)
        self._stop.clear()
        for i in range(threads or self.workers):
            t = threading.Thread(target=self._loop, name=f"scarf-worker-{i}", daemon=True)
            t.start()
            self._threads.append(t)

    def stop(self, timeout: float = 10.0) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout)
        self._threads.clear()

    def join(self, timeout: float = 60.0) -> bool:
        def idle() -> bool:
            with self._lock:
                return not self._jobs

        return wait_until(idle, timeout, JOIN_POLL_S)

    def _loop(self) -> None:
        """A worker thread: it survives anything a job, its bookkeeping or its failure handler raises. Its OS name
        is its Python name (``scarf-worker-N``), so that its CPU shows apart from the API's in ``top -H``."""
        name_os_thread(threading.current_thread().name)
        lower_os_thread_priority(self.nice)
        while not self._stop.is_set():
            try:
                self._step()
            except Exception:
                log.exception("embedded worker: unexpected error (the worker goes on)")
                time.sleep(POLL_S)

    def _step(self) -> None:
        """Take one due item off the queue and run it (a job, or a map lane to drain)."""
        try:
            due, seq, job = self._q.get(timeout=POLL_S)
        except queue.Empty:
            return
        wait = due - time.monotonic()
        if wait > 0:  # delayed retry not due yet: put it back
            self._q.put((due, seq, job))
            time.sleep(min(wait, 0.05))
            return
        if job.kind == LANE:
            self._drain((job.tenant, job.map_id))
        else:
            self._run(job)

    def _run(self, job: Job) -> None:
        """One run of a job; a failed one with retries left comes back after its back-off."""
        assert self._executor is not None
        if not self._executor.run_once(job, can_retry=job.attempt < self.retries):
            job.attempt += 1
            self._requeue(job, self._executor.retry_delay(job.attempt))

    def _drain(self, key: tuple[str, str]) -> None:
        """Run the map's lane jobs in order; a second token for a lane being drained is dropped."""
        assert self._executor is not None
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
                self._executor.run_in_place(job)
                with self._lock:
                    lane.popleft()
        finally:
            with self._lock:
                self._draining.discard(key)
                if self._lanes.get(key) and not self._stop.is_set():  # jobs left (stopping): a new token
                    self._seq += 1
                    self._q.put((time.monotonic(), self._seq, Job(kind=LANE, tenant=key[0], map_id=key[1])))

    # -- RunLog: the executor's bookkeeping ---------------------------------------------------------
    def started(self, job: Job) -> None:
        with self._lock:
            if job.job_id not in self._started:
                self._pending[job.kind] -= 1
                self._started.add(job.job_id)
            self._running_kinds[job.kind] += 1

    def ended(self, job: Job, outcome: Outcome, seconds: float, finished: bool) -> None:
        with self._lock:
            self._running_kinds[job.kind] -= 1
            if finished:
                self._jobs.pop(job.job_id, None)
                self._started.discard(job.job_id)
            elif job.kind != MAP:  # waiting for its retry: queued again (lane jobs are retried in place)
                self._started.discard(job.job_id)
                self._pending[job.kind] += 1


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
