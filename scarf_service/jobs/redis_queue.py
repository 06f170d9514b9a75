"""The distributed job queue: Dramatiq on Redis (decision record: docs/decisions/0001-task-queue.md).

Dramatiq gives the delivery guarantees: a message is acknowledged only after its job returned, a
worker process that stops heartbeating for ``visibility_timeout_s`` has its unacknowledged messages
put back on the queue, failed messages are retried with exponential back-off. On top of it this
module keeps a little bookkeeping of its own in Redis (keys under ``{namespace}:``):

    out:{kind}            hash job_id -> job JSON: every job queued or running (status, idle, reconciliation)
    run:{kind}            hash job_id -> who runs it (pid, host, broker id, start time)
    lane:{tenant}/{map}   list of map-level jobs of one map, in enqueue order (the per-map lane)
    lanelock:{…}          lock held by the one worker draining a lane (renewed while it runs)
    seq:{…}, order:{…}    per-map sequence numbers of map jobs; the start/end log of applied map jobs
    stats, waits          fleet-wide job counters and recent enqueue->start waits (metrics, benchmark)

A worker whose connection to Redis drops gives back, when it reconnects, the messages that Redis counts as
delivered to it but that it does not hold (``_ReclaimingBroker``): the reply of a fetch that a server shut down
before sending, the delayed messages Dramatiq forgets on a connection error. The worker heartbeats on, so Dramatiq
would never redeliver them, and their jobs stay outstanding, so reconciliation would not enqueue them again.

Map-level jobs are not Dramatiq messages themselves: they are pushed to their map's lane, and a
``drain`` message for that map makes one worker run the lane's jobs one after another, removing each
only after it finished, so map jobs of one map never overlap and apply in order; a crashed drainer's
lock expires after ``visibility_timeout_s`` and its redelivered drain message picks the lane up again.
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import os
import socket
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from typing import Any

import dramatiq
import redis
from dramatiq.broker import Consumer, MessageProxy
from dramatiq.brokers.redis import MAINTENANCE_SCALE, RedisBroker
from dramatiq.errors import BrokerConnectionError, ConnectionClosed
from dramatiq.middleware import CurrentMessage, Retries, ShutdownNotifications, TimeLimit, TimeLimitExceeded

from scarf_service.config import Settings
from scarf_service.errors import BackendUnavailableError
from scarf_service.jobs.executor import MAX_BACKOFF_S, JobExecutor, Outcome, wait_until
from scarf_service.jobs.job import FailureHandler, Job, JobHandler
from scarf_service.jobs.kinds import ASSEMBLE, DEPTH, JOB_KINDS, MAP, SUBMAP
from scarf_service.jobs.queue import JOIN_POLL_S, JobQueue, MapJobCounts

log = logging.getLogger("scarf.jobs.redis")

#: Dramatiq priorities (lower runs first among messages a worker holds): finish what is under way first.
PRIORITY = {MAP: 0, SUBMAP: 10, DEPTH: 20, ASSEMBLE: 30}
#: How long a Redis call is retried while the server is unreachable (a restart) before it fails.
REDIS_RETRY_S = 60.0
#: ... in an API process, which answers 503 (``QueueUnavailableError``) rather than hold a request that long.
API_REDIS_RETRY_S = 1.0
QUEUE_RETRY_AFTER_S = 5  # Retry-After of that 503
ORDER_LOG_MAX = 10_000  # entries kept in a map's order log
WAITS_MAX = 10_000  # enqueue->start samples kept
#: Longest sleep (ms) of an idle consumer between polls of its queue: the Redis broker polls rather than blocks,
#: so this bounds the enqueue->start latency of an idle worker (and costs a few Redis calls per second per queue).
POLL_MS = 100
RECLAIM_SWEEP_S = 5.0  # a worker's consumers look for delivered messages they never held this often (two strikes)
UNSENT_GRACE_S = 1.0  # an out-entry not marked sent after this long is lost (a crash between two writes)
#: A drain message runs a map's whole lane, one map job after another: its Dramatiq time limit is this many
#: job time limits (the jobs themselves are not interrupted; a crashed drainer is found by its heartbeat).
LANE_TIME_LIMIT_JOBS = 1000
#: The sorted set of worker heartbeats that Dramatiq's Redis broker keeps under its namespace (its dispatch
#: script documents it; Dramatiq has no public API to read it). Running jobs of workers that stopped
#: heartbeating are not counted as running.
DRAMATIQ_HEARTBEATS = "__heartbeats__"

_MARK_SENT = """
if redis.call('hexists', KEYS[1], ARGV[1]) == 1 then
  redis.call('hset', KEYS[1], ARGV[1], ARGV[2])
end
return 0
"""


def _map_key(tenant: str, map_id: str) -> str:
    return f"{tenant}/{map_id}"


class RedisQueue(JobQueue):
    """Jobs in Redis through Dramatiq. The API enqueues; ``scarf worker`` processes call ``start``."""

    def __init__(self, url: str, visibility_timeout_s: float = 60.0, retries: int = 3, *,
                 namespace: str = "scarf", job_timeout_s: float = 600.0, backoff_s: float = 0.5,
                 retry_s: float = REDIS_RETRY_S) -> None:
        self.url = url
        self.retry_s = retry_s
        self.ns = namespace
        self.visibility_timeout_s = float(visibility_timeout_s)
        self.retries = retries
        self.job_timeout_s = job_timeout_s
        self.backoff_s = backoff_s
        self.client = redis.Redis.from_url(url, socket_connect_timeout=2, socket_timeout=30,
                                           health_check_interval=10)
        self.broker = _ReclaimingBroker(
            client=self.client, namespace=f"{namespace}:q",
            heartbeat_timeout=int(self.visibility_timeout_s * 1000),
            maintenance_chance=MAINTENANCE_SCALE,  # every fetch looks for dead workers: redelivery is prompt
            middleware=[TimeLimit(time_limit=int(job_timeout_s * 1000)), ShutdownNotifications(),
                        Retries(max_retries=retries, min_backoff=int(backoff_s * 1000),
                                max_backoff=int(MAX_BACKOFF_S * 1000)),
                        CurrentMessage()],
        )
        self._mark_sent = self.client.register_script(_MARK_SENT)
        self._actors: dict[str, dramatiq.Actor[..., None]] = {}
        for kind in (DEPTH, SUBMAP, ASSEMBLE):
            self._actors[kind] = dramatiq.actor(actor_name=f"scarf.{kind}", queue_name=kind, broker=self.broker,
                                                priority=PRIORITY[kind], max_retries=retries)(self._run_message)
        self._actors[MAP] = dramatiq.actor(
            actor_name="scarf.map-lane", queue_name=MAP, broker=self.broker, priority=PRIORITY[MAP],
            max_retries=retries, time_limit=int(max(job_timeout_s, 1.0) * 1000 * LANE_TIME_LIMIT_JOBS))(self._drain)
        self._executor: JobExecutor | None = None
        self._worker: dramatiq.Worker | None = None
        self._host = socket.gethostname()
        self._backlog: tuple[float, int] = (float("-inf"), 0)  # (monotonic time of the count, count)
        self._backlog_added = 0  # depth/submap jobs this process enqueued since that count
        self._backlog_guard = threading.Lock()

    @classmethod
    def from_settings(cls, settings: Settings, namespace: str = "scarf", retry_s: float = REDIS_RETRY_S
                      ) -> RedisQueue:
        """``retry_s``: how long a call waits for an unreachable Redis (``API_REDIS_RETRY_S`` in API processes)."""
        return cls(settings.redis_url or "", visibility_timeout_s=settings.visibility_timeout_s,
                   retries=settings.job_retries, namespace=namespace, job_timeout_s=settings.job_timeout_s,
                   retry_s=retry_s)

    # -- keys and resilience -----------------------------------------------------------------------
    def _k(self, *parts: str) -> str:
        return ":".join((self.ns, *parts))

    def _retrying(self, fn: Callable[[], Any]) -> Any:
        """Run ``fn``; while Redis is unreachable (restarting) retry with back-off for ``retry_s``, then raise
        ``QueueUnavailableError``.
        (Redis replies are ``Any``: redis-py types its sync and async clients' replies as one union.)"""
        t_end = time.monotonic() + self.retry_s
        delay = 0.1
        while True:
            try:
                return fn()
            except (redis.ConnectionError, redis.TimeoutError, BrokerConnectionError) as e:
                if time.monotonic() + delay > t_end:
                    raise QueueUnavailableError(f"the job queue (Redis) is unreachable: {e}") from e
                log.warning("redis unreachable (%s); retrying in %.1fs", e, delay)
                time.sleep(delay)
                delay = min(2.0, delay * 2)

    # -- enqueue side ------------------------------------------------------------------------------
    def enqueue(self, job: Job, delay: float = 0.0) -> str:
        """Record the job as outstanding, then hand it to Dramatiq (map jobs: to the map's lane)."""
        if job.kind == MAP:
            job.seq = self._retrying(lambda: self._push_map_job(job))
            self._retrying(lambda: self._actors[MAP].send(job.tenant, job.map_id))
            return job.job_id
        if job.kind not in self._actors:
            raise ValueError(f"unknown job kind {job.kind!r}")
        data = job.to_dict()
        self._retrying(lambda: self.client.hset(self._k("out", job.kind), job.job_id,
                                                json.dumps({**data, "sent": False})))
        self._retrying(lambda: self._actors[job.kind].send_with_options(
            args=(data,), delay=int(delay * 1000) if delay > 0 else None))
        self._retrying(lambda: self._mark_sent(keys=[self._k("out", job.kind)],
                                               args=[job.job_id, json.dumps({**data, "sent": True})]))
        if job.kind in (DEPTH, SUBMAP):
            with self._backlog_guard:
                self._backlog_added += 1
        return job.job_id

    def backlog(self, max_age_s: float = 0.0) -> int:
        """Queued depth + submap jobs: one pipelined read, reused for ``max_age_s`` (uploads pass 0.25 s, so
        that 150 uploads/s cost a few Redis round trips a second, not two each), plus this process's own
        enqueues since that read."""
        now = time.monotonic()
        with self._backlog_guard:
            at, count = self._backlog
            if now - at <= max_age_s:
                return count + self._backlog_added
        count = self._pending_pair()
        with self._backlog_guard:
            self._backlog = (now, count)
            self._backlog_added = 0
        return count

    def _pending_pair(self) -> int:
        def read() -> list[int]:
            pipe = self.client.pipeline(transaction=False)
            for k in (DEPTH, SUBMAP):
                pipe.hlen(self._k("out", k))
                pipe.hlen(self._k("run", k))
            return pipe.execute()

        res: list[int] = self._retrying(read)
        return max(0, res[0] - res[1]) + max(0, res[2] - res[3])

    def _push_map_job(self, job: Job) -> int:
        """Take the map's next sequence number and append the job to its lane (and the out hash) in one
        transaction, so that lane order is seq order whichever process enqueues. Returns the seq."""
        mk = _map_key(job.tenant, job.map_id)
        seq_key, out_key, lane_key = self._k("seq", mk), self._k("out", MAP), self._k("lane", mk)

        taken: list[int] = []  # the seq of the attempt that committed (the last one)

        def push(pipe: redis.client.Pipeline) -> None:
            current: Any = pipe.get(seq_key)  # (WATCHed: a concurrent enqueue makes the transaction run again)
            seq = int(current or 0) + 1
            data = json.dumps({**job.to_dict(), "seq": seq, "sent": True})
            pipe.multi()
            pipe.set(seq_key, seq)
            pipe.hset(out_key, job.job_id, data)
            pipe.rpush(lane_key, data)
            taken.append(seq)

        self.client.transaction(push, seq_key)
        return taken[-1]

    def resume(self) -> int:
        """A drain message for every non-empty map lane (one may have been lost in a crash). Returns how many."""
        n = 0
        for key in self._retrying(lambda: list(self.client.scan_iter(match=self._k("lane", "*"), count=500))):
            tenant, map_id = key.decode()[len(self._k("lane", "")):].split("/", 1)
            if self._retrying(functools.partial(self.client.llen, key)):
                self._retrying(functools.partial(self._actors[MAP].send, tenant, map_id))
                n += 1
        return n

    def _out(self) -> dict[str, list[dict[str, Any]]]:
        """Outstanding jobs by kind (decoded)."""
        def read() -> list[dict[bytes, bytes]]:
            pipe = self.client.pipeline(transaction=False)
            for k in JOB_KINDS:
                pipe.hgetall(self._k("out", k))
            return pipe.execute()

        res = self._retrying(read)
        return {k: [json.loads(v) for v in h.values()] for k, h in zip(JOB_KINDS, res, strict=True)}

    def _running_entries(self) -> dict[str, dict[str, dict[str, Any]]]:
        """kind -> job_id -> runner info, only for workers that still heartbeat."""
        def read() -> tuple[list[dict[bytes, bytes]], list[tuple[bytes, float]]]:
            pipe = self.client.pipeline(transaction=False)
            for k in JOB_KINDS:
                pipe.hgetall(self._k("run", k))
            res = pipe.execute()
            beats: Any = self.client.zrange(f"{self.broker.namespace}:{DRAMATIQ_HEARTBEATS}", 0, -1, withscores=True)
            return res, beats

        res, beats = self._retrying(read)
        now_ms = time.time() * 1000
        alive = {b.decode() for b, score in beats if score > now_ms - self.visibility_timeout_s * 1000}
        out: dict[str, dict[str, dict[str, Any]]] = {}
        for k, h in zip(JOB_KINDS, res, strict=True):
            entries = {jid.decode(): json.loads(v) for jid, v in h.items()}
            out[k] = {jid: e for jid, e in entries.items() if e.get("broker_id") in alive}
        return out

    def pending(self, kind: str | None = None) -> int:
        kinds = [kind] if kind else list(JOB_KINDS)

        def read() -> list[int]:
            pipe = self.client.pipeline(transaction=False)
            for k in kinds:
                pipe.hlen(self._k("out", k))
                pipe.hlen(self._k("run", k))
            return pipe.execute()

        res = self._retrying(read)
        return sum(max(0, res[2 * i] - res[2 * i + 1]) for i in range(len(kinds)))

    def running(self) -> int:
        return sum(len(v) for v in self._running_entries().values())

    def busy_maps(self) -> set[tuple[str, str]]:
        return {(j["tenant"], j["map_id"]) for jobs in self._out().values() for j in jobs}

    def outstanding(self, tenant: str, map_id: str) -> list[Job]:
        """Queued or running jobs of one map; entries never handed to Dramatiq (a crash between the two
        writes) are left out once ``UNSENT_GRACE_S`` old, so that reconciliation enqueues them again."""
        return self._outstanding(lambda key: key == (tenant, map_id)).get((tenant, map_id), [])

    def outstanding_by_map(self) -> dict[tuple[str, str], list[Job]]:
        """``outstanding`` of every map from one read of the out hashes."""
        return self._outstanding(lambda key: True)

    def _outstanding(self, wanted: Callable[[tuple[str, str]], bool]) -> dict[tuple[str, str], list[Job]]:
        now = time.time()
        out: dict[tuple[str, str], list[Job]] = {}
        for jobs in self._out().values():
            for j in jobs:
                key = (j["tenant"], j["map_id"])
                if not wanted(key):
                    continue
                if not j.get("sent", True) and now - j.get("enqueued_at", now) > UNSENT_GRACE_S:
                    self._retrying(functools.partial(self.client.hdel, self._k("out", j["kind"]), j["job_id"]))
                    continue
                out.setdefault(key, []).append(Job.from_dict(j))
        return out

    def map_jobs(self, tenant: str, map_id: str) -> MapJobCounts:
        queued: Counter[str] = Counter()
        running: Counter[str] = Counter()
        run = self._running_entries()
        for kind, jobs in self._out().items():
            for j in jobs:
                if (j["tenant"], j["map_id"]) == (tenant, map_id):
                    (running if j["job_id"] in run[kind] else queued)[kind] += 1
        return {"queued": dict(queued), "running": dict(running)}

    def running_jobs(self) -> list[dict[str, Any]]:
        """Every job running now, with who runs it: kind, job_id, tenant, map_id, pid, host, started_at."""
        return [{"kind": k, "job_id": jid, **e} for k, v in self._running_entries().items() for jid, e in v.items()]

    def live_workers(self, stale_s: float | None = None) -> int:
        """Worker processes whose consumer heartbeat is younger than ``stale_s`` (default: the visibility
        timeout)."""
        window_ms = (self.visibility_timeout_s if stale_s is None else stale_s) * 1000
        beats: Any = self._retrying(lambda: self.client.zrangebyscore(
            f"{self.broker.namespace}:{DRAMATIQ_HEARTBEATS}", time.time() * 1000 - window_ms, "+inf"))
        return len(beats)

    def healthy(self) -> bool:
        try:
            return bool(self.client.ping())
        except redis.RedisError:
            return False

    @contextlib.contextmanager
    def reconcile_lock(self) -> Iterator[None]:
        lock = self.client.lock(self._k("reconcile"), timeout=300, blocking_timeout=300, thread_local=False)
        got = self._retrying(lock.acquire)
        try:
            yield
        finally:
            if got:
                with contextlib.suppress(redis.RedisError):
                    lock.release()

    def record_stages(self, timings: dict[str, float]) -> None:
        from scarf_service.metrics import STAGE_BUCKETS

        def write() -> None:
            pipe = self.client.pipeline(transaction=False)
            for stage, seconds in timings.items():
                pipe.hincrby(self._k("stages"), f"{stage}:count", 1)
                pipe.hincrbyfloat(self._k("stages"), f"{stage}:seconds", seconds)
                for b in STAGE_BUCKETS:
                    if seconds <= b:
                        pipe.hincrby(self._k("stages"), f"{stage}:le:{b:g}", 1)
            pipe.execute()

        self._retrying(write)

    def stage_stats(self) -> dict[str, float]:
        """Fleet-wide per-stage counters: ``{stage}:count|seconds`` and histogram ``{stage}:le:{bound}``."""
        raw = self._retrying(lambda: self.client.hgetall(self._k("stages")))
        return {k.decode(): float(v) for k, v in raw.items()}

    def order_log(self, tenant: str, map_id: str) -> list[tuple[str, int, str]]:
        """The map's applied map jobs as (event "start"/"end", seq, job_id), oldest first."""
        raw = self._retrying(lambda: self.client.lrange(self._k("order", _map_key(tenant, map_id)), 0, -1))
        out = []
        for r in raw:
            ev, seq, jid = r.decode().split(":")
            out.append((ev, int(seq), jid))
        return out

    def stats(self) -> dict[str, float]:
        """Fleet-wide counters: ``{kind}:done|failed|retries|seconds`` and histogram ``{kind}:le:{bound}``."""
        raw = self._retrying(lambda: self.client.hgetall(self._k("stats")))
        return {k.decode(): float(v) for k, v in raw.items()}

    def waits(self) -> list[tuple[str, float]]:
        """Recent (kind, enqueue->start seconds) samples, newest first."""
        raw = self._retrying(lambda: self.client.lrange(self._k("waits"), 0, -1))
        return [(k, float(v)) for k, v in (r.decode().split(":") for r in raw)]

    def clear(self) -> None:
        """Delete every key of this namespace (tests, benchmarks)."""
        keys = list(self.client.scan_iter(match=f"{self.ns}:*", count=1000))
        for i in range(0, len(keys), 500):
            self.client.delete(*keys[i:i + 500])

    # -- consume side ------------------------------------------------------------------------------
    def start(self, handler: JobHandler, on_failure: FailureHandler, *, kinds: set[str] | None = None,
              threads: int | None = None) -> None:
        """Consume the queues of ``kinds`` (default: all) in this process with ``threads`` worker threads.

        Each queue is prefetched one message at a time, so a worker holds at most one message of each kind
        beyond what it runs (the rest stays in Redis for other workers).
        """
        self._executor = JobExecutor(handler, on_failure, self, retries=self.retries, backoff_s=self.backoff_s,
                                     interrupts=(TimeLimitExceeded,))
        kinds = set(kinds or JOB_KINDS)
        worker = dramatiq.Worker(self.broker, queues=kinds, worker_threads=threads or 1, worker_timeout=POLL_MS)
        worker.queue_prefetch = 1
        worker.start()
        self._worker = worker
        log.info("worker consuming %s (pid %d, broker %s, visibility timeout %.0fs)", ",".join(sorted(kinds)),
                 os.getpid(), self.broker.broker_id, self.visibility_timeout_s)

    def stop(self, timeout: float = 10.0) -> None:
        if self._worker is not None:
            self._worker.stop(timeout=int(timeout * 1000))
            self._worker = None

    def consuming(self) -> bool:
        """True while this process consumes (``start`` ran, not stopped) and every Dramatiq consumer and worker
        thread of it is alive."""
        worker = self._worker
        if worker is None:
            return False
        threads = [*worker.consumers.values(), *worker.workers]
        return bool(threads) and all(t.is_alive() for t in threads)

    def join(self, timeout: float = 60.0) -> bool:
        """Wait until no job of any process is outstanding (queued or running)."""
        return wait_until(lambda: not any(self._out().values()), timeout, JOIN_POLL_S)

    # -- RunLog: the executor's bookkeeping, in Redis -----------------------------------------------
    def started(self, job: Job) -> None:
        info = {"tenant": job.tenant, "map_id": job.map_id, "pid": os.getpid(), "host": self._host,
                "broker_id": self.broker.broker_id, "started_at": time.time(),
                "payload": job.payload}
        wait = max(0.0, time.time() - job.enqueued_at)

        def write() -> None:
            pipe = self.client.pipeline(transaction=False)
            pipe.hset(self._k("run", job.kind), job.job_id, json.dumps(info))
            if job.attempt == 0:
                pipe.lpush(self._k("waits"), f"{job.kind}:{wait:.6f}")
                pipe.ltrim(self._k("waits"), 0, WAITS_MAX - 1)
            pipe.execute()

        self._retrying(write)

    def ended(self, job: Job, outcome: Outcome, seconds: float, finished: bool) -> None:
        """Stats (durations of finished runs only); when ``finished``, no longer outstanding or running."""
        from scarf_service.metrics import JOB_BUCKETS

        timed = seconds if outcome != "retries" else None

        def write() -> None:
            pipe = self.client.pipeline(transaction=True)
            pipe.hincrby(self._k("stats"), f"{job.kind}:{outcome}", 1)
            if timed is not None:
                pipe.hincrbyfloat(self._k("stats"), f"{job.kind}:seconds", timed)
                for b in JOB_BUCKETS:
                    if timed <= b:
                        pipe.hincrby(self._k("stats"), f"{job.kind}:le:{b:g}", 1)
            pipe.hdel(self._k("run", job.kind), job.job_id)
            if finished:
                pipe.hdel(self._k("out", job.kind), job.job_id)
            pipe.execute()

        self._retrying(write)

    def _run_message(self, data: dict[str, Any]) -> None:
        """Actor of the depth/submap/assemble queues: one job; Dramatiq retries it when this raises."""
        job = Job.from_dict(data)
        msg = CurrentMessage.get_current_message()
        job.attempt = int(msg.options.get("retries", 0)) if msg is not None else 0
        assert self._executor is not None
        can_retry = job.attempt < self.retries
        if self._executor.run_once(job, can_retry=can_retry):
            return
        if can_retry:
            raise JobRetryError(f"job {job.job_id} ({job.kind}) failed; retrying")
        # failed for good, but recording the failure failed too: Dramatiq has no retry left, so the job goes
        # back as a new message after the longest back-off (it stays outstanding meanwhile)
        self._retrying(lambda: self._actors[job.kind].send_with_options(
            args=(data,), delay=int(MAX_BACKOFF_S * 1000)))

    def _drain(self, tenant: str, map_id: str) -> None:
        """Actor of the map queue: run the map's lane in order while holding its lock."""
        mk = _map_key(tenant, map_id)
        lane, lock_key = self._k("lane", mk), self._k("lanelock", mk)
        while True:
            lock = self.client.lock(lock_key, timeout=self.visibility_timeout_s, thread_local=False)
            if not self._retrying(functools.partial(lock.acquire, blocking=False)):
                self._wake_later(tenant, map_id)
                return
            keep = _KeepAlive(lock, self.visibility_timeout_s / 3)
            try:
                while True:
                    raw = self._retrying(lambda: self.client.lindex(lane, 0))
                    if raw is None:
                        break
                    job = Job.from_dict(json.loads(raw))
                    self._run_lane_job(job)
                    self._retrying(functools.partial(self.client.lrem, lane, 1, raw))
            finally:
                keep.stop()
                with contextlib.suppress(redis.RedisError):
                    lock.release()
            if not self._retrying(lambda: self.client.llen(lane)):
                return

    def _wake_later(self, tenant: str, map_id: str) -> None:
        """The lane is locked: another worker drains it and re-checks it when it lets go. If that worker died,
        its lock expires: a drain message comes back then (one wake-up per lane at a time)."""
        mk = _map_key(tenant, map_id)
        lock_key, lane, wake = self._k("lanelock", mk), self._k("lane", mk), self._k("lanewake", mk)
        delay_ms = max(100, int(self._retrying(lambda: self.client.pttl(lock_key)))) + 500
        if self._retrying(lambda: self.client.llen(lane)) and \
                self._retrying(lambda: self.client.set(wake, 1, nx=True, px=delay_ms)):
            self._retrying(lambda: self._actors[MAP].send_with_options(args=(tenant, map_id), delay=delay_ms))

    def _run_lane_job(self, job: Job) -> None:
        """One map-level job, retried in place (later map jobs of this map wait behind it)."""
        order = self._k("order", _map_key(job.tenant, job.map_id))

        def log_event(ev: str) -> None:
            pipe = self.client.pipeline(transaction=False)
            pipe.rpush(order, f"{ev}:{job.seq}:{job.job_id}")
            pipe.ltrim(order, -ORDER_LOG_MAX, -1)
            pipe.execute()

        assert self._executor is not None
        self._retrying(lambda: log_event("start"))
        self._executor.run_in_place(job)
        self._retrying(lambda: log_event("end"))


class _ReclaimingBroker(RedisBroker):
    """Dramatiq's Redis broker whose consumers, when a queue's consumer starts again (Dramatiq replaces one whose
    connection dropped), give back to the queue the messages that Redis counts as delivered to this process (its
    acknowledgement set of the queue) but that the process does not hold, so that they are not lost while it lives.

    Held are the messages a consumer handed out and nobody acknowledged, rejected or requeued since (being run or
    waiting in the worker's work queue); of a delay queue none (Dramatiq's consumer thread drops its in-memory delayed
    messages on a connection error, and requeues them on any other restart). Not held, and given back, are the
    messages of a fetch whose reply was lost (Redis shut down after running it) and those delayed messages.
    The acknowledgement set is read before the held ones: a message acknowledged in between is not in it any more,
    and Dramatiq's requeue leaves it alone."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)  # type: ignore[no-untyped-call]  # (untyped_calls_exclude misses super())
        self._held: dict[str, set[str]] = {}  # queue -> Redis ids of the messages handed out and held
        self._unheld: dict[str, set[str]] = {}  # queue -> ids delivered but not held at the last sweep
        self._held_guard = threading.Lock()

    def consume(self, queue_name: str, prefetch: int = 1, timeout: int = 5000) -> Consumer:
        with self._held_guard:
            again = queue_name in self._held
            self._held.setdefault(queue_name, set())
        if again:
            self._reclaim(queue_name)
        return _TrackingConsumer(super().consume(queue_name, prefetch, timeout), self, queue_name)

    def _reclaim(self, queue_name: str) -> None:
        """Requeue the messages of ``queue_name`` delivered to this process that it does not hold. A connection
        error raises ``ConnectionClosed``: the consumer thread starts again, and this runs again."""
        acks = f"{self.namespace}:__acks__.{self.broker_id}.{queue_name}"
        try:
            delivered: Any = self.client.smembers(acks)
            with self._held_guard:
                if queue_name.endswith(".DQ"):
                    self._held[queue_name].clear()
                lost = sorted(m.decode() for m in delivered if m.decode() not in self._held[queue_name])
            if lost:
                self.do_requeue(queue_name, *lost)
        except redis.ConnectionError as e:
            raise ConnectionClosed(e) from None  # type: ignore[no-untyped-call]
        if lost:
            log.warning("requeued %d message(s) of queue %s delivered to this worker but not held by it (lost "
                        "with the connection to Redis)", len(lost), queue_name)

    def sweep(self, queue_name: str) -> None:
        """Requeue the messages of ``queue_name`` that Redis counts as delivered to this process and that it did
        not hold at this sweep nor at the one before (``RECLAIM_SWEEP_S`` apart; a fetch's message is held as soon
        as the consumer hands it out): what a fetch whose reply was lost leaves where the connection came back
        without an error (the client's health check reconnects an idle connection silently, so the consumer is not
        restarted and ``consume`` does not reclaim). Redis errors are left to the consumer's own calls."""
        acks = f"{self.namespace}:__acks__.{self.broker_id}.{queue_name}"
        try:
            members: Any = self.client.smembers(acks)
            delivered = {m.decode() for m in members}
            with self._held_guard:
                unheld = delivered - self._held.setdefault(queue_name, set())
                lost = sorted(unheld & self._unheld.get(queue_name, set()))
                self._unheld[queue_name] = unheld - set(lost)
            if lost:
                self.do_requeue(queue_name, *lost)
        except redis.RedisError:
            return
        if lost:
            log.warning("requeued %d message(s) of queue %s delivered to this worker but never held by it (a fetch "
                        "whose reply was lost)", len(lost), queue_name)

    def hold(self, queue_name: str, message: MessageProxy) -> None:
        with self._held_guard:
            self._held.setdefault(queue_name, set()).add(message.options["redis_message_id"])

    def release(self, queue_name: str, messages: list[MessageProxy]) -> None:
        with self._held_guard:
            self._held.get(queue_name, set()).difference_update(m.options["redis_message_id"] for m in messages)


class _TrackingConsumer(Consumer):
    """A consumer of ``_ReclaimingBroker``: Dramatiq's, telling the broker which messages it handed out, until they
    are acknowledged, rejected or requeued in Redis (one that fails there stays held, and Dramatiq tries again)."""

    def __init__(self, consumer: Consumer, broker: _ReclaimingBroker, queue_name: str) -> None:
        self._consumer = consumer
        self._broker = broker
        self._queue_name = queue_name
        self._next_sweep = time.monotonic() + RECLAIM_SWEEP_S

    def __next__(self) -> MessageProxy | None:
        message = next(self._consumer)
        if message is not None:
            self._broker.hold(self._queue_name, message)
        if time.monotonic() >= self._next_sweep:  # in the consumer's thread, between its fetches
            self._next_sweep = time.monotonic() + RECLAIM_SWEEP_S
            self._broker.sweep(self._queue_name)
        return message

    def ack(self, message: MessageProxy) -> None:
        self._consumer.ack(message)
        self._broker.release(self._queue_name, [message])

    def nack(self, message: MessageProxy) -> None:
        self._consumer.nack(message)
        self._broker.release(self._queue_name, [message])

    def requeue(self, messages: Iterable[MessageProxy]) -> None:
        held = list(messages)
        self._consumer.requeue(held)
        self._broker.release(self._queue_name, held)

    def close(self) -> None:
        self._consumer.close()


class QueueUnavailableError(BackendUnavailableError, redis.ConnectionError):
    """Redis stayed unreachable for the retry window (HTTP 503 with Retry-After; still a redis ConnectionError
    for the callers that handle those)."""

    retry_after = QUEUE_RETRY_AFTER_S


class JobRetryError(Exception):
    """Raised by an actor so that Dramatiq retries the message with back-off."""


class _KeepAlive:
    """Renews a Redis lock every ``interval_s`` from a thread until ``stop``."""

    def __init__(self, lock: Any, interval_s: float) -> None:
        self._lock = lock
        self._stop = threading.Event()
        self._interval = max(0.2, interval_s)
        self._t = threading.Thread(target=self._run, name="scarf-lane-keepalive", daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.wait(self._interval):
            try:
                self._lock.reacquire()
            except redis.exceptions.LockError:
                log.warning("lost a map-lane lock (expired); another worker may take the lane over")
                return
            except redis.RedisError as e:
                log.warning("cannot renew a map-lane lock: %s", e)

    def stop(self) -> None:
        self._stop.set()
        self._t.join(2.0)
