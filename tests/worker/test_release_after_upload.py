"""A worker holds one copy of a scene (issue 15, "Memory"): once the meshes are on the
device, nothing the prepared scene keeps refers to their host triangles."""

import gc
import weakref

import numpy as np

from rayfarm.scene.mesh import Mesh


def _mesh():
    """A small waved grid as a Mesh (a few thousand triangles)."""
    from tests.scheduler.test_big_scene import waved_plane

    return waved_plane(4096)


def test_prepared_scene_keeps_no_host_triangles(tmp_path):
    from rayfarm.worker.renderer import OpenCLRenderer

    mesh = _mesh()
    blob = mesh.to_blob()
    renderer = OpenCLRenderer(cache_dir=tmp_path, shared_tier=False)
    renderer.cache.memory.max_bytes = 0  # the BVH cache's own copy is not what this test is about
    meta = {"bvh": {"builder": "median", "bins": 32, "layout": "wide"}}
    blobs = [blob]
    decoded = []
    real_from_blob = Mesh.from_blob

    def spy(data):
        m = real_from_blob(data)
        decoded.append(weakref.ref(m))
        return m

    Mesh.from_blob = spy
    try:
        prepared = renderer.prepare(meta, blobs)
    finally:
        Mesh.from_blob = real_from_blob
    renderer.cache.flush()
    gc.collect()
    assert decoded and all(ref() is None for ref in decoded)  # the decoded meshes are gone
    buffers = prepared.handle.buffers
    arrays = [v for v in vars(buffers).values() if isinstance(v, np.ndarray)]
    assert not any(a.ndim == 3 or a.dtype == np.float32 and a.size >= 9 * len(mesh) for a in arrays)
    assert prepared.stages.keys() == {"verify", "bvh", "upload"} and prepared.bvh_source == "built"
