"""Prometheus metrics (one registry per process; `GET /metrics` renders it)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

REGISTRY = CollectorRegistry(auto_describe=True)

HTTP_REQUESTS = Counter("scarf_http_requests_total", "HTTP requests", ["method", "route", "status"],
                        registry=REGISTRY)
HTTP_LATENCY = Histogram("scarf_http_request_seconds", "HTTP request latency", ["method", "route"],
                         buckets=(0.005, 0.01, 0.02, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10), registry=REGISTRY)
UPLOADS = Counter("scarf_keyframes_uploaded_total", "keyframes stored", ["selected"], registry=REGISTRY)
QUEUE_DEPTH = Gauge("scarf_queue_depth", "jobs queued and not started", ["kind"], registry=REGISTRY)
JOBS_RUNNING = Gauge("scarf_jobs_running", "jobs running in this process", registry=REGISTRY)
JOB_SECONDS = Histogram("scarf_job_seconds", "job duration", ["kind"],
                        buckets=(0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 120, 300), registry=REGISTRY)
JOB_FAILURES = Counter("scarf_job_failures_total", "jobs failed for good", ["kind"], registry=REGISTRY)
JOB_RETRIES = Counter("scarf_job_retries_total", "job retries", ["kind"], registry=REGISTRY)
STAGE_SECONDS = Histogram("scarf_stage_seconds", "engine stage duration per submap", ["stage"],
                          buckets=(0.001, 0.005, 0.01, 0.03, 0.06, 0.1, 0.3, 1, 3, 10, 30), registry=REGISTRY)
