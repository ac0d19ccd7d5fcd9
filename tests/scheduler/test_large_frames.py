"""Large frames (issue 11, case 6): the writer and the assembly hold a frame once.

The sRGB encode and the read-back run in strips (rayfarm.images.STRIP_VALUES) and give
exactly the whole-frame results; the scheduler fetches tile results in batches
(service.tile_results_in_batches) and the frames stay the single-process render.
bench/extremes/size.py measures the same at 16384 x 16384.
"""

import math

import numpy as np
import pytest

from rayfarm import images
from rayfarm import queue as q
from rayfarm.errors import OutputError
from rayfarm.scheduler import service
from rayfarm.scheduler.output import read_exr, read_png, write_frame
from tests.scheduler.farm_helpers import StandInRenderer, connect, make_job, run_farm, standin_reference


def _image(h=37, w=23, seed=5):
    """RGBA below, inside and above [0, 1], with NaN and infinities."""
    rgba = np.random.default_rng(seed).uniform(-0.2, 1.3, size=(h, w, 4)).astype(np.float32)
    rgba[0, 0] = [np.nan, np.inf, -np.inf, 0.0031308]
    rgba[-1, -1] = [-0.0, 1e-40, 0.5, np.nan]
    return rgba


def _vm(field: str) -> int:
    """This process's /proc/self/status memory field in bytes."""
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) * 1024 for line in f if line.startswith(field + ":"))


def _peak_above_rss(fn) -> int:
    """Bytes ``fn()`` took at its peak above the RSS before it (VmHWM reset by clear_refs)."""
    rss = _vm("VmRSS")
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")
    fn()
    return _vm("VmHWM") - rss


def _code(v: float) -> int:
    """Independent scalar sRGB code (IEC 61966-2-1), NaN as 0, clamped, round half up."""
    v = 0.0 if math.isnan(v) else min(max(v, 0.0), 1.0)
    e = 12.92 * v if v <= 0.0031308 else 1.055 * v ** (1.0 / 2.4) - 0.055
    return int(math.floor(e * 255.0 + 0.5))


@pytest.mark.parametrize("strip_values", [1, 23 * 4, 5 * 23 * 4 + 7, 10**9])
def test_the_srgb_encode_in_strips_is_the_whole_frame_encode(monkeypatch, strip_values):
    rgba = _image()
    monkeypatch.setattr(images, "STRIP_VALUES", strip_values)
    codes = images.encode_srgb8(rgba)
    expected = np.empty(rgba.shape, np.uint8)
    for idx in np.ndindex(rgba.shape):
        v = float(rgba[idx])
        expected[idx] = _code(v) if idx[2] < 3 else int(math.floor((0.0 if math.isnan(v) else min(max(v, 0), 1))
                                                                   * 255 + 0.5))
    assert codes.dtype == np.uint8 and np.array_equal(codes, expected)


def test_the_float32_srgb_table_is_the_float64_curve_at_every_boundary_and_bucket_edge():
    """The table (rayfarm.images._srgb_table) against the float64 curve: every value of
    the 255 buckets that hold a code boundary, and both ends of every other bucket (the
    codes between follow, the curve being monotone; all 1.07e9 float32 values in [0, 1]
    were checked once when the table was written). At each boundary the independent
    scalar reference agrees too."""
    codes, whole = images._srgb_table()
    shift = images.SRGB_BUCKET_BITS
    split = np.flatnonzero(~whole).astype(np.uint32)
    assert len(split) == 255  # one bucket per code boundary, codes 1 .. 255
    inside = ((split[:, None] << np.uint32(shift)) | np.arange(1 << shift, dtype=np.uint32)).ravel()
    first = np.arange(len(whole), dtype=np.uint32) << np.uint32(shift)
    last = first | np.uint32((1 << shift) - 1)
    v = np.concatenate([inside, first, first + np.uint32(1), last - np.uint32(1), last]).view(np.float32)
    v = v[v <= 1.0]
    got = images._srgb_codes_float32(v)
    assert np.array_equal(got, images._srgb_code(v.astype(np.float64)).astype(np.uint8))
    steps = inside.view(np.float32).reshape(255, -1)
    step_codes = images._srgb_codes_float32(steps)
    for row, row_codes in zip(steps, step_codes):
        j = int(np.argmax(np.diff(row_codes.astype(int)) > 0))
        assert [_code(float(row[j])), _code(float(row[j + 1]))] == [int(row_codes[j]), int(row_codes[j + 1])]


def test_encode_keeps_other_shapes():
    one = images.encode_srgb8(np.array([0.5, 0.18, 0.0, 1.0]))
    assert one.tolist() == [188, 118, 0, 255]
    assert images.encode_srgb8(np.zeros((0, 4), np.float32)).shape == (0, 4)


def test_a_frame_verified_in_many_strips_reads_back_exactly(tmp_path, monkeypatch):
    monkeypatch.setattr(images, "STRIP_VALUES", 3 * 23 * 4)  # 3 rows a strip: 13 strips
    rgba = _image()
    exr, png = write_frame(rgba, tmp_path / "frame", {})
    assert np.array_equal(read_exr(exr).view(np.uint32), rgba.view(np.uint32))
    assert np.array_equal(read_png(png), images.png_codes(rgba))


def test_a_difference_in_the_last_strip_is_caught(tmp_path, monkeypatch):
    monkeypatch.setattr(images, "STRIP_VALUES", 3 * 23 * 4)
    real = images._write_image

    def write_other_last_row(path, image):
        pixels = image.pixels.copy()
        pixels[-1, 3, 1] = 1.0 if pixels.dtype == np.float32 else 7
        real(path, images.Image(image.path, pixels, image.attributes))

    monkeypatch.setattr(images, "_write_image", write_other_last_row)
    with pytest.raises(OutputError, match="pixels differ"):
        write_frame(_image(), tmp_path / "frame", {})
    assert list(tmp_path.iterdir()) == []


def test_writing_a_2048_square_frame_takes_well_under_two_frames_more(tmp_path):
    """The write's own peak above the frame: the 8-bit codes (1/4 frame), a few strips and
    OpenImageIO's buffers (measured ~0.8 frame here, ~0.6 at 4096^2). Before the strips,
    the float64 encode and the full read-back took ~8.5 frames."""
    write_frame(np.zeros((8, 8, 4), np.float32), tmp_path / "warm", {})  # OpenImageIO's plugins loaded
    n = 2048
    rgba = np.zeros((n, n, 4), np.float32)
    rgba[..., 3] = 1.0
    rgba[n // 3 : n // 2, n // 4 : n // 2, :3] = 0.4
    extra = _peak_above_rss(lambda: write_frame(rgba, tmp_path / "big", {}))
    mib = 2**20
    assert extra <= 1.5 * rgba.nbytes, f"the write took {extra / mib:.0f} MiB over a {rgba.nbytes / mib:.0f} MiB frame"


def test_tile_results_come_in_batches_in_order(redis_url, tmp_path):
    farm = q.FarmQueue(connect(redis_url))
    ids = [q.tile_id(1, i) for i in range(40)]
    for i in range(0, 40, 3):  # every third stored, the others missing
        farm.r.set(q.tile_result_key("j", ids[i]), f"blob{i}".encode())
    calls = []
    real = farm.tile_results
    farm.tile_results = lambda job, tids: calls.append(len(tids)) or real(job, tids)
    got = list(service.tile_results_in_batches(farm, "j", ids, batch=16))
    assert got == real("j", ids) and calls == [16, 16, 8]


def test_a_frame_of_many_tiles_assembles_from_batches(redis_url, tmp_path, monkeypatch):
    """30 tiles a frame, fetched 4 at a time: the frame is the single-process render."""
    from rayfarm.scheduler.submit import submit_job

    monkeypatch.setattr(service, "TILE_FETCH_BATCH", 4)
    sizes = []
    real = q.FarmQueue.tile_results
    monkeypatch.setattr(q.FarmQueue, "tile_results", lambda self, job, tids: sizes.append(len(tids)) or
                        real(self, job, tids))
    farm = q.FarmQueue(connect(redis_url))
    job = make_job(tmp_path, frames="1", width=48, height=40, tile=8)
    job_id = submit_job(farm, job)
    run_farm(redis_url, [job_id], [StandInRenderer()], tmp_path)
    assert farm.state(job_id) == q.DONE
    assert sizes == [4] * 7 + [2]
    got = np.load(tmp_path / "out" / "t" / "f_0001.npy")
    np.testing.assert_array_equal(got, standin_reference(farm.job(job_id), 1))
