"""Self-intersection, contact and degenerate geometry (issue 11, items 2 and 4), on small counts.

Through the functions of bench/extremes/contact.py and bench/extremes/degenerate.py, which
render through the pipeline (Mesh.from_world, prepare_scene, PreparedScene.render). Each
threshold is the bench's; where a fix is tested, the measurement-only kernel copy of the
code before it shows the check can fail.
"""

import math
import sys

import numpy as np
import pytest

from tests.conftest import REPO

sys.path.insert(0, str(REPO / "bench"))
from extremes import contact, degenerate  # noqa: E402

# ------------------------------------------------------------ self-intersection


@pytest.mark.parametrize("two_level", [False, True], ids=["single-level", "two-level"])
def test_open_plane_ao_is_one_at_the_extremes(two_level):
    r = contact.plane_grid((1e-6, 1e6), (1.0, 1e7), two_level, size=8, samples=32)
    assert r["missed"] == 0
    assert r["self_hits"] == 0, r["worst"]


def test_near_axis_plane_needs_the_extent_term():
    """A plane 1e-3 off a coordinate plane through the frame's centre: self-hits without
    RF_EXTENT_SHARE, none with it."""
    kw = dict(samplers=("cosine",), size=8, samples=32, kinds=("quad",), tilts=("near-axis 1e-3",))
    with contact.kernel_variant(contact.NO_EXTENT):
        before = contact.open_plane((1.0, 1e3), (1.0,), False, **kw)
    now = contact.open_plane((1.0, 1e3), (1.0,), False, **kw)
    assert before["self_hits"] > 0
    assert now["self_hits"] == 0


# --------------------------------------------------------------------- creases


@pytest.mark.parametrize("deg", [30.0, 1.0])
@pytest.mark.parametrize("scale", [1e-6, 1.0])
def test_crease_matches_the_wedge_value(deg, scale):
    case = contact.crease_case(math.radians(deg), samples=64, size=8, scale=scale)
    assert case["passed"], case


def test_small_scene_crease_leaked_with_the_fixed_near_origin_step():
    case = contact.crease_case(math.radians(30.0), samples=32, size=4, scale=1e-6, variant=contact.FIXED_NEAR_ORIGIN)
    assert not case["passed"] and case["mean"] > 0.5


def test_graded_crease_is_right_exactly_while_the_origin_is_under_the_wall():
    """Around the smallest correct angle of the graded wedge: right where rf_offset_ray's lift
    (float32 emulation) is below the wall, leaking where it is not."""
    cases = [contact.crease_case(math.radians(d), samples=16, size=4, graded=True) for d in (5.6e-5, 1.78e-5, 1e-5)]
    assert [c["passed"] for c in cases] == [c["lift"] < c["wall"] for c in cases]
    assert cases[0]["passed"] and not cases[-1]["passed"]


# --------------------------------------------------------------------- contact


def test_box_resting_on_a_plane_matches_float64_across_the_contact():
    r = contact.compare_line(contact.contact_line(1e6, 5e-5, size=12, samples=64))
    assert r["max"] <= 2.0 / 256.0, r


def test_leaning_plate_leaks_exactly_below_the_predicted_distance():
    predicted = contact.predicted_leak()
    assert 1e-6 < predicted < 1e-3
    scene = contact.prepare_single(contact.leaning_plate(math.radians(contact.LEAN_DEG)))
    clear = contact.plate_case(4 * predicted, scene=scene, size=2, samples=32, reference=True)
    leaking = contact.plate_case(predicted / 4, scene=scene, size=2, samples=32)
    assert abs(clear["ours"] - clear["ref"]) <= 0.05 and clear["ours"] < 0.05
    assert leaking["ours"] > 0.5


def test_offset_trade_self_hits_below_the_chosen_scale():
    small = contact.trade_point(1 / 8, (1.0, 1e3), (1e3,), size=8, samples=32)
    chosen = contact.trade_point(1.0, (1.0, 1e3), (1e3,), size=8, samples=32)
    assert small["self_hits"] > 0 and chosen["self_hits"] == 0
    assert small["leak"] < chosen["leak"] == chosen["predicted_leak"]


# --------------------------------------------------------------------- degenerate


def _case(name, mesh, camera, rays=400):
    rng = np.random.default_rng(5)
    st = degenerate.settings(size=(16, 12), samples=4)
    return degenerate.scene_case(name, mesh, camera, rays, rng, st)


@pytest.mark.parametrize("kind", ["slivers", "turned slivers", "needles", "coincident"])
def test_degenerate_scenes_are_deterministic_tile_invariant_and_a_equals_b(kind):
    rng = np.random.default_rng(1)
    tris = {"slivers": lambda: degenerate.slivers(rng, 2), "turned slivers": lambda: degenerate.slivers(rng, 2, False),
            "needles": lambda: degenerate.needles(rng, 2), "coincident": lambda: degenerate.coincident(2000)}[kind]()
    case = _case(kind, degenerate.with_floor(tris), degenerate.FLOOR_CAMERA, 40 if kind == "coincident" else 400)
    assert degenerate.case_row(case).passed, degenerate.case_row(case).figure


def test_zero_area_triangles_at_one_point_leave_the_image_alone():
    dots = _case("dots", degenerate.with_floor(degenerate.point_triangles(5000)), degenerate.FLOOR_CAMERA)
    bare = _case("bare", degenerate.Mesh.from_world(degenerate.floor()), degenerate.FLOOR_CAMERA)
    assert dots["image"].tobytes() == bare["image"].tobytes()
    assert dots["depth"] > 10


def test_coplanar_overlaps_a_equals_b_only_with_the_hit_key():
    mesh = degenerate.overlap_mesh()
    camera = degenerate.overlap_views()[0]  # 1e-3 of the squares' size above them
    assert _case("overlaps", mesh, camera)["a_equals_b"]
    with contact.kernel_variant(degenerate.CULL_VARIANTS["no key (triangle t), scale 1 + 2^-16 (before)"]):
        assert not _case("overlaps, no key", mesh, camera)["a_equals_b"]


def test_a_equals_b_needs_no_cull_scale():
    """RF_CULL_SCALE: with the hit key max(t, leaf entry) A and B agree with the scale at 1
    (the derivation in intersect.cl); without the key they do not."""
    fix = degenerate.cull_fixtures(True, np.random.default_rng(3))
    fix["shared"] = []
    fix["views"] = fix["views"][:1]
    built = degenerate.cull_measure(fix, [])
    unscaled = degenerate.cull_measure(fix, degenerate.CULL_VARIANTS["key, scale 1"])
    no_key = degenerate.cull_measure(fix, degenerate.CULL_VARIANTS["no key, scale 1"])
    assert all(v[0] == 0 for v in built.values()), built
    assert all(v[0] == 0 for v in unscaled.values()), unscaled
    assert no_key["single"][0] > 0 and no_key["two_level"][0] > 0


def test_loader_keeps_every_valid_sliver_and_drops_collinear_ones():
    for case in degenerate.loader_cases(True, np.random.default_rng(2)):
        assert degenerate.loader_row(case).passed, degenerate.loader_row(case).figure
        if case["name"].startswith("slivers, relative"):
            assert case["old_wrong_keep"] > 0  # the rule before dropped valid ones: this family sees it
