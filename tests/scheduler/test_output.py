"""Frame output: pixels read back with OpenImageIO equal the input, files appear atomically
(rayfarm.scheduler.output on top of rayfarm.images, the one image writer)."""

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
        v = float(rgba[idx])
        expected[idx] = _srgb_code_reference(v) if idx[2] < 3 else int(math.floor(min(max(v, 0), 1) * 255 + 0.5))
    assert np.array_equal(pixels, expected)  # alpha kept as written: no premultiplication either way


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
    write_frame(_image(seed=2), tmp_path / "f", {})
    assert np.array_equal(read_exr(tmp_path / "f.exr"), _image(seed=2))
    assert len(list(tmp_path.iterdir())) == 2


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
    with pytest.raises(OutputError):
        write_frame(_image(seed=2), tmp_path / "frame", {})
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
