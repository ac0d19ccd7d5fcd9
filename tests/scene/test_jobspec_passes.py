"""The job spec's [output].passes and [render].background_alpha: good values parse to the
values written here, every bad one is named (exit code 2)."""

import pytest

from rayfarm.cli import main
from rayfarm.kernels.settings import RenderSettings
from rayfarm.scene.jobspec import Job, parse_job
from tests.scene.test_jobspec import minimal, problems_of, scene_dir, with_  # noqa: F401 (fixture)

VALID = "ao, albedo, depth, normal, position, instance"


def test_no_passes_and_a_transparent_background_by_default(scene_dir):
    job = parse_job(minimal(), base_dir=scene_dir, out_root=scene_dir)
    assert job.render.passes == () and job.render.background_alpha == 0.0


def test_passes_in_any_order_are_kept_in_canonical_order_and_survive_json(scene_dir):
    spec = with_(minimal(), "output", "passes", ["instance", "depth", "ao"])
    spec = with_(spec, "render", "background_alpha", 1)
    job = parse_job(spec, base_dir=scene_dir, out_root=scene_dir)
    assert job.render.passes == ("ao", "depth", "instance")
    assert job.render.background_alpha == 1
    again = Job.from_dict(job.to_dict())
    assert again.render == job.render
    assert RenderSettings.from_dict(job.render.to_dict()).passes == ("ao", "depth", "instance")


@pytest.mark.parametrize("value, words", [
    (["depth", "dpeth"], f"[output].passes: unknown pass 'dpeth'; the passes are {VALID}; did you mean 'depth'?"),
    (["Z"], f"[output].passes: unknown pass 'Z'; the passes are {VALID}"),
    (["ao", "ao"], "[output].passes names 'ao' more than once"),
    ("depth", f"[output].passes must be a list of pass names ({VALID})"),
    ([1], "[output].passes must be a list of pass names"),
])
def test_bad_passes_are_named(scene_dir, value, words):
    problems = problems_of(with_(minimal(), "output", "passes", value), scene_dir)
    assert len(problems) == 1 and words in problems[0], problems


def test_passes_belong_to_output_not_render(scene_dir):
    problems = problems_of(with_(minimal(), "render", "passes", ["ao"]), scene_dir)
    assert any("unknown key [render].passes" in p for p in problems), problems


@pytest.mark.parametrize("value", [-0.5, 1.5, float("nan"), "opaque", True])
def test_background_alpha_is_a_number_in_0_1(scene_dir, value):
    problems = problems_of(with_(minimal(), "render", "background_alpha", value), scene_dir)
    assert len(problems) == 1 and "[render].background_alpha" in problems[0], problems


def test_a_job_with_an_unknown_pass_exits_2_naming_the_valid_ones(scene_dir, capsys):
    path = scene_dir / "job.toml"
    path.write_text('[job]\nname = "x"\nframes = [1]\n[scene]\nmesh = "teapot.obj"\n'
                    '[camera]\nkeys = [{ frame = 1, position = [0.0, 0.0, 5.0], look_at = [0.0, 0.0, 0.0] }]\n'
                    '[output]\npasses = ["normals"]\n')
    assert main(["render", str(path), "--out-root", str(scene_dir)]) == 2
    err = capsys.readouterr().err
    assert f"unknown pass 'normals'; the passes are {VALID}" in err


def test_settings_stored_before_alpha_keep_the_opaque_look():
    """A job queued by an older scheduler has no background_alpha in its stored settings."""
    stored = RenderSettings().to_dict()
    del stored["background_alpha"], stored["passes"]
    old = RenderSettings.from_dict(stored)
    assert old.background_alpha == 1.0 and old.passes == ()
    assert RenderSettings.from_dict(RenderSettings().to_dict()).background_alpha == 0.0
