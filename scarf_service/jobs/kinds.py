"""The job kinds: names shared by the queue, the workers and the metrics."""

from __future__ import annotations

DEPTH = "depth"          # depth inference for a submap batch (GPU-bound)
SUBMAP = "submap"        # matching, frame-scale optimization, fusion
MAP = "map"              # submap-scale windows, trajectory updates, global optimization (serialized per map)
ASSEMBLE = "assemble"    # fused global map per version

JOB_KINDS: tuple[str, ...] = (DEPTH, SUBMAP, MAP, ASSEMBLE)
