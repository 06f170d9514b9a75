"""Dev script (issue 12, submap-scale gate): per-submap diagnostics of the submap-scale step on held-out runs.

For each (kind, model, seed) it maps the frames once through the service with submap opt OFF (``map_frames``, data
directory kept under WORK/), reads the stored submaps back and then replays submap opt offline (the overlap links and
priors of ``jobs.map_ops.optimize_map``, window "all" from s = 1) under each variant, printing per submap: the true
log-scale error of its stored depth (median log(depth / true depth) over its pixels), the solved scale, the
precision @3 cm of its points at s = 1 and at the solved s, and the union precision of the run per variant.

    OMP_NUM_THREADS=1 nice -n 19 .venv/bin/python docs/bench/submap_gate_dev.py WORK room heavy_tail 0,1 [VARIANTS]

VARIANTS: comma list of names in ``VARIANTS`` below (default: none, current, mm1). JSON to WORK/result-*.json.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import sys
import zlib
from pathlib import Path

import numpy as np

from scarf_service.bench.generalization import BATCH_SIZE, _config, default_cache_dir, load_world
from scarf_service.bench.quality import TENANT, map_frames
from scarf_service.engine.config import MapConfig
from scarf_service.engine.submap_scale import optimize_submap_scales, overlap_link, submap_priors
from scarf_service.eval.recon import recon_metrics, voxel_downsample
from scarf_service.sim.depth_errors import corrupt_batches


def stored_submaps(work: Path) -> list:
    from scarf_service.compose import build_service
    from scarf_service.config import load_settings
    from scarf_service.jobs.submaps import get_submap

    settings = load_settings(data_dir=work / "data", redis_url=None, api_keys=None, api_keys_file=None)
    svc = build_service(settings)
    maps, _ = svc.list_maps(TENANT)
    map_id = maps[0].map_id
    state = svc.repo.get_state(TENANT, map_id)
    return [get_submap(svc.repo, TENANT, map_id, s) for s in state.submap_order if state.submaps[s].state == "done"]


def true_log_error(sm, depth_gt: np.ndarray, K0: np.ndarray, index: dict[str, int]) -> float:
    """Median log(stored depth / true depth) over the submap's valid pixels (nearest original pixel)."""
    errs = []
    for i, kid in enumerate(sm.keyframe_ids):
        d = np.asarray(sm.depth[i], np.float64)
        Kp = np.asarray(sm.K[i], np.float64)
        v, u = np.nonzero(d > 0)
        x = np.rint((u - Kp[0, 2]) / Kp[0, 0] * K0[0, 0] + K0[0, 2]).astype(int)
        y = np.rint((v - Kp[1, 2]) / Kp[1, 1] * K0[1, 1] + K0[1, 2]).astype(int)
        g = depth_gt[index[kid]]
        ok = (x >= 0) & (x < g.shape[1]) & (y >= 0) & (y < g.shape[0])
        gt = g[y[ok], x[ok]]
        good = gt > 0
        errs.append(np.log(d[v[ok], u[ok]][good] / gt[good]))
    return float(np.median(np.concatenate(errs)))


def links_of(subs: dict, config: MapConfig) -> list:
    out = []
    ids = list(subs)
    for a, b in itertools.pairwise(ids):
        ln = overlap_link(subs[a], subs[b], max_points=config.submap_overlap_points,
                          solved_sigma=config.submap_link_solved_sigma, unsolved_sigma=config.submap_link_sigma)
        if ln is not None:
            out.append(ln)
    return out


def solve(subs: dict, config: MapConfig, **kw) -> dict[str, float]:
    poses = {s: sm.T_world_anchor for s, sm in subs.items()}
    scales = dict.fromkeys(subs, 1.0)
    links = links_of(subs, config)
    args = {"huber_k": config.huber_k, "link_sigma": config.submap_link_sigma,
            "prior_sigmas": submap_priors(subs, config), "accept_gate": config.submap_accept_gate}
    args.update(kw)
    extra = args.pop("extra", None)
    if extra is not None:
        args.update(extra(subs, config))
    res = optimize_submap_scales(poses, scales, links, **args)
    return res.scales, res.reason


_COSTS: dict = {}


def _provider(subs: dict):
    """submap id -> its ``TransferCost`` (cached per submap object) for ``optimize_submap_scales(metric_cost=...)``."""
    from scarf_service.engine.submap_gate import transfer_cost

    def get(sid: str):
        key = id(subs[sid])
        if key not in _COSTS:
            _COSTS[key] = transfer_cost(subs[sid])
        return _COSTS[key]
    return get


VARIANTS = {
    "hub1": {"prior_huber": 1.0},
    "hub2": {"prior_huber": 2.0},
    "mm1": {"extra": lambda subs, config: {"metric_cost": _provider(subs), "metric_max_move": 1.0}},
    "mm2": {"extra": lambda subs, config: {"metric_cost": _provider(subs), "metric_max_move": 2.0}},
    "mm05": {"extra": lambda subs, config: {"metric_cost": _provider(subs), "metric_max_move": 0.5}},
    "none": None,
    "current": {"metric_max_move": None},
    "nogate": {"accept_gate": False},
    "metric2": {"extra": lambda subs, config: {"metric_cost": _provider(subs), "metric_max_move": None}},
}


def main(argv: list[str]) -> None:
    work = Path(argv[0])
    kind, model = argv[1], argv[2]
    seeds = [int(s) for s in argv[3].split(",")]
    names = argv[4].split(",") if len(argv) > 4 else ["none", "current", "mm1"]
    config = MapConfig(**_config(252, {}))
    for seed in seeds:
        w = load_world(kind, seed, 21, 320, 240, default_cache_dir())
        G, _ = w.gt_surface(stride=2)
        gt_vox = voxel_downsample(G, w.voxel)
        index = {f.keyframe_id: i for i, f in enumerate(w.frames)}
        mseed = zlib.crc32(f"{kind}/{model}/{seed}".encode())
        depth, conf, _, _ = corrupt_batches(w.depth_gt, model, mseed, BATCH_SIZE)
        frames = [dataclasses.replace(f, depth=depth[i], confidence=conf[i]) for i, f in enumerate(w.frames)]
        rw = work / f"{kind}-{seed}-{model}"
        if not (rw / "data").exists():
            map_frames(frames, rw, _config(252, {"submap_scale_opt": False}), name=f"{kind} s{seed} {model}")
        subs = {sm.submap_id: sm for sm in stored_submaps(rw)}
        K0 = w.frames[0].camera.K
        err = {s: true_log_error(sm, w.depth_gt, K0, index) for s, sm in subs.items()}

        def prec(pts: np.ndarray, gt_vox: np.ndarray = gt_vox, voxel: float = w.voxel) -> float:
            return recon_metrics(pts.astype(np.float64), gt_vox, threshold=0.03, confidence=None, voxel=voxel,
                                 gt_voxel=None).precision

        out = {"kind": kind, "model": model, "seed": seed, "true_log_error": err, "variants": {}}
        print(f"== {kind} {model} s{seed}: true log err % " +
              " ".join(f"{100 * e:+.1f}" for e in err.values()), flush=True)
        for name in names:
            v = VARIANTS[name]
            if v is None:
                scales, reason = dict.fromkeys(subs, 1.0), "off"
            else:
                scales, reason = solve(subs, config, **v)
            per = {s: prec(sm.world_points(scale=scales[s])) for s, sm in subs.items()}
            union = prec(np.concatenate([sm.world_points(scale=scales[s]) for s, sm in subs.items()]))
            resid = {s: 100 * (err[s] + np.log(scales[s])) for s in subs}
            out["variants"][name] = {"scales": scales, "precision": per, "union": union, "reason": reason}
            print(f"  {name:>10}: P {100 * union:5.1f}  S-err % " +
                  " ".join(f"{r:+5.1f}" for r in resid.values()) + "  per-submap P " +
                  " ".join(f"{100 * p:4.0f}" for p in per.values()) + f"  [{reason[:60]}]", flush=True)
        path = work / f"result-{kind}-{model}-{seed}.json"
        if path.exists():  # keep the variants of earlier calls
            out["variants"] = {**json.loads(path.read_text()).get("variants", {}), **out["variants"]}
        path.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main(sys.argv[1:])


def transfer_curve(sm, log_s: np.ndarray, per_frame: int = 3000, seed: int = 0) -> np.ndarray:
    """Robust pose-anchored transfer cost of the submap's depth scaled by exp(log_s) (L,): every ordered pair of its
    frames, ``per_frame`` random valid pixels of the source frame, relative depth residual in the target frame,
    truncated at 5 %; mean over the transfers valid at every scale."""
    rng = np.random.default_rng(seed)
    D = np.asarray(sm.depth, np.float64)
    K = np.asarray(sm.K, np.float64)
    T = np.asarray(sm.T_world_cam, np.float64)
    n, h, w = D.shape
    costs = []
    for i in range(n):
        v, u = np.nonzero(D[i] > 0)
        if len(v) == 0:
            continue
        sel = rng.choice(len(v), size=min(per_frame, len(v)), replace=False)
        v, u = v[sel], u[sel]
        ray = np.stack([(u - K[i, 0, 2]) / K[i, 0, 0], (v - K[i, 1, 2]) / K[i, 1, 1], np.ones(len(u))])
        P = ray * D[i, v, u]  # (3, M) at s = 1
        for j in range(n):
            if j == i:
                continue
            Tji = np.linalg.inv(T[j]) @ T[i]
            RP = Tji[:3, :3] @ P  # rotated, depth-proportional part
            t = Tji[:3, 3:4]
            S = np.exp(log_s)[:, None, None]
            X = S * RP[None] + t[None]  # (L, 3, M)
            z = X[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                uj = np.rint(K[j, 0, 0] * X[:, 0] / z + K[j, 0, 2]).astype(np.int64)
                vj = np.rint(K[j, 1, 1] * X[:, 1] / z + K[j, 1, 2]).astype(np.int64)
            ok = (z > 0) & (uj >= 0) & (uj < w) & (vj >= 0) & (vj < h)
            dj = np.where(ok, D[j][np.clip(vj, 0, h - 1), np.clip(uj, 0, w - 1)], 0.0)
            ok &= dj > 0
            ok = ok.all(axis=0)
            if not ok.any():
                continue
            r = np.abs(z[:, ok] / (S[:, 0] * dj[:, ok]) - 1.0)
            costs.append(np.minimum(r, 0.05))
    if not costs:
        return np.zeros(len(log_s))
    return np.concatenate(costs, axis=1).mean(axis=1)
