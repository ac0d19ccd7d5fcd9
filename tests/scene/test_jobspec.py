"""The job spec: good specs parse to the values written here, every bad one is named.

Expected values are literals from docs/jobs.md and the issue's example, never values
produced by the code under test.
"""

import copy
import dataclasses
import json
import math
import os
import pathlib

import pytest

from rayfarm.errors import JobSpecError
from rayfarm.kernels.settings import RenderSettings
from rayfarm.scene import jobspec
from rayfarm.scene.jobspec import Job, load_job, parse_job
from tests.conftest import EXAMPLES, REPO

TRIANGLE_OBJ = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"

ISSUE_EXAMPLE = """
[job]
name = "orbit"
frames = "1-48"            # also "1-48x2" (step) or a list [1, 5, 9]
output = "out/{name}/frame_{frame:04d}"   # writes .exr and .png
priority = 50

[scene]
mesh = "teapot.obj"        # or a list of paths; relative to this file

[render]
width = 640
height = 360
supersampling = 2          # k: k x k subpixels per pixel
tile = 64                  # tile edge in output pixels
samples = 32               # AO samples per subpixel
sampler = "ring"           # ring | ring-jittered | cosine | uniform | fibonacci
ao_radius = 10.0           # scene units; "inf" for sky light
albedo = "materials"       # or a number, one grey for everything
background = [0.0, 0.0, 0.0]
seed = 1

[bvh]
builder = "sweep"          # sweep | binned | median
bins = 32

[camera]
fov = 50.0                 # vertical, degrees
up = [0.0, 1.0, 0.0]
interpolation = "catmull-rom"   # or "linear"
keys = [
  { frame = 1,  position = [0.0, 110.0, 220.0], look_at = [5.0, 35.0, 0.0] },
  { frame = 48, position = [220.0, 110.0, 0.0], look_at = [5.0, 35.0, 0.0] },
]
"""


@pytest.fixture
def scene_dir(tmp_path):
    """A folder holding a one-triangle mesh, teapot.obj."""
    (tmp_path / "teapot.obj").write_text(TRIANGLE_OBJ)
    return tmp_path


def minimal():
    """Only the four required keys."""
    return {
        "job": {"name": "orbit", "frames": "1-3"},
        "scene": {"mesh": "teapot.obj"},
        "camera": {"keys": [
            {"frame": 1, "position": [0.0, 110.0, 220.0], "look_at": [5.0, 35.0, 0.0]},
            {"frame": 3, "position": [220.0, 110.0, 0.0], "look_at": [5.0, 35.0, 0.0]},
        ]},
    }


def problems_of(spec, scene_dir, out_root=None):
    """The problem list of an invalid spec (fails the test if it is valid)."""
    with pytest.raises(JobSpecError) as info:
        parse_job(spec, base_dir=scene_dir, out_root=out_root or scene_dir, source="bad.toml")
    assert info.value.exit_code == 2
    assert info.value.source == "bad.toml"
    return info.value.problems


def with_(spec, section, key, value):
    spec = copy.deepcopy(spec)
    spec.setdefault(section, {})[key] = value
    return spec


def one_problem(spec, scene_dir, *fragments):
    """Exactly one problem, containing every fragment."""
    problems = problems_of(spec, scene_dir)
    assert len(problems) == 1, problems
    for fragment in fragments:
        assert fragment in problems[0], problems
    return problems[0]


# --------------------------------------------------------------------------- good specs


def test_minimal_spec_takes_the_documented_defaults(scene_dir):
    job = parse_job(minimal(), base_dir=scene_dir, out_root=scene_dir)
    assert job.name == "orbit"
    assert job.frames == [1, 2, 3]
    assert job.priority == 50
    assert job.output_template == "out/{name}/frame_{frame:04d}"
    assert job.mesh_paths == [(scene_dir / "teapot.obj").resolve()]
    assert job.render == RenderSettings(
        width=640, height=360, supersampling=2, tile=64, samples=32, sampler="fibonacci",
        ao_radius=math.inf, albedo="materials", background=(0.0, 0.0, 0.0), seed=1, traversal="ordered",
    )
    assert job.bvh == {"builder": "sweep", "bins": 32, "layout": "wide"}
    assert job.camera.fov == 50.0
    assert job.camera.up == (0.0, 1.0, 0.0)
    assert job.camera.interpolation == "catmull-rom"
    assert job.out_root == scene_dir.resolve()


def test_the_issue_example_parses(scene_dir):
    path = scene_dir / "orbit.toml"
    path.write_text(ISSUE_EXAMPLE)
    job = load_job(path, out_root=scene_dir)
    assert job.frames == list(range(1, 49))
    assert job.render.ao_radius == 10.0 and job.render.samples == 32 and job.render.tile == 64
    assert job.source == str(path)
    assert job.tile_count() == 10 * 6  # ceil(640/64) * ceil(360/64)
    assert job.total_tiles() == 48 * 60
    assert job.output_base(7) == scene_dir.resolve() / "out" / "orbit" / "frame_0007"
    cam = job.camera_at(48)
    assert cam.position == (220.0, 110.0, 0.0) and cam.look_at == (5.0, 35.0, 0.0) and cam.fov == 50.0


def test_every_non_default_value_is_used(scene_dir):
    spec = minimal()
    spec["job"].update(frames=[3, 1], output="renders/{name}-{frame}", priority=90)
    spec["render"] = {"width": 320, "height": 200, "supersampling": 3, "tile": 16, "samples": 7,
                      "sampler": "fibonacci", "ao_radius": 2.5, "albedo": 0.5,
                      "background": [0.25, 0.5, 1.0], "seed": 42, "traversal": "skip"}
    spec["bvh"] = {"builder": "binned", "bins": 8, "layout": "seed"}
    spec["camera"].update(fov=30, up=[0.0, 0.0, 1.0], interpolation="linear")
    job = parse_job(spec, base_dir=scene_dir, out_root=scene_dir)
    assert job.frames == [1, 3] and job.priority == 90
    assert job.render == RenderSettings(320, 200, 3, 16, 7, "fibonacci", 2.5, 0.5, (0.25, 0.5, 1.0), 42, "skip")
    assert job.bvh == {"builder": "binned", "bins": 8, "layout": "seed"}
    assert job.camera.fov == 30.0 and job.camera.up == (0.0, 0.0, 1.0)
    assert job.camera_at(2).position == (110.0, 110.0, 110.0)  # linear midpoint of the keys
    assert job.output_base(3) == scene_dir.resolve() / "renders" / "orbit-3"


@pytest.mark.parametrize("text, expected", [('"inf"', math.inf), ("inf", math.inf), ("+inf", math.inf), ("1", 1.0)])
def test_ao_radius_accepts_inf(scene_dir, text, expected):
    path = scene_dir / "job.toml"
    path.write_text(ISSUE_EXAMPLE.replace("ao_radius = 10.0", f"ao_radius = {text}"))
    assert load_job(path, out_root=scene_dir).render.ao_radius == expected


def test_mesh_list_resolves_against_the_job_file_not_the_cwd(tmp_path, monkeypatch):
    job_dir = tmp_path / "jobs"
    (job_dir / "meshes").mkdir(parents=True)
    (job_dir / "meshes" / "a.obj").write_text(TRIANGLE_OBJ)
    (tmp_path / "b.obj").write_text(TRIANGLE_OBJ)
    path = job_dir / "j.toml"
    path.write_text(ISSUE_EXAMPLE.replace('mesh = "teapot.obj"', 'mesh = ["meshes/a.obj", "../b.obj"]'))
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    job = load_job(path)
    assert job.mesh_paths == [(job_dir / "meshes" / "a.obj").resolve(), (tmp_path / "b.obj").resolve()]
    assert job.out_root == elsewhere.resolve()  # out_root defaults to the current directory


def test_dict_round_trip_through_json(scene_dir):
    spec = with_(minimal(), "render", "ao_radius", "inf")
    job = parse_job(spec, base_dir=scene_dir, out_root=scene_dir, source="x.toml")
    text = json.dumps(job.to_dict(), allow_nan=False)  # strictly JSON: inf must be a string
    again = Job.from_dict(json.loads(text))
    assert again == job
    assert again.render.ao_radius == math.inf
    assert json.loads(text)["mesh"] == [str((scene_dir / "teapot.obj").resolve())]


def test_from_dict_does_not_need_the_mesh_files(scene_dir):
    job = parse_job(minimal(), base_dir=scene_dir, out_root=scene_dir)
    d = job.to_dict()
    (scene_dir / "teapot.obj").unlink()  # a worker on another machine has no such file
    assert Job.from_dict(d).mesh_paths == job.mesh_paths


def test_registry_names_are_the_documented_ones():
    assert set(jobspec.sampler_names()) == {"ring", "ring-jittered", "cosine", "uniform", "fibonacci", "sobol"}
    assert set(jobspec.builder_names()) == {"sweep", "binned", "median"}


def test_every_render_setting_has_a_check():
    assert set(jobspec.RENDER_CHECKS) == {f.name for f in dataclasses.fields(RenderSettings)}


# --------------------------------------------------------------------------- unknown keys, types


@pytest.mark.parametrize(
    "mutate, fragment",
    [
        (lambda s: s.update(rendr={}), "unknown table [rendr]; did you mean [render]?"),
        (lambda s: s["job"].update(prio=1), "unknown key [job].prio; did you mean [job].priority?"),
        (lambda s: s.setdefault("render", {}).update(widht=100), "did you mean [render].width?"),
        (lambda s: s.setdefault("render", {}).update(fov=40), "unknown key [render].fov; did you mean [camera].fov?"),
        (lambda s: s.setdefault("bvh", {}).update(bin=8), "did you mean [bvh].bins?"),
        (lambda s: s["scene"].update(meshes="x"), "did you mean [scene].mesh?"),
        (lambda s: s["camera"].update(interp="linear"), "unknown key [camera].interp"),
        (lambda s: s["camera"]["keys"][0].update(lookat=[0, 0, 0]), "[camera].keys[0].lookat; did you mean"),
        (lambda s: s.update(zzz=1), "unknown table [zzz] (allowed: job, scene, render, bvh, camera, output)"),
    ],
)
def test_unknown_keys_at_every_level(scene_dir, mutate, fragment):
    spec = minimal()
    mutate(spec)
    one_problem(spec, scene_dir, fragment)


@pytest.mark.parametrize(
    "section, key, value, fragment",
    [
        ("render", "width", "640", "[render].width must be an integer"),
        ("render", "width", 640.0, "[render].width must be an integer"),
        ("render", "samples", True, "[render].samples must be an integer"),
        ("render", "background", [1.0, 2.0], "[render].background must be an array of 3 numbers"),
        ("render", "background", "black", "[render].background must be an array of 3 numbers"),
        ("render", "albedo", "grey", "[render].albedo"),
        ("render", "sampler", 3, "[render].sampler must be a string"),
        ("render", "ao_radius", [1.0], "[render].ao_radius must be a number"),
        ("job", "name", 7, "[job].name must be a string"),
        ("job", "name", "a/b", "[job].name"),
        ("job", "name", "..", "[job].name"),
        ("job", "frames", 1.5, "[job].frames"),
        ("job", "priority", "high", "[job].priority must be an integer"),
        ("job", "output", 5, "[job].output must be a non-empty string"),
        ("scene", "mesh", 3, "[scene].mesh must be a path"),
        ("scene", "mesh", [], "[scene].mesh must be a path"),
        ("camera", "fov", "wide", "[camera].fov must be a number"),
        ("camera", "up", [0, 1], "[camera].up must be an array of 3 numbers"),
        ("camera", "up", "xyz", "[camera].up must be an array of 3 numbers"),
        ("camera", "keys", {"frame": 1}, "[camera].keys must be a non-empty array"),
        ("camera", "keys", [], "[camera].keys must be a non-empty array"),
        ("camera", "keys", [5], "[camera].keys[0] must be a table"),
        ("camera", "interpolation", "cubic", "not one of: catmull-rom, linear"),
    ],
)
def test_wrong_types(scene_dir, section, key, value, fragment):
    one_problem(with_(minimal(), section, key, value), scene_dir, fragment)


def test_a_table_that_is_not_a_table(scene_dir):
    spec = minimal()
    spec["render"] = 5
    one_problem(spec, scene_dir, "[render] must be a table")


def test_camera_key_with_bad_parts(scene_dir):
    spec = minimal()
    spec["camera"]["keys"][0] = {"frame": 1.0, "position": [0, 0, "x"], "look_at": [0, 0, 0]}
    problems = problems_of(spec, scene_dir)
    assert any("[camera].keys[0].frame must be an integer" in p for p in problems)
    assert any("[camera].keys[0].position[2] must be a number" in p for p in problems)
    spec["camera"]["keys"][0] = {"frame": 1}
    problems = problems_of(spec, scene_dir)
    assert "[camera].keys[0].position is required" in problems
    assert "[camera].keys[0].look_at is required" in problems


def test_duplicate_camera_key_frames(scene_dir):
    spec = minimal()
    spec["camera"]["keys"][1]["frame"] = 1
    one_problem(spec, scene_dir, "more than one key on frame(s) [1]")


@pytest.mark.parametrize("section, key", [("job", "name"), ("job", "frames"), ("scene", "mesh"), ("camera", "keys")])
def test_required_keys(scene_dir, section, key):
    spec = minimal()
    del spec[section][key]
    problems = problems_of(spec, scene_dir)
    assert any(p.startswith(f"[{section}].{key} is required, e.g. {key} = ") for p in problems), problems


def test_empty_file_names_all_four_required_keys(scene_dir):
    path = scene_dir / "empty.toml"
    path.write_text("")
    with pytest.raises(JobSpecError) as info:
        load_job(path, out_root=scene_dir)
    assert len(info.value.problems) == 4


# --------------------------------------------------------------------------- sizes and caps


@pytest.mark.parametrize(
    "key, value, cap",
    [
        ("width", 0, "MAX_WIDTH"), ("width", -640, "MAX_WIDTH"), ("width", 16385, "MAX_WIDTH"),
        ("height", 0, "MAX_HEIGHT"), ("height", 16385, "MAX_HEIGHT"),
        ("supersampling", 0, "MAX_SUPERSAMPLING"), ("supersampling", 17, "MAX_SUPERSAMPLING"),
        ("samples", 0, "MAX_SAMPLES"), ("samples", 4097, "MAX_SAMPLES"), ("samples", 10**12, "MAX_SAMPLES"),
        ("tile", 0, "MAX_TILE"), ("tile", 4097, "MAX_TILE"),
        ("seed", -1, "MAX_SEED"), ("seed", 2**32, "MAX_SEED"),
    ],
)
def test_render_sizes_outside_their_caps(scene_dir, key, value, cap):
    one_problem(with_(minimal(), "render", key, value), scene_dir, f"[render].{key} = {value}", "out of range", cap)


@pytest.mark.parametrize("key, value", [("width", 16384), ("height", 16384), ("supersampling", 16), ("samples", 4096), ("seed", 2**32 - 1)])
def test_values_at_their_caps_are_allowed(scene_dir, key, value):
    spec = with_(minimal(), "render", key, value)
    spec["render"]["tile"] = 128 if key in ("width", "height", "supersampling") else 64
    parse_job(spec, base_dir=scene_dir, out_root=scene_dir)


def test_caps_have_the_documented_values():
    assert (jobspec.MAX_WIDTH, jobspec.MAX_HEIGHT, jobspec.MAX_SUPERSAMPLING, jobspec.MAX_SAMPLES) == (16384, 16384, 16, 4096)
    assert (jobspec.MAX_TILE, jobspec.MAX_TILES_PER_FRAME, jobspec.MAX_TILE_SUBPIXELS) == (4096, 16384, 2048 * 2048)


def test_too_many_tiles_per_frame(scene_dir):
    # 640x360 in 1-pixel tiles is 230,400 tiles.
    one_problem(with_(minimal(), "render", "tile", 1), scene_dir, "230400 tiles", "MAX_TILES_PER_FRAME")


def test_tile_buffer_too_large(scene_dir):
    spec = minimal()
    spec["render"] = {"width": 4096, "height": 4096, "tile": 4096, "supersampling": 2}
    one_problem(spec, scene_dir, "67108864 subpixels per tile", "MAX_TILE_SUBPIXELS")


def test_a_nul_in_the_output_template_is_a_spec_error(scene_dir):
    one_problem(with_(minimal(), "job", "output", "out/{name}\0/f_{frame}"), scene_dir, "[job].output", "NUL")


def test_bins_cap_is_the_builders_cap(scene_dir):
    """The spec accepts exactly the bins the builder accepts (rayfarm.limits): 512 used to
    pass validation and then fail every tile."""
    from rayfarm.bvh_cache import builders

    job = parse_job(with_(minimal(), "bvh", "bins", builders.MAX_BINS), base_dir=scene_dir, out_root=scene_dir)
    assert job.bvh["bins"] == builders.MAX_BINS
    one_problem(with_(minimal(), "bvh", "bins", 512), scene_dir, "[bvh].bins = 512", "MAX_BINS")


def test_a_job_past_max_tiles_per_job_is_rejected(scene_dir):
    spec = with_(with_(with_(minimal(), "render", "width", 16384), "render", "height", 16384), "render", "tile", 128)
    spec["job"]["frames"] = "1-100"
    spec["camera"]["keys"] = [{"frame": 1, "position": [0, 0, 5], "look_at": [0, 0, 0]},
                              {"frame": 100, "position": [0, 1, 5], "look_at": [0, 0, 0]}]
    one_problem(spec, scene_dir, "1,638,400 tiles", "MAX_TILES_PER_JOB")


def test_a_tile_larger_than_the_frame_is_one_tile(scene_dir):
    spec = with_(minimal(), "render", "tile", 4096)
    assert parse_job(spec, base_dir=scene_dir, out_root=scene_dir).tile_count() == 1


@pytest.mark.parametrize("section, key, value, cap", [("bvh", "bins", 1, "MAX_BINS"), ("bvh", "bins", 257, "MAX_BINS"),
                                                      ("job", "priority", -1, "100"), ("job", "priority", 101, "100")])
def test_bins_and_priority_ranges(scene_dir, section, key, value, cap):
    one_problem(with_(minimal(), section, key, value), scene_dir, f"[{section}].{key} = {value}", cap)


# --------------------------------------------------------------------------- names


@pytest.mark.parametrize(
    "section, key, value, fragment",
    [
        ("render", "sampler", "rings", "did you mean 'ring'?"),
        ("render", "sampler", "halton", "is not one of: ring, ring-jittered, cosine, uniform, fibonacci"),
        ("bvh", "builder", "sah", "is not one of: sweep, binned, median"),
        ("bvh", "builder", "swep", "did you mean 'sweep'?"),
        ("render", "traversal", "stackless", "is not one of: ordered, skip"),
    ],
)
def test_unknown_names(scene_dir, section, key, value, fragment):
    one_problem(with_(minimal(), section, key, value), scene_dir, fragment)


# --------------------------------------------------------------------------- files


def test_missing_mesh_names_the_path_it_looked_for(scene_dir):
    msg = one_problem(with_(minimal(), "scene", "mesh", ["teapot.obj", "nope/gone.obj"]), scene_dir, "'nope/gone.obj'")
    assert str(scene_dir.resolve() / "nope" / "gone.obj") in msg


def test_a_directory_is_not_a_mesh(scene_dir):
    (scene_dir / "dir.obj").mkdir()
    one_problem(with_(minimal(), "scene", "mesh", "dir.obj"), scene_dir, "file not found")


def test_missing_job_file(tmp_path):
    with pytest.raises(JobSpecError, match="job file not found") as info:
        load_job(tmp_path / "nope.toml")
    assert info.value.exit_code == 2


def test_invalid_toml(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[job\nname = 'x'\n")
    with pytest.raises(JobSpecError, match="not valid TOML") as info:
        load_job(path)
    assert info.value.source == str(path)


# --------------------------------------------------------------------------- frames and cameras


def test_frames_outside_the_keys_span(scene_dir):
    one_problem(with_(minimal(), "job", "frames", "0-5"), scene_dir,
                "frames 0, 4, 5 are outside the camera keys' span 1..3")


def test_bad_frame_range_is_reported(scene_dir):
    one_problem(with_(minimal(), "job", "frames", "3-1"), scene_dir, "[job].frames", "ends before it starts")


@pytest.mark.parametrize(
    "section, key, value, fragment",
    [
        ("camera", "fov", math.nan, "[camera].fov must be a finite number"),
        ("camera", "fov", math.inf, "[camera].fov must be a finite number"),
        ("camera", "fov", 0.0, "[camera].fov = 0 is out of range: allowed (0, 180)"),
        ("camera", "fov", 180.0, "allowed (0, 180)"),
        ("camera", "fov", -10, "allowed (0, 180)"),
        ("render", "background", [0.0, math.nan, 0.0], "[render].background[1] must be a finite number"),
        ("render", "background", [0.0, -0.5, 0.0], "[render].background[1] = -0.5 is out of range"),
        ("render", "ao_radius", math.nan, "[render].ao_radius = nan"),
        ("render", "ao_radius", -math.inf, "[render].ao_radius must be a finite number"),
        ("render", "ao_radius", 0.0, "[render].ao_radius = 0 is out of range"),
        ("render", "ao_radius", "infinite", "[render].ao_radius must be a number"),
        ("render", "albedo", math.nan, "[render].albedo must be a finite number"),
        ("render", "albedo", 1.5, "[render].albedo = 1.5 is out of range"),
        ("camera", "up", [0.0, math.inf, 0.0], "[camera].up[1] must be a finite number"),
        ("camera", "up", [0.0, 0.0, 0.0], "[camera].up must not be the zero vector"),
    ],
)
def test_nan_inf_and_out_of_range_numbers(scene_dir, section, key, value, fragment):
    one_problem(with_(minimal(), section, key, value), scene_dir, fragment)


def test_nan_position_in_a_key(scene_dir):
    spec = minimal()
    spec["camera"]["keys"][1]["position"] = [math.nan, 0.0, 0.0]
    one_problem(spec, scene_dir, "[camera].keys[1].position[0] must be a finite number")


def test_nan_literal_in_toml(scene_dir):
    path = scene_dir / "job.toml"
    path.write_text(ISSUE_EXAMPLE.replace("fov = 50.0", "fov = nan"))
    with pytest.raises(JobSpecError, match="fov must be a finite number"):
        load_job(path, out_root=scene_dir)


def test_position_equal_to_look_at(scene_dir):
    spec = minimal()
    spec["camera"]["keys"][0]["position"] = [5.0, 35.0, 0.0]
    one_problem(spec, scene_dir, "[camera] on frame 1", "equals look_at")


def test_up_parallel_to_the_view_direction(scene_dir):
    spec = minimal()
    spec["camera"]["keys"] = [{"frame": 1, "position": [0.0, 10.0, 0.0], "look_at": [0.0, 0.0, 0.0]},
                              {"frame": 3, "position": [0.0, 10.0, 5.0], "look_at": [0.0, 0.0, 0.0]}]
    one_problem(spec, scene_dir, "[camera] on frame 1", "parallel to the view direction")


def test_degenerate_camera_between_keys(scene_dir):
    # Linear motion from (-1,0,0) to (1,0,0) passes through look_at = origin on frame 2.
    spec = minimal()
    spec["camera"].update(interpolation="linear", keys=[
        {"frame": 1, "position": [-1.0, 0.0, 0.0], "look_at": [0.0, 0.0, 0.0]},
        {"frame": 3, "position": [1.0, 0.0, 0.0], "look_at": [0.0, 0.0, 0.0]}])
    one_problem(spec, scene_dir, "[camera] on frame 2", "equals look_at")


def test_many_degenerate_frames_are_summarised(scene_dir):
    spec = with_(minimal(), "job", "frames", "1-20")
    spec["camera"]["keys"] = [{"frame": f, "position": [0.0, 0.0, 0.0], "look_at": [0.0, 0.0, 0.0]} for f in (1, 20)]
    problems = problems_of(spec, scene_dir)
    assert len(problems) == 6  # five named frames, then "15 more frames"
    assert "15 more frames" in problems[-1]


# --------------------------------------------------------------------------- output paths


@pytest.mark.parametrize(
    "template, fragment",
    [
        ("../outside/{frame}", "leaves the output root"),
        ("out/../../{frame}", "leaves the output root"),
        ("{name}/../../x/{frame}", "leaves the output root"),
        ("/tmp/abs/{frame}", "is absolute"),
        ("out/frame", "the same file for several frames"),
        ("out/{frame}.exr", "without extension"),
        ("out/{frame}.PNG", "without extension"),
        ("out/{job}/{frame}", "unknown field(s) ['job']"),
        ("out/{frame:q}", "not a valid template"),
        ("out/{frame", "not a valid template"),
        ("out/{frame}/..", "must end in a file name"),
        ("", "non-empty string"),
        ("out/{frame:999999999d}", "field width"),
        ("out/" + "x" * 252 + "{frame}", "too long for the filesystem"),  # 252 + 1 + 4 > 255
        ("out/" + "a/" * 2100 + "{frame}", "too long for the filesystem"),
    ],
)
def test_bad_output_templates(scene_dir, template, fragment):
    one_problem(with_(minimal(), "job", "output", template), scene_dir, fragment)


def test_output_root_that_is_a_file(scene_dir):
    (scene_dir / "afile").write_text("x")
    with pytest.raises(JobSpecError, match="is not a directory"):
        parse_job(minimal(), base_dir=scene_dir, out_root=scene_dir / "afile")


def test_nul_byte_in_a_mesh_path(scene_dir):
    one_problem(with_(minimal(), "scene", "mesh", "tea\x00pot.obj"), scene_dir, "not a usable path")


def test_longest_allowed_name(scene_dir):
    job = parse_job(with_(minimal(), "job", "output", "x" * 250 + "{frame}"), base_dir=scene_dir, out_root=scene_dir)
    assert len(job.output_base(1).name + ".exr") == 255


def test_dotdot_that_stays_inside_is_fine(scene_dir):
    job = parse_job(with_(minimal(), "job", "output", "a/../b/{frame:03d}"), base_dir=scene_dir, out_root=scene_dir)
    assert job.output_base(2) == scene_dir.resolve() / "b" / "002"


def test_symlink_out_of_the_root_is_rejected(tmp_path):
    root, outside = tmp_path / "root", tmp_path / "outside"
    root.mkdir()
    outside.mkdir()
    (tmp_path / "teapot.obj").write_text(TRIANGLE_OBJ)
    os.symlink(outside, root / "link")
    spec = with_(minimal(), "job", "output", "link/{frame}")
    with pytest.raises(JobSpecError, match="leaves the output root"):
        parse_job(spec, base_dir=tmp_path, out_root=root)


def test_symlink_made_after_validation_is_caught_when_writing(tmp_path):
    root, outside = tmp_path / "root", tmp_path / "outside"
    root.mkdir()
    outside.mkdir()
    (tmp_path / "teapot.obj").write_text(TRIANGLE_OBJ)
    job = parse_job(with_(minimal(), "job", "output", "late/{frame}"), base_dir=tmp_path, out_root=root)
    os.symlink(outside, root / "late")
    with pytest.raises(JobSpecError, match="outside the output root"):
        job.output_base(1)


def test_single_frame_needs_no_frame_field(scene_dir):
    spec = with_(minimal(), "job", "output", "stills/{name}")
    spec["job"]["frames"] = [2]
    job = parse_job(spec, base_dir=scene_dir, out_root=scene_dir)
    assert job.output_base(2) == scene_dir.resolve() / "stills" / "orbit"


def test_with_out_root_rechecks_the_paths(scene_dir, tmp_path):
    job = parse_job(minimal(), base_dir=scene_dir, out_root=scene_dir)
    other = tmp_path / "other"
    moved = job.with_out_root(other)
    assert moved.output_base(1) == other.resolve() / "out" / "orbit" / "frame_0001"
    sneaky = dataclasses.replace(job, output_template="../{frame}")
    with pytest.raises(JobSpecError, match="leaves the output root"):
        sneaky.with_out_root(other)


# --------------------------------------------------------------------------- together


def test_all_problems_are_reported_together(scene_dir):
    spec = minimal()
    spec["job"]["frames"] = "1-9"  # outside the keys' span 1..3
    spec["job"]["output"] = "../{frame}"  # escapes
    spec["scene"]["mesh"] = "missing.obj"
    spec["render"] = {"width": 0, "sampler": "rng", "colour": 1}
    spec["bvh"] = {"bins": 0}
    spec["camera"]["fov"] = math.nan
    problems = problems_of(spec, scene_dir)
    expected = ["unknown key [render].colour", "[render].width = 0", "[render].sampler = 'rng'",
                "[bvh].bins = 0", "[camera].fov must be a finite number", "file not found: 'missing.obj'",
                "leaves the output root", "frames 4, 5, 6, 7, 8, ... (6 frames) are outside the camera keys' span 1..3"]
    for fragment in expected:
        assert sum(fragment in p for p in problems) == 1, (fragment, problems)
    assert len(problems) == len(expected)  # the keys' span is checked even though the fov is bad
    with pytest.raises(JobSpecError) as info:
        parse_job(spec, base_dir=scene_dir, out_root=scene_dir, source="bad.toml")
    message = str(info.value)
    assert message.startswith(f"bad.toml: {len(expected)} problem(s):")
    assert all(fragment in message for fragment in expected)


def test_frames_and_camera_problems_alongside_others(scene_dir):
    spec = with_(minimal(), "job", "frames", "1-4")
    spec["render"] = {"samples": -1}
    problems = problems_of(spec, scene_dir)
    assert len(problems) == 2
    assert any("frame 4 is outside the camera keys' span 1..3" in p for p in problems)


# --------------------------------------------------------------------------- docs and examples


def test_docs_name_every_key_and_cap():
    docs = (REPO / "docs" / "jobs.md").read_text()
    for section, keys in jobspec.SECTION_KEYS.items():
        assert f"[{section}]" in docs
        for key in keys:
            assert f"`{key}`" in docs, key
    for name in dir(jobspec):
        if name.startswith("MAX_") or name.startswith("MIN_"):
            if name in ("MAX_REPORTED_FRAMES", "MIN_UP_SINE"):
                continue
            assert name in docs, name


EXAMPLE_FILES = sorted(EXAMPLES.glob("*.toml"))


@pytest.mark.parametrize("path", EXAMPLE_FILES, ids=[p.name for p in EXAMPLE_FILES])
def test_examples_validate(path, tmp_path):
    import tomllib

    meshes = tomllib.loads(path.read_text())["scene"]["mesh"]
    meshes = [meshes] if isinstance(meshes, str) else meshes
    missing = [m for m in meshes if not (path.parent / m).is_file()]
    if missing:
        pytest.skip(f"{path.name}: example meshes not committed yet: {missing}")
    job = load_job(path, out_root=tmp_path)
    assert job.frames and all(job.camera.covers(f) for f in job.frames)


def test_demo_orbit_meets_the_make_demo_brief(tmp_path):
    import numpy as np

    path = EXAMPLES / "orbit.toml"
    if not (EXAMPLES / "teapot" / "teapot.obj").is_file():
        pytest.skip("examples/teapot/teapot.obj not committed yet")
    job = load_job(path, out_root=tmp_path)
    assert len(job.frames) >= 24
    assert job.render.width >= 640 and job.render.height >= 360 and job.render.supersampling == 2
    # A full turn: the azimuth around the look-at point moves one way by ~360 deg.
    pos = np.array([job.camera_at(f).position for f in job.frames + [job.frames[-1] + 1]])
    look = np.array(job.camera_at(1).look_at)
    azimuth = np.unwrap(np.arctan2(pos[:, 0] - look[0], pos[:, 2] - look[2]))
    assert np.all(np.diff(azimuth) < 0)
    assert abs(np.degrees(azimuth[0] - azimuth[-1]) - 360.0) < 1e-6
    # It shows animation: several objects, instances of one mesh, each moving between frames.
    assert len(job.objects) >= 3 and len({o.mesh for o in job.objects}) == 1
    for obj in job.objects:
        assert not np.array_equal(obj.affine_at(job.frames[0]), obj.affine_at(job.frames[len(job.frames) // 2]))
    radius = np.hypot(pos[:, 0] - look[0], pos[:, 2] - look[2])
    assert radius.max() / radius.min() < 1.005  # a circle, not a wobbly polygon
    assert job.output_base(1) == tmp_path.resolve() / "out" / "orbit" / "frame_0001"


def test_example_paths_exist():
    assert {p.name for p in EXAMPLE_FILES} >= {"orbit.toml", "quick.toml", "cornell-still.toml"}
    assert isinstance(EXAMPLES, pathlib.Path)


def test_bvh_layout_is_chosen_by_name(scene_dir):
    from rayfarm.bvh_cache.layouts import DEFAULT_LAYOUT, LAYOUT_NAMES
    from rayfarm.scene.jobspec import DEFAULT_LAYOUT as SPEC_DEFAULT, FALLBACK_LAYOUTS

    assert SPEC_DEFAULT == DEFAULT_LAYOUT and set(FALLBACK_LAYOUTS) == set(LAYOUT_NAMES)
    spec = minimal()
    spec["bvh"] = {"layout": "seed"}
    assert parse_job(spec, base_dir=scene_dir, out_root=scene_dir).bvh["layout"] == "seed"
    spec["bvh"] = {"layout": "octree"}
    with pytest.raises(JobSpecError, match=r"\[bvh\]\.layout"):
        parse_job(spec, base_dir=scene_dir, out_root=scene_dir)


# --------------------------------------------------------------------------- [output]


def test_output_defaults_to_float_exrs_that_never_overwrite(scene_dir):
    job = parse_job(minimal(), base_dir=scene_dir, out_root=scene_dir)
    assert job.output_options["exr"] == "float" and job.output_options["overwrite"] is False


def test_output_table_sets_half_and_overwrite_and_survives_the_json_round_trip(scene_dir):
    spec = minimal()
    spec["output"] = {"exr": "half", "overwrite": True}
    job = parse_job(spec, base_dir=scene_dir, out_root=scene_dir)
    assert job.output_options["exr"] == "half" and job.output_options["overwrite"] is True
    again = Job.from_dict(json.loads(json.dumps(job.to_dict())))  # what the scheduler reads from Redis
    assert again.output_options["exr"] == "half" and again.output_options["overwrite"] is True


def test_a_stored_job_from_before_the_output_table_loads_with_the_defaults(scene_dir):
    stored = parse_job(minimal(), base_dir=scene_dir, out_root=scene_dir).to_dict()
    del stored["output_options"]
    job = Job.from_dict(stored)
    assert job.output_options["exr"] == "float" and job.output_options["overwrite"] is False


@pytest.mark.parametrize("key, value, fragment", [
    ("exr", "double", "[output].exr = 'double' is not one of: float, half"),
    ("exr", "halff", "did you mean 'half'?"),
    ("exr", 16, "[output].exr must be a string"),
    ("overwrite", "yes", "[output].overwrite must be true or false"),
    ("overwrite", 1, "[output].overwrite must be true or false"),
    ("compression", "zip", "[output].compression"),
])
def test_bad_output_values(scene_dir, key, value, fragment):
    one_problem(with_(minimal(), "output", key, value), scene_dir, fragment)


def test_the_spec_and_the_image_writer_agree_on_exr_precisions():
    from rayfarm import images

    assert jobspec.EXR_PRECISIONS == images.EXR_PRECISIONS
    assert jobspec.OUTPUT_DEFAULTS["exr"] == images.DEFAULT_EXR
