"""Running one job, the same for every queue backend: run, retry with back-off, record, fail, warn.

A backend supplies only its transport and a ``RunLog`` (its bookkeeping of what runs); the executor
calls the handler, counts retries, logs, calls ``on_failure`` once when a job has used up its retries.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Literal, Protocol

from scarf_service.jobs.job import FailureHandler, Job, JobHandler
from scarf_service.logs import job_id_var

log = logging.getLogger("scarf.jobs")

MAX_BACKOFF_S = 60.0  # the longest wait before a retry (both backends)
Outcome = Literal["done", "retries", "failed"]  # what one run of a job came to ("retries": it runs again)


def backoff_delay(backoff_s: float, attempt: int, max_s: float = MAX_BACKOFF_S) -> float:
    """Seconds before retry ``attempt`` (1-based): ``backoff_s * 2**(attempt-1)``, at most ``max_s``."""
    return min(max_s, backoff_s * 2.0 ** max(0, attempt - 1))


def wait_until(pred: Callable[[], bool], timeout: float, interval: float = 0.02) -> bool:
    """Poll ``pred`` until it holds (True) or ``timeout`` seconds passed (False)."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(interval)
    return False


class RunLog(Protocol):
    """A backend's bookkeeping around one run of a job."""

    def started(self, job: Job) -> None:
        """The job starts running (again)."""

    def ended(self, job: Job, outcome: Outcome, seconds: float, finished: bool) -> None:
        """The run ended; ``finished``: the job is done or failed for good (no longer outstanding)."""


def _count_retry(kind: str) -> None:
    from scarf_service.metrics import JOB_RETRIES  # late: keeps the queue importable without metrics

    JOB_RETRIES.labels(kind=kind).inc()


class JobExecutor:
    """Runs jobs with ``handler``; ``retries`` retries, then ``on_failure`` once."""

    def __init__(self, handler: JobHandler, on_failure: FailureHandler, runlog: RunLog, *, retries: int,
                 backoff_s: float, interrupts: tuple[type[BaseException], ...] = ()) -> None:
        self.handler = handler
        self.on_failure = on_failure
        self.runlog = runlog
        self.retries = retries
        self.backoff_s = backoff_s
        self._caught: tuple[type[BaseException], ...] = (Exception, *interrupts)  # interrupts: e.g. a time limit

    def run_once(self, job: Job, can_retry: bool) -> bool:
        """Run ``job`` once. True when it is finished (done, or failed for good after ``on_failure``).

        False when it is to run again: it failed with retries left, or it failed for good but recording that
        failed too (``on_failure`` raised, e.g. a full disk): the job then stays outstanding and runs again
        after a back-off, so a failure is never lost and a job that works once the cause is gone completes.
        Never raises for an exception of the job or of ``on_failure``."""
        self.runlog.started(job)
        token = job_id_var.set(job.job_id)
        t0 = time.perf_counter()
        outcome: Outcome = "done"
        try:
            self.handler(job)
        except self._caught as e:
            if can_retry:
                outcome = "retries"
                _count_retry(job.kind)
                log.warning("job %s (%s) failed, retry %d: %s", job.job_id, job.kind, job.attempt + 1, e)
            else:
                outcome = "failed"
                log.error("job %s (%s) failed for good: %s", job.job_id, job.kind, e, exc_info=True)
                try:
                    self.on_failure(job, e)
                except Exception as record_error:
                    outcome = "retries"
                    log.error("job %s (%s): recording its failure failed (%s); it runs again later",
                              job.job_id, job.kind, record_error)
        finally:
            job_id_var.reset(token)
            self.runlog.ended(job, outcome, time.perf_counter() - t0, outcome != "retries")
        return outcome != "retries"

    def retry_delay(self, attempt: int) -> float:
        """Seconds before retry ``attempt`` (1-based)."""
        return backoff_delay(self.backoff_s, attempt)

    def run_in_place(self, job: Job) -> None:
        """Run ``job`` until it is finished, retrying in place with back-off (map-lane jobs: the jobs behind
        it in its lane wait)."""
        attempt = 0
        while True:  # beyond the retries only while recording the failure fails (``run_once``)
            job.attempt = attempt
            if self.run_once(job, can_retry=attempt < self.retries):
                return
            attempt += 1
            time.sleep(self.retry_delay(attempt))
