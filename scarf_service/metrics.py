"""Prometheus metrics (one registry per process; `GET /metrics` renders it)."""

from __future__ import annotations

import platform
import threading
from collections.abc import Callable, Iterator
from importlib import metadata
from typing import Any
from wsgiref.simple_server import WSGIServer

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, ProcessCollector, start_http_server
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily, Metric
from prometheus_client.registry import Collector

from scarf_service.jobs.kinds import JOB_KINDS

REGISTRY = CollectorRegistry(auto_describe=True)

HTTP_REQUESTS = Counter("scarf_http_requests_total", "HTTP requests", ["method", "route", "status"],
                        registry=REGISTRY)
HTTP_LATENCY = Histogram("scarf_http_request_seconds", "HTTP request latency", ["method", "route"],
                         buckets=(0.005, 0.01, 0.02, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10), registry=REGISTRY)
UPLOAD_GROUP_SIZE = Histogram("scarf_upload_group_size", "uploads of one map committed together (one state write)",
                              buckets=(1, 2, 4, 8, 16, 32, 64, 256), registry=REGISTRY)
UPLOADS = Counter("scarf_keyframes_uploaded_total", "keyframes stored", ["selected"], registry=REGISTRY)
QUEUE_DEPTH = Gauge("scarf_queue_depth", "jobs queued and not started (all workers)", ["kind"], registry=REGISTRY)
JOBS_RUNNING = Gauge("scarf_jobs_running", "jobs running in this process", registry=REGISTRY)
JOB_SECONDS = Histogram("scarf_job_seconds", "job duration (jobs run in this process)", ["kind"],
                        buckets=(0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 120, 300), registry=REGISTRY)
JOB_FAILURES = Counter("scarf_job_failures_total", "jobs failed for good", ["kind"], registry=REGISTRY)
JOB_RETRIES = Counter("scarf_job_retries_total", "job retries", ["kind"], registry=REGISTRY)
STAGE_BUCKETS: tuple[float, ...] = (0.001, 0.005, 0.01, 0.03, 0.06, 0.1, 0.3, 1, 3, 10, 30)
STAGE_SECONDS = Histogram("scarf_stage_seconds", "engine stage duration per submap (submaps built in this process)",
                          ["stage"], buckets=STAGE_BUCKETS, registry=REGISTRY)

for _kind in JOB_KINDS:  # every kind from the start (zeros), so that rates and dashboards need no "absent" case
    JOB_SECONDS.labels(kind=_kind)
    JOB_FAILURES.labels(kind=_kind)
    JOB_RETRIES.labels(kind=_kind)
SUBMAPS = Gauge("scarf_submaps", "submaps of the stored maps by state (computed at scrape time, cached a few "
                "seconds)", ["state"], registry=REGISTRY)
SUBMAP_STATES: tuple[str, ...] = ("pending", "processing", "done", "failed")
BUILD_INFO = Gauge("scarf_build_info", "the scarf build: version, Python and torch versions (value 1)",
                   ["version", "python", "torch"], registry=REGISTRY)
ProcessCollector(registry=REGISTRY)  # process_resident_memory_bytes, process_cpu_seconds_total, ... (Linux)


def _dist_version(name: str) -> str:
    """The installed version of distribution ``name`` (read from its metadata: torch is not imported)."""
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return "none"


BUILD_INFO.labels(version=_dist_version("scarf-service"), python=platform.python_version(),
                  torch=_dist_version("torch")).set(1)


def serve_metrics(host: str, port: int) -> tuple[WSGIServer, threading.Thread]:
    """Serve this process's registry as Prometheus text on ``http://host:port/metrics`` (any path answers) from a
    daemon thread; ``server.shutdown()`` stops it. Raises OSError when the port is taken."""
    return start_http_server(port, addr=host, registry=REGISTRY)


class WorkerUpCollector(Collector):
    """``scarf_worker_up``: 1 while ``check()`` says this worker consumes, else 0 (asked at every scrape)."""

    def __init__(self, check: Callable[[], bool]) -> None:
        self.check = check

    def collect(self) -> Iterator[Metric]:
        try:
            up = bool(self.check())
        except Exception:
            up = False
        yield GaugeMetricFamily("scarf_worker_up", "1 while this scarf worker consumes jobs: its queue threads are "
                                "alive and Redis answers", value=1.0 if up else 0.0)


def watch_worker(check: Callable[[], bool]) -> None:
    """Export ``scarf_worker_up`` (from ``check``) from this process's registry; called by ``scarf worker`` only."""
    REGISTRY.register(WorkerUpCollector(check))


#: Upper bounds (s) of the job-duration histograms, shared by the per-process and the fleet-wide one.
JOB_BUCKETS: tuple[float, ...] = (0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 120, 300)


class FleetCollector(Collector):
    """Fleet-wide job metrics read from the distributed queue at scrape time (what every worker recorded):
    ``scarf_fleet_jobs_total{kind,outcome}``, ``scarf_fleet_job_seconds{kind}``, ``scarf_fleet_jobs_running{kind}``,
    ``scarf_fleet_stage_seconds{stage}``.
    """

    def __init__(self) -> None:
        self.queue: Any = None

    def collect(self) -> Iterator[Metric]:
        q = self.queue
        if q is None:
            return
        try:
            stats = q.stats()
            running = q.running_jobs()
        except Exception:  # Redis unreachable: no fleet metrics in this scrape
            return

        total = CounterMetricFamily("scarf_fleet_jobs", "jobs run by all workers", labels=["kind", "outcome"])
        hist = HistogramMetricFamily("scarf_fleet_job_seconds", "job duration, all workers", labels=["kind"])
        run = GaugeMetricFamily("scarf_fleet_jobs_running", "jobs running on live workers", labels=["kind"])
        for kind in JOB_KINDS:
            for outcome in ("done", "failed", "retries"):
                total.add_metric([kind, outcome], stats.get(f"{kind}:{outcome}", 0.0))
            n = stats.get(f"{kind}:done", 0.0) + stats.get(f"{kind}:failed", 0.0)
            buckets = [(f"{b:g}", stats.get(f"{kind}:le:{b:g}", 0.0)) for b in JOB_BUCKETS] + [("+Inf", n)]
            hist.add_metric([kind], buckets, stats.get(f"{kind}:seconds", 0.0))
            run.add_metric([kind], sum(1 for r in running if r["kind"] == kind))
        yield total
        yield hist
        yield run
        try:
            st = q.stage_stats()
        except Exception:
            return
        stages = sorted({k.split(":")[0] for k in st})
        sh = HistogramMetricFamily("scarf_fleet_stage_seconds", "engine stage duration per submap, all workers",
                                   labels=["stage"])
        for stage in stages:
            buckets = [(f"{b:g}", st.get(f"{stage}:le:{b:g}", 0.0)) for b in STAGE_BUCKETS]
            sh.add_metric([stage], [*buckets, ("+Inf", st.get(f"{stage}:count", 0.0))],
                          st.get(f"{stage}:seconds", 0.0))
        yield sh


_FLEET = FleetCollector()
REGISTRY.register(_FLEET)


def watch_fleet(queue: Any) -> None:
    """Export the fleet-wide metrics of ``queue`` (a ``RedisQueue``) from this process's registry."""
    _FLEET.queue = queue
