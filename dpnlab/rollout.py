"""Pictures of a policy: frame strips of greedy episodes (the paper's Figs. 4, 8, 10)."""

from __future__ import annotations

from pathlib import Path


def save_strip(frames, path: Path, title: str) -> Path:
    """Frames side by side with their step numbers (like the paper's Figs. 8 and 10)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    n = len(frames)
    fig, axes = plt.subplots(1, n, figsize=(1.6 * n, 1.9), squeeze=False)
    for k, (ax, f) in enumerate(zip(axes[0], frames)):
        ax.imshow(f.squeeze(), cmap="gray" if f.ndim == 2 or f.shape[-1] == 1 else None)
        ax.set_title(f"{k}", fontsize=8)
        ax.axis("off")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path
