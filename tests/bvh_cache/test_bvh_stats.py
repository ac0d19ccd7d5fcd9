"""``rayfarm bvh stats``: the printed statistics and the --json line."""

import json

import pytest

from rayfarm.bvh_cache.reference import reference_build
from rayfarm.bvh_cache.sah import sah_cost, tree_depth
from rayfarm.cli import main
from rayfarm.scene.mesh import load_mesh
from tests.conftest import EXAMPLES

CORNELL = EXAMPLES / "cornell-box" / "CornellBox-Original.obj"
KEYS = {"triangles", "nodes", "depth", "sah_cost", "bytes_per_triangle", "build_seconds", "builder"}


@pytest.mark.parametrize("builder", ["sweep", "binned", "median"])
def test_json_line_matches_the_reference_tree(builder, capsys):
    assert main(["bvh", "stats", str(CORNELL), "--builder", builder, "--json"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    stats = json.loads(out[-1])
    assert KEYS <= set(stats)
    mesh = load_mesh(CORNELL)
    n = len(mesh)
    nodes, _ = reference_build(mesh.local, builder)  # the tree the farm builds: the local frame
    assert stats["builder"] == builder
    assert stats["triangles"] == n and stats["nodes"] == 2 * n - 1
    assert stats["depth"] == tree_depth(nodes)
    assert stats["sah_cost"] == pytest.approx(sah_cost(nodes), abs=1e-6)
    assert stats["bytes_per_triangle"] == pytest.approx((32 * (2 * n - 1) + 48 * n) / n, abs=1e-3)
    assert stats["dropped_degenerate"] == mesh.stats.zero_area_dropped
    assert stats["build_seconds"] > 0
    text = "\n".join(out[:-1])
    for label in ("triangles", "dropped degenerate", "nodes", "depth", "SAH cost", "bytes per triangle", "build seconds"):
        assert label in text


def test_bins_reaches_the_builder(capsys):
    assert main(["bvh", "stats", str(CORNELL), "--builder", "binned", "--bins", "4", "--json"]) == 0
    stats = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    nodes, _ = reference_build(load_mesh(CORNELL).local, "binned", bins=4)
    assert stats["params"] == {"bins": 4}
    assert stats["sah_cost"] == pytest.approx(sah_cost(nodes), abs=1e-6)


def test_plain_output_has_no_json(capsys):
    assert main(["bvh", "stats", str(CORNELL)]) == 0
    assert not capsys.readouterr().out.strip().splitlines()[-1].startswith("{")


def test_missing_file_is_a_scene_error(tmp_path, capsys):
    assert main(["bvh", "stats", str(tmp_path / "nope.obj")]) == 3
    assert "nope.obj" in capsys.readouterr().err


def test_bad_bins_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["bvh", "stats", str(CORNELL), "--builder", "binned", "--bins", "1"])
    assert exc.value.code == 2
    assert "--bins" in capsys.readouterr().err
