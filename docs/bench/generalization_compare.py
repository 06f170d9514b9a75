"""Compare two held-out generalization runs (``bench.generalization`` JSON) row by row on the seeds both hold.

    .venv/bin/python docs/bench/generalization_compare.py BEFORE.json AFTER.json [ROW]

Prints per (kind, model) the union precision % and error cm of ROW (default "full") as mean / worst seed before and
after, the direct-aggregation row of AFTER, the mean over all runs, the runs below direct aggregation, and every run
that changed by more than 0.5 points.
"""

from __future__ import annotations

import json
import sys
from collections import defaultdict

import numpy as np


def _runs(path: str) -> dict[tuple, dict]:
    return {(r["kind"], r["model"], r["seed"], r["row"]): r["union"] for r in json.load(open(path))["runs"]}


def main(argv: list[str]) -> None:
    before, after = _runs(argv[0]), _runs(argv[1])
    row = argv[2] if len(argv) > 2 else "full"
    keys = sorted(k for k in after if k[3] == row and k in before)
    groups: dict[tuple, list] = defaultdict(list)
    for k in keys:
        groups[k[:2]].append(k)
    print("| kind | model | direct P | before P | after P | before E | after E |\n|---|---|---|---|---|---|---|")
    for (kind, model), ks in groups.items():
        def mw(src: dict, ks: list = ks, what: str = "precision", r: str = row) -> str:
            v = [100 * src[(*k[:3], r)][what] for k in ks if (*k[:3], r) in src]
            return f"{np.mean(v):.1f} / {np.min(v):.1f}" if v else "-"

        def me(src: dict, ks: list = ks) -> str:
            return f"{np.mean([100 * src[k]['error'] for k in ks]):.2f}"
        print(f"| {kind} | {model} | {mw(after, r='direct aggregation')} | {mw(before)} | {mw(after)} | "
              f"{me(before)} | {me(after)} |")
    b = np.array([before[k]["precision"] for k in keys]) * 100
    a = np.array([after[k]["precision"] for k in keys]) * 100
    d = np.array([after.get((*k[:3], "direct aggregation"), {"precision": 0})["precision"] for k in keys]) * 100
    print(f"\nruns {len(keys)}: mean precision before {b.mean():.2f} after {a.mean():.2f}; below direct: before "
          f"{int((b < d).sum())} after {int((a < d).sum())}; worse by > 0.5 {int((a < b - 0.5).sum())}, "
          f"better by > 0.5 {int((a > b + 0.5).sum())}")
    for k, x, y in zip(keys, b, a, strict=True):
        if abs(y - x) > 0.5:
            print(f"  {k[0]} {k[1]} s{k[2]}: {x:.1f} -> {y:.1f}")


if __name__ == "__main__":
    main(sys.argv[1:])
