"""Procedural, feature-rich textures for the world's cubes and floor.

ORB needs corners, and matching across views needs each surface to look unlike every other. A
texture here is multi-octave value noise mapped through a random palette of a few colours and
quantised, which gives blobs with sharp, irregular edges: many corners, no repetition. Every cube
gets its own texture, drawn from the world seed, so that no two faces of the world look alike.
"""

from __future__ import annotations

import cv2
import numpy as np


def noise_texture(rng: np.random.Generator, size: int, levels: int = 5, octaves: int = 4,
                  tileable: bool = False) -> np.ndarray:
    """A (size, size, 3) uint8 image of quantised multi-octave value noise in random colours.

    ``tileable`` makes opposite edges meet seamlessly (for the floor, whose texture repeats): each
    octave is interpolated from a 3x3 tiling of its coarse grid and the centre tile is kept.
    """
    field = np.zeros((size, size), dtype=np.float32)
    amplitude = 1.0
    for octave in range(octaves):
        cells = 4 * 2**octave
        coarse = rng.random((cells, cells), dtype=np.float32)
        if tileable:
            big = cv2.resize(np.tile(coarse, (3, 3)), (3 * size, 3 * size), interpolation=cv2.INTER_CUBIC)
            layer = big[size:2 * size, size:2 * size]
        else:
            layer = cv2.resize(coarse, (size, size), interpolation=cv2.INTER_CUBIC)
        field += amplitude * layer
        amplitude *= 0.55
    lo, hi = np.percentile(field, [1, 99])
    index = np.clip((field - lo) / max(hi - lo, 1e-6) * levels, 0, levels - 1).astype(np.int64)
    palette = rng.integers(20, 236, size=(levels, 3)).astype(np.uint8)
    return palette[index]


def cube_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """Six distinct faces stacked vertically, (6 size, size, 3): MuJoCo's cube texture layout."""
    return np.concatenate([noise_texture(rng, size, octaves=5) for _ in range(6)], axis=0)
