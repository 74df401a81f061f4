"""The reacher's rasteriser: a fixed world->pixel mapping and a point-stamp line drawer.

Its own module because drawing is a seam of its own beside the MDP (:mod:`dpnlab_tasks.reacher`):
the env builds one for its observation size and a larger one for ``render()``. numpy only.

It samples points along the chain at sub-pixel spacing (precomputed per-link sample positions,
one vectorised interpolation per step) and stamps a small disc-shaped kernel of pixel offsets at
every sample with one fancy-indexing assignment, so the cost per step is a few tens of
microseconds even at n_dof = 50.
"""

from __future__ import annotations

import math

import numpy as np


class Raster:
    """Fixed world->pixel mapping and a point-stamp line rasteriser for one image size."""

    def __init__(self, size: int, n_links: int, line_width: float, spacing: float = 0.5):
        self.size = size
        radius = line_width / 2.0
        # kernel: integer offsets within a disc of the line's half width (always the centre)
        r = int(math.ceil(radius))
        dy, dx = np.mgrid[-r : r + 1, -r : r + 1]
        keep = dy**2 + dx**2 <= max(radius, 0.5) ** 2 + 1e-9
        self.k_off = (dy[keep] * size + dx[keep]).astype(np.intp)  # flat offsets
        # mapping: centre = base; radius 1 -> `scale` pixels, margin keeps the kernel inside
        self.margin = r + 1.5
        self.centre = (size - 1) / 2.0
        self.scale = size / 2.0 - self.margin
        # sample positions along each link (sub-pixel spacing), precomputed
        link_px = self.scale / n_links
        per_link = max(2, int(math.ceil(link_px / spacing)))
        t = np.arange(per_link) / per_link
        self.link_idx = np.repeat(np.arange(n_links), per_link)
        self.t = np.tile(t, n_links)[:, None]
        self.lo, self.hi = r, size - 1 - r

    def to_pixel(self, xy: np.ndarray) -> np.ndarray:
        """World (..., 2) -> pixel (..., 2) as (col, row) floats; y points up."""
        xy = np.asarray(xy, dtype=np.float64)
        out = np.empty_like(xy)
        out[..., 0] = self.centre + xy[..., 0] * self.scale
        out[..., 1] = self.centre - xy[..., 1] * self.scale
        return out

    def pixel_index(self, xy) -> tuple[int, int]:
        """World point -> (row, col) integer pixel."""
        c, r = self.to_pixel(np.asarray(xy, dtype=np.float64))
        return int(round(r)), int(round(c))

    def chain_indices(self, joints: np.ndarray) -> np.ndarray:
        """Flat pixel indices covered by the chain of joint positions (n+1, 2)."""
        p = self.to_pixel(joints)
        start = p[:-1][self.link_idx]
        seg = (p[1:] - p[:-1])[self.link_idx]
        pts = np.concatenate([start + self.t * seg, p[-1:]], axis=0)
        pix = np.rint(pts).astype(np.intp)
        np.clip(pix, self.lo, self.hi, out=pix)
        flat = pix[:, 1] * self.size + pix[:, 0]
        return (flat[:, None] + self.k_off[None, :]).ravel()

    def cross_indices(self, xy, arm: int) -> np.ndarray:
        """Flat pixel indices of a small '+' mark of half length ``arm`` pixels at ``xy``."""
        r, c = self.pixel_index(xy)
        offs = np.arange(-arm, arm + 1)
        rows = np.concatenate([np.full_like(offs, r), r + offs])
        cols = np.concatenate([c + offs, np.full_like(offs, c)])
        rows = np.clip(rows, 0, self.size - 1)
        cols = np.clip(cols, 0, self.size - 1)
        return rows * self.size + cols
