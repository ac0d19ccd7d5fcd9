"""rayfarm.passes: channel names and order, each channel's supersampling rule, and the
values a tile may hold. Expected values are written out here, not computed by the module."""

import numpy as np
import pytest

from rayfarm import passes


def test_channel_names_follow_the_exr_conventions_in_canonical_order():
    every = ["instance", "position", "normal", "depth", "albedo", "ao"]  # the job lists them backwards
    assert passes.channel_names(every) == (
        "R", "G", "B", "A", "ao", "albedo.R", "albedo.G", "albedo.B", "Z", "N.X", "N.Y", "N.Z",
        "P.X", "P.Y", "P.Z", "instance")
    assert passes.channel_names(["depth"], target_error=0.01) == ("R", "G", "B", "A", "error", "Z")
    assert passes.channel_names() == ("R", "G", "B", "A")
    assert passes.file_channels(["normal", "ao"]) == ("R", "G", "B", "A", "ao", "N.X", "N.Y", "N.Z")
    assert passes.MAX_CHANNELS == 17


def test_an_unknown_pass_is_named_with_the_valid_ones():
    with pytest.raises(ValueError, match="unknown pass 'dpeth'; the passes are ao, albedo, depth, normal, "
                                         "position, instance"):
        passes.canonical(["ao", "dpeth"])


def test_aov_offsets_are_the_channels_after_the_beauty():
    assert passes.aov_offsets(["instance", "albedo", "depth"]) == {"albedo": 0, "depth": 3, "instance": 4}
    assert passes.aov_floats(["instance", "albedo", "depth"]) == 5
    assert passes.aov_floats([]) == 0


@pytest.mark.parametrize("k, centre", [(1, 0), (2, 1), (3, 1), (4, 2), (5, 2)])
def test_the_centre_subpixel(k, centre):
    """Odd k: the middle one; even k: the one right of and below the pixel's centre."""
    assert passes.centre_subpixel(k) == centre


def test_box_channels_are_block_means_and_centre_channels_one_subpixel():
    names = ("R", "G", "B", "A", "ao", "Z", "instance")
    k = 3
    sub = np.arange(36, dtype=np.float32).reshape(6, 6) ** 2  # subpixel (row, col) holds (6 row + col)^2
    image = np.repeat(sub[..., None], len(names), axis=2)
    out = passes.downsample(image, k, names)
    assert out.shape == (2, 2, len(names)) and out.dtype == np.float32
    # pixel (1, 0) owns rows 3-5 and columns 0-2; its centre subpixel is (4, 1), value 25^2
    block = [(6 * r + c) ** 2 for r in (3, 4, 5) for c in (0, 1, 2)]
    for c in (0, 3, 4):  # R, A, ao: the box mean
        assert out[1, 0, c] == np.float32(sum(block) / 9)
    for c in (5, 6):  # Z, instance: the centre subpixel
        assert out[1, 0, c] == np.float32(25**2)
    assert sum(block) / 9 != 25**2
    np.testing.assert_array_equal(out[..., 5], [[7**2, 10**2], [25**2, 28**2]])


def test_even_k_takes_the_lower_right_of_the_four_middle_subpixels():
    names = ("R", "G", "B", "A", "N.X", "N.Y", "N.Z")
    image = np.zeros((4, 4, 7), np.float32)
    image[1, 1, 4:] = 9.0  # the subpixel right of and below pixel (0, 0)'s centre, at k = 2
    image[0, 0, 4:] = 5.0
    out = passes.downsample(image, 2, names)
    np.testing.assert_array_equal(out[0, 0, 4:], [9.0, 9.0, 9.0])
    np.testing.assert_array_equal(out[0, 1, 4:], [0.0, 0.0, 0.0])


def test_without_centre_channels_downsample_is_the_box_filter():
    calls = []

    def box(a, k):
        calls.append(a.shape)
        return a.reshape(a.shape[0] // k, k, a.shape[1] // k, k, a.shape[2]).mean(axis=(1, 3)).astype(np.float32)

    image = np.random.default_rng(1).random((4, 6, 5), dtype=np.float32)
    out = passes.downsample(image, 2, ("R", "G", "B", "A", "error"), box=box)
    assert calls == [(4, 6, 5)]
    np.testing.assert_array_equal(out, box(image, 2))


def test_only_depth_may_hold_plus_infinity():
    names = ("R", "G", "B", "A", "Z", "instance")
    px = np.zeros((1, 4, 6), np.float32)
    px[0, 0, 4] = np.inf  # Z of a miss: allowed
    px[0, 1, 4] = -np.inf
    px[0, 2, 4] = np.nan
    px[0, 3, 5] = np.inf
    assert passes.bad_values(px, names).tolist() == [[False, True, True, True]]
    assert passes.bad_values(px[:, :1], None).tolist() == [[True]]  # no names: RGBA rules


def test_file_pixels_drop_the_error_estimate_only():
    names = ("R", "G", "B", "A", "error", "Z")
    px = np.arange(12, dtype=np.float32).reshape(1, 2, 6)
    np.testing.assert_array_equal(passes.file_pixels(px, names), px[..., [0, 1, 2, 3, 5]])
    rgba = px[..., :4]
    assert passes.file_pixels(rgba, ("R", "G", "B", "A")) is rgba
