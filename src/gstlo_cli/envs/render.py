"""Pixel art for the grid worlds: colours, a small bitmap font, cell images, maps for people.

Everything here runs once per map (building the tables that the batched core indexes) or on
request of a person (``render_map``, ``map_text``); nothing here runs per step.

Colour decisions (paper Appendix B is silent on colours):

- floor black, walls grey; the letters' colours are drawn per map from a fixed palette of 26
  saturated colours by the layout seed, so the colour of a letter says nothing across maps;
- keys are light green / light yellow, closed locks the full colour, opened locks (the agent holds
  the key) a dark shade, so the observation shows which keys the agent carries;
- the agent is drawn by brightening its cell halfway to white (``brighten``), in both modes, so
  the cell under the agent stays visible (standing on ``a`` looks different from standing on ``b``).

All base colours use even channel values, which makes ``brighten`` one-to-one: every cell type
and every "agent on that cell" colour differ (tested).
"""

from __future__ import annotations

import colorsys

import numpy as np

# Cell kinds of a grid map (see grid_core.GridMap.kind).
FLOOR, WALL, LETTER, KEY, LOCK = 0, 1, 2, 3, 4

FLOOR_RGB = np.array([0, 0, 0], dtype=np.uint8)
WALL_RGB = np.array([100, 100, 100], dtype=np.uint8)
KEY_NAMES = ("green", "yellow")
KEY_RGB = np.array([[80, 254, 80], [254, 254, 80]], dtype=np.uint8)
LOCK_RGB = np.array([[0, 160, 0], [160, 160, 0]], dtype=np.uint8)
OPEN_LOCK_RGB = np.array([[0, 60, 0], [60, 60, 0]], dtype=np.uint8)


def _letter_palette() -> np.ndarray:
    """26 saturated colours (13 hues x 2 brightnesses), channels rounded to even values.

    Hues are offset by half a step so that none is pure green or yellow (the key colours).
    """
    colours = []
    for value in (1.0, 0.7):
        for i in range(13):
            r, g, b = colorsys.hsv_to_rgb((i + 0.5) / 13, 1.0, value)
            colours.append([round(255 * x / 2) * 2 for x in (r, g, b)])
    palette = np.clip(np.array(colours), 0, 254).astype(np.uint8)
    assert len({tuple(c) for c in palette}) == 26
    return palette


LETTER_PALETTE = _letter_palette()


def brighten(image: np.ndarray) -> np.ndarray:
    """The agent's overlay: each channel halfway to white (one-to-one on even channel values)."""
    return (127 + image // 2).astype(np.uint8)


# A 5 x 7 bitmap font (upper-case shapes for the lower-case symbols a..z) and two item glyphs.
_FONT_ROWS = {
    "a": ".###. #...# #...# ##### #...# #...# #...#",
    "b": "####. #...# #...# ####. #...# #...# ####.",
    "c": ".###. #...# #.... #.... #.... #...# .###.",
    "d": "####. #...# #...# #...# #...# #...# ####.",
    "e": "##### #.... #.... ####. #.... #.... #####",
    "f": "##### #.... #.... ####. #.... #.... #....",
    "g": ".###. #...# #.... #.### #...# #...# .####",
    "h": "#...# #...# #...# ##### #...# #...# #...#",
    "i": ".###. ..#.. ..#.. ..#.. ..#.. ..#.. .###.",
    "j": "..### ...#. ...#. ...#. ...#. #..#. .##..",
    "k": "#...# #..#. #.#.. ##... #.#.. #..#. #...#",
    "l": "#.... #.... #.... #.... #.... #.... #####",
    "m": "#...# ##.## #.#.# #.#.# #...# #...# #...#",
    "n": "#...# #...# ##..# #.#.# #..## #...# #...#",
    "o": ".###. #...# #...# #...# #...# #...# .###.",
    "p": "####. #...# #...# ####. #.... #.... #....",
    "q": ".###. #...# #...# #...# #.#.# #..#. .##.#",
    "r": "####. #...# #...# ####. #.#.. #..#. #...#",
    "s": ".#### #.... #.... .###. ....# ....# ####.",
    "t": "##### ..#.. ..#.. ..#.. ..#.. ..#.. ..#..",
    "u": "#...# #...# #...# #...# #...# #...# .###.",
    "v": "#...# #...# #...# #...# #...# .#.#. ..#..",
    "w": "#...# #...# #...# #.#.# #.#.# #.#.# .#.#.",
    "x": "#...# #...# .#.#. ..#.. .#.#. #...# #...#",
    "y": "#...# #...# .#.#. ..#.. ..#.. ..#.. ..#..",
    "z": "##### ....# ...#. ..#.. .#... #.... #####",
    "key": ".###. .#.#. .###. ..#.. ..##. ..#.. ..##.",
    "keyhole": "..... .###. .###. ..#.. .###. .###. .....",
}


def _bitmap(rows: str) -> np.ndarray:
    return np.array([[ch == "#" for ch in row] for row in rows.split()], dtype=bool)


GLYPHS: dict[str, np.ndarray] = {name: _bitmap(rows) for name, rows in _FONT_ROWS.items()}
LETTERS = "abcdefghijklmnopqrstuvwxyz"


def glyph_mask(name: str, cell_px: int) -> np.ndarray:
    """The glyph ``name`` as a ``cell_px x cell_px`` boolean mask.

    Decision: the 5 x 7 glyph is scaled by ``cell_px // 8`` and centred, so it stays exact; cells
    smaller than 8 pixels cannot hold a legible glyph and are filled whole (as in ``grid``).
    """
    if cell_px < 8:
        return np.ones((cell_px, cell_px), dtype=bool)
    scale = cell_px // 8
    glyph = np.kron(GLYPHS[name], np.ones((scale, scale), dtype=bool))
    mask = np.zeros((cell_px, cell_px), dtype=bool)
    top = (cell_px - glyph.shape[0]) // 2
    left = (cell_px - glyph.shape[1]) // 2
    mask[top : top + glyph.shape[0], left : left + glyph.shape[1]] = glyph
    return mask


def cell_colours(kind: np.ndarray, item: np.ndarray, letter_rgb: np.ndarray, keys: np.ndarray):
    """One RGB colour per cell (``grid`` mode) for a key state ``keys`` (bool per key held)."""
    out = np.empty((*kind.shape, 3), dtype=np.uint8)
    out[kind == FLOOR] = FLOOR_RGB
    out[kind == WALL] = WALL_RGB
    is_letter = kind == LETTER
    out[is_letter] = letter_rgb[item[is_letter]]
    for k in range(len(keys)):
        out[(kind == KEY) & (item == k)] = FLOOR_RGB if keys[k] else KEY_RGB[k]
        out[(kind == LOCK) & (item == k)] = OPEN_LOCK_RGB[k] if keys[k] else LOCK_RGB[k]
    return out


def cell_images(
    kind: np.ndarray,
    item: np.ndarray,
    symbols: tuple[str, ...],
    letter_rgb: np.ndarray,
    keys: np.ndarray,
    cell_px: int,
) -> np.ndarray:
    """The map for key state ``keys`` at ``cell_px`` pixels per cell (``cell_px = 1``: ``grid``).

    Pixels mode draws letters as glyphs in their colour on the floor, keys as a key glyph,
    closed locks as a filled block with a keyhole, open locks as a dark filled block.
    """
    colours = cell_colours(kind, item, letter_rgb, keys)
    n_rows, n_cols = kind.shape
    if cell_px == 1:
        return colours
    # Per-cell pattern: True where the cell's own colour is painted, False where floor shows.
    pattern = np.ones((n_rows, n_cols, cell_px, cell_px), dtype=bool)
    for r, c in zip(*np.nonzero(kind == LETTER), strict=True):
        pattern[r, c] = glyph_mask(symbols[item[r, c]], cell_px)
    key_mask = glyph_mask("key", cell_px)
    hole = glyph_mask("keyhole", cell_px) if cell_px >= 8 else np.zeros((cell_px,) * 2, bool)
    for r, c in zip(*np.nonzero(kind == KEY), strict=True):
        pattern[r, c] = key_mask
    image = np.where(pattern[..., None], colours[:, :, None, None, :], FLOOR_RGB)
    for r, c in zip(*np.nonzero(kind == LOCK), strict=True):
        if not keys[item[r, c]]:
            image[r, c][hole] = FLOOR_RGB
    # [rows, cols, px, px, 3] -> [rows * px, cols * px, 3]
    return image.transpose(0, 2, 1, 3, 4).reshape(n_rows * cell_px, n_cols * cell_px, 3)


def people_picture(
    kind: np.ndarray,
    item: np.ndarray,
    symbols: tuple[str, ...],
    letter_rgb: np.ndarray,
    keys: np.ndarray,
    agent: tuple[int, int] | None,
    cell_px: int = 32,
) -> np.ndarray:
    """A picture of the whole map for a person: glyphs, keys, locks, grid lines, the agent ring."""
    image = cell_images(kind, item, symbols, letter_rgb, keys, cell_px).copy()
    image[::cell_px, :] = 40
    image[:, ::cell_px] = 40
    if agent is not None:
        r, c = agent
        yy, xx = np.mgrid[0:cell_px, 0:cell_px] + 0.5
        radius = np.hypot(yy - cell_px / 2, xx - cell_px / 2)
        ring = (radius <= cell_px * 0.47) & (radius >= cell_px * 0.38)
        block = image[r * cell_px : (r + 1) * cell_px, c * cell_px : (c + 1) * cell_px]
        block[ring] = 255
    return image


def text_cells(kind: np.ndarray, item: np.ndarray, symbols: tuple[str, ...], keys: np.ndarray):
    """Two characters per cell: ``##`` wall, `` .`` floor, `` a`` letter, ``gk``/``yk`` green and
    yellow key, ``G|``/``Y|`` closed lock, ``g_``/``y_`` open lock."""
    cells = np.full(kind.shape, " .", dtype=object)
    cells[kind == WALL] = "##"
    for r, c in zip(*np.nonzero(kind == LETTER), strict=True):
        cells[r, c] = " " + symbols[item[r, c]]
    for r, c in zip(*np.nonzero(kind == KEY), strict=True):
        k = item[r, c]
        cells[r, c] = " ." if keys[k] else KEY_NAMES[k][0] + "k"
    for r, c in zip(*np.nonzero(kind == LOCK), strict=True):
        k = item[r, c]
        cells[r, c] = KEY_NAMES[k][0] + "_" if keys[k] else KEY_NAMES[k][0].upper() + "|"
    return cells


TEXT_LEGEND = (
    "legend: ## wall, . floor, a-z letters (symbols), @ agent, gk/yk green/yellow key, "
    "G|/Y| green/yellow lock, g_/y_ opened lock"
)
