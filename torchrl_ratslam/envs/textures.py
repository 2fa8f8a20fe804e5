"""Seeded procedural wall textures that make places distinguishable.

Every exposed wall face of a grid maze gets its own coarse random grey-block pattern; a few faces carry a
bold landmark pattern (stripes, checkers). Tall room walls get per-metre block patterns plus large
landmark posters (bright / dark rectangles and bars) that stay visible above the low maze walls.

Example::

    >>> rng = np.random.default_rng(0)
    >>> face_textures(5, rng).shape     # (n_faces, TU, TV)
    (5, 8, 8)
"""

from __future__ import annotations

import numpy as np

__all__ = ["face_textures", "strip_texture"]


def _blocks(rng: np.random.Generator, n: int, bu: int, bv: int, lo: int, hi: int) -> np.ndarray:
    return rng.integers(lo, hi, size=(n, bu, bv)).astype(np.float64)


def face_textures(
    n_faces: int, rng: np.random.Generator, tu: int = 8, tv: int = 8, landmark_fraction: float = 0.12
) -> np.ndarray:
    """(n_faces, tu, tv) uint8 textures for wall faces: 4 x 4 random grey blocks, some landmark patterns."""
    coarse = _blocks(rng, n_faces, 4, 4, 20, 236)
    tex = np.repeat(np.repeat(coarse, tu // 4, axis=1), tv // 4, axis=2)
    n_land = int(round(landmark_fraction * n_faces))
    if n_land:
        which = rng.choice(n_faces, size=n_land, replace=False)
        u = np.arange(tu)[:, None]
        v = np.arange(tv)[None, :]
        patterns = np.stack(
            [
                ((v // 2) % 2) * 1.0 + 0 * u,  # horizontal bars
                ((u // 2) % 2) * 1.0 + 0 * v,  # vertical bars
                (((u // 2) + (v // 2)) % 2) * 1.0,  # checker
                ((u + v) // 3 % 2) * 1.0,  # diagonal
            ]
        )
        kinds = rng.integers(0, len(patterns), size=n_land)
        polarity = rng.integers(0, 2, size=n_land).astype(bool)
        pat = patterns[kinds]
        pat[polarity] = 1.0 - pat[polarity]
        tex[which] = 15.0 + 225.0 * pat
    return np.clip(tex, 0, 255).astype(np.uint8)


def strip_texture(
    length_m: float, rng: np.random.Generator, cols_per_m: int = 4, tv: int = 12, n_posters: int = 2
) -> np.ndarray:
    """(n_cols, tv) uint8 texture for one tall wall of ``length_m`` metres (n_cols = ceil(length*cols_per_m)).

    Grey blocks of 1 m x 1/4 height plus ``n_posters`` large landmark posters (bright or dark rectangles).
    """
    n_cols = max(1, int(np.ceil(length_m * cols_per_m)))
    n_bu = max(1, int(np.ceil(n_cols / cols_per_m)))
    coarse = rng.integers(60, 200, size=(n_bu, 4)).astype(np.float64)
    tex = np.repeat(np.repeat(coarse, cols_per_m, axis=0)[:n_cols], int(np.ceil(tv / 4)), axis=1)[:, :tv]
    for _ in range(n_posters):
        w = max(1, int(rng.integers(cols_per_m // 2 + 1, 2 * cols_per_m + 1)))
        w = min(w, n_cols)
        u0 = int(rng.integers(0, n_cols - w + 1))
        v0 = int(rng.integers(tv // 6, tv // 2))
        v1 = min(tv, v0 + int(rng.integers(tv // 4, tv // 2 + 1)))
        tex[u0 : u0 + w, v0:v1] = 250.0 if rng.random() < 0.5 else 5.0
    return np.clip(tex, 0, 255).astype(np.uint8)
