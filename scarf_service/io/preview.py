"""A PNG preview of a point cloud: top and front orthographic views (matplotlib, no display)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

MAX_PREVIEW_POINTS = 300_000


def render_preview(points: np.ndarray, colors: np.ndarray, path: str | Path, title: str = "") -> Path:
    """Write a two-panel PNG (top: x-z, front: x-(-y), OpenCV world axes) of (P, 3) points, (P, 3) uint8 colours."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    pts = np.asarray(points, np.float32)
    col = np.asarray(colors, np.uint8)
    if len(pts) > MAX_PREVIEW_POINTS:
        idx = np.random.default_rng(0).choice(len(pts), MAX_PREVIEW_POINTS, replace=False)
        pts, col = pts[idx], col[idx]
    fig, axes = plt.subplots(1, 2, figsize=(12, 5.5))
    for ax, (i, j, sj, name) in zip(axes, [(0, 2, 1, "top view (x, z)"), (0, 1, -1, "front view (x, -y)")],
                                    strict=True):
        if len(pts):
            order = np.argsort(pts[:, 1] * (1 if j == 2 else 0) + pts[:, 2] * (0 if j == 2 else -1))
            ax.scatter(pts[order, i], sj * pts[order, j], c=col[order] / 255.0, s=1.5, linewidths=0)
        ax.set_aspect("equal")
        ax.set_title(name)
        ax.set_xlabel("x (m)")
    fig.suptitle(title or f"{len(points):,} points")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
