"""Colour segmentation: what the rewards see.

The rewards are computed as on the real robot, from the camera image: the handkerchief's
reward is the fraction of red pixels, the t-shirt's uses the positions of four colour markers.
Both go through a *label image*: an (H, W) int array naming, per pixel, the palette colour
it shows (index into the ``names`` list given to :func:`segment`), or ``-1`` for anything
else. A label image comes either

* from a rendered RGB image, by :func:`segment` (``reward_source="image"``), or
* from the vertex positions, by :func:`rasterize`, a small z-buffer rasteriser of the cloth
  triangles projected through the camera (``reward_source="state"``): the same quantity
  without OpenGL, and free of rendering artefacts.

Segmentation is brightness-invariant nearest-colour classification: each pixel and each
palette colour are divided by their largest channel (so shading, which scales a colour,
hardly matters) and the pixel gets the nearest palette colour within ``max_distance``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .scene import COLORS

#: Rendered colours are ~1.25x the material colour, clipped (emission 0.75 + ambient 0.25 +
#: a little diffuse light, see :mod:`tasks.cloth.scene`).
RENDER_GAIN = 1.25


def palette_rgb(name: str) -> np.ndarray:
    """The colour (uint8 RGB) a flat, camera-facing surface of material ``name`` renders as."""
    return np.clip(np.round(255.0 * RENDER_GAIN * np.asarray(COLORS[name])), 0, 255).astype(np.uint8)


def _chroma(rgb: np.ndarray) -> np.ndarray:
    rgb = rgb.astype(np.float32)
    return rgb / np.maximum(rgb.max(axis=-1, keepdims=True), 1.0)


def segment(
    image: np.ndarray,
    names: Sequence[str],
    max_distance: float = 0.25,
    min_brightness: int = 40,
) -> np.ndarray:
    """Label image of an RGB ``image`` (H, W, 3) uint8: index into ``names`` or -1."""
    if image.ndim != 3 or image.shape[-1] != 3:
        raise ValueError(f"image: expected (H, W, 3), got {image.shape}")
    ref = _chroma(np.stack([palette_rgb(n) for n in names]))  # (K, 3)
    pix = _chroma(image)  # (H, W, 3)
    d = np.linalg.norm(pix[:, :, None, :] - ref[None, None, :, :], axis=-1)  # (H, W, K)
    label = d.argmin(axis=-1)
    ok = (d.min(axis=-1) <= max_distance) & (image.max(axis=-1) >= min_brightness)
    return np.where(ok, label, -1).astype(np.int16)


def fraction(labels: np.ndarray, index: int) -> float:
    """Share of all pixels labelled ``index`` (the handkerchief reward: red pixels / all)."""
    return float(np.count_nonzero(labels == index)) / labels.size


@dataclass(frozen=True)
class Marker:
    """A colour marker as seen in a label image (normalised image coordinates)."""

    position: tuple[float, float]  # (u, v): u to the right, v downwards, both in [0, 1]
    pixels: int
    visible: bool


def find_marker(labels: np.ndarray, index: int, min_pixels: int) -> Marker:
    """Centroid of the pixels labelled ``index``; visible when at least ``min_pixels``."""
    rows, cols = np.nonzero(labels == index)
    n = int(rows.size)
    if n == 0:
        return Marker(position=(float("nan"), float("nan")), pixels=0, visible=False)
    h, w = labels.shape
    u = float((cols.mean() + 0.5) / w)
    v = float((rows.mean() + 0.5) / h)
    return Marker(position=(u, v), pixels=n, visible=n >= min_pixels)


def find_markers(labels: np.ndarray, names: Sequence[str], wanted: list[str],
                 min_pixels: int) -> dict[str, Marker]:
    """:func:`find_marker` for each palette name in ``wanted``."""
    return {w: find_marker(labels, names.index(w), min_pixels) for w in wanted}


def rasterize(
    uv: np.ndarray,
    depth: np.ndarray,
    triangles: np.ndarray,
    tri_labels: np.ndarray,
    size: int,
) -> np.ndarray:
    """Label image of projected triangles, nearest (smallest ``depth``) wins.

    ``uv``: (N, 2) normalised image coordinates of the vertices; ``depth``: (N,) distance
    along the viewing axis; ``triangles``: (T, 3) vertex ids; ``tri_labels``: (T,) label per
    triangle. Pixels are sampled at their centres; uncovered pixels get -1.
    """
    out = np.full((size, size), -1, dtype=np.int16)
    zbuf = np.full((size, size), np.inf)
    px = uv * size - 0.5  # pixel-centre coordinates: pixel (r, c) has centre (c, r)
    for t, tri in enumerate(triangles):
        a, b, c = px[tri[0]], px[tri[1]], px[tri[2]]
        x0 = max(int(np.floor(min(a[0], b[0], c[0]))), 0)
        x1 = min(int(np.ceil(max(a[0], b[0], c[0]))), size - 1)
        y0 = max(int(np.floor(min(a[1], b[1], c[1]))), 0)
        y1 = min(int(np.ceil(max(a[1], b[1], c[1]))), size - 1)
        if x0 > x1 or y0 > y1:
            continue
        den = (b[1] - c[1]) * (a[0] - c[0]) + (c[0] - b[0]) * (a[1] - c[1])
        if abs(den) < 1e-12:
            continue
        xs, ys = np.meshgrid(np.arange(x0, x1 + 1), np.arange(y0, y1 + 1))
        w0 = ((b[1] - c[1]) * (xs - c[0]) + (c[0] - b[0]) * (ys - c[1])) / den
        w1 = ((c[1] - a[1]) * (xs - c[0]) + (a[0] - c[0]) * (ys - c[1])) / den
        w2 = 1.0 - w0 - w1
        inside = (w0 >= -1e-9) & (w1 >= -1e-9) & (w2 >= -1e-9)
        if not inside.any():
            continue
        z = w0 * depth[tri[0]] + w1 * depth[tri[1]] + w2 * depth[tri[2]]
        sub_z = zbuf[y0 : y1 + 1, x0 : x1 + 1]
        win = inside & (z < sub_z)
        sub_z[win] = z[win]
        out[y0 : y1 + 1, x0 : x1 + 1][win] = tri_labels[t]
    return out
