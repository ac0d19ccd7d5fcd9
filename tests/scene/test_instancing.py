"""``load_scene``: distinct meshes by content, each frame's placement, and the layout flags.

The specs are TOML files written next to tiny OBJ meshes (a tetrahedron and a box) in
``tmp_path``. Expected affines are literals worked out by hand from docs/jobs.md
(``p_world = translate + R · (scale ⊙ p)``), never values produced by the code under test.
No OpenCL.
"""

import json
import math

import numpy as np

from rayfarm.scene.instancing import SceneLayout, load_scene
from rayfarm.scene.jobspec import load_job

TETRA_OBJ = """v 0 0 0
v 1 0 0
v 0 1 0
v 0 0 1
f 1 3 2
f 1 2 4
f 1 4 3
f 2 3 4
"""

BOX_OBJ = """v -1 -1 -1
v 1 -1 -1
v 1 1 -1
v -1 1 -1
v -1 -1 1
v 1 -1 1
v 1 1 1
v -1 1 1
f 1 3 2
f 1 4 3
f 5 6 7
f 5 7 8
f 1 2 6
f 1 6 5
f 4 8 7
f 4 7 3
f 1 5 8
f 1 8 4
f 2 3 7
f 2 7 6
"""

IDENTITY_3X4 = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])


# --------------------------------------------------------------------------- spec helpers


def toml_value(value) -> str:
    """One TOML value: strings, numbers (nan/inf as TOML spells them), lists, inline tables."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float) and not math.isfinite(value):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, (int, float, str)):
        return json.dumps(value)
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{k} = {toml_value(v)}" for k, v in value.items()) + " }"
    return "[" + ", ".join(toml_value(v) for v in value) + "]"


def to_toml(spec: dict) -> str:
    """A job spec dict as TOML: one table per section, ``object`` as ``[[object]]`` tables."""
    lines = []
    for section, table in spec.items():
        for entry in (table if section == "object" else [table]):
            lines.append(f"[[{section}]]" if section == "object" else f"[{section}]")
            lines += [f"{key} = {toml_value(value)}" for key, value in entry.items()]
            lines.append("")
    return "\n".join(lines)


def spec(frames="1-3", mesh=None, transform=None, objects=()) -> dict:
    """A small job spec; the camera spans frames 1..4."""
    data = {
        "job": {"name": "inst", "frames": frames},
        "scene": {},
        "render": {"width": 16, "height": 8, "supersampling": 1, "tile": 16, "samples": 1},
        "camera": {"interpolation": "linear", "keys": [
            {"frame": 1, "position": [0.0, 2.0, 8.0], "look_at": [0.0, 0.0, 0.0]},
            {"frame": 4, "position": [1.0, 2.0, 8.0], "look_at": [0.0, 0.0, 0.0]},
        ]},
    }
    if mesh is not None:
        data["scene"]["mesh"] = mesh
    if transform is not None:
        data["scene"]["transform"] = transform
    if not data["scene"]:
        del data["scene"]
    if objects:
        data["object"] = list(objects)
    return data


def write_job(tmp_path, data, files=None, name="job.toml"):
    """Write mesh files ({relative path: text}) and the spec; return the validated Job."""
    for rel, text in (files or {}).items():
        path = tmp_path / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    path = tmp_path / name
    path.write_text(to_toml(data))
    return load_job(path, out_root=tmp_path)


def scene_of(tmp_path, data, files=None):
    """(meshes, layout) of the spec."""
    return load_scene(write_job(tmp_path, data, files))


def affines(layout, frame) -> np.ndarray:
    return layout.placement(frame).affine


# --------------------------------------------------------------------------- distinct meshes


def test_objects_naming_the_same_file_share_one_mesh(tmp_path):
    objects = [{"name": f"rock-{i}", "mesh": "rock.obj", "keys": [{"frame": 1, "translate": [float(i), 0.0, 0.0]}]}
               for i in range(3)]
    meshes, layout = scene_of(tmp_path, spec(objects=objects), {"rock.obj": TETRA_OBJ})
    assert len(meshes) == 1 and len(layout.meshes) == 1
    assert len(meshes[0]) == 4  # the tetrahedron's four faces
    assert layout.mesh_triangles == [4]
    for frame in (1, 2, 3):
        assert layout.placement(frame).mesh == (0, 0, 0)
        assert np.array_equal(layout.placement(frame).translate, [[0, 0, 0], [1, 0, 0], [2, 0, 0]])


def test_two_files_with_identical_content_give_one_mesh(tmp_path):
    objects = [{"name": "a", "mesh": "a.obj"}, {"name": "b", "mesh": "sub/b.obj"}]
    meshes, layout = scene_of(tmp_path, spec(objects=objects), {"a.obj": TETRA_OBJ, "sub/b.obj": TETRA_OBJ})
    assert len(meshes) == 1 and layout.placement(1).mesh == (0, 0)


def test_different_files_give_different_meshes_in_first_use_order(tmp_path):
    objects = [{"name": "a", "mesh": "box.obj"}, {"name": "b", "mesh": "tetra.obj"}, {"name": "c", "mesh": "box.obj"}]
    meshes, layout = scene_of(tmp_path, spec(objects=objects), {"box.obj": BOX_OBJ, "tetra.obj": TETRA_OBJ})
    assert [len(m) for m in meshes] == [12, 4]
    assert layout.mesh_triangles == [12, 4]
    assert layout.placement(2).mesh == (0, 1, 0)
    assert layout.meshes == [m.content_hash() for m in meshes] and len(set(layout.meshes)) == 2


def test_a_sequence_repeating_a_file_gives_one_mesh_per_distinct_content(tmp_path):
    contents = {1: TETRA_OBJ, 2: BOX_OBJ, 3: TETRA_OBJ, 4: TETRA_OBJ}  # A, B, A, A
    files = {f"sim/seq_{f:04d}.obj": text for f, text in contents.items()}
    objects = [{"name": "splash", "mesh": "sim/seq_{frame:04d}.obj"}]
    meshes, layout = scene_of(tmp_path, spec(frames="1-4", objects=objects), files)
    assert len(meshes) == 2 and [len(m) for m in meshes] == [4, 12]
    assert [layout.placement(f).mesh for f in (1, 2, 3, 4)] == [(0,), (1,), (0,), (0,)]
    assert len(layout.placements) == 2  # A at the identity is one placement, B the other
    assert layout.frame_placement == {1: 0, 2: 1, 3: 0, 4: 0}
    assert layout.two_level  # a frame-dependent mesh is not one static mesh


# --------------------------------------------------------------------------- single or two level


def test_a_static_only_job_is_single_level_with_one_placement(tmp_path):
    meshes, layout = scene_of(tmp_path, spec(frames="1-4", mesh="box.obj"), {"box.obj": BOX_OBJ})
    assert len(meshes) == 1
    assert layout.two_level is False and layout.affine is False
    assert len(layout.placements) == 1 and layout.frame_placement == {1: 0, 2: 0, 3: 0, 4: 0}
    assert layout.placement(3).mesh == (0,)
    assert np.array_equal(affines(layout, 3), IDENTITY_3X4[None])


def test_a_static_list_of_files_is_one_mesh_one_instance(tmp_path):
    meshes, layout = scene_of(tmp_path, spec(mesh=["box.obj", "tetra.obj"]),
                              {"box.obj": BOX_OBJ, "tetra.obj": TETRA_OBJ})
    assert [len(m) for m in meshes] == [16] and layout.placement(1).mesh == (0,)
    assert layout.two_level is False


def test_a_translate_only_scene_transform_stays_single_level(tmp_path):
    transform = {"translate": [0.5, -1.0, 1e6]}
    meshes, layout = scene_of(tmp_path, spec(mesh="box.obj", transform=transform), {"box.obj": BOX_OBJ})
    assert layout.two_level is False and layout.affine is False and len(layout.placements) == 1
    expected = np.array([[1.0, 0.0, 0.0, 0.5], [0.0, 1.0, 0.0, -1.0], [0.0, 0.0, 1.0, 1e6]])
    assert np.array_equal(affines(layout, 2), expected[None])


def test_a_rotated_scene_transform_is_two_level_and_affine(tmp_path):
    transform = {"translate": [1.0, 2.0, 3.0], "rotate": [0.0, 90.0, 0.0]}
    _, layout = scene_of(tmp_path, spec(mesh="box.obj", transform=transform), {"box.obj": BOX_OBJ})
    assert layout.two_level is True and layout.affine is True and len(layout.placements) == 1
    # Ry(90) turns +z into +x and +x into -z (docs/jobs.md); multiples of 90 are exact.
    expected = np.array([[0.0, 0.0, 1.0, 1.0], [0.0, 1.0, 0.0, 2.0], [-1.0, 0.0, 0.0, 3.0]])
    assert np.array_equal(affines(layout, 1), expected[None])


def test_a_scaled_or_mirrored_scene_transform_is_affine(tmp_path):
    for i, scale in enumerate((2.0, [-1.0, 1.0, 1.0])):
        d = tmp_path / str(i)
        d.mkdir()
        _, layout = scene_of(d, spec(mesh="box.obj", transform={"scale": scale}), {"box.obj": BOX_OBJ})
        assert layout.two_level is True and layout.affine is True, scale
        diag = [2.0, 2.0, 2.0] if i == 0 else [-1.0, 1.0, 1.0]
        assert np.array_equal(affines(layout, 1)[0, :, :3], np.diag(diag))


def test_objects_with_translate_only_keys_are_two_level_without_affine(tmp_path):
    objects = [
        {"name": "a", "mesh": "tetra.obj", "keys": [{"frame": 1, "translate": [0.0, 0.0, 0.0]},
                                                    {"frame": 3, "translate": [4.0, 0.0, -2.0]}]},
        {"name": "b", "mesh": "tetra.obj", "keys": [{"frame": 1, "translate": [0.0, 1.0, 0.0]}]},
    ]
    _, layout = scene_of(tmp_path, spec(mesh="box.obj", objects=objects), {"box.obj": BOX_OBJ,
                                                                           "tetra.obj": TETRA_OBJ})
    assert layout.two_level is True and layout.affine is False
    assert layout.placement(2).mesh == (0, 1, 1)  # the static scene first, then objects in spec order
    # Frame 2 is half way between a's keys (linear by default).
    assert np.array_equal(layout.placement(2).translate, [[0, 0, 0], [2.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    assert all(np.array_equal(layout.placement(f).linear, np.broadcast_to(np.eye(3), (3, 3, 3))) for f in (1, 2, 3))


def test_an_object_rotating_makes_the_layout_affine(tmp_path):
    objects = [{"name": "spin", "mesh": "tetra.obj", "keys": [{"frame": 1, "rotate": [0.0, 0.0, 0.0]},
                                                              {"frame": 3, "rotate": [0.0, 0.0, 180.0]}]}]
    _, layout = scene_of(tmp_path, spec(mesh="box.obj", objects=objects), {"box.obj": BOX_OBJ,
                                                                           "tetra.obj": TETRA_OBJ})
    assert layout.two_level is True and layout.affine is True
    # Frame 2: rz = 90, so +x -> +y exactly.
    rz90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    assert np.array_equal(layout.placement(2).linear[1], rz90)
    assert np.array_equal(layout.placement(1).linear[1], np.eye(3))


def test_frames_with_identical_placements_share_one(tmp_path):
    # a moves from frame 1 to 2 and then holds its last key; the static scene never moves.
    objects = [{"name": "a", "mesh": "tetra.obj", "keys": [{"frame": 1, "translate": [0.0, 0.0, 0.0]},
                                                           {"frame": 2, "translate": [1.0, 0.0, 0.0]}]}]
    _, layout = scene_of(tmp_path, spec(frames="1-4", mesh="box.obj", objects=objects),
                         {"box.obj": BOX_OBJ, "tetra.obj": TETRA_OBJ})
    assert len(layout.placements) == 2
    assert layout.frame_placement[1] != layout.frame_placement[2]
    assert layout.frame_placement[2] == layout.frame_placement[3] == layout.frame_placement[4]
    assert layout.placement(3) is layout.placement(4)


def test_step_interpolation_holds_then_jumps_so_placements_repeat(tmp_path):
    objects = [{"name": "a", "mesh": "tetra.obj", "interpolation": "step",
                "keys": [{"frame": 1, "translate": [0.0, 0.0, 0.0]}, {"frame": 3, "translate": [5.0, 0.0, 0.0]}]},
               {"name": "b", "mesh": "tetra.obj"}]
    _, layout = scene_of(tmp_path, spec(frames="1-4", objects=objects), {"tetra.obj": TETRA_OBJ})
    assert layout.frame_placement[1] == layout.frame_placement[2] != layout.frame_placement[3]
    assert layout.frame_placement[3] == layout.frame_placement[4] and len(layout.placements) == 2
    assert np.array_equal(layout.placement(4).translate[0], [5.0, 0.0, 0.0])


# --------------------------------------------------------------------------- JSON round trip


def test_to_dict_from_dict_round_trips_float64_affines_bit_exactly_through_json(tmp_path):
    objects = [
        {"name": "odd", "mesh": "tetra.obj", "interpolation": "catmull-rom", "keys": [
            {"frame": 1, "translate": [0.1, 1e6 + 0.3, -7.0e-5], "rotate": [33.3, -17.1, 1e-3], "scale": 1.0 / 3.0},
            {"frame": 2, "translate": [0.2, 2e6, 1.0], "rotate": [91.0, 12.5, 200.7], "scale": [0.7, -1.3, 2.9]},
            {"frame": 4, "translate": [-3.3, 1.0, 1e7], "rotate": [0.0, 359.9, 45.0], "scale": 3.1}]},
        {"name": "other", "mesh": "box.obj", "keys": [{"frame": 1, "rotate": [10.0, 20.0, 30.0]}]},
    ]
    _, layout = scene_of(tmp_path, spec(frames="1-4", mesh="box.obj", transform={"rotate": [0.0, 1.0 / 7.0, 0.0]},
                                        objects=objects), {"box.obj": BOX_OBJ, "tetra.obj": TETRA_OBJ})
    # Not all multiples of 1/2^k: the round trip must carry all 53 bits.
    assert any(np.any(a.affine * 2.0**20 != np.round(a.affine * 2.0**20)) for a in layout.placements)
    back = SceneLayout.from_dict(json.loads(json.dumps(layout.to_dict())))
    assert back.meshes == layout.meshes and back.mesh_triangles == layout.mesh_triangles
    assert back.frame_placement == layout.frame_placement
    assert (back.two_level, back.affine) == (layout.two_level, layout.affine) == (True, True)
    assert len(back.placements) == len(layout.placements) == 4
    for mine, theirs in zip(layout.placements, back.placements):
        assert theirs.mesh == mine.mesh
        assert theirs.affine.dtype == np.float64 and theirs.affine.shape == mine.affine.shape
        assert np.array_equal(theirs.affine.view(np.uint64), mine.affine.view(np.uint64))
    for frame in (1, 2, 3, 4):
        assert back.placement(frame).same_as(layout.placement(frame))


def test_round_trip_of_a_single_level_layout(tmp_path):
    _, layout = scene_of(tmp_path, spec(mesh="box.obj", transform={"translate": [0.1, 0.2, 0.3]}),
                         {"box.obj": BOX_OBJ})
    back = SceneLayout.from_dict(json.loads(json.dumps(layout.to_dict())))
    assert (back.two_level, back.affine) == (False, False)
    assert np.array_equal(back.placement(2).translate, [[0.1, 0.2, 0.3]])
