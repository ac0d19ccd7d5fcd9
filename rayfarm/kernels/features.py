"""KernelFeatures: what one compiled kernel program models, and nothing more.

"Model only what a scene requires": every ``#define`` that picks kernel code comes
from one :class:`KernelFeatures` value, and that value (through the source it
generates) is the program cache key. A job's features follow from its render
settings and its scene:

* ``two_level``: a top-level BVH over instances (objects, or a transformed static
  mesh) or the single-level walk of one mesh;
* ``affine``: instance transforms with rotation or scale, or translations only
  (two-level only: a translation keeps the ray's direction and its precomputation);
* ``radius_finite``: AO rays end at ``ao_radius`` or at infinity;
* ``grey``: one grey albedo or per-triangle material colours;
* ``textures`` / ``vertex_colours``: whether the albedo also samples textures at the
  hit's UV and multiplies by interpolated vertex colours (:mod:`rayfarm.kernels.surface`);
  only scenes that have them, and never with a grey albedo;
* ``pixel_jitter``: primary rays at a random point of each subpixel or at its centre;
* ``sampler``: the AO sampler (its own defines, :mod:`rayfarm.kernels.samplers`);
* ``layout``: the bottom levels' BVH layout, ``seed`` (the flat binary array) or
  ``wide`` (bvh_cache/wide.py); a top level is always in the seed layout;
* ``traversal`` / ``any_traversal``: closest-hit and any-hit traversal of the seed
  layout, B (``ordered``) or A (``skip``);
* ``packets``: primary rays traced 16 at a time, a 4 x 4 block of subpixels per
  work-item (kernels/packets.cl); only on the wide layout, single-level, and only where
  :func:`rayfarm.kernels.render.scene_features` finds a CPU device (16 rays of private
  state per work-item is what a CPU core wants and a GPU does not);
* ``stack_size`` / ``tlas_stack_size``: traversal B's stacks, bucketed to powers of
  two (:func:`stack_bucket`), so a new tree depth does not cost a compile;
* ``passes``: the AOV passes (:mod:`rayfarm.passes`) the render kernels also write,
  canonical order: ``RF_AOV_FLOATS`` floats per subpixel, each pass at its
  ``RF_AOV_<NAME>`` offset (-1 when not requested, so its code is compiled out) with
  ``RF_AOV_<NAME>_MISS`` its value on a miss.
"""

from dataclasses import dataclass, replace

from rayfarm import passes as aov
from rayfarm.bvh_cache.layouts import LAYOUT_NAMES
from rayfarm.errors import JobSpecError

TRAVERSALS = {"ordered": 1, "skip": 0}  # B (near child first) or A (the seed's skip)
LAYOUTS = {name: int(name == "wide") for name in LAYOUT_NAMES}  # RF_WIDE
MIN_STACK = 16
PACKET_RAYS = 16  # RF_PACKET: rays per packet (packets.cl is written for float16 lanes)


def stack_bucket(depth: int) -> int:
    """Traversal B's stack entries for a tree of ``depth``: the power of two >= depth + 2."""
    need = max(int(depth) + 2, MIN_STACK)
    return 1 << (need - 1).bit_length()


@dataclass(frozen=True)
class KernelFeatures:
    """One specialisation of the kernels (see the module doc)."""

    sampler: str = "cosine"
    layout: str = "seed"
    traversal: str = "ordered"
    any_traversal: str = "skip"
    two_level: bool = False
    affine: bool = False
    radius_finite: bool = False
    grey: bool = False
    textures: bool = False
    vertex_colours: bool = False
    pixel_jitter: bool = False
    stack_size: int = 64
    tlas_stack_size: int = MIN_STACK
    passes: tuple = ()
    packets: bool = False

    def __post_init__(self):
        for name in (self.traversal, self.any_traversal):
            if name not in TRAVERSALS:
                raise JobSpecError(f"unknown traversal {name!r}; choose one of {', '.join(TRAVERSALS)}")
        if self.layout not in LAYOUTS:
            raise JobSpecError(f"unknown BVH layout {self.layout!r}; choose one of {', '.join(LAYOUTS)}")
        if self.affine and not self.two_level:
            raise ValueError("affine instance transforms need the two-level kernels")
        if self.packets and (self.layout != "wide" or self.two_level):
            raise ValueError("packets need the wide layout and a single-level scene")
        try:  # canonical, so two orders of one set of passes are one program
            object.__setattr__(self, "passes", aov.canonical(self.passes))
        except ValueError as exc:
            raise JobSpecError(str(exc)) from None

    def with_(self, **changes) -> "KernelFeatures":
        """A copy with some features changed."""
        return replace(self, **changes)

    def switches(self) -> list:
        """The ``#define`` lines of these features (the sampler's come from samplers.py)."""
        return [
            f"#define RF_WIDE {LAYOUTS[self.layout]}",
            f"#define RF_CLOSEST_ORDERED {TRAVERSALS[self.traversal]}",
            f"#define RF_ANY_ORDERED {TRAVERSALS[self.any_traversal]}",
            f"#define RF_STACK_SIZE {int(self.stack_size)}",
            f"#define RF_TLAS_STACK_SIZE {int(self.tlas_stack_size)}",
            f"#define RF_RADIUS_FINITE {int(bool(self.radius_finite))}",
            f"#define RF_GREY_ALBEDO {int(bool(self.grey))}",
            f"#define RF_TEXTURES {int(bool(self.textures))}",
            f"#define RF_VERTEX_COLOURS {int(bool(self.vertex_colours))}",
            f"#define RF_PIXEL_JITTER {int(bool(self.pixel_jitter))}",
            f"#define RF_TWO_LEVEL {int(bool(self.two_level))}",
            f"#define RF_AFFINE {int(bool(self.affine))}",
            f"#define RF_PACKETS {int(bool(self.packets))}",
            f"#define RF_PACKET {PACKET_RAYS}",
            *aov_switches(self.passes),
        ]

    def cache_key(self) -> tuple:
        """The fields as a tuple: equal keys mean the same program."""
        return (self.sampler, self.layout, self.traversal, self.any_traversal, self.two_level, self.affine,
                self.radius_finite, self.grey, self.textures, self.vertex_colours, self.pixel_jitter,
                int(self.stack_size), int(self.tlas_stack_size), self.passes, self.packets)


def aov_switches(passes) -> list:
    """The ``#define`` lines of the AOV passes: the block size, and each pass's offset
    (-1: not requested) and value on a miss."""
    offsets = aov.aov_offsets(passes)
    lines = [f"#define RF_AOV_FLOATS {aov.aov_floats(passes)}"]
    for name, p in aov.PASSES.items():
        miss = "INFINITY" if p.miss == float("inf") else f"{float(p.miss)!r}f"
        lines += [f"#define RF_AOV_{name.upper()} {offsets.get(name, -1)}",
                  f"#define RF_AOV_{name.upper()}_MISS ({miss})"]
    return lines
