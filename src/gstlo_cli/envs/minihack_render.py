"""Glyphs to pixels for the MiniHack env by one array gather (DESIGN.md section 4).

MiniHack's ``GlyphMapper`` concatenates one 16 x 16 tile per map cell in a Python double loop.
Here the tiles MiniHack ships (``minihack/tiles/tiles.pkl``, indexed through ``glyph2tile``) are
stacked once per process into a ``[MAX_GLYPH, 16, 16, 3]`` array, and a crop of NLE's glyph
array is rendered as ``glyph_images[glyphs]`` plus a transpose: the same pixels, no Python loop.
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


@lru_cache(maxsize=1)
def glyph_images() -> np.ndarray:
    """``uint8 [MAX_GLYPH, 16, 16, 3]``: the tile of every NLE glyph, built once."""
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


def render_glyphs(glyphs: np.ndarray) -> np.ndarray:
    """``uint8 [16 h, 16 w, 3]`` image of a ``[h, w]`` glyph array (NLE's glyph ids)."""
    h, w = glyphs.shape
    cells = glyph_images()[glyphs]  # [h, w, 16, 16, 3]
    return cells.transpose(0, 2, 1, 3, 4).reshape(h * TILE, w * TILE, 3)
