"""AOV passes: the one definition of every channel a tile and a frame can carry.

``[output] passes = ["ao", "albedo", "depth", "normal", "position", "instance"]`` (any
subset; none by default) adds these channels to the EXR beside the beauty RGBA
(user documentation: docs/jobs.md, "AOV passes"; the supersampling rules:
docs/camera.md):

========== ================================ ======= ============================================
pass       EXR channels                     rule    a subpixel whose primary ray misses
========== ================================ ======= ============================================
ao         ``ao``                           box     0
albedo     ``albedo.R albedo.G albedo.B``   box     0
depth      ``Z``                            centre  +inf
normal     ``N.X N.Y N.Z``                  centre  0
position   ``P.X P.Y P.Z``                  centre  0
instance   ``instance``                     centre  -1
========== ================================ ======= ============================================

* ``ao``: the AO estimate of the subpixel's hit (the beauty divided by albedo).
* ``albedo``: the albedo the beauty multiplies (material Kd, or the one grey).
* ``Z``: the hit's distance along the camera's forward axis (camera-space depth,
  ``dot(p - camera, f)``), not the distance along the ray: what compositors take as Z.
* ``N``: the world-space unit geometric normal, turned to face the camera (the normal
  the AO is computed around).
* ``P``: the world-space hit point.
* ``instance``: the index of the instance hit, in the order the job spec lists them
  (the static ``[scene].mesh`` first when there is one, then the ``[[object]]``s);
  0 for a single-level scene (its one mesh). A float, exact up to 2^24.

Rules under supersampling k: *box* channels are the mean of the pixel's k×k subpixels,
like the beauty, so they are premultiplied by coverage as RGB is (a half-covered
pixel's albedo is half the surface's; divide by A for the surface's own value). *Centre*
channels are one subpixel's value, unfiltered, as compositors expect of depth, normals,
positions and ids (a mean of two depths is a depth of nothing): the subpixel at
``(k // 2, k // 2)`` of the pixel's block, the centre one for odd k; for even k the
pixel's centre is the corner of four subpixels and this is the one right of and below
it.

A tile's channels are, in this order: ``R G B A``; ``error`` with an error target
(:mod:`rayfarm.kernels.adaptive`, never written to a file); then each requested pass's
channels in the table's order, whatever order the job lists them in. The kernels get
the passes as compile-time switches (:mod:`rayfarm.kernels.features`): only requested
passes are computed, read back, sent and written.

A neutral module: the job spec, the kernels, workers, the scheduler and ``render-still``
all read it; it imports none of them.
"""

import math
from dataclasses import dataclass

import numpy as np

BOX = "box"
CENTRE = "centre"


@dataclass(frozen=True)
class Pass:
    """One AOV pass: its EXR channels, how supersampling reduces it, its value on a miss."""

    name: str
    channels: tuple
    rule: str
    miss: float


PASSES = {p.name: p for p in (
    Pass("ao", ("ao",), BOX, 0.0),
    Pass("albedo", ("albedo.R", "albedo.G", "albedo.B"), BOX, 0.0),
    Pass("depth", ("Z",), CENTRE, math.inf),
    Pass("normal", ("N.X", "N.Y", "N.Z"), CENTRE, 0.0),
    Pass("position", ("P.X", "P.Y", "P.Z"), CENTRE, 0.0),
    Pass("instance", ("instance",), CENTRE, -1.0),
)}
PASS_NAMES = tuple(PASSES)  # the canonical order: channel order in tiles and files

BEAUTY = ("R", "G", "B", "A")
ERROR = "error"  # the per-pixel error estimate of an error-target render (tiles only)
# +inf is a value of these channels (depth of a miss); NaN and -inf are never values.
INF_ALLOWED = frozenset({"Z"})
MAX_CHANNELS = len(BEAUTY) + 1 + sum(len(p.channels) for p in PASSES.values())


def unknown(names) -> list:
    """The names in ``names`` that are not passes, in their order."""
    return [n for n in names if n not in PASSES]


def canonical(names) -> tuple:
    """The passes ``names`` in canonical order, each once; ValueError naming an unknown one."""
    bad = unknown(names)
    if bad:
        raise ValueError(f"unknown pass {bad[0]!r}; the passes are {', '.join(PASS_NAMES)}")
    chosen = set(names)
    return tuple(n for n in PASS_NAMES if n in chosen)


def pass_channels(passes) -> tuple:
    """The EXR channel names of ``passes`` (canonical order)."""
    return tuple(c for name in canonical(passes) for c in PASSES[name].channels)


def channel_names(passes=(), target_error=0.0) -> tuple:
    """A tile's channels: RGBA, ``error`` with an error target, then the passes' channels."""
    error = (ERROR,) if float(target_error or 0) > 0 else ()
    return BEAUTY + error + pass_channels(passes)


def file_channels(passes=()) -> tuple:
    """A frame's EXR channels: RGBA, then the passes' channels (the error stays out)."""
    return BEAUTY + pass_channels(passes)


def file_pixels(pixels, names) -> np.ndarray:
    """The channels of (H, W, len(names)) ``pixels`` that a file holds, in
    :func:`file_channels` order: all but the error estimate."""
    keep = [i for i, n in enumerate(names) if n != ERROR]
    return pixels if len(keep) == len(names) else pixels[..., keep]


def aov_offsets(passes) -> dict:
    """pass name -> its first float within a subpixel's AOV block (the kernels' layout:
    the passes' channels after the beauty, in canonical order)."""
    offsets, at = {}, 0
    for name in canonical(passes):
        offsets[name] = at
        at += len(PASSES[name].channels)
    return offsets


def aov_floats(passes) -> int:
    """Floats per subpixel in the kernels' AOV buffer: every requested pass's channels."""
    return len(pass_channels(passes))


def rule(channel: str) -> str:
    """How supersampling reduces ``channel``: BOX (the beauty, the error, ao, albedo) or CENTRE."""
    for p in PASSES.values():
        if channel in p.channels:
            return p.rule
    return BOX


def centre_subpixel(k: int) -> int:
    """The row and column, within a pixel's k×k block, of the subpixel CENTRE channels take."""
    return int(k) // 2


def downsample(image, k: int, names, box=None) -> np.ndarray:
    """float32 (H, W, C) from a supersampled (H·k, W·k, C) tile or frame whose channels are
    ``names``: BOX channels through ``box`` (default :func:`rayfarm.downsample.box_downsample`),
    CENTRE channels from each pixel's :func:`centre_subpixel`."""
    if box is None:
        from rayfarm.downsample import box_downsample as box
    a = np.asarray(image)
    names = tuple(names)
    if a.ndim != 3 or a.shape[2] != len(names):
        raise ValueError(f"image of shape {a.shape} does not have the {len(names)} channels {' '.join(names)}")
    centre = [i for i, n in enumerate(names) if rule(n) == CENTRE]
    if not centre:
        return box(a, k)
    boxed = [i for i, n in enumerate(names) if rule(n) == BOX]
    filtered = box(a[..., boxed], k)
    out = np.empty((*filtered.shape[:2], len(names)), dtype=np.float32)
    out[..., boxed] = filtered
    c = centre_subpixel(k)
    out[..., centre] = a[c::k, c::k][: out.shape[0], : out.shape[1]][..., centre]
    return out


def bad_values(pixels: np.ndarray, names=None) -> np.ndarray:
    """bool (h, w): pixels holding a value no channel may hold (NaN anywhere, ±inf outside
    :data:`INF_ALLOWED`, -inf anywhere)."""
    ok = np.isfinite(pixels)
    for i, name in enumerate(names or ()):
        if name in INF_ALLOWED:
            ok[..., i] |= pixels[..., i] == np.inf
    return ~ok.all(axis=-1)
