"""The report folder: every file written, replaced whole, other folders refused."""

import csv
import json

import numpy as np
import pytest

from rayfarm.errors import OutputError
from rayfarm.kernels.settings import RenderSettings
from rayfarm.tradeoff import report
from rayfarm.tradeoff.measure import Reference
from rayfarm.tradeoff.pareto import pareto_front
from rayfarm.tradeoff.recommend import add_predictions, recommend
from rayfarm.tradeoff.study import Study, mark_rows

FILES = ("tradeoff.md", "tradeoff.csv", "tradeoff.json", "pareto.png", "errors.png", "reference.png", report.MARKER)


def synthetic_study(target=None) -> Study:
    """A Study of made-up numbers (no rendering): what the report code sees."""
    rows = []
    for k in (1, 2):
        for sampler in ("ring", "cosine", "fibonacci"):
            for n in (1, 4, 16):
                rmse = 0.3 / (n * k) ** 0.5 * (0.7 if sampler == "fibonacci" else 1.0)
                rows.append(dict(sampler=sampler, samples=n, used=n, supersampling=k, seconds=0.001 * n * k * k,
                                 rays=1000 * n * k * k, mrays_per_s=1.0, rmse=rmse, bias=0.0, p99=2 * rmse))
    add_predictions(rows, 16.0, 3)
    front = pareto_front(rows)
    mark_rows(rows, front, 4)
    image = np.zeros((6, 8, 4))
    image[..., 0] = 0.5
    image[..., 3] = 1.0
    ref = Reference(image, image[..., 3] > 0, 0.001, 1.0, 16, 4, (1001, 2001))
    builders = [dict(builder="sweep", traversal="ordered", build_seconds=0.01, seconds=0.1, rays=10)]
    add_predictions(builders, 16.0, 3)
    return Study(name="synthetic", frame=1, scale=0.25, width=8, height=6, full_width=32, full_height=24, frames=3,
                 job_settings=RenderSettings(), builder="sweep", device="test device", quick=True, reference=ref,
                 rows=rows, front=front, current=4, recommendation=recommend(rows, front, target=target, current=4),
                 builders=builders, maps={"current": image[..., 0] * 0.9, "recommended": image[..., 0]})


def test_every_file_is_written(tmp_path):
    out = report.write_report(synthetic_study(target=0.1), tmp_path / "rep", "rayfarm tradeoff x.toml")
    assert sorted(p.name for p in out.iterdir()) == sorted(FILES)
    lines = list(csv.DictReader((out / "tradeoff.csv").open()))
    assert len(lines) == 18 and tuple(lines[0]) == report.CSV_COLUMNS
    data = json.loads((out / "tradeoff.json").read_text())
    assert data["recommended"] and data["met"] is True
    text = (out / "tradeoff.md").read_text()
    assert "linear extrapolation in pixel count" in text and "NOT met" not in text
    assert [p for p in tmp_path.iterdir()] == [out]  # no temporary folder left beside it


def test_unmet_goal_is_written_as_such(tmp_path):
    out = report.write_report(synthetic_study(target=1e-9), tmp_path / "rep", "cmd")
    assert "goal NOT met" in (out / "tradeoff.md").read_text()
    assert json.loads((out / "tradeoff.json").read_text())["met"] is False


def test_a_previous_report_is_replaced_whole(tmp_path):
    out = tmp_path / "rep"
    report.write_report(synthetic_study(), out, "cmd")
    (out / "stale.txt").write_text("from before")
    report.write_report(synthetic_study(), out, "cmd")
    assert not (out / "stale.txt").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rep"]


def test_other_folders_and_files_are_refused(tmp_path):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("precious")
    with pytest.raises(OutputError, match="not a tradeoff report"):
        report.write_report(synthetic_study(), mine, "cmd")
    assert (mine / "thesis.tex").read_text() == "precious"
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputError, match="not a folder"):
        report.check_out(tmp_path / "file")
    report.check_out(tmp_path / "new")  # absent: fine
    (tmp_path / "empty").mkdir()
    report.check_out(tmp_path / "empty")  # empty: fine
