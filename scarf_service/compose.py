"""The composition root: settings -> storage -> repository -> queue -> runner -> service. No HTTP here.

``scarf serve`` (``http.app``), ``scarf worker``, ``scarf map``, the benchmarks and the tests build their
object graph with these functions, so each of them runs the same wiring.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

from scarf_service.config import Settings
from scarf_service.jobs.events import EventBus
from scarf_service.jobs.fused import FusedMaps
from scarf_service.jobs.queue import EmbeddedQueue, FailureHandler, JobHandler, JobQueue, counted_failures, instrumented
from scarf_service.jobs.reads import MapReader
from scarf_service.jobs.service import MapService
from scarf_service.jobs.tasks import JobRunner
from scarf_service.storage.local import LocalStorage
from scarf_service.storage.repository import MapRepository


@dataclass
class Workers:
    """What a worker process needs: the job runner over one repository and queue."""

    settings: Settings
    repo: MapRepository
    queue: JobQueue
    runner: JobRunner

    def handler(self) -> JobHandler:
        """The runner as a job handler that records job durations."""
        return instrumented(self.runner)

    def on_failure(self) -> FailureHandler:
        """The runner's failure handler that also counts jobs failed for good."""
        return counted_failures(self.runner.on_failure)


@dataclass
class Components(Workers):
    """The whole object graph of an API process or an offline run: the workers' parts and the map service."""

    service: MapService


def build_repository(settings: Settings) -> MapRepository:
    """The repository over the data directory."""
    return MapRepository(LocalStorage(settings.data_dir))


def build_queue(settings: Settings, *, api: bool = False) -> JobQueue:
    """The embedded queue, or the Redis queue in distributed mode (``redis_url`` set). ``api``: for an API
    process, whose calls fail fast (503) while Redis is unreachable instead of waiting for it."""
    if settings.embedded:
        return EmbeddedQueue(workers=settings.embedded_workers, retries=settings.job_retries,
                             nice=settings.embedded_worker_nice)
    from scarf_service.jobs.redis_queue import API_REDIS_RETRY_S, REDIS_RETRY_S, RedisQueue  # late: see above

    return RedisQueue.from_settings(settings, retry_s=API_REDIS_RETRY_S if api else REDIS_RETRY_S)


def build_workers(settings: Settings, queue: JobQueue | None = None, bus: EventBus | None = None,
                  repo: MapRepository | None = None) -> Workers:
    """Repository, queue and job runner (``scarf worker``: no map service). ``bus`` receives live events."""
    repo = repo or build_repository(settings)
    queue = queue or build_queue(settings)
    reader = MapReader(repo)
    runner = JobRunner(repo, queue, settings, reader, FusedMaps(reader))
    if bus is not None:
        runner.listeners.append(bus.publish)
    return Workers(settings, repo, queue, runner)


def build(settings: Settings, queue: JobQueue | None = None, bus: EventBus | None = None, *,
          api: bool = False) -> Components:
    """The whole object graph; the service and the runner share one read model (and its submap cache).
    ``api``: for an API process (see ``build_queue``)."""
    w = build_workers(settings, queue or build_queue(settings, api=api), bus)
    service = MapService(w.repo, w.queue, settings, w.runner.reader, w.runner.fused)
    return Components(settings, w.repo, w.queue, w.runner, service)


def build_service(settings: Settings, queue: JobQueue | None = None, bus: EventBus | None = None) -> MapService:
    """The map service over the data directory (its queue not started; see ``embedded``)."""
    return build(settings, queue, bus).service


def start_workers(parts: Workers, *, counted: bool = True) -> None:
    """Start consuming ``parts.queue`` with the runner (``counted``: failures also go to the metrics)."""
    parts.queue.start(parts.handler(), parts.on_failure() if counted else parts.runner.on_failure)


@contextmanager
def embedded(settings: Settings) -> Iterator[Components]:
    """The object graph with its queue's workers started, stopped on exit (offline runs, benchmarks, tests)."""
    parts = build(settings)
    start_workers(parts, counted=False)
    try:
        yield parts
    finally:
        parts.queue.stop()
