"""Numbered pick / drop points drawn over a scene image, for a person choosing an action.

Uses matplotlib's Agg canvas (no display needed), imported only when a grid is drawn.
"""

from __future__ import annotations

import numpy as np


def draw_points(image: np.ndarray, picks: np.ndarray, drops: np.ndarray) -> np.ndarray:
    """``image`` (S, S, 3) uint8 with pick points as white numbered circles and drop points
    as black numbered squares; points in normalised image coordinates (u, v). Returns an
    image of the same size."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    h, w = image.shape[:2]
    fig = Figure(figsize=(w / 100.0, h / 100.0), dpi=100)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.imshow(image, extent=(0, 1, 1, 0), interpolation="nearest")
    ax.set_xlim(0, 1)
    ax.set_ylim(1, 0)
    ax.axis("off")
    fs = max(6, round(w / 42))
    for k, (u, v) in enumerate(np.asarray(drops)):
        ax.text(u, v, str(k), ha="center", va="center", fontsize=fs, color="white",
                fontweight="bold",
                bbox={"boxstyle": "square,pad=0.2", "fc": "black", "ec": "white", "alpha": 0.75})
    for k, (u, v) in enumerate(np.asarray(picks)):
        ax.text(u, v, str(k), ha="center", va="center", fontsize=fs, color="black",
                fontweight="bold",
                bbox={"boxstyle": "circle,pad=0.2", "fc": "white", "ec": "black", "alpha": 0.85})
    canvas.draw()
    out = np.asarray(canvas.buffer_rgba())[:, :, :3]
    return np.ascontiguousarray(out[:h, :w])
