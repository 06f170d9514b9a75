"""Dev script (issue 12, submap-scale order dependence): the live sequence of submap-opt windows against one batch
solve.

For each (kind, model, seed) it maps the frames once through the service with the default config (submap opt ON, the
live run), recording every ``optimize_submap_scales`` call the map jobs make (window, start scales, solved scales,
reason). The stored submaps do not depend on the scales (a submap's build reads no other submap's scale), so the same
submaps then replay offline:

- ``live``: the scales the service stored (the recorded sequence's end);
- ``replay``: the recorded sequence of windows re-run offline with the service's default (``submap_fresh_start``:
  every window from s = 1), a check that the offline replay reproduces the live run;
- ``batch``: one "all" solve from s = 1 (``submap_gate_dev.py``'s replay);
- each variant in VARIANTS as the live sequence (every window) with that variant's keyword arguments;
- each variant with a ``batch:`` prefix as one batch solve, with a ``seq:`` prefix as the sequence one submap at a
  time would give (``schedule_window`` after each of submaps 2..N, then "all").

Every solve takes the keyword arguments of the recorded calls (the config of the live run: for the runs of
``submap_order_dev_results.json``, recorded before ``submap_prior_huber`` became the default, Gaussian priors), then the
variant's: "current" none, "nogate" without the accept gate, "hub1" every prior heavy-tailed, "agree1" heavy-tailed
where links agree, "fresh" every window from ``fresh_start``.

Per solution it prints the union precision @3 cm, the per-submap true scale error (%) and per-submap precision.

    OMP_NUM_THREADS=1 nice -n 19 .venv/bin/python docs/bench/submap_order_dev.py WORK rotation uninformative 3 \
        [VARIANTS]

JSON to WORK/order-*.json.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import sys
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from scarf_service.bench.generalization import BATCH_SIZE, _config, default_cache_dir, load_world
from scarf_service.bench.quality import map_frames
from scarf_service.engine import submap_scale
from scarf_service.engine.config import MapConfig
from scarf_service.eval.recon import recon_metrics, voxel_downsample
from scarf_service.jobs import map_ops
from scarf_service.sim.depth_errors import corrupt_batches

sys.path.insert(0, str(Path(__file__).parent))
from submap_gate_dev import stored_submaps, true_log_error

VARIANTS: dict[str, dict[str, Any]] = {
    "current": {},
    "nogate": {"accept_gate": False},
    "hub1": {"prior_huber": 1.0},
    "agree1": {"prior_huber": 1.0, "prior_huber_where": "agree"},
    "fresh": {"fresh_all": True},
    "freshhub1": {"fresh_all": True, "prior_huber": 1.0},
}


def record_live(frames: list, work: Path, config: dict, name: str) -> list[dict]:
    """Map ``frames`` through the service (``map_frames``), recording each submap-opt call of the map jobs."""
    calls: list[dict] = []
    real = submap_scale.optimize_submap_scales

    def spy(poses, scales, links, **kw):  # type: ignore[no-untyped-def]
        res = real(poses, scales, links, **kw)
        calls.append({"window": list(kw.get("window") or []), "start": dict(scales),
                      "links": [ln.key for ln in links], "scales": dict(res.scales), "reason": res.reason,
                      "kw": {k: v for k, v in kw.items() if k not in ("window", "prior_sigmas", "metric_cost")},
                      "prior_sigmas": kw.get("prior_sigmas")})
        return res

    map_ops.optimize_submap_scales = spy  # type: ignore[assignment]
    try:
        map_frames(frames, work, config, name=name)
    finally:
        map_ops.optimize_submap_scales = real  # type: ignore[assignment]
    return calls


def stored_scales(work: Path) -> dict[str, float]:
    """The submap scales the service stored (its map state's records) in the data directory under ``work``."""
    from scarf_service.bench.quality import TENANT
    from scarf_service.compose import build_service
    from scarf_service.config import load_settings

    svc = build_service(load_settings(data_dir=work / "data", redis_url=None, api_keys=None, api_keys_file=None))
    maps, _ = svc.list_maps(TENANT)
    state = svc.repo.get_state(TENANT, maps[0].map_id)
    return {s: float(state.submaps[s].scale) for s in state.submap_order if state.submaps[s].state == "done"}


def replay(subs: dict, config: MapConfig, calls: list[dict], start: dict[str, float] | None = None,
           **variant: Any) -> tuple[dict[str, float], list[str]]:
    """Re-run the recorded windows offline on ``subs`` (links rebuilt as ``optimize_map`` builds them)."""
    variant = dict(variant)
    fresh_all = variant.pop("fresh_all", False)  # every window from ``fresh_start`` (the service's default)
    poses = {s: sm.T_world_anchor for s, sm in subs.items()}
    scales = dict.fromkeys(subs, 1.0) if start is None else dict(start)
    reasons = []
    order = list(subs)
    for c in calls:
        done = [s for s in order if s in c["start"]]
        want = set(c["window"]) if c["window"] else set(done)
        links = []
        for a, b in itertools.pairwise(done):
            if a in want or b in want:
                ln = submap_scale.overlap_link(subs[a], subs[b], max_points=config.submap_overlap_points,
                                               solved_sigma=config.submap_link_solved_sigma,
                                               unsolved_sigma=config.submap_link_sigma)
                if ln is not None:
                    links.append(ln)
        if not links:
            continue
        priors = submap_scale.submap_priors({s: subs[s] for s in done}, config)
        cur = {s: scales[s] for s in done}
        start = submap_scale.fresh_start(cur, c["window"] or done, priors) if fresh_all else cur
        kw = {**c["kw"], "prior_sigmas": priors, **variant}
        res = submap_scale.optimize_submap_scales({s: poses[s] for s in done}, start, links,
                                                  window=c["window"] or None, **kw)
        if res.optimized:
            scales.update(res.scales)
        reasons.append(res.reason)
    return scales, reasons


def main(argv: list[str]) -> None:
    work = Path(argv[0])
    kind, model = argv[1], argv[2]
    seeds = [int(s) for s in argv[3].split(",")]
    names = argv[4].split(",") if len(argv) > 4 else ["current", "batch:current"]
    config = MapConfig(**_config(252, {}))
    for seed in seeds:
        w = load_world(kind, seed, 21, 320, 240, default_cache_dir())
        G, _ = w.gt_surface(stride=2)
        gt_vox = voxel_downsample(G, w.voxel)
        index = {f.keyframe_id: i for i, f in enumerate(w.frames)}
        mseed = zlib.crc32(f"{kind}/{model}/{seed}".encode())
        depth, conf, _, _ = corrupt_batches(w.depth_gt, model, mseed, BATCH_SIZE)
        frames = [dataclasses.replace(f, depth=depth[i], confidence=conf[i]) for i, f in enumerate(w.frames)]
        rw = work / f"live-{kind}-{seed}-{model}"
        calls_path = rw / "calls.json"
        if not calls_path.exists():
            calls = record_live(frames, rw, _config(252, {}), f"{kind} s{seed} {model}")
            calls_path.write_text(json.dumps(calls, indent=1, default=str))
        calls = json.loads(calls_path.read_text())
        subs = {sm.submap_id: sm for sm in stored_submaps(rw)}
        live = stored_scales(rw)
        K0 = w.frames[0].camera.K
        err = {s: true_log_error(sm, w.depth_gt, K0, index) for s, sm in subs.items()}

        def prec(pts: np.ndarray, gt_vox: np.ndarray = gt_vox, voxel: float = w.voxel) -> float:
            return recon_metrics(pts.astype(np.float64), gt_vox, threshold=0.03, confidence=None, voxel=voxel,
                                 gt_voxel=None).precision

        out: dict[str, Any] = {"kind": kind, "model": model, "seed": seed, "true_log_error": err,
                               "calls": [{k: c[k] for k in ("window", "start", "scales", "reason")} for c in calls],
                               "solutions": {}}
        print(f"== {kind} {model} s{seed}: true log err % " + " ".join(f"{100 * e:+.1f}" for e in err.values()),
              flush=True)
        for c in calls:
            print(f"   call window={c['window']} start=" + " ".join(f"{v:.4f}" for v in c["start"].values())
                  + " -> " + " ".join(f"{v:.4f}" for v in c["scales"].values()) + f" [{c['reason'][:70]}]")
        sols: dict[str, tuple[dict[str, float], str]] = {"off": (dict.fromkeys(subs, 1.0), "off"),
                                                        "live": (live, "stored")}
        ids = list(subs)
        kw0 = calls[-1]["kw"] if calls else {}
        # one submap done at a time (the slowest worker): schedule_window after each, "all" at the end
        sequential = [{"window": submap_scale.window_ids(ids[:k], submap_scale.schedule_window(k)),
                       "start": dict.fromkeys(ids[:k], 1.0), "kw": kw0} for k in range(2, len(ids) + 1)]
        sequential.append({"window": [], "start": dict.fromkeys(ids, 1.0), "kw": kw0})
        for name in ["replay", *names]:
            prefix, _, base = name.rpartition(":")
            v = VARIANTS[base] if name != "replay" else {"fresh_all": True}  # the service's default
            seq = {"batch": [{"window": [], "start": dict.fromkeys(ids, 1.0), "kw": kw0}], "seq": sequential,
                   "": calls}[prefix]
            scales, reasons = replay(subs, config, seq, **v)
            sols[name] = (scales, reasons[-1] if reasons else "")
        for name, (scales, reason) in sols.items():
            per = {s: prec(sm.world_points(scale=scales[s])) for s, sm in subs.items()}
            union = prec(np.concatenate([sm.world_points(scale=scales[s]) for s, sm in subs.items()]))
            resid = {s: 100 * (err[s] + np.log(scales[s])) for s in subs}
            out["solutions"][name] = {"scales": scales, "precision": per, "union": union, "reason": reason}
            print(f"  {name:>14}: P {100 * union:5.1f}  S-err % " + " ".join(f"{r:+5.1f}" for r in resid.values())
                  + "  per-submap P " + " ".join(f"{100 * p:4.0f}" for p in per.values()) + f"  [{reason[:60]}]",
                  flush=True)
        (work / f"order-{kind}-{model}-{seed}.json").write_text(json.dumps(out, indent=1, default=str))


if __name__ == "__main__":
    main(sys.argv[1:])
