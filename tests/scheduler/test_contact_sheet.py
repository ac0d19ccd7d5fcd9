"""Contact sheet: layout, linear-light box downscale and ordering, checked cell by cell."""

import math

import numpy as np
import OpenImageIO as oiio
import pytest

from rayfarm.scheduler.contact_sheet import box_downscale, contact_sheet_path, write_contact_sheet
from rayfarm.scheduler.output import write_png


def _read_rgb(path):
    inp = oiio.ImageInput.open(str(path))
    spec = inp.spec()
    pixels = inp.read_image(oiio.UINT8)
    inp.close()
    return spec, pixels


def _frames(tmp_path, colours, h=6, w=8, alpha=False):
    """PNG frames of constant sRGB codes."""
    paths = []
    for i, colour in enumerate(colours):
        pixels = np.empty((h, w, 4 if alpha else 3), np.uint8)
        pixels[...] = list(colour) + ([77] if alpha else [])
        paths.append(write_png(pixels, tmp_path / f"frame_{i:04d}.png"))
    return paths


COLOURS = [(255, 0, 0), (0, 255, 0), (0, 0, 255), (200, 100, 50), (1, 2, 3)]


def test_grid_layout_order_gaps_and_empty_cells(tmp_path):
    paths = _frames(tmp_path, COLOURS)
    sheet = write_contact_sheet(paths, tmp_path / "sheet.png", columns=3, thumb_width=4, gap=1, background=(10, 20, 30))
    spec, px = _read_rgb(sheet)
    # 8x6 frames shrink by 2 to 4x3; 3 columns x 2 rows with 1-pixel gaps.
    assert (spec.width, spec.height, spec.nchannels) == (3 * 4 + 4 * 1, 2 * 3 + 3 * 1, 3)
    for i in range(6):
        r, c = divmod(i, 3)
        cell = px[1 + r * 4 : 1 + r * 4 + 3, 1 + c * 5 : 1 + c * 5 + 4]
        expected = COLOURS[i] if i < len(COLOURS) else (10, 20, 30)  # cell 6 is empty
        assert np.all(cell == expected), (i, cell[0, 0])
    gaps = np.ones(px.shape[:2], bool)
    for i in range(6):
        r, c = divmod(i, 3)
        gaps[1 + r * 4 : 4 + r * 4, 1 + c * 5 : 5 + c * 5] = False
    assert np.all(px[gaps] == (10, 20, 30))


def test_downscale_averages_in_linear_light(tmp_path):
    # A 1-pixel black/white checkerboard is 50 % linear grey: code 188, not 128.
    checker = np.zeros((4, 4, 3), np.uint8)
    checker[(np.indices((4, 4)).sum(axis=0) % 2) == 0] = 255
    path = write_png(checker, tmp_path / "checker.png")
    sheet = write_contact_sheet([path], tmp_path / "sheet.png", columns=1, thumb_width=2, gap=0)
    _, px = _read_rgb(sheet)
    assert px.shape == (2, 2, 3)
    assert np.all(px == 188)


def test_downscale_of_a_ramp_matches_a_hand_computed_mean(tmp_path):
    codes = np.array([[0, 64], [128, 255]], np.uint8)
    img = np.repeat(codes[:, :, None], 3, axis=2)
    path = write_png(img, tmp_path / "ramp.png")
    _, px = _read_rgb(write_contact_sheet([path], tmp_path / "s.png", columns=1, thumb_width=1, gap=0))

    def lin(c):
        v = c / 255.0
        return v / 12.92 if v <= 0.04045 else ((v + 0.055) / 1.055) ** 2.4

    mean = sum(lin(int(c)) for c in codes.flat) / 4
    code = math.floor((1.055 * mean ** (1 / 2.4) - 0.055) * 255 + 0.5)
    assert px.shape == (1, 1, 3) and np.all(px == code)


def test_factor_is_the_smallest_that_fits_and_edges_are_cropped(tmp_path):
    paths = _frames(tmp_path, [(9, 9, 9)], h=7, w=11)
    # ceil(11 / 4) = 3: thumbnails are 11 // 3 = 3 wide and 7 // 3 = 2 high.
    _, px = _read_rgb(write_contact_sheet(paths, tmp_path / "s.png", columns=4, thumb_width=4, gap=0))
    assert px.shape == (2, 3, 3)


def test_rgba_frames_give_an_opaque_sheet(tmp_path):
    paths = _frames(tmp_path, COLOURS[:2], alpha=True)
    spec, px = _read_rgb(write_contact_sheet(paths, tmp_path / "s.png", columns=2, thumb_width=8, gap=0))
    assert spec.nchannels == 3
    assert np.all(px[:, :8] == COLOURS[0]) and np.all(px[:, 8:] == COLOURS[1])


def test_box_downscale_is_the_block_mean():
    rng = np.random.default_rng(1)
    img = rng.random((6, 9, 2))
    out = box_downscale(img, 3)
    for y in range(2):
        for x in range(3):
            assert np.allclose(out[y, x], img[3 * y : 3 * y + 3, 3 * x : 3 * x + 3].reshape(9, 2).mean(axis=0))


def test_bad_inputs(tmp_path):
    with pytest.raises(ValueError):
        write_contact_sheet([], tmp_path / "s.png")
    a = _frames(tmp_path / "a", [(1, 1, 1)], h=6, w=8)
    b = _frames(tmp_path / "b", [(1, 1, 1)], h=4, w=8)
    with pytest.raises(ValueError, match="differ in size"):
        write_contact_sheet(a + b, tmp_path / "s.png")
    assert not (tmp_path / "s.png").exists()


def test_sheet_path_is_beside_the_frames(tmp_path):
    from rayfarm.scene.jobspec import parse_job

    (tmp_path / "m.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    spec = {"job": {"name": "orbit", "frames": [1]}, "scene": {"mesh": "m.obj"},
            "camera": {"keys": [{"frame": 1, "position": [0, 0, 5], "look_at": [0, 0, 0]}]}}
    job = parse_job(spec, base_dir=tmp_path, out_root=tmp_path)
    assert contact_sheet_path(job) == tmp_path.resolve() / "out" / "orbit" / "orbit_contact_sheet.png"


def test_job_sheet_orders_frames_by_frame_number(tmp_path):
    from rayfarm.scene.jobspec import parse_job
    from rayfarm.scheduler.contact_sheet import write_job_contact_sheet
    from rayfarm.scheduler.output import write_frame

    (tmp_path / "m.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    spec = {"job": {"name": "j", "frames": [2, 10, 9]}, "scene": {"mesh": "m.obj"},
            "camera": {"keys": [{"frame": f, "position": [0, 0, 5], "look_at": [0, 0, 0]} for f in (2, 10)]}}
    job = parse_job(spec, base_dir=tmp_path, out_root=tmp_path)
    outputs = []
    for f, grey in ((10, 1.0), (2, 0.0), (9, 0.5)):  # written out of order; "10" sorts before "2" as text
        rgba = np.full((4, 4, 4), grey, np.float32)
        rgba[..., 3] = 1.0  # opaque, so the PNG holds the colour as it is
        outputs += [str(p) for p in write_frame(rgba, job.output_base(f), {})]
    sheet = write_job_contact_sheet(job, outputs)
    assert sheet == contact_sheet_path(job)
    _, px = _read_rgb(sheet)
    # frames 2, 9, 10 left to right: linear 0, 0.5, 1 -> codes 0, 188, 255
    assert [int(px[4, 4 + i * 8, 0]) for i in range(3)] == [0, 188, 255]


def test_the_scheduler_writes_the_sheet_when_a_submitted_job_is_done(redis_url, tmp_path):
    """A job submitted with `rayfarm submit` and rendered by a farm: when it is done, the
    scheduler writes the sheet beside its frames (each cell the frame's own PNG at
    factor 1) and records its path for `status`; a sheet that cannot be written (a
    frame's PNG gone) leaves the job done."""
    import subprocess
    import sys

    from rayfarm import queue as q
    from rayfarm.redisconn import connect
    from rayfarm.scheduler.output import read_png
    from rayfarm.scheduler.service import Scheduler, default_write_frame
    from tests.conftest import REPO
    from tests.scheduler.farm_helpers import StandInRenderer, run_farm
    from tests.scheduler.test_farm_cli import _job_file

    job_file = _job_file(tmp_path, name="sheet", frames="1-3")  # 24 x 16 frames
    sub = subprocess.run([sys.executable, "-m", "rayfarm.cli", "submit", str(job_file), "--redis", redis_url,
                          "--out-root", str(tmp_path)], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert sub.returncode == 0, sub.stderr
    job_id = sub.stdout.strip()
    run_farm(redis_url, [job_id], [StandInRenderer()], tmp_path, write_frame=default_write_frame)
    farm = q.FarmQueue(connect(redis_url))
    assert farm.state(job_id) == q.DONE

    folder = tmp_path / "out" / "sheet"
    sheet = folder / "sheet_contact_sheet.png"
    assert farm.progress(job_id)["contact_sheet"] == str(sheet)
    px = read_png(sheet)
    assert px.shape[:2] == (4 + 16 + 4, 4 + 3 * (24 + 4))  # one row of three 24 x 16 cells, 4 px gaps
    for i in range(3):
        frame = read_png(folder / f"f_{i + 1:04d}.png")[..., :3]
        x = 4 + i * (24 + 4)
        assert np.array_equal(px[4:20, x:x + 24, :3], frame), f"cell {i}"
    assert tuple(px[0, 0, :3]) == (24, 24, 24)  # the gaps' background

    (folder / "f_0002.png").unlink()
    sheet.unlink()
    assert Scheduler(connect(redis_url), out_root=tmp_path).write_contact_sheet(job_id) is None
    assert not sheet.exists() and farm.state(job_id) == q.DONE
