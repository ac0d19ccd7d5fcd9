"""The structural check of a flat BVH: sound trees pass, every forgery is named.

Both implementations run every case, the numpy reference and the OpenCL kernels
(``device_failures``): they must agree on whether a tree is sound, the kernels must
find the rule a single forgery breaks, and the reference must name it and the node.
Trees here are small; ``check_bvh`` switches to the kernels for big ones, and
``test_check_bvh_on_the_device_names_the_node`` forces that switch.
"""

import numpy as np
import pytest

from rayfarm.bvh_cache import validate
from rayfarm.bvh_cache.builders import build_bvh
from rayfarm.bvh_cache.layout import NODE_DTYPE
from rayfarm.bvh_cache.reference import reference_build
from rayfarm.bvh_cache.sah import tree_depth
from rayfarm.bvh_cache.validate import MAX_DEPTH, BVHStructureError, check_bvh_reference, device_failures
from rayfarm.errors import CacheIntegrityError
from tests.bvh_cache.cache_worker import random_mesh
from tests.bvh_cache.forgeries import FORGERIES, chain_tree, forge


@pytest.fixture(scope="module")
def tris():
    return random_mesh(300, seed=5)


@pytest.fixture(scope="module")
def tree(tris):
    return build_bvh(tris, "sweep")


def device_rules(nodes, order, n, tris=None):
    """The rules the kernels find broken (they report right as balance: one slot)."""
    return device_failures(nodes, order, n, tris)[0]


def as_device(rule):
    return "balance" if rule == "right" else rule


def reference_rule(nodes, order, n, tris=None):
    """(rule, node) the numpy reference raises, or (None, None) if it passes."""
    try:
        check_bvh_reference(nodes, order, n, tris)
    except BVHStructureError as exc:
        return exc.rule, exc.node
    return None, None


@pytest.mark.parametrize("builder", ["sweep", "binned", "median", "reference"])
def test_every_builders_tree_passes_both_checks(tris, builder):
    if builder == "reference":
        nodes, order = reference_build(tris, "sweep")
    else:
        bvh = build_bvh(tris, builder)
        nodes, order = bvh.nodes, bvh.tri_order
    assert check_bvh_reference(nodes, order, len(tris), tris) == tree_depth(nodes)
    assert device_failures(nodes, order, len(tris), tris) == ([], tree_depth(nodes))


@pytest.mark.parametrize("name", list(FORGERIES))
def test_each_forgery_is_named_by_both_checks(tree, tris, name):
    nodes, order, rule, node = forge(tree, name, tris)
    with pytest.raises(BVHStructureError) as caught:
        check_bvh_reference(nodes, order, len(tris), tris, what="BVH entry abcd")
    assert caught.value.rule == rule
    assert isinstance(caught.value, CacheIntegrityError)
    assert str(caught.value).startswith("BVH entry abcd: unsound tree")
    if node is not None:
        assert caught.value.node == node and f"at node {node}" in str(caught.value)
    assert as_device(rule) in device_rules(nodes, order, len(tris), tris)


def test_leaf_boxes_are_only_checked_against_given_triangles(tree, tris):
    nodes, order, _, _ = forge(tree, "leaf box misses its triangle", tris)
    assert reference_rule(nodes, order, len(tris)) == (None, None)
    assert device_failures(nodes, order, len(tris))[0] == []
    assert reference_rule(nodes, order, len(tris), tris)[0] == "leaf_triangle"


def test_a_sound_chain_passes_and_one_deeper_than_max_depth_is_refused():
    tris, nodes, order = chain_tree(300)
    assert check_bvh_reference(nodes, order, 300, tris) == 299 == tree_depth(nodes)
    assert device_failures(nodes, order, 300, tris) == ([], 299)
    n = MAX_DEPTH + 50
    tris, nodes, order = chain_tree(n)
    rule, node = reference_rule(nodes, order, n, tris)
    assert rule == "depth" and node == 2 * (MAX_DEPTH + 1) - 1  # the first node with 1025 ancestors
    assert device_rules(nodes, order, n, tris) == ["depth"]


@pytest.mark.parametrize("change", ["nodes dtype", "node count", "order length", "order dtype", "no triangles",
                                    "triangle count"])
def test_wrong_sizes_are_refused(tree, tris, change):
    nodes, order, n, given = tree.nodes, tree.tri_order, len(tris), tris
    if change == "nodes dtype":
        nodes = nodes.view(np.float32)
    elif change == "node count":
        nodes = nodes[:-2]
    elif change == "order length":
        order = order[:-1]
    elif change == "order dtype":
        order = order.astype(np.float32)
    elif change == "no triangles":
        n = 0
    else:
        given = tris[:-1]
    with pytest.raises(BVHStructureError) as caught:
        validate.check_bvh(nodes, order, n, given)
    assert caught.value.rule == "sizes"


def test_random_word_changes_agree_in_both_checks(tree, tris):
    """300 single-word forgeries: the kernels fail a tree exactly when the reference does,
    and find the rule it names (one broken word breaks one node's rules)."""
    rng = np.random.default_rng(11)
    failed = 0
    for k in range(300):
        nodes = np.array(tree.nodes, copy=True)
        order = np.array(tree.tri_order, copy=True)
        words = nodes.view(np.uint32).reshape(-1, 8)
        i = int(rng.integers(len(nodes)))
        kind = k % 5
        if kind == 0:
            words[i, 3] = rng.integers(0, 2**32, dtype=np.uint64)
        elif kind == 1:
            words[i, 3] = (int(words[i, 3]) + int(rng.choice([2, -2]))) % 2**32
        elif kind == 2:
            words[i, int(rng.choice([0, 1, 2, 4, 5, 6, 7]))] = rng.integers(0, 2**32, dtype=np.uint64)
        elif kind == 3:
            order[int(rng.integers(len(order)))] = rng.integers(-3, len(order) + 3)
        else:
            nodes["bmax"][i, int(rng.integers(3))] -= np.float32(abs(rng.normal(0, 0.05)))
        rule, _ = reference_rule(nodes, order, len(tris), tris)
        on_device = device_rules(nodes, order, len(tris), tris)
        assert bool(on_device) == (rule is not None), (k, rule, on_device)
        assert rule is None or as_device(rule) in on_device, (k, rule, on_device)
        failed += rule is not None
    assert failed > 200  # the changes do break most trees


def test_random_bytes_are_refused_never_crash(tree, tris):
    rng = np.random.default_rng(3)
    for small in (False, True):
        words = rng.integers(0, 2**32, size=(len(tree.nodes), 8), dtype=np.uint64).astype(np.uint32)
        if small:  # counts that pass the first rules more often
            words[:, 3] = 2 * rng.integers(0, 8, size=len(words)) + 1
        nodes = words.view(NODE_DTYPE).reshape(-1)
        order = rng.integers(-5, 2 * len(tris), size=len(tris)).astype(np.int32)
        assert reference_rule(nodes, order, len(tris), tris)[0] is not None
        assert device_rules(nodes, order, len(tris), tris)  # any rule: the first broken node's


@pytest.mark.parametrize("offset", [4, 8, 12])
def test_device_check_reads_arrays_at_any_alignment(tree, tris, offset):
    """Entry arrays are views into the entry's bytes, 4- or 8-byte aligned: PoCL's
    in-place buffers once crashed on such a pointer (a segfault, not an error)."""
    raw = bytearray(offset + tree.nodes.nbytes)
    nodes = np.frombuffer(memoryview(raw)[offset:], dtype=NODE_DTYPE)
    nodes.view(np.uint8)[:] = tree.nodes.view(np.uint8).reshape(-1)
    raw_order = bytearray(offset + tree.tri_order.nbytes)
    order = np.frombuffer(memoryview(raw_order)[offset:], dtype=np.int32)
    order[:] = tree.tri_order
    assert device_failures(nodes, order, len(tris), tris) == ([], tree_depth(tree.nodes))


def test_check_bvh_on_the_device_names_the_node(tree, tris, monkeypatch):
    """Big trees go to the kernel; a failure there is named by the reference."""
    monkeypatch.setattr(validate, "DEVICE_MIN_NODES", 1)
    calls = []
    real = validate.device_failures
    monkeypatch.setattr(validate, "device_failures", lambda *a: calls.append(1) or real(*a))
    assert validate.check_bvh(tree.nodes, tree.tri_order, len(tris), tris) == tree_depth(tree.nodes)
    nodes, order, rule, node = forge(tree, "child box outside its parent", tris)
    with pytest.raises(BVHStructureError) as caught:
        validate.check_bvh(nodes, order, len(tris), tris, what="BVH entry feed")
    assert calls == [1, 1] and caught.value.rule == rule and caught.value.node == node


def test_without_opencl_the_check_runs_in_numpy(tree, tris, monkeypatch, caplog):
    """A DeviceError (no platform, a failed build) sends every later check to numpy, logged once."""
    monkeypatch.setattr(validate, "DEVICE_MIN_NODES", 1)
    monkeypatch.setattr(validate, "_no_device", [])
    calls = []

    def no_device(*args):
        calls.append(1)
        raise validate.DeviceError("no OpenCL platform")

    monkeypatch.setattr(validate, "device_failures", no_device)
    nodes, order, rule, node = forge(tree, "NaN box", tris)
    with caplog.at_level("WARNING", logger="rayfarm.bvh_cache.validate"):
        for _ in range(2):
            with pytest.raises(BVHStructureError) as caught:
                validate.check_bvh(nodes, order, len(tris), tris)
            assert (caught.value.rule, caught.value.node) == (rule, node)
        assert validate.check_bvh(tree.nodes, tree.tri_order, len(tris), tris) == tree_depth(tree.nodes)
    assert calls == [1] and len([r for r in caplog.records if "numpy from now on" in r.getMessage()]) == 1


# ------------------------------------------------------------- the record of a check


def _counting_checks(monkeypatch):
    """Count validate.check_bvh calls (the record's fallback and every caller's path)."""
    calls = []
    real = validate.check_bvh

    def counted(*args, **kwargs):
        calls.append(args[2])
        return real(*args, **kwargs)

    monkeypatch.setattr(validate, "check_bvh", counted)
    return calls


def test_a_cache_hit_is_uploaded_without_a_second_check(tmp_path, monkeypatch):
    """The hit's check (with its triangles) stands for the upload's: one check, not two;
    the arrays it covers are read-only."""
    from rayfarm.bvh_cache.cache import BVHCache
    from rayfarm.kernels.render import _check_bvh

    tris = random_mesh(500, seed=8)
    first = BVHCache(cache_dir=tmp_path)
    first.get(tris, "sweep")
    first.flush()  # the disk copy is written in the background
    hit, event = BVHCache(cache_dir=tmp_path).get(tris, "sweep")
    assert event.tier == "disk"
    calls = _counting_checks(monkeypatch)
    assert _check_bvh(hit, len(tris)) == tree_depth(hit.nodes)
    assert calls == []
    with pytest.raises(ValueError):
        hit.nodes["bmin"][0] = 0.0  # read-only: nothing can change what was checked


def test_a_record_covers_only_its_own_arrays(tree, tris, monkeypatch):
    """Anything else (another array, a writable copy, another mesh size, no record) is checked."""
    from dataclasses import replace

    record = validate.check_and_record(tree.nodes.copy(), tree.tri_order.copy(), len(tris), tris)
    bvh = replace(tree, nodes=record.nodes, tri_order=record.tri_order)
    bvh.checked = record
    calls = _counting_checks(monkeypatch)
    assert validate.checked_depth(bvh, len(tris)) == record.depth and calls == []
    forged, _, _, _ = forge(tree, "inner node_count")
    swapped = replace(bvh, nodes=forged)
    swapped.checked = record  # a record carried over to arrays it was not made for
    with pytest.raises(BVHStructureError):
        validate.checked_depth(swapped, len(tris))
    assert record.depth_of(record.nodes, record.tri_order, len(tris) + 1) is None
    assert validate.checked_depth(tree, len(tris)) == record.depth  # no record: checked
    assert len(calls) == 2
