"""Frame output: pixels read back with OpenImageIO equal the input, files appear atomically
(rayfarm.scheduler.output on top of rayfarm.images, the one image writer)."""

import errno
import json
import math
import os
import subprocess
import sys
import textwrap

import numpy as np
import OpenImageIO as oiio
import pytest

from rayfarm import images
from rayfarm.errors import OutputError
from rayfarm.scheduler import output
from rayfarm.scheduler.output import decode_srgb8, encode_srgb8, read_exr, write_frame, write_png


def _image(h=9, w=13, seed=3):
    """Linear RGBA with values below, inside and above [0, 1], and partial alpha."""
    rng = np.random.default_rng(seed)
    rgba = rng.uniform(-0.2, 1.3, size=(h, w, 4)).astype(np.float32)
    rgba[..., 3] = rng.uniform(0, 1, size=(h, w))
    rgba[0, 0] = [0.0, 0.0031308, 0.5, 1.0]
    rgba[0, 1] = [1e-40, 3.0e38, -0.0, 0.25]  # a denormal, a huge value, negative zero
    return rgba


def _srgb_code_reference(v: float) -> int:
    """Independent scalar sRGB encode (IEC 61966-2-1), clamped, round half up."""
    v = 0.0 if math.isnan(v) else min(max(v, 0.0), 1.0)
    e = 12.92 * v if v <= 0.0031308 else 1.055 * v ** (1.0 / 2.4) - 0.055
    return int(math.floor(e * 255.0 + 0.5))


def _raw_oiio(path, unassociated=True):
    """(spec, pixels) read with OpenImageIO directly, in the file's own format."""
    config = oiio.ImageSpec()
    if unassociated:
        config.attribute("oiio:UnassociatedAlpha", 1)
    inp = oiio.ImageInput.open(str(path), config)
    assert inp is not None, oiio.geterror()
    spec = inp.spec()
    pixels = inp.read_image(spec.format)
    inp.close()
    return spec, pixels


def test_exr_is_float32_and_exact(tmp_path):
    rgba = _image()
    exr, png = write_frame(rgba, tmp_path / "f" / "frame_0001", {})
    assert exr == tmp_path / "f" / "frame_0001.exr" and png == tmp_path / "f" / "frame_0001.png"
    spec, pixels = _raw_oiio(exr)
    assert spec.format == oiio.FLOAT  # full float, not half
    assert (spec.width, spec.height, spec.nchannels) == (13, 9, 4)
    assert list(spec.channelnames) == ["R", "G", "B", "A"]
    assert pixels.dtype == np.float32
    assert np.array_equal(pixels.view(np.uint32), rgba.view(np.uint32))  # bit-identical, -0.0 included
    assert np.array_equal(read_exr(exr), rgba)


def test_exr_keeps_inf_and_nan(tmp_path):
    rgba = np.zeros((2, 2, 4), np.float32)
    rgba[0, 0, 0], rgba[0, 1, 1] = np.inf, np.nan
    exr, png = write_frame(rgba, tmp_path / "x", {})
    assert np.array_equal(read_exr(exr), rgba, equal_nan=True)
    assert _raw_oiio(png)[1][0, 0, 0] == 255 and _raw_oiio(png)[1][0, 1, 1] == 0  # clamped; NaN -> 0


def test_png_equals_an_independent_float64_srgb_encode(tmp_path):
    rgba = _image()
    _, png = write_frame(rgba, tmp_path / "frame", {})
    spec, pixels = _raw_oiio(png)
    assert spec.format == oiio.UINT8 and spec.nchannels == 4
    expected = np.empty(rgba.shape, np.uint8)
    for idx in np.ndindex(rgba.shape):
        v, a = float(rgba[idx]), float(rgba[idx[:2] + (3,)])
        if idx[2] < 3 and 0.0 < a < 1.0:  # the frame is premultiplied; PNG's alpha is straight
            with np.errstate(over="ignore"):  # a tiny alpha overflows to inf, which encodes as 255
                v = float(np.float32(rgba[idx]) / np.float32(a))
        expected[idx] = _srgb_code_reference(v) if idx[2] < 3 else int(math.floor(min(max(v, 0), 1) * 255 + 0.5))
    assert np.array_equal(pixels, expected)  # alpha kept as written; colour divided by it where partial


@pytest.mark.parametrize("linear, code", [(0.0, 0), (1.0, 255), (0.5, 188), (0.18, 118), (0.0031308, 10), (0.001, 3)])
def test_known_srgb_codes(linear, code):
    # 0.5 -> 0.7354 * 255 = 187.5 -> 188; 0.18 -> 0.4614 -> 117.6 -> 118; 0.001 -> 12.92e-3 * 255 = 3.29.
    assert encode_srgb8(np.array([[[linear, linear, linear, 1.0]]]))[0, 0, 0] == code


def test_decode_inverts_encode_for_every_code():
    codes = np.arange(256, dtype=np.uint8).reshape(1, 256, 1).repeat(4, axis=2)
    assert np.array_equal(encode_srgb8(decode_srgb8(codes)), codes)


def test_metadata_is_in_both_headers(tmp_path):
    settings = {"width": 13, "ao_radius": float("inf"), "sampler": "ring"}
    meta = {"settings": settings, "seconds": 1.25, "job": "orbit", "frame": 7}
    exr, png = write_frame(_image(), tmp_path / "frame", meta)
    for path in (exr, png):
        spec, _ = _raw_oiio(path)
        assert spec.get_string_attribute("rayfarm:job") == "orbit"
        assert json.loads(spec.get_string_attribute("rayfarm:settings")) == {"width": 13, "ao_radius": "inf", "sampler": "ring"}
        assert spec.get_string_attribute("rayfarm:seconds") == "1.25"
        assert spec.get_string_attribute("rayfarm:frame") == "7"
    assert output.read_attributes(exr)["job"] == "orbit"
    assert _raw_oiio(exr)[0].get_string_attribute("compression") == "zip"


def test_prefixed_keys_are_not_prefixed_twice(tmp_path):
    exr, _ = write_frame(_image(), tmp_path / "frame", {"rayfarm:job": "a", "seconds": 2})
    names = {p.name for p in _raw_oiio(exr)[0].extra_attribs}
    assert {"rayfarm:job", "rayfarm:seconds"} <= names and not any(n.startswith("rayfarm:rayfarm:") for n in names)


def test_bad_metadata_key_is_refused_before_writing(tmp_path):
    with pytest.raises(ValueError):
        write_frame(_image(), tmp_path / "frame", {"bad key!": 1})
    assert list(tmp_path.iterdir()) == []


def test_no_temp_files_are_left(tmp_path):
    write_frame(_image(), tmp_path / "a" / "b" / "frame_0002", {"x": 1})
    assert sorted(p.name for p in (tmp_path / "a" / "b").iterdir()) == ["frame_0002.exr", "frame_0002.png"]


def test_overwrite_replaces_both_files(tmp_path):
    write_frame(_image(seed=1), tmp_path / "f", {})
    write_frame(_image(seed=2), tmp_path / "f", {}, {"overwrite": True})
    assert np.array_equal(read_exr(tmp_path / "f.exr"), _image(seed=2))
    assert len(list(tmp_path.iterdir())) == 2


def test_without_overwrite_existing_files_stay_byte_identical(tmp_path):
    write_frame(_image(seed=1), tmp_path / "f", {})
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    with pytest.raises(OutputError, match=r"f\.exr, .*f\.png already exist; pass --overwrite") as info:
        write_frame(_image(seed=2), tmp_path / "f", {})
    assert info.value.exit_code == 7 and "\n" not in str(info.value)
    assert info.value.__cause__.errno == errno.EEXIST  # what the scheduler treats as permanent
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before  # no temp left either


def test_a_png_alone_in_the_way_is_refused_too(tmp_path):
    (tmp_path / "f.png").write_bytes(b"someone else's")
    with pytest.raises(OutputError, match=r"f\.png already exists"):
        write_frame(_image(), tmp_path / "f", {})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.png"]  # no EXR without its PNG


def test_a_file_appearing_after_the_check_is_not_clobbered(tmp_path, monkeypatch):
    # Between the up-front check and the rename another writer puts its PNG in place:
    # the final link must fail on it, and the EXR this call had placed goes again.
    real = images.verify_image

    def verify_then_race(path, image):
        real(path, image)
        if image.path.suffix == ".png":
            image.path.write_bytes(b"the other writer's")

    monkeypatch.setattr(images, "verify_image", verify_then_race)
    with pytest.raises(OutputError, match=r"f\.png already exists"):
        write_frame(_image(), tmp_path / "f", {})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.png"]
    assert (tmp_path / "f.png").read_bytes() == b"the other writer's"


def test_failure_mid_write_leaves_no_partial_output(tmp_path, monkeypatch):
    real = images._write_image
    calls = []

    def fail_on_png(path, *args):
        calls.append(path)
        if path.suffix == ".png":
            real(path, *args)  # the PNG temp is fully written, then the "disk" fails
            raise OutputError("simulated failure")
        return real(path, *args)

    monkeypatch.setattr(images, "_write_image", fail_on_png)
    with pytest.raises(OutputError, match="simulated"):
        write_frame(_image(), tmp_path / "frame", {})
    assert len(calls) == 2
    assert list(tmp_path.iterdir()) == []  # neither final file, no temp files


def test_failure_keeps_the_previous_good_files(tmp_path, monkeypatch):
    write_frame(_image(seed=1), tmp_path / "frame", {})
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}

    def boom(path, *args):
        path.write_bytes(b"partial")  # a half-written temp file
        raise OutputError("simulated failure")

    monkeypatch.setattr(images, "_write_image", boom)
    with pytest.raises(OutputError, match="simulated"):
        write_frame(_image(seed=2), tmp_path / "frame", {}, {"overwrite": True})
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before


def test_a_killed_process_leaves_no_final_file(tmp_path):
    # The process dies (os._exit, like kill -9) after the EXR temp is complete.
    script = textwrap.dedent(f"""
        import os, numpy as np
        from rayfarm import images
        from rayfarm.scheduler import output
        real = images._write_image
        def write_then_die(path, *args):
            real(path, *args)
            os._exit(9)
        images._write_image = write_then_die
        output.write_frame(np.ones((4, 4, 4), np.float32), {str(tmp_path / 'frame')!r}, {{}})
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, timeout=60)
    assert proc.returncode == 9, proc.stderr.decode()
    names = [p.name for p in tmp_path.iterdir()]
    assert "frame.exr" not in names and "frame.png" not in names
    assert all(n.startswith(".frame.") and ".tmp." in n for n in names)  # only a hidden temp


def test_openimageio_failure_is_a_clear_error(tmp_path):
    (tmp_path / "file").write_text("not a directory")
    with pytest.raises(OutputError, match="cannot create the output directory"):
        write_frame(_image(), tmp_path / "file" / "frame", {})
    with pytest.raises(OutputError, match="OpenImageIO cannot read"):
        read_exr(tmp_path / "file")


def test_openimageio_open_failure_is_an_output_error(tmp_path, monkeypatch):
    # Point the temp file into a directory that does not exist (and skip our own create, which
    # would fail first with the OSError): OpenImageIO's own open() fails.
    real_temp = images._temp_path
    monkeypatch.setattr(images, "_temp_path", lambda final: real_temp(final.parent / "gone" / final.name))
    monkeypatch.setattr(images, "_create_temp", lambda path, final: None)
    with pytest.raises(OutputError, match="OpenImageIO could not open"):
        write_frame(_image(), tmp_path / "frame", {})
    assert list(tmp_path.iterdir()) == []


def test_an_uncreatable_temp_file_is_an_output_error_with_the_os_error_as_cause(tmp_path, monkeypatch):
    real_temp = images._temp_path
    monkeypatch.setattr(images, "_temp_path", lambda final: real_temp(final.parent / "gone" / final.name))
    with pytest.raises(OutputError, match="cannot write .*frame.exr: creating") as info:
        write_frame(_image(), tmp_path / "frame", {})
    assert isinstance(info.value.__cause__, FileNotFoundError)
    assert list(tmp_path.iterdir()) == []


def test_long_names_work_and_too_long_names_fail_cleanly(tmp_path):
    write_frame(_image(), tmp_path / ("f" * 250), {})  # 254 bytes with ".exr": allowed
    assert sorted(len(p.name) for p in tmp_path.iterdir()) == [254, 254]
    with pytest.raises(OutputError, match="cannot write"):
        write_frame(_image(), tmp_path / ("g" * 252), {})  # 256 bytes: over the limit
    assert sorted(len(p.name) for p in tmp_path.iterdir()) == [254, 254]


@pytest.mark.parametrize("bad", [np.zeros((4, 4, 3), np.float32), np.zeros((4, 4), np.float32),
                                 np.zeros((0, 4, 4), np.float32), np.zeros((4, 4, 4), np.uint8)])
def test_bad_arrays_are_refused(tmp_path, bad):
    with pytest.raises(ValueError):
        write_frame(bad, tmp_path / "frame", {})
    assert list(tmp_path.iterdir()) == []


def test_float64_input_is_written_as_float32(tmp_path):
    rgba = _image().astype(np.float64)
    exr, _ = write_frame(rgba, tmp_path / "frame", {})
    assert np.array_equal(read_exr(exr), rgba.astype(np.float32))


def test_write_png_is_byte_exact(tmp_path):
    rng = np.random.default_rng(5)
    rgb = rng.integers(0, 256, size=(5, 6, 3), dtype=np.uint8)
    path = write_png(rgb, tmp_path / "s" / "sheet.png")
    spec, pixels = _raw_oiio(path)
    assert spec.format == oiio.UINT8 and np.array_equal(pixels, rgb)
    assert os.listdir(tmp_path / "s") == ["sheet.png"]


# --- colour tags, half precision, named channels (issue 13) ----------------------------------

# ITU-R BT.709 primaries and the D65 white point (CIE 1931 xy), as the EXR attribute orders
# them: red, green, blue, white.
BT709_D65 = (0.64, 0.33, 0.30, 0.60, 0.15, 0.06, 0.3127, 0.3290)


def test_exr_is_tagged_rec709_d65_linear_and_png_srgb(tmp_path):
    exr, png = write_frame(_image(), tmp_path / "frame", {"job": "j"})
    spec, _ = _raw_oiio(exr)
    chroma = spec.getattribute("chromaticities")
    assert chroma is not None and np.allclose(chroma, BT709_D65, atol=1e-6)
    space = spec.get_string_attribute("oiio:ColorSpace")
    assert space == "lin_rec709_scene" and spec.get_string_attribute("colorInteropID") == space
    colors = oiio.ColorConfig()
    assert colors.equivalent(space, "lin_rec709") and not colors.equivalent(space, "srgb_tx")
    png_space = _raw_oiio(png)[0].get_string_attribute("oiio:ColorSpace")
    assert colors.equivalent(png_space, "sRGB") and not colors.equivalent(png_space, "lin_rec709")


@pytest.mark.parametrize("exr, pixel_type", [("float", oiio.FLOAT), ("half", oiio.HALF)])
def test_the_exr_option_picks_the_stored_pixel_type(tmp_path, exr, pixel_type):
    exr_path, png = write_frame(_image(), tmp_path / "frame", {}, {"exr": exr})
    spec, _ = _raw_oiio(exr_path)
    assert spec.format == pixel_type and spec.channelformats in ((), (pixel_type,) * 4)
    assert _raw_oiio(png)[0].format == oiio.UINT8  # the PNG is 8-bit either way


def test_half_pixels_are_the_float16_rounding_of_the_input(tmp_path):
    rgba = np.random.default_rng(8).uniform(-2.0, 300.0, size=(9, 13, 4)).astype(np.float32)
    rgba[0, 0] = [0.1, 1 / 3, 3e-8, 1e-8]  # rounds; the smallest subnormal; below half of it: 0
    rgba[0, 1] = [-0.0, np.inf, np.nan, 65504.0]
    exr, _ = write_frame(rgba, tmp_path / "frame", {}, {"exr": "half"})
    spec, pixels = _raw_oiio(exr)
    assert spec.format == oiio.HALF and pixels.dtype == np.float16
    expected = rgba.astype(np.float16)
    assert np.array_equal(pixels.view(np.uint16)[~np.isnan(expected)], expected.view(np.uint16)[~np.isnan(expected)])
    assert np.isnan(pixels[0, 1, 2])
    # by hand: 0.1 is 0x2E66 (0.0999755859375), 1/3 is 0x3555, 3e-8 the subnormal 2^-24, 1e-8 zero
    assert list(pixels[0, 0].view(np.uint16)) == [0x2E66, 0x3555, 0x0001, 0x0000]
    assert read_exr(exr)[0, 0, 0] == np.float32(0.0999755859375)


def test_values_beyond_the_half_range_are_clamped_with_a_warning(tmp_path, caplog):
    rgba = np.ones((2, 3, 4), np.float32)
    rgba[0, 0, :3] = [70000.0, -1e9, 65519.0]  # over, far under; 65519 would round to 65504 anyway
    rgba[0, 1, :3] = [65520.0, np.inf, -np.inf]  # 65520 would round to inf; infinities stay
    with caplog.at_level("WARNING", logger="rayfarm.images"):
        exr, _ = write_frame(rgba, tmp_path / "frame", {}, {"exr": "half"})
    _, pixels = _raw_oiio(exr)
    assert list(pixels[0, 0, :3]) == [65504.0, -65504.0, 65504.0]
    assert pixels[0, 1, 0] == 65504.0 and pixels[0, 1, 1] == np.inf and pixels[0, 1, 2] == -np.inf
    assert _raw_oiio(exr)[0].get_string_attribute("rayfarm:half_clamped") == "4"
    assert "4 value(s) beyond half's range clamped" in caplog.text and "frame.exr" in caplog.text


def test_in_range_half_frames_carry_no_clamp_note(tmp_path):
    rgba = np.clip(_image(), -65504.0, 65504.0)  # _image holds 3e38
    exr, _ = write_frame(rgba, tmp_path / "frame", {}, {"exr": "half"})
    assert "rayfarm:half_clamped" not in {p.name for p in _raw_oiio(exr)[0].extra_attribs}


AOV_CHANNELS = ("R", "G", "B", "A", "Z", "N.X", "N.Y", "N.Z", "albedo.R", "albedo.G", "albedo.B")


@pytest.mark.parametrize("exr", ["float", "half"])
@pytest.mark.parametrize("names", [AOV_CHANNELS, ("Z", "albedo.B", "R", "G", "B", "A", "N.X")])
def test_named_channels_read_back_by_name(tmp_path, names, exr):
    pixels = np.random.default_rng(len(names)).uniform(-1, 5, size=(6, 5, len(names))).astype(np.float32)
    image = images.exr_image(pixels, tmp_path / "aov.exr", {"job": "j"}, channels=names, exr=exr)
    images.write_images([image])
    spec, stored = _raw_oiio(tmp_path / "aov.exr")
    found = list(spec.channelnames)
    assert sorted(found) == sorted(names) and spec.nchannels == len(names)
    assert spec.format == (oiio.HALF if exr == "half" else oiio.FLOAT)
    assert found[spec.alpha_channel] == "A" and found[spec.z_channel] == "Z"
    want = pixels.astype(np.float16) if exr == "half" else pixels
    for i, name in enumerate(names):
        assert np.array_equal(stored[..., found.index(name)], want[..., i]), name
    assert spec.get_string_attribute("rayfarm:job") == "j"
    assert np.allclose(spec.getattribute("chromaticities"), BT709_D65, atol=1e-6)
    by_name = images.read_channels(tmp_path / "aov.exr")
    assert list(by_name) == found and np.array_equal(by_name["N.X"], want[..., names.index("N.X")].astype(np.float32))


@pytest.mark.parametrize("names, n", [(("R", "G", "B"), 4), (("R", "R", "B", "A"), 4), (("R", "", "B", "A"), 4)])
def test_channel_names_must_fit_the_pixels(tmp_path, names, n):
    with pytest.raises(ValueError):
        images.exr_image(np.zeros((2, 2, n), np.float32), tmp_path / "x.exr", channels=names)


def test_an_unknown_exr_precision_is_refused(tmp_path):
    with pytest.raises(ValueError, match="float, half"):
        images.exr_image(np.zeros((2, 2, 4), np.float32), tmp_path / "x.exr", exr="double")


def test_png_colour_is_unpremultiplied_where_alpha_is_partial(tmp_path):
    """EXR colour is premultiplied (a silhouette's edge pixel: colour x coverage); PNG's
    alpha is straight, so the PNG holds colour / alpha there. Read back raw with
    OpenImageIO, codes from the sRGB formula written out here."""
    import OpenImageIO as oiio

    def code(v):
        c = v * 12.92 if v <= 0.0031308 else 1.055 * v ** (1 / 2.4) - 0.055
        return int(np.floor(c * 255 + 0.5))

    rgba = np.array([[[0.25, 0.1, 0.05, 0.5], [0.6, 0.3, 0.2, 1.0], [0.2, 0.4, 0.6, 0.0]]], np.float32)
    write_frame(rgba, tmp_path / "edge")
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)  # the codes as stored, not premultiplied on read
    inp = oiio.ImageInput.open(str(tmp_path / "edge.png"), config)
    codes = inp.read_image(oiio.UINT8)
    inp.close()
    assert codes[0, 0].tolist() == [code(0.5), code(0.2), code(0.1), 128]  # straight colour of the edge pixel
    assert codes[0, 1].tolist() == [code(0.6), code(0.3), code(0.2), 255]  # opaque: as it is
    assert codes[0, 2].tolist() == [code(0.2), code(0.4), code(0.6), 0]  # alpha 0: the background colour kept
    np.testing.assert_array_equal(read_exr(tmp_path / "edge.exr"), rgba)  # the EXR stays premultiplied
