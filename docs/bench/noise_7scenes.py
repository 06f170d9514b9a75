"""The denoise stage (``engine.denoise``) on real sensor depth: 7-Scenes redkitchen (``?stride=7``, the first
FRAMES frames, Kinect depth uploaded, ground-truth poses) mapped through the service (``bench.quality.map_frames``,
batches of 6, every frame a keyframe) with ``denoise`` off, on (default gate 0.3 %) and forced on (gate 0.1 %,
below the Kinect's own 0.2-0.3 %), at 252 and 504 px. Scored like
``bench.mvs_bench.pipeline_quality`` against the back-projected Kinect depth itself (3 cm, 2 cm voxels; the
reference carries the sensor's own noise, so smoothing can only look worse against it, not better). Also prints
what the stage measured per submap.

    .venv/bin/python docs/bench/noise_7scenes.py [FRAMES]
"""

from __future__ import annotations

import dataclasses
import sys
import tempfile
from pathlib import Path

import numpy as np

from scarf_service.bench.generalization import _service_outputs
from scarf_service.bench.quality import map_frames
from scarf_service.datasets.loader import load_dataset
from scarf_service.eval.recon import VOXEL_INDOOR, backproject_frames, recon_metrics, voxel_downsample

SOURCE = "/work/shared/data/7scenes-redkitchen?stride=7"


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 26
    ds = load_dataset(SOURCE)
    frames = []
    for i in range(min(n, len(ds))):
        f = ds.frame(i)
        assert f.depth_gt is not None and f.T_world_cam_gt is not None
        frames.append(dataclasses.replace(f, T_world_cam=f.T_world_cam_gt.copy(), depth=f.depth_gt, confidence=None))
    D = np.stack([f.depth_gt for f in frames])  # type: ignore[misc]
    T = np.stack([f.T_world_cam_gt for f in frames])  # type: ignore[misc]
    G, _ = backproject_frames(D, frames[0].camera.K, T, stride=4)
    G = voxel_downsample(G, VOXEL_INDOOR)
    for res in (252, 504):
        for dn, gate in ((False, 0.003), (True, 0.003), (True, 0.001)):  # off, default, forced below Kinect noise
            with tempfile.TemporaryDirectory(prefix="noise7s-", dir="/dev/shm") as tmp:
                run = map_frames(frames, Path(tmp), {"batch_size": 6, "keyframe_selection": "all",
                                                     "processing_resolution": res, "depth_source": "uploaded",
                                                     "denoise": dn, "denoise_min_noise": gate}, name="7scenes")
                records, _, _ = _service_outputs(Path(tmp), False)
            m = recon_metrics(run.points, G, threshold=0.03, confidence=None, voxel=VOXEL_INDOOR, gt_voxel=None)
            dns = [(r.get("diagnostics") or {}).get("denoise") or {} for r in records]
            noise = [x for d in dns for x in (d.get("noise") or []) if x is not None] or [float("nan")]
            applied = sum(sum(d.get("applied") or []) for d in dns)
            dropped = np.mean([x for d in dns for x in (d.get("dropped") or [0.0])])
            cpu = [((r.get("diagnostics") or {}).get("cpu_seconds") or {}).get("denoise", 0.0) for r in records]
            label = f"on (gate {100 * gate:.1f} %)" if dn else "off"
            print(f"7scenes {len(frames)} frames {res} px denoise {label}: P {100 * m.precision:.1f} "
                  f"E {100 * m.error:.2f} cm R {100 * m.recall:.1f} | noise median {100 * np.median(noise):.3f} % "
                  f"max {100 * np.max(noise):.3f} %, frames denoised {applied} of {len(noise)}, dropped "
                  f"{100 * dropped:.3f} %, denoise CPU {1000 * np.mean(cpu):.1f} ms/submap", flush=True)


if __name__ == "__main__":
    main()
