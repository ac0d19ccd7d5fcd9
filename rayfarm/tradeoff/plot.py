"""Trade-off pictures as PNGs: log-log error against time, and error maps.

Drawn with numpy on a white uint8 canvas, labelled with a built-in 3×5 bitmap font (no
plotting library), written by OpenImageIO as given (no sRGB curve on the plots).

* :func:`plot_tradeoff`: one or more log-log panels of an error column against a time
  column, one colour per sampler (:data:`COLOURS`), k=1 solid and higher k dashed,
  with chosen points ringed (the Pareto front, the recommendation);
* :func:`error_sheet`: a reference beside |image - reference| × gain for some images.
"""

import numpy as np

from rayfarm.errors import OutputError

COLOURS = {  # sampler → RGB in the plots (and named in the markdown)
    "ring": (220, 40, 40),
    "ring-jittered": (240, 150, 20),
    "cosine": (40, 90, 230),
    "uniform": (30, 160, 60),
    "fibonacci": (150, 50, 190),
}
OTHER_COLOUR = (110, 110, 110)  # a sampler without a colour of its own
PANEL_WIDTH, PANEL_STEP = 430, 550  # a panel's plot area, and from one panel to the next
ERROR_FLOOR = 1e-6  # smallest error drawn on the log axis (an exact 0 has no logarithm)

# 3×5 bitmap glyphs (upper case: legible at this size), rows top to bottom joined by "|".
GLYPHS = {
    "0": "###|# #|# #|# #|###", "1": " # |## | # | # |###", "2": "###|  #|###|#  |###",
    "3": "###|  #| ##|  #|###", "4": "# #|# #|###|  #|  #", "5": "###|#  |###|  #|###",
    "6": "###|#  |###|# #|###", "7": "###|  #|  #|  #|  #", "8": "###|# #|###|# #|###",
    "9": "###|# #|###|  #|###", ".": "   |   |   |   | # ", "-": "   |   |###|   |   ",
    "=": "   |###|   |###|   ", "/": "  #|  #| # |#  |#  ", " ": "   |   |   |   |   ",
    "A": " # |# #|###|# #|# #", "B": "## |# #|## |# #|## ", "C": " ##|#  |#  |#  | ##",
    "D": "## |# #|# #|# #|## ", "E": "###|#  |## |#  |###", "F": "###|#  |## |#  |#  ",
    "G": " ##|#  |# #|# #| ##", "H": "# #|# #|###|# #|# #", "I": "###| # | # | # |###",
    "J": "  #|  #|  #|# #| # ", "K": "# #|# #|## |# #|# #", "L": "#  |#  |#  |#  |###",
    "M": "# #|###|###|# #|# #", "N": "## |# #|# #|# #|# #", "O": " # |# #|# #|# #| # ",
    "P": "## |# #|## |#  |#  ", "Q": " # |# #|# #|###| ##", "R": "## |# #|## |# #|# #",
    "S": " ##|#  | # |  #|## ", "T": "###| # | # | # | # ", "U": "# #|# #|# #|# #|###",
    "V": "# #|# #|# #|# #| # ", "W": "# #|# #|###|###|# #", "X": "# #|# #| # |# #|# #",
    "Y": "# #|# #| # | # | # ", "Z": "###|  #| # |#  |###",
}


# ------------------------------------------------------------------- primitives


def _glyph(ch):
    """A 5×3 bool array for one character (unknown ones blank)."""
    rows = GLYPHS.get(ch, GLYPHS[" "]).split("|")
    return np.array([[c == "#" for c in row.ljust(3)[:3]] for row in rows])


def draw_text(canvas, x, y, text, colour=(0, 0, 0), scale=2):
    """Stamp ``text`` with its top-left corner at (x, y), clipped to the canvas."""
    for i, ch in enumerate(text.upper()):
        ink = np.kron(_glyph(ch), np.ones((scale, scale), dtype=bool))
        ys, xs = np.nonzero(ink)
        ys, xs = ys + y, xs + x + i * 4 * scale
        keep = (ys >= 0) & (ys < canvas.shape[0]) & (xs >= 0) & (xs < canvas.shape[1])
        canvas[ys[keep], xs[keep]] = colour


def text_width(text, scale=2):
    """Pixels ``draw_text`` covers horizontally."""
    return len(text) * 4 * scale - scale


def draw_polyline(canvas, xs, ys, colour, width=2, dash=0):
    """Line through points (pixel coordinates); ``dash`` > 0: on/off runs of that length."""
    travelled = 0.0
    for (x0, y0), (x1, y1) in zip(zip(xs[:-1], ys[:-1]), zip(xs[1:], ys[1:])):
        length = float(np.hypot(x1 - x0, y1 - y0))
        t = np.linspace(0.0, 1.0, max(2, int(length * 2)))
        px, py = x0 + t * (x1 - x0), y0 + t * (y1 - y0)
        along = travelled + t * length
        travelled += length
        if dash:
            keep = (along // dash) % 2 == 0
            px, py = px[keep], py[keep]
        draw_dots(canvas, px, py, colour, width)


def draw_dots(canvas, xs, ys, colour, size):
    """Filled squares of edge ``size`` centred on each point."""
    for dy in range(-(size // 2), size - size // 2):
        for dx in range(-(size // 2), size - size // 2):
            yy = np.round(np.asarray(ys)).astype(int) + dy
            xx = np.round(np.asarray(xs)).astype(int) + dx
            keep = (yy >= 0) & (yy < canvas.shape[0]) & (xx >= 0) & (xx < canvas.shape[1])
            canvas[yy[keep], xx[keep]] = colour


def draw_rings(canvas, xs, ys, colour, size):
    """Hollow squares of edge ``size`` around each point (2 px thick)."""
    inner = canvas.copy()
    draw_dots(canvas, xs, ys, colour, size)
    # put back what was inside, so only the outline stays
    for dy in range(-(size // 2) + 2, size - size // 2 - 2):
        for dx in range(-(size // 2) + 2, size - size // 2 - 2):
            yy = np.round(np.asarray(ys)).astype(int) + dy
            xx = np.round(np.asarray(xs)).astype(int) + dx
            keep = (yy >= 0) & (yy < canvas.shape[0]) & (xx >= 0) & (xx < canvas.shape[1])
            canvas[yy[keep], xx[keep]] = inner[yy[keep], xx[keep]]


def colour_of(sampler: str) -> tuple:
    """The sampler's plot colour."""
    return COLOURS.get(sampler, OTHER_COLOUR)


def _decade_label(e):
    """10**e as a short decimal string (0.001 .. 1000)."""
    return f"{10.0**e:.{max(0, -e)}f}"


def _decades(values):
    """(lowest, highest) power of ten around positive ``values``, at least one decade apart."""
    lo = np.floor(np.log10(values.min()))
    hi = max(np.ceil(np.log10(values.max())), lo + 1)
    return lo, hi


# ----------------------------------------------------------------------- panels


def plot_panel(canvas, box, rows, x_key, y_key, title, xlabel="seconds", floor=None, rings=()):
    """Log-log ``y_key`` against ``x_key`` in ``box`` = (x0, y0, x1, y1), one line per
    sampler and k; ``floor`` draws a grey dashed level (the reference's own noise);
    ``rings`` = [(row indices, RGB, size)] rings those points."""
    x0, y0, x1, y1 = box
    lx = _decades(np.array([r[x_key] for r in rows], dtype=float))
    ys_all = [r[y_key] for r in rows] + ([floor] if floor else [])  # the floor stays in view
    ly = _decades(np.maximum(np.array(ys_all, dtype=float), ERROR_FLOOR))
    to_x = lambda v: x0 + (np.log10(v) - lx[0]) / (lx[1] - lx[0]) * (x1 - x0)  # noqa: E731
    to_y = lambda e: y1 - (np.log10(np.maximum(e, ERROR_FLOOR)) - ly[0]) / (ly[1] - ly[0]) * (y1 - y0)  # noqa: E731
    _axes(canvas, box, lx, ly, to_x, to_y)
    if floor:  # errors near the reference's own standard error are not resolved
        y = int(round(float(to_y(floor))))
        draw_polyline(canvas, [x0, x1], [y, y], (120, 120, 120), width=1, dash=4)
    draw_text(canvas, x0, y0 - 22, title)
    draw_text(canvas, (x0 + x1) // 2 - text_width(xlabel) // 2, y1 + 30, xlabel)
    for sampler in dict.fromkeys(r["sampler"] for r in rows):
        for k in sorted({r["supersampling"] for r in rows}):
            line = sorted((r for r in rows if r["sampler"] == sampler and r["supersampling"] == k),
                          key=lambda r: r["samples"])
            if line:
                xs = to_x(np.array([r[x_key] for r in line], dtype=float))
                ys = to_y(np.array([r[y_key] for r in line], dtype=float))
                draw_polyline(canvas, xs, ys, colour_of(sampler), width=2, dash=0 if k == 1 else 6)
                draw_dots(canvas, xs, ys, colour_of(sampler), 5)
    for indices, colour, size in rings:
        pts = [rows[i] for i in indices]
        if pts:
            draw_rings(canvas, to_x(np.array([r[x_key] for r in pts], dtype=float)),
                       to_y(np.array([r[y_key] for r in pts], dtype=float)), colour, size)


def _axes(canvas, box, lx, ly, to_x, to_y):
    """Decade grid lines, ticks and labels, and the two axis lines."""
    x0, y0, x1, y1 = box
    grid, ink = (225, 225, 225), (0, 0, 0)
    for e in range(int(lx[0]), int(lx[1]) + 1):
        x = int(round(float(to_x(10.0**e))))
        canvas[y0:y1, x] = grid
        canvas[y1:y1 + 6, x] = ink
        label = _decade_label(e)
        draw_text(canvas, x - text_width(label) // 2, y1 + 10, label)
    for e in range(int(ly[0]), int(ly[1]) + 1):
        y = int(round(float(to_y(10.0**e))))
        canvas[y, x0:x1] = grid
        canvas[y, x0 - 6:x0] = ink
        label = _decade_label(e)
        draw_text(canvas, x0 - 10 - text_width(label), y - 5, label)
    canvas[y1, x0:x1 + 1] = ink
    canvas[y0:y1 + 1, x0] = ink


def plot_tradeoff(rows, panels, title, path, rings=(), notes=()):
    """A PNG of side-by-side panels, each a dict of :func:`plot_panel` keywords
    (x_key, y_key, title, xlabel, floor), under ``title``, with a sampler legend and
    ``notes`` lines beneath."""
    n = len(panels)
    canvas = np.full((560 + 20 * len(notes), 80 + PANEL_STEP * n, 3), 255, dtype=np.uint8)
    for i, panel in enumerate(panels):
        x0 = 90 + i * PANEL_STEP
        plot_panel(canvas, (x0, 60, x0 + PANEL_WIDTH, 440), rows, rings=rings, **panel)
    x = 90
    for sampler in dict.fromkeys(r["sampler"] for r in rows):
        canvas[505:517, x:x + 24] = colour_of(sampler)
        draw_text(canvas, x + 30, 506, sampler)
        x += 40 + text_width(sampler)
    for i, note in enumerate(("k=1 solid  k=2 and up dashed", *notes)):
        draw_text(canvas, 90, 530 + 20 * i, note, (80, 80, 80))
    draw_text(canvas, 90, 8, title)
    write_png(canvas, path)


# ------------------------------------------------------------------- error maps


def error_sheet(reference, images, gain: float, path, reference_title="reference"):
    """The AO ``reference`` (H, W), then |image - reference| × ``gain`` for each
    (title, (H, W) image) in ``images``, side by side and labelled: white is an error
    of 1/gain or more."""
    h, w = reference.shape
    panels = [(reference_title, np.clip(reference, 0, 1))]
    panels += [(title, np.clip(np.abs(image - reference) * gain, 0, 1)) for title, image in images]
    pad, label = 6, 24
    sheet = np.full((h + label + pad, len(panels) * (w + pad) + pad, 3), 255, dtype=np.uint8)
    for i, (title, img) in enumerate(panels):
        x = pad + i * (w + pad)
        sheet[label:label + h, x:x + w] = (img * 255 + 0.5).astype(np.uint8)[..., None]
        draw_text(sheet[:, x:x + w], 0, 5, title, scale=2 if w >= 300 else 1)  # a view: clipped to the panel
    write_png(sheet, path)


def write_png(pixels, path):
    """Write uint8 (H, W, 3) as a PNG with OpenImageIO (values as given: no sRGB curve)."""
    import OpenImageIO as oiio

    out = oiio.ImageOutput.create(str(path))
    spec = oiio.ImageSpec(pixels.shape[1], pixels.shape[0], pixels.shape[2], oiio.UINT8)
    if out is None or not out.open(str(path), spec) or not out.write_image(np.ascontiguousarray(pixels)):
        raise OutputError(f"cannot write {path}: {oiio.geterror()}")
    out.close()
