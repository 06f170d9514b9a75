"""Before/after tables of the depth-correction rows of the held-out benchmark: ``generalization.json`` (or a
``generalization.partial.jsonl``) with rows direct, dc=off (before), dc=tilt (after) and optionally full (the
default config again: the rerun noise of the service's asynchronous map jobs).

    .venv/bin/python docs/bench/depth_correction_tables.py docs/bench/depth_correction_generalization.json
    .venv/bin/python docs/bench/depth_correction_tables.py RUNS --before tilt --after tilt_metric   # other modes
"""

from __future__ import annotations

import json
import sys

import numpy as np

BEFORE, AFTER, DIRECT, FULL = ("full, depth correction off", "full, depth correction tilt", "direct aggregation",
                               "full")


def load(src: str) -> list[dict]:
    """The runs of a results file."""
    if src.endswith(".json"):
        return json.load(open(src))["runs"]
    return [json.loads(line) for line in open(src) if line.strip()]


def main(src: str, before: str | None = None, after: str | None = None) -> None:
    global BEFORE, AFTER
    if before:
        BEFORE = f"full, depth correction {before}"
    if after:
        AFTER = f"full, depth correction {after}"
    runs = load(src)
    kinds = list(dict.fromkeys(r["kind"] for r in runs))
    models = list(dict.fromkeys(r["model"] for r in runs))

    def get(k: str, m: str, row: str) -> list[dict]:
        return sorted([r for r in runs if (r["kind"], r["model"], r["row"]) == (k, m, row)], key=lambda r: r["seed"])

    def mw(rs: list[dict], key: str, sc: float = 100, dg: int = 1, worst=min) -> str:
        v = np.array([r["union"][key] for r in rs])
        return f"{sc * v.mean():.{dg}f} / {sc * worst(v):.{dg}f}" if len(v) else "-"

    print("| kind | model | direct P | before P | after P | direct E | before E | after E | after, rerun P / E "
          "| scale err before → after % | frames corrected |")
    print("|---" * 11 + "|")
    for k in kinds:
        for m in models:
            d, b, a, f = get(k, m, DIRECT), get(k, m, BEFORE), get(k, m, AFTER), get(k, m, FULL)
            if not b:
                continue
            sb = np.mean([r["scales"]["after_mean"] for r in b])
            sa = np.mean([r["scales"]["after_mean"] for r in a]) if a else np.nan
            fc = sum(r["scales"].get("depth_corrected", 0) for r in a)
            nf = sum(r["scales"]["frames"] for r in a)
            print(f"| {k} | {m} | {mw(d, 'precision')} | {mw(b, 'precision')} | **{mw(a, 'precision')}** | "
                  f"{mw(d, 'error', 100, 2, max)} | {mw(b, 'error', 100, 2, max)} | "
                  f"**{mw(a, 'error', 100, 2, max)}** | "
                  f"{mw(f, 'precision')} · {mw(f, 'error', 100, 2, max)} | {100 * sb:.2f} → {100 * sa:.2f} | "
                  f"{fc} of {nf} |")
    print()
    print("| kind | before P | after P | before E cm | after E cm | runs after < before by > 1 pt | "
          "runs after < direct (before) |")
    print("|---" * 7 + "|")
    for k in kinds:
        cells = []
        for row in (BEFORE, AFTER):
            ms = [get(k, m, row) for m in models]
            P = [np.mean([r["union"]["precision"] for r in rs]) for rs in ms if rs]
            E = [np.mean([r["union"]["error"] for r in rs]) for rs in ms if rs]
            Pw = min(r["union"]["precision"] for rs in ms for r in rs)
            Ew = max(r["union"]["error"] for rs in ms for r in rs)
            cells.append((f"{100 * np.mean(P):.1f} / {100 * Pw:.1f}", f"{100 * np.mean(E):.2f} / {100 * Ew:.2f}"))
        worse = lost_a = lost_b = n = 0
        for m in models:
            for b, a, d in zip(get(k, m, BEFORE), get(k, m, AFTER), get(k, m, DIRECT), strict=False):
                n += 1
                worse += a["union"]["precision"] < b["union"]["precision"] - 0.01
                lost_a += a["union"]["precision"] < d["union"]["precision"]
                lost_b += b["union"]["precision"] < d["union"]["precision"]
        print(f"| {k} | {cells[0][0]} | **{cells[1][0]}** | {cells[0][1]} | **{cells[1][1]}** | {worse} of {n} | "
              f"{lost_a} of {n} ({lost_b}) |")
    diffs = [abs(a["union"]["precision"] - f["union"]["precision"]) for k in kinds for m in models
             for a, f in zip(get(k, m, AFTER), get(k, m, FULL), strict=False)]
    if diffs:
        print(f"\nrerun noise (same code, same config, same seed): |dP| mean {100 * np.mean(diffs):.2f}, max "
              f"{100 * np.max(diffs):.2f} points over {len(diffs)} runs")
    dd = sorted((r2["union"]["precision"] - r1["union"]["precision"], r1["kind"], r1["model"], r1["seed"])
                for k in kinds for m in models for r1, r2 in zip(get(k, m, BEFORE), get(k, m, AFTER), strict=False))
    print("largest losses after - before (points, kind, model, seed):",
          [(round(100 * x[0], 1), *x[1:]) for x in dd[:6]])
    print("largest gains:", [(round(100 * x[0], 1), *x[1:]) for x in dd[-4:]])


if __name__ == "__main__":
    args = sys.argv[1:]
    opt = {args[k].lstrip("-"): args[k + 1] for k in range(1, len(args) - 1, 2)}
    main(args[0], opt.get("before"), opt.get("after"))
