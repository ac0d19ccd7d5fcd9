"""Animated objects: the ``[[object]]`` tables of a job spec, and their transforms.

This module owns what one object *is* once the job spec has validated it (user docs:
docs/jobs.md): a :class:`SceneObject` names a mesh (one file, or a per-frame sequence)
and carries :class:`ObjectKey` s that place it over time. It also owns the transform
convention, :func:`compose_affine`, which the scene's static ``[scene].transform`` uses too.

Transform. An object point ``p`` lands in the world at::

    p_world = translate + R · (scale ⊙ p)      R = Rz(rz) · Ry(ry) · Rx(rx)

so the object is scaled first (per axis; a negative component mirrors it), then rotated
about x, then y, then z (right-handed, angles in degrees), then moved. The 3×4 matrix
``[R · diag(scale) | translate]`` is what the renderer's top-level BVH stores per instance.

Channels. ``translate``, ``rotate`` and ``scale`` are interpolated per component with the
object's rule, by :func:`rayfarm.scene.animation.interpolate` (the camera's curve code):

- ``"linear"`` and ``"catmull-rom"`` as for the camera; ``rotate`` is interpolated as
  three angles, so ``rotate`` y from 0 to 360 is one full turn, not no motion;
- ``"step"`` holds the previous key's values until the next key's frame.

On a key's frame the channels are exactly that key's values. Before the first key and
after the last an object holds that key. An object without keys stays at the identity.

Sequences. A mesh template with a ``{frame}`` field (Python format spec allowed, e.g.
``ball_{frame:04d}.ply``) names one file per frame, for simulation caches. ``frame`` is
the only field; write ``{{`` and ``}}`` for literal braces.
"""

import math
import string
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rayfarm.scene.animation import interpolate

INTERPOLATIONS = ("linear", "catmull-rom", "step")  # object channels
SEQUENCE_FIELD = "frame"  # the one field a mesh template may name
IDENTITY = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 1.0, 1.0))  # translate, rotate, scale


def _cos_sin_deg(angle) -> tuple:
    """(cos, sin) of ``angle`` degrees; exact at multiples of 90 so axis turns stay exact."""
    angle = float(angle)
    rem = math.fmod(angle, 360.0)
    if rem % 90.0 == 0.0:
        return ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))[int(rem // 90.0) % 4]
    rad = math.radians(rem)  # reduced first: radians(36000.5) would lose digits
    return math.cos(rad), math.sin(rad)


def rotation_matrix(rotate_deg) -> np.ndarray:
    """R = Rz · Ry · Rx for angles (rx, ry, rz) in degrees, right-handed; float64 (3, 3)."""
    (cx, sx), (cy, sy), (cz, sz) = (_cos_sin_deg(a) for a in rotate_deg)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
    ry = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    rz = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]])
    return rz @ ry @ rx


def compose_affine(translate, rotate_deg, scale) -> np.ndarray:
    """The float64 (3, 4) matrix ``[R · diag(scale) | translate]`` (see the module docstring)."""
    out = np.empty((3, 4), dtype=np.float64)
    out[:, :3] = rotation_matrix(rotate_deg) * np.asarray(scale, dtype=np.float64)  # columns scaled
    out[:, 3] = np.asarray(translate, dtype=np.float64)
    return out


def _vec3(value) -> tuple:
    """Three floats; a single number means the same on every axis (how ``scale`` is written)."""
    if isinstance(value, (int, float)):
        return (float(value),) * 3
    return tuple(float(x) for x in value)


def template_fields(template: str) -> list:
    """The field names in ``template`` ("" for ``{}``); ``ValueError`` for unbalanced braces."""
    return [f for _, f, _, _ in string.Formatter().parse(template) if f is not None]


@dataclass(frozen=True)
class ObjectKey:
    """One key of an object: its translate, rotate (degrees) and scale on ``frame``."""

    frame: int
    translate: tuple = IDENTITY[0]
    rotate: tuple = IDENTITY[1]
    scale: tuple = IDENTITY[2]

    def to_dict(self) -> dict:
        """JSON-safe dict, the job spec's key table (scale always as 3 numbers)."""
        return {"frame": self.frame, "translate": list(self.translate),
                "rotate": list(self.rotate), "scale": list(self.scale)}

    @classmethod
    def from_dict(cls, d: dict) -> "ObjectKey":
        """Inverse of :meth:`to_dict`; missing translate/rotate are 0, missing scale 1,
        one number as scale is uniform. No validation: the job spec validates."""
        return cls(
            frame=int(d["frame"]),
            translate=_vec3(d.get("translate", IDENTITY[0])),
            rotate=_vec3(d.get("rotate", IDENTITY[1])),
            scale=_vec3(d.get("scale", IDENTITY[2])),
        )


@dataclass(frozen=True)
class SceneObject:
    """A named mesh (file or per-frame sequence) placed by keys sorted by frame."""

    name: str
    mesh: str  # absolute path; a sequence has a {frame...} field, e.g. "/abs/sim/ball_{frame:04d}.ply"
    interpolation: str = "linear"
    keys: tuple = ()

    def __post_init__(self):
        keys = tuple(sorted(self.keys, key=lambda k: k.frame))
        if len({k.frame for k in keys}) != len(keys):
            raise ValueError(f"object {self.name!r}: keys must have distinct frames")
        if self.interpolation not in INTERPOLATIONS:
            raise ValueError(f"object {self.name!r}: unknown interpolation {self.interpolation!r}")
        object.__setattr__(self, "keys", keys)

    @property
    def is_sequence(self) -> bool:
        """Whether the mesh is one file per frame (the template names ``{frame}``)."""
        return SEQUENCE_FIELD in template_fields(self.mesh)

    def mesh_path(self, frame: int) -> Path:
        """The mesh file on ``frame``: the template formatted with ``frame=frame``."""
        return Path(self.mesh.format(frame=frame))

    def channels_at(self, frame) -> tuple:
        """(translate, rotate, scale) on ``frame`` as float64 arrays of shape (3,)."""
        if not self.keys:
            return tuple(np.array(v, dtype=np.float64) for v in IDENTITY)
        times = [k.frame for k in self.keys]
        points = np.array([[k.translate, k.rotate, k.scale] for k in self.keys], dtype=np.float64)
        t = min(max(float(frame), times[0]), times[-1])  # hold the end keys outside the span
        value = interpolate(times, points, t, self.interpolation)
        return value[0], value[1], value[2]

    def affine_at(self, frame) -> np.ndarray:
        """Object-to-world float64 (3, 4) matrix on ``frame``."""
        return compose_affine(*self.channels_at(frame))

    def to_dict(self) -> dict:
        """JSON-safe dict with the job spec's ``[[object]]`` keys (mesh absolute)."""
        return {"name": self.name, "mesh": self.mesh, "interpolation": self.interpolation,
                "keys": [k.to_dict() for k in self.keys]}

    @classmethod
    def from_dict(cls, d: dict) -> "SceneObject":
        """Inverse of :meth:`to_dict` (no validation; the job spec validates)."""
        return cls(
            name=d["name"],
            mesh=d["mesh"],
            interpolation=d.get("interpolation", "linear"),
            keys=tuple(ObjectKey.from_dict(k) for k in d.get("keys", ())),
        )
