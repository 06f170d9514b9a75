"""Grouping of selected keyframes into submap batches (method step 2).

A submap is a batch of ``batch_size`` keyframes; consecutive submaps share ``overlap`` frames (the
last ``overlap`` keyframes of submap k are the first of submap k+1). :meth:`SubmapBatcher.flush`
turns the pending partial batch into a submap so that the tail of a session is never lost.
"""

from __future__ import annotations

from scarf_service.engine.config import MapConfig
from scarf_service.errors import ConfigError, InvalidInputError

STATE_VERSION = 1
MIN_BATCH_FRAMES = 2
"""A flushed batch needs at least this many frames (a lone frame gives no multi-view geometry)."""


class SubmapBatcher:
    """Collects keyframe ids and emits batches of ``batch_size`` ids sharing ``overlap`` ids.

    ``pending`` always starts with the ``carried`` overlap ids of the previous batch (0 before the
    first batch or when ``overlap`` is 0), followed by the new ids.
    """

    def __init__(self, batch_size: int = 6, overlap: int = 1) -> None:
        if int(batch_size) < MIN_BATCH_FRAMES:
            raise ConfigError(f"batch_size must be >= {MIN_BATCH_FRAMES}, got {batch_size}")
        if not (0 <= int(overlap) < int(batch_size)):
            raise ConfigError(f"overlap must be in [0, batch_size={batch_size}), got {overlap}")
        self.batch_size = int(batch_size)
        self.overlap = int(overlap)
        self._pending: list[str] = []
        self._carried = 0
        self.n_batches = 0

    @classmethod
    def from_config(cls, config: MapConfig) -> SubmapBatcher:
        """A batcher with the map's ``batch_size`` and ``overlap``."""
        return cls(config.batch_size, config.overlap)

    @property
    def pending(self) -> list[str]:
        """A copy of the ids waiting for the next batch (carried overlap ids first)."""
        return list(self._pending)

    @property
    def carried(self) -> int:
        """How many of ``pending`` are overlap ids carried over from the previous batch."""
        return self._carried

    @property
    def n_new(self) -> int:
        """How many of ``pending`` are new ids (not yet in any batch)."""
        return len(self._pending) - self._carried

    def _emit(self) -> list[str]:
        batch = list(self._pending)
        self._pending = batch[len(batch) - self.overlap:] if self.overlap else []
        self._carried = len(self._pending)
        self.n_batches += 1
        return batch

    def add(self, keyframe_id: str) -> list[str] | None:
        """Append a keyframe id; return the ids of the batch it completes (``batch_size`` long), else None.

        Raises ``InvalidInputError`` for an empty id or one already pending.
        """
        if not isinstance(keyframe_id, str) or not keyframe_id:
            raise InvalidInputError(f"keyframe_id must be a non-empty string, got {keyframe_id!r}")
        if keyframe_id in self._pending:
            raise InvalidInputError(f"keyframe {keyframe_id!r} is already pending in the current batch")
        self._pending.append(keyframe_id)
        if len(self._pending) >= self.batch_size:
            return self._emit()
        return None

    def can_flush(self) -> bool:
        """True when the pending ids can form a submap: >= 1 new id and >= 2 frames in all (with
        ``overlap`` >= 1 one new id plus the carried overlap frame suffices)."""
        return self.n_new >= 1 and len(self._pending) >= MIN_BATCH_FRAMES

    def flush(self) -> list[str] | None:
        """Emit the pending partial batch if :meth:`can_flush`, else None (pending is kept).

        After a flush the last ``overlap`` ids stay pending, so later keyframes attach to it.
        """
        if not self.can_flush():
            return None
        return self._emit()

    def state_dict(self) -> dict:
        """JSON-serializable state."""
        return {
            "version": STATE_VERSION,
            "batch_size": self.batch_size,
            "overlap": self.overlap,
            "pending": list(self._pending),
            "carried": self._carried,
            "n_batches": self.n_batches,
        }

    @classmethod
    def from_state(cls, state: dict) -> SubmapBatcher:
        """Rebuild a batcher from :meth:`state_dict` output. Raises ``InvalidInputError`` if malformed."""
        try:
            if int(state.get("version", STATE_VERSION)) != STATE_VERSION:
                raise InvalidInputError(f"unsupported submap batcher state version {state.get('version')!r}")
            b = cls(int(state["batch_size"]), int(state["overlap"]))
            pending = [str(x) for x in state["pending"]]
            carried = int(state["carried"])
            n_batches = int(state.get("n_batches", 0))
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, InvalidInputError):
                raise
            raise InvalidInputError(f"malformed submap batcher state: {exc}") from exc
        if len(pending) >= b.batch_size or not (0 <= carried <= min(b.overlap, len(pending))):
            raise InvalidInputError(
                f"inconsistent submap batcher state: {len(pending)} pending, {carried} carried, "
                f"batch_size {b.batch_size}, overlap {b.overlap}"
            )
        b._pending, b._carried, b.n_batches = pending, carried, n_batches
        return b
