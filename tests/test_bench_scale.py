"""bench/bench_scale.py's own pieces (the benchmark itself is run by hand): its terrain
files load as the triangles it generated, and its fit finds a known exponent."""

import sys

import numpy as np

from tests.conftest import REPO

sys.path.insert(0, str(REPO / "bench"))

import bench_scale  # noqa: E402


def test_terrain_files_load_as_the_generated_triangles(tmp_path):
    from rayfarm.scene.mesh import load_mesh

    verts, faces = bench_scale.terrain(2000)
    assert len(faces) >= 2000
    bench_scale.write_obj(tmp_path / "t.obj", verts, faces)
    bench_scale.write_ply(tmp_path / "t.ply", verts, faces)
    expected = np.sort(verts[faces].reshape(len(faces), 9).astype(np.float64), axis=0)
    for name in ("t.obj", "t.ply"):
        mesh = load_mesh([tmp_path / name])
        assert len(mesh) == len(faces)
        got = np.sort(np.asarray(mesh.triangles, np.float64).reshape(len(faces), 9), axis=0)
        assert np.allclose(got, expected, atol=1e-5)


def test_exponent_recovers_a_power_law():
    rows = [{"triangles": n, "build": (3e-7 * n**1.25, None)} for n in (1e6, 4e6, 16e6)]
    assert abs(bench_scale.exponent(rows, "build") - 1.25) < 1e-9
