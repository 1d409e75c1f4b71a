"""Glyphs to pixels for the MiniHack env by one array gather (DESIGN.md section 4).

MiniHack's ``GlyphMapper`` concatenates one 16 x 16 tile per map cell in a Python double loop.
Here the tiles MiniHack ships (``minihack/tiles/tiles.pkl``, indexed through ``glyph2tile``) are
stacked once per process into a ``[MAX_GLYPH, 16, 16, 3]`` array, and a crop of NLE's glyph
array is rendered as ``glyph_images[glyphs]`` plus a transpose: the same pixels, no Python loop.

``cell_px`` below 16 (a divisor of 16) renders each tile shrunk by area averaging (each output
pixel the mean of a ``16 / cell_px`` square of the tile's pixels, rounded): the observation at a
coarser resolution, as Atari agents see frames downscaled before the Nature CNN. 16 is the
paper's (Appendix B) and the default.
"""

from __future__ import annotations

import os
import pickle
import warnings
from functools import lru_cache

import numpy as np

TILE = 16
"""Pixels per map cell (paper, Appendix B: "each grid of the map is described by 16x16
pixels")."""


CELL_PX_CHOICES = (1, 2, 4, 8, 16)
"""Pixels per map cell the renderer can draw: the divisors of ``TILE``."""


@lru_cache(maxsize=len(CELL_PX_CHOICES))
def glyph_images(cell_px: int = TILE) -> np.ndarray:
    """``uint8 [MAX_GLYPH, cell_px, cell_px, 3]``: the tile of every NLE glyph (shrunk by area
    averaging below 16 pixels), built once per size."""
    if cell_px not in CELL_PX_CHOICES:
        raise ValueError(f"cell_px must be one of {CELL_PX_CHOICES}, got {cell_px!r}")
    if cell_px != TILE:
        full = glyph_images(TILE)
        k = TILE // cell_px
        blocks = full.reshape(len(full), cell_px, k, cell_px, k, 3).astype(np.float32)
        small = np.rint(blocks.mean(axis=(2, 4))).astype(np.uint8)
        small.setflags(write=False)
        return small
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # minihack.tiles imports the deprecated pkg_resources
        import minihack.tiles as mh_tiles
    from nle.nethack import MAX_GLYPH

    with open(os.path.join(os.path.dirname(mh_tiles.__file__), "tiles.pkl"), "rb") as f:
        tiles = pickle.load(f)
    tile_ids = np.asarray(mh_tiles.glyph2tile, dtype=np.int64)[:MAX_GLYPH]
    stacked = np.zeros((max(tiles) + 1, TILE, TILE, 3), dtype=np.uint8)
    for tile_id, image in tiles.items():
        stacked[tile_id] = image
    images = np.ascontiguousarray(stacked[tile_ids])
    images.setflags(write=False)
    return images


def render_glyphs(glyphs: np.ndarray, cell_px: int = TILE) -> np.ndarray:
    """``uint8 [cell_px h, cell_px w, 3]`` image of a ``[h, w]`` glyph array (NLE's glyph ids)."""
    h, w = glyphs.shape
    cells = glyph_images(cell_px)[glyphs]  # [h, w, cell_px, cell_px, 3]
    return cells.transpose(0, 2, 1, 3, 4).reshape(h * cell_px, w * cell_px, 3)
