"""Before/after table of two rows of ``bench.generalization`` results (``generalization.json`` files, or
``generalization.partial.jsonl`` of an interrupted run): union precision % / error cm as mean / worst seed.

    .venv/bin/python docs/bench/noise_table.py DIR[=ROW] [DIR[=ROW] ...] [--before "full, denoise off"]
        [--after "full, denoise on"] [--kinds room,rotation,...]

``DIR=ROW`` takes only that row's runs from DIR (e.g. the "before" row of one run and the "after" row of another).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def load(d: Path) -> list[dict]:
    j = d / "generalization.json"
    if j.exists():
        return list(json.loads(j.read_text())["runs"])
    return [json.loads(x) for x in (d / "generalization.partial.jsonl").read_text().splitlines() if x.strip()]


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("dirs", nargs="+")
    p.add_argument("--before", default="full, denoise off")
    p.add_argument("--after", default="full, denoise on")
    a = p.parse_args()
    runs = []
    for spec in a.dirs:
        d, _, row = spec.partition("=")
        runs += [r for r in load(Path(d)) if not row or r["row"] == row]
    keys = sorted({(r["kind"], r["model"]) for r in runs})
    print("| kind | model | seeds | before P | after P | before E cm | after E cm | before R | after R |")
    print("|---" * 9 + "|")
    allb, alla = [], []
    for kind, model in keys:
        cells = []
        by = {row: sorted([r for r in runs if (r["kind"], r["model"], r["row"]) == (kind, model, row)],
                          key=lambda r: r["seed"]) for row in (a.before, a.after)}
        seeds = sorted({r["seed"] for r in by[a.before]} & {r["seed"] for r in by[a.after]})
        if not seeds:
            continue
        for what, fn, sc in (("precision", min, 100), ("error", max, 100), ("recall", min, 100)):
            for row in (a.before, a.after):
                v = [r["union"][what] for r in by[row] if r["seed"] in seeds]
                nd = 2 if what == "error" else 1
                cells.append(f"{sc * np.mean(v):.{nd}f} / {sc * fn(v):.{nd}f}")
        allb += [r["union"]["precision"] for r in by[a.before] if r["seed"] in seeds]
        alla += [r["union"]["precision"] for r in by[a.after] if r["seed"] in seeds]
        print(f"| {kind} | {model} | {len(seeds)} | " + " | ".join(cells) + " |")
    print(f"\nmean precision over {len(allb)} runs: {100 * np.mean(allb):.2f} -> {100 * np.mean(alla):.2f} %")


if __name__ == "__main__":
    main()
