"""The camera convention of issue 3 / docs/camera.md, against hand-computed vectors."""

import numpy as np

from rayfarm.scene.camera import Camera


def test_basis_is_the_documented_right_handed_frame():
    """Looking down -z with y up: r = f x up = +x, u = r x f = +y (by hand)."""
    f, r, u = Camera((0.0, 0.0, 0.0), (0.0, 0.0, -5.0), (0.0, 2.0, 0.0), 90.0).basis()
    assert np.allclose(f, [0, 0, -1]) and np.allclose(r, [1, 0, 0]) and np.allclose(u, [0, 1, 0])
    # looking down +x: right is +z (f x up = x x y = z)
    f, r, u = Camera((1.0, 2.0, 3.0), (4.0, 2.0, 3.0), (0.0, 1.0, 0.0), 40.0).basis()
    assert np.allclose(f, [1, 0, 0]) and np.allclose(r, [0, 0, 1]) and np.allclose(u, [0, 1, 0])


def test_image_points_t_zero_is_the_top_row():
    """fov 90 (tan = 1), W/H = 2: d(s, t) = normalize(f + (2s-1)·2·r + (1-2t)·u), by hand."""
    camera = Camera((0.0, 0.0, 0.0), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0), 90.0)
    s = np.array([0.5, 1.0, 0.0, 0.0, 1.0])
    t = np.array([0.5, 0.0, 0.0, 1.0, 1.0])
    expected = np.array([[0, 0, -1], [2, 1, -1], [-2, 1, -1], [-2, -1, -1], [2, -1, -1]], dtype=np.float64)
    expected /= np.linalg.norm(expected, axis=1, keepdims=True)
    assert np.allclose(camera.ray_directions(s, t, 2.0), expected, atol=1e-12)
