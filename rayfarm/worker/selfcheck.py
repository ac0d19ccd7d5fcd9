"""A worker's start-up self-check: refuse to start rather than fail tiles.

A worker whose device cannot build and run the kernels, or whose BVH cache
directory is not writable, would fail every tile it claims (and before the
failure policy, dead-letter whole jobs). ``rayfarm worker`` runs :func:`self_check`
before it takes any tile and exits with a clear error if either fails:

* the device builds the render program and renders an 8x8 frame of a quad that
  covers exactly the left half of the view: left columns albedo x AO = 1, right
  columns the background, bit for bit; and its counter-based hash equals the numpy
  mirror (:func:`rayfarm.kernels.samplers.pixel_key`);
* the cache directory can be created, written, fsynced, read back and cleaned.
"""

import numpy as np

from rayfarm.errors import DeviceError

BACKGROUND = (0.25, 0.5, 0.75)


def check_device(queue) -> None:
    """Build and run the kernels on ``queue``'s device; DeviceError naming what was wrong."""
    from rayfarm.bvh_cache.builders import build_bvh
    from rayfarm.kernels.pipeline import prepare_scene
    from rayfarm.kernels.render import device_pixel_keys
    from rayfarm.kernels.samplers import pixel_key
    from rayfarm.kernels.settings import RenderSettings, Tile
    from rayfarm.scene.camera import Camera
    from rayfarm.scene.instancing import SceneLayout
    from rayfarm.scene.mesh import Mesh

    name = getattr(queue.device, "name", "the device").strip()
    rows = np.array([[s, f, x, y, sub] for s in (1, 7) for f in (0, 3) for x in (0, 5) for y in (2, 9) for sub in (0, 3)],
                    dtype=np.uint32)
    try:
        keys = device_pixel_keys(queue, rows)
        quad = np.array([[[-10, -10, 0], [0, -10, 0], [0, 10, 0]], [[-10, -10, 0], [0, 10, 0], [-10, 10, 0]]], float)
        mesh = Mesh.from_world(quad)
        scene = prepare_scene(queue, [mesh], lambda m: build_bvh(m.local))
        settings = RenderSettings(width=8, height=8, supersampling=1, tile=8, samples=4, sampler="cosine",
                                  ao_radius=1e-3, albedo=1.0, background=BACKGROUND)
        camera = Camera((0.0, 0.0, 5.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 90.0)
        rgba, _ = scene.render(SceneLayout.single("self-check"), camera, settings, Tile(0, 0, 8, 8), 0)
    except Exception as exc:  # any failure of the device is the answer: it cannot render
        raise DeviceError(f"self-check: {name} cannot build or run the kernels: {type(exc).__name__}: {exc}") from exc
    expected_keys = pixel_key(*rows.T.astype(np.int64))
    if not np.array_equal(keys, expected_keys):
        raise DeviceError(f"self-check: {name} computes the sample hash wrongly "
                          f"({int(np.sum(keys != expected_keys))} of {len(rows)} keys differ)")
    expected = np.empty((8, 8, 3), np.float32)
    expected[:, :4] = 1.0
    expected[:, 4:] = BACKGROUND
    if not np.array_equal(rgba[..., :3], expected):
        bad = int(np.sum(np.any(rgba[..., :3] != expected, axis=-1)))
        raise DeviceError(f"self-check: {name} rendered the test quad wrongly ({bad} of 64 pixels differ)")


def check_cache_dir(path) -> None:
    """The BVH disk cache directory is usable where the disk tier writes (``<dir>/bvh``):
    the tier's own probe (:func:`rayfarm.bvh_cache.disk_tier.check_cache_dir`), a
    SetupError naming the path otherwise."""
    from rayfarm.bvh_cache.disk_tier import check_cache_dir as probe

    probe(path)


def self_check(queue, cache_dir) -> None:
    """Both checks; the first failure is raised."""
    check_device(queue)
    if cache_dir is not None:
        check_cache_dir(cache_dir)
