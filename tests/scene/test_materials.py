"""Missing material libraries and textures: a warning naming the file and a fallback, or
with strict (``--strict`` on render, submit and render-still) a SceneError, exit 3."""

import logging

import numpy as np
import pytest

from rayfarm.cli import main
from rayfarm.errors import SceneError
from rayfarm.scene.materials import FALLBACK_GREY, parse_map
from rayfarm.scene.mesh import load_mesh
from tests.scene._assets import write_image

TRIANGLE = "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\n"


def _warnings(caplog):
    return [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]


def test_missing_mtl_warns_naming_it_and_falls_back_to_grey(tmp_path, caplog):
    (tmp_path / "m.obj").write_text("mtllib gone.mtl\n" + TRIANGLE + "usemtl red\nf 1/1 2/1 3/1\n")
    with caplog.at_level(logging.WARNING):
        mesh = load_mesh(tmp_path / "m.obj")
    assert [(m.name, m.kd) for m in mesh.materials] == [("red", FALLBACK_GREY)]
    assert FALLBACK_GREY == (0.5, 0.5, 0.5)
    [message] = _warnings(caplog)  # one warning, not one more per usemtl
    assert "gone.mtl" in message and "not found" in message and "grey" in message


def test_missing_mtl_with_strict_is_a_scene_error(tmp_path):
    (tmp_path / "m.obj").write_text("mtllib gone.mtl\n" + TRIANGLE + "usemtl red\nf 1/1 2/1 3/1\n")
    with pytest.raises(SceneError, match=r"gone\.mtl.*not found"):
        load_mesh(tmp_path / "m.obj", strict=True)


@pytest.mark.parametrize("content", [None, b"\x89PNG\r\n\x1a\ntruncated", b"not an image at all"])
def test_missing_or_unreadable_texture_warns_and_keeps_kd(tmp_path, caplog, content):
    (tmp_path / "m.obj").write_text("mtllib m.mtl\n" + TRIANGLE + "usemtl red\nf 1/1 2/1 3/1\n")
    (tmp_path / "m.mtl").write_text("newmtl red\nKd 0.8 0.1 0.1\nmap_Kd red.png\n")
    if content is not None:
        (tmp_path / "red.png").write_bytes(content)
    with caplog.at_level(logging.WARNING):
        mesh = load_mesh(tmp_path / "m.obj")
    assert mesh.materials[0].kd == (0.8, 0.1, 0.1) and mesh.materials[0].texture_index == -1
    assert mesh.textures == () and mesh.texture_index.tolist() == [-1]
    [message] = _warnings(caplog)
    assert "red.png" in message and "m.mtl" in message and "Kd" in message
    with pytest.raises(SceneError, match=r"red\.png"):
        load_mesh(tmp_path / "m.obj", strict=True)


def test_one_warning_per_missing_file(tmp_path, caplog):
    (tmp_path / "m.obj").write_text("mtllib m.mtl\n" + TRIANGLE + "usemtl a\nf 1/1 2/1 3/1\nusemtl b\nf 1/1 3/1 2/1\n")
    (tmp_path / "m.mtl").write_text("newmtl a\nmap_Kd gone.png\nnewmtl b\nmap_Kd gone.png\n")
    with caplog.at_level(logging.WARNING):
        load_mesh(tmp_path / "m.obj")
    assert len([m for m in _warnings(caplog) if "gone.png" in m]) == 1


@pytest.mark.parametrize("values, expected", [
    (["tex.png"], ("tex.png", [])),
    (["-s", "1", "1", "1", "tex.png"], ("tex.png", ["-s"])),
    (["-s", "2", "tex.png"], ("tex.png", ["-s"])),
    (["-bm", "0.5", "-clamp", "on", "my", "tex.png"], ("my tex.png", ["-bm", "-clamp"])),
    (["-o", "-0.5", "0.25", "-mm", "0", "1", "a.tga"], ("a.tga", ["-o", "-mm"])),
    (["-blendu", "off"], (None, ["-blendu"])),
])
def test_map_kd_options_and_file_name(values, expected):
    name, options = parse_map(values)
    assert (name, options) == expected


# ------------------------------------------------------------------------- the CLI


@pytest.fixture
def job_without_mtl(tmp_path, monkeypatch):
    """A job whose OBJ names a material library that is not there."""
    monkeypatch.delenv("RAYFARM_REDIS", raising=False)
    (tmp_path / "m.obj").write_text("mtllib gone.mtl\n" + TRIANGLE + "usemtl red\nf 1/1 2/1 3/1\n")
    (tmp_path / "job.toml").write_text(
        '[job]\nname = "strict"\nframes = "1"\n[scene]\nmesh = "m.obj"\n[render]\nwidth = 8\nheight = 8\n'
        "[camera]\nkeys = [{ frame = 1, position = [0.2, 0.2, 3.0], look_at = [0.2, 0.2, 0.0] }]\n"
    )
    return tmp_path


@pytest.mark.parametrize("command", ["render", "submit"])
def test_render_and_submit_strict_exit_3_naming_the_mtl(job_without_mtl, capsys, command):
    job = job_without_mtl / "job.toml"
    assert main([command, str(job), "--out-root", str(job_without_mtl), "--strict"]) == 3
    assert "gone.mtl" in capsys.readouterr().err


def test_submit_without_strict_loads_and_goes_on(job_without_mtl, capsys, caplog):
    """Past the scene (a warning) to the next step, which needs Redis: exit 6, not 3."""
    job = job_without_mtl / "job.toml"
    with caplog.at_level(logging.WARNING):
        assert main(["submit", str(job), "--out-root", str(job_without_mtl)]) == 6
    assert any("gone.mtl" in m for m in _warnings(caplog))


@pytest.mark.parametrize("command", ["render", "submit"])
def test_scene_strict_in_the_job_spec_exits_3(job_without_mtl, capsys, command):
    """``[scene] strict = true`` does what --strict does, without the flag."""
    job = job_without_mtl / "job.toml"
    job.write_text(job.read_text().replace('mesh = "m.obj"\n', 'mesh = "m.obj"\nstrict = true\n'))
    assert main([command, str(job), "--out-root", str(job_without_mtl)]) == 3
    assert "gone.mtl" in capsys.readouterr().err


def test_scene_strict_must_be_a_bool(job_without_mtl, capsys):
    job = job_without_mtl / "job.toml"
    job.write_text(job.read_text().replace('mesh = "m.obj"\n', 'mesh = "m.obj"\nstrict = "yes"\n'))
    assert main(["submit", str(job), "--out-root", str(job_without_mtl)]) == 2
    assert "[scene].strict must be true or false" in capsys.readouterr().err


def test_render_still_strict_exits_3(job_without_mtl, capsys):
    out = job_without_mtl / "out.png"
    argv = ["render-still", str(job_without_mtl / "m.obj"), "--position", "0.2", "0.2", "3", "--look-at", "0.2",
            "0.2", "0", "--width", "8", "--height", "8", "-o", str(out), "--strict"]
    assert main(argv) == 3
    assert "gone.mtl" in capsys.readouterr().err and not out.exists()


def test_a_texture_that_reads_passes_strict(tmp_path):
    """The material of the warning tests above, with its texture there: indexed, Kd kept."""
    (tmp_path / "m.obj").write_text("mtllib m.mtl\n" + TRIANGLE + "usemtl red\nf 1/1 2/1 3/1\n")
    (tmp_path / "m.mtl").write_text("newmtl red\nKd 0.8 0.1 0.1\nmap_Kd red.png\n")
    write_image(tmp_path / "red.png", np.full((1, 1, 3), 255, np.uint8))
    mesh = load_mesh(tmp_path / "m.obj", strict=True)
    assert mesh.texture_index.tolist() == [0] and mesh.materials[0].kd == (0.8, 0.1, 0.1)
