"""Small pure parts of the farm: tiling, the progress line and ETA, worker affinity
and stats normalisation (no Redis needed beyond a client object)."""

import numpy as np
import pytest

from rayfarm.scheduler.progress import eta_seconds, format_seconds, progress_line
from rayfarm.tiling import split_tiles, tile_count
from rayfarm.worker.loop import stats_dict


@pytest.mark.parametrize("w,h,t", [(640, 360, 64), (24, 16, 8), (7, 5, 3), (100, 40, 4096), (1, 1, 1)])
def test_tiles_cover_the_frame_exactly_once_row_major(w, h, t):
    tiles = split_tiles(w, h, t)
    cover = np.zeros((h, w), dtype=int)
    for tile in tiles:
        assert 0 < tile.w <= t and 0 < tile.h <= t
        cover[tile.y0 : tile.y0 + tile.h, tile.x0 : tile.x0 + tile.w] += 1
    assert (cover == 1).all()
    assert [(x.y0, x.x0) for x in tiles] == sorted((x.y0, x.x0) for x in tiles)
    assert len(tiles) == tile_count(w, h, t) == -(-w // t) * -(-h // t)


def test_split_tiles_rejects_non_positive_sizes():
    with pytest.raises(ValueError):
        split_tiles(0, 10, 8)


def test_eta_and_durations():
    assert eta_seconds(0, 10, 5.0) is None
    assert eta_seconds(5, 20, 10.0) == pytest.approx(30.0)  # 15 more at 2 s each
    assert format_seconds(3723) == "1h02m03s" and format_seconds(65) == "1m05s" and format_seconds(None) == "--"


def test_progress_line_names_frames_tiles_rate_and_eta():
    p = {"tiles_total": 40, "tiles_done": 10, "frames_done": 1, "frames_total": 4, "queued": 26,
         "running": 4, "dead": 0, "rays": 5_000_000}
    line = progress_line(p, elapsed=2.0)
    assert "frames 1/4" in line and "tiles 10/40" in line and "2.50 Mrays/s" in line and "ETA 6s" in line
    assert "dead" not in line
    assert "dead 3" in progress_line(dict(p, dead=3), elapsed=2.0)


def test_stats_from_a_dataclass_with_a_rays_property():
    from rayfarm.kernels.render import TileStats

    d = stats_dict(TileStats(primary_rays=10, ao_rays=30, seconds=0.5, samples_per_hit=3))
    assert d["rays"] == 40 and d["seconds"] == 0.5
