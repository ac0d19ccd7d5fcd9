"""Camera animation: key frames and the curve through them (``[camera]`` of a job spec).

A :class:`CameraTrack` holds camera keys (frame, position, look_at) plus the settings
every frame shares (vertical fov, up vector) and an interpolation rule. Position and
look_at are interpolated independently, each with the same rule:

``"linear"``
    Piecewise linear between neighbouring keys.

``"catmull-rom"``
    The Catmull-Rom spline with its knots at the key *frames*, evaluated with the
    Barry-Goldman pyramid. Because the knots are the frame numbers (not chord lengths,
    as in the centripetal variant), a key is reached exactly on its frame, and for evenly
    spaced keys the curve is the classic uniform Catmull-Rom spline. Properties the tests
    check: it passes exactly through every key, it is C1 at interior keys, it reproduces
    any quadratic motion exactly between interior keys (whatever the key spacing), and it
    reproduces linear motion exactly everywhere. The two end segments use phantom keys
    reflected through the end keys (P_-1 = 2 P_0 - P_1 at frame 2 f_0 - f_1), so with
    only two keys the curve is the straight line between them, traversed at constant speed.

Frames outside ``[first key, last key]`` are an error: the job spec rejects them before
anything is queued, and :meth:`CameraTrack.camera_at` raises ``ValueError``.

The curve code is :func:`interpolate`, shared with the object channels of
:mod:`rayfarm.scene.objects`, which also use its third rule, ``"step"`` (hold the previous
key's value until the next key's frame); cameras accept only :data:`INTERPOLATIONS`.
"""

from dataclasses import dataclass

import numpy as np

from rayfarm.scene.camera import Camera

INTERPOLATIONS = ("catmull-rom", "linear")  # camera tracks
RULES = ("catmull-rom", "linear", "step")  # everything interpolate() knows


@dataclass(frozen=True)
class CameraKey:
    """One key of a camera track: where the camera is and what it looks at on ``frame``."""

    frame: int
    position: tuple
    look_at: tuple

    def to_dict(self) -> dict:
        """JSON-safe dict, the job spec's key table."""
        return {"frame": self.frame, "position": list(self.position), "look_at": list(self.look_at)}


@dataclass(frozen=True)
class CameraTrack:
    """Camera keys sorted by frame, with the shared fov, up vector and interpolation."""

    keys: tuple
    fov: float = 50.0
    up: tuple = (0.0, 1.0, 0.0)
    interpolation: str = "catmull-rom"

    def __post_init__(self):
        keys = tuple(sorted(self.keys, key=lambda k: k.frame))
        if not keys:
            raise ValueError("a camera track needs at least one key")
        if len({k.frame for k in keys}) != len(keys):
            raise ValueError("camera keys must have distinct frames")
        if self.interpolation not in INTERPOLATIONS:
            raise ValueError(f"unknown interpolation {self.interpolation!r}")
        object.__setattr__(self, "keys", keys)

    @property
    def span(self) -> tuple:
        """(first key frame, last key frame): the frames this track can place a camera on."""
        return self.keys[0].frame, self.keys[-1].frame

    def covers(self, frame) -> bool:
        """Whether ``frame`` lies within the keys' span."""
        first, last = self.span
        return first <= frame <= last

    def camera_at(self, frame) -> Camera:
        """The camera on ``frame`` (int or float) by this track's interpolation."""
        position, look_at = self.pose_at(frame)
        return Camera(
            position=tuple(float(x) for x in position),
            look_at=tuple(float(x) for x in look_at),
            up=tuple(float(x) for x in self.up),
            fov=float(self.fov),
        )

    def pose_at(self, frame) -> tuple:
        """(position, look_at) as float64 arrays on ``frame``."""
        if not self.covers(frame):
            first, last = self.span
            raise ValueError(f"frame {frame} is outside the camera keys' span {first}..{last}")
        times = [k.frame for k in self.keys]
        points = np.array([[k.position, k.look_at] for k in self.keys], dtype=np.float64)
        value = interpolate(times, points, frame, self.interpolation)
        return value[0], value[1]

    def to_dict(self) -> dict:
        """JSON-safe dict with the job spec's ``[camera]`` keys."""
        return {
            "fov": self.fov,
            "up": list(self.up),
            "interpolation": self.interpolation,
            "keys": [k.to_dict() for k in self.keys],
        }

    @classmethod
    def from_dict(cls, d: dict) -> "CameraTrack":
        """Inverse of :meth:`to_dict` (no validation; the job spec validates)."""
        keys = tuple(
            CameraKey(int(k["frame"]), tuple(k["position"]), tuple(k["look_at"])) for k in d["keys"]
        )
        return cls(keys=keys, fov=float(d["fov"]), up=tuple(d["up"]), interpolation=d["interpolation"])


def interpolate(times, points, t, rule) -> np.ndarray:
    """The curve through ``points`` (float64, shape (n, ...)) at key ``times`` at ``t``.

    ``times`` ascend strictly and ``t`` lies in ``[times[0], times[-1]]`` (else
    ``ValueError``); the caller decides what happens outside (cameras refuse, objects
    hold their end keys). On a key's own time the result is exactly that key's point, no
    rounding. ``rule`` is one of :data:`RULES`: ``"linear"``, ``"catmull-rom"`` (see the
    module docstring) or ``"step"`` (the previous key's point until the next key's time).
    """
    if rule not in RULES:
        raise ValueError(f"unknown interpolation {rule!r}")
    times = np.asarray(times, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    t = float(t)
    if not times[0] <= t <= times[-1]:
        raise ValueError(f"{t} is outside the keys' span {times[0]:g}..{times[-1]:g}")
    i = int(np.searchsorted(times, t, side="right")) - 1  # segment [i, i+1], or the last key
    if times[i] == t or rule == "step":
        return points[i].copy()
    if rule == "linear":
        return _lerp(times[i], times[i + 1], points[i], points[i + 1], t)
    return _catmull_rom_segment(times, points, i, t)


def _lerp(t0, t1, p0, p1, t):
    """Linear interpolation between (t0, p0) and (t1, p1) at t."""
    return (t1 - t) / (t1 - t0) * p0 + (t - t0) / (t1 - t0) * p1


def _with_phantoms(times, points, i):
    """Knots and points t0..t3, P0..P3 around segment i, reflecting past the ends."""
    n = len(times)
    idx = [i - 1, i, i + 1, i + 2]
    t = [0.0] * 4
    p = [None] * 4
    for j, k in enumerate(idx):
        if 0 <= k < n:
            t[j], p[j] = times[k], points[k]
    if idx[0] < 0:  # reflect the first key's neighbour through it
        t[0], p[0] = 2.0 * times[0] - times[1], 2.0 * points[0] - points[1]
    if idx[3] >= n:
        t[3], p[3] = 2.0 * times[-1] - times[-2], 2.0 * points[-1] - points[-2]
    return t, p


def _catmull_rom_segment(times, points, i, t):
    """Barry-Goldman evaluation of the Catmull-Rom spline on segment [i, i+1] at t."""
    (t0, t1, t2, t3), (p0, p1, p2, p3) = _with_phantoms(times, points, i)
    a1 = _lerp(t0, t1, p0, p1, t)
    a2 = _lerp(t1, t2, p1, p2, t)
    a3 = _lerp(t2, t3, p2, p3, t)
    b1 = _lerp(t0, t2, a1, a2, t)
    b2 = _lerp(t1, t3, a2, a3, t)
    return _lerp(t1, t2, b1, b2, t)
