"""Pictures of episodes, drawn from frames with PIL: the run's rollout strip, annotated frames,
frame strips and GIFs. Pure drawing: no run, store or env is touched here, so
the training phases (``rollout.png``) and ``dpnlab rollout``/``gradcam`` share it.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from dpnlab.pictures.gradcam import to_rgb

GIF_MS = 400          # per frame: slow enough to read the reward on each
STRIP_GAP = 4         # px of white between the strip's frames


# ---------------------------------------------------------------------------- the run's strip
def run_title(cfg, what: str) -> str:
    """``what`` and the run it is of (task, algorithm, η, seed): the title of every strip and grid."""
    return f"{what} - {cfg.task.name} {cfg.algo.name} eta={cfg.eta:g} seed={cfg.seed}"


STRIP_FRAMES = 12    # at most this many frames in the strip a finished run logs


def save_strip(frames: Sequence[np.ndarray], path: Path, title: str, max_frames: int = STRIP_FRAMES) -> Path:
    """An episode's frames (reset frame first) side by side, each labelled with its step, at most
    ``max_frames`` spread evenly (like the paper's Figs. 8 and 10): the strip every finished run
    logs. Drawn with PIL like ``dpnlab rollout``'s: matplotlib's import and layout cost ≈ 1.3 s
    of CPU at the end of each run (PIL 0.1 s), a real share of a smoke run and of every CLI test."""
    tiles = [annotate(frames[k], f"t={k}") for k in strip_steps(len(frames), max_frames)]
    return save_png(strip_image(tiles, title), path)


# ---------------------------------------------------------------------------- drawing
def frame_label(step: int, reward: float | None) -> str:
    """The text on frame ``step``: the reward the step into it paid (none for the reset frame)."""
    return f"t={step}  start" if reward is None else f"t={step}  r={reward:+.3f}"


def _font(size: int):
    from PIL import ImageFont
    try:
        return ImageFont.load_default(size=size)
    except (TypeError, OSError):   # Pillow without FreeType: the fixed bitmap font
        return ImageFont.load_default()


def annotate(image: np.ndarray, text: str) -> np.ndarray:
    """``image`` (HxW, HxWx1 or HxWx3 uint8) as RGB under a light banner holding ``text``;
    the banner's height scales with the image so the label stays readable at any render size."""
    from PIL import Image, ImageDraw
    rgb = to_rgb(image)
    h, w = rgb.shape[:2]
    band = max(12, h // 10)
    out = Image.new("RGB", (w, h + band), (235, 235, 235))
    out.paste(Image.fromarray(rgb), (0, band))
    ImageDraw.Draw(out).text((3, band // 2), text, fill=(0, 0, 0), font=_font(max(8, int(band * 0.7))), anchor="lm")
    return np.asarray(out)


def strip_steps(n_frames: int, max_frames: int) -> list[int]:
    """Which frames the strip shows: all, or ``max_frames`` spread evenly (first and last kept)."""
    if n_frames <= max_frames:
        return list(range(n_frames))
    return sorted(set(np.linspace(0, n_frames - 1, max_frames).round().astype(int).tolist()))


def strip_image(tiles: Sequence[np.ndarray], title: str) -> np.ndarray:
    """Equal-sized tiles side by side, :data:`STRIP_GAP` px apart, under a title banner."""
    from PIL import Image, ImageDraw
    h, w = tiles[0].shape[:2]
    band = max(14, h // 12)
    out = Image.new("RGB", (len(tiles) * w + (len(tiles) - 1) * STRIP_GAP, h + band), (255, 255, 255))
    for k, tile in enumerate(tiles):
        out.paste(Image.fromarray(tile), (k * (w + STRIP_GAP), band))
    ImageDraw.Draw(out).text((3, band // 2), title, fill=(0, 0, 0), font=_font(max(8, int(band * 0.7))), anchor="lm")
    return np.asarray(out)


def save_gif(tiles: Sequence[np.ndarray], path: Path) -> Path:
    """An endlessly looping GIF, one tile per :data:`GIF_MS`. Tiles must differ from their
    neighbours (the step number does that): Pillow merges identical consecutive frames."""
    from PIL import Image
    images = [Image.fromarray(t) for t in tiles]
    images[0].save(path, save_all=True, append_images=images[1:], duration=GIF_MS, loop=0)
    return path


def save_png(image: np.ndarray, path: Path) -> Path:
    from PIL import Image
    Image.fromarray(image).save(path)
    return path


