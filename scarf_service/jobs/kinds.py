"""The job kinds: names shared by the queue, the workers, the settings and the metrics (imports nothing)."""

from __future__ import annotations

from collections.abc import Iterable

DEPTH = "depth"          # depth inference for a submap batch (GPU-bound)
SUBMAP = "submap"        # matching, frame-scale optimization, fusion
MAP = "map"              # submap-scale windows, trajectory updates, global optimization (serialized per map)
ASSEMBLE = "assemble"    # fused global map per version

JOB_KINDS: tuple[str, ...] = (DEPTH, SUBMAP, MAP, ASSEMBLE)
ALL = "all"  # every kind


def parse_kinds(kinds: str | Iterable[str]) -> set[str]:
    """A set of job kinds from ``"all"``, a comma string or an iterable; raises ValueError on unknown kinds."""
    items = kinds.split(",") if isinstance(kinds, str) else list(kinds)
    ks = {k.strip() for k in items if k and k.strip()}
    if ALL in ks:
        return set(JOB_KINDS)
    bad = sorted(ks - set(JOB_KINDS))
    if bad or not ks:
        raise ValueError(f"unknown job kinds {bad}; expected {ALL!r} or a comma list of {list(JOB_KINDS)}")
    return ks
