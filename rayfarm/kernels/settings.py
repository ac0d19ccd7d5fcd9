"""Render settings and tiles: plain data, importable without OpenCL.

The job spec (``rayfarm.scene.jobspec``) fills :class:`RenderSettings`; the renderer
(``rayfarm.kernels.render``) reads it. Defaults here are the documented defaults.
"""

from dataclasses import dataclass


@dataclass(frozen=True)
class RenderSettings:
    """How to render: resolution in output pixels, supersampling k, AO sampling."""

    width: int = 640
    height: int = 360
    supersampling: int = 2  # k: k*k subpixels per output pixel
    tile: int = 64  # tile edge in output pixels
    samples: int = 32  # AO samples per subpixel
    # Default: fibonacci, unbiased and the lowest error on the analytic AO cases
    # (docs/BENCHMARKS.md); "ring" is the seed's pattern, kept by name, but its error is
    # a fixed bias that more pixels do not average out.
    sampler: str = "fibonacci"  # ring | ring-jittered | cosine | uniform | fibonacci
    ao_radius: float = float("inf")  # scene units; inf = sky light
    albedo: object = "materials"  # "materials" or one grey value
    background: tuple = (0.0, 0.0, 0.0)
    seed: int = 1
    traversal: str = "ordered"  # closest-hit traversal: "ordered" (B) or "skip" (A)
    # Primary rays at a stratified random point of each subpixel (converges to the
    # pixel-area average) instead of its centre (aliases at edges).
    pixel_jitter: bool = False
    # Error target (rayfarm/kernels/adaptive.py): 0 renders `samples` AO samples per
    # subpixel; E > 0 renders passes of `samples` until each pixel's estimated standard
    # error is <= E (AO units) or its subpixels have `max_samples` samples.
    target_error: float = 0.0
    max_samples: int = 1024
    # Alpha in [0, 1] of a subpixel whose primary ray misses: 0, so a pixel's alpha is
    # its covered fraction of subpixels; 1 is the opaque look from before alpha.
    background_alpha: float = 0.0
    # AOV passes (rayfarm/passes.py) in canonical order, written as extra EXR channels.
    # The job spec fills it from [output].passes, render-still from --passes.
    passes: tuple = ()
    # Trace primary rays 16 at a time (kernels/packets.cl) where the kernels can: the wide
    # layout, a single-level scene, a CPU device. The same image bit for bit; False keeps
    # one ray per work-item, for the comparison.
    packets: bool = True

    def to_dict(self) -> dict:
        """JSON-safe dict (inf as the string "inf")."""
        d = dict(self.__dict__)
        d["background"] = list(self.background)
        d["passes"] = list(self.passes)
        if d["ao_radius"] == float("inf"):
            d["ao_radius"] = "inf"
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "RenderSettings":
        """Inverse of :meth:`to_dict`. A dict from before alpha (no ``background_alpha``:
        a job queued by an older scheduler) keeps its opaque look, so a frame it is
        rendering does not mix alphas across an upgrade."""
        d = dict(d)
        d.setdefault("background_alpha", 1.0)
        if d.get("ao_radius") == "inf":
            d["ao_radius"] = float("inf")
        if "background" in d:
            d["background"] = tuple(d["background"])
        if "passes" in d:
            d["passes"] = tuple(d["passes"])
        return cls(**d)


@dataclass(frozen=True)
class Tile:
    """A rectangle of the output frame in output pixels: (x0, y0, w, h)."""

    x0: int
    y0: int
    w: int
    h: int
