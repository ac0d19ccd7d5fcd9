"""The real renderer a worker uses: scene blob -> BVH (cached) -> OpenCL buffers -> tiles.

:class:`OpenCLRenderer` implements the renderer interface of
:mod:`rayfarm.worker.loop`. The BVH comes from the three-tier
:class:`rayfarm.bvh_cache.cache.BVHCache` (worker memory, local disk, Redis), so a
scene is built once for the whole farm; its device buffers are uploaded once per
scene and kept by the worker.
"""

import logging

from rayfarm.kernels.settings import RenderSettings
from rayfarm.scene.camera import Camera
from rayfarm.worker.loop import Prepared

log = logging.getLogger("rayfarm.worker")


class OpenCLRenderer:
    """Renders tiles with :func:`rayfarm.kernels.render.render_tile` on one device."""

    def __init__(self, device=None, cache_dir=None, redis_client=None, shared_tier=True):
        from rayfarm.bvh_cache.cache import BVHCache
        from rayfarm.kernels import device as devmod

        self.device = devmod.get_device(device)
        self.queue = devmod.get_queue(self.device)
        self.cache = BVHCache(cache_dir=cache_dir, redis_client=redis_client, shared_tier=shared_tier)

    def prepare(self, meta: dict, blob: bytes) -> Prepared:
        """Mesh from its verified blob, BVH from the cache (or one build), uploaded once."""
        from rayfarm.kernels.render import upload_scene
        from rayfarm.scene.mesh import Mesh

        mesh = Mesh.from_blob(blob)  # verifies its own hash: CacheIntegrityError if corrupt
        builder, bins = meta["bvh"]["builder"], int(meta["bvh"]["bins"])
        # The BVH key covers the triangles only, but the uploaded buffers also hold the
        # materials' albedo: upload_key adds the whole scene's hash, so two scenes with
        # the same triangles and other materials never share device buffers.
        buffers, event = self.cache.get(
            mesh.triangles, builder, bins,
            upload=lambda bvh: upload_scene(self.queue, mesh, bvh),
            upload_key=mesh.content_hash(),
        )
        counters = event.counters()
        return Prepared(buffers, event.key, counters, counters.get("build_seconds") or None)

    def render(self, handle, meta: dict, frame: int, tile):
        """One supersampled tile of ``frame`` and its stats."""
        from rayfarm.kernels.render import render_tile

        cam = meta["cameras"][str(frame)]
        camera = Camera(tuple(cam["position"]), tuple(cam["look_at"]), tuple(cam["up"]), float(cam["fov"]))
        settings = RenderSettings.from_dict(meta["settings"])
        return render_tile(handle, camera, settings, tile, frame=frame)

    def held_keys_by_tier(self) -> dict:
        """{"memory": [...], "disk": [...]}: BVH keys in this worker's cache tiers."""
        try:
            return {tier: list(keys) for tier, keys in self.cache.held_keys_by_tier().items()}
        except OSError as exc:  # a disk listing failure must not stop the heartbeat
            log.warning("cannot list held BVH keys: %s", exc)
            return {}

    def held_keys(self) -> list:
        """Every BVH key this worker holds (memory or disk), for affinity."""
        return sorted({k for keys in self.held_keys_by_tier().values() for k in keys})
