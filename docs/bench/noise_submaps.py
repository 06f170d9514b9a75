"""Per-submap diagnostics of the held-out worlds (issue 12, noise): each batch of 6 frames through
``engine.pipeline.build_submap`` (true poses, uploaded depth, 252 px, SIFT, no range filter) with the error
models of ``sim.depth_errors`` (plus ``noise_dev``'s variants); per submap the share of kept pixels, the share
within 3 cm of the exact depth (z, the benchmark's threshold), the frame-scale error against the truth, what
the filter / frame opt / depth correction / denoise did. Ground truth is used for the score only.

    .venv/bin/python docs/bench/noise_submaps.py --kinds rotation --models uninformative,tilt_nonoise --seeds 1
"""

from __future__ import annotations

import argparse
import json
import sys
import zlib
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import noise_dev  # noqa: F401  (registers the variants)
from depth_correction_dev import _pred

from scarf_service.bench.generalization import default_cache_dir, load_world
from scarf_service.engine.config import MapConfig
from scarf_service.engine.matching.sift import SiftMatcher
from scarf_service.engine.pipeline import build_submap
from scarf_service.engine.resize import processing_size, resize_depth
from scarf_service.engine.types import Frame
from scarf_service.sim import depth_errors as de


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--kinds", default="rotation")
    p.add_argument("--models", default="uninformative")
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--config", default="{}", help="MapConfig overrides (JSON)")
    p.add_argument("--res", type=int, default=252)
    a = p.parse_args()
    over = json.loads(a.config)
    matcher = SiftMatcher()
    for kind in a.kinds.split(","):
        for seed in range(a.seeds):
            w = load_world(kind, seed, 21, 320, 240, default_cache_dir())
            size = processing_size(320, 240, a.res)
            gt = np.stack([resize_depth(D, size) for D in w.depth_gt])
            for model in a.models.split(","):
                mseed = zlib.crc32(f"{kind}/{model}/{seed}".encode())
                depth, conf, scale, _ = de.corrupt_batches(w.depth_gt, model, mseed, 6)
                frames = [Frame(f.keyframe_id, f.timestamp, f.image, f.camera.K, f.T_world_cam, depth[i], conf[i])
                          for i, f in enumerate(w.frames)]
                cfg = MapConfig(batch_size=6, keyframe_selection="all", processing_resolution=a.res,
                                depth_source="uploaded", **over)
                for s0 in de.batch_starts(len(frames)):
                    idx = list(range(s0, min(s0 + 6, len(frames))))
                    sm = build_submap(f"s{s0}", [frames[i] for i in idx], cfg, None, matcher, d_max=None,
                                      prediction=_pred([frames[i] for i in idx], a.res))
                    d = sm.diagnostics
                    G = gt[idx]
                    ok = (sm.depth > 0) & (G > 0)
                    err = np.abs(sm.depth - G)
                    within = float(np.mean(err[ok] < 0.03))
                    raw = resize_depth(depth[idx], size) / scale[idx][:, None, None]
                    rok = (raw > 0) & (G > 0)
                    raw_within = float(np.mean(np.abs(raw - G)[rok] < 0.03))
                    serr = np.abs(np.log(scale[idx] * sm.frame_scales))
                    fo = d.get("frame_opt") or {}
                    flt = d.get("filter") or {}
                    dc = d.get("depth_correction") or {}
                    dn = d.get("denoise") or {}
                    dn_txt = (f"noise {np.round(np.asarray(dn['noise'], float), 4).tolist()} appl {sum(dn['applied'])} "
                              f"drop {np.mean(dn['dropped']):.4f} raw {np.mean(dn['kept_raw']):.4f}") if dn else "-"
                    print(f"{kind} s{seed} {model} sm{s0}: kept {ok.mean():.3f} within3cm {within:.3f} "
                          f"(oracle-scale raw {raw_within:.3f}) medD {np.median(G[G > 0]):.2f} "
                          f"scale err {100 * serr.mean():.2f}/{100 * serr.max():.2f} % | flt {flt.get('mode')} "
                          f"thr {flt.get('threshold', 0):.3f} cut {flt.get('cut_share', 0):.3f} "
                          f"speck {flt.get('speckles')} | fo {fo.get('reason')} gain {fo.get('gain', 0):.2f} "
                          f"appl {fo.get('applied')} | dc {dc.get('applied')} "
                          f"acc {sum(dc.get('accepted') or [])} | dn {dn_txt} "
                          f"| fused {d['fusion']['fused_fraction']:.2f}", flush=True)


if __name__ == "__main__":
    main()
