"""Texture decoding against the sRGB formula of IEC 61966-2-1 written out here, and the
reference bilinear sampler against values worked out by hand."""

import numpy as np
import OpenImageIO as oiio
import pytest

from rayfarm.errors import SceneError
from rayfarm.scene.textures import read_texture, sample_texture_bilinear, srgb_to_linear
from tests.scene._assets import srgb_decode, write_image


def test_srgb_curve_at_known_points():
    """Both branches and the knee, against the formula and two tabulated values."""
    assert srgb_to_linear(0.0) == 0.0 and srgb_to_linear(1.0) == pytest.approx(1.0, abs=1e-15)
    assert srgb_to_linear(0.04045) == pytest.approx(0.04045 / 12.92, rel=1e-15)
    assert srgb_to_linear(0.5) == pytest.approx(0.214041140482232, rel=1e-12)
    assert srgb_to_linear(128 / 255) == pytest.approx(0.2158605, abs=1e-7)  # the usual 8-bit table
    codes = np.arange(256)
    np.testing.assert_allclose(srgb_to_linear(codes / 255), [srgb_decode(int(c), 8) for c in codes], rtol=1e-14)


def test_8_bit_rgba_png_decodes_to_linear_with_alpha_kept_linear(tmp_path):
    """Each code through the curve, alpha only scaled, row 0 the top row of the file; a
    colour under alpha 0 is the file's own (not premultiplied away)."""
    rng = np.random.default_rng(3)
    pixels = rng.integers(0, 256, size=(5, 7, 4), dtype=np.uint8)
    pixels[0, 0] = [200, 10, 0, 0]  # visible colour under zero alpha
    texture = read_texture(write_image(tmp_path / "a.png", pixels))
    assert texture.pixels.dtype == np.float32 and texture.pixels.shape == (5, 7, 4)
    for j, i in [(0, 0), (0, 6), (4, 0), (2, 3), (4, 6)]:
        expected = [srgb_decode(int(c), 8) for c in pixels[j, i, :3]] + [pixels[j, i, 3] / 255]
        np.testing.assert_allclose(texture.pixels[j, i], expected, rtol=0, atol=1e-6)
    assert texture.name == "a.png" and len(texture.hash) == 64


def test_16_bit_png_uses_all_16_bits(tmp_path):
    pixels = np.array([[[0, 1, 65535], [32768, 1000, 60000]]], dtype=np.uint16)
    texture = read_texture(write_image(tmp_path / "b.png", pixels))
    for i in range(2):
        np.testing.assert_allclose(texture.pixels[0, i, :3], [srgb_decode(int(c), 16) for c in pixels[0, i]],
                                   rtol=0, atol=1e-6)
    np.testing.assert_array_equal(texture.pixels[..., 3], 1.0)
    # 1/65535 is not representable in 8 bits: the decode did not go through uint8
    assert 0 < texture.pixels[0, 0, 1] < srgb_decode(1, 8)


def test_grey_and_grey_alpha_fill_rgb(tmp_path):
    grey = np.array([[[0], [255]], [[128], [64]]], dtype=np.uint8)
    t = read_texture(write_image(tmp_path / "g.png", grey))
    np.testing.assert_allclose(t.pixels[1, 0], [srgb_decode(128, 8)] * 3 + [1.0], atol=1e-6)
    grey_alpha = np.array([[[128, 51]]], dtype=np.uint8)
    t = read_texture(write_image(tmp_path / "ga.png", grey_alpha))
    np.testing.assert_allclose(t.pixels[0, 0], [srgb_decode(128, 8)] * 3 + [0.2], atol=1e-6)


@pytest.mark.parametrize("suffix", ["tga", "jpg", "bmp"])
def test_other_8_bit_formats_decode_what_the_file_holds(tmp_path, suffix):
    """TGA, BMP (lossless) and JPEG (lossy: compared with the codes OpenImageIO reads back)."""
    pixels = np.random.default_rng(5).integers(0, 256, size=(4, 6, 3), dtype=np.uint8)
    path = write_image(tmp_path / f"c.{suffix}", pixels, unassociated=False)
    image = oiio.ImageInput.open(str(path))
    codes = image.read_image(0, 0, 0, 3, "uint8")
    image.close()
    if suffix != "jpg":
        np.testing.assert_array_equal(codes, pixels)
    texture = read_texture(path)
    expected = np.vectorize(lambda c: srgb_decode(int(c), 8))(codes)
    np.testing.assert_allclose(texture.pixels[..., :3], expected, rtol=0, atol=1e-6)


def test_float_exr_is_linear_already(tmp_path):
    pixels = np.array([[[0.5, 2.0, 0.01, 0.25]]], dtype=np.float32)
    texture = read_texture(write_image(tmp_path / "f.exr", pixels))
    np.testing.assert_array_equal(texture.pixels, pixels)


def test_unreadable_texture_is_a_scene_error_naming_it(tmp_path):
    (tmp_path / "bad.png").write_bytes(b"\x89PNG\r\n\x1a\nnot really")
    with pytest.raises(SceneError, match="bad.png"):
        read_texture(tmp_path / "bad.png")
    with pytest.raises(SceneError, match="gone.png.*not found"):
        read_texture(tmp_path / "gone.png")


def test_hash_follows_the_pixels(tmp_path):
    pixels = np.zeros((2, 2, 3), dtype=np.uint8)
    a = read_texture(write_image(tmp_path / "a.png", pixels))
    b = read_texture(write_image(tmp_path / "b.png", pixels))
    pixels[1, 1, 2] = 1
    c = read_texture(write_image(tmp_path / "c.png", pixels))
    assert a.hash == b.hash != c.hash


# ------------------------------------------------------------------------ the sampler

# A 4 x 2 texture: texel (i, j) (column i, row j from the top) holds R = 10 j + i, and
# G = B = A = 1 so each lookup is one number to work out.
T = np.ones((2, 4, 4))
T[:, :, 0] = [[0, 1, 2, 3], [10, 11, 12, 13]]


def r_at(u, v) -> float:
    return float(sample_texture_bilinear(T, np.array([u, v]))[0])


@pytest.mark.parametrize("i", range(4))
@pytest.mark.parametrize("j", range(2))
def test_texel_centres_return_the_texel(i, j):
    """Centre of column i at u = (i + 0.5)/w; row j from the top at v = 1 - (j + 0.5)/h."""
    assert r_at((i + 0.5) / 4, 1 - (j + 0.5) / 2) == pytest.approx(10 * j + i, abs=1e-12)


def test_v_is_measured_from_the_bottom():
    """v = 0.75 is the top row's centre (OBJ convention: v = 0 is the bottom of the image)."""
    assert r_at(0.125, 0.75) == pytest.approx(0.0) and r_at(0.125, 0.25) == pytest.approx(10.0)


def test_between_texels_is_bilinear():
    # halfway between columns 1 and 2 of the top row
    assert r_at(0.5, 0.75) == pytest.approx(1.5)
    # x = 0.25 (a quarter of the way from column 0 to 1), y = 0.5 (halfway from row 0 to 1):
    # rows give 0.25 and 10.25, and halfway between them is 5.25
    assert r_at(0.1875, 0.5) == pytest.approx((0.25 + 10.25) / 2)
    # the exact middle of the four texels (1, 0), (2, 0), (1, 1), (2, 1)
    assert r_at(0.5, 0.5) == pytest.approx((1 + 2 + 11 + 12) / 4)


def test_repeat_wrap_across_the_edges():
    # u = 0 lies halfway between the last column's centre (wrapped) and the first's
    assert r_at(0.0, 0.75) == pytest.approx((3 + 0) / 2)
    # v = 1 (the top edge) lies halfway between row 0 and row 1 wrapped from the bottom
    assert r_at(0.125, 1.0) == pytest.approx((0 + 10) / 2)
    # the corner: the four corner texels equally
    assert r_at(0.0, 0.0) == pytest.approx((0 + 3 + 10 + 13) / 4)
    # whole periods away, on both sides
    for du, dv in [(1, 0), (-1, 0), (3, -2), (0, 5)]:
        assert r_at(0.3 + du, 0.6 + dv) == pytest.approx(r_at(0.3, 0.6), abs=1e-9)


def test_linear_ramp_is_reproduced_exactly_inside():
    """Bilinear interpolation of a ramp a*x + b*y + c is the ramp, wherever the four texels
    need no wrap: random points against the ramp's own formula."""
    h, w = 6, 9
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    ramp = np.stack([0.5 * x - 2.0 * y + 3.0, x, y, np.ones_like(x)], axis=-1)
    rng = np.random.default_rng(11)
    px = rng.uniform(0, w - 1, 500)  # continuous texel coordinates, centres at integers
    py = rng.uniform(0, h - 1, 500)
    uv = np.stack([(px + 0.5) / w, 1 - (py + 0.5) / h], axis=-1)
    got = sample_texture_bilinear(ramp, uv)
    np.testing.assert_allclose(got[:, 0], 0.5 * px - 2.0 * py + 3.0, atol=1e-9)
    np.testing.assert_allclose(got[:, 1], px, atol=1e-9)
    np.testing.assert_allclose(got[:, 2], py, atol=1e-9)
