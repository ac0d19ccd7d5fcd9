"""Camera tracks against independent formulas: exact keys, linear, polynomial precision, C1."""

import numpy as np
import pytest

from rayfarm.scene.animation import CameraKey, CameraTrack
from rayfarm.scene.camera import Camera


def _track(frames, positions, look_ats=None, interpolation="catmull-rom"):
    look_ats = look_ats if look_ats is not None else [(0.0, 0.0, -1000.0)] * len(frames)
    keys = tuple(CameraKey(f, tuple(map(float, p)), tuple(map(float, q))) for f, p, q in zip(frames, positions, look_ats))
    return CameraTrack(keys=keys, fov=40.0, up=(0.0, 1.0, 0.0), interpolation=interpolation)


def _pos(track, t):
    return np.array(track.camera_at(t).position)


RNG = np.random.default_rng(20261214)
FRAMES = [-3, 0, 2, 7, 8, 15]  # deliberately uneven spacing
POINTS = RNG.uniform(-100, 100, size=(len(FRAMES), 3))


@pytest.mark.parametrize("interpolation", ["catmull-rom", "linear"])
def test_exact_at_keys(interpolation):
    look = RNG.uniform(-5, 5, size=(len(FRAMES), 3))
    track = _track(FRAMES, POINTS, look, interpolation)
    for f, p, q in zip(FRAMES, POINTS, look):
        cam = track.camera_at(f)
        assert cam.position == tuple(p)  # bit-exact, not approximately
        assert cam.look_at == tuple(q)


def test_linear_between_keys():
    track = _track(FRAMES, POINTS, interpolation="linear")
    for i in range(len(FRAMES) - 1):
        f0, f1 = FRAMES[i], FRAMES[i + 1]
        for t in np.linspace(f0, f1, 7):
            expected = POINTS[i] + (t - f0) / (f1 - f0) * (POINTS[i + 1] - POINTS[i])
            np.testing.assert_allclose(_pos(track, t), expected, rtol=0, atol=1e-9)


def test_catmull_rom_with_two_keys_is_the_straight_line_at_constant_speed():
    p0, p1 = np.array([1.0, 2.0, 3.0]), np.array([-7.0, 11.0, 0.5])
    track = _track([4, 20], [p0, p1])
    for t in np.linspace(4, 20, 33):
        np.testing.assert_allclose(_pos(track, t), p0 + (t - 4) / 16 * (p1 - p0), rtol=0, atol=1e-9)


def _quadratic(t):
    """A vector quadratic q(t) = a + b t + c t^2 with fixed, unrelated coefficients."""
    a, b, c = np.array([3.0, -1.0, 2.0]), np.array([0.5, 4.0, -2.0]), np.array([-0.25, 0.125, 0.75])
    return a + b * t + c * t * t


def test_reproduces_quadratic_motion_between_interior_keys():
    track = _track(FRAMES, [_quadratic(f) for f in FRAMES])
    for i in range(1, len(FRAMES) - 2):  # segments with a real key on both sides
        for t in np.linspace(FRAMES[i], FRAMES[i + 1], 11):
            np.testing.assert_allclose(_pos(track, t), _quadratic(t), rtol=0, atol=1e-9)


def test_reproduces_linear_motion_everywhere_including_end_segments():
    line = lambda t: np.array([2.0, -3.0, 0.5]) + t * np.array([1.5, 0.25, -4.0])
    track = _track(FRAMES, [line(f) for f in FRAMES])
    for t in np.linspace(FRAMES[0], FRAMES[-1], 101):
        np.testing.assert_allclose(_pos(track, t), line(t), rtol=0, atol=1e-9)


def test_uniform_keys_match_the_classic_catmull_rom_matrix():
    pts = RNG.uniform(-10, 10, size=(5, 3))
    track = _track([0, 10, 20, 30, 40], pts)
    p0, p1, p2, p3 = pts[0], pts[1], pts[2], pts[3]  # segment 10..20
    for s in np.linspace(0, 1, 9):
        classic = 0.5 * (
            2 * p1 + (-p0 + p2) * s + (2 * p0 - 5 * p1 + 4 * p2 - p3) * s**2 + (-p0 + 3 * p1 - 3 * p2 + p3) * s**3
        )
        np.testing.assert_allclose(_pos(track, 10 + 10 * s), classic, rtol=0, atol=1e-9)


def test_c1_at_interior_keys_with_the_catmull_rom_tangent():
    pts = RNG.uniform(-10, 10, size=(5, 3))
    track = _track([0, 4, 8, 12, 16], pts)
    h = 1e-5
    for i in (1, 2, 3):
        f = 4 * i
        left = (_pos(track, f) - _pos(track, f - h)) / h
        right = (_pos(track, f + h) - _pos(track, f)) / h
        tangent = (pts[i + 1] - pts[i - 1]) / 8.0  # (P[i+1] - P[i-1]) / (2 * spacing)
        np.testing.assert_allclose(left, tangent, rtol=0, atol=1e-3)
        np.testing.assert_allclose(right, tangent, rtol=0, atol=1e-3)


def test_continuous_everywhere():
    track = _track(FRAMES, POINTS)
    ts = np.linspace(FRAMES[0], FRAMES[-1], 2001)
    steps = np.linalg.norm(np.diff([_pos(track, t) for t in ts], axis=0), axis=1)
    assert steps.max() < 5.0  # no jumps: neighbouring samples 0.009 frames apart stay close


def test_look_at_uses_the_same_curve_independently():
    look = [_quadratic(f) for f in FRAMES]
    track = _track(FRAMES, POINTS, look)
    for t in (1.0, 4.5, 7.5):
        np.testing.assert_allclose(track.camera_at(t).look_at, _quadratic(t), rtol=0, atol=1e-9)


def test_camera_carries_fov_and_up():
    cam = _track([1, 2], [(0, 0, 0), (1, 0, 0)]).camera_at(1.5)
    assert isinstance(cam, Camera)
    assert cam.fov == 40.0 and cam.up == (0.0, 1.0, 0.0)


@pytest.mark.parametrize("frame", [-4, 15.5, 100])
def test_outside_the_span_raises(frame):
    with pytest.raises(ValueError, match="outside"):
        _track(FRAMES, POINTS).camera_at(frame)


def test_single_key_is_a_still():
    track = _track([5], [(1, 2, 3)])
    assert track.camera_at(5).position == (1.0, 2.0, 3.0)
    with pytest.raises(ValueError):
        track.camera_at(6)


def test_keys_are_sorted_and_distinct():
    track = _track([8, 1, 4], [(8, 0, 0), (1, 0, 0), (4, 0, 0)], interpolation="linear")
    assert [k.frame for k in track.keys] == [1, 4, 8]
    assert track.camera_at(6).position == (6.0, 0.0, 0.0)
    with pytest.raises(ValueError):
        _track([1, 1], [(0, 0, 0), (1, 0, 0)])


def test_dict_round_trip():
    track = _track(FRAMES, POINTS)
    assert CameraTrack.from_dict(track.to_dict()) == track
