"""The one image writer (rayfarm.images): a write is verified before it is renamed into
place, and every failure (full disk, read-only filesystem, short or differing read-back,
fsync error) is an OutputError that leaves no temp file and no partial final file.

The full and read-only cases run on a small tmpfs (tests/scheduler/mounts.py), skipped
with the reason where mounting is not permitted.
"""

import ast
import errno
import os
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest

from rayfarm import images
from rayfarm.errors import OutputError
from rayfarm.kernels.stillio import write_still
from rayfarm.scheduler.output import write_frame
from tests.scheduler.mounts import PAGE, pages, small_tmpfs

REPO = Path(__file__).resolve().parents[2]


def _noisy(h=80, w=80, seed=1):
    """RGBA that compresses badly, so the files are tens of kilobytes."""
    rgba = np.random.default_rng(seed).random((h, w, 4)).astype(np.float32)
    rgba[..., 3] = 1.0
    return rgba


def _sizes(tmp_path, rgba, metadata):
    """(EXR bytes, PNG bytes) of ``rgba`` written with ``metadata``, measured on a normal disk."""
    exr, png = write_frame(rgba, tmp_path / "measure" / "frame", metadata)
    return exr.stat().st_size, png.stat().st_size


def _raw(path):
    """Pixels of a file in its own format, read with OpenImageIO directly."""
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)
    inp = oiio.ImageInput.open(str(path), config)
    assert inp is not None, oiio.geterror()
    try:
        return inp.read_image(inp.spec().format)
    finally:
        inp.close()


@pytest.fixture
def fs(tmp_path):
    """A 1 MiB tmpfs with an ``out`` directory."""
    with small_tmpfs(tmp_path / "mnt", 2**20) as mount:
        (mount.path / "out").mkdir()
        yield mount


def test_a_png_truncated_by_a_full_disk_is_caught_and_nothing_is_left(tmp_path, fs):
    # Room for the EXR and one page of the PNG: the PNG library reports success on a
    # truncated file (what issue 9 found); only the read-back sees it.
    rgba, meta = _noisy(), {"job": "j"}
    exr_bytes, png_bytes = _sizes(tmp_path, rgba, meta)
    assert png_bytes > PAGE  # so one page cannot hold it
    fs.fill(leave=pages(exr_bytes) + PAGE)
    with pytest.raises(OutputError, match=r"frame\.png: the written file failed its check.*disk full") as info:
        write_frame(rgba, fs.path / "out" / "frame", meta)
    assert "\n" not in str(info.value)  # one line for status and the CLI
    assert os.listdir(fs.path / "out") == []  # no truncated PNG, no EXR without its PNG, no temp


REPLACE = {"overwrite": True}  # the job's [output] options: these tests replace an older frame


def test_a_full_disk_keeps_the_previous_complete_files(tmp_path, fs):
    old = write_frame(_noisy(seed=1), fs.path / "out" / "frame", {})
    before = {p.name: p.read_bytes() for p in old}
    fs.fill(leave=0)
    with pytest.raises(OutputError, match="disk full|No space"):
        write_frame(_noisy(seed=2), fs.path / "out" / "frame", {}, REPLACE)
    assert {p.name: p.read_bytes() for p in (fs.path / "out").iterdir()} == before
    fs.unfill()
    write_frame(_noisy(seed=2), fs.path / "out" / "frame", {}, REPLACE)
    assert np.array_equal(images.read_exr(fs.path / "out" / "frame.exr"), _noisy(seed=2))


def test_a_read_only_filesystem_is_an_output_error_with_erofs_as_cause(fs):
    old = write_frame(_noisy(seed=1), fs.path / "out" / "frame", {})
    before = {p.name: p.read_bytes() for p in old}
    fs.remount("ro")
    try:
        with pytest.raises(OutputError, match="frame.exr.*Read-only") as info:
            write_frame(_noisy(seed=2), fs.path / "out" / "frame", {}, REPLACE)
        assert info.value.__cause__.errno == errno.EROFS
        with pytest.raises(OutputError, match="cannot create the output directory"):
            write_frame(_noisy(seed=2), fs.path / "new" / "frame", {})
        assert {p.name: p.read_bytes() for p in (fs.path / "out").iterdir()} == before
    finally:
        fs.remount("rw")
    write_frame(_noisy(seed=2), fs.path / "out" / "frame", {}, REPLACE)
    assert np.array_equal(images.read_exr(fs.path / "out" / "frame.exr"), _noisy(seed=2))


@pytest.mark.parametrize("name", ["still.png", "still.exr"])
def test_render_still_writes_through_the_safe_writer(tmp_path, fs, name):
    rgba = _noisy()
    path = write_still(rgba, tmp_path / name)
    expected = images.png_codes(rgba) if name.endswith(".png") else rgba
    assert np.array_equal(_raw(path), expected)
    fs.fill(leave=PAGE)
    with pytest.raises(OutputError, match=name):
        write_still(rgba, fs.path / "out" / name)
    assert os.listdir(fs.path / "out") == []


def _corrupt_after_writing(monkeypatch, corrupt):
    """Make each temp file pass through ``corrupt(path, image)`` after OpenImageIO wrote it."""
    real = images._write_image

    def write(path, image):
        real(path, image)
        corrupt(path, image)

    monkeypatch.setattr(images, "_write_image", write)


def test_a_short_file_is_caught_by_the_read_back(tmp_path, monkeypatch):
    def truncate(path, image):
        if path.suffix == ".exr":
            os.truncate(path, path.stat().st_size // 2)

    _corrupt_after_writing(monkeypatch, truncate)
    with pytest.raises(OutputError, match=r"frame\.exr: the written file failed its check"):
        write_frame(_noisy(), tmp_path / "frame", {})
    assert os.listdir(tmp_path) == []


def test_different_pixels_are_caught_by_the_read_back(tmp_path, monkeypatch):
    real = images._write_image

    def write_other_pixels(path, image):
        pixels = image.pixels.copy()
        pixels[3, 5, 1] = np.nextafter(pixels[3, 5, 1], np.float32(2)) if pixels.dtype == np.float32 else 7
        real(path, images.Image(image.path, pixels, image.attributes))

    monkeypatch.setattr(images, "_write_image", write_other_pixels)
    with pytest.raises(OutputError, match="pixels differ"):
        write_frame(_noisy(), tmp_path / "frame", {})
    assert os.listdir(tmp_path) == []


CHANNELS = ("Z", "R", "G", "B", "A", "N.X", "albedo.R")  # OpenImageIO reads these back as R, G, B, A, Z, ...


def _aov_image(path, exr):
    """An EXR image of seven named channels (not in the order they read back)."""
    pixels = np.random.default_rng(4).random((40, 30, len(CHANNELS))).astype(np.float32)
    return images.exr_image(pixels, path, channels=CHANNELS, exr=exr)


@pytest.mark.parametrize("exr", ["float", "half"])
def test_one_differing_value_in_a_named_channel_is_caught_by_the_read_back(tmp_path, monkeypatch, exr):
    real = images._write_image

    def write_other_pixels(path, image):
        pixels = image.pixels.copy()
        pixels[3, 5, 0] = np.nextafter(pixels[3, 5, 0], pixels.dtype.type(2))  # one ulp more Z
        real(path, images.Image(image.path, pixels, image.attributes, image.channels))

    images.write_images([_aov_image(tmp_path / "good.exr", exr)])  # the same image, unchanged, passes
    monkeypatch.setattr(images, "_write_image", write_other_pixels)
    with pytest.raises(OutputError, match="aov.exr: the written file failed its check: its pixels differ"):
        images.write_images([_aov_image(tmp_path / "aov.exr", exr)])
    assert os.listdir(tmp_path) == ["good.exr"]


def test_a_renamed_channel_is_caught_by_the_read_back(tmp_path, monkeypatch):
    real = images._write_image
    renamed = tuple("Y" if name == "Z" else name for name in CHANNELS)
    monkeypatch.setattr(images, "_write_image",
                        lambda path, image: real(path, images.Image(image.path, image.pixels, image.attributes, renamed)))
    with pytest.raises(OutputError, match="its channels are R, G, B, Y, A, N.X, albedo.R, expected Z, R, G"):
        images.write_images([_aov_image(tmp_path / "aov.exr", "half")])
    assert os.listdir(tmp_path) == []


def test_half_pixels_cannot_go_into_a_png(tmp_path):
    image = images.Image(tmp_path / "x.png", np.zeros((2, 2, 4), np.float16), {})
    with pytest.raises(OutputError, match="png files hold uint8 pixels, not float16"):
        images.write_images([image])
    assert os.listdir(tmp_path) == []


def test_a_wrong_header_is_caught_by_the_read_back(tmp_path, monkeypatch):
    real = images._write_image
    monkeypatch.setattr(images, "_write_image",
                        lambda path, image: real(path, images.Image(image.path, image.pixels[:-1], image.attributes)))
    with pytest.raises(OutputError, match="header says 80x79x4"):
        write_frame(_noisy(), tmp_path / "frame", {})
    assert os.listdir(tmp_path) == []


def test_a_failing_fsync_is_an_output_error(tmp_path, monkeypatch):
    def fsync(fd):
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(os, "fsync", fsync)
    with pytest.raises(OutputError, match="frame.exr: flushing .* Input/output error") as info:
        write_frame(_noisy(), tmp_path / "frame", {})
    assert info.value.__cause__.errno == errno.EIO
    assert os.listdir(tmp_path) == []


def test_nan_and_inf_pass_the_read_back(tmp_path):
    rgba = _noisy(4, 4)
    rgba[0, 0, 0], rgba[1, 1, 1], rgba[2, 2, 2] = np.nan, np.inf, -0.0
    exr, _ = write_frame(rgba, tmp_path / "frame", {})
    assert np.array_equal(images.read_exr(exr).view(np.uint32), rgba.view(np.uint32))


def test_an_unknown_suffix_writes_nothing(tmp_path):
    with pytest.raises(OutputError, match="only .exr, .png"):
        images.write_images([images.exr_image(_noisy(2, 2), tmp_path / "a.exr"),
                             images.exr_image(_noisy(2, 2), tmp_path / "b.tif")])
    assert os.listdir(tmp_path) == []


def _imports(path: Path) -> set:
    """Every module a Python file imports (absolute names)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            names |= {f"{node.module}.{a.name}" for a in node.names}
    return names


def test_kernels_workers_and_images_do_not_import_the_scheduler():
    files = sorted((REPO / "rayfarm" / "kernels").rglob("*.py")) + sorted((REPO / "rayfarm" / "worker").rglob("*.py"))
    files.append(REPO / "rayfarm" / "images.py")
    offenders = {str(f.relative_to(REPO)): sorted(n for n in _imports(f) if n.startswith("rayfarm.scheduler"))
                 for f in files}
    assert {f: n for f, n in offenders.items() if n} == {}
    image_deps = {n for n in _imports(REPO / "rayfarm" / "images.py") if n.startswith("rayfarm")}
    assert image_deps <= {"rayfarm.errors", "rayfarm.errors.OutputError"}
