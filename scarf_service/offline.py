"""`scarf map`: the full pipeline on a dataset folder without a server, through the same service and
job code the workers run (embedded queue, a data directory under the output folder)."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

from scarf_service.client import keyframe_parts
from scarf_service.compose import embedded
from scarf_service.config import load_settings
from scarf_service.datasets.loader import load_dataset
from scarf_service.io.ply import read_ply
from scarf_service.replay import _progress, write_report
from scarf_service.schemas import KeyframeMeta


def run_offline(source: str, out: Path, *, config: dict[str, Any] | None = None, with_depth: bool = True,
                limit: int | None = None, quiet: bool = False) -> dict[str, Any]:
    """Map ``source`` into ``out``: map.ply, trajectory.txt, submaps/*.ply, report.json."""
    out = out.resolve()
    (out / "submaps").mkdir(parents=True, exist_ok=True)
    settings = load_settings(data_dir=out / "data", redis_url=None, api_keys=None, api_keys_file=None)
    t0 = time.perf_counter()
    tenant = "default"
    with embedded(settings) as app:
        svc = app.service
        ds = load_dataset(source)
        n = min(len(ds), limit) if limit else len(ds)
        rec = svc.create_map(tenant, f"offline {source}", config or {})
        for i in range(n):
            f = ds.frame(i)
            parts = keyframe_parts(f, jpeg=False, with_depth=with_depth)
            meta = KeyframeMeta.model_validate(json.loads(parts["meta"][1]))
            svc.add_keyframe(tenant, rec.map_id, f.keyframe_id, meta, parts["image"][1],
                             parts["depth"][1] if "depth" in parts else None)
            if not quiet:
                _progress(i + 1, n, "frames ")
        svc.flush(tenant, rec.map_id)
        svc.queue.join(timeout=3600)
        key, _ = svc.fused_map(tenant, rec.map_id)
        (out / "map.ply").write_bytes(svc.repo.storage.get_bytes(key))
        (out / "trajectory.txt").write_text(svc.trajectory_tum(tenant, rec.map_id))
        subs = svc.submaps(tenant, rec.map_id)
        for s in subs:
            if s.state == "done":
                (out / "submaps" / f"{s.submap_id}.ply").write_bytes(svc.submap_ply(tenant, rec.map_id, s.submap_id))
        pts, cols, _ = read_ply(out / "map.ply")
        from scarf_service.io.preview import render_preview

        render_preview(pts, cols, out / "map.png", title=f"{source}: {len(pts):,} points")
        status = svc.status(tenant, rec.map_id)
        report = write_report(out, status.model_dump(), [s.model_dump() for s in subs],
                              {"source": source, "map_points": len(pts),
                               "map_bytes": (out / "map.ply").stat().st_size, "seconds": time.perf_counter() - t0})
    if not quiet:
        print(f"map: {out / 'map.ply'} ({report['map_points']} points); report: {out / 'report.json'}",
              file=sys.stderr)
    return report
