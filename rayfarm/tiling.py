"""Splitting a frame into tiles: the rectangles workers render one at a time.

Tiles are squares of ``tile`` output pixels, row-major from the top-left, with the
last row and column cut to the frame. Tile edges fall on output pixels, so each
k x k block of subpixels lies inside one tile and a tile can be box-downsampled on
its own with the same result as the whole frame.

A neutral module: the scheduler splits jobs with it and the render pipeline
(``render-still``) splits stills with it, so there is one tiling.
"""

from rayfarm.kernels.settings import Tile


def split_tiles(width: int, height: int, tile: int) -> list:
    """The tiles covering a ``width`` x ``height`` frame, row-major; ``tile`` >= full frame gives one."""
    if width <= 0 or height <= 0 or tile <= 0:
        raise ValueError(f"split_tiles needs positive sizes, got {width}x{height} tile {tile}")
    tiles = []
    for y0 in range(0, height, tile):
        for x0 in range(0, width, tile):
            tiles.append(Tile(x0, y0, min(tile, width - x0), min(tile, height - y0)))
    return tiles


def tile_count(width: int, height: int, tile: int) -> int:
    """How many tiles :func:`split_tiles` gives, without building them."""
    return -(-width // tile) * -(-height // tile)
