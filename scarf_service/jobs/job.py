"""A job: the unit of work every queue backend carries (a JSON-serializable record)."""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any


@dataclass
class Job:
    """A unit of work. ``payload`` is JSON-serializable; jobs are idempotent and run at least once.

    ``seq`` is the per-map sequence number of a map-level job (set by the queue on enqueue).
    """

    kind: str
    tenant: str
    map_id: str
    payload: dict[str, Any] = field(default_factory=dict)
    job_id: str = field(default_factory=lambda: uuid.uuid4().hex[:16])
    attempt: int = 0
    enqueued_at: float = field(default_factory=time.time)
    seq: int = 0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Job:
        names = set(cls.__dataclass_fields__)
        return cls(**{k: v for k, v in d.items() if k in names})


JobHandler = Callable[[Job], None]
FailureHandler = Callable[[Job, BaseException], None]
