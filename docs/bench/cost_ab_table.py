"""The table of ``docs/bench/cost_ab.sh``: thread CPU seconds per submap of each stage, tree A and B, two runs each.

    python docs/bench/cost_ab_table.py OUT
"""

import json
import sys
from pathlib import Path

ND = ("prepare", "filter", "matching", "frame_opt", "depth_correction", "frame_resolve", "denoise", "fusion")
KEYS = (*ND, "features", "dense_correspondences")


def main(out: Path) -> None:
    runs = [json.loads((out / f"cost_{n}_{i}.json").read_text()) for n in ("a", "b") for i in (1, 2)]
    cpu = [r["real_run"]["uploaded"]["stage_cpu_seconds"] for r in runs]
    print("| stage, thread CPU s per submap | A run 1 | A run 2 | B run 1 | B run 2 |")
    print("|---|---|---|---|---|")
    for k in KEYS:
        print(f"| {k} | " + " | ".join(f"{c.get(k, 0.0):.3f}" for c in cpu) + " |")
    print("| **non-depth total** | " + " | ".join(f"**{sum(c.get(k, 0.0) for k in ND):.3f}**" for c in cpu) + " |")
    fe = [r["real_run"]["uploaded"]["features"]["extracted"] for r in runs]
    print("| extractions per submap | " + " | ".join(f"{v:.2f}" for v in fe) + " |")
    for r in runs:
        print(f"fusion bench {r['fusion']['cpu_median_ms']:.1f} ms, dense all pairs "
              f"{r['dense_all_pairs']['cpu_median_ms']:.1f} ms, depth correction (tilt) "
              f"{r['depth_correction_tilt']['cpu_median_ms']:.1f} ms, load {r['load_avg_start'][0]:.1f}-"
              f"{r['load_avg_end'][0]:.1f}")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
