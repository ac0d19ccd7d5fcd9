"""The pinhole camera and its ray convention (documented in docs/camera.md).

f = normalize(look_at - position), r = normalize(f x up), u = r x f. The ray through
image point (s, t) in [0,1]^2 (t = 0 at the top row) has direction
normalize(f + (2s-1) tan(fov/2) (W/H) r + (1-2t) tan(fov/2) u). Primary rays go
through subpixel centres, with no jitter.
"""

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Camera:
    """A pinhole camera; ``fov`` is the vertical field of view in degrees."""

    position: tuple
    look_at: tuple
    up: tuple = (0.0, 1.0, 0.0)
    fov: float = 50.0

    def basis(self):
        """(f, r, u) as float64 unit vectors, by the convention above."""
        p = np.asarray(self.position, dtype=np.float64)
        f = np.asarray(self.look_at, dtype=np.float64) - p
        f = f / np.linalg.norm(f)
        r = np.cross(f, np.asarray(self.up, dtype=np.float64))
        r = r / np.linalg.norm(r)
        u = np.cross(r, f)
        return f, r, u

    def ray_directions(self, s, t, aspect):
        """float64 unit directions for image points (s, t); ``aspect`` is W/H."""
        f, r, u = self.basis()
        h = np.tan(np.radians(self.fov) / 2.0)
        s = np.asarray(s, dtype=np.float64)[..., None]
        t = np.asarray(t, dtype=np.float64)[..., None]
        d = f + (2.0 * s - 1.0) * h * aspect * r + (1.0 - 2.0 * t) * h * u
        return d / np.linalg.norm(d, axis=-1, keepdims=True)
