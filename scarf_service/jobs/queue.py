"""Job queues. ``EmbeddedQueue``: in-process worker threads (default, no external service).

The distributed (Redis) queue implements the same interface; the job functions are the same.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
import uuid
from abc import ABC, abstractmethod
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

from scarf_service.logs import job_id_var

log = logging.getLogger("scarf.jobs")


@dataclass
class Job:
    """A unit of work. ``payload`` is JSON-serializable; jobs are idempotent and run at least once."""

    kind: str
    tenant: str
    map_id: str
    payload: dict = field(default_factory=dict)
    job_id: str = field(default_factory=lambda: uuid.uuid4().hex[:16])
    attempt: int = 0
    enqueued_at: float = field(default_factory=time.time)

    def to_dict(self) -> dict:
        return asdict(self)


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


class EmbeddedQueue(JobQueue):
    """Worker threads in this process. Retries with exponential back-off, then ``on_failure``."""

    def __init__(self, workers: int = 1, retries: int = 3, backoff_s: float = 0.5) -> None:
        self.workers = workers
        self.retries = retries
        self.backoff_s = backoff_s
        self._q: queue.PriorityQueue[tuple[float, int, Job]] = queue.PriorityQueue()
        self._seq = 0
        self._lock = threading.Lock()
        self._pending: Counter[str] = Counter()
        self._maps: Counter[tuple[str, str]] = Counter()
        self._running = 0
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()
        self._handler: JobHandler | None = None
        self._on_failure: FailureHandler | None = None

    def enqueue(self, job: Job, delay: float = 0.0) -> str:
        with self._lock:
            self._seq += 1
            self._pending[job.kind] += 1
            self._maps[(job.tenant, job.map_id)] += 1
            self._q.put((time.monotonic() + delay, self._seq, job))
        return job.job_id

    def pending(self, kind: str | None = None) -> int:
        with self._lock:
            return self._pending[kind] if kind else sum(self._pending.values())

    def running(self) -> int:
        with self._lock:
            return self._running

    def busy_maps(self) -> set[tuple[str, str]]:
        with self._lock:
            return {k for k, v in self._maps.items() if v > 0}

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
            with self._lock:
                self._pending[job.kind] -= 1
                self._running += 1
            token = job_id_var.set(job.job_id)
            requeued = False
            try:
                assert self._handler is not None
                self._handler(job)
            except Exception as e:  # noqa: BLE001 - every job failure is handled the same way
                if job.attempt < self.retries:
                    job.attempt += 1
                    delay = self.backoff_s * 2 ** (job.attempt - 1)
                    log.warning("job %s (%s) failed, retry %d in %.1fs: %s", job.job_id, job.kind, job.attempt,
                                delay, e)
                    with self._lock:
                        self._maps[(job.tenant, job.map_id)] -= 1
                    self.enqueue(job, delay=delay)
                    requeued = True
                else:
                    log.error("job %s (%s) failed for good: %s", job.job_id, job.kind, e, exc_info=True)
                    if self._on_failure:
                        self._on_failure(job, e)
            finally:
                job_id_var.reset(token)
                with self._lock:
                    self._running -= 1
                    if not requeued:
                        self._maps[(job.tenant, job.map_id)] -= 1

    def join(self, timeout: float = 60.0) -> bool:
        """Wait until nothing is queued or running (tests, offline runs). True when idle."""
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if self.pending() == 0 and self.running() == 0:
                return True
            time.sleep(0.02)
        return False
