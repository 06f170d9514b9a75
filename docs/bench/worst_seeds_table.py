"""Before / after table of the held-out benchmark's full row from two ``generalization.json`` files (issue 12, the
worst seeds): per kind and model, union precision % and error cm as mean / worst seed for direct aggregation (from
BEFORE), the full pipeline before and after, the per-frame scale error of the full row, and per seed where the full
row is below direct aggregation.

    .venv/bin/python docs/bench/worst_seeds_table.py BEFORE.json AFTER.json
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np


def _runs(path: Path, row: str) -> dict[tuple[str, str, int], dict]:
    return {(r["kind"], r["model"], r["seed"]): r for r in json.loads(path.read_text())["runs"] if r["row"] == row}


def _mw(rs: list[dict], key: str, scale: float, digits: int, worst: str) -> str:
    v = np.array([scale * r["union"][key] for r in rs])
    w = v.min() if worst == "min" else v.max()
    return f"{v.mean():.{digits}f} / {w:.{digits}f}"


def main() -> None:
    before, after = Path(sys.argv[1]), Path(sys.argv[2])
    d, b, a = _runs(before, "direct aggregation"), _runs(before, "full"), _runs(after, "full")
    keys = sorted(set(a) & set(b))
    kinds = list(dict.fromkeys(k for k, _, _ in keys))
    models = list(dict.fromkeys(m for _, m, _ in keys))
    print("| kind | model | direct P | before P | after P | direct E | before E | after E | scale err before → after % "
          "| seeds after < direct (before) |")
    print("|---" * 10 + "|")
    for kind in kinds:
        for model in models:
            ks = [k for k in keys if k[0] == kind and k[1] == model]
            if not ks:
                continue
            D, B, A = ([x[k] for k in ks if k in x] for x in (d, b, a))
            se = [f"{100 * np.mean([r['scales']['after_mean'] for r in X]):.2f}" for X in (B, A)]
            lost_a = sum(a[k]["union"]["precision"] < d[k]["union"]["precision"] for k in ks if k in d)
            lost_b = sum(b[k]["union"]["precision"] < d[k]["union"]["precision"] for k in ks if k in d)
            print(f"| {kind} | {model} | {_mw(D, 'precision', 100, 1, 'min')} | {_mw(B, 'precision', 100, 1, 'min')} | "
                  f"**{_mw(A, 'precision', 100, 1, 'min')}** | {_mw(D, 'error', 100, 2, 'max')} | "
                  f"{_mw(B, 'error', 100, 2, 'max')} | **{_mw(A, 'error', 100, 2, 'max')}** | {se[0]} → {se[1]} | "
                  f"{lost_a} of {len(ks)} ({lost_b}) |")
    print()
    print("| kind | model | seed | texture | direct P / E | before P / E | after P / E |")
    print("|---" * 7 + "|")
    for k in keys:
        if k not in d:
            continue
        x, y, z = d[k]["union"], b[k]["union"], a[k]["union"]
        if abs(z["precision"] - y["precision"]) >= 0.05 or z["precision"] < x["precision"]:
            print(f"| {k[0]} | {k[1]} | {k[2]} | {a[k]['texture_strength']:.2f} | {100 * x['precision']:.1f} / "
                  f"{100 * x['error']:.2f} | {100 * y['precision']:.1f} / {100 * y['error']:.2f} | "
                  f"{100 * z['precision']:.1f} / {100 * z['error']:.2f} |")
    pa = np.mean([a[k]["union"]["precision"] for k in keys])
    pb = np.mean([b[k]["union"]["precision"] for k in keys])
    print(f"\nmean precision over the {len(keys)} runs: {100 * pb:.2f} → {100 * pa:.2f} %")


if __name__ == "__main__":
    main()
