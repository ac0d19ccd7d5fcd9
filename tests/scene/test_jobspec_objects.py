"""``[[object]]`` and ``[scene].transform`` in the job spec: good specs, every bad one named.

Expected values are literals from docs/jobs.md, never values produced by the code under test.
"""

import copy
import json
import math

import numpy as np
import pytest

from rayfarm.scene import jobspec
from rayfarm.scene.jobspec import Job, load_job, parse_job
from tests.conftest import REPO
from tests.scene.test_jobspec import TRIANGLE_OBJ, minimal, one_problem, problems_of

IDENTITY_3X4 = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]]

SPEC = """
[job]
name = "bounce"
frames = "1-3"

[scene]
mesh = "teapot.obj"
transform = { translate = [0.0, -1.0, 0.0], scale = 2.0 }

[camera]
keys = [{ frame = 1, position = [0.0, 0.0, 10.0], look_at = [0.0, 0.0, 0.0] },
        { frame = 3, position = [0.0, 0.0, 12.0], look_at = [0.0, 0.0, 0.0] }]

[[object]]
name = "ball"
mesh = "ball.obj"
keys = [
  { frame = 1, translate = [0.0, 0.0, 0.0] },
  { frame = 3, translate = [4.0, 0.0, 0.0], rotate = [0.0, 180.0, 0.0], scale = 1.0 },
]

[[object]]
name = "splash"
mesh = "sim/splash_{frame:04d}.obj"
interpolation = "step"

[[object]]
name = "ball-2"
mesh = "ball.obj"
keys = [{ frame = 1, translate = [0.0, 5.0, 0.0], scale = [-1.0, 1.0, 1.0] }]
"""


@pytest.fixture
def scene_dir(tmp_path):
    """teapot.obj, ball.obj and sim/splash_0001..0003.obj, each a one-triangle mesh."""
    (tmp_path / "teapot.obj").write_text(TRIANGLE_OBJ)
    (tmp_path / "ball.obj").write_text(TRIANGLE_OBJ)
    (tmp_path / "sim").mkdir()
    for f in (1, 2, 3):
        (tmp_path / "sim" / f"splash_{f:04d}.obj").write_text(TRIANGLE_OBJ)
    return tmp_path


def with_objects(*objects, spec=None):
    spec = copy.deepcopy(spec or minimal())
    spec["object"] = [copy.deepcopy(o) for o in objects]
    return spec


def ball(**extra):
    return {"name": "ball", "mesh": "ball.obj", **extra}


def refs_of(job, frame):
    return [(ref, affine.tolist()) for ref, affine in job.mesh_refs_at(frame)]


# --------------------------------------------------------------------------- good specs


def test_a_spec_with_objects_and_a_sequence(scene_dir):
    path = scene_dir / "bounce.toml"
    path.write_text(SPEC)
    job = load_job(path, out_root=scene_dir)
    d = scene_dir.resolve()
    assert job.has_objects()
    assert [o.name for o in job.objects] == ["ball", "splash", "ball-2"]
    assert [o.interpolation for o in job.objects] == ["linear", "step", "linear"]
    assert job.objects[0].mesh == str(d / "ball.obj")
    assert job.objects[1].mesh == str(d / "sim" / "splash_{frame:04d}.obj")
    assert job.objects[1].is_sequence and not job.objects[0].is_sequence
    assert job.objects[1].keys == ()
    assert job.scene_transform == {"translate": [0.0, -1.0, 0.0], "rotate": [0.0, 0.0, 0.0], "scale": [2.0, 2.0, 2.0]}

    # Frame 2: the ball is half way, turned 90 degrees about y; the splash is its frame-2 file.
    assert refs_of(job, 2) == [
        ((str(d / "teapot.obj"),), [[2.0, 0.0, 0.0, 0.0], [0.0, 2.0, 0.0, -1.0], [0.0, 0.0, 2.0, 0.0]]),
        ((str(d / "ball.obj"),), [[0.0, 0.0, 1.0, 2.0], [0.0, 1.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0]]),
        ((str(d / "sim" / "splash_0002.obj"),), IDENTITY_3X4),
        ((str(d / "ball.obj"),), [[-1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 5.0], [0.0, 0.0, 1.0, 0.0]]),
    ]
    refs = job.mesh_refs_at(3)
    assert refs[1][0] == refs[3][0]  # two instances of one mesh: the same ref, so one BVH
    assert refs[2][0] == (str(d / "sim" / "splash_0003.obj"),)
    assert all(a.dtype == np.float64 and a.shape == (3, 4) for _, a in refs)


def test_static_scene_is_one_ref_with_the_identity(scene_dir):
    spec = minimal()
    spec["scene"]["mesh"] = ["teapot.obj", "ball.obj"]
    job = parse_job(spec, base_dir=scene_dir, out_root=scene_dir)
    assert not job.has_objects() and job.objects == () and job.scene_transform is None
    d = scene_dir.resolve()
    assert refs_of(job, 1) == [((str(d / "teapot.obj"), str(d / "ball.obj")), IDENTITY_3X4)]


def test_scene_mesh_is_optional_with_objects(scene_dir):
    spec = with_objects(ball())
    del spec["scene"]
    job = parse_job(spec, base_dir=scene_dir, out_root=scene_dir)
    assert job.mesh_paths == []
    assert refs_of(job, 2) == [((str(scene_dir.resolve() / "ball.obj"),), IDENTITY_3X4)]


def test_neither_scene_mesh_nor_objects_is_one_problem_naming_both(scene_dir):
    spec = minimal()
    del spec["scene"]
    msg = one_problem(spec, scene_dir, "[scene].mesh is required")
    assert "[[object]]" in msg


def test_literal_braces_and_a_job_folder_with_braces(tmp_path):
    job_dir = tmp_path / "{proj}"
    (job_dir / "sim").mkdir(parents=True)
    (job_dir / "we{ird}.obj").write_text(TRIANGLE_OBJ)
    for f in (1, 2, 3):
        (job_dir / "sim" / f"s_{f}.obj").write_text(TRIANGLE_OBJ)
    (job_dir / "teapot.obj").write_text(TRIANGLE_OBJ)
    spec = with_objects({"name": "a", "mesh": "we{{ird}}.obj"}, {"name": "b", "mesh": "sim/s_{frame}.obj"})
    job = parse_job(spec, base_dir=job_dir, out_root=tmp_path)
    assert job.objects[0].mesh_path(1) == job_dir.resolve() / "we{ird}.obj"
    assert job.objects[1].mesh_path(2) == job_dir.resolve() / "sim" / "s_2.obj"


def test_round_trip_through_json_and_older_dicts_load(scene_dir):
    path = scene_dir / "bounce.toml"
    path.write_text(SPEC)
    job = load_job(path, out_root=scene_dir)
    d = json.loads(json.dumps(job.to_dict(), allow_nan=False))
    again = Job.from_dict(d)
    assert again == job
    assert refs_of(again, 2) == refs_of(job, 2)
    del d["objects"], d["scene_transform"]  # a job stored before objects existed
    old = Job.from_dict(d)
    assert old.objects == () and old.scene_transform is None and old.mesh_paths == job.mesh_paths


def test_scale_crossing_zero_only_matters_on_rendered_frames(scene_dir):
    keys = [{"frame": 1, "scale": 1.0}, {"frame": 3, "scale": [-1.0, 1.0, 1.0]}]
    one_problem(with_objects(ball(keys=keys)), scene_dir, "[[object]][0] ('ball')", "scale is 0", "frame(s) 2")
    spec = with_objects(ball(keys=keys))
    spec["job"]["frames"] = [1, 3]
    parse_job(spec, base_dir=scene_dir, out_root=scene_dir)  # frame 2 is not rendered
    parse_job(with_objects(ball(keys=keys, interpolation="step")), base_dir=scene_dir, out_root=scene_dir)


# --------------------------------------------------------------------------- bad specs, one at a time


@pytest.mark.parametrize(
    "objects, fragment",
    [
        # unknown keys
        ([ball(interp="step")], "unknown key [[object]][0].interp; did you mean [[object]][0].interpolation?"),
        ([ball(keys=[{"frame": 1, "scael": 2.0}])], "unknown key [[object]][0].keys[0].scael; did you mean [[object]][0].keys[0].scale?"),
        ([ball(translate=[1.0, 0.0, 0.0])], "unknown key [[object]][0].translate; channels go in keys"),
        # required keys
        ([{"mesh": "ball.obj"}], "[[object]][0].name is required"),
        ([{"name": "ball"}], "[[object]][0].mesh is required"),
        ([ball(keys=[{"translate": [0.0, 0.0, 0.0]}])], "[[object]][0].keys[0].frame is required"),
        # wrong types
        ([5], "[[object]][0] must be a table"),
        ([ball(name=7)], "[[object]][0].name must be a string"),
        ([ball(mesh=3)], "[[object]][0].mesh must be a path or a sequence template"),
        ([ball(mesh="")], "[[object]][0].mesh must be a path or a sequence template"),
        ([ball(interpolation=3)], "[[object]][0].interpolation must be a string"),
        ([ball(keys={"frame": 1})], "[[object]][0].keys must be an array of tables"),
        ([ball(keys=[5])], "[[object]][0].keys[0] must be a table"),
        ([ball(keys=[{"frame": 1.5}])], "[[object]][0].keys[0].frame must be an integer"),
        ([ball(keys=[{"frame": 1, "translate": "up"}])], "[[object]][0].keys[0].translate must be an array of 3 numbers"),
        ([ball(keys=[{"frame": 1, "rotate": [1.0, 2.0]}])], "[[object]][0].keys[0].rotate must be an array of 3 numbers"),
        ([ball(keys=[{"frame": 1, "scale": "big"}])], "[[object]][0].keys[0].scale must be a number or an array of 3"),
        ([ball(keys=[{"frame": 1, "scale": True}])], "[[object]][0].keys[0].scale must be a number or an array of 3"),
        ([ball(keys=[{"frame": 10**8}])], "[[object]][0].keys[0].frame = 100000000 is out of range"),
        # NaN / Inf
        ([ball(keys=[{"frame": 1, "translate": [math.nan, 0.0, 0.0]}])], "[[object]][0].keys[0].translate[0] must be a finite number"),
        ([ball(keys=[{"frame": 1, "rotate": [0.0, math.inf, 0.0]}])], "[[object]][0].keys[0].rotate[1] must be a finite number"),
        ([ball(keys=[{"frame": 1, "scale": -math.inf}])], "[[object]][0].keys[0].scale must be a finite number"),
        # zero scale
        ([ball(keys=[{"frame": 1, "scale": 0}])], "[[object]][0].keys[0].scale = 0: a scale component of 0"),
        ([ball(keys=[{"frame": 1, "scale": [1.0, -0.0, 1.0]}])], "a scale component of 0 flattens the object"),
        # names
        ([ball(), ball(), ball(name="b")], "[[object]] names must be unique: 'ball' is used by [[object]][0], [[object]][1]"),
        ([ball(name="a/b")], "[[object]][0].name = 'a/b': use 1..64 letters"),
        ([ball(name="")], "[[object]][0].name = ''"),
        ([ball(name="-x")], "starting with a letter or digit"),
        ([ball(name="x" * 65)], "use 1..64 letters"),
        # interpolation
        ([ball(interpolation="cubic")], "[[object]][0].interpolation = 'cubic' is not one of: linear, catmull-rom, step"),
        ([ball(interpolation="stepp")], "did you mean 'step'?"),
        # key frames
        ([ball(keys=[{"frame": 2}, {"frame": 1}, {"frame": 2}])], "[[object]][0].keys: more than one key on frame(s) [2]"),
        # files and templates
        ([ball(mesh="nope.obj")], "[[object]][0].mesh: file not found:"),
        ([ball(), ball(name="b", mesh="gone.obj"), ball(name="c", mesh="gone.obj")], "[[object]][1].mesh: file not found:"),
        ([ball(mesh="sim/splash_{frme:04d}.obj")], "unknown field(s) ['frme']; a sequence names its frame as {frame}"),
        ([ball(mesh="sim/splash_{}.obj")], "unknown field(s) ['']"),
        ([ball(mesh="sim/splash_{frame.obj")], "[[object]][0].mesh = 'sim/splash_{frame.obj' is not a valid template"),
        ([ball(mesh="sim/splash_frame}.obj")], "is not a valid template: Single '}'"),
        ([ball(mesh="sim/splash_{frame:s}.obj")], "is not a valid template"),
        ([ball(mesh="sim/{frame:c}.obj")], "is not a valid template"),  # fails only for large frames
        ([ball(mesh="sim/{frame:0999d}.obj")], "a field width of 100 or more"),
        ([ball(mesh="ba\x00ll.obj")], "[[object]][0].mesh: 'ba\\x00ll.obj' is not a usable path"),
    ],
)
def test_bad_objects(scene_dir, objects, fragment):
    one_problem(with_objects(*objects), scene_dir, fragment)


def test_a_missing_mesh_names_the_path_and_its_users(scene_dir):
    msg = one_problem(with_objects(ball(mesh="gone/x.obj"), ball(name="b", mesh="gone/x.obj")), scene_dir,
                      "(used by 2 objects)")
    assert str(scene_dir.resolve() / "gone" / "x.obj") in msg


@pytest.mark.parametrize(
    "transform, fragment",
    [
        ({"rotation": [0.0, 90.0, 0.0]}, "unknown key [scene].transform.rotation; did you mean [scene].transform.rotate?"),
        ({"translate": [0.0, math.nan, 0.0]}, "[scene].transform.translate[1] must be a finite number"),
        ({"rotate": [0.0, 0.0]}, "[scene].transform.rotate must be an array of 3 numbers"),
        ({"scale": 0.0}, "[scene].transform.scale = 0.0: a scale component of 0"),
        ({"scale": [1.0, 1.0, 0]}, "[scene].transform.scale = [1.0, 1.0, 0]: a scale component of 0"),
        ([1.0, 2.0, 3.0], "[scene].transform must be a table like"),
    ],
)
def test_bad_scene_transforms(scene_dir, transform, fragment):
    spec = minimal()
    spec["scene"]["transform"] = transform
    one_problem(spec, scene_dir, fragment)


def test_a_scene_transform_without_a_scene_mesh(scene_dir):
    spec = with_objects(ball())
    spec["scene"] = {"transform": {"scale": 2.0}}
    one_problem(spec, scene_dir, "[scene].transform is given but [scene].mesh is not")


@pytest.mark.parametrize(
    "value, fragment",
    [
        ({"name": "ball", "mesh": "ball.obj"}, "[object] must be an array of tables: write [[object]]"),
        ("ball.obj", "[[object]] must be an array of tables"),
    ],
)
def test_object_written_as_a_single_table(scene_dir, value, fragment):
    spec = minimal()
    spec["object"] = value
    one_problem(spec, scene_dir, fragment)


def test_a_misspelt_object_table(scene_dir):
    spec = minimal()
    spec["objects"] = [ball()]
    one_problem(spec, scene_dir, "unknown table [objects]; did you mean [[object]]?")


def test_caps(scene_dir, monkeypatch):
    assert (jobspec.MAX_OBJECTS, jobspec.MAX_OBJECT_KEYS) == (100_000, 10_000)
    monkeypatch.setattr(jobspec, "MAX_OBJECTS", 2)
    monkeypatch.setattr(jobspec, "MAX_OBJECT_KEYS", 3)
    one_problem(with_objects(ball(name="a"), ball(name="b"), ball(name="c")), scene_dir,
                "the job has 3 [[object]] tables; at most 2 (MAX_OBJECTS)")
    keys = [{"frame": f} for f in range(4)]
    one_problem(with_objects(ball(keys=keys)), scene_dir, "[[object]][0].keys has 4 keys; at most 3 (MAX_OBJECT_KEYS)")


# --------------------------------------------------------------------------- sequences


def test_every_missing_sequence_frame_is_named(scene_dir):
    spec = with_objects({"name": "splash", "mesh": "sim/splash_{frame:04d}.obj"})
    spec["job"]["frames"] = "1-20"
    spec["camera"]["keys"][1]["frame"] = 20
    (scene_dir / "sim" / "splash_0010.obj").write_text(TRIANGLE_OBJ)  # 1, 2, 3 and 10 exist
    msg = one_problem(spec, scene_dir, "has no file for 16 of the 20 rendered frames: 4-9, 11-20")
    assert str(scene_dir.resolve() / "sim" / "splash_0004.obj") in msg


def test_missing_stepped_and_scattered_frames(scene_dir):
    spec = with_objects({"name": "splash", "mesh": "sim/splash_{frame:04d}.obj"})
    spec["job"]["frames"] = [1, 2, 3, 5, 7, 9, 11, 40, 41]
    spec["camera"]["keys"][1]["frame"] = 41
    (scene_dir / "sim" / "splash_0003.obj").unlink()
    one_problem(spec, scene_dir, "7 of the 9 rendered frames: 3-11x2, 40, 41")


# --------------------------------------------------------------------------- together


def test_several_problems_are_reported_together(scene_dir):
    spec = with_objects(
        ball(name="a/b"),
        ball(name="z", keys=[{"frame": 1, "scale": 0}]),
        ball(name="y", mesh="missing.obj", interpolation="cubic"),
        {"name": "s", "mesh": "sim/splash_{frame:04d}.obj"},
    )
    del spec["scene"]
    spec["job"]["frames"] = "1-5"
    spec["camera"]["keys"][1]["frame"] = 5
    spec["render"] = {"width": 0}
    problems = problems_of(spec, scene_dir)
    expected = ["[[object]][0].name = 'a/b'", "[[object]][1].keys[0].scale = 0",
                "[[object]][2].interpolation = 'cubic'", "[[object]][2].mesh: file not found",
                "2 of the 5 rendered frames: 4, 5", "[render].width = 0"]
    for fragment in expected:
        assert sum(fragment in p for p in problems) == 1, (fragment, problems)
    assert len(problems) == len(expected), problems


def test_docs_name_every_object_key():
    docs = (REPO / "docs" / "jobs.md").read_text()
    assert "[[object]]" in docs and "[scene].transform" in docs and "two-level BVH" in docs
    for key in jobspec.OBJECT_KEYS + jobspec.OBJECT_KEY_KEYS + jobspec.TRANSFORM_KEYS:
        assert f"`{key}`" in docs, key
    for name in jobspec.OBJECT_INTERPOLATIONS:
        assert f"`{name}`" in docs, name
