"""Forged but consistent BVH cache entries: discarded, logged, counted and rebuilt.

A forgery is a real tree with one thing changed, re-packed by the library's own
writer (``encode_entry``), so its hash is right and only the structural checks can
tell. Each one is put in the disk tier, in Redis, or both; the cache must never hand
it out, and the worker's render path must give the image a clean cache gives.
"""

import logging

import numpy as np
import pytest

from rayfarm.bvh_cache import validate
from rayfarm.bvh_cache.builders import FlatBVH, build_bvh
from rayfarm.bvh_cache.cache import bvh_key
from rayfarm.bvh_cache.disk_tier import DiskTier
from rayfarm.bvh_cache.entry import BLOB_KIND, encode_entry
from rayfarm.bvh_cache.redis_tier import RedisTier
from rayfarm import blob
from tests.bvh_cache.cache_worker import random_mesh
from tests.bvh_cache.forgeries import CACHE_FORGERIES, forged_bvh
from tests.bvh_cache.test_cache import assert_same_tree, make_cache

LOGGER = "rayfarm.bvh_cache.cache"


@pytest.fixture(scope="module")
def mesh():
    return random_mesh(500, seed=21)


@pytest.fixture(scope="module")
def good(mesh):
    return build_bvh(mesh, "sweep")


@pytest.fixture(params=["numpy", "device"])
def engine(request, monkeypatch):
    """Run the cache's checks in numpy (small trees) or force the OpenCL kernel."""
    if request.param == "device":
        monkeypatch.setattr(validate, "DEVICE_MIN_NODES", 1)
    return request.param


def forged_entry(mesh, good, name):
    key = bvh_key(mesh, "sweep", {})
    return key, encode_entry(key, forged_bvh(good, name), len(mesh))


def warnings_for(caplog, key):
    return [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING and key in r.getMessage()]


@pytest.mark.parametrize("name", CACHE_FORGERIES)
def test_forged_disk_entry_is_discarded_and_rebuilt(tmp_path, mesh, good, caplog, engine, name):
    key, data = forged_entry(mesh, good, name)
    cache, build = make_cache(tmp_path)
    cache.disk.store(key, data)
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        bvh, event = cache.get(mesh, "sweep")
    cache.flush()
    assert event.tier == "built" and event.discarded == ("disk",) and build.calls == ["sweep"]
    assert cache.counters()["corrupt_discarded"] == 1
    (message,) = warnings_for(caplog, key)
    assert "unsound tree" in message
    assert_same_tree(bvh, good)
    # the rebuilt entry replaced the forged file: a restarted cache loads it from disk
    assert make_cache(tmp_path)[0].get(mesh, "sweep")[1].tier == "disk"


@pytest.mark.parametrize("name", CACHE_FORGERIES)
def test_forged_redis_entry_is_discarded_and_rebuilt(tmp_path, client, mesh, good, caplog, engine, name):
    key, data = forged_entry(mesh, good, name)
    RedisTier(client).store(key, data)
    cache, build = make_cache(tmp_path, "a", client=client)
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        bvh, event = cache.get(mesh, "sweep")
    assert event.tier == "built" and event.discarded == ("redis",) and build.calls == ["sweep"]
    assert cache.counters()["corrupt_discarded"] == 1 and warnings_for(caplog, key)
    assert_same_tree(bvh, good)
    # the rebuild republished a sound entry in place of the forged one
    other, build2 = make_cache(tmp_path, "b", client=client)
    assert other.get(mesh, "sweep")[1].tier == "redis" and build2.calls == []


def test_forged_entry_in_both_tiers_is_discarded_from_each(tmp_path, client, mesh, good, caplog):
    key, data = forged_entry(mesh, good, "inner node_count")
    cache, build = make_cache(tmp_path, client=client)
    cache.disk.store(key, data)
    RedisTier(client).store(key, data)
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        bvh, event = cache.get(mesh, "sweep")
    assert event.tier == "built" and event.discarded == ("disk", "redis") and build.calls == ["sweep"]
    assert cache.counters()["corrupt_discarded"] == 2 and len(warnings_for(caplog, key)) == 2
    assert_same_tree(bvh, good)


@pytest.mark.parametrize("meta_change", [{"builder": None}, {"params": "bins"}, {"build_seconds": "fast"},
                                         {"build_seconds": float("nan")}, {"triangles": 3}])
def test_forged_header_is_discarded_not_a_crash(tmp_path, mesh, good, caplog, meta_change):
    """The header is read field by field: a consistent blob with a missing or mistyped
    field is refused (it was a KeyError or TypeError in the worker before)."""
    key = bvh_key(mesh, "sweep", {})
    meta = {"key": key, "builder": "sweep", "params": {}, "layout_version": 1, "triangles": len(mesh),
            "build_seconds": 0.1, **meta_change}
    data = blob.pack(BLOB_KIND, meta, {"nodes": good.nodes, "tri_order": good.tri_order})
    cache, build = make_cache(tmp_path)
    cache.disk.store(key, data)
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        bvh, event = cache.get(mesh, "sweep")
    assert event.tier == "built" and event.discarded == ("disk",) and warnings_for(caplog, key)
    assert_same_tree(bvh, good)


def _job_meta(mesh, width=24, height=16):
    from rayfarm.kernels.settings import RenderSettings
    from rayfarm.scene.instancing import SceneLayout

    settings = RenderSettings(width=width, height=height, supersampling=1, tile=24, samples=4, sampler="cosine",
                              ao_radius=0.3, albedo=0.8, background=(0.1, 0.2, 0.3))
    camera = {"position": [0.2, 0.3, 2.5], "look_at": [0.0, 0.0, 0.0], "up": [0.0, 1.0, 0.0], "fov": 50.0}
    return {"id": "forged-1", "bvh": {"builder": "sweep", "bins": 32}, "cameras": {"0": camera},
            "settings": settings.to_dict(), "scene_layout": SceneLayout.single(mesh.content_hash()).to_dict()}


def _render(renderer, meta, blobs):
    from rayfarm.kernels.settings import Tile

    prepared = renderer.prepare(meta, blobs)
    rgba, _ = renderer.render(prepared.handle, meta, 0, Tile(0, 0, 24, 16))
    return rgba, prepared.bvh_counters


def test_worker_render_path_discards_a_forged_entry_and_renders_the_right_image(tmp_path, client):
    """The issue's case: an inner node's node_count changed, the entry re-packed (hash
    consistent) and put on disk and in Redis. The worker's renderer (cache + upload +
    kernel) discards both, rebuilds once, and renders exactly what a clean cache gives."""
    from rayfarm.scene.mesh import Mesh
    from rayfarm.worker.renderer import OpenCLRenderer

    mesh = Mesh.from_world(random_mesh(400, seed=8) - 0.5)
    meta, blobs = _job_meta(mesh), [mesh.to_blob()]
    good = build_bvh(mesh.local, "sweep")
    key = bvh_key(mesh.local, "sweep", {})
    data = encode_entry(key, forged_bvh(good, "inner node_count"), len(mesh.local))
    DiskTier(tmp_path / "forged").store(key, data)
    RedisTier(client).store(key, data)

    worker = OpenCLRenderer(cache_dir=tmp_path / "forged", redis_client=client)
    rgba, counters = _render(worker, meta, blobs)
    clean, _ = _render(OpenCLRenderer(cache_dir=tmp_path / "clean", shared_tier=False), meta, blobs)
    assert counters["corrupt_discarded"] == 2 and counters["builds"] == 1
    np.testing.assert_array_equal(rgba, clean)
    assert np.isfinite(rgba).all() and 0.0 < float(rgba[..., :3].mean()) < 1.0  # an image, not the background


def test_upload_refuses_an_unsound_tree(good, mesh):
    """Nothing unchecked reaches the device: upload runs the same check."""
    from types import SimpleNamespace

    from rayfarm.kernels.render import upload_scene

    forged = forged_bvh(good, "leaf extra out of range")
    soup = SimpleNamespace(triangles=mesh, material_index=np.zeros(len(mesh), np.int32), materials=[])
    with pytest.raises(validate.BVHStructureError, match="leaf 3's extra"):
        upload_scene(None, soup, forged)
    upload_scene(None, soup, FlatBVH(good.nodes, good.tri_order, "sweep", {}, 0.0))
