"""`scarf worker`: a long-lived process that consumes jobs from Redis (distributed mode).

It keeps its backends (depth model on the GPU, matcher) loaded between jobs, reconciles stored state
with the queue at start-up, and stops gracefully on SIGTERM/SIGINT (the job under way finishes; what
it had prefetched goes back to Redis). Killed hard, its unacknowledged job is redelivered to another
worker once it has missed heartbeats for ``SCARF_VISIBILITY_TIMEOUT_S``.
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
import time

from scarf_service.compose import build_workers
from scarf_service.config import Settings
from scarf_service.jobs.events import EventBus
from scarf_service.jobs.job import Job
from scarf_service.jobs.kinds import parse_kinds
from scarf_service.jobs.reconcile import Reconciler
from scarf_service.jobs.redis_queue import RedisQueue
from scarf_service.metrics import JOBS_RUNNING, serve_metrics, watch_worker

log = logging.getLogger("scarf.worker")
CONNECT_WAIT_S = 60.0  # how long a starting worker waits for Redis


def run_worker(settings: Settings, kinds: set[str] | str | None = None, threads: int = 1) -> int:
    """Consume jobs of ``kinds`` (default: the settings' worker kinds) until SIGTERM/SIGINT. Exit status."""
    try:
        wanted = parse_kinds(kinds if kinds else settings.worker_kinds)
    except ValueError as e:
        print(f"scarf worker: --kinds: {e}", file=sys.stderr)
        return 2
    queue = RedisQueue.from_settings(settings)
    t_end = time.monotonic() + CONNECT_WAIT_S
    while not queue.healthy():
        if time.monotonic() > t_end:
            print(f"scarf worker: Redis at {settings.redis_url} is unreachable", file=sys.stderr)
            return 1
        time.sleep(0.5)
    # live events reach the API's SSE clients through the Redis channel
    parts = build_workers(settings, queue=queue, bus=EventBus(settings.redis_url))
    stop = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        log.info("signal %d: stopping after the jobs under way", signum)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    reconciler = Reconciler(parts.repo, queue, settings.reconcile_interval_s, min_free_bytes=settings.min_free_bytes)
    reconciler.run_pass()  # before consuming: what a crash lost is queued again first
    handler = parts.handler()

    def handle(job: Job) -> None:
        with JOBS_RUNNING.track_inprogress():  # scarf_jobs_running of this worker's /metrics
            handler(job)

    queue.start(handle, parts.on_failure(), kinds=wanted, threads=threads)
    reconciler.start_periodic()
    watch_worker(lambda: consuming(queue))
    server = None
    if settings.worker_metrics_port:  # once ready: a healthcheck on it then means "consuming"
        try:
            server, _ = serve_metrics(settings.host, settings.worker_metrics_port)
        except OSError as e:
            print(f"scarf worker: cannot serve metrics on {settings.host}:{settings.worker_metrics_port} "
                  f"(SCARF_WORKER_METRICS_PORT): {e}", file=sys.stderr)
            reconciler.stop()
            queue.stop(timeout=settings.job_timeout_s)
            return 1
        log.info("scarf worker metrics on http://%s:%d/metrics", settings.host, settings.worker_metrics_port)
    log.info("scarf worker ready (pid %d, kinds %s, data_dir %s)", os.getpid(), ",".join(sorted(wanted)),
             settings.data_dir)
    while not stop.wait(1.0):
        pass
    reconciler.stop()
    queue.stop(timeout=settings.job_timeout_s)
    if server is not None:
        server.shutdown()
        server.server_close()
    return 0


def consuming(queue: RedisQueue) -> bool:
    """True while ``queue`` consumes: its Dramatiq consumer and worker threads are all alive and Redis answers."""
    return queue.consuming() and queue.healthy()
