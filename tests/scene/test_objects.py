"""Object transforms and channels against hand-computed matrices and independent formulas."""

import json
import math

import numpy as np
import pytest

from rayfarm.scene.animation import interpolate
from rayfarm.scene.objects import INTERPOLATIONS, ObjectKey, SceneObject, compose_affine

IDENTITY_3X4 = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])


def apply(affine, p):
    """affine · (p, 1)."""
    return affine[:, :3] @ np.asarray(p, dtype=np.float64) + affine[:, 3]


def key(frame, translate=(0.0, 0.0, 0.0), rotate=(0.0, 0.0, 0.0), scale=(1.0, 1.0, 1.0)):
    return ObjectKey(frame, tuple(map(float, translate)), tuple(map(float, rotate)), tuple(map(float, scale)))


def obj(*keys, interpolation="linear", mesh="/abs/ball.obj"):
    return SceneObject(name="ball", mesh=mesh, interpolation=interpolation, keys=tuple(keys))


# --------------------------------------------------------------------------- compose_affine


def test_identity():
    m = compose_affine((0, 0, 0), (0, 0, 0), (1, 1, 1))
    assert m.dtype == np.float64 and m.shape == (3, 4)
    assert np.array_equal(m, IDENTITY_3X4)


@pytest.mark.parametrize(
    "rotate, point, expected",
    [
        ((0, 0, 90), (1, 0, 0), (0, 1, 0)),  # about z: x -> y
        ((0, 0, 90), (0, 1, 0), (-1, 0, 0)),
        ((90, 0, 0), (0, 1, 0), (0, 0, 1)),  # about x: y -> z
        ((0, 90, 0), (0, 0, 1), (1, 0, 0)),  # about y: z -> x
        ((0, 90, 0), (1, 0, 0), (0, 0, -1)),
        ((0, 0, -90), (1, 0, 0), (0, -1, 0)),
        ((0, 0, 450), (1, 0, 0), (0, 1, 0)),  # 450 = 360 + 90
        ((0, 180, 0), (1, 2, 3), (-1, 2, -3)),
    ],
)
def test_right_handed_axis_turns_are_exact(rotate, point, expected):
    m = compose_affine((0, 0, 0), rotate, (1, 1, 1))
    assert np.array_equal(apply(m, point), np.array(expected, dtype=np.float64))  # exactly, not approximately


def test_rz_90_matrix():
    m = compose_affine((0, 0, 0), (0, 0, 90), (1, 1, 1))
    assert np.array_equal(m[:, :3], np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]))


def test_order_is_rz_ry_rx():
    # Rz(90) · Rx(90), by hand: [[0,0,1],[1,0,0],[0,1,0]]. Rx(90) · Rz(90) would be
    # [[0,-1,0],[0,0,-1],[1,0,0]]: z would go to (0,-1,0), not to x.
    m = compose_affine((0, 0, 0), (90, 0, 90), (1, 1, 1))
    assert np.array_equal(m[:, :3], np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]))
    assert np.array_equal(apply(m, (0, 0, 1)), np.array([1.0, 0.0, 0.0]))


def test_scale_then_rotate_then_translate():
    # p = (1,1,1): scale (2,3,4) -> (2,3,4); Rz(90) -> (-3,2,4); + (1,2,3) -> (-2,4,7).
    m = compose_affine((1, 2, 3), (0, 0, 90), (2, 3, 4))
    expected = np.array([[0.0, -3.0, 0.0, 1.0], [2.0, 0.0, 0.0, 2.0], [0.0, 0.0, 4.0, 3.0]])
    assert np.array_equal(m, expected)
    assert np.array_equal(apply(m, (1, 1, 1)), np.array([-2.0, 4.0, 7.0]))


def test_a_general_angle():
    m = compose_affine((0, 0, 0), (30, 0, 0), (1, 1, 1))
    c, s = math.sqrt(3) / 2, 0.5
    np.testing.assert_allclose(m[:, :3], [[1, 0, 0], [0, c, -s], [0, s, c]], rtol=0, atol=1e-15)


def test_mirror_keeps_det_negative_and_det_is_the_scale_product():
    m = compose_affine((5, -1, 2), (17.0, -63.0, 141.0), (-2.0, 3.0, 4.0))
    det = np.linalg.det(m[:, :3])
    assert det < 0
    assert det == pytest.approx(-24.0, rel=1e-12)
    assert np.linalg.det(compose_affine((0, 0, 0), (10, 20, 30), (2, 3, 4))[:, :3]) == pytest.approx(24.0, rel=1e-12)


# --------------------------------------------------------------------------- channels


RNG = np.random.default_rng(20270101)
FRAMES = [-4, 0, 3, 10, 11]  # uneven spacing
VALUES = RNG.uniform(-50, 50, size=(len(FRAMES), 3, 3))
KEYS = [key(f, v[0], v[1], v[2]) for f, v in zip(FRAMES, VALUES)]


@pytest.mark.parametrize("interpolation", INTERPOLATIONS)
def test_exact_key_values_on_key_frames(interpolation):
    o = obj(*reversed(KEYS), interpolation=interpolation)  # given unsorted, sorted by frame
    assert [k.frame for k in o.keys] == FRAMES
    for f, v in zip(FRAMES, VALUES):
        translate, rotate, scale = o.channels_at(f)
        assert all(a.dtype == np.float64 and a.shape == (3,) for a in (translate, rotate, scale))
        assert tuple(translate) == tuple(v[0]) and tuple(rotate) == tuple(v[1]) and tuple(scale) == tuple(v[2])


@pytest.mark.parametrize("interpolation", INTERPOLATIONS)
def test_holds_the_end_keys_outside_the_span(interpolation):
    o = obj(*KEYS, interpolation=interpolation)
    for f in (-100, -5, -4.5):
        assert all(np.array_equal(a, b) for a, b in zip(o.channels_at(f), VALUES[0]))
    for f in (11.5, 12, 10**6):
        assert all(np.array_equal(a, b) for a, b in zip(o.channels_at(f), VALUES[-1]))


def test_no_keys_is_the_identity():
    o = obj()
    t, r, s = o.channels_at(7)
    assert list(t) == [0, 0, 0] and list(r) == [0, 0, 0] and list(s) == [1, 1, 1]
    assert np.array_equal(o.affine_at(7), IDENTITY_3X4)


def test_rotate_is_interpolated_per_component_so_360_is_a_full_turn():
    o = obj(key(0, rotate=(0, 0, 0)), key(8, rotate=(0, 360, 0)))
    assert list(o.channels_at(4)[1]) == [0.0, 180.0, 0.0]
    assert list(o.channels_at(2)[1]) == [0.0, 90.0, 0.0]
    half = o.affine_at(4)
    assert np.array_equal(apply(half, (1, 0, 0)), np.array([-1.0, 0.0, 0.0]))  # half a turn about y


def test_linear_per_component():
    o = obj(key(1, translate=(0, 10, -4), scale=(1, 2, 3)), key(5, translate=(8, 2, 4), scale=(3, 2, -1)))
    t, _, s = o.channels_at(2)
    np.testing.assert_allclose(t, [2.0, 8.0, -2.0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(s, [1.5, 2.0, 2.0], rtol=0, atol=1e-12)


def test_step_holds_the_previous_key_until_the_next_keys_frame():
    o = obj(key(1, translate=(1, 1, 1)), key(4, translate=(5, 5, 5)), key(9, translate=(2, 0, 0)), interpolation="step")
    assert [tuple(o.channels_at(f)[0]) for f in (1, 2, 3.999, 4, 8, 9)] == [
        (1, 1, 1), (1, 1, 1), (1, 1, 1), (5, 5, 5), (5, 5, 5), (2, 0, 0)]


def test_catmull_rom_matches_the_uniform_spline_formula():
    p = [np.array(v, dtype=np.float64) for v in ([0, 0, 0], [1, 4, -2], [3, 5, 0], [2, -1, 6])]
    o = obj(*(key(f, translate=v) for f, v in zip((0, 2, 4, 6), p)), interpolation="catmull-rom")
    u = 0.5  # frame 3, the middle of the interior segment [2, 4]
    expected = 0.5 * (2 * p[1] + (-p[0] + p[2]) * u + (2 * p[0] - 5 * p[1] + 4 * p[2] - p[3]) * u**2
                      + (-p[0] + 3 * p[1] - 3 * p[2] + p[3]) * u**3)
    np.testing.assert_allclose(o.channels_at(3)[0], expected, rtol=0, atol=1e-12)
    for f, v in zip((0, 2, 4, 6), p):  # passes through every key
        assert np.array_equal(o.channels_at(f)[0], v)


def test_mirror_through_scale_keeps_det_negative_between_keys():
    o = obj(key(0, scale=(-1, 1, 1), rotate=(0, 0, 0)), key(10, scale=(-3, 2, 1), rotate=(20, 40, 60)))
    for f in (0, 3, 7, 10):
        assert np.linalg.det(o.affine_at(f)[:, :3]) < 0


# --------------------------------------------------------------------------- meshes and dicts


def test_mesh_sequence_formats_the_frame():
    seq = obj(mesh="/abs/sim/ball_{frame:04d}.ply")
    assert seq.is_sequence
    assert str(seq.mesh_path(7)) == "/abs/sim/ball_0007.ply"
    one = obj(mesh="/abs/we{{ird}}.obj")  # doubled braces are literal
    assert not one.is_sequence
    assert str(one.mesh_path(7)) == "/abs/we{ird}.obj"


def test_round_trip_through_json():
    o = obj(*KEYS, interpolation="catmull-rom", mesh="/abs/sim/b_{frame:03d}.obj")
    again = SceneObject.from_dict(json.loads(json.dumps(o.to_dict())))
    assert again == o
    assert all(isinstance(x, float) for k in again.keys for x in k.translate + k.rotate + k.scale)


def test_key_from_dict_defaults_and_uniform_scale():
    assert ObjectKey.from_dict({"frame": 3, "scale": 2}) == ObjectKey(3, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (2.0, 2.0, 2.0))
    assert ObjectKey.from_dict({"frame": 3}).scale == (1.0, 1.0, 1.0)
    assert ObjectKey.from_dict(key(1, (1, 2, 3), (4, 5, 6), (7, 8, 9)).to_dict()) == key(1, (1, 2, 3), (4, 5, 6), (7, 8, 9))


def test_bad_objects_raise():
    with pytest.raises(ValueError, match="distinct frames"):
        obj(key(1), key(1))
    with pytest.raises(ValueError, match="unknown interpolation"):
        obj(interpolation="cubic")


# --------------------------------------------------------------------------- the shared curve helper


def test_interpolate_refuses_outside_the_span_and_unknown_rules():
    times, points = [0, 2], np.array([[0.0], [2.0]])
    assert interpolate(times, points, 1, "linear")[0] == 1.0
    assert interpolate(times, points, 1, "step")[0] == 0.0
    with pytest.raises(ValueError, match="outside"):
        interpolate(times, points, 3, "linear")
    with pytest.raises(ValueError, match="unknown interpolation"):
        interpolate(times, points, 1, "cubic")
