"""``rayfarm tradeoff``: real renders of the bundled Cornell box jobs, small and quick.

The main run (a subprocess, so stdout is exactly what a user's script reads) measures
``examples/cornell-still.toml`` at a quarter of its size for an error target; the
target test then renders the recommended settings again with other seeds and judges
them against an independent reference.
"""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from rayfarm.cli import main
from rayfarm.tradeoff.pareto import pareto_front
from tests.conftest import EXAMPLES, REPO

STILL = EXAMPLES / "cornell-still.toml"  # 400x400, ring 64 k=2: 100x100 at scale 0.25
QUICK_JOB = EXAMPLES / "quick.toml"  # 96x72, 3 frames: 24x18 at scale 0.25
ORBIT = EXAMPLES / "orbit.toml"  # 640x360, 48 frames, teapot instances
SCALE = 0.25
TARGET = 0.03  # between the quick grid's k=2 rows (about 0.02 to 0.06 on this view)
ROW_KEYS = {"sampler", "samples", "supersampling", "seconds", "rays", "rmse", "p99", "bias"}
TOP_KEYS = {"reference_stderr", "rows", "pareto", "recommended", "predicted_rmse", "predicted_seconds_per_frame"}


@pytest.fixture(scope="module")
def target_run(tmp_path_factory):
    """(completed process, report folder) of ``tradeoff --json --target-error TARGET``."""
    out = tmp_path_factory.mktemp("tradeoff") / "report"
    proc = subprocess.run(
        [sys.executable, "-m", "rayfarm.cli", "tradeoff", str(STILL), "--scale", str(SCALE), "--quick",
         "--target-error", str(TARGET), "--json", "--out", str(out)],
        cwd=REPO, capture_output=True, text=True, timeout=300,
    )
    return proc, out


def test_json_is_the_one_line_of_stdout(target_run):
    proc, out = target_run
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert len(lines) == 1, proc.stdout[:500]
    data = json.loads(lines[0])
    assert TOP_KEYS <= set(data)
    assert data["rows"] and all(ROW_KEYS <= set(r) for r in data["rows"])
    assert set(data["recommended"]) == {"sampler", "samples", "supersampling"}
    assert 0 < data["reference_stderr"] < 0.02
    assert data["met"] is True and data["predicted_rmse"] <= TARGET
    assert data["pareto"] == pareto_front(data["rows"], "seconds", "rmse")
    chosen = data["rows"][data["recommended_index"]]
    assert {k: chosen[k] for k in data["recommended"]} == data["recommended"]
    assert data["recommended_index"] in data["pareto"]
    assert math.isclose(data["predicted_seconds_per_frame"], chosen["seconds"] * 16.0, rel_tol=1e-9)
    assert {(r["sampler"], r["samples"], r["supersampling"]) for r in data["rows"]} >= {("ring", 64, 2)}  # the job's
    assert (data["width"], data["height"]) == (100, 100)
    for name in ("tradeoff.md", "tradeoff.csv", "tradeoff.json", "pareto.png", "errors.png", "reference.png"):
        assert (out / name).stat().st_size > 0
    assert "rayfarm: error" not in proc.stderr and "reference: fibonacci" in proc.stderr


def test_recommended_settings_meet_the_target_on_fresh_seeds(target_run):
    """The issue's test: render the recommendation at the same size with another seed and
    measure it against a reference of other seeds: RMSE ≤ 1.25 × the target."""
    from rayfarm.scene.jobspec import load_job
    from rayfarm.tradeoff import measure
    from rayfarm.tradeoff.jobview import job_view

    proc, _ = target_run
    data = json.loads(proc.stdout.splitlines()[-1])
    job = load_job(STILL)
    view, _ = job_view(job, job.frames[0], SCALE)
    rec = data["recommended"]
    config = measure.Config(rec["sampler"], rec["samples"], rec["supersampling"])
    image = measure.render_image(view, view.settings(config, seed=job.render.seed + 7919))[0]
    used = set(data["reference"]["seeds"]) | {job.render.seed + 7919}
    ref = measure.render_reference(view, k=4, rays_per_pixel=2048, seeds=(31337, 27182))
    assert not used & set(ref.seeds)
    mask = ref.mask
    rmse = float(np.sqrt(np.mean((image[..., 0][mask] - ref.image[..., 0][mask]) ** 2)))
    assert rmse <= 1.25 * TARGET, (rec, rmse)


def test_target_nothing_meets_still_writes_the_report(tmp_path, capsys):
    out = tmp_path / "report"
    code = main(["tradeoff", str(QUICK_JOB), "--quick", "--target-error", "1e-6", "--json", "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 1
    assert "no configuration meets --target-error 1e-06" in captured.err
    data = json.loads(captured.out.splitlines()[-1])
    assert data["met"] is False
    assert data["predicted_rmse"] == min(r["rmse"] for r in data["rows"])
    assert "goal NOT met" in (out / "tradeoff.md").read_text()


def test_budget_on_an_animated_instanced_job(tmp_path, capsys):
    """The demo job (teapot instances: the two-level kernel) at 32x18, frame 7 of 48."""
    out = tmp_path / "report"
    assert main(["tradeoff", str(ORBIT), "--quick", "--scale", "0.05", "--budget", "1000", "--frame", "7",
                 "--out", str(out)]) == 0
    data = json.loads((out / "tradeoff.json").read_text())
    assert (data["frame"], data["width"], data["height"]) == (7, 32, 18)
    assert data["goal"] == "budget" and data["met"] is True
    # a budget above every row's cost: the most accurate row of all
    assert data["predicted_rmse"] == min(r["rmse"] for r in data["rows"])
    row = data["rows"][0]
    assert math.isclose(row["predicted_seconds_per_frame"], row["seconds"] * 400, rel_tol=1e-9)  # (640*360)/(32*18)
    assert math.isclose(row["predicted_seconds_per_job"], row["predicted_seconds_per_frame"] * 48, rel_tol=1e-9)
    assert "report:" in capsys.readouterr().out


@pytest.mark.parametrize("options, message", [
    (["--scale", "0"], "must be in (0, 1]"),
    (["--scale", "1.5"], "must be in (0, 1]"),
    (["--scale", "nan"], "finite"),
    (["--budget", "nan"], "finite"),
    (["--target-error", "-1"], "must be > 0"),
    (["--budget", "1", "--target-error", "0.1"], "not allowed with argument"),
])
def test_bad_options_exit_2(options, message, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["tradeoff", str(QUICK_JOB), *options])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_bad_job_spec_exits_2(tmp_path, capsys):
    spec = tmp_path / "bad.toml"
    spec.write_text('[job]\nname = "bad"\nframes = [1]\n[render]\nsamplr = 4\n')
    assert main(["tradeoff", str(spec)]) == 2
    err = capsys.readouterr().err
    assert "samplr" in err and "camera" in err


def test_frame_outside_the_job_exits_2(capsys):
    assert main(["tradeoff", str(QUICK_JOB), "--frame", "9"]) == 2
    assert "--frame 9 is not one of the job's frames" in capsys.readouterr().err


def test_out_naming_another_folder_is_refused_before_rendering(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("keep me")
    assert main(["tradeoff", str(QUICK_JOB), "--out", str(tmp_path)]) == 7
    assert "not a tradeoff report" in capsys.readouterr().err
    assert (tmp_path / "notes.txt").read_text() == "keep me"
