"""PNG plots of the benchmark results (matplotlib, Agg backend: no display needed).

- ``error_map``: reconstructed points seen from above (world x-z plane; y points down in every dataset
  here), coloured by their distance to the ground truth, for several runs side by side;
- ``chunk_error_bars``: per-chunk reconstruction error (and precision) of several runs;
- ``ablation_bars``: precision and error of the ablation rows, one group per scene;
- ``latency_timeline``: upload latency percentiles over an open-loop run (``scarf bench service``).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

#: Colour scale of the error maps (m): distances above are drawn in the top colour.
ERROR_MAP_CLIP = 0.10
#: At most this many points per panel (a seeded random subset) keep the PNGs small.
ERROR_MAP_MAX_POINTS = 60_000


def _plt():  # type: ignore[no-untyped-def]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, path: Path, title: str, *, tight: bool) -> Path:  # type: ignore[no-untyped-def]
    """Title, layout, write ``path`` (folders created) and close the figure."""
    if title:
        fig.suptitle(title)
    if tight:
        fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def error_map(path: Path, panels: Sequence[tuple[str, np.ndarray, np.ndarray]], *, title: str = "",
              clip: float = ERROR_MAP_CLIP) -> Path:
    """One top-down panel per (label, points (P, 3) world m, distance to GT (P,) m); writes ``path``."""
    plt = _plt()
    ext = np.ptp(np.asarray(panels[0][1])[:, [0, 2]], axis=0) if len(panels[0][1]) else np.ones(2)
    if ext[0] > 2.5 * max(ext[1], 1e-6):  # a long scene: panels stacked
        fig, axes = plt.subplots(len(panels), 1, figsize=(11, 2.2 + 2.4 * len(panels)), squeeze=False)
        axes = axes.T
    else:
        fig, axes = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 4.6), squeeze=False)
    rng = np.random.default_rng(0)
    sc = None
    for ax, (label, pts, dist) in zip(axes[0], panels, strict=True):
        p, d = np.asarray(pts), np.asarray(dist)
        if len(p) > ERROR_MAP_MAX_POINTS:
            k = rng.choice(len(p), ERROR_MAP_MAX_POINTS, replace=False)
            p, d = p[k], d[k]
        order = np.argsort(d)  # large errors drawn last (on top)
        sc = ax.scatter(p[order, 0], p[order, 2], c=np.minimum(d[order], clip), s=0.3, cmap="turbo", vmin=0,
                        vmax=clip, linewidths=0)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("z (m)")
        ax.set_title(f"{label}\nmean {np.mean(dist) * 100:.2f} cm, {np.mean(dist < 0.03) * 100:.1f} % < 3 cm",
                     fontsize=9)
    if sc is not None:
        cb = fig.colorbar(sc, ax=axes[0].tolist(), shrink=0.85)
        cb.set_label(f"distance to ground truth (m, clipped at {clip:g})")
    return _save(plt, fig, path, title, tight=False)


def chunk_error_bars(path: Path, runs: Sequence[tuple[str, Sequence[dict]]], *, title: str = "") -> Path:
    """Per-chunk error (cm, left) and precision (%, right) bars; ``runs``: (label, chunk dicts with
    ``error`` and ``precision``)."""
    plt = _plt()
    fig, (ax_e, ax_p) = plt.subplots(1, 2, figsize=(11, 0.45 * max(4, len(runs)) + 1.5))
    labels, err, prec = [], [], []
    for label, chunks in runs:
        for c in chunks:
            labels.append(f"{label} #{c['index']}")
            err.append(100 * c["error"] if np.isfinite(c["error"]) else np.nan)
            prec.append(100 * c["precision"])
    y = np.arange(len(labels))
    ax_e.barh(y, err, color="tab:red")
    ax_p.barh(y, prec, color="tab:blue")
    for ax in (ax_e, ax_p):
        ax.set_yticks(y)
        ax.set_yticklabels(labels, fontsize=7)
        ax.invert_yaxis()
        ax.grid(axis="x", alpha=0.3)
    ax_p.set_yticklabels([])
    ax_e.set_xlabel("reconstruction error per chunk (cm)")
    ax_p.set_xlabel("precision per chunk (%, 3 cm)")
    return _save(plt, fig, path, title, tight=True)


def ablation_bars(path: Path, results: dict[str, dict[str, dict]], rows: Sequence[str], *, title: str = "") -> Path:
    """``results[scene][row]`` = metrics dict (precision, error, recall): grouped bars per scene."""
    plt = _plt()
    scenes = list(results)
    fig, (ax_p, ax_e) = plt.subplots(1, 2, figsize=(12, 4))
    w = 0.8 / max(1, len(rows))
    x = np.arange(len(scenes))
    for k, row in enumerate(rows):
        p = [100 * results[s][row]["precision"] if row in results[s] else np.nan for s in scenes]
        e = [100 * results[s][row]["error"] if row in results[s] else np.nan for s in scenes]
        ax_p.bar(x + k * w, p, w, label=row)
        ax_e.bar(x + k * w, e, w, label=row)
    for ax, lab in ((ax_p, "precision (%, 3 cm)"), (ax_e, "reconstruction error (cm)")):
        ax.set_xticks(x + w * (len(rows) - 1) / 2)
        ax.set_xticklabels(scenes)
        ax.set_ylabel(lab)
        ax.grid(axis="y", alpha=0.3)
    ax_p.legend(fontsize=7)
    return _save(plt, fig, path, title, tight=True)


def latency_timeline(path: Path, timeline: Sequence[dict], *, targets: dict[str, float] | None = None,
                     title: str = "") -> Path:
    """Upload latency over the run: p50 / p99 / max per window (``timeline`` rows: t_s, p50_ms, p99_ms,
    max_ms), log scale, with the target lines (``{"p50 target": 20.0, ...}`` in ms)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 3.6))
    t = [r["t_s"] for r in timeline]
    for key, label, style in (("max_ms", "max", ":"), ("p99_ms", "p99", "-"), ("p50_ms", "p50", "-")):
        ax.plot(t, [r[key] for r in timeline], style, label=label, lw=1.6 if key != "max_ms" else 1.0)
    for label, ms in (targets or {}).items():
        ax.axhline(ms, color="0.4", lw=0.8, ls="--")
        ax.text(t[-1] if t else 0, ms, f" {label}", va="bottom", ha="right", fontsize=8, color="0.3")
    ax.set_yscale("log")
    ax.set_xlabel("scheduled send time (s)")
    ax.set_ylabel("latency (ms)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    return _save(plt, fig, path, title, tight=True)
