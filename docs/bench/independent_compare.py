"""Compare two runs of ``docs/bench/independent_heldout.py`` (the same scenes) row "full", with "direct" from either.

    .venv/bin/python docs/bench/independent_compare.py BEFORE.json AFTER.json [DIRECT.json]

(DIRECT.json: a run that holds the "direct" rows of the same scenes, where neither of the two does.) Prints per
(model, kind) the map precision % as mean / worst seed before and after, direct aggregation's, the mean error cm
after, the mean over all scenes, and every scene that changed by more than 2 points.
"""

from __future__ import annotations

import json
import sys
from collections import defaultdict

import numpy as np


def _runs(path: str) -> dict[tuple, dict]:
    return {(r["model"], r["kind"], r["seed"]): r for r in json.load(open(path))["runs"]}


def main(argv: list[str]) -> None:
    before, after = _runs(argv[0]), _runs(argv[1])
    extra = _runs(argv[2]) if len(argv) > 2 else {}
    keys = sorted(k for k in after if k in before)
    groups: dict[tuple, list] = defaultdict(list)
    for k in keys:
        groups[k[:2]].append(k)
    print("| model | kind | direct P | before P | after P | after E cm |\n|---|---|---|---|---|---|")
    for g, ks in sorted(groups.items()):
        def col(src: dict, row: str, ks: list = ks) -> str:
            v = [src[k][row]["precision"] for k in ks if row in src[k]]
            return f"{np.mean(v):.1f} / {np.min(v):.1f}" if v else "-"
        src = next((r for r in (after, before, extra) if ks[0] in r and "direct" in r[ks[0]]), None)
        direct = col(src, "direct") if src is not None else "-"
        err = np.mean([after[k]["full"]["mean_cm"] for k in ks])
        print(f"| {g[0]} | {g[1]} | {direct} | {col(before, 'full')} | {col(after, 'full')} | {err:.2f} |")
    pb = [before[k]["full"]["precision"] for k in keys]
    pa = [after[k]["full"]["precision"] for k in keys]
    print(f"\nscenes {len(keys)}: mean precision before {np.mean(pb):.2f} after {np.mean(pa):.2f}")
    for k in keys:
        b, a = before[k]["full"]["precision"], after[k]["full"]["precision"]
        if abs(a - b) > 2:
            print(f"  {k[0]} {k[1]} s{k[2]}: {b:.1f} -> {a:.1f}")


if __name__ == "__main__":
    main(sys.argv[1:])
